"""Initial design by stable resonant modes (journal eqs. 13-15): the |S0|/K property, the printed
formulas with their sign rule, and the FRD interpolation of initial_filters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from stagehil.axes import AXES
from stagehil.design.initial import initial_filters, stable_resonant_mode
from stagehil.filters import Resonance, axis_response


def _random_loop(rng: np.random.Generator) -> complex:
    """G(j w_r) with log-uniform magnitude and uniform phase, away from the critical point -1."""
    while True:
        g = 10 ** rng.uniform(-2, 2) * np.exp(1j * rng.uniform(-np.pi, np.pi))
        if abs(1 + g) > 0.05:
            return complex(g)


def test_sensitivity_divided_by_K_500_random_loops():
    rng = np.random.default_rng(2024)
    worst = 0.0
    for _ in range(500):
        g = _random_loop(rng)
        K = rng.uniform(1.2, 10.0)
        f_r = 10 ** rng.uniform(0, 3)
        zeta = 10 ** rng.uniform(-3, -0.5)
        rho1, rho2 = stable_resonant_mode(g, f_r, zeta, K)
        F = axis_response([f_r], [Resonance(f_r, zeta, rho1, rho2)])[0]  # 1 + F_r at exactly w_r
        s = abs(1 / (1 + g * F))
        s0 = abs(1 / (1 + g))
        worst = max(worst, abs(s / (s0 / K) - 1))
    assert worst <= 1e-9


def _printed_eqs_14_15(g: complex, f_r: float, zeta: float, K: float) -> tuple[float, float]:
    """Eqs. 14-15 as printed: psi, |kappa|, and the sign such that angle(T^-1) = atan2(+-w_r, +-psi)."""
    w = 2 * math.pi * f_r
    t_inv = 1 + 1 / g
    psi = w * t_inv.real / t_inv.imag
    mag = 2 * zeta * w / math.sqrt(psi**2 + w**2) * (K - 1) * abs(t_inv)
    ang = math.atan2(t_inv.imag, t_inv.real)
    matches = [
        sgn
        for sgn in (1.0, -1.0)
        if abs(math.remainder(ang - math.atan2(sgn * w, sgn * psi), 2 * math.pi)) < 1e-9
    ]
    assert len(matches) == 1
    kappa = matches[0] * mag
    return kappa * psi, kappa


def test_matches_printed_formulas_and_sign_rule():
    rng = np.random.default_rng(5)
    for _ in range(300):
        g = _random_loop(rng)
        f_r, zeta, K = rng.uniform(1, 500), rng.uniform(0.001, 0.2), rng.uniform(1.2, 10)
        rho1, rho2 = stable_resonant_mode(g, f_r, zeta, K)
        p1, p2 = _printed_eqs_14_15(g, f_r, zeta, K)
        t_inv = 1 + 1 / g
        scale = 2 * zeta * 2 * math.pi * f_r * (K - 1) * abs(t_inv)  # |rho1| when Im T^-1 = 0
        assert rho1 == pytest.approx(p1, rel=1e-9, abs=1e-12 * scale)
        assert rho2 == pytest.approx(p2, rel=1e-9)
        assert math.copysign(1, rho2) == math.copysign(1, t_inv.imag)  # sign(kappa) = sign(Im T^-1)
        # the mode places F_r(j w_r) = (K - 1) T^-1: the locus is scaled radially by K
        fr_val = axis_response([f_r], [Resonance(f_r, zeta, rho1, rho2)])[0] - 1
        assert abs(fr_val - (K - 1) * t_inv) <= 1e-9 * abs((K - 1) * t_inv)
        assert abs((1 + g * (1 + fr_val)) / (1 + g) - K) <= 1e-9 * K


def test_degenerate_real_loop_and_K_one():
    for g in (0.5, 3.0, -0.3, -4.0):  # Im T^-1 = 0: psi infinite in eq. 14, limit rho2 = 0
        rho1, rho2 = stable_resonant_mode(g, 10.0, 0.02, 3.0)
        assert rho2 == 0.0 and math.isfinite(rho1)
        F = axis_response([10.0], [Resonance(10.0, 0.02, rho1, rho2)])[0]
        assert abs(1 / (1 + g * F)) == pytest.approx(abs(1 / (1 + g)) / 3.0, rel=1e-12)
    assert stable_resonant_mode(0.3 - 2j, 10.0, 0.02, 1.0) == (0.0, 0.0)


@pytest.mark.parametrize(
    "args, match",
    [
        ((0.0, 10.0, 0.01, 2.0), "G_kk\\(j w_r\\) = 0"),
        ((-1.0, 10.0, 0.01, 2.0), "G_kk\\(j w_r\\) = -1"),
        ((complex(np.nan, 0), 10.0, 0.01, 2.0), "must be finite"),
        ((1.0, -10.0, 0.01, 2.0), "f_hz must be finite and > 0"),
        ((1.0, 10.0, 0.0, 2.0), "zeta must be finite and > 0"),
        ((1.0, 10.0, 0.01, -2.0), "K must be finite and > 0"),
    ],
)
def test_stable_resonant_mode_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        stable_resonant_mode(*args)


def _frd(freq: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A 6x6 FRD that is affine in f (so linear interpolation on the grid is exact)."""
    a = rng.normal(size=(6, 6)) + 1j * rng.normal(size=(6, 6))
    b = (rng.normal(size=(6, 6)) + 1j * rng.normal(size=(6, 6))) / 50
    return a[None] + freq[:, None, None] * b[None]


def _polar_interp(f0: float, freq: np.ndarray, g: np.ndarray) -> complex:
    """The documented FRD interpolation written out: log-magnitude and phase linear in f."""
    i = int(np.searchsorted(freq, f0))
    if freq[i] == f0:
        return complex(g[i])
    t = (f0 - freq[i - 1]) / (freq[i] - freq[i - 1])
    mag = abs(g[i - 1]) ** (1 - t) * abs(g[i]) ** t
    phase = np.angle(g[i - 1]) + t * np.angle(g[i] / g[i - 1])
    return complex(mag * np.exp(1j * phase))


def test_initial_filters_on_and_off_grid():
    rng = np.random.default_rng(1)
    freq = np.linspace(1.0, 20.0, 96)
    G = _frd(freq, rng)
    res_hz = {"z": [freq[10], 13.37], "x": [4.2], "theta_y": []}
    bank = initial_filters(freq, G, AXES, res_hz, zeta=0.01, K=2.0)
    assert bank.axes == ("x", "z")  # FRD axis order, empty lists dropped
    for axis, frs in (("x", [4.2]), ("z", [freq[10], 13.37])):
        k = AXES.index(axis)
        for r, fr in zip(bank.filters[axis], frs, strict=True):
            want = stable_resonant_mode(_polar_interp(fr, freq, G[:, k, k]), fr, 0.01, 2.0)
            assert r.f_hz == fr and r.zeta == 0.01
            np.testing.assert_allclose([r.rho1, r.rho2], want, rtol=1e-9)
    # a single mode on "x": the SISO property holds exactly at f_r with the designed bank
    k = AXES.index("x")
    g = _polar_interp(4.2, freq, G[:, k, k])
    F = bank.response([4.2], ("x",))[0, 0]
    assert abs(1 / (1 + g * F)) == pytest.approx(abs(1 / (1 + g)) / 2.0, rel=1e-9)


def test_initial_filters_several_modes_property_holds_approximately():
    rng = np.random.default_rng(4)
    freq = np.linspace(1.0, 100.0, 400)
    G = _frd(freq, rng)
    frs = [5.0, 30.0, 80.0]  # separated by many bandwidths 2 zeta f_r
    bank = initial_filters(freq, G, AXES, {"theta_x": frs}, zeta=0.005, K=3.0)
    k = AXES.index("theta_x")
    for fr in frs:
        g = complex(np.interp(fr, freq, G[:, k, k].real) + 1j * np.interp(fr, freq, G[:, k, k].imag))
        F = bank.response([fr], ("theta_x",))[0, 0]
        ratio = abs(1 / (1 + g)) / abs(1 / (1 + g * F))
        assert ratio == pytest.approx(3.0, rel=0.1)


def test_initial_filters_G_at_overrides_interpolation():
    rng = np.random.default_rng(2)
    freq = np.linspace(1.0, 20.0, 50)
    G = _frd(freq, rng)
    model = rng.normal(size=(6, 6)) + 1j * rng.normal(size=(6, 6))
    calls = []

    def G_at(f):
        calls.append(f)
        return model

    bank = initial_filters(freq, G, AXES, {"y": [35.0]}, zeta=0.02, K=4.0, G_at=G_at)  # outside FRD: ok
    assert calls == [35.0]
    k = AXES.index("y")
    np.testing.assert_allclose(bank.rho("y"), stable_resonant_mode(model[k, k], 35.0, 0.02, 4.0), rtol=1e-12)
    with pytest.raises(ValueError, match=r"G_at must return an \(6, 6\) array"):
        initial_filters(freq, G, AXES, {"y": [5.0]}, zeta=0.02, K=4.0, G_at=lambda f: np.zeros(6))


def test_initial_filters_bad_input():
    freq = np.linspace(1.0, 20.0, 20)
    G = _frd(freq, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"axis 'z' resonance 1 \(f_r=25.0 Hz\): outside the FRD band"):
        initial_filters(freq, G, AXES, {"z": [5.0, 25.0]}, zeta=0.01, K=2.0)
    with pytest.raises(ValueError, match="axis 'q' is not among the FRD axes"):
        initial_filters(freq, G, AXES, {"q": [5.0]}, zeta=0.01, K=2.0)
    with pytest.raises(ValueError, match=r"G must have shape \(n_f, n, n\) = \(20, 3, 3\)"):
        initial_filters(freq, G, AXES[:3], {"x": [5.0]}, zeta=0.01, K=2.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        initial_filters(freq[::-1], G, AXES, {"x": [5.0]}, zeta=0.01, K=2.0)
    with pytest.raises(ValueError, match="axis 'x': duplicate resonance"):
        initial_filters(freq, G, AXES, {"x": [5.0, 5.0]}, zeta=0.01, K=2.0)
    with pytest.raises(ValueError, match="zeta must be finite and > 0"):
        initial_filters(freq, G, AXES, {"x": [5.0]}, zeta=0.0, K=2.0)
    G0 = G.copy()
    G0[:, 0, 0] = 0.0
    with pytest.raises(ValueError, match=r"axis 'x' resonance 0 \(f_r=5.0 Hz\): G_kk\(j w_r\) = 0"):
        initial_filters(freq, G0, AXES, {"x": [5.0]}, zeta=0.01, K=2.0)
