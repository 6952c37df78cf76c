"""MAVLink telemetry log (``.tlog``) reader.

A ``.tlog`` (as written by MAVProxy, Mission Planner, QGroundControl) is a plain
sequence of records, each an 8-byte **big-endian** ``uint64`` UNIX time in microseconds
(when the ground station received the packet) followed by one complete MAVLink v1
(``0xFE``) or v2 (``0xFD``) packet. There is no file header and no index.

This module frames those records itself and decodes each packet with
``pymavlink.dialects.v20.ardupilotmega.MAVLink.decode`` (which parses v1 and v2 frames
and verifies the CRC with the message's CRC-extra). It never calls
``pymavlink.mavutil.mavlink_connection`` on a user's path: that function can execute
files (SPEC §4). Records that fail (garbage, a bad CRC, an implausible timestamp) are
counted and skipped; the reader resynchronises on the next plausible record.

The decoded messages go through :class:`strapnav.io.mavlink.MavlinkSensorMapper`, the
same mapping the live link uses, which puts every stream on the autopilot boot clock.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from strapnav.errors import InputError
from strapnav.io.mavlink import MavlinkSensorMapper, mavlink_dialect
from strapnav.sensors import SensorLog

__all__ = ["read_tlog", "sniff_tlog", "iter_tlog", "TlogStats"]

#: Plausible tlog record times: 2000-01-01 .. 2100-01-01 in UNIX microseconds.
TS_MIN_US = 946_684_800_000_000
TS_MAX_US = 4_102_444_800_000_000
#: While resynchronising, a candidate record must be within this of the last good one.
RESYNC_WINDOW_US = 86_400_000_000

_MARKER_V1 = 0xFE
_MARKER_V2 = 0xFD
_SIGNED = 0x01
_TS = struct.Struct(">Q")


@dataclass
class TlogStats:
    """What the framing layer saw (reported in ``SensorLog.warnings``/``meta``)."""

    records: int = 0
    bytes_total: int = 0
    garbage_bytes: int = 0
    garbage_runs: int = 0
    bad_crc: int = 0
    first_bad_offset: int | None = None
    truncated_bytes: int = 0
    pos: int = 0
    unknown_ids: Counter = field(default_factory=Counter)
    first_record: int | None = None  # byte offset of the first valid record

    def note_bad(self, offset: int) -> None:
        if self.first_bad_offset is None:
            self.first_bad_offset = offset


def _plausible_ts(ts: int, last_ts: int | None) -> bool:
    if not (TS_MIN_US <= ts <= TS_MAX_US):
        return False
    return last_ts is None or abs(ts - last_ts) <= RESYNC_WINDOW_US


def _frame_len(data: bytes | memoryview, p: int, n: int) -> int:
    """Length of the MAVLink frame whose marker is at ``p`` (0 if the header is cut)."""
    marker = data[p]
    if marker == _MARKER_V1:
        if p + 2 > n:
            return 0
        return 6 + data[p + 1] + 2
    if p + 3 > n:
        return 0
    ln = 10 + data[p + 1] + 2
    if data[p + 2] & _SIGNED:
        ln += 13
    return ln


def sniff_tlog(head: bytes) -> bool:
    """True when ``head`` (the first kilobytes of a file) holds a tlog record: a plausible
    UNIX microsecond timestamp followed by a MAVLink v1/v2 start byte and, right after that
    frame, a second record of the same shape. The first record may start anywhere in
    ``head`` (a SITL's console text or other stray bytes before the first frame are
    skipped by the reader and reported); a file too short for a second record is accepted
    when its first record starts at byte 0."""
    n = len(head)
    if n < 9:
        return False
    j = 8
    while j < n:
        k1, k2 = head.find(b"\xfe", j), head.find(b"\xfd", j)
        cands = [k for k in (k1, k2) if k >= 0]
        if not cands:
            return False
        p = min(cands)
        j = p + 1
        ts = _TS.unpack_from(head, p - 8)[0]
        if not _plausible_ts(ts, None):
            continue
        ln = _frame_len(head, p, n)
        q = p + ln
        if ln and q + 9 <= n:
            ts2 = _TS.unpack_from(head, q)[0]
            if _plausible_ts(ts2, ts) and head[q + 8] in (_MARKER_V1, _MARKER_V2):
                return True
        elif p == 8:
            return True
    return False


def _next_candidate(data: bytes, start: int, n: int, last_ts: int | None) -> int:
    """First offset >= ``start`` where a plausible record begins, or ``n``."""
    i = start
    while True:
        j1 = data.find(b"\xfe", i + 8)
        j2 = data.find(b"\xfd", i + 8)
        cands = [j for j in (j1, j2) if j >= 0]
        if not cands:
            return n
        j = min(cands)
        r = j - 8
        if _plausible_ts(_TS.unpack_from(data, r)[0], last_ts):
            return r
        i = r + 1


def iter_tlog(
    data: bytes,
    stats: TlogStats | None = None,
    wanted: set[int] | None = None,
    on_skipped: Callable[[int, int, str], Any] | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yield ``(t_arrival_us, message)`` for every valid record of tlog bytes ``data``.

    Garbage, CRC failures and a truncated tail are skipped and counted in ``stats``.
    With ``wanted`` (a set of message ids), other known messages are not decoded: they
    are accepted when the next record lines up (or at the end of the data) and reported
    as ``on_skipped(t_arrival_us, sysid, type_name)``, which is ~2x faster.
    """
    dialect = mavlink_dialect()
    mav = dialect.MAVLink(None)
    MAVError = dialect.MAVError
    mmap = dialect.mavlink_map
    st = stats if stats is not None else TlogStats()
    n = len(data)
    st.bytes_total = n
    pos = 0
    last_ts: int | None = None
    decode = mav.decode
    in_garbage = False

    def skip_from(p: int) -> int:
        nonlocal in_garbage
        q = _next_candidate(data, p + 1, n, last_ts)
        if q >= n - 8:
            # no further record: whatever is left is a truncated or garbage tail
            q = n
        st.garbage_bytes += q - p
        if not in_garbage:
            st.garbage_runs += 1
            st.note_bad(p)
        in_garbage = True
        return q

    while pos + 9 <= n:
        ts = _TS.unpack_from(data, pos)[0]
        p = pos + 8
        if data[p] not in (_MARKER_V1, _MARKER_V2) or not _plausible_ts(ts, last_ts):
            pos = skip_from(pos)
            continue
        ln = _frame_len(data, p, n)
        end = p + ln
        if ln == 0 or end > n:
            # the last record is cut short (an interrupted recording)
            st.truncated_bytes += n - pos
            st.note_bad(pos)
            pos = n
            break
        if wanted is not None:
            if data[p] == _MARKER_V1:
                mid, sid = data[p + 5], data[p + 3]
            else:
                mid, sid = data[p + 7] | (data[p + 8] << 8) | (data[p + 9] << 16), data[p + 5]
            if mid not in wanted and mid in mmap:
                if end + 9 <= n:
                    ts2 = _TS.unpack_from(data, end)[0]
                    if data[end + 8] not in (_MARKER_V1, _MARKER_V2) or not _plausible_ts(ts2, ts):
                        pos = skip_from(pos)
                        continue
                st.records += 1
                if st.first_record is None:
                    st.first_record = pos
                last_ts = ts
                in_garbage = False
                pos = st.pos = end
                if on_skipped is not None:
                    on_skipped(ts, sid, mmap[mid].msgname)
                continue
        buf = bytearray(data[p:end])
        try:
            msg = decode(buf)
        except (MAVError, struct.error, IndexError, ValueError, TypeError):
            st.bad_crc += 1
            pos = skip_from(pos)
            continue
        mtype = msg.get_type()
        if mtype.startswith("UNKNOWN_"):
            # no CRC-extra known for this id: trust it only if the next record lines up
            if end + 9 <= n:
                ts2 = _TS.unpack_from(data, end)[0]
                if data[end + 8] not in (_MARKER_V1, _MARKER_V2) or not _plausible_ts(ts2, ts):
                    pos = skip_from(pos)
                    continue
            st.unknown_ids[msg.get_msgId()] += 1
            st.records += 1
            pos = end
            last_ts = ts
            in_garbage = False
            continue
        st.records += 1
        if st.first_record is None:
            st.first_record = pos
        last_ts = ts
        in_garbage = False
        pos = end
        st.pos = pos
        yield ts, msg
    if pos < n:
        st.truncated_bytes += n - pos
        st.note_bad(pos)


def read_tlog(
    path: str | os.PathLike[str],
    imu: int | None = None,
    gps: int | None = None,
    progress: Callable[[float], Any] | Any = None,
) -> SensorLog:
    """Read a MAVLink ``.tlog`` into a :class:`~strapnav.sensors.SensorLog`.

    ``imu``/``gps`` select the primary instance (see
    :meth:`~strapnav.io.mavlink.MavlinkSensorMapper.build`); ``progress`` is called (or
    its ``update`` method is) with the number of bytes parsed so far. Raises :class:`~strapnav.errors.InputError`
    (one line, naming the file) for a file that is not a tlog, is empty, or holds no
    IMU or no GPS stream.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if not data:
        raise InputError(f"{p}: empty file")
    if not sniff_tlog(data[:4096]):
        raise InputError(f"{p}: not a MAVLink telemetry log (no timestamped MAVLink records in its "
                         "first 4096 bytes)")
    stats = TlogStats()
    mapper = MavlinkSensorMapper()
    n = len(data)
    add = mapper.add
    wanted = mapper.wanted_ids()
    if progress is not None and not callable(progress):
        progress = getattr(progress, "update", None)
    # pymavlink may print diagnostics to stdout; keep stdout clean for our own output
    with contextlib.redirect_stdout(io.StringIO()):
        for ts, msg in iter_tlog(data, stats, wanted, mapper.count):
            add(msg, ts)
            if progress is not None and stats.records % 2000 == 0:
                progress(float(stats.pos))
    if progress is not None:
        progress(float(n))
    if stats.records == 0:
        raise InputError(f"{p}: no valid MAVLink record found ({n} bytes)")
    warnings: list[str] = []
    if stats.garbage_bytes:
        lead = stats.first_record or 0
        warnings.append(
            f"{p.name}: skipped {stats.garbage_bytes} bytes in {stats.garbage_runs} unreadable "
            f"run(s) ({stats.bad_crc} bad CRC/undecodable packets), first at byte "
            f"{stats.first_bad_offset}"
            + (f"; {lead} of them before the first MAVLink record" if lead else "")
        )
    if stats.truncated_bytes:
        warnings.append(f"{p.name}: last {stats.truncated_bytes} bytes are a truncated record")
    try:
        log = mapper.build(imu_instance=imu, gps_instance=gps)
    except InputError as exc:
        raise InputError(f"{p}: {exc}") from None
    log.meta["format"] = "tlog"
    log.meta["file"] = str(p)
    log.meta["tlog"] = {
        "records": stats.records,
        "bytes": stats.bytes_total,
        "garbage_bytes": stats.garbage_bytes,
        "bad_crc": stats.bad_crc,
        "truncated_bytes": stats.truncated_bytes,
        "unknown_ids": dict(stats.unknown_ids),
    }
    log.warnings[:0] = warnings
    for seg in log.boot_segments:
        if seg is not log:
            seg.meta.update({k: log.meta[k] for k in ("format", "file", "tlog", "path") if k in log.meta})
    return log
