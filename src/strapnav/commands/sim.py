"""``strapnav sim``: simulate a flight and write a MAVLink .tlog plus its truth CSV."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..errors import InputError
from ..progress import note

HELP = "simulate a flight: write a MAVLink .tlog and a truth CSV"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="multirotor",
                        choices=("multirotor", "fixedwing", "outage"),
                        help="flight to simulate (default multirotor)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="flight length in seconds (default: 180 multirotor/outage, 240 fixedwing)")  # fmt: skip
    parser.add_argument("--imu-rate", type=float, default=200.0, metavar="HZ",
                        help="IMU rate, 50-400 Hz (default 200)")  # fmt: skip
    parser.add_argument("--gps-rate", type=float, default=5.0, metavar="HZ",
                        help="GPS rate, 1-10 Hz (default 5)")  # fmt: skip
    parser.add_argument("--outage", type=float, nargs=2, default=None, metavar=("START", "END"),
                        help="GPS outage, seconds after the start (outage scenario: 90 120)")  # fmt: skip
    parser.add_argument("--no-mag", action="store_true", help="no magnetometer")
    parser.add_argument("--no-baro", action="store_true", help="no barometer")
    mg = parser.add_argument_group("magnetometer errors and wind")
    mg.add_argument("--mag-hard-iron-pct", type=float, default=None, metavar="PCT",
                    help="hard iron of exactly PCT %% of the field, random direction "
                         "(default: 0.02 gauss per axis, random)")  # fmt: skip
    mg.add_argument("--mag-hard-iron", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="hard iron in body axes [gauss] (overrides --mag-hard-iron-pct)")  # fmt: skip
    mg.add_argument("--mag-soft-iron", type=float, nargs=6, default=None,
                    metavar=("XX", "YY", "ZZ", "XY", "XZ", "YZ"),
                    help="symmetric soft-iron matrix S in m_b = S m + hard iron (default identity)")  # fmt: skip
    mg.add_argument("--mag-disturbance", type=float, nargs=3, default=None,
                    metavar=("DEG", "START", "DURATION"),
                    help="magnetic disturbance: a compass heading error of DEG from START for "
                         "DURATION seconds (e.g. 30 14 20)")  # fmt: skip
    mg.add_argument("--mag-failure", type=float, nargs=2, default=None, metavar=("TIME", "DEG"),
                    help="magnetometer failure: from TIME seconds on the sensor reads as if "
                         "rotated by DEG about body z (a persisting heading step)")  # fmt: skip
    mg.add_argument("--mag-lag", type=float, default=0.0, metavar="S",
                    help="magnetometer latency: each sample is stamped S seconds (0-0.5) after "
                         "the attitude it was taken at, as ArduPilot's compass records are")  # fmt: skip
    mg.add_argument("--mag-noise-gm", type=float, nargs=2, default=None, metavar=("SIGMA", "TAU"),
                    help="time-correlated magnetometer error per axis: a Gauss-Markov process of "
                         "SIGMA gauss and correlation time TAU seconds (e.g. 0.01 2)")  # fmt: skip
    mg.add_argument("--wind", type=float, nargs=2, default=None, metavar=("NORTH", "EAST"),
                    help="wind (air-mass velocity) in m/s, fixed wing only; the aircraft crabs "
                         "into it once airborne")  # fmt: skip
    parser.add_argument("-o", "--output", required=True, metavar="OUT.tlog", help="tlog to write")
    parser.add_argument("--truth", default=None, metavar="TRUTH.csv",
                        help="truth CSV (default: OUT_truth.csv next to the tlog)")  # fmt: skip
    parser.add_argument("--truth-rate", type=float, default=10.0, metavar="HZ",
                        help="rows per second in the truth CSV (default 10; 0 = every IMU sample)")  # fmt: skip


def default_truth_path(tlog: Path) -> Path:
    return tlog.with_name(tlog.stem + "_truth.csv")


def run(args: argparse.Namespace) -> int:
    from ..sim import SimErrors, simulate

    out = Path(args.output)
    truth = Path(args.truth) if args.truth else default_truth_path(out)
    for p in (out, truth):
        if not p.parent.is_dir():
            raise InputError(f"{p}: directory {p.parent} does not exist")
    from ..paths import refuse_overwrite

    if out.resolve() == truth.resolve():
        raise InputError(f"{out}: the tlog and the truth CSV must be different files")
    refuse_overwrite([], [("-o", out), ("--truth", truth)])
    if args.truth_rate < 0:
        raise InputError(f"--truth-rate must be >= 0, got {args.truth_rate:g}")
    errors = SimErrors(
        mag_hard_iron_pct=args.mag_hard_iron_pct,
        mag_hard_iron_b=tuple(args.mag_hard_iron) if args.mag_hard_iron else None,
        mag_soft_iron=tuple(args.mag_soft_iron) if args.mag_soft_iron else None,
        **({} if args.mag_disturbance is None else dict(
            mag_disturbance_deg=args.mag_disturbance[0], mag_disturbance_start_s=args.mag_disturbance[1],
            mag_disturbance_duration_s=args.mag_disturbance[2])),
        **({} if args.mag_failure is None else dict(
            mag_failure_s=args.mag_failure[0], mag_failure_deg=args.mag_failure[1])),
        **({} if args.mag_noise_gm is None else dict(
            mag_gm_sigma=args.mag_noise_gm[0], mag_gm_tau_s=args.mag_noise_gm[1])),
    )  # fmt: skip
    if args.mag_disturbance is not None and args.mag_disturbance[0] == 0.0:
        raise InputError("--mag-disturbance: the heading error DEG must not be 0")
    t0 = time.perf_counter()
    res = simulate(
        args.scenario,
        seed=args.seed,
        duration_s=args.duration,
        imu_rate_hz=args.imu_rate,
        gps_rate_hz=args.gps_rate,
        outage=tuple(args.outage) if args.outage else None,
        with_mag=not args.no_mag,
        with_baro=not args.no_baro,
        errors=errors,
        wind_ne=tuple(args.wind) if args.wind else (0.0, 0.0),
        mag_lag_s=args.mag_lag,
    )
    try:
        nbytes = res.write_tlog(out)
        rows = res.write_truth_csv(truth, rate_hz=args.truth_rate or None)
    except OSError as exc:
        raise InputError(f"{exc.filename or out}: cannot write ({exc.strerror})") from exc
    dt = time.perf_counter() - t0
    note(f"strapnav sim: {res.truth.description}; {len(res.log.imu)} IMU samples, "
         f"{len(res.log.gps)} GPS fixes ({dt:.1f} s)", args.quiet)  # fmt: skip
    note(f"strapnav sim: wrote {out} ({nbytes / 1e6:.2f} MB)", args.quiet)
    note(f"strapnav sim: wrote {truth} ({rows} rows)", args.quiet)
    return 0
