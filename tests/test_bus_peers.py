"""Duplicate, unreachable and dead peers, with real processes over Zenoh on loopback: a second
service with a live id is refused (exit 2, naming where the first runs), unreachable endpoints
are reported as such, and a SIGKILLed stage is reported gone within 3 s (the bus lease) by a
waiting client and by the measurement service."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from stagehil import bus
from stagehil.measure.client import StageClient, StageError
from zenoh_helpers import (
    REPO,
    client_session,
    free_port,
    query,
    start_listening,
    start_service,
    stop_all,
    wait_alive,
)

pytestmark = pytest.mark.slow


def _cli(*args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stagehil.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _wait_log(path, fragment: str, timeout: float = 30.0) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = path.read_text() if path.exists() else ""
        if fragment in text:
            return text
        time.sleep(0.1)
    raise AssertionError(f"{fragment!r} not in {path}: {text}")


def _stage_and_measure(tmp_path, sid: str, *stage_flags: str):
    """Stage ``sid`` (``stagehil stage run`` with ``stage_flags``) and its measurement service
    (data in ``tmp_path/data``), each listening on a loopback port: ``(stage, port, measure, port)``."""
    stage, p_stage = start_listening(
        lambda p: ("stage", "run", "--id", sid, *stage_flags, "--listen", f"tcp/127.0.0.1:{p}"),
        tmp_path / "stage.log",
    )
    try:
        measure, p_measure = start_listening(
            lambda p: (
                "measure", "serve", "--stage", sid, "--data", str(tmp_path / "data"),
                "--listen", f"tcp/127.0.0.1:{p}", "--connect", f"tcp/127.0.0.1:{p_stage}",
            ),
            tmp_path / "measure.log",
        )  # fmt: skip
    except BaseException:
        stop_all([stage])
        raise
    return stage, p_stage, measure, p_measure


def test_a_second_service_with_a_live_id_is_refused(tmp_path):
    stage, p_stage, measure, p_measure = _stage_and_measure(tmp_path, "d1")
    try:
        with client_session(p_stage, p_measure) as session:
            wait_alive(session, bus.stage_key("d1"))
            wait_alive(session, bus.measure_key("d1"))
        res = _cli("stage", "run", "--id", "d1", "--connect", f"tcp/127.0.0.1:{p_stage}")
        assert res.returncode == 2, res.stderr
        assert res.stderr.startswith(
            "stagehil stage run: error: stage d1 is already running on the bus (host "
        )
        assert f"pid {stage.pid}, listening on tcp/127.0.0.1:{p_stage})" in res.stderr, res.stderr
        res = _cli(
            "measure",
            "serve",
            "--stage",
            "d1",
            "--data",
            str(tmp_path / "d2"),
            "--connect",
            f"tcp/127.0.0.1:{p_measure}",
        )
        assert res.returncode == 2, res.stderr
        assert "measurement service of stage d1 is already running on the bus" in res.stderr, res.stderr
        assert f"pid {measure.pid}, listening on tcp/127.0.0.1:{p_measure})" in res.stderr, res.stderr
        with client_session(p_stage) as session:  # the first ones run on, undisturbed
            assert query(session, bus.stage_cmd_key("d1", "status"))["pid"] == stage.pid
    finally:
        stop_all([measure, stage])


def test_unreachable_endpoints_and_unreachable_services_are_reported(tmp_path):
    dead = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    res = _cli("measure", "frd", "--stage", "s1", "--connect", dead, "--out", str(tmp_path / "frd.npz"))
    assert res.returncode == 1, res.stderr
    assert res.stderr.strip() == (
        f"stagehil measure frd: error: cannot reach the connect endpoint(s) ({dead}: Connection refused)"
    ), res.stderr
    serve = ("measure", "serve", "--stage", "q", "--data", str(tmp_path))
    alone = start_service(*serve, log_path=tmp_path / "alone.log")
    listen = f"tcp/127.0.0.1:{free_port()}"
    unlinked = start_service(*serve, "--connect", dead, "--listen", listen, log_path=tmp_path / "dead.log")
    lonely_stage = start_service("stage", "run", "--id", "w", log_path=tmp_path / "stage.log")
    try:
        what = "measurement service of stage q"
        _wait_log(tmp_path / "alone.log", f"{what}: no listen and no connect endpoint: no other process")
        _wait_log(tmp_path / "dead.log", f"{what}: cannot reach connect endpoint {dead}: Connection refused")
        _wait_log(tmp_path / "stage.log", "stage w: no listen and no connect endpoint: no other process")
    finally:
        stop_all([alone, unlinked, lonely_stage])


def test_a_sigkilled_stage_is_reported_gone_within_3_s(tmp_path):
    """A paced stage (so that experiments take wall time) is SIGKILLed while the measurement
    service runs a scan on it and a client in this process waits for an experiment."""
    stage, p_stage, measure, p_measure = _stage_and_measure(tmp_path, "k1", "--paced")
    try:
        with client_session(p_stage, p_measure) as session:
            wait_alive(session, bus.stage_key("k1"))
            wait_alive(session, bus.measure_key("k1"))
            job = query(session, bus.measure_key("k1", "cmd/spectra"), {"name": "scan"})["job"]
            client = StageClient(session, "k1")
            outcome: dict = {}

            def wait_for_scan() -> None:
                try:
                    client.run("scan", {}, timeout_s=120)
                except StageError as exc:
                    outcome["error"], outcome["t"] = str(exc), time.monotonic()

            waiter = threading.Thread(target=wait_for_scan)
            waiter.start()
            deadline = time.monotonic() + 60
            while query(session, bus.stage_cmd_key("k1", "status"))["state"] != "running":
                assert time.monotonic() < deadline
                time.sleep(0.1)
            time.sleep(0.5)
            os.kill(stage.pid, signal.SIGKILL)
            killed = time.monotonic()
            while True:
                status = query(session, bus.measure_key("k1", "cmd/status"))
                entry = next(j for j in status["jobs"] if j["job"] == job)
                if entry["state"] != "running":
                    service_s = time.monotonic() - killed
                    break
                assert time.monotonic() - killed < 30, entry
                time.sleep(0.05)
            waiter.join(30)
            client.close()
        client_s = outcome["t"] - killed
        print(f"gone after {client_s:.2f} s (client), {service_s:.2f} s (service)")
        assert outcome["error"].startswith("stage k1 is gone during scan-"), outcome
        assert entry["state"] == "failed" and entry["error"].startswith("stage k1 is gone during scan-"), (
            entry
        )
        assert status["stage_alive"] is False
        assert client_s < 3.0 and service_s < 3.0
    finally:
        stop_all([measure, stage])


def test_measure_serve_takes_its_queue_bound_from_the_command_line(tmp_path):
    measure, port = start_listening(
        lambda p: ("measure", "serve", "--stage", "mq", "--data", str(tmp_path), "--max-queued", "3",
                   "--listen", f"tcp/127.0.0.1:{p}"),
        tmp_path / "measure.log",
    )  # fmt: skip
    try:
        with client_session(port) as session:
            wait_alive(session, bus.measure_key("mq"))
            status = query(session, bus.measure_key("mq", "cmd/status"))
        assert status["ok"] and status["max_queued"] == 3, status
    finally:
        stop_all([measure])
