"""The one place where exceptions become HTTP errors.

Every error answer has the same JSON body (`api.schemas.ErrorBody`)::

    {"error": "invalid_upload", "message": "cloud.ply: header: vertex count 100000000 needs
     1.2 GB but the body holds 512 bytes", "fields": [{"field": "body", "reason": "..."}]}

Domain code raises `ApiError` subclasses (or its own package's errors, mapped here) and never
builds a response itself.
"""
from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from rig.errors import ConfigError, DeviceError, DeviceTimeout, LimitError, NotConnected

log = logging.getLogger(__name__)


class ApiError(Exception):
    """An error the client can act on.

    Parameters
    ----------
    status : int
        HTTP status.
    code : str
        Short machine-readable name (``"not_found"``, ``"rig_busy"``).
    message : str
        One line for a person.
    field : str, optional
        Where the problem is (``"body.skeleton_a"``, ``"query.limit"``, ``"path.job_id"``).
    """

    def __init__(self, status: int, code: str, message: str, field: str | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status, self.code, self.message, self.field = status, code, message, field
        self.headers = headers


class NotFound(ApiError):
    def __init__(self, what: str, ident: str, field: str | None = None) -> None:
        super().__init__(404, "not_found", f"{what} {ident} does not exist", field)


class Conflict(ApiError):
    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(409, code, message, field)


class InvalidInput(ApiError):
    def __init__(self, message: str, field: str, code: str = "invalid") -> None:
        super().__init__(422, code, message, field)


class TooLarge(ApiError):
    def __init__(self, limit: int) -> None:
        super().__init__(413, "too_large", f"upload exceeds the limit of {limit} bytes", "body")


def _body(code: str, message: str, fields: list[dict[str, str]]) -> dict:
    return {"error": code, "message": message, "fields": fields}


def _respond(status: int, code: str, message: str, field: str | None = None,
             headers: dict[str, str] | None = None) -> JSONResponse:
    fields = [{"field": field, "reason": message}] if field else []
    return JSONResponse(_body(code, message, fields), status_code=status, headers=headers)


def _loc(loc: tuple) -> str:
    return ".".join(str(p) for p in loc)


def _field_error(e: dict) -> dict[str, str]:
    if e.get("type") == "json_invalid":
        # FastAPI puts the character offset where a field would be.
        where = e["loc"][1] if len(e["loc"]) > 1 else "?"
        detail = (e.get("ctx") or {}).get("error", "")
        return {"field": "body", "reason": f"not valid JSON at character {where}: {detail}".rstrip(": ")}
    return {"field": _loc(e["loc"]), "reason": e["msg"]}


def _allowed(request: Request) -> set[str]:
    methods: set[str] = set()
    for route in request.app.routes:
        match, _ = route.matches({**request.scope, "method": "GET"})
        if match != Match.NONE and getattr(route, "methods", None):
            methods |= route.methods
    return methods


def install_error_handlers(app: FastAPI) -> None:
    """Register the exception → response mapping on `app`."""

    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError) -> JSONResponse:
        return _respond(exc.status, exc.code, exc.message, exc.field, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        fields = [_field_error(e) for e in exc.errors()]
        message = "; ".join(f"{f['field']}: {f['reason']}" for f in fields) or "invalid request"
        return JSONResponse(_body("invalid", message, fields), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 400 and "parsing the body" in str(exc.detail):
            return _respond(422, "invalid_json", "the body is not valid JSON", "body")
        if exc.status_code == 405:
            # Starlette names only the first route of the path; list every route's methods.
            headers["Allow"] = ", ".join(sorted(_allowed(request)))
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return _respond(exc.status_code, code, str(exc.detail), None, headers or None)

    @app.exception_handler(LimitError)
    async def _limit(request: Request, exc: LimitError) -> JSONResponse:
        field = {"turntable": "body.turntable_deg", "arm": "body.elevation_deg"}.get(exc.device)
        return _respond(422, "outside_limits", str(exc), field)

    @app.exception_handler(NotConnected)
    async def _not_connected(request: Request, exc: NotConnected) -> JSONResponse:
        return _respond(503, "device_not_connected", str(exc))

    @app.exception_handler(DeviceTimeout)
    async def _timeout(request: Request, exc: DeviceTimeout) -> JSONResponse:
        return _respond(504, "device_timeout", str(exc))

    @app.exception_handler(DeviceError)
    async def _device(request: Request, exc: DeviceError) -> JSONResponse:
        return _respond(502, "device_error", str(exc))

    @app.exception_handler(ConfigError)
    async def _config(request: Request, exc: ConfigError) -> JSONResponse:
        return _respond(500, "rig_config", str(exc))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _respond(500, "internal", f"internal error: {type(exc).__name__}")
