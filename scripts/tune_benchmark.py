"""Benchmark and acceptance study of ``strapnav tune`` (strapnav.tuning.fit).

Part 1 (simulated truth): for each seed, simulate a flight with known sensor noise and a
known GPS delay, tune from parameters off by 10x (alternately x10 and /10) with delay 0,
and print recovered / true for each noise parameter, the delay error, the mean NIS / dof
per source before and after, and the horizontal position RMS against the RMS of the
same filter run with the true parameters (the baseline of the same run).

Part 2 (real logs): wall time of ``tune`` on shared real logs, also as a ratio to one
filter replay of the same log measured in the same run.

    python scripts/tune_benchmark.py [--seeds 1 2 3] [--duration 120] [--imu-rate 100]
                                     [--delay 0.12] [--no-hard-iron] [--real LOG ...]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from strapnav.params import FilterParams
from strapnav.pipeline import replay
from strapnav.sim import SimErrors, simulate
from strapnav.sim.evaluate import score
from strapnav.tuning.fit import DEFAULT_SOURCES, SOURCES, get_param, set_param, tune

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "logs"
DEFAULT_REAL = ["ERLE_pxf_copter_5-12-2014_218.BIN", "DKLA_log171.bin", "ASCEND_test.ulg"]


def true_values(e: SimErrors) -> dict[str, float]:
    """The filter parameters that correspond to the simulator's error model. The
    magnetometer has no white-noise counterpart (its error is a yaw-dependent hard-iron
    bias): the filter default is used as the 'true' value."""
    return {
        "imu.accel_noise": e.accel_noise,
        "imu.gyro_noise": e.gyro_noise,
        "imu.accel_bias_walk": e.accel_bias_walk,
        "imu.gyro_bias_walk": e.gyro_bias_walk,
        "gps.pos_scale": e.gps_pos_white_h / e.gps_hacc,
        "gps.vel_scale": 1.0,
        "mag.heading_sigma": FilterParams().mag.heading_sigma,
        "baro.sigma": e.baro_noise_m,
    }


def true_params(e: SimErrors, delay: float) -> FilterParams:
    p = FilterParams()
    for k, v in true_values(e).items():
        p = set_param(p, k, v)
    p = set_param(p, "gps.delay_s", delay)
    p = set_param(p, "baro.bias_walk", e.baro_drift_m_per_sqrt_s)
    p = set_param(p, "imu.accel_motion", 0.0)
    return set_param(p, "imu.gyro_motion", 0.0)


def off_by_10(e: SimErrors) -> FilterParams:
    p = FilterParams()
    for i, (k, v) in enumerate(true_values(e).items()):
        p = set_param(p, k, v * (10.0 if i % 2 == 0 else 0.1))
    return p


def one_seed(seed: int, duration: float, imu_rate: float, delay: float, hard_iron: bool) -> dict:
    e = SimErrors() if hard_iron else SimErrors(mag_hard_iron_sigma=0.0)
    r = simulate("multirotor", seed=seed, duration_s=duration, imu_rate_hz=imu_rate,
                 gps_delay_s=delay, errors=e)
    t0 = time.monotonic()
    res = tune([r.log], off_by_10(e), jobs=1)
    t_tune = time.monotonic() - t0
    tp = true_params(e, delay)
    sol_true = replay(r.log, tp)
    sol_fit = replay(r.log, res.params)
    rms_true = score(sol_true, r.truth, 10.0).horiz_rms
    rms_fit = score(sol_fit, r.truth, 10.0).horiz_rms
    tv = true_values(e)
    return {
        "seed": seed, "time": t_tune, "evals": res.n_evals,
        "ratio": {k: get_param(res.params, k) / v for k, v in tv.items()},
        "determined": {k: res.determined(k) for k in tv},
        "delay": res.params.gps.delay_s, "delay_sigma": res.delay.sigma_s if res.delay else math.nan,
        "nis_before": res.before.ratio(), "nis_after": res.after.ratio(),
        "nis_true": _ratio(sol_true), "rms_true": rms_true, "rms_fit": rms_fit,
    }


def _ratio(sol) -> np.ndarray:  # noqa: ANN001
    s = sol.innovations.summary()
    return np.array([s[k]["mean_nis"] / s[k]["dof"] if k in s else np.nan for k in SOURCES])


def sim_study(args: argparse.Namespace) -> None:
    print(f"== simulated multirotor, {args.duration:.0f} s, IMU {args.imu_rate:.0f} Hz, GPS delay "
          f"{1e3 * args.delay:.0f} ms, hard iron {'on' if args.hard_iron else 'off'}; start off by 10x")
    with ProcessPoolExecutor(args.jobs) as pool:
        futs = [pool.submit(one_seed, s, args.duration, args.imu_rate, args.delay, args.hard_iron)
                for s in args.seeds]
        rows = [f.result() for f in futs]
    names = list(rows[0]["ratio"])
    print("recovered / true (* = flagged 'not determined by these logs'):")
    print(f"  {'parameter':22s} " + " ".join(f"seed {r['seed']:>3d}" for r in rows))
    for n in names:
        print(f"  {n:22s} " + " ".join(
            f"{r['ratio'][n]:7.3f}{' ' if r['determined'][n] else '*'}" for r in rows))
    print(f"  {'delay error [ms]':22s} " + " ".join(f"{1e3 * (r['delay'] - args.delay):+8.1f}" for r in rows))
    print(f"  {'delay 1-sigma [ms]':22s} " + " ".join(f"{1e3 * r['delay_sigma']:8.1f}" for r in rows))
    print("mean NIS / dof (true params | start | tuned):")
    for k, s in enumerate(SOURCES):
        if s not in DEFAULT_SOURCES:
            continue
        print(f"  {s:8s} " + "  ".join(
            f"{r['nis_true'][k]:5.2f} | {r['nis_before'][k]:5.2f} | {r['nis_after'][k]:5.2f}" for r in rows))
    print("horizontal RMS [m] true params -> tuned (ratio):")
    print("  " + "  ".join(f"{r['rms_true']:.3f} -> {r['rms_fit']:.3f} ({r['rms_fit'] / r['rms_true']:.3f})"
                           for r in rows))
    print("tune time per seed [s]: " + ", ".join(f"{r['time']:.1f} ({r['evals']} evals)" for r in rows))


def joint_study(args: argparse.Namespace) -> None:
    """All seeds tuned together (``tune LOG LOG LOG --jobs N``)."""
    e = SimErrors() if args.hard_iron else SimErrors(mag_hard_iron_sigma=0.0)
    sims = [simulate("multirotor", seed=s, duration_s=args.duration, imu_rate_hz=args.imu_rate,
                     gps_delay_s=args.delay, errors=e) for s in args.seeds]
    print(f"== joint fit over seeds {args.seeds} (jobs = {args.jobs})")
    res = tune([r.log for r in sims], off_by_10(e), jobs=args.jobs)
    for line in res.lines():
        print("  " + line)
    tv = true_values(e)
    print("  recovered / true: " + ", ".join(f"{k} {get_param(res.params, k) / v:.3f}" for k, v in tv.items()))
    print(f"  delay error {1e3 * (res.params.gps.delay_s - args.delay):+.1f} ms")
    tp = true_params(e, args.delay)
    for r in sims:
        a = score(replay(r.log, tp), r.truth, 10.0).horiz_rms
        b = score(replay(r.log, res.params), r.truth, 10.0).horiz_rms
        print(f"  seed {r.truth.seed}: horizontal RMS true params {a:.3f} m, tuned {b:.3f} m ({b / a:.3f})")


def real_logs(args: argparse.Namespace) -> None:
    from strapnav.io import open_log

    paths = [Path(p) for p in args.real] if args.real else [SHARED / n for n in DEFAULT_REAL]
    print(f"== real logs: tune wall time (jobs = {args.jobs})")
    for p in paths:
        if not p.is_file():
            print(f"  {p.name}: not found, skipped")
            continue
        log = open_log(p, quiet=True)
        params = FilterParams()
        if log.mag is None:
            params.mag.use = False
        t0 = time.monotonic()
        replay(log, params)
        t_replay = time.monotonic() - t0
        t0 = time.monotonic()
        res = tune([p], FilterParams(), jobs=args.jobs)
        t_tune = time.monotonic() - t0
        print(f"  {p.name}: tune {t_tune:.1f} s = {t_tune / max(t_replay, 1e-9):.0f} x one replay "
              f"({t_replay:.3f} s), {res.n_evals} evaluations")
        for line in res.lines():
            print("    " + line)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--imu-rate", type=float, default=100.0)
    ap.add_argument("--delay", type=float, default=0.12)
    ap.add_argument("--no-hard-iron", dest="hard_iron", action="store_false")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--real", nargs="*", metavar="LOG", help="real logs to time (default: a few shared ones)")
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--joint-fit", action="store_true", help="also tune all seeds together")
    ap.add_argument("--skip-real", action="store_true")
    args = ap.parse_args(argv)
    if not args.skip_sim:
        sim_study(args)
    if args.joint_fit:
        joint_study(args)
    if not args.skip_real:
        real_logs(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
