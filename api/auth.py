"""Bearer-token access control, and who the caller is.

Tokens are configured as client name → secret (`Settings.tokens`); the presented token is
compared against every configured one with `hmac.compare_digest`, without stopping at the
first match, so timing reveals neither a token nor which client it belongs to. Tokens are
never logged: the error names only the scheme. With authentication off (the default on a
loopback bind) the caller names itself with the ``X-Scanrig-Client`` header.
"""
from __future__ import annotations

import hmac
import re
from dataclasses import dataclass

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.deps import get_settings
from api.errors import ApiError
from api.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="a token from SCANRIG_TOKENS")
_CLIENT = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._@:-]{0,63}$")


@dataclass(frozen=True)
class Caller:
    """Who is calling: the token's client name, or a self-declared name without auth."""

    name: str
    authenticated: bool


def _unauthorized(message: str) -> ApiError:
    return ApiError(401, "unauthorized", message, "header.authorization",
                    headers={"WWW-Authenticate": "Bearer"})


def match_token(presented: str, settings: Settings) -> str | None:
    """The client name whose token equals `presented`, else None (constant time per token)."""
    given = presented.encode()
    found = None
    for name, secret in settings.tokens.items():
        if hmac.compare_digest(given, secret.get_secret_value().encode()):
            found = name
    return found


def get_caller(request: Request, settings: Settings = Depends(get_settings),
               credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> Caller:
    """FastAPI dependency: the authenticated caller (401 when a token is needed and wrong)."""
    if not settings.auth_enabled:
        claimed = request.headers.get("x-scanrig-client", "")
        host = request.client.host if request.client else "unknown"
        return Caller(claimed if _CLIENT.match(claimed) else f"anonymous@{host}", False)
    if credentials is None:
        raise _unauthorized("this service needs 'Authorization: Bearer <token>'")
    name = match_token(credentials.credentials, settings)
    if name is None:
        raise _unauthorized("the bearer token is not valid")
    return Caller(name, True)
