"""The ``pipg`` command line.

Every command reports bad input as ``error: <message>`` on stderr with exit
status 2, never as a traceback. Commands live one per module in
``backend/commands``; add a new one to :data:`COMMANDS`.

Only the command being run sets up its options: some take their choices from the
pipeline (and so import torch), which ``pipg --help`` or a refused ``pipg serve``
should not wait for.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from pipeline.errors import PipgError

#: Command modules, in the order ``pipg --help`` lists them.
COMMANDS: tuple[str, ...] = (
    "demo",
    "synth",
    "import_",
    "register",
    "bench",
    "serve",
    "audit",
    "headset_sim",
    "check",
    "body",
)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``pipg`` parser.

    Args:
        command: The command about to run: only it gets its options, the others just
            their name and help line (enough for ``pipg --help`` and an invalid-choice
            error). None: every command gets its options.
    """
    parser = argparse.ArgumentParser(
        prog="pipg",
        description="Patient registration and initial probe placement guidance for tele-ultrasound.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"backend.commands.{name}")
        if command is None or command == module.NAME:
            module.register(sub)
        else:
            sub.add_parser(module.NAME, help=module.HELP)
    return parser


def _command_of(argv: Sequence[str]) -> str:
    """The command named on a command line: its first word that is not an option (the
    options before the command take no value), or "" where there is none."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command_of(argv)).parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.func(args))
    except PipgError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an unwritable --out, a full disk, a busy port: the system's words suffice
        where = f": {e.filename}" if e.filename else ""
        print(f"error: {e.strerror or e}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
