"""One step implementation: what the filter does at an IMU sample, a measurement and
an output epoch. The compiled batch kernel (:mod:`strapnav.ekf.kernel`) and the
filterpy engine (:mod:`strapnav.ekf.engine`) both call exactly these functions, so the
two cannot drift apart.

The filter's memory is a handful of arrays (``x``, ``P``, ``aux``, ``work``, the state
history ``hist_t``/``hist_x``; positions in :mod:`strapnav.ekf.state`), so a snapshot is
a copy of them.

* :func:`imu_step`: propagate the nominal state over one IMU interval (every sample);
  the covariance over the accumulated interval at the first sample of each
  1/``covariance_rate_hz`` bin of the boot clock; record the state history.
* :func:`flush`: propagate the covariance over what has accumulated (before every
  update).
* :func:`fuse`: one measurement -- rate limit, prediction at its time of validity from
  the state history (delayed fusion), the source's model, the gated Joseph update,
  what follows it, and the correction applied to the recent history.
* :func:`output_row`: flags, 1-sigma, and the divergence test. It does not propagate
  the filter's covariance: the covariance epochs are the boot-clock bins and the
  measurements, both fixed by the log, so the estimate does not depend on how often
  rows are asked for (``--rate``).
"""

from __future__ import annotations

import math

import numpy as np

from . import aiding
from ._jit import jit, jit_inline
from .aiding.mag import MIN_PRIOR_FIELD, nis3_unfused
from .gsf import H_NSTILL as GSF_H_NSTILL
from .gsf import H_SIZE as GSF_H_SIZE
from .gsf import M_BG as GSF_M_BG
from .gsf import M_SIZE as GSF_M_SIZE
from .gsf import M_W as GSF_M_W
from .gsf import N_CFG as GSF_N_CFG
from .gsf import (
    gsf_accumulate,
    gsf_flush,
    gsf_fuse_velocity,
    gsf_new,
    gsf_output,
    gsf_reset_settle,
    gsf_step,
)
from .model import (
    accumulate_transition,
    beyond_imu_model,
    propagate,
    propagate_covariance_inplace,
    wrap,
)
from .packing import (
    P_COV_PERIOD,
    P_GATE_GSF_YAW,
    P_GPS_DELAY,
    P_GSF_CFG,
    P_GSF_MIN_DT,
    P_GSF_USE,
    P_GSF_YAW_FLOOR,
    P_GSF_YAW_PERIOD,
    P_GSF_YAW_SCALE,
    P_GYRO_BIAS_TAKEOFF,
    P_MAG_BIAS_FRAC,
    P_MAG_EARTH_SIGMA,
    P_MAG_STEP_RESET,
    P_MAX_GAP,
    P_SPARSE,
    P_TAKEOFF_SPEED,
    P_VIOLENT_ACCEL,
    P_VIOLENT_GYRO,
    P_YAW_RESET,
    P_YAW_RESET_AFTER,
    P_YAW_RESET_ANGLE,
    P_YAW_RESET_BA_SIGMA,
    P_YAW_RESET_BG_SIGMA,
    P_YAW_RESET_BG_SIGMA_REST,
    P_YAW_RESET_DISAGREE,
    P_YAW_RESET_MAX,
    P_YAW_RESET_NIS,
    P_YAW_RESET_SD,
    P_YAW_RESET_SPACING,
)
from .state import (
    A_INFLATED,
    A_LAST_MAG,
    A_LAST_POS_OK,
    A_LAST_VIOLENT,
    A_MOVED,
    A_RESETS,
    A_YAW_CONFIRMED,
    A_ZARU_FUSED,
    E_ATT0,
    E_BAX,
    E_BAY,
    E_BG0,
    E_MB0,
    E_MF0,
    E_N,
    E_PITCH,
    E_ROLL,
    E_VE,
    E_VEL0,
    E_VN,
    E_YAW,
    FLAG_GIMBAL,
    FLAG_GPS_COAST,
    FLAG_GPS_INFLATED,
    FLAG_MAG_3D,
    FLAG_MAG_USED,
    FLAG_RESET,
    FLAG_VIOLENT,
    FLAG_YAW_RESET,
    GSF_MODELS,
    GSF_SIZE,
    I_BAX,
    I_BAY,
    I_BG0,
    I_MF0,
    I_PITCH,
    I_VD,
    I_VE,
    I_VN,
    I_YAW,
    K_GPS_VEL,
    K_MAG,
    K_MAG3,
    M_MAX,
    N_AUX,
    N_ERROR,
    N_NOMINAL,
    N_POSVEL,
    N_WORK,
    W_ACCEL,
    W_COV_ACC,
    W_COV_BIN,
    W_COV_EPOCH,
    W_DT_IMU,
    W_FLAGS,
    W_GSF,
    W_GSF_YAW_T,
    W_GYRO,
    W_HIST_I,
    W_HIST_N,
    W_LAST_YAW_RESET,
    W_MAG_BACK_NIS,
    W_MAG_BACK_SINCE,
    W_MAG_BACK_T,
    W_MAG_BACK_TURN,
    W_MAG_BACK_YAW,
    W_MAG_DIS_SINCE,
    W_MAG_NIS,
    W_MAG_NIS_BASE,
    W_MAG_OFF,
    W_MAG_RELEASE_T,
    W_MAG_T,
    W_VEL_BAD_SINCE,
    W_VEL_NIS,
    W_VEL_T,
    W_YAW_DIS_SINCE,
    W_YAW_RESETS,
)
from .update import kalman_update

#: slots of the state history (position/velocity) used for delayed measurements
HIST_LEN = 512
#: how far back a measurement may look beyond the GPS delay: fixes that fall between
#: (possibly sparse) IMU samples [s]
LOOKBACK_MARGIN_S = 0.25
#: an update's correction is carried into this many IMU intervals of history beyond
#: the look-back
HISTORY_SHIFT_STEPS = 2.5
#: divergence: position 1-sigma [m], velocity 1-sigma [m/s], speed [m/s], GPS resets
DIVERGED_POS_SIGMA = 1000.0
DIVERGED_VEL_SIGMA = 100.0
DIVERGED_SPEED = 150.0
DIVERGED_RESETS = 2.0
#: roll or pitch 1-sigma [rad] beyond which the tilt is lost (after a tumble the violent
#: steps widen it so): the pipeline re-levels from a fresh alignment
DIVERGED_TILT_SIGMA = 0.6
#: no accepted GPS position for this long sets FLAG_GPS_COAST [s]
COAST_AFTER_S = 2.0
SIN_1DEG = math.sin(math.radians(1.0))
#: time constant of the low-passed GPS-velocity NIS that detects a wrong yaw [s]
VEL_NIS_TAU_S = 1.0
#: the magnetometer-innovation detector: GSF and filter apart by the reset angle for this
#: long while the 3-axis magnetometer's low-passed NIS per dof is over MAG_BAD_NIS [s]
MAG_DISAGREE_S = 1.0
#: ... over this (a healthy field gives 0.01-0.15 per dof on the shared logs)
MAG_BAD_NIS = 1.0
#: ... and the GSF yaw is this many combined 1-sigmas (GSF and filter) from the filter's,
#: at least MAG_FAR_MIN [rad]
MAG_FAR_K = 2.0
MAG_FAR_MIN = math.radians(5.0)
#: the GPS-velocity detector (1) resets only when the GSF and the filter are this far
#: apart: PX4 EKF2's yaw-failure angle (``Ekf::isYawFailure``, 25 deg, with the
#: horizontal velocity fusion timed out). Below it, a burst of velocity innovations is
#: more likely the GPS or the vehicle (ERLE copter at 360-364 s, with the velocity
#: sigma ``tune`` fits: the filter within 1 deg of the autopilot, the GSF 11 deg away,
#: every fix rejected for 3 s) than a wrong heading; detectors 2-4 see smaller errors
#: with evidence of their own
VEL_FAIL_ANGLE = math.radians(25.0)
#: the magnetometer-step detector: the 3-axis NIS per dof, low-passed over ~1 s, over
#: MAG_STEP_NIS and MAG_STEP_RATIO times its usual level. The level follows the NIS down
#: over MAG_BASE_DOWN_S and up over MAG_BASE_UP_S, so a sudden rise stays well above it
#: for seconds. Within 5 s of a compass turned in flight the ratio reaches at least 31
#: (30 deg) and 42 (45 deg) on the simulated flights (5 seeds each of multirotor and
#: fixed wing); flights without a fault stay at 0-1, a 30-deg disturbance ramped over
#: 1 s at <= 11, and the shared real logs at <= 20 (DKLA) before their crashes.
#: ``gsf.reset_on_mag_step = false`` (P_MAG_STEP_RESET) turns this detector off.
MAG_STEP_NIS = 0.3
MAG_STEP_RATIO = 25.0
MAG_BASE_DOWN_S = 10.0
MAG_BASE_UP_S = 120.0
#: the way back for a magnetometer a reset switched off (:func:`mag_probation`): its
#: 3-axis NIS per dof, computed but not fused and low-passed over ~1 s, under
#: MAG_BACK_RATIO times its usual level before the reset (at least MAG_BACK_FLOOR), with
#: the GSF agreeing with the filter's yaw, for MAG_BACK_S while the heading turns through
#: MAG_BACK_TURN. A compass that turned or took a new offset had part of its error
#: absorbed into the bias states before the reset, so it can look right at one heading;
#: a quarter turn shows it again (a 30 deg turned compass then reads about 2 sin(15 deg)
#: of the horizontal field off).
MAG_BACK_RATIO = 3.0
MAG_BACK_FLOOR = 0.3
MAG_BACK_S = 20.0
MAG_BACK_TURN = 0.5 * math.pi
NO_TIME = -1e18


def new_memory(gsf0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(work, hist_t, hist_x) of a filter that has not stepped yet; ``gsf0``: the GSF
    bank's packed state to continue from (the aligner's), else a fresh bank."""
    w = np.zeros(N_WORK)
    w[W_DT_IMU] = 0.01
    w[W_VEL_T] = NO_TIME
    w[W_VEL_BAD_SINCE] = -1.0
    w[W_YAW_DIS_SINCE] = -1.0
    w[W_MAG_DIS_SINCE] = -1.0
    w[W_LAST_YAW_RESET] = NO_TIME
    w[W_GSF_YAW_T] = NO_TIME
    w[W_MAG_T] = NO_TIME
    w[W_MAG_BACK_T] = NO_TIME
    w[W_MAG_BACK_SINCE] = -1.0
    w[W_MAG_RELEASE_T] = NO_TIME
    w[W_GSF:W_GSF + GSF_SIZE] = gsf_new(GSF_MODELS) if gsf0 is None else np.asarray(gsf0, dtype=np.float64)
    return w, np.zeros(HIST_LEN, dtype=np.int64), np.zeros((HIST_LEN, N_POSVEL))


@jit
def gsf_row(w: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """The GSF bank's yaw and 1-sigma [rad] for an output row (NaN before its first fix)."""
    yaw, sd, _ = gsf_output(w[W_GSF:W_GSF + GSF_SIZE], p[P_GSF_CFG:P_GSF_CFG + GSF_N_CFG])
    if not math.isfinite(sd):
        return math.nan, math.nan
    return yaw, sd


@jit
def replace_variance(P: np.ndarray, e: int, var: float) -> None:
    """Reset Jacobian of one error state set anew: its row and column of P are zeroed
    and its variance is ``var``."""
    for j in range(N_ERROR):
        P[e, j] = 0.0
        P[j, e] = 0.0
    P[e, e] = var


#: roll and pitch variance after a yaw reset, at least [rad^2] (the levelling sigma, 2.9 deg)
YAW_RESET_TILT_VAR = 0.05**2
#: still samples the GSF bank must have averaged into its gyro bias for a reset to take
#: that bias with ``gsf.reset_gyro_bias_sigma`` (about 5 s at the bank's 50 Hz)
RESET_REST_SAMPLES = 250.0


@jit
def reset_yaw(x: np.ndarray, P: np.ndarray, yaw: float, var: float, bg: np.ndarray, bg_var: float,
              ba_var: float) -> float:
    """Set the yaw to ``yaw`` (variance ``var``), the gyro bias to ``bg`` (variance
    ``bg_var`` per axis) and the horizontal accelerometer bias (body x, y) to 0
    (variance ``ba_var``); returns the yaw change [rad].

    Reset Jacobian: the new yaw and biases do not depend on the old state, so ``J`` is
    the identity with those rows zeroed, and ``P <- J P J^T + diag(var, bg_var ...,
    ba_var ...)``: those variances are replaced and their cross-covariances zeroed.
    The biases are replaced because the ones learnt while the yaw was wrong turn the
    yaw away again (gyro: 2.5 deg/s on a simulated flight with a compass 90 deg off;
    accelerometer: the wrongly resolved accelerations). Roll and pitch keep their
    values; their variances are raised to at least ``YAW_RESET_TILT_VAR`` (a PSD
    increment). The velocity is not rotated here (the yaw watch then sets it to the
    GPS fix: :func:`reset_horizontal_velocity`)."""
    d = wrap(yaw - x[I_YAW])
    x[I_YAW] = wrap(x[I_YAW] + d)
    replace_variance(P, E_YAW, var)
    # the tilt was corrupted too while the yaw was wrong (accelerations resolved in the
    # wrong directions): its variance is widened, a PSD increment of the diagonal, so that
    # the next GPS velocities correct the tilt rather than turn the new yaw away again
    for e in (E_ROLL, E_PITCH):
        P[e, e] = max(P[e, e], YAW_RESET_TILT_VAR)
    # the horizontal accelerometer bias learnt under the wrong yaw absorbed the wrongly
    # resolved accelerations (fixed wing seed 3: 0.15 m/s^2 against 0.005): it restarts
    # at 0 with its initial variance ``ba_var``, the same reset Jacobian
    for e, i in ((E_BAX, I_BAX), (E_BAY, I_BAY)):
        x[i] = 0.0
        replace_variance(P, e, ba_var)
    for i in range(3):
        x[I_BG0 + i] = bg[i]
        replace_variance(P, E_BG0 + i, bg_var)
    return d


#: the disagreement detector also needs the GPS velocity to disagree with the filter: its
#: low-passed NIS per dof above this (a GSF that lags a fast spin, seen on DKLA at
#: 143-153 s, 17 deg off while claiming 2 deg, must not reset a yaw GPS agrees with)
DISAGREE_MIN_NIS = 1.0
#: horizontal position variance after a yaw reset, at least [m^2]
YAW_RESET_POS_VAR = 25.0


@jit
def reset_horizontal_velocity(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
    """Set north/east velocity to the GPS velocity ``z`` (variance ``R``), with the same
    reset Jacobian as :func:`reset_yaw` (rows zeroed, variance replaced). Done with a
    yaw reset, as EKF2 does: the velocity flown under a wrong yaw is off by metres per
    second, and the fixes the gate rejected meanwhile would otherwise return through
    the widened covariance and pull the new yaw away again."""
    for a in range(2):
        x[I_VN + a] = z[a]
        replace_variance(P, E_VN + a, R[a, a])
    # the horizontal position drifted under the wrong yaw too: its correlations with
    # the old yaw are meaningless, and its variance is widened so that the next fixes
    # move the position rather than the new yaw
    for a in range(2):
        replace_variance(P, E_N + a, max(P[E_N + a, E_N + a], YAW_RESET_POS_VAR))


@jit
def gsf_checked(w: np.ndarray, p: np.ndarray) -> tuple[float, float, bool]:
    """The filter's GSF bank: (yaw, 1-sigma, good), good when it is ready with a 1-sigma
    below ``P_YAW_RESET_SD``, the bank the yaw watch, the GSF heading and the
    magnetometer's release and way back all trust."""
    yaw, sd, ready = gsf_output(w[W_GSF:W_GSF + GSF_SIZE], p[P_GSF_CFG:P_GSF_CFG + GSF_N_CFG])
    return yaw, sd, bool(ready and sd < p[P_YAW_RESET_SD])


@jit
def mag_far_angle(sd: float, P: np.ndarray, p: np.ndarray) -> float:
    """How far the GSF's yaw (1-sigma ``sd``) and the filter's may differ before the
    magnetometer detectors count them as disagreeing: ``MAG_FAR_K`` combined 1-sigmas, at
    least ``MAG_FAR_MIN`` and at most ``P_YAW_RESET_ANGLE``."""
    return min(p[P_YAW_RESET_ANGLE], max(MAG_FAR_MIN, MAG_FAR_K * math.sqrt(sd * sd + P[E_YAW, E_YAW])))


#: below this horizontal speed [m/s] (a hover: GPS velocity says nothing of yaw) a GSF
#: heading update may not leave the yaw variance below its value before the update or
#: (GSF_HOVER_SD_FRACTION * the bank's 1-sigma)^2, whichever is smaller
GSF_HOVER_SPEED = 3.0
GSF_HOVER_SD_FRACTION = 0.75


@jit
def gsf_heading(x: np.ndarray, P: np.ndarray, aux: np.ndarray, w: np.ndarray, p: np.ndarray, t_s: float) -> bool:
    """While no magnetometer is fused (none in the last 5 s, or off after a reset), fuse
    the GSF yaw as a heading measurement at most every ``P_GSF_YAW_PERIOD`` seconds,
    with ``R = (P_GSF_YAW_SCALE * σ_GSF)^2`` (inflated: the bank's errors are correlated
    over many GPS fixes) and the magnetometer's chi-square gate; only a ready bank with
    a 1-sigma below ``P_YAW_RESET_SD``, and only while the filter's yaw 1-sigma is above
    ``P_GSF_YAW_FLOOR``. As ArduPilot EKF3's GSF yaw source, it keeps a vehicle flying
    straight from drifting on its gyro-z bias; the floor keeps the bank's slowly varying
    error (up to 1.5 deg per flight) out of a yaw the GPS velocity already determines
    better. True when fused.

    **In a hover** (horizontal speed below ``GSF_HOVER_SPEED``) nothing but the bank
    tells the filter its yaw, and the bank's own yaw drifts there with the same gyro:
    fused every second, the same error would make the filter surer than the bank. So
    there the update moves the yaw as usual, but its variance stays at least
    min(before the update, (``GSF_HOVER_SD_FRACTION`` * σ_GSF)^2). ERLE copter 218
    without its compass (a hover with a gyro-z bias the filter cannot see): 9.73 ->
    9.03 deg RMS from ATT, 77.7 -> 96.2 % of rows within 3 sigma (the sigma was pinned
    at the 4-deg floor while the yaw drifted 8-17 deg off); ALD_0036 without compass
    1.32 -> 0.97 deg. With 0.6 instead of 0.75: 9.28 deg and 87.4 %. Simulated flights
    fuse the bank at speed and are unchanged. At any speed (the rule without the speed
    test, 0.6), fixed wing seed 0's first turn entry went 4.88 -> 5.02 deg."""
    if p[P_GSF_YAW_PERIOD] <= 0.0 or t_s - w[W_GSF_YAW_T] < p[P_GSF_YAW_PERIOD] - 1e-9:
        return False
    if w[W_MAG_OFF] == 0.0 and t_s - aux[A_LAST_MAG] < 5.0:
        return False
    yaw, sd, good = gsf_checked(w, p)
    if not good:
        return False
    if P[E_YAW, E_YAW] < p[P_GSF_YAW_FLOOR] * p[P_GSF_YAW_FLOOR]:
        return False  # the filter knows its yaw better than the floor: not needed
    w[W_GSF_YAW_T] = t_s
    d = wrap(yaw - x[I_YAW])
    H = np.zeros((1, N_ERROR))
    H[0, E_YAW] = 1.0
    R = np.zeros((1, 1))
    R[0, 0] = (p[P_GSF_YAW_SCALE] * sd) ** 2
    y = np.zeros(1)
    y[0] = d
    before = P[E_YAW, E_YAW]
    _, acc, _, _ = kalman_update(x, P, y, H, R, p[P_GATE_GSF_YAW])
    if acc and math.hypot(x[I_VN], x[I_VE]) < GSF_HOVER_SPEED:
        least = min(before, (GSF_HOVER_SD_FRACTION * sd) ** 2)
        if P[E_YAW, E_YAW] < least:
            P[E_YAW, E_YAW] = least  # a larger diagonal: P stays positive definite
    return acc


@jit
def gsf_gyro_bias(g: np.ndarray) -> np.ndarray:
    """Weighted mean gyro bias of the GSF bank's models [rad/s, body]."""
    out = np.zeros(3)
    for k in range(int(g[0])):
        o = GSF_H_SIZE + k * GSF_M_SIZE
        for i in range(3):
            out[i] += g[o + GSF_M_W] * g[o + GSF_M_BG + i]
    return out


@jit
def low_pass_gain(t_last: float, t_s: float, tau: float) -> float:
    """Gain of a first-order low-pass over ``tau`` for a sample at ``t_s`` after one at
    ``t_last`` (1 for the first sample, ``t_last`` = NO_TIME)."""
    return 1.0 if t_last <= NO_TIME else min(max(t_s - t_last, 0.0) / tau, 1.0)


@jit
def low_pass_nis(w: np.ndarray, i_val: int, i_t: int, t_s: float, v: float) -> None:
    """First-order low-pass of an NIS in ``w[i_val]`` over ``VEL_NIS_TAU_S``, the time of
    its last sample in ``w[i_t]`` (the first sample is taken as it is)."""
    c = low_pass_gain(w[i_t], t_s, VEL_NIS_TAU_S)
    w[i_t] = t_s
    w[i_val] += c * (v - w[i_val])


@jit
def track_since(w: np.ndarray, i: int, on: bool, t_s: float) -> None:
    """``w[i]``: since when the condition ``on`` has held [s] (-1 while it does not)."""
    if not on:
        w[i] = -1.0
    elif w[i] < 0.0:
        w[i] = t_s


@jit
def held_for(w: np.ndarray, i: int, t_s: float, duration: float) -> bool:
    """The condition tracked in ``w[i]`` (:func:`track_since`) has held ``duration`` [s]."""
    return w[i] >= 0.0 and t_s - w[i] >= duration


@jit
def mag_watch(w: np.ndarray, t_s: float, nis_dof: float) -> None:
    """Low-pass the 3-axis magnetometer's NIS per dof (accepted or not) for the yaw
    watch's third and fourth detectors: over ~1 s, and its usual level (down over
    ``MAG_BASE_DOWN_S``, up over ``MAG_BASE_UP_S``)."""
    v = nis_dof if math.isfinite(nis_dof) else 0.0
    tau = MAG_BASE_DOWN_S if v < w[W_MAG_NIS_BASE] else MAG_BASE_UP_S
    w[W_MAG_NIS_BASE] += low_pass_gain(w[W_MAG_T], t_s, tau) * (v - w[W_MAG_NIS_BASE])
    low_pass_nis(w, W_MAG_NIS, W_MAG_T, t_s, v)


#: the release of the magnetometer states at a step no GSF can check (:func:`mag_release`):
#: the low-passed 3-axis NIS per dof at least MAG_RELEASE_NIS and MAG_RELEASE_RATIO times
#: its usual level, the sample at least MAG_RELEASE_GAUSS off its prediction, at most
#: once every MAG_RELEASE_SPACING_S
MAG_RELEASE_NIS = 0.5
MAG_RELEASE_RATIO = 3.0
MAG_RELEASE_GAUSS = 0.06
MAG_RELEASE_SPACING_S = 30.0


@jit
def mag_release(P: np.ndarray, x: np.ndarray, w: np.ndarray, p: np.ndarray, t_s: float, y: np.ndarray) -> bool:
    """After a 3-axis update: a step in the magnetometer's innovations that no ready GSF
    can check (on the ground, in a vertical climb, before the first manoeuvre) means the
    field and bias the filter learnt before it no longer hold (a disturbance that ended,
    or one that began). The body bias and the horizontal earth field get their prior
    variances back (``mag.bias_sigma_frac`` of the field, ``mag.earth_sigma``), their
    cross-covariances zeroed, so that the filter learns them again instead of turning
    the yaw to fit what it learnt. Off with the emergency yaw reset (``gsf.reset``,
    which the data's profile turns off below 20 Hz: there, on PHX at 0.9 Hz, a release
    turned roll and yaw 3 deg further from the autopilot's). ``y``: the update's
    innovation (3). True when released."""
    if p[P_YAW_RESET] == 0.0 or w[W_MAG_OFF] != 0.0:
        return False
    if w[W_MAG_NIS] < MAG_RELEASE_NIS or w[W_MAG_NIS] < MAG_RELEASE_RATIO * w[W_MAG_NIS_BASE]:
        return False
    if math.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2]) < MAG_RELEASE_GAUSS:
        return False
    if t_s - w[W_MAG_RELEASE_T] < MAG_RELEASE_SPACING_S:
        return False
    if gsf_checked(w, p)[2]:
        return False  # the yaw watch decides with the GSF
    w[W_MAG_RELEASE_T] = t_s
    f = max(math.sqrt(x[I_MF0] ** 2 + x[I_MF0 + 1] ** 2 + x[I_MF0 + 2] ** 2), MIN_PRIOR_FIELD)
    for i in range(3):
        replace_variance(P, E_MB0 + i, (p[P_MAG_BIAS_FRAC] * f) ** 2)
    for i in range(2):
        replace_variance(P, E_MF0 + i, p[P_MAG_EARTH_SIGMA] ** 2)
    return True


@jit
def mag_probation(x: np.ndarray, P: np.ndarray, aux: np.ndarray, w: np.ndarray, p: np.ndarray, t_s: float,
                  z_in: np.ndarray) -> bool:
    """A 3-axis sample while a reset has the magnetometer off: is it healthy again?

    The sample's NIS per dof against the current state, not fused
    (:func:`strapnav.ekf.aiding.mag.nis3_unfused`), low-passed; healthy while that is
    under ``MAG_BACK_RATIO`` times the usual level before the reset (at least
    ``MAG_BACK_FLOOR``) and a ready GSF (1-sigma below ``P_YAW_RESET_SD``) agrees with
    the filter's yaw to the yaw watch's magnetometer angle. Healthy for ``MAG_BACK_S``
    while the heading turned through ``MAG_BACK_TURN``: the magnetometer is fused again
    (True). A disturbance that passes (motor current in a fast pirouette, a vehicle
    parked beside the takeoff point) then costs a few seconds of it, not the rest of the
    flight; a compass that stays wrong stays off. PX4 EKF2 and ArduPilot EKF3 keep it
    off for the rest of the flight."""
    v = nis3_unfused(x, P, aux, z_in, t_s, p)
    if not math.isfinite(v):
        return False  # on the ground or the field off the model: no evidence either way
    low_pass_nis(w, W_MAG_BACK_NIS, W_MAG_BACK_T, t_s, v)
    yaw, sd, good = gsf_checked(w, p)
    agree = good and abs(wrap(yaw - x[I_YAW])) <= mag_far_angle(sd, P, p)
    # (the usual level stays what it was at the reset: mag_watch runs only on fused samples)
    if not (agree and w[W_MAG_BACK_NIS] < max(MAG_BACK_RATIO * w[W_MAG_NIS_BASE], MAG_BACK_FLOOR)):
        w[W_MAG_BACK_SINCE] = -1.0
        return False
    if w[W_MAG_BACK_SINCE] < 0.0:
        w[W_MAG_BACK_SINCE] = t_s
        w[W_MAG_BACK_TURN] = 0.0
    else:
        w[W_MAG_BACK_TURN] += abs(wrap(x[I_YAW] - w[W_MAG_BACK_YAW]))
    w[W_MAG_BACK_YAW] = x[I_YAW]
    if t_s - w[W_MAG_BACK_SINCE] < MAG_BACK_S or w[W_MAG_BACK_TURN] < MAG_BACK_TURN:
        return False
    w[W_MAG_OFF] = 0.0
    w[W_MAG_NIS] = w[W_MAG_BACK_NIS]  # the detectors start from what it reads now
    w[W_MAG_T] = t_s
    w[W_MAG_DIS_SINCE] = -1.0
    w[W_MAG_BACK_SINCE] = -1.0
    return True


@jit
def yaw_watch(x: np.ndarray, P: np.ndarray, aux: np.ndarray, w: np.ndarray, p: np.ndarray, t_s: float,
              nis_dof: float, accepted: bool, z: np.ndarray, R: np.ndarray) -> bool:
    """After a GPS velocity: detect a wrong yaw and reset it from the GSF; True on a reset.

    Four detectors:

    1. the filter's GPS-velocity NIS per dof, low-passed (``VEL_NIS_TAU_S``; a rejected
       fix counts as twice the threshold), stays above ``P_YAW_RESET_NIS`` for
       ``P_YAW_RESET_AFTER`` seconds, with the GSF over ``VEL_FAIL_ANGLE`` away;
    2. the GSF and the filter's yaw disagree by more than ``P_YAW_RESET_ANGLE`` for
       ``P_YAW_RESET_DISAGREE`` seconds while the GPS velocity disagrees with the
       filter too (NIS per dof over ``DISAGREE_MIN_NIS``): the GPS velocity has pulled
       the filter only part of the way from a wrong compass, or a gyro bias learnt
       while the yaw was wrong turns it away again;
    3. the GSF and the filter disagree for ``MAG_DISAGREE_S`` while the 3-axis
       magnetometer's own low-passed NIS per dof is over ``MAG_BAD_NIS``: a heading
       step in flight, which 3-axis fusion would otherwise absorb within seconds.
       "Disagree" here is ``MAG_FAR_K`` combined 1-sigmas (GSF and filter), at least
       ``MAG_FAR_MIN`` and at most ``P_YAW_RESET_ANGLE``: 3-axis fusion absorbs part of
       a compass error, so the yaw may never be a full reset angle off.
    4. a step in the magnetometer's innovations (``MAG_STEP_NIS``, ``MAG_STEP_RATIO``):
       a compass that turns in straight flight looks to 3-axis fusion like a new body
       bias, which it absorbs while the yaw is still only a few degrees off, so the GSF
       cannot disagree yet; the step itself is the evidence.

    Detectors 1-3, with the GSF ready, its 1-sigma below ``P_YAW_RESET_SD`` and its yaw
    at least detector 3's angle from the filter's (1: ``VEL_FAIL_ANGLE``), and detector 4 with the GSF ready and
    its 1-sigma below ``P_YAW_RESET_SD`` (at any angle), reset the yaw (:func:`reset_yaw`,
    variance from the GSF, the gyro bias from the bank's) and the horizontal velocity
    (:func:`reset_horizontal_velocity`). The magnetometer, which the reset has shown
    to be wrong, is not fused after it until :func:`mag_probation` finds it right again."""
    thr = p[P_YAW_RESET_NIS]
    v = nis_dof if math.isfinite(nis_dof) else 0.0
    if not accepted:
        v = max(v, 2.0 * thr)
    low_pass_nis(w, W_VEL_NIS, W_VEL_T, t_s, v)
    track_since(w, W_VEL_BAD_SINCE, w[W_VEL_NIS] > thr, t_s)
    yaw, sd, good = gsf_checked(w, p)
    d = wrap(yaw - x[I_YAW])
    far = good and abs(d) > p[P_YAW_RESET_ANGLE]
    if good:
        aux[A_YAW_CONFIRMED] = 0.0 if far else 1.0
    track_since(w, W_YAW_DIS_SINCE, far, t_s)
    # detector 3's angle (at most the reset angle, so ``far`` implies ``far_mag``)
    far_mag = good and abs(d) > mag_far_angle(sd, P, p)
    track_since(w, W_MAG_DIS_SINCE, far_mag, t_s)
    # 4. a step in the magnetometer's innovations, whatever the GSF says
    mag_on = t_s - w[W_MAG_T] < 1.0
    mag_step = (p[P_MAG_STEP_RESET] != 0.0 and good and mag_on and w[W_MAG_NIS] > MAG_STEP_NIS
                and w[W_MAG_NIS] > MAG_STEP_RATIO * w[W_MAG_NIS_BASE])
    if p[P_YAW_RESET] == 0.0 or not (far_mag or mag_step):
        return False
    vel_bad = abs(d) > VEL_FAIL_ANGLE and held_for(w, W_VEL_BAD_SINCE, t_s, p[P_YAW_RESET_AFTER])  # (GSF good)
    dis = held_for(w, W_YAW_DIS_SINCE, t_s, p[P_YAW_RESET_DISAGREE]) and w[W_VEL_NIS] > DISAGREE_MIN_NIS
    # 3. the magnetometer itself: its 3-axis innovations stay large (a heading step, a
    #    new interference) while the GSF disagrees with the filter's yaw
    mag_bad = mag_on and w[W_MAG_NIS] > MAG_BAD_NIS and held_for(w, W_MAG_DIS_SINCE, t_s, MAG_DISAGREE_S)
    if not (mag_step or vel_bad or dis or mag_bad):  # (1-3 count only with far_mag, checked above)
        return False
    if w[W_YAW_RESETS] >= p[P_YAW_RESET_MAX] or t_s - w[W_LAST_YAW_RESET] < p[P_YAW_RESET_SPACING]:
        return False
    g = w[W_GSF:W_GSF + GSF_SIZE]
    # the bank's gyro bias is a rest measurement when it averaged enough still samples
    bg_sigma = p[P_YAW_RESET_BG_SIGMA_REST] if g[GSF_H_NSTILL] >= RESET_REST_SAMPLES else p[P_YAW_RESET_BG_SIGMA]
    reset_yaw(x, P, yaw, sd * sd, gsf_gyro_bias(g), bg_sigma ** 2, p[P_YAW_RESET_BA_SIGMA] ** 2)
    reset_horizontal_velocity(x, P, z, R)
    w[W_YAW_RESETS] += 1.0
    w[W_LAST_YAW_RESET] = t_s
    w[W_MAG_OFF] = 1.0
    w[W_MAG_BACK_SINCE] = -1.0
    w[W_MAG_BACK_T] = NO_TIME
    w[W_VEL_BAD_SINCE] = -1.0
    w[W_YAW_DIS_SINCE] = -1.0
    w[W_MAG_DIS_SINCE] = -1.0
    w[W_VEL_NIS] = 0.0
    return True


@jit_inline
def lookback_us(p: np.ndarray) -> int:
    return int((p[P_GPS_DELAY] + LOOKBACK_MARGIN_S) * 1e6)


@jit_inline
def push_history(x: np.ndarray, w: np.ndarray, hist_t: np.ndarray, hist_x: np.ndarray, t_us: int) -> None:
    hl = hist_t.shape[0]
    i = int(w[W_HIST_I])
    hist_t[i] = t_us
    for c in range(N_POSVEL):
        hist_x[i, c] = x[c]
    w[W_HIST_I] = (i + 1) % hl
    if w[W_HIST_N] < hl:
        w[W_HIST_N] += 1


@jit_inline
def history_state(x: np.ndarray, t_valid: int, w: np.ndarray, hist_t: np.ndarray, hist_x: np.ndarray) -> np.ndarray:
    """Copy of ``x`` with position/velocity at ``t_valid`` from the state history."""
    out = x.copy()
    hl = hist_t.shape[0]
    hist_i, hist_n = int(w[W_HIST_I]), int(w[W_HIST_N])
    newest = (hist_i - 1) % hl
    if hist_n == 0 or t_valid >= hist_t[newest]:
        return out
    for j in range(1, hist_n):
        i1 = (hist_i - j) % hl
        i0 = (hist_i - j - 1) % hl
        if hist_t[i0] <= t_valid:
            span = hist_t[i1] - hist_t[i0]
            a = 0.0 if span <= 0 else (t_valid - hist_t[i0]) / span
            for c in range(N_POSVEL):
                out[c] = hist_x[i0, c] + a * (hist_x[i1, c] - hist_x[i0, c])
            return out
    oldest = (hist_i - hist_n) % hl
    for c in range(N_POSVEL):
        out[c] = hist_x[oldest, c]
    return out


@jit_inline
def shift_history(x: np.ndarray, x_before: np.ndarray, w: np.ndarray, hist_t: np.ndarray,
                  hist_x: np.ndarray, t_min: int) -> None:
    """Apply an update's position/velocity correction to the recent history (back to
    ``t_min``), so later delayed measurements are predicted from corrected states."""
    hl = hist_t.shape[0]
    hist_i, hist_n = int(w[W_HIST_I]), int(w[W_HIST_N])
    for j in range(hist_n):
        ii = (hist_i - 1 - j) % hl
        if hist_t[ii] < t_min:
            break
        for c in range(N_POSVEL):
            hist_x[ii, c] += x[c] - x_before[c]


@jit_inline
def flush(x: np.ndarray, P: np.ndarray, w: np.ndarray, p: np.ndarray, smooth: bool, phi_acc: np.ndarray) -> None:
    """Propagate the covariance over the interval accumulated since the last flush (and,
    when smoothing, chain the transition into ``phi_acc``)."""
    cov = w[W_COV_ACC]
    if cov <= 0.0:
        return
    g = w[W_GYRO:W_GYRO + 3]
    a = w[W_ACCEL:W_ACCEL + 3]
    if smooth:
        accumulate_transition(phi_acc, x, g, a, cov, p)
    propagate_covariance_inplace(P, x, g, a, cov, w[W_DT_IMU], p)
    w[W_COV_ACC] = 0.0


@jit
def imu_step(x: np.ndarray, P: np.ndarray, aux: np.ndarray, w: np.ndarray, hist_t: np.ndarray,
             hist_x: np.ndarray, t_us: int, dt: float, gyro: np.ndarray, accel: np.ndarray,
             p: np.ndarray, smooth: bool, phi_acc: np.ndarray) -> None:
    """One IMU interval of length ``dt`` ending at ``t_us`` with mean rate ``gyro`` and
    mean specific force ``accel``."""
    b = cov_bin(t_us, p)
    if dt > 0.0:
        propagate(x, gyro, accel, dt, p)
        w[W_COV_ACC] += dt
        w[W_DT_IMU] = dt
        for i in range(3):
            w[W_GYRO + i] = gyro[i]
            w[W_ACCEL + i] = accel[i]
        if aux[A_MOVED] == 0.0 and x[I_VN] ** 2 + x[I_VE] ** 2 + x[I_VD] ** 2 > p[P_TAKEOFF_SPEED] ** 2:
            takeoff(P, aux, p)
        if violent(gyro, accel, p):
            # beyond what the model covers (an impact, a tumble, a clipping sensor): the
            # interval's specific force and rate may be wrong by their whole size, and
            # the covariance says so at once
            flush(x, P, w, p, smooth, phi_acc)
            a2 = (accel[0] ** 2 + accel[1] ** 2 + accel[2] ** 2) * dt * dt
            g2 = (gyro[0] ** 2 + gyro[1] ** 2 + gyro[2] ** 2) * dt * dt
            for i in range(3):
                P[E_VEL0 + i, E_VEL0 + i] += a2
                P[E_ATT0 + i, E_ATT0 + i] += g2
            w[W_FLAGS] = int(w[W_FLAGS]) | FLAG_VIOLENT
            aux[A_LAST_VIOLENT] = t_us * 1e-6
            aux[A_MOVED] = 0.0  # after a crash the vehicle may rest again
            if p[P_GSF_USE] != 0.0:
                # the bank's attitudes went through the same samples, and it has no
                # tilt covariance to widen: it aligns again from scratch (after DKLA's
                # crash at 239 s the bank claimed 2 deg at rest while up to 160 deg off)
                gsf_reset_settle(w[W_GSF:W_GSF + GSF_SIZE])
        elif b != w[W_COV_BIN]:  # the first sample of a covariance bin
            flush(x, P, w, p, smooth, phi_acc)
        if p[P_GSF_USE] != 0.0:
            if p[P_GSF_MIN_DT] > 0.0:
                if gsf_accumulate(w, W_GSF, dt, gyro, accel) >= p[P_GSF_MIN_DT]:
                    gsf_flush(w[W_GSF:W_GSF + GSF_SIZE], p[P_GSF_CFG:P_GSF_CFG + GSF_N_CFG])
            else:
                gsf_step(w[W_GSF:W_GSF + GSF_SIZE], p[P_GSF_CFG:P_GSF_CFG + GSF_N_CFG], dt, gyro, accel,
                         p[P_GSF_MIN_DT])
    w[W_COV_EPOCH] = 1.0 if dt > 0.0 and b != w[W_COV_BIN] else 0.0
    w[W_COV_BIN] = b
    push_history(x, w, hist_t, hist_x, t_us)


@jit_inline
def cov_bin(t_us: int, p: np.ndarray) -> float:
    """The covariance epoch bin of a step: ``floor(t_us / period)`` on the boot clock,
    the period being 1/``covariance_rate_hz`` (the rule of the output epochs,
    :func:`strapnav.pipeline.epochs.output_mask`, so at output rates that divide it
    every output row is a covariance epoch)."""
    return math.floor(t_us / (p[P_COV_PERIOD] * 1e6))


@jit
def takeoff(P: np.ndarray, aux: np.ndarray, p: np.ndarray) -> None:
    """The first motion (speed over ``mag.takeoff_speed``): no zero-rate updates from here
    on (``aux[A_MOVED]``, :mod:`strapnav.ekf.aiding.zaru`), and, when they had measured
    the gyro bias (``aux[A_ZARU_FUSED]``), its variance grows by
    ``imu.gyro_bias_takeoff_sigma`` squared per axis: the bias in flight is not the one
    at rest (vibration, temperature). A filter that starts in motion (no magnetometer:
    the EKF-GSF's yaw at the first manoeuvre) keeps the aligner's rest bias and sigma,
    which the no-magnetometer fixed wing needs (seed 0's yaw 5.5 deg off in its straight
    climb-out with the wider sigma). On the shared copter logs the gyro-z bias
    at rest and the one the filter learns in flight differ by 1-2 mrad/s (DKLA -0.3 and
    1.0, ALD_0036 3.3 and 2.3, ERLE copter 0.0 and 2.0), while 10-60 rest windows had
    measured it to 0.2-0.4 mrad/s."""
    aux[A_MOVED] = 1.0
    if aux[A_ZARU_FUSED] == 0.0:
        return
    aux[A_ZARU_FUSED] = 0.0
    q = p[P_GYRO_BIAS_TAKEOFF] ** 2
    for i in range(3):
        P[E_BG0 + i, E_BG0 + i] += q


@jit_inline
def violent(gyro: np.ndarray, accel: np.ndarray, p: np.ndarray) -> bool:
    """|body rate| or |specific force| beyond ``imu.violent_gyro`` / ``imu.violent_accel``
    (:func:`~strapnav.ekf.model.beyond_imu_model` with the packed thresholds)."""
    return beyond_imu_model(gyro, accel, p[P_VIOLENT_GYRO], p[P_VIOLENT_ACCEL])


@jit
def fuse(
    x: np.ndarray, P: np.ndarray, aux: np.ndarray, w: np.ndarray, hist_t: np.ndarray, hist_x: np.ndarray,
    t_us: int, kind: int, t_valid: int, z_in: np.ndarray, r_in: np.ndarray, dim: int,
    p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray, smooth: bool, phi_acc: np.ndarray,
) -> tuple[bool, bool, float, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fuse one measurement event at the current step (time ``t_us``).

    Returns (used, accepted, NIS, m, z, z_pred, H, R, S) -- the innovation record, with
    ``used`` False when the source's rate limit or switch skipped the event. The arrays
    are M_MAX-sized of which the first ``m`` rows count.
    """
    t_s = t_us * 1e-6
    S3 = np.zeros((M_MAX, M_MAX))
    due = aiding.due(kind, t_s, aux, p)
    off = (kind == K_MAG or kind == K_MAG3) and w[W_MAG_OFF] != 0.0
    if due and off:
        # a reset switched the magnetometer off: the sample is spent (its rate-limit clock
        # ticks as the kernel's pre-pass counts it, so both engines take the same sample
        # when it comes back), and a 3-axis one tells whether it is healthy again
        aiding.mark(kind, t_s, aux)
        if kind == K_MAG3:
            mag_probation(x, P, aux, w, p, t_s, z_in)
    if not due or off:
        return False, False, np.nan, 0, np.zeros(M_MAX), np.zeros(M_MAX), np.zeros((M_MAX, N_ERROR)), S3, S3
    flush(x, P, w, p, smooth, phi_acc)
    x_eval = history_state(x, t_valid, w, hist_t, hist_x)
    use, z, zp, H, R, gate, m = aiding.measure(kind, x, P, x_eval, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    if not use:
        return False, False, np.nan, 0, z, zp, H, R, S3
    y = aiding.residual(kind, z, zp, m)
    x_before = x[:N_POSVEL].copy()
    nis, acc, S, _ = kalman_update(x, P, y, np.ascontiguousarray(H[:m]), np.ascontiguousarray(R[:m, :m]), gate,
                                   aiding.holds_tilt(kind, aux), aiding.holds_yaw(kind, P))
    reset = aiding.after(kind, acc, x, P, z, z_in, r_in, dim, t_s, aux, p, ref_e, c_ref)
    f = int(w[W_FLAGS])
    moved = False
    if reset:
        f |= FLAG_RESET
    if acc and kind == K_MAG:
        f |= FLAG_MAG_USED
    elif acc and kind == K_MAG3:
        f |= FLAG_MAG_USED | FLAG_MAG_3D
    if aux[A_INFLATED] != 0.0:
        f |= FLAG_GPS_INFLATED
        aux[A_INFLATED] = 0.0
    if kind == K_MAG3:
        mag_watch(w, t_s, nis / m)
        mag_release(P, x, w, p, t_s, y)
    if kind == K_GPS_VEL and p[P_GSF_USE] != 0.0 and m >= 2:
        # the bank's velocity states are at the current step, the fix is GPS-delay old:
        # carried to now by the filter's own velocity change since its time of validity
        # (x_eval, from the history). Fused as it is, a fix in a turn reads as a heading
        # error of the turn rate times the delay (DKLA's 50 deg/s pirouette, 200 ms: the
        # bank 10 deg behind the filter)
        zn, ze, t_gsf = z[0], z[1], t_valid * 1e-6
        if p[P_GPS_DELAY] > 0.0:
            zn += x_before[I_VN] - x_eval[I_VN]
            ze += x_before[I_VE] - x_eval[I_VE]
            t_gsf = t_s
        gsf_fuse_velocity(w[W_GSF:W_GSF + GSF_SIZE], p[P_GSF_CFG:P_GSF_CFG + GSF_N_CFG], t_gsf, zn, ze, R[0, 0])
        if yaw_watch(x, P, aux, w, p, t_s, nis / m, acc, z, R):
            f |= FLAG_YAW_RESET
        elif gsf_heading(x, P, aux, w, p, t_s):
            moved = True  # shift the history by what this update moved too
    w[W_FLAGS] = f
    if acc or reset or moved:
        back = lookback_us(p) + int(HISTORY_SHIFT_STEPS * 1e6 * w[W_DT_IMU])
        shift_history(x, x_before, w, hist_t, hist_x, t_us - back)
    for a in range(m):
        for b in range(m):
            S3[a, b] = S[a, b]
    return True, acc, nis, m, z, zp, H, R, S3


@jit_inline
def gap_too_long(dt: float, p: np.ndarray) -> bool:
    """An IMU interval the filter must not predict across (the pipeline re-initialises
    after it); sparse-mode logs are all gaps and never trigger it."""
    return p[P_SPARSE] == 0.0 and dt > p[P_MAX_GAP]


@jit_inline
def diverged(x: np.ndarray, P: np.ndarray, aux: np.ndarray) -> bool:
    """The solution has left what the aiding can rescue: a non-finite state, a position
    1-sigma over 1 km or velocity 1-sigma over 100 m/s, a roll or pitch 1-sigma over
    0.6 rad, a speed over 150 m/s, or a second GPS reset. The pipeline then re-initialises from a fresh alignment."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return True
    ps, vs = DIVERGED_POS_SIGMA**2, DIVERGED_VEL_SIGMA**2
    if not (P[E_N, E_N] < ps and P[E_N + 1, E_N + 1] < ps and P[E_VN, E_VN] < vs and P[E_VE, E_VE] < vs):
        return True
    ts = DIVERGED_TILT_SIGMA**2
    if not (P[E_ROLL, E_ROLL] < ts and P[E_PITCH, E_PITCH] < ts):
        return True
    if x[I_VN] * x[I_VN] + x[I_VE] * x[I_VE] + x[I_VD] * x[I_VD] > DIVERGED_SPEED**2:
        return True
    return aux[A_RESETS] >= DIVERGED_RESETS


@jit_inline
def state_flags(x: np.ndarray, aux: np.ndarray, t_s: float) -> int:
    f = 0
    if t_s - aux[A_LAST_POS_OK] > COAST_AFTER_S:
        f |= FLAG_GPS_COAST
    if abs(math.cos(x[I_PITCH])) < SIN_1DEG:
        f |= FLAG_GIMBAL
    return f


@jit_inline
def epoch_diverged(x: np.ndarray, P: np.ndarray, aux: np.ndarray, w: np.ndarray) -> bool:
    """At a covariance epoch (the first step of a bin, after its measurements):
    :func:`diverged`. The test runs there, and not only at output rows, so that a
    re-initialisation comes at the same step whatever the output rate."""
    return w[W_COV_EPOCH] != 0.0 and diverged(x, P, aux)


@jit_inline
def output_row(x: np.ndarray, P: np.ndarray, aux: np.ndarray, w: np.ndarray, t_us: int,
               p: np.ndarray, sd: np.ndarray) -> tuple[bool, int]:
    """An output epoch: (diverged, flags); writes the 1-sigma of every error state into
    ``sd``. A diverged filter writes nothing (the pipeline re-initialises).

    ``P`` is left as it is: a row between two covariance epochs (an output rate that
    does not divide ``covariance_rate_hz``) takes its 1-sigma from a copy propagated
    over the interval pending since the last one. At a covariance epoch the caller has
    already run :func:`epoch_diverged` on this very state, so the test is not repeated."""
    Pr = P
    cov = w[W_COV_ACC]
    if cov > 0.0:
        Pr = P.copy()
        propagate_covariance_inplace(Pr, x, w[W_GYRO:W_GYRO + 3], w[W_ACCEL:W_ACCEL + 3], cov, w[W_DT_IMU], p)
    if w[W_COV_EPOCH] == 0.0 and diverged(x, Pr, aux):
        return True, 0
    for i in range(N_ERROR):
        sd[i] = math.sqrt(max(Pr[i, i], 0.0))
    f = state_flags(x, aux, t_us * 1e-6) | int(w[W_FLAGS])
    w[W_FLAGS] = 0.0
    return False, f


# sizes the callers allocate with
__all__ = ["HIST_LEN", "N_AUX", "N_ERROR", "N_NOMINAL", "new_memory", "imu_step", "flush", "fuse",
           "output_row", "diverged", "epoch_diverged", "kalman_update", "history_state", "shift_history", "lookback_us"]
