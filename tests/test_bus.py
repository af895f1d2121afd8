"""The bus module: codecs against an independent decode, key expressions, and the publisher's
paced (drop and count) and free-running (backpressure) behaviour with a real Zenoh session and a
subscriber in the same process that is stuck in its callback."""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import pytest
from stagehil import bus
from stagehil.measure.client import StageError, _complete
from stagehil.stage.runner import LoopBatch


def _batch(rows: int, seed: int = 0) -> LoopBatch:
    rng = np.random.default_rng(seed)
    six = lambda: rng.normal(size=(rows, 6))  # noqa: E731
    return LoopBatch(np.arange(rows) / 5000.0, six(), six(), six(), six(), np.full(rows, 3), np.full(rows, 2))


def test_signals_codec_decodes_with_plain_numpy():
    data = np.random.default_rng(1).normal(size=(50, len(bus.COLUMNS)))
    payload, attachment = bus.encode_signals(bus.SignalBatch("s1", 7, "scan-1", data, dropped=2, last=True))
    meta = json.loads(attachment)  # what a third-party subscriber does, from the README
    assert meta["format"] == "stagehil.signals/1" and meta["seq"] == 7 and meta["last"] is True
    raw = np.frombuffer(payload, "<f8").reshape(meta["rows"], len(meta["columns"]))
    np.testing.assert_array_equal(raw, data)
    assert meta["columns"][1] == "reference.x" and meta["columns"][-2:] == ["region", "phase"]
    back = bus.decode_signals(payload, attachment)
    assert back.seq == 7 and back.dropped == 2 and back.last and np.array_equal(back.data, data)
    np.testing.assert_array_equal(back.group("error"), data[:, 7:13])
    with pytest.raises(ValueError, match="expected 50 x 27"):
        bus.decode_signals(payload[:-8], attachment)
    with pytest.raises(ValueError, match="not JSON"):
        bus.decode_signals(payload, b"\xff")


def test_wall_time_round_trip_and_refusal():
    data = np.zeros((3, len(bus.COLUMNS)))
    payload, attachment = bus.encode_signals(bus.SignalBatch("s1", 1, "e", data, wall_time=1.8e9 + 0.25))
    assert json.loads(attachment)["wall_time"] == 1.8e9 + 0.25
    assert bus.decode_signals(payload, attachment).wall_time == 1.8e9 + 0.25
    meta = json.loads(attachment)
    for bad in ("now", True, float("nan")):
        with pytest.raises(ValueError, match="'wall_time' must be a number"):
            bus.decode_signals(payload, json.dumps({**meta, "wall_time": bad}).encode())
    del meta["wall_time"]  # optional: a batch without it decodes with wall_time None
    assert bus.decode_signals(payload, json.dumps(meta).encode()).wall_time is None


def test_every_queryable_answers_through_one_helper(caplog):
    """``bus.answer_query``: a refusal for bad JSON or a ValueError, an internal error (logged)
    for anything else, and for a reply that cannot be encoded; every query gets exactly one reply."""
    import zenoh

    def handle(request: dict) -> dict:
        if request.get("boom"):
            raise RuntimeError("boom")
        if request.get("unencodable"):
            return {"ok": True, "x": object()}
        if "n" not in request:
            raise ValueError("missing n")
        return {"ok": True, "n": request["n"]}

    log = logging.getLogger("test.answer")
    with zenoh.open(bus.zenoh_config("peer")) as session:
        q = session.declare_queryable("t/cmd/x", lambda query: bus.answer_query(query, "x", handle, log))

        def ask(payload: bytes) -> list[dict]:
            replies = session.get("t/cmd/x", payload=payload, timeout=5)
            return [bus.decode_json(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]

        assert ask(b'{"n": 3}') == [{"ok": True, "n": 3}]
        assert ask(b"{}") == [{"ok": False, "error": "x: missing n"}]
        assert ask(b"[") == [{"ok": False, "error": ask(b"[")[0]["error"]}]
        assert ask(b"[")[0]["error"].startswith("x: x request is not valid JSON")
        assert ask(b'{"boom": true}') == [{"ok": False, "error": "x: internal error: RuntimeError('boom')"}]
        (reply,) = ask(b'{"unencodable": true}')
        assert reply["ok"] is False and reply["error"].startswith("x: internal error: reply not encodable")
        q.undeclare()
    assert any("x reply not encodable" in r.getMessage() and r.exc_info for r in caplog.records)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: m.pop("columns"), "lacks \\['columns'\\]"),
        (lambda m: m.pop("seq"), "lacks \\['seq'\\]"),
        (lambda m: m.update(columns=None), "'columns' must be a list of strings"),
        (lambda m: m.update(columns=7), "'columns' must be a list of strings"),
        (lambda m: m.update(rows="5"), "'rows' must be an integer"),
        (lambda m: m.update(rows=None), "'rows' must be an integer"),
        (lambda m: m.update(seq=-1), "'seq' must be an integer"),
        (lambda m: m.update(seq=1.5), "'seq' must be an integer"),
        (lambda m: m.update(dropped="x"), "'dropped' must be an integer"),
        (lambda m: m.update(last="yes"), "'last' must be true or false"),
        (lambda m: m.update(experiment=3), "'experiment' must be a string"),
        (lambda m: m.update(stage=None), "'stage' must be a string"),
    ],
)
def test_every_malformed_signal_batch_is_a_value_error(change, match):
    data = np.zeros((5, len(bus.COLUMNS)))
    payload, attachment = bus.encode_signals(bus.SignalBatch("s1", 1, "e", data))
    meta = json.loads(attachment)
    change(meta)
    with pytest.raises(ValueError, match=match):
        bus.decode_signals(payload, json.dumps(meta).encode())


def test_malformed_messages_of_other_shapes_are_value_errors():
    data = np.zeros((5, len(bus.COLUMNS)))
    payload, attachment = bus.encode_signals(bus.SignalBatch("s1", 1, "e", data))
    for bad_attachment in (b"[1, 2]", b"null", b"3", None):
        with pytest.raises(ValueError):
            bus.decode_signals(payload, bad_attachment)
    with pytest.raises(ValueError, match="whole number of float64"):
        bus.decode_signals(payload[:-3], attachment)
    with pytest.raises(ValueError, match="payload is not bytes"):
        bus.decode_signals(None, attachment)
    with pytest.raises(ValueError, match="format"):
        bus.decode_signals(payload, json.dumps({"format": "other"}).encode())


def test_experiment_record_round_trip_and_refusals():
    rec = bus.experiment_record("s1", "scan-1", "done", error=None, samples=10, batches=1, filter=None)
    assert bus.decode_experiment_record(bus.encode_json(rec)) == rec
    assert set(rec) >= {"experiment", "state", "error", "samples", "batches", "filter"}
    with pytest.raises(ValueError, match="state"):
        bus.experiment_record("s1", "x", "finished", error=None, samples=0, batches=0, filter=None)
    for change in ({"state": "odd"}, {"samples": -1}, {"experiment": 5}, {"filter": [1]}, {"format": "x"}):
        with pytest.raises(ValueError):
            bus.decode_experiment_record(bus.encode_json({**rec, **change}))


def test_keys_and_ids():
    assert bus.signals_key("s1") == "stagehil/stage/s1/signals"
    assert bus.experiments_key("s1") == "stagehil/stage/s1/experiments"
    assert bus.stage_cmd_key("s1", "scan") == "stagehil/stage/s1/cmd/scan"
    assert bus.measure_key("s1") == "stagehil/measure/s1"
    for bad in ("a/b", "*", "", " s"):
        with pytest.raises(ValueError, match="invalid stage id"):
            bus.stage_key(bad)
    with pytest.raises(ValueError, match="must be a JSON object"):
        bus.decode_json(b"[1]")


class _StuckSubscriber:
    """A subscriber in the same process whose callback blocks until released: the session's
    callback channel fills, then the publisher thread is stuck in ``put``."""

    def __init__(self, session, stage_id: str) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()
        self.batches: list[bus.SignalBatch] = []
        self.records: list[dict] = []
        self.order: list[str] = []
        self._sub = session.declare_subscriber(f"{bus.stage_key(stage_id)}/*", self._on_sample)

    def _on_sample(self, sample) -> None:
        self.entered.set()
        assert self.release.wait(30.0), "never released"
        if str(sample.key_expr).endswith("/signals"):
            self.batches.append(bus.decode_signals(sample.payload.to_bytes(), sample.attachment.to_bytes()))
            self.order.append("batch")
        else:
            self.records.append(bus.decode_experiment_record(sample.payload.to_bytes()))
            self.order.append("record")

    def undeclare(self) -> None:
        self._sub.undeclare()


def _wait_for(predicate, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def _settled(value, quiet: float = 0.3, timeout: float = 30.0):
    """``value()`` once it has not changed for ``quiet`` seconds."""
    deadline = time.monotonic() + timeout
    last, since = value(), time.monotonic()
    while time.monotonic() - since < quiet:
        assert time.monotonic() < deadline, "never settled"
        time.sleep(0.02)
        if (now := value()) != last:
            last, since = now, time.monotonic()
    return last


@pytest.mark.slow
def test_paced_publisher_drops_and_counts_while_the_network_is_stuck():
    """block=False (paced stage): with the publisher thread stuck behind a subscriber that does not
    consume, submit still returns; what does not fit the queue is dropped and counted, and the
    sequence numbers show the gap."""
    import zenoh
    from stagehil.stage.publisher import SignalPublisher

    n = 2000
    with zenoh.open(bus.zenoh_config("peer")) as session:
        sub = _StuckSubscriber(session, "paced")
        pub = SignalPublisher(session, "paced", block=False, maxsize=4)
        batch = _batch(50)
        pub.submit("exp", batch, last=False)
        assert sub.entered.wait(10.0)
        done = threading.Event()

        def burst() -> None:
            for _ in range(n - 1):
                pub.submit("exp", batch, last=False)
            done.set()

        threading.Thread(target=burst, daemon=True).start()
        assert done.wait(30.0), "submit blocked although the publisher must drop (paced)"
        assert not sub.release.is_set() and len(sub.batches) == 0  # the subscriber is still stuck
        assert pub.dropped > 0
        sub.release.set()
        pub.close(timeout=20.0)
        _wait_for(lambda: len(sub.batches) == pub.published)
        sub.undeclare()
    assert pub.published + pub.dropped == n and pub.discarded == 0
    seqs = [b.seq for b in sub.batches]
    assert seqs == sorted(seqs) and seqs[0] == 0
    gaps = int(np.sum(np.diff(seqs) - 1)) + (n - 1 - seqs[-1])  # inner gaps + the missing tail
    assert gaps == pub.dropped  # every drop is visible in seq
    # each batch says how many were dropped before it (here: every gap before its seq)
    assert [b.dropped for b in sub.batches] == [b.seq - i for i, b in enumerate(sub.batches)]


@pytest.mark.slow
def test_free_running_publisher_waits_and_loses_nothing():
    """block=True (free-running stage): submit waits while the subscriber is stuck (backpressure),
    nothing is dropped, and the end record arrives after every batch."""
    import zenoh
    from stagehil.stage.publisher import SignalPublisher

    n = 1000
    with zenoh.open(bus.zenoh_config("peer")) as session:
        sub = _StuckSubscriber(session, "free")
        pub = SignalPublisher(session, "free", block=True, maxsize=4)
        batch = _batch(50)
        submitted = []

        def run() -> None:
            for k in range(n):
                pub.submit("exp", batch, last=k == n - 1)
                submitted.append(k)
            rec = bus.experiment_record(
                "free", "exp", "done", error=None, samples=50 * n, batches=n, filter=None
            )
            pub.finish(rec)

        worker = threading.Thread(target=run, daemon=True)
        worker.start()
        assert sub.entered.wait(10.0)
        stalled = _settled(lambda: len(submitted))  # the producer stops making progress ...
        assert worker.is_alive() and stalled < n and pub._queue.full()  # ... it waits for room
        assert pub.dropped == 0
        sub.release.set()
        worker.join(30.0)
        assert not worker.is_alive()
        pub.close(timeout=20.0)
        _wait_for(lambda: len(sub.records) == 1)
        sub.undeclare()
    assert pub.dropped == 0 and pub.published == n
    assert [b.seq for b in sub.batches] == list(range(n))
    assert sub.order == ["batch"] * n + ["record"] and sub.records[0]["batches"] == n


@pytest.mark.slow
def test_closing_a_stuck_publisher_is_quiet_and_prompt(caplog):
    """close() with a full queue and the thread stuck in the network: it gives up after its
    timeout, counts what was not delivered, and logs no traceback."""
    import zenoh
    from stagehil.stage.publisher import SignalPublisher

    with zenoh.open(bus.zenoh_config("peer")) as session:
        sub = _StuckSubscriber(session, "stuck")
        pub = SignalPublisher(session, "stuck", block=False, maxsize=4)
        assert pub.submit("exp", _batch(5), last=False)
        assert sub.entered.wait(10.0)
        for _ in range(100):  # fill the network's buffers, then the queue: the thread is stuck
            for _ in range(100):
                pub.submit("exp", _batch(5), last=False)
            _settled(lambda: pub.published, quiet=0.2)
            if pub._queue.full():
                break
        assert pub._queue.full()
        with caplog.at_level(logging.DEBUG, logger="stagehil.stage.service"):
            t0 = time.monotonic()
            pub.close(timeout=0.5)
            elapsed = time.monotonic() - t0
        assert elapsed < 10.0  # generous: it does not wait for the subscriber
        assert pub.discarded >= 4
        assert not pub.submit("exp", _batch(5), last=False)  # closed: dropped, not queued
        sub.release.set()
        sub.undeclare()
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records]


@pytest.mark.slow
def test_incomplete_experiment_data_is_refused():
    data = np.zeros((10, len(bus.COLUMNS)))
    batches = [bus.SignalBatch("s", k, "e", data) for k in (4, 5, 7, 8)]
    with pytest.raises(StageError, match="1 batch\\(es\\) lost in transit, 10 of 50 samples missing"):
        _complete(batches, 50, "e")
    with pytest.raises(StageError, match="10 of 40 samples missing"):  # the first batch never arrived
        _complete([bus.SignalBatch("s", k, "e", data) for k in (1, 2, 3)], 40, "e")
    assert _complete([bus.SignalBatch("s", k, "e", data) for k in (1, 2)], 20, "e").shape == (20, 27)
    with pytest.raises(StageError, match="3 message\\(s\\) from the stage could not be decoded"):
        _complete(batches, 50, "e", undecodable=3)


class _FakeStage:
    """Just enough of a stage on an in-process session for the client: the liveliness token and
    ``scan``/``status`` queryables that accept but never run anything (``publish`` sends by hand)."""

    def __init__(self, session, stage_id: str) -> None:
        self.session, self.stage_id = session, stage_id
        self.token = session.liveliness().declare_token(bus.stage_key(stage_id))
        self.queryables = [
            session.declare_queryable(bus.stage_cmd_key(stage_id, c), self._reply(c))
            for c in ("scan", "status")
        ]
        self.requests: list[dict] = []

    def _reply(self, command: str):
        def handle(query) -> None:
            request = bus.decode_json(query.payload.to_bytes() if query.payload is not None else None)
            self.requests.append(request)
            names = [r["experiment"] for r in self.requests if "experiment" in r]
            history = [{"id": n, "state": "running"} for n in names]
            answer = {"ok": True, "rate_hz": 5000.0, "history": history}
            if command == "scan":
                answer = {"ok": True, "experiment": request["experiment"], "samples": 100}
            query.reply(query.key_expr, bus.encode_json(answer))

        return handle

    def close(self) -> None:
        for q in self.queryables:
            q.undeclare()
        if self.token is not None:
            self.token.undeclare()


@pytest.mark.slow
def test_client_gives_up_when_the_stage_disappears_and_forgets_the_experiment():
    import zenoh
    from stagehil.measure.client import StageClient

    with zenoh.open(bus.zenoh_config("peer")) as session:
        stage = _FakeStage(session, "ghost")
        client = StageClient(session, "ghost", stall_s=0.5)
        try:
            threading.Timer(1.0, lambda: (stage.token.undeclare(), setattr(stage, "token", None))).start()
            t0 = time.monotonic()
            with pytest.raises(StageError, match="stage ghost is gone during scan-[0-9a-f]{12}"):
                client.run("scan", {}, timeout_s=60)
            assert time.monotonic() - t0 < 30  # the token, not the overall timeout
            assert client._pending == {}  # nothing kept
            assert stage.requests[0]["experiment"].startswith("scan-")
        finally:
            client.close()
            stage.close()


@pytest.mark.slow
def test_client_reports_a_stopped_experiment_and_ignores_others_batches():
    import zenoh
    from stagehil.measure.client import StageClient

    with zenoh.open(bus.zenoh_config("peer")) as session:
        stage = _FakeStage(session, "fake")
        signals = session.declare_publisher(bus.signals_key("fake"))
        records = session.declare_publisher(bus.experiments_key("fake"))
        client = StageClient(session, "fake", stall_s=5.0)
        try:
            data = np.zeros((10, len(bus.COLUMNS)))

            def send() -> None:
                while not stage.requests:
                    time.sleep(0.01)
                name = stage.requests[0]["experiment"]
                for seq, exp in enumerate(("someone-else", name, name)):
                    payload, att = bus.encode_signals(bus.SignalBatch("fake", seq, exp, data))
                    signals.put(payload, attachment=att)
                signals.put(b"garbage", attachment=b"{}")
                rec = bus.experiment_record(
                    "fake",
                    name,
                    "stopped",
                    error="the stage was shut down",
                    samples=20,
                    batches=2,
                    filter=None,
                )
                records.put(bus.encode_json(rec))

            threading.Thread(target=send, daemon=True).start()
            with pytest.raises(StageError) as info:
                client.run("scan", {"experiment": "mine"}, timeout_s=30)
            message = str(info.value)
            assert message.startswith("experiment mine on stage fake stopped: the stage was shut down")
            assert "(20 of 100 samples received)" in message  # the other experiment's batch is ignored
            assert "1 message(s) from the stage could not be decoded" in message
            assert client._pending == {}
        finally:
            client.close()
            signals.undeclare()
            records.undeclare()
            stage.close()
