"""Running the filter: streaming (:class:`Navigator`) and offline (:func:`replay`).

Both go through the same :class:`~strapnav.ekf.align.Aligner`, the same measurement
conversion (:mod:`strapnav.ekf.schedule`) and the same model/update functions. Offline
replay runs the compiled kernel by default (``engine="kernel"``); ``engine="filterpy"``
feeds the log through a :class:`Navigator` built on the filterpy engine, which is also
what the live link uses.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np

from ..errors import NoUsableData
from ..params import FilterParams
from ..sensors import GpsSamples, SensorLog
from .align import Aligner, InitialState
from .engine import StrapdownEKF
from .innovation import Innovation, InnovationLog
from .kernel import decimation_mask, output_flags, run_kernel
from .packing import FLAG_MAG_USED, FLAG_RESET, K_MAG, pack
from .schedule import (
    Events,
    averaged_mask,
    baro_events,
    gps_events,
    gps_sigmas,
    gps_velocity,
    imu_increment_one,
    imu_increments,
    level_events,
    mag_events,
    output_due,
    output_mask,
)
from .state import N_STATES

ProgressFn = Callable[[float], None]

#: below this IMU rate the between-sample motion terms are raised from the data
LOW_RATE_HZ = 20.0


@dataclass
class Solution:
    """The filter's output rows plus everything needed to interpret them."""

    t_us: np.ndarray  # (n,) int64 boot clock
    x: np.ndarray  # (n, N_STATES) nominal state, layout in ekf/state.py (lat/lon in rad)
    sd: np.ndarray  # (n, N_STATES) 1-sigma of the error state (NED metres for position)
    flags: np.ndarray  # (n,) int64 bit flags (strapnav.ekf.packing.FLAG_*)
    origin_llh: np.ndarray  # (3,)
    innovations: InnovationLog
    init: InitialState
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t_us.shape[0])

    @property
    def ned(self) -> np.ndarray:
        from ..earth import geodetic_to_ned

        return geodetic_to_ned(self.x[:, :3], self.origin_llh)

    def to_pandas(self, utc: bool = True):  # noqa: ANN201 - pandas.DataFrame (strapnav.api)
        from ..api import solution_frame
        return solution_frame(self, utc=utc)

    def comparison(self, log: SensorLog | None = None):  # noqa: ANN201 - strapnav - onboard
        from ..api import comparison_frame
        return comparison_frame(self, log)


def _merged_order(log: SensorLog) -> tuple[np.ndarray, np.ndarray]:
    """(stream id, index) of every sample in time order; ties: GPS, mag, baro, then IMU."""
    ids, idx, ts = [], [], []
    streams = [(0, log.gps), (1, log.mag), (2, log.baro), (3, log.imu)]
    for sid, s in streams:
        if s is None or len(s) == 0:
            continue
        ids.append(np.full(len(s), sid, dtype=np.int8))
        idx.append(np.arange(len(s), dtype=np.int64))
        ts.append(s.t_us)
    sid = np.concatenate(ids)
    ix = np.concatenate(idx)
    t = np.concatenate(ts)
    order = np.lexsort((sid, t))
    return sid[order], ix[order]


def log_specific(params: FilterParams, log: SensorLog) -> FilterParams:
    """A copy of ``params`` with what the log itself says applied: the GPS delay the
    autopilot was configured with (``gps.delay_auto``)."""
    params = copy.deepcopy(params).validate()
    d = log.meta.get("autopilot_gps_delay_s")
    if params.gps.delay_auto and isinstance(d, float) and 0.0 <= d <= 1.0:
        params.gps.delay_s = d
    imu = log.imu
    if len(imu) > 10 and imu.rate_hz < LOW_RATE_HZ:
        # sparse IMU: what the vehicle did between samples is unknown; the motion terms
        # must cover how much specific force and body rate change from one sample to
        # the next, measured from the log itself (robust 1-sigma of the differences)
        da = np.diff(imu.accel, axis=0)
        dg = np.diff(imu.gyro, axis=0)
        sa = float(1.4826 * np.median(np.abs(da - np.median(da, axis=0))))
        sg = float(1.4826 * np.median(np.abs(dg - np.median(dg, axis=0))))
        params.imu.accel_motion = max(params.imu.accel_motion, sa)
        params.imu.gyro_motion = max(params.imu.gyro_motion, sg)
    if len(imu) > 10 and imu.rate_hz < params.imu.min_strapdown_rate_hz:
        params.imu.sparse = True
        # velocity between fixes: a random walk that covers manoeuvring (~3 m/s^2)
        params.imu.accel_motion = max(params.imu.accel_motion, 3.0 / np.sqrt(1.0 / imu.rate_hz))
    return params


def align_log(log: SensorLog, params: FilterParams, origin_llh: np.ndarray | None = None,
              increments: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> tuple[InitialState, int]:
    """Run the aligner over the log in time order; returns the initial state and the IMU
    index at which it holds. With ``mag.declination_auto`` it sets
    ``params.mag.declination`` from the World Magnetic Model."""
    from ..geomag import log_year

    gps = log.gps
    good = gps.good(params.gps.min_fix)
    if not good.any():
        raise NoUsableData(f"{log.meta.get('path', 'log')}: no usable GPS fix (fix type >= {params.gps.min_fix}) in the log")
    sh, sv, _ = gps_sigmas(gps, params)
    vel, vdim = gps_velocity(gps)
    llh = gps.llh
    dt, gm, am = increments if increments is not None else imu_increments(log.imu)
    use_mag = params.mag.use and log.mag is not None and len(log.mag) > 0
    sid, ix = _merged_order(log)
    # skip ahead to a little before the first good fix (levelling needs a window)
    t_first = int(gps.t_us[np.argmax(good)])
    start_us = t_first - int(2e6 * params.init.level_window_s) - 1
    # Offline, wait as long as it takes for a heading (a vehicle may sit on the ground
    # for minutes); only if the whole log never gives one, start right after levelling
    # with the fallback heading, rather than not at all.
    for max_wait in (float("inf"), 0.0):
        al = Aligner(params, origin_llh, max_wait_s=max_wait, year=log_year(log))
        for s, i in zip(sid.tolist(), ix.tolist(), strict=True):
            if s == 3:
                t = int(log.imu.t_us[i])
                if t < start_us:
                    continue
                res = al.add_imu(t, float(dt[i]), gm[i], am[i], log.imu.gyro[i], log.imu.accel[i])
                if res is not None:
                    return res, i
            elif s == 0:
                if good[i]:
                    al.add_gps(int(gps.t_us[i]), llh[i], vel[i], int(vdim[i]), float(sh[i]), float(sv[i]))
            elif s == 1 and use_mag:
                assert log.mag is not None
                al.add_mag(int(log.mag.t_us[i]), log.mag.field_b[i])
    raise NoUsableData(
        f"{log.meta.get('path', 'log')}: the filter could not be initialised "
        "(not enough IMU data around the GPS fixes)"
    )


def build_events(log: SensorLog, params: FilterParams, init: InitialState) -> Events:
    parts = [gps_events(log.gps, init.origin, params)]
    if params.mag.use:
        parts.append(mag_events(log.mag))
    if params.baro.use:
        parts.append(baro_events(log.baro))
    if params.imu.sparse:
        parts.append(level_events(log.imu))
    ev = Events.concat(parts)
    return ev.select(ev.t_arr > init.t_us).sorted()


def replay(
    log: SensorLog,
    params: FilterParams | None = None,
    rate_hz: float = 50.0,
    engine: str = "kernel",
    origin_llh: np.ndarray | None = None,
    progress: ProgressFn | None = None,
    smooth: bool = False,
    max_smoother_bytes: int = 6 * 2**30,
) -> Solution:
    """Run the filter over a whole log; returns the :class:`Solution`.

    With ``smooth`` the rows are the Rauch-Tung-Striebel smoothed estimates
    (:mod:`strapnav.ekf.smoother`; compiled kernel only); the innovations stay those of
    the forward pass.
    """
    params = log_specific(params or FilterParams(), log)
    if len(log.imu) < 2:
        raise NoUsableData(f"{log.meta.get('path', 'log')}: fewer than 2 IMU samples")
    if engine == "filterpy":
        if smooth:
            raise ValueError("smoothing runs on the compiled kernel only")
        return _replay_stream(log, params, rate_hz, origin_llh, progress)
    if engine != "kernel":
        raise ValueError(f"unknown engine {engine!r}")
    dt_all, gm_all, am_all = imu_increments(log.imu)
    if progress:
        progress(0.0)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, InnovationLog]] = []
    reinits: list[float] = []
    first_init: InitialState | None = None
    seg_log = log
    k_base = 0  # index of seg_log.imu[0] in log.imu
    while True:
        init, k0 = align_log(seg_log, params, origin_llh if first_init is None else first_init.origin.llh,
                             increments=(dt_all[k_base:], gm_all[k_base:], am_all[k_base:]))
        first_init = first_init or init
        p = pack(params)  # after alignment: it sets the declination
        k0 += k_base
        t = log.imu.t_us[k0:]
        dt, gm, am = dt_all[k0:].copy(), gm_all[k0:], am_all[k0:]
        dt[0] = 0.0
        ev = build_events(log, params, init)
        ev = ev.select(ev.t_arr <= t[-1])
        ev_k = np.searchsorted(t, ev.t_arr, side="left").astype(np.int64)
        # drop the magnetometer/baro samples the filter's rate limits would skip anyway
        # (same rule as update.event_due, on the same step times), so the kernel does not
        # iterate over them
        keep = decimation_mask(t[ev_k], ev.kind, p)
        ev, ev_k = ev.select(keep), ev_k[keep]
        mask = output_mask(t, rate_hz)
        n_out = int(mask.sum())
        x_out = np.zeros((n_out, N_STATES))
        sd_out = np.zeros((n_out, N_STATES))
        flags = np.zeros(n_out, dtype=np.int64)
        t_out = np.zeros(n_out, dtype=np.int64)
        il = InnovationLog.empty(len(ev))
        il.t_us[:] = ev.t_us
        il.kind[:] = ev.kind
        rec = _smoother_buffers(n_out + int(np.unique(ev_k).size) if smooth else 0,
                                log, max_smoother_bytes, rate_hz)
        n, k_stop, n_rec = run_kernel(
            t, dt, np.ascontiguousarray(gm), np.ascontiguousarray(am), ev_k, ev.kind, ev.t_us,
            np.ascontiguousarray(ev.z), np.ascontiguousarray(ev.r), ev.dim, mask,
            init.x0, init.P0, init.aux0, p, init.origin.ref_e, init.origin.c_ref,
            x_out, sd_out, flags, t_out,
            il.used, il.accepted, il.nis, il.dof, il.z, il.z_pred, il.H, il.R, il.S,
            smooth, *rec,
        )
        if smooth and n_rec:
            from .smoother import rts_backward

            row, xpr, Ppr, xpo, Ppo, phi = rec
            xs, sds = rts_backward(xpr, Ppr, xpo, Ppo, phi, n_rec)
            sel = row[:n_rec] >= 0
            x_out[row[:n_rec][sel]] = xs[sel]
            sd_out[row[:n_rec][sel]] = sds[sel]
        if parts:
            flags[:1] |= FLAG_RESET
        keep = ev_k < k_stop
        parts.append((t_out[:n], x_out[:n], sd_out[:n], flags[:n], _select_innovations(il, keep)))
        if progress:
            progress((k0 + k_stop) / len(log.imu))
        if k_stop >= t.shape[0]:
            break
        # diverged: start again from a fresh alignment at that point
        t_stop = int(t[k_stop])
        reinits.append(t_stop * 1e-6)
        k_base = k0 + k_stop
        seg_log = _log_from(log, t_stop)
        try:
            align_log(seg_log, params, first_init.origin.llh)
        except NoUsableData:
            break
    assert first_init is not None
    il_all = _concat_innovations([q[4] for q in parts])
    sol = Solution(np.concatenate([q[0] for q in parts]), np.concatenate([q[1] for q in parts]),
                   np.concatenate([q[2] for q in parts]), np.concatenate([q[3] for q in parts]),
                   first_init.origin.llh, il_all, first_init,
                   meta={"engine": "kernel", "reinit_s": reinits, "smoothed": smooth})
    if progress:
        progress(1.0)
    return sol


def _smoother_buffers(n_rec: int, log: SensorLog, limit: int, rate_hz: float) -> tuple[np.ndarray, ...]:
    """Arrays the kernel records smoother epochs in (empty when not smoothing)."""
    from .smoother import smoother_bytes

    need = smoother_bytes(n_rec)
    if need > limit:
        raise NoUsableData(
            f"{log.meta.get('path', 'log')}: smoothing this log at --rate {rate_hz:g} needs "
            f"{need / 2**30:.1f} GiB for the forward pass; use a lower --rate"
        )
    return (np.full(n_rec, -1, dtype=np.int64), np.zeros((n_rec, N_STATES)),
            np.zeros((n_rec, N_STATES, N_STATES)), np.zeros((n_rec, N_STATES)),
            np.zeros((n_rec, N_STATES, N_STATES)), np.zeros((n_rec, N_STATES, N_STATES)))


def _log_from(log: SensorLog, t0_us: int) -> SensorLog:
    """The part of a log from ``t0_us`` on (for re-initialisation)."""
    def cut(s):  # noqa: ANN001, ANN202
        return None if s is None else s.between(t0_us, np.iinfo(np.int64).max)

    return SensorLog(imu=cut(log.imu), gps=cut(log.gps), mag=cut(log.mag), baro=cut(log.baro),
                     reference=log.reference, meta=log.meta)


def _select_innovations(il: InnovationLog, keep: np.ndarray) -> InnovationLog:
    return InnovationLog(*(getattr(il, f.name)[keep] for f in fields(InnovationLog)))


def _concat_innovations(parts: list[InnovationLog]) -> InnovationLog:
    return InnovationLog(*(np.concatenate([getattr(q, f.name) for q in parts]) for f in fields(InnovationLog)))


# ---------------------------------------------------------------------- streaming
@dataclass
class OutputRow:
    t_us: int
    x: np.ndarray
    sd: np.ndarray
    flags: int


class Navigator:
    """Streaming filter: push samples in (roughly) time order, get output rows.

    Measurements wait until an IMU sample at or after their time of validity has been
    processed, exactly as in the offline schedule, so a log streamed through a
    Navigator gives the same rows as :func:`replay`.
    """

    def __init__(self, params: FilterParams | None = None, rate_hz: float = 50.0,
                 origin_llh: np.ndarray | None = None, use_mag: bool = True,
                 record_innovations: bool = True,
                 year: float | Callable[[], float | None] | None = None) -> None:
        self.params = copy.deepcopy(params or FilterParams()).validate()
        self.rate_hz = float(rate_hz)
        # year (or a callable giving it once the first fix arrives) for the magnetic
        # declination; None: unknown (strapnav.geomag.DEFAULT_YEAR), as in replay
        self.aligner = Aligner(self.params, origin_llh, year=year)
        self.ekf: StrapdownEKF | None = None
        self.init: InitialState | None = None
        self.use_mag = use_mag and self.params.mag.use
        self._prev: tuple[int, np.ndarray, np.ndarray] | None = None
        # (available at, valid at, kind, sequence, z, r, dim)
        self._pending: list[tuple[int, int, int, int, np.ndarray, np.ndarray, int]] = []
        self._seq = 0
        self._last_bin: int | None = None
        self._pending_flags = 0
        self.record_innovations = record_innovations
        self.innovations: list[tuple[int, int, Innovation | None]] = []
        self.rows: list[OutputRow] = []
        self.n_imu = 0
        self.n_late = 0

    @property
    def aligned(self) -> bool:
        return self.ekf is not None

    # --------------------------------------------------------------- inputs
    def push_imu(self, t_us: int, gyro: np.ndarray, accel: np.ndarray, averaged: bool = False) -> OutputRow | None:
        t_us = int(t_us)
        if self._prev is not None and t_us <= self._prev[0]:
            return None  # duplicate or out of order: IMU must be monotonic
        gyro = np.asarray(gyro, dtype=np.float64)
        accel = np.asarray(accel, dtype=np.float64)
        dt, gm, am = imu_increment_one(self._prev, t_us, gyro, accel, averaged)
        self._prev = (t_us, gyro, accel)
        self.n_imu += 1
        if self.ekf is None:
            res = self.aligner.add_imu(t_us, dt, gm, am, gyro, accel)
            if res is None:
                return None
            self.init = res
            self.ekf = StrapdownEKF(self.params, res.origin.ref_e, res.origin.c_ref, res.x0, res.P0, res.aux0, t_us)
        else:
            self.ekf.predict((dt, gm, am), t_us)
        ekf = self.ekf
        if self._pending:
            due = sorted((e for e in self._pending if e[0] <= t_us), key=lambda e: (e[1], e[2], e[3]))
            if due:
                self._pending = [e for e in self._pending if e[0] > t_us]
                for _, t_valid, kind, _, z, r, dim in due:
                    rec, reset = ekf.process_event(kind, t_valid, z, r, dim)
                    if self.record_innovations:
                        self.innovations.append((kind, t_valid, rec))
                    if reset:
                        self._pending_flags |= FLAG_RESET
                    if rec is not None and rec.accepted and kind == K_MAG:
                        self._pending_flags |= FLAG_MAG_USED
        due_out, b = output_due(t_us, self._last_bin, self.rate_hz)
        if not due_out:
            return None
        self._last_bin = b
        ekf.flush()
        row = OutputRow(t_us, ekf.x.copy(), np.sqrt(np.maximum(np.diag(ekf.P), 0.0)),
                        int(output_flags(ekf.x, ekf.aux, t_us * 1e-6)) | self._pending_flags)
        self._pending_flags = 0
        self.rows.append(row)
        return row

    def _queue(self, ev: Events) -> None:
        cutoff = self.ekf.t_us if self.ekf is not None else None
        assert ev.t_arr is not None
        for i in range(len(ev)):
            t_arr = int(ev.t_arr[i])
            if cutoff is not None and t_arr <= cutoff:
                # arrived after the IMU sample it belongs with: fused at the next one
                self.n_late += 1
                if self.init is not None and t_arr <= self.init.t_us:
                    continue
            self._seq += 1
            self._pending.append((t_arr, int(ev.t_us[i]), int(ev.kind[i]), self._seq, ev.z[i].copy(),
                                  ev.r[i].copy(), int(ev.dim[i])))

    def push_gps(self, gps: GpsSamples) -> None:
        """One or more fixes (a :class:`GpsSamples` container)."""
        if self.ekf is None:
            good = gps.good(self.params.gps.min_fix)
            sh, sv, _ = gps_sigmas(gps, self.params)
            vel, vdim = gps_velocity(gps)
            llh = gps.llh
            for i in np.nonzero(good)[0]:
                self.aligner.add_gps(int(gps.t_us[i]), llh[i], vel[i], int(vdim[i]), float(sh[i]), float(sv[i]))
            return
        self._queue(gps_events(gps, self.init.origin, self.params))  # type: ignore[union-attr]

    def push_mag(self, t_us: int, field_b: np.ndarray) -> None:
        if not self.use_mag:
            return
        if self.ekf is None:
            self.aligner.add_mag(t_us, field_b)
            return
        self._queue(Events(np.array([K_MAG]), np.array([int(t_us)], np.int64),
                           np.asarray(field_b, dtype=np.float64).reshape(1, 3), np.zeros((1, 3)), np.ones(1, np.int64)))

    def push_baro(self, t_us: int, alt_m: float) -> None:
        if not self.params.baro.use or self.ekf is None or not np.isfinite(alt_m):
            return
        z = np.zeros((1, 3))
        z[0, 0] = alt_m
        self._queue(Events(np.array([3]), np.array([int(t_us)], np.int64), z, np.zeros((1, 3)), np.ones(1, np.int64)))

    # -------------------------------------------------------------- outputs
    def solution(self, meta: dict | None = None) -> Solution:
        if self.init is None:
            raise NoUsableData("the filter never initialised (no good GPS fix with IMU data around it)")
        n = len(self.rows)
        t = np.array([r.t_us for r in self.rows], dtype=np.int64)
        x = np.array([r.x for r in self.rows]).reshape(n, N_STATES)
        sd = np.array([r.sd for r in self.rows]).reshape(n, N_STATES)
        fl = np.array([r.flags for r in self.rows], dtype=np.int64)
        il = InnovationLog.from_records([k for k, _, _ in self.innovations],
                                        [r for _, _, r in self.innovations],
                                        [t for _, t, _ in self.innovations])
        return Solution(t, x, sd, fl, self.init.origin.llh, il, self.init, meta=dict(meta or {}))


def _replay_stream(log: SensorLog, params: FilterParams, rate_hz: float,
                   origin_llh: np.ndarray | None, progress: ProgressFn | None) -> Solution:
    from ..geomag import log_year

    nav = Navigator(params, rate_hz, origin_llh, use_mag=params.mag.use and log.mag is not None,
                    year=log_year(log))
    sid, ix = _merged_order(log)
    averaged = averaged_mask(log.imu)
    gps = log.gps
    n_total = len(sid)
    for j, (s, i) in enumerate(zip(sid.tolist(), ix.tolist(), strict=True)):
        if s == 3:
            nav.push_imu(int(log.imu.t_us[i]), log.imu.gyro[i], log.imu.accel[i], bool(averaged[i]))
        elif s == 0:
            nav.push_gps(gps.select(slice(i, i + 1)))
        elif s == 1:
            assert log.mag is not None
            nav.push_mag(int(log.mag.t_us[i]), log.mag.field_b[i])
        else:
            assert log.baro is not None
            nav.push_baro(int(log.baro.t_us[i]), float(log.baro.alt_m[i]))
        if progress and j % 20000 == 0:
            progress(j / n_total)
    if nav.init is None:
        good = gps.good(params.gps.min_fix)
        if not good.any():
            raise NoUsableData(f"{log.meta.get('path', 'log')}: no usable GPS fix (fix type >= {params.gps.min_fix}) in the log")
    return nav.solution(meta={"engine": "filterpy"})
