"""The bus's promises to every subscriber, with a real stage process at 10 kHz and the README's
example subscriber (``examples/bus_subscriber.py``) as separate processes, one fast and one slow
(20 ms per 10 ms batch):

- free-running: every subscriber gets every batch and the end record, or is told it lost the link
  (the stage's liveliness token disappears); the stage slows to the slow one's pace;
- paced: the loop never waits; the slow subscriber loses only its own batches and the fast one is
  not delayed (latency from the batches' ``wall_time``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from stagehil import bus
from zenoh_helpers import REPO, client_session, multisine_spec, query, start_listening, stop_all, wait_alive

RATE = 10000.0
EXAMPLE = REPO / "examples" / "bus_subscriber.py"
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def stages(tmp_path_factory):
    """Two stages at 10 kHz: ``bf`` free-running and ``bp`` paced; their ports."""
    root = tmp_path_factory.mktemp("bus")
    procs, ports = [], {}
    try:
        for sid, extra in (("bf", ()), ("bp", ("--paced",))):
            args = ("stage", "run", "--id", sid, "--rate", str(RATE), *extra)
            proc, port = start_listening(
                lambda p, args=args: (*args, "--listen", f"tcp/127.0.0.1:{p}"), root / f"{sid}.log"
            )
            procs.append(proc)
            ports[sid] = port
        yield ports
    finally:
        stop_all(procs)


def _subscriber(port: int, stage: str, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, str(EXAMPLE), "--connect", f"tcp/127.0.0.1:{port}", "--stage", stage, *extra],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "ready"
    return proc


def _result(proc: subprocess.Popen, timeout: float) -> dict:
    out, _ = proc.communicate(timeout=timeout)
    return json.loads(out.strip().splitlines()[-1])


class _CallbackSubscriber:
    """A slow subscriber as the issue's user wrote it first: 20 ms of work per batch in a Zenoh
    callback, i.e. on the session's receive path (its own session, in this process)."""

    def __init__(self, port: int, stage: str) -> None:
        self.seqs: list[int] = []
        self.records: list[dict] = []
        self.lost = threading.Event()
        self._done = threading.Event()
        self.session = client_session(port)
        key = bus.stage_key(stage)
        self._token = self.session.liveliness().declare_subscriber(key, self._on_token, history=True)
        self._sub = self.session.declare_subscriber(f"{key}/*", self._on_sample)

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.lost.set()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr).endswith("/signals"):
            self.seqs.append(json.loads(sample.attachment.to_bytes())["seq"])
            time.sleep(0.02)
        else:
            self.records.append(json.loads(sample.payload.to_bytes()))
            self._done.set()

    def wait(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not (self._done.is_set() or self.lost.is_set()) and time.monotonic() < deadline:
            time.sleep(0.1)

    def close(self) -> None:
        self._sub.undeclare()
        self._token.undeclare()
        self.session.close()


def _run(port: int, stage: str, seconds: int, *slow: tuple[str, ...]) -> tuple[dict, list[dict], dict]:
    """A fast and slow example subscribers (20 ms per batch, extra arguments ``slow``) through
    one experiment: ``(fast, [slow...], stage status)``."""
    subs = [_subscriber(port, stage)] + [_subscriber(port, stage, "--delay-ms", "20", *s) for s in slow]
    try:
        with client_session(port) as session:
            wait_alive(session, bus.stage_key(stage))
            spec = multisine_spec(seconds, RATE)
            reply = query(session, bus.stage_cmd_key(stage, "excite"), {"spec": spec})
            assert reply["ok"], reply
            fast, *slow_results = (_result(p, 120) for p in subs)
            status = query(session, bus.stage_cmd_key(stage, "status"))
    finally:
        stop_all(subs)
    print(stage, "fast", fast, "\nslow", slow_results, "\nstatus dropped", status["dropped"])
    return fast, slow_results, status


def _complete(result: dict, seconds: int) -> bool:
    rec = result["record"]
    return (
        rec is not None
        and rec["state"] == "done"
        and result["batches"] == rec["batches"] == seconds * 100
        and result["seq_gaps"] == 0
        and result["samples"] == rec["samples"] == seconds * int(RATE)
    )


def test_a_slow_callback_subscriber_is_not_cut_off(stages):
    """The reproduction of the issue: one subscriber doing 20 ms of work per batch in its Zenoh
    callback. With Zenoh's shared-memory transport on (its default; off in ``bus.zenoh_config``),
    the stage ran ahead through shared memory, its 16 MB pool ran out after ~1000 batches, the
    stage blocked for Zenoh's 5 s ``wait_before_close`` and the link was closed: the subscriber got
    ~620 of 1200 batches and no end record, and was not told. Now it gets all of them."""
    seconds, port = 12, stages["bf"]
    cb = _CallbackSubscriber(port, "bf")
    try:
        with client_session(port) as session:
            wait_alive(session, bus.stage_key("bf"))
            reply = query(session, bus.stage_cmd_key("bf", "excite"), {"spec": multisine_spec(seconds, RATE)})
            assert reply["ok"], reply
            cb.wait(120)
            status = query(session, bus.stage_cmd_key("bf", "status"))
    finally:
        cb.close()
    print("callback subscriber:", len(cb.seqs), "batches", cb.records, "lost", cb.lost.is_set())
    assert cb.seqs == list(range(cb.seqs[0], cb.seqs[0] + seconds * 100)), len(cb.seqs)
    assert [r["state"] for r in cb.records] == ["done"] and not cb.lost.is_set()
    assert status["dropped"] == 0


def test_free_running_every_subscriber_gets_every_batch_or_is_told(stages):
    seconds = 4
    fast, (slow,), status = _run(stages["bf"], "bf", seconds, ())
    assert _complete(fast, seconds), fast
    assert fast["timestamped"] == fast["batches"]  # every batch has a Zenoh timestamp, too
    assert _complete(slow, seconds) or slow["lost_link"], slow
    assert status["dropped"] == 0


def test_paced_slow_subscriber_loses_only_its_own_batches(stages):
    seconds = 4
    fast, (ring, lagging), status = _run(stages["bp"], "bp", seconds, ("--ring", "8"), ())
    assert _complete(fast, seconds), fast
    assert fast["latency_p99_ms"] < 50.0, fast  # not delayed by the slow ones
    assert ring["seq_gaps"] > 0 and ring["batches"] < seconds * 100, ring  # it drops its own batches
    assert lagging["latency_p99_ms"] > 10 * fast["latency_p99_ms"], lagging  # it lags on its own
    assert status["dropped"] == 0  # the stage's loop never waited, nothing dropped for the others
