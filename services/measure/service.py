"""The measurement service: drives a stage's experiments over Zenoh, writes datasets, announces them.

Queryables ``stagehil/measure/<stage>/cmd/<name>`` (JSON in, JSON out):

- ``frd``     ``{"name"?: str}``: measure the FRD with the default orthogonal multisines;
- ``spectra`` ``{"name"?: str, "design"?: <stagehil.design/1>}``: scan (with the design's filters
  installed, or none) and compute the error spectra;
- ``status``  ``{}``: the jobs and their results.

``frd``/``spectra`` reply at once with a job id; the job runs on a worker thread, one at a time;
at most ``max_queued`` (default ``MAX_QUEUED``) jobs wait behind the running one (a job holds its
request, a design up to ``bus.MAX_COMMAND_BYTES``), more are refused naming the limit.
Each dataset is written to ``<data_dir>/<name>.npz`` + ``.json`` sidecar and announced on
``stagehil/measure/<stage>/datasets`` as ``{"job", "kind", "name", "path"}``. A failed job (lost
batches, a refused command) is reported in ``status`` with its reason; nothing partial is written.

A request is refused at once (``{"ok": false, "error": ...}``) for a key it does not take (``KEYS``;
``frd`` takes ``design`` only as null), a ``name`` that is not a plain file name (a non-empty
string without ``/``, ``\\``, control characters or lone surrogates, not starting with ``.``, at
most 250 bytes), a name already taken (``<name>.npz`` or ``<name>.json`` exists, or a queued or
running job has it: nothing is overwritten), or a ``design`` that is not a JSON object of format
``stagehil.design/1``. Every request gets a reply, also when the service fails unexpectedly (the
traceback goes to its log). Non-finite numbers are sent and written as JSON ``null``.

Jobs are persisted in a journal in the data directory (``stagehil.measure.journal``): after a
restart, jobs the previous process left queued or running are ``failed`` with the reason
``service restarted``, and job ids are never reused.
"""

from __future__ import annotations

import logging
import os
import queue
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from stagehil import bus, formats
from stagehil.axes import AXES
from stagehil.datafile import json_safe
from stagehil.dataset import dataset_exists, dataset_name_reason
from stagehil.measure.campaign import measure_dataset
from stagehil.measure.client import ExperimentEndedError, StageClient
from stagehil.measure.comparison import describe
from stagehil.measure.journal import ACTIVE, MAX_JOBS, JobJournal
from stagehil.provenance import design_mismatches

log = logging.getLogger(__name__)
COMMANDS = ("frd", "spectra", "status")
KEYS = {"frd": ("name", "design"), "spectra": ("name", "design"), "status": ()}  # frd: design null
MAX_QUEUED = 16  # default cap of the jobs waiting behind the running one


def check_name(name: object) -> str:
    """A dataset name from a request: a plain file name (``stagehil.dataset.dataset_name_reason``:
    no path, leading '.', control characters, at most 250 bytes); raises ValueError otherwise."""
    reason = dataset_name_reason(name)
    if reason:
        raise ValueError(reason)
    return name


def check_design(design: object, stage_id: str | None = None) -> dict | None:
    """The ``design`` of a request: absent (None) or a ``stagehil.design/1`` result whose optimized
    filters are certified ``stable`` and, given ``stage_id`` and unless it says ``"force": true``,
    that was made for that stage (its axes, the stage of its data). ValueError otherwise: the stage
    would refuse it anyway."""
    if design is None:
        return None
    formats.read_design(design, "optimized")
    forced = isinstance(design, dict) and design.get("force") is True
    if stage_id is not None and not forced and (mismatches := design_mismatches(design, stage_id, AXES)):
        raise ValueError("; ".join(mismatches) + " (the stage refuses it; install it there with force)")
    return design


@dataclass
class Job:
    id: str
    kind: str
    name: str
    design: dict | None = None
    state: str = "queued"  # queued | running | done | failed | cancelled
    path: str | None = None
    error: str | None = None
    summary: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict) -> Job:
        """A job from its journal record (``to_dict``'s keys; the rest is its summary)."""
        known = ("job", "kind", "name", "state", "path", "error")
        return cls(
            d["job"],
            str(d.get("kind")),
            str(d.get("name")),
            None,
            str(d.get("state")),
            d.get("path"),
            d.get("error"),
            {k: v for k, v in d.items() if k not in known},
        )

    def to_dict(self) -> dict:
        return {
            "job": self.id,
            "kind": self.kind,
            "name": self.name,
            "state": self.state,
            "path": self.path,
            "error": self.error,
            **self.summary,
        }


class MeasureService:
    """Zenoh front of the measurement campaigns for one stage."""

    def __init__(
        self,
        session,
        stage_id: str,
        data_dir: Path,
        timeout_s: float = 900.0,
        listen: tuple[str, ...] = (),
        max_queued: int = MAX_QUEUED,
    ) -> None:
        if isinstance(max_queued, bool) or not isinstance(max_queued, int) or max_queued < 1:
            raise ValueError(f"max_queued must be an integer >= 1, got {max_queued!r}")
        self.max_queued = max_queued
        self.listen = tuple(listen)
        self.session, self.stage_id, self.data_dir, self.timeout_s = (
            session,
            stage_id,
            Path(data_dir),
            timeout_s,
        )
        self.client = StageClient(session, stage_id)
        self._jobs: queue.Queue = queue.Queue()
        self._all: dict[str, Job] = {}
        self._lock = threading.Lock()  # guards _all, every Job's fields and _stopping
        self._stopping = False
        self._journal = JobJournal(self.data_dir)  # jobs of earlier runs; ids continue after them
        for record in self._journal.jobs:
            job = Job.from_dict(record)
            self._all[job.id] = job
        self._notices = session.declare_publisher(bus.measure_key(stage_id, "datasets"))
        self._queryables = [
            session.declare_queryable(bus.measure_key(stage_id, f"cmd/{c}"), self._handler(c))
            for c in COMMANDS
        ]
        self._worker = threading.Thread(target=self._work, name=f"measure-{stage_id}", daemon=True)
        self._worker.start()
        self._token = session.liveliness().declare_token(bus.measure_key(stage_id))

    def close(self) -> None:
        """Stop: queued jobs are cancelled at once (a running one is not waited for beyond 2 s)."""
        with self._lock:
            if self._stopping:
                return  # closed already
            self._stopping = True
            for job in self._all.values():
                if job.state == "queued":
                    job.state, job.error = "cancelled", "the measurement service stopped"
                    self._persist(job)
        self._jobs.put(None)
        self._worker.join(2.0)
        self._token.undeclare()
        for q in self._queryables:
            q.undeclare()
        self._notices.undeclare()
        self.client.close()

    def _handler(self, command: str):
        def answer(request: dict) -> dict:
            bus.check_keys(request, KEYS[command])
            return self._status() if command == "status" else self._submit(command, request)

        exact = None if command == "status" else bus.measure_key(self.stage_id, f"cmd/{command}")

        def handle(query) -> None:
            bus.answer_query(query, command, answer, log, exact)

        return handle

    def _submit(self, kind: str, request: dict) -> dict:
        if kind == "frd" and request.get("design") is not None:
            raise ValueError("the FRD is measured without filters (G excludes F): no design")
        design = check_design(request.get("design"), self.stage_id)
        name = request.get("name")
        if name is not None:
            check_name(name)
        with self._lock:  # refused before a job number is reserved (and the journal written)
            self._check_admission()
        n = self._journal.new_number()
        name = check_name(name if name is not None else f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}-{n}")
        job = Job(f"{kind}-{n}", kind, name, design=design)
        with self._lock:
            self._check_admission()
            taken = [j.id for j in self._all.values() if j.name == name and j.state in ACTIVE]
            if taken:
                raise ValueError(
                    f"dataset name {name!r} is taken by job {taken[0]} ({self._all[taken[0]].state})"
                )
            if dataset_exists(self.data_dir, name):
                raise ValueError(
                    f"dataset {name!r} exists in {self.data_dir}; not overwritten, choose another name"
                )
            self._all[job.id] = job
            self._forget_oldest_ended()
            self._persist(job)
            self._jobs.put(job)
            return {"ok": True, **job.to_dict()}

    def _forget_oldest_ended(self) -> None:
        """Keep the last ``MAX_JOBS`` jobs, as the journal does, so ``status`` stays bounded in a
        long run; queued and running jobs are never dropped (call locked)."""
        excess = len(self._all) - MAX_JOBS
        for job_id in [j.id for j in self._all.values() if j.state not in ACTIVE][: max(excess, 0)]:
            del self._all[job_id]

    def _check_admission(self) -> None:
        """ValueError if no job is taken now: the service is stopping, or ``max_queued`` jobs wait
        (call locked)."""
        if self._stopping:
            raise ValueError("the measurement service is stopping")
        queued = sum(j.state == "queued" for j in self._all.values())
        if queued >= self.max_queued:
            raise ValueError(
                f"refused: {queued} jobs are queued already, this service's limit (max_queued = "
                f"{self.max_queued}); wait for them to run"
            )

    def _status(self) -> dict:
        with self._lock:
            return {
                "ok": True,
                "stage": self.stage_id,
                "stage_alive": self.client.stage_alive,
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "listen": list(self.listen),
                "data_dir": str(self.data_dir),
                "max_queued": self.max_queued,
                "jobs": [j.to_dict() for j in self._all.values()],
            }

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            with self._lock:
                if self._stopping or job.state != "queued":
                    if job.state == "queued":
                        job.state, job.error = "cancelled", "the measurement service stopped"
                        self._persist(job)
                    continue
                job.state = "running"
                self._persist(job)
            try:
                path, result = measure_dataset(
                    self.client, job.kind, self.data_dir, job.name, job.design, self.timeout_s
                )
                comparison = getattr(result, "comparison", None)  # with a design: measured vs predicted
                if comparison is not None:
                    log.info("job %s: %s", job.id, describe(comparison))
                with self._lock:
                    job.summary = json_safe(
                        {"stage_s": result.stage_s, "wall_s": result.wall_s, "comparison": comparison}
                    )
                    job.path, job.state = str(path), "done"
                    self._persist(job)
                self._notices.put(
                    bus.encode_json({"job": job.id, "kind": job.kind, "name": job.name, "path": job.path})
                )
            except ExperimentEndedError as exc:  # cancelled (cmd/cancel), stopped or failed on the stage
                state = "cancelled" if exc.cancelled else "failed"
                log.warning("job %s %s: %s", job.id, state, exc)
                with self._lock:
                    job.state, job.error = state, str(exc)
                    self._persist(job)
            except Exception as exc:  # a failed measurement must not stop the service
                log.exception("job %s failed", job.id)
                with self._lock:
                    job.state, job.error = "failed", str(exc) or repr(exc)
                    self._persist(job)

    def _persist(self, job: Job) -> None:
        """Record ``job`` in the journal (a failing disk is logged, it does not stop the service)."""
        try:
            self._journal.record(job.to_dict())
        except OSError:
            log.exception("job %s: the journal %s could not be written", job.id, self._journal.path)


def serve(
    stage_id: str,
    data_dir: Path,
    *,
    mode: str = "peer",
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    stop: threading.Event | None = None,
    max_queued: int = MAX_QUEUED,
) -> None:
    """Run the measurement service for ``stage_id`` until ``stop`` is set (at most ``max_queued``
    jobs waiting behind the running one).

    Raises ``bus.DuplicateIdError`` if a measurement service for this stage is alive on the bus;
    warns if nobody can reach it (no endpoint) or a connect endpoint is unreachable."""
    stop = stop or threading.Event()
    with bus.open_session(bus.zenoh_config(mode, listen, connect)) as session:
        what = f"measurement service of stage {stage_id}"
        for warning in bus.reachability_warnings(session, what, listen, connect):
            log.warning("%s", warning)
        bus.refuse_duplicate(
            session, bus.measure_key(stage_id), bus.measure_key(stage_id, "cmd/status"), what
        )
        service = MeasureService(session, stage_id, data_dir, listen=tuple(listen), max_queued=max_queued)
        log.info("measurement service for stage %s, data in %s", stage_id, data_dir)
        try:
            stop.wait()
        finally:
            service.close()
