"""``pipg headset-sim``: the reference headset, playing the simulator against a running service (SIMULATION)."""

from __future__ import annotations

import argparse

from backend.commands.arg_types import non_negative_int, positive_int

DESCRIPTION = """\
Acts as a headset: simulates a patient and a capture, connects to the service over
WebRTC (first-person and ultrasound video, the 'pipg' data channel), uploads the
capture, requests the registration, prints job progress and the approved targets
(acknowledging each) and streams camera poses. Every image is labelled SIMULATION.
It is the protocol's executable documentation (docs/protocol.md).
"""


#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "headset-sim"
HELP = "run a simulated headset against a PIPG service"


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.capture import POSTURES

    p = sub.add_parser(NAME, help=HELP, description=DESCRIPTION)
    p.add_argument(
        "--server", default="http://127.0.0.1:8000", help="the service's base URL (default http://127.0.0.1:8000)"
    )
    p.add_argument("--session", default=None, help="session id (with --token)")
    p.add_argument("--token", default=None, help="the session's headset token")
    p.add_argument("--create", action="store_true", help="create a session and print its id and both tokens")
    p.add_argument("--operator-token", default=None, help="for --create on a server started with --operator-token")
    p.add_argument("--posture", choices=POSTURES, default="supine", help="the simulated patient's posture")
    p.add_argument("--seed", type=non_negative_int, default=0, help="the same seed gives the same patient and capture")
    p.add_argument("--preset", choices=("small", "default"), default="default", help="simulator preset (small: fast)")
    p.add_argument(
        "--loopback",
        action="store_true",
        help="offer 127.0.0.1 ICE candidates (for a server on this machine run with --webrtc-loopback)",
    )
    p.add_argument(
        "--exit-after-approvals",
        type=positive_int,
        default=None,
        metavar="N",
        help="exit after N distinct approved targets (default: run until Ctrl-C)",
    )
    p.add_argument("--no-register", action="store_true", help="do not request the registration (the expert will)")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of both video tracks (default 10)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from backend.headset_sim import HeadsetSimConfig, run_headset

    config = HeadsetSimConfig(
        server=args.server,
        session_id=args.session,
        token=args.token,
        create=args.create,
        operator_token=args.operator_token,
        posture=args.posture,
        seed=args.seed,
        preset=args.preset,
        loopback=args.loopback,
        exit_after_approvals=args.exit_after_approvals,
        request_registration=not args.no_register,
        fps=args.fps,
    )
    try:
        report = asyncio.run(run_headset(config, out=lambda line: print(line, flush=True)))
    except KeyboardInterrupt:  # the documented way to stop it; the peer is closed by then
        print("stopped (Ctrl-C)", flush=True)
        return 0
    print(f"done: {len(report.approvals)} approved target(s) received and acknowledged", flush=True)
    return 0
