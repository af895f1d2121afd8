"""`stagehil design` starts without the heavy libraries it does not need (no wall-clock assertion).

A design process spends its start-up importing; scipy.signal alone is ~0.3 s, cvxpy ~0.5 s. Those
are imported inside the functions that need them (time-domain prediction, .mat files, the report,
``solver = "cvxpy:..."``, the Clarabel path for cones), so a plain design never loads them. These
tests check the loaded modules in a fresh interpreter; ``benchmarks/bench_design.py`` prints the
resulting process time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

HEAVY = (
    "cvxpy",
    "scipy",
    "matplotlib",
    "rerun",
    "fastapi",
    "uvicorn",
    "zenoh",
    "fmpy",
    "control",
    "clarabel",
)

_REPORT = f"""
import json, sys
heavy = {HEAVY!r}
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in heavy)))
"""


def _heavy_modules(code: str) -> list[str]:
    done = subprocess.run(
        [sys.executable, "-c", code + _REPORT],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ},
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_design_command_import_path_loads_no_heavy_library():
    """The console script's parser and the design CLI module import none of HEAVY."""
    code = "import stagehil.cli, stagehil.design.cli\nstagehil.cli.build_parser()\n"
    assert _heavy_modules(code) == []


@pytest.mark.slow
def test_a_plain_design_run_loads_no_heavy_library(tmp_path):
    """A whole `stagehil design` of the README example (no scan record, no cones, working-set
    solver) loads none of HEAVY; the same process with ``--report`` would (matplotlib, rerun)."""
    from stagehil.examples import write_example

    paths = write_example(tmp_path / "ex")
    argv = ["design", "--frd", str(paths["frd"]), "--spectra", str(paths["spectra"])]
    argv += ["--config", str(paths["config"]), "--out", str(tmp_path / "result.json")]
    code = f"import sys\nfrom stagehil.cli import main\nassert main({argv!r}) == 0\n"
    assert _heavy_modules(code) == []
    assert json.loads((tmp_path / "result.json").read_text())["status"] == "converged"
