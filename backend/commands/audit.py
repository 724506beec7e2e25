"""``pipg audit``: the records of deleted sessions, read where the data lives (JSON or CSV).

The same records as the operator's ``GET /api/deleted-sessions`` endpoints, for a server
without an operator token (which serves them to nobody) or one that is not running.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.errors import PipgError

#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "audit"
HELP = "export a deleted session's record (tombstone and audit log) as JSON or CSV"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        NAME, help=HELP, description="Without SESSION, lists the deleted sessions whose records are kept."
    )
    p.add_argument(
        "session", nargs="?", default=None, help="a deleted session's id (default: list the deleted sessions)"
    )
    p.add_argument(
        "--data-dir", default=None, help="the service's data directory (default $PIPG_DATA_DIR or ./pipg-data)"
    )
    p.add_argument("--format", choices=("json", "csv"), default="json", help="output format (default json)")
    p.add_argument("--out", default=None, help="write to this file (default: standard output)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from backend import retention
    from backend.schemas import DeletedSessionInfo, DeletedSessionList
    from backend.settings import Settings
    from backend.storage import Storage

    settings = Settings.from_env(args.data_dir)
    if not settings.database_path.is_file():
        raise PipgError(f"no PIPG database at {settings.database_path} (pass the service's --data-dir)")
    storage = Storage(settings.data_dir)  # not Storage.open: a running server's staging area is not ours to sweep
    try:
        if args.session is None:
            listing = DeletedSessionList(sessions=[DeletedSessionInfo.of(d) for d in storage.list_deleted_sessions()])
            text = retention.render_list(listing, args.format)
        else:
            record = retention.session_record(storage, args.session)
            if record is None:
                live = storage.get_session(args.session) is not None
                raise PipgError(
                    f"session {args.session} is not deleted; its audit is served at GET /api/sessions/{{id}}/audit"
                    if live
                    else f"no deleted session {args.session}"
                )
            text = retention.render(record, args.format)
    finally:
        storage.close()
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0
