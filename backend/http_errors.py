"""Error answers that the framework would otherwise get wrong: bounded validation errors, a correct
``Allow`` on 405, and a static-files mount that leaves ``/api`` to the API.

Why each exists:

- FastAPI's validation answer echoes the offending input: 20 MB in, 20 MB out. Ours keeps what
  says what is wrong (``loc``, ``msg``, ``type``, ``ctx``), trimmed, and at most
  :data:`MAX_ISSUES` of them.
- Starlette's 405 names the methods of the first route matching the path only, so a path with
  GET and DELETE routes would claim to allow one of them.
- A mount at ``/`` matches every path, so an API path asked with the wrong method fell through
  to the console's files (a 404 page, or index.html) instead of the API's 405 or 404.
- Starlette's body limit answers a body whose Content-Length is over the limit in plain text,
  whatever the app answered; the API answers JSON (:class:`JsonTooLarge`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

from fastapi.routing import iter_route_contexts
from starlette.datastructures import MutableHeaders
from starlette.middleware.body_limit import MAX_BODY_SIZE_SCOPE_KEY
from starlette.routing import BaseRoute, Match, Mount, compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: Validation issues reported per answer; the rest are counted in a last entry.
MAX_ISSUES = 20
#: Characters kept of any text taken from the request (a field name, a message quoting a value).
MAX_TEXT = 200

#: The API's path prefix, which the console's static files never answer.
API_PREFIX = "/api"


def _trim(text: str) -> str:
    return text if len(text) <= MAX_TEXT else f"{text[:MAX_TEXT]}... ({len(text)} characters)"


def _scalar(value: Any) -> Any:
    """A ``ctx`` value as JSON: numbers and booleans as they are (non-finite ones by name), anything else as
    trimmed text."""
    if value is None or isinstance(value, (bool, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    return _trim(str(value))


def validation_issues(errors: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The framework's validation errors as answered (:class:`backend.schemas.ValidationIssue`): no ``input``."""
    issues: list[dict[str, Any]] = []
    for e in errors[:MAX_ISSUES]:
        issue: dict[str, Any] = {
            "loc": [p if isinstance(p, int) else _trim(str(p)) for p in e.get("loc", ())],
            "msg": _trim(str(e.get("msg", ""))),
            "type": str(e.get("type", "")),
        }
        ctx = e.get("ctx")
        if isinstance(ctx, Mapping):
            # A validator's exception is already the message ("Value error, <its text>").
            ctx = {k: v for k, v in ctx.items() if not (k == "error" and str(v) in issue["msg"])}
            if ctx:
                issue["ctx"] = {_trim(str(k)): _scalar(v) for k, v in ctx.items()}
        issues.append(issue)
    if len(errors) > MAX_ISSUES:
        issues.append({"loc": [], "msg": f"and {len(errors) - MAX_ISSUES} more problems", "type": "too_many_errors"})
    return issues


def allowed_methods(routes: Sequence[BaseRoute], path: str) -> list[str]:
    """Every method that some route allows on ``path`` (for ``Allow``), included routers' routes too."""
    methods: set[str] = set()
    for route in iter_route_contexts(routes):
        if route.methods and route.path and compile_path(route.path)[0].match(path):
            methods |= set(route.methods)
    return sorted(methods)


class ConsoleMount(Mount):
    """The console's static files at ``/``, except under :data:`API_PREFIX` (left to the API's 404 and 405)."""

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        path = scope.get("path", "")
        if path == API_PREFIX or path.startswith(API_PREFIX + "/"):
            return Match.NONE, {}
        return super().matches(scope)


def too_large_message(limit: int | None) -> str:
    return f"the request body exceeds the limit of {limit} bytes for this endpoint"


class JsonTooLarge:
    """ASGI middleware: a plain-text 413 from the framework's body limit becomes the API's JSON error."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        replaced = False

        async def send_json(message: Message) -> None:
            nonlocal replaced
            if message["type"] == "http.response.start" and message["status"] == 413:
                headers = MutableHeaders(raw=list(message.get("headers", [])))
                if headers.get("content-type", "").startswith("text/plain"):
                    body = json.dumps({"detail": too_large_message(scope.get(MAX_BODY_SIZE_SCOPE_KEY))}).encode()
                    headers["content-type"] = "application/json"
                    headers["content-length"] = str(len(body))
                    await send({**message, "headers": headers.raw})
                    await send({"type": "http.response.body", "body": body, "more_body": False})
                    replaced = True
                    return
            if replaced:  # the plain-text body, already answered
                return
            await send(message)

        await self.app(scope, receive, send_json)
