"""Test helpers for the REST service: a real ``stagehil api serve`` (uvicorn) on a loopback port."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import httpx
from zenoh_helpers import REPO, free_port


def start_api(
    data: Path,
    log_path: Path,
    *,
    env: dict[str, str] | None = None,
    args: Sequence[str] = (),
    attempts: int = 5,
    timeout: float = 90.0,
) -> tuple[subprocess.Popen, int]:
    """``python -m stagehil.cli api serve --port P --data DATA ARGS`` in its own process group
    (so a test can kill it and its worker processes); returns once the port accepts connections
    (uvicorn listens only after the application started). Retried on a port race."""
    for _ in range(attempts):
        port = free_port()
        log = open(log_path, "a")  # noqa: SIM115 - the process owns it until it exits
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "stagehil.cli",
                "api",
                "serve",
                "--port",
                str(port),
                "--data",
                str(data),
                *args,
            ],
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                    return proc, port
            except OSError:
                time.sleep(0.1)
        if proc.poll() is None:
            kill_group(proc)
            raise AssertionError(f"api serve did not listen within {timeout} s (see {log_path})")
    raise AssertionError(f"api serve failed to start {attempts} times (see {log_path})")


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the process group this helper started (the server and its design workers)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def stop_api(proc: subprocess.Popen, timeout: float = 20.0) -> None:
    """SIGTERM the server (it stops its workers); kill the group if it does not exit in time."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            kill_group(proc)
            raise AssertionError(f"api serve did not exit within {timeout} s of SIGTERM") from None
    kill_group(proc)  # any worker left behind


def upload(client: httpx.Client, path: Path, **form: str) -> httpx.Response:
    with open(path, "rb") as fh:
        return client.post("/datasets", files={"file": (path.name, fh)}, data=form)


def wait_state(client: httpx.Client, url: str, states: Sequence[str], timeout: float = 120.0) -> dict:
    """Poll ``url`` until its ``state`` is one of ``states``; returns the last body."""
    deadline = time.monotonic() + timeout
    while True:
        body = client.get(url).json()
        if body["state"] in states:
            return body
        if time.monotonic() > deadline:
            raise AssertionError(f"{url} is {body['state']} after {timeout} s, not one of {states}: {body}")
        time.sleep(0.05)


def read_events(
    client: httpx.Client, url: str, timeout: float = 120.0, headers: dict | None = None
) -> list[tuple[str, dict]]:
    """Every server-sent event of ``url`` until the stream ends: ``[(event, data), ...]``."""
    events: list[tuple[str, dict]] = []
    name, data = None, []
    with client.stream("GET", url, timeout=timeout, headers=headers) as response:
        assert response.status_code == 200, response.read()
        assert response.headers["content-type"].startswith("text/event-stream")
        for line in response.iter_lines():
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: "):
                data.append(line[6:])
            elif line == "" and name is not None:
                events.append((name, json.loads("\n".join(data))))
                name, data = None, []
    return events
