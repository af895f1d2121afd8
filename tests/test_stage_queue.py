"""The stage's queue under pressure, over real Zenoh sessions on loopback with a real StageLoop (the
FMU) in this process: bounded queue and queued stage time, queued experiments that hold kilobytes,
``cmd/cancel`` of queued and running experiments, and the limits on a filter bank's size and cost.

A *gate* (a subscriber on a session of its own that stops taking an experiment's batches until it
is opened) holds a free-running experiment where it is: the stage waits for it (backpressure), so
"while X runs" does not depend on how fast this machine is.
"""

from __future__ import annotations

import math
import threading
import time
import tracemalloc

import numpy as np
import pytest
import zenoh
from stagehil import bus
from stagehil.axes import AXES
from stagehil.filters import FilterBank, Resonance
from stagehil.measure.client import ExperimentEndedError, RunsCancelledError, StageClient, StageError
from stagehil.stage.runner import MAX_RESONANCES_PER_AXIS, StageLoop
from stagehil.stage.service import (
    CANCELLED_QUEUED,
    CANCELLED_RUNNING,
    StageService,
)
from zenoh_helpers import BatchCollector, client_session, free_port, query, wait_alive

pytestmark = pytest.mark.slow  # a real FMU and Zenoh sessions; a few seconds of stage time each

STAGE = "q1"
RATE = 5000.0


def _spec(seconds: float, inputs=("z",), amplitude: float = 1e-7) -> dict:
    """A multisine of ``seconds`` of stage time in periods of 0.2 s (1000 samples)."""
    lines = [1, 2, 3, 5, 8]
    return {
        "format": "stagehil.multisine/1",
        "rate_hz": RATE,
        "period_samples": 1000,
        "periods": round(seconds * RATE / 1000),
        "transient_periods": 0,
        "inputs": list(inputs),
        "lines": lines,
        "amplitudes": [[amplitude] * len(lines) for _ in inputs],
        "phases": [[0.3 * k for k in range(len(lines))] for _ in inputs],
    }


class Gate:
    """A subscriber that blocks on the batches of the experiments in ``names`` until ``open()``."""

    def __init__(self, port: int) -> None:
        self.names: set[str] = set()
        self._open = threading.Event()
        self.session = client_session(port)
        self.collector = BatchCollector(self.session, STAGE, on_batch=self._hold)

    def _hold(self, batch: bus.SignalBatch) -> None:
        if batch.experiment in self.names:
            self._open.wait(60)

    def hold(self, name: str) -> None:
        self._open.clear()
        self.names.add(name)

    def open(self) -> None:
        self.names.clear()
        self._open.set()

    def close(self) -> None:
        self.open()
        self.collector.close()
        self.session.close()


@pytest.fixture(scope="module")
def stage():
    """Stage ``q1`` (5 kHz, free-running) in this process, behind a session listening on loopback;
    a client session connected to it, with a collector, a StageClient and a gate."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with (
        StageLoop(rate_hz=RATE, noise=False) as loop,
        zenoh.open(bus.zenoh_config("peer", listen=[endpoint])) as server,
    ):
        service = StageService(server, STAGE, loop, max_queued=3, max_queued_s=1300.0, listen=(endpoint,))
        service.start()
        try:
            with client_session(port) as session:
                wait_alive(session, bus.stage_key(STAGE))
                collector = BatchCollector(session, STAGE)
                client = StageClient(session, STAGE, stall_s=5.0)
                gate = Gate(port)
                try:
                    yield service, session, collector, client, gate
                finally:
                    gate.close()
                    client.close()
                    collector.close()
        finally:
            service.close()


def _cmd(session, command: str, payload: dict) -> dict:
    return query(session, bus.stage_cmd_key(STAGE, command), payload)


def _wait_running(session, name: str, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = _cmd(session, "status", {})
        if (status.get("current") or {}).get("id") == name:
            return status
        time.sleep(0.05)
    raise AssertionError(f"{name} did not start within {timeout} s: {status}")


def _cancel_all_and_wait(session, collector, gate) -> list[dict]:
    reply = _cmd(session, "cancel", {"all": True})
    assert reply["ok"], reply
    gate.open()
    records = [collector.wait_record(c["experiment"], 60) for c in reply["cancelled"]]
    for c, record in zip(reply["cancelled"], records, strict=True):
        assert record["state"] == "stopped", record
        assert record["error"] == (CANCELLED_QUEUED if c["was"] == "queued" else CANCELLED_RUNNING)
    return reply["cancelled"]


def _start_held(session, gate, name: str, seconds: float) -> None:
    """Start excitation ``name`` and hold it (the gate) while it runs."""
    gate.hold(name)
    reply = _cmd(session, "excite", {"spec": _spec(seconds), "experiment": name})
    assert reply["ok"], reply
    _wait_running(session, name)


def test_the_queue_is_bounded_and_the_refusal_names_the_limit(stage):
    _, session, collector, _, gate = stage
    _start_held(session, gate, "qb-run", 60.0)
    for i in range(3):
        reply = _cmd(session, "excite", {"spec": _spec(0.2), "experiment": f"qb-{i}"})
        assert reply["ok"] and reply["queued"] == i + 2, reply
    refused = _cmd(session, "excite", {"spec": _spec(0.2), "experiment": "qb-3"})
    assert refused == {
        "ok": False,
        "error": "excite: refused: 3 experiments are queued already, this stage's limit (max_queued = 3); "
        "wait for them to run, or cancel some (cmd/cancel)",
    }
    huge = {**_spec(0.2), "period_samples": 2**20 + 2, "periods": 1}  # a running one holds a period
    refused = _cmd(session, "excite", {"spec": huge, "experiment": "qb-huge"})
    assert not refused["ok"]
    assert "limit of 1048576 samples per period (max_period_samples)" in refused["error"]
    refused = _cmd(session, "scan", {})  # every kind of experiment
    assert not refused["ok"] and "(max_queued = 3)" in refused["error"]
    status = _cmd(session, "status", {})
    assert status["queued"] == 3 and status["max_queued"] == 3
    cancelled = _cancel_all_and_wait(session, collector, gate)
    assert cancelled == [{"experiment": "qb-run", "was": "running"}] + [
        {"experiment": f"qb-{i}", "was": "queued"} for i in range(3)
    ]
    for i in range(3):  # they never ran: no batches, and their end records say so
        assert not collector.of(f"qb-{i}")
        assert collector.wait_record(f"qb-{i}", 1)["samples"] == 0


def test_queued_stage_time_is_bounded(stage):
    service, session, collector, _, gate = stage
    service.max_queued_s = 700.0
    try:
        _start_held(session, gate, "tq-run", 600.0)  # held after at most ~30 s of its 600 s
        assert _cmd(session, "excite", {"spec": _spec(60.0), "experiment": "tq-a"})["ok"]
        refused = _cmd(session, "excite", {"spec": _spec(60.0), "experiment": "tq-b"})
        assert not refused["ok"]
        assert refused["error"].startswith("excite: refused: the experiments queued and running hold ")
        assert "with this one's 60 s that is more than this stage's limit of 700 s (max_queued_s)" in (
            refused["error"]
        )
        held = _cmd(session, "status", {})["queued_s"]
        assert 630.0 <= held <= 660.0  # 60 s queued, and what is left of the running 600 s
        _cancel_all_and_wait(session, collector, gate)
        assert _cmd(session, "status", {})["queued_s"] == 0.0
    finally:
        service.max_queued_s = 1300.0


def test_a_queued_ten_minute_excitation_holds_kilobytes(stage):
    """Today's 600 s excitation at 5 kHz as arrays is ~500 MB; queued, it holds its spec."""
    service, session, collector, _, gate = stage
    _start_held(session, gate, "mem-run", 600.0)
    spec = _spec(600.0, inputs=AXES)
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        reply = _cmd(session, "excite", {"spec": spec, "experiment": "mem-q"})
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert reply["ok"] and reply["stage_s"] == 600.0 and reply["samples"] == 3_000_000, reply
    queued = next(e for e in service._active if e.id == "mem-q")
    print(f"queued 600 s excitation: plan {queued.plan.nbytes} B; peak queueing {(peak - base) / 1e6:.1f} MB")
    assert queued.state == "queued" and queued.plan.nbytes < 10_000
    assert peak - base < 50e6  # the whole request (JSON, one period for the peak check), not 500 MB
    _cancel_all_and_wait(session, collector, gate)


def test_cancel_a_queued_and_the_running_experiment(stage):
    """The running scan is cancelled mid-motion: ``stopped`` with its batches and record; a queued
    one ends at once; the scan queued behind them is planned again from where the stage stopped
    and runs complete (no jump, every region)."""
    service, session, collector, client, gate = stage
    results: dict[str, object] = {}

    def run(name: str) -> None:
        try:
            results[name] = client.run("scan", {"experiment": name}, timeout_s=240)
        except StageError as exc:
            results[name] = exc

    gate.hold("cx-run")
    first = threading.Thread(target=run, args=("cx-run",))
    first.start()
    _wait_running(session, "cx-run")
    assert _cmd(session, "excite", {"spec": _spec(0.2), "experiment": "cx-doomed"})["ok"]
    second = threading.Thread(target=run, args=("cx-next",))
    second.start()
    deadline = time.monotonic() + 20
    while _cmd(session, "status", {})["queued"] < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    reply = _cmd(session, "cancel", {"experiment": "cx-doomed"})
    assert reply == {"ok": True, "cancelled": [{"experiment": "cx-doomed", "was": "queued"}]}
    record = collector.wait_record("cx-doomed", 10)  # published at once, the running scan held or not
    assert (record["state"], record["error"], record["samples"], record["batches"]) == (
        "stopped",
        CANCELLED_QUEUED,
        0,
        0,
    )
    reply = _cmd(session, "cancel", {"experiment": "cx-run"})
    assert reply == {"ok": True, "cancelled": [{"experiment": "cx-run", "was": "running"}]}
    gate.open()
    first.join(60)
    second.join(120)
    stopped = results["cx-run"]
    assert isinstance(stopped, ExperimentEndedError) and stopped.cancelled, stopped
    assert f"experiment cx-run on stage {STAGE} stopped: {CANCELLED_RUNNING}" in str(stopped)
    record = collector.wait_record("cx-run", 10)
    batches = collector.of("cx-run")
    assert record["state"] == "stopped" and record["batches"] == len(batches) > 0
    assert record["samples"] == sum(b.data.shape[0] for b in batches)
    assert [b.seq for b in batches] == list(range(batches[0].seq, batches[0].seq + len(batches)))
    scan = results["cx-next"]
    assert not isinstance(scan, Exception), scan
    replanned = next(e for e in service._history if e.id == "cx-next")
    last = batches[-1].data[-1]
    ref = slice(bus.COLUMNS.index("reference.x"), bus.COLUMNS.index("reference.x") + 6)
    assert scan.t[0] == pytest.approx(last[0] + 1 / RATE, abs=1e-9)  # stage time went on from there
    assert replanned.t_start == pytest.approx(scan.t[0], abs=1e-9)  # planned again when it started
    assert replanned.samples == scan.t.size == scan.record["samples"]
    assert np.max(np.abs(scan.data[0, ref] - last[ref])) < 1e-3  # from where it stopped: no jump
    constant = scan.phase == bus.PHASES.index("constant")
    assert sorted(set(scan.region[constant])) == list(range(1, 9))
    for name, message in (("cx-run", "has already ended (stopped)"), ("nope", "no experiment 'nope'")):
        refused = _cmd(session, "cancel", {"experiment": name})
        assert not refused["ok"] and message in refused["error"], refused
    for bad in ({}, {"experiment": "a", "all": True}, {"all": "yes"}, {"experiment": 3}, {"x": 1}):
        refused = _cmd(session, "cancel", bad)
        assert not refused["ok"] and refused["error"].startswith("cancel: "), (bad, refused)


def _design(bank: FilterBank) -> dict:
    """A design result carrying ``bank`` (its certificate is not reached: the size is checked first)."""
    return {
        "format": "stagehil.design/1",
        "filters": {"optimized": bank.to_json()},
        "stability": {"optimized": {"verdict": "stable", "reason": "not checked here"}},
    }


def _bank(per_axis: dict[str, int]) -> FilterBank:
    def peak(f: float) -> Resonance:
        return Resonance(f, 0.05, rho1=2 * 0.05 * 2 * math.pi * f * 0.1, rho2=0.0)

    return FilterBank({a: [peak(float(f)) for f in np.geomspace(2, 40, k)] for a, k in per_axis.items()})


def test_cancel_runs_stops_the_awaited_experiment_and_starts_no_other(stage):
    """``StageClient.cancel_runs`` from another thread (what cancelling a REST measurement job
    does): the experiment its campaign waits for is cancelled on the stage, and the campaign's next
    experiment is never sent."""
    _, session, collector, _, gate = stage
    mine = StageClient(session, STAGE, stall_s=5.0)
    results: dict[str, object] = {}

    def run() -> None:
        try:
            results["run"] = mine.run("excite", {"spec": _spec(60.0), "experiment": "cr-run"}, 120)
        except StageError as exc:
            results["run"] = exc

    try:
        gate.hold("cr-run")
        thread = threading.Thread(target=run)
        thread.start()
        _wait_running(session, "cr-run")
        assert mine.cancel_runs() == ["cr-run"]
        gate.open()
        thread.join(60)
        stopped = results["run"]
        assert isinstance(stopped, ExperimentEndedError) and stopped.cancelled, stopped
        assert collector.wait_record("cr-run", 10)["error"] == CANCELLED_RUNNING
        with pytest.raises(RunsCancelledError, match="cr-next was not started on stage q1: its campaign"):
            mine.run("excite", {"spec": _spec(0.2), "experiment": "cr-next"}, 60)
        assert "cr-next" not in [e["id"] for e in _cmd(session, "status", {})["history"]]
    finally:
        gate.open()
        mine.close()


class _CancelledWhileStarting(StageClient):
    """A client whose ``cancel_runs`` comes while its excite command is on its way to the stage."""

    early: list[str] | None = None

    def command(self, name: str, payload: dict | None = None, timeout_s: float | None = None) -> dict:
        if name == "excite":
            self.early = self.cancel_runs()  # the stage does not know the experiment yet
        return super().command(name, payload, timeout_s)


def test_cancel_runs_while_the_stage_takes_the_experiment_cancels_it_once_taken(stage):
    _, session, collector, _, _ = stage
    mine = _CancelledWhileStarting(session, STAGE, stall_s=5.0)
    try:
        with pytest.raises(ExperimentEndedError) as ended:
            mine.run("excite", {"spec": _spec(60.0), "experiment": "cr-late"}, 60)
        assert ended.value.cancelled and mine.early == []
        assert collector.wait_record("cr-late", 10)["error"] in (CANCELLED_RUNNING, CANCELLED_QUEUED)
    finally:
        mine.close()


def test_filter_banks_beyond_the_loops_limits_are_refused(stage):
    _, session, *_ = stage
    reply = _cmd(session, "filter", _design(_bank({"z": MAX_RESONANCES_PER_AXIS + 1})))
    assert reply == {
        "ok": False,
        "error": "filter refused: axis 'z' has 33 resonances, more than the stage's limit of 32 per axis "
        "(max_resonances_per_axis)",
    }
    reply = _cmd(session, "filter", _design(_bank(dict.fromkeys(AXES, 200))))  # the 1,200-resonance bank
    assert not reply["ok"] and "has 200 resonances" in reply["error"]
    limits = _cmd(session, "status", {})["filter_limits"]
    assert limits["max_resonances_per_axis"] == 32 and limits["max_sections"] == 192
    assert _cmd(session, "status", {})["filter"] is None  # nothing installed
    # the cost limit binds at higher rates: at 20 kHz, 6 x 32 sections are above it
    with StageLoop(rate_hz=20000.0, noise=False) as fast:
        assert fast.max_filter_sections == 86
        error = fast.filter_limit_error(_bank(dict.fromkeys(AXES, 32)))
        assert error is not None and error.startswith("the bank has 192 resonances (second-order sections)")
        assert "more than the 86 the loop takes at 20000 Hz" in error and "(max_step_muladds_per_s)" in error
        assert fast.filter_limit_error(_bank(dict.fromkeys(AXES, 14))) is None  # 84 sections
        # the cost model is the step the loop runs: rate x rows x columns of its matrix
        fast.install_filter(_bank(dict.fromkeys(AXES, 14)))
        rows, cols = fast._M.shape
        assert fast.step_muladds_per_s(84) == 20000.0 * rows * cols


def test_cancel_through_the_rest_service(stage, tmp_path):
    """``POST /stages/<id>/cancel`` of ``stagehil api serve`` (its own process, connected to this
    stage over loopback) forwards to ``cmd/cancel``; the stage's refusal comes back as 409."""
    import httpx
    from api_helpers import start_api, stop_api

    service, session, collector, _, gate = stage
    api, port = start_api(
        tmp_path / "data", tmp_path / "api.log", args=["--workers", "1", "--connect", service.listen[0]]
    )
    try:
        http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
        deadline = time.monotonic() + 60
        while not any(e["id"] == STAGE for e in http.get("/stages").json()):
            assert time.monotonic() < deadline, "the API does not see the stage"
            time.sleep(0.3)
        _start_held(session, gate, "rest-run", 60.0)
        assert _cmd(session, "excite", {"spec": _spec(0.2), "experiment": "rest-q"})["ok"]
        r = http.post(f"/stages/{STAGE}/cancel", json={"experiment": "rest-q"})
        assert r.status_code == 200, r.text
        assert r.json() == {"stage": STAGE, "cancelled": [{"experiment": "rest-q", "was": "queued"}]}
        assert collector.wait_record("rest-q", 10)["error"] == CANCELLED_QUEUED
        r = http.post(f"/stages/{STAGE}/cancel", json={"all": True})
        assert r.json()["cancelled"] == [{"experiment": "rest-run", "was": "running"}], r.text
        gate.open()
        assert collector.wait_record("rest-run", 30)["error"] == CANCELLED_RUNNING
        r = http.post(f"/stages/{STAGE}/cancel", json={"experiment": "rest-q"})
        assert r.status_code == 409
        assert r.json()["detail"] == "cancel: experiment 'rest-q' has already ended (stopped)"
        assert http.post("/stages/nobody/cancel", json={"all": True}).status_code == 404
        for bad in ({}, {"all": False}, {"experiment": ""}, {"experiment": "a", "all": True}):
            assert http.post(f"/stages/{STAGE}/cancel", json=bad).status_code == 422, bad
    finally:
        gate.open()
        stop_api(api)


def test_a_flood_of_long_experiments_takes_what_the_bounds_allow(stage):
    """40 peers ask for 600 s each at once: the stage takes two (1,200 s of its 1,300 s), refuses
    the others naming a bound, and the queued one holds kilobytes; cancel-all ends them."""
    service, session, collector, _, gate = stage
    gate.names.update(f"flood-{i}" for i in range(40))
    gate.hold("flood-0")
    replies: dict[int, dict] = {}

    def ask(i: int) -> None:
        replies[i] = _cmd(session, "excite", {"spec": _spec(600.0), "experiment": f"flood-{i}"})

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(40)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    accepted = [i for i, r in replies.items() if r["ok"]]
    assert len(replies) == 40 and len(accepted) == 2, replies
    for r in replies.values():
        if not r["ok"]:
            assert "(max_queued_s)" in r["error"] or "(max_queued = 3)" in r["error"], r
    assert all(e.plan.nbytes < 10_000 for e in service._active if e.state == "queued")
    cancelled = _cancel_all_and_wait(session, collector, gate)
    assert sorted(c["experiment"] for c in cancelled) == sorted(f"flood-{i}" for i in accepted)
    assert _cmd(session, "status", {})["queued_s"] == 0.0
