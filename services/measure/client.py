"""A Zenoh client of one stage: sends its commands and collects the batches of each experiment.

An experiment ends with the stage's end-of-experiment record (``stagehil/stage/<id>/experiments``),
which always follows the experiment's batches: the client waits for it (not for the batch flagged
``last``, which a stopped or failed experiment never sends). A stopped or failed experiment raises
:class:`StageError` with the stage's reason; so does a stage whose liveliness token disappears
while the client waits.

Lost data is detected, never papered over: the batches of an experiment must have consecutive
sequence numbers and add up to the sample count the stage announced, or the experiment's data
is refused with the number of lost batches/samples.

Only experiments started by this client are collected (registered before the command is sent);
their batches are released when :meth:`StageClient.run` returns or fails.
"""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np
from stagehil import bus


def experiment_name(kind: str) -> str:
    """A name unique across clients: ``<kind>-<12 hex digits>``."""
    return f"{kind}-{uuid.uuid4().hex[:12]}"


class StageError(RuntimeError):
    """The stage refused a command, did not answer, or the data of an experiment is incomplete."""


@dataclass(frozen=True)
class ExperimentData:
    """All samples of one experiment, (rows, len(bus.COLUMNS)) in the signals layout."""

    stage: str
    experiment: str
    data: np.ndarray
    rate_hz: float
    record: dict = field(default_factory=dict)  # the stage's end-of-experiment record

    @property
    def filter(self) -> dict | None:
        """The filter bank (``stagehil.filterbank/1``) the stage had installed during the run."""
        return self.record.get("filter")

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


@dataclass
class _Pending:
    """An experiment this client waits for: its batches so far and, at the end, its record."""

    batches: list = field(default_factory=list)
    record: dict | None = None
    activity: float = field(default_factory=time.monotonic)  # when something last arrived


class StageClient:
    """Commands and signal collection for stage ``stage_id`` on an open Zenoh session.

    ``stall_s``: while an experiment runs, after this long without a batch or a record the client
    checks the stage's liveliness token and gives up if it is gone.
    """

    def __init__(self, session, stage_id: str, query_timeout_s: float = 20.0, stall_s: float = 30.0) -> None:
        self.session = session
        self.stage_id = stage_id
        self.query_timeout_s = query_timeout_s
        self.stall_s = stall_s
        self.undecodable = 0  # messages on the signals/experiments keys that could not be decoded
        self._pending: dict[str, _Pending] = {}
        self._cond = threading.Condition()
        self._signals_key = bus.signals_key(stage_id)
        self._experiments_key = bus.experiments_key(stage_id)
        # one subscriber for both keys: one callback thread, so a record is handled after the
        # batches that were published before it
        self._sub = session.declare_subscriber(f"{bus.stage_key(stage_id)}/*", self._on_sample)

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        if key not in (self._signals_key, self._experiments_key):
            return
        try:
            if key == self._signals_key:
                if sample.attachment is None:
                    raise ValueError("signal batch without attachment")
                batch = bus.decode_signals(sample.payload.to_bytes(), sample.attachment.to_bytes())
                name, record = batch.experiment, None
            else:
                record = bus.decode_experiment_record(sample.payload.to_bytes())
                name = record["experiment"]
        except ValueError:
            with self._cond:
                self.undecodable += 1  # counted and reported, rather than kill the subscriber thread
            return
        with self._cond:
            pending = self._pending.get(name)
            if pending is None:
                return  # not an experiment of this client
            if record is None:
                pending.batches.append(batch)
            else:
                pending.record = record
            pending.activity = time.monotonic()
            self._cond.notify_all()

    def alive(self, timeout_s: float = 2.0) -> bool:
        """Whether the stage's liveliness token is visible now."""
        replies = self.session.liveliness().get(bus.stage_key(self.stage_id), timeout=timeout_s)
        return any(r.ok is not None for r in replies)

    def wait_alive(self, timeout_s: float = 15.0) -> None:
        """Wait until the stage's liveliness token is visible; raise StageError if it is not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.alive(1.0):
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
        """Start an experiment (``scan`` or ``excite``) and return its complete data.

        Without ``payload["experiment"]`` the experiment is named ``<command>-<uuid>``. Raises
        StageError if the stage refuses, the experiment stops or fails, the stage disappears, the
        data is incomplete, or no end record arrives within ``timeout_s``."""
        name = payload.get("experiment") or experiment_name(command)
        if not isinstance(name, str):
            raise StageError(f"experiment name must be a string, got {name!r}")
        with self._cond:
            if name in self._pending:
                raise StageError(f"experiment {name} is already being collected by this client")
            self._pending[name] = _Pending()
            bad0 = self.undecodable
        try:
            answer = self.command(command, {**payload, "experiment": name})
            if answer.get("experiment") != name:
                raise StageError(
                    f"stage {self.stage_id} named the experiment {answer.get('experiment')!r}, not {name!r}"
                )
            expected = int(answer["samples"])
            rate_hz = float(self.command("status")["rate_hz"])
            pending = self._wait(name, expected, timeout_s, bad0)
            with self._cond:
                bad = self.undecodable - bad0
        finally:
            with self._cond:
                self._pending.pop(name, None)
        record = pending.record
        assert record is not None
        note = _undecodable_note(bad)
        if record["state"] != "done":
            got = sum(b.data.shape[0] for b in pending.batches)
            raise StageError(
                f"experiment {name} on stage {self.stage_id} {record['state']}: "
                f"{record.get('error') or 'no reason given'} ({got} of {expected} samples received){note}"
            )
        batches = sorted(pending.batches, key=lambda b: b.seq)
        data = _complete(batches, expected, name, undecodable=bad)
        return ExperimentData(self.stage_id, name, data, rate_hz, record)

    def _wait(self, name: str, expected: int, timeout_s: float, bad0: int) -> _Pending:
        """Wait for the end record of ``name`` (and, briefly, for batches published before it)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            pending = self._pending[name]
            pending.activity = time.monotonic()
            while pending.record is None:
                now = time.monotonic()
                if now >= deadline:
                    got = sum(b.data.shape[0] for b in pending.batches)
                    raise StageError(
                        f"experiment {name} on stage {self.stage_id}: no end-of-experiment record "
                        f"within {timeout_s} s ({got} of {expected} samples received)"
                        + _undecodable_note(self.undecodable - bad0)
                    )
                if now - pending.activity >= self.stall_s:
                    self._cond.release()  # the subscriber must keep running while we ask
                    try:
                        alive = self.alive(min(2.0, max(0.1, deadline - now)))
                    finally:
                        self._cond.acquire()
                    if not alive and pending.record is None:
                        got = sum(b.data.shape[0] for b in pending.batches)
                        raise StageError(
                            f"stage {self.stage_id} disappeared during {name} (no liveliness token; "
                            f"{got} of {expected} samples received)"
                            + _undecodable_note(self.undecodable - bad0)
                        )
                    pending.activity = time.monotonic()
                    continue
                self._cond.wait(min(deadline - now, self.stall_s - (now - pending.activity), 1.0))
            # the record follows the batches on the bus; allow a moment for any still in flight
            grace = time.monotonic() + 1.0
            while len(pending.batches) < pending.record["batches"] and time.monotonic() < grace:
                self._cond.wait(max(0.0, grace - time.monotonic()))
        return pending

    def close(self) -> None:
        self._sub.undeclare()


def _undecodable_note(n: int) -> str:
    return f"; {n} message(s) from the stage could not be decoded" if n else ""


def _complete(
    batches: list[bus.SignalBatch], expected: int, experiment: str, undecodable: int = 0
) -> np.ndarray:
    """Concatenate the batches, refusing gaps in ``seq`` or a missing sample count."""
    seqs = np.array([b.seq for b in batches])
    gaps = int(np.sum(np.diff(seqs) - 1)) if seqs.size > 1 else 0
    rows = sum(b.data.shape[0] for b in batches)
    if gaps or rows != expected:
        raise StageError(
            f"experiment {experiment}: {gaps} batch(es) lost in transit, {expected - rows} of "
            f"{expected} samples missing; refusing to compute from incomplete data"
            + _undecodable_note(undecodable)
        )
    return np.concatenate([b.data for b in batches])
