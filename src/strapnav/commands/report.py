"""strapnav report: one self-contained HTML page (plots work offline)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "write an interactive HTML report of a run (offline, one file): track, states with 3-sigma, innovations, notes"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ._solve import add_solve_arguments

    p.add_argument("-o", "--output", metavar="OUT.html",
                   help="report file (default: strapnav_out/<log name>.html)")
    add_solve_arguments(p, rate=10.0)


def run(args: argparse.Namespace) -> int:
    from ..api import require
    from ..report import write_report
    from ._solve import check_output, solve

    require("plotly", "the HTML report")
    out = args.output or str(Path("strapnav_out") / f"{Path(args.log).stem}.html")
    path = check_output(out, args.log, (".html", ".htm"), "-o")
    log, sol = solve(args)
    size = write_report(path, sol, log)
    print(f"wrote {path} ({size / 1e6:.1f} MB)")
    return 0
