"""Tustin (pre-warped) discretization, deviation report, JSON/C export and the step-by-step runner,
checked against scipy.signal (bilinear, sosfreqz, freqz, lfilter) and the continuous formula."""

from __future__ import annotations

import json
import math
import pickle
import shutil
import subprocess

import numpy as np
import pytest
import scipy.signal as ss
from stagehil.axes import AXES
from stagehil.discrete import (
    FORMAT,
    DiscreteFilterBank,
    FilterRunner,
    discretize,
    max_relative_deviation,
)
from stagehil.filters import FilterBank, Resonance, axis_response

FS = 5000.0


@pytest.fixture
def bank() -> FilterBank:
    return FilterBank(
        {
            "x": (
                Resonance(8.0, 0.01, 2.0, 0.03),
                Resonance(15.0, 0.01, -1.0, 0.02),
                Resonance(120.0, 0.05, 9.0, -0.1),
            ),
            "z": (Resonance(11.5, 0.02, 0.5, 0.01),),
            "theta_y": (Resonance(1900.0, 0.1, 300.0, 0.2),),  # close to Nyquist: strong warping
            "theta_x": (),
        }
    )


def _scipy_section(r: Resonance, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference: scipy.signal.bilinear with the pre-warped rate fs' = w_r / (2 tan(w_r / (2 fs)))."""
    w = 2 * math.pi * r.f_hz
    fs_p = w / (2 * math.tan(w / (2 * fs)))
    return ss.bilinear([r.rho2, r.rho1, 0.0], [1.0, 2 * r.zeta * w, w**2], fs=fs_p)


def _hc(f, r: Resonance) -> np.ndarray:
    s = 2j * np.pi * np.asarray(f, dtype=float)
    w = 2 * np.pi * r.f_hz
    return (r.rho1 * s + r.rho2 * s**2) / (s**2 + 2 * r.zeta * w * s + w**2)


def test_sections_match_scipy_bilinear(bank):
    d = discretize(bank, FS)
    assert d.sample_rate_hz == FS and d.axes == bank.axes
    for axis, res in bank.filters.items():
        sos = d.sections[axis]
        assert sos.shape == (len(res), 6)
        for row, r in zip(sos, res, strict=True):
            b, a = _scipy_section(r, FS)
            np.testing.assert_allclose(row[:3], b, rtol=1e-11, atol=1e-14 * np.max(np.abs(b)))
            np.testing.assert_allclose(row[3:], a, rtol=1e-11, atol=1e-14)


def test_response_matches_sosfreqz_on_band(bank):
    d = discretize(bank, FS)
    f = np.linspace(0.5, 2400.0, 3001)
    got = d.response(f, AXES)
    assert got.shape == (f.size, 6) and got.dtype == np.complex128
    for j, axis in enumerate(AXES):
        want = np.ones(f.size, dtype=complex)
        for r in bank.filters.get(axis, ()):
            b, a = _scipy_section(r, FS)
            _, h = ss.sosfreqz(np.concatenate([b, a])[None, :], worN=f, fs=FS)
            want += h  # parallel form: 1 + sum of sections
        np.testing.assert_allclose(got[:, j], want, rtol=1e-9)


def test_exact_match_at_prewarp_frequency(bank):
    d = discretize(bank, FS)
    for axis, res in bank.filters.items():
        for row, r in zip(d.sections[axis], res, strict=True):
            _, hd = ss.freqz(row[:3], row[3:], worN=[r.f_hz], fs=FS)
            hc = _hc([r.f_hz], r)
            assert abs(hd[0] - hc[0]) <= 1e-9 * abs(hc[0]), (axis, r)
    # without pre-warping, plain Tustin misses w_r badly for the near-Nyquist mode
    r = bank.filters["theta_y"][0]
    w = 2 * math.pi * r.f_hz
    b, a = ss.bilinear([r.rho2, r.rho1, 0.0], [1.0, 2 * r.zeta * w, w**2], fs=FS)
    _, h_plain = ss.freqz(b, a, worN=[r.f_hz], fs=FS)
    assert abs(h_plain[0] - _hc([r.f_hz], r)[0]) > 0.1 * abs(_hc([r.f_hz], r)[0])


def test_max_relative_deviation_against_independent_computation(bank):
    d = discretize(bank, FS)
    band = (1.0, 200.0)
    got = max_relative_deviation(bank, d, band, n=4000)
    assert list(got) == list(bank.axes)
    f = np.linspace(*band, 4000)
    f = np.unique(np.concatenate([f, [8.0, 15.0, 120.0, 11.5]]))
    for axis, res in bank.filters.items():
        fc = 1 + sum((_hc(f, r) for r in res), np.zeros(f.size, dtype=complex))
        fd = np.ones(f.size, dtype=complex)
        for r in res:
            b, a = _scipy_section(r, FS)
            fd += ss.freqz(b, a, worN=f, fs=FS)[1]
        want = float(np.max(np.abs(fd - fc) / np.abs(fc)))
        assert got[axis] == pytest.approx(want, rel=1e-6, abs=1e-13)
    assert got["theta_x"] == 0.0
    # the deviation shrinks ~ (f/fs)^2 with the sample rate
    dev_hi = max_relative_deviation(bank, discretize(bank, 4 * FS), band, n=4000)
    assert dev_hi["x"] < got["x"] / 8
    assert got["x"] < 5e-3  # measured 2.7e-3 (modes up to 120 Hz at 5 kHz)


def test_discretize_refuses_nyquist(bank):
    with pytest.raises(ValueError, match=r"axis 'theta_y' resonance 0: f_hz=1900\.0 Hz is at or above"):
        discretize(bank, 3800.0)
    with pytest.raises(ValueError, match="sample_rate_hz"):
        discretize(bank, -1.0)
    with pytest.raises(ValueError, match="band_hz must satisfy"):
        max_relative_deviation(bank, discretize(bank, FS), (10.0, 3000.0))
    with pytest.raises(ValueError, match="band_hz must satisfy"):
        max_relative_deviation(bank, discretize(bank, FS), (10.0, 5.0))


def test_json_round_trip(bank):
    d = discretize(bank, FS)
    data = json.loads(json.dumps(d.to_json()))
    assert data["format"] == FORMAT == "stagehil.discrete_filterbank/1"
    assert data["sample_rate_hz"] == FS and data["form"] == "parallel"
    assert list(data["axes"]) == list(bank.axes) and data["axes"]["theta_x"] == []
    back = DiscreteFilterBank.from_json(data)
    assert back == d
    for axis in d.axes:
        np.testing.assert_array_equal(back.sections[axis], d.sections[axis])  # bit-exact
    assert not back.sections["x"].flags.writeable
    unpickled = pickle.loads(pickle.dumps(d))
    assert unpickled == d and not unpickled.sections["x"].flags.writeable
    with pytest.raises(TypeError):
        d.sections["x"] = np.zeros((0, 6))  # type: ignore[index]


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.update(format="x"), "'format' must be"),
        (lambda d: d.update(form="cascade"), "'form' must be 'parallel'"),
        (lambda d: d.update(sample_rate_hz="5k"), "'sample_rate_hz' must be a number"),
        (lambda d: d.update(sample_rate_hz=0), "sample_rate_hz must be a finite number > 0"),
        (lambda d: d["axes"].update(u=[]), "unknown axis 'u'"),
        (lambda d: d["axes"]["x"].__setitem__(1, [1, 2, 3]), r"axes\['x'\]\[1\] must be a list of 6 numbers"),
        (lambda d: d["axes"]["x"][2].__setitem__(3, 2.0), r"axis 'x' section 2: a0 \(column 3\) must be 1"),
        (lambda d: d["axes"]["z"][0].__setitem__(5, 1.0), "axis 'z' section 0: unstable denominator"),
        (lambda d: d["axes"]["z"][0].__setitem__(0, float("nan")), "axis 'z': sections contain non-finite"),
    ],
)
def test_from_json_rejects_bad_input(bank, mutate, match):
    data = json.loads(json.dumps(discretize(bank, FS).to_json()))
    mutate(data)
    with pytest.raises(ValueError, match=match):
        DiscreteFilterBank.from_json(data)


def _reference_lfilter(bank_d: DiscreteFilterBank, x: np.ndarray, axes) -> np.ndarray:
    y = x.copy()
    for axis, sos in bank_d.sections.items():
        j = axes.index(axis)
        for row in sos:
            y[:, j] += ss.lfilter(row[:3], row[3:], x[:, j])
    return y


def test_runner_process_equals_lfilter_across_batches(bank):
    d = discretize(bank, FS)
    rng = np.random.default_rng(7)
    x = rng.normal(size=(3000, 6))
    want = _reference_lfilter(d, x, AXES)
    runner = FilterRunner(d, AXES)
    cuts = np.sort(rng.choice(np.arange(1, 3000), 25, replace=False))
    parts = [runner.process(c) for c in np.split(x, cuts)] + [runner.process(np.zeros((0, 6)))]
    got = np.concatenate(parts)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))
    np.testing.assert_array_equal(got[:, AXES.index("y")], x[:, AXES.index("y")])  # pass-through
    runner.reset()
    np.testing.assert_allclose(runner.process(x), want, rtol=0, atol=1e-12 * np.max(np.abs(want)))


def test_runner_step_and_interleaving_equal_lfilter(bank):
    d = discretize(bank, FS)
    rng = np.random.default_rng(8)
    x = rng.normal(size=(1500, 6))
    want = _reference_lfilter(d, x, AXES)
    tol = 1e-10 * np.max(np.abs(want))
    runner = FilterRunner(d, AXES)
    got = np.array([runner.step(v) for v in x])
    np.testing.assert_allclose(got, want, rtol=0, atol=tol)
    runner.reset()
    mixed = np.concatenate(
        [
            runner.process(x[:400]),
            np.array([runner.step(v) for v in x[400:700]]),
            runner.process(x[700:]).reshape(-1, 6),
        ]
    )
    np.testing.assert_allclose(mixed, want, rtol=0, atol=tol)
    out = runner.step(x[0])
    assert out.shape == (6,) and out is not runner.step(x[0])


def test_runner_channel_subset_and_errors(bank):
    d = discretize(bank, FS)
    axes = ("theta_y", "z", "x", "theta_x")  # arbitrary channel order, no y/theta_z
    rng = np.random.default_rng(9)
    x = rng.normal(size=(500, 4))
    want = _reference_lfilter(d, x, list(axes))
    got = FilterRunner(d, axes).process(x)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))
    with pytest.raises(ValueError, match=r"filtered axes \['z'\] are not among the signal channels"):
        FilterRunner(d, ("x", "theta_y"))
    with pytest.raises(ValueError, match="duplicate"):
        FilterRunner(d, ("x", "x", "z", "theta_y"))
    r = FilterRunner(d, axes)
    with pytest.raises(ValueError, match=r"process: x must have shape \(n_samples, 4\)"):
        r.process(np.zeros((10, 6)))
    with pytest.raises(ValueError, match="step: expected 4 channels"):
        r.step(np.zeros(6))


def test_runner_empty_bank_is_identity():
    r = FilterRunner(DiscreteFilterBank(FS, {}), AXES)
    x = np.arange(12.0).reshape(2, 6)
    np.testing.assert_array_equal(r.process(x), x)
    np.testing.assert_array_equal(r.step(x[1]), x[1])


def test_c_header_structure(bank):
    d = discretize(bank, FS)
    h = d.c_header("stage_rf")
    assert "#ifndef STAGE_RF_H" in h and h.rstrip().endswith("#endif /* STAGE_RF_H */")
    assert "#define STAGE_RF_SAMPLE_RATE_HZ 5000.0" in h
    assert "#define STAGE_RF_N_SECTIONS 5" in h and "#define STAGE_RF_AXIS_THETA_Y 2" in h
    assert "static const double stage_rf_sos[5][5]" in h and "direct form II transposed" in h
    assert "0: x (3 section(s), rows 0..2)" in h and "3: theta_x (0 section(s), pass-through)" in h
    with pytest.raises(ValueError, match="C identifier"):
        d.c_header("9-bad name")


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_c_header_compiles_and_matches_runner(bank, tmp_path):
    d = discretize(bank, FS)
    (tmp_path / "rf.h").write_text(d.c_header("rf"))
    rng = np.random.default_rng(11)
    n = 400
    x = rng.normal(size=(n, 4))
    axes = d.axes  # channel k of the C program = header axis k
    (tmp_path / "x.txt").write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in x))
    (tmp_path / "main.c").write_text(
        '#include <stdio.h>\n#include "rf.h"\n'
        "int main(void) {\n"
        "  rf_state st[RF_N_SECTIONS] = {{0.0, 0.0}};\n"
        "  double v;\n"
        '  FILE *f = fopen("x.txt", "r");\n'
        f"  for (int n = 0; n < {n}; ++n) {{\n"
        "    for (int k = 0; k < RF_N_AXES; ++k) {\n"
        '      if (fscanf(f, "%lf", &v) != 1) return 2;\n'
        '      printf("%.17g ", rf_axis_step(k, st, v));\n'
        "    }\n"
        '    printf("\\n");\n'
        "  }\n"
        "  fclose(f);\n  return 0;\n}\n"
    )
    cc = shutil.which("cc") or shutil.which("gcc")
    flags = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2"]
    subprocess.run(
        [cc, *flags, "main.c", "-o", "main"], cwd=tmp_path, check=True, capture_output=True, timeout=60
    )
    out = subprocess.run(["./main"], cwd=tmp_path, check=True, capture_output=True, text=True, timeout=60)
    got = np.array([[float(t) for t in line.split()] for line in out.stdout.strip().splitlines()])
    want = FilterRunner(d, axes).process(x)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))


def test_discrete_continuous_agree_at_low_frequency(bank):
    # sanity of the whole chain against the continuous bank: tiny deviation far below Nyquist
    d = discretize(bank, 50_000.0)
    f = np.linspace(1, 50, 500)
    np.testing.assert_allclose(d.response(f, ("z",))[:, 0], axis_response(f, bank.filters["z"]), rtol=1e-4)
