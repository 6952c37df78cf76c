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
                        "parameters predict them, log by log. When GPS position terms were fitted, fit "
                        "again with them held at the start and write whichever of the two predicts "
                        "them best; if neither beats the start, write nothing (exit 2)")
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
    tunables = _names(args.fit, "tunables")

    def fit(names: list[str]):  # noqa: ANN202 - TuneResult
        return tune([k for _, k, _ in held] if held else paths, start, tunables=names,
                    sources=_names(args.sources, "sources"), fit_delay=not args.no_delay,
                    fit_soft_iron=not args.no_soft_iron, delay_max_s=args.delay_max, delay_step_s=args.delay_step,
                    motion=args.motion, jobs=jobs, skip_s=args.skip, max_evals=args.max_evals,
                    imu=args.imu, gps=args.gps, mag=args.mag, joint=args.joint,
                    progress=lambda m: note(m, args.quiet))

    res = fit(tunables)
    for line in res.lines():
        print(line)
    if res.refused:
        raise InputError(f"the fitted parameters are less likely than the start (innovation NLL "
                         f"{res.nll_start:.1f} -> {res.nll_end:.1f}); nothing written to {out}")
    header = ""
    if held:
        res, header = _holdout_choice(held, res, tunables, fit, out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res.params.save(out, header=res.header() + header)
    print(f"wrote {out}")
    return 0


#: the GPS position error model: what the one-step likelihood fits from how well
#: consecutive fixes agree, which need not say how far the receiver wanders over seconds
GPS_POSITION_TERMS = ("gps.pos_scale", "gps.bias_sigma_h", "gps.bias_sigma_v", "gps.bias_tau_s")
WITHOUT_GPS = "fitted without the GPS position terms"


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


def _holdout_scores(held: list, sets: list, cache: dict | None = None) -> list[list[tuple[float, float]]]:
    """Per (name, params) of ``sets``, per log: the predicted fix's horizontal RMS at the
    withheld fixes, (filter, smoothed). All sets are scored on the same fixes: those
    before the first re-initialisation of any of their runs on that log. A set whose
    runs re-initialise more than a second before another set's gets inf on that log
    (it diverged where the other did not). ``cache`` keeps the runs by (log, name)
    between calls, so a set scored again is not replayed again."""
    from .. import api
    from ..holdout import first_reinit_s, score

    cache = {} if cache is None else cache
    out: list[list[tuple[float, float]]] = [[] for _ in sets]
    for j, (log, kept, mask) in enumerate(held):
        runs = []
        for k, (name, params) in enumerate(sets):
            if (j, name) not in cache:
                cache[(j, name)] = [api.replay(kept, params, smooth=smooth) for smooth in (False, True)]
            runs += [(f"{k} filter", cache[(j, name)][0]), (f"{k} smoothed", cache[(j, name)][1])]
        until = [min(first_reinit_s(runs[2 * k][1]), first_reinit_s(runs[2 * k + 1][1])) for k in range(len(sets))]
        sc = {s.name: s.pred_horiz_rms_m for s in score(log, mask, runs, onboard=False).scores}
        for k in range(len(sets)):
            if until[k] < max(until) - 1.0:
                out[k].append((float("inf"), float("inf")))
            else:
                out[k].append((sc.get(f"{k} filter", float("nan")), sc.get(f"{k} smoothed", float("nan"))))
    return out


def _pooled(held: list, scores: list[tuple[float, float]]) -> float:
    """One figure for a parameter set: the RMS over every log's withheld fixes of the
    filter's and the smoothed prediction errors, both counted (inf if any is missing)."""
    import math

    num = den = 0.0
    for (_, _, mask), (f, s) in zip(held, scores, strict=True):
        if not (math.isfinite(f) and math.isfinite(s)):
            return math.inf
        n = float(mask.sum())
        num += n * (f * f + s * s) / 2.0
        den += n
    return math.sqrt(num / den) if den else math.inf


def _holdout_report(held: list, sets: list, cache: dict) -> list[list[tuple[float, float]]]:
    """Print each log's withheld-fix figures for each (name, params) of ``sets``; returns
    the scores, per set (:func:`_holdout_scores`, with its run ``cache``)."""
    import math

    all_scores = _holdout_scores(held, sets, cache)
    print("withheld GPS fixes (left out of the fit): horizontal RMS of fix - predicted fix [m], "
          "filter / smoothed")

    def fig(v: tuple[float, float]) -> str:
        if math.isinf(v[0]):
            return "diverged (its filter re-initialises before the others')"
        return f"{v[0]:.3f} / {v[1]:.3f}"

    for k, (log, _, mask) in enumerate(held):
        name = Path(log.meta.get("path", "log")).name
        figs = "; ".join(f"{label} {fig(sc[k])}" for (label, _), sc in zip(sets, all_scores, strict=True))
        print(f"  {name}: {int(mask.sum())} withheld; {figs}")
    if len(held) > 1:
        print("  all logs: " + "; ".join(f"{label} {_pooled(held, sc):.3f}" for (label, _), sc
                                         in zip(sets, all_scores, strict=True)))
    return all_scores


def _holdout_choice(held: list, res, tunables: list[str], fit, out: Path):  # noqa: ANN001, ANN202
    """``--holdout``: (the fit to write, a line for its file's header). The likelihood
    cannot see how far the receiver wanders over seconds, so when the fit took GPS
    position terms (and other terms too) it is run again with those held at the start,
    and of the two, the one that predicts the withheld fixes best (pooled over the logs,
    filter and smoothed) is written, if it predicts them at least as well as the start.
    Otherwise nothing is written (an :class:`InputError`, as for a fit less likely than
    its start)."""
    import math

    sets = [("start", res.start), ("fitted", res.params)]
    cache: dict = {}
    scores = _holdout_report(held, sets, cache)
    start_score, fit_score = _pooled(held, scores[0]), _pooled(held, scores[1])
    if not math.isfinite(start_score):
        print("the withheld fixes could not be scored with the start parameters: the fit is written unchecked")
        return res, "\n--holdout: the withheld GPS fixes could not be scored with the start parameters"
    full = (res, (f"\n--holdout: the withheld GPS fixes, predicted fix RMS {start_score:.3f} m at the start, "
                  f"{fit_score:.3f} m fitted"))
    gps = [t for t in tunables if t in GPS_POSITION_TERMS]
    if not gps or len(gps) == len(tunables):
        if fit_score <= start_score:
            return full
        raise InputError(f"the fitted parameters predict the withheld GPS fixes worse than the start "
                         f"({start_score:.3f} -> {fit_score:.3f} m); nothing written to {out}")
    worse = fit_score > start_score
    print(f"the fit predicts the withheld fixes {'worse' if worse else 'better'} than the start "
          f"({start_score:.3f} -> {fit_score:.3f} m): fitting again with {', '.join(gps)} held at the start"
          f"{'' if worse else ' to compare'}")
    res2 = fit([t for t in tunables if t not in GPS_POSITION_TERMS])
    for line in res2.lines():
        print(line)
    if res2.refused:
        if not worse:
            print(f"the fit without {', '.join(gps)} is less likely than the start: writing the full fit")
            return full
        raise InputError(f"the fit without {', '.join(gps)} is less likely than the start; nothing written to {out}")
    scores2 = _holdout_report(held, [*sets, (WITHOUT_GPS, res2.params)], cache)
    start_score, fit_score, alt_score = (_pooled(held, sc) for sc in scores2)
    if alt_score > start_score and fit_score > start_score:
        raise InputError(f"neither fit predicts the withheld GPS fixes better than the start ({start_score:.3f} m; "
                         f"fitted {fit_score:.3f}, {WITHOUT_GPS} {alt_score:.3f}); nothing written to {out}")
    if fit_score <= alt_score:
        why = (f"the full fit predicts the withheld GPS fixes best ({fit_score:.3f} m, against {start_score:.3f} m "
               f"at the start and {alt_score:.3f} m {WITHOUT_GPS}: {', '.join(gps)})")
        print(f"{why}; writing it")
        return res, f"\n--holdout: {why}"
    why = (f"the {WITHOUT_GPS} ({', '.join(gps)}) predicts the withheld GPS fixes best ({alt_score:.3f} m, "
           f"against {start_score:.3f} m at the start and {fit_score:.3f} m fitted with them)")
    print(f"{why}; writing it")
    return res2, f"\n--holdout: {why}"
