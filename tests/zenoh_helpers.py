"""Test helpers for real Zenoh sessions on loopback and service processes started for real."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import zenoh
from stagehil import bus

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_session(*ports: int) -> zenoh.Session:
    """A peer session connected to the given loopback ports, multicast scouting off."""
    return zenoh.open(bus.zenoh_config("peer", connect=[f"tcp/127.0.0.1:{p}" for p in ports]))


def start_service(*args: str, log_path: Path) -> subprocess.Popen:
    """``python -m stagehil.cli <args>`` as a separate process (its output to ``log_path``)."""
    log = open(log_path, "w")  # noqa: SIM115 - the process owns it until it exits
    return subprocess.Popen(
        [sys.executable, "-m", "stagehil.cli", *args],
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ},
    )


def start_listening(
    args: Callable[[int], Sequence[str]], log_path: Path, attempts: int = 5, timeout: float = 90.0
) -> tuple[subprocess.Popen, int]:
    """Start a service that listens on a fresh loopback port: ``args(port)`` are its CLI arguments.

    ``free_port`` can race with another process taking the port before the service binds it: if
    the service exits before its port accepts connections, it is started again on another port.
    Returns the process and its port once the port accepts connections.
    """
    for _ in range(attempts):
        port = free_port()
        proc = start_service(*args(port), log_path=log_path)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                    pass
            except OSError:
                time.sleep(0.1)
                continue
            if proc.poll() is None:
                return proc, port
        if proc.poll() is None:  # alive but never listening: not a port race
            proc.kill()
            proc.wait()
            raise AssertionError(f"service {list(args(port))} did not listen within {timeout} s")
    raise AssertionError(f"service {list(args(0))} failed to start {attempts} times (see {log_path})")


def stop_all(procs: Sequence[subprocess.Popen], timeout: float = 5.0) -> None:
    """SIGTERM every process still running (kill it if it does not exit), even if one fails."""
    errors = []
    for proc in procs:
        if proc.poll() is None:
            try:
                stop_service(proc, timeout)
            except AssertionError as exc:
                errors.append(exc)
    if errors:
        raise errors[0]


def stop_service(proc: subprocess.Popen, timeout: float = 5.0) -> float:
    """SIGTERM, then the seconds it took to exit (kills it and raises if it takes longer)."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"service did not exit within {timeout} s of SIGTERM") from None
    return time.monotonic() - t0


def wait_alive(session: zenoh.Session, key: str, timeout: float = 60.0) -> None:
    """Wait until the liveliness token ``key`` is visible."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        replies = list(session.liveliness().get(key, timeout=1.0))
        if any(r.ok is not None for r in replies):
            return
        time.sleep(0.2)
    raise AssertionError(f"no liveliness token {key} within {timeout} s")


def query(session: zenoh.Session, key: str, payload: dict | None = None, timeout: float = 20.0) -> dict:
    """One JSON query; returns the decoded reply (raises if there is none)."""
    replies = list(session.get(key, payload=bus.encode_json(payload or {}), timeout=timeout))
    for r in replies:
        if r.ok is not None:
            return bus.decode_json(r.ok.payload.to_bytes(), key)
    raise AssertionError(f"no reply from {key}: {[str(r.err.payload.to_string()) for r in replies if r.err]}")


def multisine_spec(seconds: int, rate_hz: float) -> dict:
    """A ``stagehil.multisine/1`` spec on ``z``: ``seconds`` periods of 1 s at ``rate_hz``, lines 1-3
    of amplitude 1e-6, zero phases."""
    lines = [1, 2, 3]
    return {
        "format": "stagehil.multisine/1",
        "rate_hz": rate_hz,
        "period_samples": int(rate_hz),
        "periods": seconds,
        "transient_periods": 0,
        "inputs": ["z"],
        "lines": lines,
        "amplitudes": [[1e-6] * len(lines)],
        "phases": [[0.0] * len(lines)],
    }


class BatchCollector:
    """Subscribes to a stage's signals and end-of-experiment records and keeps them all, the way
    the README's example subscriber does: a FIFO channel handler read on a thread of its own
    (``bus.ChannelReader``; one subscriber for both keys, so records are handled in order after
    the batches before them), and the stage's liveliness token followed (``lost``: how often it
    disappeared, i.e. this subscriber was told it lost the link).

    ``on_batch``: called on the reader thread before a batch is stored, e.g. to be a slow
    subscriber. ``received``: the wall-clock time (Unix s) each stored batch arrived.
    """

    def __init__(
        self,
        session: zenoh.Session,
        stage_id: str,
        on_batch: Callable[[bus.SignalBatch], None] | None = None,
    ) -> None:
        self.batches: list[bus.SignalBatch] = []
        self.received: list[float] = []
        self.records: list[dict] = []
        self.lost = 0
        self._on_batch = on_batch
        self._signals = bus.signals_key(stage_id)
        self._experiments = bus.experiments_key(stage_id)
        self._cond = threading.Condition()
        self._reader = bus.ChannelReader(session, f"{bus.stage_key(stage_id)}/*", self._on_sample)
        self._token = bus.ChannelReader(
            session, bus.stage_key(stage_id), self._on_token, liveliness=True, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            with self._cond:
                self.lost += 1
                self._cond.notify_all()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == self._signals:
            arrived = time.time()
            batch = bus.decode_signals(sample.payload.to_bytes(), sample.attachment.to_bytes())
            if self._on_batch is not None:
                self._on_batch(batch)
            with self._cond:
                self.batches.append(batch)
                self.received.append(arrived)
                self._cond.notify_all()
        elif key == self._experiments:
            record = bus.decode_experiment_record(sample.payload.to_bytes())
            with self._cond:
                self.records.append(record)
                self._cond.notify_all()

    def latencies(self, experiment: str) -> np.ndarray:
        """Arrival minus the publisher's ``wall_time`` of each batch of ``experiment`` (s)."""
        with self._cond:
            pairs = zip(self.batches, self.received, strict=True)
            return np.array([r - b.wall_time for b, r in pairs if b.experiment == experiment])

    def wait_record(self, experiment: str, timeout: float) -> dict:
        """Block until the end-of-experiment record of ``experiment`` arrived; return it."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                found = [r for r in self.records if r["experiment"] == experiment]
                if found:
                    return found[0]
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no end record of {experiment} within {timeout} s")
                self._cond.wait(left)

    def of(self, experiment: str) -> list[bus.SignalBatch]:
        with self._cond:
            return [b for b in self.batches if b.experiment == experiment]

    def wait_last(self, experiment: str, timeout: float) -> list[bus.SignalBatch]:
        """Block until the batch flagged ``last`` of ``experiment`` arrived; return its batches."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not any(b.last and b.experiment == experiment for b in self.batches):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"experiment {experiment} did not finish within {timeout} s "
                        f"({len(self.batches)} batches received)"
                    )
                self._cond.wait(left)
            return [b for b in self.batches if b.experiment == experiment]

    def close(self) -> None:
        self._reader.close()
        self._token.close()
