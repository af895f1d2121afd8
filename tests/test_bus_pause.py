"""A stage or a client paused (SIGSTOP) for 20 s in the middle of an experiment, with real
processes over Zenoh on loopback: the measurement ends, succeeded or failed with the reason,
within 10 s of the stage finishing (or of the client resuming, if the stage finished while the
client was stopped), never waiting for its whole timeout."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import pytest
from stagehil import bus
from stagehil.measure.client import StageClient, StageError
from zenoh_helpers import REPO, client_session, multisine_spec, query, start_listening, stop_all, wait_alive

pytestmark = pytest.mark.slow
PAUSE_S = 20.0

CLIENT = """
import json, sys, time
import zenoh
from stagehil import bus
from stagehil.measure.client import StageClient, StageError
port, stage, spec = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
with zenoh.open(bus.zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])) as session:
    client = StageClient(session, stage)
    client.wait_alive(30)
    print("ready", flush=True)
    try:
        data = client.run("excite", {"spec": spec}, timeout_s=900)
        outcome = {"ok": True, "samples": int(data.data.shape[0])}
    except StageError as exc:
        outcome = {"ok": False, "error": str(exc)}
    client.close()
print(json.dumps({**outcome, "end": time.time()}), flush=True)
"""


def _stage(tmp_path, sid: str):
    return start_listening(
        lambda p: ("stage", "run", "--id", sid, "--paced", "--listen", f"tcp/127.0.0.1:{p}"),
        tmp_path / f"{sid}.log",
    )


def _running(session, sid: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while query(session, bus.stage_cmd_key(sid, "status"))["state"] != "running":
        assert time.monotonic() < deadline, f"stage {sid} never ran"
        time.sleep(0.1)


def _stage_end(session, sid: str, timeout: float = 60.0) -> dict:
    """The stage's own summary of its (only) experiment once it ended, with its wall-clock end."""
    deadline = time.monotonic() + timeout
    while True:
        status = query(session, bus.stage_cmd_key(sid, "status"))
        if status["history"] and "record" in status["history"][-1]:
            return status["history"][-1]
        assert time.monotonic() < deadline, status
        time.sleep(0.05)


def test_paused_client_and_paused_stage_end_the_measurement(tmp_path):
    """Two paced stages side by side: on ``pc`` the client process is stopped 1 s into a 6 s
    experiment; on ``ps`` the stage itself is stopped 1 s into its 6 s experiment."""
    (pc, p_pc), (ps, p_ps) = _stage(tmp_path, "pc"), _stage(tmp_path, "ps")
    paused_client = None
    try:
        with client_session(p_pc, p_ps) as session:
            wait_alive(session, bus.stage_key("pc"))
            wait_alive(session, bus.stage_key("ps"))
            paused_client = subprocess.Popen(
                [sys.executable, "-c", CLIENT, str(p_pc), "pc", json.dumps(multisine_spec(6, 5000.0))],
                cwd=REPO,
                stdout=subprocess.PIPE,
                text=True,
            )
            assert paused_client.stdout.readline().strip() == "ready"
            client = StageClient(session, "ps")
            outcome: dict = {}

            def wait_on_ps() -> None:
                try:
                    client.run("excite", {"spec": multisine_spec(6, 5000.0)}, timeout_s=900)
                    outcome["ok"] = True
                except StageError as exc:
                    outcome["error"] = str(exc)
                outcome["end"] = time.time()

            waiter = threading.Thread(target=wait_on_ps)
            waiter.start()
            _running(session, "pc")
            _running(session, "ps")
            time.sleep(1.0)
            paused_client.send_signal(signal.SIGSTOP)
            ps.send_signal(signal.SIGSTOP)
            paused_at = time.time()
            time.sleep(PAUSE_S)
            for proc in (paused_client, ps):
                proc.send_signal(signal.SIGCONT)
            resumed = time.time()
            out, _ = paused_client.communicate(timeout=60)
            waiter.join(60)
            client.close()
            pc_end = _stage_end(session, "pc")
            ps_end = _stage_end(session, "ps")
        pc_outcome = json.loads(out.strip().splitlines()[-1])
        print("paused client:", pc_outcome, "\nstage pc:", pc_end)
        print("client of the paused stage:", outcome, "\nstage ps:", ps_end)
        # the stage pc finished during the client's pause: the client ends soon after it resumes,
        # and says why its data is incomplete
        assert pc_end["state"] == "done"
        assert pc_outcome["ok"] is False, pc_outcome
        assert "lost in transit" in pc_outcome["error"] and " 0 batch(es)" not in pc_outcome["error"]
        assert pc_outcome["error"].endswith(
            "the link to the stage was lost and re-established during the experiment"
        )
        assert pc_outcome["end"] - resumed < 10.0
        # the paused stage: its client hears it is gone (within the lease), long before its end
        assert outcome["error"].startswith("stage ps is gone during excite-"), outcome
        assert outcome["end"] - paused_at < 3.0  # the bus lease (2 s), not a timeout
        assert ps_end["state"] == "done"  # and the stage itself ran on after its pause
    finally:
        if paused_client is not None and paused_client.poll() is None:
            paused_client.send_signal(signal.SIGCONT)
        stop_all([p for p in (paused_client, pc, ps) if p is not None])
