"""ArduPilot DataFlash (``.bin``/``.BIN``) reader: columns straight into numpy arrays.

Format (ArduPilot ``libraries/AP_Logger/LogStructure.h``): every record is
``0xA3 0x95 <type byte> <body>``; the body of each type has a fixed length given by
that type's ``FMT`` record (type 0x80, itself 89 bytes: ``Type B, Length B, Name n,
Format N, Columns Z``). ``Length`` counts the 3 header bytes.

Parsing is done in two passes and never builds a Python object per record:

1. :func:`_scan` walks the file once from record to record using the FMT lengths
   seen so far (compiled with numba), resynchronising byte by byte over garbage, and
   returns the byte offset of every record.
2. For each wanted type, the records are gathered into a contiguous ``(n, len-3)``
   byte array and viewed as a numpy structured array whose dtype is built from the
   FMT format characters (:data:`CHAR_DTYPE`).

Format characters and scaling follow LogStructure.h and pymavlink
``DFReader.FORMAT_TO_STRUCT``: ``c``/``C`` int16/uint16 x 0.01, ``e``/``E``
int32/uint32 x 0.01, ``L`` int32 latitude/longitude x 1e-7 deg, ``M`` uint8 flight
mode, ``a`` int16[32], ``n``/``N``/``Z`` char[4]/[16]/[64], ``q``/``Q`` int64/uint64
(pymavlink also accepts ``g``, a half float).

Units delivered in :class:`~strapnav.sensors.SensorLog` (SI, SPEC §2):

* ``IMU*`` GyrX..Z rad/s and AccX..Z m/s^2 are logged in SI already; decimated
  instantaneous samples, so ``ImuSamples.dt_s`` is NaN.
* ``GPS*`` Lat/Lng deg -> rad; Alt m AMSL; Spd m/s; GCrs deg -> rad; VZ m/s (ArduPilot
  logs the NED z velocity, down positive); ``vel_ned = [Spd cos GCrs, Spd sin GCrs, VZ]``,
  with ``course_held`` where GCrs repeats the previous record's at low speed
  (:func:`~strapnav.sensors.held_course`: the receiver's course is held, so the
  direction is not measured);
  Status = fix type; NSats. ``GPA*`` HAcc/VAcc m and SAcc m/s are matched to the GPS
  record of the same instance with the same (or nearest, within 100 ms) time stamp:
  ArduPilot writes GPS and GPA back to back with one time stamp.
* ``MAG*`` MagX..Z milligauss -> gauss. MagX is ``Compass::get_field()``, the field
  with the calibration offsets (OfsX..), scale factors and motor compensation already
  applied (AP_Logger ``Write_Compass_instance``), so nothing is subtracted here.
* ``BARO*``/``BAR2``: Alt m relative to the altitude at boot/ground calibration (not
  AMSL), Press Pa, Temp deg C.

Time base (SPEC §4): ``TimeUS`` (µs since boot) when present, else ``TimeMS * 1000``.
In old logs (Copter <= 3.3, Plane 3.1) ``GPS.TimeMS`` is GPS time of week and the
boot-clock milliseconds are in ``GPS.T``; GPS then uses ``T * 1000``.

Onboard estimates (``SensorLog.reference``): ``EKF1``/``NKF1``/``XKF1`` (core ``C`` = 0
where the field exists) give Roll/Pitch/Yaw (deg, yaw 0-360 wrapped to (-pi, pi]),
VN/VE/VD and PN/PE/PD about the EKF origin. The origin is ``ORGN`` Type 0 (EKF origin)
when logged; otherwise (none of the shared logs has one: PFC's ORGN is Type 1, home)
it is estimated as the median offset between the primary GPS fixes and the EKF
position at the fix times, so those positions are GPS-anchored, not independent.
``AHR2`` (Roll/Pitch/Yaw, Lat/Lng/Alt), ``ATT`` (attitude only) and ``POS``
(Lat/Lng/Alt) are separate entries; absent quantities are NaN.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from strapnav.earth import geodetic_to_ned, ned_to_geodetic
from strapnav.errors import InputError
from strapnav.frames import wrap_pi
from strapnav.io._common import describe_instances, pick_instance, report_progress
from strapnav.io.ardupilot import MAG_LAG_S, autopilot_compass, autopilot_gps_delay
from strapnav.sensors import (
    BaroSamples,
    GpsSamples,
    ImuSamples,
    MagSamples,
    ReferenceSolution,
    SensorLog,
    held_course,
)

try:  # numba is a declared dependency; the pure-Python scan is only a fallback.
    from numba import njit
except ImportError:  # pragma: no cover
    njit = None

HEAD1 = 0xA3
HEAD2 = 0x95
FMT_TYPE = 0x80
FMT_LEN = 89
_FMT_STRUCT = struct.Struct("<BB4s16s64s")

#: numpy dtype of each DataFlash format character (LogStructure.h; pymavlink DFReader).
CHAR_DTYPE: dict[str, Any] = {
    "a": ("<i2", (32,)),
    "b": "i1",
    "B": "u1",
    "h": "<i2",
    "H": "<u2",
    "i": "<i4",
    "I": "<u4",
    "f": "<f4",
    "d": "<f8",
    "n": "S4",
    "N": "S16",
    "Z": "S64",
    "c": "<i2",
    "C": "<u2",
    "e": "<i4",
    "E": "<u4",
    "L": "<i4",
    "M": "u1",
    "q": "<i8",
    "Q": "<u8",
    "g": "<f2",
}
#: Multiplier applied to the stored integer for each scaled format character.
CHAR_SCALE: dict[str, float] = {"c": 0.01, "C": 0.01, "e": 0.01, "E": 0.01, "L": 1e-7}

_DEG = np.pi / 180.0


# --------------------------------------------------------------------------- scanning


def _compiled(f):  # noqa: ANN001, ANN202
    if njit is None:
        return f
    from strapnav._jit import njit_cached  # cache fallbacks when numba cannot write one

    return njit_cached(f, nogil=True)


@_compiled
def _scan_nb(buf, lengths):  # noqa: ANN001, ANN202
    """Record scan (see :func:`_scan`); compiled with numba when available, the same
    source otherwise."""
    n = buf.shape[0]
    cap = max(1024, n // 32)
    offs = np.empty(cap, dtype=np.int64)
    lens = np.empty(cap, dtype=np.int32)
    cnt = 0
    ofs = 0
    in_sync = True
    gap_open = -1
    n_gaps = 0
    skipped = 0
    first_gap = -1
    first_gap_type = -1
    tail = -1
    while ofs + 3 <= n:
        if buf[ofs] == 0xA3 and buf[ofs + 1] == 0x95:
            t = buf[ofs + 2]
            ln = lengths[t]
            if ln >= 3:
                end = ofs + ln
                if end > n:
                    tail = ofs
                    break
                ok = in_sync or end + 2 > n or (buf[end] == 0xA3 and buf[end + 1] == 0x95)
                if ok:
                    if gap_open >= 0:
                        skipped += ofs - gap_open
                        gap_open = -1
                    if t == 0x80 and ln == 89:
                        ft = buf[ofs + 3]
                        fl = buf[ofs + 4]
                        if ft != 0x80 and fl >= 3:
                            lengths[ft] = fl
                    if cnt == cap:
                        cap *= 2
                        new = np.empty(cap, dtype=np.int64)
                        new[:cnt] = offs[:cnt]
                        offs = new
                        newl = np.empty(cap, dtype=np.int32)
                        newl[:cnt] = lens[:cnt]
                        lens = newl
                    offs[cnt] = ofs
                    lens[cnt] = ln
                    cnt += 1
                    ofs = end
                    in_sync = True
                    continue
            elif gap_open < 0 and first_gap < 0:
                first_gap_type = t
        if gap_open < 0:
            gap_open = ofs
            n_gaps += 1
            if first_gap < 0:
                first_gap = ofs
        in_sync = False
        ofs += 1
    if gap_open >= 0:
        skipped += min(ofs, n) - gap_open
    if tail < 0 and ofs < n and gap_open < 0:
        tail = ofs
    return offs[:cnt].copy(), lens[:cnt].copy(), n_gaps, skipped, first_gap, first_gap_type, tail

@_compiled
def _gather_nb(buf, sel, width):  # noqa: ANN001, ANN202
    """Bodies of the records at ``sel``; a record that would run past the end of ``buf``
    (whatever the FMT records claim) is zero-filled, never read out of bounds."""
    n = buf.shape[0]
    out = np.zeros((sel.shape[0], width), dtype=np.uint8)
    for i in range(sel.shape[0]):
        o = sel[i] + 3
        if o < 0 or o + width > n:
            continue
        for j in range(width):
            out[i, j] = buf[o + j]
    return out


def _scan(buf: NDArray[np.uint8]) -> tuple:
    """Byte offsets of all records plus skip statistics.

    Returns ``(offsets, lengths, n_gaps, skipped_bytes, first_gap_offset, first_gap_type,
    tail)`` (``lengths``: each record's length, header included, as the FMT in force said)
    where ``first_gap_type`` is the type byte of the first record skipped for lack of
    an FMT (-1 if the first gap was plain garbage) and ``tail`` is the offset of an
    incomplete record at the end of the file (-1 if none). After a gap, a candidate
    record is accepted only when another header (or the end of the file) follows it; a
    record that directly follows an accepted one is accepted without that look-ahead
    (as pymavlink does), so the last good record before a stretch of garbage is kept.
    """
    lengths = np.full(256, -1, dtype=np.int32)
    lengths[FMT_TYPE] = FMT_LEN
    return _scan_nb(buf, lengths)


def _gather(buf: NDArray[np.uint8], sel: NDArray[np.int64], width: int) -> NDArray[np.uint8]:
    """``(len(sel), width)`` array of record bodies (bytes after the 3-byte header)."""
    sel = sel[(sel >= 0) & (sel + 3 + width <= buf.shape[0])]  # the compiled loop checks too
    return _gather_nb(buf, np.ascontiguousarray(sel), width)


# --------------------------------------------------------------------------- formats


@dataclass(frozen=True)
class DFFormat:
    """One FMT definition: type byte, record length (with header), name, format, columns."""

    type: int
    length: int
    name: str
    format: str
    columns: tuple[str, ...]

    def dtype(self) -> np.dtype:
        """Packed structured dtype of the record body; raises ValueError if inconsistent."""
        names: list[str] = []
        formats: list[Any] = []
        seen: set[str] = set()
        for i, ch in enumerate(self.format):
            if ch not in CHAR_DTYPE:
                raise ValueError(f"unsupported format char {ch!r}")
            col = self.columns[i] if i < len(self.columns) and self.columns[i] else f"_f{i}"
            while col in seen:
                col += "_"
            seen.add(col)
            names.append(col)
            formats.append(CHAR_DTYPE[ch])
        dt = np.dtype({"names": names, "formats": formats})
        body = self.length - 3
        if dt.itemsize > body:
            raise ValueError(f"format {self.format!r} needs {dt.itemsize} bytes, FMT says {body}")
        if dt.itemsize < body:  # trailing padding the format does not describe
            dt = np.dtype({"names": names, "formats": formats, "itemsize": body})
        return dt

    def char(self, column: str) -> str:
        """Format character of ``column``."""
        return self.format[self.columns.index(column)]


def _cstr(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("ascii", errors="replace")


def _parse_fmt(body: bytes) -> DFFormat:
    ftype, flen, name, fmt, cols = _FMT_STRUCT.unpack(body)
    columns = tuple(c.strip() for c in _cstr(cols).split(",")) if _cstr(cols) else ()
    return DFFormat(ftype, flen, _cstr(name), _cstr(fmt), columns)


# --------------------------------------------------------------------------- messages


class _Log:
    """A scanned DataFlash file: FMT table and record offsets per type."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = str(path)
        try:
            with open(path, "rb") as fh:
                size = os.fstat(fh.fileno()).st_size
                if size == 0:
                    raise InputError(f"{self.path}: empty file")
                self._mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except OSError as exc:
            raise InputError(f"{self.path}: cannot read ({exc.strerror or exc})") from None
        self.buf = np.frombuffer(self._mm, dtype=np.uint8)
        self.size = int(self.buf.shape[0])
        offs, lens, n_gaps, skipped, first_gap, first_gap_type, tail = _scan(self.buf)
        self.offsets: NDArray[np.int64] = offs
        types = self.buf[offs + 2] if offs.size else np.empty(0, dtype=np.uint8)
        order = np.argsort(types, kind="stable")
        counts = np.bincount(types, minlength=256)
        starts = np.concatenate([[0], np.cumsum(counts)])
        self._by_type = {
            t: offs[order[starts[t] : starts[t + 1]]] for t in np.nonzero(counts)[0].tolist()
        }
        self._len_by_type = {
            t: lens[order[starts[t] : starts[t + 1]]] for t in np.nonzero(counts)[0].tolist()
        }
        self.formats: dict[int, DFFormat] = {}
        self.by_name: dict[str, DFFormat] = {}
        notes: list[str] = []
        redefined: set[str] = set()
        for o in self._by_type.get(FMT_TYPE, np.empty(0, dtype=np.int64)).tolist():
            try:
                f = _parse_fmt(self._mm[o + 3 : o + FMT_LEN])
            except (struct.error, UnicodeError):  # pragma: no cover - fixed layout
                continue
            old = self.formats.get(f.type)
            if old is not None and old != f:
                redefined.add(f.name)
                continue  # keep the first definition; records after a change are suspect
            self.formats.setdefault(f.type, f)
            self.by_name.setdefault(f.name, f)
        # records scanned under another (later) FMT of the same type id have another
        # length: they are not records of the kept definition and are left out
        mismatched = 0
        for t, f in self.formats.items():
            sel, ln = self._by_type.get(t), self._len_by_type.get(t)
            if sel is not None and ln is not None:
                keep = ln == f.length
                if not keep.all():
                    mismatched += int((~keep).sum())
                    self._by_type[t] = sel[keep]
        if redefined:
            notes.append(f"FMT redefined for {', '.join(sorted(redefined))} (first kept"
                         + (f"; {mismatched} records of the other length left out)" if mismatched else ")"))
        if n_gaps:
            what = (
                f"first at byte {first_gap}, record type {first_gap_type} without FMT"
                if first_gap_type >= 0
                else f"first at byte {first_gap}"
            )
            notes.append(f"skipped {skipped} unreadable bytes in {n_gaps} place(s) ({what})")
        if tail >= 0:
            notes.append(f"incomplete record of {self.size - tail} bytes at byte {tail} (end of file)")
        self.warnings: list[str] = [f"{self.path}: " + "; ".join(notes)] if notes else []
        self.n_records = int(offs.size)

    def close(self) -> None:
        self.__dict__.pop("buf", None)  # (absent when the scan stopped early)
        try:
            self._mm.close()
        except BufferError:  # pragma: no cover - a view is still alive
            pass

    def count(self, name: str) -> int:
        f = self.by_name.get(name)
        if f is None:
            return 0
        return int(self._by_type.get(f.type, np.empty(0)).shape[0])

    def raw(self, name: str) -> NDArray[Any] | None:
        """Unscaled records of message ``name`` as a structured array (None if absent)."""
        got = self.records(name)
        return None if got is None else got[0]

    def records(self, name: str) -> tuple[NDArray[Any], NDArray[np.int64]] | None:
        """``(raw records, their byte offsets)`` of message ``name`` (None if absent)."""
        f = self.by_name.get(name)
        if f is None:
            return None
        sel = self._by_type.get(f.type)
        if sel is None or sel.size == 0:
            return None
        try:
            dt = f.dtype()
        except ValueError as exc:
            self._note(f"{name}: unusable FMT ({exc})")
            return None
        width = f.length - 3
        sel = sel[(sel >= 0) & (sel + 3 + width <= self.size)]
        body = _gather(self.buf, sel, width)
        return body.view(dt).reshape(sel.shape[0]), sel

    def _note(self, msg: str) -> None:
        if self.warnings:
            self.warnings[0] += "; " + msg
        else:
            self.warnings.append(f"{self.path}: {msg}")


def _scaled(rec: NDArray[Any], fmt: DFFormat) -> NDArray[Any]:
    """Structured array with scaled characters (c C e E L) converted to float64."""
    dt = rec.dtype
    new = []
    for name in dt.names or ():
        ch = fmt.format[dt.names.index(name)]
        new.append((name, np.float64 if ch in CHAR_SCALE else dt.fields[name][0]))
    out = np.empty(rec.shape[0], dtype=np.dtype(new))
    for name in dt.names or ():
        ch = fmt.format[dt.names.index(name)]
        out[name] = rec[name] * CHAR_SCALE[ch] if ch in CHAR_SCALE else rec[name]
    return out


def dataflash_messages(
    path: str | os.PathLike[str], names: Iterable[str] | None = None
) -> dict[str, NDArray[Any]]:
    """Every message type (or only ``names``) of a DataFlash log as structured arrays.

    Field names are the FMT column names; scaled characters (``c C e E L``) are
    converted to float64 in their logged unit (e.g. centidegrees -> degrees, ``L`` ->
    degrees); other fields keep their stored type. Types with no records are omitted.
    """
    log = _Log(path)
    try:
        if log.n_records == 0 or not log.by_name:
            raise InputError(f"{log.path}: not a DataFlash log (no FMT records found)")
        want = list(log.by_name) if names is None else list(names)
        out: dict[str, NDArray[Any]] = {}
        for name in want:
            rec = log.raw(name)
            if rec is not None:
                out[name] = _scaled(rec, log.by_name[name])
        return out
    finally:
        log.close()


def sniff_dataflash(head: bytes) -> bool:
    """True if ``head`` (the first bytes of a file) looks like a DataFlash log: it starts
    with a record header followed by an FMT record (``A3 95 80 ...``) or at least two
    consecutive record headers."""
    if len(head) < 3 or head[0] != HEAD1 or head[1] != HEAD2:
        return False
    if head[2] == FMT_TYPE:
        return True
    return head.count(bytes([HEAD1, HEAD2])) >= 2


# --------------------------------------------------------------------------- columns


class _Msg:
    """Records of one message type with scaled column access and boot-clock times."""

    def __init__(self, name: str, rec: NDArray[Any], fmt: DFFormat) -> None:
        self.name = name
        self.rec = rec
        self.fmt = fmt
        # numeric columns only: a corrupt FMT can turn TimeUS, I or Lat into a string
        # column, which then counts as absent (string columns are read from ``rec``)
        self.fields = {n for n in rec.dtype.names or () if rec.dtype.fields[n][0].base.kind in "biuf"}

    def __len__(self) -> int:
        return int(self.rec.shape[0])

    def has(self, *cols: str) -> bool:
        return all(c in self.fields for c in cols)

    def col(self, name: str) -> NDArray[np.float64]:
        """Column in its logged unit (scaled per format char), float64; NaN if absent."""
        if name not in self.fields:
            return np.full(len(self), np.nan)
        ch = self.fmt.format[self.rec.dtype.names.index(name)]
        v = self.rec[name].astype(np.float64)
        return v * CHAR_SCALE[ch] if ch in CHAR_SCALE else v

    def icol(self, name: str) -> NDArray[np.int64]:
        v = self.rec[name]
        if v.dtype.kind == "f":  # a corrupt FMT can make an integer column a float one
            v = np.nan_to_num(v.astype(np.float64), nan=-1.0, posinf=-1.0, neginf=-1.0)
            v = np.clip(v, -(2.0**62), 2.0**62)
        elif v.dtype.kind not in "iub":
            return np.full(len(self), -1, dtype=np.int64)
        return v.astype(np.int64)

    def time_field(self) -> str | None:
        if "TimeUS" in self.fields:
            return "TimeUS"
        if self.name.startswith("GPS") and self.has("T", "TimeMS"):
            return "T"  # SPEC §4: old GPS TimeMS is GPS time of week; T is boot ms
        if "TimeMS" in self.fields:
            return "TimeMS"
        return None

    def t_us(self) -> NDArray[np.int64]:
        f = self.time_field()
        if f is None:
            raise KeyError(f"{self.name} has no time field")
        t = self.rec[f].astype(np.int64)
        return t if f == "TimeUS" else t * 1000

    def split(self, instance: int) -> list[tuple[int, NDArray[np.bool_] | None]]:
        """``[(instance, mask)]``: by field ``I`` when present, else the name's suffix."""
        if "I" in self.fields:
            ids = self.rec["I"]
            lo, hi = int(ids.min()), int(ids.max())
            if lo == hi:
                return [(lo, None)]
            return [(int(i), ids == i) for i in np.unique(ids)]
        return [(instance, None)]

    def sub(self, mask: NDArray[np.bool_] | None) -> _Msg:
        return self if mask is None else _Msg(self.name, self.rec[mask], self.fmt)


def _family(log: _Log, names: list[str]) -> list[tuple[int, _Msg]]:
    """``[(instance, records)]`` for message names listed in instance order."""
    out: list[tuple[int, _Msg]] = []
    for k, name in enumerate(names):
        rec = log.raw(name)
        if rec is None or rec.shape[0] == 0:
            continue
        m = _Msg(name, rec, log.by_name[name])
        if m.time_field() is None:
            continue
        for inst, mask in m.split(k):
            out.append((inst, m.sub(mask)))
    out.sort(key=lambda item: item[0])
    return out


def _sorted(s: Any) -> Any:
    """``s.sorted()`` unless the time stamps already increase strictly (the usual case)."""
    t = s.t_us
    if t.shape[0] < 2 or bool(np.all(t[1:] > t[:-1])):
        return s
    return s.sorted()


def _xyz(m: _Msg, a: str, b: str, c: str) -> NDArray[np.float64]:
    return np.stack([m.col(a), m.col(b), m.col(c)], axis=-1)


def _imus(log: _Log) -> list[ImuSamples]:
    out = []
    for inst, m in _family(log, ["IMU", "IMU2", "IMU3", "IMU4"]):
        if not m.has("GyrX", "GyrY", "GyrZ", "AccX", "AccY", "AccZ"):
            continue
        s = ImuSamples(
            t_us=m.t_us(),
            gyro=_xyz(m, "GyrX", "GyrY", "GyrZ"),
            accel=_xyz(m, "AccX", "AccY", "AccZ"),
            instance=inst,
            source=f"DataFlash {m.name}" + (f" I={inst}" if "I" in m.fields else ""),
        )
        out.append(_sorted(s))
    return out


def _match_nearest(t_ref: NDArray[np.int64], t: NDArray[np.int64], tol_us: int) -> NDArray[np.int64]:
    """Index into ``t`` (sorted) of the nearest sample to each ``t_ref``; -1 if > tol."""
    if t.size == 0:
        return np.full(t_ref.shape[0], -1, dtype=np.int64)
    j = np.clip(np.searchsorted(t, t_ref), 1, max(t.size - 1, 1))
    j0 = np.clip(j - 1, 0, t.size - 1)
    j1 = np.clip(j, 0, t.size - 1)
    pick = np.where(np.abs(t[j1] - t_ref) < np.abs(t_ref - t[j0]), j1, j0)
    return np.where(np.abs(t[pick] - t_ref) <= tol_us, pick, -1)


def _gps_utc_year(log: _Log) -> float | None:
    """Calendar year of the log from the GPS week and time of week of a 3D fix (for the
    magnetic declination); None when the log has no GPS time."""
    for _, m in _family(log, ["GPS", "GPS2", "GPS3"]):
        wk = "GWk" if m.has("GWk") else ("Week" if m.has("Week") else None)
        tow = "GMS" if m.has("GMS") else ("TimeMS" if m.has("TimeMS") and m.has("T") else None)
        if wk is None or tow is None or not m.has("Status"):
            continue
        ok = (m.icol("Status") >= 3) & (m.col(wk) > 1000)
        if ok.any():
            i = int(np.argmax(ok))
            return gps_time_to_year(float(m.col(wk)[i]), float(m.col(tow)[i]) * 1e-3)
    return None


def _gps_utc_offset(log: _Log) -> int | None:
    """Median UTC - boot clock [us] over the 3D fixes of the first GPS that logs its
    week and time of week; None when none does. The boot stamp is when the fix was
    logged, so the offset carries the receiver's output latency (~0.1 s)."""
    from ..api import gps_to_unix_us

    for _, m in _family(log, ["GPS", "GPS2", "GPS3"]):
        wk = "GWk" if m.has("GWk") else ("Week" if m.has("Week") else None)
        tow = "GMS" if m.has("GMS") else ("TimeMS" if m.has("TimeMS") and m.has("T") else None)
        if wk is None or tow is None or not m.has("Status"):
            continue
        ok = (m.icol("Status") >= 3) & (m.col(wk) > 1000)
        if ok.any():
            unix = gps_to_unix_us(m.col(wk)[ok], m.col(tow)[ok])
            return int(np.median(unix - m.t_us()[ok]))
    return None


def gps_time_to_year(week: float, tow_s: float) -> float:
    """Decimal calendar year of a GPS week / time of week (leap seconds ignored)."""
    unix_s = 315964800.0 + week * 604800.0 + tow_s
    return 1970.0 + unix_s / (365.2425 * 86400.0)


def _gpss(log: _Log) -> list[GpsSamples]:
    gpa = {inst: m for inst, m in _family(log, ["GPA", "GPA2", "GPA3"])}
    out = []
    for inst, m in _family(log, ["GPS", "GPS2", "GPS3"]):
        if not m.has("Lat", "Lng", "Alt"):
            continue
        t = m.t_us()
        spd = m.col("Spd")
        crs = m.col("GCrs") * _DEG
        vz = m.col("VZ")
        vel = np.stack([spd * np.cos(crs), spd * np.sin(crs), vz], axis=-1)
        hacc = vacc = sacc = np.full(len(m), np.nan)
        a = gpa.get(inst)
        if a is not None:
            ta = a.t_us()
            order = np.argsort(ta, kind="stable")
            idx = _match_nearest(t, ta[order], 100_000)
            ok = idx >= 0
            src = order[np.where(ok, idx, 0)]
            hacc = np.where(ok, a.col("HAcc")[src], np.nan)
            vacc = np.where(ok, a.col("VAcc")[src], np.nan)
            sacc = np.where(ok, a.col("SAcc")[src], np.nan)
        g = GpsSamples(
            t_us=t,
            lat=m.col("Lat") * _DEG,
            lon=m.col("Lng") * _DEG,
            alt_m=m.col("Alt"),
            fix_type=m.icol("Status") if m.has("Status") else np.full(len(m), 3),
            vel_ned=vel,
            speed=spd,
            course=crs,
            hacc=hacc,
            vacc=vacc,
            sacc=sacc,
            nsats=m.icol("NSats") if m.has("NSats") else np.full(len(m), -1),
            instance=inst,
            source=f"DataFlash {m.name} (time {m.time_field()})",
            alt_ref="AMSL",
        )
        g = _sorted(g)
        out.append(replace(g, course_held=held_course(g.course, speed=g.speed)))
    return out


def _mags(log: _Log) -> list[MagSamples]:
    out = []
    for inst, m in _family(log, ["MAG", "MAG2", "MAG3"]):
        if not m.has("MagX", "MagY", "MagZ"):
            continue
        # MagX..Z are logged after the offsets OfsX..Z; offsets that are all zero are an
        # uncalibrated compass, not a calibrated one
        calibrated = m.has("OfsX", "OfsY", "OfsZ") and bool(np.any(np.nan_to_num(_xyz(m, "OfsX", "OfsY", "OfsZ"))))
        out.append(
            _sorted(MagSamples(
                t_us=m.t_us(),
                field_b=_xyz(m, "MagX", "MagY", "MagZ") * 1e-3,
                instance=inst,
                source=f"DataFlash {m.name} (" + ("calibrated offsets applied" if calibrated else
                                                 "no calibrated offsets") + ")",
                calibrated=calibrated,
            ))
        )
    return out


def _baros(log: _Log) -> list[BaroSamples]:
    out = []
    for inst, m in _family(log, ["BARO", "BAR2", "BAR3"]):
        if not m.has("Press"):
            continue
        out.append(
            _sorted(BaroSamples(
                t_us=m.t_us(),
                pressure_pa=m.col("Press"),
                alt_m=m.col("Alt"),
                temperature_c=m.col("Temp"),
                instance=inst,
                source=f"DataFlash {m.name} (Alt relative to boot)",
            ))
        )
    return out


# --------------------------------------------------------------------------- reference


def _euler(m: _Msg) -> NDArray[np.float64]:
    e = _xyz(m, "Roll", "Pitch", "Yaw") * _DEG
    e[:, 0] = wrap_pi(e[:, 0])
    e[:, 2] = wrap_pi(e[:, 2])  # ArduPilot logs yaw 0..360 deg
    return e


def _nan3(n: int) -> NDArray[np.float64]:
    return np.full((n, 3), np.nan)


def _ekf_origin(log: _Log) -> NDArray[np.float64] | None:
    """EKF origin ``[lat, lon, alt]`` (rad, rad, m AMSL) from ``ORGN`` Type 0, if logged."""
    rec = log.raw("ORGN")
    if rec is None:
        return None
    m = _Msg("ORGN", rec, log.by_name["ORGN"])
    if not m.has("Lat", "Lng", "Alt"):
        return None
    typ = m.icol("Type") if m.has("Type") else np.zeros(len(m), dtype=np.int64)
    k = np.nonzero(typ == 0)[0]  # LogOriginType::ekf_origin = 0, ahrs_home = 1
    if k.size == 0:
        return None
    i = k[-1]
    return np.array([m.col("Lat")[i] * _DEG, m.col("Lng")[i] * _DEG, m.col("Alt")[i]])


def _anchor_to_gps(
    t: NDArray[np.int64], ned: NDArray[np.float64], gps: GpsSamples | None
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Origin for EKF NED positions when the log has no ``ORGN``: the median offset between
    GPS fixes (in a local NED frame at the first fix) and the EKF position interpolated
    to the fix times, over all good fixes inside the EKF's time span. Returns
    ``(ref_llh, offset_ned)`` so that ``llh = ned_to_geodetic(ned + offset, ref)``."""
    if gps is None or len(t) < 2:
        return None
    g = gps.select(gps.good() & (gps.t_us >= t[0]) & (gps.t_us <= t[-1]))
    if len(g) == 0:
        return None
    ref = g.llh[0]
    g_ned = geodetic_to_ned(g.llh, ref)
    tf = t.astype(np.float64)
    e_ned = np.stack([np.interp(g.t_us.astype(np.float64), tf, ned[:, k]) for k in range(3)], -1)
    return ref, np.median(g_ned - e_ned, axis=0)


def _references(log: _Log, gps: GpsSamples | None, meta: dict[str, Any]) -> dict[str, ReferenceSolution]:
    refs: dict[str, ReferenceSolution] = {}
    anchors: dict[str, str] = {}
    origin = _ekf_origin(log)
    for name in ("EKF1", "NKF1", "XKF1"):
        rec = log.raw(name)
        if rec is None:
            continue
        m = _Msg(name, rec, log.by_name[name])
        if m.time_field() is None or not m.has("Roll", "Pitch", "Yaw"):
            continue
        if m.has("C"):  # core index of EKF2/EKF3 lanes: keep core 0
            m = m.sub(m.icol("C") == 0)
            if len(m) == 0:
                continue
        t = m.t_us()
        order = np.argsort(t, kind="stable")
        m = m.sub(order)
        t = t[order]
        ned = _xyz(m, "PN", "PE", "PD")
        llh = np.full((len(m), 3), np.nan)
        if origin is not None:
            llh = ned_to_geodetic(ned, origin)
            anchors[name] = "ORGN (EKF origin)"
        else:
            a = _anchor_to_gps(t, ned, gps)
            if a is not None:
                llh = ned_to_geodetic(ned + a[1], a[0])
                anchors[name] = "median offset to primary GPS fixes (no ORGN Type 0)"
        refs[name] = _sorted(ReferenceSolution(
            t_us=t,
            lat=llh[:, 0],
            lon=llh[:, 1],
            alt_m=llh[:, 2],
            vel_ned=_xyz(m, "VN", "VE", "VD"),
            euler=_euler(m),
            source=f"DataFlash {name}" + (" core 0" if "C" in m.fields else ""),
        ))
    for name in ("AHR2", "ATT", "POS"):
        rec = log.raw(name)
        if rec is None:
            continue
        m = _Msg(name, rec, log.by_name[name])
        if m.time_field() is None:
            continue
        n = len(m)
        euler = _euler(m) if m.has("Roll", "Pitch", "Yaw") else _nan3(n)
        lat = m.col("Lat") * _DEG
        lon = m.col("Lng") * _DEG
        refs[name] = _sorted(ReferenceSolution(
            t_us=m.t_us(),
            lat=lat,
            lon=lon,
            alt_m=m.col("Alt") if name != "ATT" else np.full(n, np.nan),
            vel_ned=_nan3(n),
            euler=euler,
            source=f"DataFlash {name}",
        ))
    if anchors:
        meta["reference_anchor"] = anchors
    return refs


# --------------------------------------------------------------------------- public




def _messages_text(log: _Log) -> list[str]:
    rec = log.raw("MSG")
    if rec is None:
        return []
    col = "Message" if "Message" in (rec.dtype.names or ()) else None
    if col is None or rec[col].dtype.kind != "S":  # a corrupt FMT can make it a number
        return []
    return [_cstr(bytes(b)) for b in rec[col][:50]]


def _params(log: _Log) -> dict[str, float]:
    rec = log.raw("PARM")
    if rec is None or not {"Name", "Value"} <= set(rec.dtype.names or ()):
        return {}
    names, values = rec["Name"], rec["Value"]
    if names.dtype.kind != "S" or values.dtype.kind not in "fiu" or values.ndim != 1:
        log._note(f"PARM: unusable FMT (Name {names.dtype}, Value {values.dtype}); parameters ignored")
        return {}
    out: dict[str, float] = {}
    for n, v in zip(names, values.astype(np.float64), strict=True):
        if np.isfinite(v):
            out[_cstr(bytes(n))] = float(v)
    return out


def read_dataflash(
    path: str | os.PathLike[str],
    imu: int | None = None,
    gps: int | None = None,
    progress: Callable[[float], Any] | Any = None,
) -> SensorLog:
    """Read an ArduPilot DataFlash log into a :class:`~strapnav.sensors.SensorLog`.

    ``imu``/``gps`` select an instance (``IMU``=0, ``IMU2``=1, ... or the ``I`` field);
    by default the primary IMU is instance 0 and the primary GPS is the first instance
    with a 3D fix. ``progress`` is called (or its ``update`` method is) with the number of
    bytes done (out of the file size). Unreadable stretches (garbage, records without FMT, a truncated
    tail) are skipped and summarised in ONE line of ``SensorLog.warnings``. Raises
    :class:`~strapnav.errors.InputError` if the file is not a DataFlash log or has no
    IMU or no GPS records. Reference solutions: see :func:`_references` (``EKF1``/
    ``NKF1``/``XKF1`` core 0, ``AHR2``, ``ATT``, ``POS``).
    """
    p = str(path)
    log = _Log(p)
    size = log.size
    report_progress(progress, 0.0, size)
    try:
        if log.n_records == 0 or not log.by_name:
            raise InputError(f"{p}: not a DataFlash log (no FMT records found)")
        report_progress(progress, 0.3, size)
        from strapnav.io.px4log import is_px4log

        if is_px4log(log):  # sdlog2 layout under another name: the PX4 reader reads it
            log.close()
            from strapnav.io.px4log import read_px4log

            return read_px4log(p, imu=imu, gps=gps, progress=progress)
        imus = _imus(log)
        if not imus:
            raise InputError(f"{p}: DataFlash log has no IMU records")
        gpss = _gpss(log)
        if not gpss:
            raise InputError(f"{p}: DataFlash log has no GPS records")
        report_progress(progress, 0.6, size)
        mags = _mags(log)
        baros = _baros(log)
        prim_imu = pick_instance(imus, imu, "IMU", p)
        prim_gps = pick_instance(gpss, gps, "GPS", p, prefer=lambda s: bool(np.any(s.good())))
        meta: dict[str, Any] = {
            "format": "DataFlash",
            "file_bytes": log.size,
            "records": log.n_records,
            "time_base": "TimeUS" if _uses_us(log) else "TimeMS * 1000",
            "gps_time_field": prim_gps.source.split("(time ")[-1].rstrip(")"),
            "imus": describe_instances(imus),
            "gpss": describe_instances(gpss),
            "mags": describe_instances(mags),
            "baros": describe_instances(baros),
            "gps_alt_ref": "AMSL",
            "baro_alt_ref": "relative to boot/ground calibration",
            "messages": _messages_text(log),
            "message_counts": {f.name: log.count(f.name) for f in log.formats.values() if log.count(f.name)},
        }
        fw = [s for s in meta["messages"] if any(k in s for k in ("Copter", "Plane", "Rover", "Sub", "APM:"))]
        if fw:
            meta["firmware"] = fw[0]
            meta["mag_lag_s"] = MAG_LAG_S  # an ArduPilot log (not a synthetic one)
        params = _params(log)
        if params:
            meta["params"] = params
        delay = autopilot_gps_delay(params or {}, meta["messages"])
        if delay is not None:
            meta["autopilot_gps_delay_s"], meta["autopilot_gps_delay_param"] = delay
        year = _gps_utc_year(log)
        if year is not None:
            meta["utc_year"] = year
        utc_off = _gps_utc_offset(log)
        if utc_off is not None:
            meta["utc_minus_boot_us"] = utc_off
            meta["utc_source"] = "GPS week/time of week"
        chosen = autopilot_compass(params or {}, [m.instance for m in mags])
        if chosen is not None:  # the compass the autopilot's EKF fused, not the first
            meta["autopilot_compass"] = {"instance": chosen[0], "why": chosen[1]}
        prim_mag = pick_instance(mags, chosen and chosen[0], "MAG", p) if mags else None
        report_progress(progress, 0.8, size)
        refs = _references(log, prim_gps, meta)
        warnings = list(log.warnings)
    finally:
        log.close()
    report_progress(progress, 1.0, size)
    return SensorLog(
        imu=prim_imu,
        gps=prim_gps,
        mag=prim_mag,
        baro=pick_instance(baros, None, "BARO", p) if baros else None,
        imus=imus,
        gpss=gpss,
        mags=mags,
        baros=baros,
        reference=refs,
        meta=meta,
        warnings=warnings,
    )


def _uses_us(log: _Log) -> bool:
    return any("TimeUS" in f.columns for f in log.by_name.values() if f.name.startswith("IMU"))
