"""Building the stage FMU: generation from stage.toml, gcc, zip, hash-keyed cache, CLI."""

from __future__ import annotations

import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from stagehil.cli import main as cli_main
from stagehil.stage.fmu_build import (
    build_fmu,
    build_hash,
    cache_root,
    fmi2_platform,
    fmu_variables,
    generate_header,
)
from stagehil.stage.model import default_params_path, load_stage_params

try:
    from tests.fmu_fixtures import stage_fmu
except ImportError:  # tests/ is not a package: pytest puts tests/ itself on sys.path
    from fmu_fixtures import stage_fmu

__all__ = ["stage_fmu"]  # the fixture


def _cache_of(fmu: Path) -> Path:
    return fmu.parent.parent.parent  # <cache>/fmu/<hash>/stage.fmu


def test_fmu_contents_and_flags(stage_fmu):
    with zipfile.ZipFile(stage_fmu) as zf:
        names = set(zf.namelist())
    assert {"modelDescription.xml", f"binaries/{fmi2_platform()}/stage.so"} <= names
    log = (stage_fmu.parent / "build.log").read_text().split("\n")[0]
    for flag in ("-O2", "-fPIC", "-shared", "-fvisibility=hidden"):
        assert flag in log.split()
    assert "-march=native" not in log


def test_cache_hit_returns_same_file_without_rebuilding(stage_fmu):
    digest = build_hash(default_params_path())
    assert stage_fmu.parent.name == digest
    mtime = stage_fmu.stat().st_mtime_ns
    again = build_fmu(cache_dir=_cache_of(stage_fmu))
    assert again == stage_fmu and again.stat().st_mtime_ns == mtime


def test_cache_root_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("STAGEHIL_CACHE", str(tmp_path / "a"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "a"
    monkeypatch.delenv("STAGEHIL_CACHE")
    assert cache_root() == tmp_path / "xdg" / "stagehil"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "stagehil"


def test_cli_build_with_out(stage_fmu, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("STAGEHIL_CACHE", str(_cache_of(stage_fmu)))
    out = tmp_path / "copy" / "plant.fmu"
    assert cli_main(["fmu", "build", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert out.read_bytes() == stage_fmu.read_bytes()
    assert cli_main(["fmu", "build", "--out", str(tmp_path / "dir")]) == 0  # not *.fmu: a directory
    assert (tmp_path / "dir" / "stage.fmu").read_bytes() == stage_fmu.read_bytes()


def test_changed_parameters_change_hash_and_start_values(stage_fmu, tmp_path):
    text = default_params_path().read_text().replace("mass = 420.0", "mass = 515.5", 1)
    toml = tmp_path / "stage.toml"
    toml.write_text(text)
    assert build_hash(toml) != build_hash(default_params_path())
    fmu = build_fmu(params=toml, cache_dir=tmp_path / "cache")
    md = read_model_description(str(fmu))
    start = {v.name: v.start for v in md.modelVariables}
    assert float(start["mass"]) == 515.5
    assert md.guid != read_model_description(str(stage_fmu)).guid


def test_bad_parameter_file_rejected_before_compiling(tmp_path):
    text = default_params_path().read_text().replace("damping = 0.015", "damping = 0.0", 1)
    toml = tmp_path / "stage.toml"
    toml.write_text(text)
    with pytest.raises(ValueError, match=r"modes\[1\]\.damping"):
        build_fmu(params=toml, cache_dir=tmp_path / "cache")
    assert not (tmp_path / "cache").exists()


def test_generated_header_defaults_round_trip():
    params = load_stage_params()
    header = generate_header(params, "{guid}")
    values = re.findall(r"^    (\S+),  /\* (\d+): (\S+) \*/$", header, flags=re.M)
    variables = fmu_variables(params)
    assert len(values) == len(variables)
    for (literal, _vr, name), var in zip(values, variables, strict=True):
        assert name == var.name
        assert float(literal) == var.start  # repr(): exact decimal round trip
    assert f"#define N_MODES {len(params.modes)}" in header
    names = [v.name for v in variables]
    assert len(set(names)) == len(names)
    assert "allocation[1,6]" in names and "mode_input[4,6]" in names


def test_only_fmi2_functions_are_exported(stage_fmu, tmp_path):
    if shutil.which("nm") is None:
        pytest.skip("nm not available")
    with zipfile.ZipFile(stage_fmu) as zf:
        lib = Path(zf.extract(f"binaries/{fmi2_platform()}/stage.so", tmp_path))
    res = subprocess.run(["nm", "-D", "--defined-only", str(lib)], capture_output=True, text=True, check=True)
    exported = {line.split()[-1] for line in res.stdout.splitlines() if " T " in line}
    header = (
        Path(__file__).resolve().parents[1] / "stage_fmu" / "vendor" / "fmi2" / "fmi2Functions.h"
    ).read_text()
    expected = set(re.findall(r"FMI2_Export\s+fmi2\w+TYPE\s+(fmi2\w+);", header))
    assert exported == expected


def test_model_description_metadata_and_units(stage_fmu):
    """Author, licence, generation time and a unit on every parameter that has a dimension."""
    import xml.etree.ElementTree as ET

    with zipfile.ZipFile(stage_fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
        names = set(zf.namelist())
    assert root.get("author") == "stagehil" and "BSD" in root.get("license")
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", root.get("generationDateAndTime"))
    files = [f.get("name") for f in root.find("CoSimulation").find("SourceFiles")]
    assert files == ["stage.c"] and "sources/stage.c" in names and "sources/fmi2Functions.h" in names
    assert "documentation/licenses/fmi2-LICENSE.txt" in names
    units = {sv.get("name"): sv[0].get("unit") for sv in root.find("ModelVariables")}
    forces = ("N", "N", "N.m", "N", "N.m", "N.m")
    for k in range(1, 5):  # the floor-vibration amplitudes: a force unit per column (axis)
        assert [units[f"floor_amplitude[{k},{j}]"] for j in range(1, 7)] == list(forces)
    assert units["allocation[3,1]"] == "m" and units["allocation[1,3]"] == "1/m"
    assert units["allocation[1,1]"] is None  # N per N: dimensionless
    assert units["sensor[1,3]"] == "m/rad" and units["sensor[3,1]"] == "rad/m"
    declared = {u.get("name") for u in root.find("UnitDefinitions")}
    assert {u for u in units.values() if u} <= declared


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cmake") is None, reason="fmpy builds source FMUs with cmake")
def test_fmpy_compiles_the_source_fmu_and_it_matches_the_binary(stage_fmu, tmp_path):
    """The FMU is a valid source FMU: fmpy rebuilds its binary from sources/ alone, and the rebuilt
    binary gives the same outputs as the shipped one (to rounding: other compiler flags)."""
    from fmpy import extract, simulate_fmu
    from fmpy.build import build_platform_binary

    shipped = extract(str(stage_fmu), str(tmp_path / "shipped"))
    rebuilt = extract(str(stage_fmu), str(tmp_path / "rebuilt"))
    shutil.rmtree(Path(rebuilt) / "binaries")
    (tmp_path / "build").mkdir()
    build_platform_binary(rebuilt, build_dir=tmp_path / "build")
    assert (Path(rebuilt) / "binaries" / fmi2_platform() / "stage.so").is_file()
    runs = [
        simulate_fmu(
            d, stop_time=0.2, output_interval=1e-3, output=["y[3]", "d[4]"], start_values={"seed": 3}
        )
        for d in (shipped, rebuilt)
    ]
    for name in ("y[3]", "d[4]"):
        a, b = runs[0][name], runs[1][name]
        assert np.max(np.abs(a)) > 0
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9 * np.max(np.abs(a)))


def _fmu_build_cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    import os
    import sys

    return subprocess.run(
        [sys.executable, "-m", "stagehil.cli", "fmu", "build", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
    )


def test_fmu_build_bad_params_is_exit_2_naming_the_parameter(tmp_path):
    bad = tmp_path / "stage.toml"
    bad.write_text(default_params_path().read_text().replace("mass = 420.0", "mass = -1.0", 1))
    res = _fmu_build_cli("--params", str(bad), env={"STAGEHIL_CACHE": str(tmp_path / "c")})
    assert res.returncode == 2, res.stderr
    assert "stagehil fmu build: error:" in res.stderr and "rigid.mass" in res.stderr
    assert str(bad) in res.stderr
    assert "Traceback" not in res.stderr
    res = _fmu_build_cli("--params", str(tmp_path / "missing.toml"))
    assert res.returncode == 2 and "missing.toml" in res.stderr and "Traceback" not in res.stderr
    bad.write_text("[rigid\\nmass = 1")
    res = _fmu_build_cli("--params", str(bad))
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr


def test_fmu_build_without_gcc_is_exit_2(tmp_path):
    """A PATH without gcc: the message says gcc is needed."""
    import sys

    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "python").symlink_to(sys.executable)
    res = _fmu_build_cli(env={"PATH": str(bindir), "STAGEHIL_CACHE": str(tmp_path / "c")})
    assert res.returncode == 2, res.stderr
    assert "gcc is needed to build the stage FMU" in res.stderr and "Traceback" not in res.stderr
