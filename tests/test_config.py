"""design.toml validation: every bad value is a ConfigError naming the file and the key."""

from __future__ import annotations

import math

import pytest
from stagehil.design.config import AxisConfig, ConfigError, DesignConfig, config_from_dict, load_config

AXIS = {"x": {"resonances_hz": [3.0]}}


def _load(tmp_path, text: str) -> DesignConfig:
    path = tmp_path / "design.toml"
    path.write_text(text)
    return load_config(path)


# --- file level -------------------------------------------------------------------------------------


def test_design_must_be_a_table(tmp_path):
    with pytest.raises(
        ConfigError, match=r"design\.toml: \[design\] must be a table of settings, got design = 3"
    ):
        _load(tmp_path, "design = 3\n[axes.x]\nresonances_hz = [3.0]\n")


def test_axis_must_be_a_table(tmp_path):
    with pytest.raises(ConfigError, match=r"design\.toml: \[axes\.x\] must be a table .*, got 3"):
        _load(tmp_path, "[axes]\nx = 3\n")


def test_axes_must_be_tables(tmp_path):
    with pytest.raises(
        ConfigError, match=r"design\.toml: \[axes\] must be tables \[axes\.<name>\], got axes = 3"
    ):
        _load(tmp_path, "axes = 3\n")


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match=r"design\.toml: not valid TOML"):
        _load(tmp_path, "[design\n")
    with pytest.raises(ConfigError, match=r"none\.toml: no such file"):
        load_config(tmp_path / "none.toml")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match=r"bin\.toml: not a UTF-8 text file"):
        load_config(tmp_path / "bin.toml")


def test_axis_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match=r"design\.toml: \[axes\.x\]: unknown key 'zetta'"):
        _load(tmp_path, "[axes.x]\nresonances_hz = [3.0]\nzetta = 0.1\n")
    with pytest.raises(ConfigError, match=r"design\.toml: \[axes\.x\]: missing 'resonances_hz'"):
        _load(tmp_path, "[axes.x]\nzeta = 0.1\n")
    with pytest.raises(ConfigError, match=r"design\.toml: \[axes\.q\]: unknown axis"):
        _load(tmp_path, "[axes.q]\nresonances_hz = [3.0]\n")


def test_top_level_must_be_a_table():
    with pytest.raises(ConfigError, match=r"cfg\.json: expected a table"):
        config_from_dict([1, 2], "cfg.json")  # type: ignore[arg-type]


# --- [design] keys ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "pattern"),
    [
        ("max_iterations = 2.5", r"design\.max_iterations must be >= 1 \(an integer\), got 2\.5"),
        ("max_iterations = 0", r"design\.max_iterations must be >= 1 \(an integer\), got 0"),
        ("max_iterations = true", r"design\.max_iterations must be >= 1 \(an integer\), got true"),
        ('band_hz = ["a", 2]', r"design\.band_hz\[0\] must be > 0 \(a finite number\), got 'a'"),
        ("band_hz = [1, inf]", r"design\.band_hz\[1\] must be > 0 \(a finite number\), got inf"),
        (
            "band_hz = [5.0, 2.0]",
            r"design\.band_hz must be \[low, high\] with 0 < low < high, got \[5\.0, 2\.0\]",
        ),
        ("band_hz = [1.0]", r"design\.band_hz must be \[low, high\] in Hz, got \[1\.0\]"),
        ('band_hz = "1-20"', r"design\.band_hz must be \[low, high\] in Hz, got '1-20'"),
        ('tolerance = "1.01"', r"design\.tolerance must be > 1 \(a finite number\), got '1\.01'"),
        ("tolerance = 1.0", r"design\.tolerance must be > 1 \(a finite number\), got 1\.0"),
        ("tolerance = nan", r"design\.tolerance must be > 1 \(a finite number\), got nan"),
        ("zeta = nan", r"design\.zeta must be in \(0, 1\) \(a finite number\), got nan"),
        ("zeta = 1", r"design\.zeta must be in \(0, 1\) \(a finite number\), got 1"),
        ("K = inf", r"design\.K must be >= 1 \(a finite number\), got inf"),
        ("K = 0.5", r"design\.K must be >= 1 \(a finite number\), got 0\.5"),
        ("K = true", r"design\.K must be >= 1 \(a finite number\), got true"),
        ("v_s = inf", r"design\.v_s must be > 0 \(a finite number\), got inf"),
        ('v_s = "0.9"', r"design\.v_s must be > 0 \(a finite number\), got '0\.9'"),
        ("v_u = -1.0", r"design\.v_u must be > 0 \(a finite number\), got -1\.0"),
        ("objective = 3", r"design\.objective must be one of \('frobenius', 'row-l1'\), got 3"),
        ('scaling = "max"', r"design\.scaling must be one of \('rms', 'mean'\), got 'max'"),
        ("tol = 1.01", r"unknown key design\.tol"),
    ],
)
def test_bad_design_values(tmp_path, line, pattern):
    with pytest.raises(ConfigError, match=r"design\.toml: " + pattern):
        _load(tmp_path, f"[design]\n{line}\n[axes.x]\nresonances_hz = [3.0]\n")


# --- [axes.<name>] keys -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("lines", "pattern"),
    [
        (
            'resonances_hz = [3.0]\nzeta = "a"',
            r"axes\.x\.zeta must be in \(0, 1\) \(a finite number\), got 'a'",
        ),
        (
            "resonances_hz = [3.0]\nzeta = nan",
            r"axes\.x\.zeta must be in \(0, 1\) \(a finite number\), got nan",
        ),
        ("resonances_hz = [3.0]\nzeta = 0", r"axes\.x\.zeta must be in \(0, 1\) \(a finite number\), got 0"),
        (
            'resonances_hz = "auto"\nn_resonances = 2\nmin_separation_hz = "a"',
            r"axes\.x\.min_separation_hz must be >= 0 \(a finite number\), got 'a'",
        ),
        (
            'resonances_hz = "auto"\nn_resonances = 2\nmin_separation_hz = -1',
            r"axes\.x\.min_separation_hz must be >= 0 \(a finite number\), got -1",
        ),
        (
            'resonances_hz = "auto"\nn_resonances = true',
            r'axes\.x\.n_resonances must be an integer >= 1 for resonances_hz = "auto", got true',
        ),
        (
            'resonances_hz = "auto"\nn_resonances = 2.0',
            r'axes\.x\.n_resonances must be an integer >= 1 for resonances_hz = "auto", got 2\.0',
        ),
        (
            'resonances_hz = "auto"\nn_resonances = 0',
            r'axes\.x\.n_resonances must be an integer >= 1 for resonances_hz = "auto", got 0',
        ),
        (
            'resonances_hz = "auto"',
            r'\[axes\.x\]: resonances_hz = "auto" needs n_resonances >= 1 \(missing\)',
        ),
        (
            'resonances_hz = "Auto"',
            r'axes\.x\.resonances_hz must be a non-empty list of Hz or "auto", got \'Auto\'',
        ),
        ("resonances_hz = []", r'axes\.x\.resonances_hz must be a non-empty list of Hz or "auto", got \[\]'),
        (
            'resonances_hz = [3.0, "a"]',
            r"axes\.x\.resonances_hz\[1\] must be a positive frequency \(Hz\), got 'a'",
        ),
        (
            "resonances_hz = [3.0, true]",
            r"axes\.x\.resonances_hz\[1\] must be a positive frequency \(Hz\), got true",
        ),
        (
            "resonances_hz = [3.0, inf]",
            r"axes\.x\.resonances_hz\[1\] must be a positive frequency \(Hz\), got inf",
        ),
        (
            "resonances_hz = [3.0, 5.0, 3]",
            r"axes\.x\.resonances_hz has duplicate frequency 3\.0 Hz at index 2 \(first at 0\)",
        ),
        (
            "resonances_hz = [3.0, 5.0]\nn_resonances = 3",
            r"axes\.x\.n_resonances = 3 disagrees with the 2 frequencies in resonances_hz",
        ),
        (
            "resonances_hz = [3.0, 5.0]\nn_resonances = 2.5",
            r"axes\.x\.n_resonances must be >= 1 \(an integer\), got 2\.5",
        ),
    ],
)
def test_bad_axis_values(tmp_path, lines, pattern):
    with pytest.raises(ConfigError, match=r"design\.toml: " + pattern):
        _load(tmp_path, f"[axes.x]\n{lines}\n")


# --- good input is normalized; direct construction is checked the same way -------------------------


def test_valid_config_is_normalized(tmp_path):
    cfg = _load(
        tmp_path,
        "[design]\nband_hz = [1, 20]\ntolerance = 2\nmax_iterations = 5\nK = 3\nv_u = 3\n"
        "[axes.x]\nresonances_hz = [4, 3.5]\nn_resonances = 2\nzeta = 0.02\n"
        '[axes.z]\nresonances_hz = "auto"\nn_resonances = 2\nmin_separation_hz = 0\n',
    )
    assert cfg.band_hz == (1.0, 20.0) and isinstance(cfg.band_hz[0], float)
    assert cfg.tolerance == 2.0 and isinstance(cfg.tolerance, float)
    assert cfg.max_iterations == 5 and cfg.K == 3.0 and cfg.v_u == 3.0
    assert cfg.axes["x"] == AxisConfig((4.0, 3.5), 2, 0.5, 0.02)
    assert cfg.axes["z"] == AxisConfig(None, 2, 0.0, None)
    assert cfg.zeta_of("x") == 0.02 and cfg.zeta_of("z") == cfg.zeta


def test_defaults_are_valid():
    cfg = DesignConfig(axes={"x": AxisConfig((3.0,))})
    assert cfg.tolerance == 1.001 and cfg.max_iterations == 100 and math.isclose(cfg.v_s, 1 / 1.1)
    assert DesignConfig(axes={"x": AxisConfig(None, 3, 0.5)}).axes["x"].n_resonances == 3


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"tolerance": 1.0}, r"design\.tolerance must be > 1"),
        ({"max_iterations": 2.5}, r"design\.max_iterations must be >= 1 \(an integer\)"),
        ({"K": math.inf}, r"design\.K must be >= 1 \(a finite number\), got inf"),
        ({"band_hz": (1.0, "a")}, r"design\.band_hz\[1\] must be > 0"),
        ({"axes": {"x": AxisConfig((3.0,), zeta=math.nan)}}, r"axes\.x\.zeta must be in \(0, 1\)"),
        ({"axes": {"x": AxisConfig(None)}}, r"axes\.x\.n_resonances must be an integer >= 1"),
        ({"axes": {"x": AxisConfig(None, 2, -1.0)}}, r"axes\.x\.min_separation_hz must be >= 0"),
        ({"axes": {"x": (3.0,)}}, r"\[axes\.x\] must be an AxisConfig"),
        ({"axes": {}}, r"no \[axes\.<name>\] section"),
    ],
)
def test_direct_construction_is_validated(kwargs, pattern):
    kwargs = {"axes": {"x": AxisConfig((3.0,))}, **kwargs}
    with pytest.raises(ConfigError, match=pattern):
        DesignConfig(**kwargs)


def test_errors_are_value_errors():
    assert issubclass(ConfigError, ValueError)
    with pytest.raises(ValueError, match=r"<config>: design\.zeta"):
        config_from_dict({"design": {"zeta": "a"}, "axes": AXIS})
