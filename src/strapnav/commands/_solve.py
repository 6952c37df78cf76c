"""Shared by ``export`` and ``report``: read a log and run the filter from the command
line's filter options (the same ones ``replay`` takes)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..io import LOG_FORMATS


def add_solve_arguments(p: argparse.ArgumentParser, rate: float) -> None:
    from .replay import add_filter_arguments, add_instance_arguments

    p.add_argument("log", metavar="LOG", help=LOG_FORMATS)
    add_instance_arguments(p)
    p.add_argument("--smooth", action="store_true", help="use the Rauch-Tung-Striebel smoothed solution")
    add_filter_arguments(p)
    p.set_defaults(rate=rate)
    for a in p._actions:  # show this command's own default rate in --help
        if a.dest == "rate":
            a.help = f"rows per second written (default {rate:g}); the filter runs the same at any rate"


def solve(args: argparse.Namespace) -> Any:
    """(log, solution) for the command's LOG and filter options."""
    from .. import api
    from ..progress import Progress, note
    from .replay import fit_gps_delay, load_params, open_chosen_log, parse_origin, soft_iron_step

    params = load_params(args, delay_from_log=True)
    origin = parse_origin(args.origin)
    log = open_chosen_log(args.log, args)
    for w in log.warnings:
        note(f"warning: {w}", args.quiet)
    if args.gps_delay == "auto":
        params = fit_gps_delay(log, params, args.quiet)
    params = soft_iron_step(args, log, params)
    with Progress("filtering", 1.0, quiet=args.quiet) as prog:
        sol = api.replay(log, params, smooth=args.smooth, rate_hz=args.rate, origin_llh=origin,
                         progress=prog.update)
    return log, sol


def check_output(path: str, log_path: str, suffixes: tuple[str, ...], option: str) -> Path:
    """An output path with one of ``suffixes`` that is not the input log; its folder is
    created."""
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise InputError(f"{option} {path}: expected a {' or '.join(suffixes)} file name")
    if p.exists() and p.resolve() == Path(log_path).resolve():
        raise InputError(f"{option} {path}: refusing to overwrite the input log")
    from ..paths import check_writable

    check_writable([(option, p)])
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{option} {path}: cannot create folder {p.parent} ({exc.strerror})") from None
    return p
