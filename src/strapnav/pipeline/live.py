"""The live session (``strapnav live``): a MAVLink link -> the pipeline -> CSV, status, forwarding.

* :class:`LiveFusion`: pymavlink messages + arrival time -> output rows. It converts
  each message with :func:`strapnav.io.mavlink.message_rows` (the same conversion the
  ``.tlog`` reader uses), puts the stamps on the autopilot boot clock
  (:class:`strapnav.io.live.OnlineClock`, the streaming form of the tlog clock rules),
  picks the same streams the tlog reader would, and feeds a
  :class:`strapnav.pipeline.stream.Navigator` in the pipeline's sample order
  (:mod:`strapnav.pipeline.order`).
* :class:`Forwarder`: publishes rows as MAVLink.
* :class:`LiveSession`: the link loop, CSV, status line and summary.

Ordering without added latency. A link delivers the IMU sample of time *t* and the
GPS fix of the same *t* in either order (a ``.tlog`` records the IMU first). Offline
replay fuses the fix before the IMU step at *t*. Holding every IMU sample until the
next packet would cost one IMU period of latency, so instead each IMU sample is fused
(and its output row produced) on arrival, after a snapshot of the navigator
(:meth:`Navigator.snapshot`); a measurement that then arrives for a time at or before
that IMU sample but after the one before it restores the snapshot and re-runs the
step in replay order, replacing the (still provisional) row. A row becomes final --
written to the CSV -- when the next IMU sample arrives. Before the filter is
initialised there are no rows to hurry, and samples are simply held until a later
stamp arrives. The result: a flight streamed in its recorded order gives the rows of
``replay`` of the same log (tested to 1e-6).

Faults: the filter predicts across IMU gaps as replay does, and re-initialises when it
diverges (the pipeline's policy, the same as replay's). GPS loss: the filter coasts
(``FLAG_GPS_COAST``, sigma grows). Duplicates and samples older than the previous IMU
sample are dropped and counted; malformed packets (bad CRC, bad signature) are counted.
A boot-clock reset (autopilot reboot) starts a new boot segment with its own alignment,
as replay does. Link loss: silence longer than ``link_timeout_s`` is reported (and
counted in the summary with the longest silence); a closed TCP connection or a vanished
serial device is reopened (:class:`strapnav.io.live.Link`), and the streams are
requested again when packets return.

Ending: ``--duration``, ``--idle-exit``, Ctrl-C (SIGINT) or SIGTERM all end the same
way -- every row made final and written, the CSV closed, the summary on stderr, exit
code 0. A second Ctrl-C while finishing aborts (exit 130).
"""

from __future__ import annotations

import bisect
import contextlib
import math
import os
import statistics
import sys
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from ..ekf.state import FLAG_GPS_COAST, FLAG_YAW_RESET
from ..errors import InputError
from ..io.live import (
    DEFAULT_RATES_HZ,
    Link,
    OnlineClock,
    parse_connection,
    request_streams,
)
from ..io.mavlink import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_INVALID,
    NON_VEHICLE_TYPES,
    baro_from_rows,
    baro_preference,
    gps_from_rows,
    imu_preference,
    message_rows,
    stream_source,
)
from ..output import final_sigma_line
from ..params import FilterParams
from .order import STREAM_ORDER
from .profile import MAV_TYPE_FIXED_WING
from .solution import OutputRow
from .stream import Navigator, NavigatorSnapshot

# ---------------------------------------------------------------------------------------
# fusion

_ORDER = STREAM_ORDER


@dataclass
class LiveStats:
    """Counters for the status line and the summary."""

    messages: Counter = field(default_factory=Counter)  # by type, vehicle only
    samples: Counter = field(default_factory=Counter)  # fused samples by kind (IMU, GPS, MAG, BARO)
    other_systems: Counter = field(default_factory=Counter)
    seq_lost: int = 0
    bad_packets: int = 0
    undecodable: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    reordered: int = 0
    late: int = 0
    junk_stamps: int = 0
    divergences: int = 0
    reinits: int = 0
    reboots: int = 0
    rows: int = 0
    rows_coast: int = 0
    yaw_resets: int = 0
    first_t_us: int | None = None
    last_row: OutputRow | None = None
    gps_fix: int = 0
    gps_sats: int = -1
    innov: dict[str, list[int]] = field(default_factory=dict)  # source -> [accepted, rejected]
    latency_ns: list[int] = field(default_factory=list)


#: how far back in stamp time a late sample can still be put in its place: held this
#: long before alignment, re-runnable this long after it [s]
REORDER_S = 2.0
#: ... and at least this many IMU steps
MIN_REWIND_STEPS = 2
#: the oldest held stamp when nothing is held
_NO_STAMP = 2**62


@dataclass
class _Step:
    """One applied IMU step: the navigator before it, the IMU sample, and the other
    samples applied after it (until the next IMU sample)."""

    snap: NavigatorSnapshot
    imu: tuple[int, int, int, str, Any]
    rewindable: bool
    after: list[tuple[int, int, int, str, Any]] = field(default_factory=list)


def _sample_key(s: tuple[int, int, int, str, Any]) -> tuple[int, int, int]:
    """A held sample's place in the pipeline order: stamp, stream tie order, arrival."""
    return s[0], s[1], s[2]


class LiveFusion:
    """MAVLink messages in arrival order -> filter output rows (see module docstring).

    ``add(msg, t_arrival_us, arrival_ns)`` returns the output row this message produced
    or changed (or None). ``on_final(row)`` is called once per row when it can no longer
    change; :meth:`finish` flushes the last one. ``sysid`` selects the vehicle (default:
    the first autopilot heartbeat); ``imu_instance``/``gps_instance``/``mag_instance``
    as in replay (default: the primary ones; the magnetometer is the chosen IMU's own
    where it has one).
    """

    def __init__(self, params: FilterParams | None = None, rate_hz: float = 50.0,
                 origin_llh: np.ndarray | None = None, sysid: int | None = None,
                 imu_instance: int | None = None, gps_instance: int | None = None,
                 on_final: Callable[[OutputRow], None] | None = None,
                 record_latency: bool = False, mag_instance: int | None = None) -> None:
        self.params = (params or FilterParams()).validate()
        self.rate_hz = float(rate_hz)
        self.origin_llh = origin_llh
        self.want_sysid = sysid
        self.imu_instance = imu_instance
        self.gps_instance = gps_instance
        self.mag_instance = mag_instance
        self.on_final = on_final
        self.record_latency = record_latency
        self.vehicle_sysid: int | None = None
        self.vehicle_compid: int | None = None
        self.vehicle_type: int | None = None
        self.vehicle_autopilot: int | None = None
        self.stats = LiveStats()
        self.clock = OnlineClock()
        self._seen: dict[str, tuple[int, int]] = {}  # stream key -> (instance, preference)
        self._chosen: dict[str, str | None] = {"IMU": None, "MAG": None, "BARO": None, "GPS": None}
        self._last_t: dict[str, int] = {}
        #: the course of each GPS stream's last fix (a repeat is a held course)
        self._last_course: dict[str, float] = {}
        self._seqs: dict[tuple[int, int], int] = {}
        self._early: deque[tuple[Any, int, int | None]] = deque(maxlen=4000)
        self._n = 0
        self._new_nav()

    # ------------------------------------------------------------------ state
    def _year(self) -> float | None:
        """The vehicle's date (for the declination) from its SYSTEM_TIME, like replay."""
        from ..geomag import year_from_unix_offset

        return year_from_unix_offset(self.clock.unix_first)

    def _new_nav(self) -> None:
        origin = self.origin_llh
        if origin is None and getattr(self, "nav", None) is not None and self.nav.first_init is not None:
            origin = self.nav.first_init.origin.llh  # keep the NED frame across re-initialisations
            self.origin_llh = origin
        self.nav = Navigator(self.params, self.rate_hz, origin, use_mag=True, year=self._year,
                             is_fixed_wing=self.vehicle_type == MAV_TYPE_FIXED_WING)
        self._hold: list[tuple[int, int, int, str, Any]] = []  # before alignment
        self._hold_min = _NO_STAMP  # the oldest stamp held (a scan per sample cost O(held))
        # after alignment: the IMU steps that can still be re-run, oldest first, each with
        # the navigator's snapshot from before it and the samples applied since
        self._steps: deque[_Step] = deque()
        self._t_imu: int | None = None  # newest IMU time applied
        self._t_before_window: int | None = None  # IMU time of the last step that became final
        self._t_newest = -(2**62)  # newest stamp seen before alignment

    @property
    def aligned(self) -> bool:
        return self.nav.aligned

    @property
    def origin(self) -> np.ndarray | None:
        """The NED origin of the rows (kept while the navigator re-aligns)."""
        if self.nav.first_init is not None:
            return self.nav.first_init.origin.llh
        return self.origin_llh

    # ------------------------------------------------------------------ input
    def add(self, msg: Any, t_arrival_us: int, arrival_ns: int | None = None) -> OutputRow | None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.stats.bad_packets += 1
            return None
        if mtype.startswith("UNKNOWN"):
            return None
        sysid = msg.get_srcSystem()
        if self.vehicle_sysid is None:
            if mtype == "HEARTBEAT":
                self._heartbeat(msg)
            if self.vehicle_sysid is None:
                # kept until a heartbeat says which system is the vehicle
                self._early.append((msg, t_arrival_us, arrival_ns))
                return None
            early = [e for e in self._early if e[0].get_srcSystem() == self.vehicle_sysid and e[0] is not msg]
            for e in self._early:
                if e[0].get_srcSystem() != self.vehicle_sysid:
                    self.stats.other_systems[e[0].get_srcSystem()] += 1
            self._early.clear()
            for e in early:
                self.add(*e)
        if sysid != self.vehicle_sysid:
            self.stats.other_systems[sysid] += 1
            return None
        self.stats.messages[mtype] += 1
        self._count_seq(msg)
        try:
            rows = message_rows(msg, mtype)
        except (AttributeError, TypeError, ValueError):
            self.stats.undecodable += 1
            return None
        out = None
        for key, traw, row in rows:
            r = self._row(key, traw, row, int(t_arrival_us))
            if r is not None:
                out = r
        if out is not None and self.record_latency and arrival_ns is not None:
            self.stats.latency_ns.append(time.perf_counter_ns() - arrival_ns)
        return out

    def _heartbeat(self, m: Any) -> None:
        if self.vehicle_sysid is not None:
            return
        sid = m.get_srcSystem()
        if self.want_sysid is not None:
            if sid != self.want_sysid:
                return
        elif m.autopilot == MAV_AUTOPILOT_INVALID or m.type in NON_VEHICLE_TYPES:
            return
        self.vehicle_sysid = sid
        self.vehicle_compid = m.get_srcComponent()
        self.vehicle_type = int(m.type)
        self.vehicle_autopilot = int(m.autopilot)
        if not self.nav.profiled:  # the profile takes the vehicle type (pipeline.profile)
            self.nav.is_fixed_wing = self.vehicle_type == MAV_TYPE_FIXED_WING

    def _count_seq(self, msg: Any) -> None:
        k = (msg.get_srcSystem(), msg.get_srcComponent())
        s = msg.get_seq()
        last = self._seqs.get(k)
        if last is not None:
            gap = (s - last - 1) % 256
            if gap < 128:  # larger: a duplicate or a reordered packet, not a loss
                self.stats.seq_lost += gap
        self._seqs[k] = s

    def _row(self, key: str, traw: int, row: tuple, t_arr: int) -> OutputRow | None:
        """One converted row: through the online clock (which may hold it while it
        decides a clock jump), then into the filter."""
        out = None
        for dkey, t, st, drow, _ in self.clock.push(key, traw, row, t_arr):
            r = self._timed_row(dkey, t, st, drow)
            if r is not None:
                out = r
        return out

    def _timed_row(self, key: str, t: int | None, st: str, row: tuple) -> OutputRow | None:
        kind = key.split(":", 1)[0]
        if st == "reboot":
            self._reboot()
        if t is None:
            if kind in _ORDER:
                self.stats.junk_stamps += 1
            return None
        if kind not in _ORDER:
            return None
        self._note_stream(key, kind)
        prev_course = math.nan
        if kind == "GPS":  # every GPS stream's last course, chosen or not, as replay sees them
            prev_course = self._last_course.get(key, math.nan)
            self._last_course[key] = float(row[5])
        if self._chosen[kind] != key:
            return None
        # duplicates / stale samples of this stream
        last = self._last_t.get(key)
        if last is not None and t == last:
            self.stats.duplicates += 1
            return None
        self._last_t[key] = t if last is None else max(t, last)
        self.stats.samples[kind] += 1
        if kind == "GPS":
            g = gps_from_rows(np.array([t], np.int64), np.array([row], np.float64),
                              int(key.rsplit(":", 1)[1]), stream_source(key), prev_course)
            self.stats.gps_fix = int(g.fix_type[0])
            self.stats.gps_sats = int(g.nsats[0]) if g.nsats is not None else -1
            payload: Any = g
        elif kind == "BARO":
            payload = float(baro_from_rows(np.array([t], np.int64), np.array([row], np.float64), 0, "").alt_m[0])
        elif kind == "MAG":
            payload = np.array(row[0:3], dtype=np.float64)
        else:
            payload = (np.array(row[3:6], dtype=np.float64), np.array(row[0:3], dtype=np.float64))
        self._n += 1
        return self._sample((t, _ORDER[kind], self._n, kind, payload))

    def _note_stream(self, key: str, kind: str) -> None:
        if key in self._seen:
            return
        src = stream_source(key)
        inst = int(key.rsplit(":", 1)[1])
        ap = self.vehicle_autopilot in (None, MAV_AUTOPILOT_ARDUPILOTMEGA)
        pref = baro_preference(src) if kind == "BARO" else imu_preference(src, ap)
        self._seen[key] = (inst, pref)
        self._choose()

    def _choose(self) -> None:
        def best(kind: str, want: int | None, baro: bool = False) -> str | None:
            c = [(k, v) for k, v in self._seen.items() if k.startswith(kind + ":")
                 and (want is None or v[0] == want)]
            if not c:
                return None
            return min(c, key=lambda kv: (kv[1][1], kv[1][0], kv[0]) if baro else (kv[1][0], kv[1][1], kv[0]))[0]

        imu = self._chosen["IMU"] if self.nav.aligned else best("IMU", self.imu_instance)
        if imu != self._chosen["IMU"]:
            if self._chosen["IMU"] is not None:
                self._new_nav()  # a better IMU stream appeared before alignment
            self._chosen["IMU"] = imu
        if self.mag_instance is not None:
            self._chosen["MAG"] = best("MAG", self.mag_instance)
        else:  # the chosen IMU's own compass, else the best one
            same = None if imu is None else "MAG:" + imu.split(":", 1)[1]
            self._chosen["MAG"] = same if same in self._seen else best("MAG", None)
        self._chosen["BARO"] = best("BARO", None, baro=True)
        self._chosen["GPS"] = best("GPS", self.gps_instance)

    # ------------------------------------------------------------------ ordering
    def _sample(self, s: tuple[int, int, int, str, Any]) -> OutputRow | None:
        """Apply one sample in the pipeline's order (:mod:`strapnav.pipeline.order`),
        re-running recent IMU steps when it arrives after samples that replay would
        process after it."""
        if not self.nav.aligned:
            return self._held(s)
        key = _sample_key(s)
        t, kind = s[0], s[3]
        if self._t_imu is None or t > self._t_imu:
            if kind == "IMU":
                return self._new_step(s)
            if self._steps:
                self._steps[-1].after.append(s)
            return self._apply(s)
        steps = self._steps  # in pipeline order (their IMU stamps increase)
        if kind == "IMU":
            i = bisect.bisect_left(steps, t, key=lambda st: st.imu[0])
            if i < len(steps) and steps[i].imu[0] == t:
                self.stats.duplicates += 1
                return None
        # the oldest step that replay would run after this sample
        j = bisect.bisect_right(steps, key, key=lambda st: _sample_key(st.imu))
        if j == len(steps) or not steps[j].rewindable:
            if kind == "IMU":
                self.stats.out_of_order += 1
                return None
            self.stats.late += 1  # older than the rewind window: fused at the next step
            if self._steps:
                self._steps[-1].after.append(s)
            return self._apply(s)
        self.stats.reordered += 1
        redo = [s]
        for st in list(self._steps)[j:]:
            redo.append(st.imu)
            redo.extend(st.after)
        self.nav.restore(self._steps[j].snap)
        for _ in range(len(self._steps) - j):
            self._steps.pop()
        self._t_imu = self._steps[-1].imu[0] if self._steps else self._t_before_window
        out = None
        for r in sorted(redo, key=_sample_key):
            if r[3] == "IMU":
                row = self._new_step(r, commit=False)
            else:
                if self._steps:  # (else: before every retained step, kept in the next snapshot)
                    self._steps[-1].after.append(r)
                row = self._apply(r)
            if row is not None:
                out = row
        return out

    def _new_step(self, s: tuple[int, int, int, str, Any], commit: bool = True) -> OutputRow | None:
        self._steps.append(_Step(self.nav.snapshot(), s, self.nav.aligned))
        self._t_imu = s[0]
        row = self._apply(s)
        if commit:
            self._commit()
        return row

    def _held(self, s: tuple[int, int, int, str, Any]) -> OutputRow | None:
        """Before alignment: hold samples until they are :data:`REORDER_S` older than the
        newest stamp, then release them in the pipeline's order; once the filter has
        aligned, the rest are applied as after alignment (re-runnable)."""
        self._hold.append(s)
        self._hold_min = min(self._hold_min, s[0])
        t_new = max(s[0], self._t_newest)
        self._t_newest = t_new
        limit = t_new - int(REORDER_S * 1e6)
        if self._hold_min >= limit:
            return None
        ready = sorted((h for h in self._hold if h[0] < limit), key=_sample_key)
        self._hold = [h for h in self._hold if h[0] >= limit]
        self._hold_min = min((h[0] for h in self._hold), default=_NO_STAMP)
        return self._release(ready)

    def _release(self, ready: list[tuple[int, int, int, str, Any]]) -> OutputRow | None:
        out = None
        for i, r in enumerate(ready):
            if r[3] == "IMU":
                row = self._new_step(r)
                if self.nav.aligned:
                    out = row
            else:
                self._apply(r)
            if self.nav.aligned:
                # the rest (and what is still held) as after alignment: re-runnable
                rest = sorted(ready[i + 1:] + self._hold, key=_sample_key)
                self._hold, self._hold_min = [], _NO_STAMP
                for q in rest:
                    row = self._sample(q)
                    if row is not None:
                        out = row
                return out
        return out

    def _apply(self, s: tuple[int, int, int, str, Any]) -> OutputRow | None:
        t, _, _, kind, p = s
        nav = self.nav
        if kind == "IMU":
            return nav.push_imu(t, p[0], p[1], False)
        if kind == "GPS":
            nav.push_gps(p)
        elif kind == "MAG":
            nav.push_mag(t, p)
        else:
            nav.push_baro(t, p)
        return None

    # ------------------------------------------------------------------ output
    def _commit(self, all_rows: bool = False) -> None:
        """Rows and innovations before the oldest re-runnable step are final (all of
        them with ``all_rows``)."""
        nav = self.nav
        steps = self._steps
        if all_rows:
            steps.clear()
        else:
            t_new = self._t_imu if self._t_imu is not None else 0
            while len(steps) > MIN_REWIND_STEPS and steps[1].imu[0] < t_new - int(REORDER_S * 1e6):
                old = steps.popleft()
                self._t_before_window = old.imu[0]
        if steps:  # (the snapshots count from the navigator's start)
            snap = steps[0].snap
            n_rows = snap.n_rows - nav.rows_taken
            n_innov = snap.n_innov - nav.innov_taken
            n_reinit = snap.n_reinit - nav.reinit_taken
        else:
            n_rows, n_innov, n_reinit = len(nav.rows), len(nav.innovations), len(nav.reinit_s)
        if not (n_rows or n_innov or n_reinit):
            return
        for r in nav.rows[:n_rows]:
            self._final(r)
        st = self.stats.innov
        for _kind, _t, rec in nav.innovations[:n_innov]:
            if rec is None:
                continue
            a = st.setdefault(rec.source, [0, 0])
            a[0 if rec.accepted else 1] += 1
        self.stats.divergences += n_reinit
        nav.taken(n_rows, n_innov, n_reinit)

    def _final(self, r: OutputRow) -> None:
        s = self.stats
        s.rows += 1
        if s.first_t_us is None:
            s.first_t_us = r.t_us
        if r.flags & FLAG_GPS_COAST:
            s.rows_coast += 1
        if r.flags & FLAG_YAW_RESET:
            s.yaw_resets += 1
        s.last_row = r
        if self.on_final is not None:
            self.on_final(r)

    def current_row(self) -> OutputRow | None:
        """The newest (possibly provisional) row."""
        if self.nav.rows:
            return self.nav.rows[-1]
        return self.stats.last_row

    def finish(self) -> None:
        """End of data: release held samples and make every row final."""
        for dkey, t, st, drow, _ in self.clock.flush():
            self._timed_row(dkey, t, st, drow)
        if self._hold:
            hold = sorted(self._hold, key=_sample_key)
            self._hold, self._hold_min = [], _NO_STAMP
            self._release(hold)
        self.nav.finish_profile()
        self._commit(all_rows=True)
        self.stats.reboots = self.clock.reboots

    def _reboot(self) -> None:
        """An autopilot reboot: a new boot segment with its own alignment (as replay)."""
        self.stats.reinits += 1
        self._commit(all_rows=True)
        self._last_t.clear()
        self._last_course.clear()
        self._new_nav()
        self.nav.mark_restart()

    # ------------------------------------------------------------------ status
    def rates(self) -> dict[str, str | None]:
        return dict(self._chosen)

    def summary_lines(self, wall_s: float) -> list[str]:
        s = self.stats
        lines = []
        if s.rows and s.last_row is not None and s.first_t_us is not None:
            lines.append(f"solution: {s.rows} rows over {(s.last_row.t_us - s.first_t_us) * 1e-6:.1f} s "
                         f"of boot time (t={s.first_t_us * 1e-6:.2f}..{s.last_row.t_us * 1e-6:.2f} s) "
                         f"in {wall_s:.1f} s wall")
            for name, (acc, rej) in sorted(s.innov.items()):
                lines.append(f"  {name:8s}: {acc:6d} accepted, {rej:5d} rejected")
            r = s.last_row
            lines.append(final_sigma_line(r.sd_pos_ned, r.sd_vel, r.sd_euler))
            if s.yaw_resets:
                lines.append(f"  yaw reset from the EKF-GSF {s.yaw_resets} time(s) (flag yaw_reset; the "
                             "magnetometer off after it until it reads right again)")
            if s.rows_coast:
                lines.append(f"  coasting without GPS position for {100.0 * s.rows_coast / s.rows:.1f} % of rows")
        else:
            lines.append("no output rows (the filter never initialised: no good GPS fix with IMU data?)")
        used = ", ".join(f"{k} {v}" for k, v in self._chosen.items() if v)
        lines.append(f"streams used: {used or 'none'}")
        for kind, want in (("IMU", self.imu_instance), ("GPS", self.gps_instance), ("MAG", self.mag_instance)):
            if want is not None and self._chosen.get(kind) is None:
                have = sorted({v[0] for k, v in self._seen.items() if k.startswith(kind + ":")})
                lines.append(f"  no {kind} instance {want} on the link (have {', '.join(map(str, have)) or 'none'})")
        lines.append(
            f"link: {sum(s.messages.values())} vehicle messages, {s.seq_lost} lost (sequence gaps), "
            f"{s.bad_packets} malformed, {s.duplicates} duplicates, {s.reordered} reordered, "
            f"{s.out_of_order} out of order dropped, {s.late} late")
        extra = []
        if s.divergences:
            extra.append(f"{s.divergences} re-initialisation(s) after divergence")
        if s.reinits:
            extra.append(f"{s.reinits} re-initialisation(s)")
        if self.clock.reboots:
            extra.append(f"{self.clock.reboots} autopilot reboot(s)")
        if self.clock.gcs_steps:
            extra.append(f"{self.clock.gcs_steps} ground-clock step(s)")
        if s.junk_stamps:
            extra.append(f"{s.junk_stamps} samples with unusable stamps dropped")
        if self.clock.timed_by_arrival:
            extra.append(f"{self.clock.timed_by_arrival} GPS fixes timed by arrival")
        if s.other_systems:
            extra.append("ignored systems " + ", ".join(f"{k} ({v} msgs)" for k, v in sorted(s.other_systems.items())))
        if extra:
            lines.append("  " + "; ".join(extra))
        return lines


# ---------------------------------------------------------------------------------------
# forwarding the fused state


class Forwarder:
    """Publishes rows as MAVLink from its own system/component id: GLOBAL_POSITION_INT
    + ATTITUDE (``fmt="gpi"``) or ODOMETRY (``fmt="odometry"``, NED from the origin),
    at most ``rate_hz``, plus a HEARTBEAT each second (MAV_TYPE of the vehicle,
    MAV_AUTOPILOT_INVALID... a GCS shows it as its own vehicle)."""

    def __init__(self, link: Link, sysid: int = 250, compid: int = 197, fmt: str = "gpi",
                 rate_hz: float = 10.0, vehicle_type: int = 2) -> None:
        if fmt not in ("gpi", "odometry"):
            raise InputError(f"--forward-format must be gpi or odometry, got {fmt!r}")
        self.link, self.sysid, self.compid, self.fmt = link, sysid, compid, fmt
        self.period_us = int(1e6 / rate_hz) if rate_hz > 0 else 0
        self.vehicle_type = vehicle_type
        self._last_t: int | None = None
        self._last_hb = 0.0
        self.sent = 0

    def heartbeat(self, now: float) -> None:
        if now - self._last_hb >= 1.0:
            self._last_hb = now
            d = self.link.dialect
            self.link.send(d.MAVLink_heartbeat_message(self.vehicle_type, d.MAV_AUTOPILOT_GENERIC, 0, 0,
                                                       d.MAV_STATE_ACTIVE, 3), self.sysid, self.compid)

    def publish(self, row: OutputRow, origin_llh: np.ndarray | None) -> bool:
        if self._last_t is not None and self.period_us and row.t_us - self._last_t < self.period_us and row.t_us >= self._last_t:
            return False
        self._last_t = row.t_us
        d = self.link.dialect
        t_ms = int(row.t_us // 1000) & 0xFFFFFFFF
        if self.fmt == "gpi":
            hdg = int(round(math.degrees(row.yaw) * 100)) % 36000
            alt_mm = int(round(row.height * 1000))
            rel_mm = alt_mm - (int(round(origin_llh[2] * 1000)) if origin_llh is not None else 0)
            self.link.send(d.MAVLink_global_position_int_message(
                t_ms, int(round(math.degrees(row.lat) * 1e7)), int(round(math.degrees(row.lon) * 1e7)),
                alt_mm, rel_mm, *(_i16(v * 100) for v in row.vel_ned), hdg), self.sysid, self.compid)
            self.link.send(d.MAVLink_attitude_message(t_ms, float(row.roll), float(row.pitch), float(row.yaw),
                                                      0.0, 0.0, 0.0), self.sysid, self.compid)
        else:
            from ..earth import geodetic_to_ned
            from ..frames import C_nv_b

            ned = geodetic_to_ned(row.llh[None, :], origin_llh)[0] if origin_llh is not None else np.zeros(3)
            c = np.asarray(C_nv_b(float(row.roll), float(row.pitch), float(row.yaw)))
            q = _quat_from_dcm(c)
            vb = c.T @ row.vel_ned
            cov = np.full(21, np.nan, dtype=np.float32)
            # upper triangles of 6x6 matrices: the diagonal is at 0, 6, 11, 15, 18, 20
            diag = (0, 6, 11, 15, 18, 20)
            pos_var, att_var, vel_var = row.sd_pos_ned**2, row.sd_euler**2, row.sd_vel**2
            for i in range(3):
                cov[diag[i]], cov[diag[3 + i]] = pos_var[i], att_var[i]
            vcov = np.full(21, np.nan, dtype=np.float32)
            for i in range(3):
                vcov[diag[i]] = vel_var[i]
            self.link.send(d.MAVLink_odometry_message(
                int(row.t_us), d.MAV_FRAME_LOCAL_NED, d.MAV_FRAME_BODY_FRD,
                float(ned[0]), float(ned[1]), float(ned[2]), [float(v) for v in q],
                float(vb[0]), float(vb[1]), float(vb[2]), float("nan"), float("nan"), float("nan"),
                [float(v) for v in cov], [float(v) for v in vcov], 0, d.MAV_ESTIMATOR_TYPE_VIO, 100),
                self.sysid, self.compid)
        self.sent += 1
        return True


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(v))))


def _quat_from_dcm(c: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the body->NED rotation matrix ``c``."""
    tr = c[0, 0] + c[1, 1] + c[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (c[2, 1] - c[1, 2]) / s, (c[0, 2] - c[2, 0]) / s, (c[1, 0] - c[0, 1]) / s]
    else:
        i = int(np.argmax([c[0, 0], c[1, 1], c[2, 2]]))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + c[i, i] - c[j, j] - c[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (c[k, j] - c[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (c[j, i] + c[i, j]) / s
        q[1 + k] = (c[k, i] + c[i, k]) / s
    qa = np.asarray(q)
    return qa / np.linalg.norm(qa)


def percentile(values: list[int] | np.ndarray, q: float) -> float:
    a = np.asarray(values, dtype=np.float64)
    return float(np.percentile(a, q)) if a.size else float("nan")


def median(values: list[int]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def is_tty(stream: Any = None) -> bool:
    s = stream if stream is not None else sys.stderr
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError):
        return False


# ---------------------------------------------------------------------------------------
# the session: link -> fusion -> CSV / status / forward


@dataclass
class LiveConfig:
    connection: str
    baud: int | None = None
    output: str | None = None
    duration_s: float | None = None
    sysid: int | None = None
    imu: int | None = None
    gps: int | None = None
    mag: int | None = None
    rate_hz: float = 50.0
    params: FilterParams | None = None
    origin_llh: np.ndarray | None = None
    forward: str | None = None
    forward_sysid: int = 250
    forward_compid: int = 197
    forward_format: str = "gpi"
    forward_rate_hz: float = 10.0
    heartbeat_timeout_s: float = 30.0
    link_timeout_s: float = 3.0
    idle_exit_s: float | None = None
    key: bytes | None = None
    allow_unsigned: bool = False
    request: bool = True
    rates_hz: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_RATES_HZ))
    quiet: bool = False
    status: bool | None = None  # None: only when stderr is a terminal
    record_latency: bool = False
    warmup: bool = True


def warm_up(params: FilterParams | None = None) -> None:
    """Run a Navigator over a few seconds of synthetic static data so the compiled
    (numba) functions are ready before the first real packet."""
    from ..sensors import GpsSamples

    nav = Navigator(params, 50.0, None, use_mag=True)
    g = 9.80665
    for k in range(400):
        t = 1_000_000 + k * 10_000
        if k % 20 == 0:
            gp = GpsSamples(np.array([t], np.int64), np.array([0.8]), np.array([0.15]), np.array([100.0]),
                            np.array([3], np.int8), vel_ned=np.zeros((1, 3)), speed=np.zeros(1),
                            course=np.zeros(1), hacc=np.array([1.0]), vacc=np.array([1.5]),
                            sacc=np.array([0.2]), nsats=np.array([12], np.int16))
            nav.push_gps(gp)
        if k % 5 == 0:
            nav.push_mag(t, np.array([0.2, 0.0, 0.4]))
            nav.push_baro(t, 100.0)
        nav.push_imu(t, np.zeros(3), np.array([0.0, 0.0, -g]))


class LiveSession:
    """``strapnav live``: see :class:`LiveConfig` for the options."""

    def __init__(self, cfg: LiveConfig) -> None:
        self.cfg = cfg
        self.spec = parse_connection(cfg.connection, cfg.baud)
        self.fwd_spec = parse_connection(cfg.forward) if cfg.forward else None
        self.csv = None
        self._csv_factory: Callable[[], Any] | None = None
        self._pending: list[OutputRow] = []
        self.fusion = LiveFusion(cfg.params, cfg.rate_hz, cfg.origin_llh, cfg.sysid, cfg.imu, cfg.gps,
                                 on_final=self._on_final,
                                 record_latency=cfg.record_latency, mag_instance=cfg.mag)
        self.link: Link | None = None
        self.fwd: Forwarder | None = None
        self.events: list[str] = []
        self.acks = 0
        self.legacy_requested = False
        self.link_losses = 0
        self.longest_silence_s = 0.0
        self.stop_reason: str | None = None
        self.link_down = False
        self.status_lines = 0
        self.rx_messages = 0  # every MAVLink message parsed from the link, any sender
        self._status_on = (not cfg.quiet) and (cfg.status if cfg.status is not None else is_tty())

    def _on_final(self, row: OutputRow) -> None:
        self._pending.append(row)
        if self.fwd is not None:
            self.fwd.publish(row, self.fusion.origin)

    def note(self, text: str) -> None:
        if not self.cfg.quiet:
            if self._status_on:
                sys.stderr.write("\r\x1b[K")
            print(text, file=sys.stderr, flush=True)

    def run(self) -> int:
        from ..output import StreamingCsv

        cfg = self.cfg
        if cfg.output:
            # checked now, created with the first final row: a session that computes
            # nothing leaves no CSV that looks like a result
            out = Path(cfg.output)
            try:
                out.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InputError(f"-o {out}: cannot create folder {out.parent} ({exc.strerror})") from None
            if out.is_dir() or not os.access(out.parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
                raise InputError(f"{out}: cannot write output CSV")
            self._csv_factory = lambda: StreamingCsv(cfg.output, cfg.origin_llh)
        with _stop_signals(self._request_stop):
            return self._run()

    def _request_stop(self, signame: str) -> None:
        """Ctrl-C (SIGINT) or SIGTERM: end like ``--duration`` -- the loop stops at its
        next turn (within ~50 ms), rows are flushed, the summary printed, exit 0. A
        second signal while finishing is a plain KeyboardInterrupt."""
        if self.stop_reason is not None:
            raise KeyboardInterrupt
        self.stop_reason = signame

    def _run(self) -> int:
        cfg = self.cfg
        try:
            self.link = Link(self.spec, 255, 190, cfg.key, cfg.allow_unsigned)
        except BaseException:
            if self.csv is not None:
                self.csv.close()
            raise
        try:
            if self.fwd_spec is not None:
                flink = Link(self.fwd_spec, cfg.forward_sysid, cfg.forward_compid, cfg.key, cfg.allow_unsigned)
                self.fwd = Forwarder(flink, cfg.forward_sysid, cfg.forward_compid, cfg.forward_format,
                                     cfg.forward_rate_hz)
            if cfg.warmup:
                warm_up(cfg.params)
            self.note(f"listening on {self.spec}" if self.spec.kind in ("udpin", "tcpin")
                      else f"connected to {self.spec}")
            t_start = time.monotonic()
            try:
                self._loop(t_start)
            except KeyboardInterrupt:  # not through our handler (e.g. not the main thread)
                self.stop_reason = self.stop_reason or "KeyboardInterrupt"
            if self.stop_reason is not None:
                self.note(f"{self.stop_reason}: finishing")
            wall = time.monotonic() - t_start
        finally:
            self.fusion.finish()
            self._write_pending()
            if self.csv is not None:
                self.csv.close()
            self.link.close()
            if self.fwd is not None:
                self.fwd.link.close()
        if self._status_on:
            sys.stderr.write("\n")
        if self.rx_messages == 0:
            got = f" ({self.link.bytes_in} bytes that held no valid packet)" if self.link.bytes_in else ""
            raise InputError(f"no MAVLink messages received on {self.spec} in {wall:.1f} s{got}"
                             + ("; nothing written" if self.cfg.output else ""))
        for line in self.fusion.summary_lines(wall):
            self.note(line)
        if self.fusion.stats.undecodable:
            self.note(f"dropped {self.fusion.stats.undecodable} vehicle message(s) with undecodable, "
                      "non-finite or implausible fields")
        self.note(f"streams requested: {self._request_text()}")
        self.note(self._link_text())
        if self.cfg.output:
            if self.csv is not None:
                print(f"wrote {self.cfg.output} ({self.fusion.stats.rows} rows)")
            else:
                self.note(f"no output rows: {self.cfg.output} not written")
        return 0

    def _link_text(self) -> str:
        text = f"link lost {self.link_losses} time(s)"
        if self.link_losses:
            text += f", longest silence {self.longest_silence_s:.1f} s"
            if self.link_down:
                text += " (still lost at the end)"
        lk = self.link
        if lk is not None and (lk.disconnects or lk.reconnects):
            text += f"; {lk.disconnects} disconnect(s), {lk.reconnects} reconnect(s)"
        if self.stop_reason is not None:
            text += f"; ended by {self.stop_reason}"
        return text

    def _request_text(self) -> str:
        if not self.cfg.request:
            return "not requested (--no-request)"
        if self.acks:
            return f"SET_MESSAGE_INTERVAL, {self.acks} acknowledged"
        if self.legacy_requested:
            return "SET_MESSAGE_INTERVAL not acknowledged, REQUEST_DATA_STREAM sent"
        return "none sent (no vehicle)"

    def _write_pending(self) -> None:
        rows = self._pending
        if not rows:
            return
        if self.csv is None and self._csv_factory is not None:
            self.csv = self._csv_factory()
        if self.csv is not None:
            if self.csv.origin_llh is None:
                self.csv.origin_llh = self.fusion.origin
            t = np.array([r.t_us for r in rows], dtype=np.int64)
            x = np.array([r.x for r in rows])
            sd = np.array([r.sd for r in rows])
            fl = np.array([r.flags for r in rows], dtype=np.int64)
            self.csv.write(t, x, sd, fl, np.array([r.gsf for r in rows]).reshape(-1, 2))
        rows.clear()

    def _loop(self, t_start: float) -> None:
        cfg = self.cfg
        link = self.link
        assert link is not None
        fus = self.fusion
        d = link.dialect
        last_rx = None
        last_hb = 0.0
        last_flush = time.monotonic()
        last_status = 0.0
        req_at = None
        lost = False
        seen_conn = (0, 0)
        status_prev: tuple[float, Counter] | None = None
        last_any = t_start  # the last packet from anyone (or the start): for --idle-exit
        # a ground station that connects out (udpout:, tcp:) speaks first, so that a
        # vehicle which waits to hear one (``stream ... udpin:``) starts sending
        speak_first = self.spec.kind in ("udpout", "tcp")
        while self.stop_reason is None:
            now = time.monotonic()
            if cfg.duration_s is not None and now - t_start >= cfg.duration_s:
                break
            if cfg.idle_exit_s is not None and now - last_any >= cfg.idle_exit_s:
                break
            if fus.vehicle_sysid is None and now - t_start > cfg.heartbeat_timeout_s:
                raise InputError(f"{self.spec}: no heartbeat from a vehicle within {cfg.heartbeat_timeout_s:g} s"
                                 + (f" (sysid {cfg.sysid})" if cfg.sysid is not None else ""))
            if last_rx is not None:
                idle = now - last_rx
                if not lost and idle >= cfg.link_timeout_s:
                    lost = True
                    self.link_losses += 1
                    self.note(f"link lost: no packets for {idle:.1f} s")
                if lost:
                    self.longest_silence_s = max(self.longest_silence_s, idle)
            self.link_down = lost
            if (fus.vehicle_sysid is not None or speak_first) and now - last_hb >= 1.0:
                last_hb = now
                link.send(d.MAVLink_heartbeat_message(d.MAV_TYPE_GCS, d.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3), 255, 190)
            batch = link.recv(0.05)
            if batch:
                self.rx_messages += len(batch)
                last_any = time.monotonic()
            if (link.disconnects, link.reconnects) != seen_conn:
                if link.disconnects > seen_conn[0]:
                    self.note(f"{self.spec}: disconnected; "
                              + ("waiting for the next client" if self.spec.kind == "tcpin"
                                 else f"reopening every {link.reconnect_s:g} s"))
                if link.reconnects > seen_conn[1]:
                    self.note(f"{self.spec}: reconnected")
                seen_conn = (link.disconnects, link.reconnects)
            for t_ns, t_unix, msg in batch:
                had = fus.vehicle_sysid
                fus.add(msg, t_unix, t_ns)
                if fus.vehicle_sysid is not None and msg.get_srcSystem() == fus.vehicle_sysid:
                    t_rx = time.monotonic()
                    if lost:
                        lost = self.link_down = False
                        silence = t_rx - (last_rx if last_rx is not None else t_rx)
                        self.longest_silence_s = max(self.longest_silence_s, silence)
                        self.note(f"link back after {silence:.1f} s")
                        if cfg.request:
                            req_at = None  # ask again
                    last_rx = t_rx
                if had is None and fus.vehicle_sysid is not None:
                    self.note(f"vehicle: sysid {fus.vehicle_sysid} compid {fus.vehicle_compid} "
                              f"({_enum(d, 'MAV_TYPE', fus.vehicle_type)}, {_enum(d, 'MAV_AUTOPILOT', fus.vehicle_autopilot)})")
                if msg.get_type() == "COMMAND_ACK" and msg.get_srcSystem() == fus.vehicle_sysid:
                    if msg.command == d.MAV_CMD_SET_MESSAGE_INTERVAL and msg.result == d.MAV_RESULT_ACCEPTED:
                        self.acks += 1
            now = time.monotonic()
            if cfg.request and fus.vehicle_sysid is not None:
                if req_at is None:
                    req_at = now
                    request_streams(link, fus.vehicle_sysid, fus.vehicle_compid or 0, cfg.rates_hz)
                elif not self.acks and not self.legacy_requested and now - req_at > 2.0:
                    self.legacy_requested = True
                    request_streams(link, fus.vehicle_sysid, fus.vehicle_compid or 0, cfg.rates_hz, legacy=True)
            if self.fwd is not None:
                self.fwd.heartbeat(now)
            if now - last_flush >= 0.2:
                last_flush = now
                self._write_pending()
            if self._status_on and now - last_status >= 0.5:
                last_status = now
                status_prev = self._status(now, status_prev, lost)

    def _status(self, now: float, prev: tuple[float, Counter] | None, lost: bool) -> tuple[float, Counter]:
        fus = self.fusion
        s = fus.stats
        cur = (now, Counter(s.samples))
        rates = ""
        if prev is not None and now > prev[0]:
            dt = now - prev[0]
            rates = " ".join(f"{kind} {(cur[1][kind] - prev[1][kind]) / dt:.0f}/s"
                             for kind, key in fus.rates().items() if key)
        r = fus.current_row()
        if fus.vehicle_sysid is None:
            state = "waiting for heartbeat"
        elif r is None:
            state = "aligning"
        else:
            coast = " COAST" if r.flags & FLAG_GPS_COAST else ""
            sp = r.sd_pos_ned
            state = (f"t={r.t_us * 1e-6:.1f}s{coast} sigma N/E/D {sp[0]:.2f}/{sp[1]:.2f}/{sp[2]:.2f} m "
                     f"yaw {math.degrees(r.sd_euler[2]):.1f}deg")
        fix = {0: "no GPS", 1: "no fix", 2: "2D", 3: "3D", 4: "DGPS", 5: "RTK float", 6: "RTK fixed"}.get(s.gps_fix, str(s.gps_fix))
        line = (f"{'LINK LOST ' if lost else ''}{state} | fix {fix} sats {s.gps_sats} | {rates} | "
                f"lost {s.seq_lost} bad {s.bad_packets} | rows {s.rows}")
        sys.stderr.write("\r\x1b[K" + line[:200])
        sys.stderr.flush()
        self.status_lines += 1
        return cur


@contextlib.contextmanager
def _stop_signals(handler: Callable[[str], None]) -> Iterator[None]:
    """Route SIGINT and SIGTERM to ``handler(name)`` while the block runs (main thread
    only; elsewhere signals stay as they are and Ctrl-C is a KeyboardInterrupt)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = {}
    for sig, name in ((signal.SIGINT, "interrupted (SIGINT)"), (signal.SIGTERM, "terminated (SIGTERM)")):
        saved[sig] = signal.signal(sig, lambda _s, _f, n=name: handler(n))
    try:
        yield
    finally:
        for sig, h in saved.items():
            signal.signal(sig, h)


def _enum(d: ModuleType, enum: str, value: int | None) -> str:
    try:
        return d.enums[enum][value].name.removeprefix(enum + "_")
    except (KeyError, AttributeError, TypeError):
        return str(value)
