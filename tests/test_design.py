"""The design engine: feasibility of every iterate, improvement, objectives, robust design,
auto resonance selection, infeasible configurations, and the working-set LP against a full
cvxpy formulation of the same subproblem."""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest
from stagehil.design.ccp import _solve_step
from stagehil.design.config import AxisConfig, ConfigError, DesignConfig, config_from_dict
from stagehil.design.engine import design, prepare
from stagehil.design.metrics import scaling
from stagehil.design.reference import reference_step
from stagehil.examples import EXAMPLE_CONFIG, PEAKS_HZ, synthetic_data, two_dof_model
from stagehil.filters import FilterBank
from stagehil.frd import FRD


@pytest.fixture(scope="module")
def config() -> DesignConfig:
    return config_from_dict(tomllib.loads(EXAMPLE_CONFIG))


@pytest.fixture(scope="module")
def result(example, config):
    frd, spectra = example
    return design([frd], spectra, config)


# |w_s| above the sensitivity peak is v_s min|1 + G_kk|; the engine takes that minimum on the FRD grid
# densified at the filter peaks (G interpolated), which can sit a hair below the minimum on the FRD
# lines used here: hence a 1e-6 tolerance on the gain ratio.
GAIN_TOL = 1e-6


def _true_constraint_margins(frd: FRD, bank, v_s: float):
    """Independent check of journal (11)/(22)/(23) and (12) in angle form, per designed axis."""
    F = bank.response(frd.freq_hz, frd.axes)
    out = {}
    for axis in bank.axes:
        k = frd.axes.index(axis)
        g = frd.response[:, k, k]
        base = 1 + g
        peak = np.argmin(np.abs(base))
        ws = v_s * np.where(np.arange(g.size) <= peak, np.abs(base), np.abs(base[peak]))
        z = 1 + g * F[:, k]
        dphi = np.angle(z / base)  # angle difference wrapped to (-pi, pi]
        out[axis] = (np.min(np.abs(z) / ws), np.max(np.abs(dphi)))
    return out


def _bank(result, rho):
    bank = result.initial
    start = 0
    for axis in bank.axes:
        n = 2 * bank.n_resonances(axis)
        bank = bank.with_rho(axis, rho[start : start + n])
        start += n
    return bank


def test_every_accepted_iterate_satisfies_the_true_constraints(example, result, config):
    frd, _ = example
    assert len(result.ccp.history) >= 2
    for rho in result.ccp.history:
        for axis, (gain_ratio, phase) in _true_constraint_margins(
            frd, _bank(result, rho), config.v_s
        ).items():
            assert gain_ratio >= 1 - GAIN_TOL, axis
            assert phase <= np.pi / 2 + 1e-9, axis


def test_infeasible_initial_design_is_repaired(example, result, config):
    """K = 10 gives initial filters that violate the gain constraint (as the paper's do); the first
    step lands on a feasible point and the design reaches the same optimum as from K = 2."""
    frd, spectra = example
    res = design([frd], spectra, dataclasses.replace(config, K=10.0))
    ratios = [r for r, _ in _true_constraint_margins(frd, res.initial, config.v_s).values()]
    assert min(ratios) < 1.0
    assert res.ccp.iterations[0].note == "initial (infeasible)"
    for rho in res.ccp.history:
        for gain_ratio, phase in _true_constraint_margins(frd, _bank(res, rho), config.v_s).values():
            assert gain_ratio >= 1 - GAIN_TOL and phase <= np.pi / 2 + 1e-9
    assert res.metrics["optimized"].fro_integral == pytest.approx(
        result.metrics["optimized"].fro_integral, rel=1e-4
    )


def test_optimized_improves(result):
    m = result.metrics
    assert result.ccp.status == "converged"
    assert m["optimized"].fro_integral < m["initial"].fro_integral < m["without"].fro_integral
    assert result.stability["optimized"].verdict == "stable"


def test_each_step_is_a_lower_bound_that_does_not_lose_ground(example, config, result):
    """The CCP property, checked on the subproblems themselves: at a feasible ``rho_k`` the LP optimum
    is at least ``gamma(rho_k)`` (``rho_k`` is LP-feasible, the bound is tight there), and the true
    objective at the LP's solution is at least the LP optimum (the tangent is a lower bound)."""
    frd, spectra = example
    problem = prepare([frd], spectra, config).problem
    for rho_k in result.ccp.history:
        x, _ = _solve_step(problem, rho_k, None)
        gamma_lp, rho_next = x[-1], x[:-1] / problem.scale
        assert gamma_lp >= problem.gamma(rho_k) * (1 - 1e-6)
        assert problem.gamma(rho_next) >= gamma_lp * (1 - 1e-9)


def test_problem_X_equals_a_direct_computation(example, config, result):
    """``X(rho) = D^+ (I + G F) W`` from the problem's precomputed arrays vs numpy from scratch."""
    frd, spectra = example
    problem = prepare([frd], spectra, config).problem
    rho = result.ccp.rho
    band = spectra.band(config.band_hz)
    G = frd.at(band.freq_hz)
    E0 = band.spectra
    D = E0 + G @ E0
    w = scaling(spectra.spectra, config.scaling)
    F = result.optimized.response(band.freq_hz, frd.axes)
    direct = np.linalg.pinv(D) @ (np.eye(2) + G * F[:, None, :]) * w[None, None, :]
    np.testing.assert_allclose(problem.X(rho), direct, rtol=1e-9, atol=1e-12 * np.abs(direct).max())


def test_result_json_schema(result):
    data = result.to_json()
    assert set(data["filters"]) == {"initial", "optimized"}
    assert set(data["metrics"]) == {"without", "initial", "optimized"}
    for m in data["metrics"].values():
        assert set(m) >= {"fro_integral", "fro_max", "rms"} and set(m["rms"]) == {"x", "theta_y"}
    assert data["iterations"][0]["k"] == 0 and all({"k", "gamma"} <= set(it) for it in data["iterations"])
    assert set(data["stability"]) == {"initial", "optimized"}
    assert data["stability"]["optimized"]["verdict"] == "stable"
    assert data["elapsed_s"] > 0
    for res in data["filters"]["optimized"]["axes"]["x"]:
        assert set(res) == {"f_hz", "zeta", "rho1", "rho2"}


def test_auto_resonances_find_the_planted_peaks(result):
    chosen = [r.f_hz for r in result.optimized.filters["theta_y"]]
    assert len(chosen) == 3
    for f in chosen:
        assert min(abs(f - p) for p in PEAKS_HZ) < 0.1, chosen


def test_row_l1_objective(example, config):
    frd, spectra = example
    res = design([frd], spectra, dataclasses.replace(config, objective="row-l1"))
    assert res.ccp.status == "converged"
    assert res.metrics["optimized"].fro_integral < res.metrics["without"].fro_integral
    for rho in res.ccp.history:
        for gain_ratio, phase in _true_constraint_margins(frd, _bank(res, rho), config.v_s).values():
            assert gain_ratio >= 1 - GAIN_TOL and phase <= np.pi / 2 + 1e-9


def test_lower_bound_cone(example, config):
    """Conference (15)/(28): |1 + G F| <= v_u |1 + G| below the sensitivity peak, for every iterate."""
    frd, spectra = example
    res = design([frd], spectra, dataclasses.replace(config, v_u=1.5))
    assert res.ccp.status in ("converged", "max_iterations")
    F = res.optimized.response(frd.freq_hz, frd.axes)
    for axis in res.optimized.axes:
        k = frd.axes.index(axis)
        base = 1 + frd.response[:, k, k]
        below = np.arange(base.size) <= np.argmin(np.abs(base))
        ratio = np.abs(1 + frd.response[:, k, k] * F[:, k])[below] / np.abs(base[below])
        assert ratio.max() <= 1.5 * (1 + 1e-9)


def test_robust_design_with_two_frds(example, config):
    frd, spectra = example
    heavy = dataclasses.replace(two_dof_model(), rigid_gain=two_dof_model().rigid_gain / 1.25)
    frd2, _ = synthetic_data(heavy, PEAKS_HZ, np.array([1e-7, 2e-7]), 0, 12)
    res = design([frd, frd2], spectra, config)
    assert res.ccp.status == "converged"
    for rho in (res.ccp.history[1], res.ccp.history[-1]):
        for f in (frd, frd2):
            for gain_ratio, phase in _true_constraint_margins(f, _bank(res, rho), config.v_s).values():
                assert gain_ratio >= 1 - GAIN_TOL and phase <= np.pi / 2 + 1e-9
    # the nominal-only design violates the heavier plant's gain constraint on x: robustness is not free
    nominal = design([frd], spectra, config)
    worst = min(r for r, _ in _true_constraint_margins(frd2, nominal.optimized, config.v_s).values())
    assert worst < 1 - 1e-3
    assert res.metrics["optimized"].fro_integral > nominal.metrics["optimized"].fro_integral


def test_infeasible_config_names_the_axis(example, config):
    frd, spectra = example
    res = design([frd], spectra, dataclasses.replace(config, v_s=1.2))
    assert res.ccp.status == "failed"
    assert "axis x" in res.ccp.message and "gain" in res.ccp.message and "iteration 1" in res.ccp.message
    assert np.all(res.ccp.rho == 0)  # no feasible filter: the safe answer is none


def test_bad_configs():
    with pytest.raises(ConfigError, match="design.objective must be one of"):
        config_from_dict({"design": {"objective": "h2"}, "axes": {"x": {"resonances_hz": [3.0]}}})
    with pytest.raises(ConfigError, match=r"\[axes.q\]: unknown axis"):
        config_from_dict({"axes": {"q": {"resonances_hz": [3.0]}}})
    with pytest.raises(ConfigError, match="needs n_resonances >= 1"):
        config_from_dict({"axes": {"x": {"resonances_hz": "auto"}}})
    with pytest.raises(ConfigError, match=r"resonances_hz\[1\] must be a positive frequency"):
        config_from_dict({"axes": {"x": {"resonances_hz": [3.0, -1.0]}}})
    with pytest.raises(ConfigError, match="unknown key design.tol"):
        config_from_dict({"design": {"tol": 1.01}, "axes": {"x": {"resonances_hz": [3.0]}}})
    with pytest.raises(ConfigError, match="tolerance must be > 1"):
        DesignConfig(axes={"x": AxisConfig((3.0,))}, tolerance=1.0)


def test_resonance_outside_frd_band(example):
    frd, spectra = example
    cfg = DesignConfig(axes={"x": AxisConfig((5000.0,))})
    with pytest.raises(ValueError, match=r"axis x: resonance 5000.0 Hz is outside the FRD band"):
        design([frd], spectra, cfg)


@pytest.mark.parametrize(("objective", "v_u"), [("frobenius", None), ("row-l1", None), ("frobenius", 1.5)])
def test_working_set_lp_equals_the_full_lp(example, config, objective, v_u):
    """Same optimum as the full problem (all rows of every frequency), independently formulated."""
    frd, spectra = example
    cfg = dataclasses.replace(config, objective=objective, v_u=v_u)
    res = design([frd], spectra, cfg)
    problem = prepare([frd], spectra, cfg).problem
    for rho_k in (res.ccp.history[0], res.ccp.history[-1]):
        x, _ = _solve_step(problem, rho_k, None)
        gamma_full, _ = reference_step(problem, rho_k)
        assert x[-1] == pytest.approx(gamma_full, rel=1e-5)


def test_coarse_frd_grid_is_densified_at_the_filter_peaks(example, config):
    """With an FRD far coarser than the zeta = 0.01 peaks (300 log points), the constraints and the
    certificate still hold on a fine grid of the exact loop (G interpolated between measured lines)."""
    _, spectra = example
    model = two_dof_model()
    coarse = np.logspace(-1, np.log10(3000.0), 300)
    frd = FRD(coarse, model.open_loop(coarse), model.axes, model.axes, source="coarse")
    res = design([frd], spectra, config)
    assert res.ccp.status == "converged" and res.stability["optimized"].verdict == "stable"
    fine = np.union1d(
        np.logspace(-1, np.log10(3000.0), 20000),
        [
            r.f_hz * (1 + 0.01 * d)
            for rs in res.optimized.filters.values()
            for r in rs
            for d in np.linspace(-5, 5, 201)
        ],
    )
    exact = FRD(fine, model.open_loop(fine), model.axes, model.axes, source="exact")
    for gain_ratio, phase in _true_constraint_margins(exact, res.optimized, config.v_s).values():
        assert gain_ratio >= 1 - 2e-3 and phase <= np.pi / 2 + 1e-3  # up to the interpolation error of G


def test_unstable_certificate_falls_back_to_no_filter(example, config, monkeypatch):
    """If no iterate passes the MIMO certificate the design fails and returns no filter, never an
    uncertified bank (here the certificate is made to reject every non-trivial bank)."""
    from stagehil.design import engine

    real = engine.certify_bank

    def rejecting(frds, bank, *rest):
        cert = real(frds, bank, *rest)
        if any(r.rho1 or r.rho2 for rs in bank.filters.values() for r in rs):
            return dataclasses.replace(cert, verdict="unstable", reason="rejected for the test")
        return cert

    monkeypatch.setattr(engine, "certify_bank", rejecting)
    frd, spectra = example
    res = design([frd], spectra, config)
    assert res.ccp.status == "failed" and not res.ok
    assert "no iterate passed the MIMO certificate" in res.ccp.message
    assert np.all(res.ccp.rho == 0) and res.stability["optimized"].verdict == "stable"


def test_too_many_auto_resonances_names_the_axis(example, config):
    frd, spectra = example
    cfg = dataclasses.replace(config, axes={"theta_y": AxisConfig(None, 400, 0.5)})
    with pytest.raises(ValueError, match=r'axes.theta_y: resonances_hz = "auto": only \d+ peaks'):
        design([frd], spectra, cfg)


def test_low_frequency_extension_agrees_with_data_that_reaches_dc(example, result):
    """Certificates from an FRD starting at 0.5 Hz (extrapolated below, T ~ I there) equal those from
    the same loop measured down to 1 mHz, for stable and destabilizing scalings of the filters."""
    from stagehil.design.engine import certify_bank, low_frequency_extension

    model = two_dof_model()
    short = np.logspace(np.log10(0.5), np.log10(3000.0), 2000)
    full = np.logspace(-3, np.log10(3000.0), 3000)
    frd_short = FRD(short, model.open_loop(short), model.axes, model.axes, source="short")
    frd_full = FRD(full, model.open_loop(full), model.axes, model.axes, source="full")
    assert low_frequency_extension(frd_short) is not None
    verdicts = []
    for scale in (1.0, 5.0, 30.0, 200.0, -3.0):
        bank = result.optimized
        for axis in bank.axes:
            bank = bank.with_rho(axis, scale * bank.rho(axis))
        a, b = certify_bank([frd_short], bank), certify_bank([frd_full], bank)
        assert a.verdict == b.verdict, (scale, a.reason, b.reason)
        verdicts.append(a.verdict)
    assert verdicts == ["stable", "stable", "unstable", "unstable", "unstable"]


def test_constraints_hold_between_grid_points(example, config):
    """With the v_u cones the bank satisfies gain, phase and v_u on a grid 50x finer than the constraint
    grid around every filter peak (G interpolated as the engine does; v_u to 1e-4, it was exceeded
    by up to 0.6 % between grid points before the check grid), and result.json reports the
    worst ratio to each bound (<= 1)."""
    from stagehil.design.ccp import sensitivity_weights

    frd, spectra = example
    res = design([frd], spectra, dataclasses.replace(config, v_u=1.5))
    assert res.ok
    data = res.to_json()["constraints"]["optimized"]
    assert set(data) == {"gain", "phase", "v_u"} and all(v["ratio"] <= 1 + 1e-9 for v in data.values())
    for axis in res.optimized.axes:
        k = frd.axes.index(axis)
        fine = np.unique(
            np.concatenate(
                [np.linspace(r.f_hz * 0.85, r.f_hz * 1.15, 30001) for r in res.optimized.filters[axis]]
                + [frd.freq_hz]
            )
        )
        g_lines = frd.response[:, k, k]
        i = int(np.argmin(np.abs(1 + g_lines)))
        g = frd.at(fine)[:, k, k]
        ws, wu = sensitivity_weights(g, config.v_s, 1.5, fine, (frd.freq_hz[i], abs(1 + g_lines[i])))
        z = 1 + g * res.optimized.response(fine, frd.axes)[:, k]
        near = fine < frd.freq_hz[i]
        assert np.min(np.abs(z) / ws) >= 1 - 1e-3  # |w_s|: the engine's peak is on its own finer grid
        assert np.max(np.abs(z)[near] / wu[near]) <= 1 + 1e-4, axis
        assert np.max(np.abs(np.angle(z / (1 + g)))) <= np.pi / 2 + 1e-9


def test_infeasible_start_is_projected_and_the_design_ends_no_worse(example, config):
    """Conference-like settings (v_s = 1/1.01, mean scaling, zeta = 0.1): the initial filters violate
    the gain bound; they are projected onto the feasible set (recorded in result.json with the
    violation) and the optimized bank is no worse than the projection (it used to end at 94 % after
    restarting from 4 % of the initial filters)."""
    frd, spectra = example
    cfg = dataclasses.replace(config, v_s=1 / 1.01, scaling="mean", zeta=0.1)
    res = design([frd], spectra, cfg)
    assert res.ok and res.ccp.projection is not None
    data = res.to_json()
    proj = data["initial_projection"]
    assert proj["violation"]["gain"]["ratio"] > 1 and proj["max_deviation"] > 0
    assert "projected onto the feasible set" in res.ccp.iterations[1].note
    projected = FilterBank.from_json(proj["filters"])
    for gain_ratio, phase in _true_constraint_margins(frd, projected, cfg.v_s).values():
        assert gain_ratio >= 1 - GAIN_TOL and phase <= np.pi / 2 + 1e-9
    m = res.metrics
    assert set(m) == {"without", "initial", "projected", "optimized"}
    assert m["optimized"].fro_integral <= m["projected"].fro_integral
    assert m["optimized"].fro_integral < m["without"].fro_integral


def test_hf_gain_max_keeps_the_filters_near_one_at_high_frequency(example, config):
    """design.hf_gain_max: |F_k(jw)| <= 1.05 above 60 Hz on a dense grid (the unconstrained design
    reaches 1.18), reported in result.json's hf_guard; the design still improves and is certified."""
    frd, spectra = example
    f = np.geomspace(60.0, frd.freq_hz[-1], 20000)
    free = design([frd], spectra, config)
    assert np.abs(free.optimized.response(f, frd.axes)).max() > 1.1
    res = design([frd], spectra, dataclasses.replace(config, hf_gain_max=1.05, hf_from_hz=60.0))
    assert res.ok and res.stability["optimized"].verdict == "stable"
    assert np.abs(res.optimized.response(f, frd.axes)).max() <= 1.05 * (1 + 1e-6)
    guard = res.to_json()["hf_guard"]
    assert guard["hf_gain_max"] == 1.05 and guard["hf_from_hz"] == 60.0
    assert guard["max_gain"]["optimized"] <= 1.05
    assert res.metrics["optimized"].fro_integral < res.metrics["initial"].fro_integral
    with pytest.raises(ConfigError, match="go together"):
        dataclasses.replace(config, hf_gain_max=1.05)
    with pytest.raises(ConfigError, match=r"design.hf_gain_max must be >= 1"):
        dataclasses.replace(config, hf_gain_max=0.9, hf_from_hz=60.0)


@pytest.mark.slow  # every CCP step through cvxpy: ~3-5 s
def test_cvxpy_solver_option_reaches_the_working_set_optimum(example, config):
    """solver = "cvxpy:CLARABEL" runs every step through the cvxpy formulation; same optimum as the
    default working set. An uninstalled solver is a ConfigError naming the installed ones."""
    import cvxpy

    frd, spectra = example
    res = design([frd], spectra, dataclasses.replace(config, solver="cvxpy:CLARABEL"))
    ref = design([frd], spectra, config)
    assert res.ok and res.metrics["optimized"].fro_integral == pytest.approx(
        ref.metrics["optimized"].fro_integral, rel=1e-3
    )
    missing = next(
        s for s in ("MOSEK", "GUROBI", "XPRESS", "COPT", "NOT_A_SOLVER") if s not in cvxpy.installed_solvers()
    )
    with pytest.raises(ConfigError, match=f"cvxpy solver '{missing}' is not installed"):
        design([frd], spectra, dataclasses.replace(config, solver=f"cvxpy:{missing}"))
    with pytest.raises(ConfigError, match="design.solver must be"):
        dataclasses.replace(config, solver="mosek")


def test_local_maxima_equal_scipy_find_peaks():
    """The resonance picker's peak finder (no scipy.signal import at start-up) against scipy's."""
    import scipy.signal
    from stagehil.design.resonances import local_maxima

    rng = np.random.default_rng(0)
    for _ in range(500):
        x = rng.integers(0, 4, size=int(rng.integers(1, 40))).astype(float)  # many plateaus
        np.testing.assert_array_equal(local_maxima(x), scipy.signal.find_peaks(x)[0])
    x = rng.standard_normal(1000)
    np.testing.assert_array_equal(local_maxima(x), scipy.signal.find_peaks(x)[0])


def test_peak_densification_looks_at_every_interval_near_the_peak():
    """Issue 10: the union of two grids put two lines 0.006 Hz apart around a 3.3 Hz peak
    (zeta = 0.01, bandwidth 0.066 Hz, 8 lines per bandwidth need 0.008 Hz) with wide intervals on
    both sides (the old rule looked at that interval only); the peak must still be densified across
    +-5 bandwidths."""
    from stagehil.design.engine import certification_grid
    from stagehil.filters import Resonance

    model = two_dof_model()
    f = np.union1d(np.logspace(-1, np.log10(3000.0), 300), [3.290, 3.296])
    frd = FRD(f, model.open_loop(f), model.axes, model.axes)
    r = Resonance(3.293, 0.01, 0.1, 0.01)
    grid = certification_grid(frd, [r])
    bw = 2 * r.zeta * r.f_hz
    window = grid[(grid > r.f_hz - 5 * bw) & (grid < r.f_hz + 5 * bw)]
    assert window.size >= 70 and np.max(np.diff(window)) <= bw / 8 * (1 + 1e-9)


def test_highs_and_clarabel_working_sets_agree(example, config, monkeypatch):
    """The pure LP goes to HiGHS (warm-started dual simplex); the Clarabel path (used with cones, or
    without highspy) reaches the same optimum on the same subproblems."""
    from stagehil.design import lp

    frd, spectra = example
    res = design([frd], spectra, config)
    problem = prepare([frd], spectra, config).problem
    highs = [_solve_step(problem, rho, None)[0][-1] for rho in (res.ccp.history[0], res.ccp.history[-1])]
    monkeypatch.setattr(lp, "_new_highs", lambda: None)
    clar = [_solve_step(problem, rho, None)[0][-1] for rho in (res.ccp.history[0], res.ccp.history[-1])]
    np.testing.assert_allclose(highs, clar, rtol=1e-6)


def test_worst_margin_flags_what_the_margins_flag(example, config):
    """The check grids' fast worst ratio (phase evaluated only where it can exceed 1) equals the
    largest of the full ``margins`` wherever that exceeds 1, and stays <= 1 elsewhere."""
    frd, spectra = example
    prep = prepare([frd], spectra, config)
    problem = prep.problem
    violated = 0
    for scale in (1.0, 3.0, 10.0, -2.0):
        rho = scale * prep.rho0
        for check in problem.checks:
            full = np.max(np.stack(list(problem.margins(check, rho).values())), axis=0)
            fast = problem.worst_margin(check, rho)
            over = full > 1.0
            np.testing.assert_array_equal(fast > 1.0, over)
            np.testing.assert_allclose(fast[over], full[over], rtol=1e-15)
            violated += int(over.sum())
    assert violated > 0  # the scaled banks do violate the constraints somewhere
