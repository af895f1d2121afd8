"""Resonant filter bank: evaluation against a direct per-frequency formula, basis, JSON codec."""

from __future__ import annotations

import cmath
import json
import math
import pickle

import numpy as np
import pytest
from stagehil.axes import AXES
from stagehil.filters import FORMAT, FilterBank, Resonance, axis_response, resonant_basis


def _direct(f_hz: float, resonances) -> complex:
    """F(j 2 pi f) by the textbook formula, one frequency at a time (independent of the module)."""
    s = 2j * math.pi * f_hz
    out = 1.0 + 0j
    for r in resonances:
        w = 2 * math.pi * r.f_hz
        out += (r.rho1 * s + r.rho2 * s**2) / (s**2 + 2 * r.zeta * w * s + w**2)
    return out


@pytest.fixture
def bank() -> FilterBank:
    return FilterBank(
        {
            "z": (Resonance(12.0, 0.01, 3.0, 0.05), Resonance(47.5, 0.02, -1.5, 0.2)),
            "x": (Resonance(8.0, 0.05, 0.7, -0.01),),
            "theta_y": (),
        }
    )


def test_axis_response_matches_direct_formula(bank):
    rng = np.random.default_rng(0)
    f = np.concatenate([np.sort(rng.uniform(0.1, 200.0, 300)), [12.0, 47.5, 8.0, 0.0, -12.0]])
    for axis in ("z", "x", "theta_y"):
        got = axis_response(f, bank.filters[axis])
        want = np.array([_direct(fi, bank.filters[axis]) for fi in f])
        assert got.dtype == np.complex128 and got.shape == f.shape
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)


def test_value_at_resonance_is_closed_form():
    # at s = j w_r: F_r = (rho1 j w_r - rho2 w_r^2) / (2 j zeta w_r^2)
    r = Resonance(20.0, 0.01, 4.0, 0.3)
    w = 2 * math.pi * r.f_hz
    want = 1 + (r.rho1 * 1j * w - r.rho2 * w**2) / (2j * r.zeta * w**2)
    assert abs(axis_response([20.0], [r])[0] - want) <= 1e-12 * abs(want)


def test_basis_columns_and_linearity(bank):
    f = np.linspace(1, 100, 257)
    res = bank.filters["z"]
    phi = resonant_basis(f, [r.f_hz for r in res], [r.zeta for r in res])
    assert phi.shape == (257, 4) and phi.dtype == np.complex128
    s = 2j * np.pi * f
    for i, r in enumerate(res):
        w = 2 * np.pi * r.f_hz
        den = s**2 + 2 * r.zeta * w * s + w**2
        np.testing.assert_allclose(phi[:, 2 * i], s / den, rtol=1e-13)
        np.testing.assert_allclose(phi[:, 2 * i + 1], s**2 / den, rtol=1e-13)
    np.testing.assert_allclose(1 + phi @ bank.rho("z"), axis_response(f, res), rtol=1e-13)
    np.testing.assert_allclose(bank.basis(f, "z"), phi, rtol=0, atol=0)
    assert resonant_basis(f, [], []).shape == (257, 0)


def test_bank_response_shape_order_and_passthrough(bank):
    f = np.linspace(1, 60, 101)
    axes = AXES
    F = bank.response(f, axes)
    assert F.shape == (101, 6) and F.dtype == np.complex128
    for j, a in enumerate(axes):
        want = np.array([_direct(fi, bank.filters.get(a, ())) for fi in f])
        np.testing.assert_allclose(F[:, j], want, rtol=1e-12)
    np.testing.assert_array_equal(F[:, AXES.index("y")], 1.0)
    # requested order is honoured
    F2 = bank.response(f, ("z", "x"))
    np.testing.assert_array_equal(F2[:, 0], F[:, AXES.index("z")])
    M = bank.response_matrix(f, axes)
    assert M.shape == (101, 6, 6)
    np.testing.assert_array_equal(np.einsum("fii->fi", M), F)
    np.testing.assert_array_equal(M - np.einsum("fi,ij->fij", F, np.eye(6)), 0)


def test_rho_order_and_with_rho(bank):
    np.testing.assert_array_equal(bank.rho("z"), [3.0, 0.05, -1.5, 0.2])
    new = bank.with_rho("z", np.array([1.0, 2.0, 3.0, 4.0]))
    assert new.filters["z"] == (Resonance(12.0, 0.01, 1.0, 2.0), Resonance(47.5, 0.02, 3.0, 4.0))
    assert new.filters["x"] == bank.filters["x"]
    assert new.axes == bank.axes == ("z", "x", "theta_y")
    np.testing.assert_array_equal(bank.rho("z"), [3.0, 0.05, -1.5, 0.2])  # original untouched
    assert bank.rho("theta_y").shape == (0,)
    with pytest.raises(ValueError, match=r"with_rho\('z'\).*shape \(4,\)"):
        bank.with_rho("z", np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        bank.with_rho("z", np.array([1.0, np.nan, 0, 0]))
    with pytest.raises(ValueError, match="'y' has no filter"):
        bank.rho("y")


def test_bank_is_immutable_and_hashable(bank):
    with pytest.raises(AttributeError):
        bank.filters = {}  # type: ignore[misc]
    with pytest.raises(TypeError):
        bank.filters["x"] = ()  # type: ignore[index]
    same = FilterBank([(a, list(r)) for a, r in bank.filters.items()])
    assert same == bank and hash(same) == hash(bank)
    reordered = FilterBank({a: bank.filters[a] for a in reversed(bank.axes)})
    assert reordered != bank  # axis order is part of the bank
    assert FilterBank({"x": [(8.0, 0.05, 0.7, -0.01)]}).filters["x"] == bank.filters["x"]
    assert pickle.loads(pickle.dumps(bank)) == bank


def test_json_round_trip(bank):
    data = bank.to_json()
    assert data["format"] == FORMAT == "stagehil.filterbank/1"
    assert list(data["axes"]) == ["z", "x", "theta_y"]
    assert data["axes"]["z"][1] == {"f_hz": 47.5, "zeta": 0.02, "rho1": -1.5, "rho2": 0.2}
    back = FilterBank.from_json(json.loads(json.dumps(data)))
    assert back == bank and back.axes == bank.axes
    # full-precision floats survive the text round trip exactly
    rng = np.random.default_rng(3)
    b2 = FilterBank(
        {"theta_x": [Resonance(*rng.uniform(0.001, 900, 2), *rng.normal(size=2)) for _ in range(5)]}
    )
    assert FilterBank.from_json(json.loads(json.dumps(b2.to_json()))) == b2
    # rho1/rho2 optional, default 0
    b3 = FilterBank.from_json({"format": FORMAT, "axes": {"y": [{"f_hz": 5, "zeta": 0.1}]}})
    assert b3.filters["y"] == (Resonance(5.0, 0.1, 0.0, 0.0),)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d.update(format="other/1"), "'format' must be"),
        (lambda d: d.update(extra=1), "unknown top-level key"),
        (lambda d: d.update(axes=[1]), "'axes' must be an object"),
        (lambda d: d["axes"].update(q=[]), "unknown axis 'q'"),
        (lambda d: d["axes"].update(x={}), r"axes\['x'\] must be a list"),
        (lambda d: d["axes"]["z"].__setitem__(1, 3.0), r"axes\['z'\]\[1\]: must be an object"),
        (lambda d: d["axes"]["z"][1].update(f_hz=0.0), r"axes\['z'\]\[1\]: 'f_hz' must be > 0"),
        (lambda d: d["axes"]["z"][1].update(f_hz=-3.0), r"axes\['z'\]\[1\]: 'f_hz' must be > 0"),
        (lambda d: d["axes"]["z"][0].update(zeta=0.0), r"axes\['z'\]\[0\]: 'zeta' must be > 0"),
        (lambda d: d["axes"]["x"][0].update(rho2=float("nan")), r"axes\['x'\]\[0\]: 'rho2' must be finite"),
        (lambda d: d["axes"]["x"][0].update(rho1=float("inf")), r"axes\['x'\]\[0\]: 'rho1' must be finite"),
        (lambda d: d["axes"]["x"][0].update(rho1="1.0"), r"axes\['x'\]\[0\]: 'rho1' must be a number"),
        (lambda d: d["axes"]["x"][0].update(zeta=True), r"axes\['x'\]\[0\]: 'zeta' must be a number"),
        (lambda d: d["axes"]["x"][0].pop("zeta"), r"axes\['x'\]\[0\]: missing required key 'zeta'"),
        (lambda d: d["axes"]["x"][0].update(rho_1=0.0), r"axes\['x'\]\[0\]: unknown key\(s\) \['rho_1'\]"),
    ],
)
def test_from_json_rejects_bad_input(bank, mutate, match):
    data = json.loads(json.dumps(bank.to_json()))
    mutate(data)
    with pytest.raises(ValueError, match=match):
        FilterBank.from_json(data)


def test_from_json_nan_from_text():
    text = '{"format": "stagehil.filterbank/1", "axes": {"z": [{"f_hz": NaN, "zeta": 0.1}]}}'
    with pytest.raises(ValueError, match=r"axes\['z'\]\[0\]: 'f_hz' must be finite"):
        FilterBank.from_json(json.loads(text))


def test_constructor_validation():
    with pytest.raises(ValueError, match="unknown axis 'X'"):
        FilterBank({"X": ()})
    with pytest.raises(ValueError, match="axis 'x' given twice"):
        FilterBank([("x", ()), ("x", ())])
    with pytest.raises(ValueError, match="axis 'z' resonance 1: 'zeta' must be > 0"):
        FilterBank({"z": [(10.0, 0.1), (20.0, -0.1)]})
    with pytest.raises(ValueError, match=r"Resonance\.f_hz must be > 0"):
        Resonance(0.0, 0.1)
    with pytest.raises(ValueError, match=r"Resonance\.rho1 must be finite"):
        Resonance(1.0, 0.1, math.nan)
    with pytest.raises(ValueError, match=r"response axes\[1\]: unknown axis 'w'"):
        FilterBank({}).response([1.0], ("x", "w"))
    with pytest.raises(ValueError, match="not the string 'theta_z'"):
        FilterBank({}).response([1.0], "theta_z")
    with pytest.raises(ValueError, match="freq_hz must be 1-D"):
        FilterBank({}).response(np.ones((2, 2)), ("x",))


def test_direct_formula_helper_is_sane():
    # the reference itself: at s = j w_r, rho1 = 2 zeta w_r gives F_r = 1; rho2 = 2 zeta gives F_r = j
    w = 2 * math.pi * 10.0
    assert cmath.isclose(_direct(10.0, [Resonance(10.0, 0.05, 2 * 0.05 * w, 0.0)]), 2.0, rel_tol=1e-14)
    assert cmath.isclose(_direct(10.0, [Resonance(10.0, 0.05, 0.0, 2 * 0.05)]), 1 + 1j, rel_tol=1e-14)
