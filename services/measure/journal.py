"""The measurement service's job journal: every job's state survives a restart of the service.

The journal is ``<data_dir>/.stagehil-jobs.json`` (a leading dot: no dataset name can collide with
it), rewritten atomically (``safefile.write_json_atomic``) at every change of a job:

```json
{"format": "stagehil.measure-jobs/1", "next": 7, "jobs": [{"job": "frd-1", "kind": "frd", ...}]}
```

``next`` is the number the next job id gets (ids are ``<kind>-<n>``, never reused: also not after a
restart). On opening, jobs left ``queued`` or ``running`` by the previous process are marked
``failed`` with the reason ``service restarted``. The journal keeps the last ``MAX_JOBS`` jobs.
"""

from __future__ import annotations

import threading
from pathlib import Path

from stagehil.safefile import InputLimitError, load_json_file, write_json_atomic

JOURNAL_NAME = ".stagehil-jobs.json"
JOURNAL_FORMAT = "stagehil.measure-jobs/1"
MAX_JOBS = 1000
RESTARTED = "service restarted"
ACTIVE = ("queued", "running")


class JournalError(ValueError):
    """The journal file exists but is not a readable journal (the message names the file)."""


class JobJournal:
    """Job records (dicts as in the service's ``status``) and the id counter, persisted in ``directory``."""

    def __init__(self, directory: Path | str) -> None:
        self.path = Path(directory) / JOURNAL_NAME
        self._lock = threading.Lock()
        self.next, self.jobs = self._load()
        left = [j for j in self.jobs if j.get("state") in ACTIVE]  # by the previous process
        for job in left:
            job["state"], job["error"] = "failed", RESTARTED
        if left:
            self._write()

    def _load(self) -> tuple[int, list[dict]]:
        if not self.path.exists() and not self.path.is_symlink():
            return 1, []
        try:
            data = load_json_file(self.path)
        except (OSError, ValueError, InputLimitError) as exc:
            raise JournalError(f"{self.path}: the job journal cannot be read ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != JOURNAL_FORMAT:
            raise JournalError(f"{self.path}: not a job journal (format {JOURNAL_FORMAT!r} expected)")
        nxt, jobs = data.get("next"), data.get("jobs")
        if isinstance(nxt, bool) or not isinstance(nxt, int) or nxt < 1 or not isinstance(jobs, list):
            raise JournalError(f"{self.path}: 'next' must be an integer >= 1 and 'jobs' a list")
        if not all(isinstance(j, dict) and isinstance(j.get("job"), str) for j in jobs):
            raise JournalError(f"{self.path}: every job must be an object with a 'job' id")
        return nxt, jobs

    def new_number(self) -> int:
        """Reserve the next job number (persisted before it is handed out)."""
        with self._lock:
            n = self.next
            self.next += 1
            self._write()
            return n

    def record(self, job: dict) -> None:
        """Insert or update the record of ``job["job"]`` and persist."""
        with self._lock:
            for i, old in enumerate(self.jobs):
                if old["job"] == job["job"]:
                    self.jobs[i] = dict(job)
                    break
            else:
                self.jobs.append(dict(job))
            del self.jobs[:-MAX_JOBS]
            self._write()

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.path, {"format": JOURNAL_FORMAT, "next": self.next, "jobs": self.jobs})
