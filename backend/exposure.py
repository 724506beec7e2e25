"""Which addresses other hosts can reach, and the refusal to open session creation to them.

The service answers ``POST /api/sessions`` to anyone unless it has an operator token, and a
session's creator receives its expert token, which approves probe targets. So an open service
must listen on loopback only; ``--insecure-open-sessions`` is the explicit way past that.
"""

from __future__ import annotations

import logging

from pipeline.errors import PipgError
from pipeline.netaddr import is_loopback

log = logging.getLogger(__name__)


def check_exposure(host: str, operator_token: str | None, insecure_open_sessions: bool) -> None:
    """Refuse open session creation on an address other hosts can reach, unless explicitly allowed.

    Raises:
        PipgError: ``host`` is not loopback, there is no operator token, and no ``--insecure-open-sessions``.
    """
    if operator_token is not None or is_loopback(host):
        return
    if not insecure_open_sessions:
        raise PipgError(
            f"refusing to serve {host} without an operator token: anyone who can reach it could create "
            "sessions. Set --operator-token (or $PIPG_OPERATOR_TOKEN), bind 127.0.0.1, or pass "
            "--insecure-open-sessions to accept that"
        )
    log.warning("--insecure-open-sessions: anyone who can reach %s can create sessions", host)


__all__ = ["check_exposure", "is_loopback"]
