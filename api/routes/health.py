"""``GET /health``: liveness of the service (no token needed)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from fastapi import APIRouter
from stagehil.api.deps import ServiceDep
from stagehil.api.schemas import HealthOut

router = APIRouter(tags=["health"])

try:
    VERSION = version("stagehil")
except PackageNotFoundError:  # running from a source tree that is not installed
    VERSION = "unknown"


@router.get("/health", response_model=HealthOut, summary="Service liveness")
def health(svc: ServiceDep) -> HealthOut:
    return HealthOut(
        status="ok", version=VERSION, workers=svc.settings.workers, auth=svc.settings.token is not None
    )
