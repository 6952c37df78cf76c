"""Magnetometer -- everything about when and how it is fused: the 3-axis field, and
the heading-only fallback.

Each finite body-frame field sample (gauss, FRD) with a usable norm yields two events:
one of the 3-axis source ``mag3d`` (:data:`K_MAG3`) and one of the heading source
``mag`` (:data:`K_MAG`). Which of them is fused is decided per sample, as PX4 EKF2's
automatic mode (``EKF2_MAG_TYPE`` = automatic) does: 3-axis fusion in flight, heading
fusion on the ground (EKF2 starts 3-axis fusion only once ``mag_aligned_in_flight``),
and no 3-axis fusion while the field is disturbed (EKF2 ``checkMagField``: strength
against ``EKF2_MAG_CHK_STR`` = 0.2 gauss, inclination against ``EKF2_MAG_CHK_INC`` = 20
deg of the expected field).

**3-axis fusion** (``mag3d``, at most ``mag.max_rate_3d_hz``, ``mag.fusion_3d``)

* States (:mod:`strapnav.ekf.state`): the NED earth field ``m_n`` (``MAG_EARTH``) and the
  body-frame bias ``b`` (``MAG_BIAS``: hard iron plus whatever calibration residual the
  autopilot left), both slow random walks (``mag.earth_walk``, ``mag.bias_walk``). The
  earth field starts from the World Magnetic Model at the origin and the log's date
  (intensity, inclination, declination; :func:`strapnav.geomag.field`) with 1-sigma
  ``mag.earth_sigma`` per component; the bias starts at 0 with 1-sigma
  ``mag.bias_sigma_frac`` times the field intensity per component.
* Model: ``m_b = R_b/nv m_n + b`` (R_b/nv of eq. 2.35: NED to body), a 3-vector with
  1-sigma ``mag.field_sigma`` per component (PX4 fuses the same model, with
  ``EKF2_MAG_NOISE`` = 0.05 gauss and a 0.01 gauss floor; ArduPilot ``EK3_MAG_M_NSE``
  = 0.05 gauss). H covers roll, pitch, yaw,
  the earth field (R_b/nv) and the bias (identity).
* Lag: a sample holds the field of ``mag.delay_s`` before its stamp (ArduPilot's
  compass records: :data:`strapnav.io.ardupilot.MAG_LAG_S`); :func:`events` turns each
  sample forward over it at the body rate (:func:`compensate_lag`) before either
  source takes it, and :func:`measured_lag` reads what lag is left from a run's
  3-axis innovations (``strapnav tune``).
* Gate: chi-square with 3 dof at probability ``mag.gate_3d``.
* Used when: the vehicle has taken off (speed once above ``mag.takeoff_speed``,
  latched in ``aux[A_AIRBORNE]``) and the bias-corrected field agrees with the
  estimated earth field in norm (``mag.check_strength`` gauss) and inclination
  (``mag.check_inclination`` rad). Otherwise the heading source takes the sample. No 3-axis updates after a violent IMU step for ``AFTER_VIOLENT_S``.
* The declination lives in the earth-field states, so the heading offset learning of
  the heading mode (``aux[A_MAG_OFFSET]``) plays no part here.
* **Soft iron** is not a state. Its horizontal part (the one that turns the heading in
  near-level flight: a gain difference between body x and y, and an x-y coupling) is
  a parameter pair (``mag.soft_iron_half_diff``, ``mag.soft_iron_xy``;
  :func:`soft_iron_matrix`) that every sample is corrected by before either source
  takes it (:func:`remove_soft_iron`), in replay and live alike. It is fitted offline
  from a log (:mod:`strapnav.tuning.magcal`: ``strapnav tune``, and ``replay`` by default).
  The common scale and the body-z terms are not: in near-level flight they do not
  turn the heading, and the earth-field and bias states take them up. What the
  parameters leave (and the rest of the soft iron) is in ``mag.field_sigma``.
* What the autopilot applied is respected: ArduPilot logs (DataFlash ``MAG``, MAVLink
  ``SCALED_IMU``/``RAW_IMU`` through the readers) carry the field with the
  ``COMPASS_OFS*`` offsets, scale and motor compensation already applied, and PX4's
  ``vehicle_magnetometer`` is calibrated too; the bias states therefore model the
  *residual* hard iron after that calibration, which is why their prior is a few
  percent of the field rather than the raw offsets.

**Heading-only fusion** (``mag``, at most ``mag.max_rate_hz``)

* The bias-corrected body field is levelled with the current roll and pitch (R_b/nv of
  eq. 2.35 with yaw = 0, transposed); its horizontal direction gives magnetic heading;
  the declination of the earth-field states (the WMM's, or ``mag.declination``, until
  3-axis fusion refines it) and a slowly learnt offset turn it into a yaw
  measurement with sigma ``mag.heading_sigma``, chi-square gated at ``mag.gate``.
* After: the heading offset follows yaw (time constant ``offset_tau_s``) while yaw is
  well determined (1-sigma below ``offset_learn_yaw_sigma``), so declination and
  hard-iron errors stop fighting GPS-derived yaw.
* Used on the ground before takeoff, while the field is disturbed, and throughout when
  ``mag.fusion_3d`` is false.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ...sensors import ImuSamples, MagSamples
from .._jit import jit
from ..events import Events
from ..innovation import InnovationLog
from ..model import C_nv_b, angle_first_residual, wrap
from ..packing import (
    P_GATE_MAG,
    P_GATE_MAG3,
    P_MAG3_PERIOD,
    P_MAG3_SIGMA,
    P_MAG_CHK_INC,
    P_MAG_CHK_STR,
    P_MAG_LEARN_SIGMA,
    P_MAG_PERIOD,
    P_MAG_SIGMA,
    P_MAG_TAU,
    P_TAKEOFF_SPEED,
    P_USE_MAG,
    P_USE_MAG3,
)
from ..state import (
    A_AIRBORNE,
    A_LAST_MAG,
    A_LAST_MAG3,
    A_LAST_VIOLENT,
    A_MAG_OFFSET,
    A_YAW_CONFIRMED,
    E_MB0,
    E_MF0,
    E_PITCH,
    E_ROLL,
    E_YAW,
    I_MB0,
    I_MF0,
    I_MFD,
    I_MFE,
    I_MFN,
    I_PITCH,
    I_ROLL,
    I_VD,
    I_VE,
    I_VN,
    I_YAW,
    K_MAG,
    K_MAG3,
    M_MAX,
    N_ERROR,
)

#: a body-field sample below this norm [gauss] is a dead or disconnected sensor, not a field
MIN_FIELD_NORM = 1e-3


def usable_field(field_b: np.ndarray) -> bool:
    """One body-field sample is finite and above :data:`MIN_FIELD_NORM` (the rule
    :func:`events_from` applies to a whole log)."""
    m = np.asarray(field_b, np.float64).reshape(3)
    return (math.isfinite(m[0]) and math.isfinite(m[1]) and math.isfinite(m[2])
            and math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]) > MIN_FIELD_NORM)


#: the smallest field intensity [gauss] a body-bias prior is scaled from (``mag.bias_sigma_frac``
#: of the field, at least of this): at alignment and at a release of the magnetometer states
MIN_PRIOR_FIELD = 0.25


# ------------------------------------------------------------------ soft iron
def soft_iron_matrix(half_diff: float, xy: float) -> np.ndarray:
    """The soft-iron matrix ``S`` of ``m = S m_true + hard iron`` (body FRD): in the
    body x-y plane ``[[1 + half_diff, xy], [xy, 1 - half_diff]]``, 1 along body z."""
    return np.array([[1.0 + half_diff, xy, 0.0], [xy, 1.0 - half_diff, 0.0], [0.0, 0.0, 1.0]])


@lru_cache(maxsize=8)
def _soft_iron_inverse_t(half_diff: float, xy: float) -> np.ndarray:
    """``(S^-1)^T``, once per parameter pair (the live link corrects every sample)."""
    out = np.linalg.inv(soft_iron_matrix(half_diff, xy)).T
    out.flags.writeable = False
    return out


def remove_soft_iron(field_b: np.ndarray, half_diff: float, xy: float) -> np.ndarray:
    """Body-field samples (n, 3) or one (3,) with the soft iron taken out: ``S^-1 m``
    (:func:`soft_iron_matrix`). The hard iron then reads ``S^-1 b``, still a constant
    body-frame bias for the bias states. With both terms 0 the samples are returned
    as they are."""
    if half_diff == 0.0 and xy == 0.0:
        return field_b
    return np.asarray(field_b, np.float64) @ _soft_iron_inverse_t(float(half_diff), float(xy))


def without_soft_iron(mag: MagSamples | None, half_diff: float, xy: float) -> MagSamples | None:
    """A log's magnetometer samples with :func:`remove_soft_iron` applied (the same
    object when there is none to remove)."""
    if mag is None or (half_diff == 0.0 and xy == 0.0):
        return mag
    from dataclasses import replace

    return replace(mag, field_b=remove_soft_iron(mag.field_b, half_diff, xy))


# ------------------------------------------------------------------ lag
def compensate_lag(field_b: np.ndarray, gyro: np.ndarray, delay_s: float) -> np.ndarray:
    """Body-field samples ``field_b`` (n, 3) that are ``delay_s`` older than their time
    stamps, turned to the body attitude at the stamp, at body rates ``gyro`` (n, 3)
    [rad/s].

    The field is fixed in the earth, so in the body frame it turns against the body:
    dm_b/dt = -omega x m_b. Over the lag at a constant rate that is the rotation by the
    vector -omega * delay (scipy's ``Rotation.from_rotvec``); to first order
    m + delay * (m x omega). The hard-iron bias turns with the body and should not be
    turned; it is a few percent of the field, so the error that leaves
    (delay * |omega| * |b|) is under 1 mgauss at 1 rad/s. With ``delay_s`` 0 the
    samples are returned unchanged."""
    m = np.asarray(field_b, np.float64).reshape(-1, 3)
    if delay_s == 0.0:
        return m
    # imported here: scipy.spatial costs 0.35 s at start-up, and only a lag needs it
    from scipy.spatial.transform import Rotation

    phi = -np.asarray(gyro, np.float64).reshape(-1, 3) * delay_s
    return Rotation.from_rotvec(np.where(np.isfinite(phi), phi, 0.0)).apply(m).reshape(-1, 3)


def rate_at(imu: ImuSamples, t_us: np.ndarray) -> np.ndarray:
    """The body rate of the IMU sample each of ``t_us`` is fused at: the first at or
    after it (the step a replay or a live link processes it after; the last sample
    for a stamp past the end)."""
    j = np.minimum(np.searchsorted(imu.t_us, t_us, side="left"), len(imu) - 1)
    return np.asarray(imu.gyro, np.float64)[j]


def events(mag: MagSamples | None, imu: ImuSamples | None = None, delay_s: float = 0.0) -> Events:
    """The events of a log's samples, each turned forward over the lag ``delay_s``
    (``mag.delay_s``) at the body rate of ``imu`` (:func:`compensate_lag`)."""
    if mag is None or len(mag) == 0:
        return Events.empty()
    field_b = mag.field_b
    if delay_s != 0.0 and imu is not None and len(imu):
        field_b = compensate_lag(field_b, rate_at(imu, mag.t_us), delay_s)
    return events_from(mag.t_us, field_b)


def events_at(t_us: int, field_b: np.ndarray) -> Events:
    """The events of one streamed sample (empty if unusable): :func:`events_from`'s rows
    for one sample, built directly (its array passes cost 90 us a sample, a quarter of
    a streamed IMU step at 50 Hz magnetometer rate). The live link turns them over the
    lag when it fuses them (:func:`at_step`), at the rate :func:`events` takes."""
    if not usable_field(field_b):
        return Events.empty()
    m = np.asarray(field_b, np.float64).reshape(3)
    t = np.full(2, t_us, np.int64)
    return Events(np.array([K_MAG, K_MAG3], np.int64), t, np.stack([m, m]), np.zeros((2, 3)),
                  np.array([1, 3], np.int64), t.copy())


def at_step(kind: int, z: np.ndarray, gyro: np.ndarray, delay_s: float) -> np.ndarray:
    """A streamed event's measurement as the step fusing it takes it: a magnetometer
    sample turned over the lag ``delay_s`` at ``gyro``, the rate of that step's IMU
    sample (:func:`events` does the same for a log); any other event as it is."""
    if delay_s == 0.0 or (kind != K_MAG and kind != K_MAG3):
        return z
    return compensate_lag(z, gyro, delay_s).reshape(np.shape(z))


def usable_fields(field_b: np.ndarray) -> np.ndarray:
    """Which samples of ``field_b`` (n, 3) are finite with a norm above
    :data:`MIN_FIELD_NORM` (:func:`usable_field` for a whole log)."""
    return np.all(np.isfinite(field_b), axis=1) & (np.linalg.norm(field_b, axis=1) > MIN_FIELD_NORM)


def events_from(t_us: np.ndarray, field_b: np.ndarray) -> Events:
    """Every finite body-frame field sample with a usable norm, once for each of the two
    magnetometer sources (heading and 3-axis: which one fuses it is decided in the
    filter)."""
    n = t_us.shape[0]
    ok = usable_fields(field_b)
    one = Events(np.full(n, K_MAG, np.int64), t_us, field_b, np.zeros((n, 3)), np.ones(n, np.int64)).select(ok)
    m = len(one)
    three = Events(np.full(m, K_MAG3, np.int64), one.t_us, one.z, np.zeros((m, 3)), np.full(m, 3, np.int64))
    return Events.concat([one, three])


# ------------------------------------------------------------------ geometry
@jit
def magnetic_heading(x: np.ndarray, m_b: np.ndarray) -> float:
    """Tilt-compensated magnetic heading [rad] of body field ``m_b`` at the state's roll/pitch."""
    c = C_nv_b(x[I_ROLL], x[I_PITCH], 0.0)
    m_l = c @ m_b
    return -math.atan2(m_l[1], m_l[0])


@jit
def corrected_field(x: np.ndarray, m_b: np.ndarray) -> np.ndarray:
    """The body field minus the estimated bias (hard iron)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = m_b[i] - x[I_MB0 + i]
    return out


@jit
def field_declination(x: np.ndarray) -> float:
    """Declination [rad, east positive] of the estimated earth field."""
    return math.atan2(x[I_MFE], x[I_MFN])


@jit
def field_model(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted body field ``R_b/nv m_n + b`` and its Jacobian over the error state
    (M_MAX x N_ERROR: roll, pitch, yaw, earth field, bias)."""
    r, pt, y = x[I_ROLL], x[I_PITCH], x[I_YAW]
    sr, cr = math.sin(r), math.cos(r)
    sp, cp = math.sin(pt), math.cos(pt)
    sy, cy = math.sin(y), math.cos(y)
    c = C_nv_b(r, pt, y)  # body -> NED; its transpose is R_b/nv
    # derivatives of C_nv_b with respect to roll, pitch and yaw
    dr = np.zeros((3, 3))
    dr[0, 1], dr[1, 1], dr[2, 1] = cr * sp * cy + sr * sy, cr * sp * sy - sr * cy, cr * cp
    dr[0, 2], dr[1, 2], dr[2, 2] = -sr * sp * cy + cr * sy, -sr * sp * sy - cr * cy, -sr * cp
    dp = np.zeros((3, 3))
    dp[0, 0], dp[1, 0], dp[2, 0] = -sp * cy, -sp * sy, -cp
    dp[0, 1], dp[1, 1], dp[2, 1] = sr * cp * cy, sr * cp * sy, -sr * sp
    dp[0, 2], dp[1, 2], dp[2, 2] = cr * cp * cy, cr * cp * sy, -cr * sp
    dy = np.zeros((3, 3))
    dy[0, 0], dy[1, 0] = -cp * sy, cp * cy
    dy[0, 1], dy[1, 1] = -sr * sp * sy - cr * cy, sr * sp * cy - cr * sy
    dy[0, 2], dy[1, 2] = -cr * sp * sy + sr * cy, cr * sp * cy + sr * sy
    z = np.zeros(M_MAX)
    h = np.zeros((M_MAX, N_ERROR))
    for i in range(3):
        s, a, b, d = x[I_MB0 + i], 0.0, 0.0, 0.0
        for j in range(3):
            mj = x[I_MF0 + j]
            s += c[j, i] * mj
            a += dr[j, i] * mj
            b += dp[j, i] * mj
            d += dy[j, i] * mj
            h[i, E_MF0 + j] = c[j, i]
        z[i] = s
        h[i, E_ROLL], h[i, E_PITCH], h[i, E_YAW] = a, b, d
        h[i, E_MB0 + i] = 1.0
    return z, h


@jit
def heading_model(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted yaw and its Jacobian (1 x N_ERROR in a 3 x N_ERROR frame)."""
    z = np.zeros(M_MAX)
    h = np.zeros((M_MAX, N_ERROR))
    z[0] = x[I_YAW]
    h[0, E_YAW] = 1.0
    return z, h


@jit
def holds_tilt(aux: np.ndarray) -> bool:
    """3-axis updates leave roll and pitch alone until the EKF-GSF has confirmed the
    yaw (``aux[A_YAW_CONFIRMED]``), and whenever it disagrees. Tilt is observed well by
    GPS velocity and the accelerometers; a compass mounted the wrong way passes the
    field checks, and its updates would tilt the attitude with a small sigma -- a wrong
    tilt then turns GPS velocity innovations into yaw errors after the yaw reset. Roll
    and pitch stay in H, so their uncertainty is in S (a Schmidt update). Once the
    yaw is confirmed, the field corrects tilt too, as in EKF2 and EKF3."""
    return aux[A_YAW_CONFIRMED] == 0.0

# ------------------------------------------------------------ mode control
#: after a violent IMU step (an impact, a tumble) the attitude is too poorly known to
#: read a heading or a field through it: no magnetometer fusion for this long [s]
AFTER_VIOLENT_S = 10.0


@jit
def violent_hold(t_s: float, aux: np.ndarray) -> bool:
    """True for :data:`AFTER_VIOLENT_S` after a violent IMU step (an impact, a tumble:
    :func:`strapnav.ekf.step.violent`); it also drops the airborne latch, so 3-axis
    fusion waits for a new takeoff after the hold."""
    if t_s - aux[A_LAST_VIOLENT] < AFTER_VIOLENT_S:
        aux[A_AIRBORNE] = 0.0
        return True
    return False


@jit
def airborne(x: np.ndarray, aux: np.ndarray, t_s: float, p: np.ndarray) -> bool:
    """True once the speed has exceeded ``mag.takeoff_speed`` (latched in aux): before
    that, on the ground, only heading is fused (nearby iron, EKF2's rule). A violent
    IMU step (an impact: :func:`strapnav.ekf.step.violent`) drops the latch, and it is
    not taken again for :data:`AFTER_VIOLENT_S`: a crashed vehicle is on the ground,
    among whatever iron it hit, with an attitude the filter knows poorly."""
    if violent_hold(t_s, aux):
        return False
    if aux[A_AIRBORNE] == 0.0:
        v2 = x[I_VN] ** 2 + x[I_VE] ** 2 + x[I_VD] ** 2
        if v2 > p[P_TAKEOFF_SPEED] ** 2:
            aux[A_AIRBORNE] = 1.0
    return aux[A_AIRBORNE] != 0.0


@jit
def field_consistent(x: np.ndarray, m_b: np.ndarray, p: np.ndarray) -> bool:
    """The bias-corrected field matches the estimated earth field in norm and
    inclination (else it is disturbed: heading-only fusion)."""
    mc = corrected_field(x, m_b)
    mn, me, md = x[I_MFN], x[I_MFE], x[I_MFD]
    f_est = math.sqrt(mn * mn + me * me + md * md)
    f_meas = math.sqrt(mc[0] ** 2 + mc[1] ** 2 + mc[2] ** 2)
    if abs(f_meas - f_est) > p[P_MAG_CHK_STR]:
        return False
    # levelled field (R_b/nv^T with yaw 0, eq. 2.35): only its down part and the
    # horizontal norm matter, written out (no BLAS call for a 3-vector)
    sr, cr = math.sin(x[I_ROLL]), math.cos(x[I_ROLL])
    sp, cp = math.sin(x[I_PITCH]), math.cos(x[I_PITCH])
    m_d = -sp * mc[0] + sr * cp * mc[1] + cr * cp * mc[2]
    inc_meas = math.asin(max(-1.0, min(1.0, m_d / f_meas))) if f_meas > 0.0 else 0.0
    inc_est = math.atan2(md, math.hypot(mn, me))
    return abs(inc_meas - inc_est) <= p[P_MAG_CHK_INC]


@jit
def use_3d(x: np.ndarray, aux: np.ndarray, m_b: np.ndarray, t_s: float, p: np.ndarray) -> bool:
    """The automatic mode: does this sample go to 3-axis fusion?"""
    if p[P_USE_MAG] == 0.0 or p[P_USE_MAG3] == 0.0:
        return False
    if not airborne(x, aux, t_s, p):
        return False
    return field_consistent(x, m_b, p)


# ------------------------------------------------------------------ heading
@jit
def due(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    held = violent_hold(t_s, aux)  # first: it drops the latch even when rate-limited
    return p[P_USE_MAG] != 0.0 and t_s - aux[A_LAST_MAG] >= p[P_MAG_PERIOD] - 1e-9 and not held


@jit
def mark(t_s: float, aux: np.ndarray) -> None:
    """Rate-limit clock: a sample was used at ``t_s``."""
    aux[A_LAST_MAG] = t_s


@jit
def measure(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    z = np.zeros(M_MAX)
    R = np.zeros((M_MAX, M_MAX))
    zp, H = heading_model(x_eval)
    if use_3d(x, aux, z_in, t_s, p):
        # the 3-axis source takes this sample; the rate-limit clock still ticks (as the
        # kernel's pre-pass ticks it), so both engines skip the same samples
        mark(t_s, aux)
        return False, z, zp, H, R, 0.0, 0
    heading = magnetic_heading(x, corrected_field(x, z_in))
    z[0] = wrap(heading + field_declination(x) + aux[A_MAG_OFFSET])
    R[0, 0] = p[P_MAG_SIGMA] ** 2
    return True, z, zp, H, R, p[P_GATE_MAG], 1


#: the innovation: its first component is an angle
residual = angle_first_residual


@jit
def after(
    accepted: bool, x: np.ndarray, P: np.ndarray, z: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray,
) -> bool:
    mark(t_s, aux)
    tau = p[P_MAG_TAU]
    if tau > 0.0 and math.sqrt(P[E_YAW, E_YAW]) < p[P_MAG_LEARN_SIGMA]:
        err = wrap(x[I_YAW] - z[0])
        aux[A_MAG_OFFSET] = wrap(aux[A_MAG_OFFSET] + min(1.0, p[P_MAG_PERIOD] / tau) * err)
    return False


# ------------------------------------------------------------------- 3-axis
@jit
def due3(t_s: float, aux: np.ndarray, p: np.ndarray) -> bool:
    held = violent_hold(t_s, aux)
    return (p[P_USE_MAG] != 0.0 and p[P_USE_MAG3] != 0.0 and t_s - aux[A_LAST_MAG3] >= p[P_MAG3_PERIOD] - 1e-9
            and not held)


@jit
def mark3(t_s: float, aux: np.ndarray) -> None:
    aux[A_LAST_MAG3] = t_s


@jit
def measure3(
    x: np.ndarray, P: np.ndarray, x_eval: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray
) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, int]:
    z = np.zeros(M_MAX)
    R = np.zeros((M_MAX, M_MAX))
    zp, H = field_model(x)
    if not use_3d(x, aux, z_in, t_s, p):
        mark3(t_s, aux)  # heading-only for this sample (see measure)
        return False, z, zp, H, R, 0.0, 0
    for i in range(3):
        z[i] = z_in[i]
        R[i, i] = p[P_MAG3_SIGMA] ** 2
    return True, z, zp, H, R, p[P_GATE_MAG3], 3


@jit
def nis3_unfused(x: np.ndarray, P: np.ndarray, aux: np.ndarray, z_in: np.ndarray, t_s: float,
                 p: np.ndarray) -> float:
    """NIS per dof of a sample the 3-axis source would take, against the current state,
    without fusing it (nan when the automatic mode would not take it: on the ground, or
    the field off the model). The yaw watch uses it to see whether a magnetometer it
    switched off is healthy again (:func:`strapnav.ekf.step.mag_probation`)."""
    if not use_3d(x, aux, z_in, t_s, p):
        return math.nan
    zp, H = field_model(x)
    S = H[:3] @ P @ H[:3].T
    y = np.zeros(3)
    for i in range(3):
        S[i, i] += p[P_MAG3_SIGMA] ** 2
        y[i] = z_in[i] - zp[i]
    return float(y @ np.linalg.solve(S, y)) / 3.0


@jit
def after3(
    accepted: bool, x: np.ndarray, P: np.ndarray, z: np.ndarray, z_in: np.ndarray, r_in: np.ndarray,
    dim: int, t_s: float, aux: np.ndarray, p: np.ndarray, ref_e: np.ndarray, c_ref: np.ndarray,
) -> bool:
    mark3(t_s, aux)
    return False


# ------------------------------------------------------------ lag from a run
#: :func:`measured_lag` needs at least this many accepted 3-axis updates ...
LAG_MIN_UPDATES = 50
#: ... and its lag's 1-sigma below this [s] (enough rotation to see it)
LAG_MAX_SIGMA_S = 0.01


def measured_lag(innovations: InnovationLog, imu: ImuSamples) -> tuple[float, float] | None:
    """(lag [s], its 1-sigma) that the 3-axis innovations of a run still show, or None
    when the run has too few of them or too little rotation to tell.

    A sample ``tau`` older than its stamp differs from the field predicted at the stamp
    by about ``tau * (omega x m_pred)`` (:func:`compensate_lag`); the lag is the least-
    squares fit of the innovations to that, over every accepted ``mag3d`` update, with
    ``omega`` the rate of the IMU sample fusing it (:func:`rate_at`). A run that
    already compensates a lag shows what is left of it: the log's lag is the
    compensated one plus this."""
    sel = (innovations.kind == K_MAG3) & innovations.used & innovations.accepted
    if int(sel.sum()) < LAG_MIN_UPDATES or imu is None or len(imu) == 0:
        return None
    y = (innovations.z - innovations.z_pred)[sel]
    a = np.cross(rate_at(imu, innovations.t_us[sel]), innovations.z_pred[sel])
    ok = np.all(np.isfinite(y), axis=1) & np.all(np.isfinite(a), axis=1)
    a, y = a[ok].ravel(), y[ok].ravel()
    aa = float(a @ a)
    if y.shape[0] < 3 * LAG_MIN_UPDATES or aa <= 0.0:
        return None
    tau = float(a @ y) / aa
    resid = y - tau * a
    sigma = math.sqrt(float(resid @ resid) / (y.shape[0] - 1) / aa)
    if not sigma < LAG_MAX_SIGMA_S:
        return None
    return tau, sigma
