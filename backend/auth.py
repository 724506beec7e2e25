"""Bearer tokens of the two session roles and the FastAPI dependencies that check them.

Each session has a headset token and an expert token, generated once at creation
(``pipg_`` + ``secrets.token_urlsafe(32)``: 256 random bits; the prefix keeps a token
from starting with ``-``, which a command line would read as an option) and returned
only then. The store keeps their SHA-256 digests: a leaked database does not leak
usable tokens, and a plain hash suffices (unlike passwords) because the tokens are
random, not guessable. Digests are compared with :func:`hmac.compare_digest`.

Rules (documented in docs/protocol.md):

- no ``Authorization: Bearer`` header, or a token no session has: **401**;
- a valid token of another session, or of the wrong role: **403**;
- a valid token, but the session or job does not exist: **404**.

Requests may also name the client program in ``X-PIPG-Client`` (:func:`client_name`);
decisions record it in the audit log.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from typing import Literal

from fastapi import Depends, Header, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from backend.storage import Storage

Role = Literal["headset", "expert"]
RoleRequirement = Literal["headset", "expert", "any"]

#: The OpenAPI security scheme; ``auto_error=False`` so that we answer 401 ourselves, with our message.
bearer_scheme = HTTPBearer(auto_error=False, description="A session's headset or expert token")


#: Every token starts with this, never with "-" (``--token <T>`` must not look like an option).
TOKEN_PREFIX = "pipg_"

#: ``X-PIPG-Client``: a short name of the calling program, for the audit log.
CLIENT_HEADER = "X-PIPG-Client"
CLIENT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9 ._:/()+-]{0,63}")


def new_token() -> str:
    """A fresh random bearer token: ``pipg_`` and 43 URL-safe characters (256 random bits)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def token_digest(token: str) -> str:
    """SHA-256 hex digest of a token, the form in which tokens are stored."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class Principal:
    """Who is calling: the session whose token was presented and that token's role."""

    session_id: str
    role: Role


MISSING_TOKEN = "missing bearer token (send 'Authorization: Bearer <token>')"


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, message, headers={"WWW-Authenticate": "Bearer"})


def _missing_token(request: Request) -> HTTPException:
    """401 for a request without a bearer token, naming the scheme it sent instead, if any."""
    sent = request.headers.get("authorization", "").split()
    if not sent:
        return _unauthorized(MISSING_TOKEN)
    if sent[0].lower() == "bearer":
        return _unauthorized("the bearer token is empty (send 'Authorization: Bearer <token>')")
    return _unauthorized(f"expected 'Authorization: Bearer <token>', not the {sent[0]!r} scheme")


def authenticate(storage: Storage, session_id: str, token: str | None, required: RoleRequirement) -> Principal:
    """Check ``token`` against ``session_id``'s tokens and the role ``required``.

    Raises:
        HTTPException: 401 (missing or unknown token), 403 (other session, wrong role) or
            404 (a valid token, but no such session).
    """
    if not token:
        raise _unauthorized(MISSING_TOKEN)
    digest = token_digest(token)
    hashes = storage.session_token_hashes(session_id)
    role: Role | None = None
    if hashes is not None:
        # Compare against both so that the time taken does not depend on which matched.
        is_headset = hmac.compare_digest(digest, hashes["headset"])
        is_expert = hmac.compare_digest(digest, hashes["expert"])
        role = "headset" if is_headset else "expert" if is_expert else None
    if role is None:
        if storage.find_token(digest) is None:
            raise _unauthorized("unknown bearer token")
        # A valid token, so saying whether the session exists reveals nothing to a stranger.
        if hashes is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no such session {session_id}")
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this token belongs to another session")
    if required != "any" and role != required:
        raise HTTPException(status.HTTP_403_FORBIDDEN, f"this endpoint needs the {required} token, not the {role} token")
    return Principal(session_id, role)


def check_operator(expected: str | None, token: str | None) -> None:
    """Gate for session creation: a no-op when no operator token is configured."""
    if expected is None:
        return
    if not token:
        raise _unauthorized("this server requires the operator token to create sessions "
                            "(send 'Authorization: Bearer <operator token>')")  # fmt: skip
    if not hmac.compare_digest(token_digest(token), token_digest(expected)):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "wrong operator token")


def _storage(request: Request) -> Storage:
    return request.app.state.pipg.storage


def require_role(required: RoleRequirement):
    """A FastAPI dependency returning the :class:`Principal` of a request, checked against ``required``.

    The session is the route's ``{session_id}``, or the owner of its ``{job_id}``
    (404 for an unknown job, but only after the token proved valid at all, so that
    probing job ids without a token reveals nothing).
    """

    def dependency(
        request: Request, credentials: HTTPAuthorizationCredentials | None = Depends(bearer_scheme)
    ) -> Principal:
        storage = _storage(request)
        token = credentials.credentials if credentials else None
        params = request.path_params
        if "session_id" in params:
            session_id = params["session_id"]
        elif "job_id" in params:
            job = storage.get_job(params["job_id"])
            if job is None:
                if not token:
                    raise _missing_token(request)
                if storage.find_token(token_digest(token)) is None:
                    raise _unauthorized("unknown bearer token")
                raise HTTPException(status.HTTP_404_NOT_FOUND, f"no job {params['job_id']}")
            session_id = job.session_id
        else:  # a programming error: the dependency was put on a route without a session
            raise RuntimeError(f"require_role on {request.url.path}, which has no session_id or job_id")
        if not token:
            raise _missing_token(request)
        return authenticate(storage, session_id, token, required)

    dependency.__name__ = f"require_{required}"
    return dependency


def client_name(
    x_pipg_client: str | None = Header(None, alias=CLIENT_HEADER, description="the calling program, for the audit log"),
) -> str | None:
    """A FastAPI dependency: the request's ``X-PIPG-Client`` name (None if not sent).

    Raises:
        HTTPException: 400 for a name that is not 1-64 printable characters starting with a letter or digit.
    """
    if x_pipg_client is None:
        return None
    name = x_pipg_client.strip()
    if not CLIENT_NAME.fullmatch(name):
        raise HTTPException(status.HTTP_400_BAD_REQUEST,
                            f"{CLIENT_HEADER} must be 1 to 64 characters (letters, digits, space and ._:/()+-), "
                            f"starting with a letter or digit; got {x_pipg_client[:80]!r}")  # fmt: skip
    return name
