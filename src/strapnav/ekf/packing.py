"""FilterParams -> the flat float64 parameter vector ``p`` the compiled code reads, and
its indices (positions in ``p``, not in the state: those are in :mod:`.state`)."""

from __future__ import annotations

import numpy as np

from ..params import FilterParams
from .gates import chi2_ppf
from .gsf import N_CFG, gsf_config


def gsf_cfg(params: FilterParams) -> np.ndarray:
    """The GSF tuning array the aligner and the filter run their bank with (defaults)."""
    return gsf_config()

# process noise
P_ACC_NOISE, P_GYR_NOISE, P_ACC_WALK, P_GYR_WALK, P_ACC_MOTION, P_GYR_MOTION, P_POS_WALK = range(7)
P_COV_PERIOD, P_EARTH_RATE = 7, 8
# gates (chi-square thresholds)
P_GATE_POS3, P_GATE_VEL3, P_GATE_VEL2, P_GATE_MAG, P_GATE_BARO = 9, 10, 11, 12, 13
# magnetometer
P_MAG_SIGMA, P_MAG_TAU, P_MAG_LEARN_SIGMA, P_MAG_DECL, P_MAG_PERIOD = 14, 15, 16, 17, 18
# barometer
P_BARO_SIGMA, P_BARO_TAU, P_BARO_PERIOD = 19, 20, 21
# GPS
P_GPS_RESET, P_USE_MAG, P_USE_BARO, P_USE_GPS_VEL, P_GPS_DELAY, P_RESET_VEL_SIGMA = 22, 23, 24, 25, 26, 27
# aiding-sensor error states
P_GB_SIGMA_H, P_GB_SIGMA_V, P_GB_TAU, P_BARO_WALK = 28, 29, 30, 31
#: 1: the IMU is too sparse for strapdown velocity (specific force not integrated)
P_SPARSE = 32
#: an IMU gap longer than this re-initialises the filter (not in sparse mode) [s]
P_MAX_GAP = 33
#: violent motion: |gyro| [rad/s], |accel| [m/s^2] beyond which the model's noise does not cover a step
P_VIOLENT_GYRO, P_VIOLENT_ACCEL = 34, 35
P_GPS_INFLATE = 36
# 3-axis magnetometer
P_USE_MAG3, P_MAG3_SIGMA, P_GATE_MAG3, P_MAG3_PERIOD, P_MAG_EARTH_WALK, P_MAG_BIAS_WALK = 37, 38, 39, 40, 41, 42
P_MAG_CHK_STR, P_MAG_CHK_INC, P_TAKEOFF_SPEED = 43, 44, 45
# EKF-GSF yaw estimator and the emergency yaw reset (params.gsf)
P_GSF_USE, P_GSF_MIN_DT, P_YAW_RESET, P_YAW_RESET_ANGLE, P_YAW_RESET_SD = 46, 47, 48, 49, 50
P_YAW_RESET_AFTER, P_YAW_RESET_NIS, P_YAW_RESET_MAX, P_YAW_RESET_SPACING = 51, 52, 53, 54
P_YAW_RESET_BG_SIGMA = 55  #: gyro-bias 1-sigma after a yaw reset (init.gyro_bias_sigma) [rad/s]
#: fuse the GSF yaw as a heading while no magnetometer is fused: period [s] (0: never),
#: sigma scale on the GSF 1-sigma, chi-square gate
P_GSF_YAW_PERIOD, P_GSF_YAW_SCALE, P_GATE_GSF_YAW = 56, 57, 58
P_YAW_RESET_DISAGREE = 59  #: seconds of GSF disagreement that reset the yaw
P_YAW_RESET_BA_SIGMA = 60  #: horizontal accelerometer-bias 1-sigma after a yaw reset (init.accel_bias_sigma) [m/s^2]
P_MAG_STEP_RESET = 61  #: 1: a step in the 3-axis magnetometer innovations resets the yaw (gsf.reset_on_mag_step)
#: gyro-bias 1-sigma after a yaw reset when the GSF bank measured its bias at rest
#: (gsf.reset_gyro_bias_sigma) [rad/s]
P_YAW_RESET_BG_SIGMA_REST = 62
#: the GSF heading is fused only while the filter's yaw 1-sigma is above this
#: (gsf.heading_floor) [rad]
P_GSF_YAW_FLOOR = 63
#: zero angular rate update: switch, 1-sigma floor [rad/s], gate (chi-square 3 dof)
P_USE_ZARU, P_ZARU_SIGMA, P_GATE_ZARU = 64, 65, 66
#: 1-sigma added to the gyro bias per axis at the first motion [rad/s]
P_GYRO_BIAS_TAKEOFF = 67
#: the magnetometer states' prior 1-sigmas, for their release at an unexplained step
#: (:func:`strapnav.ekf.step.mag_release`): body bias as a fraction of the field
#: (mag.bias_sigma_frac), earth field [gauss] (mag.earth_sigma)
P_MAG_BIAS_FRAC, P_MAG_EARTH_SIGMA = 68, 69
#: zero side force (fixed wing): switch, 1-sigma of a window's mean [m/s^2], gate
#: (chi-square 1 dof), least horizontal speed [m/s]
P_USE_SIDE, P_SIDE_SIGMA, P_GATE_SIDE, P_SIDE_MIN_SPEED = 70, 71, 72, 73
#: GPS position gates of the horizontal (2 dof) and the vertical (1 dof) part alone, at
#: gps.gate_pos: which part of a rejected fix the widening after rejections applies to
P_GATE_POS2, P_GATE_POS1 = 74, 75
#: the GSF tuning array (:func:`strapnav.ekf.gsf.gsf_config`, N_CFG entries) from here
P_GSF_CFG = 76
N_P = P_GSF_CFG + N_CFG

def pack(params: FilterParams) -> np.ndarray:
    """The parameter vector the model, aiding and kernel functions take as ``p``."""
    ip, gp, mp, bp = params.imu, params.gps, params.mag, params.baro
    p = np.zeros(N_P)
    p[P_ACC_NOISE] = ip.accel_noise
    p[P_GYR_NOISE] = ip.gyro_noise
    p[P_ACC_WALK] = ip.accel_bias_walk
    p[P_GYR_WALK] = ip.gyro_bias_walk
    p[P_ACC_MOTION] = ip.accel_motion
    p[P_GYR_MOTION] = ip.gyro_motion
    p[P_POS_WALK] = gp.pos_walk
    p[P_COV_PERIOD] = 1.0 / params.covariance_rate_hz
    p[P_EARTH_RATE] = 1.0 if params.earth_rate else 0.0
    p[P_GATE_POS3] = chi2_ppf(gp.gate_pos, 3)
    p[P_GATE_POS2] = chi2_ppf(gp.gate_pos, 2)
    p[P_GATE_POS1] = chi2_ppf(gp.gate_pos, 1)
    p[P_GATE_VEL3] = chi2_ppf(gp.gate_vel, 3)
    p[P_GATE_VEL2] = chi2_ppf(gp.gate_vel, 2)
    p[P_GATE_MAG] = chi2_ppf(mp.gate, 1)
    p[P_GATE_BARO] = chi2_ppf(bp.gate, 1)
    p[P_MAG_SIGMA] = mp.heading_sigma
    p[P_MAG_TAU] = mp.offset_tau_s
    p[P_MAG_LEARN_SIGMA] = mp.offset_learn_yaw_sigma
    p[P_MAG_DECL] = mp.declination
    p[P_MAG_PERIOD] = 1.0 / mp.max_rate_hz
    p[P_BARO_SIGMA] = bp.sigma
    p[P_BARO_TAU] = 0.0
    p[P_GB_SIGMA_H] = gp.bias_sigma_h
    p[P_GB_SIGMA_V] = gp.bias_sigma_v
    p[P_GB_TAU] = gp.bias_tau_s
    p[P_BARO_WALK] = bp.bias_walk
    p[P_SPARSE] = 1.0 if ip.sparse else 0.0
    p[P_MAX_GAP] = ip.max_gap_s
    p[P_VIOLENT_GYRO] = ip.violent_gyro
    p[P_VIOLENT_ACCEL] = ip.violent_accel
    p[P_BARO_PERIOD] = 1.0 / bp.max_rate_hz
    p[P_GPS_RESET] = gp.reset_after_s
    p[P_GPS_INFLATE] = gp.inflate_after_s
    p[P_USE_MAG] = 1.0 if mp.use else 0.0
    p[P_USE_BARO] = 1.0 if bp.use else 0.0
    p[P_USE_GPS_VEL] = 1.0 if gp.use_vel else 0.0
    p[P_GPS_DELAY] = gp.delay_s
    p[P_RESET_VEL_SIGMA] = params.init.vel_sigma
    p[P_USE_MAG3] = 1.0 if (mp.use and mp.fusion_3d) else 0.0
    p[P_MAG3_SIGMA] = mp.field_sigma
    p[P_GATE_MAG3] = chi2_ppf(mp.gate_3d, 3)
    p[P_MAG3_PERIOD] = 1.0 / mp.max_rate_3d_hz
    p[P_MAG_EARTH_WALK] = mp.earth_walk
    p[P_MAG_BIAS_WALK] = mp.bias_walk
    p[P_MAG_CHK_STR] = mp.check_strength
    p[P_MAG_CHK_INC] = mp.check_inclination
    p[P_TAKEOFF_SPEED] = mp.takeoff_speed
    p[P_MAG_BIAS_FRAC] = mp.bias_sigma_frac
    p[P_MAG_EARTH_SIGMA] = mp.earth_sigma
    sp = params.gsf
    p[P_GSF_USE] = 1.0 if sp.use else 0.0
    p[P_GSF_MIN_DT] = sp.min_dt_s
    p[P_YAW_RESET] = 1.0 if sp.use and sp.reset else 0.0
    p[P_YAW_RESET_ANGLE] = sp.reset_angle
    p[P_YAW_RESET_SD] = sp.reset_sd
    p[P_YAW_RESET_AFTER] = sp.reset_after_s
    p[P_YAW_RESET_NIS] = sp.reset_nis
    p[P_YAW_RESET_MAX] = sp.max_resets
    p[P_YAW_RESET_SPACING] = sp.reset_spacing_s
    p[P_YAW_RESET_BG_SIGMA] = params.init.gyro_bias_sigma
    p[P_YAW_RESET_BG_SIGMA_REST] = params.gsf.reset_gyro_bias_sigma
    p[P_YAW_RESET_BA_SIGMA] = params.init.accel_bias_sigma
    p[P_GSF_YAW_PERIOD] = 1.0 / sp.heading_rate_hz if sp.use and sp.heading_rate_hz > 0 else 0.0
    p[P_GSF_YAW_SCALE] = sp.heading_sigma_scale
    p[P_GSF_YAW_FLOOR] = sp.heading_floor
    p[P_GATE_GSF_YAW] = chi2_ppf(mp.gate, 1)
    p[P_YAW_RESET_DISAGREE] = sp.reset_disagree_s
    p[P_MAG_STEP_RESET] = float(sp.reset_on_mag_step)
    p[P_USE_ZARU] = 1.0 if ip.zaru_active else 0.0
    p[P_ZARU_SIGMA] = ip.zaru_sigma
    p[P_GYRO_BIAS_TAKEOFF] = ip.gyro_bias_takeoff_sigma
    p[P_GATE_ZARU] = chi2_ppf(ip.zaru_gate, 3)
    p[P_USE_SIDE] = 1.0 if ip.side_force_active else 0.0
    p[P_SIDE_SIGMA] = ip.side_force_sigma
    p[P_GATE_SIDE] = chi2_ppf(ip.side_force_gate, 1)
    p[P_SIDE_MIN_SPEED] = ip.side_force_min_speed
    p[P_GSF_CFG:P_GSF_CFG + N_CFG] = gsf_cfg(params)
    return p
