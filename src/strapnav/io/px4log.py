"""Legacy PX4 sdlog2 (``.px4log``) reader: PX4's log format before ULog.

The file is framed like a DataFlash log (``0xA3 0x95 <type>`` records described by
``FMT`` records; pymavlink's ``DFReader`` reads both), so the scan and the column
gather are :mod:`strapnav.io.dataflash`'s. What differs (PX4 ``sdlog2_messages.h``):

* Records carry **no time stamp**. sdlog2 writes a ``TIME`` record (``StartTime``, µs
  since boot, ``uint64``) before each batch of records it logs in one loop turn; every
  record takes the ``StartTime`` of the last ``TIME`` before it in the file. Records
  before the first ``TIME`` are left out.
* ``IMU``/``IMU1``/``IMU2`` (instances 0/1/2): ``AccX..Z`` m/s², ``GyroX..Z`` rad/s,
  body FRD, instantaneous samples (``dt_s`` NaN); ``MagX..Z`` gauss, the magnetometer
  of the same instance.
* ``SENS``: ``BaroPres`` millibar (hPa, -> Pa), ``BaroAlt`` m, ``BaroTemp`` °C.
* ``GPS``: ``Lat``/``Lon`` int32 1e-7 deg, ``Alt`` m AMSL, ``VelN/E/D`` m/s, ``Cog``
  rad, ``EPH``/``EPV`` m, ``Fix`` (3 = 3D), ``nSat``; ``GPSTime`` µs UTC (the year, for
  the declination).
* Onboard estimate: ``GPOS`` (Lat/Lon, VelN/E/D) and ``ATT`` (Roll/Pitch/Yaw rad).
  ``GPOS.Alt`` is not AMSL in these logs (it sits near the local reference ``LPOS.RAlt``,
  ~200 m below the GPS altitude in the shared log), so the reference altitude is
  ``GPOS.Alt`` plus the median offset to the GPS fixes: GPS-anchored, as the DataFlash
  reader does without an EKF origin. ``LPOS`` (X/Y/Z about RLat/RLon, VX/VY/VZ) is a
  second entry with the same anchoring.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from strapnav.earth import ned_to_geodetic
from strapnav.errors import InputError
from strapnav.io._common import describe_instances, pick_instance, report_progress
from strapnav.io.dataflash import _cstr, _Log, _Msg, _params
from strapnav.sensors import (
    BaroSamples,
    GpsSamples,
    ImuSamples,
    MagSamples,
    ReferenceSolution,
    SensorLog,
)

_DEG = np.pi / 180.0


def is_px4log(log: _Log) -> bool:
    """A DataFlash-framed file in sdlog2's layout: a ``TIME`` message with ``StartTime``
    and IMU records without a time field."""
    t = log.by_name.get("TIME")
    imu = log.by_name.get("IMU")
    return (t is not None and "StartTime" in t.columns
            and (imu is None or not ({"TimeUS", "TimeMS"} & set(imu.columns))))


class _Timed:
    """Records of one message with the ``StartTime`` of the ``TIME`` before each."""

    def __init__(self, log: _Log, name: str, t_off: NDArray[np.int64], t_val: NDArray[np.int64]) -> None:
        got = log.records(name)
        self.name = name
        if got is None or t_off.size == 0:
            self.msg = None
            return
        rec, offs = got
        k = np.searchsorted(t_off, offs, side="right") - 1
        ok = k >= 0
        self.msg = _Msg(name, rec[ok], log.by_name[name])
        self.t_us = t_val[k[ok]]

    def __bool__(self) -> bool:
        return self.msg is not None and len(self.msg) > 0

    def col(self, c: str) -> NDArray[np.float64]:
        assert self.msg is not None
        return self.msg.col(c)

    def xyz(self, a: str, b: str, c: str) -> NDArray[np.float64]:
        return np.stack([self.col(a), self.col(b), self.col(c)], axis=-1)


def _sorted(s: Any) -> Any:
    t = s.t_us
    if t.shape[0] < 2 or bool(np.all(t[1:] > t[:-1])):
        return s
    return s.sorted()


def _anchored_alt(t: NDArray[np.int64], alt: NDArray[np.float64], gps: GpsSamples) -> NDArray[np.float64]:
    """``alt`` plus the median offset of the good GPS fixes inside its span (NaN if none)."""
    g = gps.select(gps.good())
    if len(g) == 0 or t.size < 2:
        return np.full(alt.shape, np.nan)
    inside = (g.t_us >= t[0]) & (g.t_us <= t[-1])
    if not inside.any():
        return np.full(alt.shape, np.nan)
    a = np.interp(g.t_us[inside].astype(np.float64), t.astype(np.float64), alt)
    return alt + float(np.median(g.alt_m[inside] - a))


def read_px4log(
    path: str | os.PathLike[str],
    imu: int | None = None,
    gps: int | None = None,
    progress: Callable[[float], Any] | Any = None,
) -> SensorLog:
    """Read a legacy PX4 sdlog2 ``.px4log`` into a :class:`~strapnav.sensors.SensorLog`
    (see the module notes). Raises :class:`~strapnav.errors.InputError` for a file
    without ``TIME``, IMU or GPS records."""
    p = str(path)
    log = _Log(p)
    size = log.size
    report_progress(progress, 0.0, size)
    try:
        if log.n_records == 0 or not log.by_name:
            raise InputError(f"{p}: not a PX4 log (no FMT records found)")
        got = log.records("TIME")
        if got is None or "StartTime" not in (got[0].dtype.names or ()):
            raise InputError(f"{p}: PX4 sdlog2 log has no TIME records (nothing to time the samples by)")
        t_rec, t_off = got
        st = t_rec["StartTime"]
        if st.dtype.kind not in "iu":
            raise InputError(f"{p}: PX4 sdlog2 TIME.StartTime is not an integer field (corrupt FMT)")
        t_val = np.clip(st.astype(np.float64), 0, 2.0**62).astype(np.int64)

        def timed(name: str) -> _Timed:
            return _Timed(log, name, t_off, t_val)

        imus: list[ImuSamples] = []
        mags: list[MagSamples] = []
        for inst, name in enumerate(("IMU", "IMU1", "IMU2")):
            m = timed(name)
            if not m or not m.msg.has("AccX", "AccY", "AccZ", "GyroX", "GyroY", "GyroZ"):
                continue
            imus.append(_sorted(ImuSamples(m.t_us, m.xyz("GyroX", "GyroY", "GyroZ"), m.xyz("AccX", "AccY", "AccZ"),
                                           instance=inst, source=f"PX4 sdlog2 {name} (time TIME.StartTime)")))
            if m.msg.has("MagX", "MagY", "MagZ"):
                fb = m.xyz("MagX", "MagY", "MagZ")
                keep = np.any(fb != 0.0, axis=1)
                if keep.any():
                    mags.append(_sorted(MagSamples(m.t_us[keep], fb[keep], instance=inst,
                                                   source=f"PX4 sdlog2 {name} MagX..Z")))
        if not imus:
            raise InputError(f"{p}: PX4 sdlog2 log has no IMU records")
        report_progress(progress, 0.4, size)
        g = timed("GPS")
        if not g or not g.msg.has("Lat", "Lon", "Alt"):
            raise InputError(f"{p}: PX4 sdlog2 log has no GPS records")
        vel = g.xyz("VelN", "VelE", "VelD")
        gpss = [_sorted(GpsSamples(
            t_us=g.t_us, lat=g.col("Lat") * _DEG, lon=g.col("Lon") * _DEG, alt_m=g.col("Alt"),
            fix_type=g.msg.icol("Fix") if g.msg.has("Fix") else np.full(len(g.t_us), 3),
            vel_ned=vel, speed=np.hypot(vel[:, 0], vel[:, 1]), course=g.col("Cog"),
            hacc=g.col("EPH"), vacc=g.col("EPV"),
            nsats=g.msg.icol("nSat") if g.msg.has("nSat") else np.full(len(g.t_us), -1),
            instance=0, source="PX4 sdlog2 GPS (time TIME.StartTime)", alt_ref="AMSL"))]
        baros: list[BaroSamples] = []
        b = timed("SENS")
        if b and b.msg.has("BaroPres"):
            baros.append(_sorted(BaroSamples(b.t_us, b.col("BaroPres") * 100.0, alt_m=b.col("BaroAlt"),
                                             temperature_c=b.col("BaroTemp"), instance=0,
                                             source="PX4 sdlog2 SENS BaroPres/BaroAlt")))
        report_progress(progress, 0.7, size)
        prim_gps = pick_instance(gpss, gps, "GPS", p, prefer=lambda s: bool(np.any(s.good())))
        refs: dict[str, ReferenceSolution] = {}
        att = timed("ATT")
        if att and att.msg.has("Roll", "Pitch", "Yaw"):
            n = len(att.t_us)
            refs["ATT"] = _sorted(ReferenceSolution(att.t_us, np.full(n, np.nan), np.full(n, np.nan),
                                                    np.full(n, np.nan), np.full((n, 3), np.nan),
                                                    att.xyz("Roll", "Pitch", "Yaw"), source="PX4 sdlog2 ATT"))
        gp = timed("GPOS")
        if gp and gp.msg.has("Lat", "Lon", "Alt"):
            n = len(gp.t_us)
            order = np.argsort(gp.t_us, kind="stable")
            t = gp.t_us[order]
            refs["GPOS"] = _sorted(ReferenceSolution(
                t, gp.col("Lat")[order] * _DEG, gp.col("Lon")[order] * _DEG,
                _anchored_alt(t, gp.col("Alt")[order], prim_gps), gp.xyz("VelN", "VelE", "VelD")[order],
                np.full((n, 3), np.nan), source="PX4 sdlog2 GPOS (Alt anchored to GPS)"))
        lp = timed("LPOS")
        if lp and lp.msg.has("X", "Y", "Z", "RLat", "RLon", "RAlt"):
            order = np.argsort(lp.t_us, kind="stable")
            t = lp.t_us[order]
            ref = np.column_stack([lp.col("RLat")[order] * _DEG, lp.col("RLon")[order] * _DEG,
                                   lp.col("RAlt")[order]])
            ned = lp.xyz("X", "Y", "Z")[order]
            llh = np.full(ned.shape, np.nan)
            if len(t):
                r0 = ref[0]
                llh = ned_to_geodetic(ned, r0) if np.isfinite(r0).all() else llh
            refs["LPOS"] = _sorted(ReferenceSolution(
                t, llh[:, 0], llh[:, 1], _anchored_alt(t, llh[:, 2], prim_gps), lp.xyz("VX", "VY", "VZ")[order],
                np.full((len(t), 3), np.nan), source="PX4 sdlog2 LPOS about RLat/RLon (Alt anchored to GPS)"))
        params = _params(log)
        meta: dict[str, Any] = {
            "format": "px4log",
            "file_bytes": size,
            "records": log.n_records,
            "time_base": "TIME.StartTime (µs since boot) of the batch each record was logged in",
            "imus": describe_instances(imus),
            "gpss": describe_instances(gpss),
            "mags": describe_instances(mags),
            "baros": describe_instances(baros),
            "gps_alt_ref": "AMSL",
            "message_counts": {f.name: log.count(f.name) for f in log.formats.values() if log.count(f.name)},
        }
        ver = log.raw("VER")
        if ver is not None and len(ver):
            names = ver.dtype.names or ()
            parts = [_cstr(bytes(ver[c][0])) for c in ("Arch", "FwGit") if c in names and ver[c].dtype.kind == "S"]
            if parts:
                meta["firmware"] = "PX4 (sdlog2) " + " ".join(parts)
                meta["hardware"] = parts[0]
        if params:
            meta["params"] = params
        if g.msg.has("GPSTime"):
            gt = g.col("GPSTime")
            ok = (gt > 1e15) & (gt < 4.1e15) & (g.msg.icol("Fix") >= 3 if g.msg.has("Fix") else True)
            if np.any(ok):
                meta["utc_year"] = 1970.0 + float(gt[ok][0]) * 1e-6 / (365.2425 * 86400.0)
        warnings = list(log.warnings)
    finally:
        log.close()
    report_progress(progress, 1.0, size)
    return SensorLog(
        imu=pick_instance(imus, imu, "IMU", p),
        gps=prim_gps,
        mag=mags[0] if mags else None,
        baro=baros[0] if baros else None,
        imus=imus, gpss=gpss, mags=mags, baros=baros,
        reference=refs, meta=meta, warnings=warnings,
    )
