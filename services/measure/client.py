"""A Zenoh client of one stage: sends its commands and collects the batches of each experiment.

An experiment ends with the stage's end-of-experiment record (``stagehil/stage/<id>/experiments``),
which always follows the experiment's batches: the client waits for it (not for the batch flagged
``last``, which a stopped or failed experiment never sends), and when batches stop or its link to
the stage came back it asks the stage's ``status``, whose history has the record too. A stopped or
failed experiment raises :class:`StageError` with the stage's reason (a cancelled one, by
:meth:`StageClient.cancel` or any other peer's ``cmd/cancel``, is ``stopped`` with reason
``cancelled ...``: :class:`ExperimentEndedError`); so does a stage whose
liveliness token disappears while the client waits (within the bus lease). Samples are read from
Zenoh FIFO channels on reader threads (``bus.ChannelReader``), never in Zenoh's receive path.

Lost data is detected, never papered over: the batches of an experiment must have consecutive
sequence numbers and add up to the sample count the stage announced, or the experiment's data
is refused with the number of lost batches/samples.

Only experiments started by this client are collected (registered before the command is sent);
their batches are released when :meth:`StageClient.run` returns or fails.
:meth:`StageClient.cancel_runs` ends a campaign run by this client from another thread: the
experiment it waits for is cancelled on the stage, and it starts no other
(:class:`RunsCancelledError`).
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


class ExperimentEndedError(StageError):
    """The experiment ended ``stopped`` or ``failed`` on the stage (``record`` is its end record)."""

    def __init__(self, message: str, record: dict) -> None:
        super().__init__(message)
        self.record = record

    @property
    def cancelled(self) -> bool:
        """Whether it was cancelled (``cmd/cancel``) rather than stopped by a shutdown or failed."""
        return self.record.get("state") == "stopped" and str(self.record.get("error") or "").startswith(
            "cancelled"
        )


class RunsCancelledError(StageError):
    """:meth:`StageClient.cancel_runs` was called before the experiment was started on the stage."""

    cancelled = True  # as ExperimentEndedError.cancelled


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
    relinked: bool = False  # the link to the stage was lost and came back while waiting


class StageClient:
    """Commands and signal collection for stage ``stage_id`` on an open Zenoh session.

    Waiting for an experiment never depends on one message: the client follows the stage's
    liveliness token and, when batches stop for ``stall_s``, or after its link to the stage came
    back, asks the stage's ``status`` (whose history holds every ended experiment's end record).
    A token that disappears means the stage is gone (within the bus lease, ``bus.LEASE_MS``),
    unless this process itself was just stopped or starved (its clock jumped): then the links
    get ``reconnect_s`` to come back first.
    """

    def __init__(
        self,
        session,
        stage_id: str,
        query_timeout_s: float = 20.0,
        stall_s: float = 2.0,
        reconnect_s: float = 8.0,
    ) -> None:
        self.session = session
        self.stage_id = stage_id
        self.query_timeout_s = query_timeout_s
        self.stall_s = stall_s
        self.reconnect_s = reconnect_s
        self.undecodable = 0  # messages on the signals/experiments keys that could not be decoded
        self._pending: dict[str, _Pending] = {}
        self._cond = threading.Condition()
        self._token: bool | None = None  # the stage's liveliness token: seen, gone, unknown
        self._appearances = 0  # how often the token came back after it was gone (a new link)
        self._runs_cancelled = False  # cancel_runs was called: run() starts nothing any more
        self._signals_key = bus.signals_key(stage_id)
        self._experiments_key = bus.experiments_key(stage_id)
        # one subscriber for both keys: one reader thread, so a record is handled after the
        # batches that were published before it
        self._sub = bus.ChannelReader(
            session, f"{bus.stage_key(stage_id)}/*", self._on_sample, name=f"client-{stage_id}"
        )
        self._live = bus.ChannelReader(
            session,
            bus.stage_key(stage_id),
            self._on_token,
            liveliness=True,
            history=True,
            capacity=64,
            name=f"client-{stage_id}-token",
        )

    def _on_token(self, sample) -> None:
        import zenoh

        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                if self._token is False:  # it was gone: a new link to the stage
                    self._appearances += 1
                self._token = True
            else:
                self._token = False
            self._cond.notify_all()

    @property
    def stage_alive(self) -> bool | None:
        """Whether the stage's liveliness token is seen now (None: not known yet)."""
        with self._cond:
            return self._token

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
                self.undecodable += 1  # counted and reported, rather than kill the reader thread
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

    def command(self, name: str, payload: dict | None = None, timeout_s: float | None = None) -> dict:
        """Send ``cmd/<name>`` and return the reply; raise StageError on refusal or silence."""
        key = bus.stage_cmd_key(self.stage_id, name)
        timeout = self.query_timeout_s if timeout_s is None else timeout_s
        t0 = time.monotonic()
        replies = list(self.session.get(key, payload=bus.encode_json(payload or {}), timeout=timeout))
        for reply in replies:
            if reply.ok is not None:
                answer = bus.decode_json(reply.ok.payload.to_bytes(), f"reply of {key}")
                if not answer.get("ok"):
                    raise StageError(f"stage {self.stage_id} refused {name}: {answer.get('error')}")
                return answer
        if time.monotonic() - t0 < 0.9 * timeout:  # the query ended without an answer: nobody there
            raise StageError(
                f"stage {self.stage_id} did not answer {key}: it is not on the bus, or the link to it "
                "was lost (is it running, and is this session connected to it?)"
            )
        raise StageError(
            f"stage {self.stage_id} did not answer {key} within {timeout} s "
            f"(is it running, and is this session connected to it?)"
        )

    def cancel(self, experiment: str | None = None) -> list[dict]:
        """Cancel ``experiment`` on the stage (None: every queued and the running one); returns the
        stage's ``cancelled`` list ``[{"experiment", "was"}]``. Raises StageError if it refuses (an
        unknown or already ended experiment). A :meth:`run` waiting for it raises
        :class:`ExperimentEndedError`."""
        payload = {"all": True} if experiment is None else {"experiment": experiment}
        return list(self.command("cancel", payload)["cancelled"])

    def cancel_runs(self) -> list[str]:
        """Cancel what this client runs (from any thread): every experiment a :meth:`run` waits for
        is cancelled on the stage (``cmd/cancel``; that run raises :class:`ExperimentEndedError`),
        and every later :meth:`run` raises :class:`RunsCancelledError` without starting one. An
        experiment the stage is being asked to start right now is cancelled as soon as it has
        taken it. Returns the experiments the stage cancelled."""
        with self._cond:
            self._runs_cancelled = True
            names = list(self._pending)
        return [name for name in names if self._cancel_if_active(name)]

    def _cancel_if_active(self, name: str) -> bool:
        """``cancel(name)``; False if the stage refused (not known yet, or ended already) or is silent."""
        try:
            self.cancel(name)
        except StageError:
            return False
        return True

    def run(self, command: str, payload: dict, timeout_s: float) -> ExperimentData:
        """Start an experiment (``scan`` or ``excite``) and return its complete data.

        Without ``payload["experiment"]`` the experiment is named ``<command>-<uuid>``. Raises
        StageError if the stage refuses, the experiment stops or fails, the stage disappears, the
        data is incomplete, or the experiment has not ended within ``timeout_s``."""
        name = payload.get("experiment") or experiment_name(command)
        if not isinstance(name, str):
            raise StageError(f"experiment name must be a string, got {name!r}")
        with self._cond:
            if self._runs_cancelled:
                raise RunsCancelledError(
                    f"experiment {name} was not started on stage {self.stage_id}: its campaign was cancelled"
                )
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
            with self._cond:
                late = self._runs_cancelled
            if late:  # cancel_runs came while the stage was taking it (its cancel may have been early)
                self._cancel_if_active(name)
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
            raise ExperimentEndedError(
                f"experiment {name} on stage {self.stage_id} {record['state']}: "
                f"{record.get('error') or 'no reason given'} ({got} of {expected} samples received){note}",
                record,
            )
        # the count the stage ran: an experiment queued behind a cancelled one is planned again when
        # it starts (a scan's approach and synchronization wait then differ from the announcement)
        expected = record["samples"]
        batches = sorted(pending.batches, key=lambda b: b.seq)
        if pending.relinked:
            note += "; the link to the stage was lost and re-established during the experiment"
        data = _complete(batches, expected, name, note=note, expected_batches=record.get("batches"))
        return ExperimentData(self.stage_id, name, data, rate_hz, record)

    def _ended_per_status(self, name: str) -> tuple[bool, dict | None]:
        """Ask the stage (status, its history) about ``name``: ``(answered, end record or None)``.
        Raises StageError if the stage answers but does not know the experiment. Call unlocked."""
        try:
            status = self.command("status", timeout_s=min(2.0, self.query_timeout_s))
        except StageError:
            return False, None
        for entry in status.get("history") or []:
            if isinstance(entry, dict) and entry.get("id") == name:
                record = entry.get("record")
                return True, record if isinstance(record, dict) else None
        raise StageError(
            f"stage {self.stage_id} does not know experiment {name} any more (was it restarted?)"
        )

    def _wait(self, name: str, expected: int, timeout_s: float, bad0: int) -> _Pending:
        """Wait for the end of ``name``: its end record, from the bus or, if that was lost, from the
        stage's status; then, briefly, for batches still in flight."""
        tick = 0.25
        deadline = time.monotonic() + timeout_s
        grace_until = 0.0  # while this process catches up after a pause, a missing token is not fatal
        last_tick = time.monotonic()

        def failure(what: str) -> StageError:
            got = sum(b.data.shape[0] for b in pending.batches)
            return StageError(
                f"{what} ({got} of {expected} samples received)" + _undecodable_note(self.undecodable - bad0)
            )

        with self._cond:
            pending = self._pending[name]
            pending.activity = time.monotonic()
            appearances = self._appearances
            while pending.record is None:
                now = time.monotonic()
                if now - last_tick > 4 * tick + 1.0:  # this process was stopped or starved
                    grace_until = now + self.reconnect_s
                last_tick = now
                if now >= deadline:
                    raise failure(
                        f"experiment {name} on stage {self.stage_id}: not ended within {timeout_s} s"
                    )
                if self._token is False and now >= grace_until:
                    raise failure(
                        f"stage {self.stage_id} is gone during {name} (its liveliness token disappeared: "
                        f"the stage stopped, or the link to it was lost for more than {bus.LEASE_MS} ms)"
                    )
                reconnected = self._appearances != appearances
                pending.relinked |= reconnected
                if reconnected or now - pending.activity >= self.stall_s:
                    appearances = self._appearances
                    self._cond.release()  # the readers must keep running while we ask
                    try:
                        answered, record = self._ended_per_status(name)
                    finally:
                        self._cond.acquire()
                    pending.activity = last_tick = time.monotonic()  # (the query's time is no pause)
                    if answered and record is not None and pending.record is None:
                        pending.record = record  # the record on the bus was lost (or is still on its way)
                        break
                    continue
                self._cond.wait(tick)
            # the record follows the batches on the bus: wait for the rest while batches still arrive
            while len(pending.batches) < pending.record["batches"]:
                now = time.monotonic()
                if now >= deadline or now - pending.activity >= self.stall_s:
                    break
                self._cond.wait(tick)
        return pending

    def close(self) -> None:
        self._sub.close()
        self._live.close()


def _undecodable_note(n: int) -> str:
    return f"; {n} message(s) from the stage could not be decoded" if n else ""


def _complete(
    batches: list[bus.SignalBatch],
    expected: int,
    experiment: str,
    undecodable: int = 0,
    note: str = "",
    expected_batches: int | None = None,
) -> np.ndarray:
    """Concatenate the batches, refusing gaps in ``seq`` or a missing sample count.
    ``expected_batches`` (the end record's count) also counts batches missing at either end."""
    seqs = np.array([b.seq for b in batches])
    gaps = int(np.sum(np.diff(seqs) - 1)) if seqs.size > 1 else 0
    if expected_batches is not None:
        gaps = max(gaps, expected_batches - len(batches))
    rows = sum(b.data.shape[0] for b in batches)
    if gaps or rows != expected:
        raise StageError(
            f"experiment {experiment}: {gaps} batch(es) lost in transit, {expected - rows} of "
            f"{expected} samples missing; refusing to compute from incomplete data"
            + (note or _undecodable_note(undecodable))
        )
    return np.concatenate([b.data for b in batches])
