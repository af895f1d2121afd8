"""The stage service as a separate process over real Zenoh sessions on loopback."""

from __future__ import annotations

import numpy as np
import pytest
from zenoh_helpers import (
    BatchCollector,
    client_session,
    free_port,
    query,
    start_service,
    stop_service,
    wait_alive,
)

from services import bus
from services.axes import AXES
from services.stage.model import load_stage_params

CONSTANT = bus.PHASES.index("constant")


@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    """One stage service ``t1`` (free-running, 5 kHz) and a client session connected to it."""
    port = free_port()
    log = tmp_path_factory.mktemp("stage") / "stage.log"
    proc = start_service("stage", "run", "--id", "t1", "--listen", f"tcp/127.0.0.1:{port}", log_path=log)
    session = client_session(port)
    try:
        wait_alive(session, bus.stage_key("t1"))
        collector = BatchCollector(session, "t1")
        yield proc, session, collector, log
        collector.close()
    finally:
        session.close()
        if proc.poll() is None:
            proc.kill()


def _scan(session, collector, name: str) -> np.ndarray:
    reply = query(session, bus.stage_cmd_key("t1", "scan"), {"experiment": name})
    assert reply["ok"], reply
    batches = collector.wait_last(name, timeout=240)
    seqs = [b.seq for b in batches]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "missing sequence numbers"
    assert batches[-1].dropped == 0
    return np.concatenate([b.data for b in batches])


def test_scan_of_eight_regions_at_half_a_metre_per_second(stage):
    _, session, collector, _ = stage
    data = _scan(session, collector, "scan-a")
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
    bad = query(session, bus.stage_cmd_key("t1", "excite"), {"spec": {"format": "nope"}})
    assert not bad["ok"] and "excite" in bad["error"]
    bad = query(
        session,
        bus.stage_cmd_key("t1", "filter"),
        {
            "format": "stagehil.design/1",
            "stability": {"optimized": {"verdict": "unstable", "reason": "winding 2"}},
            "filters": {"optimized": {}},
        },
    )
    assert not bad["ok"] and "certificate is 'unstable'" in bad["error"] and "winding 2" in bad["error"]
    forged = {
        "format": "stagehil.design/1",
        "stability": {"optimized": {"verdict": "stable"}},
        "filters": {
            "optimized": {
                "format": "stagehil.filterbank/1",
                "axes": {"x": [{"f_hz": 60.0, "zeta": 0.01, "rho1": 5e4, "rho2": 30.0}]},
            }
        },
    }
    bad = query(session, bus.stage_cmd_key("t1", "filter"), forged)
    assert not bad["ok"] and "exact model the loop is unstable" in bad["error"], bad
    assert query(session, bus.stage_cmd_key("t1", "status"))["filter"] is None


def _model_design(status_rate: float, K: float, zeta: float = 0.01) -> dict:
    """A design result for this stage from its exact sampled model: stable resonant modes on z at
    the floor-vibration lines, certified from the model's FRD (the stage then checks it again)."""
    from services.design.config import AxisConfig, DesignConfig
    from services.design.engine import initial_bank
    from services.design.stability import certify
    from services.frd import FRD
    from services.stage.controller import design_controller
    from services.stage.model import sampled_open_loop

    params = load_stage_params()
    freq = np.logspace(-1, np.log10(0.45 * status_rate), 3000)
    G = sampled_open_loop(params, freq, status_rate, design_controller(params, status_rate))
    frd = FRD(freq, G, AXES, AXES, source="model")
    cfg = DesignConfig(axes={"z": AxisConfig((5.7, 12.4))}, K=K, zeta=zeta)
    bank = initial_bank(frd, {"z": (5.7, 12.4)}, cfg)
    cert = certify(freq, G, bank.response(freq, AXES), AXES)
    return {
        "format": "stagehil.design/1",
        "filters": {"optimized": bank.to_json()},
        "stability": {"optimized": cert.to_dict()},
    }


def test_a_certified_filter_changes_the_next_scan(stage):
    _, session, collector, _ = stage
    col = bus.COLUMNS.index("error.z")
    before = _scan(session, collector, "scan-before")
    design = _model_design(5000.0, K=3.0)
    assert design["stability"]["optimized"]["verdict"] == "stable"
    reply = query(session, bus.stage_cmd_key("t1", "filter"), design)
    assert reply["ok"], reply
    assert query(session, bus.stage_cmd_key("t1", "status"))["filter"] == design["filters"]["optimized"]
    after = _scan(session, collector, "scan-after")
    const = before[:, bus.COLUMNS.index("phase")] == CONSTANT
    rms_before = np.sqrt(np.mean(before[const, col] ** 2))
    rms_after = np.sqrt(np.mean(after[const, col] ** 2))
    assert abs(rms_after - rms_before) > 0.02 * rms_before  # the filter acts on the z errors
    assert query(session, bus.stage_cmd_key("t1", "filter"), {"clear": True})["filter"] is None


def test_sigterm_stops_within_five_seconds(stage):
    proc, session, _, _ = stage
    elapsed = stop_service(proc, timeout=5.0)
    assert elapsed < 5.0 and proc.returncode == 0
    replies = list(session.liveliness().get(bus.stage_key("t1"), timeout=1.0))
    assert not any(r.ok is not None for r in replies)


def test_two_stages_side_by_side(tmp_path):
    ports = [free_port(), free_port()]
    procs = [
        start_service(
            "stage", "run", "--id", sid, "--listen", f"tcp/127.0.0.1:{p}", log_path=tmp_path / f"{sid}.log"
        )
        for sid, p in zip(("a", "b"), ports, strict=True)
    ]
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
        for proc in procs:
            stop_service(proc)
