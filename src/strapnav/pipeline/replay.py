"""Offline replay: a whole log through the compiled kernel, with the pipeline's
alignment, re-initialisation and smoothing policies.

* **Alignment** (:func:`align_log`): the samples in :mod:`.order` through the
  :class:`~strapnav.ekf.align.Aligner`. Offline it waits as long as the log needs for a
  heading; only if the whole log never gives one does it start right after levelling
  with the fallback heading.
* **Re-initialisation**: when the filter diverges (:func:`strapnav.ekf.step.diverged`)
  the run starts again from a fresh alignment at that point, in the same NED frame;
  the first row after it carries ``FLAG_RESET``.
* **Smoothing**: the kernel records the smoother epochs, the backward pass runs per
  segment (:mod:`strapnav.ekf.smoother`).

``engine="filterpy"`` sends the same log through the streaming
:class:`~strapnav.pipeline.stream.Navigator` instead (the live path).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import fields, replace

import numpy as np

from ..ekf import aiding
from ..ekf.aiding import gps as gps_source
from ..ekf.aiding import mag as mag_source
from ..ekf.align import Aligner, InitialState
from ..ekf.events import Events, imu_increments
from ..ekf.innovation import InnovationLog
from ..ekf.kernel import due_mask, new_memory, run_kernel
from ..ekf.packing import pack
from ..ekf.state import FLAG_RESET, N_ERROR, N_NOMINAL
from ..errors import NoUsableData
from ..params import FilterParams
from ..sensors import SensorLog
from .epochs import output_mask
from .order import GPS, IMU, MAG, merged_samples
from .profile import log_specific
from .solution import Solution

ProgressFn = Callable[[float], None]
#: merged samples handed to the aligner per batch (converted to Python ints together)
ALIGN_CHUNK = 4096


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
    sh, sv, ss = gps_source.sigmas(gps, params)
    ss = gps_source.horizontal_velocity_sigma(gps, ss)  # the aligner's GSF fuses north/east
    vel, vdim = gps_source.velocity(gps, params.gps.vel_down_bias)
    llh = gps.llh
    dt, gm, am = increments if increments is not None else imu_increments(log.imu)
    use_mag = params.mag.use and log.mag is not None and len(log.mag) > 0
    sid, ix, t_merged = merged_samples(log)
    # skip ahead to a little before the first good fix (levelling needs a window; the
    # aligner keeps only the last window of IMU samples, so this changes nothing)
    t_first = int(gps.t_us[np.argmax(good)])
    start_us = t_first - int(2e6 * params.init.level_window_s) - 1
    # Offline, wait as long as it takes for a heading (a vehicle may sit on the ground
    # for minutes); only if the whole log never gives one, start right after levelling
    # with the fallback heading, rather than not at all.
    # What the aligner takes, picked out ahead of the (Python) loop: IMU samples from
    # start_us on, good fixes and (if used) every magnetometer sample. The loop usually
    # ends soon after start_us, so it walks these in batches rather than turning the
    # whole log's order into Python ints.
    take = ((sid == IMU) & (t_merged >= start_us)) | ((sid == MAG) & use_mag)
    is_gps = sid == GPS
    take[is_gps] = good[ix[is_gps]]
    rows = np.flatnonzero(take)
    for max_wait in (float("inf"), 0.0):
        al = Aligner(params, origin_llh, max_wait_s=max_wait, year=log_year(log))
        for c0 in range(0, len(rows), ALIGN_CHUNK):
            batch = rows[c0:c0 + ALIGN_CHUNK]
            for s, i in zip(sid[batch].tolist(), ix[batch].tolist(), strict=True):
                if s == IMU:
                    res = al.add_imu(int(log.imu.t_us[i]), float(dt[i]), gm[i], am[i], log.imu.gyro[i],
                                     log.imu.accel[i])
                    if res is not None:
                        return res, i
                elif s == GPS:
                    al.add_gps(int(gps.t_us[i]), llh[i], vel[i], int(vdim[i]), float(sh[i]), float(sv[i]),
                               float(ss[i]))
                else:
                    assert log.mag is not None
                    al.add_mag(int(log.mag.t_us[i]), log.mag.field_b[i])
    raise NoUsableData(
        f"{log.meta.get('path', 'log')}: the filter could not be initialised "
        "(not enough IMU data around the GPS fixes)"
    )


def build_events(log: SensorLog, params: FilterParams, init: InitialState, until_us: int | None = None) -> Events:
    """Every aiding source's events after the alignment point (and available by
    ``until_us``), in processing order."""
    return aiding.log_events(log, init.origin, params, after_us=init.t_us, until_us=until_us)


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
    the forward pass. A log with several boot segments (an autopilot reboot,
    ``log.boot_segments``) is filtered segment by segment, each with its own alignment,
    in one NED frame; the rows follow in arrival order, each segment on its own boot
    clock, and the first row of every later segment carries ``FLAG_RESET``.
    """
    if len(log.boot_segments) > 1:
        return _replay_segments(log, params, rate_hz, engine, origin_llh, progress, smooth, max_smoother_bytes)
    return _replay_one(log, params, rate_hz, engine, origin_llh, progress, smooth, max_smoother_bytes)


def _replay_segments(log: SensorLog, params: FilterParams | None, rate_hz: float, engine: str,
                     origin_llh: np.ndarray | None, progress: ProgressFn | None, smooth: bool,
                     max_smoother_bytes: int) -> Solution:
    sols: list[tuple[int, Solution]] = []
    errors: list[str] = []
    segs = log.boot_segments
    for k, seg in enumerate(segs):
        try:
            s = _replay_one(seg, params, rate_hz, engine, origin_llh, None, smooth, max_smoother_bytes)
        except NoUsableData as exc:
            errors.append(f"segment {k + 1}: {exc}")
            continue
        origin_llh = s.origin_llh if origin_llh is None else origin_llh  # one NED frame for all
        sols.append((k, s))
        if progress:
            progress((k + 1) / len(segs))
    if not sols:
        raise NoUsableData("; ".join(errors))
    first = sols[0][1]
    parts, meta_segs, reinits, row = [], [], [], 0
    for k, s in sols:
        flags = s.flags.copy()
        if parts:
            flags[:1] |= FLAG_RESET
        parts.append((s.t_us, s.x, s.sd, flags, s.innovations, s.gsf))
        meta_segs.append({"segment": k + 1, "rows": (row, row + len(s)), "main": segs[k] is log})
        reinits.extend(s.meta.get("reinit_s", []))
        row += len(s)
    meta = dict(first.meta)
    meta.update({"reinit_s": reinits, "segments": meta_segs, "segment_errors": errors})
    t_us, x, sd, flags, il, gsf = _joined(parts)
    return Solution(t_us, x, sd, flags, first.origin_llh, il, first.init, meta=meta, gsf=gsf)


def _replay_one(log: SensorLog, params: FilterParams | None, rate_hz: float, engine: str,
                origin_llh: np.ndarray | None, progress: ProgressFn | None, smooth: bool,
                max_smoother_bytes: int) -> Solution:
    if len(log.imu) < 2:
        raise NoUsableData(f"{log.meta.get('path', 'log')}: fewer than 2 IMU samples")
    if engine == "filterpy":
        if smooth:
            raise ValueError("smoothing runs on the compiled kernel only")
        from .stream import replay_stream

        return replay_stream(log, copy.deepcopy(params or FilterParams()).validate(), rate_hz, origin_llh,
                             progress)
    params = log_specific(params or FilterParams(), log)
    if engine != "kernel":
        raise ValueError(f"unknown engine {engine!r}")
    mag = mag_source.without_soft_iron(log.mag, params.mag.soft_iron_half_diff, params.mag.soft_iron_xy)
    if mag is not log.mag:
        log = replace(log, mag=mag)
    dt_all, gm_all, am_all = imu_increments(log.imu)
    if progress:
        progress(0.0)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, InnovationLog, np.ndarray]] = []
    reinits: list[float] = []
    first_init: InitialState | None = None
    seg_log = log
    k_base = 0  # index of seg_log.imu[0] in log.imu
    init, k0 = align_log(log, params, origin_llh, increments=(dt_all, gm_all, am_all))
    while True:
        first_init = first_init or init
        p = pack(params)  # after alignment: it sets the declination
        k0 += k_base
        t = log.imu.t_us[k0:]
        dt, gm, am = dt_all[k0:].copy(), gm_all[k0:], am_all[k0:]
        dt[0] = 0.0
        ev = build_events(log, params, init, until_us=int(t[-1]))
        ev_k = np.searchsorted(t, ev.t_arr, side="left").astype(np.int64)
        # the sources' rate limits, applied ahead of the loop on the same step times
        keep = due_mask(t[ev_k], ev.kind, init.aux0, p)
        ev, ev_k = ev.select(keep), ev_k[keep]
        mask = output_mask(t, rate_hz)
        n_out = int(mask.sum())
        x_out = np.zeros((n_out, N_NOMINAL))
        sd_out = np.zeros((n_out, N_ERROR))
        flags = np.zeros(n_out, dtype=np.int64)
        t_out = np.zeros(n_out, dtype=np.int64)
        il = InnovationLog.empty(len(ev))
        il.t_us[:] = ev.t_us
        il.kind[:] = ev.kind
        rec = _smoother_buffers(n_out + int(np.unique(ev_k).size) if smooth else 0,
                                log, max_smoother_bytes, rate_hz)
        w, hist_t, hist_x = new_memory(init.gsf0)
        gsf_out = np.full((n_out, 2), np.nan)
        n, k_stop, n_rec = run_kernel(
            t, dt, np.ascontiguousarray(gm), np.ascontiguousarray(am), ev_k, ev.kind, ev.t_us,
            np.ascontiguousarray(ev.z), np.ascontiguousarray(ev.r), ev.dim, mask,
            init.x0, init.P0, init.aux0, p, init.origin.ref_e, init.origin.c_ref,
            w, hist_t, hist_x, x_out, sd_out, flags, t_out, gsf_out,
            il.used, il.accepted, il.nis, il.dof, il.z, il.z_pred, il.H, il.R, il.S,
            smooth, *rec,
        )
        if smooth and n_rec:
            from ..ekf.smoother import rts_backward

            row, xpr, Ppr, xpo, Ppo, phi = rec
            xs, sds = rts_backward(xpr, Ppr, xpo, Ppo, phi, n_rec)
            sel = row[:n_rec] >= 0
            x_out[row[:n_rec][sel]] = xs[sel]
            sd_out[row[:n_rec][sel]] = sds[sel]
        if parts:
            flags[:1] |= FLAG_RESET
        keep = ev_k < k_stop
        parts.append((t_out[:n], x_out[:n], sd_out[:n], flags[:n], _select_innovations(il, keep), gsf_out[:n]))
        if progress:
            progress((k0 + k_stop) / len(log.imu))
        if k_stop >= t.shape[0]:
            break
        # diverged: start again from a fresh alignment at that point
        t_stop = int(t[k_stop])
        reinits.append(t_stop * 1e-6)
        k_base = k0 + k_stop
        seg_log = _log_from(log, t_stop)
        try:  # the next segment's alignment; none possible: the solution ends here
            init, k0 = align_log(seg_log, params, first_init.origin.llh,
                                 increments=(dt_all[k_base:], gm_all[k_base:], am_all[k_base:]))
        except NoUsableData:
            break
    assert first_init is not None
    t_us, x, sd, flags, il_all, gsf = _joined(parts)
    sol = Solution(t_us, x, sd, flags, first_init.origin.llh, il_all, first_init,
                   meta={"engine": "kernel", "reinit_s": reinits, "smoothed": smooth,
                         "gps_vel_down_bias": params.gps.vel_down_bias}, gsf=gsf)
    if progress:
        progress(1.0)
    return sol


def _smoother_buffers(n_rec: int, log: SensorLog, limit: int, rate_hz: float) -> tuple[np.ndarray, ...]:
    """Arrays the kernel records smoother epochs in (empty when not smoothing)."""
    from ..ekf.smoother import smoother_bytes

    need = smoother_bytes(n_rec)
    if need > limit:
        raise NoUsableData(
            f"{log.meta.get('path', 'log')}: smoothing this log at --rate {rate_hz:g} needs "
            f"{need / 2**30:.1f} GiB for the forward pass; use a lower --rate"
        )
    return (np.full(n_rec, -1, dtype=np.int64), np.zeros((n_rec, N_NOMINAL)),
            np.zeros((n_rec, N_ERROR, N_ERROR)), np.zeros((n_rec, N_NOMINAL)),
            np.zeros((n_rec, N_ERROR, N_ERROR)), np.zeros((n_rec, N_ERROR, N_ERROR)))


def _log_from(log: SensorLog, t0_us: int) -> SensorLog:
    """The part of a log from ``t0_us`` on (for re-initialisation)."""
    def cut(s):  # noqa: ANN001, ANN202
        return None if s is None else s.between(t0_us, np.iinfo(np.int64).max)

    return SensorLog(imu=cut(log.imu), gps=cut(log.gps), mag=cut(log.mag), baro=cut(log.baro),
                     reference=log.reference, meta=log.meta)


def _select_innovations(il: InnovationLog, keep: np.ndarray) -> InnovationLog:
    if keep.all():
        return il
    return InnovationLog(*(getattr(il, f.name)[keep] for f in fields(InnovationLog)))


def _joined(parts: list[tuple]) -> tuple:
    """(t_us, x, sd, flags, innovations, gsf) of the parts end to end; one part as it is
    (no copies)."""
    if len(parts) == 1:
        return parts[0]
    t_us, x, sd, flags, gsf = (np.concatenate([q[c] for q in parts]) for c in (0, 1, 2, 3, 5))
    il = InnovationLog(*(np.concatenate([getattr(q[4], f.name) for q in parts]) for f in fields(InnovationLog)))
    return t_us, x, sd, flags, il, gsf
