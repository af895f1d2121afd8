"""The Python reference model of the stage, read from stage_fmu/stage.toml."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
import scipy.signal
from stagehil.axes import AXES
from stagehil.stage.model import (
    cable_force,
    default_params_path,
    disturbance_wrench,
    floor_force,
    floor_phases,
    load_stage_params,
    mass_matrix,
    parse_stage_params,
    plant_discrete,
    plant_frequency_response,
    plant_state_space,
    ripple_force,
)

P = load_stage_params()
IX = {a: i for i, a in enumerate(AXES)}


def _raw() -> dict:
    with default_params_path().open("rb") as f:
        return tomllib.load(f)


def test_default_parameters_describe_a_large_fpd_stage():
    assert 100.0 <= P.mass <= 1000.0
    assert np.all((P.inertia > 10.0) & (P.inertia < 500.0))
    assert P.cog_offset[2] != 0.0
    assert len(P.modes) >= 3
    for m in P.modes:
        assert 50.0 <= m.freq_hz <= 500.0
        assert 0.01 <= m.damping <= 0.03
        assert np.sum(np.abs(m.input) > 0) >= 3 and np.sum(np.abs(m.output) > 0) >= 3
    for M in (P.allocation, P.sensor):
        off = M - np.eye(6)
        assert 0 < np.max(np.abs(off)) < 0.05
        assert np.count_nonzero(off - np.diag(np.diag(off))) >= 6  # cross-coupling, not just gains
    assert np.all(P.noise_std > 0) and np.all(P.noise_std < 1e-7)
    fl = P.disturbance.floor.freq_hz
    assert np.all((fl >= 1.0) & (fl <= 20.0)) and fl.size >= 3
    ripple_hz = P.scan.velocity / P.disturbance.ripple.period_m
    assert 1.0 <= ripple_hz <= 20.0 and 2 * ripple_hz <= 20.0
    assert 1.0 <= P.scan.velocity / P.disturbance.cable.period_m <= 20.0


def test_scan_regions_inside_the_stroke():
    regions = P.scan.regions()
    assert [r.index for r in regions] == list(range(1, 9))
    assert len({(round(r.x_start, 9), r.y) for r in regions}) == 8
    assert P.scan.window_s <= P.scan.region_length / P.scan.velocity
    for r in regions:
        assert P.stroke_x[0] <= r.x_start < r.x_end <= P.stroke_x[1]
        assert P.stroke_y[0] <= r.y <= P.stroke_y[1]
        assert math.isclose(r.x_end - r.x_start, P.scan.region_length)
    assert len({r.y for r in regions}) == 8  # 8 rows of one column (stage.toml: why)


def test_mass_matrix_cog_coupling_and_kinetic_energy():
    M = mass_matrix(P)
    np.testing.assert_allclose(M, M.T, atol=0)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    m, rz = P.mass, P.cog_offset[2]
    assert math.isclose(M[IX["x"], IX["theta_y"]], m * rz)  # x couples with theta_y
    assert math.isclose(M[IX["y"], IX["theta_x"]], -m * rz)  # y couples with theta_x
    # kinetic energy of a random twist, computed directly from the CoG velocity
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.standard_normal(6)
        v = np.array([q[IX["x"]], q[IX["y"]], q[IX["z"]]])
        w = np.array([q[IX["theta_x"]], q[IX["theta_y"]], q[IX["theta_z"]]])
        v_cg = v + np.cross(w, P.cog_offset)
        ke = 0.5 * m * v_cg @ v_cg + 0.5 * w @ (P.inertia * w)
        assert math.isclose(0.5 * q @ M @ q, ke, rel_tol=1e-12)


def test_state_space_shapes_and_eigenvalues():
    A, B, C, D = plant_state_space(P)
    n = 12 + 2 * len(P.modes)
    assert A.shape == (n, n) and B.shape == (n, 12) and C.shape == (6, n) and D.shape == (6, 12)
    assert np.all(D == 0)
    ev = np.linalg.eigvals(A)
    assert np.sum(np.abs(ev) < 1e-9) == 12  # six double integrators
    osc = ev[np.imag(ev) > 0]
    wn = np.sort(np.abs(osc))
    np.testing.assert_allclose(wn, sorted(2 * math.pi * m.freq_hz for m in P.modes), rtol=1e-12)
    zeta = -np.real(osc) / np.abs(osc)
    np.testing.assert_allclose(np.sort(zeta), sorted(m.damping for m in P.modes), rtol=1e-9)


def test_frequency_response_equals_state_space_resolvent():
    A, B, C, _ = plant_state_space(P)
    f = np.logspace(-1, 3.5, 300)
    G = plant_frequency_response(P, f)
    assert G.shape == (f.size, 6, 6) and G.dtype == np.complex128
    eye = np.eye(A.shape[0])
    ref = np.array([C @ np.linalg.solve(2j * math.pi * fk * eye - A, B[:, :6]) for fk in f])
    np.testing.assert_allclose(G, ref, rtol=1e-9, atol=1e-12 * np.max(np.abs(ref)))
    # the Fd channels see the same plant without the allocation matrix
    ref_d = np.array([C @ np.linalg.solve(2j * math.pi * fk * eye - A, B[:, 6:]) for fk in f[:5]])
    np.testing.assert_allclose(ref_d @ P.allocation, ref[:5], rtol=1e-9)


def test_low_frequency_is_a_coupled_double_integrator():
    f = np.array([0.05])
    w = 2 * math.pi * f[0]
    G = plant_frequency_response(P, f)[0]
    rigid = P.sensor @ np.linalg.inv(mass_matrix(P)) @ P.allocation
    np.testing.assert_allclose(-(w**2) * G.real, rigid, rtol=1e-3, atol=1e-6 * np.max(np.abs(rigid)))
    assert abs(rigid[IX["x"], IX["theta_y"]]) > 1e-3 * abs(rigid[IX["x"], IX["x"]])


def test_resonances_appear_on_the_participating_axes():
    for m in P.modes:
        axis = int(np.argmax(np.abs(m.input * m.output)))
        f = np.linspace(0.8 * m.freq_hz, 1.2 * m.freq_hz, 4001)
        g = np.abs(plant_frequency_response(P, f)[:, axis, axis]) * f**2  # remove the rigid -40 dB/dec
        peak = f[np.argmax(g)]
        assert abs(peak / m.freq_hz - 1) < 0.02, (m.name, peak)
        assert np.max(g) > 1.5 * g[0]


def test_plant_discrete_matches_scipy_cont2discrete():
    h = 1e-4
    A, B, C, D = plant_state_space(P)
    ad, bd, _, _, _ = scipy.signal.cont2discrete((A, B, C, D), h, method="zoh")
    Ad, Bd, Cd, Dd = plant_discrete(P, h)
    np.testing.assert_allclose(Ad, ad, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Bd, bd, rtol=1e-12, atol=1e-15 * np.max(np.abs(bd)))
    assert np.array_equal(Cd, C) and np.array_equal(Dd, D)


def test_zero_frequency_rejected():
    with pytest.raises(ValueError, match="non-zero"):
        plant_frequency_response(P, np.array([0.0, 1.0]))


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        (("rigid", "mass"), -420.0, r"rigid\.mass"),
        (("rigid", "mass"), float("nan"), r"rigid\.mass"),
        (("modes", 1, "damping"), 0.0, r"modes\[2\]\.damping"),
        (("modes", 0, "freq_hz"), -3.0, r"modes\[1\]\.freq_hz"),
        (("rigid", "inertia"), [58.0, float("nan"), 135.0], r"rigid\.inertia"),
        (("sensing", "noise_std"), [1e-9] * 5 + [-1e-9], r"sensing\.noise_std"),
        (("actuation", "allocation"), [[1.0] * 6] * 5, r"actuation\.allocation"),
        (("disturbance", "ripple", "period_m"), 0.0, r"disturbance\.ripple\.period_m"),
        (("stroke", "x"), [1.0, -1.0], r"stroke\.x"),
        (("rigid", "cog_offset"), [0.0, float("inf"), 0.0], r"rigid\.cog_offset"),
    ],
)
def test_bad_parameters_rejected_with_the_parameter_named(path, value, match):
    data = _raw()
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(ValueError, match=match):
        parse_stage_params(data)


def test_load_rejects_nan_in_file(tmp_path):
    text = default_params_path().read_text().replace("mass = 420.0", "mass = nan", 1)
    bad = tmp_path / "stage.toml"
    bad.write_text(text)
    with pytest.raises(ValueError, match=r"rigid\.mass"):
        load_stage_params(bad)


def test_disturbance_reference_pieces():
    x = np.linspace(-0.9, 0.9, 2001)
    y = np.full_like(x, 0.2)
    rip = ripple_force(P, x, y)
    assert rip.shape == (x.size, 6)
    # the ripple pattern is locked to the magnet pitch: its shape repeats every period
    p = P.disturbance.ripple.period_m
    pr = P.disturbance.ripple.profile
    xi = x  # stroke [-1, 1]: xi == x
    eta = (2 * 0.2 - 0.0) / 0.8
    amp = 1 + pr[0] * xi + pr[1] * xi**2 + pr[2] * eta + pr[3] * xi * eta
    shape = rip / amp[:, None]
    shape_shift = (
        ripple_force(P, x + p, y)
        / (1 + pr[0] * (x + p) + pr[1] * (x + p) ** 2 + pr[2] * eta + pr[3] * (x + p) * eta)[:, None]
    )
    np.testing.assert_allclose(shape, shape_shift, atol=1e-12)
    # amplitude varies along the stroke
    assert np.ptp(amp) > 0.3
    cab = cable_force(P, x, y)
    assert cab.shape == (x.size, 6)
    # all switches: sum of the pieces, scaled
    t = np.linspace(0, 1, x.size)
    total = disturbance_wrench(P, t, x, y, seed=3, scale=2.0)
    np.testing.assert_allclose(total, 2.0 * (floor_force(P, t, 3) + rip + cab), rtol=1e-13, atol=1e-13)
    only_floor = disturbance_wrench(P, t, x, y, seed=3, ripple=False, cable=False)
    np.testing.assert_allclose(only_floor, floor_force(P, t, 3) * P.disturbance.scale)


def test_floor_phases_seeded():
    a, b = floor_phases(P, 1), floor_phases(P, 2)
    assert a.shape == (P.disturbance.floor.freq_hz.size, 6)
    assert np.all((a >= 0) & (a < 2 * math.pi))
    assert np.array_equal(a, floor_phases(P, 1)) and not np.allclose(a, b)
