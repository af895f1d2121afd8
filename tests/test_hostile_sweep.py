"""The hostile-input generator (``tests/hostile.py``) against ``stagehil design``, in-process.

The fast test runs a deterministic third of the cases (a few seconds), the slow one all of them
with 300 MB bombs (~10 s); ``benchmarks/hostile_sweep.py`` runs all with the issue's 2.4 MB -> 2.4 GB
decompression bombs and prints the tally."""

from __future__ import annotations

import resource

import hostile
import pytest

ALL = hostile.build_cases(full=False)
SAMPLE = ALL[::3]


def test_the_generator_has_the_breadth_of_the_probe():
    assert len(ALL) >= 200 and len(hostile.build_cases(full=True)) == len(ALL) + 2
    categories = {c.category for c in ALL}
    assert {
        "corrupt",
        "dtype",
        "shape",
        "values",
        "magnitude",
        "bomb",
        "csv",
        "config",
        "paths",
    } <= categories
    assert len({c.name for c in ALL}) == len(ALL)  # every case is named uniquely


def test_a_case_that_misbehaves_is_reported(tmp_path):
    """The judge is not a rubber stamp: a refusal expected where the design succeeds is a problem."""
    baseline = next(c for c in ALL if c.name == "baseline: the example")
    wrong = hostile.Case("expects a refusal", "meta", baseline.setup, hostile.REFUSED)
    assert "expected [2]" in hostile.run_case(wrong, tmp_path / "a").problem
    fragment = hostile.Case("wrong fragment", "meta", ALL[0].setup, hostile.REFUSED, "no such text")
    assert "message lacks" in hostile.run_case(fragment, tmp_path / "b").problem


@pytest.mark.parametrize("case", SAMPLE, ids=lambda c: c.name[:60])
def test_sampled_hostile_case(tmp_path, case):
    outcome = hostile.run_case(case, tmp_path)
    assert outcome.problem is None, f"{case.name}: {outcome.problem}"


@pytest.mark.slow
def test_every_hostile_case_with_bounded_memory(tmp_path):
    outcomes = hostile.run_all(ALL, tmp_path)
    problems = [f"{o.case.name}: {o.problem}" for o in outcomes if o.problem]
    assert not problems, "\n".join(problems)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    assert peak_mb < 2048, f"peak RSS {peak_mb:.0f} MB"
