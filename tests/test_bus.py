"""The bus module: codecs against an independent decode, key expressions, and the publisher's
never-blocking behaviour with a real Zenoh session."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services import bus
from services.measure.client import StageError, _complete
from services.stage.runner import LoopBatch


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


def test_keys_and_ids():
    assert bus.signals_key("s1") == "stagehil/stage/s1/signals"
    assert bus.stage_cmd_key("s1", "scan") == "stagehil/stage/s1/cmd/scan"
    assert bus.measure_key("s1") == "stagehil/measure/s1"
    for bad in ("a/b", "*", "", " s"):
        with pytest.raises(ValueError, match="invalid stage id"):
            bus.stage_key(bad)
    with pytest.raises(ValueError, match="must be a JSON object"):
        bus.decode_json(b"[1]")


def test_publisher_never_blocks_and_counts_drops():
    """A burst far faster than the network thread: submit returns at once, excess batches are dropped
    and counted, and sequence numbers count every batch so the gap is visible to subscribers."""
    import zenoh

    from services.stage.service import SignalPublisher

    with zenoh.open(bus.zenoh_config("peer")) as session:
        pub = SignalPublisher(session, "burst", maxsize=4)
        batch = _batch(50)
        for _ in range(2000):
            pub.submit("exp", batch, last=False)
        submitted_dropped = pub.dropped
        pub.close()
    assert submitted_dropped > 0
    assert pub.published + pub.dropped == 2000


def test_incomplete_experiment_data_is_refused():
    data = np.zeros((10, len(bus.COLUMNS)))
    batches = [bus.SignalBatch("s", k, "e", data) for k in (4, 5, 7, 8)]
    with pytest.raises(StageError, match="1 batch\\(es\\) lost in transit, 10 of 50 samples missing"):
        _complete(batches, 50, "e")
    with pytest.raises(StageError, match="10 of 40 samples missing"):  # the first batch never arrived
        _complete([bus.SignalBatch("s", k, "e", data) for k in (1, 2, 3)], 40, "e")
    assert _complete([bus.SignalBatch("s", k, "e", data) for k in (1, 2)], 20, "e").shape == (20, 27)
