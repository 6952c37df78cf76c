"""strapnav live: fuse a MAVLink telemetry link as it arrives."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError

HELP = "fuse live MAVLink telemetry (udpin:HOST:PORT, udpout:, tcp:, serial) into the solution"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .replay import add_filter_arguments

    p.add_argument("connection", metavar="CONNECTION",
                   help="udpin:HOST:PORT (udpin:PORT listens on 127.0.0.1), udpout:HOST:PORT, "
                        "tcp:HOST:PORT, tcpin:HOST:PORT, or a serial device (with --baud); on udpout: "
                        "and tcp: live sends its heartbeat first, as a ground station does")
    p.add_argument("--baud", type=int, metavar="BPS", help="serial baud rate (default 57600)")
    p.add_argument("-o", "--output", metavar="OUT.csv", help="solution CSV, written as rows become final (created with the first row: "
                        "a session without rows leaves none)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (Ctrl-C or SIGTERM also ends cleanly: rows flushed, summary, exit 0)")
    p.add_argument("--sysid", type=int, metavar="N", help="vehicle system id (default: first autopilot seen)")
    p.add_argument("--imu", type=int, metavar="N", help="IMU instance (default: primary)")
    p.add_argument("--gps", type=int, metavar="N", help="GPS instance (default: primary)")
    p.add_argument("--mag", type=int, metavar="N",
                   help="magnetometer instance (default: the chosen IMU's own, else the primary)")
    p.add_argument("--forward", metavar="URL",
                   help="publish the fused state as MAVLink to URL (e.g. udpout:127.0.0.1:14551)")
    p.add_argument("--forward-format", choices=("gpi", "odometry"), default="gpi",
                   help="GLOBAL_POSITION_INT+ATTITUDE (default) or ODOMETRY")
    p.add_argument("--forward-sysid", type=int, default=250, metavar="N", help="system id for --forward (250)")
    p.add_argument("--forward-compid", type=int, default=197, metavar="N", help="component id for --forward (197)")
    p.add_argument("--forward-rate", type=float, default=10.0, metavar="HZ", help="--forward rate (10 Hz)")
    p.add_argument("--heartbeat-timeout", type=float, default=30.0, metavar="S",
                   help="give up when no vehicle heartbeat arrives within S seconds (30)")
    p.add_argument("--link-timeout", type=float, default=3.0, metavar="S",
                   help="report the link lost after S seconds of silence (3); a closed tcp: connection "
                        "or a vanished serial device is reopened")
    p.add_argument("--idle-exit", type=float, metavar="S",
                   help="end the session after S seconds of silence, counted from the start while nothing "
                        "has arrived (default: keep waiting). A session that received no MAVLink message "
                        "exits 2")
    p.add_argument("--no-request", action="store_true", help="do not ask the vehicle for message rates")
    p.add_argument("--signing-key", metavar="KEY",
                   help="MAVLink 2 signing key (64 hex digits or a passphrase): sign, and verify incoming")
    p.add_argument("--allow-unsigned", action="store_true", help="with --signing-key, still accept unsigned packets")
    p.add_argument("--status", action="store_true", help="show the status line even when stderr is not a terminal")
    add_filter_arguments(p)


def run(args: argparse.Namespace) -> int:
    from ..io.live import parse_connection, signing_key
    from ..paths import refuse_overwrite
    from .replay import load_params, params_path, parse_origin, soft_iron_note

    # a bad CONNECTION or --forward fails here, before the filter's imports (about 1 s)
    parse_connection(args.connection, args.baud)
    if args.forward:
        parse_connection(args.forward)
    refuse_overwrite([("--params", args.params and params_path(args.params)),
                      ("CONNECTION", args.connection if Path(args.connection).exists() else None)],
                     [("-o", args.output)])
    params = load_params(args)
    for name in ("duration", "heartbeat_timeout", "link_timeout", "idle_exit", "forward_rate"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise InputError(f"--{name.replace('_', '-')} must be > 0, got {v}")
    for name in ("sysid", "forward_sysid"):
        v = getattr(args, name)
        if v is not None and not (1 <= v <= 255):
            raise InputError(f"--{name.replace('_', '-')} must be within 1..255, got {v}")
    from ..pipeline.live import LiveConfig, LiveSession

    cfg = LiveConfig(
        connection=args.connection, baud=args.baud, output=args.output, duration_s=args.duration,
        sysid=args.sysid, imu=args.imu, gps=args.gps, mag=args.mag, rate_hz=args.rate, params=params,
        origin_llh=parse_origin(args.origin), forward=args.forward, forward_sysid=args.forward_sysid,
        forward_compid=args.forward_compid, forward_format=args.forward_format,
        forward_rate_hz=args.forward_rate, heartbeat_timeout_s=args.heartbeat_timeout,
        link_timeout_s=args.link_timeout, idle_exit_s=args.idle_exit,
        key=signing_key(args.signing_key) if args.signing_key else None,
        allow_unsigned=args.allow_unsigned, request=not args.no_request, quiet=args.quiet,
        status=True if args.status else None,
    )
    from .._jit import COMPILE_NOTICE, will_compile
    from ..ekf.step import fuse
    from ..progress import note

    if will_compile(fuse):  # the filterpy engine's steps compile at the first samples
        note(COMPILE_NOTICE, args.quiet)
    si = soft_iron_note(params)
    if si:
        note(si, args.quiet)
    return LiveSession(cfg).run()
