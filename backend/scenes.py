"""The sessions' 3D scenes behind the service's authentication: where each is served, and scene tickets.

A session's 3D console (:class:`console.server.ConsoleServer`, a viser server) has no
authentication of its own, so it listens on loopback only and the service proxies it
(:mod:`backend.routes.scene`). :class:`SceneRegistry` says which loopback port serves
which session's scene; whoever starts a console in the service's process (``pipg demo``)
registers it there.

A browser cannot put an ``Authorization`` header on a websocket, and the viser client
only takes a URL. So the expert page trades its expert token for a **scene ticket**
(:class:`SceneTickets`) over an authenticated POST and puts only the ticket in the
websocket's URL: random, bound to one session, valid for :data:`TICKET_TTL_S` seconds
and for one connection. Where a URL leaks (logs, history), the ticket is spent or
expired by then; the expert token never appears there.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from backend.exposure import is_loopback

#: Seconds a scene ticket may wait for its websocket: the page uses it at once.
TICKET_TTL_S = 30.0
#: Unspent tickets kept per session; issuing one more drops the oldest (bounded memory).
MAX_TICKETS_PER_SESSION = 8
#: Every ticket starts with this (tells it apart from a session token in a log).
TICKET_PREFIX = "pipgscene_"
#: Scene requests waiting for a slow console, per follower; beyond this the oldest are dropped (a
#: selection is superseded by the next one anyway).
MAX_PENDING_REQUESTS = 64


@dataclass(frozen=True)
class SceneEndpoint:
    """Where one session's viser server listens (always a loopback address)."""

    host: str
    port: int

    @property
    def http_url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return "ws" + self.http_url[len("http") :]


class SceneRegistry:
    """Which loopback port serves which session's 3D scene (thread-safe: the demo fills it from its own thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._endpoints: dict[str, SceneEndpoint] = {}

    def register(self, session_id: str, port: int, host: str = "127.0.0.1") -> SceneEndpoint:
        """Serve ``session_id``'s scene from viser at ``host:port`` (replaces an earlier one).

        Raises:
            ValueError: ``host`` is not a loopback address (the scene would bypass the
                service's authentication), or ``port`` is not a TCP port.
        """
        if not is_loopback(host):
            raise ValueError(
                f"a 3D scene must listen on a loopback address, not {host!r}: the service proxies it "
                "and checks the expert's credential; viser itself checks none"
            )
        if not 0 < port < 65536:
            raise ValueError(f"not a TCP port: {port}")
        endpoint = SceneEndpoint(host, port)
        with self._lock:
            self._endpoints[session_id] = endpoint
        return endpoint

    def unregister(self, session_id: str) -> None:
        """Forget ``session_id``'s scene (its console stopped); a no-op if none."""
        with self._lock:
            self._endpoints.pop(session_id, None)

    def get(self, session_id: str) -> SceneEndpoint | None:
        with self._lock:
            return self._endpoints.get(session_id)


class TicketRefused(Exception):
    """A scene ticket that opens nothing; the message says why (sent as the websocket's close reason)."""


@dataclass(frozen=True)
class _Ticket:
    session_id: str
    expires_at: float


class SceneTickets:
    """Short-lived, single-use tickets for a session's scene websocket.

    Only the tickets' SHA-256 digests are kept (as for session tokens, :mod:`backend.auth`).
    Used from the service's event loop; the lock makes it safe from any thread too.

    Args:
        ttl_s: Seconds a ticket stays valid.
        clock: Monotonic seconds (tests pass their own to expire a ticket without waiting).
    """

    def __init__(self, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.monotonic) -> None:
        if not ttl_s > 0:
            raise ValueError("ttl_s must be positive")
        self.ttl_s = ttl_s
        self._clock = clock
        self._lock = threading.Lock()
        self._tickets: OrderedDict[str, _Ticket] = OrderedDict()  # digest -> ticket, oldest first

    def issue(self, session_id: str) -> str:
        """A fresh ticket for one websocket to ``session_id``'s scene within :attr:`ttl_s` seconds."""
        ticket = TICKET_PREFIX + secrets.token_urlsafe(32)
        now = self._clock()
        with self._lock:
            self._drop_expired(now)
            mine = [d for d, t in self._tickets.items() if t.session_id == session_id]
            for digest in mine[: max(0, len(mine) - MAX_TICKETS_PER_SESSION + 1)]:
                del self._tickets[digest]
            self._tickets[_digest(ticket)] = _Ticket(session_id, now + self.ttl_s)
        return ticket

    def redeem(self, session_id: str, ticket: str | None) -> None:
        """Spend ``ticket`` on ``session_id``'s scene: a ticket opens one connection, whatever the outcome.

        Raises:
            TicketRefused: no ticket, an unknown or spent one, an expired one, or one of another session.
        """
        if not ticket:
            raise TicketRefused("no scene ticket (POST /api/sessions/{id}/scene/tickets with the expert token)")
        now = self._clock()
        with self._lock:
            self._drop_expired(now)
            found = self._tickets.pop(_digest(ticket), None)
        if found is None:
            raise TicketRefused("unknown, expired or already used scene ticket: ask for a new one")
        if not hmac.compare_digest(found.session_id, session_id):
            raise TicketRefused("this scene ticket belongs to another session")

    def __len__(self) -> int:
        with self._lock:
            return len(self._tickets)

    def _drop_expired(self, now: float) -> None:
        # One TTL for all: the oldest ticket expires first.
        while self._tickets:
            digest, first = next(iter(self._tickets.items()))
            if first.expires_at > now:
                break
            del self._tickets[digest]


def _digest(ticket: str) -> str:
    return hashlib.sha256(ticket.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class SceneRequest:
    """The expert page asks its own viewer of the 3D console to select (and frame) a target.

    Attributes:
        seq: Increasing number of the request (per service).
        viewer: The viewer's id, as its panel publishes it to the page.
        plane: The plane to select, or None to clear the selection.
    """

    seq: int
    viewer: str
    plane: str | None


class SceneRequests:
    """Passes the expert page's requests for its viewer to the session's 3D console.

    The page selects a target; the scene must select and frame it for the same person. The console is a
    client of the service, not a server the page can reach, so the service relays: the page posts a
    request, the console follows a stream of them (``GET .../scene/requests``). Nothing is stored: a
    request with no console following reaches nobody, and the page is told so.

    Used on the service's event loop only (the routes that post and follow are coroutines).
    """

    def __init__(self) -> None:
        self._followers: dict[str, set[asyncio.Queue[SceneRequest]]] = {}
        self._seq = 0

    @contextlib.contextmanager
    def follow(self, session_id: str) -> Iterator[asyncio.Queue[SceneRequest]]:
        """A queue that receives ``session_id``'s requests while the ``with`` block lasts."""
        queue: asyncio.Queue[SceneRequest] = asyncio.Queue(MAX_PENDING_REQUESTS)
        self._followers.setdefault(session_id, set()).add(queue)
        try:
            yield queue
        finally:
            followers = self._followers.get(session_id, set())
            followers.discard(queue)
            if not followers:
                self._followers.pop(session_id, None)

    def publish(self, session_id: str, viewer: str, plane: str | None) -> int:
        """Send a request to every console following ``session_id``; returns how many it reached."""
        self._seq += 1
        request = SceneRequest(self._seq, viewer, plane)
        followers = self._followers.get(session_id, set())
        for queue in followers:
            if queue.full():  # a stalled follower: the oldest request is superseded anyway
                queue.get_nowait()
            queue.put_nowait(request)
        return len(followers)

    def following(self, session_id: str) -> int:
        """How many consoles follow ``session_id``'s requests."""
        return len(self._followers.get(session_id, ()))
