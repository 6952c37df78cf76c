"""strapnav holdout: withhold blocks of GPS fixes and score the filter, the smoother and
the autopilot against the fixes they did not have (:mod:`strapnav.holdout`)."""

from __future__ import annotations

import argparse

from ..io import LOG_FORMATS

HELP = ("withhold blocks of GPS fixes, replay without them, and print how well the filter, the "
        "smoother and the autopilot's estimate predict them (a check that needs no ground truth)")


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not v >= 0.0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds >= 0, got {text!r}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..holdout import BLOCK_S, EVERY_S, SKIP_S
    from .replay import add_filter_arguments, add_instance_arguments

    p.add_argument("log", metavar="LOG", help=LOG_FORMATS)
    add_instance_arguments(p)
    p.add_argument("--block", type=_seconds, default=BLOCK_S, metavar="S",
                   help=f"length of each block of fixes withheld (default {BLOCK_S:g} s)")
    p.add_argument("--every", type=_seconds, default=EVERY_S, metavar="S",
                   help=f"one block every S seconds (default {EVERY_S:g} s)")
    p.add_argument("--skip", type=_seconds, default=SKIP_S, metavar="S",
                   help=f"keep every fix of the first S seconds after the first good fix (default {SKIP_S:g} s)")
    add_filter_arguments(p)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..holdout import evaluate, withhold
    from ..progress import Progress, note
    from .replay import fit_gps_delay, load_params, open_chosen_log, parse_origin, soft_iron_step

    if not 0.0 < args.block < args.every:
        raise InputError(f"--block {args.block:g} must be above 0 and below --every {args.every:g}")
    params = load_params(args, delay_from_log=True)
    origin = parse_origin(args.origin)
    log = open_chosen_log(args.log, args)
    for w in log.warnings:
        note(f"warning: {w}", args.quiet)
    kept, held = withhold(log, params, args.block, args.every, args.skip)
    # everything fitted from the log (the GPS delay, the soft iron) sees only the kept fixes
    if args.gps_delay == "auto":
        params = fit_gps_delay(kept, params, args.quiet)
    params = soft_iron_step(args, kept, params)
    with Progress("filtering, smoothing, monitoring", 1.0, quiet=args.quiet) as prog:
        res = evaluate(log, kept, held, params, block_s=args.block, every_s=args.every, skip_s=args.skip,
                       rate_hz=args.rate, origin_llh=origin, progress=prog.update)
    for line in res.lines():
        print(line)
    return 0
