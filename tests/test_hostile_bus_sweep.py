"""The hostile-command generator (``tests/hostile_bus.py``) against one in-process stage (real FMU)
and measurement service over loopback Zenoh: every case, one rig for all (~10 s);
``benchmarks/hostile_bus_sweep.py`` runs the same and prints the tally."""

from __future__ import annotations

import hostile_bus
import pytest

pytestmark = pytest.mark.slow  # a real FMU and three Zenoh sessions

ALL = hostile_bus.build_cases()


def test_the_generator_has_the_breadth_of_the_probe():
    assert len(ALL) >= 120
    assert len({c.name for c in ALL}) == len(ALL)  # every case is named uniquely
    targets = {c.target for c in ALL}
    assert targets == {f"stage/{k}" for k in hostile_bus.STAGE_COMMANDS} | {
        f"measure/{k}" for k in hostile_bus.MEASURE_COMMANDS
    }
    categories = {c.category for c in ALL}
    assert {"payload", "keys", "types", "names", "spec", "flood", "cancel", "filter", "forged"} <= categories
    assert {c.expect for c in ALL} == {hostile_bus.REFUSED, hostile_bus.ACCEPTED}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with hostile_bus.Rig(tmp_path_factory.mktemp("hostile-bus")) as rig:
        yield rig


def test_a_case_that_misbehaves_is_reported(rig):
    """The judge is not a rubber stamp: a refusal expected where the stage accepts, an acceptance
    expected where it refuses, a fragment the error lacks, and a file written beside the data
    directory are all problems."""
    ok = hostile_bus.Case("cancel nothing", "meta", "stage/cancel", hostile_bus.obj({"all": True}))
    assert "silently accepted" in hostile_bus.run_case(ok, rig).problem
    bad = hostile_bus.Case("not JSON", "meta", "stage/scan", hostile_bus.raw(b"x"), hostile_bus.ACCEPTED)
    assert "refused, expected accepted" in hostile_bus.run_case(bad, rig).problem
    fragment = hostile_bus.Case("fragment", "meta", "stage/scan", hostile_bus.raw(b"x"), fragment="no such")
    assert "the error lacks 'no such'" in hostile_bus.run_case(fragment, rig).problem

    def escape(r: hostile_bus.Rig) -> bytes:
        (r.root / "escaped.npz").write_bytes(b"x")  # as if the service had written beside its data
        return b"x"

    written = hostile_bus.Case("escape", "meta", "stage/scan", escape, fragment="not valid JSON")
    try:
        assert (
            "written outside the data directory: ['escaped.npz']"
            in hostile_bus.run_case(written, rig).problem
        )
    finally:
        (rig.root / "escaped.npz").unlink()


@pytest.mark.parametrize("case", ALL, ids=lambda c: c.name[:70])
def test_hostile_command(rig, case):
    outcome = hostile_bus.run_case(case, rig)
    assert outcome.problem is None, f"{case.name}: {outcome.problem}"
    assert outcome.peak_mb < 2048, f"peak RSS {outcome.peak_mb:.0f} MB"


def test_a_burst_of_requests_cannot_overfill_the_queues(rig):
    """Twelve excitations sent at once behind a running one: exactly ``max_queued`` are queued, the
    rest refused naming the limit; then twelve measurement jobs at once: at most ``max_queued``
    wait (one more may already run)."""
    hostile_bus.busy(500.0)(rig)
    try:
        replies = hostile_bus.burst(rig, "stage/excite", [{"spec": hostile_bus.spec(1.0)}] * 12)
        assert all(r is not None for r in replies)
        accepted = [r for r in replies if r["ok"]]
        assert len(accepted) == hostile_bus.MAX_QUEUED, replies
        assert all(f"max_queued = {hostile_bus.MAX_QUEUED}" in r["error"] for r in replies if not r["ok"])
        assert rig.ask("stage/status")["queued"] == hostile_bus.MAX_QUEUED
    finally:
        assert rig.settle() is None
    hostile_bus.busy(500.0)(rig)
    try:
        replies = hostile_bus.burst(rig, "measure/frd", [{}] * 12)
        accepted = [r for r in replies if r is not None and r["ok"]]
        assert hostile_bus.MEASURE_MAX_QUEUED <= len(accepted) <= hostile_bus.MEASURE_MAX_QUEUED + 1, replies
        assert all("max_queued" in r["error"] for r in replies if r is not None and not r["ok"])
        jobs = rig.ask("measure/status")["jobs"]
        assert sum(j["state"] == "queued" for j in jobs) <= hostile_bus.MEASURE_MAX_QUEUED
    finally:
        assert rig.settle() is None
