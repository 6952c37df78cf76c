"""MAVLink messages -> :mod:`strapnav.sensors` containers, on one boot clock.

Shared by the ``.tlog`` reader (:mod:`strapnav.io.tlog`) and the live link: both feed
pymavlink message objects into :class:`MavlinkSensorMapper` and call
:meth:`MavlinkSensorMapper.build`.

Units (MAVLink ``common.xml`` field units, and ArduPilot's senders in
``libraries/GCS_MAVLink/GCS_Common.cpp``):

* ``HIGHRES_IMU``: m/s^2, rad/s, gauss, ``abs_pressure`` hPa (-> Pa x 100),
  temperature degC, ``time_usec``. Only the fields flagged in ``fields_updated`` are
  used (bits 0-2 accel, 3-5 gyro, 6-8 mag, 9 abs_pressure); 0 means "not stated" and
  all fields are used.
* ``SCALED_IMU``/``SCALED_IMU2``/``SCALED_IMU3``: accel mG, gyro mrad/s, mag mgauss,
  ``time_boot_ms``. ArduPilot's ``send_scaled_imu`` sends ``accel * 1000 / GRAVITY_MSS``
  with ``GRAVITY_MSS = 9.80665`` (AP_Math ``definitions.h``), ``gyro * 1000`` and the
  compass field in milligauss, so accel = value * 9.80665 / 1000 m/s^2.
* ``RAW_IMU``: the MAVLink spec calls the values "raw", but ArduPilot's
  ``GCS_MAVLINK::send_raw_imu`` fills it exactly like ``SCALED_IMU`` (same scalings,
  IMU 0 and compass 0), with ``time_usec = AP_HAL::micros64()`` (boot time; older
  firmware used the 32-bit ``AP_HAL::micros()``, which wraps after 4294.97 s and is
  unwrapped here). We use those units for ArduPilot; for other autopilots RAW_IMU is
  used only when nothing better exists, with a warning.
* ``GPS_RAW_INT``/``GPS2_RAW``: lat/lon degE7 -> rad; ``alt`` mm above MSL -> m
  (``alt_ref = "AMSL"``; ``alt_ellipsoid`` only gives the geoid separation reported in
  ``meta``); ``vel`` cm/s ground speed and ``cog`` cdeg course, 65535 = unknown ->
  NaN; ``vel_ned = [vel cos cog, vel sin cog, NaN]`` (no vertical velocity in these
  messages), ``course_held`` where ``cog`` repeats the previous fix's at low speed;
  ``h_acc``/``v_acc`` mm and ``vel_acc`` mm/s (MAVLink 2 extensions; 0 or absent =
  unknown -> NaN). ``eph``/``epv`` are *dilutions of precision* x 100 in
  ArduPilot (``gps.get_hdop()``), not accuracies: they are never used as ``hacc``; the
  median HDOP goes to ``meta``. ``satellites_visible`` 255 = unknown -> -1.
* ``SCALED_PRESSURE``/``2``/``3``: ``press_abs`` hPa -> Pa, temperature cdegC -> degC.
* Reference (onboard estimate): ``ATTITUDE`` roll/pitch/yaw rad; ``GLOBAL_POSITION_INT``
  lat/lon degE7, ``alt`` mm AMSL, ``vx/vy/vz`` cm/s NED; ``LOCAL_POSITION_NED`` x/y/z m
  and vx/vy/vz m/s NED from the EKF origin (``GPS_GLOBAL_ORIGIN``, or, when the log
  has none, the origin that makes LOCAL_POSITION_NED agree with GLOBAL_POSITION_INT
  of the same time stamps: both are outputs of the same EKF); ``SIMSTATE`` (ArduPilot
  SITL truth: attitude rad, lat/lng degE7, no time field: timed by arrival) when
  present. ATTITUDE is interpolated onto the position time stamps (yaw unwrapped,
  no interpolation across gaps over :data:`MAX_INTERP_GAP_US`).

Clock (SPEC §4). The output clock is the autopilot's boot clock in microseconds:

1. Boot-time stamps (``time_boot_ms`` fields, IMU ``time_usec`` below 1e15) paired with
   the arrival time (tlog record time, or receive time on a live link) give the
   arrival->boot offset ``d = t_arrival - t_boot``, taken in receive order. A jump in
   ``d`` of more than :data:`REBOOT_JUMP_US` that persists is either a boot-clock reset
   (the boot time went back: a reboot) or a step of the ground station's clock (boot
   time went on: noted in ``meta["gcs_clock_steps"]``, nothing dropped). Of the boot
   segments the longest (on its own boot clock; the later on a tie) is kept, the others
   are dropped with a warning. Isolated stamps that disagree with their neighbours by
   more than the same amount are junk and are dropped.
2. ``time_usec`` above 1e15 is UNIX time (e.g. ArduPilot's GPS_RAW_INT since ~2018):
   it is mapped with the median of ``time_unix_usec - time_boot_ms`` over the
   ``SYSTEM_TIME`` messages of the kept segment.
3. A GPS stamp that is 0, or that after mapping disagrees with the arrival-based
   estimate (arrival minus ``d`` of the boot-stamped message received just before it) by
   more than :data:`REBOOT_JUMP_US` (GPS-epoch time, junk), is replaced by the boot
   stamp of that message (same telemetry burst). Unlike the arrival time itself, this
   does not depend on the link's pace, so a live link streamed at any speed times the
   fix as replay does.
"""

from __future__ import annotations

import math
import re
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from functools import lru_cache
from types import ModuleType
from typing import Any

import numpy as np

from strapnav.earth import geodetic_to_ned, ned_to_geodetic
from strapnav.errors import InputError
from strapnav.frames import wrap_pi
from strapnav.io.ardupilot import autopilot_gps_delay, px4_gps_delay
from strapnav.sensors import (
    ACCEL_MAX,
    ALT_MAX,
    GYRO_MAX,
    MAG_MAX,
    BaroSamples,
    GpsSamples,
    ImuSamples,
    MagSamples,
    ReferenceSolution,
    SensorLog,
    held_course,
)

__all__ = [
    "MavlinkSensorMapper", "mavlink_dialect", "GRAVITY_MSS", "message_rows", "CONVERTED_TYPES",
    "imu_from_rows", "mag_from_rows", "baro_from_rows", "gps_from_rows", "imu_preference",
    "baro_preference", "stream_source", "stream_is_boot_stamped", "Row",
]

#: ArduPilot's ``GRAVITY_MSS`` (AP_Math/definitions.h), used to scale mG values.
GRAVITY_MSS = 9.80665
#: ``time_usec`` above this is UNIX-epoch time, below it time since boot (MAVLink spec:
#: "the receiving end can infer timestamp format ... by checking for the magnitude").
EPOCH_THRESHOLD_US = 1_000_000_000_000_000
#: A change of arrival-boot offset larger than this means reboot or junk time stamp.
REBOOT_JUMP_US = 10_000_000
#: Reference interpolation: do not bridge gaps longer than this.
MAX_INTERP_GAP_US = 3_000_000

_U16_UNKNOWN = 65535
_DEG7 = math.radians(1e-7)
_CDEG = math.radians(0.01)
_MG = GRAVITY_MSS / 1000.0
_U32 = 1 << 32

MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_GCS = 6
# types that are not vehicles (GCS, onboard controller, gimbal, ADSB, camera, radio...)
_NON_VEHICLE_TYPES = {6, 18, 26, 27, 30, 31, 32, 33, 34, 35, 36}
NON_VEHICLE_TYPES = frozenset(_NON_VEHICLE_TYPES)


@lru_cache(maxsize=1)
def mavlink_dialect() -> ModuleType:
    """The pymavlink ArduPilot dialect (MAVLink 2 module; also decodes v1 frames).

    Imported directly rather than through ``mavutil``, which would set
    ``MAVLINK_DIALECT`` in the environment and choose v1/v2 from ``MAVLINK20``."""
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


# ---------------------------------------------------------------------------------------
# per-message conversion (shared by the tlog reader and the live link)

#: ``(stream key, raw time stamp, values)``: one converted part of a message.
#: Keys: ``"IMU:<source>:<inst>"`` (ax, ay, az m/s^2, gx, gy, gz rad/s, temperature degC),
#: ``"MAG:..."`` (x, y, z gauss), ``"BARO:..."`` (pressure Pa, temperature degC),
#: ``"GPS:..."`` (see :func:`gps_from_rows`), ``"SYSTEM_TIME"`` (time_unix_usec,),
#: ``"ATTITUDE"``, ``"GLOBAL_POSITION_INT"``, ``"LOCAL_POSITION_NED"``, ``"SIMSTATE"``.
#: The raw stamp is ``time_usec`` as sent, or ``time_boot_ms * 1000``; see the module
#: docstring for how it is put on the boot clock.
Row = tuple[str, int, tuple[float, ...]]


def _imu_part(out: list[Row], key: str, traw: int, acc: tuple, gyr: tuple, temp: float) -> None:
    if acc == (0.0, 0.0, 0.0) and gyr == (0.0, 0.0, 0.0):
        return  # ArduPilot sends zeros for an instance it does not have
    out.append(("IMU:" + key, traw, (*acc, *gyr, temp)))


def _mag_part(out: list[Row], key: str, traw: int, mag: tuple) -> None:
    if mag != (0.0, 0.0, 0.0):
        out.append(("MAG:" + key, traw, mag))


def _conv_highres_imu(t: str, m: Any) -> list[Row]:
    out: list[Row] = []
    inst = int(getattr(m, "id", 0) or 0)
    key = f"HIGHRES_IMU:{inst}"
    fu = int(m.fields_updated)
    traw = int(m.time_usec)
    # order: magnetometer and barometer before the IMU sample of the same time, the
    # order the offline schedule uses for ties
    if fu == 0 or fu & 0x1C0:
        _mag_part(out, key, traw, (float(m.xmag), float(m.ymag), float(m.zmag)))
    if (fu == 0 or fu & 0x200) and m.abs_pressure > 0:
        temp = float(m.temperature) if (fu == 0 or fu & 0x1000) else math.nan
        out.append(("BARO:" + key, traw, (float(m.abs_pressure) * 100.0, temp)))
    if fu == 0 or fu & 0x3F:
        _imu_part(out, key, traw, (float(m.xacc), float(m.yacc), float(m.zacc)),
                  (float(m.xgyro), float(m.ygyro), float(m.zgyro)), float(m.temperature))
    return out


def _scaled_common(key: str, traw: int, m: Any) -> list[Row]:
    out: list[Row] = []
    temp = getattr(m, "temperature", 0)
    temp_c = temp * 0.01 if temp else math.nan
    _mag_part(out, key, traw, (m.xmag * 1e-3, m.ymag * 1e-3, m.zmag * 1e-3))
    _imu_part(out, key, traw, (m.xacc * _MG, m.yacc * _MG, m.zacc * _MG),
              (m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3), temp_c)
    return out


def _conv_raw_imu(t: str, m: Any) -> list[Row]:
    inst = int(getattr(m, "id", 0) or 0)
    return _scaled_common(f"RAW_IMU:{inst}", int(m.time_usec), m)


def _conv_scaled_imu(t: str, m: Any) -> list[Row]:
    inst = {"SCALED_IMU": 0, "SCALED_IMU2": 1, "SCALED_IMU3": 2}[t]
    return _scaled_common(f"{t}:{inst}", int(m.time_boot_ms) * 1000, m)


def _conv_gps(t: str, m: Any) -> list[Row]:
    inst = 0 if t == "GPS_RAW_INT" else 1
    vel = math.nan if m.vel == _U16_UNKNOWN else m.vel * 0.01
    cog = math.nan if m.cog == _U16_UNKNOWN else m.cog * _CDEG
    hdop = math.nan if m.eph == _U16_UNKNOWN else m.eph * 0.01

    def acc(name: str) -> float:
        v = getattr(m, name, 0) or 0
        return v * 1e-3 if v > 0 else math.nan

    alt_e = getattr(m, "alt_ellipsoid", 0) or 0
    nsat = int(m.satellites_visible)
    return [(f"GPS:{t}:{inst}", int(m.time_usec), (
        m.lat * _DEG7, m.lon * _DEG7, m.alt * 1e-3, float(m.fix_type), vel, cog,
        acc("h_acc"), acc("v_acc"), acc("vel_acc"), float(-1 if nsat == 255 else nsat),
        hdop, alt_e * 1e-3 if alt_e else math.nan,
    ))]


def _conv_pressure(t: str, m: Any) -> list[Row]:
    inst = {"SCALED_PRESSURE": 0, "SCALED_PRESSURE2": 1, "SCALED_PRESSURE3": 2}[t]
    if m.press_abs <= 0:
        return []
    temp = m.temperature * 0.01 if m.temperature else math.nan
    return [(f"BARO:{t}:{inst}", int(m.time_boot_ms) * 1000, (float(m.press_abs) * 100.0, temp))]


def _conv_system_time(t: str, m: Any) -> list[Row]:
    return [("SYSTEM_TIME", int(m.time_boot_ms) * 1000, (float(m.time_unix_usec),))]


def _conv_attitude(t: str, m: Any) -> list[Row]:
    return [("ATTITUDE", int(m.time_boot_ms) * 1000, (float(m.roll), float(m.pitch), float(m.yaw)))]


def _conv_global_position(t: str, m: Any) -> list[Row]:
    return [("GLOBAL_POSITION_INT", int(m.time_boot_ms) * 1000, (
        m.lat * _DEG7, m.lon * _DEG7, m.alt * 1e-3, m.vx * 0.01, m.vy * 0.01, m.vz * 0.01,
        float(m.lat == 0 and m.lon == 0)))]


def _conv_local_position(t: str, m: Any) -> list[Row]:
    return [("LOCAL_POSITION_NED", int(m.time_boot_ms) * 1000, (
        float(m.x), float(m.y), float(m.z), float(m.vx), float(m.vy), float(m.vz)))]


def _conv_simstate(t: str, m: Any) -> list[Row]:
    return [("SIMSTATE", 0, (float(m.roll), float(m.pitch), float(m.yaw),
                             m.lat * _DEG7, m.lng * _DEG7, math.nan))]


_CONVERTERS = {
    "HIGHRES_IMU": _conv_highres_imu,
    "RAW_IMU": _conv_raw_imu,
    "SCALED_IMU": _conv_scaled_imu,
    "SCALED_IMU2": _conv_scaled_imu,
    "SCALED_IMU3": _conv_scaled_imu,
    "GPS_RAW_INT": _conv_gps,
    "GPS2_RAW": _conv_gps,
    "SCALED_PRESSURE": _conv_pressure,
    "SCALED_PRESSURE2": _conv_pressure,
    "SCALED_PRESSURE3": _conv_pressure,
    "SYSTEM_TIME": _conv_system_time,
    "ATTITUDE": _conv_attitude,
    "GLOBAL_POSITION_INT": _conv_global_position,
    "LOCAL_POSITION_NED": _conv_local_position,
    "SIMSTATE": _conv_simstate,
}
#: Message types :func:`message_rows` converts.
CONVERTED_TYPES = frozenset(_CONVERTERS)


def _finite_within(vals: tuple[float, ...], limit: float) -> bool:
    """Every value finite and within +-``limit`` (finite): NaN and inf fail the comparison."""
    for v in vals:
        if not abs(v) <= limit:
            return False
    return True


def _row_ok(key: str, row: tuple[float, ...]) -> bool:
    """A row's measurement is finite and plausible (limits: :mod:`strapnav.sensors`)."""
    kind = key.partition(":")[0]
    if kind == "IMU":
        return (_finite_within(row[0:3], ACCEL_MAX) and _finite_within(row[3:6], GYRO_MAX)
                and not math.isinf(row[6]))
    if kind == "MAG":
        return _finite_within(row[0:3], MAG_MAX)
    if kind == "BARO":
        return math.isfinite(row[0]) and 0.0 < row[0] <= 2.0e5 and not math.isinf(row[1])
    if kind == "GPS":
        return _finite_within(row[0:3], ALT_MAX) and not any(math.isinf(v) for v in row)
    # SYSTEM_TIME and the onboard estimates: unknown (NaN) is allowed, inf and absurd are not
    return all(math.isnan(v) or abs(v) <= 1e18 for v in row)


def message_rows(msg: Any, mtype: str | None = None) -> list[Row]:
    """The one MAVLink message -> sensor-row conversion (units: module docstring).

    Returns ``[]`` for a type that carries no sensor data. Raises ``AttributeError``,
    ``TypeError`` or ``ValueError`` for a message whose fields cannot be converted,
    and ``ValueError`` for one with a non-finite or implausible measurement (NaN/inf in
    a float field of HIGHRES_IMU, ATTITUDE, ...): the whole message is dropped, the
    callers count it."""
    t = msg.get_type() if mtype is None else mtype
    conv = _CONVERTERS.get(t)
    if conv is None:
        return []
    rows = conv(t, msg)
    for key, _traw, row in rows:
        if not _row_ok(key, row):
            raise ValueError(f"{t}: non-finite or implausible field")
    return rows


def stream_source(key: str) -> str:
    """Message type of a stream key (``"IMU:HIGHRES_IMU:0"`` -> ``"HIGHRES_IMU"``)."""
    return _src(key)


def stream_is_boot_stamped(key: str) -> bool:
    """True when the stream's raw stamp is ``time_boot_ms * 1000`` (always boot time)."""
    return _src(key) in _BOOT_MS_SOURCES


def imu_preference(source: str, is_ardupilot: bool = True) -> int:
    """Rank of an IMU message type for the same instance (lower is preferred)."""
    pref = {"HIGHRES_IMU": 0, "RAW_IMU": 1 if is_ardupilot else 3, "SCALED_IMU": 2,
            "SCALED_IMU2": 0, "SCALED_IMU3": 0}
    return pref.get(source, 5)


def baro_preference(source: str) -> int:
    """Rank of a barometer message type (SCALED_PRESSURE* before HIGHRES_IMU)."""
    return 0 if source.startswith("SCALED") else 1


def imu_from_rows(t: np.ndarray, v: np.ndarray, instance: int, source: str) -> ImuSamples:
    """IMU rows (:data:`Row` values) on the boot clock -> :class:`ImuSamples` (sorted)."""
    return ImuSamples(t, v[:, 3:6], v[:, 0:3], instance=instance, source=source).sorted()


def mag_from_rows(t: np.ndarray, v: np.ndarray, instance: int, source: str) -> MagSamples:
    return MagSamples(t, v[:, 0:3], instance=instance, source=source).sorted()


def baro_from_rows(t: np.ndarray, v: np.ndarray, instance: int, source: str) -> BaroSamples:
    return BaroSamples(t, v[:, 0], temperature_c=v[:, 1], instance=instance, source=source).sorted()


def gps_from_rows(t: np.ndarray, v: np.ndarray, instance: int, source: str,
                  previous_course: float = math.nan) -> GpsSamples:
    """GPS rows (lat, lon rad, alt m, fix, speed m/s, course rad, hacc, vacc m, sacc m/s,
    nsats, hdop, alt_ellipsoid m) -> :class:`GpsSamples` (sorted), with ``course_held``
    where the course repeats the fix before (``previous_course``: the course of the fix
    before these rows, for a live stream's one-row batches)."""
    vel, cog = v[:, 4], v[:, 5]
    vned = np.stack([vel * np.cos(cog), vel * np.sin(cog), np.full(len(t), np.nan)], axis=1)
    g = GpsSamples(
        t, v[:, 0], v[:, 1], v[:, 2], v[:, 3].astype(np.int8), vel_ned=vned,
        speed=vel, course=cog, hacc=v[:, 6], vacc=v[:, 7], sacc=v[:, 8],
        nsats=v[:, 9].astype(np.int16), instance=instance, source=source, alt_ref="AMSL",
    ).sorted()
    return replace(g, course_held=held_course(g.course, previous_course, g.speed))


# ---------------------------------------------------------------------------------------
# accumulation


class _Stream:
    """Rows of one message stream of one system: raw stamp, arrival time, values."""

    __slots__ = ("owner", "t_raw", "t_arr", "seq", "rows")

    def __init__(self, owner: _System) -> None:
        self.owner = owner
        self.t_raw: list[int] = []
        self.t_arr: list[int] = []
        self.seq: list[int] = []  # receive order (arrival clocks can be stepped)
        self.rows: list[tuple[float, ...]] = []

    def add(self, t_raw: int, t_arr: int, row: tuple[float, ...]) -> None:
        self.t_raw.append(t_raw)
        self.t_arr.append(t_arr)
        self.seq.append(self.owner.cur_seq)
        self.rows.append(row)

    def __len__(self) -> int:
        return len(self.rows)


@dataclass
class _System:
    """Everything accumulated for one MAVLink system id."""

    streams: dict[str, _Stream] = field(default_factory=dict)
    counts: Counter = field(default_factory=Counter)
    heartbeat: tuple[int, int] | None = None  # (type, autopilot)
    statustext: list[str] = field(default_factory=list)
    #: PARAM_VALUE: the autopilot's parameters, as the GCS fetched them
    params: dict[str, float] = field(default_factory=dict)
    version: Any = None
    origin: tuple[int, float, float, float] | None = None  # arrival, lat, lon, alt
    origins: list[tuple[int, float, float, float]] = field(default_factory=list)  # seq, llh
    cur_seq: int = 0

    def stream(self, key: str) -> _Stream:
        s = self.streams.get(key)
        if s is None:
            s = self.streams[key] = _Stream(self)
        return s


# Stream keys. IMU-like: "IMU:<source>:<instance>", "MAG:...", "BARO:...", "GPS:..."
# Boot-stamped streams carry time_boot_ms * 1000; "usec" streams carry time_usec raw.
_BOOT_MS_SOURCES = {"SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "SCALED_PRESSURE",
                    "SCALED_PRESSURE2", "SCALED_PRESSURE3", "ATTITUDE",
                    "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SYSTEM_TIME"}
_NO_TIME_SOURCES = {"SIMSTATE"}


def _src(key: str) -> str:
    parts = key.split(":")
    return parts[1] if len(parts) > 1 else parts[0]


class MavlinkSensorMapper:
    """Streaming accumulator: ``add()`` every message, then ``build()`` a SensorLog.

    ``add(msg, t_arrival_us)`` takes a pymavlink message object (from a tlog or a live
    ``mavutil`` connection) and the time it was received in UNIX microseconds (tlog
    record time; ``None`` uses ``msg._timestamp`` if set, else the current time).
    Only the messages of the vehicle's system id (the first autopilot ``HEARTBEAT``;
    GCS and radio system ids are ignored) are used in :meth:`build`.
    """

    def __init__(self) -> None:
        self._systems: dict[int, _System] = {}
        self.vehicle_sysid: int | None = None
        self.vehicle_compid: int | None = None
        self._seq = 0
        self._handlers = {
            "HIGHRES_IMU": self._rows,
            "RAW_IMU": self._rows,
            "SCALED_IMU": self._rows,
            "SCALED_IMU2": self._rows,
            "SCALED_IMU3": self._rows,
            "GPS_RAW_INT": self._rows,
            "GPS2_RAW": self._rows,
            "SCALED_PRESSURE": self._rows,
            "SCALED_PRESSURE2": self._rows,
            "SCALED_PRESSURE3": self._rows,
            "SYSTEM_TIME": self._rows,
            "ATTITUDE": self._rows,
            "GLOBAL_POSITION_INT": self._rows,
            "LOCAL_POSITION_NED": self._rows,
            "GPS_GLOBAL_ORIGIN": self._origin,
            "SIMSTATE": self._rows,
            "HEARTBEAT": self._heartbeat,
            "AUTOPILOT_VERSION": self._version,
            "STATUSTEXT": self._statustext,
            "PARAM_VALUE": self._param,
        }

    # ------------------------------------------------------------------ feeding
    def add(self, msg: Any, t_arrival_us: int | None = None) -> None:
        """Accumulate one pymavlink message (``BAD_DATA`` and unknown ids are ignored)."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN"):
            return
        if t_arrival_us is None:
            ts = getattr(msg, "_timestamp", None)
            t_arrival_us = int(ts * 1e6) if ts else time.time_ns() // 1000
        sysid = msg.get_srcSystem()
        sysm = self._systems.get(sysid)
        if sysm is None:
            sysm = self._systems[sysid] = _System()
        sysm.counts[mtype] += 1
        h = self._handlers.get(mtype)
        if h is not None:
            self._seq += 1
            sysm.cur_seq = self._seq
            try:
                h(sysm, mtype, msg, int(t_arrival_us))
            except (AttributeError, TypeError, ValueError):
                sysm.counts["_undecodable_" + mtype] += 1

    def wanted_ids(self) -> set[int]:
        """Message ids :meth:`add` extracts data from (others are only counted)."""
        d = mavlink_dialect()
        return {getattr(d, "MAVLINK_MSG_ID_" + name) for name in self._handlers}

    def count(self, t_arrival_us: int, sysid: int, mtype: str) -> None:
        """Count a message that was not decoded (it carries nothing :meth:`add` uses)."""
        sysm = self._systems.get(sysid)
        if sysm is None:
            sysm = self._systems[sysid] = _System()
        sysm.counts[mtype] += 1

    # handlers: (system, type, msg, arrival) -> None
    def _heartbeat(self, s: _System, t: str, m: Any, ta: int) -> None:
        if s.heartbeat is None and m.autopilot != MAV_AUTOPILOT_INVALID and m.type not in _NON_VEHICLE_TYPES:
            s.heartbeat = (int(m.type), int(m.autopilot))
            if self.vehicle_sysid is None:
                self.vehicle_sysid = m.get_srcSystem()
                self.vehicle_compid = m.get_srcComponent()

    def _version(self, s: _System, t: str, m: Any, ta: int) -> None:
        s.version = m

    def _statustext(self, s: _System, t: str, m: Any, ta: int) -> None:
        if len(s.statustext) < 200:
            txt = m.text
            if isinstance(txt, bytes):
                txt = txt.decode("ascii", "replace")
            s.statustext.append(str(txt).rstrip("\x00").strip())

    def _param(self, s: _System, t: str, m: Any, ta: int) -> None:
        name = m.param_id
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        name = str(name).rstrip("\x00").strip()
        v = float(m.param_value)
        if name and len(s.params) < 5000 and math.isfinite(v):
            s.params[name] = v

    def _rows(self, s: _System, t: str, m: Any, ta: int) -> None:
        """Sensor and reference messages: the shared per-message conversion."""
        for key, traw, row in message_rows(m, t):
            s.stream(key).add(traw, ta, row)

    def _origin(self, s: _System, t: str, m: Any, ta: int) -> None:
        s.origins.append((s.cur_seq, m.latitude * _DEG7, m.longitude * _DEG7, m.altitude * 1e-3))

    # ------------------------------------------------------------------ building
    def message_counts(self, sysid: int | None = None) -> dict[str, int]:
        """Messages seen per type for ``sysid`` (default: the vehicle)."""
        sid = self._pick_sysid() if sysid is None else sysid
        s = self._systems.get(sid) if sid is not None else None
        return dict(sorted(s.counts.items())) if s else {}

    def _pick_sysid(self) -> int | None:
        if self.vehicle_sysid is not None:
            return self.vehicle_sysid
        best, nbest = None, 0
        for sid, s in self._systems.items():
            n = sum(len(v) for k, v in s.streams.items() if k.startswith("IMU:"))
            if n > nbest:
                best, nbest = sid, n
        return best

    def build(self, imu_instance: int | None = None, gps_instance: int | None = None) -> SensorLog:
        """Everything accumulated so far as a :class:`SensorLog` on the boot clock.

        ``imu_instance``: 0 = HIGHRES_IMU id 0, else RAW_IMU, else SCALED_IMU; 1 =
        SCALED_IMU2 (or HIGHRES_IMU id 1); 2 = SCALED_IMU3. ``gps_instance``: 0 =
        GPS_RAW_INT, 1 = GPS2_RAW. ``None`` picks the lowest instance with data.
        Raises :class:`InputError` (message without the file name) if there is no IMU
        or no GPS stream, or the requested instance is absent.
        """
        sid = self._pick_sysid()
        if sid is None:
            raise InputError("no MAVLink messages from a vehicle")
        main = _Builder(self._systems[sid], sid, self)
        log = main.build(imu_instance, gps_instance)
        sg = main._segments()
        bad = {k[len("_undecodable_"):]: v for k, v in self._systems[sid].counts.items()
               if k.startswith("_undecodable_") and v}
        if bad:
            what = ", ".join(f"{k} {v}" for k, v in sorted(bad.items()))
            log.warnings.append(f"dropped {sum(bad.values())} message(s) with undecodable, non-finite or "
                                f"implausible fields ({what})")
        if sg is None or sg["nseg"] < 2:
            return log
        # an autopilot reboot: every boot segment becomes a log of its own (on its own
        # boot clock); the pipeline replays each with its own alignment
        segments: list[SensorLog] = []
        skipped = []
        for k in range(sg["nseg"]):
            if k == sg["keep"]:
                segments.append(log)
                continue
            try:
                segments.append(_Builder(self._systems[sid], sid, self).build(imu_instance, gps_instance, k))
            except InputError as exc:
                skipped.append(f"{k + 1} ({exc})")
        log.boot_segments = segments
        msg = (f"boot clock reset {sg['nseg'] - 1} time(s) (autopilot reboot?): {sg['nseg']} boot segments "
               f"({'; '.join(sg['desc'])}); each is filtered with its own alignment, and info, --compare and "
               f"tune use segment {sg['keep'] + 1}")
        if skipped:
            msg += f"; segments without IMU/GPS data skipped: {', '.join(skipped)}"
        log.warnings.append(msg)
        return log


# ---------------------------------------------------------------------------------------
# clock mapping and container construction


def _unwrap_u32_us(t: np.ndarray) -> np.ndarray:
    """Undo wraps of a 32-bit microsecond counter (old ArduPilot RAW_IMU ``micros()``).

    A wrap is a drop from within 60 s of 2^32 to below 60 s; any other drop is left
    alone (a reboot, handled by the segment logic)."""
    if t.size < 2 or t.max() >= _U32:
        return t
    drop = (t[:-1] > _U32 - 60_000_000) & (t[1:] < 60_000_000)
    if not drop.any():
        return t
    wraps = np.concatenate([[0], np.cumsum(drop)])
    return t + wraps.astype(np.int64) * _U32


@dataclass
class _Clock:
    """Arrival->boot mapping of the kept boot segment."""

    ref_seq: np.ndarray  # receive order of boot-stamped messages (sorted)
    ref_d: np.ndarray  # arrival - boot for those
    win: tuple[int, int]  # receive-order window of the kept segment [lo, hi)
    unix_off: float | None  # median(time_unix_usec - boot) from SYSTEM_TIME
    ref_b: np.ndarray | None = None  # their boot times

    def boot_from_arrival(self, seq: np.ndarray, t_arr: np.ndarray) -> np.ndarray:
        """Boot time estimate: arrival minus the offset of the boot-stamped message
        received last before (or, failing that, first after) each message."""
        if self.ref_seq.size == 0:
            return t_arr.copy()
        idx = np.searchsorted(self.ref_seq, seq, side="right") - 1
        idx = np.clip(idx, 0, self.ref_seq.size - 1)
        return t_arr - self.ref_d[idx]

    def last_boot_stamp(self, seq: np.ndarray, t_arr: np.ndarray) -> np.ndarray:
        """Boot time of the boot-stamped message received last before (or, failing that,
        first after) each message: the time a fix without a usable stamp is given. It
        does not depend on how fast the packets arrive, so a link streamed at any speed
        times such a fix as the log's replay does."""
        if self.ref_seq.size == 0 or self.ref_b is None:
            return t_arr.copy()
        idx = np.searchsorted(self.ref_seq, seq, side="right") - 1
        idx = np.clip(idx, 0, self.ref_seq.size - 1)
        return self.ref_b[idx].copy()


class _Builder:
    def __init__(self, sysm: _System, sysid: int, mapper: MavlinkSensorMapper) -> None:
        self.s = sysm
        self.sysid = sysid
        self.mapper = mapper
        self.warnings: list[str] = []
        self.notes: dict[str, Any] = {}
        self.dropped: Counter = Counter()
        self.arrival_mapped: Counter = Counter()
        self._arr: dict[str, np.ndarray] = {}
        self._seq: dict[str, np.ndarray] = {}
        self._raw: dict[str, np.ndarray] = {}
        self._seg_cache: dict[str, Any] | None = None
        for key, st in sysm.streams.items():
            self._arr[key] = np.asarray(st.t_arr, dtype=np.int64)
            self._seq[key] = np.asarray(st.seq, dtype=np.int64)
            raw = np.asarray(st.t_raw, dtype=np.int64)
            if _src(key) == "RAW_IMU":
                raw = _unwrap_u32_us(raw)
            self._raw[key] = raw

    # -- clock ---------------------------------------------------------------------
    def _boot_refs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(receive order, arrival, boot time) of every boot-stamped sample, in order."""
        seqs, arrs, boots = [], [], []
        for key in self.s.streams:
            src = _src(key)
            raw = self._raw[key]
            if src in _BOOT_MS_SOURCES:
                ok = np.ones(raw.shape, bool)
            elif key.startswith(("IMU:", "MAG:", "BARO:")):
                ok = (raw > 0) & (raw < EPOCH_THRESHOLD_US)
            else:
                continue
            seqs.append(self._seq[key][ok])
            arrs.append(self._arr[key][ok])
            boots.append(raw[ok])
        if not arrs:
            e = np.empty(0, np.int64)
            return e, e, e
        q = np.concatenate(seqs)
        a = np.concatenate(arrs)
        b = np.concatenate(boots)
        order = np.argsort(q, kind="stable")
        return q[order], a[order], b[order]

    def _segments(self) -> dict[str, Any] | None:
        """Boot segments of the boot-stamped samples: per sample its segment and whether
        it is junk, the receive-order bounds of each segment, and the one kept as the
        log's main segment (the longest on its own boot clock; the later on a tie)."""
        if self._seg_cache is not None:
            return self._seg_cache
        q, a, b = self._boot_refs()
        if a.size == 0:
            return None
        d = a - b
        seg = np.zeros(a.size, dtype=np.int64)
        junk = np.zeros(a.size, dtype=bool)
        level = d[0]
        last_b = b[0]
        cur = 0
        starts = [0]
        look = 5
        steps = 0
        for i in range(1, a.size):
            if abs(d[i] - level) <= REBOOT_JUMP_US:
                level = d[i]
                last_b = max(last_b, b[i])
                seg[i] = cur
                continue
            nxt = d[i + 1: i + 1 + look]
            agree = int(np.sum(np.abs(nxt - d[i]) <= REBOOT_JUMP_US))
            if nxt.size and agree >= max(1, min(3, nxt.size)):
                if b[i] < last_b - REBOOT_JUMP_US:
                    # the boot clock went back: a reboot
                    cur += 1
                    starts.append(i)
                    last_b = b[i]
                else:
                    # boot time went on, arrival jumped: the GCS clock was stepped
                    steps += 1
                    last_b = max(last_b, b[i])
                level = d[i]
                seg[i] = cur
            else:
                junk[i] = True
                seg[i] = cur
        nseg = cur + 1
        spans = []  # each segment's length on its own boot clock
        desc = []
        for k in range(nseg):
            m = (seg == k) & ~junk
            spans.append((int(b[m].max() - b[m].min()) if m.any() else -1, k))
            if m.any():
                desc.append(f"{k + 1}: boot {b[m].min() * 1e-6:.1f}-{b[m].max() * 1e-6:.1f} s")
        self._seg_cache = {"q": q, "b": b, "d": d, "seg": seg, "junk": junk, "nseg": nseg, "steps": steps,
                           "bounds": [int(q[s]) for s in starts] + [2**62], "keep": max(spans)[1], "desc": desc}
        return self._seg_cache

    def _clock(self, segment: int | None = None) -> _Clock:
        """The arrival->boot clock of one boot segment (default: the kept one)."""
        sg = self._segments()
        if sg is None:
            self.warnings.append("no boot-time stamped messages: times are arrival times")
            self.notes["clock"] = "arrival"
            return _Clock(np.array([0]), np.array([0]), (-(2**62), 2**62), None)
        q, b, d, seg, junk, nseg = sg["q"], sg["b"], sg["d"], sg["seg"], sg["junk"], sg["nseg"]
        if sg["steps"]:
            self.notes["gcs_clock_steps"] = sg["steps"]
        keep = sg["keep"] if segment is None else segment
        if nseg > 1:
            self.notes["boot_segments"] = sg["desc"]
            self.notes["boot_segment"] = keep + 1
        nj = int(junk.sum())
        if nj:
            self.notes["junk_boot_stamps"] = nj
        bounds = sg["bounds"]
        m = (seg == keep) & ~junk
        lo = bounds[keep] if keep > 0 else -(2**62)
        hi = bounds[keep + 1]
        clock = _Clock(q[m], d[m], (lo, hi), None, b[m])
        # UNIX offset from SYSTEM_TIME of this segment
        if "SYSTEM_TIME" in self.s.streams:
            st = self.s.streams["SYSTEM_TIME"]
            unix = np.asarray([r[0] for r in st.rows], dtype=np.float64)
            sq = self._seq["SYSTEM_TIME"]
            ok = (unix > EPOCH_THRESHOLD_US) & (sq >= lo) & (sq < hi)
            if ok.any():
                off = unix[ok] - self._raw["SYSTEM_TIME"][ok]
                clock.unix_off = float(np.median(off))
                self.notes["unix_minus_boot_us"] = int(clock.unix_off)
                # the date (magnetic declination) from the first one: what a live link
                # knows when the filter starts (strapnav.geomag.log_year)
                self.notes["unix_minus_boot_first_us"] = float(off[0])
        self.notes["arrival_minus_boot_us"] = int(np.median(clock.ref_d))
        return clock

    def _times(self, key: str, clock: _Clock) -> tuple[np.ndarray, np.ndarray]:
        """Boot-clock times of a stream and the mask of rows to keep."""
        ta = self._arr[key]
        sq = self._seq[key]
        raw = self._raw[key]
        src = _src(key)
        keep = (sq >= clock.win[0]) & (sq < clock.win[1])
        est = clock.boot_from_arrival(sq, ta)
        if src in _NO_TIME_SOURCES:
            self.arrival_mapped[src] += int(keep.sum())
            return est, keep
        t = raw.copy()
        fallback = raw <= 0
        if src not in _BOOT_MS_SOURCES:
            epoch = raw >= EPOCH_THRESHOLD_US
            if epoch.any():
                if clock.unix_off is not None:
                    t[epoch] = raw[epoch] - np.int64(round(clock.unix_off))
                else:
                    fallback |= epoch
        bad = np.abs(t - est) > REBOOT_JUMP_US
        if key.startswith("GPS:"):
            # the fix is good even when its stamp is not: time it by the boot stamp of
            # the message received just before it (same telemetry burst)
            fallback |= bad
            t[fallback] = clock.last_boot_stamp(sq, ta)[fallback]
            nf = int((fallback & keep).sum())
            if nf:
                self.arrival_mapped[src] += nf
        else:
            junk = (bad | fallback) & keep
            if junk.any():
                self.dropped[src] += int(junk.sum())
            keep &= ~(bad | fallback)
        return t, keep

    # -- containers ----------------------------------------------------------------
    def _rows(self, key: str) -> np.ndarray:
        rows = self.s.streams[key].rows
        return np.asarray(rows, dtype=np.float64)

    def build(self, imu_instance: int | None, gps_instance: int | None,
              segment: int | None = None) -> SensorLog:
        clock = self._clock(segment)
        autopilot = self.s.heartbeat[1] if self.s.heartbeat else None
        is_ardupilot = autopilot in (None, MAV_AUTOPILOT_ARDUPILOTMEGA)

        imus: list[tuple[int, int, ImuSamples]] = []
        mags: list[tuple[int, int, MagSamples]] = []
        baros: list[tuple[int, int, BaroSamples]] = []
        gpss: list[GpsSamples] = []
        for key in sorted(self.s.streams):
            kind, _, rest = key.partition(":")
            if kind not in ("IMU", "MAG", "BARO", "GPS") or not rest:
                continue
            src, inst_s = rest.rsplit(":", 1)
            inst = int(inst_s)
            t, keep = self._times(key, clock)
            v = self._rows(key)
            if not keep.any():
                continue
            t, v = t[keep], v[keep]
            if kind == "IMU":
                imus.append((inst, imu_preference(src, is_ardupilot), imu_from_rows(t, v, inst, src)))
            elif kind == "MAG":
                mags.append((inst, imu_preference(src, is_ardupilot), mag_from_rows(t, v, inst, src)))
            elif kind == "BARO":
                baros.append((inst, baro_preference(src), baro_from_rows(t, v, inst, src)))
            else:
                gpss.append(gps_from_rows(t, v, inst, src))
                hd = v[:, 10][np.isfinite(v[:, 10]) & (v[:, 3] >= 3)]
                if hd.size:
                    self.notes.setdefault("gps_hdop_median", {})[inst] = round(float(np.median(hd)), 2)
                und = v[:, 11] - v[:, 2]
                und = und[np.isfinite(und) & (v[:, 3] >= 3)]
                if und.size:
                    self.notes.setdefault("gps_geoid_separation_m", {})[inst] = round(float(np.median(und)), 2)
        imus.sort(key=lambda s: (s[0], s[1]))
        mags.sort(key=lambda s: (s[0], s[1]))
        baros.sort(key=lambda s: (s[1], s[0]))
        gpss.sort(key=lambda g: g.instance)
        imus = [s for s in imus if len(s[2]) >= 2]

        if not imus:
            raise InputError("no IMU messages (HIGHRES_IMU, RAW_IMU, SCALED_IMU*) from the vehicle")
        if not gpss:
            raise InputError("no GPS messages (GPS_RAW_INT, GPS2_RAW) from the vehicle")
        have_imu = sorted({i for i, _, _ in imus})
        if imu_instance is None:
            sel = imus[0]
        else:
            cands = [s for s in imus if s[0] == imu_instance]
            if not cands:
                raise InputError(f"no IMU instance {imu_instance} (have {', '.join(map(str, have_imu))})")
            sel = cands[0]
        imu = sel[2]
        if imu.source == "RAW_IMU" and not is_ardupilot:
            self.warnings.append("RAW_IMU from a non-ArduPilot autopilot: assumed ArduPilot units (mG, mrad/s)")
        if gps_instance is None:
            gps = gpss[0]
        else:
            cands_g = [g for g in gpss if g.instance == gps_instance]
            if not cands_g:
                have = ", ".join(str(g.instance) for g in gpss)
                raise InputError(f"no GPS instance {gps_instance} (have {have})")
            gps = cands_g[0]
        mag = None
        for inst, _, c in mags:
            if c.source == imu.source and inst == imu.instance:
                mag = c
        if mag is None and mags:
            mag = mags[0][2]
        baro = baros[0][2] if baros else None

        refs = self._references(clock)
        if self.dropped:
            self.warnings.append(
                "dropped samples with inconsistent time stamps: "
                + ", ".join(f"{k} {v}" for k, v in sorted(self.dropped.items())))
        gps_mapped = {k: v for k, v in self.arrival_mapped.items() if k in ("GPS_RAW_INT", "GPS2_RAW")}
        if gps_mapped:
            self.warnings.append(
                "GPS time stamps missing or unusable, timed by arrival (+-link latency): "
                + ", ".join(f"{k} {v}" for k, v in sorted(gps_mapped.items())))
        meta = self._meta(clock)
        return SensorLog(
            imu=imu, gps=gps, mag=mag, baro=baro,
            imus=[s[2] for s in imus], gpss=gpss,
            mags=[s[2] for s in mags], baros=[s[2] for s in baros],
            reference=refs, meta=meta, warnings=self.warnings,
        )

    # -- references ----------------------------------------------------------------
    def _series(self, key: str, clock: _Clock) -> tuple[np.ndarray, np.ndarray] | None:
        if key not in self.s.streams:
            return None
        t, keep = self._times(key, clock)
        if not keep.any():
            return None
        v = self._rows(key)[keep]
        t = t[keep]
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        uniq = np.ones(t.size, bool)
        uniq[1:] = t[1:] != t[:-1]
        return t[uniq], v[uniq]

    @staticmethod
    def _interp(t: np.ndarray, ts: np.ndarray, vs: np.ndarray, angle: bool = False) -> np.ndarray:
        """Linear interpolation of ``vs`` (n, k) at ``t``; NaN outside or across gaps."""
        out = np.full((t.size, vs.shape[1]), np.nan)
        if ts.size == 0:
            return out
        i = np.searchsorted(ts, t, side="right")
        exact = (i > 0) & (ts[np.clip(i - 1, 0, ts.size - 1)] == t)
        out[exact] = vs[i[exact] - 1]
        inside = (i > 0) & (i < ts.size) & ~exact
        i0 = i[inside] - 1
        i1 = i[inside]
        gap = ts[i1] - ts[i0]
        ok = gap <= MAX_INTERP_GAP_US
        i0, i1 = i0[ok], i1[ok]
        w = ((t[inside][ok] - ts[i0]) / (ts[i1] - ts[i0]))[:, None]
        v0, v1 = vs[i0], vs[i1]
        if angle:
            v1 = v0 + wrap_pi(v1 - v0)
        val = v0 + w * (v1 - v0)
        if angle:
            val = wrap_pi(val)
        idx = np.nonzero(inside)[0][ok]
        out[idx] = val
        return out

    def _references(self, clock: _Clock) -> dict[str, ReferenceSolution]:
        refs: dict[str, ReferenceSolution] = {}
        att = self._series("ATTITUDE", clock)
        gpi = self._series("GLOBAL_POSITION_INT", clock)
        lpn = self._series("LOCAL_POSITION_NED", clock)

        def euler_at(t: np.ndarray) -> np.ndarray:
            return self._interp(t, att[0], att[1], angle=True) if att else np.full((t.size, 3), np.nan)

        if gpi:
            t, v = gpi
            lat, lon, alt = v[:, 0].copy(), v[:, 1].copy(), v[:, 2].copy()
            nopos = v[:, 6] > 0
            lat[nopos] = lon[nopos] = alt[nopos] = np.nan
            refs["ATTITUDE+GLOBAL_POSITION_INT"] = ReferenceSolution(
                t, lat, lon, alt, v[:, 3:6], euler_at(t), source="ATTITUDE+GLOBAL_POSITION_INT")
        elif att:
            t, v = att
            nan = np.full(t.size, np.nan)
            refs["ATTITUDE"] = ReferenceSolution(t, nan, nan, nan, np.full((t.size, 3), np.nan),
                                                 v, source="ATTITUDE")
        if lpn:
            t, v = lpn
            origin = self._ekf_origin(clock, refs.get("ATTITUDE+GLOBAL_POSITION_INT"), t, v[:, 0:3])
            if origin is not None:
                llh = ned_to_geodetic(v[:, 0:3], origin)
            else:
                llh = np.full((t.size, 3), np.nan)
            refs["LOCAL_POSITION_NED"] = ReferenceSolution(
                t, llh[:, 0], llh[:, 1], llh[:, 2], v[:, 3:6], euler_at(t), source="LOCAL_POSITION_NED")
        sim = self._series("SIMSTATE", clock)
        if sim:
            t, v = sim
            refs["SIMSTATE"] = ReferenceSolution(t, v[:, 3], v[:, 4], v[:, 5],
                                                 np.full((t.size, 3), np.nan), v[:, 0:3], source="SIMSTATE")
            self.notes["reference_timed_by_arrival"] = ["SIMSTATE"]
        return refs

    def _ekf_origin(self, clock: _Clock, gpi: ReferenceSolution | None, t: np.ndarray,
                    ned: np.ndarray) -> np.ndarray | None:
        origins = [o for o in self.s.origins if clock.win[0] <= o[0] < clock.win[1]]
        if origins:
            o = origins[-1]
            self.notes["ekf_origin"] = {"source": "GPS_GLOBAL_ORIGIN", "lat_deg": math.degrees(o[1]),
                                        "lon_deg": math.degrees(o[2]), "alt_m": o[3]}
            return np.array([o[1], o[2], o[3]])
        if gpi is None:
            return None
        # GPI and LPN are sent at different instants (1 Hz streams): carry the nearest
        # GPI fix (within 1 s) to each LPN time with its own velocity
        ok_g = np.isfinite(gpi.lat)
        tg = gpi.t_us[ok_g]
        if tg.size == 0:
            return None
        j = np.clip(np.searchsorted(tg, t), 1, tg.size) - 1
        j2 = np.clip(j + 1, 0, tg.size - 1)
        j = np.where(np.abs(tg[j2] - t) < np.abs(tg[j] - t), j2, j)
        dt = (t - tg[j]) * 1e-6
        ok = np.abs(dt) <= 1.0
        if not ok.any():
            return None
        g_llh = np.stack([gpi.lat, gpi.lon, gpi.alt_m], axis=1)[ok_g][j[ok]]
        g_vel = gpi.vel_ned[ok_g][j[ok]]
        llh = ned_to_geodetic(g_vel * dt[ok, None], g_llh)
        d = ned[ok]
        # origin = point from which each GPI fix lies at its LPN offset; refine twice
        o = np.median(ned_to_geodetic(-d, llh), axis=0)
        for _ in range(2):
            r = geodetic_to_ned(llh, o) - d
            o = ned_to_geodetic(-np.median(r, axis=0), o)
        self.notes["ekf_origin"] = {"source": "GLOBAL_POSITION_INT - LOCAL_POSITION_NED",
                                    "lat_deg": math.degrees(o[0]), "lon_deg": math.degrees(o[1]),
                                    "alt_m": float(o[2])}
        return np.asarray(o)

    # -- meta ----------------------------------------------------------------------
    def _meta(self, clock: _Clock) -> dict[str, Any]:
        dialect = mavlink_dialect()
        meta: dict[str, Any] = {"format": "mavlink", "sysid": self.sysid}
        if self.s.heartbeat:
            typ, ap = self.s.heartbeat
            meta["vehicle_type"] = _enum_name(dialect, "MAV_TYPE", typ)
            meta["autopilot"] = _enum_name(dialect, "MAV_AUTOPILOT", ap)
        fw = _firmware(self.s)
        if fw:
            meta["firmware"] = fw
        meta["message_counts"] = dict(sorted(self.s.counts.items()))
        others = {sid: sum(s.counts.values()) for sid, s in self.mapper._systems.items() if sid != self.sysid}
        if others:
            meta["other_sysids"] = others
        meta["gps_alt_ref"] = "AMSL"
        meta["gps_time"] = _gps_time_kind(self, clock)
        meta.update(self.notes)
        if self.arrival_mapped:
            meta["timed_by_arrival"] = dict(self.arrival_mapped)
        if self.s.statustext:
            meta["statustext"] = self.s.statustext[:50]
        if self.s.params:
            meta["params"] = dict(self.s.params)
            ap = self.s.heartbeat[1] if self.s.heartbeat else None
            # PX4 sends integer parameters bytewise in the float: only its float EKF2_GPS_DELAY is read
            delay = (autopilot_gps_delay(self.s.params, self.s.statustext) if ap == MAV_AUTOPILOT_ARDUPILOTMEGA
                     else px4_gps_delay(self.s.params) if ap == MAV_AUTOPILOT_PX4 else None)
            if delay is not None:
                # said by info, not applied: live cannot know it before the parameters
                # arrive, and a tlog replays as the same stream does live
                meta["autopilot_gps_delay_link_s"], meta["autopilot_gps_delay_param"] = delay
        return meta


def _gps_time_kind(b: _Builder, clock: _Clock) -> str:
    kinds = set()
    for key in b.s.streams:
        if key.startswith("GPS:"):
            raw = b._raw[key]
            if (raw >= EPOCH_THRESHOLD_US).any():
                kinds.add("unix (mapped with SYSTEM_TIME)" if clock.unix_off is not None else "unix (mapped by arrival)")
            if ((raw > 0) & (raw < EPOCH_THRESHOLD_US)).any():
                kinds.add("boot")
    return ", ".join(sorted(kinds)) or "arrival"


def _enum_name(dialect: ModuleType, enum: str, value: int) -> str:
    try:
        name = dialect.enums[enum][value].name
    except (KeyError, AttributeError):
        return str(value)
    return name.removeprefix(enum + "_")


_FW_RE = re.compile(r"^(Ardu\w+|APM:\w+|PX4\w*)\b.*\bV?\d+\.\d+", re.IGNORECASE)


def _firmware(s: _System) -> str | None:
    for txt in s.statustext:
        if _FW_RE.match(txt):
            return txt
    v = s.version
    if v is None:
        return None
    sw = int(v.flight_sw_version)
    major, minor, patch, typ = (sw >> 24) & 0xFF, (sw >> 16) & 0xFF, (sw >> 8) & 0xFF, sw & 0xFF
    kind = {0: "-dev", 64: "-alpha", 128: "-beta", 192: "-rc", 255: ""}.get(typ, f"-type{typ}")
    git = bytes(int(c) & 0xFF for c in v.flight_custom_version).rstrip(b"\x00").decode("ascii", "replace")
    return f"{major}.{minor}.{patch}{kind}" + (f" ({git})" if git else "")
