"""The measurement service against a running stage, both separate processes, over real Zenoh on
loopback: FRD accuracy against the exact sampled open loop, reproducible spectra, and the whole
loop (measure -> design -> install -> scan) lowering the measured normalized Frobenius figure."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from stagehil import bus
from stagehil.design.config import AxisConfig, DesignConfig
from stagehil.design.engine import design
from stagehil.design.metrics import fro_integral, scaling
from stagehil.design.timedomain import load_scan_record
from stagehil.frd import FRD
from stagehil.measure import service as measure_service
from stagehil.measure.client import StageError
from stagehil.measure.service import Job, MeasureService, json_safe
from stagehil.spectra import Spectra
from stagehil.stage.controller import design_controller
from stagehil.stage.model import load_stage_params, sampled_open_loop
from zenoh_helpers import client_session, free_port, query, start_service, stop_service, wait_alive

STAGE = "m1"


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """A stage (noise and disturbances on) and a measurement service with its data directory."""
    root = tmp_path_factory.mktemp("rig")
    p_stage, p_measure = free_port(), free_port()
    stage = start_service(
        "stage", "run", "--id", STAGE, "--listen", f"tcp/127.0.0.1:{p_stage}", log_path=root / "stage.log"
    )
    measure = start_service(
        "measure",
        "serve",
        "--stage",
        STAGE,
        "--data",
        str(root / "data"),
        "--listen",
        f"tcp/127.0.0.1:{p_measure}",
        "--connect",
        f"tcp/127.0.0.1:{p_stage}",
        log_path=root / "measure.log",
    )
    session = client_session(p_stage, p_measure)
    try:
        wait_alive(session, bus.stage_key(STAGE))
        wait_alive(session, bus.measure_key(STAGE))
        yield session, root, p_stage
    finally:
        session.close()
        for proc in (measure, stage):
            if proc.poll() is None:
                stop_service(proc)


def _wait_job(session, job_id: str, timeout: float = 400.0, stage: str = STAGE) -> dict:
    """Wait until job ``job_id`` has finished (done, failed or cancelled); returns its status entry."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        jobs = {j["job"]: j for j in query(session, bus.measure_key(stage, "cmd/status"))["jobs"]}
        job = jobs[job_id]
        if job["state"] in ("done", "failed", "cancelled"):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} not finished within {timeout} s")


def _job(session, kind: str, payload: dict | None = None, timeout: float = 400.0) -> dict:
    """Submit a measurement job and wait until it is done; returns its status entry."""
    reply = query(session, bus.measure_key(STAGE, f"cmd/{kind}"), payload or {})
    assert reply["ok"], reply
    job = _wait_job(session, reply["job"], timeout)
    assert job["state"] == "done", job
    return job


@pytest.fixture(scope="module")
def measured(rig):
    session, _, _ = rig
    notices = []
    sub = session.declare_subscriber(
        bus.measure_key(STAGE, "datasets"),
        lambda sample: notices.append(bus.decode_json(sample.payload.to_bytes())),
    )
    frd = FRD.load(_job(session, "frd", {"name": "frd"})["path"])
    spectra = [Spectra.load(_job(session, "spectra", {"name": f"scan{i}"})["path"]) for i in (1, 2)]
    deadline = time.monotonic() + 10
    while len(notices) < 3 and time.monotonic() < deadline:
        time.sleep(0.1)
    sub.undeclare()
    assert [(n["kind"], n["name"]) for n in notices] == [
        ("frd", "frd"),
        ("spectra", "scan1"),
        ("spectra", "scan2"),
    ]
    return frd, spectra


@pytest.mark.slow
def test_measured_frd_matches_the_exact_sampled_open_loop(measured):
    frd, _ = measured
    params = load_stage_params()
    G = sampled_open_loop(params, frd.freq_hz, 5000.0, design_controller(params, 5000.0))
    band = (frd.freq_hz >= 1.0) & (frd.freq_hz <= 100.0)
    # element-wise errors, weighted where the element matters: relative to the largest entry of its row
    scale = np.max(np.abs(G[band]), axis=2, keepdims=True)
    rel_row = np.abs(frd.response[band] - G[band]) / scale
    diag = np.abs(frd.response[band][:, range(6), range(6)] - G[band][:, range(6), range(6)]) / np.abs(
        G[band][:, range(6), range(6)]
    )
    print(
        f"FRD 1-100 Hz: diagonal median {np.median(diag):.2e}, p95 {np.percentile(diag, 95):.2e}; "
        f"row-scaled median {np.median(rel_row):.2e}, p95 {np.percentile(rel_row, 95):.2e}"
    )
    assert np.median(diag) < 0.01 and np.percentile(diag, 95) < 0.05
    assert np.median(rel_row) < 0.01 and np.percentile(rel_row, 95) < 0.05


@pytest.mark.slow
def test_two_identical_scans_agree_apart_from_noise(measured):
    _, (s1, s2) = measured
    assert s1.regions == tuple(f"r{k}" for k in range(1, 9))
    rms1 = np.sqrt(0.5 * np.sum(np.abs(s1.spectra) ** 2, axis=0))
    rms2 = np.sqrt(0.5 * np.sum(np.abs(s2.spectra) ** 2, axis=0))
    np.testing.assert_allclose(rms2, rms1, rtol=0.05)
    diff = np.linalg.norm(s1.spectra - s2.spectra) / np.linalg.norm(s1.spectra)
    assert diff < 0.1, diff


@pytest.mark.slow
def test_design_on_measured_data_lowers_the_measured_frobenius_figure_as_predicted(rig, measured, tmp_path):
    session, root, p_stage = rig
    frd, (s1, _) = measured
    record = load_scan_record(root / "data" / "scan1.npz")
    assert record is not None and record.n > 0
    config = DesignConfig(axes={a: AxisConfig(None, 3, 0.5) for a in ("x", "z", "theta_x", "theta_y")})
    result = design([frd], s1, config, record=record)
    assert result.ok and result.stability["optimized"].verdict == "stable", result.stability[
        "optimized"
    ].reason
    job = _job(session, "spectra", {"name": "scan-opt", "design": result.to_json()})
    after = Spectra.load(job["path"])
    w = scaling(s1.spectra, "rms")
    ratio = np.sqrt(fro_integral(after.spectra, w) / fro_integral(s1.spectra, w))
    predicted = result.prediction["time_domain"]["figure_pct"]
    steady = result.prediction["steady_state"]["figure_pct"]
    print(
        f"normalized Frobenius figure: measured {100 * ratio:.1f} % of no filter "
        f"(predicted: time domain {predicted:.1f} %, steady state {steady:.1f} %)"
    )
    assert abs(100 * ratio - predicted) < 3.0  # the promise is what is measured (bench: within 0.1)
    assert 100 * ratio < 95.0
    # the service computed the same comparison, and recorded it in the job and the sidecar
    comparison = job["comparison"]
    assert comparison["measured"]["figure_pct"] == pytest.approx(100 * ratio, abs=1e-6)
    assert comparison["time_domain"]["figure_pct"] == pytest.approx(predicted)
    sidecar = json.loads((root / "data" / "scan-opt.json").read_text())
    assert sidecar["comparison"]["measured"]["figure_pct"] == pytest.approx(100 * ratio, abs=1e-6)
    for axis in config.axes:
        assert comparison["measured"]["per_axis_pct"][axis] == pytest.approx(
            comparison["time_domain"]["per_axis_pct"][axis], abs=3.0
        )
    # the CLI prints the same comparison
    (tmp_path / "result.json").write_text(json.dumps(result.to_json()))
    cmd = [sys.executable, "-m", "stagehil.cli", "measure", "spectra", "--stage", STAGE]
    cmd += ["--connect", f"tcp/127.0.0.1:{p_stage}", "--filter", str(tmp_path / "result.json")]
    res = subprocess.run(
        [*cmd, "--out", str(tmp_path / "cli-opt.npz")], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("measured "))
    measured_cli = float(line.split()[1])
    assert abs(measured_cli - predicted) < 3.0 and f"time domain {predicted:.1f} %" in line, line
    assert "per axis, measured / time domain / steady state %: x " in res.stdout


@pytest.mark.slow
def test_sidecars_say_how_it_was_measured(rig, measured):
    _, root, _ = rig
    frd_side = json.loads((root / "data" / "frd.json").read_text())
    assert frd_side["kind"] == "frd" and len(frd_side["experiments"]) == 6 and frd_side["lines"] == 333
    scan_side = json.loads((root / "data" / "scan1.json").read_text())
    assert scan_side["detrend"] == "linear" and scan_side["filter"] is None
    assert np.array(scan_side["rms_time"]).shape == (6, 8)
    assert not list((root / "data").glob(".*tmp*"))  # atomic writes leave no temporaries


@pytest.mark.slow
def test_measure_cli_against_the_running_stage(rig, tmp_path):
    _, _, p_stage = rig
    out = tmp_path / "cli-scan.npz"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "stagehil.cli",
            "measure",
            "spectra",
            "--stage",
            STAGE,
            "--connect",
            f"tcp/127.0.0.1:{p_stage}",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert Spectra.load(out).regions == tuple(f"r{k}" for k in range(1, 9))
    assert json.loads(out.with_suffix(".json").read_text())["kind"] == "spectra"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "stagehil.cli",
            "measure",
            "frd",
            "--stage",
            "nobody",
            "--connect",
            f"tcp/127.0.0.1:{p_stage}",
            "--out",
            str(tmp_path / "x.npz"),
            "--wait",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 1 and "stage nobody is not alive" in res.stderr


# --- bad requests to the measurement service ---------------------------------------------------


def _refused(session, kind: str, payload: dict, *fragments: str) -> str:
    reply = query(session, bus.measure_key(STAGE, f"cmd/{kind}"), payload)
    assert reply["ok"] is False, reply
    for fragment in fragments:
        assert fragment in reply["error"], reply
    return reply["error"]


@pytest.mark.slow
def test_existing_or_pending_dataset_names_are_refused(rig, measured):
    session, root, _ = rig
    before = (root / "data" / "frd.npz").stat().st_mtime_ns
    _refused(session, "frd", {"name": "frd"}, "frd: ", "'frd' exists", "not overwritten")
    assert (root / "data" / "frd.npz").stat().st_mtime_ns == before
    first = query(session, bus.measure_key(STAGE, "cmd/spectra"), {"name": "twice"})
    assert first["ok"], first
    _refused(session, "spectra", {"name": "twice"}, "'twice' is taken by job " + first["job"])
    _refused(session, "frd", {"name": "twice"}, "is taken")  # whatever the kind
    assert _wait_job(session, first["job"])["state"] == "done"
    _refused(session, "spectra", {"name": "twice"}, "exists")  # ... and now the file is there


@pytest.mark.parametrize(
    ("kind", "payload", "fragment"),
    [
        ("spectra", {"design": [1, 2]}, "design must be a JSON object"),
        ("spectra", {"design": "result.json"}, "design must be a JSON object"),
        ("spectra", {"design": {"format": "stagehil.filterbank/1"}}, "expected 'stagehil.design/1'"),
        ("frd", {"design": {"format": "stagehil.design/1"}}, "no design"),
        ("spectra", {"name": "../escape"}, "invalid dataset name"),
        ("spectra", {"name": ".hidden"}, "invalid dataset name"),
        ("frd", {"name": ""}, "invalid dataset name"),
        ("frd", {"name": 7}, "must be a string"),
    ],
)
@pytest.mark.slow
def test_bad_requests_are_refused_at_submit(rig, kind, payload, fragment):
    session, _, _ = rig
    jobs = len(query(session, bus.measure_key(STAGE, "cmd/status"))["jobs"])
    _refused(session, kind, payload, f"{kind}: ", fragment)
    assert len(query(session, bus.measure_key(STAGE, "cmd/status"))["jobs"]) == jobs  # nothing queued


@pytest.mark.slow
def test_design_with_invalid_filters_is_refused_at_submit_with_a_clear_error(rig):
    session, root, _ = rig
    bad = {
        "format": "stagehil.design/1",
        "stability": {"optimized": {"verdict": "stable"}},
        "filters": {"optimized": {"format": "nope"}},
    }
    reply = query(session, bus.measure_key(STAGE, "cmd/spectra"), {"name": "badfilter", "design": bad})
    assert not reply["ok"] and "'filters.optimized' is not a valid stagehil.filterbank/1" in reply["error"]
    unstable = {**bad, "stability": {"optimized": {"verdict": "unstable", "reason": "winding 1"}}}
    reply = query(session, bus.measure_key(STAGE, "cmd/spectra"), {"name": "badfilter", "design": unstable})
    assert not reply["ok"] and "certificate is 'unstable'" in reply["error"] and "winding 1" in reply["error"]
    assert not (root / "data" / "badfilter.npz").exists()
    assert query(session, bus.measure_key(STAGE, "cmd/status"))["ok"]  # the service lives on


# --- the service in-process (no stage): replies on unexpected failures, close(), valid JSON -----


def _strict_json(payload: bytes) -> dict:
    def refuse(token):
        raise AssertionError(f"invalid JSON token {token}")

    return json.loads(payload.decode(), parse_constant=refuse)


@pytest.fixture
def local(tmp_path):
    """A measurement service for an absent stage ``u1`` on an isolated session (no endpoints)."""
    import zenoh

    session = zenoh.open(bus.zenoh_config("peer"))
    service = MeasureService(session, "u1", tmp_path / "data")
    try:
        yield session, service
    finally:
        service.close()
        session.close()


def _local_query(session, command: str, payload: dict | None = None) -> dict:
    replies = [
        r.ok.payload.to_bytes()
        for r in session.get(
            bus.measure_key("u1", f"cmd/{command}"), payload=bus.encode_json(payload or {}), timeout=5
        )
        if r.ok is not None
    ]
    assert len(replies) == 1, replies
    return _strict_json(replies[0])


def test_unexpected_exception_still_gets_a_reply(local, caplog):
    session, service = local

    def broken(kind, request):
        raise RuntimeError("disk on fire")

    service._submit = broken
    t0 = time.monotonic()
    reply = _local_query(session, "frd", {})
    assert time.monotonic() - t0 < 2.0
    assert reply == {"ok": False, "error": "frd: internal error: RuntimeError('disk on fire')"}
    assert any("frd request failed" in r.getMessage() and r.exc_info for r in caplog.records)
    del service._submit  # the real one again
    reply = _local_query(session, "spectra", {"design": {"format": "x"}})  # a plain refusal, too
    assert reply["ok"] is False and "stagehil.design/1" in reply["error"]


def test_status_with_non_finite_numbers_is_valid_json(local):
    session, service = local
    with service._lock:
        service._all["frd-99"] = Job("frd-99", "frd", "n", state="done", summary={"wall_s": math.nan})
    jobs = _local_query(session, "status")["jobs"]
    assert jobs[0]["wall_s"] is None
    assert json_safe({"a": [np.float64(np.inf), np.arange(2), np.int64(3), (1.5, -math.inf)]}) == {
        "a": [None, [0, 1], 3, [1.5, None]]
    }


def test_close_cancels_queued_jobs_without_waiting_for_them(local, monkeypatch):
    session, service = local
    release, entered = threading.Event(), threading.Event()

    def blocked_measurement(*args, **kwargs):
        entered.set()
        release.wait(30)
        raise StageError("stage u1 went away")

    monkeypatch.setattr(measure_service, "measure_dataset", blocked_measurement)
    running = _local_query(session, "frd", {"name": "a"})
    assert entered.wait(5)
    queued = [_local_query(session, "frd", {"name": n}) for n in ("b", "c")]
    assert all(q["ok"] and q["state"] == "queued" for q in queued), queued
    threading.Timer(0.3, release.set).start()
    t0 = time.monotonic()
    service.close()
    assert time.monotonic() - t0 < 2.0  # the queued jobs were not run
    assert not service._worker.is_alive()
    states = {j["name"]: (j["state"], j["error"]) for j in service._status()["jobs"]}
    assert states["a"] == ("failed", "stage u1 went away"), states
    assert states["b"][0] == states["c"][0] == "cancelled", states
    assert running["ok"]
    with pytest.raises(ValueError, match="stopping"):
        service._submit("frd", {"name": "d"})


@pytest.mark.slow
def test_measure_cli_checks_its_output_before_measuring(rig, tmp_path):
    session, _, p_stage = rig
    history = len(query(session, bus.stage_cmd_key(STAGE, "status"))["history"])
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "stagehil.cli",
            "measure",
            "frd",
            "--stage",
            STAGE,
            "--connect",
            f"tcp/127.0.0.1:{p_stage}",
            "--out",
            str(tmp_path / "missing" / "frd.npz"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("stagehil measure frd: error: ") and "does not exist" in res.stderr
    assert "Traceback" not in res.stderr
    assert len(query(session, bus.stage_cmd_key(STAGE, "status"))["history"]) == history  # nothing run


@pytest.mark.slow
def test_a_job_whose_stage_experiment_is_cancelled_ends_cancelled(rig, measured):
    """Another peer cancels the experiment a job is running on the stage (``cmd/cancel``): the job
    ends ``cancelled`` with the stage's reason, writes nothing, and the service takes the next job."""
    session, root, _ = rig
    reply = query(session, bus.measure_key(STAGE, "cmd/frd"), {"name": "cut"})
    assert reply["ok"], reply
    deadline = time.monotonic() + 60
    while True:  # the job's first experiment running on the stage
        current = query(session, bus.stage_cmd_key(STAGE, "status"))["current"]
        if current is not None and current["id"].startswith("frd-"):
            break
        assert time.monotonic() < deadline, "the job's experiment did not start"
        time.sleep(0.02)
    cancelled = query(session, bus.stage_cmd_key(STAGE, "cancel"), {"experiment": current["id"]})
    assert cancelled == {"ok": True, "cancelled": [{"experiment": current["id"], "was": "running"}]}
    job = _wait_job(session, reply["job"], timeout=60)
    assert job["state"] == "cancelled", job
    reason = f"experiment {current['id']} on stage {STAGE} stopped: cancelled (cmd/cancel) during"
    assert reason in job["error"]
    assert not list((root / "data").glob("cut*"))
