"""A Zenoh client of one stage: sends its commands and collects the batches of each experiment.

Lost data is detected, never papered over: the batches of an experiment must have consecutive
sequence numbers and add up to the sample count the stage announced, or the experiment's data
is refused with the number of lost batches/samples.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from services import bus


class StageError(RuntimeError):
    """The stage refused a command, did not answer, or the data of an experiment is incomplete."""


@dataclass(frozen=True)
class ExperimentData:
    """All samples of one experiment, (rows, len(bus.COLUMNS)) in the signals layout."""

    stage: str
    experiment: str
    data: np.ndarray
    rate_hz: float

    def _group(self, group: str) -> np.ndarray:
        start = bus.COLUMNS.index(f"{group}.x")
        return self.data[:, start : start + 6]

    @property
    def t(self) -> np.ndarray:
        return self.data[:, 0]

    @property
    def reference(self) -> np.ndarray:
        return self._group("reference")

    @property
    def error(self) -> np.ndarray:
        return self._group("error")

    @property
    def plant_input(self) -> np.ndarray:
        return self._group("plant_input")

    @property
    def excitation(self) -> np.ndarray:
        return self._group("excitation")

    @property
    def output(self) -> np.ndarray:
        """The measured position ``y = reference - error`` (the output of G), (rows, 6)."""
        return self.reference - self.error

    @property
    def region(self) -> np.ndarray:
        return self.data[:, bus.COLUMNS.index("region")].astype(int)

    @property
    def phase(self) -> np.ndarray:
        return self.data[:, bus.COLUMNS.index("phase")].astype(int)


class StageClient:
    """Commands and signal collection for stage ``stage_id`` on an open Zenoh session."""

    def __init__(self, session, stage_id: str, query_timeout_s: float = 20.0) -> None:
        self.session = session
        self.stage_id = stage_id
        self.query_timeout_s = query_timeout_s
        self._batches: dict[str, list[bus.SignalBatch]] = {}
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(bus.signals_key(stage_id), self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            batch = bus.decode_signals(sample.payload.to_bytes(), sample.attachment.to_bytes())
        except (ValueError, AttributeError):
            return  # not ours to decode: ignore rather than kill the subscriber thread
        with self._cond:
            self._batches.setdefault(batch.experiment, []).append(batch)
            self._cond.notify_all()

    def wait_alive(self, timeout_s: float = 15.0) -> None:
        """Wait until the stage's liveliness token is visible; raise StageError if it is not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(
                r.ok is not None
                for r in self.session.liveliness().get(bus.stage_key(self.stage_id), timeout=1.0)
            ):
                return
            time.sleep(0.2)
        raise StageError(
            f"stage {self.stage_id} is not alive on the bus after {timeout_s} s "
            f"(no token {bus.stage_key(self.stage_id)})"
        )

    def command(self, name: str, payload: dict | None = None) -> dict:
        """Send ``cmd/<name>`` and return the reply; raise StageError on refusal or silence."""
        key = bus.stage_cmd_key(self.stage_id, name)
        replies = list(
            self.session.get(key, payload=bus.encode_json(payload or {}), timeout=self.query_timeout_s)
        )
        for reply in replies:
            if reply.ok is not None:
                answer = bus.decode_json(reply.ok.payload.to_bytes(), f"reply of {key}")
                if not answer.get("ok"):
                    raise StageError(f"stage {self.stage_id} refused {name}: {answer.get('error')}")
                return answer
        raise StageError(
            f"stage {self.stage_id} did not answer {key} within {self.query_timeout_s} s "
            f"(is it running, and is this session connected to it?)"
        )

    def run(self, command: str, payload: dict, timeout_s: float) -> ExperimentData:
        """Start an experiment (``scan`` or ``excite``) and return its complete data."""
        answer = self.command(command, payload)
        experiment, expected = answer["experiment"], int(answer["samples"])
        status = self.command("status")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not any(b.last for b in self._batches.get(experiment, ())):
                left = deadline - time.monotonic()
                if left <= 0:
                    got = sum(b.data.shape[0] for b in self._batches.get(experiment, ()))
                    raise StageError(
                        f"experiment {experiment} on stage {self.stage_id}: no final batch within "
                        f"{timeout_s} s ({got} of {expected} samples received)"
                    )
                self._cond.wait(min(left, 1.0))
            batches = sorted(self._batches.pop(experiment), key=lambda b: b.seq)
        return ExperimentData(
            self.stage_id, experiment, _complete(batches, expected, experiment), float(status["rate_hz"])
        )

    def close(self) -> None:
        self._sub.undeclare()


def _complete(batches: list[bus.SignalBatch], expected: int, experiment: str) -> np.ndarray:
    """Concatenate the batches, refusing gaps in ``seq`` or a missing sample count."""
    seqs = np.array([b.seq for b in batches])
    gaps = int(np.sum(np.diff(seqs) - 1)) if seqs.size > 1 else 0
    rows = sum(b.data.shape[0] for b in batches)
    if gaps or rows != expected:
        raise StageError(
            f"experiment {experiment}: {gaps} batch(es) lost in transit, {expected - rows} of "
            f"{expected} samples missing; refusing to compute from incomplete data"
        )
    return np.concatenate([b.data for b in batches])
