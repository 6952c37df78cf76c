"""Filter throughput: compiled replay kernel vs the filterpy engine vs plain numpy.

All three run the same model on the same simulated flight (default: 1 hour, IMU 200 Hz,
GPS 5 Hz, magnetometer, barometer). The compiled kernel replays the whole flight; the
two slow paths replay a prefix of it (``--engine-s``, ``--plain-s``), and every figure
is IMU steps per second of the whole replay (alignment, schedule, filter), printed as a
ratio to the filterpy engine measured in the same run. The two fast paths report the
best of ``--repeat`` runs (as ``timeit`` does); all kernel times are printed.

    python scripts/bench_filter.py [--duration 3600] [--rate 200] [--baseline-src OLD/src]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BASELINE = """
import json, sys, time
from strapnav.sim import simulate
try:
    from strapnav.pipeline import replay
except ImportError:  # before the pipeline package
    from strapnav.ekf.runner import replay
r = simulate("multirotor", seed=0, duration_s=float(sys.argv[1]), imu_rate_hz=float(sys.argv[2]))
replay(simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=float(sys.argv[2])).log)
runs = []
for _ in range(int(sys.argv[4])):
    t0 = time.perf_counter(); replay(r.log); runs.append(time.perf_counter() - t0)
json.dump({"steps": len(r.log.imu), "runs": runs}, open(sys.argv[3], "w"))
"""

PLAIN = """
import json, sys, time
from strapnav.sim import simulate
from strapnav.pipeline import replay
r = simulate("multirotor", seed=0, duration_s=float(sys.argv[1]), imu_rate_hz=float(sys.argv[2]))
t0 = time.perf_counter(); s = replay(r.log); el = time.perf_counter() - t0
json.dump({"steps": len(r.log.imu), "s": el}, open(sys.argv[3], "w"))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="flight length [s]")
    ap.add_argument("--rate", type=float, default=200.0, help="IMU rate [Hz]")
    ap.add_argument("--engine-s", type=float, default=300.0, help="prefix replayed by the filterpy engine [s]")
    ap.add_argument("--plain-s", type=float, default=30.0, help="prefix replayed by plain numpy [s]")
    ap.add_argument("--repeat", type=int, default=3, help="runs of the fast paths; the best is reported")
    ap.add_argument("--baseline-src", metavar="DIR",
                    help="also time the compiled kernel of another checkout's src/ (e.g. a git worktree of an "
                         "older commit) on the same flight, in this run")
    args = ap.parse_args()

    from strapnav.pipeline import replay
    from strapnav.sim import simulate

    t0 = time.perf_counter()
    r = simulate("multirotor", seed=0, duration_s=args.duration, imu_rate_hz=args.rate)
    print(f"simulated {args.duration:.0f} s at {args.rate:.0f} Hz: {len(r.log.imu):,} IMU samples "
          f"({time.perf_counter() - t0:.1f} s)")
    replay(simulate("multirotor", seed=0, duration_s=20.0, imu_rate_hz=args.rate).log)  # compile / load cache

    k_runs = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        sol = replay(r.log)
        k_runs.append(time.perf_counter() - t0)
    k_s = min(k_runs)
    k_rate = len(r.log.imu) / k_s

    short = simulate("multirotor", seed=0, duration_s=min(args.engine_s, args.duration), imu_rate_hz=args.rate)
    e_runs = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        replay(short.log, engine="filterpy")
        e_runs.append(time.perf_counter() - t0)
    e_s = min(e_runs)
    e_rate = len(short.log.imu) / e_s

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "plain.json"
        env = dict(os.environ, STRAPNAV_NO_NUMBA="1")
        subprocess.run([sys.executable, "-c", PLAIN, str(min(args.plain_s, args.duration)), str(args.rate), str(out)],
                       check=True, env=env)
        plain = json.loads(out.read_text())
    p_rate = plain["steps"] / plain["s"]
    base = None
    if args.baseline_src:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "base.json"
            env = dict(os.environ, PYTHONPATH=str(Path(args.baseline_src).resolve()))
            subprocess.run([sys.executable, "-c", BASELINE, str(args.duration), str(args.rate), str(out),
                            str(args.repeat)], check=True, env=env)
            base = json.loads(out.read_text())

    print(f"\n{'path':34s} {'IMU steps':>10s} {'time [s]':>9s} {'steps/s':>11s} {'vs filterpy':>11s}")
    print(f"{'compiled kernel (replay default)':34s} {len(r.log.imu):10,d} {k_s:9.2f} {k_rate:11,.0f} {k_rate / e_rate:10.1f}x")
    print(f"{'filterpy engine (live path)':34s} {len(short.log.imu):10,d} {e_s:9.2f} {e_rate:11,.0f} {1.0:10.1f}x")
    print(f"{'plain numpy (STRAPNAV_NO_NUMBA=1)':34s} {plain['steps']:10,d} {plain['s']:9.2f} {p_rate:11,.0f} {p_rate / e_rate:10.2f}x")
    if base is not None:
        b_s = min(base["runs"])
        b_rate = base["steps"] / b_s
        print(f"{'baseline kernel (' + Path(args.baseline_src).name + ')':34s} {base['steps']:10,d} {b_s:9.2f} "
              f"{b_rate:11,.0f} {b_rate / e_rate:10.1f}x   (this kernel: {k_rate / b_rate:.2f}x the baseline)")
    print(f"\nkernel solution: {len(sol):,} rows; {int(sol.innovations.used.sum()):,} updates; "
          f"kernel replay times over {args.repeat} runs: {', '.join(f'{v:.2f}' for v in k_runs)} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
