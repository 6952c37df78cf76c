"""strapnav export: the fused track, the GPS fixes and the onboard estimate for GIS tools."""

from __future__ import annotations

import argparse

from ..errors import InputError

HELP = "write the fused track, GPS fixes and onboard estimate as KML/GPX (and the solution as Parquet)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ._solve import add_solve_arguments

    p.add_argument("--kml", metavar="OUT.kml", help="KML 2.2: three LineString tracks (Google Earth, QGIS)")
    p.add_argument("--gpx", metavar="OUT.gpx", help="GPX 1.1: three tracks, per-point 1-sigma in extensions")
    p.add_argument("--parquet", metavar="OUT.parquet", help="the solution table with run metadata")
    add_solve_arguments(p, rate=5.0)


def run(args: argparse.Namespace) -> int:
    from ..export import write_gpx, write_kml, write_parquet
    from ._solve import check_output, solve

    if not (args.kml or args.gpx or args.parquet):
        raise InputError("nothing to write: give --kml OUT.kml, --gpx OUT.gpx and/or --parquet OUT.parquet")
    from ..api import require

    if args.gpx:
        require("gpxpy", "--gpx")  # before the work, not after
    if args.parquet:
        require("pyarrow", "--parquet")
    outs = []
    if args.kml:
        outs.append((check_output(args.kml, args.log, (".kml",), "--kml"), write_kml))
    if args.gpx:
        outs.append((check_output(args.gpx, args.log, (".gpx",), "--gpx"), write_gpx))
    if args.parquet:
        outs.append((check_output(args.parquet, args.log, (".parquet",), "--parquet"), None))
    log, sol = solve(args)
    for path, fn in outs:
        if fn is None:
            n = write_parquet(path, sol, log)
            print(f"wrote {path} ({n} rows)")
        else:
            counts = fn(path, sol, log)
            print(f"wrote {path} (" + ", ".join(f"{name}: {k} points" for name, k in counts) + ")")
    return 0
