"""Multisine excitation design (stagehil.measure.excitation)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from stagehil.axes import AXES
from stagehil.formats import MULTISINE as MULTISINE_FORMAT
from stagehil.measure.excitation import (
    amplitude_profile,
    default_frd_experiments,
    line_grid,
    low_crest_phases,
    orthogonal_experiments,
    orthogonal_matrix,
    random_phase_multisine,
    random_phases,
    schroeder_multisine,
    schroeder_phases,
)
from stagehil.multisine import MultisineSpec, Timing, crest_factor


def _spec(**kw) -> MultisineSpec:
    args = dict(
        timing=Timing(1000.0, 200, 3, 1),
        lines=np.array([1, 3, 10, 57]),
        amplitudes=np.array([[1.0, 0.5, 0.25, 2.0], [0.0, 1.0, 1.0, 1.0]]),
        phases=np.array([[0.1, 1.0, 2.0, 3.0], [0.0, -1.0, 4.0, 6.0]]),
        inputs=("x", "theta_y"),
    )
    args.update(kw)
    return MultisineSpec(**args)


def test_signal_is_the_cosine_sum_and_periodic():
    s = _spec()
    x = s.signal()
    assert x.shape == (s.n_samples, 2) == ((1 + 3) * 200, 2)
    n = np.arange(s.n_samples)
    direct = np.stack(
        [
            sum(
                a * np.cos(2 * np.pi * k * n / 200 + p)
                for a, k, p in zip(s.amplitudes[i], s.lines, s.phases[i], strict=True)
            )
            for i in range(2)
        ],
        axis=1,
    )
    np.testing.assert_allclose(x, direct, rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.freq_hz, [5.0, 15.0, 50.0, 285.0])
    assert s.f0_hz == 5.0 and s.duration_s == pytest.approx(0.8)
    np.testing.assert_allclose(s.rms(), np.sqrt(np.mean(x**2, axis=0)), rtol=1e-12)
    np.testing.assert_allclose(s.phasors, s.amplitudes * np.exp(1j * s.phases))


def test_crest_factor():
    t = np.arange(1000) / 1000
    x = np.stack(
        [np.sin(2 * np.pi * 5 * t), np.sign(np.sin(2 * np.pi * 5 * t + 0.1)), np.zeros(1000)], axis=1
    )
    cf = crest_factor(x)
    assert cf[0] == pytest.approx(math.sqrt(2), rel=1e-6)
    assert cf[1] == pytest.approx(1.0)
    assert np.isnan(cf[2])
    s = _spec()
    np.testing.assert_allclose(s.crest_factor(), crest_factor(s.signal()))


def test_json_roundtrip_is_exact():
    s = default_frd_experiments(inputs=("x", "theta_y"), log_lines=30, phase_method="schroeder")[1]
    d = json.loads(json.dumps(s.to_json()))
    assert d["format"] == MULTISINE_FORMAT == "stagehil.multisine/1"
    assert set(d) == {
        "format",
        "rate_hz",
        "period_samples",
        "periods",
        "transient_periods",
        "inputs",
        "lines",
        "amplitudes",
        "phases",
    }
    back = MultisineSpec.from_json(d)
    assert back == s
    np.testing.assert_array_equal(back.signal(), s.signal())


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"format": "stagehil.multisine/2"}, "'format' is 'stagehil.multisine/2'"),
        ({"lines": [1, 2.5]}, "'lines' must be a list of integers"),
        ({"lines": [3, 2]}, "strictly increasing; index 1"),
        ({"lines": [1, 100]}, "bin 100; bins must satisfy 0 < k < period_samples / 2 = 100"),
        ({"lines": [0, 2]}, "bin 0"),
        ({"amplitudes": [[1.0, 1.0]]}, r"'amplitudes' must have shape \(n_u, n_l\) = \(2, 2\), got \(1, 2\)"),
        ({"amplitudes": [[1.0, float("nan")], [1.0, 1.0]]}, r"'amplitudes'\[0, 1\] \(x, bin 2\) is nan"),
        ({"amplitudes": [[1.0, -1.0], [1.0, 1.0]]}, "is negative"),
        ({"phases": [[1.0, "a"], [1.0, 1.0]]}, "'phases' must be a list"),
        ({"periods": 0}, "'periods' must be >= 1"),
        ({"period_samples": 1.5}, "'period_samples' must be an integer"),
        ({"rate_hz": -1.0}, "'rate_hz' must be a positive"),
        ({"inputs": ["x", "x"]}, "duplicate input 'x'"),
        ({"extra": 1}, r"unknown key\(s\) \['extra'\]"),
    ],
)
def test_from_json_refuses_with_clear_errors(change, match):
    d = {
        "format": MULTISINE_FORMAT,
        "rate_hz": 1000.0,
        "period_samples": 200,
        "periods": 2,
        "transient_periods": 1,
        "inputs": ["x", "y"],
        "lines": [1, 2],
        "amplitudes": [[1.0, 1.0], [1.0, 1.0]],
        "phases": [[0.0, 0.0], [0.0, 0.0]],
    }
    MultisineSpec.from_json(d)
    d.update(change)
    with pytest.raises(ValueError, match=match):
        MultisineSpec.from_json(d)


def test_from_json_missing_key_and_not_a_dict():
    with pytest.raises(ValueError, match="missing key"):
        MultisineSpec.from_json({"format": MULTISINE_FORMAT})
    with pytest.raises(ValueError, match="must be a JSON object"):
        MultisineSpec.from_json([1, 2])


def test_line_grid_dense_in_design_band_log_above():
    rate, n = 5000.0, 10000  # f0 = 0.5 Hz
    k = line_grid(rate, n, (0.5, 2000.0), (1.0, 20.0), None, 300)
    f = k * rate / n
    assert k.dtype.kind == "i" and np.all(np.diff(k) > 0)
    assert f[0] == 0.5 and f[-1] == 2000.0
    np.testing.assert_array_equal(f[(f >= 1) & (f <= 20)], np.arange(1.0, 20.01, 0.5))  # every bin
    above = f[f > 20]
    ratio = above[1:] / above[:-1]
    # log spacing 100^(1/300) = 1.0155 where it exceeds f0, every bin where it does not
    sparse = np.diff(above) > 0.5 + 1e-9
    assert np.all(np.abs(ratio[sparse] - 100 ** (1 / 300)) < 0.5 / above[:-1][sparse] + 1e-9)
    assert 250 < above.size <= 300
    # fewer design lines: evenly spread
    k2 = line_grid(rate, n, (0.5, 2000.0), (1.0, 20.0), 10, 300)
    assert np.sum((k2 * rate / n >= 1) & (k2 * rate / n <= 20)) >= 10


def test_line_grid_refuses_bad_bands():
    with pytest.raises(ValueError, match="at or above the highest line below Nyquist"):
        line_grid(1000.0, 200, (1.0, 500.0))
    with pytest.raises(ValueError, match="0 < lo < hi"):
        line_grid(1000.0, 200, (10.0, 5.0))
    with pytest.raises(ValueError, match="holds no DFT line"):
        line_grid(1000.0, 200, (1.0, 2.0))


def test_schroeder_phases_classical_formula_and_low_crest():
    n_l = 100
    lines = np.arange(1, n_l + 1)
    ph = schroeder_phases(lines, np.ones(n_l))
    ell = np.arange(1, n_l + 1)
    expected = np.mod(-np.pi * ell * (ell - 1) / n_l, 2 * np.pi)
    d = np.angle(np.exp(1j * (ph - expected)))
    assert np.max(np.abs(d)) < 1e-9
    sch = schroeder_multisine(Timing(1000.0, 1000), lines, 1.0, ["x"])
    rnd = random_phase_multisine(Timing(1000.0, 1000), lines, 1.0, ["x"], seed=3)
    assert sch.crest_factor()[0] < 1.9 < rnd.crest_factor()[0]


def test_low_crest_phases_bound_every_rotation():
    """Envelope-optimized phases: every constant rotation has crest <= sqrt(2) * envelope crest."""
    n = 10000
    k = line_grid(5000.0, n, (0.5, 2000.0), (1.0, 20.0), None, 300)
    a = np.ones(k.size)
    ph = low_crest_phases(k, a, n, iterations=300)

    def envelope_crest(phases):
        Z = np.zeros(n, dtype=complex)
        Z[k] = a * np.exp(1j * phases)
        z = np.abs(np.fft.ifft(Z))
        return z.max() / np.sqrt(np.mean(z**2))

    env = envelope_crest(ph)
    assert env < 0.8 * envelope_crest(schroeder_phases(k, a))
    for theta in np.arange(6) * np.pi / 3:
        s = MultisineSpec(Timing(5000.0, n), k, a[None], np.mod(ph + theta, 2 * np.pi)[None], ("x",))
        assert s.crest_factor()[0] <= math.sqrt(2) * env + 1e-9
        assert s.crest_factor()[0] < 3.2


@pytest.mark.parametrize("method", ["dft", "hadamard"])
def test_orthogonal_experiments_excite_every_input_in_every_experiment(method):
    inputs = ("x", "y", "z", "theta_z")
    lines = np.array([2, 5, 9, 20])
    amp = np.array([1.0, 2.0, 3.0, 4.0])
    specs = orthogonal_experiments(
        lines, amp, inputs, Timing(1000.0, 100, 2, 1), method=method, phase_method="random"
    )
    assert len(specs) == 4 and all(s.inputs == inputs for s in specs)
    T = orthogonal_matrix(4, method)
    np.testing.assert_allclose(T @ T.conj().T, 4 * np.eye(4), atol=1e-12)
    for j, s in enumerate(specs):
        np.testing.assert_allclose(s.amplitudes, np.repeat(amp[:, None], 4, axis=1))
        # experiment j = T[i, j] * base phasors of experiment 0's column-0 rotation
        np.testing.assert_allclose(s.phasors, specs[0].phasors * (T[:, j] / T[:, 0])[:, None], atol=1e-12)


def test_orthogonal_matrix_errors():
    with pytest.raises(ValueError, match="power of 2"):
        orthogonal_matrix(6, "hadamard")
    with pytest.raises(ValueError, match="unknown orthogonal method"):
        orthogonal_matrix(2, "walsh")
    with pytest.raises(ValueError, match="unknown phase_method"):
        orthogonal_experiments(np.array([1, 2]), 1.0, ("x",), Timing(100.0, 10), phase_method="zero")
    with pytest.raises(ValueError, match=r"\(n_u,\) = \(2,\) per input"):
        orthogonal_experiments(np.array([1, 2]), [1.0, 2.0, 3.0], ("x", "y"), Timing(100.0, 10))


def test_random_phases_reproducible():
    np.testing.assert_array_equal(random_phases(2, 5, seed=4), random_phases(2, 5, seed=4))
    assert np.all((random_phases(2, 5) >= 0) & (random_phases(2, 5) < 2 * np.pi))


def test_amplitude_profile():
    f = np.array([0.5, 1.0, 2.0, 10.0, 20.0, 100.0, 300.0, 600.0, 2000.0])
    np.testing.assert_allclose(amplitude_profile(f), [100, 100, 100, 4, 1, 1, 1, 4, 10])


def test_default_frd_experiments_design():
    specs = default_frd_experiments()
    assert len(specs) == len(AXES)
    s = specs[0]
    assert s.rate_hz == 5000.0 and s.f0_hz == 0.5 and s.inputs == AXES
    assert s.periods == 3 and s.transient_periods == 1
    assert sum(x.duration_s for x in specs) == pytest.approx(48.0)  # total stage time
    f = s.freq_hz
    assert f[0] == 0.5 and f[-1] == pytest.approx(0.4 * 5000.0)
    np.testing.assert_array_equal(f[(f >= 1) & (f <= 20)], np.arange(1.0, 20.01, 0.5))
    assert s.n_lines == 333
    # amplitudes: 1 um per line on 20-300 Hz, 100 um at <= 2 Hz, 10 um near 2 kHz
    a = s.amplitudes[0]
    assert a[f == 20.0][0] == pytest.approx(1e-6) and a[f == 1.0][0] == pytest.approx(1e-4)
    assert a[-1] == pytest.approx(1e-5)
    for x in specs:
        assert np.all(x.crest_factor() < 3.0)
        np.testing.assert_allclose(x.amplitudes, specs[0].amplitudes)
    # the six experiments' phasor matrices are orthogonal on every line
    R = np.stack([x.phasors for x in specs], axis=-1)
    gram = np.einsum("ile,jle->lij", R, R.conj())
    expected = 6 * np.einsum("il,ij->lij", s.amplitudes**2, np.eye(6))
    np.testing.assert_allclose(gram, expected, rtol=0, atol=1e-9 * expected.max())
    with pytest.raises(ValueError, match="one finite value >= 0 per input"):
        default_frd_experiments(amplitude=[1e-6, 1e-6])
    with pytest.raises(ValueError, match="no default excitation amplitude"):
        default_frd_experiments(inputs=("x", "w"))
