"""Process model: strapdown propagation of the nominal state, its error-state Jacobian
and process noise. Equation numbers refer to ``shared/reference``.

Every function here takes and returns small ``float64`` arrays and is written so that
numba can compile it (see :mod:`._jit`); the filterpy engine and the compiled replay
kernel call the very same functions, so the two paths cannot drift apart.

Nominal state ``x`` and error state: see :mod:`strapnav.ekf.state`.
"""

from __future__ import annotations

import math

import numpy as np

from ..earth import E2, FLATTENING, GAMMA_E, M_RATIO, OMEGA_E, R_EA, SOMIGLIANA_K
from ._jit import jit, jit_inline
from .packing import (
    P_ACC_MOTION,
    P_ACC_NOISE,
    P_ACC_WALK,
    P_BARO_WALK,
    P_EARTH_RATE,
    P_GB_SIGMA_H,
    P_GB_SIGMA_V,
    P_GB_TAU,
    P_GYR_MOTION,
    P_GYR_NOISE,
    P_GYR_WALK,
    P_MAG_BIAS_WALK,
    P_MAG_EARTH_WALK,
    P_POS_WALK,
    P_SPARSE,
)
from .state import (
    E_ATT0,
    E_BA0,
    E_BAX,
    E_BAY,
    E_BAZ,
    E_BB,
    E_BGX,
    E_BGY,
    E_BGZ,
    E_D,
    E_E,
    E_GB0,
    E_GBD,
    E_GBE,
    E_GBN,
    E_MB0,
    E_MF0,
    E_N,
    E_PITCH,
    E_ROLL,
    E_VD,
    E_VE,
    E_VEL0,
    E_VN,
    E_YAW,
    I_BAX,
    I_BAY,
    I_BAZ,
    I_BGX,
    I_BGY,
    I_BGZ,
    I_GB0,
    I_H,
    I_LAT,
    I_LON,
    I_PITCH,
    I_ROLL,
    I_VD,
    I_VE,
    I_VEL0,
    I_VN,
    I_YAW,
    N_ERROR,
    NX,
)

HALF_PI = 0.5 * math.pi
TWO_PI = 2.0 * math.pi
#: |cos(pitch)| floor for S^-1 (eq. 2.38 guard); see strapnav.frames.MIN_COS_PITCH
MIN_COS = 1e-6


# ----------------------------------------------------------------------------- earth
@jit
def radii(lat: float) -> tuple[float, float]:
    """(M_E, N_E) of eqs. 2.6-2.7."""
    s = math.sin(lat)
    w = 1.0 - E2 * s * s
    return R_EA * (1.0 - E2) / (w * math.sqrt(w)), R_EA / math.sqrt(w)


@jit
def gravity(lat: float, h: float) -> tuple[float, float]:
    """WGS84 normal gravity and its height derivative (see strapnav.earth.normal_gravity)."""
    s2 = math.sin(lat) ** 2
    g0 = GAMMA_E * (1.0 + SOMIGLIANA_K * s2) / math.sqrt(1.0 - E2 * s2)
    k1 = 2.0 / R_EA * (1.0 + FLATTENING + M_RATIO - 2.0 * FLATTENING * s2)
    g = g0 * (1.0 - k1 * h + 3.0 * h * h / (R_EA * R_EA))
    dg_dh = g0 * (-k1 + 6.0 * h / (R_EA * R_EA))
    return g, dg_dh


@jit
def geodetic_to_ecef(lat: float, lon: float, h: float) -> np.ndarray:
    """Eq. 2.22 for one point (scalar twin of strapnav.earth.geodetic_to_ecef)."""
    _, n = radii(lat)
    out = np.empty(3)
    cl = math.cos(lat)
    out[0] = (n + h) * cl * math.cos(lon)
    out[1] = (n + h) * cl * math.sin(lon)
    out[2] = (n * (1.0 - E2) + h) * math.sin(lat)
    return out


@jit
def C_n_e(lat: float, lon: float) -> np.ndarray:
    """R_n/e of eq. 2.24 for one point."""
    sp, cp = math.sin(lat), math.cos(lat)
    sl, cl = math.sin(lon), math.cos(lon)
    c = np.empty((3, 3))
    c[0, 0], c[0, 1], c[0, 2] = -sp * cl, -sp * sl, cp
    c[1, 0], c[1, 1], c[1, 2] = -sl, cl, 0.0
    c[2, 0], c[2, 1], c[2, 2] = -cp * cl, -cp * sl, -sp
    return c


@jit_inline
def beyond_imu_model(gyro: np.ndarray, accel: np.ndarray, max_rate: float, max_force: float) -> bool:
    """An IMU sample of violent motion (an impact, a tumble, a clipping sensor): |body
    rate| above ``max_rate`` [rad/s] or |specific force| above ``max_force`` [m/s^2]
    (``imu.violent_gyro`` / ``imu.violent_accel``). The filter's step widens its
    covariance by such a sample's size and restarts its EKF-GSF bank; the aligner
    restarts its bank."""
    g2 = gyro[0] ** 2 + gyro[1] ** 2 + gyro[2] ** 2
    a2 = accel[0] ** 2 + accel[1] ** 2 + accel[2] ** 2
    return g2 > max_rate * max_rate or a2 > max_force * max_force


# ------------------------------------------------------------------------- attitude
@jit
def C_nv_b(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body-to-NED rotation, the transpose of R_b/nv (eq. 2.35)."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    sy, cy = math.sin(yaw), math.cos(yaw)
    c = np.empty((3, 3))
    c[0, 0], c[1, 0], c[2, 0] = cp * cy, cp * sy, -sp
    c[0, 1], c[1, 1], c[2, 1] = sr * sp * cy - cr * sy, sr * sp * sy + cr * cy, sr * cp
    c[0, 2], c[1, 2], c[2, 2] = cr * sp * cy + sr * sy, cr * sp * sy - sr * cy, cr * cp
    return c


@jit
def _guard_cos(cp: float) -> float:
    if abs(cp) < MIN_COS:
        return MIN_COS if cp >= 0.0 else -MIN_COS
    return cp


@jit
def _euler_rate3(roll: float, pitch: float, wx: float, wy: float, wz: float) -> tuple[float, float, float]:
    """:func:`euler_rate` on scalars."""
    sr, cr = math.sin(roll), math.cos(roll)
    cp = _guard_cos(math.cos(pitch))
    tp = math.sin(pitch) / cp
    q = sr * wy + cr * wz
    return wx + q * tp, cr * wy - sr * wz, q / cp


@jit
def euler_rate(roll: float, pitch: float, w: np.ndarray) -> np.ndarray:
    """S^-1 @ w, eqs. 2.36 and 2.38 (guarded at pitch = +-90 deg)."""
    sr, cr = math.sin(roll), math.cos(roll)
    cp = _guard_cos(math.cos(pitch))
    tp = math.sin(pitch) / cp
    out = np.empty(3)
    out[0] = w[0] + (sr * w[1] + cr * w[2]) * tp
    out[1] = cr * w[1] - sr * w[2]
    out[2] = (sr * w[1] + cr * w[2]) / cp
    return out


@jit
def wrap(a: float) -> float:
    """Wrap to (-pi, pi]."""
    if -math.pi < a <= math.pi:
        return a
    w = math.pi - (math.pi - a) % TWO_PI  # Python modulo: result in [0, 2 pi)
    return w


@jit
def open_loop_step(att: np.ndarray, u: np.ndarray, gyro: np.ndarray, bias: np.ndarray, f: np.ndarray,
                   dt: float) -> None:
    """The aligner's open-loop attitude step, in place: roll, pitch and a relative yaw
    ``att`` carried over ``dt`` on the bias-corrected rate ``gyro - bias`` through S^-1
    (eq. 2.38) by the midpoint rule, and the specific force ``f`` rotated at the midpoint
    attitude (eq. 2.35) added into ``u`` (its integral). One compiled call where the
    aligner made a dozen numpy ones at every IMU sample."""
    w = np.empty(3)
    for i in range(3):
        w[i] = gyro[i] - bias[i]
    r0 = euler_rate(att[0], att[1], w)
    m0 = att[0] + 0.5 * dt * r0[0]
    m1 = att[1] + 0.5 * dt * r0[1]
    m2 = att[2] + 0.5 * dt * r0[2]
    rm = euler_rate(m0, m1, w)
    c = C_nv_b(m0, m1, m2)
    for i in range(3):
        u[i] += dt * (c[i, 0] * f[0] + c[i, 1] * f[1] + c[i, 2] * f[2])
    for i in range(3):
        att[i] = att[i] + dt * rm[i]
    att[2] = wrap(att[2])


@jit
def angle_first_residual(z: np.ndarray, zp: np.ndarray, m: int) -> np.ndarray:
    """z - z_pred of the first ``m`` components, the first one an angle wrapped to
    (-pi, pi] (a heading, or roll of the level prior)."""
    y = np.empty(m)
    for i in range(m):
        y[i] = z[i] - zp[i]
    y[0] = wrap(y[0])
    return y


@jit
def normalize_euler(x: np.ndarray) -> None:
    """Bring Euler angles back into SPEC §1 bounds after a step crossed pitch = +-90 deg."""
    p = wrap(x[I_PITCH])
    x[I_PITCH] = p
    if p > HALF_PI or p < -HALF_PI:
        x[I_PITCH] = (math.pi - p) if p > 0 else (-math.pi - p)
        x[I_ROLL] += math.pi
        x[I_YAW] += math.pi
    x[I_ROLL] = wrap(x[I_ROLL])
    x[I_YAW] = wrap(x[I_YAW])


# ----------------------------------------------------------------------- propagation
@jit
def velocity_rate(
    lat: float, h: float, v: np.ndarray, f_n: np.ndarray, g: float, earth_rate: bool
) -> np.ndarray:
    """Eqs. 2.28-2.30 (plus Coriolis from earth rate when ``earth_rate``)."""
    m, n = radii(lat)
    rm, rn = m + h, n + h
    t = math.tan(lat)
    out = np.empty(3)
    out[0] = -v[1] * v[1] * t / rn + v[0] * v[2] / rm + f_n[0]
    out[1] = v[0] * v[1] * t / rn + v[1] * v[2] / rn + f_n[1]
    out[2] = -v[1] * v[1] / rn - v[0] * v[0] / rm + g + f_n[2]
    if earth_rate:
        sl, cl = math.sin(lat), math.cos(lat)
        # -2 w_ie x v with w_ie^n = W [cos, 0, -sin]
        out[0] += 2.0 * OMEGA_E * sl * v[1]
        out[1] += -2.0 * OMEGA_E * (sl * v[0] + cl * v[2])
        out[2] += 2.0 * OMEGA_E * cl * v[1]
    return out


@jit
def nav_rotation_rate_body(x: np.ndarray) -> np.ndarray:
    """Earth + transport rate of the NED frame, in body axes (used only with earth_rate)."""
    lat, h = x[I_LAT], x[I_H]
    m, n = radii(lat)
    w_n = np.empty(3)
    w_n[0] = OMEGA_E * math.cos(lat) + x[I_VE] / (n + h)
    w_n[1] = -x[I_VN] / (m + h)
    w_n[2] = -OMEGA_E * math.sin(lat) - x[I_VE] * math.tan(lat) / (n + h)
    c = C_nv_b(x[I_ROLL], x[I_PITCH], x[I_YAW])
    return c.T @ w_n


@jit
def propagate(x: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt: float, p: np.ndarray) -> None:
    """Propagate the nominal state in place over ``dt`` with the mean body rate ``gyro``
    and mean specific force ``accel`` of the interval; ``p`` is the packed parameter
    vector (earth-rate option, GPS error correlation time).

    Attitude: Euler angles through S^-1 (omega - b_g) (eqs. 2.36-2.38), midpoint rule.
    Velocity: a_mea,nv = R_b/nv^T (f_b - b_a) (eq. 2.34) at the mid-interval attitude,
    eqs. 2.28-2.30. Position: eqs. 2.25-2.27 with the mean of old and new velocity.
    The GPS error estimate decays as its Gauss-Markov mean, exp(-dt/tau).
    """
    earth_rate = p[P_EARTH_RATE] != 0.0
    # bias-corrected body rate and specific force (scalars: this runs at every sample)
    wx, wy, wz = gyro[0] - x[I_BGX], gyro[1] - x[I_BGY], gyro[2] - x[I_BGZ]
    if earth_rate:
        wn = nav_rotation_rate_body(x)
        wx, wy, wz = wx - wn[0], wy - wn[1], wz - wn[2]
    fx, fy, fz = accel[0] - x[I_BAX], accel[1] - x[I_BAY], accel[2] - x[I_BAZ]
    # Euler angles through S^-1 (eq. 2.38), midpoint rule
    r0, p0, y0 = _euler_rate3(x[I_ROLL], x[I_PITCH], wx, wy, wz)
    roll_m = x[I_ROLL] + 0.5 * dt * r0
    pitch_m = x[I_PITCH] + 0.5 * dt * p0
    yaw_m = x[I_YAW] + 0.5 * dt * y0
    rr, pr, yr = _euler_rate3(roll_m, pitch_m, wx, wy, wz)
    # a_mea,nv = R_b/nv^T f (eqs. 2.34, 2.35) at the mid-interval attitude
    sr, cr = math.sin(roll_m), math.cos(roll_m)
    sp, cp = math.sin(pitch_m), math.cos(pitch_m)
    sy, cy = math.sin(yaw_m), math.cos(yaw_m)
    fn = cp * cy * fx + (sr * sp * cy - cr * sy) * fy + (cr * sp * cy + sr * sy) * fz
    fe = cp * sy * fx + (sr * sp * sy + cr * cy) * fy + (cr * sp * sy - sr * cy) * fz
    fd = -sp * fx + sr * cp * fy + cr * cp * fz
    lat, h = x[I_LAT], x[I_H]
    g, _ = gravity(lat, h)
    if p[P_SPARSE] != 0.0:
        fn, fe, fd = 0.0, 0.0, -g
    # eqs. 2.28-2.30
    m, n = radii(lat)
    rm_, rn_ = m + h, n + h
    tl = math.tan(lat)
    vn, ve, vd = x[I_VN], x[I_VE], x[I_VD]
    an = -ve * ve * tl / rn_ + vn * vd / rm_ + fn
    ae = vn * ve * tl / rn_ + ve * vd / rn_ + fe
    ad = -ve * ve / rn_ - vn * vn / rm_ + g + fd
    if earth_rate:
        sl, cl = math.sin(lat), math.cos(lat)
        an += 2.0 * OMEGA_E * sl * ve
        ae += -2.0 * OMEGA_E * (sl * vn + cl * vd)
        ad += 2.0 * OMEGA_E * cl * ve
    x[I_VN] = vn + dt * an
    x[I_VE] = ve + dt * ae
    x[I_VD] = vd + dt * ad
    # eqs. 2.25-2.27 with the mean velocity of the interval
    x[I_LAT] += dt * 0.5 * (vn + x[I_VN]) / rm_  # eq. 2.26
    x[I_LON] += dt * 0.5 * (ve + x[I_VE]) / (rn_ * _guard_cos(math.cos(lat)))  # eq. 2.25
    x[I_H] -= dt * 0.5 * (vd + x[I_VD])  # eq. 2.27
    x[I_ROLL] += dt * rr
    x[I_PITCH] += dt * pr
    x[I_YAW] += dt * yr
    normalize_euler(x)
    decay = math.exp(-dt / p[P_GB_TAU])
    for i in range(I_GB0, I_GB0 + 3):
        x[i] *= decay


@jit
def error_jacobian(x: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Continuous-time error-state Jacobian A = d(d(dx)/dt)/d(dx) at ``x``.

    Blocks (error state of strapnav.ekf.state): position errors in NED metres, so the
    position rows are d(dp)/dt = dv plus the small transport terms of eqs. 2.25-2.27;
    velocity rows differentiate eqs. 2.28-2.30 (gravity gradient, transport terms,
    specific-force rotation, accelerometer bias); attitude rows differentiate
    S^-1 (omega - b_g) (eq. 2.38).
    """
    a = np.zeros((NX, NX))
    lat, h = x[I_LAT], x[I_H]
    vn, ve, vd = x[I_VN], x[I_VE], x[I_VD]
    roll, pitch, yaw = x[I_ROLL], x[I_PITCH], x[I_YAW]
    m, n = radii(lat)
    rm, rn = m + h, n + h
    t = math.tan(lat)
    # position rows (NED metres)
    a[E_N, E_VN] = 1.0
    a[E_E, E_VE] = 1.0
    a[E_D, E_VD] = 1.0
    a[E_N, E_N] = -vd / rm
    a[E_N, E_D] = vn / rm
    a[E_E, E_N] = ve * t / rm
    a[E_E, E_E] = -(vn * t / rm + vd / rn)
    a[E_E, E_D] = ve / rn
    # velocity rows: transport terms of eqs. 2.28-2.30 w.r.t. velocity
    a[E_VN, E_VN] = vd / rm
    a[E_VN, E_VE] = -2.0 * ve * t / rn
    a[E_VN, E_VD] = vn / rm
    a[E_VE, E_VN] = ve * t / rn
    a[E_VE, E_VE] = (vn * t + vd) / rn
    a[E_VE, E_VD] = ve / rn
    a[E_VD, E_VN] = -2.0 * vn / rm
    a[E_VD, E_VE] = -2.0 * ve / rn
    # gravity gradient: g decreases with height, dD = -dh
    _, dg_dh = gravity(lat, h)
    a[E_VD, E_D] = -dg_dh
    # specific force rotation, C = R_b/nv^T (eq. 2.35)
    fx, fy, fz = accel[0] - x[I_BAX], accel[1] - x[I_BAY], accel[2] - x[I_BAZ]
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    sy, cy = math.sin(yaw), math.cos(yaw)
    c00, c01, c02 = cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy
    c10, c11, c12 = cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy
    c20, c21, c22 = -sp, sr * cp, cr * cp
    # d(C f)/droll = C[:,2] f_y - C[:,1] f_z
    a[E_VN, E_ROLL] = c02 * fy - c01 * fz
    a[E_VE, E_ROLL] = c12 * fy - c11 * fz
    a[E_VD, E_ROLL] = c22 * fy - c21 * fz
    # d(C f)/dpitch
    a[E_VN, E_PITCH] = -sp * cy * fx + sr * cp * cy * fy + cr * cp * cy * fz
    a[E_VE, E_PITCH] = -sp * sy * fx + sr * cp * sy * fy + cr * cp * sy * fz
    a[E_VD, E_PITCH] = -cp * fx - sr * sp * fy - cr * sp * fz
    # d(C f)/dyaw = [-(C f)_E, (C f)_N, 0]
    a[E_VN, E_YAW] = -(c10 * fx + c11 * fy + c12 * fz)
    a[E_VE, E_YAW] = c00 * fx + c01 * fy + c02 * fz
    # d/d(b_a) = -C
    a[E_VN, E_BAX], a[E_VN, E_BAY], a[E_VN, E_BAZ] = -c00, -c01, -c02
    a[E_VE, E_BAX], a[E_VE, E_BAY], a[E_VE, E_BAZ] = -c10, -c11, -c12
    a[E_VD, E_BAX], a[E_VD, E_BAY], a[E_VD, E_BAZ] = -c20, -c21, -c22
    # attitude rows: e' = S^-1(roll, pitch) w, w = gyro - b_g
    w1, w2 = gyro[1] - x[I_BGY], gyro[2] - x[I_BGZ]
    cpg = _guard_cos(cp)
    tp = sp / cpg
    sec2 = 1.0 / (cpg * cpg)
    q = sr * w1 + cr * w2  # used by rows 0 and 2
    dq = cr * w1 - sr * w2  # d q / d roll
    a[E_ROLL, E_ROLL] = dq * tp
    a[E_ROLL, E_PITCH] = q * sec2
    a[E_PITCH, E_ROLL] = -sr * w1 - cr * w2
    a[E_YAW, E_ROLL] = dq / cpg
    a[E_YAW, E_PITCH] = q * sp * sec2
    # d/d b_g = -S^-1
    a[E_ROLL, E_BGX], a[E_ROLL, E_BGY], a[E_ROLL, E_BGZ] = -1.0, -sr * tp, -cr * tp
    a[E_PITCH, E_BGY], a[E_PITCH, E_BGZ] = -cr, sr
    a[E_YAW, E_BGY], a[E_YAW, E_BGZ] = -sr / cpg, -cr / cpg
    return a


@jit
def error_jacobian_full(x: np.ndarray, gyro: np.ndarray, accel: np.ndarray, p: np.ndarray) -> np.ndarray:
    """:func:`error_jacobian` plus the Gauss-Markov decay of the GPS error states."""
    a = error_jacobian(x, gyro, accel)
    for i in range(E_GB0, E_GB0 + 3):
        a[i, i] = -1.0 / p[P_GB_TAU]
    if p[P_SPARSE] != 0.0:
        for i in range(E_VEL0, E_VEL0 + 3):
            for j in range(E_ATT0, E_BA0 + 3):
                a[i, j] = 0.0
    return a


@jit
def process_noise(x: np.ndarray, dt_cov: float, dt_imu: float, p: np.ndarray) -> np.ndarray:
    """Discrete process noise Q over an interval ``dt_cov`` of IMU steps of ``dt_imu``.

    ``p`` is the packed parameter vector (strapnav.ekf.packing). Velocity: white specific
    force noise (accel_noise^2) plus the between-sample motion term accel_motion^2 *
    dt_imu, isotropic so rotation-invariant. Attitude: gyro noise mapped through S^-1
    (eq. 2.38). Biases: random walks. Position: the GPS-error wander pos_walk.
    Magnetometer earth field and body bias: random walks (their nominal values are
    constant between updates, so they add no rows to A).
    """
    q = np.zeros((NX, NX))
    qa = p[P_ACC_NOISE] ** 2 + p[P_ACC_MOTION] ** 2 * dt_imu
    qg = p[P_GYR_NOISE] ** 2 + p[P_GYR_MOTION] ** 2 * dt_imu
    qp = p[P_POS_WALK] ** 2
    for i in range(3):
        q[i, i] = qp * dt_cov
        q[E_VN + i, E_VN + i] = qa * dt_cov
        q[E_BAX + i, E_BAX + i] = p[P_ACC_WALK] ** 2 * dt_cov
        q[E_BGX + i, E_BGX + i] = p[P_GYR_WALK] ** 2 * dt_cov
    # GPS error: first-order Gauss-Markov, q = 2 sigma^2 / tau; baro offset: random walk
    tau = p[P_GB_TAU]
    q[E_GBN, E_GBN] = 2.0 * p[P_GB_SIGMA_H] ** 2 / tau * dt_cov
    q[E_GBE, E_GBE] = 2.0 * p[P_GB_SIGMA_H] ** 2 / tau * dt_cov
    q[E_GBD, E_GBD] = 2.0 * p[P_GB_SIGMA_V] ** 2 / tau * dt_cov
    q[E_BB, E_BB] = p[P_BARO_WALK] ** 2 * dt_cov
    for i in range(3):
        q[E_MF0 + i, E_MF0 + i] = p[P_MAG_EARTH_WALK] ** 2 * dt_cov
        q[E_MB0 + i, E_MB0 + i] = p[P_MAG_BIAS_WALK] ** 2 * dt_cov
    sr, cr = math.sin(x[I_ROLL]), math.cos(x[I_ROLL])
    cp = _guard_cos(math.cos(x[I_PITCH]))
    tp = math.sin(x[I_PITCH]) / cp
    si = np.zeros((3, 3))
    si[0, 0], si[0, 1], si[0, 2] = 1.0, sr * tp, cr * tp
    si[1, 1], si[1, 2] = cr, -sr
    si[2, 1], si[2, 2] = sr / cp, cr / cp
    qatt = si @ si.T
    for i in range(3):
        for j in range(3):
            q[E_ROLL + i, E_ROLL + j] = qg * dt_cov * qatt[i, j]
    return q


def _a_pattern() -> tuple[np.ndarray, np.ndarray]:
    """Where :func:`error_jacobian_full` can be non-zero (rows, columns): exactly the
    entries :func:`error_jacobian` writes, so the covariance step multiplies by no
    structural zero."""
    pairs = [
        # position: velocity, transport terms
        (E_N, E_VN), (E_E, E_VE), (E_D, E_VD), (E_N, E_N), (E_N, E_D), (E_E, E_N), (E_E, E_E), (E_E, E_D),
        # velocity: transport terms, gravity gradient
        (E_VN, E_VN), (E_VN, E_VE), (E_VN, E_VD), (E_VE, E_VN), (E_VE, E_VE), (E_VE, E_VD),
        (E_VD, E_VN), (E_VD, E_VE), (E_VD, E_D),
        # velocity: specific-force rotation (roll, pitch; yaw moves the horizontal only)
        (E_VN, E_ROLL), (E_VE, E_ROLL), (E_VD, E_ROLL), (E_VN, E_PITCH), (E_VE, E_PITCH), (E_VD, E_PITCH),
        (E_VN, E_YAW), (E_VE, E_YAW),
    ]
    pairs += [(E_VEL0 + i, E_BA0 + k) for i in range(3) for k in range(3)]  # velocity: accel bias
    # attitude: Euler kinematics (roll, pitch), gyro bias (S^-1: its (pitch, x) and (yaw, x) are 0)
    pairs += [(E_ROLL, E_ROLL), (E_ROLL, E_PITCH), (E_PITCH, E_ROLL), (E_YAW, E_ROLL), (E_YAW, E_PITCH),
              (E_ROLL, E_BGX), (E_ROLL, E_BGY), (E_ROLL, E_BGZ), (E_PITCH, E_BGY), (E_PITCH, E_BGZ),
              (E_YAW, E_BGY), (E_YAW, E_BGZ)]
    pairs += [(i, i) for i in range(E_GB0, E_GB0 + 3)]  # GPS error decay
    # row-major order: the covariance step sums each row's products in column order
    r, c = zip(*sorted(pairs), strict=True)
    return np.array(r, dtype=np.int64), np.array(c, dtype=np.int64)


A_ROWS, A_COLS = _a_pattern()
#: the rows of A with non-zeros, and the slot of each among them (-1: a row without)
A_ACTIVE = np.unique(A_ROWS)
A_SLOT_OF_ROW = np.full(N_ERROR, -1, dtype=np.int64)
A_SLOT_OF_ROW[A_ACTIVE] = np.arange(A_ACTIVE.shape[0])
#: where each active row's non-zeros start in the (row-major) pattern, and one past the end
A_ROW_START = np.searchsorted(A_ROWS, np.append(A_ACTIVE, N_ERROR)).astype(np.int64)


@jit
def add_process_noise(P: np.ndarray, x: np.ndarray, dt_cov: float, dt_imu: float, p: np.ndarray) -> None:
    """P += Q (:func:`process_noise`) without forming the dense Q: it is diagonal but for
    the 3x3 attitude block."""
    qa = (p[P_ACC_NOISE] ** 2 + p[P_ACC_MOTION] ** 2 * dt_imu) * dt_cov
    qg = (p[P_GYR_NOISE] ** 2 + p[P_GYR_MOTION] ** 2 * dt_imu) * dt_cov
    qp = p[P_POS_WALK] ** 2 * dt_cov
    for i in range(3):
        P[i, i] += qp
        P[E_VN + i, E_VN + i] += qa
        P[E_BAX + i, E_BAX + i] += p[P_ACC_WALK] ** 2 * dt_cov
        P[E_BGX + i, E_BGX + i] += p[P_GYR_WALK] ** 2 * dt_cov
    tau = p[P_GB_TAU]
    P[E_GBN, E_GBN] += 2.0 * p[P_GB_SIGMA_H] ** 2 / tau * dt_cov
    P[E_GBE, E_GBE] += 2.0 * p[P_GB_SIGMA_H] ** 2 / tau * dt_cov
    P[E_GBD, E_GBD] += 2.0 * p[P_GB_SIGMA_V] ** 2 / tau * dt_cov
    P[E_BB, E_BB] += p[P_BARO_WALK] ** 2 * dt_cov
    qmf = p[P_MAG_EARTH_WALK] ** 2 * dt_cov
    qmb = p[P_MAG_BIAS_WALK] ** 2 * dt_cov
    for i in range(3):
        P[E_MF0 + i, E_MF0 + i] += qmf
        P[E_MB0 + i, E_MB0 + i] += qmb
    sr, cr = math.sin(x[I_ROLL]), math.cos(x[I_ROLL])
    cp = _guard_cos(math.cos(x[I_PITCH]))
    tp = math.sin(x[I_PITCH]) / cp
    # S^-1 S^-T (eq. 2.38), symmetric
    s00 = 1.0 + (sr * tp) ** 2 + (cr * tp) ** 2
    s01 = sr * tp * cr - cr * tp * sr
    s02 = (sr * tp * sr + cr * tp * cr) / cp
    s11 = cr * cr + sr * sr
    s12 = (cr * sr - sr * cr) / cp
    s22 = (sr * sr + cr * cr) / (cp * cp)
    P[E_ROLL, E_ROLL] += qg * s00
    P[E_PITCH, E_PITCH] += qg * s11
    P[E_YAW, E_YAW] += qg * s22
    P[E_ROLL, E_PITCH] += qg * s01
    P[E_PITCH, E_ROLL] += qg * s01
    P[E_ROLL, E_YAW] += qg * s02
    P[E_YAW, E_ROLL] += qg * s02
    P[E_PITCH, E_YAW] += qg * s12
    P[E_YAW, E_PITCH] += qg * s12


@jit
def propagate_covariance_inplace(
    P: np.ndarray, x: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt_cov: float,
    dt_imu: float, p: np.ndarray
) -> None:
    """P <- Phi P Phi^T + Q in place, with the first-order transition Phi = I + A dt over
    ``dt_cov``.

    A is sparse (49 of 625 entries, in 12 of its 25 rows: the bias, baro and magnetometer
    states are random walks), so Phi P Phi^T = P + AP dt + (AP dt)^T + A P A^T dt^2 is formed over
    its non-zeros and its non-zero rows only. AP is formed first, row by row, so P can then
    be updated in place; A P A^T is symmetric, so its upper triangle is formed and mirrored,
    and every updated entry is written to both halves of P (which stays exactly symmetric).
    """
    a = error_jacobian_full(x, gyro, accel, p)
    rows, cols, start = A_ROWS, A_COLS, A_ROW_START
    nnz = rows.shape[0]
    nr = A_ACTIVE.shape[0]
    vals = np.empty(nnz)
    for e in range(nnz):
        vals[e] = a[rows[e], cols[e]] * dt_cov
    # AP dt, compact: row r of ap is row A_ACTIVE[r] of A P dt, summed over that row's
    # non-zeros (held in row-major order, A_ROW_START[r] to A_ROW_START[r + 1])
    ap = np.empty((nr, N_ERROR))
    for r in range(nr):
        e0 = start[r]
        k, v = cols[e0], vals[e0]
        for j in range(N_ERROR):
            ap[r, j] = v * P[k, j]
        for e in range(e0 + 1, start[r + 1]):
            k, v = cols[e], vals[e]
            for j in range(N_ERROR):
                ap[r, j] += v * P[k, j]
    # A P A^T dt^2 = (AP dt) (A dt)^T: non-zero only in the active rows and columns
    apat = np.empty((nr, nr))
    for r in range(nr):
        for q in range(r, nr):
            v = 0.0
            for e in range(start[q], start[q + 1]):
                v += ap[r, cols[e]] * vals[e]
            apat[r, q] = v
            apat[q, r] = v
    # P += AP + (AP)^T + A P A^T: rows and columns outside the active set are not touched
    for ri in range(nr):
        i = A_ACTIVE[ri]
        for j in range(N_ERROR):
            rj = A_SLOT_OF_ROW[j]
            if rj < 0:
                v = P[i, j] + ap[ri, j]
            elif rj >= ri:
                v = P[i, j] + (ap[ri, j] + ap[rj, i]) + apat[ri, rj]
            else:
                continue
            P[i, j] = v
            P[j, i] = v
    add_process_noise(P, x, dt_cov, dt_imu, p)


@jit
def propagate_covariance(
    P: np.ndarray, x: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt_cov: float,
    dt_imu: float, p: np.ndarray
) -> np.ndarray:
    """:func:`propagate_covariance_inplace` on a copy of ``P`` (returned)."""
    out = P.copy()
    propagate_covariance_inplace(out, x, gyro, accel, dt_cov, dt_imu, p)
    return out


@jit
def accumulate_transition(phi_acc: np.ndarray, x: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                          dt_cov: float, p: np.ndarray) -> None:
    """phi_acc <- (I + A dt) phi_acc: the transition :func:`propagate_covariance` applied,
    chained between smoother epochs (sparse A, as there)."""
    a = error_jacobian_full(x, gyro, accel, p)
    rows, cols = A_ROWS, A_COLS
    nnz = rows.shape[0]
    upd = np.zeros((NX, NX))
    for e in range(nnz):
        i, k = rows[e], cols[e]
        v = a[i, k] * dt_cov
        for j in range(NX):
            upd[i, j] += v * phi_acc[k, j]
    for i in range(NX):
        for j in range(NX):
            phi_acc[i, j] += upd[i, j]


# ----------------------------------------------------------------------- error algebra
@jit
def boxplus(x: np.ndarray, dx: np.ndarray) -> None:
    """Apply an error-state correction ``dx`` to the nominal state in place.

    Position: dN, dE, dD metres -> latitude, longitude, height through M_E, N_E
    (eqs. 2.6, 2.7); everything else is additive; Euler angles re-normalised.
    """
    m, n = radii(x[I_LAT])
    h = x[I_H]
    cl = _guard_cos(math.cos(x[I_LAT]))
    x[I_LAT] += dx[E_N] / (m + h)
    x[I_LON] += dx[E_E] / ((n + h) * cl)
    x[I_H] -= dx[E_D]
    for i in range(E_VEL0, N_ERROR):  # the additive blocks: same positions in x and dx
        x[I_VEL0 + i - E_VEL0] += dx[i]
    normalize_euler(x)


@jit
def boxminus(x1: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Error ``dx`` with ``boxplus(x0, dx) ~= x1`` (first order; exact in the additive blocks)."""
    m, n = radii(x0[I_LAT])
    h = x0[I_H]
    d = np.empty(N_ERROR)
    d[E_N] = (x1[I_LAT] - x0[I_LAT]) * (m + h)
    d[E_E] = wrap(x1[I_LON] - x0[I_LON]) * (n + h) * math.cos(x0[I_LAT])
    d[E_D] = -(x1[I_H] - x0[I_H])
    for i in range(E_VEL0, N_ERROR):
        d[i] = x1[I_VEL0 + i - E_VEL0] - x0[I_VEL0 + i - E_VEL0]
    d[E_ROLL] = wrap(d[E_ROLL])
    d[E_YAW] = wrap(d[E_YAW])
    return d
