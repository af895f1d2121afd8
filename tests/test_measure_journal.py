"""The measurement service's job journal: jobs survive a restart (queued/running ones are reported
``failed`` with the reason ``service restarted``) and job ids are never reused."""

from __future__ import annotations

import json
import signal
import time

import pytest
from stagehil import bus
from stagehil.measure.journal import JOURNAL_NAME, RESTARTED, JobJournal, JournalError
from stagehil.measure.service import MeasureService
from zenoh_helpers import client_session, query, start_listening, wait_alive


def _journal(directory, jobs, nxt):
    (directory / JOURNAL_NAME).write_text(
        json.dumps({"format": "stagehil.measure-jobs/1", "next": nxt, "jobs": jobs})
    )


def test_reopening_fails_the_active_jobs_and_keeps_the_counter(tmp_path):
    journal = JobJournal(tmp_path)
    assert (journal.new_number(), journal.new_number()) == (1, 2)
    journal.record(
        {"job": "frd-1", "kind": "frd", "name": "a", "state": "done", "path": "a.npz", "error": None}
    )
    journal.record(
        {"job": "frd-2", "kind": "frd", "name": "b", "state": "running", "path": None, "error": None}
    )
    reopened = JobJournal(tmp_path)
    assert reopened.next == 3
    states = {j["job"]: (j["state"], j["error"]) for j in reopened.jobs}
    assert states == {"frd-1": ("done", None), "frd-2": ("failed", RESTARTED)}
    on_disk = json.loads((tmp_path / JOURNAL_NAME).read_text())  # persisted, not only in memory
    assert on_disk["jobs"][1]["state"] == "failed" and on_disk["next"] == 3


@pytest.mark.parametrize(
    "content",
    [
        "{not json",
        json.dumps({"format": "other"}),
        json.dumps({"format": "stagehil.measure-jobs/1", "next": 0, "jobs": []}),
    ],
)
def test_a_damaged_journal_is_named(tmp_path, content):
    (tmp_path / JOURNAL_NAME).write_text(content)
    with pytest.raises(JournalError, match=rf"{JOURNAL_NAME}: "):
        JobJournal(tmp_path)


def test_the_service_reports_jobs_of_the_previous_run_and_continues_the_ids(tmp_path):
    import zenoh

    data = tmp_path / "data"
    data.mkdir()
    _journal(
        data,
        [
            {"job": "frd-3", "kind": "frd", "name": "f3", "state": "running", "path": None, "error": None},
            {
                "job": "spectra-4",
                "kind": "spectra",
                "name": "s4",
                "state": "queued",
                "path": None,
                "error": None,
            },
        ],
        5,
    )
    with zenoh.open(bus.zenoh_config("peer")) as session:
        service = MeasureService(session, "u1", data, timeout_s=1.0)
        try:
            jobs = {j["job"]: j for j in service._status()["jobs"]}
            assert jobs["frd-3"]["state"] == "failed" and jobs["frd-3"]["error"] == RESTARTED
            assert jobs["spectra-4"]["state"] == "failed" and jobs["spectra-4"]["error"] == RESTARTED
            reply = service._submit("frd", {"name": "f3"})  # a failed job's name is free again
            assert reply["ok"] and reply["job"] == "frd-5", reply
        finally:
            service.close()
    assert JobJournal(data).next == 6


@pytest.mark.slow
def test_killed_service_restarts_with_its_jobs_failed_and_fresh_ids(tmp_path):
    """A real ``stagehil measure serve`` process, SIGKILLed while one job waits for a stage that never
    answers and another is queued, then started again on the same data directory."""
    import zenoh

    data = tmp_path / "data"

    def serve_args(port: int) -> list[str]:
        return [
            "measure",
            "serve",
            "--stage",
            "mute",
            "--data",
            str(data),
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ]

    mute_queries: list = []
    proc, port = start_listening(serve_args, tmp_path / "serve1.log")
    session = client_session(port)
    try:
        # a 'stage' that holds every command without answering: the first job stays running
        mute = session.declare_queryable(bus.stage_key("mute") + "/cmd/**", mute_queries.append)
        token = session.liveliness().declare_token(bus.stage_key("mute"))
        wait_alive(session, bus.measure_key("mute"))
        first = query(session, bus.measure_key("mute", "cmd/frd"), {"name": "one"})
        second = query(session, bus.measure_key("mute", "cmd/frd"), {"name": "two"})
        assert (first["job"], second["job"]) == ("frd-1", "frd-2"), (first, second)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            states = {
                j["job"]: j["state"] for j in query(session, bus.measure_key("mute", "cmd/status"))["jobs"]
            }
            if states.get("frd-1") == "running":
                break
            time.sleep(0.1)
        assert states == {"frd-1": "running", "frd-2": "queued"}, states
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        mute_queries.clear()
        proc, port2 = start_listening(serve_args, tmp_path / "serve2.log")
        with zenoh.open(bus.zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port2}"])) as s2:
            wait_alive(s2, bus.measure_key("mute"))
            jobs = {j["job"]: j for j in query(s2, bus.measure_key("mute", "cmd/status"))["jobs"]}
            assert {k: (j["state"], j["error"]) for k, j in jobs.items()} == {
                "frd-1": ("failed", RESTARTED),
                "frd-2": ("failed", RESTARTED),
            }
            third = query(s2, bus.measure_key("mute", "cmd/frd"), {"name": "three"})
            assert third["ok"] and third["job"] == "frd-3", third
    finally:
        mute.undeclare()
        token.undeclare()
        session.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)


def test_serve_with_a_damaged_journal_is_bad_input(capsys, tmp_path):
    from stagehil.cli import main

    (tmp_path / JOURNAL_NAME).write_text("{bad")
    code = main(["measure", "serve", "--stage", "s1", "--data", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and f"{JOURNAL_NAME}: the job journal cannot be read" in err, err


def test_status_keeps_the_last_jobs_as_the_journal_does(tmp_path, monkeypatch):
    """A long run does not grow ``status`` without bound: the oldest ended jobs are forgotten beyond
    ``MAX_JOBS`` (here 3), the queued one never; ids go on counting."""
    import zenoh
    from stagehil.measure import journal
    from stagehil.measure import service as measure_service

    monkeypatch.setattr(measure_service, "MAX_JOBS", 3)
    monkeypatch.setattr(journal, "MAX_JOBS", 3)
    data = tmp_path / "data"
    data.mkdir()
    ended = [
        {
            "job": f"frd-{n}",
            "kind": "frd",
            "name": f"f{n}",
            "state": "done",
            "path": f"f{n}.npz",
            "error": None,
        }
        for n in (1, 2, 3)
    ]
    _journal(data, ended, 4)
    with zenoh.open(bus.zenoh_config("peer")) as session:
        service = MeasureService(session, "u2", data, timeout_s=1.0)
        try:
            reply = service._submit("frd", {"name": "f4"})
            assert reply["ok"] and reply["job"] == "frd-4", reply
            ids = [j["job"] for j in service._status()["jobs"]]
            assert ids == ["frd-2", "frd-3", "frd-4"], ids
        finally:
            service.close()
    assert [j["job"] for j in JobJournal(data).jobs] == ["frd-2", "frd-3", "frd-4"]
