"""The catalog: SQLite (WAL) tables of datasets, jobs (design and measurement) and deployments,
with the dataset files in ``<data>/datasets``.

Every write is one transaction; a dataset's file is complete on disk (written to a temporary name,
then renamed) before its row is inserted, so a crash never lists half a dataset. Job state moves
only forward (``queued -> running -> done | failed | cancelled``): every transition is a
conditional update, so a late writer (a worker of a killed server) cannot overwrite a verdict.
:meth:`Store.recover` (at start-up) fails every job left queued or running with the reason
``service restarted`` and removes files no row refers to.

Ids are opaque: ``<prefix>-<16 hex digits>`` (``ds`` dataset, ``dj`` design job, ``mj``
measurement job, ``dp`` deployment). A stored file name is ``<id><suffix>``, generated here; files
are opened without following symbolic links.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import sqlite3
import stat
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

from stagehil.datafile import json_safe

ID_PATTERNS = {
    "dataset": r"^ds-[0-9a-f]{16}$",
    "design": r"^dj-[0-9a-f]{16}$",
    "measurement": r"^mj-[0-9a-f]{16}$",
    "deployment": r"^dp-[0-9a-f]{16}$",
}
STAGE_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"  # the stage ids the service addresses
_PREFIX = {"dataset": "ds", "design": "dj", "measurement": "mj", "deployment": "dp"}
_FILE_NAME = re.compile(r"^ds-[0-9a-f]{16}\.(npz|mat|csv|json)$")
ACTIVE = ("queued", "running")
FINAL = ("done", "failed", "cancelled")
RESTARTED = "service restarted"
_PROGRESS_COLS = "seq, k, gamma, step_s, rows, note, t"
_JOB_COLS_WITHOUT_RESULT = ", ".join(
    [
        *("id", "kind", "stage", "request", "state", "error", "NULL AS result", "dataset"),
        *("engine_s", "cancel", "created", "started", "finished"),
    ]
)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS datasets (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,              -- frd | spectra
    file TEXT NOT NULL,              -- <id><suffix> in <data>/datasets
    filename TEXT NOT NULL,          -- the uploaded or measured file's own name
    stage TEXT,
    origin TEXT NOT NULL,            -- JSON: {"upload": name} or {"measurement": job id}
    meta TEXT NOT NULL,              -- JSON: axes, grid, regions
    sidecar TEXT,                    -- JSON: how it was measured (measured datasets)
    size INTEGER NOT NULL,
    sha256 TEXT NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,              -- design | measurement
    stage TEXT,
    request TEXT NOT NULL,           -- JSON
    state TEXT NOT NULL,             -- queued | running | done | failed | cancelled
    error TEXT,
    result TEXT,                     -- JSON: stagehil.design/1 (design) or the summary (measurement)
    dataset TEXT,                    -- the measured dataset
    engine_s REAL,                   -- the engine's own elapsed time (design)
    cancel INTEGER NOT NULL DEFAULT 0,
    created REAL NOT NULL,
    started REAL,
    finished REAL
);
CREATE TABLE IF NOT EXISTS progress (
    job TEXT NOT NULL,
    seq INTEGER NOT NULL,
    k INTEGER NOT NULL,
    gamma REAL,
    step_s REAL NOT NULL,
    rows INTEGER NOT NULL,
    note TEXT NOT NULL,
    t REAL NOT NULL,
    PRIMARY KEY (job, seq)
);
CREATE TABLE IF NOT EXISTS deployments (
    id TEXT PRIMARY KEY,
    stage TEXT NOT NULL,
    design TEXT,
    which TEXT,
    clear INTEGER NOT NULL,
    ok INTEGER NOT NULL,
    reply TEXT NOT NULL,             -- JSON: the stage's reply
    created REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_kind ON jobs (kind, created);
CREATE INDEX IF NOT EXISTS datasets_kind ON datasets (kind, stage, created);
"""


_INSERT_DATASET = (
    "INSERT INTO datasets (id, kind, file, filename, stage, origin, meta, sidecar, size, sha256, created) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
)


def new_id(kind: str) -> str:
    """A fresh opaque id of ``kind`` (dataset, design, measurement, deployment)."""
    return f"{_PREFIX[kind]}-{secrets.token_hex(8)}"


def _dumps(obj: Any) -> str | None:
    return None if obj is None else json.dumps(json_safe(obj), allow_nan=False, separators=(",", ":"))


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


class Store:
    """The catalog in ``data_dir`` (created if needed). Safe to use from several threads and
    processes: one connection per thread, WAL journal, a busy timeout for concurrent writers."""

    def __init__(self, data_dir: Path | str) -> None:
        self.root = Path(data_dir)
        self.datasets_dir = self.root / "datasets"
        self.tmp_dir = self.root / "tmp"
        for d in (self.root, self.datasets_dir, self.tmp_dir):
            d.mkdir(parents=True, exist_ok=True)
        self.db_path = self.root / "catalog.sqlite3"
        self._local = threading.local()
        conn = self._conn()
        conn.execute("PRAGMA journal_mode=WAL")
        conn.executescript(_SCHEMA)

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.db_path, timeout=30.0, isolation_level=None, check_same_thread=False)
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA synchronous=NORMAL")  # WAL: durable against process crashes
            conn.execute("PRAGMA busy_timeout=30000")
            self._local.conn = conn
        return conn

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        conn = self._conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def close(self) -> None:
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None

    # --- start-up ------------------------------------------------------------------------------

    def recover(self, reason: str = RESTARTED) -> int:
        """Fail every job left queued or running (``reason``), drop temporary and unreferenced
        dataset files. Returns the number of jobs failed."""
        n = self.fail_active(reason)
        shutil.rmtree(self.tmp_dir, ignore_errors=True)
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        known = {row["id"] for row in self._conn().execute("SELECT id FROM datasets")}
        for path in self.datasets_dir.iterdir():
            name = path.name
            if name.startswith(".") and ".tmp" in name:  # an interrupted atomic write
                path.unlink(missing_ok=True)
            elif _FILE_NAME.match(name) and name.split(".")[0] not in known:
                path.unlink(missing_ok=True)  # written, but its row never was
        return n

    def fail_active(self, reason: str) -> int:
        """Mark every queued or running job failed with ``reason``; returns how many."""
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = 'failed', error = ?, finished = ? "
                "WHERE state IN ('queued', 'running')",
                (reason, time.time()),
            )
            return cur.rowcount

    # --- datasets ------------------------------------------------------------------------------

    def add_dataset(
        self,
        dataset_id: str,
        *,
        kind: str,
        file: str,
        filename: str,
        stage: str | None,
        origin: dict,
        meta: dict,
        sidecar: dict | None,
        size: int,
        sha256: str,
    ) -> dict:
        """Insert a dataset whose file ``<data>/datasets/<file>`` is already complete."""
        row = self._dataset_row(dataset_id, kind, file, filename, stage, origin, meta, sidecar, size, sha256)
        with self._tx() as conn:
            conn.execute(_INSERT_DATASET, row)
        dataset = self.get_dataset(dataset_id)
        assert dataset is not None
        return dataset

    @staticmethod
    def _dataset_row(
        dataset_id: str, kind: str, file: str, filename: str, stage: str | None, origin: dict,
        meta: dict, sidecar: dict | None, size: int, sha256: str,
    ) -> tuple:  # fmt: skip
        if not _FILE_NAME.match(file) or not file.startswith(dataset_id + "."):
            raise ValueError(f"dataset file name {file!r} does not belong to {dataset_id}")
        return (
            *(dataset_id, kind, file, filename, stage, _dumps(origin), _dumps(meta), _dumps(sidecar)),
            *(size, sha256, time.time()),
        )

    def finish_measurement(
        self,
        job_id: str,
        dataset_id: str,
        result: dict,
        *,
        kind: str,
        file: str,
        filename: str,
        stage: str | None,
        origin: dict,
        meta: dict,
        sidecar: dict | None,
        size: int,
        sha256: str,
    ) -> bool:
        """In one transaction: insert the measured dataset (its file complete) and finish measurement
        job ``job_id`` ``done`` with it and ``result``, if the job is running and nobody asked to
        cancel it; else write nothing and return False (the caller removes the file)."""
        row = self._dataset_row(dataset_id, kind, file, filename, stage, origin, meta, sidecar, size, sha256)
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = 'done', result = ?, dataset = ?, finished = ? "
                "WHERE id = ? AND state = 'running' AND cancel = 0",
                (_dumps(result), dataset_id, time.time(), job_id),
            )
            if cur.rowcount != 1:
                return False
            conn.execute(_INSERT_DATASET, row)
        return True

    @staticmethod
    def _dataset(row: sqlite3.Row) -> dict:
        out = dict(row)
        for key in ("origin", "meta", "sidecar"):
            out[key] = _loads(out[key])
        return out

    def get_dataset(self, dataset_id: str) -> dict | None:
        row = self._conn().execute("SELECT * FROM datasets WHERE id = ?", (dataset_id,)).fetchone()
        return None if row is None else self._dataset(row)

    def list_datasets(
        self, kind: str | None = None, stage: str | None = None, limit: int = 50, offset: int = 0
    ) -> tuple[list[dict], int]:
        """A page of datasets (oldest first) and the total matching ``kind`` and ``stage``."""
        where, args = [], []
        for col, value in (("kind", kind), ("stage", stage)):
            if value is not None:
                where.append(f"{col} = ?")
                args.append(value)
        clause = f" WHERE {' AND '.join(where)}" if where else ""
        conn = self._conn()
        total = conn.execute(f"SELECT COUNT(*) FROM datasets{clause}", args).fetchone()[0]
        rows = conn.execute(
            f"SELECT * FROM datasets{clause} ORDER BY created, id LIMIT ? OFFSET ?", [*args, limit, offset]
        ).fetchall()
        return [self._dataset(r) for r in rows], int(total)

    def open_dataset_file(self, dataset: dict) -> BinaryIO:
        """The dataset's file, opened for reading without following symbolic links; raises
        OSError if it is missing or not a regular file inside the data directory."""
        name = dataset["file"]
        if not _FILE_NAME.match(name):
            raise OSError(f"stored file name {name!r} is not one this service writes")
        fd = os.open(self.datasets_dir / name, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise OSError(f"{name} is not a regular file")
            return os.fdopen(fd, "rb")
        except BaseException:
            os.close(fd)
            raise

    def dataset_path(self, dataset: dict) -> Path:
        """The path of a dataset's file (for the readers), refusing anything but a regular file
        with a name this service writes (a planted symbolic link is refused)."""
        with self.open_dataset_file(dataset):
            pass
        return self.datasets_dir / dataset["file"]

    # --- jobs ----------------------------------------------------------------------------------

    def add_job(self, job_id: str, kind: str, request: dict, stage: str | None = None) -> dict:
        with self._tx() as conn:
            conn.execute(
                "INSERT INTO jobs (id, kind, stage, request, state, created) "
                "VALUES (?, ?, ?, ?, 'queued', ?)",
                (job_id, kind, stage, _dumps(request), time.time()),
            )
        job = self.get_job(job_id)
        assert job is not None
        return job

    @staticmethod
    def _job(row: sqlite3.Row) -> dict:
        out = dict(row)
        out["request"] = _loads(out["request"])
        out["result"] = _loads(out["result"])
        out["cancel"] = bool(out["cancel"])
        return out

    def get_job(self, job_id: str, kind: str | None = None, with_result: bool = True) -> dict | None:
        cols = "*" if with_result else _JOB_COLS_WITHOUT_RESULT
        row = self._conn().execute(f"SELECT {cols} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None or (kind is not None and row["kind"] != kind):
            return None
        return self._job(row)

    def list_jobs(
        self, kind: str, stage: str | None = None, limit: int = 50, offset: int = 0
    ) -> tuple[list[dict], int]:
        """A page of jobs of ``kind`` (oldest first, without results) and the total."""
        where, args = "kind = ?", [kind]
        if stage is not None:
            where, args = where + " AND stage = ?", [*args, stage]
        conn = self._conn()
        total = conn.execute(f"SELECT COUNT(*) FROM jobs WHERE {where}", args).fetchone()[0]
        rows = conn.execute(
            f"SELECT {_JOB_COLS_WITHOUT_RESULT} FROM jobs WHERE {where} "
            "ORDER BY created, id LIMIT ? OFFSET ?",
            [*args, limit, offset],
        ).fetchall()
        return [self._job(r) for r in rows], int(total)

    def start_job(self, job_id: str) -> bool:
        """``queued -> running``; False if the job is no longer queued (cancelled, failed)."""
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = 'running', started = ? "
                "WHERE id = ? AND state = 'queued' AND cancel = 0",
                (time.time(), job_id),
            )
            return cur.rowcount == 1

    def add_progress(self, job_id: str, k: int, gamma: float, step_s: float, rows: int, note: str) -> str:
        """Record one CCP iterate of a running job; returns the job's state now and whether a
        cancel was requested, as ``"running"``, ``"cancel"`` or the final state."""
        with self._tx() as conn:
            row = conn.execute("SELECT state, cancel FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return "failed"
            if row["state"] != "running":
                return row["state"]
            if row["cancel"]:
                return "cancel"
            seq = conn.execute("SELECT COUNT(*) FROM progress WHERE job = ?", (job_id,)).fetchone()[0]
            conn.execute(
                "INSERT INTO progress (job, seq, k, gamma, step_s, rows, note, t) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (job_id, seq, k, json_safe(gamma), step_s, rows, note, time.time()),
            )
            return "running"

    def progress(self, job_id: str, after: int = -1) -> list[dict]:
        """The recorded iterates of a job with ``seq > after``, in order."""
        rows = (
            self._conn()
            .execute(
                f"SELECT {_PROGRESS_COLS} FROM progress WHERE job = ? AND seq > ? ORDER BY seq",
                (job_id, after),
            )
            .fetchall()
        )
        return [dict(r) for r in rows]

    def last_progress(self, job_id: str) -> dict | None:
        row = (
            self._conn()
            .execute(
                f"SELECT {_PROGRESS_COLS} FROM progress WHERE job = ? ORDER BY seq DESC LIMIT 1",
                (job_id,),
            )
            .fetchone()
        )
        return None if row is None else dict(row)

    def finish_job(
        self,
        job_id: str,
        state: str,
        *,
        error: str | None = None,
        result: dict | None = None,
        engine_s: float | None = None,
        dataset: str | None = None,
    ) -> bool:
        """Move an active job to a final ``state``; False (nothing written) if it was final already."""
        if state not in FINAL:
            raise ValueError(f"final state must be one of {FINAL}, got {state!r}")
        with self._tx() as conn:
            cur = conn.execute(
                "UPDATE jobs SET state = ?, error = ?, result = ?, engine_s = ?, dataset = ?, finished = ? "
                "WHERE id = ? AND state IN ('queued', 'running')",
                (state, error, _dumps(result), engine_s, dataset, time.time(), job_id),
            )
            return cur.rowcount == 1

    def request_cancel(self, job_id: str) -> str | None:
        """Cancel a job: a queued one at once, a running one at its next iterate (the worker sees
        the flag; a measurement job is also told, ``MeasurementJobs.cancel``). Returns the state
        after the request (None: no such job)."""
        with self._tx() as conn:
            row = conn.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None
            if row["state"] == "queued":
                conn.execute(
                    "UPDATE jobs SET state = 'cancelled', error = 'cancelled before it started', "
                    "finished = ?, cancel = 1 WHERE id = ?",
                    (time.time(), job_id),
                )
                return "cancelled"
            if row["state"] == "running":
                conn.execute("UPDATE jobs SET cancel = 1 WHERE id = ?", (job_id,))
            return row["state"]

    # --- deployments ---------------------------------------------------------------------------

    def add_deployment(
        self, stage: str, design: str | None, which: str | None, clear: bool, ok: bool, reply: dict
    ) -> dict:
        dep_id = new_id("deployment")
        with self._tx() as conn:
            conn.execute(
                "INSERT INTO deployments (id, stage, design, which, clear, ok, reply, created) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (dep_id, stage, design, which, int(clear), int(ok), _dumps(reply), time.time()),
            )
        row = self._conn().execute("SELECT * FROM deployments WHERE id = ?", (dep_id,)).fetchone()
        return self._deployment(row)

    @staticmethod
    def _deployment(row: sqlite3.Row) -> dict:
        out = dict(row)
        out["reply"], out["clear"], out["ok"] = _loads(out["reply"]), bool(out["clear"]), bool(out["ok"])
        return out

    def list_deployments(self, stage: str, limit: int = 50, offset: int = 0) -> tuple[list[dict], int]:
        """A page of the filter requests sent to ``stage`` (oldest first, refused ones too) and the total."""
        conn = self._conn()
        total = conn.execute("SELECT COUNT(*) FROM deployments WHERE stage = ?", (stage,)).fetchone()[0]
        rows = conn.execute(
            "SELECT * FROM deployments WHERE stage = ? ORDER BY created, id LIMIT ? OFFSET ?",
            (stage, limit, offset),
        ).fetchall()
        return [self._deployment(r) for r in rows], int(total)
