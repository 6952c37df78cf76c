"""strapnav batch: reprocess many logs locally or on a Dask cluster."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import InputError

HELP = "reprocess many logs (files or folders): one output per log plus summary.csv/.parquet"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .replay import add_filter_arguments, add_instance_arguments

    p.add_argument("inputs", nargs="+", metavar="LOG|DIR",
                   help="logs, or folders searched for .bin/.tlog/.ulg/.px4log files")
    p.add_argument("-o", "--output", metavar="OUTDIR", default="strapnav_batch",
                   help="folder for the outputs and the summary (default: strapnav_batch)")
    p.add_argument("--jobs", "-j", type=int, metavar="N",
                   help="local worker processes (default: the CPUs available)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on a Dask distributed cluster, e.g. tcp://HOST:8786 (workers need "
                        "strapnav and the same paths on a shared file system)")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv",
                   help="per-log output format (default csv)")
    p.add_argument("--report", action="store_true", help="also write an HTML report per log")
    p.add_argument("--smooth", action="store_true", help="RTS-smoothed solutions")
    add_instance_arguments(p)
    add_filter_arguments(p)


def run(args: argparse.Namespace) -> int:
    from ..batch import BatchOptions, run_batch
    from .replay import load_params, parse_origin

    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {args.jobs}")
    if args.origin:
        parse_origin(args.origin)
        raise InputError("--origin is per log; batch takes each log's first good fix")
    if args.scheduler and args.jobs:
        raise InputError("give either --jobs (local processes) or --scheduler (Dask), not both")
    if args.format == "parquet" or args.report:
        from ..api import require

        require("pyarrow" if args.format == "parquet" else "plotly",
                "--format parquet" if args.format == "parquet" else "--report")
    opts = BatchOptions(out_format=args.format, rate_hz=args.rate, smooth=args.smooth,
                        params=load_params(args, mag_cal=True), report=args.report, imu=args.imu, gps=args.gps, mag=args.mag,
                        mag_cal=args.mag_cal)
    rows = run_batch(args.inputs, args.output, opts, jobs=args.jobs, scheduler=args.scheduler,
                     quiet=args.quiet)
    bad = [r for r in rows if r["status"] != "ok"]
    out = Path(args.output)
    summaries = [str(out / n) for n in ("summary.csv", "summary.parquet") if (out / n).exists()]
    print(f"wrote {len(rows) - len(bad)} outputs and {', '.join(summaries)} "
          f"({len(rows)} logs, {len(bad)} failed)")
    if bad:
        print(f"strapnav batch: {len(bad)} of {len(rows)} logs failed (see the status and error "
              f"columns of {out / 'summary.csv'})", file=sys.stderr)
        return 2
    return 0
