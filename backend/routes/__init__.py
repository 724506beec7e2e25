"""The HTTP API, one router per resource (paths in docs/conventions.md, protocol in docs/protocol.md).

Every router uses :class:`ApiRoute`, which checks the token before the body is read and
documents the errors that every route of its shape answers.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from fastapi import Request
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.security.base import SecurityBase
from fastapi.utils import create_model_field
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from backend.auth import client_name
from backend.schemas import ErrorResponse, UnprocessableResponse

#: A route's ``responses``: extra OpenAPI documentation, per status code, as FastAPI's routes take it.
Responses = dict[int | str, dict[str, Any]]

#: OpenAPI documentation of the errors every authenticated endpoint can answer.
AUTH_ERRORS: Responses = {
    401: {"model": ErrorResponse, "description": "missing or unknown bearer token"},
    403: {"model": ErrorResponse, "description": "a token of another session, or of the wrong role"},
}

#: A write on a full disk (:class:`backend.storage.StorageFull`).
DISK_FULL: Responses = {507: {"model": ErrorResponse, "description": "the server's disk is full: nothing was stored"}}

#: Marks a dependency that authenticates without a bearer-token scheme (so that the OpenAPI
#: schema does not mark its route as needing a token), e.g. the optional operator token.
AUTHENTICATES = "pipg_authenticates"


def authenticates(dependency: Callable[..., Any]) -> Callable[..., Any]:
    """Decorator: ``dependency`` checks the caller, so :class:`ApiRoute` runs it before the body is read."""
    setattr(dependency, AUTHENTICATES, True)
    return dependency


def _walk(dependant: Dependant):
    yield dependant
    for sub in dependant.dependencies:
        yield from _walk(sub)


def _is_auth(d: Dependant) -> bool:
    return getattr(d.call, AUTHENTICATES, False) or any(isinstance(s.call, SecurityBase) for s in d.dependencies)


def _early(d: Dependant) -> bool:
    """Whether ``d`` needs nothing but the request and security schemes (so it can run before the body)."""
    plain = not (d.path_params or d.query_params or d.header_params or d.cookie_params or d.body_params)
    return plain and all(isinstance(s.call, SecurityBase) and not s.dependencies for s in d.dependencies)


async def _run_early(d: Dependant, request: Request) -> None:
    kwargs: dict[str, Any] = {}
    for s in d.dependencies:
        if s.name:
            if s.call is None:
                raise TypeError("an early dependency has no callable")  # _early admits only security schemes
            kwargs[s.name] = await s.call(request)
    if d.request_param_name:
        kwargs[d.request_param_name] = request
    if d.call is None:
        raise TypeError("an early dependency has no callable")  # FastAPI gives every dependency one
    if inspect.iscoroutinefunction(d.call):
        await d.call(**kwargs)
    else:
        await run_in_threadpool(d.call, **kwargs)


class ApiRoute(APIRoute):
    """The API's route: authenticate before the body, and document what every such route answers.

    Why authenticate first: FastAPI reads and parses a JSON body before it resolves any
    dependency, so a stranger's body would be parsed, and its errors answered in detail,
    before the 401. The route's authentication dependencies (those reading a bearer token,
    or marked with :func:`authenticates`) that need nothing but the request run first on
    their own; FastAPI runs them again with the rest (a few SQLite reads; they have no effects).

    The errors added to the OpenAPI schema when the route does not already list them:
    404 for an unknown session (a valid token, an unknown ``{session_id}``); 400 for an
    unreadable body or a malformed ``X-PIPG-Client``; 413 for a body over the limit; and
    a 422 that the route declares with string ``detail`` becomes :class:`UnprocessableResponse`
    when the framework's own validation (a list in ``detail``) can answer it too.
    """

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any):
        super().__init__(path, endpoint, **kwargs)
        self._document_errors()

    def get_route_handler(self) -> Callable[[Request], Any]:
        handler = super().get_route_handler()
        gates = [d for d in self.dependant.dependencies if _is_auth(d) and _early(d)]
        if self.body_field is None or not gates:
            return handler

        async def authenticated_first(request: Request) -> Response:
            for gate in gates:
                await _run_early(gate, request)
            return await handler(request)

        return authenticated_first

    def _document_errors(self) -> None:
        # Copies: the declared entries are often shared between routes (AUTH_ERRORS...).
        self.responses = {code: dict(entry) for code, entry in self.responses.items()}
        modelled: set[int | str] = set()

        def add(code: int, description: str, model: type = ErrorResponse) -> None:
            if code not in self.responses:
                self.responses[code] = {"model": model}
                modelled.add(code)
            entry = self.responses[code]
            known = entry.get("description")
            if not known:
                entry["description"] = description
            elif description not in known:
                entry["description"] = f"{known}; {description}"

        deps = list(_walk(self.dependant))
        authenticated = any(_is_auth(d) for d in deps)
        if authenticated and "{session_id}" in self.path:
            add(404, "no such session (for a valid token)")
        if any(d.call is client_name for d in deps):
            add(400, "a malformed X-PIPG-Client header")
        if self.body_field is not None:
            add(400, "a body that cannot be read as JSON text")
            add(413, "a body over the server's limit")
            declared = self.responses.get(422)
            if declared is not None and declared.get("model") is ErrorResponse:
                declared["model"] = UnprocessableResponse
                modelled.add(422)
        for code in modelled:  # what APIRoute.__init__ made of the declared models, for the added ones
            self.response_fields[code] = create_model_field(
                name=f"Response_{code}_{self.unique_id}", type_=self.responses[code]["model"], mode="serialization"
            )
