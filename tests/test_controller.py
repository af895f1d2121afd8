"""Baseline controller: tuning figures, discretization, state space, MIMO stability, sampled plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from stagehil.axes import AXES
from stagehil.stage.controller import (
    ControllerTuning,
    design_controller,
    feedforward_wrench,
    siso_margins,
)
from stagehil.stage.model import (
    closed_loop_matrix,
    load_stage_params,
    mass_matrix,
    plant_discrete,
    plant_frequency_response,
    plant_state_space,
    sampled_open_loop,
    sampled_plant_response,
)

PARAMS = load_stage_params()


@pytest.fixture(scope="module", params=[5000.0, 10000.0])
def controller(request):
    return design_controller(PARAMS, request.param)


def _ss_response(A, B, C, D, freq_hz, rate_hz):
    """Frequency response of a discrete state space, evaluated directly (n_f, ny, nu)."""
    out = []
    for f in freq_hz:
        z = np.exp(2j * math.pi * f / rate_hz)
        out.append(C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B) + D)
    return np.array(out)


def test_default_tuning_bandwidths_margins_and_sensitivity_peaks(controller):
    margins = siso_margins(PARAMS, controller)
    bw = ControllerTuning().bandwidth_hz
    for k, axis in enumerate(AXES):
        m = margins[axis]
        assert 20.0 <= bw[k] <= 40.0
        assert abs(m.crossover_hz / bw[k] - 1) < 0.05, m  # rigid-body design, real plant within 5 %
        assert m.phase_margin_deg >= 35.0, m
        assert m.sensitivity_peak <= 1.9, m


def test_mimo_baseline_loop_stable_by_closed_loop_eigenvalues(controller):
    rate = controller.rate_hz
    Ad, Bd, Cp, _ = plant_discrete(PARAMS, 1.0 / rate)
    Ac, Bc, Cc, Dc = controller.state_space()
    Bp = Bd[:, :6]
    # independent assembly: e = -y, u = Cc xc + Dc e
    A = np.block([[Ad - Bp @ Dc @ Cp, Bp @ Cc], [-Bc @ Cp, Ac]])
    rho = np.max(np.abs(np.linalg.eigvals(A)))
    assert rho < 0.9995
    assert np.allclose(
        np.sort(np.abs(np.linalg.eigvals(closed_loop_matrix(PARAMS, rate, controller)))),
        np.sort(np.abs(np.linalg.eigvals(A))),
        atol=1e-9,
    )
    # the check has teeth: 20x the gain destabilizes the loop
    A_hi = np.block([[Ad - 20 * Bp @ Dc @ Cp, 20 * Bp @ Cc], [-Bc @ Cp, Ac]])
    assert np.max(np.abs(np.linalg.eigvals(A_hi))) > 1.0


def test_state_space_matches_section_response(controller):
    f = np.geomspace(0.5, 0.49 * controller.rate_hz, 60)
    A, B, C, D = controller.state_space()
    ss = _ss_response(A, B, C, D, f, controller.rate_hz)
    diag = controller.response(f)
    full = np.einsum("fk,kl->fkl", diag, np.eye(6))
    assert np.max(np.abs(ss - full)) < 1e-9 * np.abs(diag).max()
    assert np.allclose(np.diagonal(ss, axis1=1, axis2=2), diag, rtol=1e-8, atol=0)


def _continuous_prototype(axis: int, s: np.ndarray, tuning: ControllerTuning, notches, gain: float):
    wc = 2 * math.pi * tuning.bandwidth_hz[axis]
    sphi = math.sin(math.radians(tuning.lead_phase_deg))
    a = (1 + sphi) / (1 - sphi)
    wz, wp = wc / math.sqrt(a), wc * math.sqrt(a)
    wl, wi = tuning.lowpass_ratio * wc, tuning.integrator_ratio * wc
    lowpass = wl**2 / (s**2 + 2 * tuning.lowpass_damping * wl * s + wl**2)
    c = gain * (s + wi) / s * (1 + s / wz) / (1 + s / wp) * lowpass
    for fn in notches:
        wn = 2 * math.pi * fn
        zp = tuning.notch_damping
        c = c * (s**2 + 2 * zp * tuning.notch_depth * wn * s + wn**2) / (s**2 + 2 * zp * wn * s + wn**2)
    return c


def test_discrete_controller_follows_continuous_prototype_and_gain_gives_unit_rigid_crossover(controller):
    rate, tuning = controller.rate_hz, controller.tuning
    h = 1.0 / rate
    for k in range(6):
        wc = 2 * math.pi * tuning.bandwidth_hz[k]
        # rigid-body plant 1/(M_kk s^2), ZOH-discretized by scipy: |P C| = 1 at the design crossover
        mkk = mass_matrix(PARAMS)[k, k]
        rigid = (
            np.array([[0.0, 1.0], [0.0, 0.0]]),
            np.array([[0.0], [1.0 / mkk]]),
            np.array([[1.0, 0.0]]),
            np.zeros((1, 1)),
        )
        ad, bd, cd, dd, _ = scipy.signal.cont2discrete(rigid, h, method="zoh")
        p_c = _ss_response(ad, bd, cd, dd, [wc / (2 * math.pi)], rate)[0, 0, 0]
        c_c = controller.response([wc / (2 * math.pi)])[0, k]
        assert abs(abs(p_c * c_c) - 1) < 1e-9
        # continuous prototype with the same gain: Tustin within 2 % up to 100 Hz
        f = np.geomspace(1.0, 100.0, 40)
        cd = controller.response(f)[:, k]
        proto = _continuous_prototype(k, 2j * math.pi * f, tuning, controller.notches_hz[k], 1.0)
        g = np.median(np.abs(cd / proto))
        assert np.max(np.abs(cd / (g * proto) - 1)) < 0.02
        # pre-warped notches (the sections after PI, lead and low-pass): exact depth at the centre
        for i, fn in enumerate(controller.notches_hz[k]):
            b0, b1, b2, _, a1, a2 = controller.sections[k][3 + i]
            zi = np.exp(-2j * math.pi * fn / rate)
            depth = (b0 + b1 * zi + b2 * zi**2) / (1 + a1 * zi + a2 * zi**2)
            assert abs(depth - tuning.notch_depth) < 1e-9, (AXES[k], fn, depth)


def test_notches_where_the_modes_matter():
    c = design_controller(PARAMS, 5000.0)
    notched = dict(zip(AXES, c.notches_hz, strict=True))
    assert notched["x"] == (172.0, 268.0)
    assert notched["theta_z"] == (118.0,)
    assert notched["z"] == (118.0, 172.0)
    assert all(f in [m.freq_hz for m in PARAMS.modes] for fs in c.notches_hz for f in fs)
    none = design_controller(PARAMS, 5000.0, ControllerTuning(notch_threshold=math.inf))
    assert all(n == () for n in none.notches_hz)
    # without notches the MIMO loop's max singular value of S is much worse (here > 3, with notches < 2)
    f = np.geomspace(1.0, 2000.0, 3000)

    def s_max(ctrl):
        G = sampled_open_loop(PARAMS, f, 5000.0, ctrl)
        return np.max(np.linalg.svd(np.linalg.inv(np.eye(6) + G), compute_uv=False))

    assert s_max(c) < 2.0 < 3.0 < s_max(none)
    explicit = design_controller(PARAMS, 5000.0, ControllerTuning(notches_hz={"y": (268.0, 118.0)}))
    assert explicit.notches_hz[1] == (268.0, 118.0)
    assert explicit.notches_hz[0] == c.notches_hz[0]


def test_hold_state_outputs_constant_at_zero_input():
    c = design_controller(PARAMS, 5000.0)
    A, _, C, _ = c.state_space()
    u0 = np.array([3.0, -1.0, 0.2, 4.0, -0.5, 0.7])
    x = c.hold_state(u0)
    for _ in range(200):
        assert np.allclose(C @ x, u0, rtol=1e-10, atol=0)
        x = A @ x


def test_feedforward_is_mass_times_acceleration():
    a = np.random.default_rng(0).standard_normal((5, 6))
    assert np.allclose(feedforward_wrench(PARAMS, a), np.array([mass_matrix(PARAMS) @ ai for ai in a]))


def test_tuning_validation():
    with pytest.raises(ValueError, match="bandwidth_hz"):
        ControllerTuning(bandwidth_hz=(30.0,) * 5)
    with pytest.raises(ValueError, match="lead_phase_deg"):
        ControllerTuning(lead_phase_deg=95.0)
    with pytest.raises(ValueError, match="unknown axis"):
        ControllerTuning(notches_hz={"w": (100.0,)})
    with pytest.raises(ValueError, match="too high"):
        design_controller(PARAMS, 500.0)


def test_sampled_plant_matches_scipy_zoh_and_continuous_plant():
    rate = 5000.0
    A, B, C, D = plant_state_space(PARAMS)
    ad, bd, cd, _, _ = scipy.signal.cont2discrete((A, B[:, :6], C, D[:, :6]), 1.0 / rate, method="zoh")
    f = np.array([0.7, 3.0, 47.0, 118.0, 172.0, 415.0, 1200.0])
    ref = _ss_response(ad, bd, cd, np.zeros((6, 6)), f, rate)
    got = sampled_plant_response(PARAMS, f, rate)
    assert np.max(np.abs(got - ref) / np.abs(ref).max(axis=(1, 2))[:, None, None]) < 1e-8
    # at low frequency the ZOH-sampled plant is the continuous one delayed by half a sample
    lo = np.array([0.5, 2.0, 5.0])
    cont = plant_frequency_response(PARAMS, lo) * np.exp(-1j * math.pi * lo / rate)[:, None, None]
    samp = sampled_plant_response(PARAMS, lo, rate)
    assert np.max(np.abs(samp - cont) / np.abs(cont).max(axis=(1, 2))[:, None, None]) < 1e-5


def test_sampled_open_loop_is_plant_times_diagonal_controller():
    c = design_controller(PARAMS, 5000.0)
    f = np.array([2.0, 30.0, 300.0])
    G = sampled_open_loop(PARAMS, f, 5000.0, c)
    P = sampled_plant_response(PARAMS, f, 5000.0)
    assert np.allclose(G, P @ np.array([np.diag(ci) for ci in c.response(f)]), rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="discretized at"):
        sampled_open_loop(PARAMS, f, 10000.0, c)
