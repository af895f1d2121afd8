"""The stage service: the HIL loop (``StageLoop``) behind Zenoh.

- publishes signal batches on ``stagehil/stage/<id>/signals`` (``services.bus`` encoding) from a
  bounded queue on its own thread, so the loop never waits for the network: when the queue is
  full (a slow subscriber) the batch is dropped and counted, and ``seq`` shows the gap;
- answers ``stagehil/stage/<id>/cmd/{scan,excite,filter,status}`` (JSON in, JSON out);
- holds the liveliness token ``stagehil/stage/<id>`` while it runs.

Experiments run one at a time on a worker thread, in the order they were asked for. Stage time
advances only while an experiment runs (the plant is held in between).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from services import bus
from services.axes import AXES
from services.discrete import discretize
from services.filters import FilterBank
from services.measure.excitation import MultisineSpec
from services.stage.model import closed_loop_matrix
from services.stage.runner import LoopBatch, RunStats, StageLoop, filter_state_space
from services.stage.trajectory import Plan, disturbance_period_s, hold_plan, synchronized_scan_plan

log = logging.getLogger(__name__)
COMMANDS = ("scan", "excite", "filter", "status")


def batch_matrix(batch: LoopBatch) -> np.ndarray:
    """A loop batch as the (rows, len(bus.COLUMNS)) matrix of the signals encoding."""
    return np.column_stack(
        [
            batch.t,
            batch.reference,
            batch.error,
            batch.plant_input,
            batch.excitation,
            batch.region,
            batch.phase,
        ]
    )


def closed_loop_radius(loop: StageLoop, bank: FilterBank) -> float:
    """Spectral radius of the stage's exact sampled closed loop with ``bank`` installed (< 1: stable).

    A second, model-based check on top of the design's data-based certificate: the simulated stage
    knows its true plant, so it never runs an unstable loop.
    """
    dbank = discretize(bank, loop.rate_hz)
    A = closed_loop_matrix(loop.params, loop.rate_hz, loop.controller, filter_state_space(dbank))
    return float(np.max(np.abs(np.linalg.eigvals(A))))


class SignalPublisher:
    """Publishes batches from a bounded queue on a thread of its own; ``submit`` never blocks."""

    def __init__(self, session, stage_id: str, maxsize: int = 500) -> None:
        import zenoh

        self.stage_id = stage_id
        self._pub = session.declare_publisher(
            bus.signals_key(stage_id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self._seq = itertools.count()
        self.dropped = 0
        self.published = 0
        self._thread = threading.Thread(target=self._run, name=f"publish-{stage_id}", daemon=True)
        self._thread.start()

    def submit(self, experiment: str, batch: LoopBatch, last: bool) -> None:
        """Queue one batch (sequence numbers count every batch, dropped ones included)."""
        message = bus.SignalBatch(
            self.stage_id, next(self._seq), experiment, batch_matrix(batch), self.dropped, last
        )
        try:
            self._queue.put_nowait(message)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            message = self._queue.get()
            if message is None:
                return
            payload, attachment = bus.encode_signals(message)
            try:
                self._pub.put(payload, attachment=attachment)
                self.published += 1
            except Exception:  # a closed session while shutting down: nothing left to deliver to
                log.exception("publishing batch %d failed", message.seq)

    def close(self, timeout: float = 2.0) -> None:
        """Deliver what is queued (up to ``timeout``), then stop the thread and the publisher."""
        deadline = time.monotonic() + timeout
        while not self._queue.empty() and time.monotonic() < deadline:
            time.sleep(0.01)
        with contextlib.suppress(queue.Full):
            self._queue.put_nowait(None)
        self._thread.join(max(0.0, deadline - time.monotonic()) + 0.1)
        self._pub.undeclare()


@dataclass
class Experiment:
    id: str
    kind: str
    plan: Plan
    t_start: float  # stage time (s) at which the plan starts
    state: str = "queued"  # queued | running | done | stopped | failed
    stats: RunStats | None = None
    error: str | None = None

    def summary(self) -> dict:
        out = {
            "id": self.id,
            "kind": self.kind,
            "state": self.state,
            "samples": int(self.plan.reference.shape[0]),
            "stage_s": self.plan.reference.shape[0] / self.plan.rate_hz,
        }
        if self.stats is not None:
            s = self.stats
            out.update(
                wall_s=s.wall_s,
                batches=s.batches,
                late_batches=s.late_batches,
                worst_lateness_s=s.worst_lateness_s,
            )
        if self.error:
            out["error"] = self.error
        return out


@dataclass
class StageService:
    """Zenoh front of one ``StageLoop``; ``start()`` declares everything, ``close()`` undoes it."""

    session: object
    stage_id: str
    loop: StageLoop
    paced: bool = False
    batch_s: float = 0.01
    _jobs: queue.Queue = field(default_factory=queue.Queue, init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False)
    _stop: threading.Event = field(default_factory=threading.Event, init=False)
    _current: Experiment | None = field(default=None, init=False)
    _history: deque = field(default_factory=lambda: deque(maxlen=50), init=False)
    _counter: itertools.count = field(default_factory=itertools.count, init=False)
    _filter_json: dict | None = field(default=None, init=False)

    @property
    def sync_period_s(self) -> float:
        """Scans start their regions on this grid of stage time (the floor vibration's period)."""
        return disturbance_period_s(self.loop.params)

    def start(self) -> None:
        self.publisher = SignalPublisher(self.session, self.stage_id)
        self._queryables = [
            self.session.declare_queryable(bus.stage_cmd_key(self.stage_id, c), self._handler(c))
            for c in COMMANDS
        ]
        self._token = self.session.liveliness().declare_token(bus.stage_key(self.stage_id))
        self._worker = threading.Thread(target=self._work, name=f"stage-{self.stage_id}", daemon=True)
        self._worker.start()

    def close(self) -> None:
        """Stop the running experiment, the worker and the publisher; undeclare everything."""
        self._stop.set()
        self._jobs.put(None)
        self._worker.join(5.0)
        for q in self._queryables:
            q.undeclare()
        self._token.undeclare()
        self.publisher.close()

    # --- commands --------------------------------------------------------------------------

    def _handler(self, command: str):
        def handle(query) -> None:
            try:
                request = bus.decode_json(
                    query.payload.to_bytes() if query.payload is not None else None, f"{command} request"
                )
                reply = getattr(self, f"cmd_{command}")(request)
            except (ValueError, KeyError, TypeError) as exc:
                reply = {"ok": False, "error": f"{command}: {exc}"}
            except Exception as exc:  # keep the service alive, tell the caller what happened
                log.exception("command %s failed", command)
                reply = {"ok": False, "error": f"{command}: internal error: {exc!r}"}
            query.reply(query.key_expr, bus.encode_json(reply))

        return handle

    def cmd_scan(self, request: dict) -> dict:
        """Queue the 8-region scan, its regions started on the floor vibration's period (so every
        scan sees the same disturbance, apart from noise)."""
        position, t_start = self._queued_end()
        plan = synchronized_scan_plan(
            self.loop.params, self.loop.rate_hz, position, t_start, self.sync_period_s
        )
        return self._enqueue("scan", plan, request.get("experiment"))

    def cmd_excite(self, request: dict) -> dict:
        """Queue an excitation experiment: ``{"spec": <stagehil.multisine/1>, "experiment": name?}``."""
        if "spec" not in request:
            raise ValueError("missing 'spec' (a stagehil.multisine/1 object)")
        spec = MultisineSpec.from_json(request["spec"])
        if abs(spec.rate_hz - self.loop.rate_hz) > 1e-9 * self.loop.rate_hz:
            raise ValueError(f"spec rate {spec.rate_hz} Hz differs from the loop rate {self.loop.rate_hz} Hz")
        signal = spec.signal()
        excitation = np.zeros((signal.shape[0], len(AXES)))
        for j, axis in enumerate(spec.inputs):
            excitation[:, AXES.index(axis)] = signal[:, j]
        plan = hold_plan(
            request.get("experiment") or "excite", self.loop.rate_hz, self._queued_end()[0], excitation
        )
        return self._enqueue("excite", plan, request.get("experiment"))

    def cmd_filter(self, request: dict) -> dict:
        """Install the optimized filters of a design result (``stagehil.design/1``), or ``{"clear": true}``.

        Refused while an experiment runs or is queued, and unless the design's optimized filters carry
        a ``stable`` certificate.
        """
        with self._lock:
            busy = self._current is not None or not self._jobs.empty()
            if busy:
                running = self._current.id if self._current else "a queued experiment"
                return {
                    "ok": False,
                    "error": f"filter refused: {running} is running; install filters between experiments",
                }
            if request.get("clear"):
                self.loop.install_filter(None)
                self._filter_json = None
                return {"ok": True, "filter": None}
            if request.get("format") != "stagehil.design/1":
                return {
                    "ok": False,
                    "error": "filter refused: expected a design result (format stagehil.design/1) "
                    'or {"clear": true}',
                }
            verdict = request.get("stability", {}).get("optimized", {}).get("verdict")
            if verdict != "stable":
                reason = request.get("stability", {}).get("optimized", {}).get("reason", "no certificate")
                return {
                    "ok": False,
                    "error": f"filter refused: the design's certificate is {verdict!r}, not "
                    f"'stable' ({reason})",
                }
            bank = FilterBank.from_json(request["filters"]["optimized"])
            radius = closed_loop_radius(self.loop, bank)
            if radius >= 1.0:
                return {
                    "ok": False,
                    "error": f"filter refused: the certificate says stable, but with this stage's "
                    f"exact model the loop is unstable (spectral radius {radius:.6f})",
                }
            self.loop.install_filter(bank)
            self._filter_json = bank.to_json()
            return {"ok": True, "filter": self._filter_json}

    def cmd_status(self, request: dict) -> dict:
        del request
        with self._lock:
            current = self._current.summary() if self._current else None
            return {
                "ok": True,
                "stage": self.stage_id,
                "state": "running" if current else "idle",
                "current": current,
                "queued": self._jobs.qsize(),
                "t": self.loop.t,
                "rate_hz": self.loop.rate_hz,
                "paced": self.paced,
                "filter": self._filter_json,
                "published": self.publisher.published,
                "dropped": self.publisher.dropped,
                "history": [e.summary() for e in self._history],
            }

    # --- the worker ---------------------------------------------------------------------------

    def _queued_end(self) -> tuple[np.ndarray, float]:
        """Position and stage time at which the next queued experiment will start."""
        with self._lock:
            pending = [e for e in self._history if e.state in ("queued", "running")]
        if not pending:
            return self.loop.position, self.loop.t
        last = pending[-1]
        return last.plan.reference[-1], last.t_start + last.plan.n / last.plan.rate_hz

    def _enqueue(self, kind: str, plan: Plan, name: str | None) -> dict:
        exp_id = name or f"{kind}-{next(self._counter) + 1}"
        exp = Experiment(exp_id, kind, plan, t_start=self._queued_end()[1])
        with self._lock:
            self._history.append(exp)
        self._jobs.put(exp)
        return {
            "ok": True,
            "experiment": exp_id,
            "samples": int(plan.reference.shape[0]),
            "stage_s": plan.reference.shape[0] / plan.rate_hz,
            "queued": self._jobs.qsize(),
        }

    def _work(self) -> None:
        while not self._stop.is_set():
            exp = self._jobs.get()
            if exp is None:
                return
            with self._lock:
                self._current, exp.state = exp, "running"
            try:
                exp.stats = self._run(exp)
                exp.state = "stopped" if exp.stats.stopped else "done"
            except Exception as exc:
                log.exception("experiment %s failed", exp.id)
                exp.state, exp.error = "failed", repr(exc)
            with self._lock:
                self._current = None

    def _run(self, exp: Experiment) -> RunStats:
        """Run one experiment, publishing every batch; the final batch is flagged ``last``."""
        total, sent = exp.plan.reference.shape[0], 0

        def on_batch(batch: LoopBatch) -> None:
            nonlocal sent
            sent += batch.t.shape[0]
            self.publisher.submit(exp.id, batch, last=sent >= total)

        batch_samples = max(1, round(self.batch_s * self.loop.rate_hz))
        return self.loop.run(
            exp.plan, batch_samples=batch_samples, on_batch=on_batch, paced=self.paced, stop=self._stop
        )


def serve(
    stage_id: str,
    *,
    rate_hz: float = 5000.0,
    paced: bool = False,
    mode: str = "peer",
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    seed: int = 0,
    noise: bool = True,
    disturbances: bool = True,
    batch_s: float = 0.01,
    stop: threading.Event | None = None,
) -> None:
    """Run one stage service until ``stop`` is set (the CLI sets it on SIGINT/SIGTERM)."""
    import zenoh

    stop = stop or threading.Event()
    with (
        StageLoop(rate_hz=rate_hz, seed=seed, noise=noise, disturbances=disturbances) as loop,
        zenoh.open(bus.zenoh_config(mode, listen, connect)) as session,
    ):
        service = StageService(session, stage_id, loop, paced=paced, batch_s=batch_s)
        service.start()
        log.info("stage %s running (%s Hz, %s)", stage_id, rate_hz, "paced" if paced else "free-running")
        try:
            stop.wait()
        finally:
            service.close()
