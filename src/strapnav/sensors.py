"""Columnar, typed sensor containers shared by every reader and by the filter.

Every reader (DataFlash, tlog, ULog, live link, simulator) produces these and nothing
else; the filter consumes only these. Conventions (SPEC §2):

* ``t_us``: ``int64`` microseconds on the log's one boot clock, sorted ascending.
* SI units: m, m/s, m/s^2, rad, rad/s, gauss, Pa, deg C.
* Body axes are forward-right-down (FRD); NED is north-east-down.
* Unknown values are ``NaN`` (floats) so that columns stay dense and typed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


def _f64(a: Any, shape_tail: tuple[int, ...] = ()) -> F64:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.shape[1:] != shape_tail:
        raise ValueError(f"expected shape (n,{','.join(map(str, shape_tail))}), got {arr.shape}")
    return arr


def _t(a: Any) -> I64:
    arr = np.ascontiguousarray(a, dtype=np.int64)
    if arr.ndim != 1:
        raise ValueError(f"timestamps must be 1-D, got shape {arr.shape}")
    return arr


class _Columns:
    """Shared behaviour: length, boolean/index selection, time sorting, rates."""

    t_us: I64

    def __len__(self) -> int:
        return int(self.t_us.shape[0])

    def select(self, idx: Any):  # noqa: ANN201 - returns same type
        """Rows selected by a boolean mask or an index array (same container type)."""
        kw = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            kw[f.name] = v[idx] if isinstance(v, np.ndarray) and v.ndim >= 1 else v
        return replace(self, **kw)  # type: ignore[type-var]

    def sorted(self):  # noqa: ANN201
        """Rows in ascending time order with exact duplicate timestamps dropped."""
        if len(self) == 0:
            return self
        order = np.argsort(self.t_us, kind="stable")
        t = self.t_us[order]
        keep = np.ones(t.shape[0], dtype=bool)
        keep[1:] = t[1:] != t[:-1]
        return self.select(order[keep])

    def between(self, t0_us: int, t1_us: int):  # noqa: ANN201
        """Rows with ``t0_us <= t_us <= t1_us``."""
        return self.select((self.t_us >= t0_us) & (self.t_us <= t1_us))

    def shifted(self, offset_us: int):  # noqa: ANN201
        """Same rows with ``offset_us`` added to every timestamp (clock mapping)."""
        return replace(self, t_us=self.t_us + np.int64(offset_us))  # type: ignore[type-var]

    @property
    def duration_s(self) -> float:
        return float(self.t_us[-1] - self.t_us[0]) * 1e-6 if len(self) > 1 else 0.0

    @property
    def rate_hz(self) -> float:
        """(samples - 1) / (last - first time), the MANIFEST's definition of rate."""
        d = self.duration_s
        return (len(self) - 1) / d if d > 0 else 0.0


@dataclass(frozen=True)
class ImuSamples(_Columns):
    """Gyro and accelerometer samples.

    ``dt_s`` is the interval a sample averages over (ULog ``*_integral_dt``) or NaN
    for instantaneous samples (DataFlash ``IMU``, MAVLink ``RAW_IMU``/``HIGHRES_IMU``).
    """

    t_us: I64
    gyro: F64  # (n, 3) rad/s, body FRD
    accel: F64  # (n, 3) m/s^2 specific force, body FRD
    dt_s: F64 = field(default_factory=lambda: np.empty(0))
    instance: int = 0
    source: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_us", _t(self.t_us))
        object.__setattr__(self, "gyro", _f64(self.gyro, (3,)))
        object.__setattr__(self, "accel", _f64(self.accel, (3,)))
        n = self.t_us.shape[0]
        dt = np.asarray(self.dt_s, dtype=np.float64)
        if dt.shape != (n,):
            dt = np.full(n, np.nan) if dt.size == 0 else np.broadcast_to(dt, (n,)).copy()
        object.__setattr__(self, "dt_s", np.ascontiguousarray(dt))
        if self.gyro.shape[0] != n or self.accel.shape[0] != n:
            raise ValueError("IMU columns differ in length")


@dataclass(frozen=True)
class GpsSamples(_Columns):
    """GNSS fixes. ``alt_m`` is the receiver's altitude (say which in ``alt_ref``)."""

    t_us: I64
    lat: F64  # rad
    lon: F64  # rad
    alt_m: F64  # m, see alt_ref
    fix_type: NDArray[np.int8]  # 0-1 none, 2 2D, 3 3D, 4 DGPS, 5 RTK float, 6 RTK fixed
    vel_ned: F64 = field(default_factory=lambda: np.empty((0, 3)))  # (n,3) m/s, NaN unknown
    speed: F64 = field(default_factory=lambda: np.empty(0))  # horizontal ground speed m/s
    course: F64 = field(default_factory=lambda: np.empty(0))  # course over ground, rad
    hacc: F64 = field(default_factory=lambda: np.empty(0))  # 1-sigma horizontal m
    vacc: F64 = field(default_factory=lambda: np.empty(0))  # 1-sigma vertical m
    sacc: F64 = field(default_factory=lambda: np.empty(0))  # 1-sigma speed m/s
    nsats: NDArray[np.int16] = field(default_factory=lambda: np.empty(0, dtype=np.int16))
    #: the horizontal velocity is ground speed times a course that repeats the previous
    #: fix's exactly, at low speed (:func:`held_course`): a receiver holds its course at low speed
    #: (u-blox, below about 1 m/s), so the direction was not measured. Readers that
    #: compose ``vel_ned`` from speed and course set it; False where the receiver gives
    #: its NED velocity
    course_held: NDArray[np.bool_] = field(default_factory=lambda: np.empty(0, dtype=np.bool_))
    instance: int = 0
    source: str = ""
    alt_ref: str = "AMSL"  # "AMSL" or "ellipsoid"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_us", _t(self.t_us))
        n = self.t_us.shape[0]
        for name in ("lat", "lon", "alt_m"):
            object.__setattr__(self, name, _f64(getattr(self, name)))
        object.__setattr__(self, "fix_type", np.ascontiguousarray(self.fix_type, dtype=np.int8))
        for name in ("speed", "course", "hacc", "vacc", "sacc"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (n,):
                v = np.full(n, np.nan)
            object.__setattr__(self, name, np.ascontiguousarray(v))
        v = np.asarray(self.vel_ned, dtype=np.float64)
        if v.shape != (n, 3):
            v = np.full((n, 3), np.nan)
        object.__setattr__(self, "vel_ned", np.ascontiguousarray(v))
        s = np.asarray(self.nsats, dtype=np.int16)
        if s.shape != (n,):
            s = np.full(n, -1, dtype=np.int16)
        object.__setattr__(self, "nsats", np.ascontiguousarray(s))
        h = np.asarray(self.course_held, dtype=np.bool_)
        if h.shape != (n,):
            h = np.zeros(n, dtype=np.bool_)
        object.__setattr__(self, "course_held", np.ascontiguousarray(h))
        for name in ("lat", "lon", "alt_m", "fix_type"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"GPS column {name} differs in length")

    @property
    def llh(self) -> F64:
        """``(n, 3)`` geodetic ``[lat, lon, alt]`` (rad, rad, m)."""
        return np.stack([self.lat, self.lon, self.alt_m], axis=-1)

    def good(self, min_fix: int = 3) -> NDArray[np.bool_]:
        """Fixes usable for navigation: 3D or better, finite position."""
        return (
            (self.fix_type >= min_fix)
            & np.isfinite(self.lat)
            & np.isfinite(self.lon)
            & np.isfinite(self.alt_m)
            & ~((self.lat == 0.0) & (self.lon == 0.0))
        )


#: :func:`held_course`: above this ground speed [m/s] an exact repeat of the course is
#: a coincidence of its last digit, not a held course. The shared logs hold theirs at
#: up to 1.45 m/s (PHX; ERLE copter 0.91); a 20-min simulated tlog, whose course is
#: quantised to 0.01 deg (GPS_RAW_INT cdeg), repeats it by chance on 8 of 6001 fixes,
#: all at 5-8 m/s
HELD_COURSE_MAX_SPEED = 3.0


def held_course(course: F64, previous: float = math.nan, speed: F64 | None = None) -> NDArray[np.bool_]:
    """Fixes (in time order) whose course repeats the one before exactly (``previous``:
    the course of the fix before the first, for a stream read one fix at a time), at a
    ground ``speed`` (when given) below :data:`HELD_COURSE_MAX_SPEED`. A measured course
    differs from fix to fix in its last digit; an exact repeat at low speed is a
    receiver holding its last course, as u-blox receivers do: on ERLE copter 218 the
    course stays 314.7 deg over 0.02-0.91 m/s through its takeoff; the next course it
    reports, at 1.1 m/s, is 24.2 deg."""
    c = np.asarray(course, dtype=np.float64)
    prev = np.empty_like(c)
    if c.size:
        prev[0] = previous
        prev[1:] = c[:-1]
    held = np.isfinite(c) & (c == prev)
    if speed is not None:
        held &= ~(np.asarray(speed, dtype=np.float64) >= HELD_COURSE_MAX_SPEED)
    return held


@dataclass(frozen=True)
class MagSamples(_Columns):
    """Magnetometer samples, body FRD, gauss. ``calibrated``: the autopilot's calibrated
    hard-iron offsets are already applied to ``field_b`` (the reader says so from the
    log's own record of them), so only a residual bias is left to estimate."""

    t_us: I64
    field_b: F64  # (n, 3) gauss
    instance: int = 0
    source: str = ""
    calibrated: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_us", _t(self.t_us))
        object.__setattr__(self, "field_b", _f64(self.field_b, (3,)))
        if self.field_b.shape[0] != self.t_us.shape[0]:
            raise ValueError("MAG columns differ in length")


@dataclass(frozen=True)
class BaroSamples(_Columns):
    """Barometer samples: static pressure [Pa], temperature [deg C] (NaN unknown) and the
    pressure altitude [m] the autopilot reports or that :func:`pressure_altitude` gives."""

    t_us: I64
    pressure_pa: F64
    alt_m: F64 = field(default_factory=lambda: np.empty(0))
    temperature_c: F64 = field(default_factory=lambda: np.empty(0))
    instance: int = 0
    source: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_us", _t(self.t_us))
        n = self.t_us.shape[0]
        object.__setattr__(self, "pressure_pa", _f64(self.pressure_pa))
        t = np.asarray(self.temperature_c, dtype=np.float64)
        object.__setattr__(self, "temperature_c", t if t.shape == (n,) else np.full(n, np.nan))
        a = np.asarray(self.alt_m, dtype=np.float64)
        if a.shape != (n,):
            a = pressure_altitude(self.pressure_pa)
        object.__setattr__(self, "alt_m", np.ascontiguousarray(a))


def pressure_altitude(pressure_pa: Any) -> F64:
    """ISA pressure altitude [m] (ICAO standard atmosphere troposphere, 1976 constants)."""
    p = np.asarray(pressure_pa, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return 44330.769 * (1.0 - (p / 101325.0) ** 0.190263)


@dataclass(frozen=True)
class ReferenceSolution(_Columns):
    """The autopilot's own estimate, for side-by-side comparison (NaN where absent).

    Position is geodetic; attitude is Z-Y-X Euler; velocity NED.
    """

    t_us: I64
    lat: F64
    lon: F64
    alt_m: F64
    vel_ned: F64  # (n, 3)
    euler: F64  # (n, 3) rad
    source: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_us", _t(self.t_us))
        for name in ("lat", "lon", "alt_m"):
            object.__setattr__(self, name, _f64(getattr(self, name)))
        object.__setattr__(self, "vel_ned", _f64(self.vel_ned, (3,)))
        object.__setattr__(self, "euler", _f64(self.euler, (3,)))


@dataclass
class SensorLog:
    """Everything a reader extracted from one log or link, on one clock.

    ``imu``/``gps`` are the selected primary instances; ``imus``/``gpss`` hold all.
    ``reference`` maps a name (e.g. ``"XKF1"``, ``"ATTITUDE+GLOBAL_POSITION_INT"``) to
    the onboard estimate. ``meta`` holds descriptive facts for ``strapnav info``
    (format, firmware, vehicle, parameters of interest, notes on what was skipped).
    ``boot_segments``: see below.
    """

    imu: ImuSamples
    gps: GpsSamples
    mag: MagSamples | None = None
    baro: BaroSamples | None = None
    imus: list[ImuSamples] = field(default_factory=list)
    gpss: list[GpsSamples] = field(default_factory=list)
    mags: list[MagSamples] = field(default_factory=list)
    baros: list[BaroSamples] = field(default_factory=list)
    reference: dict[str, ReferenceSolution] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    #: after an autopilot reboot: every boot segment as a log on its own boot clock, in
    #: arrival order (this log is one of them); empty for a log with one boot
    boot_segments: list[SensorLog] = field(default_factory=list)

    @property
    def t0_us(self) -> int:
        return int(self.imu.t_us[0]) if len(self.imu) else 0

    @property
    def t1_us(self) -> int:
        return int(self.imu.t_us[-1]) if len(self.imu) else 0


# ------------------------------------------------------------------ input hygiene
#: Largest magnitudes taken as measurements; beyond them a sample is corrupt, not a
#: reading (MEMS gyros saturate at 35-70 rad/s, accelerometers at 16-32 g, so these
#: bounds keep every real saturation and violent event, e.g. DKLA's crash at 108 m/s^2).
GYRO_MAX = 100.0  # rad/s
ACCEL_MAX = 2000.0  # m/s^2
MAG_MAX = 100.0  # gauss (the earth's field is < 0.7)
ALT_MAX = 1.0e5  # m (GPS/baro altitude, either sign)
SPEED_MAX = 3000.0  # m/s (GPS velocity components; faster is "unknown")
ACC_MAX = 1.0e6  # m, m/s (reported GPS accuracies; larger is "unknown")


def _rows_ok(*cols: np.ndarray, limit: float) -> NDArray[np.bool_]:
    ok = np.ones(cols[0].shape[0], dtype=bool)
    for c in cols:
        c2 = c.reshape(c.shape[0], -1)
        ok &= np.all(np.isfinite(c2) & (np.abs(c2) <= limit), axis=1)
    return ok


def _unknown(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` with non-finite or larger-than-``limit`` entries set to NaN (unknown)."""
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(v) <= limit)
    if not bad.any() or np.isnan(v[bad]).all():
        return v
    v = v.copy()
    v[bad] = np.nan
    return v


#: a time stamp further than this from the stream's median time is corrupt (~12.7 days;
#: it also keeps every difference of time stamps far inside int64)
TIME_SPAN_MAX_US = 2**40


def _times_ok(t: np.ndarray) -> NDArray[np.bool_]:
    if t.size == 0:
        return np.ones(0, dtype=bool)
    med = int(np.median(t))
    return (t >= med - TIME_SPAN_MAX_US) & (t <= med + TIME_SPAN_MAX_US)


def clean_samples(s: Any) -> tuple[Any, int]:
    """``(s without its corrupt rows, rows dropped)`` for any sensor container: non-finite
    or implausible (beyond :data:`GYRO_MAX` ...) measurements, time stamps further than
    :data:`TIME_SPAN_MAX_US` from the median; for GPS, a position that is not finite or
    out of range (other GPS columns become NaN = unknown instead)."""
    n = len(s)
    if n == 0:
        return s, 0
    if isinstance(s, ImuSamples):
        ok = _rows_ok(s.gyro, limit=GYRO_MAX) & _rows_ok(s.accel, limit=ACCEL_MAX)
        with np.errstate(invalid="ignore"):
            ok &= np.isnan(s.dt_s) | ((s.dt_s > 0) & (s.dt_s <= 10.0))
    elif isinstance(s, MagSamples):
        ok = _rows_ok(s.field_b, limit=MAG_MAX)
    elif isinstance(s, BaroSamples):
        ok = _rows_ok(s.alt_m, limit=ALT_MAX)
        s = replace(s, pressure_pa=_unknown(s.pressure_pa, 2.0e5), temperature_c=_unknown(s.temperature_c, 200.0))
    elif isinstance(s, GpsSamples):
        with np.errstate(invalid="ignore"):
            ok = ((np.abs(s.lat) <= np.pi / 2) & (np.abs(s.lon) <= 2 * np.pi)
                  & (np.abs(s.alt_m) <= ALT_MAX))
        s = replace(s, vel_ned=_unknown(s.vel_ned, SPEED_MAX), speed=_unknown(s.speed, SPEED_MAX),
                    course=_unknown(s.course, 100.0), hacc=_unknown(s.hacc, ACC_MAX),
                    vacc=_unknown(s.vacc, ACC_MAX), sacc=_unknown(s.sacc, ACC_MAX))
    elif isinstance(s, ReferenceSolution):  # comparison only: corrupt values become NaN
        s = replace(s, lat=_unknown(s.lat, 2 * np.pi), lon=_unknown(s.lon, 2 * np.pi),
                    alt_m=_unknown(s.alt_m, ALT_MAX), vel_ned=_unknown(s.vel_ned, SPEED_MAX),
                    euler=_unknown(s.euler, 100.0))
        return s.select(_times_ok(s.t_us)), 0
    else:  # pragma: no cover
        return s, 0
    ok &= _times_ok(s.t_us)
    dropped = int(n - ok.sum())
    return (s.select(ok) if dropped else s), dropped


def clean_log(log: SensorLog) -> SensorLog:
    """Drop corrupt samples from every stream of ``log`` (:func:`clean_samples`), count
    them in ``meta["dropped_samples"]`` and say so in one line of ``warnings``.

    Every reader's output goes through this (:func:`strapnav.io.open_log`), so the
    filter and the alignment see finite, plausible numbers only."""
    counts: dict[str, int] = {}
    new: dict[str, Any] = {}
    for kind, prim_name, list_name in (("IMU", "imu", "imus"), ("GPS", "gps", "gpss"),
                                       ("MAG", "mag", "mags"), ("BARO", "baro", "baros")):
        prim = getattr(log, prim_name)
        items = getattr(log, list_name)
        cleaned = []
        new_prim = None
        for s in items:
            c, k = clean_samples(s)
            counts[kind] = counts.get(kind, 0) + k
            cleaned.append(c)
            if s is prim:
                new_prim = c
        if prim is not None and new_prim is None:
            new_prim, k = clean_samples(prim)
            if not items:
                counts[kind] = counts.get(kind, 0) + k
        new[prim_name] = new_prim
        new[list_name] = cleaned
    refs = {k: clean_samples(r)[0] for k, r in log.reference.items()}
    out = replace(log, reference=refs, **new)
    total = sum(counts.values())
    if total:
        out.meta = dict(log.meta)
        out.meta["dropped_samples"] = {k: v for k, v in counts.items() if v}
        what = ", ".join(f"{k} {v}" for k, v in counts.items() if v)
        out.warnings = list(log.warnings) + [f"dropped {total} non-finite or implausible sample(s) ({what})"]
    return out
