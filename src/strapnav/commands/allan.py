"""``strapnav allan LOG``: Allan deviation of static IMU data, noise terms, params file.

Finds periods of rest in the log (:func:`strapnav.tuning.static.static_segments`) or uses
``--from/--to`` (seconds on the log's boot clock, as ``time_s`` in the output CSV),
computes the overlapping Allan deviation per axis of gyro and accelerometer pooled over
those periods (:func:`strapnav.tuning.allan.pooled_allan`), reads off N, B and K
(:func:`strapnav.tuning.allan.fit_noise`), prints them, optionally plots the curves and
writes them into a params file.

Params written (``--params-out``): ``imu.gyro_noise`` / ``imu.accel_noise`` = the largest
N over the three axes (the filter has one number per sensor; the largest keeps it from
being over-confident on any axis); when no axis shows a -1/2 region, the bound
``N_upper`` (what a sample at this rate carries) is used. ``imu.*_bias_walk`` = the
largest finite K; when K is not observable (a static record shorter than a few times
the white-noise/random-walk crossover, the usual case for logs), the starting value is
kept and the upper bound is printed. Everything else comes from ``--params`` or the
defaults. The fitted N is the density *at this log's sample rate* (see
:func:`strapnav.tuning.allan.sampling_kind` for decimated versus averaged samples).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import LOG_FORMATS
from ..params import FilterParams
from ..sensors import ImuSamples
from ..tuning.allan import NoiseFit, fit_noise, plot_allan, pooled_allan, sampling_kind
from ..tuning.static import static_segments

HELP = "Allan deviation of the IMU at rest: noise density, bias instability, random walk"

_UNITS = {
    "gyro": ("rad/s/sqrt(Hz)", "rad/s", "rad/s^2/sqrt(Hz)"),
    "accel": ("m/s^2/sqrt(Hz)", "m/s^2", "m/s^3/sqrt(Hz)"),
}
_MIN_SAMPLES = 16  # fewer samples give fewer than ~3 cluster sizes with 4+ clusters


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="LOG", help=LOG_FORMATS)
    p.add_argument("--from", dest="t_from", type=float, metavar="S",
                   help="start of the rest period [s on the log clock] (instead of detection)")
    p.add_argument("--to", dest="t_to", type=float, metavar="S",
                   help="end of the rest period [s on the log clock]")
    p.add_argument("--plot", metavar="OUT.png", help="save the log-log Allan plot")
    p.add_argument("--params", metavar="IN.toml", help="params file to start from (default: defaults)")
    p.add_argument("--params-out", metavar="OUT.toml", help="write the params with the fitted noise")
    p.add_argument("--imu", type=int, metavar="N", help="IMU instance (default: the primary)")
    p.add_argument("--min-static", type=float, default=5.0, metavar="S",
                   help="shortest rest period detected [s] (default 5)")
    p.add_argument("--gyro-max", type=float, default=0.03, metavar="RAD_S",
                   help="rest threshold on the window mean of |gyro| [rad/s] (default 0.03)")
    p.add_argument("--accel-std-max", type=float, default=0.1, metavar="M_S2",
                   help="rest threshold on the window std of |accel| [m/s^2] (default 0.1)")


def _uniform_pieces(imu: ImuSamples, gap_factor: float = 5.0) -> list[tuple[int, int]]:
    """Index ranges [i0, i1] without time gaps or non-finite samples."""
    n = len(imu)
    if n < 2:
        return []
    dt = np.diff(imu.t_us)
    pos = dt[dt > 0]
    if pos.size == 0:
        return []
    med = float(np.median(pos))
    finite = np.all(np.isfinite(imu.gyro), axis=1) & np.all(np.isfinite(imu.accel), axis=1)
    cut = np.zeros(n, dtype=bool)  # cut[i]: a new piece starts at i
    cut[1:] = (dt > gap_factor * med) | (dt <= 0)
    pieces = []
    start = None
    for i in range(n):
        if not finite[i]:
            if start is not None:
                pieces.append((start, i - 1))
            start = None
            continue
        if start is None:
            start = i
        elif cut[i]:
            pieces.append((start, i - 1))
            start = i
    if start is not None:
        pieces.append((start, n - 1))
    return [p for p in pieces if p[1] - p[0] + 1 >= _MIN_SAMPLES]


def _fmt(v: float) -> str:
    return f"{v:10.3e}" if math.isfinite(v) else "       nan"


def run(args: argparse.Namespace) -> int:
    from ..io import open_log

    path = Path(args.log)
    if args.t_from is not None and args.t_to is not None and not args.t_from < args.t_to:
        raise InputError(f"--from {args.t_from} must be before --to {args.t_to}")
    if args.min_static <= 0:
        raise InputError(f"--min-static must be > 0, got {args.min_static}")
    from ..paths import refuse_overwrite
    from .replay import params_path

    prm = params_path(args.params) if args.params else None
    refuse_overwrite([("LOG", path), ("--params", prm)], [("--plot", args.plot), ("--params-out", args.params_out)])
    base = FilterParams.load(prm) if prm else FilterParams()

    log = open_log(path, imu=args.imu, quiet=args.quiet)
    imu = log.imu
    if len(imu) < _MIN_SAMPLES:
        raise InputError(f"{path}: only {len(imu)} IMU samples, too few for Allan deviation")

    if args.t_from is not None or args.t_to is not None:
        t0 = int(round(args.t_from * 1e6)) if args.t_from is not None else int(imu.t_us[0])
        t1 = int(round(args.t_to * 1e6)) if args.t_to is not None else int(imu.t_us[-1])
        windows = [(t0, t1)]
        how = "given"
    else:
        windows = static_segments(imu, min_duration_s=args.min_static, gyro_max=args.gyro_max,
                                  accel_std_max=args.accel_std_max)
        how = "detected"
        if not windows:
            raise InputError(
                f"{path}: no static segment of at least {args.min_static:g} s found in the IMU "
                f"data ({imu.t_us[0] * 1e-6:.1f}-{imu.t_us[-1] * 1e-6:.1f} s); give --from/--to "
                "or a smaller --min-static")

    segs: list[ImuSamples] = []
    for w0, w1 in windows:
        sel = imu.between(w0, w1)
        for i0, i1 in _uniform_pieces(sel):
            segs.append(sel.select(slice(i0, i1 + 1)))
    if not segs:
        span = ", ".join(f"{a * 1e-6:.1f}-{b * 1e-6:.1f} s" for a, b in windows)
        raise InputError(f"{path}: fewer than {_MIN_SAMPLES} uniformly spaced IMU samples in {span}")

    intervals = np.concatenate([np.diff(s.t_us) for s in segs]).astype(np.float64) * 1e-6
    interval = float(np.median(intervals))
    fs = 1.0 / interval
    jitter = float(np.std(intervals) / interval)
    total_s = sum(len(s) for s in segs) * interval
    kind, kind_note = sampling_kind(np.concatenate([s.dt_s for s in segs]), interval)

    results: dict[str, tuple[np.ndarray, np.ndarray, list[NoiseFit]]] = {}
    nclu = np.empty(0)
    for name in ("gyro", "accel"):
        taus, adev, nclu = pooled_allan([getattr(s, name) for s in segs], fs)
        fits = [fit_noise(taus, adev[:, j], n_clusters=nclu) for j in range(3)]
        results[name] = (taus, adev, fits)

    spans = ", ".join(f"{s.t_us[0] * 1e-6:.1f}-{s.t_us[-1] * 1e-6:.1f}" for s in segs)
    print(f"strapnav allan: {path.name}, IMU {imu.instance} ({imu.source or 'primary'}), "
          f"rest {how}: {spans} s ({len(segs)} segment{'s' if len(segs) != 1 else ''}, "
          f"{total_s:.1f} s), {fs:.1f} Hz")
    print(f"sampling: {kind}: {kind_note}")
    if jitter > 0.1:
        print(f"note: sample intervals vary by {100 * jitter:.0f} % (1-sigma); the estimator "
              "assumes uniform sampling")
    print(f"{'sensor':6} {'axis':4} {'N':>10} {'B':>10} {'tau_B s':>8} {'K':>10}   units (N, B, K)")
    notes: list[str] = []
    for name, (_taus, _adev, fits) in results.items():
        un, ub, uk = _UNITS[name]
        for axis, f in zip("xyz", fits, strict=True):
            print(f"{name:6} {axis:4} {_fmt(f.N)} {_fmt(f.B)} {f.tau_B:8.2f} {_fmt(f.K)}   "
                  f"{un}, {ub}, {uk}")
            if not math.isfinite(f.N):
                notes.append(f"{name} {axis}: no -1/2 region; N <= {f.N_upper:.3e} {un}")
            if f.B_is_bound:
                notes.append(f"{name} {axis}: curve still falling at the longest tau; "
                             f"B <= {f.B:.3e} {ub} (floor not reached)")
            if not math.isfinite(f.K):
                notes.append(f"{name} {axis}: K not observable in {total_s:.0f} s of rest "
                             f"(no +1/2 region); K <= {f.K_upper:.3e} {uk}")
    for line in notes:
        print(f"note: {line}")

    if args.plot:
        title = f"{path.name}: {total_s:.1f} s at rest, {fs:.1f} Hz ({kind} samples)"
        try:
            plot_allan(args.plot, results, title=title, n_clusters=nclu)
        except OSError as exc:
            raise InputError(f"{args.plot}: cannot write plot ({exc.strerror})") from None
        print(f"plot: {args.plot}")

    if args.params_out:
        imu_p = base.imu
        chosen: dict[str, float] = {}
        kept: list[str] = []
        for name, field_n, field_k in (("gyro", "gyro_noise", "gyro_bias_walk"),
                                       ("accel", "accel_noise", "accel_bias_walk")):
            fits = results[name][2]
            ns = [f.N for f in fits if math.isfinite(f.N) and f.N > 0]
            if not ns:
                ns = [f.N_upper for f in fits if math.isfinite(f.N_upper) and f.N_upper > 0]
            if ns:
                chosen[field_n] = max(ns)
            else:
                kept.append(field_n)
            ks = [f.K for f in fits if math.isfinite(f.K) and f.K > 0]
            if ks:
                chosen[field_k] = max(ks)
            else:
                kept.append(field_k)
        out = replace(base, imu=replace(imu_p, **chosen)).validate(str(args.params_out))
        header = (
            f"strapnav allan {path.name}: {total_s:.1f} s at rest ({spans} s), {fs:.1f} Hz\n"
            f"{kind} samples: N is the white-noise density at this log's rate\n"
            f"fitted (largest axis): {', '.join(f'{k} = {v:.4g}' for k, v in chosen.items())}\n"
            + (f"kept from {'--params' if args.params else 'defaults'} (not observable): "
               f"{', '.join(kept)}\n" if kept else "")
        )
        try:
            out.save(args.params_out, header=header)
        except OSError as exc:
            raise InputError(f"{args.params_out}: cannot write params ({exc.strerror})") from None
        print(f"params: {args.params_out}"
              + (f" (kept {', '.join(kept)})" if kept else ""))
    return 0
