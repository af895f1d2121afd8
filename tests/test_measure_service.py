"""The measurement service against a running stage, both separate processes, over real Zenoh on
loopback: FRD accuracy against the exact sampled open loop, reproducible spectra, and the whole
loop (measure -> design -> install -> scan) lowering the measured normalized Frobenius figure."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from zenoh_helpers import client_session, free_port, query, start_service, stop_service, wait_alive

from services import bus
from services.design.config import AxisConfig, DesignConfig
from services.design.engine import design
from services.design.metrics import fro_integral, scaling
from services.frd import FRD
from services.spectra import Spectra
from services.stage.controller import design_controller
from services.stage.model import load_stage_params, sampled_open_loop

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


def _job(session, kind: str, payload: dict | None = None, timeout: float = 400.0) -> dict:
    """Submit a measurement job and wait until it is done; returns its status entry."""
    reply = query(session, bus.measure_key(STAGE, f"cmd/{kind}"), payload or {})
    assert reply["ok"], reply
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        jobs = {j["job"]: j for j in query(session, bus.measure_key(STAGE, "cmd/status"))["jobs"]}
        job = jobs[reply["job"]]
        if job["state"] in ("done", "failed"):
            assert job["state"] == "done", job
            return job
        time.sleep(0.5)
    raise AssertionError(f"job {reply['job']} not done within {timeout} s")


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


def test_two_identical_scans_agree_apart_from_noise(measured):
    _, (s1, s2) = measured
    assert s1.regions == tuple(f"r{k}" for k in range(1, 9))
    rms1 = np.sqrt(0.5 * np.sum(np.abs(s1.spectra) ** 2, axis=0))
    rms2 = np.sqrt(0.5 * np.sum(np.abs(s2.spectra) ** 2, axis=0))
    np.testing.assert_allclose(rms2, rms1, rtol=0.05)
    diff = np.linalg.norm(s1.spectra - s2.spectra) / np.linalg.norm(s1.spectra)
    assert diff < 0.1, diff


def test_design_on_measured_data_lowers_the_measured_frobenius_figure(rig, measured):
    session, _, _ = rig
    frd, (s1, _) = measured
    config = DesignConfig(axes={a: AxisConfig(None, 3, 0.5) for a in ("x", "z", "theta_x", "theta_y")})
    result = design([frd], s1, config)
    assert result.ok and result.stability["optimized"].verdict == "stable", result.stability[
        "optimized"
    ].reason
    after = Spectra.load(_job(session, "spectra", {"name": "scan-opt", "design": result.to_json()})["path"])
    w = scaling(s1.spectra, "rms")
    ratio = np.sqrt(fro_integral(after.spectra, w) / fro_integral(s1.spectra, w))
    predicted = np.sqrt(result.metrics["optimized"].fro_integral / result.metrics["without"].fro_integral)
    print(
        f"normalized Frobenius figure: measured {100 * ratio:.1f} % of no filter "
        f"(predicted {100 * predicted:.1f} %)"
    )
    assert ratio < 1.0


def test_sidecars_say_how_it_was_measured(rig, measured):
    _, root, _ = rig
    frd_side = json.loads((root / "data" / "frd.json").read_text())
    assert frd_side["kind"] == "frd" and len(frd_side["experiments"]) == 6 and frd_side["lines"] == 333
    scan_side = json.loads((root / "data" / "scan1.json").read_text())
    assert scan_side["detrend"] == "linear" and scan_side["filter"] is None
    assert np.array(scan_side["rms_time"]).shape == (6, 8)
    assert not list((root / "data").glob(".*tmp*"))  # atomic writes leave no temporaries


def test_measure_cli_against_the_running_stage(rig, tmp_path):
    _, _, p_stage = rig
    out = tmp_path / "cli-scan.npz"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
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
            "services.cli",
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
