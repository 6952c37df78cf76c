"""Flight simulator: full-physics truth and sensor error models.

Truth physics (every equation used; ``e`` ECEF, ``nv`` vehicle-carried NED, ``b`` body,
``loc`` the origin's fixed local NED frame in which the trajectory is scripted)
----------------------------------------------------------------------------------
1. Trajectory ``p_loc(t), v_loc(t), a_loc(t)``: exact smooth functions
   (:mod:`strapnav.sim.trajectory`).
2. ECEF: ``r_e = r_e,ref + R_n/e,ref^T p_loc`` (eq. 2.23 inverted; the frame ``loc`` is
   fixed to the earth, so ``v_e = R_n/e,ref^T v_loc`` and ``a_e = R_n/e,ref^T a_loc``
   exactly). Geodetic ``(lat, lon, h) = ecef_to_geodetic(r_e)`` (exact inverse of 2.22).
3. Vehicle-carried NED velocity ``v_nv = R_n/e(lat, lon) v_e`` (eq. 2.24 at the vehicle).
4. Specific force (what an ideal accelerometer measures): from Newton's law in the
   rotating ECEF frame, ``a_e = f_e + g_e - 2 Omega_ie x v_e`` with ``g_e`` gravity
   *including* the centrifugal term, taken as WGS84 normal gravity along the
   ellipsoid normal (:func:`strapnav.earth.normal_gravity`), so
   ``f_nv = R_n/e (a_e + 2 Omega_ie x v_e) - [0, 0, g(lat, h)]`` and
   ``f_b = R_b/nv f_nv`` (eqs. 2.34, 2.35), ``Omega_ie = [0, 0, OMEGA_E]`` in ECEF.
5. Attitude: Euler angles relative to ``nv`` from the scenario's attitude law (thrust
   or coordinated-flight aligned with ``f_nv``); their time derivatives come from an
   8th-order central difference (step 1 ms) of the whole pipeline 1-5, accurate to
   ~1e-12 rad/s.
6. Gyro (ideal): ``omega_ib^b = omega_nv,b^b + R_b/nv (omega_ie^n + omega_en^n)`` with
   ``omega_nv,b^b = S(euler) d(euler)/dt`` (eqs. 2.36, 2.37), earth rate
   ``omega_ie^n = OMEGA_E [cos lat, 0, -sin lat]`` and transport rate
   ``omega_en^n = [v_E/(N+h), -v_N/(M+h), -v_E tan(lat)/(N+h)]`` (M, N: eqs. 2.6, 2.7).
   IMU samples are instantaneous values at the sample times (as HIGHRES_IMU and
   ArduPilot's IMU messages report), not averages over the interval.

The filter's seed model (eqs. 2.28-2.30, no earth rate or Coriolis) therefore meets a
real model error, as in flight.

Sensor models (parameters in :class:`SimErrors`)
-------------------------------------------------
* IMU: ``y = x + b(t) + w``; ``b(t) = b0 + random walk``, ``b0 ~ N(0, sigma_turn_on^2)``
  per axis, ``b_{k+1} = b_k + q sqrt(dt) n_k``; white ``w_k ~ N(0, N^2 f_s)`` where ``N``
  is the noise density (so the integrated noise grows as ``N sqrt(T)`` and the Allan
  deviation at 1 s is ``N``).
* GPS (per NED axis): position error = first-order Gauss-Markov ``x_{k+1} =
  exp(-dt/tau) x_k + sigma sqrt(1 - exp(-2 dt/tau)) n_k`` started stationary, plus white;
  velocity error white. Reported ``hacc``/``vacc`` = ``sqrt(white^2 + gm^2)`` of the
  horizontal/vertical axes (1-σ per axis), ``sacc`` = velocity white σ. By default the
  fix is valid at its time stamp (no latency); with ``gps_delay_s = d`` a fix valid at
  ``t`` (on the GPS rate grid) is stamped ``t + d``, i.e. the receiver reports late as
  real ones do (``truth.gps_t_us`` stays the time of validity). Heights are ellipsoidal
  (``alt_ref = "ellipsoid"``).
* Magnetometer: ``m_s = Rz(r(t))^T (S R_b/nv (m_n + d_n(t)) + hard_iron) + w`` with the
  earth field ``m_n = F [cos I cos D, cos I sin D, sin I]`` (defaults ~ WMM2020 for
  Zurich: F = 0.48 gauss, inclination I = 63 deg, declination D = 3 deg), a fixed
  hard-iron vector (``~ N(0, sigma^2)`` per axis, or a set percentage of ``F`` in a
  random direction, or given), a symmetric soft-iron matrix ``S`` (identity unless
  set), white noise (σ per sample) and, if set, a time-correlated error (a
  first-order Gauss-Markov process per axis, :func:`gauss_markov`). A disturbance adds
  ``d_n = (Rz(-a(t)) - I) m_n``, which turns the horizontal field by ``-a`` about
  down, so a compass is off by ``+a`` (``a(t)`` a smooth-edged pulse). A failure
  turns the sensor's axes by ``r`` about body z from its start on (a wrong
  orientation: a persisting heading step ``r``). ``Rz(x)`` is the rotation by ``x``
  about z (north towards east).
* Wind (fixed wing): a constant air-mass velocity ``w``; air velocity ``v - w``. In the
  air the heading is the air velocity's azimuth (zero sideslip), so heading minus
  course is the crab angle; the flight-path angle is taken relative to the air.
* Barometer: ISA pressure (inverse of :func:`strapnav.sensors.pressure_altitude`) at
  the pressure altitude ``h + offset + drift(t) + w``, drift a random walk, w white (σ
  per sample, metres).

All random streams come from ``numpy.random.SeedSequence(seed)`` children, one per
sensor, so e.g. turning the magnetometer off leaves the IMU noise unchanged.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import earth, frames
from ..errors import InputError
from ..sensors import BaroSamples, GpsSamples, ImuSamples, MagSamples, SensorLog
from . import trajectory as trj
from .profiles import smoothstep

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

SCENARIOS = ("multirotor", "fixedwing", "outage")
DEFAULT_DURATION_S = {"multirotor": 180.0, "fixedwing": 240.0, "outage": 180.0}
#: default GPS outage of the "outage" scenario, seconds after the start
DEFAULT_OUTAGE_S = (90.0, 120.0)
#: default origin: Zurich (ETH Hoenggerberg area) [rad, rad, m ellipsoidal]
DEFAULT_ORIGIN_LLH = (float(np.radians(47.3977)), float(np.radians(8.5456)), 488.0)
#: boot-clock time of the first sample [us]
T0_US = 1_000_000
_FD_H = 1e-3
_FD_C = (4.0 / 5.0, -1.0 / 5.0, 4.0 / 105.0, -1.0 / 280.0)


@dataclass(frozen=True)
class SimErrors:
    """Sensor error parameters (all 1-σ; defaults are a consumer-grade autopilot)."""

    #: accelerometer white noise density [m/s^2/sqrt(Hz)] (velocity random walk)
    accel_noise: float = 0.02
    #: gyro white noise density [rad/s/sqrt(Hz)] (~0.11 deg/s/sqrt(Hz), angle random walk)
    gyro_noise: float = 0.002
    #: accelerometer turn-on bias per axis [m/s^2]
    accel_bias_sigma: float = 0.1
    #: gyro turn-on bias per axis [rad/s] (~0.17 deg/s)
    gyro_bias_sigma: float = 0.003
    #: accelerometer bias random walk [m/s^3/sqrt(Hz)]
    accel_bias_walk: float = 3e-4
    #: gyro bias random walk [rad/s^2/sqrt(Hz)]
    gyro_bias_walk: float = 1e-5
    #: GPS white position error per horizontal axis / vertical [m]
    gps_pos_white_h: float = 0.3
    gps_pos_white_v: float = 0.5
    #: GPS Gauss-Markov position error per horizontal axis / vertical [m], and its
    #: correlation time [s]
    gps_pos_gm_h: float = 0.8
    gps_pos_gm_v: float = 1.5
    gps_pos_gm_tau_s: float = 30.0
    #: GPS velocity white error per axis (N, E, D) [m/s]
    gps_vel_white: float = 0.1
    #: satellites in view reported with every fix
    gps_nsats: int = 14
    #: earth magnetic field: total intensity [gauss], inclination and declination [deg].
    #: The declination is the WMM's at the default origin (WMM2025 at 2025.0, the year
    #: the filter takes for a log without a date: 3.42 deg; a tlog written with the
    #: default epoch, 2024-06-01, gets 3.48 deg from it), so a flight has no WMM
    #: declination error unless one is asked for: set another value, e.g. 4.42 for 1 deg
    mag_field_gauss: float = 0.48
    mag_inclination_deg: float = 63.0
    mag_declination_deg: float = 3.42
    #: magnetometer hard-iron offset per body axis [gauss] (drawn once per flight)
    mag_hard_iron_sigma: float = 0.02
    #: hard-iron size as a percentage of the field intensity: when set, the offset has
    #: exactly this norm (its direction is the random draw's); overrides the sigma
    mag_hard_iron_pct: float | None = None
    #: explicit hard-iron vector [gauss] in body axes; overrides both of the above
    mag_hard_iron_b: tuple[float, float, float] | None = None
    #: soft iron: the symmetric matrix ``S`` (xx, yy, zz, xy, xz, yz) in
    #: ``m_b = S R_b/nv m_n + hard_iron``; None = identity (no soft iron)
    mag_soft_iron: tuple[float, float, float, float, float, float] | None = None
    #: magnetic disturbance: an added field that rotates the horizontal earth field so
    #: that a compass heading is off by this angle [deg] (positive: reads clockwise of
    #: true), from ``start`` for ``duration`` seconds after the start, with smooth ramps
    #: of ``ramp`` seconds inside that window; 0 = none
    mag_disturbance_deg: float = 0.0
    mag_disturbance_start_s: float = 20.0
    mag_disturbance_duration_s: float = 20.0
    mag_disturbance_ramp_s: float = 1.0
    #: magnetometer failure: from this time [s after the start] on, the sensor reads as
    #: if mounted rotated by ``mag_failure_deg`` about body z (a wrong compass
    #: orientation): a persisting heading step of that angle; None = no failure
    mag_failure_s: float | None = None
    mag_failure_deg: float = 45.0
    #: magnetometer white noise per sample [gauss]
    mag_noise: float = 0.002
    #: time-correlated magnetometer error per body axis: a first-order Gauss-Markov
    #: process of this 1-sigma [gauss] and correlation time [s] (motor interference,
    #: wiring, the soft iron that moves with the throttle). The shared real logs' 3-axis
    #: innovations are like 0.004-0.014 gauss with a lag-one-second correlation of
    #: 0.19-0.77 (about 1-4 s); 0 = none
    mag_gm_sigma: float = 0.0
    mag_gm_tau_s: float = 2.0
    #: barometer white noise per sample, as altitude [m]
    baro_noise_m: float = 0.3
    #: barometer altitude drift, a random walk [m/sqrt(s)]
    baro_drift_m_per_sqrt_s: float = 0.02
    #: constant pressure-altitude offset from the ellipsoidal height [m] (weather/geoid)
    baro_offset_m: float = 0.0
    #: board temperature reported with baro samples [deg C]
    temperature_c: float = 25.0

    @property
    def gps_hacc(self) -> float:
        return float(np.hypot(self.gps_pos_white_h, self.gps_pos_gm_h))

    @property
    def gps_vacc(self) -> float:
        return float(np.hypot(self.gps_pos_white_v, self.gps_pos_gm_v))

    def mag_field_ned(self) -> F64:
        i, d = np.radians(self.mag_inclination_deg), np.radians(self.mag_declination_deg)
        return self.mag_field_gauss * np.array([np.cos(i) * np.cos(d), np.cos(i) * np.sin(d), np.sin(i)])

    def soft_iron_matrix(self) -> F64:
        """The soft-iron matrix ``S`` (3x3, symmetric; identity when not set)."""
        if self.mag_soft_iron is None:
            return np.eye(3)
        xx, yy, zz, xy, xz, yz = (float(v) for v in self.mag_soft_iron)
        return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])

    def mag_disturbance_angle(self, tau: F64) -> F64:
        """Heading error [rad] the disturbance causes at ``tau`` (s after the start)."""
        tau = np.asarray(tau, dtype=np.float64)
        if self.mag_disturbance_deg == 0.0:
            return np.zeros_like(tau)
        t0, dur = self.mag_disturbance_start_s, self.mag_disturbance_duration_s
        ramp = min(self.mag_disturbance_ramp_s, 0.5 * dur)
        env = smoothstep((tau - t0) / ramp) - smoothstep((tau - (t0 + dur - ramp)) / ramp)
        return np.radians(self.mag_disturbance_deg) * env

    def mag_rotation_angle(self, tau: F64) -> F64:
        """Sensor rotation about body z [rad] of the failure at ``tau``."""
        tau = np.asarray(tau, dtype=np.float64)
        if self.mag_failure_s is None:
            return np.zeros_like(tau)
        return np.where(tau >= self.mag_failure_s, np.radians(self.mag_failure_deg), 0.0)

    def validate(self) -> None:
        """Raise :class:`InputError` for magnetometer settings out of range."""
        if self.mag_hard_iron_pct is not None:
            _check("hard iron %", self.mag_hard_iron_pct, 0.0, 100.0)
        if self.mag_hard_iron_b is not None:
            hb = np.asarray(self.mag_hard_iron_b, dtype=np.float64)
            if hb.shape != (3,) or not np.all(np.isfinite(hb)) or np.abs(hb).max() > 10.0:
                raise InputError(f"sim: hard iron must be 3 finite numbers [gauss], got {self.mag_hard_iron_b}")
        if self.mag_soft_iron is not None:
            si = np.asarray(self.mag_soft_iron, dtype=np.float64)
            if si.shape != (6,) or not np.all(np.isfinite(si)):
                raise InputError(f"sim: soft iron must be 6 numbers (xx yy zz xy xz yz), got {self.mag_soft_iron}")
            ev = np.linalg.eigvalsh(self.soft_iron_matrix())
            if ev.min() < 0.2 or ev.max() > 5.0:
                raise InputError(f"sim: soft-iron matrix must be positive definite with eigenvalues in "
                                 f"[0.2, 5], got {', '.join(f'{v:.3g}' for v in ev)}")  # fmt: skip
        if self.mag_disturbance_deg != 0.0:
            _check("disturbance angle", self.mag_disturbance_deg, -180.0, 180.0)
            _check("disturbance start", self.mag_disturbance_start_s, 0.0, 7200.0)
            _check("disturbance duration", self.mag_disturbance_duration_s, 0.01, 7200.0)
            _check("disturbance ramp", self.mag_disturbance_ramp_s, 0.0 + 1e-3, 60.0)
        if self.mag_failure_s is not None:
            _check("failure time", self.mag_failure_s, 0.0, 7200.0)
            _check("failure angle", self.mag_failure_deg, -180.0, 180.0)
        if self.mag_gm_sigma != 0.0:
            _check("correlated magnetometer error sigma", self.mag_gm_sigma, 0.0, 1.0)
            _check("correlated magnetometer error time", self.mag_gm_tau_s, 0.01, 3600.0)


def gauss_markov(n: int, dt: float, sigma: float, tau: float, rng: np.random.Generator) -> F64:
    """``n`` samples, ``dt`` apart, of three independent stationary first-order
    Gauss-Markov processes of 1-sigma ``sigma`` and correlation time ``tau``:
    ``x[k] = a x[k-1] + sqrt(1 - a^2) sigma w[k]`` with ``a = exp(-dt / tau)``, the
    first sample drawn from the stationary distribution (scipy's ``lfilter``)."""
    from scipy.signal import lfilter

    a = math.exp(-dt / tau)
    w = rng.standard_normal((n, 3))
    x0 = sigma * w[:1]
    if n == 1:
        return x0
    rest = lfilter([math.sqrt(1.0 - a * a) * sigma], [1.0, -a], w[1:], axis=0, zi=a * x0)[0]
    return np.concatenate([x0, rest])


@dataclass
class SimTruth:
    """True state at the IMU sample times, and the sensor error realisations."""

    t_us: I64
    llh: F64  # (n,3) geodetic lat, lon [rad], ellipsoidal h [m]
    ned: F64  # (n,3) position in the origin's local NED frame [m]
    vel_ned: F64  # (n,3) vehicle-carried NED velocity [m/s]
    euler: F64  # (n,3) roll, pitch, yaw [rad], Z-Y-X relative to vehicle-carried NED
    accel_bias: F64  # (n,3) [m/s^2]
    gyro_bias: F64  # (n,3) [rad/s]
    specific_force: F64  # (n,3) noise-free accelerometer f_b [m/s^2]
    angular_rate: F64  # (n,3) noise-free gyro omega_ib^b [rad/s]
    ecef: F64  # (n,3) [m]
    vel_ecef: F64  # (n,3) [m/s]
    origin_llh: F64
    gps_t_us: I64
    gps_valid: NDArray[np.bool_]
    gps_pos_err_ned: F64  # total position error (white + GM) [m], NED
    gps_pos_gm_ned: F64  # its Gauss-Markov part [m]
    gps_vel_err_ned: F64  # [m/s]
    gps_llh: F64  # true position at the fix times
    gps_vel_ned: F64  # true velocity at the fix times
    mag_hard_iron: F64  # (3,) gauss, body
    mag_field_ned: F64  # (3,) gauss
    baro_t_us: I64
    baro_alt_err_m: F64  # pressure altitude minus true ellipsoidal height [m]
    scenario: str = ""
    vehicle: str = ""
    description: str = ""
    errors: SimErrors = field(default_factory=SimErrors)
    outage: tuple[float, float] | None = None
    seed: int = 0
    #: soft-iron matrix S (3x3) of ``m_b = S R_b/nv m_n + hard_iron``
    mag_soft_iron: F64 = field(default_factory=lambda: np.eye(3))
    #: (n,) heading error [rad] of the magnetic disturbance at the IMU times
    mag_disturbance: F64 = field(default_factory=lambda: np.zeros(0))
    #: (n,) sensor rotation about body z [rad] (the magnetometer failure)
    mag_rotation: F64 = field(default_factory=lambda: np.zeros(0))
    #: (3,) wind, velocity of the air mass in the origin's local NED frame [m/s]
    wind_ned: F64 = field(default_factory=lambda: np.zeros(3))
    #: (n,3) velocity relative to the air in vehicle-carried NED (= vel_ned - wind)
    air_vel_ned: F64 = field(default_factory=lambda: np.zeros((0, 3)))


@dataclass
class SimResult:
    """A simulated flight: ``log`` and ``truth``.

    ``log`` holds the samples exactly as the written tlog carries them (float32 IMU,
    mag and pressure; GPS in 1e-7 deg, mm, cm/s, cdeg), so a tlog reader gives the same
    values back, with two differences: ``log.gps.vel_ned`` is the receiver's full NED
    velocity (GPS_RAW_INT carries only speed and course, no vertical velocity), and
    ``log.gps.alt_ref`` is ``"ellipsoid"`` where a reader of GPS_RAW_INT.alt may say
    AMSL (the simulator's geoid undulation is zero, so both are the same number)."""

    log: SensorLog
    truth: SimTruth

    def write_tlog(self, path: str | Path, unix_epoch_start_us: int | None = None) -> int:
        """Write the log as a MAVLink 2 ``.tlog``; returns the byte count."""
        from ..io import tlog_writer as tw

        vt = tw.MAV_TYPE_FIXED_WING if self.truth.vehicle == "fixedwing" else tw.MAV_TYPE_QUADROTOR
        start = tw.DEFAULT_UNIX_EPOCH_START_US if unix_epoch_start_us is None else unix_epoch_start_us
        return tw.write_tlog(path, self.log, vehicle_type=vt, unix_epoch_start_us=start)

    def truth_rows(self, rate_hz: float | None = None) -> I64:
        """Indices of the truth samples written at ``rate_hz`` (all when None)."""
        t = self.truth.t_us
        if rate_hz is None:
            return np.arange(t.size)
        if not rate_hz > 0:
            raise InputError(f"truth rate must be positive, got {rate_hz}")
        grid = np.arange(t[0], t[-1] + 1, round(1e6 / rate_hz), dtype=np.int64)
        idx = np.clip(np.searchsorted(t, grid), 0, t.size - 1)
        return np.unique(idx)

    def write_truth_csv(self, path: str | Path, rate_hz: float | None = None) -> int:
        """Truth CSV: the SPEC §3 columns (``time_s`` on the boot clock; ``alt_m``
        ellipsoidal like the GPS; ``north/east/down`` in the *simulation origin's*
        local NED frame, not the filter's first-fix origin — compare through
        lat/lon/alt), then the origin (constant columns), the true IMU biases, the
        magnetometer's body-frame bias (hard iron, gauss) and soft-iron matrix
        (constant columns), the heading error of the magnetic disturbance and the
        sensor rotation of a magnetometer failure at that time [deg], and the wind
        (north, east, m/s). Returns the number of rows."""
        tr = self.truth
        idx = self.truth_rows(rate_hz)
        head = ["time_s", "lat_deg", "lon_deg", "alt_m", "north_m", "east_m", "down_m",
                "vn_mps", "ve_mps", "vd_mps", "roll_deg", "pitch_deg", "yaw_deg",
                "origin_lat_deg", "origin_lon_deg", "origin_alt_m",
                "accel_bias_x_mps2", "accel_bias_y_mps2", "accel_bias_z_mps2",
                "gyro_bias_x_dps", "gyro_bias_y_dps", "gyro_bias_z_dps",
                "mag_bias_x_gauss", "mag_bias_y_gauss", "mag_bias_z_gauss",
                "mag_soft_xx", "mag_soft_yy", "mag_soft_zz", "mag_soft_xy", "mag_soft_xz",
                "mag_soft_yz", "mag_disturbance_deg", "mag_rotation_deg",
                "wind_n_mps", "wind_e_mps"]  # fmt: skip
        o = tr.origin_llh
        si = tr.mag_soft_iron
        const = [*(f"{x:.6f}" for x in tr.mag_hard_iron),
                 *(f"{x:.6f}" for x in (si[0, 0], si[1, 1], si[2, 2], si[0, 1], si[0, 2], si[1, 2]))]  # fmt: skip
        wind = [f"{tr.wind_ned[0]:.4f}", f"{tr.wind_ned[1]:.4f}"]
        n_all = tr.t_us.size
        dist = np.degrees(tr.mag_disturbance) if tr.mag_disturbance.size == n_all else np.zeros(n_all)
        rot = np.degrees(tr.mag_rotation) if tr.mag_rotation.size == n_all else np.zeros(n_all)
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(head)
            for i in idx:
                lat, lon, h = tr.llh[i]
                e = np.degrees(tr.euler[i])
                w.writerow(
                    [f"{tr.t_us[i] * 1e-6:.6f}", f"{np.degrees(lat):.9f}", f"{np.degrees(lon):.9f}",
                     f"{h:.4f}", *(f"{x:.4f}" for x in tr.ned[i]),
                     *(f"{x:.4f}" for x in tr.vel_ned[i]), *(f"{x:.5f}" for x in e),
                     f"{np.degrees(o[0]):.9f}", f"{np.degrees(o[1]):.9f}", f"{o[2]:.4f}",
                     *(f"{x:.6f}" for x in tr.accel_bias[i]),
                     *(f"{x:.6f}" for x in np.degrees(tr.gyro_bias[i])),
                     *const, f"{dist[i]:.5f}", f"{rot[i]:.5f}", *wind]  # fmt: skip
                )
        return int(idx.size)


# --------------------------------------------------------------------------------------
# physics
# --------------------------------------------------------------------------------------
def _mv(m: F64, v: F64) -> F64:
    return np.einsum("...ij,...j->...i", m, v)


def _state(traj: trj.Trajectory, tau: F64, origin: F64) -> dict[str, F64]:
    """Steps 1-5 of the module docstring at times ``tau`` (seconds from the start)."""
    p, v, a = traj.kinematics(tau)
    c_loc_e = earth.C_n_e(origin[0], origin[1])  # R_n/e at the origin
    r_e = earth.ned_to_ecef(p, origin)
    v_e = v @ c_loc_e  # = R_n/e,ref^T v_loc, row-wise
    a_e = a @ c_loc_e
    llh = earth.ecef_to_geodetic(r_e)
    cne = earth.C_n_e(llh[:, 0], llh[:, 1])
    v_nv = _mv(cne, v_e)
    omega = np.array([0.0, 0.0, earth.OMEGA_E])
    g = earth.normal_gravity(llh[:, 0], llh[:, 2])
    f_nv = _mv(cne, a_e + 2.0 * np.cross(omega, v_e))
    f_nv[:, 2] -= g
    c_nv_loc = cne @ c_loc_e.T
    euler = traj.attitude(tau, f_nv, v, c_nv_loc)
    return {"p": p, "v": v, "r_e": r_e, "v_e": v_e, "llh": llh, "v_nv": v_nv, "f_nv": f_nv,
            "euler": euler, "c_nv_loc": c_nv_loc}  # fmt: skip


def _imu_truth(traj: trj.Trajectory, tau: F64, origin: F64) -> dict[str, F64]:
    st = _state(traj, tau, origin)
    deuler = np.zeros_like(st["euler"])
    for k, c in enumerate(_FD_C, start=1):
        ep = _state(traj, tau + k * _FD_H, origin)["euler"]
        em = _state(traj, tau - k * _FD_H, origin)["euler"]
        deuler += c * (ep - em)
    deuler /= _FD_H
    euler = st["euler"]
    c_b_nv = frames.C_b_nv(euler)
    lat, h = st["llh"][:, 0], st["llh"][:, 2]
    rm = earth.meridian_radius(lat) + h
    rn = earth.prime_vertical_radius(lat) + h
    vn, ve = st["v_nv"][:, 0], st["v_nv"][:, 1]
    w_ie = earth.OMEGA_E * np.stack([np.cos(lat), np.zeros_like(lat), -np.sin(lat)], axis=1)
    w_en = np.stack([ve / rn, -vn / rm, -ve * np.tan(lat) / rn], axis=1)
    st["gyro"] = _mv(frames.S_matrix(euler), deuler) + _mv(c_b_nv, w_ie + w_en)
    st["accel"] = _mv(c_b_nv, st["f_nv"])
    return st


# --------------------------------------------------------------------------------------
# sensors
# --------------------------------------------------------------------------------------
def _grid_us(duration_s: float, rate_hz: float) -> I64:
    n = int(np.floor(duration_s * rate_hz + 1e-9)) + 1
    return T0_US + np.round(np.arange(n) * (1e6 / rate_hz)).astype(np.int64)


def _isa_pressure(alt_m: F64) -> F64:
    """Inverse of :func:`strapnav.sensors.pressure_altitude` (ISA troposphere)."""
    return 101325.0 * (1.0 - np.asarray(alt_m) / 44330.769) ** (1.0 / 0.190263)


def _gauss_markov(rng: np.random.Generator, n: int, dt: float, sigma: F64, tau: float) -> F64:
    sigma = np.asarray(sigma, dtype=np.float64)
    phi = np.exp(-dt / tau)
    q = sigma * np.sqrt(1.0 - phi * phi)
    e = np.empty((n, sigma.size))
    e[0] = sigma * rng.standard_normal(sigma.size)
    w = rng.standard_normal((n, sigma.size)) * q
    for k in range(1, n):
        e[k] = phi * e[k - 1] + w[k]
    return e


def _check(name: str, value: float, lo: float, hi: float) -> float:
    if not (np.isfinite(value) and lo <= value <= hi):
        raise InputError(f"sim: {name} must be in [{lo:g}, {hi:g}], got {value:g}")
    return float(value)


def simulate(
    scenario: str = "multirotor",
    *,
    seed: int = 0,
    duration_s: float | None = None,
    imu_rate_hz: float = 200.0,
    gps_rate_hz: float = 5.0,
    errors: SimErrors | None = None,
    outage: tuple[float, float] | None = None,
    with_mag: bool = True,
    with_baro: bool = True,
    mag_rate_hz: float = 50.0,
    baro_rate_hz: float = 20.0,
    origin_llh: tuple[float, float, float] = DEFAULT_ORIGIN_LLH,
    gps_delay_s: float = 0.0,
    wind_ne: tuple[float, float] = (0.0, 0.0),
    mag_lag_s: float = 0.0,
) -> SimResult:
    """Simulate one flight; see the module docstring for the physics and error models.

    ``scenario``: ``"multirotor"`` (default 180 s), ``"fixedwing"`` (240 s) or
    ``"outage"`` (the multirotor with no GPS fix for ``DEFAULT_OUTAGE_S`` = 90-120 s).
    ``outage`` = (start, end) seconds after the start overrides/adds a GPS outage in any
    scenario; during it the receiver keeps reporting, with ``fix_type`` 1 (no fix).
    ``origin_llh`` = (lat rad, lon rad, ellipsoidal h m) of the take-off point, which is
    also the local NED origin of the truth. Magnetometer and barometer samples are
    taken on every ``round(imu_rate/rate)``-th IMU sample. Bad arguments raise
    :class:`~strapnav.errors.InputError`. ``gps_delay_s`` (0-2 s): GPS latency, each fix
    is stamped that long after its time of validity. ``wind_ne`` = (north, east) m/s,
    the velocity of the air mass (fixed wing only, at most 12 m/s): the scripted ground
    track is kept, and once airborne the aircraft flies with zero sideslip relative
    to the air, so its heading differs from its course by the crab angle (on the
    runway it keeps the runway heading; the crab fades in at lift-off). Magnetometer
    errors (hard and soft iron, disturbance, failure) are set in ``errors``
    (:class:`SimErrors`). ``mag_lag_s`` (0-0.5 s): magnetometer latency, each sample is
    stamped that long (rounded to whole IMU steps) after the attitude it was taken at,
    as ArduPilot's compass records are (:data:`strapnav.io.ardupilot.MAG_LAG_S`); the
    samples whose stamp would fall after the flight are dropped.
    """
    if scenario not in SCENARIOS:
        raise InputError(f"sim: unknown scenario {scenario!r} (choose from {', '.join(SCENARIOS)})")
    errors = errors or SimErrors()
    dur = DEFAULT_DURATION_S[scenario] if duration_s is None else float(duration_s)
    _check("duration", dur, 1.0, 7200.0)
    _check("IMU rate", imu_rate_hz, 50.0, 400.0)
    _check("GPS rate", gps_rate_hz, 1.0, 10.0)
    _check("mag rate", mag_rate_hz, 1.0, imu_rate_hz)
    _check("baro rate", baro_rate_hz, 1.0, imu_rate_hz)
    _check("GPS delay", gps_delay_s, 0.0, 2.0)
    _check("magnetometer lag", mag_lag_s, 0.0, 0.5)
    errors.validate()
    wind = np.asarray(wind_ne, dtype=np.float64)
    if wind.shape != (2,) or not np.all(np.isfinite(wind)) or np.hypot(*wind) > 12.0:
        raise InputError(f"sim: wind must be (north, east) m/s with speed <= 12, got {wind_ne}")
    if np.any(wind != 0.0) and scenario != "fixedwing":
        raise InputError("sim: wind is modelled for the fixed wing only (a multirotor has no drag model)")
    if outage is None and scenario == "outage":
        outage = DEFAULT_OUTAGE_S
    if outage is not None:
        o0, o1 = (float(x) for x in outage)
        if not (0.0 <= o0 < o1):
            raise InputError(f"sim: outage must be 0 <= start < end seconds, got {outage}")
        outage = (o0, o1)
    origin = np.asarray(origin_llh, dtype=np.float64)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)) or abs(origin[0]) > np.radians(85):
        raise InputError(f"sim: origin must be (lat rad, lon rad, h m) with |lat| <= 85 deg, got {origin_llh}")

    traj = trj.fixedwing(dur, wind_ne=(float(wind[0]), float(wind[1]))) if scenario == "fixedwing" \
        else trj.multirotor(dur)
    ss = np.random.SeedSequence(int(seed))
    r_imu, r_gps, r_mag, r_baro = (np.random.default_rng(s) for s in ss.spawn(4))

    # ---- IMU ------------------------------------------------------------------
    t_us = _grid_us(dur, imu_rate_hz)
    tau = (t_us - T0_US) * 1e-6
    n = t_us.size
    st = _imu_truth(traj, tau, origin)
    dt = 1.0 / imu_rate_hz
    ba = errors.accel_bias_sigma * r_imu.standard_normal(3) + np.cumsum(
        np.vstack([np.zeros(3), r_imu.standard_normal((n - 1, 3))]), axis=0
    ) * (errors.accel_bias_walk * np.sqrt(dt))
    bg = errors.gyro_bias_sigma * r_imu.standard_normal(3) + np.cumsum(
        np.vstack([np.zeros(3), r_imu.standard_normal((n - 1, 3))]), axis=0
    ) * (errors.gyro_bias_walk * np.sqrt(dt))
    wa = r_imu.standard_normal((n, 3)) * (errors.accel_noise * np.sqrt(imu_rate_hz))
    wg = r_imu.standard_normal((n, 3)) * (errors.gyro_noise * np.sqrt(imu_rate_hz))
    from ..io.tlog_writer import quantize_baro, quantize_f32, quantize_gps

    imu = ImuSamples(t_us=t_us, gyro=quantize_f32(st["gyro"] + bg + wg),
                     accel=quantize_f32(st["accel"] + ba + wa), source="sim")  # fmt: skip

    # ---- GPS ------------------------------------------------------------------
    tg = _grid_us(dur, gps_rate_hz)
    taug = (tg - T0_US) * 1e-6
    ng = tg.size
    sg = _state(traj, taug, origin)
    gm = _gauss_markov(r_gps, ng, 1.0 / gps_rate_hz,
                       np.array([errors.gps_pos_gm_h, errors.gps_pos_gm_h, errors.gps_pos_gm_v]),
                       errors.gps_pos_gm_tau_s)  # fmt: skip
    white = r_gps.standard_normal((ng, 3)) * np.array(
        [errors.gps_pos_white_h, errors.gps_pos_white_h, errors.gps_pos_white_v]
    )
    perr = gm + white
    verr = r_gps.standard_normal((ng, 3)) * errors.gps_vel_white
    llh_g = sg["llh"]
    rm = earth.meridian_radius(llh_g[:, 0]) + llh_g[:, 2]
    rn = earth.prime_vertical_radius(llh_g[:, 0]) + llh_g[:, 2]
    lat_m = llh_g[:, 0] + perr[:, 0] / rm
    lon_m = llh_g[:, 1] + perr[:, 1] / (rn * np.cos(llh_g[:, 0]))
    alt_m = llh_g[:, 2] - perr[:, 2]
    vel_m = sg["v_nv"] + verr
    valid = np.ones(ng, dtype=bool)
    if outage is not None:
        valid = ~((taug >= outage[0]) & (taug < outage[1]))
    nan = np.full(ng, np.nan)
    gps = GpsSamples(
        t_us=tg + np.int64(round(gps_delay_s * 1e6)),
        lat=np.where(valid, lat_m, 0.0),
        lon=np.where(valid, lon_m, 0.0),
        alt_m=np.where(valid, alt_m, 0.0),
        fix_type=np.where(valid, 3, 1).astype(np.int8),
        vel_ned=np.where(valid[:, None], vel_m, np.nan),
        speed=np.where(valid, np.hypot(vel_m[:, 0], vel_m[:, 1]), nan),
        course=np.where(valid, np.mod(np.arctan2(vel_m[:, 1], vel_m[:, 0]), 2 * np.pi), nan),
        hacc=np.where(valid, errors.gps_hacc, nan),
        vacc=np.where(valid, errors.gps_vacc, nan),
        sacc=np.where(valid, errors.gps_vel_white, nan),
        nsats=np.where(valid, errors.gps_nsats, 2).astype(np.int16),
        source="sim",
        alt_ref="ellipsoid",
    )
    gps = quantize_gps(gps)

    # ---- magnetometer -----------------------------------------------------------
    m_n = errors.mag_field_ned()
    draw = r_mag.standard_normal(3)
    hard = errors.mag_hard_iron_sigma * draw
    if errors.mag_hard_iron_pct is not None:
        hard = draw / np.linalg.norm(draw) * (errors.mag_hard_iron_pct / 100.0 * errors.mag_field_gauss)
    if errors.mag_hard_iron_b is not None:
        hard = np.asarray(errors.mag_hard_iron_b, dtype=np.float64).copy()
    soft = errors.soft_iron_matrix()
    dist = errors.mag_disturbance_angle(tau)
    rot = errors.mag_rotation_angle(tau)
    mag = None
    if with_mag:
        im = np.arange(0, n, max(1, round(imu_rate_hz / mag_rate_hz)))
        cb = frames.C_b_nv(st["euler"][im])
        field_n = np.broadcast_to(m_n, (im.size, 3))
        if np.any(dist[im] != 0.0):
            # the added field d_n = (Rz(-a) - I) m_n turns the horizontal field by -a about
            # down, so a compass (nominal declination) reads the heading a too far clockwise
            field_n = _mv(frames.C_int1_nv(dist[im]), field_n)  # = Rz(-a) m_n
        mb = _mv(cb, field_n)
        if errors.mag_soft_iron is not None:
            mb = mb @ soft.T
        mb = mb + hard
        if np.any(rot[im] != 0.0):
            # sensor axes turned by +r about body z: it reads Rz(r)^T m_b = C_int1_nv(r) m_b
            mb = _mv(frames.C_int1_nv(rot[im]), mb)
        mb = mb + errors.mag_noise * r_mag.standard_normal((im.size, 3))
        if errors.mag_gm_sigma > 0.0:
            mb = mb + gauss_markov(im.size, (im[1] - im[0]) / imu_rate_hz if im.size > 1 else 1.0,
                                   errors.mag_gm_sigma, errors.mag_gm_tau_s, r_mag)
        lag = int(round(mag_lag_s * imu_rate_hz))  # in IMU steps
        keep = im + lag < n
        mag = MagSamples(t_us=t_us[im[keep] + lag], field_b=quantize_f32(mb[keep]), source="sim")

    # ---- barometer --------------------------------------------------------------
    ib = np.arange(0, n, max(1, round(imu_rate_hz / baro_rate_hz)))
    nb = ib.size
    dtb = 1.0 / baro_rate_hz
    drift = np.cumsum(r_baro.standard_normal(nb)) * (errors.baro_drift_m_per_sqrt_s * np.sqrt(dtb))
    drift -= drift[0]
    berr = errors.baro_offset_m + drift + errors.baro_noise_m * r_baro.standard_normal(nb)
    baro = None
    if with_baro:
        p = _isa_pressure(st["llh"][ib, 2] + berr)
        baro = quantize_baro(BaroSamples(t_us=t_us[ib], pressure_pa=p,
                                         temperature_c=np.full(nb, errors.temperature_c),
                                         source="sim"))  # fmt: skip

    meta: dict[str, Any] = {
        "format": "sim",
        "scenario": scenario,
        "vehicle": traj.vehicle,
        "description": traj.description,
        "seed": int(seed),
        "imu_rate_hz": imu_rate_hz,
        "gps_rate_hz": gps_rate_hz,
        "outage_s": outage,
        "origin_llh": tuple(float(x) for x in origin),
        "errors": asdict(errors),
        "gps_alt_ref": "ellipsoid",
        "gps_delay_s": float(gps_delay_s),
        "mag_lag_sim_s": float(mag_lag_s),
        "wind_ne": (float(wind[0]), float(wind[1])),
    }
    log = SensorLog(imu=imu, gps=gps, mag=mag, baro=baro, imus=[imu], gpss=[gps],
                    mags=[mag] if mag is not None else [],
                    baros=[baro] if baro is not None else [], meta=meta)  # fmt: skip
    truth = SimTruth(
        t_us=t_us,
        llh=st["llh"],
        ned=st["p"],
        vel_ned=st["v_nv"],
        euler=np.stack([st["euler"][:, 0], st["euler"][:, 1],
                        frames.wrap_pi(st["euler"][:, 2])], axis=1),  # fmt: skip
        accel_bias=ba,
        gyro_bias=bg,
        specific_force=st["accel"],
        angular_rate=st["gyro"],
        ecef=st["r_e"],
        vel_ecef=st["v_e"],
        origin_llh=origin,
        gps_t_us=tg,
        gps_valid=valid,
        gps_pos_err_ned=perr,
        gps_pos_gm_ned=gm,
        gps_vel_err_ned=verr,
        gps_llh=llh_g,
        gps_vel_ned=sg["v_nv"],
        mag_hard_iron=hard,
        mag_field_ned=m_n,
        baro_t_us=t_us[ib],
        baro_alt_err_m=berr,
        scenario=scenario,
        vehicle=traj.vehicle,
        description=traj.description,
        errors=errors,
        outage=outage,
        seed=int(seed),
        mag_soft_iron=soft,
        mag_disturbance=dist,
        mag_rotation=rot,
        wind_ned=np.array([wind[0], wind[1], 0.0]),
        air_vel_ned=st["v_nv"] - _mv(st["c_nv_loc"], np.array([wind[0], wind[1], 0.0])),
    )
    return SimResult(log=log, truth=truth)
