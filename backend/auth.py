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

Besides a session's own two tokens, the operator (or, on a server without an operator token,
the holder of the session's own expert token) may issue *named* tokens: one per person, with a
name and a role, stored the same way (:func:`authenticate_issuer`). The audit log records the
person behind every decision: a named token's name, or the role for the session's own tokens.
The name comes only from the token: a named token cannot issue tokens, and the client name
below is recorded apart from it.

Requests may also name the client program in ``X-PIPG-Client`` (:func:`client_name`);
decisions record it in the audit log.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass
from typing import Annotated, Literal

from fastapi import Depends, Header, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from backend.storage import Actor, Storage
from pipeline.spec import SessionRole

Role = SessionRole
RoleRequirement = Literal[SessionRole, "any"]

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
    """Who is calling: the session whose token was presented, that token's role and its person.

    Attributes:
        name: The person a named token was issued to; the role itself for the session's own tokens.
        named: True for a named token (:meth:`Storage.issue_token`), False for the session's own.
    """

    session_id: str
    role: Role
    name: str
    named: bool = False

    def actor(self, client: str | None = None) -> Actor:
        """The caller as the audit log records it, with the request's ``X-PIPG-Client`` name."""
        return Actor(self.role, self.name, client)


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
    principal: Principal | None = None
    if hashes is not None:
        # Compare against both so that the time taken does not depend on which matched.
        is_headset = hmac.compare_digest(digest, hashes["headset"])
        is_expert = hmac.compare_digest(digest, hashes["expert"])
        if is_headset or is_expert:
            role: Role = "headset" if is_headset else "expert"
            principal = Principal(session_id, role, role)
        else:
            # Looked up by digest: a digest of a random 256-bit token leaks nothing through timing.
            named = storage.find_named_token(digest)
            if named is not None and named.session_id == session_id:
                principal = Principal(session_id, named.role, named.name, named=True)
    if principal is None:
        if storage.find_token(digest) is None:
            raise _unauthorized("unknown bearer token")
        # A valid token, so saying whether the session exists reveals nothing to a stranger.
        if hashes is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no such session {session_id}")
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this token belongs to another session")
    if required != "any" and principal.role != required:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN, f"this endpoint needs the {required} token, not the {principal.role} token"
        )
    return principal


#: The person recorded for the operator token, which names no one.
OPERATOR = Actor("operator", "operator")


def _is_operator(expected: str, token: str) -> bool:
    return hmac.compare_digest(token_digest(token), token_digest(expected))


def authenticate_issuer(storage: Storage, operator_token: str | None, session_id: str, token: str | None) -> Actor:
    """Check that ``token`` may issue named tokens for ``session_id``; returns the issuer.

    The issuer vouches for the name, so it must be someone the service already trusts with
    the session: the operator (who created it) where the server has an operator token, else the
    holder of the session's own expert token (the credential its creator received). A named token
    never issues: its holder could otherwise give a token any name, themselves included.

    Raises:
        HTTPException: 401 (missing or unknown token), 403 (not an issuer), 404 (no such session).
    """
    if not token:
        raise _unauthorized(MISSING_TOKEN)
    if operator_token is not None:
        if _is_operator(operator_token, token):
            if storage.get_session(session_id) is None:
                raise HTTPException(status.HTTP_404_NOT_FOUND, f"no such session {session_id}")
            return OPERATOR
        if storage.find_token(token_digest(token)) is None:
            raise _unauthorized("unknown bearer token")
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this server issues named tokens only with the operator token")
    who = authenticate(storage, session_id, token, "expert")
    if who.named:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"a named token cannot issue tokens (this one is {who.name!r}'s); ask whoever holds "
            "the session's own expert token",
        )
    return who.actor()


def check_operator(expected: str | None, token: str | None) -> None:
    """Gate for session creation: a no-op when no operator token is configured."""
    if expected is None:
        return
    if not token:
        raise _unauthorized(
            "this server requires the operator token to create sessions (send 'Authorization: Bearer <operator token>')"
        )
    if not _is_operator(expected, token):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "wrong operator token")


def require_operator(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]
) -> Actor:
    """A FastAPI dependency for the operator's endpoints (the records of deleted sessions).

    Raises:
        HTTPException: 403 on a server without an operator token (nobody is the operator there:
            such records are read on the server, ``pipg audit``) or for a wrong token; 401 without one.
    """
    expected: str | None = request.app.state.settings.operator_token
    if expected is None:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "this server has no operator token, so it serves no operator records; start it with "
            "--operator-token, or read them where the data lives with 'pipg audit'",
        )
    token = credentials.credentials if credentials else None
    if not token:
        raise _missing_token(request)
    if not _is_operator(expected, token):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this endpoint needs the operator token")
    return OPERATOR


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
    x_pipg_client: str | None = Header(
        None,
        alias=CLIENT_HEADER,
        description="the calling program, for the audit log",
        # Documented only: the check below answers 400 with the rule, not a 422.
        json_schema_extra={"pattern": f"^{CLIENT_NAME.pattern}$"},
    ),
) -> str | None:
    """A FastAPI dependency: the request's ``X-PIPG-Client`` name (None if not sent).

    Raises:
        HTTPException: 400 for a name that is not 1-64 printable characters starting with a letter or digit.
    """
    if x_pipg_client is None:
        return None
    name = x_pipg_client.strip()
    if not CLIENT_NAME.fullmatch(name):
        raise HTTPException(
            status.HTTP_400_BAD_REQUEST,
            f"{CLIENT_HEADER} must be 1 to 64 characters (letters, digits, space and ._:/()+-), "
            f"starting with a letter or digit; got {x_pipg_client[:80]!r}",
        )
    return name


def require_issuer(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]
) -> Actor:
    """A FastAPI dependency: the issuer of a named token for the route's ``{session_id}``
    (:func:`authenticate_issuer`; the route adds the client name). It needs only the request and the
    bearer token, so the API's routes run it before they read the body."""
    token = credentials.credentials if credentials else None
    if not token:
        raise _missing_token(request)
    return authenticate_issuer(
        _storage(request), request.app.state.settings.operator_token, request.path_params["session_id"], token
    )
