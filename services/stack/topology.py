"""One description of the stack, rendered for ``stagehil up`` (local processes on loopback) and for
``compose.yaml`` (containers on a network): which services exist and the ``stagehil`` command
each runs. Pure: no processes, no network.

Per stage ``<id>``: ``stage-<id>`` (the simulated stage), ``measure-<id>`` (its measurement
service, datasets in ``<data>/<id>``) and ``viz-<id>`` (the live rerun recorder, writing
``<data>/recordings/<id>.rrd``); once: ``api`` (the REST design service, catalog in
``<data>/api``). Every service is a Zenoh client of the one router.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from stagehil import bus

ROUTER_IMAGE = "eclipse/zenoh:1.10.2"  # the release of the eclipse-zenoh Python package tested with
PRODUCT_IMAGE = "stagehil:0.1.0"
ROUTER_PORT = 7447
API_PORT = 8000
ROLES = ("stage", "measure", "api", "viz")


@dataclass(frozen=True)
class Service:
    """One process of the stack: ``argv`` are the arguments of the ``stagehil`` command."""

    name: str
    role: str  # one of ROLES
    argv: tuple[str, ...]
    stage: str | None = None


@dataclass(frozen=True)
class Placement:
    """Where the stack runs: the router endpoint the services connect to, the data directory,
    and the address the REST service binds."""

    router: str  # e.g. tcp/127.0.0.1:7447 or tcp/router:7447
    data_dir: str
    api_host: str = "127.0.0.1"
    api_port: int = API_PORT


def check_stages(stages: Sequence[str]) -> tuple[str, ...]:
    """Stage ids, validated (usable in key expressions, unique, at least one)."""
    ids = tuple(stages)
    if not ids:
        raise ValueError("the stack needs at least one stage id")
    for s in ids:
        bus.stage_key(s)  # ValueError naming the bad id
        if not s.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"invalid stage id {s!r}: use letters, digits, '-' and '_'")
    dup = sorted({s for s in ids if ids.count(s) > 1})
    if dup:
        raise ValueError(f"stage id(s) {dup} given twice")
    return ids


def recording_path(data_dir: str, stage: str) -> str:
    """The live recording of stage ``stage`` (``<data>/recordings/<stage>.rrd``)."""
    return f"{data_dir.rstrip('/')}/recordings/{stage}.rrd"


def services(stages: Sequence[str], where: Placement) -> list[Service]:
    """The stack's services in start order (stages first, then what talks to them)."""
    ids = check_stages(stages)
    client = ("--mode", "client", "--connect", where.router)
    data = where.data_dir.rstrip("/")
    out = [Service(f"stage-{s}", "stage", ("stage", "run", "--id", s, *client), s) for s in ids]
    out += [
        Service(
            f"measure-{s}", "measure", ("measure", "serve", "--stage", s, "--data", f"{data}/{s}", *client), s
        )
        for s in ids
    ]
    out.append(
        Service(
            "api",
            "api",
            (
                "api",
                "serve",
                "--host",
                where.api_host,
                "--port",
                str(where.api_port),
                "--data",
                f"{data}/api",
                *client,
            ),
        )
    )
    out += [
        Service(
            f"viz-{s}", "viz", ("viz", "record", "--stage", s, "--out", recording_path(data, s), *client), s
        )
        for s in ids
    ]
    return out


def compose_document(stages: Sequence[str] = ("s1", "s2")) -> dict:
    """The ``compose.yaml`` content (as a dict) for ``stages``: the router from the official image
    with its config file from the repository, the product image for every other service, all of
    them Zenoh clients of ``tcp/router:7447``, data on one named volume, the REST port published
    on 127.0.0.1 only."""
    where = Placement(router=f"tcp/router:{ROUTER_PORT}", data_dir="/data", api_host="0.0.0.0")
    doc: dict = {
        "name": "stagehil",
        "services": {
            "router": {
                "image": ROUTER_IMAGE,
                "command": ["-c", "/etc/zenoh/router.json5"],
                "volumes": ["./deploy/zenoh-router.json5:/etc/zenoh/router.json5:ro"],
                "healthcheck": {
                    "test": ["CMD-SHELL", f"nc -z 127.0.0.1 {ROUTER_PORT} || exit 1"],
                    "interval": "5s",
                    "timeout": "3s",
                    "retries": 10,
                },
                "restart": "unless-stopped",
            }
        },
        "volumes": {"data": {}},
    }
    for svc in services(stages, where):
        entry: dict = {
            "image": PRODUCT_IMAGE,
            "command": list(svc.argv),
            "depends_on": {"router": {"condition": "service_healthy"}},
            "volumes": ["data:/data"],
            "restart": "unless-stopped",
        }
        if svc.role == "stage":
            if svc.stage == stages[0]:
                entry["build"] = "."  # one build of the product image; the others reuse its tag
            entry["healthcheck"] = _status_check(where.router, f"stage/{svc.stage}")
        elif svc.role == "measure":
            entry["depends_on"][f"stage-{svc.stage}"] = {"condition": "service_healthy"}
            entry["healthcheck"] = _status_check(where.router, f"measure/{svc.stage}")
        elif svc.role == "api":
            entry["ports"] = [f"127.0.0.1:{API_PORT}:{API_PORT}"]
            entry["healthcheck"] = {
                "test": [
                    "CMD",
                    "python",
                    "-c",
                    "import urllib.request; "
                    f"urllib.request.urlopen('http://127.0.0.1:{API_PORT}/health', timeout=3)",
                ],
                "interval": "10s",
                "timeout": "5s",
                "retries": 6,
            }
        else:  # viz
            entry["depends_on"][f"stage-{svc.stage}"] = {"condition": "service_healthy"}
        doc["services"][svc.name] = entry
    return doc


def _status_check(router: str, token: str) -> dict:
    return {
        "test": ["CMD", "stagehil", "status", "--mode", "client", "--connect", router, "--require", token],
        "interval": "10s",
        "timeout": "8s",
        "retries": 6,
    }
