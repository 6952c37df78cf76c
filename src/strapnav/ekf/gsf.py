"""EKF-GSF yaw estimator: yaw and its σ from IMU + GPS velocity, with no magnetometer.

A Gaussian-sum filter over ``N`` (default 5) yaw hypotheses. Each model ``k`` is

* an AHRS, a complementary filter on gyro + accelerometer giving the model's own
  attitude ``R_k`` (body -> NED), with a gyro-bias integrator. The specific force,
  rotated to NED with ``R_k`` and low-passed there, is compared with the expected
  ``a_GPS - g``, where ``a_GPS`` is the horizontal acceleration from successive GPS
  velocities (low-passed alike): this removes the manoeuvre acceleration, which
  otherwise tilts the AHRS in every sustained turn or acceleration (multirotor
  thrust tilt, fixed-wing centripetal acceleration); low-passing in NED rather than
  body axes keeps the filter lag from turning with the body in a roll-in. While
  the GPS speed says the vehicle stands still (or hovers) and the gyro reads below
  3 deg/s, the gyro bias is the running mean of the gyro. Tilt never comes from a magnetometer.
* a 3-state EKF ``x = [v_N, v_E, yaw]``: prediction ``v += (R_k Δv_b)_NE`` (the
  accelerometer's velocity increment rotated by the model's attitude), yaw from
  ``R_k``; update with GPS north/east velocity (``H = [I_2 0]``). The yaw correction
  is written back into ``R_k`` as a rotation about the down axis.

The models start at yaws ``-π + (k + 1/2) 2π/N`` with equal weights. After each
velocity fusion the weights are updated as ``w_k ∝ w_k N(ν_k; 0, S_k)`` (innovation
``ν_k``, its covariance ``S_k``), floored and normalised. The output yaw is the
circular weighted mean ``atan2(Σ w_k sin ψ_k, Σ w_k cos ψ_k)`` and its variance
``Σ w_k (P_k,ψψ + wrap(ψ_k - ψ)²)`` (each model's own variance plus the spread).

Facts taken from PX4 EKF2's ``EKFGSF_yaw`` (src/modules/ekf2/EKF/yaw_estimator/,
PX4-Autopilot, BSD-3; P. Riseborough's design; our code is written independently):
5 models spread evenly over ±π with initial yaw σ of half the spacing; AHRS tilt gain
0.2 1/s, gyro-bias gain 0.04 and bias limit 0.05 rad/s (bias learnt only below
10 deg/s of rotation); accelerometer low-pass with 1/10 of the tilt time constant
(0.5 s); accelerometer-fusion gain ``gain·(1 - min(2 |(|a| - g)/g|, 1))²``; tilt
aligned from the accelerometer when ``|a|`` and its low-pass are within 0.9-1.1 g;
innovations clipped at 5 σ (NIS 25); weight floor 1e-5; the composite yaw and
variance formulas above. PX4 sets the process noise per step (2 m/s² and 0.1 rad/s
times the step length; at 100 Hz that is 0.2 m/s/√s and 0.01 rad/√s as densities);
here they are rate-independent densities, 0.3 m/s/√s and 0.02 rad/√s by default (the
yaw one doubled after real logs showed σ too small against the onboard yaw).

Differences from PX4: GPS-acceleration compensation of the AHRS, in NED (PX4
low-passes the body-frame accelerometer and compensates only the fixed-wing
centripetal acceleration, from airspeed); gyro-bias learning at rest; in a GPS gap
the AHRS holds tilt on the gyro and the velocity states restart from the first fix
after it; fusion starts at the first velocity after tilt alignment (at rest the
weights barely move, so σ stays large); log-domain weights; a rotation-vector
(Rodrigues) attitude update.

Interfaces (all step functions are ``@jit``; with ``STRAPNAV_NO_NUMBA=1`` the same
source runs as plain Python):

* ``s = gsf_new(n_models)``, ``cfg = gsf_config(...)``: the packed state (layout below)
  and the tuning array (``C_*`` indices).
* ``gsf_predict(s, cfg, dt, gyro, accel)``: one IMU increment (interval length [s],
  mean angular rate [rad/s], mean specific force [m/s²], body axes; the
  :func:`strapnav.ekf.events.imu_increments` convention).
  ``gsf_step(s, cfg, dt, gyro, accel, min_dt)`` accumulates increments and predicts
  once ``min_dt`` has gathered (a cheaper rate inside a filter loop); ``gsf_flush``.
* ``gsf_fuse_velocity(s, cfg, t_s, vn, ve, var) -> bool``: one GPS velocity (time of
  validity [s], NE velocity [m/s], variance per axis [m²/s²]).
* ``gsf_yaw(s) -> (yaw, sd)`` [rad] (NaN, inf before the first fusion);
  ``gsf_ready(s, cfg) -> bool``; ``gsf_output(s, cfg) -> (yaw, sd, ready)`` (one pass);
  ``gsf_reset(s)``.
* :class:`YawGsf` (streaming wrapper), :func:`run_gsf` (offline, compiled loop) and
  :func:`run_gsf_log` (from a :class:`~strapnav.sensors.SensorLog`).

Packed state ``s`` (float64, ``H_SIZE + N * M_SIZE``): header ``H_N`` model count,
``H_TILT_OK``, ``H_STARTED`` (0/1), ``H_NFUSE`` fusions so far, ``H_ACC`` (3)
low-passed specific force, ``H_GACC`` (2) low-passed GPS acceleration N/E,
``H_GVEL`` (2) and ``H_GT`` previous GPS velocity and its time [s] (``H_GT`` < -1e9:
none), ``H_STILL`` (0/1) and ``H_NSTILL`` (still samples averaged), ``H_TSINCE``
seconds predicted since the last GPS velocity, ``H_MOVED`` (0/1, the rest
calibration is over), ``H_PEND`` (7) increments pending in
:func:`gsf_step`, ``H_GSUM`` (3) and ``H_GCNT`` the gyro sum and the prediction count
since the last GPS velocity, ``H_SETTLE`` the seconds of rest the tilt alignment
still waits for (:func:`gsf_reset_settle`). Then per model ``k``, at ``off = H_SIZE + k * M_SIZE``: ``M_R`` (9,
row-major R body->NED), ``M_BG`` (3) gyro bias, ``M_X`` (3) = ``M_VN``, ``M_VE``,
``M_YAW`` (the yaw entry is refreshed from R at each fusion; the current yaw is
always ``atan2(R10, R00)``), ``M_P`` (9, row-major 3x3 covariance), ``M_W`` weight,
``M_INN`` (2) last innovation, ``M_NIS`` last normalised innovation squared,
``M_FN`` (3) low-passed NED specific force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ._jit import jit, jit_inline

G0 = 9.80665
TWO_PI = 2.0 * math.pi

# ---- packed-state layout ----------------------------------------------------------
H_N = 0
H_TILT_OK = 1
H_STARTED = 2
H_NFUSE = 3
H_ACC = 4  # 3
H_GACC = 7  # 2
H_GVEL = 9  # 2
H_GT = 11
H_STILL = 12  # 1 while the last GPS speed says the vehicle stands still
H_NSTILL = 13  # still IMU samples averaged into the gyro bias so far
H_TSINCE = 14  # seconds of IMU prediction since the last GPS velocity
H_MOVED = 15  # 1 once a GPS speed above C_MOVED_SPEED was seen (ends the rest calibration)
H_PEND = 16  # 7: IMU increments accumulated by gsf_step: sum dt, sum gyro dt (3), sum accel dt (3)
H_GSUM = 23  # 3: sum of gyro dt since the last GPS velocity (the rest test's interval mean)
H_GCNT = 26  # predictions since the last GPS velocity
H_SETTLE = 27  # seconds of rest still needed before the tilt alignment (gsf_reset_settle)
H_SIZE = 28
M_R = 0  # 9
M_BG = 9  # 3
M_X = 12  # 3: v_N, v_E, yaw
M_VN = 12
M_VE = 13
M_YAW = 14
M_P = 15  # 9
M_W = 24
M_INN = 25  # 2
M_NIS = 27
M_FN = 28  # 3: low-passed specific force in NED through this model's attitude
M_SIZE = 32
NO_TIME = -1e18
#: after gsf_reset_settle, the tilt alignment waits until the body rate has stayed
#: below SETTLE_RATE [rad/s] (and the specific force within 10 % of g) for SETTLE_S [s]
SETTLE_RATE = 0.35
SETTLE_S = 2.0

# ---- tuning array -----------------------------------------------------------------
C_TILT_GAIN = 0  # AHRS tilt-correction gain [1/s]
C_BIAS_GAIN = 1  # gyro-bias integrator gain [1/s]
C_BIAS_LIMIT = 2  # |gyro bias| limit per axis [rad/s]
C_SPIN_LIMIT = 3  # no bias learning above this rotation rate [rad/s]
C_ACC_TAU = 4  # accelerometer low-pass time constant [s]
C_GACC_TAU = 5  # GPS-acceleration low-pass time constant [s]
C_GPS_COMP = 6  # 1: subtract the GPS acceleration in the AHRS (0: PX4-like, none)
C_VEL_NOISE = 7  # horizontal velocity process noise density [m/s/sqrt(s)]
C_YAW_NOISE = 8  # yaw process noise density [rad/sqrt(s)]
C_VEL_MIN_SD = 9  # floor on the GPS velocity σ [m/s]
C_GATE = 10  # innovation clip [σ] (the NIS is clipped at its square)
C_W_MIN = 11  # weight floor
C_READY_SD = 12  # gsf_ready: yaw σ below this [rad] ...
C_READY_R = 13  # ... and the weights' mean resultant length at least this
C_READY_NFUSE = 14  # ... after at least this many fusions
C_GACC_MAX_DT = 15  # GPS fixes further apart than this [s] reset the GPS acceleration
C_STILL_SPEED = 16  # GPS horizontal speed below which the vehicle may be at rest [m/s]
C_STILL_RATE = 17  # ... and |gyro| below this [rad/s]: the gyro reading is its bias
C_STILL_TAU = 18  # at rest the gyro bias is a running mean, then a low-pass of this [s]
C_GAP = 19  # after a GPS gap longer than this [s] the velocity states restart from the fix
C_MOVED_SPEED = 20  # the rest calibration ends at the first GPS speed above this [m/s] (inf: never)
N_CFG = 24


def gsf_config(
    *,
    tilt_gain: float = 0.2,
    bias_gain: float = 0.04,
    bias_limit: float = 0.05,
    spin_limit_dps: float = 10.0,
    acc_tau_s: float = 0.5,
    gps_acc_tau_s: float = 0.5,
    gps_acc_compensation: bool = True,
    vel_noise: float = 0.3,
    yaw_noise: float = 0.02,
    vel_min_sd: float = 0.3,
    gate_sigma: float = 5.0,
    weight_min: float = 1e-5,
    ready_sd_deg: float = 15.0,
    ready_resultant: float = 0.9,
    ready_min_fusions: int = 10,
    gps_acc_max_dt_s: float = 1.0,
    still_speed: float = 0.3,
    still_rate_dps: float = 3.0,
    still_tau_s: float = 20.0,
    gap_s: float = 3.0,
    moved_speed: float = math.inf,
) -> np.ndarray:
    """Tuning array for the step functions (see the ``C_*`` indices)."""
    for name, v in (("acc_tau_s", acc_tau_s), ("gps_acc_tau_s", gps_acc_tau_s), ("vel_min_sd", vel_min_sd),
                    ("gate_sigma", gate_sigma), ("gps_acc_max_dt_s", gps_acc_max_dt_s), ("gap_s", gap_s)):  # fmt: skip
        if not v > 0.0:
            raise ValueError(f"gsf_config: {name} must be > 0, got {v}")
    for name, v in (("tilt_gain", tilt_gain), ("bias_gain", bias_gain), ("vel_noise", vel_noise),
                    ("yaw_noise", yaw_noise), ("still_tau_s", still_tau_s), ("weight_min", weight_min)):  # fmt: skip
        if not v >= 0.0:
            raise ValueError(f"gsf_config: {name} must be >= 0, got {v}")
    c = np.zeros(N_CFG)
    c[C_TILT_GAIN] = tilt_gain
    c[C_BIAS_GAIN] = bias_gain
    c[C_BIAS_LIMIT] = bias_limit
    c[C_SPIN_LIMIT] = math.radians(spin_limit_dps)
    c[C_ACC_TAU] = acc_tau_s
    c[C_GACC_TAU] = gps_acc_tau_s
    c[C_GPS_COMP] = 1.0 if gps_acc_compensation else 0.0
    c[C_VEL_NOISE] = vel_noise
    c[C_YAW_NOISE] = yaw_noise
    c[C_VEL_MIN_SD] = vel_min_sd
    c[C_GATE] = gate_sigma
    c[C_W_MIN] = weight_min
    c[C_READY_SD] = math.radians(ready_sd_deg)
    c[C_READY_R] = ready_resultant
    c[C_READY_NFUSE] = ready_min_fusions
    c[C_GACC_MAX_DT] = gps_acc_max_dt_s
    c[C_STILL_SPEED] = still_speed
    c[C_STILL_RATE] = math.radians(still_rate_dps)
    c[C_STILL_TAU] = still_tau_s
    c[C_GAP] = gap_s
    c[C_MOVED_SPEED] = moved_speed
    return c


@jit
def gsf_new(n_models: int) -> np.ndarray:
    """A fresh packed state for ``n_models`` (>= 2) yaw hypotheses."""
    s = np.zeros(H_SIZE + n_models * M_SIZE)
    s[H_N] = n_models
    gsf_reset(s)
    return s


@jit
def gsf_reset(s: np.ndarray) -> None:
    """Forget everything (tilt and yaw): the next samples align again."""
    n = int(s[H_N])
    s[H_N + 1 :] = 0.0
    s[H_GT] = NO_TIME
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        s[o + M_R] = 1.0
        s[o + M_R + 4] = 1.0
        s[o + M_R + 8] = 1.0
        s[o + M_W] = 1.0 / n


@jit
def gsf_reset_settle(s: np.ndarray) -> None:
    """:func:`gsf_reset`, after which the tilt alignment waits until the vehicle has
    been steady for :data:`SETTLE_S` seconds: body rate below :data:`SETTLE_RATE` and the
    specific force, raw and low-passed, within 10 % of g. After a tumble or an impact
    the first sample near 1 g may come from a vehicle still rolling or bouncing, and
    a tilt tens of degrees off puts g sin(error) into every model's horizontal
    velocity: the bank then grows confident in an arbitrary yaw (DKLA's crash at
    239 s: a bank ready at rest with 2 deg while up to 160 deg off)."""
    gsf_reset(s)
    s[H_SETTLE] = SETTLE_S


@jit
def _wrap(a: float) -> float:
    return a - TWO_PI * math.floor((a + math.pi) / TWO_PI)


@jit
def _rotate_yaw(s: np.ndarray, o: int, d: float) -> None:
    """R <- Rz(d) R: turn the model's attitude by ``d`` about the NED down axis."""
    c, sn = math.cos(d), math.sin(d)
    for j in range(3):
        r0 = s[o + M_R + j]
        r1 = s[o + M_R + 3 + j]
        s[o + M_R + j] = c * r0 - sn * r1
        s[o + M_R + 3 + j] = sn * r0 + c * r1


@jit
def _model_yaw(s: np.ndarray, o: int) -> float:
    """Z-Y-X yaw of the model's attitude, atan2(R10, R00)."""
    return math.atan2(s[o + M_R + 3], s[o + M_R])


@jit
def _align_tilt(s: np.ndarray, f: np.ndarray) -> None:
    """All models: roll/pitch from the specific force ``f`` (vehicle at rest), yaw 0."""
    fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.sqrt(f[1] * f[1] + f[2] * f[2]))
    if fn <= 0.0:
        return
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    # R = Ry(pitch) Rx(roll) (body -> NED with yaw 0), row-major
    r = (cp, sp * sr, sp * cr, 0.0, cr, -sr, -sp, cp * sr, cp * cr)
    n = int(s[H_N])
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        for j in range(9):
            s[o + M_R + j] = r[j]
        s[o + M_FN] = 0.0
        s[o + M_FN + 1] = 0.0
        s[o + M_FN + 2] = -fn
    s[H_TILT_OK] = 1.0


@jit
def _ahrs_step(s: np.ndarray, cfg: np.ndarray, o: int, dt: float, gyro: np.ndarray, accel: np.ndarray) -> None:
    """Complementary-filter attitude step of one model.

    The specific force is rotated to NED with the model's attitude and low-passed there
    (``M_FN``), so that the filter lag does not turn with the body in a roll-in; the
    GPS acceleration (low-passed alike) is subtracted, leaving ``m`` ~ ``[0, 0, -g]``
    when the attitude is right. The tilt correction is the rotation rate
    ``k (d x m) / |m|`` (``d`` = down), expressed in body axes."""
    wx = gyro[0] - s[o + M_BG]
    wy = gyro[1] - s[o + M_BG + 1]
    wz = gyro[2] - s[o + M_BG + 2]
    c = min(dt / cfg[C_ACC_TAU], 1.0)
    for i in range(3):
        fi = s[o + M_R + 3 * i] * accel[0] + s[o + M_R + 3 * i + 1] * accel[1] + s[o + M_R + 3 * i + 2] * accel[2]
        s[o + M_FN + i] += c * (fi - s[o + M_FN + i])
    mx, my, mz = s[o + M_FN], s[o + M_FN + 1], s[o + M_FN + 2]
    if cfg[C_GPS_COMP] > 0.0:
        mx -= s[H_GACC]
        my -= s[H_GACC + 1]
    fn = math.sqrt(mx * mx + my * my + mz * mz)
    cx = cy = cz = 0.0
    # in a GPS gap after the start there is no acceleration to compensate with: the
    # accelerometer would pull the tilt towards the manoeuvre, so hold it on the gyro
    blind = s[H_STARTED] != 0.0 and s[H_TSINCE] > cfg[C_GACC_MAX_DT] and cfg[C_GPS_COMP] > 0.0
    if fn > 1e-3 and not blind:
        att = min(2.0 * abs(fn - G0) / G0, 1.0)
        k = cfg[C_TILT_GAIN] * (1.0 - att) * (1.0 - att) / fn
        # NED correction k (d x m) = k [-m_y, m_x, 0], to body: R^T
        en, ee = -k * my, k * mx
        cx = s[o + M_R] * en + s[o + M_R + 3] * ee
        cy = s[o + M_R + 1] * en + s[o + M_R + 4] * ee
        cz = s[o + M_R + 2] * en + s[o + M_R + 5] * ee
    if math.sqrt(wx * wx + wy * wy + wz * wz) < cfg[C_SPIN_LIMIT]:
        lim = cfg[C_BIAS_LIMIT]
        g = cfg[C_BIAS_GAIN] * dt
        s[o + M_BG] = min(max(s[o + M_BG] - cx * g, -lim), lim)
        s[o + M_BG + 1] = min(max(s[o + M_BG + 1] - cy * g, -lim), lim)
        s[o + M_BG + 2] = min(max(s[o + M_BG + 2] - cz * g, -lim), lim)
    # R <- R Exp([theta]x), theta = (w + correction) dt (Rodrigues)
    tx, ty, tz = (wx + cx) * dt, (wy + cy) * dt, (wz + cz) * dt
    th2 = tx * tx + ty * ty + tz * tz
    if th2 < 1e-2:  # series of sin(t)/t and (1 - cos t)/t^2, error < 3e-9 below 0.1 rad
        a = 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0)
        b = 0.5 - th2 / 24.0 * (1.0 - th2 / 30.0)
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    # E = I + a K + b K^2, K = [theta]x
    e00 = 1.0 - b * (ty * ty + tz * tz)
    e11 = 1.0 - b * (tx * tx + tz * tz)
    e22 = 1.0 - b * (tx * tx + ty * ty)
    e01 = -a * tz + b * tx * ty
    e10 = a * tz + b * tx * ty
    e02 = a * ty + b * tx * tz
    e20 = -a * ty + b * tx * tz
    e12 = -a * tx + b * ty * tz
    e21 = a * tx + b * ty * tz
    for i in range(3):
        r0 = s[o + M_R + 3 * i]
        r1 = s[o + M_R + 3 * i + 1]
        r2 = s[o + M_R + 3 * i + 2]
        s[o + M_R + 3 * i] = r0 * e00 + r1 * e10 + r2 * e20
        s[o + M_R + 3 * i + 1] = r0 * e01 + r1 * e11 + r2 * e21
        s[o + M_R + 3 * i + 2] = r0 * e02 + r1 * e12 + r2 * e22


@jit
def _orthonormalise(s: np.ndarray, o: int) -> None:
    """Re-orthonormalise R's rows (Gram-Schmidt on rows 0, 1; row 2 = row 0 x row 1)."""
    r = s[o + M_R : o + M_R + 9]
    n0 = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    r[0] /= n0
    r[1] /= n0
    r[2] /= n0
    d = r[0] * r[3] + r[1] * r[4] + r[2] * r[5]
    r[3] -= d * r[0]
    r[4] -= d * r[1]
    r[5] -= d * r[2]
    n1 = math.sqrt(r[3] * r[3] + r[4] * r[4] + r[5] * r[5])
    r[3] /= n1
    r[4] /= n1
    r[5] /= n1
    r[6] = r[1] * r[5] - r[2] * r[4]
    r[7] = r[2] * r[3] - r[0] * r[5]
    r[8] = r[0] * r[4] - r[1] * r[3]


@jit
def gsf_predict(s: np.ndarray, cfg: np.ndarray, dt: float, gyro: np.ndarray, accel: np.ndarray) -> None:
    """Propagate every model over one IMU interval (``dt`` s, mean rate and specific force)."""
    if not dt > 0.0:
        return
    # low-passed specific force for the AHRS (vibration); initialised by the first sample
    fn2 = accel[0] * accel[0] + accel[1] * accel[1] + accel[2] * accel[2]
    la = s[H_ACC : H_ACC + 3]
    if la[0] == 0.0 and la[1] == 0.0 and la[2] == 0.0:
        la[0], la[1], la[2] = accel[0], accel[1], accel[2]
    else:
        c = min(dt / cfg[C_ACC_TAU], 1.0)
        for j in range(3):
            la[j] += c * (accel[j] - la[j])
    if s[H_TILT_OK] == 0.0:
        ln2 = la[0] * la[0] + la[1] * la[1] + la[2] * la[2]
        lo, hi = (0.9 * G0) ** 2, (1.1 * G0) ** 2
        near_g = lo < fn2 < hi and lo < ln2 < hi
        if s[H_SETTLE] > 0.0:
            w2 = gyro[0] * gyro[0] + gyro[1] * gyro[1] + gyro[2] * gyro[2]
            if near_g and w2 < SETTLE_RATE * SETTLE_RATE:
                s[H_SETTLE] = max(s[H_SETTLE] - dt, 0.0)
                near_g = s[H_SETTLE] == 0.0
            else:
                s[H_SETTLE] = SETTLE_S  # not steady: the wait starts again
                near_g = False
        if near_g:
            _align_tilt(s, la)
        return
    n = int(s[H_N])
    s[H_TSINCE] += dt
    if s[H_TSINCE] > cfg[C_GACC_MAX_DT]:
        # no GPS for a while: the last GPS acceleration is stale, and "still" unknown
        s[H_GACC] = 0.0
        s[H_GACC + 1] = 0.0
        s[H_STILL] = 0.0
    # the gyro over the interval to the next GPS velocity, for the rest test there
    s[H_GCNT] += 1.0
    for j in range(3):
        s[H_GSUM + j] += gyro[j] * dt
    started = s[H_STARTED] != 0.0
    qv = cfg[C_VEL_NOISE] * cfg[C_VEL_NOISE] * dt
    qy = cfg[C_YAW_NOISE] * cfg[C_YAW_NOISE] * dt
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        _ahrs_step(s, cfg, o, dt, gyro, accel)
        _orthonormalise(s, o)
        if not started:
            continue
        # velocity increment in NED with the model's attitude
        dvn = (s[o + M_R] * accel[0] + s[o + M_R + 1] * accel[1] + s[o + M_R + 2] * accel[2]) * dt
        dve = (s[o + M_R + 3] * accel[0] + s[o + M_R + 4] * accel[1] + s[o + M_R + 5] * accel[2]) * dt
        s[o + M_VN] += dvn
        s[o + M_VE] += dve
        # P <- F P F^T + Q, F = [[1, 0, -dve], [0, 1, dvn], [0, 0, 1]]
        p = s[o + M_P : o + M_P + 9]
        p00, p01, p02 = p[0], p[1], p[2]
        p11, p12, p22 = p[4], p[5], p[8]
        a0, a1 = -dve, dvn
        n00 = p00 + 2.0 * a0 * p02 + a0 * a0 * p22 + qv
        n01 = p01 + a1 * p02 + a0 * p12 + a0 * a1 * p22
        n02 = p02 + a0 * p22
        n11 = p11 + 2.0 * a1 * p12 + a1 * a1 * p22 + qv
        n12 = p12 + a1 * p22
        n22 = p22 + qy
        p[0], p[1], p[2] = n00, n01, n02
        p[3], p[4], p[5] = n01, n11, n12
        p[6], p[7], p[8] = n02, n12, n22


@jit
def gsf_flush(s: np.ndarray, cfg: np.ndarray) -> None:
    """Predict over the increments :func:`gsf_step` has accumulated, if any."""
    t = s[H_PEND]
    if t > 0.0:
        g = np.empty(3)
        a = np.empty(3)
        for j in range(3):
            g[j] = s[H_PEND + 1 + j] / t
            a[j] = s[H_PEND + 4 + j] / t
        for j in range(7):
            s[H_PEND + j] = 0.0
        gsf_predict(s, cfg, t, g, a)


@jit_inline
def gsf_accumulate(buf: np.ndarray, o: int, dt: float, gyro: np.ndarray, accel: np.ndarray) -> float:
    """Add one IMU increment to the pending sums of the bank stored at ``buf[o:]``;
    returns the pending time. (Inlined into the filter's IMU step, which holds the bank
    in its work vector: the per-sample part of the bank then costs no call.)"""
    buf[o + H_PEND] += dt
    for j in range(3):
        buf[o + H_PEND + 1 + j] += gyro[j] * dt
        buf[o + H_PEND + 4 + j] += accel[j] * dt
    return buf[o + H_PEND]


@jit
def gsf_step(s: np.ndarray, cfg: np.ndarray, dt: float, gyro: np.ndarray, accel: np.ndarray, min_dt: float) -> None:
    """Accumulate one IMU increment; predict once ``min_dt`` seconds have gathered (the
    mean rate and specific force over them). ``min_dt`` <= 0: predict every call. A
    velocity fusion first predicts over what is pending, so nothing is lost."""
    if not dt > 0.0:
        return
    if min_dt <= 0.0 and s[H_PEND] == 0.0:
        gsf_predict(s, cfg, dt, gyro, accel)
        return
    if gsf_accumulate(s, 0, dt, gyro, accel) >= min_dt:
        gsf_flush(s, cfg)


@jit
def _start(s: np.ndarray, vn: float, ve: float, var: float) -> None:
    n = int(s[H_N])
    inc = TWO_PI / n
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        yaw = -math.pi + (k + 0.5) * inc
        _rotate_yaw(s, o, yaw - _model_yaw(s, o))
        s[o + M_VN] = vn
        s[o + M_VE] = ve
        s[o + M_YAW] = yaw
        for j in range(9):
            s[o + M_P + j] = 0.0
        s[o + M_P] = var
        s[o + M_P + 4] = var
        s[o + M_P + 8] = (0.5 * inc) ** 2
        s[o + M_W] = 1.0 / n
        s[o + M_INN] = 0.0
        s[o + M_INN + 1] = 0.0
        s[o + M_NIS] = 0.0
    s[H_STARTED] = 1.0


@jit
def _gps_acceleration(s: np.ndarray, cfg: np.ndarray, t_s: float, vn: float, ve: float) -> None:
    dtg = t_s - s[H_GT]
    if 0.0 < dtg <= cfg[C_GACC_MAX_DT]:
        c = min(dtg / cfg[C_GACC_TAU], 1.0)
        s[H_GACC] += c * ((vn - s[H_GVEL]) / dtg - s[H_GACC])
        s[H_GACC + 1] += c * ((ve - s[H_GVEL + 1]) / dtg - s[H_GACC + 1])
    elif not dtg > 0.0 and s[H_GT] > NO_TIME:
        return  # not newer than the previous fix: keep everything
    else:
        s[H_GACC] = 0.0
        s[H_GACC + 1] = 0.0
    s[H_GVEL] = vn
    s[H_GVEL + 1] = ve
    s[H_GT] = t_s


@jit
def _rest_gyro_bias(s: np.ndarray, cfg: np.ndarray, span: float, still: bool) -> None:
    """At a GPS velocity: learn the gyro bias from the interval since the previous one
    (``span`` s of prediction) when the vehicle stood still over it, and clear the
    interval's sums.

    At rest the gyro measures its bias (earth rate, < 0.005 deg/s, neglected): running
    mean over the still predictions, then a low-pass of time constant C_STILL_TAU. An
    interval is still when the GPS speed at both its ends is below C_STILL_SPEED and
    the gyro's mean over it is below C_STILL_RATE. The rate test is on the interval's
    mean, not on each sample: with per-sample noise near C_STILL_RATE (a vibrating
    airframe) a per-sample test keeps the samples on the near side of zero and shrinks
    the measured bias (by 30-60 % in the simulated flights). A hover counts as rest too
    (it helps on real copter logs), so a slow hover yaw below C_STILL_RATE is partly
    learnt as bias; a finite C_MOVED_SPEED limits the learning to before the first
    motion instead."""
    m = s[H_GCNT]
    if (still and s[H_STILL] != 0.0 and s[H_MOVED] == 0.0 and cfg[C_STILL_TAU] > 0.0 and m > 0.0
            and span > 0.0):  # fmt: skip
        gx, gy, gz = s[H_GSUM] / span, s[H_GSUM + 1] / span, s[H_GSUM + 2] / span
        if math.sqrt(gx * gx + gy * gy + gz * gz) < cfg[C_STILL_RATE]:
            s[H_NSTILL] += m
            c = max(min(span / cfg[C_STILL_TAU], 1.0), m / s[H_NSTILL])
            for k in range(int(s[H_N])):
                o = H_SIZE + k * M_SIZE
                s[o + M_BG] += c * (gx - s[o + M_BG])
                s[o + M_BG + 1] += c * (gy - s[o + M_BG + 1])
                s[o + M_BG + 2] += c * (gz - s[o + M_BG + 2])
    s[H_GCNT] = 0.0
    for j in range(3):
        s[H_GSUM + j] = 0.0


@jit
def gsf_fuse_velocity(s: np.ndarray, cfg: np.ndarray, t_s: float, vn: float, ve: float, var: float) -> bool:
    """Fuse one GPS north/east velocity (variance ``var`` per axis); True when fused.

    The first velocity after tilt alignment starts the bank (no weight change)."""
    if not (math.isfinite(vn) and math.isfinite(ve) and math.isfinite(t_s)):
        return False
    gsf_flush(s, cfg)
    gap = s[H_TSINCE]
    s[H_TSINCE] = 0.0
    _gps_acceleration(s, cfg, t_s, vn, ve)
    speed = math.sqrt(vn * vn + ve * ve)
    still = speed < cfg[C_STILL_SPEED]
    _rest_gyro_bias(s, cfg, gap, still)
    s[H_STILL] = 1.0 if still else 0.0
    if speed > cfg[C_MOVED_SPEED]:
        s[H_MOVED] = 1.0
    if s[H_TILT_OK] == 0.0:
        return False
    r = max(var, cfg[C_VEL_MIN_SD] * cfg[C_VEL_MIN_SD]) if math.isfinite(var) else cfg[C_VEL_MIN_SD] ** 2
    if s[H_STARTED] == 0.0:
        _start(s, vn, ve, r)
        return True
    n = int(s[H_N])
    if gap > cfg[C_GAP]:
        # after a GPS gap the velocity states have drifted with the integrated tilt
        # error; restart them from this fix (their cross-covariance with yaw, built up
        # unobserved, too) and keep yaw, its variance and the weights
        for k in range(n):
            o = H_SIZE + k * M_SIZE
            s[o + M_VN] = vn
            s[o + M_VE] = ve
            pyy = s[o + M_P + 8]
            for j in range(9):
                s[o + M_P + j] = 0.0
            s[o + M_P] = r
            s[o + M_P + 4] = r
            s[o + M_P + 8] = pyy
        return True
    gate2 = cfg[C_GATE] * cfg[C_GATE]
    best = -1e300
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        s[o + M_YAW] = _model_yaw(s, o)  # the yaw state is the AHRS yaw (gyro-propagated)
        p = s[o + M_P : o + M_P + 9]
        s00, s01, s11 = p[0] + r, p[1], p[4] + r
        det = s00 * s11 - s01 * s01
        if not det > 0.0:
            gsf_reset(s)
            return False
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        y0 = vn - s[o + M_VN]
        y1 = ve - s[o + M_VE]
        nis = y0 * (i00 * y0 + i01 * y1) + y1 * (i01 * y0 + i11 * y1)
        s[o + M_INN] = y0
        s[o + M_INN + 1] = y1
        s[o + M_NIS] = nis
        # log of the Gaussian density N(y; 0, S), used for the weights
        ll = -0.5 * nis - 0.5 * math.log(det) - math.log(TWO_PI)
        s[o + M_W] = math.log(max(s[o + M_W], 1e-300)) + ll  # log-weight for now
        if s[o + M_W] > best:
            best = s[o + M_W]
        # K = P H^T S^-1 (3x2); innovations beyond the gate are shortened to it
        sc = math.sqrt(gate2 / nis) if nis > gate2 else 1.0
        k00 = p[0] * i00 + p[1] * i01
        k01 = p[0] * i01 + p[1] * i11
        k10 = p[3] * i00 + p[4] * i01
        k11 = p[3] * i01 + p[4] * i11
        k20 = p[6] * i00 + p[7] * i01
        k21 = p[6] * i01 + p[7] * i11
        s[o + M_VN] += sc * (k00 * y0 + k01 * y1)
        s[o + M_VE] += sc * (k10 * y0 + k11 * y1)
        dyaw = sc * (k20 * y0 + k21 * y1)
        s[o + M_YAW] = _wrap(s[o + M_YAW] + dyaw)
        _rotate_yaw(s, o, dyaw)
        # P <- P - K H P (= P - K S K^T), kept symmetric
        q = np.empty(9)
        for i in range(3):
            ki0 = (k00, k10, k20)[i]
            ki1 = (k01, k11, k21)[i]
            for j in range(3):
                q[3 * i + j] = p[3 * i + j] - (ki0 * p[j] + ki1 * p[3 + j])
        for i in range(3):
            for j in range(i, 3):
                v = 0.5 * (q[3 * i + j] + q[3 * j + i])
                if i == j:
                    v = max(v, 1e-9)
                p[3 * i + j] = v
                p[3 * j + i] = v
    # normalise the weights (log domain), floor, renormalise
    tot = 0.0
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        s[o + M_W] = math.exp(s[o + M_W] - best)
        tot += s[o + M_W]
    tot2 = 0.0
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        s[o + M_W] = max(s[o + M_W] / tot, cfg[C_W_MIN])
        tot2 += s[o + M_W]
    for k in range(n):
        s[H_SIZE + k * M_SIZE + M_W] /= tot2
    s[H_NFUSE] += 1.0
    return True


@jit
def _composite(s: np.ndarray) -> tuple[float, float, float]:
    """(yaw, σ, mean resultant length) of the bank; cos/sin of each model's yaw come
    straight from R (no trigonometry for the mean)."""
    n = int(s[H_N])
    cs = sn = 0.0
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        r00, r10 = s[o + M_R], s[o + M_R + 3]
        h = math.sqrt(r00 * r00 + r10 * r10)
        if h > 0.0:
            cs += s[o + M_W] * r00 / h
            sn += s[o + M_W] * r10 / h
    yaw = math.atan2(sn, cs)
    cy, sy = math.cos(yaw), math.sin(yaw)
    var = 0.0
    for k in range(n):
        o = H_SIZE + k * M_SIZE
        r00, r10 = s[o + M_R], s[o + M_R + 3]
        d = math.atan2(r10 * cy - r00 * sy, r00 * cy + r10 * sy)  # wrap(yaw_k - yaw)
        var += s[o + M_W] * (s[o + M_P + 8] + d * d)
    return yaw, math.sqrt(var), math.sqrt(cs * cs + sn * sn)


@jit
def gsf_yaw(s: np.ndarray) -> tuple[float, float]:
    """Composite yaw [rad] in (-π, π] and its σ [rad]; (NaN, inf) before the start."""
    if s[H_STARTED] == 0.0:
        return math.nan, math.inf
    yaw, sd, _ = _composite(s)
    return yaw, sd


@jit
def gsf_resultant(s: np.ndarray) -> float:
    """Mean resultant length of the weighted model yaws (1: all agree, ~0: spread)."""
    return _composite(s)[2]


@jit
def _ready(s: np.ndarray, cfg: np.ndarray, sd: float, res: float) -> bool:
    return (s[H_STARTED] != 0.0 and s[H_NFUSE] >= cfg[C_READY_NFUSE] and sd < cfg[C_READY_SD]
            and res >= cfg[C_READY_R])  # fmt: skip


@jit
def gsf_ready(s: np.ndarray, cfg: np.ndarray) -> bool:
    """Converged: started, enough fusions, σ below ``C_READY_SD`` and the weights
    concentrated (mean resultant length of the model yaws >= ``C_READY_R``)."""
    if s[H_STARTED] == 0.0:
        return False
    _, sd, res = _composite(s)
    return _ready(s, cfg, sd, res)


@jit
def gsf_output(s: np.ndarray, cfg: np.ndarray) -> tuple[float, float, bool]:
    """(yaw, σ, ready) in one pass: what a filter step records."""
    if s[H_STARTED] == 0.0:
        return math.nan, math.inf, False
    yaw, sd, res = _composite(s)
    return yaw, sd, _ready(s, cfg, sd, res)


# --------------------------------------------------------------------------------------
# offline runner
# --------------------------------------------------------------------------------------
@jit
def _run(
    s: np.ndarray,
    cfg: np.ndarray,
    t_us: np.ndarray,
    dt: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    gps_t_us: np.ndarray,
    gps_vel: np.ndarray,
    gps_var: np.ndarray,
    yaw: np.ndarray,
    sd: np.ndarray,
    ready: np.ndarray,
    min_dt: float,
) -> None:
    ng = gps_t_us.shape[0]
    j = 0
    for i in range(t_us.shape[0]):
        gsf_step(s, cfg, dt[i], gyro[i], accel[i], min_dt)
        while j < ng and gps_t_us[j] <= t_us[i]:
            gsf_fuse_velocity(s, cfg, gps_t_us[j] * 1e-6, gps_vel[j, 0], gps_vel[j, 1], gps_var[j])
            j += 1
        y, e, rd = gsf_output(s, cfg)
        yaw[i] = y
        sd[i] = e
        ready[i] = rd


class GsfTrack(NamedTuple):
    """Output of :func:`run_gsf`: per IMU sample."""

    t_us: np.ndarray
    yaw: np.ndarray  # [rad], NaN before the bank starts
    yaw_sd: np.ndarray  # [rad], inf before the bank starts
    ready: np.ndarray  # bool, :func:`gsf_ready`


def run_gsf(
    t_us: np.ndarray,
    dt: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    gps_t_us: np.ndarray,
    gps_vel_ne: np.ndarray,
    gps_vel_var: np.ndarray,
    *,
    n_models: int = 5,
    cfg: np.ndarray | None = None,
    min_dt_s: float = 0.0,
) -> GsfTrack:
    """Run the GSF over a whole log (compiled loop).

    ``t_us``, ``dt``, ``gyro``, ``accel``: IMU increments as
    :func:`strapnav.ekf.events.imu_increments` gives them (interval ending at
    ``t_us``). ``gps_t_us``: time of validity of each velocity (sorted),
    ``gps_vel_ne`` (m, 2) north/east velocity, ``gps_vel_var`` (m,) variance per axis.
    A fix is fused right after the first IMU step at or after its time.
    ``min_dt_s`` > 0 predicts over increments accumulated to at least that long
    (:func:`gsf_step`; e.g. 0.01 runs the bank at ~100 Hz, as PX4 does, at half
    the cost on a 200 Hz IMU). Output is recorded at every IMU sample.
    """
    if n_models < 2:
        raise ValueError("the GSF needs at least 2 models")
    cfg = gsf_config() if cfg is None else np.asarray(cfg, dtype=np.float64)
    t_us = np.ascontiguousarray(t_us, dtype=np.int64)
    n = t_us.shape[0]
    order = np.argsort(np.asarray(gps_t_us), kind="stable")
    gt = np.ascontiguousarray(np.asarray(gps_t_us, dtype=np.int64)[order])
    gv = np.ascontiguousarray(np.asarray(gps_vel_ne, dtype=np.float64)[order, :2])
    gvar = np.ascontiguousarray(np.broadcast_to(np.asarray(gps_vel_var, dtype=np.float64), gt.shape)[order])
    yaw = np.empty(n)
    sd = np.empty(n)
    ready = np.zeros(n, dtype=np.bool_)
    s = gsf_new(n_models)
    _run(s, cfg, t_us, np.ascontiguousarray(dt, dtype=np.float64), np.ascontiguousarray(gyro, dtype=np.float64),
         np.ascontiguousarray(accel, dtype=np.float64), gt, gv, gvar, yaw, sd, ready, float(min_dt_s))  # fmt: skip
    return GsfTrack(t_us, yaw, sd, ready)


def run_gsf_log(log, params=None, *, n_models: int = 5, cfg: np.ndarray | None = None,  # noqa: ANN001
                min_dt_s: float = 0.0) -> GsfTrack:
    """:func:`run_gsf` on a :class:`~strapnav.sensors.SensorLog` (primary IMU and GPS).

    GPS velocity from :func:`~strapnav.ekf.aiding.gps.velocity` of the good fixes,
    its σ from :func:`~strapnav.ekf.aiding.gps.sigmas` and
    :func:`~strapnav.ekf.aiding.gps.horizontal_velocity_sigma` (``params``: a
    :class:`~strapnav.params.FilterParams`, default parameters when None); the fix time
    of validity is its stamp minus ``params.gps.delay_s``."""
    from ..params import FilterParams
    from .aiding.gps import horizontal_velocity_sigma
    from .aiding.gps import sigmas as gps_sigmas
    from .aiding.gps import velocity as gps_velocity
    from .events import imu_increments

    params = FilterParams() if params is None else params
    dt, gyro, accel = imu_increments(log.imu)
    g = log.gps.select(log.gps.good(params.gps.min_fix))
    z, dim = gps_velocity(g)
    ss = horizontal_velocity_sigma(g, gps_sigmas(g, params)[2])
    ok = dim >= 2
    t_valid = g.t_us[ok] - np.int64(round(params.gps.delay_s * 1e6))
    return run_gsf(log.imu.t_us, dt, gyro, accel, t_valid, z[ok, :2], ss[ok] ** 2, n_models=n_models, cfg=cfg,
                   min_dt_s=min_dt_s)


# --------------------------------------------------------------------------------------
# streaming wrapper
# --------------------------------------------------------------------------------------
@dataclass
class YawGsf:
    """Streaming EKF-GSF: call :meth:`predict` per IMU increment and
    :meth:`fuse_velocity` per GPS velocity (in time order)."""

    n_models: int = 5
    cfg: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.n_models < 2:
            raise ValueError("the GSF needs at least 2 models")
        self.cfg = gsf_config() if self.cfg is None else np.asarray(self.cfg, dtype=np.float64)
        self.state = gsf_new(self.n_models)

    def reset(self) -> None:
        gsf_reset(self.state)

    def predict(self, dt: float, gyro: np.ndarray, accel: np.ndarray) -> None:
        gsf_predict(self.state, self.cfg, float(dt), np.asarray(gyro, dtype=np.float64),
                    np.asarray(accel, dtype=np.float64))  # fmt: skip

    def fuse_velocity(self, t_us: int, vn: float, ve: float, var: float) -> bool:
        return bool(gsf_fuse_velocity(self.state, self.cfg, int(t_us) * 1e-6, float(vn), float(ve), float(var)))

    @property
    def yaw(self) -> float:
        return float(gsf_yaw(self.state)[0])

    @property
    def yaw_sd(self) -> float:
        return float(gsf_yaw(self.state)[1])

    @property
    def ready(self) -> bool:
        return bool(gsf_ready(self.state, self.cfg))

    @property
    def tilt_aligned(self) -> bool:
        return bool(self.state[H_TILT_OK])

    def _block(self, name: int, size: int = 1) -> np.ndarray:
        idx = H_SIZE + np.arange(self.n_models) * M_SIZE + name
        return self.state[idx[:, None] + np.arange(size)] if size > 1 else self.state[idx]

    @property
    def weights(self) -> np.ndarray:
        return self._block(M_W).copy()

    @property
    def model_yaws(self) -> np.ndarray:
        r = self._block(M_R, 9)
        return np.arctan2(r[:, 3], r[:, 0])

    def attitude(self, k: int) -> np.ndarray:
        """Model ``k``'s body -> NED rotation matrix."""
        o = H_SIZE + k * M_SIZE + M_R
        return self.state[o : o + 9].reshape(3, 3).copy()
