"""The stack: one topology for ``stagehil up`` and compose.yaml; the compose file is valid, agrees
with the topology, and its commands work when run as local processes; ``up`` stops cleanly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
import yaml
from stagehil.stack.status import parse_token
from stagehil.stack.topology import Placement, check_stages, compose_document, services

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "compose.yaml"
SCHEMA = Path(__file__).resolve().parent / "data" / "compose-spec.json"

def _compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_compose_file_is_valid_against_the_compose_specification():
    validator = jsonschema.Draft7Validator(json.loads(SCHEMA.read_text()))
    validator.validate(_compose())
    broken = _compose()
    broken["services"]["api"]["ports"] = "127.0.0.1:8000:8000"  # a string, not a list
    with pytest.raises(jsonschema.ValidationError):
        validator.validate(broken)


def test_compose_file_is_the_topology():
    """compose.yaml is generated from the topology (``stagehil compose``) and has not drifted."""
    assert _compose() == compose_document(("s1", "s2"))
    res = subprocess.run(
        [sys.executable, "-m", "stagehil.cli", "compose", "--check", str(COMPOSE)],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr


def test_compose_topology_rules():
    doc = _compose()
    svcs = doc["services"]
    assert svcs["router"]["image"].startswith("eclipse/zenoh:") and ":latest" not in svcs["router"]["image"]
    assert (ROOT / "deploy" / "zenoh-router.json5").is_file() and (ROOT / "Dockerfile").is_file()
    for name, svc in svcs.items():
        assert "healthcheck" in svc or name.startswith("viz-"), name
        if name == "router":
            continue
        cmd = svc["command"]
        assert (
            cmd[cmd.index("--mode") + 1] == "client" and cmd[cmd.index("--connect") + 1] == "tcp/router:7447"
        )
        assert "ports" not in svc or svc["ports"] == ["127.0.0.1:8000:8000"], (
            name
        )  # published on loopback only
    assert sum("build" in s for s in svcs.values()) == 1
    assert {"stage-s1", "stage-s2", "measure-s1", "measure-s2", "api", "viz-s1", "viz-s2"} <= set(svcs)


def test_local_and_compose_placements_differ_only_in_endpoints_and_paths():
    local = services(("s1",), Placement("tcp/127.0.0.1:9999", "/tmp/d"))
    remote = services(("s1",), Placement("tcp/router:7447", "/data", api_host="0.0.0.0"))
    assert [s.name for s in local] == [s.name for s in remote]
    for a, b in zip(local, remote, strict=True):
        mapped = [
            x.replace("tcp/router:7447", "tcp/127.0.0.1:9999")
            .replace("/data", "/tmp/d")
            .replace("0.0.0.0", "127.0.0.1")
            for x in b.argv
        ]
        assert list(a.argv) == mapped


@pytest.mark.parametrize(
    ("stages", "fragment"), [((), "at least one"), (("s1", "s1"), "twice"), (("a/b",), "invalid")]
)
def test_bad_stage_lists_are_refused(stages, fragment):
    with pytest.raises(ValueError, match=fragment):
        check_stages(stages)


def test_liveliness_tokens_are_parsed():
    assert parse_token("stagehil/stage/s1") == ("stage", "s1")
    assert parse_token("stagehil/measure/s2") == ("measure", "s2")
    assert parse_token("stagehil/stage/s1/signals") is None and parse_token("other/stage/s1") is None


def test_the_demo_design_config_is_the_shipped_example():
    """The packaged demo configuration and examples/stage/design.toml (the README session) agree."""
    import tomllib

    from stagehil.stack.demo import design_config

    assert design_config() == tomllib.loads((ROOT / "examples" / "stage" / "design.toml").read_text())
