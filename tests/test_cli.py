"""`stagehil example` + `stagehil design` as a user runs them (real subprocesses)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # every test runs the CLI as a subprocess

def _run(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stagehil.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ},
    )


def test_readme_example_end_to_end(tmp_path):
    out = _run("example", "--out", str(tmp_path / "ex"), cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    ex = tmp_path / "ex"
    res = _run(
        "design",
        "--frd",
        str(ex / "frd.npz"),
        "--spectra",
        str(ex / "spectra.npz"),
        "--config",
        str(ex / "design.toml"),
        "--out",
        str(tmp_path / "result.json"),
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    progress = [ln for ln in lines if ln.strip().startswith("iteration")]
    assert len(progress) >= 2 and "gamma =" in progress[0] and "ms" in progress[0]
    header = next(i for i, ln in enumerate(lines) if "e_x" in ln and "e_theta_y" in ln)
    assert [lines[header + k].split()[0] for k in (2, 3, 4)] == ["without", "initial", "optimized"]
    assert lines[header + 2].endswith("100.0%")
    data = json.loads((tmp_path / "result.json").read_text())
    assert data["status"] == "converged"
    pct = float(lines[header + 4].split()[-1].rstrip("%"))
    expected = 100 * np.sqrt(
        data["metrics"]["optimized"]["fro_integral"] / data["metrics"]["without"]["fro_integral"]
    )
    assert abs(pct - expected) < 0.051
    assert "stability (optimized): stable" in res.stdout
    no_sidecar = {"stage": None, "kind": None, "created": None, "sha256": None}  # no sidecars
    assert data["provenance"] == {
        "frd": [{"file": "frd.npz", **no_sidecar}],
        "spectra": {"file": "spectra.npz", **no_sidecar},
        "stages": [],
    }


def test_design_on_bad_input_says_what_is_wrong(tmp_path):
    _run("example", "--out", str(tmp_path), cwd=tmp_path)
    (tmp_path / "bad.toml").write_text('[design]\nobjective = "h2"\n[axes.x]\nresonances_hz = [4.8]\n')
    res = _run(
        "design",
        "--frd",
        str(tmp_path / "frd.npz"),
        "--spectra",
        str(tmp_path / "spectra.npz"),
        "--config",
        str(tmp_path / "bad.toml"),
        "--out",
        str(tmp_path / "r.json"),
        cwd=tmp_path,
    )
    assert res.returncode == 2
    assert "design.objective must be one of" in res.stderr and "bad.toml" in res.stderr
    assert not (tmp_path / "r.json").exists()
    res = _run(
        "design",
        "--frd",
        str(tmp_path / "missing.npz"),
        "--spectra",
        str(tmp_path / "spectra.npz"),
        "--config",
        str(tmp_path / "design.toml"),
        "--out",
        str(tmp_path / "r.json"),
        cwd=tmp_path,
    )
    assert res.returncode == 2 and "missing.npz: no such file" in res.stderr


def test_infeasible_design_exits_nonzero_but_writes_the_result(tmp_path):
    _run("example", "--out", str(tmp_path), cwd=tmp_path)
    cfg = (tmp_path / "design.toml").read_text().replace("v_s = 0.9090909090909091", "v_s = 1.2")
    (tmp_path / "infeasible.toml").write_text(cfg)
    res = _run(
        "design",
        "--frd",
        str(tmp_path / "frd.npz"),
        "--spectra",
        str(tmp_path / "spectra.npz"),
        "--config",
        str(tmp_path / "infeasible.toml"),
        "--out",
        str(tmp_path / "r.json"),
        cwd=tmp_path,
    )
    assert res.returncode == 1
    assert "axis x" in res.stderr and "iteration 1" in res.stderr
    assert json.loads((tmp_path / "r.json").read_text())["status"] == "failed"


def test_filters_export(tmp_path):
    """The designed bank exported for a DSP: JSON coefficients reload to the same discrete response."""
    from stagehil.discrete import DiscreteFilterBank
    from stagehil.filters import FilterBank

    _run("example", "--out", str(tmp_path), cwd=tmp_path)
    _run(
        "design",
        "--frd",
        str(tmp_path / "frd.npz"),
        "--spectra",
        str(tmp_path / "spectra.npz"),
        "--config",
        str(tmp_path / "design.toml"),
        "--out",
        str(tmp_path / "r.json"),
        "--quiet",
        cwd=tmp_path,
    )
    res = _run(
        "filters",
        "export",
        "--design",
        str(tmp_path / "r.json"),
        "--rate",
        "10000",
        "--json",
        str(tmp_path / "d.json"),
        "--header",
        str(tmp_path / "d.h"),
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert "x: 3 sections, max |F_d - F_c| / |F_c| on 1.0-20.0 Hz" in res.stdout
    dbank = DiscreteFilterBank.from_json(json.loads((tmp_path / "d.json").read_text()))
    bank = FilterBank.from_json(json.loads((tmp_path / "r.json").read_text())["filters"]["optimized"])
    f = np.linspace(1, 20, 50)
    np.testing.assert_allclose(dbank.response(f, bank.axes), bank.response(f, bank.axes), rtol=1e-4)
    assert "#define STAGEHIL_FILTERS_SAMPLE_RATE_HZ 10000.0" in (tmp_path / "d.h").read_text()
    bad = _run("filters", "export", "--design", str(tmp_path / "nope.json"), "--rate", "1e4", cwd=tmp_path)
    assert bad.returncode == 2 and "nope.json" in bad.stderr


def test_design_refuses_an_unwritable_output_before_computing(tmp_path):
    _run("example", "--out", str(tmp_path), cwd=tmp_path)
    res = _run(
        "design",
        "--frd",
        str(tmp_path / "frd.npz"),
        "--spectra",
        str(tmp_path / "spectra.npz"),
        "--config",
        str(tmp_path / "design.toml"),
        "--out",
        str(tmp_path / "nodir" / "r.json"),
        cwd=tmp_path,
    )
    assert res.returncode == 2 and "does not exist" in res.stderr and "iteration" not in res.stdout


def test_filters_export_refuses_bad_requests(tmp_path):
    _run("example", "--out", str(tmp_path), cwd=tmp_path)
    _run(
        "design",
        "--frd",
        str(tmp_path / "frd.npz"),
        "--spectra",
        str(tmp_path / "spectra.npz"),
        "--config",
        str(tmp_path / "design.toml"),
        "--out",
        str(tmp_path / "r.json"),
        "--quiet",
        cwd=tmp_path,
    )
    res = _run("filters", "export", "--design", str(tmp_path / "r.json"), "--rate", "30", cwd=tmp_path)
    assert res.returncode == 2 and "rate / 2 = 15.0 Hz" in res.stderr
    data = json.loads((tmp_path / "r.json").read_text())
    data["stability"]["optimized"]["verdict"] = "inconclusive"
    (tmp_path / "u.json").write_text(json.dumps(data))
    res = _run("filters", "export", "--design", str(tmp_path / "u.json"), "--rate", "1e4", cwd=tmp_path)
    assert res.returncode == 2 and "certified 'inconclusive', not 'stable'" in res.stderr
    (tmp_path / "bad.json").write_text("{")
    res = _run("filters", "export", "--design", str(tmp_path / "bad.json"), "--rate", "1e4", cwd=tmp_path)
    assert res.returncode == 2 and "not JSON" in res.stderr
