"""Design jobs in worker processes and measurement jobs on threads; their state lives in the store.

A design job is CPU-bound: it runs ``stagehil.design.engine.design`` in a process of a
``ProcessPoolExecutor`` (spawned, ``workers`` of them, at a lower scheduling priority than the
HTTP process so that status requests stay fast while every worker is busy). The worker writes
the job's transitions and every CCP iterate to the SQLite store itself; the engine's per-iterate
``progress`` callback is also where a cancel request is seen (so ``DELETE`` takes effect within
one CCP iteration) and where a worker notices that its server is gone (then it stops without
writing: the restarted server has failed the job with ``service restarted``).

A measurement job drives one stage over the server's Zenoh session (``stagehil.measure``), one job
at a time per stage, on a thread (it waits on the network), and puts the dataset and its sidecar
into the catalog. Cancelling a running one (:meth:`MeasurementJobs.cancel`) cancels its experiment
on the stage (``cmd/cancel``) and starts no other; a job whose experiment is cancelled on the stage,
by anyone, ends ``cancelled`` with the stage's reason, and nothing of it is stored.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import threading
import traceback
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import TYPE_CHECKING

from stagehil.api.ingest import metadata, named, read_dataset
from stagehil.api.store import Store, new_id
from stagehil.safefile import sha256_of

if TYPE_CHECKING:
    from stagehil.measure.client import StageClient

log = logging.getLogger(__name__)
WORKER_NICENESS = 10


class JobCancelledError(Exception):
    """Raised from the engine's progress callback: the job's cancel flag is set."""


class ServerGoneError(Exception):
    """Raised from the progress callback: the server that started the job is gone, or the job was
    finished by someone else (failed at restart or shutdown); the worker writes nothing more."""


# --- worker process side -----------------------------------------------------------------------


def _init_worker() -> None:
    with contextlib.suppress(OSError):  # not permitted: run at the same priority
        os.nice(WORKER_NICENESS)


def _warm() -> int:
    """Import the engine once per worker, so the first job does not pay for it."""
    import stagehil.design.engine  # noqa: F401

    return os.getpid()


def run_design_job(
    data_dir: str,
    job_id: str,
    frds: list[tuple[str, str]],
    spectra: tuple[str, str],
    config: dict,
    server_pid: int,
) -> str:
    """Run one design job in this (worker) process; returns the final state it wrote.

    ``frds`` and ``spectra`` are ``(path, source name)`` pairs; ``config`` the ``design.toml``
    tables as a dict. A failed optimization is state ``failed`` with its message, the result (best
    feasible filters) kept."""
    from stagehil.datafile import DataError
    from stagehil.dataset import check_sidecar
    from stagehil.design.config import ConfigError, config_from_dict
    from stagehil.design.engine import design
    from stagehil.design.inputs import check_inputs
    from stagehil.design.timedomain import load_scan_record
    from stagehil.provenance import design_provenance

    store = Store(data_dir)
    try:
        if not store.start_job(job_id):
            return "skipped"

        def progress(it) -> None:
            if os.getppid() != server_pid:
                raise ServerGoneError(f"server process {server_pid} is gone")
            state = store.add_progress(job_id, it.k, it.gamma, it.step_s, it.rows, it.note)
            if state == "cancel":
                raise JobCancelledError()
            if state != "running":
                raise ServerGoneError(f"job is {state}")

        try:
            cfg = config_from_dict(config, "config")
            frd_objs = [read_dataset(Path(p), "frd", source) for p, source in frds]
            spec = read_dataset(Path(spectra[0]), "spectra", spectra[1])
            for path, source in [*frds, spectra]:  # a measured dataset's file must match its sidecar
                named(check_sidecar, path, source)
            check_inputs(frd_objs, spec, cfg)  # the bounds stagehil design checks before it runs
            record = load_scan_record(Path(spectra[0]))  # the time-domain prediction, as stagehil design
            result = design(frd_objs, spec, cfg, progress=progress, record=record)
        except JobCancelledError:
            store.finish_job(job_id, "cancelled", error="cancelled by request")
            return "cancelled"
        except ServerGoneError:
            return "abandoned"
        except (DataError, ConfigError) as exc:
            store.finish_job(job_id, "failed", error=str(exc))
            return "failed"
        except Exception as exc:
            log.error("design job %s: %s", job_id, traceback.format_exc())
            store.finish_job(job_id, "failed", error=f"internal error: {exc!r}")
            return "failed"
        state = "done" if result.ok else "failed"
        provenance = design_provenance([p for p, _ in frds], spectra[0])  # as stagehil design records it
        store.finish_job(
            job_id,
            state,
            error=None if result.ok else result.ccp.message,
            result={**result.to_json(), "provenance": provenance},
            engine_s=result.elapsed_s,
        )
        return state
    finally:
        store.close()


# --- server side -------------------------------------------------------------------------------


class DesignJobs:
    """The pool of design worker processes."""

    def __init__(self, store: Store, workers: int) -> None:
        self.store = store
        self.workers = workers
        self._lock = threading.Lock()
        self._pool = self._new_pool()

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),  # never fork a threaded server
            initializer=_init_worker,
        )

    def warm_up(self) -> None:
        """Start every worker now (and import the engine there), not at the first job."""
        with self._lock:
            for _ in range(self.workers):
                self._pool.submit(_warm)

    def submit(
        self, job_id: str, frds: list[tuple[str, str]], spectra: tuple[str, str], config: dict
    ) -> None:
        args = (str(self.store.root), job_id, frds, spectra, config, os.getpid())
        with self._lock:
            try:
                future = self._pool.submit(run_design_job, *args)
            except BrokenProcessPool:  # a worker died (killed, out of memory): start a new pool
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()
                future = self._pool.submit(run_design_job, *args)
        future.add_done_callback(lambda f: self._finished(job_id, f))

    def _finished(self, job_id: str, future: Future) -> None:
        if future.cancelled():
            self.store.finish_job(job_id, "cancelled", error="the service stopped before the job started")
            return
        exc = future.exception()
        if exc is not None:  # the worker process died, or the job could not be sent to it
            self.store.finish_job(job_id, "failed", error=f"design worker failed: {exc!r}")

    def shutdown(self) -> None:
        """Stop: queued jobs are cancelled, running ones stop at their next iterate (the caller
        has failed them in the store, which the workers see)."""
        with self._lock:
            self._pool.shutdown(wait=True, cancel_futures=True)


class MeasurementJobs:
    """Measurement jobs, one at a time per stage, each on the thread of its stage."""

    def __init__(self, store: Store, session, timeout_s: float) -> None:
        self.store = store
        self.session = session
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._threads: dict[str, ThreadPoolExecutor] = {}
        self._clients: dict[str, StageClient] = {}  # job id -> the StageClient of its campaign, while it runs

    def submit(self, job_id: str, stage: str, kind: str, design: dict | None) -> None:
        with self._lock:
            pool = self._threads.get(stage)
            if pool is None:
                pool = self._threads[stage] = ThreadPoolExecutor(1, thread_name_prefix=f"measure-{stage}")
            pool.submit(self._run, job_id, stage, kind, design)

    def cancel(self, job_id: str) -> list[str]:
        """Cancel running job ``job_id`` on its stage (its store flag is set already): the experiment
        its campaign waits for is cancelled (``cmd/cancel``) and it starts no other. Returns the
        experiments the stage cancelled (none: between two experiments, or not running here)."""
        with self._lock:
            client = self._clients.get(job_id)
        return [] if client is None else client.cancel_runs()

    def _run(self, job_id: str, stage: str, kind: str, design: dict | None) -> None:
        from stagehil.measure.campaign import measure_dataset
        from stagehil.measure.client import ExperimentEndedError, RunsCancelledError, StageClient

        client = StageClient(self.session, stage)
        with self._lock:  # before it runs: a cancel request from now on reaches its client
            self._clients[job_id] = client
        paths: list[Path] = []
        try:
            if not self.store.start_job(job_id):
                return
            dataset_id = new_id("dataset")
            # the measurement job as the CLI and the measurement service run it (files named by the id)
            path, result = measure_dataset(
                client, kind, self.store.datasets_dir, dataset_id, design, self.timeout_s
            )
            paths = [path, path.with_suffix(".json")]
            stored = self.store.finish_measurement(
                job_id,
                dataset_id,
                {"stage_s": result.stage_s, "wall_s": result.wall_s},
                kind=kind,
                file=path.name,
                filename=f"{kind}-{job_id}.npz",
                stage=stage,
                origin={"measurement": job_id},
                meta=metadata(read_dataset(path, kind)),
                sidecar=json.loads(paths[1].read_text()),
                size=path.stat().st_size,
                sha256=sha256_of(path),
            )
            if stored:
                paths = []
            else:  # cancelled after its last experiment (or failed by a shutdown): nothing is stored
                self.store.finish_job(
                    job_id, "cancelled", error="cancelled by request after its experiments ended; not stored"
                )
        except (ExperimentEndedError, RunsCancelledError) as exc:  # stopped, failed or cancelled on the stage
            state = "cancelled" if exc.cancelled else "failed"
            log.warning("measurement job %s %s: %s", job_id, state, exc)
            self.store.finish_job(job_id, state, error=str(exc))
        except Exception as exc:  # a failed measurement fails its job, never the service
            log.warning("measurement job %s failed: %s", job_id, exc)
            self.store.finish_job(job_id, "failed", error=str(exc) or repr(exc))
        finally:
            with self._lock:
                self._clients.pop(job_id, None)
            client.close()
            for p in paths:  # written, but not in the catalog
                p.unlink(missing_ok=True)

    def shutdown(self) -> None:
        """Stop: queued jobs never start, and the experiments of running ones are cancelled on their
        stage (``cmd/cancel``), so no stage runs on for a service that is gone (the caller has failed
        the jobs in the store)."""
        with self._lock:
            pools = list(self._threads.values())
            clients = list(self._clients.items())
        for pool in pools:
            pool.shutdown(wait=False, cancel_futures=True)
        for job_id, client in clients:
            if cancelled := client.cancel_runs():
                log.info(
                    "measurement job %s: cancelled %s on stage %s at shutdown",
                    job_id,
                    cancelled,
                    client.stage_id,
                )
