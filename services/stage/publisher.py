"""The stage's publisher: signal batches and end-of-experiment records, in order, from one bounded
FIFO on a thread of its own (``stagehil.bus`` encodings).

Per mode (``block``):

- free-running (``block=True``): :meth:`SignalPublisher.submit` waits for room in the FIFO and
  Zenoh puts with ``CongestionControl.BLOCK``: a slow subscriber slows the simulation to its pace,
  nothing is dropped. A subscriber stuck for longer than Zenoh's ``wait_before_close`` (5 s) or
  whose lease expires loses its link: it sees the stage's liveliness token disappear.
- paced (``block=False``): the loop never waits. ``submit`` drops (and counts, in ``dropped``)
  what does not fit the FIFO, and Zenoh puts batches with ``CongestionControl.DROP`` and
  ``express``: a slow subscriber's link drops its own batches (a ``seq`` gap for that subscriber
  only), the other subscribers are not delayed.

End-of-experiment records are always put with ``BLOCK`` and are never dropped by the publisher.
Every batch carries the wall-clock time at which the stage handed it over (``wall_time``, Unix
seconds) and a Zenoh timestamp taken when it is put, so that subscribers can measure latency.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time

import numpy as np
from stagehil import bus
from stagehil.stage.runner import LoopBatch

log = logging.getLogger(__name__)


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


class SignalPublisher:
    """Publishes signal batches and end-of-experiment records from one bounded FIFO, on a thread
    of its own (so batches and records leave in the order they were queued).

    ``block``: free-running (True) or paced (False), see the module docstring. :meth:`finish`
    always waits: a record is never dropped. Waiting gives up only after :meth:`abort` (shutdown
    with a stuck network).
    """

    def __init__(self, session, stage_id: str, *, block: bool, maxsize: int = 500) -> None:
        import zenoh

        self.stage_id = stage_id
        self.block = bool(block)
        self._session = session
        block_cc = zenoh.CongestionControl.BLOCK
        if self.block:
            self._pub = session.declare_publisher(bus.signals_key(stage_id), congestion_control=block_cc)
        else:
            self._pub = session.declare_publisher(
                bus.signals_key(stage_id), congestion_control=zenoh.CongestionControl.DROP, express=True
            )
        self._records = session.declare_publisher(bus.experiments_key(stage_id), congestion_control=block_cc)
        self._queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self._seq = itertools.count()
        self._closing = threading.Event()  # no more messages accepted; the thread ends when idle
        self._stop = threading.Event()  # the thread ends before its next message
        self._abort = threading.Event()  # waiting submit/finish calls give up
        self.dropped = 0  # batches dropped by submit (full queue in paced mode, or at shutdown)
        self.published = 0  # batches handed to Zenoh
        self.records = 0  # end-of-experiment records handed to Zenoh
        self.failed = 0  # puts that raised while the publisher was open
        self.discarded = 0  # messages still queued when close gave up
        self._thread = threading.Thread(target=self._run, name=f"publish-{stage_id}", daemon=True)
        self._thread.start()

    def submit(self, experiment: str, batch: LoopBatch, last: bool) -> bool:
        """Queue one batch (sequence numbers count every batch, dropped ones included); False if
        it was dropped."""
        message = bus.SignalBatch(
            self.stage_id,
            next(self._seq),
            experiment,
            batch_matrix(batch),
            self.dropped,
            last,
            wall_time=time.time(),
        )
        if self.block:
            queued = self._put(("batch", message))
        else:
            queued = False
            if not self._closing.is_set():
                try:
                    self._queue.put_nowait(("batch", message))
                    queued = True
                except queue.Full:
                    pass
        if not queued:
            self.dropped += 1
        return queued

    def finish(self, record: dict) -> bool:
        """Queue an end-of-experiment record behind the batches already queued, waiting for room
        (never dropped, unless the publisher is closed or aborted: then False)."""
        queued = self._put(("record", record))
        if not queued:
            log.warning(
                "stage %s: end record of %s not published (shutting down)",
                self.stage_id,
                record.get("experiment"),
            )
        return queued

    def abort(self) -> None:
        """Make waiting :meth:`submit` / :meth:`finish` calls give up (shutdown, stuck network)."""
        self._abort.set()

    def _put(self, item: tuple) -> bool:
        """Queue ``item``, waiting for room; False if the publisher is closed, or if it is aborted
        and there is still no room."""
        while not self._closing.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                if self._abort.is_set():
                    break
        return False

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                kind, message = self._queue.get(timeout=0.05)
            except queue.Empty:
                if self._closing.is_set():
                    return
                continue
            try:
                if kind == "batch":
                    payload, attachment = bus.encode_signals(message)
                    self._pub.put(payload, attachment=attachment, timestamp=self._session.new_timestamp())
                    self.published += 1
                else:
                    self._records.put(bus.encode_json(message), timestamp=self._session.new_timestamp())
                    self.records += 1
            except Exception:
                if self._closing.is_set():  # closed on purpose, e.g. the session is going away
                    self.discarded += 1
                else:
                    self.failed += 1
                    log.exception("stage %s: publishing %s failed", self.stage_id, kind)

    def close(self, timeout: float = 2.0) -> None:
        """Deliver what is queued (up to ``timeout`` s), then stop the thread and undeclare. Idempotent;
        later ``submit``/``finish`` calls drop."""
        if self._closing.is_set() and not self._thread.is_alive():
            return
        self._closing.set()
        self._thread.join(timeout)
        if self._thread.is_alive():  # the network does not take more: give up what is left
            self._stop.set()
            self._abort.set()
            self._thread.join(0.5)
        left = self._queue.qsize()
        if left:
            self.discarded += left
            log.warning("stage %s: %d message(s) not published at shutdown", self.stage_id, left)
        if self._thread.is_alive():  # stuck in a put: the session's close will undeclare
            log.warning("stage %s: publisher thread still blocked in the network at shutdown", self.stage_id)
            return
        for pub in (self._pub, self._records):
            try:
                pub.undeclare()
            except Exception as exc:  # the session may already be closed
                log.debug("undeclare at shutdown: %r", exc)
