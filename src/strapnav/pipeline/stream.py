"""Streaming navigation: push samples in time order, get output rows.

:class:`Navigator` runs the filterpy engine (:class:`strapnav.ekf.engine.StrapdownEKF`,
the same step functions as the compiled kernel) with the pipeline's policies, exactly
as :func:`strapnav.pipeline.replay.replay` applies them to a whole log:

* measurements wait until an IMU sample at or after their availability has been
  processed, then go in :data:`strapnav.ekf.events.EVENT_ORDER` (ties: arrival);
* events are built by each aiding source's own module (level prior included);
* output epochs follow :func:`strapnav.pipeline.epochs.output_due`;
* divergence is tested at every covariance epoch and output row
  (:func:`strapnav.ekf.step.epoch_diverged`); a diverged filter writes no row and
  re-initialises from a fresh alignment at that sample, in the same NED frame (the
  first row after it carries ``FLAG_RESET``).

So a log streamed through a Navigator gives the rows of :func:`replay` of the same log.
:meth:`Navigator.snapshot` / :meth:`Navigator.restore` let the live session re-run a
step in replay order when a measurement arrives late.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..ekf.aiding import baro as baro_source
from ..ekf.aiding import gps as gps_source
from ..ekf.aiding import level as level_source
from ..ekf.aiding import mag as mag_source
from ..ekf.aiding import side as side_source
from ..ekf.aiding import zaru as zaru_source
from ..ekf.aiding.windows import Windows
from ..ekf.align import Aligner, InitialState
from ..ekf.engine import EngineSnapshot, StrapdownEKF
from ..ekf.events import Events, averaged_mask, imu_increment_one
from ..ekf.innovation import Innovation, InnovationLog
from ..ekf.state import FLAG_RESET
from ..ekf.step import gap_too_long
from ..errors import NoUsableData
from ..params import FilterParams
from ..sensors import GpsSamples, SensorLog
from .epochs import output_due
from .order import BARO, GPS, IMU, MAG, merged_order
from .profile import PROFILE_SAMPLES, apply_profile, log_facts
from .solution import OutputRow, Solution

ProgressFn = Callable[[float], None]

#: how long the live path waits for a heading after the first fix before it starts
#: with the fallback (replay waits as long as the log needs) [s]
ONLINE_MAX_WAIT_S = 60.0

# a queued measurement: (available at, valid at, kind, sequence, z, r, dim)
_Pending = tuple[int, int, int, int, np.ndarray, np.ndarray, int]


@dataclass
class NavigatorSnapshot:
    """The state of a :class:`Navigator` at one point (see :meth:`Navigator.snapshot`)."""

    ekf: EngineSnapshot | None
    engine: StrapdownEKF | None
    aligner: Aligner
    init: InitialState | None
    reinit_flag: bool
    pending: list[_Pending]
    seq: int
    last_bin: int | None
    prev: tuple[int, np.ndarray, np.ndarray] | None
    n_imu: int
    n_late: int
    #: rows, innovations and re-initialisations written so far, counting those a
    #: consumer has already taken off the front of the lists (:meth:`Navigator.taken`)
    n_rows: int
    n_innov: int
    n_reinit: int
    recent: list[tuple[int, str, object]]
    #: the states of the Navigator's IMU-window builders (None: not made yet)
    windows: list[tuple] | None = None


class Navigator:
    """Streaming filter (see module docstring)."""

    def __init__(self, params: FilterParams | None = None, rate_hz: float = 50.0,
                 origin_llh: np.ndarray | None = None, use_mag: bool = True,
                 record_innovations: bool = True,
                 year: float | Callable[[], float | None] | None = None,
                 max_wait_s: float = ONLINE_MAX_WAIT_S,
                 autopilot_gps_delay_s: float | None = None, mag_calibrated: bool = False,
                 gps_down_bias: float | None = None, mag_lag_s: float | None = None,
                 is_fixed_wing: bool = False) -> None:
        self.base_params = copy.deepcopy(params or FilterParams()).validate()
        #: the vehicle is a fixed wing (profile.fixed_wing; live: its HEARTBEAT, when it
        #: arrives before the profile is measured)
        self.is_fixed_wing = is_fixed_wing
        self.autopilot_gps_delay_s = autopilot_gps_delay_s
        self.mag_calibrated = mag_calibrated
        self.gps_down_bias = gps_down_bias
        self.mag_lag_s = mag_lag_s
        # the data's profile (strapnav.pipeline.profile) is measured on the first IMU
        # samples; until then every sample is held, then all of them are replayed
        self._held: list[tuple[str, tuple]] | None = []
        self._profile_imu: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.params = self.base_params
        self.rate_hz = float(rate_hz)
        # year (or a callable giving it once the first fix arrives) for the magnetic
        # declination; None: unknown (strapnav.geomag.DEFAULT_YEAR), as in replay
        self.year = year
        self.max_wait_s = max_wait_s
        self.origin_llh = origin_llh
        self.aligner = Aligner(self.params, origin_llh, max_wait_s=max_wait_s, year=year)
        self.ekf: StrapdownEKF | None = None
        self.init: InitialState | None = None
        self.first_init: InitialState | None = None
        self.use_mag = use_mag and self.params.mag.use
        self._prev: tuple[int, np.ndarray, np.ndarray] | None = None
        self._pending: list[_Pending] = []
        #: the IMU-window builders of the sources switched on (zero rate, side force),
        #: made at the first sample after the profile; None until then
        self._windows: list[Windows] | None = None
        self._seq = 0
        self._last_bin: int | None = None
        self._reinit_flag = False
        # raw samples since the last IMU sample (a re-initialisation at that sample
        # starts from the ones stamped at it, as replay's does)
        self._recent: list[tuple[int, str, object]] = []
        self.record_innovations = record_innovations
        self.innovations: list[tuple[int, int, Innovation | None]] = []
        self.rows: list[OutputRow] = []
        self.reinit_s: list[float] = []
        #: how many rows, innovations and re-initialisations a consumer has taken off
        #: the front of those lists (:meth:`taken`); snapshots count from the start
        self.rows_taken = 0
        self.innov_taken = 0
        self.reinit_taken = 0
        self.n_imu = 0
        self.n_late = 0

    @property
    def aligned(self) -> bool:
        return self.ekf is not None

    def mark_restart(self) -> None:
        """The first row this navigator writes carries ``FLAG_RESET`` (a new boot segment)."""
        self._reinit_flag = True

    # ------------------------------------------------------------- snapshots
    def snapshot(self) -> NavigatorSnapshot:
        """Everything that a later :meth:`restore` needs to resume from here (rows and
        innovations are truncated back to their counts)."""
        return NavigatorSnapshot(
            self.ekf.snapshot() if self.ekf is not None else None, self.ekf, self.aligner, self.init,
            self._reinit_flag, list(self._pending), self._seq,
            self._last_bin, self._prev, self.n_imu, self.n_late, self.rows_taken + len(self.rows),
            self.innov_taken + len(self.innovations), self.reinit_taken + len(self.reinit_s),
            list(self._recent), [w.state() for w in self._windows] if self._windows is not None else None)

    def restore(self, s: NavigatorSnapshot) -> None:
        self.ekf, self.aligner, self.init, self._reinit_flag = s.engine, s.aligner, s.init, s.reinit_flag
        if s.ekf is not None:
            assert self.ekf is not None
            self.ekf.restore(s.ekf)
        self._pending = list(s.pending)
        self._seq, self._last_bin, self._prev = s.seq, s.last_bin, s.prev
        self.n_imu, self.n_late = s.n_imu, s.n_late
        del self.rows[s.n_rows - self.rows_taken:]
        del self.innovations[s.n_innov - self.innov_taken:]
        del self.reinit_s[s.n_reinit - self.reinit_taken:]
        self._recent = list(s.recent)
        if s.windows is None:
            self._windows = None
        else:
            assert self._windows is not None
            for w, state in zip(self._windows, s.windows, strict=True):
                w.set_state(state)

    def taken(self, n_rows: int, n_innov: int, n_reinit: int) -> None:
        """A consumer took that many rows, innovations and re-initialisations off the
        front of :attr:`rows`, :attr:`innovations` and :attr:`reinit_s` (the snapshots
        taken before stay valid: they count from the start)."""
        del self.rows[:n_rows]
        del self.innovations[:n_innov]
        del self.reinit_s[:n_reinit]
        self.rows_taken += n_rows
        self.innov_taken += n_innov
        self.reinit_taken += n_reinit

    # --------------------------------------------------------------- profile
    @property
    def profiled(self) -> bool:
        return self._held is None

    def _hold(self, method: str, args: tuple) -> bool:
        """Hold a sample while the profile is being measured; True if held."""
        if self._held is None:
            return False
        self._held.append((method, args))
        return True

    def finish_profile(self) -> OutputRow | None:
        """Measure the profile on the IMU samples seen so far (the first
        PROFILE_SAMPLES, or fewer at the end of the data) and replay the held samples."""
        if self._held is None:
            return None
        held, self._held = self._held, None
        imu = self._profile_imu
        t = np.array([s[0] for s in imu], dtype=np.int64)
        g = np.array([s[1] for s in imu], dtype=np.float64).reshape(-1, 3)
        a = np.array([s[2] for s in imu], dtype=np.float64).reshape(-1, 3)
        self.params = apply_profile(self.base_params, t, g, a, self.autopilot_gps_delay_s, self.mag_calibrated,
                                    self.gps_down_bias, self.mag_lag_s, self.is_fixed_wing)
        self.use_mag = self.use_mag and self.params.mag.use
        self.aligner = Aligner(self.params, self.origin_llh, max_wait_s=self.max_wait_s, year=self.year)
        out = None
        for method, args in held:
            r = getattr(self, method)(*args)
            if r is not None:
                out = r
        return out

    # --------------------------------------------------------------- inputs
    def push_imu(self, t_us: int, gyro: np.ndarray, accel: np.ndarray, averaged: bool = False) -> OutputRow | None:
        t_us = int(t_us)
        gyro = np.asarray(gyro, dtype=np.float64)
        accel = np.asarray(accel, dtype=np.float64)
        last = self._profile_imu[-1][0] if self._held is not None and self._profile_imu else \
            (self._prev[0] if self._prev is not None else None)
        if last is not None and t_us <= last:
            return None  # duplicate or out of order: IMU must be monotonic
        if self._held is not None:
            self._hold("push_imu", (t_us, gyro, accel, averaged))
            self._profile_imu.append((t_us, gyro, accel))
            if len(self._profile_imu) >= PROFILE_SAMPLES:
                return self.finish_profile()
            return None
        dt, gm, am = imu_increment_one(self._prev, t_us, gyro, accel, averaged)
        self._prev = (t_us, gyro, accel)
        self.n_imu += 1
        # the IMU windows on the log's grid (replay: aiding.zaru.events, aiding.side.events);
        # a window closed before the filter runs is dropped, as replay drops events up to
        # its start
        if self._windows is None:
            ip = self.params.imu
            self._windows = ([zaru_source.Windows(ip.zaru_window_s)] if ip.zaru_active else []) + \
                ([side_source.Windows(ip.side_force_window_s)] if ip.side_force_active else [])
        for win in self._windows:
            ev = win.push(t_us, gyro, accel)
            if ev is not None and self.ekf is not None:
                self._queue(ev)
        recent, self._recent = self._recent, []
        if self.ekf is None:
            return self._align_imu(t_us, dt, gm, am, gyro, accel)
        ekf = self.ekf
        if gap_too_long(dt, ekf.p):
            # as replay: no prediction across it; a fresh alignment from this sample
            return self._restart(t_us, recent, dt, gm, am, gyro, accel)
        if self.params.imu.sparse:  # the level prior of this sample, fused at this step
            self._queue(level_source.events(np.array([t_us], np.int64), accel.reshape(1, 3), self.params))
        ekf.predict((dt, gm, am), t_us)
        n_innov = len(self.innovations)
        if self._pending:
            # EVENT_ORDER (availability, validity, source), then arrival sequence
            due = sorted((e for e in self._pending if e[0] <= t_us), key=lambda e: e[:4])
            if due:
                self._pending = [e for e in self._pending if e[0] > t_us]
                for _, t_valid, kind, _, z, r, dim in due:
                    z = mag_source.at_step(kind, z, gyro, self.params.mag.delay_s)  # the compass lag
                    rec = ekf.process_event(kind, t_valid, z, r, dim)
                    if self.record_innovations:
                        self.innovations.append((kind, t_valid, rec))
        due_out, b = output_due(t_us, self._last_bin, self.rate_hz)
        div = ekf.epoch_diverged()
        if not div:
            if not due_out:
                return None
            div, flags, sd = ekf.output()
        if div:
            # as replay: this row is not written, its step's innovations are dropped,
            # and a fresh alignment starts at this sample in the same NED frame
            del self.innovations[n_innov:]
            return self._restart(t_us, recent, dt, gm, am, gyro, accel)
        self._last_bin = b
        if self._reinit_flag:
            flags |= FLAG_RESET
            self._reinit_flag = False
        row = OutputRow(t_us, ekf.x.copy(), sd, flags, np.array(ekf.gsf_yaw()))
        self.rows.append(row)
        return row

    def _restart(self, t_us: int, recent: list[tuple[int, str, object]], dt: float, gm: np.ndarray,
                 am: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> OutputRow | None:
        """Re-initialise at IMU sample ``t_us``: a fresh alignment from the samples stamped
        at it on (replay's ``_log_from``), in the same NED frame."""
        self.reinit_s.append(t_us * 1e-6)
        self._realign()
        for t, kind, payload in recent:
            if t >= t_us:
                self._align_sample(t, kind, payload)
        return self._align_imu(t_us, dt, gm, am, gyro, accel)

    def _realign(self) -> None:
        assert self.first_init is not None
        self.aligner = Aligner(self.params, self.first_init.origin.llh, max_wait_s=self.max_wait_s, year=self.year)
        self.ekf = None
        self.init = None
        self._pending = []
        self._last_bin = None
        self._reinit_flag = True

    def _align_imu(self, t_us: int, dt: float, gm: np.ndarray, am: np.ndarray, gyro: np.ndarray,
                   accel: np.ndarray) -> OutputRow | None:
        res = self.aligner.add_imu(t_us, dt, gm, am, gyro, accel)
        if res is None:
            return None
        self.init = res
        self.first_init = self.first_init or res
        self.ekf = StrapdownEKF(self.params, res.origin.ref_e, res.origin.c_ref, res.x0, res.P0, res.aux0, t_us,
                                res.gsf0)
        div, flags, sd = self.ekf.output()
        self._last_bin = output_due(t_us, None, self.rate_hz)[1]
        if self._reinit_flag:
            flags |= FLAG_RESET
            self._reinit_flag = False
        row = OutputRow(t_us, self.ekf.x.copy(), sd, flags, np.array(self.ekf.gsf_yaw()))
        self.rows.append(row)
        return row

    def _align_sample(self, t_us: int, kind: str, payload: object) -> None:
        if kind == "GPS":
            gps = payload
            assert isinstance(gps, GpsSamples)
            good = gps.good(self.params.gps.min_fix)
            sh, sv, ss = gps_source.sigmas(gps, self.params)
            ss = gps_source.horizontal_velocity_sigma(gps, ss)  # the aligner's GSF fuses north/east
            vel, vdim = gps_source.velocity(gps, self.params.gps.vel_down_bias)
            llh = gps.llh
            for i in np.nonzero(good)[0]:
                self.aligner.add_gps(int(gps.t_us[i]), llh[i], vel[i], int(vdim[i]), float(sh[i]), float(sv[i]),
                                     float(ss[i]))
        elif kind == "MAG":
            self.aligner.add_mag(t_us, payload)  # type: ignore[arg-type]

    def _queue(self, ev: Events) -> None:
        cutoff = self.ekf.t_us if self.ekf is not None else None
        assert ev.t_arr is not None
        for i in range(len(ev)):
            t_arr = int(ev.t_arr[i])
            if cutoff is not None and t_arr <= cutoff:
                if self.init is not None and t_arr <= self.init.t_us:
                    continue  # belongs to the alignment (replay: events after it only)
                # arrived after the IMU sample it belongs with: fused at the next one
                self.n_late += 1
            self._seq += 1
            self._pending.append((t_arr, int(ev.t_us[i]), int(ev.kind[i]), self._seq, ev.z[i].copy(),
                                  ev.r[i].copy(), int(ev.dim[i])))

    def push_gps(self, gps: GpsSamples) -> None:
        """One or more fixes (a :class:`GpsSamples` container)."""
        if self._hold("push_gps", (gps,)):
            return
        if len(gps):
            self._recent.append((int(gps.t_us[0]), "GPS", gps))
        if self.ekf is None:
            self._align_sample(int(gps.t_us[0]) if len(gps) else 0, "GPS", gps)
            return
        self._queue(gps_source.events(gps, self.init.origin, self.params))  # type: ignore[union-attr]

    def push_mag(self, t_us: int, field_b: np.ndarray) -> None:
        if not self.use_mag or self._hold("push_mag", (t_us, field_b)):
            return
        mp = self.params.mag
        field_b = mag_source.remove_soft_iron(np.asarray(field_b, dtype=np.float64), mp.soft_iron_half_diff,
                                              mp.soft_iron_xy)
        self._recent.append((int(t_us), "MAG", field_b))
        if self.ekf is None:
            self.aligner.add_mag(int(t_us), field_b)
            return
        self._queue(mag_source.events_at(int(t_us), field_b))

    def push_baro(self, t_us: int, alt_m: float) -> None:
        if self._hold("push_baro", (t_us, alt_m)):
            return
        if not self.params.baro.use or self.ekf is None:
            return
        self._queue(baro_source.events_at(int(t_us), float(alt_m)))

    # -------------------------------------------------------------- outputs
    def solution(self, meta: dict | None = None) -> Solution:
        self.finish_profile()
        if self.first_init is None:
            raise NoUsableData("the filter never initialised (no good GPS fix with IMU data around it)")
        n = len(self.rows)
        from ..ekf.state import N_ERROR, N_NOMINAL

        t = np.array([r.t_us for r in self.rows], dtype=np.int64)
        x = np.array([r.x for r in self.rows]).reshape(n, N_NOMINAL)
        sd = np.array([r.sd for r in self.rows]).reshape(n, N_ERROR)
        fl = np.array([r.flags for r in self.rows], dtype=np.int64)
        il = InnovationLog.from_records([k for k, _, _ in self.innovations],
                                        [r for _, _, r in self.innovations],
                                        [t for _, t, _ in self.innovations])
        m = {"reinit_s": list(self.reinit_s), "gps_vel_down_bias": self.params.gps.vel_down_bias}
        m.update(meta or {})
        gsf = np.array([r.gsf for r in self.rows]).reshape(n, 2)
        return Solution(t, x, sd, fl, self.first_init.origin.llh, il, self.first_init, meta=m, gsf=gsf)


def feed(nav: Navigator, log: SensorLog, after_imu: Callable[[int], None] | None = None,
         progress: ProgressFn | None = None) -> None:
    """Push every sample of ``log`` into ``nav`` in the pipeline's merged order
    (:func:`strapnav.pipeline.order.merged_order`); ``after_imu(t_us)`` runs after each
    IMU sample, ``progress(fraction)`` every 20,000 samples."""
    sid, ix = merged_order(log)
    averaged = averaged_mask(log.imu)
    gps = log.gps
    n_total = len(sid)
    for j, (s, i) in enumerate(zip(sid.tolist(), ix.tolist(), strict=True)):
        if s == IMU:
            t = int(log.imu.t_us[i])
            nav.push_imu(t, log.imu.gyro[i], log.imu.accel[i], bool(averaged[i]))
            if after_imu is not None:
                after_imu(t)
        elif s == GPS:
            nav.push_gps(gps.select(slice(i, i + 1)))
        elif s == MAG:
            assert log.mag is not None
            nav.push_mag(int(log.mag.t_us[i]), log.mag.field_b[i])
        elif s == BARO:
            assert log.baro is not None
            nav.push_baro(int(log.baro.t_us[i]), float(log.baro.alt_m[i]))
        if progress and j % 20000 == 0:
            progress(j / n_total)


def replay_stream(log: SensorLog, params: FilterParams, rate_hz: float,
                  origin_llh: np.ndarray | None, progress: ProgressFn | None) -> Solution:
    """A whole log through a :class:`Navigator` (``replay(..., engine="filterpy")``); the
    navigator measures the data's profile itself, as on a live link."""
    from ..geomag import log_year

    nav = Navigator(params, rate_hz, origin_llh, use_mag=params.mag.use and log.mag is not None,
                    year=log_year(log), max_wait_s=float("inf"), **log_facts(log, params))
    feed(nav, log, progress=progress)
    gps = log.gps
    if nav.first_init is None:
        good = gps.good(params.gps.min_fix)
        if not good.any():
            raise NoUsableData(f"{log.meta.get('path', 'log')}: no usable GPS fix (fix type >= {params.gps.min_fix}) in the log")
    return nav.solution(meta={"engine": "filterpy"})
