"""The live recorder as a separate process: a real stage over loopback Zenoh; the recording read back
with rerun's reader."""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest
from rrd_helpers import blueprint_count, blueprint_names, read_rrd
from stagehil import bus
from stagehil.axes import AXES
from stagehil.viz.rrd import verify
from zenoh_helpers import (
    BatchCollector,
    client_session,
    free_port,
    query,
    start_listening,
    start_service,
    stop_all,
    wait_alive,
)


def _excite_spec(periods: int = 5) -> dict:
    lines = [1, 2, 3, 5, 8]
    return {
        "format": "stagehil.multisine/1",
        "rate_hz": 5000.0,
        "period_samples": 1000,
        "periods": periods,
        "transient_periods": 0,
        "inputs": ["x", "z"],
        "lines": lines,
        "amplitudes": [[1e-6] * len(lines)] * 2,
        "phases": [[0.0] * len(lines)] * 2,
    }


def _listening_addresses(port: int) -> set[str]:
    """Local IPv4 addresses with a socket listening on ``port`` (from /proc/net/tcp)."""
    found = set()
    with open("/proc/net/tcp") as f:
        table = f.read().splitlines()[1:]
    for line in table:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if state == "0A" and int(p, 16) == port:
            found.add(".".join(str(int(addr[i : i + 2], 16)) for i in (6, 4, 2, 0)))
    return found


def _wait_for(path, text: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in path.read_text():
            return
        if proc.poll() is not None:
            raise AssertionError(f"recorder exited ({proc.returncode}): {path.read_text()}")
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} in {path} within {timeout} s: {path.read_text()}")


@pytest.mark.slow
def test_live_record_of_a_real_stage_matches_the_published_batches(tmp_path, _temporary_home):
    stage_proc, port = start_listening(
        lambda p: ("stage", "run", "--id", "v14", "--listen", f"tcp/127.0.0.1:{p}"), tmp_path / "stage.log"
    )
    procs = [stage_proc]
    try:
        session = client_session(port)
        try:
            wait_alive(session, bus.stage_key("v14"))
            collector = BatchCollector(session, "v14")
            out, log = tmp_path / "run.rrd", tmp_path / "record.log"
            serve_port = free_port()
            rec_proc = start_service(
                "viz",
                "record",
                "--stage",
                "v14",
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--out",
                str(out),
                "--experiments",
                "2",
                "--serve",
                "--serve-port",
                str(serve_port),
                log_path=log,
            )
            procs.append(rec_proc)
            _wait_for(log, "recording stage v14", rec_proc)
            assert _listening_addresses(serve_port) == {"127.0.0.1"}  # the gRPC server: loopback only
            reply = query(
                session, bus.stage_cmd_key("v14", "excite"), {"spec": _excite_spec(), "experiment": "e14"}
            )
            assert reply["ok"], reply
            record = collector.wait_record("e14", 120)
            assert record["state"] == "done"
            reply = query(session, bus.stage_cmd_key("v14", "scan"), {"experiment": "scan14"})
            assert reply["ok"], reply
            assert collector.wait_record("scan14", 240)["state"] == "done"
            assert rec_proc.wait(60) == 0, log.read_text()
            batches = collector.of("e14")
            scan = np.concatenate([b.data for b in collector.of("scan14")])
            n_batches = len(batches) + len(collector.of("scan14"))
            collector.close()
        finally:
            session.close()
    finally:
        stop_all(procs)
    data = np.concatenate([np.concatenate([b.data for b in batches]), scan])
    n_exc = sum(b.data.shape[0] for b in batches)
    assert n_exc == record["samples"] == 5000
    assert (
        f"recorded {data.shape[0]} samples in {n_batches} batches, 2 experiment(s) (e14, scan14); "
        "0 batch(es) lost" in log.read_text()
    )
    ents = read_rrd(out)
    t_ns = np.round(data[:, 0] * 1e9).astype(np.int64)
    assert np.all(np.diff(t_ns) > 0)  # one stage clock across experiments
    for group in bus.SIGNAL_GROUPS:
        idx, values = ents[f"/stage/v14/{group}"].vectors("stage_time")
        assert values.shape == (data.shape[0], len(AXES))
        np.testing.assert_array_equal(idx, t_ns)
        for k, axis in enumerate(AXES):
            np.testing.assert_array_equal(values[:, k], data[:, bus.COLUMNS.index(f"{group}.{axis}")])
    for name in ("region", "phase"):
        _, values = ents[f"/stage/v14/{name}"].scalars("stage_time")
        column = data[:, bus.COLUMNS.index(name)]
        np.testing.assert_array_equal(values, column)
        change = np.flatnonzero(np.diff(np.concatenate([[-1], column])))
        states = ents[f"/stage/v14/state/{name}"]
        np.testing.assert_array_equal(np.sort(states.index["stage_time"]), t_ns[change])
    regions = [s[0] for s in ents["/stage/v14/state/region"].data["StateChange:state"]]
    assert {f"r{k}" for k in range(1, 9)} <= set(regions)
    phases = [s[0] for s in ents["/stage/v14/state/phase"].data["StateChange:state"]]
    assert phases[0] == "excite" and "constant" in phases
    assert ents["/stage/v14/experiments"].data["TextLog:text"][0] == [
        f"e14: done, 5000 samples, {len(batches)} batches"
    ]
    assert blueprint_count(out) == 1
    assert {"Stage", "v14 error", "v14 region / phase", "v14 experiments"} <= blueprint_names(out)
    ok, text = verify(out)
    assert ok, text
    # nothing rerun-related was written to the (temporary) home: analytics are off
    assert not [p for p in _temporary_home.rglob("*") if "rerun" in p.name.lower()]


@pytest.mark.slow
def test_record_stops_on_sigterm_with_a_valid_file(tmp_path):
    out, log = tmp_path / "idle.rrd", tmp_path / "idle.log"
    proc = start_service("viz", "record", "--stage", "nobody14", "--out", str(out), log_path=log)
    try:
        _wait_for(log, "recording stage nobody14", proc)
        _wait_for(log, "stage nobody14 is not visible on the bus yet", proc)
    finally:
        stop_all([proc])
    assert proc.returncode == 0, log.read_text()
    assert "recorded 0 samples in 0 batches, 0 experiment(s); 0 batch(es) lost" in log.read_text()
    ok, text = verify(out)
    assert ok, text
    assert blueprint_count(out) == 1
