"""strapnav replay: run the filter over a log and write the solution."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import LOG_FORMATS

HELP = "run the filter over a flight log (default: the demo flight) and write the solution CSV"


def add_instance_arguments(p: argparse.ArgumentParser) -> None:
    """``--imu N``, ``--gps N``, ``--mag N`` (replay, report, export, tune, batch)."""
    p.add_argument("--imu", type=int, metavar="N", help="IMU instance (default: primary)")
    p.add_argument("--gps", type=int, metavar="N", help="GPS instance (default: primary)")
    p.add_argument("--mag", type=int, metavar="N",
                   help="magnetometer instance (default: primary; `strapnav info LOG` lists them)")


def open_chosen_log(path: str | Path, args: argparse.Namespace):  # noqa: ANN201 - SensorLog
    """The log with the instances of :func:`add_instance_arguments`; says which compass
    ``--mag`` gave."""
    from ..io import open_log
    from ..progress import note

    log = open_log(path, imu=args.imu, gps=args.gps, quiet=args.quiet, mag=args.mag)
    if args.mag is not None:
        note(f"magnetometer {log.mag.instance}: {log.mag.source}", args.quiet)
    return log


def demo_log_path() -> Path:
    """The demo flight shipped with the package (see :mod:`strapnav.resources`)."""
    from ..resources import demo_log_path as _demo

    return _demo()


def add_filter_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by the commands that run the filter (replay, live)."""
    p.add_argument("--params", metavar="P.toml",
                   help="filter parameters (TOML file), or the name of a shipped preset: "
                        "multirotor, fixedwing, telemetry_lowrate (data/params/)")
    p.add_argument("--rate", type=float, default=50.0, metavar="HZ",
                   help="rows per second written (default 50); the filter runs the same at any rate")
    p.add_argument("--no-mag", action="store_true", help="do not use the magnetometer")
    p.add_argument("--no-baro", action="store_true", help="do not use the barometer")
    p.add_argument("--gps-delay", type=_gps_delay, metavar="S",
                   help="GPS measurement delay [s] (default: the one the autopilot was configured with, "
                        "else 0); replay, report and export also take 'auto': the delay the log's own "
                        "GPS innovations say, fitted before the run (about 25 filter runs)")
    cal = p.add_mutually_exclusive_group()
    cal.add_argument("--mag-cal", dest="mag_cal", action="store_const", const=True, default=None,
                     help="replay, report, export and batch (their default): fit the magnetometer's horizontal "
                          "soft iron to the log before the run (two smoothed filter runs) and use it where the "
                          "log tells one from none; given, it also replaces a soft iron the --params file holds; "
                          "tune fits it too and writes it to its params file")
    cal.add_argument("--no-mag-cal", dest="mag_cal", action="store_const", const=False,
                     help="do not fit the soft iron: use the --params file's (default none)")
    p.add_argument("--earth-rate", action="store_true",
                   help="add earth rate and Coriolis terms (the seed omits them)")
    p.add_argument("--origin", metavar="LAT,LON,ALT",
                   help="NED origin in degrees and metres (default: the first good GPS fix)")


def _gps_delay(text: str) -> float | str:
    """``--gps-delay`` value: seconds, or ``auto``."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds or 'auto', got {text!r}") from None


def params_path(text: str) -> Path:
    """``--params`` value: a file, else a shipped preset's name (``multirotor``)."""
    from ..resources import preset_path

    p = Path(text)
    if not p.exists():
        preset = preset_path(text)
        if preset is not None:
            return preset
    return p


def load_params(args: argparse.Namespace, delay_from_log: bool = False,
                mag_cal: bool | None = None):  # noqa: ANN201 - FilterParams
    """The filter parameters of the options. ``--gps-delay auto`` is for the caller to
    handle when ``delay_from_log`` (replay: :func:`fit_gps_delay`), refused otherwise;
    so is ``--mag-cal`` when ``mag_cal`` (default: as ``delay_from_log``; batch fits it
    per log)."""
    from ..params import FilterParams, sets_soft_iron

    params = FilterParams()
    if args.params:
        path = params_path(args.params)
        written = FilterParams.read(path)
        params = FilterParams.from_dict(written, where=str(path))
        if getattr(args, "mag_cal", None) is None and sets_soft_iron(written):
            # a params file that sets the soft iron is used as it is: --mag-cal refits
            args.mag_cal = False
            args.soft_iron_from_params = True
    if args.no_mag:
        params.mag.use = False
    if args.no_baro:
        params.baro.use = False
    if args.gps_delay == "auto":
        if not delay_from_log:
            raise InputError("--gps-delay auto: only replay, report and export fit the delay from the log "
                             "before they run (tune fits it anyway; live cannot look ahead); give seconds")
    elif args.gps_delay is not None:
        if not (0.0 <= args.gps_delay <= 2.0):
            raise InputError(f"--gps-delay must be within 0..2 s, got {args.gps_delay}")
        params.gps.delay_s = float(args.gps_delay)
        params.gps.delay_auto = False
    if getattr(args, "mag_cal", None) is True and not (delay_from_log if mag_cal is None else mag_cal):
        raise InputError("--mag-cal: only replay, report, export and batch fit the soft iron from the log "
                         "before they run (live cannot look ahead; `strapnav tune` fits it anyway and writes "
                         "it to its params file, which live takes)")
    if args.earth_rate:
        params.earth_rate = True
    if not (0.0 < args.rate <= 1000.0):
        raise InputError(f"--rate must be within (0, 1000] Hz, got {args.rate}")
    return params.validate()


def fit_gps_delay(log, params, quiet: bool = False):  # noqa: ANN001, ANN201 - SensorLog, FilterParams
    """``--gps-delay auto``: ``params`` with the delay :func:`strapnav.tuning.fit.choose_gps_delay`
    picks for this log (its innovations' fit, or the configured one when the log does not
    call for another); one line on stderr says which."""
    from ..progress import note
    from ..tuning.fit import choose_gps_delay, default_jobs

    note("fitting the GPS delay to this log (--gps-delay auto) ...", quiet)
    choice = choose_gps_delay(log, params, jobs=min(default_jobs(), 4))
    note(choice.message, quiet)
    params.gps.delay_auto = False
    params.gps.delay_s = choice.delay_s
    return params


def fit_mag_cal(log, params, quiet: bool = False, option: str = "--mag-cal"):  # noqa: ANN001, ANN201
    """``--mag-cal``: ``params`` (FilterParams) with the horizontal soft iron
    :func:`strapnav.tuning.magcal.fit_soft_iron` fits to this log (SensorLog), as
    :meth:`~strapnav.tuning.magcal.SoftIronFit.apply` takes it; one line on stderr says
    what the fit found."""
    from ..progress import note
    from ..tuning.magcal import fit_soft_iron

    note(f"fitting the magnetometer's soft iron to this log ({option}) ...", quiet)
    fit = fit_soft_iron(log, params)
    note(fit.message, quiet)
    return fit.apply(params)


def soft_iron_step(args: argparse.Namespace, log, params):  # noqa: ANN001, ANN201 - SensorLog, FilterParams
    """The soft-iron step of replay, report and export: the fit (:func:`wants_mag_cal`),
    or the line saying which soft iron the params hold."""
    from ..progress import note
    from ..tuning.magcal import wants_mag_cal

    choice = getattr(args, "mag_cal", None)
    if wants_mag_cal(choice, log, params):
        return fit_mag_cal(log, params, args.quiet, "--mag-cal" if choice else "--no-mag-cal to skip")
    if log.mag is not None and (si := soft_iron_note(params)):
        note(si, args.quiet)
    elif log.mag is not None and params.mag.use and getattr(args, "soft_iron_from_params", False):
        note("magnetometer: no soft iron (the params file sets none; --mag-cal fits this log's)", args.quiet)
    return params


def soft_iron_note(params) -> str:  # noqa: ANN001 - FilterParams
    """The line replay and live print when the params hold a soft iron (else "")."""
    m = params.mag
    if not (m.use and (m.soft_iron_half_diff or m.soft_iron_xy)):
        return ""
    return (f"magnetometer: the params' soft iron is taken out (half_diff {m.soft_iron_half_diff:+.4f}, "
            f"xy {m.soft_iron_xy:+.4f})")


def parse_origin(text: str | None) -> np.ndarray | None:
    if not text:
        return None
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--origin must be LAT,LON,ALT in degrees and metres, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise InputError(f"--origin out of range: {text!r}")
    return np.array([math.radians(lat), math.radians(lon), alt])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", nargs="?", metavar="LOG",
                   help=f"{LOG_FORMATS} (default: data/demo.tlog)")
    p.add_argument("-o", "--output", metavar="OUT.csv",
                   help="solution CSV, or Parquet when the name ends in .parquet "
                        "(default: strapnav_out/<log name>.csv); never one of the inputs")
    p.add_argument("--plot", metavar="OUT.png", help="also save a plot of the solution")
    add_instance_arguments(p)
    p.add_argument("--engine", choices=("kernel", "filterpy"), default="kernel",
                   help="compiled kernel (default) or the step-by-step filterpy engine")
    p.add_argument("--smooth", action="store_true",
                   help="write the Rauch-Tung-Striebel smoothed solution (uses later data too)")
    p.add_argument("--compare", action="store_true",
                   help="compare with the autopilot's own estimate in the log (CSV + plot); the "
                        "statistics skip the first 30 s and end 1 s before a violent IMU event; refused "
                        "(exit 2, nothing written) when the log has no onboard estimate")
    add_filter_arguments(p)


def run(args: argparse.Namespace) -> int:
    from ..output import summary_lines, write_solution_csv
    from ..pipeline import replay
    from ..progress import Progress, note

    params = load_params(args, delay_from_log=True)
    origin = parse_origin(args.origin)
    log_path = Path(args.log) if args.log else demo_log_path()
    if not args.log and not log_path.exists():
        raise InputError(
            f"{log_path}: demo flight not found; regenerate it with `python scripts/make_demo.py`"
        )
    out = Path(args.output) if args.output else Path("strapnav_out") / f"{log_path.stem}.csv"
    if out.suffix.lower() == ".parquet":
        from ..api import require

        require("pyarrow", "Parquet output")  # before the work, not after
    if args.plot and not args.plot.lower().endswith(".png"):
        raise InputError(f"--plot {args.plot}: only PNG output is supported")
    from ..compare import compare_paths, reference_problem
    from ..paths import refuse_overwrite

    outputs = [("-o", out), ("--plot", args.plot)]
    if args.compare:
        outputs += [("--compare", p) for p in compare_paths(out)]
    refuse_overwrite([("LOG", log_path), ("--params", args.params and params_path(args.params))], outputs)
    log = open_chosen_log(log_path, args)
    if args.compare:
        problem = reference_problem(log)
        if problem is not None:  # checked before anything is written (issue 10, case 8)
            raise InputError(f"{log_path}: --compare: {problem}; nothing written (run without --compare)")
    for w in log.warnings:
        note(f"warning: {w}", args.quiet)
    if log.mag is None and params.mag.use:
        params.mag.use = False
    if args.smooth and args.engine != "kernel":
        raise InputError("--smooth needs --engine kernel")
    from .._jit import COMPILE_NOTICE, will_compile
    from ..ekf.kernel import run_kernel
    from ..ekf.step import fuse

    if will_compile(run_kernel if args.engine == "kernel" else fuse):
        note(COMPILE_NOTICE, args.quiet)
    if args.gps_delay == "auto":
        params = fit_gps_delay(log, params, args.quiet)
    params = soft_iron_step(args, log, params)
    with Progress("filtering", 1.0, quiet=args.quiet) as prog:
        sol = replay(log, params, rate_hz=args.rate, engine=args.engine, origin_llh=origin,
                     progress=prog.update, smooth=args.smooth)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"-o {out}: cannot create folder {out.parent} ({exc.strerror})") from None
    if out.suffix.lower() == ".parquet":
        from ..export import write_parquet
        from ..pipeline.profile import log_specific

        sol.meta.update(log=log, params=log_specific(params, log), rate_hz=args.rate)
        write_parquet(out, sol, log)
    else:
        write_solution_csv(out, sol.t_us, sol.x, sol.sd, sol.flags, sol.origin_llh, sol.gsf)
    for line in summary_lines(sol, log):
        note(line, args.quiet)
    print(f"wrote {out} ({len(sol)} rows)")
    if args.plot:
        _plot(args.plot, sol, log, params)
        print(f"wrote {args.plot}")
    if args.compare:
        from ..compare import run_compare

        for path in run_compare(sol, log, out, quiet=args.quiet):
            print(f"wrote {path}")
    return 0


def _plot(path: str, sol, log, params) -> None:  # noqa: ANN001
    from ..earth import geodetic_to_ned
    from ..plot import plot_solution

    good = log.gps.good(params.gps.min_fix)
    g = log.gps.select(good)
    gps_ned = (g.t_us * 1e-6, geodetic_to_ned(g.llh, sol.origin_llh)) if len(g) else None
    plot_solution(path, sol.t_us * 1e-6, sol.ned, sol.llh, sol.vel_ned, sol.euler, sol.sd,
                  gps_ned=gps_ned, title=Path(log.meta.get("path", "log")).name)
