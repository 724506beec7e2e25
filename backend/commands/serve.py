"""``pipg serve``: run the service (FastAPI under uvicorn).

Bound to an address other hosts can reach, the service refuses to start without an operator
token: otherwise anyone on the network could create sessions (and so obtain expert tokens that
approve probe targets). ``--insecure-open-sessions`` starts it anyway, with a warning, for a
network where that is acceptable.
"""

from __future__ import annotations

import argparse
import logging

from backend.commands.arg_types import port, positive_int
from backend.exposure import check_exposure

log = logging.getLogger(__name__)


#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "serve"
HELP = "run the service (HTTP API, WebRTC headset link, jobs)"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=port, default=8000, help="TCP port (default 8000)")
    p.add_argument("--data-dir", default=None, help="where sessions are stored (default $PIPG_DATA_DIR or ./pipg-data)")
    p.add_argument(
        "--webrtc-loopback",
        action="store_true",
        default=None,
        help="offer 127.0.0.1 ICE candidates, for clients on this machine (needed where lo is the only "
        "interface; $PIPG_WEBRTC_LOOPBACK=1)",
    )
    p.add_argument("--max-upload-mb", type=float, default=None, help="largest capture upload (default 512)")
    p.add_argument("--max-jobs", type=positive_int, default=None, help="registrations running at once (default 2)")
    p.add_argument("--ice-server", action="append", default=None, help="STUN/TURN URL (repeatable; default none)")
    p.add_argument(
        "--operator-token",
        default=None,
        help="require this bearer token to create sessions ($PIPG_OPERATOR_TOKEN; default: open, allowed only "
        "on a loopback address)",
    )
    p.add_argument(
        "--insecure-open-sessions",
        action="store_true",
        help="serve a non-loopback address without an operator token: anyone who reaches it may create sessions",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from backend.settings import MIB, Settings

    settings = Settings.from_env(
        args.data_dir,
        webrtc_loopback=args.webrtc_loopback,
        max_upload_bytes=None if args.max_upload_mb is None else int(args.max_upload_mb * MIB),
        max_concurrent_jobs=args.max_jobs,
        ice_servers=None if args.ice_server is None else tuple(args.ice_server),
        operator_token=args.operator_token,
    )
    check_exposure(args.host, settings.operator_token, args.insecure_open_sessions)
    import uvicorn

    from backend.app import create_app

    print(f"PIPG service on http://{args.host}:{args.port} (data in {settings.data_dir.resolve()})", flush=True)
    # A bounded graceful shutdown: open event streams would otherwise hold it up until their job ends.
    uvicorn.run(
        create_app(settings),
        host=args.host,
        port=args.port,
        log_level="info" if args.verbose else "warning",
        timeout_graceful_shutdown=5,
    )
    return 0
