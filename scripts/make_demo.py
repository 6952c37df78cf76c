"""Regenerate the demo flight in ``data/`` (deterministic: same bytes on every run).

    python scripts/make_demo.py [--check]

``data/demo.tlog``: multirotor scenario, seed 1, 180 s, IMU 200 Hz, GPS 5 Hz, mag 50 Hz,
baro 20 Hz (MAVLink 2 telemetry log, boot clock from 1.0 s, UNIX epoch fixed at
2024-06-01T10:00:00Z). ``data/demo_truth.csv``: its truth at 10 Hz. ``--check``
regenerates into memory and compares with the files instead of writing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from strapnav.sim import SimErrors, simulate

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
#: the demo keeps the declination it was made with (3.0 deg: 0.48 deg off the WMM's at its date)
SETTINGS = dict(scenario="multirotor", seed=1, duration_s=180.0, imu_rate_hz=200.0, gps_rate_hz=5.0,
                errors=SimErrors(mag_declination_deg=3.0))


def make(tlog: Path, truth: Path) -> tuple[int, int, float, float]:
    t0 = time.perf_counter()
    res = simulate(**SETTINGS)
    t1 = time.perf_counter()
    nbytes = res.write_tlog(tlog)
    rows = res.write_truth_csv(truth, rate_hz=10.0)
    return nbytes, rows, t1 - t0, time.perf_counter() - t1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare instead of writing")
    args = ap.parse_args()
    if args.check:
        with tempfile.TemporaryDirectory() as d:
            tl, tc = Path(d) / "demo.tlog", Path(d) / "demo_truth.csv"
            make(tl, tc)
            same = [tl.read_bytes() == (DATA / "demo.tlog").read_bytes(),
                    tc.read_bytes() == (DATA / "demo_truth.csv").read_bytes()]  # fmt: skip
        print(f"demo.tlog {'identical' if same[0] else 'DIFFERS'}, "
              f"demo_truth.csv {'identical' if same[1] else 'DIFFERS'}")  # fmt: skip
        return 0 if all(same) else 1
    DATA.mkdir(exist_ok=True)
    nbytes, rows, t_sim, t_write = make(DATA / "demo.tlog", DATA / "demo_truth.csv")
    print(f"data/demo.tlog: {nbytes} bytes; data/demo_truth.csv: {rows} rows; "
          f"simulate {t_sim:.2f} s, write {t_write:.2f} s")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
