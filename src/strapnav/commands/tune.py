"""``strapnav tune LOG [LOG ...] -o params.toml``: fit noise, bias walks and GPS delay.

Maximises the innovation log-likelihood of the aiding updates over all logs
(:func:`strapnav.tuning.fit.tune`), prints the fitted values with their conditional
1-sigma, the GPS delay profile and the NIS per aiding source before and after, and
writes a params file that ``replay --params`` reads. Starting values: ``--params`` (or
the defaults) with the usual ``--no-mag``/``--no-baro``/``--gps-delay`` overrides.

Exit codes: 0 with the params file written; 2 for bad input, and 2 when the fitted set
is less likely than the start (the report is still printed, nothing is written, one
line on stderr says why): a script that runs ``tune && replay --params`` then stops
instead of replaying with the old file or a worse one.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ..io import LOG_FORMATS
from .replay import add_filter_arguments, add_instance_arguments, load_params

HELP = "fit the filter's noise parameters and GPS delay to flight logs (writes a params file)"
EPILOG = ("Parameters the logs do not determine (1-sigma worse than a factor 3) are kept at "
          "their start value and marked so. If the fitted set is less likely than the start "
          "(higher innovation NLL), nothing is written: the report is printed, one line on "
          "stderr says so, and the exit code is 2.")


#: the defaults of strapnav.tuning.fit, repeated here so that building the command line
#: does not import scipy.optimize (tests/test_tune.py checks they agree)
DEFAULT_TUNABLES = ("imu.accel_noise", "imu.gyro_noise", "imu.accel_bias_walk", "imu.gyro_bias_walk",
                    "gps.pos_scale", "gps.vel_scale", "gps.bias_sigma_h", "gps.bias_sigma_v",
                    "gps.bias_tau_s", "mag.heading_sigma", "baro.sigma")
DEFAULT_SOURCES = ("gps_pos", "gps_vel", "mag", "baro")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = EPILOG
    p.add_argument("logs", nargs="+", metavar="LOG", help=LOG_FORMATS)
    p.add_argument("-o", "--output", metavar="OUT.toml",
                   help="params file to write (default: strapnav_out/<first log>_tuned.toml)")
    p.add_argument("--jobs", "-j", type=int, metavar="N",
                   help="worker processes (default: the CPUs available)")
    add_instance_arguments(p)
    p.add_argument("--fit", metavar="NAMES", default=",".join(DEFAULT_TUNABLES),
                   help="comma-separated parameters to fit (default: all of "
                        f"{', '.join(DEFAULT_TUNABLES)})")
    p.add_argument("--sources", metavar="NAMES", default=",".join(DEFAULT_SOURCES),
                   help=f"aiding sources in the likelihood (default: {','.join(DEFAULT_SOURCES)})")
    p.add_argument("--no-delay", action="store_true",
                   help="do not fit the GPS delay (keep --gps-delay / the params file's)")
    p.add_argument("--no-soft-iron", action="store_true",
                   help="do not fit the magnetometer's horizontal soft iron (keep the params file's)")
    p.add_argument("--delay-max", type=float, default=0.4, metavar="S",
                   help="largest GPS delay searched [s] (default 0.4)")
    p.add_argument("--delay-step", type=float, default=0.02, metavar="S",
                   help="grid step of the delay profile [s] (default 0.02)")
    p.add_argument("--motion", choices=("zero", "hold"), default="zero",
                   help="IMU motion terms: zero them and fit effective densities (default), "
                        "or hold the starting values")
    p.add_argument("--joint", action="store_true",
                   help="let the magnetometer's likelihood inform the process noise too "
                        "(default: it sets only mag.heading_sigma; see strapnav.tuning.fit)")
    p.add_argument("--skip", type=float, default=5.0, metavar="S",
                   help="leave out updates in the first S seconds after the filter starts (default 5)")
    p.add_argument("--max-evals", type=int, default=1000, metavar="N",
                   help="cap on parameter sets tried by the simplex stages (default 1000)")
    p.add_argument("--holdout", action="store_true",
                   help="fit without blocks of GPS fixes (5 s of every 30 s, from 60 s after the first "
                        "fix, as `strapnav holdout`), then print how well the start and the fitted "
                        "parameters predict them, log by log: an out-of-sample check of the fit")
    add_filter_arguments(p)


def _names(text: str, what: str) -> list[str]:
    out = [t.strip() for t in text.split(",") if t.strip()]
    if not out and what == "sources":
        raise InputError("--sources: give at least one aiding source")
    return out


def run(args: argparse.Namespace) -> int:
    from ..progress import note
    from ..tuning.fit import default_jobs, tune

    start = load_params(args)
    if args.jobs is not None and not (1 <= args.jobs <= 64):
        raise InputError(f"--jobs must be within 1..64, got {args.jobs}")
    if not (0.0 < args.delay_max <= 2.0):
        raise InputError(f"--delay-max must be within (0, 2] s, got {args.delay_max}")
    if not (0.0 < args.delay_step <= args.delay_max):
        raise InputError(f"--delay-step must be within (0, --delay-max], got {args.delay_step}")
    if not (0.0 <= args.skip <= 600.0):
        raise InputError(f"--skip must be within 0..600 s, got {args.skip}")
    if args.max_evals < 0:
        raise InputError(f"--max-evals must be >= 0, got {args.max_evals}")
    paths = [Path(x) for x in args.logs]
    for path in paths:
        if not path.is_file():
            raise InputError(f"{path}: no such file")
    jobs = min(args.jobs or default_jobs(), len(paths) * 8)
    out = Path(args.output) if args.output else Path("strapnav_out") / f"{paths[0].stem}_tuned.toml"
    if out.suffix.lower() != ".toml":
        raise InputError(f"-o {out}: the params file must end in .toml")
    from ..paths import refuse_overwrite
    from .replay import params_path

    refuse_overwrite([("LOG", pth) for pth in paths] + [("--params", args.params and params_path(args.params))],
                     [("-o", out)])
    held = _withhold(paths, start, args) if args.holdout else None
    res = tune([k for _, k, _ in held] if held else paths, start, tunables=_names(args.fit, "tunables"), sources=_names(args.sources, "sources"),
               fit_delay=not args.no_delay, fit_soft_iron=not args.no_soft_iron, delay_max_s=args.delay_max, delay_step_s=args.delay_step,
               motion=args.motion, jobs=jobs, skip_s=args.skip, max_evals=args.max_evals,
               imu=args.imu, gps=args.gps, mag=args.mag, joint=args.joint,
               progress=lambda m: note(m, args.quiet))
    for line in res.lines():
        print(line)
    if held:
        _holdout_report(held, res)
    if res.refused:
        raise InputError(f"the fitted parameters are less likely than the start (innovation NLL "
                         f"{res.nll_start:.1f} -> {res.nll_end:.1f}); nothing written to {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    res.params.save(out, header=res.header())
    print(f"wrote {out}")
    return 0


def _withhold(paths: list[Path], start, args: argparse.Namespace) -> list:  # noqa: ANN001 - FilterParams
    """(log, log without the withheld fixes, their mask) per path (``--holdout``)."""
    from ..holdout import withhold
    from ..io import open_log

    out = []
    for path in paths:
        log = open_log(path, imu=args.imu, gps=args.gps, quiet=args.quiet, mag=args.mag)
        try:
            kept, mask = withhold(log, start)
        except InputError as exc:
            raise InputError(f"{path}: --holdout: {str(exc).removeprefix('holdout: ')}") from None
        log.meta.setdefault("path", str(path))
        out.append((log, kept, mask))
    return out


def _holdout_report(held: list, res) -> None:  # noqa: ANN001 - TuneResult
    """Each log's withheld fixes against the start and the fitted parameters: the
    predicted fix's horizontal RMS, forward filter and smoothed (:mod:`strapnav.holdout`)."""
    from .. import api
    from ..holdout import score

    print("withheld GPS fixes (left out of the fit): horizontal RMS of fix - predicted fix [m], "
          "filter / smoothed")
    for log, kept, mask in held:
        runs = [(f"{which} {kind}", api.replay(kept, params, smooth=smooth))
                for which, params in (("start", res.start), ("fitted", res.params))
                for kind, smooth in (("filter", False), ("smoothed", True))]
        sc = {s.name: s.pred_horiz_rms_m for s in score(log, mask, runs, onboard=False).scores}
        name = Path(log.meta.get("path", "log")).name
        a, b = (sc.get("start filter"), sc.get("start smoothed")), (sc.get("fitted filter"), sc.get("fitted smoothed"))
        if None in a or None in b:
            print(f"  {name}: not scored (no solution at the withheld fixes)")
            continue
        print(f"  {name}: {int(mask.sum())} fixes; start {a[0]:.3f} / {a[1]:.3f}, fitted {b[0]:.3f} / {b[1]:.3f}")
        worse = [f"{kind} {x:.3f} -> {y:.3f} m" for kind, x, y in (("filter", a[0], b[0]), ("smoothed", a[1], b[1]))
                 if y > x]
        if worse:
            print(f"warning: {name}: the fitted parameters predict the withheld fixes worse than the start "
                  f"({', '.join(worse)})")
