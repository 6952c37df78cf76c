"""``strapnav`` command line: parsing and exit codes only (contract: docs/contracts.md).

Each sub-command lives in ``strapnav.commands.<name>`` and provides ``HELP`` (one
line), ``add_arguments(parser)`` and ``run(args) -> int``. Input errors
(:class:`strapnav.errors.InputError`) become one line on stderr and exit code 2;
anything else is an internal error (exit code 1).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import textwrap
from collections.abc import Sequence

from . import __version__
from .errors import InputError

COMMANDS = ("replay", "info", "report", "export", "batch", "sim", "live", "stream", "tune", "allan")


DESCRIPTION = (
    "Reprocess ArduPilot DataFlash (.bin), MAVLink telemetry (.tlog) and PX4 (.ulg) logs, or a "
    "live MAVLink link, with a GPS/IMU strapdown navigation filter: a trajectory with 1-sigma "
    "uncertainties, side by side with the autopilot's own estimate."
)
EPILOG = (
    "Run 'strapnav COMMAND --help' for a command's options. With no LOG, 'strapnav replay' runs "
    "the demo flight.\n"
    "Output columns, units, time base and exit codes (0 ok, 2 bad input, 1 internal error) are "
    "described in the README ('Output CSV') and docs/contracts.md. From Python: import strapnav "
    "(open_log, replay, Solution.to_pandas)."
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse's own code)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    def wrap(text: str) -> str:
        return "\n".join(textwrap.fill(para, 78) for para in text.split("\n"))

    parser = _Parser(prog="strapnav", description=wrap(DESCRIPTION), epilog=wrap(EPILOG),
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"strapnav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        modname = f"{__package__}.commands.{name}"
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:  # a command not built yet
            if exc.name == modname:
                continue
            raise
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        p.add_argument("--quiet", "-q", action="store_true", help="no progress or summary on stderr")
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        msg = " ".join(str(exc).split())
        print(f"strapnav {args.command}: error: {msg}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"strapnav {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
