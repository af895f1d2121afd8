"""Disturbance estimate and evaluation metrics, each against a direct computation."""

from __future__ import annotations

import numpy as np
import pytest
from stagehil.design import metrics

RNG = np.random.default_rng(3)
N_F, N, N_E = 30, 3, 5
G = RNG.normal(size=(N_F, N, N)) + 1j * RNG.normal(size=(N_F, N, N))
E0 = RNG.normal(size=(N_F, N, N_E)) + 1j * RNG.normal(size=(N_F, N, N_E))
F = 1 + 0.3 * (RNG.normal(size=(N_F, N)) + 1j * RNG.normal(size=(N_F, N)))


def test_disturbance_and_predicted_error_per_frequency():
    D = metrics.disturbance(G, E0)
    E = metrics.predicted_error(G, F, D)
    for k in range(N_F):
        np.testing.assert_allclose(D[k], (np.eye(N) + G[k]) @ E0[k], rtol=1e-12)
        S = np.linalg.inv(np.eye(N) + G[k] @ np.diag(F[k]))
        np.testing.assert_allclose(E[k], S @ D[k], rtol=1e-10)
        np.testing.assert_allclose(metrics.sensitivity(G, F)[k], S, rtol=1e-10)
    # without filters the prediction reproduces the measurement
    np.testing.assert_allclose(metrics.predicted_error(G, None, D), E0, rtol=1e-10)


def test_rms_is_parseval_of_a_time_signal():
    """Sinusoids on the grid lines over a whole number of periods: time RMS == sqrt(0.5 sum |e|^2)."""
    fs, T = 2000.0, 2.0
    t = np.arange(int(fs * T)) / fs
    lines = np.arange(1.0, 21.0, 0.5)  # orthogonal over T = 2 s
    amp = RNG.normal(size=lines.size) + 1j * RNG.normal(size=lines.size)
    x = np.sum(np.abs(amp)[:, None] * np.cos(2 * np.pi * lines[:, None] * t + np.angle(amp)[:, None]), axis=0)
    rms_time = np.sqrt(np.mean(x**2))
    rms_freq = metrics.rms_from_spectra(amp[:, None, None])[0, 0]
    assert rms_freq == pytest.approx(rms_time, rel=1e-12)


def test_cumulative_amplitude_spectrum():
    cas = metrics.cumulative_amplitude_spectrum(E0)
    np.testing.assert_allclose(cas[0], metrics.rms_from_spectra(E0), rtol=1e-12)
    np.testing.assert_allclose(cas[-1], np.sqrt(0.5) * np.abs(E0[-1]), rtol=1e-12)
    assert np.all(np.diff(cas, axis=0) <= 1e-15)  # accumulates from high to low frequency
    k = 11
    np.testing.assert_allclose(cas[k], np.sqrt(0.5 * np.sum(np.abs(E0[k:]) ** 2, axis=0)), rtol=1e-12)


def test_scalings():
    w_rms = metrics.scaling(E0, "rms")
    for i in range(N):
        per_region = [np.sqrt(0.5 * np.sum(np.abs(E0[:, i, e]) ** 2)) for e in range(N_E)]
        assert w_rms[i] == pytest.approx(np.sqrt(np.mean(np.square(per_region))), rel=1e-12)
        assert metrics.scaling(E0, "mean")[i] == pytest.approx(
            np.abs(E0[:, i, :]).sum() / (N_E * N_F), rel=1e-12
        )
    with pytest.raises(ValueError, match="unknown scaling 'max'"):
        metrics.scaling(E0, "max")
    with pytest.raises(ValueError, match="zero for output index 1"):
        metrics.scaling(E0 * np.array([1, 0, 1])[None, :, None], "rms")


def test_frobenius_figures():
    w = np.array([1.0, 2.0, 0.5])
    per_f = [np.linalg.norm(np.diag(1 / w) @ E0[k], "fro") ** 2 for k in range(N_F)]
    assert metrics.fro_max(E0, w) == pytest.approx(max(per_f), rel=1e-12)
    assert metrics.fro_integral(E0, w) == pytest.approx(sum(per_f), rel=1e-12)


def test_comparison_table():
    D = metrics.disturbance(G, E0)
    w = metrics.scaling(E0)
    evals = {
        "without": metrics.evaluate(G, None, D, w, ("x", "z", "theta_x")),
        "optimized": metrics.evaluate(G, F, D, w, ("x", "z", "theta_x")),
    }
    table = metrics.comparison_table(evals, ("x", "z", "theta_x"))
    lines = table.splitlines()
    assert "e_theta_x" in lines[0]
    assert lines[2].startswith("without") and lines[2].endswith("100.0%")
    pct = 100 * np.sqrt(evals["optimized"].fro_integral / evals["without"].fro_integral)
    assert lines[3].endswith(f"{pct:.1f}%")
