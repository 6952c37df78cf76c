"""Filter parameters: one validated structure, loaded from and saved to TOML.

Every number the filter uses lives here, with its unit in the field name's docs. A
params file holds any subset of the sections and keys below; what it leaves out keeps
its default. Unknown sections or keys, wrong types and out-of-range values are input
errors (exit code 2) that name the file and the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from .errors import InputError


@dataclass
class ImuParams:
    #: accelerometer white noise (velocity random walk) [m/s^2/sqrt(Hz)]
    accel_noise: float = 0.08
    #: gyro white noise (angle random walk) [rad/s/sqrt(Hz)]
    gyro_noise: float = 0.003
    #: accelerometer bias random walk [m/s^3/sqrt(Hz)]
    accel_bias_walk: float = 1e-3
    #: gyro bias random walk [rad/s^2/sqrt(Hz)]
    gyro_bias_walk: float = 2e-5
    #: 1-sigma change of true specific force between samples [m/s^2]; adds
    #: (accel_motion * dt)^2 per sample, which matters only for sparse IMU logs
    accel_motion: float = 0.5
    #: 1-sigma change of true body rate between samples [rad/s] (as accel_motion)
    gyro_motion: float = 0.05
    #: below this IMU rate the specific force is not integrated at all: velocity is a
    #: random walk (accel_motion) held by GPS, attitude comes from gyros and heading
    #: aiding only (telemetry streams at ~1 Hz cannot carry a strapdown solution) [Hz]
    min_strapdown_rate_hz: float = 5.0
    #: set by the filter for logs below min_strapdown_rate_hz
    sparse: bool = False
    #: an IMU gap longer than this is not predicted across: the filter re-initialises
    #: after it (replay and live alike; not in sparse mode, where gaps are the norm) [s]
    max_gap_s: float = 2.5
    #: violent motion (an impact, a tumble, a clipping sensor): an IMU step whose
    #: |body rate| [rad/s] or |specific force| [m/s^2] exceeds these gets its whole size
    #: as extra velocity/attitude uncertainty and sets FLAG_VIOLENT
    violent_gyro: float = 10.0
    violent_accel: float = 49.0
    #: zero angular rate updates at rest before the first motion
    #: (:mod:`strapnav.ekf.aiding.zaru`): the mean gyro of each rest window measures the
    #: gyro bias
    zaru: bool = True
    #: their window [s]
    zaru_window_s: float = 1.0
    #: 1-sigma floor of a window's mean rate per axis [rad/s] (rocking, vibration)
    zaru_sigma: float = 0.001
    #: chi-square gate probability (3 dof)
    zaru_gate: float = 0.9999
    #: 1-sigma added to each gyro bias at the first motion [rad/s]: the bias in flight
    #: differs from the one measured at rest (vibration, temperature)
    gyro_bias_takeoff_sigma: float = 0.0015
    #: zero side force on a fixed wing in forward flight (:mod:`strapnav.ekf.aiding.side`):
    #: in coordinated flight the mean lateral specific force of each window is zero, so
    #: its measured mean is the accelerometer's y bias
    side_force: bool = True
    #: the vehicle flies on wings (set from the log's vehicle type by
    #: :mod:`strapnav.pipeline.profile`, or by a params file)
    fixed_wing: bool = False
    #: the side-force windows [s]
    side_force_window_s: float = 1.0
    #: 1-sigma of a window's mean true lateral specific force [m/s^2] (sideslip,
    #: turbulence, uncoordinated turns; their errors last over many windows, so this
    #: is wide: the simulated flights' roll is the same at 0.3)
    side_force_sigma: float = 0.5
    #: chi-square gate probability (1 dof)
    side_force_gate: float = 0.9999
    #: fused only above this horizontal speed [m/s] (flying, not taxiing through turns)
    side_force_min_speed: float = 8.0

    @property
    def zaru_active(self) -> bool:
        """Zero-rate updates are on and the IMU is not sparse (replay's events, the live
        window builder and the packed switch all ask this)."""
        return self.zaru and not self.sparse

    @property
    def side_force_active(self) -> bool:
        """Zero-side-force updates are on, the vehicle is a fixed wing and the IMU is not
        sparse."""
        return self.side_force and self.fixed_wing and not self.sparse


@dataclass
class GpsParams:
    #: horizontal position 1-sigma when the receiver gives no accuracy [m]
    pos_sigma_h: float = 1.5
    #: vertical position 1-sigma when the receiver gives no accuracy [m]
    pos_sigma_v: float = 3.0
    #: velocity 1-sigma per axis when the receiver gives no accuracy [m/s]
    vel_sigma: float = 0.3
    #: multiplies position sigma (reported or default) to give the white part of the
    #: position error; receivers' hacc/vacc include the slowly varying part below
    pos_scale: float = 0.5
    #: multiplies velocity sigma (reported or default)
    vel_scale: float = 1.0
    #: vertical velocity 1-sigma over the horizontal one. Receivers' vertical velocity
    #: is noisier than the horizontal, and can carry a bias: ERLE copter's integrates
    #: to 26 m of descent over 335 s in which the GPS altitude and the barometer moved 2 m
    vel_vertical_ratio: float = 1.5
    #: bias of the receiver's down velocity [m/s], subtracted before it is fused
    vel_down_bias: float = 0.0
    #: offline replay measures that bias from the log when two height sources agree on
    #: it (:func:`strapnav.ekf.aiding.gps.measured_down_bias`) and uses it instead of
    #: ``vel_down_bias``; a live link has no log to measure it on
    vel_down_bias_auto: bool = True
    #: lower bounds on the receiver-reported accuracies [m], [m/s]
    min_pos_sigma: float = 0.5
    min_vel_sigma: float = 0.1
    #: extra random walk on the position error [m/sqrt(s)] (0: none; the correlated GPS
    #: error is modelled by the Gauss-Markov bias states below)
    pos_walk: float = 0.0
    #: time-correlated GPS position error: first-order Gauss-Markov, 1-sigma horizontal
    #: and vertical [m] and correlation time [s] (SPEC §6)
    bias_sigma_h: float = 0.8
    bias_sigma_v: float = 1.5
    bias_tau_s: float = 30.0
    #: measurement delay: a fix is fused against the state at t - delay [s]
    delay_s: float = 0.0
    #: use the GPS delay the autopilot was configured with when the log records it
    #: (ArduPilot EK2_/EK3_GPS_DELAY, EKF_POS_DELAY; PX4 EKF2_GPS_DELAY) instead of delay_s
    delay_auto: bool = True
    #: smallest fix type used (3 = 3D)
    min_fix: int = 3
    #: chi-square gate probabilities for position and velocity innovations
    gate_pos: float = 0.99999
    gate_vel: float = 0.99999
    #: after this long with every fix rejected, reset position/velocity to GPS [s]
    reset_after_s: float = 5.0
    #: after this long with every fix rejected, add variance to position and velocity
    #: (or the GPS down error state) where the fix disagrees, until it is a 1-sigma one
    #: (:func:`strapnav.ekf.aiding.gps.inflate_to_innovation`; sigma honest while the
    #: filter is off) [s]
    inflate_after_s: float = 1.0
    #: fuse GPS velocity
    use_vel: bool = True


@dataclass
class MagParams:
    use: bool = True
    #: heading 1-sigma [rad]; loose so GPS dominates once the vehicle manoeuvres
    heading_sigma: float = 0.5
    gate: float = 0.9999
    #: time constant of the slow heading-offset (declination + hard iron) estimate [s];
    #: 0 disables it
    offset_tau_s: float = 30.0
    #: the offset is learnt only while the yaw 1-sigma is below this [rad]
    offset_learn_yaw_sigma: float = 0.05
    #: magnetic declination [rad] added to magnetic heading (used when declination_auto
    #: is false)
    declination: float = 0.0
    #: take the declination from the World Magnetic Model at the first GPS fix
    declination_auto: bool = True
    #: 1-sigma [rad] of the WMM's declination: at the alignment the earth-field states
    #: take it as a prior on their declination (PX4 EKF2 fuses the WMM declination with
    #: 0.02 rad after resetting its field states). Without it the field's declination
    #: is only as tight as ``earth_sigma`` over the horizontal field (5 deg here), and
    #: 3-axis fusion cannot tell a rotated earth field from a yaw error. 0: no prior;
    #: none either when the declination is not the WMM's (``declination_auto`` false)
    declination_sigma: float = 0.02
    #: fuse heading at most this often: magnetometer errors are correlated in time [Hz]
    max_rate_hz: float = 1.0
    #: the field a sample holds is this much older than its time stamp [s]; each sample
    #: is turned forward through the body rotation over that time before it is fused
    #: (:func:`strapnav.ekf.aiding.mag.compensate_lag`). ``strapnav tune`` measures it
    #: from the 3-axis innovations (:func:`strapnav.ekf.aiding.mag.measured_lag`)
    delay_s: float = 0.0
    #: use the lag the reader reports for the log's magnetometer instead of ``delay_s``
    #: (ArduPilot DataFlash ``MAG``: :data:`strapnav.io.ardupilot.MAG_LAG_S`)
    delay_auto: bool = True
    # --- 3-axis fusion (strapnav.ekf.aiding.mag). Defaults follow PX4 EKF2 where it has
    # one (EKF2_MAG_TYPE auto, EKF2_MAG_CHK_STR 0.2 gauss, EKF2_MAG_CHK_INC 20 deg).
    #: fuse the body field as a 3-axis measurement once airborne (heading-only before
    #: takeoff and while the field is disturbed); false: heading-only fusion throughout
    fusion_3d: bool = True
    #: 1-sigma of each body-field component [gauss] (noise, motor interference, the
    #: soft iron and scale errors that are not fitted)
    field_sigma: float = 0.05
    #: chi-square gate probability of the 3-axis update (3 dof)
    gate_3d: float = 0.9999
    #: fuse the 3-axis field at most this often [Hz]
    max_rate_3d_hz: float = 10.0
    #: random walk of the NED earth-field states [gauss/sqrt(s)]
    earth_walk: float = 1e-4
    #: random walk of the body bias (hard iron) states [gauss/sqrt(s)]
    bias_walk: float = 1e-5
    #: initial 1-sigma of each earth-field component [gauss]: about the World Magnetic
    #: Model, or, with ``earth_from_measurement``, on top of the part the unknown bias
    #: puts into the measured field
    earth_sigma: float = 0.02
    #: take the initial earth-field strength and inclination from the levelled
    #: magnetometer at the alignment (the declination still from the WMM or
    #: ``declination``) when they contradict the WMM's beyond ``earth_gate``; false:
    #: always the WMM's
    earth_from_measurement: bool = True
    #: chi-square gate probability (2 dof) of that test
    earth_gate: float = 0.999
    #: initial 1-sigma of each bias component, as a fraction of the field intensity
    #: (also what a release at an unexplained magnetometer step gives back, with
    #: ``earth_sigma``: :func:`strapnav.ekf.step.mag_release`)
    bias_sigma_frac: float = 0.05
    #: the same where the log says the autopilot's calibrated offsets are already applied
    #: (``MagSamples.calibrated``: DataFlash MAG with non-zero OfsX..Z, PX4's calibrated
    #: topics): only the calibration's residual is left. ArduPilot accepts an onboard
    #: calibration whose fit residual is under COMPASS_CAL_FIT, 16 mGauss RMS by
    #: default; 0.02 of a 0.45-0.6 gauss field is 9-12 mGauss. The smaller of the two
    #: fractions is used
    bias_sigma_frac_calibrated: float = 0.02
    #: the field is "disturbed" (heading-only fusion) when the bias-corrected field norm
    #: differs from the estimated earth field's by more than this [gauss] ...
    check_strength: float = 0.2
    #: ... or its inclination from the estimated field's by more than this [rad]
    check_inclination: float = 0.35
    #: the vehicle counts as airborne (3-axis fusion allowed) once its speed exceeded
    #: this [m/s] (latched)
    takeoff_speed: float = 1.0
    #: horizontal soft iron (:func:`strapnav.ekf.aiding.mag.soft_iron_matrix`): the
    #: magnetometer reads ``m = S m_true + hard iron`` with, in the body x-y plane,
    #: ``S = [[1 + half_diff, xy], [xy, 1 - half_diff]]`` (body z, and the common scale,
    #: left alone: in near-level flight they do not turn the heading, and the earth-field
    #: and bias states take them up). Each sample is multiplied by ``S^-1`` before the
    #: filter sees it, in replay and live alike. ``strapnav tune`` and ``replay``
    #: (by default; ``--no-mag-cal``: not) fit them from a log (:mod:`strapnav.tuning.magcal`); 0: none
    soft_iron_half_diff: float = 0.0
    soft_iron_xy: float = 0.0


@dataclass
class BaroParams:
    use: bool = True
    #: barometric height 1-sigma [m]
    sigma: float = 0.5
    gate: float = 0.9999
    #: random walk of the baro offset from the GPS height (weather, temperature) [m/sqrt(s)]
    bias_walk: float = 0.05
    #: fuse at most this often [Hz]
    max_rate_hz: float = 10.0


@dataclass
class InitParams:
    #: roll/pitch 1-sigma after accelerometer levelling [rad]
    tilt_sigma: float = 0.05
    #: yaw 1-sigma when initialised from the magnetometer [rad]
    yaw_sigma_mag: float = 0.35
    #: floor on yaw 1-sigma from in-motion alignment [rad]
    yaw_sigma_motion: float = 0.08
    #: velocity 1-sigma [m/s]
    vel_sigma: float = 0.5
    #: accelerometer and gyro bias 1-sigma [m/s^2], [rad/s]
    accel_bias_sigma: float = 0.2
    gyro_bias_sigma: float = 0.01
    #: after a rest of T seconds (over two levelling windows) the gyro bias is the mean
    #: gyro over it, less its last window, and its 1-sigma is sqrt(imu.gyro_noise^2 / T +
    #: this^2) [rad/s], at most gyro_bias_sigma: what the white noise leaves of the mean,
    #: plus this floor for what rest does not show (turn-on drift, temperature,
    #: g-sensitivity once flying). A shorter rest keeps gyro_bias_sigma.
    gyro_bias_sigma_static: float = 0.001
    #: the static spell's mean specific force against normal gravity measures the
    #: accelerometer bias along the vertical (:meth:`strapnav.ekf.align.Aligner.
    #: _rest_accel_bias`): the variance of that measurement is the spell's own scatter
    #: over its sample count, the bias walk since, plus this floor squared [m/s^2]: how
    #: far the bias in flight may lie from the bias at rest (warm-up, vibration
    #: rectification once the motors run). The MPU-6000's z zero-g level moves by up to
    #: +-60 mg over 0-70 degC (InvenSense PS-MPU-6000A-00 rev. 3.4, table 6.2), about
    #: 3 mg per 10 degC at 1-sigma; the ERLE plane's log reads 17 mg further from
    #: gravity at rest than its filter finds in flight. 0 turns the measurement off
    accel_bias_sigma_static: float = 0.03
    #: window for levelling [s]
    level_window_s: float = 1.0
    #: in-motion yaw alignment: accumulated horizontal velocity change needed [m/s]
    align_min_dv: float = 3.0
    #: in-motion yaw alignment window [s]
    align_window_s: float = 1.0


@dataclass
class GsfParams:
    """EKF-GSF yaw estimator (:mod:`strapnav.ekf.gsf`) run by the aligner and the filter."""

    #: run the bank (in-flight yaw alignment without a magnetometer, emergency yaw reset)
    use: bool = True
    #: predict the bank over IMU increments gathered to at least this long [s]
    min_dt_s: float = 0.02
    #: emergency yaw reset from the GSF (needs ``use``)
    reset: bool = True
    #: reset when the GSF yaw differs from the filter's by more than this [rad] ...
    reset_angle: float = 0.2
    #: ... the GSF yaw 1-sigma is below this [rad] ...
    reset_sd: float = 0.15
    #: ... and, with the two yaws over 25 deg apart (PX4 EKF2's yaw-failure angle), the
    #: filter's GPS-velocity NIS per dof (low-passed, 1 s) has stayed above
    #: ``reset_nis`` (or the fixes were rejected) for this long [s]
    reset_after_s: float = 1.0
    reset_nis: float = 3.0
    #: ... or the GSF and the filter's yaw have disagreed by ``reset_angle`` for this long [s]
    reset_disagree_s: float = 10.0
    #: ... or the 3-axis magnetometer's NIS jumps (a compass that turned; whatever the
    #: GSF's angle): false leaves a noisy but healthy compass that trips it fused
    reset_on_mag_step: bool = True
    #: a reset sets the gyro bias to the GSF bank's. Its 1-sigma is this [rad/s] when the
    #: bank measured that bias at rest (the gyro's mean over at least
    #: ``strapnav.ekf.step.RESET_REST_SAMPLES`` still samples, about 5 s), else
    #: ``init.gyro_bias_sigma`` (an unknown bias), which let the yaw drift off again
    #: after a reset
    reset_gyro_bias_sigma: float = 0.003
    #: at most this many resets per alignment, at least ``reset_spacing_s`` apart
    max_resets: int = 3
    reset_spacing_s: float = 5.0
    #: while no magnetometer is fused, fuse the GSF yaw (ready, 1-sigma below
    #: ``reset_sd``) as a heading at most this often [Hz] (0: never) ...
    heading_rate_hz: float = 1.0
    #: ... with the GSF 1-sigma times this (its errors are correlated over many fixes)
    heading_sigma_scale: float = 2.0
    #: ... and only while the filter's own yaw 1-sigma is above this [rad] (0: always).
    #: About the bank's own 1-sigma in flight (3.4-4.7 deg in the simulated flights):
    #: a filter that knows its yaw better than that from the GPS velocity would only
    #: take on the bank's error, which is correlated over tens of seconds. So the
    #: heading is a backstop for long unobservable stretches (straight flight, after a
    #: reset), not a continuous aid
    heading_floor: float = 0.07


@dataclass
class FilterParams:
    imu: ImuParams = field(default_factory=ImuParams)
    gps: GpsParams = field(default_factory=GpsParams)
    mag: MagParams = field(default_factory=MagParams)
    baro: BaroParams = field(default_factory=BaroParams)
    init: InitParams = field(default_factory=InitParams)
    gsf: GsfParams = field(default_factory=GsfParams)
    #: covariance propagation rate [Hz]; the state is propagated at every IMU sample,
    #: the covariance over the accumulated interval at the first sample of each 1/rate
    #: bin of the boot clock and before every update, never for an output row: the
    #: solution does not depend on the output rate (``--rate``)
    covariance_rate_hz: float = 50.0
    #: add earth rate and Coriolis terms (off: follow the seed, SPEC §1)
    earth_rate: bool = False

    # ----------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_toml(self) -> str:
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    def save(self, path: str | Path, header: str = "") -> None:
        text = self.to_toml()
        if header:
            text = "".join(f"# {ln}\n" for ln in header.splitlines()) + text
        Path(path).write_text(text)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "params") -> FilterParams:
        return _merge(cls(), data, where)

    @staticmethod
    def read(path: str | Path) -> dict[str, Any]:
        """A params file's TOML as it is written (what it sets, before the defaults fill
        in the rest); a one-line :class:`InputError` when it cannot be read."""
        p = Path(path)
        try:
            return tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise InputError(f"{p}: params file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{p}: cannot read params file ({exc})") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"{p}: not valid TOML ({exc})") from None

    @classmethod
    def load(cls, path: str | Path) -> FilterParams:
        return cls.from_dict(cls.read(path), where=str(Path(path)))

    def validate(self, where: str = "params") -> FilterParams:
        _validate(self, where)
        return self


#: the longest magnetometer lag a parameter file may set [s]: the compensation turns a
#: sample through the body rotation at one body rate (that of the IMU sample fusing
#: it), which is meant for the tens of milliseconds a compass driver's averaging and
#: logging add
MAX_MAG_DELAY_S = 0.5
#: the largest horizontal soft-iron term a parameter file may set: S stays positive
#: definite (its eigenvalues are 1 +- hypot(half_diff, xy)) and within what a compass
#: that still works could read (a 30 % gain difference between axes)
MAX_SOFT_IRON = 0.3


def sets_soft_iron(written: dict[str, Any]) -> bool:
    """Does a params file's TOML (:meth:`FilterParams.read`) set the compass soft iron?
    Every file ``strapnav tune`` writes does (0 where its logs did not determine it), and
    the offline commands then use it as it is rather than fit the log's."""
    mag = written.get("mag")
    return isinstance(mag, dict) and bool({"soft_iron_half_diff", "soft_iron_xy"} & mag.keys())

_BOOLS_AND_INTS = {"use", "use_vel", "earth_rate", "min_fix", "declination_auto", "delay_auto", "sparse",
                   "fusion_3d", "reset", "max_resets", "zaru", "vel_down_bias_auto", "side_force",
                   "fixed_wing"}
_PROBABILITIES = {"gate_pos", "gate_vel", "gate", "gate_3d", "zaru_gate", "side_force_gate"}
_MAY_BE_ZERO = {"delay_s", "offset_tau_s", "pos_walk", "bias_walk", "accel_motion", "gyro_motion",
                "declination", "accel_bias_walk", "gyro_bias_walk", "earth_walk", "heading_rate_hz",
                "heading_floor", "declination_sigma", "gyro_bias_takeoff_sigma", "accel_bias_sigma_static"}


def _merge(obj: Any, data: dict[str, Any], where: str, prefix: str = "") -> Any:
    if not isinstance(data, dict):
        raise InputError(f"{where}: [{prefix.rstrip('.')}] must be a table")
    known = {f.name: f for f in fields(obj)}
    updates: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if key not in known:
            raise InputError(f"{where}: unknown parameter '{name}' (known: {', '.join(known)})")
        current = getattr(obj, key)
        if is_dataclass(current):
            updates[key] = _merge(current, value, where, prefix=f"{name}.")
            continue
        if isinstance(current, bool):
            if not isinstance(value, bool):
                raise InputError(f"{where}: '{name}' must be true or false, got {value!r}")
        elif isinstance(current, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise InputError(f"{where}: '{name}' must be an integer, got {value!r}")
        elif isinstance(current, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InputError(f"{where}: '{name}' must be a number, got {value!r}")
            value = float(value)
        updates[key] = value
    out = replace(obj, **updates)
    if prefix == "":
        _validate(out, where)
    return out


def _validate(obj: Any, where: str, prefix: str = "") -> None:
    for f in fields(obj):
        v = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if is_dataclass(v):
            _validate(v, where, prefix=f"{name}.")
            continue
        if f.name in _BOOLS_AND_INTS or isinstance(v, bool):
            continue
        if not math.isfinite(v):
            raise InputError(f"{where}: '{name}' must be finite, got {v!r}")
        if f.name in _PROBABILITIES:
            if not 0.5 < v < 1.0:
                raise InputError(f"{where}: '{name}' is a gate probability in (0.5, 1), got {v}")
        elif f.name == "declination":
            if abs(v) > math.pi:
                raise InputError(f"{where}: '{name}' must be within +-pi rad, got {v}")
        elif f.name == "vel_down_bias":
            if abs(v) > 5.0:
                raise InputError(f"{where}: '{name}' must be within +-5 m/s, got {v}")
        elif name in ("mag.soft_iron_half_diff", "mag.soft_iron_xy"):
            if abs(v) > MAX_SOFT_IRON:
                raise InputError(f"{where}: '{name}' must be within +-{MAX_SOFT_IRON:g}, got {v}")
        elif name == "mag.delay_s":
            if not 0.0 <= v <= MAX_MAG_DELAY_S:
                raise InputError(f"{where}: '{name}' must be within [0, {MAX_MAG_DELAY_S:g}] s, got {v}")
        elif f.name in _MAY_BE_ZERO:
            if v < 0:
                raise InputError(f"{where}: '{name}' must be >= 0, got {v}")
        elif v <= 0:
            raise InputError(f"{where}: '{name}' must be > 0, got {v}")
