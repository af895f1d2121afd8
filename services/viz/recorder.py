"""The live recorder: a stage's signal batches and end-of-experiment records -> a rerun recording.

The Zenoh subscriber has a FIFO channel handler (``zenoh.handlers.FifoChannel``): its callback runs
in Zenoh's own threads and only queues the sample, so the Python side never blocks the session's
receive path. One worker drains the channel, decodes each batch (a view on the payload, no copy per
sample), accumulates rows, and sends them as columns (``send_columns``, one call per entity)
every ``flush_rows`` rows or ``flush_s`` seconds of wall time, and before every end-of-experiment
record. When the channel is full, Zenoh holds the link: a free-running stage is slowed rather
than data lost (the stage's own rule for slow subscribers).
"""

from __future__ import annotations

import logging
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import zenoh
from stagehil import bus
from stagehil.viz.archetypes import experiment_columns, send, stage_columns, stage_styles
from stagehil.viz.blueprint import blueprint
from stagehil.viz.rrd import cli_env, new_recording, rerun_cli

log = logging.getLogger("stagehil.viz.recorder")


@dataclass
class RecorderStats:
    batches: int = 0
    samples: int = 0
    records: int = 0
    lost_batches: int = 0  # gaps in the stage's batch sequence numbers
    undecodable: int = 0
    flushes: int = 0
    experiments: list[str] = field(default_factory=list)


class StageRecorder:
    """Turns the bus messages of stage ``stage`` into columns of recording ``rec``.

    :meth:`ingest` takes one message (any thread, but one at a time); :meth:`flush` sends what is
    pending. ``flush_rows``: rows per ``send_columns`` batch; ``flush_s``: the longest a row waits
    (wall time) before it is sent, for a live viewer."""

    def __init__(
        self, rec: rr.RecordingStream, stage: str, flush_rows: int = 20000, flush_s: float = 0.25
    ) -> None:
        bus.stage_key(stage)  # validates the id
        self.rec = rec
        self.stage = stage
        self.flush_rows = int(flush_rows)
        self.flush_s = float(flush_s)
        self.stats = RecorderStats()
        self._pending: list[np.ndarray] = []
        self._rows = 0
        self._state: tuple[int, int] | None = None
        self._last_t = 0.0
        self._last_seq: int | None = None
        self._since = time.monotonic()
        self._signals = bus.signals_key(stage)
        self._experiments = bus.experiments_key(stage)
        send(rec, stage_styles(stage))

    def ingest(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        """One message from ``stagehil/stage/<id>/signals`` or ``.../experiments`` (others ignored)."""
        try:
            if key == self._signals:
                if attachment is None:
                    raise ValueError("signal batch without attachment")
                batch = bus.decode_signals(payload, attachment)
                self._add(batch)
            elif key == self._experiments:
                record = bus.decode_experiment_record(payload)
                self.flush()
                self.stats.records += 1
                self.stats.experiments.append(record["experiment"])
                send(self.rec, experiment_columns(self.stage, [record], [self._last_t]))
        except ValueError as exc:
            self.stats.undecodable += 1
            log.warning("undecodable message on %s: %s", key, exc)

    def _add(self, batch: bus.SignalBatch) -> None:
        if self._last_seq is not None and batch.seq > self._last_seq + 1:
            self.stats.lost_batches += batch.seq - self._last_seq - 1
        self._last_seq = batch.seq
        self.stats.batches += 1
        rows = batch.data.shape[0]
        self.stats.samples += rows
        if rows:
            self._pending.append(batch.data)
            self._rows += rows
            self._last_t = float(batch.data[-1, 0])
        if self._rows >= self.flush_rows:
            self.flush()

    def due(self) -> bool:
        """Whether pending rows have waited ``flush_s``."""
        return self._rows > 0 and time.monotonic() - self._since >= self.flush_s

    def flush(self) -> None:
        """Send the pending rows as columns."""
        self._since = time.monotonic()
        if not self._rows:
            return
        data = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
        self._pending, self._rows = [], 0
        items, self._state = stage_columns(self.stage, data, self._state)
        send(self.rec, items)
        self.stats.flushes += 1


def drain(
    subscriber: zenoh.Subscriber,
    recorder: StageRecorder,
    stop: threading.Event,
    done: Callable[[], bool] = lambda: False,
    idle_s: float = 0.002,
) -> None:
    """Move samples from ``subscriber`` (a FIFO-channel subscriber) into ``recorder`` until ``stop``
    is set or ``done()``; then drain what is queued and flush."""
    while not (stop.is_set() or done()):
        sample = subscriber.try_recv()
        if sample is None:
            if recorder.due():
                recorder.flush()
            time.sleep(idle_s)
            continue
        _ingest(recorder, sample)
    while (sample := subscriber.try_recv()) is not None:
        _ingest(recorder, sample)
    recorder.flush()


def _ingest(recorder: StageRecorder, sample: zenoh.Sample) -> None:
    attachment = sample.attachment
    recorder.ingest(
        str(sample.key_expr), sample.payload.to_bytes(), None if attachment is None else attachment.to_bytes()
    )


def start_grpc_server(port: int, timeout_s: float = 30.0) -> subprocess.Popen:
    """``rerun --serve-grpc`` bound to 127.0.0.1:``port`` (analytics off); returns once it listens.

    Raises OSError if the port is taken or the server does not come up."""
    with socket.socket() as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            raise OSError(f"cannot serve on 127.0.0.1:{port}: {exc.strerror or exc}") from None
    proc = subprocess.Popen(
        [str(rerun_cli()), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
        env=cli_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
            raise OSError(f"rerun gRPC server on 127.0.0.1:{port} exited ({proc.returncode}): {err[-500:]}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                pass
        except OSError:
            time.sleep(0.1)
            continue
        if proc.poll() is None:
            return proc
    proc.kill()
    proc.wait()
    raise OSError(f"rerun gRPC server did not listen on 127.0.0.1:{port} within {timeout_s} s")


def grpc_url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


def record(
    stage: str,
    out: Path,
    zenoh_config: zenoh.Config,
    stop: threading.Event,
    *,
    serve_port: int | None = None,
    experiments: int | None = None,
    flush_rows: int = 20000,
    on_ready: Callable[[str | None, bool], None] | None = None,
) -> RecorderStats:
    """Record stage ``stage`` into ``out`` until ``stop`` is set (or ``experiments`` end records
    arrived). ``serve_port``: also stream to a rerun gRPC server on 127.0.0.1 (started here, stopped
    at the end). ``on_ready(url, alive)`` is called once subscribed (``url`` of the server or None;
    ``alive``: whether the stage's liveliness token is visible then)."""
    server = start_grpc_server(serve_port) if serve_port is not None else None
    url = grpc_url(serve_port) if serve_port is not None else None
    rec = new_recording()
    try:
        bp = blueprint(stages=[stage])
        sinks = [rr.FileSink(str(out))] + ([rr.GrpcSink(url)] if url else [])
        rec.set_sinks(*sinks, default_blueprint=bp)
        recorder = StageRecorder(rec, stage, flush_rows=flush_rows)
        with zenoh.open(zenoh_config) as session:
            sub = session.declare_subscriber(f"{bus.stage_key(stage)}/*", zenoh.handlers.FifoChannel(4096))
            try:
                if on_ready is not None:
                    replies = session.liveliness().get(bus.stage_key(stage), timeout=2.0)
                    on_ready(url, any(r.ok is not None for r in replies))
                drain(
                    sub,
                    recorder,
                    stop,
                    done=lambda: experiments is not None and recorder.stats.records >= experiments,
                )
            finally:
                sub.undeclare()
        try:
            rec.flush()
        except RuntimeError as exc:  # e.g. the gRPC server went away; the file sink is flushed too
            log.warning("flushing the recording: %s", exc)
    finally:
        rec.disconnect()
        if server is not None:
            server.terminate()
            try:
                server.wait(5)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
    return recorder.stats
