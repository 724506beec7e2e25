"""``pipg check``: validate a capture directory or .zip."""

from __future__ import annotations

import argparse

#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "check"
HELP = "validate a capture directory or .zip"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("capture")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.capture import load_capture

    cap = load_capture(args.capture)
    sim = " (SIMULATION)" if cap.is_simulation else ""
    print(
        f"{args.capture}: valid capture{sim}: {len(cap.views)} views, {len(cap.pointcloud)} points, "
        f"{len(cap.priors)} priors, posture hint {cap.posture_hint or 'none'}"
    )
    return 0
