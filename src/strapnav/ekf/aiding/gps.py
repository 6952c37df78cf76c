"""GPS receiver: position and velocity -- everything about when and how they are fused.

* **Events.** Good fixes (fix type >= ``gps.min_fix``) become position measurements in
  the takeoff-origin NED frame (geodetic -> ECEF -> NED, eqs. 2.22-2.24) and velocity
  measurements (full NED, or north/east from ground speed and course). A fix is
  *available* at its stamp and *valid* ``gps.delay_s`` earlier.
* **Noise.** Position: the receiver's reported accuracy (or the default), floored and
  scaled by ``pos_scale`` -- the white part of the error; the slowly varying part is the
  Gauss-Markov error state. Velocity: reported speed accuracy (vertical
  ``vel_vertical_ratio`` times it); horizontally widened by the speed where the
  direction is a held course (:func:`horizontal_velocity_sigma`).
* **Model.** Position z = R_n/e(ref) (P_e(x) - P_e,ref) (eq. 2.23) + GPS error state;
  velocity: the vehicle-carried NED velocity (eq. 2.39: both NED frames share axes).
* **Gate.** Chi-square at ``gate_pos`` / ``gate_vel``.
* **After.** Position: after ``inflate_after_s`` with every fix rejected, variance is
  added where the fix disagrees (:func:`inflate_to_innovation`); after ``reset_after_s``,
  position (and its GPS error state) are reset to the fix and their covariance reopened.
"""

from __future__ import annotations

import numpy as np

from ...earth import geodetic_to_ned
from ...params import FilterParams
from ...sensors import GpsSamples
from .._jit import jit
from ..events import Events, Origin
from ..model import C_n_e, boxplus, geodetic_to_ecef
from ..packing import (
    P_GATE_POS1,
    P_GATE_POS2,
    P_GATE_POS3,
    P_GATE_VEL2,
    P_GATE_VEL3,
    P_GB_SIGMA_H,
    P_GB_SIGMA_V,
    P_GPS_INFLATE,
    P_GPS_RESET,
    P_RESET_VEL_SIGMA,
    P_USE_GPS_VEL,
)
from ..state import (
    A_INFLATED,
    A_LAST_BARO_OK,
    A_LAST_POS_OK,
    A_LAST_VEL_OK,
    A_POS_REJECT_SINCE,
    A_RESETS,
    E_D,
    E_E,
    E_GB0,
    E_GBD,
    E_GBE,
    E_GBN,
    E_N,
    E_POS0,
    E_VD,
    E_VE,
    E_VEL0,
    E_VN,
    I_GB0,
    I_H,
    I_LAT,
    I_LON,
    I_VEL0,
    K_GPS_POS,
    K_GPS_VEL,
    M_MAX,
    N_ERROR,
)
from ..update import inv_small, quad_form


# ------------------------------------------------------------------ events and R
def sigmas(gps: GpsSamples, params: FilterParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-sigma horizontal position, vertical position and velocity per fix [m, m, m/s]."""
    gp = params.gps
    sh = np.where(np.isfinite(gps.hacc) & (gps.hacc > 0), gps.hacc, gp.pos_sigma_h)
    sv = np.where(np.isfinite(gps.vacc) & (gps.vacc > 0), gps.vacc, gp.pos_sigma_v)
    ss = np.where(np.isfinite(gps.sacc) & (gps.sacc > 0), gps.sacc, gp.vel_sigma)
    sh = np.maximum(sh, gp.min_pos_sigma) * gp.pos_scale
    sv = np.maximum(sv, gp.min_pos_sigma) * gp.pos_scale
    ss = np.maximum(ss, gp.min_vel_sigma) * gp.vel_scale
    return sh, sv, ss


def horizontal_velocity_sigma(gps: GpsSamples, ss: np.ndarray) -> np.ndarray:
    """1-sigma per horizontal axis of each fix's velocity [m/s]: ``ss`` (from
    :func:`sigmas`), widened where the direction was not measured
    (``gps.course_held``: ground speed along a held course) to ``hypot(ss, speed)``.
    The error of such a fix, ``speed * (u(held) - u(true))``, is at most twice the
    speed; over a uniform true direction its variance is ``speed^2`` per axis on
    average (1.5 and 0.5 times that along and across the held course). At rest that
    is nothing; at 1 m/s the fix says little, as it should: on ERLE copter 218 the
    EKF-GSF otherwise aligned 95 deg off at takeoff, with sigma 15 deg, from the course
    held through it. The held course still tells something: replacing such a fix by
    its mean over a uniform direction (zero, ``speed^2 / 2`` per axis) did worse on
    the shared logs (ERLE copter without compass 11.7 against 9.7 deg RMS from ATT,
    PFC 3.7 against 0.9 deg)."""
    ss = np.asarray(ss, dtype=np.float64)
    held = gps.course_held
    if not held.any():
        return ss
    spd = np.where(np.isfinite(gps.speed), gps.speed, 0.0)
    return np.where(held, np.hypot(ss, spd), ss)


def velocity(gps: GpsSamples, down_bias: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(n,3) NED velocity measurement and its dimension: 3 when the receiver gives NED
    velocity (its down component less ``down_bias``), 2 (north, east from ground speed
    and course) when that is all it has, 0 when neither."""
    n = len(gps)
    z = np.zeros((n, 3))
    dim = np.zeros(n, dtype=np.int64)
    full = np.all(np.isfinite(gps.vel_ned), axis=1)
    z[full] = gps.vel_ned[full]
    z[full, 2] -= down_bias
    dim[full] = 3
    sc = ~full & np.isfinite(gps.speed) & np.isfinite(gps.course)
    z[sc, 0] = gps.speed[sc] * np.cos(gps.course[sc])
    z[sc, 1] = gps.speed[sc] * np.sin(gps.course[sc])
    dim[sc] = 2
    return z, dim


#: a gap between fixes longer than this ends a stretch of the vertical-velocity check [s]
VD_CHECK_GAP_S = 2.0
#: ... which needs this much time with fixes [s]
VD_CHECK_MIN_S = 60.0


def vertical_velocity_bias(gps: GpsSamples, min_fix: int = 3,
                           alt_m: np.ndarray | None = None) -> tuple[float, float] | None:
    """(bias [m/s, down positive], seconds used) of the receiver's vertical velocity
    against its own altitude (or ``alt_m``, another height at the fixes' times, e.g.
    the barometer's), or None with less than ``VD_CHECK_MIN_S`` of fixes.

    The altitude change minus the integral of -v_down (trapezoid, within stretches
    without gaps over ``VD_CHECK_GAP_S``) is fitted by a straight line in time per
    stretch; the common slope is the velocity's bias. Only an offline check can see it:
    it needs minutes of fixes, while each fix's innovation looks fine."""
    height = gps.alt_m if alt_m is None else np.asarray(alt_m, dtype=np.float64)
    good = gps.good(min_fix) & np.isfinite(gps.vel_ned[:, 2]) & np.isfinite(height)
    t = gps.t_us[good] * 1e-6
    if t.size < 3:
        return None
    alt, vd = height[good], gps.vel_ned[good, 2]
    cut = np.flatnonzero(np.diff(t) > VD_CHECK_GAP_S) + 1
    num = den = used = 0.0
    for a, b in zip(np.concatenate([[0], cut]), np.concatenate([cut, [t.size]]), strict=True):
        if b - a < 3:
            continue
        ts, dt = t[a:b] - t[a], np.diff(t[a:b])
        climb = np.concatenate([[0.0], np.cumsum(-0.5 * (vd[a + 1:b] + vd[a:b - 1]) * dt)])
        r = (alt[a:b] - alt[a]) - climb  # grows at +bias [m/s] when v_down reads too high
        tc, rc = ts - ts.mean(), r - r.mean()
        num += float(tc @ rc)
        den += float(tc @ tc)
        used += float(ts[-1])
    if used < VD_CHECK_MIN_S or den <= 0.0:
        return None
    return num / den, used


#: smallest bias the log's own check removes [m/s] ...
DOWN_BIAS_MIN = 0.03
#: ... when the barometer's estimate of it agrees within this [m/s] ...
DOWN_BIAS_AGREE = 0.02
#: ... over at least this much time with fixes [s]
DOWN_BIAS_MIN_S = 120.0


def measured_down_bias(gps: GpsSamples, baro_t_us: np.ndarray | None, baro_alt_m: np.ndarray | None,
                       min_fix: int = 3) -> float | None:
    """The receiver's down-velocity bias [m/s] measured over a whole log, when two
    independent heights agree on it: the GPS altitude and the barometer each against
    the integral of v_down (:func:`vertical_velocity_bias`), both at least
    ``DOWN_BIAS_MIN``, within ``DOWN_BIAS_AGREE`` of each other, over at least
    ``DOWN_BIAS_MIN_S``. Returns the GPS altitude's estimate, else None.

    ERLE copter's receiver: +7.3 cm/s against its altitude, +8.5 cm/s against the
    barometer, over 335 s. Left in, the filter's height follows the integral wherever
    the velocity is trusted more than the altitude (a tuned ``gps.vel_scale``)."""
    if baro_t_us is None or baro_alt_m is None or len(baro_t_us) < 2:
        return None
    own = vertical_velocity_bias(gps, min_fix)
    if own is None or abs(own[0]) < DOWN_BIAS_MIN or own[1] < DOWN_BIAS_MIN_S:
        return None
    inside = (gps.t_us >= baro_t_us[0]) & (gps.t_us <= baro_t_us[-1])
    alt_baro = np.where(inside, np.interp(gps.t_us, baro_t_us, baro_alt_m), np.nan)
    baro = vertical_velocity_bias(gps, min_fix, alt_m=alt_baro)
    if baro is None or baro[1] < DOWN_BIAS_MIN_S or abs(baro[0] - own[0]) > DOWN_BIAS_AGREE:
        return None
    return own[0]


def events(gps: GpsSamples | None, origin: Origin, params: FilterParams) -> Events:
    """Position (NED in the takeoff-origin frame) and velocity events from good fixes."""
    if gps is None or len(gps) == 0:
        return Events.empty()
    good = gps.good(params.gps.min_fix)
    g = gps.select(good)
    n = len(g)
    if n == 0:
        return Events.empty()
    t_valid = g.t_us - np.int64(round(params.gps.delay_s * 1e6))
    z_pos = geodetic_to_ned(g.llh, origin.llh)
    sh, sv, ss = sigmas(g, params)
    r_pos = np.stack([sh**2, sh**2, sv**2], axis=1)
    z_vel, dim = velocity(g, params.gps.vel_down_bias)
    sh_vel = horizontal_velocity_sigma(g, ss)
    r_vel = np.stack([sh_vel**2, sh_vel**2, (params.gps.vel_vertical_ratio * ss) ** 2], axis=1)
    pos = Events(np.full(n, K_GPS_POS, np.int64), t_valid, z_pos, r_pos, np.full(n, 3, np.int64), g.t_us.copy())
    hv = dim > 0
    vel = Events(np.full(int(hv.sum()), K_GPS_VEL, np.int64), t_valid[hv], z_vel[hv], r_vel[hv], dim[hv],
                 g.t_us[hv])
    return Events.concat([pos, vel])


# ---------------------------------------------------------------- model and H
@jit
def position_model(x: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted GPS fix in the takeoff-origin NED frame and d(z)/d(dx) (3 x N_ERROR).

    z = R_n/e(ref) (P_e(x) - P_e,ref) (eq. 2.23) plus the time-correlated GPS error
    state. A position error [dN, dE, dD] at the vehicle moves P_e by R_n/e(x)^T dp,
    hence H_pos = R_n/e(ref) R_n/e(x)^T; H for the GPS error state is the identity.
    """
    pe = geodetic_to_ecef(x[I_LAT], x[I_LON], x[I_H])
    cne = C_n_e(x[I_LAT], x[I_LON])
    z = np.empty(3)
    h = np.zeros((M_MAX, N_ERROR))
    # the 3x3 products written out: compiled, a matrix product here is a BLAS call that
    # cost more than the rest of the update
    for i in range(3):
        v = x[I_GB0 + i]
        for k in range(3):
            v += c_ref[i, k] * (pe[k] - ref_e[k])
        z[i] = v
        h[i, E_GB0 + i] = 1.0
        for j in range(3):
            v = 0.0
            for k in range(3):
                v += c_ref[i, k] * cne[j, k]
            h[i, E_POS0 + j] = v
    return z, h


@jit
def velocity_model(x: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Predicted NED velocity (first ``dim`` components) and its Jacobian."""
    z = np.zeros(M_MAX)
    h = np.zeros((M_MAX, N_ERROR))
    for i in range(dim):
        z[i] = x[I_VEL0 + i]
        h[i, E_VEL0 + i] = 1.0
    return z, h


# ------------------------------------------------------------------- hooks
@jit
def pos_due(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    return True


@jit
def vel_due(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    return p[P_USE_GPS_VEL] != 0.0


@jit
def pos_measure(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    """Position: z, the prediction at the time of validity, H at the current state."""
    z = z_in.copy()
    zp, _ = position_model(x_eval, ref_e, c_ref)
    _, H = position_model(x, ref_e, c_ref)
    R = np.zeros((M_MAX, M_MAX))
    for i in range(3):
        R[i, i] = r_in[i]
    return True, z, zp, H, R, p[P_GATE_POS3], 3


@jit
def vel_measure(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    z = z_in.copy()
    zp, H = velocity_model(x_eval, dim)
    R = np.zeros((M_MAX, M_MAX))
    for i in range(dim):
        R[i, i] = r_in[i]
    gate = p[P_GATE_VEL3] if dim == 3 else p[P_GATE_VEL2]
    return True, z, zp, H, R, gate, dim


@jit
def pos_after(
    accepted: bool, x: np.ndarray, P: np.ndarray, z: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray,
) -> bool:
    """After ``reset_after_s`` with every fix rejected, reset position (and velocity, on
    the next velocity fix) to GPS and reopen their covariance; returns True on a reset."""
    if accepted:
        aux[A_LAST_POS_OK] = t_s
        aux[A_POS_REJECT_SINCE] = -1.0
        return False
    if aux[A_POS_REJECT_SINCE] < 0.0:
        aux[A_POS_REJECT_SINCE] = t_s
    if t_s - aux[A_POS_REJECT_SINCE] >= p[P_GPS_INFLATE] and t_s - aux[A_LAST_POS_OK] >= p[P_GPS_INFLATE]:
        if inflate_to_innovation(x, P, z_in, r_in, p, ref_e, c_ref, t_s - aux[A_LAST_BARO_OK] < p[P_GPS_INFLATE]):
            aux[A_INFLATED] = 1.0
    if t_s - aux[A_POS_REJECT_SINCE] >= p[P_GPS_RESET] and t_s - aux[A_LAST_POS_OK] >= p[P_GPS_RESET]:
        zp, _ = position_model(x, ref_e, c_ref)
        dx = np.zeros(N_ERROR)
        # position error in NED at the origin ~ at the vehicle for small areas; one
        # Gauss-Newton pass is exact enough for a reset. The GPS error state restarts.
        for i in range(3):
            dx[E_POS0 + i] = z_in[i] - zp[i]
            dx[E_GB0 + i] = -x[I_GB0 + i]
        boxplus(x, dx)
        for i in range(E_POS0, E_VEL0 + 3):
            for j in range(N_ERROR):
                P[i, j] = 0.0
                P[j, i] = 0.0
        for i in range(E_GB0, E_GB0 + 3):
            for j in range(N_ERROR):
                P[i, j] = 0.0
                P[j, i] = 0.0
        for i in range(3):
            P[E_POS0 + i, E_POS0 + i] = r_in[i]
            P[E_VEL0 + i, E_VEL0 + i] = p[P_RESET_VEL_SIGMA] ** 2
        P[E_GBN, E_GBN] = p[P_GB_SIGMA_H] ** 2
        P[E_GBE, E_GBE] = p[P_GB_SIGMA_H] ** 2
        P[E_GBD, E_GBD] = p[P_GB_SIGMA_V] ** 2
        aux[A_POS_REJECT_SINCE] = -1.0
        aux[A_LAST_POS_OK] = t_s
        aux[A_RESETS] += 1.0
        return True
    return False


@jit
def variance_to_nis(S: np.ndarray, y: np.ndarray, nis: float) -> float:
    """The variance a >= 0 that, added to every axis of the innovation covariance ``S``,
    makes y' (S + a I)^-1 y equal ``nis`` (0 if it is already at most that). That NIS
    falls with a and is at most |y|^2 / a, so bisection on [0, |y|^2 / nis] finds it."""
    m = y.shape[0]
    if not (quad_form(y, inv_small(S)) > nis):
        return 0.0
    hi = 0.0
    for i in range(m):
        hi += y[i] * y[i]
    hi /= nis
    lo = 0.0
    A = S.copy()
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        for i in range(m):
            A[i, i] = S[i, i] + mid
        if quad_form(y, inv_small(A)) > nis:
            lo = mid
        else:
            hi = mid
    return hi


@jit
def inflate_to_innovation(x: np.ndarray, P: np.ndarray, z_in: np.ndarray, r_in: np.ndarray, p: np.ndarray,
                          ref_e: np.ndarray, c_ref: np.ndarray, baro_holds: bool = False) -> bool:
    """Every fix rejected for ``gps.inflate_after_s``: the filter is further from GPS than
    its covariance allows. Widen P where the fix disagrees, by as much as this fix says,
    so that the sigma tells how far off the solution may be and the next consistent fix
    is fused rather than rejected. Returns False (P untouched) for a fix inside the gate.

    The horizontal and the vertical part of the innovation are tested on their own
    (chi-square at ``gps.gate_pos`` with 2 and 1 dof); each part that fails is widened:

    * position: a variance added to north and east (horizontal) or to the height row
      (vertical), just enough that this fix becomes a 1-sigma one, NIS = dof
      (:func:`variance_to_nis`; innovation-based covariance matching);
    * velocity: its variance (north/east, or down) times NIS / gate of the part.

    The height row is the GPS down error state while the barometer is being accepted
    (``baro_holds``: the barometer agrees with the filter's height, so the disagreement is
    GPS's; widening the height would be undone by the next barometer update), else the
    height itself (the filter's height is what is off). When only the 3-dof test fails,
    both parts are widened together, to NIS = 3.

    **Only variance is added**: P grows by a non-negative diagonal, so no covariance
    between states changes. Scaling rows and columns instead (as this did before) is
    not a widening when a state is tied to one left unscaled. The fixes tie the
    position to the GPS error state (their sum is known to the fix's noise, each alone
    to the error state's sigma); scaled, that tie became a second, false measurement, and
    the next fix seemed to pin both. On ERLE copter 218 with a tuned set the horizontal
    sigma went 1.25 m -> 4.3 m (the widening) -> 0.15 m (one fix); now 1.25 -> 1.72 ->
    1.25 m.

    Why the parts are apart, on the same flight: at takeoff its fixes are 1.4 m east and
    2.7 m above the filter, whose height the barometer holds. Widening all six position
    and velocity rows by the 3-dof NIS brought the horizontal in, but each later fix was
    still rejected on its height, so the widening compounded every 0.2 s, the horizontal
    sigma reached 443 m in 1.2 s and the filter re-initialised."""
    zp, H = position_model(x, ref_e, c_ref)
    S = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            v = 0.0
            for i in range(N_ERROR):
                hi = H[a, i]
                if hi != 0.0:
                    for j in range(N_ERROR):
                        v += hi * P[i, j] * H[b, j]
            S[a, b] = v
        S[a, a] += r_in[a]
    y = z_in[:3] - zp
    # y' S^-1 y with the closed-form 3x3 inverse: np.linalg.solve here compiled LAPACK's
    # binding and its error messages, 7 s of a fresh checkout's first run
    nis = quad_form(y, inv_small(S))
    if not (nis > p[P_GATE_POS3]):
        return False
    nis_h = quad_form(y[:2], inv_small(S[:2, :2]))
    nis_v = y[2] * y[2] / S[2, 2]
    add = np.zeros(3)  # variance added to north, east and the height row
    k2 = np.ones(2)  # velocity variance factor: north/east, down
    if nis_h > p[P_GATE_POS2] or nis_v > p[P_GATE_POS1]:
        if nis_h > p[P_GATE_POS2]:
            add[0] = add[1] = variance_to_nis(S[:2, :2], y[:2], 2.0)
            k2[0] = nis_h / p[P_GATE_POS2]
        if nis_v > p[P_GATE_POS1]:
            add[2] = (nis_v - 1.0) * S[2, 2]
            k2[1] = nis_v / p[P_GATE_POS1]
    else:
        add[0] = add[1] = add[2] = variance_to_nis(S, y, 3.0)
        k2[0] = k2[1] = nis / p[P_GATE_POS3]
    height = E_GBD if baro_holds else E_D
    P[E_N, E_N] += add[0]
    P[E_E, E_E] += add[1]
    P[height, height] += add[2]
    P[E_VN, E_VN] *= k2[0]
    P[E_VE, E_VE] *= k2[0]
    P[E_VD, E_VD] *= k2[1]
    return True


@jit
def vel_after(
    accepted: bool, x: np.ndarray, P: np.ndarray, z: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray,
) -> bool:
    if accepted:
        aux[A_LAST_VEL_OK] = t_s
    return False
