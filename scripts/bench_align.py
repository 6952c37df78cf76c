"""Time of the initial alignment (:func:`strapnav.pipeline.replay.align_log`) without a
compass, where the aligner steps sample by sample until the EKF-GSF is ready, next to a
baseline checkout's aligner timed on the same logs in the same run.

    python scripts/bench_align.py [--baseline-src OLD/src] [--repeat 5]

Logs: simulated multirotor and fixed wing flights (seed 0, 200 Hz, no magnetometer) and
the shared real logs with the compass turned off (``mag.use = false``). Per log: the IMU
samples the aligner stepped (to the start, or through the whole log where it never
aligned and fell back), the best of ``--repeat`` runs, microseconds per sample and, with
``--baseline-src``, the baseline's time over this checkout's (the two take turns
``--rounds`` times; the best of each is kept).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT.parent / "shared" / "data" / "logs"
REAL = ("ASCEND_test.ulg", "DKLA_log171.bin", "ERLE_pxf_copter_5-12-2014_218.BIN", "ALD_log_0036_mechanical_failure.bin")

#: run in this process and in the baseline's: {name: [samples, best seconds]} as JSON
TIMER = r"""
import json, sys, time
from pathlib import Path
from strapnav.ekf.align import Aligner
from strapnav.io import open_log
from strapnav.params import FilterParams
from strapnav.pipeline.replay import align_log
from strapnav.sim import simulate

stepped = [0]
add_imu = Aligner.add_imu
def counted(self, *a, **kw):
    stepped[0] += 1
    return add_imu(self, *a, **kw)

logs_dir, repeat, out = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
logs = {f"sim {s}": simulate(s, seed=0, imu_rate_hz=200.0, with_mag=False).log for s in ("multirotor", "fixedwing")}
for name in sys.argv[4:]:
    if (logs_dir / name).is_file():
        logs[name] = open_log(logs_dir / name, quiet=True)
res = {}
for name, log in logs.items():
    p = FilterParams()
    p.mag.use = False
    Aligner.add_imu, stepped[0] = counted, 0  # the untimed first run counts the samples stepped
    align_log(log, p)  # (and compiles / loads the cache)
    k, Aligner.add_imu = stepped[0], add_imu
    best = float("inf")
    for _ in range(repeat):
        p = FilterParams()
        p.mag.use = False
        t0 = time.perf_counter()
        align_log(log, p)
        best = min(best, time.perf_counter() - t0)
    res[name] = [int(k), best]
json.dump(res, open(out, "w"))
"""


def _time(src: Path | None, repeat: int) -> dict[str, list]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "t.json"
        env = dict(os.environ)
        if src is not None:
            env["PYTHONPATH"] = str(src.resolve())
        subprocess.run([sys.executable, "-c", TIMER, str(LOGS), str(repeat), str(out), *REAL], check=True, env=env)
        return json.loads(out.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-src", metavar="DIR", type=Path,
                    help="also time another checkout's src/ (e.g. a git worktree of an older commit)")
    ap.add_argument("--repeat", type=int, default=5, help="runs per log; the best is reported")
    ap.add_argument("--rounds", type=int, default=2,
                    help="this checkout and the baseline take turns this many times (the machine's speed drifts)")
    args = ap.parse_args()
    this: dict[str, list] = {}
    base: dict[str, list] = {}
    for _ in range(max(args.rounds, 1)):
        for src, acc in ((None, this), (args.baseline_src, base)) if args.baseline_src else ((None, this),):
            for name, (k, sec) in _time(src, args.repeat).items():
                acc[name] = [k, min(sec, acc.get(name, [k, float("inf")])[1])]
    print(f"{'log (no compass)':40s} {'stepped':>8s} {'time [ms]':>10s} {'us/sample':>10s}"
          + (f" {'baseline [ms]':>14s} {'speed-up':>9s}" if base else ""))
    for name, (k, s) in this.items():
        line = f"{name:40s} {k:8d} {s * 1e3:10.1f} {s / max(k, 1) * 1e6:10.1f}"
        if name in base:
            line += f" {base[name][1] * 1e3:14.1f} {base[name][1] / s:8.2f}x"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
