#!/usr/bin/env python
"""Withheld GPS fixes on every shared log (``strapnav holdout``, in process): how well
the forward filter, the smoothed solution and the autopilot's estimate (which fused
those fixes) predict fixes strapnav did not have.

    python scripts/holdout_study.py [--logs DIR] [--block S] [--every S] [--skip S] [--no-mag]

One line per log: scored and withheld fixes (scored up to the filter's first
re-initialisation), the horizontal RMS of fix - solution for the predicted fix
(position plus the GPS error state; filter / smoothed, and their ratio) and for the
position (filter / smoothed / onboard), and the filter's own 1-sigma there (mean NIS
per dof, share within chi-square 95 %). Default parameters, as
:func:`strapnav.holdout.holdout` runs them (no soft-iron fit). A log too short for the
skip says so. About 1-3 s a log.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from strapnav.errors import InputError  # noqa: E402
from strapnav.holdout import BLOCK_S, EVERY_S, SKIP_S, holdout  # noqa: E402
from strapnav.io import open_log  # noqa: E402
from strapnav.params import FilterParams  # noqa: E402

SUFFIXES = (".bin", ".tlog", ".ulg", ".px4log")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", type=Path, default=ROOT.parent / "shared" / "data" / "logs")
    ap.add_argument("--block", type=float, default=BLOCK_S)
    ap.add_argument("--every", type=float, default=EVERY_S)
    ap.add_argument("--skip", type=float, default=SKIP_S)
    ap.add_argument("--no-mag", action="store_true")
    a = ap.parse_args()
    logs = sorted(p for p in a.logs.iterdir() if p.suffix.lower() in SUFFIXES) if a.logs.is_dir() else []
    if not logs:
        print(f"no logs in {a.logs}", file=sys.stderr)
        return 2
    params = FilterParams()
    params.mag.use = not a.no_mag
    print("| log | scored / withheld | predicted fix: filter / smoothed (ratio) | position: filter / smoothed / onboard "
          "| filter's NIS/dof, within 95 % |")
    print("|---|---|---|---|---|")
    t0 = time.perf_counter()
    for path in logs:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                log = open_log(path, quiet=True)
                res = holdout(log, params, a.block, a.every, a.skip)
            except InputError as exc:
                print(f"| {path.name} | - | {str(exc).split(': ', 1)[-1]} | |")
                continue
        f, s = res.score("filter"), res.score("smoothed")
        onboard = next((sc for sc in res.scores if sc.fused), None)
        ob = f"{onboard.horiz_rms_m:.2f} ({onboard.name})" if onboard else "-"
        nis = f"{res.nis.mean_per_dof:.2f}, {100 * res.nis.within_95:.0f} %" if res.nis and res.nis.n else "-"
        cut = f" (to {res.until_s:.0f} s)" if res.until_s < float("inf") else ""
        print(f"| {path.name} | {f.n} / {res.n_withheld}{cut} | {f.pred_horiz_rms_m:.2f} / "
              f"{s.pred_horiz_rms_m:.2f} m ({s.pred_horiz_rms_m / f.pred_horiz_rms_m:.2f}) | "
              f"{f.horiz_rms_m:.2f} / {s.horiz_rms_m:.2f} / {ob} m | {nis} |", flush=True)
    print(f"({time.perf_counter() - t0:.0f} s; {a.block:g} s withheld every {a.every:g} s from {a.skip:g} s "
          "after the first good fix)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
