"""What every route needs: the service's parts (``app.state``) and the bearer-token check."""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from stagehil.api.jobs import DesignJobs, MeasurementJobs
from stagehil.api.schemas import ErrorOut
from stagehil.api.settings import Settings
from stagehil.api.store import Store

_bearer = HTTPBearer(auto_error=False, description="STAGEHIL_API_TOKEN, when the server has one")


@dataclass
class Service:
    """The running service's parts, shared by the routes."""

    settings: Settings
    store: Store
    designs: DesignJobs
    measurements: MeasurementJobs
    session: object  # the zenoh.Session


def service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(service)]
Limit = Annotated[int, Query(ge=1, le=500)]  # the page size of a listing
Offset = Annotated[int, Query(ge=0, le=2**62)]  # the rows of a listing skipped before its page


def require_token(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """401 without a bearer token, 403 with a wrong one (only when the server has a token)."""
    token = request.app.state.service.settings.token
    if token is None:
        return
    if credentials is None:
        raise HTTPException(
            401,
            "missing bearer token (Authorization: Bearer <token>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not secrets.compare_digest(credentials.credentials.encode(), token.encode()):
        raise HTTPException(403, "invalid bearer token")


AUTH_RESPONSES: dict = {
    400: {"model": ErrorOut, "description": "the request body cannot be parsed"},
    401: {"model": ErrorOut, "description": "missing bearer token"},
    403: {"model": ErrorOut, "description": "invalid bearer token"},
    422: {"model": ErrorOut, "description": "invalid request (the message names the field)"},
}


def error(status: int, description: str) -> dict:
    """An OpenAPI ``responses`` entry of an error."""
    return {status: {"model": ErrorOut, "description": description}}
