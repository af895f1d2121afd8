"""The service's settings: one validated object, from the environment and then the command line.

Environment variables (the command line wins where both are given):

- ``STAGEHIL_API_DATA``: data directory (the SQLite catalog and the dataset files);
- ``STAGEHIL_API_CONNECT``: Zenoh endpoints to connect to, comma separated;
- ``STAGEHIL_API_ZENOH_MODE``: ``peer`` (default) or ``client`` (behind a Zenoh router);
- ``STAGEHIL_API_WORKERS``: design worker processes;
- ``STAGEHIL_API_MAX_UPLOAD_BYTES``: upload size limit (default 64 MiB);
- ``STAGEHIL_API_TOKEN``: if set, every route except ``/health`` and the OpenAPI docs needs
  ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

DEFAULT_MAX_UPLOAD_BYTES = 64 * 1024 * 1024


class SettingsError(ValueError):
    """Invalid settings; the message names the setting (option or environment variable)."""


class Settings(BaseModel):
    """Everything the service needs to start. Units: bytes, seconds."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)  # 0: any free port (tests read it from the log)
    data_dir: Path = Path("stagehil-api-data")
    connect: tuple[str, ...] = ()  # Zenoh endpoints, e.g. tcp/127.0.0.1:7447
    listen: tuple[str, ...] = ()  # Zenoh endpoints to listen on (rarely needed)
    zenoh_mode: Literal["peer", "client"] = "peer"  # behind a router: client
    workers: int = Field(2, ge=1, le=64)  # design worker processes
    max_upload_bytes: int = Field(DEFAULT_MAX_UPLOAD_BYTES, ge=1)
    token: str | None = None  # bearer token; None = no authentication
    measure_timeout_s: float = Field(900.0, gt=0)  # per experiment
    stage_query_timeout_s: float = Field(3.0, gt=0)  # liveliness and status queries of GET /stages

    @field_validator("token")
    @classmethod
    def _token(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            return None  # STAGEHIL_API_TOKEN= (empty) means no token
        return value

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for ep in value:
            if "/" not in ep or not ep.split("/", 1)[1]:
                raise ValueError(f"Zenoh endpoint {ep!r} must look like tcp/127.0.0.1:7447")
        return value

    @property
    def db_path(self) -> Path:
        return self.data_dir / "catalog.sqlite3"


_ENV = {
    "data_dir": "STAGEHIL_API_DATA",
    "connect": "STAGEHIL_API_CONNECT",
    "zenoh_mode": "STAGEHIL_API_ZENOH_MODE",
    "workers": "STAGEHIL_API_WORKERS",
    "max_upload_bytes": "STAGEHIL_API_MAX_UPLOAD_BYTES",
    "token": "STAGEHIL_API_TOKEN",
}


_OPTION = {"data_dir": "--data", "zenoh_mode": "--mode"}


def load_settings(
    overrides: Mapping[str, Any] | None = None, env: Mapping[str, str] | None = None
) -> Settings:
    """Settings from ``env`` (default ``os.environ``), then ``overrides`` (the command line; None
    values are ignored). Raises SettingsError naming the offending option or variable."""
    env = os.environ if env is None else env
    values: dict[str, Any] = {}
    origin: dict[str, str] = {}
    for field, var in _ENV.items():
        if var in env:
            raw = env[var]
            values[field] = (
                tuple(e.strip() for e in raw.split(",") if e.strip()) if field == "connect" else raw
            )
            origin[field] = var
    for field, value in (overrides or {}).items():
        if value is not None and not (field in ("connect", "listen") and not value):
            values[field] = tuple(value) if field in ("connect", "listen") else value
            origin[field] = _OPTION.get(field, f"--{field.replace('_', '-')}")
    try:
        return Settings(**values)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = str(first["loc"][0]) if first["loc"] else "settings"
        raise SettingsError(
            f"{origin.get(field, field)}: {first['msg']} (got {first.get('input')!r})"
        ) from None
