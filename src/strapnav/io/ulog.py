"""PX4 ULog (``.ulg``) reader built on pyulog, loading only the topics it needs.

Topics and units (PX4 uORB message definitions; older and newer layouts both handled):

* ``sensor_combined``: ``gyro_rad[0..2]`` rad/s and ``accelerometer_m_s2[0..2]`` m/s^2
  are averages over ``gyro_integral_dt`` / ``accelerometer_integral_dt`` (µs), so
  ``ImuSamples.dt_s = gyro_integral_dt * 1e-6``. ``timestamp`` is the gyro sample time.
  The old layout (PX4 <= 1.7) also carries ``magnetometer_ga[0..2]`` and
  ``baro_alt_meter``/``baro_temp_celcius`` with ``*_timestamp_relative`` offsets.
* GPS: ``vehicle_gps_position`` (preferred) and ``sensor_gps``. Position is either
  ``lat``/``lon`` int32 1e-7 deg with ``alt`` int32 mm (older) or ``latitude_deg``/
  ``longitude_deg`` float64 deg with ``altitude_msl_m`` (newer); both AMSL. Velocity
  ``vel_n_m_s``/``vel_e_m_s``/``vel_d_m_s`` (NaN where ``vel_ned_valid`` is 0), horizontal
  speed from vel_n/vel_e (``vel_m_s`` is 3-D in some PX4 versions, e.g. ASCEND_test.ulg;
  used only where the NED velocity is invalid), course ``cog_rad``, ``eph``/``epv`` m (1-sigma), ``s_variance_m_s``
  (despite its name PX4 documents it as the speed accuracy in m/s, used as ``sacc``),
  ``fix_type``, ``satellites_used``. ``t_us`` is the topic ``timestamp`` (publication
  time); ``meta['gps_sample_lag_ms']`` gives the median ``timestamp - timestamp_sample``
  where that field is filled (it is 0 throughout in some PX4 1.15 logs).
* Magnetometer: ``vehicle_magnetometer.magnetometer_ga`` (calibrated, body FRD, gauss),
  else the old ``sensor_combined.magnetometer_ga``, else ``sensor_mag`` x/y/z (gauss;
  in newer PX4 this is the uncalibrated sensor frame: its ``source`` says so).
* Barometer: ``vehicle_air_data`` (``baro_pressure_pa``, ``baro_alt_meter``,
  ``baro_temp_celcius``), ``sensor_baro`` (``pressure`` in Pa, or in mbar in old logs:
  detected by magnitude; ``temperature`` deg C), old ``sensor_combined`` baro fields
  (altitude only, pressure NaN).

Multi-instance topics are told apart by ``multi_id``; instance numbers in
:class:`~strapnav.sensors.SensorLog` count the topics in the order above.
Time stamps are kept exactly as logged: µs since boot, except logs whose clock is
absolute (e.g. ~1.71e15 µs); either way it is one clock for the whole log.

Reference solutions (``SensorLog.reference``):

* ``vehicle_attitude``: quaternion ``q`` = [w, x, y, z] rotating body to NED, converted
  to the rotation matrix R_nv/b and then to Z-Y-X Euler via
  :func:`strapnav.frames.euler_from_C_b_nv` of its transpose R_b/nv (eq. 2.35).
* ``vehicle_local_position``: ``x, y, z`` NED about ``ref_lat/ref_lon/ref_alt``
  (geodetic where ``xy_global``/``z_global``), velocity ``vx, vy, vz``.
* ``vehicle_global_position``: ``lat``, ``lon``, ``alt`` (and ``vel_n/e/d`` in old logs).
* ``PX4``: one combined solution on the ``vehicle_local_position`` time stamps: its
  velocity, the global position linearly interpolated (NaN outside its span or across
  gaps > 1 s) and the attitude quaternion interpolated component-wise (sign-aligned,
  renormalised).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from strapnav.earth import ned_to_geodetic
from strapnav.errors import InputError
from strapnav.frames import euler_from_C_b_nv
from strapnav.io._common import describe_instances, pick_instance, report_progress
from strapnav.io.ardupilot import px4_gps_delay
from strapnav.sensors import (
    BaroSamples,
    GpsSamples,
    ImuSamples,
    MagSamples,
    ReferenceSolution,
    SensorLog,
    pressure_altitude,
)

ULOG_MAGIC = b"ULog\x01\x12\x35"

TOPICS = [
    "sensor_combined",
    "vehicle_gps_position",
    "sensor_gps",
    "vehicle_magnetometer",
    "sensor_mag",
    "vehicle_air_data",
    "sensor_baro",
    "vehicle_attitude",
    "vehicle_local_position",
    "vehicle_global_position",
]

_REL_INVALID = 0x7FFFFFFF  # PX4 RELATIVE_TIMESTAMP_INVALID
_DEG = np.pi / 180.0


def sniff_ulog(head: bytes) -> bool:
    """True if ``head`` starts with the ULog file magic ``'ULog' 0x01 0x12 0x35``."""
    return head[: len(ULOG_MAGIC)] == ULOG_MAGIC


def _sorted(s: Any) -> Any:
    t = s.t_us
    if t.shape[0] < 2 or bool(np.all(t[1:] > t[:-1])):
        return s
    return s.sorted()


class _Topic:
    def __init__(self, d: Any) -> None:
        self.name: str = d.name
        self.multi_id: int = int(d.multi_id)
        self.data: dict[str, NDArray[Any]] = d.data
        self.t_us = self.data["timestamp"].astype(np.int64)

    def __len__(self) -> int:
        return int(self.t_us.shape[0])

    def has(self, *names: str) -> bool:
        return all(n in self.data for n in names)

    def f(self, name: str) -> NDArray[np.float64]:
        v = self.data.get(name)
        return np.full(len(self), np.nan) if v is None else v.astype(np.float64)

    def vec(self, base: str, n: int = 3) -> NDArray[np.float64]:
        return np.stack([self.f(f"{base}[{k}]") for k in range(n)], axis=-1)

    @property
    def label(self) -> str:
        return f"ULog {self.name}" + (f"[{self.multi_id}]" if self.multi_id else "")


def _imus(topics: dict[str, list[_Topic]]) -> list[ImuSamples]:
    out = []
    for k, tp in enumerate(topics.get("sensor_combined", [])):
        if not tp.has("gyro_rad[0]", "accelerometer_m_s2[0]") or len(tp) == 0:
            continue
        dt = tp.f("gyro_integral_dt") * 1e-6
        out.append(
            _sorted(
                ImuSamples(
                    t_us=tp.t_us,
                    gyro=tp.vec("gyro_rad"),
                    accel=tp.vec("accelerometer_m_s2"),
                    dt_s=np.where(dt > 0, dt, np.nan),
                    instance=k,
                    source=tp.label + " (averages over *_integral_dt)",
                )
            )
        )
    return out


def _gps_one(tp: _Topic, inst: int) -> GpsSamples:
    if tp.has("latitude_deg"):
        lat, lon = tp.f("latitude_deg"), tp.f("longitude_deg")
        alt = tp.f("altitude_msl_m")
    else:
        lat, lon = tp.f("lat") * 1e-7, tp.f("lon") * 1e-7
        alt = tp.f("alt") * 1e-3
    vel = np.stack([tp.f("vel_n_m_s"), tp.f("vel_e_m_s"), tp.f("vel_d_m_s")], axis=-1)
    if tp.has("vel_ned_valid"):
        vel[tp.data["vel_ned_valid"] == 0] = np.nan
    return GpsSamples(
        t_us=tp.t_us,
        lat=lat * _DEG,
        lon=lon * _DEG,
        alt_m=alt,
        fix_type=tp.data["fix_type"].astype(np.int8) if tp.has("fix_type") else np.zeros(len(tp)),
        vel_ned=vel,
        speed=np.where(np.isfinite(vel[:, 0]), np.hypot(vel[:, 0], vel[:, 1]), tp.f("vel_m_s")),
        course=tp.f("cog_rad"),
        hacc=tp.f("eph"),
        vacc=tp.f("epv"),
        sacc=tp.f("s_variance_m_s"),
        nsats=tp.data["satellites_used"].astype(np.int16) if tp.has("satellites_used") else [],
        instance=inst,
        source=tp.label,
        alt_ref="AMSL",
    )


def _release(v: object) -> str:
    """PX4 ``ver_sw_release`` (0xAABBCCTT: major, minor, patch, type) as ``v1.15.0``."""
    try:
        n = int(v)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        return str(v)
    return f"v{(n >> 24) & 0xFF}.{(n >> 16) & 0xFF}.{(n >> 8) & 0xFF}"


def _gpss(topics: dict[str, list[_Topic]], meta: dict[str, Any]) -> list[GpsSamples]:
    out: list[GpsSamples] = []
    lags: dict[str, float] = {}
    for name in ("vehicle_gps_position", "sensor_gps"):
        for tp in topics.get(name, []):
            if len(tp) == 0 or not (tp.has("lat") or tp.has("latitude_deg")):
                continue
            out.append(_sorted(_gps_one(tp, len(out))))
            if tp.has("timestamp_sample"):
                ts = tp.data["timestamp_sample"].astype(np.int64)
                ok = ts > 0  # some PX4 versions log 0 here
                if ok.any():
                    lags[tp.label] = float(np.median(tp.t_us[ok] - ts[ok])) * 1e-3
            if "utc_year" not in meta and tp.has("time_utc_usec"):
                utc = tp.data["time_utc_usec"].astype(np.float64)
                utc = utc[utc > 1e15]  # 0 until the receiver knows the time
                if utc.size:
                    meta["utc_year"] = 1970.0 + float(utc[0]) * 1e-6 / (365.2425 * 86400.0)
            if "utc_minus_boot_us" not in meta and tp.has("time_utc_usec"):
                utc = tp.data["time_utc_usec"].astype(np.int64)
                ok = utc > 10**15
                if ok.any():  # UTC - boot clock, median over the fixes that carry UTC
                    meta["utc_minus_boot_us"] = int(np.median(utc[ok] - tp.t_us[ok]))
                    meta["utc_source"] = f"{tp.label}.time_utc_usec"
    if lags:
        meta["gps_sample_lag_ms"] = lags
    return out


def _rel_times(tp: _Topic, rel_field: str) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    rel = tp.data[rel_field].astype(np.int64)
    ok = rel != _REL_INVALID
    return tp.t_us + np.where(ok, rel, 0), ok


def _mags(topics: dict[str, list[_Topic]]) -> list[MagSamples]:
    out: list[MagSamples] = []
    for tp in topics.get("vehicle_magnetometer", []):
        if len(tp) and tp.has("magnetometer_ga[0]"):
            out.append(
                _sorted(MagSamples(tp.t_us, tp.vec("magnetometer_ga"), len(out), tp.label + " (calibrated, body)",
                                   calibrated=True))
            )
    for tp in topics.get("sensor_combined", []):
        if len(tp) and tp.has("magnetometer_ga[0]", "magnetometer_timestamp_relative"):
            t, ok = _rel_times(tp, "magnetometer_timestamp_relative")
            # PX4's sensors module publishes sensor_combined after applying the calibration
            s = MagSamples(t, tp.vec("magnetometer_ga"), len(out), tp.label + " magnetometer_ga (calibrated, body)",
                           calibrated=True)
            out.append(s.select(ok).sorted())
    if not out:
        for tp in topics.get("sensor_mag", []):
            if len(tp) and tp.has("x", "y", "z"):
                xyz = np.stack([tp.f("x"), tp.f("y"), tp.f("z")], axis=-1)
                out.append(_sorted(MagSamples(tp.t_us, xyz, len(out), tp.label + " (sensor frame, uncalibrated)")))
    return out


def _baros(topics: dict[str, list[_Topic]]) -> list[BaroSamples]:
    out: list[BaroSamples] = []
    for tp in topics.get("vehicle_air_data", []):
        if len(tp) and tp.has("baro_pressure_pa"):
            out.append(
                _sorted(
                    BaroSamples(
                        tp.t_us,
                        tp.f("baro_pressure_pa"),
                        alt_m=tp.f("baro_alt_meter"),
                        temperature_c=tp.f("baro_temp_celcius"),
                        instance=len(out),
                        source=tp.label + " (alt: ISA pressure altitude)",
                    )
                )
            )
    for tp in topics.get("sensor_baro", []):
        if len(tp) and tp.has("pressure"):
            p = tp.f("pressure")
            unit = "Pa"
            if np.nanmedian(p) < 2000.0:  # old sensor_baro logged mbar (hPa)
                p = p * 100.0
                unit = "mbar"
            alt = tp.f("altitude") if tp.has("altitude") else pressure_altitude(p)
            out.append(
                _sorted(
                    BaroSamples(
                        tp.t_us, p, alt_m=alt, temperature_c=tp.f("temperature"),
                        instance=len(out), source=f"{tp.label} (pressure logged in {unit})",
                    )
                )
            )
    for tp in topics.get("sensor_combined", []):
        if len(tp) and tp.has("baro_alt_meter", "baro_timestamp_relative"):
            t, ok = _rel_times(tp, "baro_timestamp_relative")
            s = BaroSamples(
                t, np.full(len(tp), np.nan), alt_m=tp.f("baro_alt_meter"),
                temperature_c=tp.f("baro_temp_celcius"), instance=len(out),
                source=tp.label + " baro_alt_meter (no pressure)",
            )
            out.append(s.select(ok).sorted())
    return out


# --------------------------------------------------------------------------- reference


def quat_to_C_nv_b(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Body-to-NED rotation matrix of unit quaternions ``q = [w, x, y, z]`` (Hamilton,
    PX4 ``vehicle_attitude.q``); its transpose is R_b/nv of eq. 2.35."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    c = np.empty(q.shape[:-1] + (3, 3))
    c[..., 0, 0] = 1 - 2 * (y * y + z * z)
    c[..., 0, 1] = 2 * (x * y - w * z)
    c[..., 0, 2] = 2 * (x * z + w * y)
    c[..., 1, 0] = 2 * (x * y + w * z)
    c[..., 1, 1] = 1 - 2 * (x * x + z * z)
    c[..., 1, 2] = 2 * (y * z - w * x)
    c[..., 2, 0] = 2 * (x * z - w * y)
    c[..., 2, 1] = 2 * (y * z + w * x)
    c[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return c


def _euler_from_q(q: NDArray[np.float64]) -> NDArray[np.float64]:
    return euler_from_C_b_nv(np.swapaxes(quat_to_C_nv_b(q), -1, -2))


def _interp(t: NDArray[np.int64], ts: NDArray[np.int64], v: NDArray[np.float64], max_gap_us: int) -> NDArray[np.float64]:
    """Linear interpolation of ``v(ts)`` at ``t``; NaN outside ``ts`` or across gaps."""
    out = np.full((t.shape[0],) + v.shape[1:], np.nan)
    if ts.shape[0] < 2:
        return out
    tf, tsf = t.astype(np.float64), ts.astype(np.float64)
    j = np.clip(np.searchsorted(ts, t), 1, ts.shape[0] - 1)
    ok = (t >= ts[0]) & (t <= ts[-1]) & ((ts[j] - ts[j - 1]) <= max_gap_us)
    flat = v.reshape(v.shape[0], -1)
    res = np.stack([np.interp(tf, tsf, flat[:, k]) for k in range(flat.shape[1])], axis=-1)
    out[ok] = res[ok].reshape((-1,) + v.shape[1:])
    return out


def _references(topics: dict[str, list[_Topic]]) -> dict[str, ReferenceSolution]:
    refs: dict[str, ReferenceSolution] = {}
    att = next((tp for tp in topics.get("vehicle_attitude", []) if len(tp) and tp.has("q[0]")), None)
    lpos = next((tp for tp in topics.get("vehicle_local_position", []) if len(tp) and tp.has("x")), None)
    gpos = next((tp for tp in topics.get("vehicle_global_position", []) if len(tp) and tp.has("lat")), None)

    def nan(n: int, k: int | None = None) -> NDArray[np.float64]:
        return np.full((n,) if k is None else (n, k), np.nan)

    if att is not None:
        q = att.vec("q", 4)
        refs["vehicle_attitude"] = _sorted(
            ReferenceSolution(att.t_us, nan(len(att)), nan(len(att)), nan(len(att)), nan(len(att), 3),
                              _euler_from_q(q), source=att.label)
        )
    if lpos is not None:
        n = len(lpos)
        ned = np.stack([lpos.f("x"), lpos.f("y"), lpos.f("z")], axis=-1)
        ref = np.stack([lpos.f("ref_lat") * _DEG, lpos.f("ref_lon") * _DEG, lpos.f("ref_alt")], axis=-1)
        xy_ok = (lpos.data["xy_global"] != 0) if lpos.has("xy_global") else np.ones(n, bool)
        z_ok = (lpos.data["z_global"] != 0) if lpos.has("z_global") else np.ones(n, bool)
        ok = xy_ok & np.isfinite(ref).all(axis=1) & np.isfinite(ned).all(axis=1)
        llh = nan(n, 3)
        if ok.any():
            llh[ok] = ned_to_geodetic(ned[ok], ref[ok])
        llh[~z_ok, 2] = np.nan
        heading = lpos.f("heading") if lpos.has("heading") else lpos.f("yaw")
        euler = nan(n, 3)
        euler[:, 2] = heading
        refs["vehicle_local_position"] = _sorted(
            ReferenceSolution(lpos.t_us, llh[:, 0], llh[:, 1], llh[:, 2],
                              np.stack([lpos.f("vx"), lpos.f("vy"), lpos.f("vz")], axis=-1),
                              euler, source=lpos.label + " (euler: heading only)")
        )
    if gpos is not None:
        n = len(gpos)
        vel = np.stack([gpos.f("vel_n"), gpos.f("vel_e"), gpos.f("vel_d")], axis=-1)
        refs["vehicle_global_position"] = _sorted(
            ReferenceSolution(gpos.t_us, gpos.f("lat") * _DEG, gpos.f("lon") * _DEG, gpos.f("alt"), vel,
                              nan(n, 3), source=gpos.label)
        )
    if lpos is not None and (att is not None or gpos is not None):
        lp = refs["vehicle_local_position"]
        t = lp.t_us
        n = len(lp)
        euler = nan(n, 3)
        if att is not None:
            order = np.argsort(att.t_us, kind="stable")
            q = att.vec("q", 4)[order]
            q = q / np.linalg.norm(q, axis=1, keepdims=True)
            # sign continuity so component-wise interpolation follows the short arc
            flips = np.concatenate([[1.0], np.sign(np.sum(q[1:] * q[:-1], axis=1))])
            flips[flips == 0] = 1.0
            q = q * np.cumprod(flips)[:, None]
            qi = _interp(t, att.t_us[order], q, 1_000_000)
            good = np.isfinite(qi).all(axis=1)
            euler[good] = _euler_from_q(qi[good])
        lat, lon, alt = lp.lat.copy(), lp.lon.copy(), lp.alt_m.copy()
        if gpos is not None:
            g = refs["vehicle_global_position"]
            gi = _interp(t, g.t_us, np.stack([g.lat, g.lon, g.alt_m], axis=-1), 1_000_000)
            have = np.isfinite(gi).all(axis=1)
            lat[have], lon[have], alt[have] = gi[have, 0], gi[have, 1], gi[have, 2]
        refs["PX4"] = ReferenceSolution(
            t, lat, lon, alt, lp.vel_ned, euler,
            source="PX4 vehicle_local_position time base + vehicle_global_position + vehicle_attitude",
        )
    return refs


# --------------------------------------------------------------------------- public




class _NoProgress(BaseException):
    """Raised through pyulog (which catches ``Exception`` subclasses while it resyncs)."""


class _GuardedFile:
    """The file as pyulog reads it, with a guard against a parser that stops advancing.

    pyulog (1.x) resynchronises over a corrupt message by seeking back and reading again
    one byte further on; when such a message is cut short by the end of the file, its
    seek goes back further than it read and the same bytes are read forever (a hang
    found by ``scripts/fuzz_logs.py``). Legitimate resyncs move the furthest byte read
    forward at least every ~65 k reads (the largest message); 400 000 reads without
    getting further is taken as that loop and stops the parse. pyulog gets a file
    object, so this reader closes the file itself (pyulog leaves it open when it raises).
    """

    _LIMIT = 400_000

    def __init__(self, fh: Any) -> None:
        self._fh = fh
        self._furthest = 0
        self._stalled = 0

    def read(self, n: int = -1) -> bytes:
        data = self._fh.read(n)
        end = self._fh.tell()
        if end > self._furthest:
            self._furthest = end
            self._stalled = 0
        else:
            self._stalled += 1
            if self._stalled > self._LIMIT:
                raise _NoProgress
        return data

    def seek(self, *args: Any) -> int:
        return self._fh.seek(*args)

    def tell(self) -> int:
        return self._fh.tell()

    def close(self) -> None:  # the ``with`` in read_ulog closes the file
        pass


def _params(raw: dict[str, Any]) -> dict[str, float]:
    """Numeric, finite parameter values; a corrupt one (pyulog hands back the raw bytes
    of a value it could not decode, e.g. ``b'\\x00\\x00\\x80?'``) is left out."""
    out: dict[str, float] = {}
    for k, v in raw.items():
        if isinstance(v, (bytes, bytearray, str)):
            continue
        try:
            f = float(v)
        except (TypeError, ValueError, OverflowError):
            continue
        if math.isfinite(f):
            out[str(k)] = f
    return out


def read_ulog(
    path: str | os.PathLike[str],
    imu: int | None = None,
    gps: int | None = None,
    progress: Callable[[float], Any] | Any = None,
) -> SensorLog:
    """Read a PX4 ULog into a :class:`~strapnav.sensors.SensorLog` (see module notes).

    ``imu``/``gps`` select an instance; by default the primary IMU is the first
    ``sensor_combined`` and the primary GPS the first GPS topic instance with a 3D fix.
    ``progress`` is called (or its ``update`` method) with the number of bytes done
    (out of the file size).
    Raises :class:`~strapnav.errors.InputError` for a file that is not a readable ULog
    or has no IMU or GPS topic.
    """
    from pyulog import ULog  # imported lazily: pyulog is only needed for .ulg files

    p = str(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(16)
            size = os.fstat(fh.fileno()).st_size
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror or exc})") from None
    if not sniff_ulog(head):
        raise InputError(f"{p}: not a ULog file (bad magic at byte 0)")
    report_progress(progress, 0.0, size)
    noise = io.StringIO()
    try:
        with open(p, "rb") as raw, contextlib.redirect_stdout(noise), contextlib.redirect_stderr(noise):
            ulog = ULog(_GuardedFile(raw), TOPICS, disable_str_exceptions=True)
    except _NoProgress:
        raise InputError(f"{p}: unreadable ULog (the parser stopped advancing: corrupt message "
                         "sizes)") from None
    except Exception as exc:  # pyulog raises assorted exceptions on corrupt files
        raise InputError(f"{p}: unreadable ULog ({type(exc).__name__}: {exc})") from None
    report_progress(progress, 0.8, size)
    topics: dict[str, list[_Topic]] = {}
    for d in sorted(ulog.data_list, key=lambda d: (d.name, d.multi_id)):
        if "timestamp" in d.data:
            topics.setdefault(d.name, []).append(_Topic(d))
    meta: dict[str, Any] = {"format": "ULog"}
    imus = _imus(topics)
    if not imus:
        raise InputError(f"{p}: ULog has no sensor_combined (IMU) data")
    gpss = _gpss(topics, meta)
    if not gpss:
        raise InputError(f"{p}: ULog has no vehicle_gps_position/sensor_gps data")
    mags = _mags(topics)
    baros = _baros(topics)
    prim_imu = pick_instance(imus, imu, "IMU", p)
    prim_gps = pick_instance(gpss, gps, "GPS", p, prefer=lambda s: bool(np.any(s.good())))
    info = ulog.msg_info_dict
    meta.update(
        {
            "firmware": " ".join(
                _release(info[k]) if k == "ver_sw_release" else str(info[k])
                for k in ("sys_name", "ver_sw_release", "ver_sw") if k in info
            ),
            "hardware": info.get("ver_hw", ""),
            "start_timestamp_us": int(ulog.start_timestamp),
            "last_timestamp_us": int(ulog.last_timestamp),
            "time_base": "ULog timestamp (µs; since boot unless the log clock is absolute)",
            "imus": describe_instances(imus),
            "gpss": describe_instances(gpss),
            "mags": describe_instances(mags),
            "baros": describe_instances(baros),
            "gps_alt_ref": "AMSL",
            "topics": {
                f"{n}[{tp.multi_id}]" if tp.multi_id else n: len(tp)
                for n, tps in topics.items()
                for tp in tps
            },
            "params": _params(ulog.initial_parameters),
        }
    )
    warnings: list[str] = []
    notes: list[str] = []
    if ulog.dropouts:
        total = sum(int(d.duration) for d in ulog.dropouts)
        notes.append(
            f"{len(ulog.dropouts)} logging dropout(s), {total} ms in total "
            f"(first at t={int(ulog.dropouts[0].timestamp)} µs)"
        )
    printed = [ln.strip() for ln in noise.getvalue().splitlines() if ln.strip()]
    if printed:
        notes.append(f"pyulog: {printed[0]}" + (f" (+{len(printed) - 1} more)" if len(printed) > 1 else ""))
    if notes:
        warnings.append(f"{p}: " + "; ".join(notes))
    gdel = px4_gps_delay(meta.get("params", {}))
    if gdel is not None:
        meta["autopilot_gps_delay_s"], meta["autopilot_gps_delay_param"] = gdel
    refs = _references(topics)
    report_progress(progress, 1.0, size)
    return SensorLog(
        imu=prim_imu,
        gps=prim_gps,
        mag=mags[0] if mags else None,
        baro=baros[0] if baros else None,
        imus=imus,
        gpss=gpss,
        mags=mags,
        baros=baros,
        reference=refs,
        meta=meta,
        warnings=warnings,
    )
