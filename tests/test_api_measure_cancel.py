"""Cancelling REST measurement jobs, over a real stage process (the FMU, Zenoh on loopback) and
``stagehil api serve`` connected to it: ``DELETE /stages/{id}/measurements/{job}`` cancels a queued
job at once and a running one through the stage's ``cmd/cancel``; a job whose experiment someone
else cancels (``POST /stages/{id}/cancel``) ends ``cancelled`` too, with the stage's reason; an
ended job is refused with 409 naming its state. Nothing is stored for a cancelled job.

A *gate* (a subscriber of the stage's signals on a session of its own, which stops taking batches
while held) holds the running experiment where it is: the free-running stage waits for it
(backpressure), so "while the scan runs" does not depend on how fast this machine is.
"""

from __future__ import annotations

import threading
import time

import httpx
import pytest
from api_helpers import start_api, stop_api, upload, wait_state
from stagehil import bus
from stagehil.examples import example_data
from stagehil.stage.service import CANCELLED_RUNNING
from zenoh_helpers import client_session, query, start_listening, stop_all

pytestmark = pytest.mark.slow  # a stage process, an API process; a few seconds of stage time each
STAGE = "rc1"
FINAL = ("done", "failed", "cancelled")


class Gate:
    """A subscriber of STAGE's signal batches that takes none while :meth:`hold` is in force.

    Its channel holds a single batch, so the stage's publisher blocks after a few seconds of stage
    time at most (what the TCP buffers of the link take)."""

    def __init__(self, port: int) -> None:
        self._open = threading.Event()
        self._open.set()
        self.session = client_session(port)
        self._reader = bus.ChannelReader(
            self.session, bus.signals_key(STAGE), lambda _: self._open.wait(120), capacity=1
        )

    def hold(self) -> None:
        self._open.clear()

    def release(self) -> None:
        self._open.set()

    def close(self) -> None:
        self.release()
        self._reader.close()
        self.session.close()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A stage process, the API connected to it, an HTTP client, the gate, a plain Zenoh session
    (for commands to the stage) and one uploaded dataset (another job's stored result)."""
    tmp = tmp_path_factory.mktemp("restcancel")
    procs = []
    gate = session = http = None
    try:
        stage, port = start_listening(
            lambda p: ["stage", "run", "--id", STAGE, "--listen", f"tcp/127.0.0.1:{p}"], tmp / "stage.log"
        )
        procs.append(stage)
        api, api_port = start_api(
            tmp / "data", tmp / "api.log", args=["--workers", "1", "--connect", f"tcp/127.0.0.1:{port}"]
        )
        procs.append(api)
        http = httpx.Client(base_url=f"http://127.0.0.1:{api_port}", timeout=60)
        deadline = time.monotonic() + 60
        while (_stage_status(http) or {}).get("state") != "idle":
            assert time.monotonic() < deadline, "the API does not see the stage idle"
            time.sleep(0.3)
        gate, session = Gate(port), client_session(port)
        frd, _ = example_data()
        frd.save(tmp / "kept.npz")
        kept = upload(http, tmp / "kept.npz").json()
        yield http, gate, session, tmp / "data", kept
    finally:
        if gate is not None:
            gate.close()
        if session is not None:
            session.close()
        if http is not None:
            http.close()
        if procs[1:]:
            stop_api(procs[1])
        stop_all(procs[:1])


def _stage_status(http: httpx.Client) -> dict | None:
    entry = {e["id"]: e for e in http.get("/stages").json()}.get(STAGE)
    return entry["stage"]["status"] if entry else None


def _running_experiment(http: httpx.Client, job_url: str, timeout: float = 60.0) -> str:
    """Once the job is running and its experiment runs on the stage: the experiment's name."""
    deadline = time.monotonic() + timeout
    while True:
        job = http.get(job_url).json()
        assert job["state"] in ("queued", "running"), job
        current = (_stage_status(http) or {}).get("current")
        if job["state"] == "running" and current and current["state"] == "running":
            return current["id"]
        assert time.monotonic() < deadline, f"{job_url} not running on the stage: {job}, {current}"
        time.sleep(0.05)


def _history(http: httpx.Client) -> dict[str, dict]:
    return {e["id"]: e for e in (_stage_status(http) or {})["history"]}


def _assert_nothing_stored(http: httpx.Client, data, kept: dict, job: dict) -> None:
    assert job["dataset"] is None and job["stage_s"] is None, job
    listed = http.get("/datasets").json()
    assert [d["id"] for d in listed["items"]] == [kept["id"]], listed
    assert http.get(f"/datasets/{kept['id']}").json() == kept  # another job's result survives
    assert sorted(p.name for p in (data / "datasets").iterdir()) == [kept["id"] + ".npz"]


def _wait_idle(http: httpx.Client, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while (_stage_status(http) or {}).get("state") != "idle":
        assert time.monotonic() < deadline, _stage_status(http)
        time.sleep(0.1)


def test_delete_cancels_a_queued_job_at_once_and_a_running_one_on_the_stage(rig):
    http, gate, _, data, kept = rig
    base = f"/stages/{STAGE}/measurements"
    gate.hold()
    try:
        running = http.post(base, json={"kind": "spectra"}).json()
        queued = http.post(base, json={"kind": "frd"}).json()  # one job at a time per stage: waits
        name = _running_experiment(http, f"{base}/{running['id']}")
        assert name.startswith("scan-")
        assert http.get(f"{base}/{queued['id']}").json()["state"] == "queued"

        r = http.delete(f"{base}/{queued['id']}")
        assert r.status_code == 200, r.text
        assert (r.json()["state"], r.json()["error"]) == ("cancelled", "cancelled before it started")

        r = http.delete(f"{base}/{running['id']}")
        assert r.status_code == 200, r.text
        assert r.json()["cancel_requested"] is True and r.json()["state"] in ("running", "cancelled")
    finally:
        gate.release()
    job = wait_state(http, f"{base}/{running['id']}", FINAL, 60)
    assert job["state"] == "cancelled", job
    assert job["error"].startswith(f"experiment {name} on stage {STAGE} stopped: {CANCELLED_RUNNING}"), job
    assert job["cancel_requested"] is True
    ended = _history(http)[name]
    assert ended["state"] == "stopped" and ended["record"]["error"] == CANCELLED_RUNNING, ended
    assert ended["stage_s"] > 0 and ended["record"]["samples"] < ended["samples"]  # stopped mid-scan
    _assert_nothing_stored(http, data, kept, job)
    _wait_idle(http)
    time.sleep(0.5)  # the queued job's turn came: it never starts
    never = http.get(f"{base}/{queued['id']}").json()
    assert (never["state"], never["started"]) == ("cancelled", None), never
    assert not [e for e in _history(http) if e.startswith("frd-")]  # no FRD experiment reached the stage


def test_a_job_whose_experiment_the_stage_cancels_ends_cancelled(rig):
    http, gate, _, data, kept = rig
    base = f"/stages/{STAGE}/measurements"
    gate.hold()
    try:
        job = http.post(base, json={"kind": "spectra"}).json()
        name = _running_experiment(http, f"{base}/{job['id']}")
        r = http.post(f"/stages/{STAGE}/cancel", json={"all": True})
        assert r.status_code == 200, r.text
        assert r.json()["cancelled"] == [{"experiment": name, "was": "running"}]
    finally:
        gate.release()
    job = wait_state(http, f"{base}/{job['id']}", FINAL, 60)
    assert job["state"] == "cancelled", job
    assert job["error"].startswith(f"experiment {name} on stage {STAGE} stopped: {CANCELLED_RUNNING}"), job
    assert job["cancel_requested"] is False  # nobody asked this service
    assert _history(http)[name]["state"] == "stopped"
    _assert_nothing_stored(http, data, kept, job)
    # cancelling it again is no error (as for design jobs): it is cancelled
    again = http.delete(f"{base}/{job['id']}")
    assert again.status_code == 200 and again.json()["state"] == "cancelled", again.text
    _wait_idle(http)


def test_an_ended_job_is_refused_with_its_state_and_unknown_ids_are_404(rig):
    http, gate, session, data, kept = rig
    base = f"/stages/{STAGE}/measurements"
    spec = {
        "format": "stagehil.multisine/1",
        "rate_hz": 5000.0,
        "period_samples": 1000,
        "periods": 300,  # 60 s, held by the gate after a few
        "transient_periods": 0,
        "inputs": ["z"],
        "lines": [1, 2, 3],
        "amplitudes": [[1e-7] * 3],
        "phases": [[0.0, 0.3, 0.6]],
    }
    gate.hold()
    try:  # another client's experiment runs: the stage refuses the scan's filter, the job fails
        reply = query(session, bus.stage_cmd_key(STAGE, "excite"), {"spec": spec, "experiment": "other-1"})
        assert reply["ok"], reply
        job = http.post(base, json={"kind": "spectra"}).json()
        job = wait_state(http, f"{base}/{job['id']}", FINAL, 60)
        assert job["state"] == "failed" and "filter refused: experiment" in job["error"], job
        r = http.delete(f"{base}/{job['id']}")
        assert r.status_code == 409, r.text
        assert r.json()["detail"] == f"measurement job {job['id']} is failed already; nothing to cancel"
        assert http.get(f"{base}/{job['id']}").json() == job  # untouched
        assert query(session, bus.stage_cmd_key(STAGE, "cancel"), {"experiment": "other-1"})["ok"]
    finally:
        gate.release()
    _assert_nothing_stored(http, data, kept, job)
    r = http.delete(f"{base}/mj-0123456789abcdef")
    assert r.status_code == 404
    assert r.json()["detail"] == f"no measurement job mj-0123456789abcdef on stage {STAGE}"
    r = http.delete(f"/stages/elsewhere/measurements/{job['id']}")  # a job of another stage
    assert r.status_code == 404, r.text
    assert http.delete(f"{base}/dj-0123456789abcdef").status_code == 422  # not a measurement id
    _wait_idle(http)


def test_stopping_the_api_cancels_the_experiment_of_its_running_job(rig, tmp_path):
    http, gate, _, _, _ = rig
    listen = _stage_status(http)["listen"]
    other, port = start_api(tmp_path / "data", tmp_path / "api.log", args=["--connect", *listen[:1]])
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as mine:
            while (_stage_status(mine) or {}).get("state") != "idle":
                time.sleep(0.1)
            gate.hold()
            job = mine.post(f"/stages/{STAGE}/measurements", json={"kind": "spectra"}).json()
            name = _running_experiment(mine, f"/stages/{STAGE}/measurements/{job['id']}")
    finally:
        stop_api(other)  # SIGTERM while the scan runs, held by the gate
        gate.release()
    _wait_idle(http)
    ended = _history(http)[name]
    assert ended["state"] == "stopped" and ended["record"]["error"] == CANCELLED_RUNNING, ended
