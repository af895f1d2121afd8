"""The stage service as a separate process over real Zenoh sessions on loopback (and, for an FMU
failure, in-process on a real StageLoop)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh
from certified_designs import model_design, scaled, with_added_axis
from stagehil import bus, formats
from stagehil.axes import AXES
from stagehil.measure.client import StageClient, StageError
from stagehil.stage.model import load_stage_params
from zenoh_helpers import (
    BatchCollector,
    client_session,
    query,
    start_listening,
    stop_all,
    stop_service,
    wait_alive,
)

pytestmark = pytest.mark.slow  # every test runs stage processes over loopback Zenoh

CONSTANT = bus.PHASES.index("constant")


def _stage_args(stage_id: str, *extra: str):
    return lambda port: ("stage", "run", "--id", stage_id, "--listen", f"tcp/127.0.0.1:{port}", *extra)


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    """One stage service ``t1`` (free-running, 5 kHz) and a client session connected to it."""
    log = tmp_path_factory.mktemp("stage") / "stage.log"
    proc, port = start_listening(_stage_args("t1"), log)
    try:
        session = client_session(port)
        try:
            wait_alive(session, bus.stage_key("t1"))
            collector = BatchCollector(session, "t1")
            yield proc, session, collector, port
            collector.close()
        finally:
            session.close()
    finally:
        stop_all([proc])


def _spec(inputs=("z",), amplitude: float = 1e-6, period_samples: int = 1000, periods: int = 1) -> dict:
    lines = [1, 2, 3, 5, 8]
    return {
        "format": "stagehil.multisine/1",
        "rate_hz": 5000.0,
        "period_samples": period_samples,
        "periods": periods,
        "transient_periods": 0,
        "inputs": list(inputs),
        "lines": lines,
        "amplitudes": [[amplitude] * len(lines) for _ in inputs],
        "phases": [[0.0] * len(lines) for _ in inputs],
    }


def _collect(collector, name: str, samples: int, timeout: float = 240) -> tuple[np.ndarray, dict]:
    """The data and end record of a finished experiment, checked complete."""
    record = collector.wait_record(name, timeout)
    assert record["state"] == "done" and record["error"] is None, record
    batches = collector.of(name)
    seqs = [b.seq for b in batches]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "missing sequence numbers"
    assert batches[-1].dropped == 0 and batches[-1].last
    assert record["batches"] == len(batches) and record["samples"] == samples
    data = np.concatenate([b.data for b in batches])
    assert data.shape[0] == samples
    return data, record


def _scan(session, collector, name: str) -> tuple[np.ndarray, dict]:
    reply = query(session, bus.stage_cmd_key("t1", "scan"), {"experiment": name})
    assert reply["ok"], reply
    return _collect(collector, name, reply["samples"])


def test_scan_of_eight_regions_at_half_a_metre_per_second(stage):
    _, session, collector, _ = stage
    data, record = _scan(session, collector, "scan-a")
    assert record["filter"] is None and record["stage"] == "t1"  # the end record of a normal run
    col = {name: i for i, name in enumerate(bus.COLUMNS)}
    t = data[:, col["t"]]
    dt = np.diff(t)
    np.testing.assert_allclose(dt, 1 / 5000.0, rtol=1e-6)
    params = load_stage_params()
    regions = params.scan.regions()
    ref_x, ref_y = data[:, col["reference.x"]], data[:, col["reference.y"]]
    y_meas_x = ref_x - data[:, col["error.x"]]
    seen = []
    for reg in regions:
        sel = (data[:, col["region"]] == reg.index) & (data[:, col["phase"]] == CONSTANT)
        assert sel.sum() > 0.5 * 5000, f"region {reg.index} has no 0.5 s constant-velocity segment"
        idx = np.flatnonzero(sel)
        v_ref = np.diff(ref_x[idx]) * 5000.0
        np.testing.assert_allclose(v_ref, params.scan.velocity, rtol=1e-9)
        v_meas = (y_meas_x[idx[-1]] - y_meas_x[idx[0]]) / (t[idx[-1]] - t[idx[0]])
        assert v_meas == pytest.approx(params.scan.velocity, rel=1e-3)
        assert np.allclose(ref_y[idx], reg.y)
        assert reg.x_start - 1e-9 <= ref_x[idx[-1]] <= reg.x_end + 1e-9
        seen.append(reg.index)
    assert seen == list(range(1, 9))
    err = data[:, col["error.x"]][data[:, col["phase"]] == CONSTANT]
    assert 1e-9 < np.sqrt(np.mean(err**2)) < 1e-5  # disturbed, but tracking


def test_status_and_bad_requests(stage):
    _, session, _, _ = stage
    status = query(session, bus.stage_cmd_key("t1", "status"))
    assert status["ok"] and status["stage"] == "t1" and status["rate_hz"] == 5000.0
    assert status["state"] == "idle" and status["error"] is None

    def refused(command: str, payload: dict) -> str:
        reply = query(session, bus.stage_cmd_key("t1", command), payload)
        assert not reply["ok"], reply
        return reply["error"]

    assert refused("excite", {"spec": {"format": "nope"}}).startswith(
        "excite: multisine spec: 'format' is 'nope'"
    )
    assert refused("excite", {"spec": _spec(inputs=("x", "bogus"))}) == (
        "excite: spec input 'bogus' is not an axis name (x, y, theta_z, z, theta_x, theta_y)"
    )
    assert refused("excite", {}) == "excite: missing 'spec' (a stagehil.multisine/1 object)"
    long_spec = _spec(period_samples=10000, periods=400)  # 800 s
    assert "excite: the experiment would run 800 s of stage time, more than this stage's limit of 600 s" in (
        refused("excite", {"spec": long_spec})
    )
    assert refused("excite", {"spec": _spec(inputs=("x", "theta_y"), amplitude=0.01)}).startswith(
        "excite: spec input 'x': peak excitation 0.05 exceeds the limit of 0.01"
    )
    assert refused("scan", {"experiment": 17}) == "scan: 'experiment' must be a string, got int 17"
    assert refused("scan", {"experimnt": "a"}).startswith("scan: unknown key(s) ['experimnt']")
    assert refused("filter", {"format": "stagehil.design/1", "stability": "stable"}) == (
        "filter: 'stability' must be an object with 'optimized': {'verdict': ...} "
        "(the certificate of the design's optimized filters)"
    )
    assert refused(
        "filter", {"format": "stagehil.design/1", "stability": {"optimized": {"verdict": "stable"}}}
    ) == ("filter: 'filters' must be an object with 'optimized': <a stagehil.filterbank/1>")
    assert refused(
        "filter",
        {
            "format": "stagehil.design/1",
            "stability": {"optimized": {"verdict": "stable"}},
            "filters": {"optimized": {"format": "stagehil.filterbank/1", "axes": {"q": []}}},
        },
    ).startswith("filter: 'filters.optimized' is not a valid stagehil.filterbank/1: ")
    assert refused("filter", {"clear": "yes"}) == "filter: 'clear' must be true or false, got 'yes'"
    error = refused(
        "filter",
        {
            "format": "stagehil.design/1",
            "stability": {"optimized": {"verdict": "unstable", "reason": "winding 2"}},
            "filters": {"optimized": {}},
        },
    )
    assert "certificate is 'unstable'" in error and "winding 2" in error
    forged = {
        "format": "stagehil.design/1",
        "axes": list(AXES),
        "stability": {"optimized": {"verdict": "stable"}},
        "filters": {
            "optimized": {
                "format": "stagehil.filterbank/1",
                "axes": {"x": [{"f_hz": 60.0, "zeta": 0.01, "rho1": 5e4, "rho2": 30.0}]},
            }
        },
    }
    assert "its certificate records no 'axes'" in refused("filter", forged)  # no binding at all
    # a forger who writes the binding itself (a digest is no signature): the stage's own check
    forged = formats.bind_certificate(forged, "optimized", "sha256:" + "0" * 64)
    assert "exact model the loop is unstable" in refused("filter", forged)
    assert query(session, bus.stage_cmd_key("t1", "status"))["filter"] is None


def test_names_are_unique_and_filters_wait_for_queued_experiments(stage):
    _, session, collector, _ = stage
    first = query(session, bus.stage_cmd_key("t1", "scan"), {"experiment": "dup"})
    assert first["ok"], first
    again = query(session, bus.stage_cmd_key("t1", "scan"), {"experiment": "dup"})
    assert not again["ok"] and again["error"].startswith("scan: experiment name 'dup' is already used")
    busy = query(session, bus.stage_cmd_key("t1", "filter"), {"clear": True})
    assert not busy["ok"] and busy["error"].startswith("filter refused: experiment dup is ")
    _collect(collector, "dup", first["samples"])
    later = query(session, bus.stage_cmd_key("t1", "excite"), {"spec": _spec(), "experiment": "dup"})
    assert not later["ok"] and "experiment name 'dup' is already used on this stage (done)" in later["error"]
    assert query(session, bus.stage_cmd_key("t1", "filter"), {"clear": True})["ok"]  # idle again


def test_concurrent_scans_plan_from_each_others_end(stage):
    """Two scan commands at once: the second is planned from where the first ends (no step)."""
    _, session, collector, _ = stage
    replies: dict[str, dict] = {}

    def ask(name: str) -> None:
        replies[name] = query(session, bus.stage_cmd_key("t1", "scan"), {"experiment": name})

    threads = [threading.Thread(target=ask, args=(n,)) for n in ("race-a", "race-b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r["ok"] for r in replies.values()), replies
    data = {n: _collect(collector, n, replies[n]["samples"])[0] for n in replies}
    first, second = sorted(data.values(), key=lambda d: d[0, 0])
    ref = slice(bus.COLUMNS.index("reference.x"), bus.COLUMNS.index("reference.x") + 6)
    assert second[0, 0] == pytest.approx(first[-1, 0] + 1 / 5000.0, abs=1e-9)
    assert np.max(np.abs(second[0, ref] - first[-1, ref])) < 1e-3  # one sample of motion, no jump


def test_a_free_running_stage_waits_for_a_slow_subscriber(stage):
    """Backpressure: a subscriber stuck in its callback for a while makes the free-running stage
    wait; nothing is dropped and the sequence numbers are contiguous."""
    _, session, collector, port = stage
    stalled = threading.Event()

    def slow(batch: bus.SignalBatch) -> None:
        if batch.experiment == "slow" and not stalled.is_set():
            stalled.set()
            time.sleep(1.5)  # well below Zenoh's 5 s block-before-close

    slow_session = client_session(port)
    try:
        slow_collector = BatchCollector(slow_session, "t1", on_batch=slow)
        try:
            spec = _spec(inputs=("z",), period_samples=10000, periods=15)  # 30 s, 3000 batches
            reply = query(session, bus.stage_cmd_key("t1", "excite"), {"spec": spec, "experiment": "slow"})
            assert reply["ok"], reply
            _, record = _collect(slow_collector, "slow", reply["samples"], timeout=120)
            _collect(collector, "slow", reply["samples"], timeout=60)
            assert stalled.is_set() and record["batches"] == 3000
        finally:
            slow_collector.close()
    finally:
        slow_session.close()
    assert query(session, bus.stage_cmd_key("t1", "status"))["dropped"] == 0


def test_a_certified_filter_changes_the_next_scan(stage):
    _, session, collector, _ = stage
    col = bus.COLUMNS.index("error.z")
    before, _ = _scan(session, collector, "scan-before")
    design = model_design(5000.0, K={"optimized": 3.0})
    assert design["stability"]["optimized"]["verdict"] == "stable"
    reply = query(session, bus.stage_cmd_key("t1", "filter"), design)
    assert reply["ok"], reply
    assert query(session, bus.stage_cmd_key("t1", "status"))["filter"] == design["filters"]["optimized"]
    after, record = _scan(session, collector, "scan-after")
    assert record["filter"] == design["filters"]["optimized"]  # the record says what was installed
    const = before[:, bus.COLUMNS.index("phase")] == CONSTANT
    rms_before = np.sqrt(np.mean(before[const, col] ** 2))
    rms_after = np.sqrt(np.mean(after[const, col] ** 2))
    print(f"z RMS at constant velocity: {rms_before:.3e} -> {rms_after:.3e}")
    assert rms_after < 0.98 * rms_before  # the filters reject the floor-vibration lines on z
    assert query(session, bus.stage_cmd_key("t1", "filter"), {"clear": True})["filter"] is None


def test_a_design_for_another_stage_or_axis_set_is_refused_unless_forced(stage):
    _, session, _, _ = stage
    design = model_design(5000.0, K={"optimized": 3.0})
    elsewhere = {**design, "provenance": {"frd": [], "spectra": {}, "stages": ["s7"]}}
    reply = query(session, bus.stage_cmd_key("t1", "filter"), elsewhere)
    assert reply == {
        "ok": False,
        "error": "filter refused: the design was made from data of stage s7, this is stage t1 "
        '(send it with "force": true to install it anyway)',
    }
    two_axes = model_design(5000.0, K={"optimized": 3.0}, axes=("x", "y"), resonances={"x": (5.7,)})
    reply = query(session, bus.stage_cmd_key("t1", "filter"), two_axes)
    assert reply["error"].startswith(
        "filter refused: the design was made for axes ['x', 'y'], this stage has"
    )
    assert query(session, bus.stage_cmd_key("t1", "status"))["filter"] is None  # nothing installed
    reply = query(session, bus.stage_cmd_key("t1", "filter"), {**elsewhere, "force": True})
    assert reply["ok"] and reply["design"]["forced"] is True, reply
    status = query(session, bus.stage_cmd_key("t1", "status"))
    assert status["design"]["provenance"]["stages"] == ["s7"]
    assert status["design"]["overridden"] == ["the design was made from data of stage s7, this is stage t1"]
    mine = {**design, "provenance": {"frd": [], "spectra": {}, "stages": ["t1"]}}
    reply = query(session, bus.stage_cmd_key("t1", "filter"), mine)
    assert reply["ok"] and reply["design"]["forced"] is False and reply["design"]["overridden"] == []
    assert query(session, bus.stage_cmd_key("t1", "filter"), {"clear": True})["design"] is None


def test_a_bank_that_is_not_the_one_its_certificate_certifies_is_refused(stage):
    """Issue 12's forgeries of a genuine result: ``rho`` scaled x0.5, x2, x10 (stable on this stage
    or not: the certificate does not cover them), and a bank added on an axis the design did not
    certify (even forced). The untouched result, and its initial bank in the optimized slot, install."""
    _, session, _, _ = stage
    key = bus.stage_cmd_key("t1", "filter")
    design = model_design(5000.0)
    for factor in (0.5, 2.0, 10.0):
        reply = query(session, key, scaled(design, "optimized", factor))
        assert reply["ok"] is False, (factor, reply)
        assert reply["error"].startswith(
            "filter refused: the optimized filters are not the ones their certificate certifies: its digest"
        ), reply
    two_axes = model_design(5000.0, axes=("x", "y"), resonances={"x": (5.7,)})
    reply = query(session, key, {**with_added_axis(two_axes, "optimized", "z"), "force": True})
    assert (
        reply["ok"] is False and "filters on axis 'z', which the certificate does not cover" in reply["error"]
    )
    assert query(session, bus.stage_cmd_key("t1", "status"))["filter"] is None  # nothing installed
    reply = query(session, key, design)
    assert reply["ok"], reply
    assert reply["filter"] == design["filters"]["optimized"]
    reply = query(session, key, formats.with_bank_installed(design, "initial"))
    assert reply["ok"] and reply["filter"] == design["filters"]["initial"], reply
    assert query(session, key, {"clear": True})["ok"]


def test_sigterm_during_a_scan_stops_within_five_seconds(tmp_path):
    """Its own (paced, so the scan takes real time) stage: SIGTERM mid-scan ends the process within
    5 s, and the waiting client gets the end record saying "stopped", not a timeout."""
    proc, port = start_listening(_stage_args("t2", "--paced"), tmp_path / "t2.log")
    try:
        session = client_session(port)
        try:
            wait_alive(session, bus.stage_key("t2"))
            collector = BatchCollector(session, "t2")
            client = StageClient(session, "t2", stall_s=2.0)
            outcome: dict[str, object] = {}

            def run() -> None:
                try:
                    outcome["data"] = client.run("scan", {"experiment": "term"}, timeout_s=120)
                except StageError as exc:
                    outcome["error"] = str(exc)

            waiter = threading.Thread(target=run)
            waiter.start()
            deadline = time.monotonic() + 30
            while len(collector.of("term")) < 10:  # the scan is running
                assert time.monotonic() < deadline and waiter.is_alive(), outcome
                time.sleep(0.05)
            elapsed = stop_service(proc, timeout=5.0)
            waiter.join(30)
            assert not waiter.is_alive()
            assert elapsed < 5.0 and proc.returncode == 0
            error = str(outcome.get("error"))
            assert "no end-of-experiment record within" not in error  # not a timeout
            assert error.startswith("experiment term on stage t2 stopped: the stage was shut down"), error
            assert collector.wait_record("term", 5)["state"] == "stopped"
            replies = list(session.liveliness().get(bus.stage_key("t2"), timeout=1.0))
            assert not any(r.ok is not None for r in replies)
            client.close()
            collector.close()
        finally:
            session.close()
    finally:
        stop_all([proc])


def test_an_fmu_failure_is_reported_and_refuses_further_experiments():
    """In-process, a real StageLoop whose FMU is terminated under it: the next experiment fails
    with the FMU's error, the client hears it at once, and the stage refuses new experiments."""
    from stagehil.stage.runner import StageLoop
    from stagehil.stage.service import StageService

    with (
        StageLoop(rate_hz=5000.0, noise=False) as loop,
        zenoh.open(bus.zenoh_config("peer")) as session,
    ):
        service = StageService(session, "f1", loop)
        service.start()
        client = StageClient(session, "f1", stall_s=5.0)
        try:
            data = client.run("excite", {"spec": _spec()}, timeout_s=60)  # healthy first
            assert data.data.shape[0] == 1000 and data.record["state"] == "done"
            assert data.experiment.startswith("excite-") and len(data.experiment) == len("excite-") + 12
            loop._fmu.terminate()  # the FMU refuses fmi2DoStep from now on
            t0 = time.monotonic()
            with pytest.raises(
                StageError, match="doomed on stage f1 failed: FmuError: stage FMU: .* after termination"
            ) as info:
                client.run("scan", {"experiment": "doomed"}, timeout_s=60)
            assert time.monotonic() - t0 < 30  # the end record, not the timeout
            assert "doomed" in str(info.value)
            status = client.command("status")
            assert status["state"] == "failed" and "after termination" in status["error"]
            for command, payload in (("scan", {}), ("excite", {"spec": _spec()})):
                with pytest.raises(
                    StageError,
                    match=f"refused {command}: {command}: refused: the stage has "
                    "failed and runs no more experiments",
                ):
                    client.command(command, payload)
            with pytest.raises(StageError, match="filter refused: the stage has failed"):
                client.command("filter", {"clear": True})
        finally:
            client.close()
            service.close()


def test_two_stages_side_by_side(tmp_path):
    procs, ports = [], []
    try:
        for sid in ("a", "b"):
            proc, port = start_listening(_stage_args(sid), tmp_path / f"{sid}.log")
            procs.append(proc)
            ports.append(port)
        session = client_session(*ports)
        try:
            for sid in ("a", "b"):
                wait_alive(session, bus.stage_key(sid))
            tokens = {
                str(r.ok.key_expr)
                for r in session.liveliness().get("stagehil/stage/*", timeout=2.0)
                if r.ok is not None
            }
            assert {"stagehil/stage/a", "stagehil/stage/b"} <= tokens
            for sid in ("a", "b"):
                assert query(session, bus.stage_cmd_key(sid, "status"))["stage"] == sid
        finally:
            session.close()
    finally:
        stop_all(procs)
