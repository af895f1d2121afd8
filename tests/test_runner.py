"""The HIL loop with the real FMU: exact open-loop FRD, independent simulation, filters, pacing, errors."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from stagehil.discrete import FilterRunner, discretize
from stagehil.filters import FilterBank, Resonance
from stagehil.stage.controller import design_controller, feedforward_wrench
from stagehil.stage.fmu_driver import FmuError, StageFmu
from stagehil.stage.model import (
    closed_loop_matrix,
    load_stage_params,
    plant_discrete,
    sampled_open_loop,
)
from stagehil.stage.runner import LoopBatch, StageLoop, filter_state_space
from stagehil.stage.trajectory import Plan, hold_plan, region_windows, scan_plan

try:
    from tests.fmu_fixtures import stage_fmu
except ImportError:  # tests/ is not a package: pytest puts tests/ itself on sys.path
    from fmu_fixtures import stage_fmu

__all__ = ["stage_fmu"]  # the fixture

PARAMS = load_stage_params()
AXES_N = 6


def _collect(loop: StageLoop, plan: Plan, batch: int = 1000, **kw) -> tuple[dict[str, np.ndarray], object]:
    batches: list[LoopBatch] = []
    stats = loop.run(plan, batch_samples=batch, on_batch=batches.append, **kw)
    out = {k: np.concatenate([getattr(b, k) for b in batches]) for k in LoopBatch.__dataclass_fields__}
    return out, stats


def _peak_filter(f_hz: float, gain: float, zeta: float = 0.05) -> Resonance:
    """F(j w_r) = 1 + gain: rho1 = 2 zeta w_r gain, rho2 = 0."""
    return Resonance(f_hz, zeta, rho1=2 * zeta * 2 * math.pi * f_hz * gain, rho2=0.0)


@pytest.mark.parametrize("rate", [5000.0, 10000.0])
def test_model_open_loop_matches_sine_injection(stage_fmu, tmp_path, rate):
    """G(e^{jwT}) of stagehil.stage.model == G measured in the closed loop (6 experiments, Y U^-1), 1 %."""
    freqs = np.array([3.0, 10.0, 47.0, 150.0])
    settle, measure = 1.0, 1.0  # slowest closed-loop pole ~0.09 s: transients < 1e-4 after 1 s
    n0, n1 = round(settle * rate), round(measure * rate)  # whole periods of every tone in the window
    t = np.arange(n0 + n1) / rate
    Y = np.zeros((freqs.size, AXES_N, AXES_N), complex)
    U = np.zeros_like(Y)
    with StageLoop(
        PARAMS, rate_hz=rate, fmu_path=stage_fmu, workdir=tmp_path, noise=False, disturbances=False
    ) as loop:
        for j in range(AXES_N):
            exc = np.zeros((t.size, AXES_N))
            amp = 1e-6 if j in (0, 1, 3) else 1e-5  # m / rad
            exc[:, j] = amp * np.sin(2 * np.pi * freqs[:, None] * t + np.arange(freqs.size)[:, None]).sum(0)
            sig, _ = _collect(loop, hold_plan(f"frd-{j}", rate, loop.position, exc))
            y = sig["reference"][n0:] - sig["error"][n0:]
            dft = np.exp(-2j * np.pi * freqs[:, None] * t[n0:])  # lock-in over whole periods
            Y[:, :, j] = dft @ y
            U[:, :, j] = dft @ sig["plant_input"][n0:]
        G_model = sampled_open_loop(PARAMS, freqs, rate, loop.controller)
    G_meas = Y @ np.linalg.inv(U)
    for k in range(freqs.size):
        scale = np.abs(G_model[k]).max()
        rel = np.abs(G_meas[k] - G_model[k]) / np.maximum(np.abs(G_model[k]), 1e-3 * scale)
        assert rel.max() < 0.01, (freqs[k], rel.max())
        assert np.linalg.norm(G_meas[k] - G_model[k], 2) < 1e-3 * np.linalg.norm(G_model[k], 2)
    # the timing is what the model says: one more sample of delay would miss by far more than 1 %
    delayed = G_model * np.exp(-2j * np.pi * freqs / rate)[:, None, None]
    worst = max(np.max(np.abs(np.diag(G_meas[k]) / np.diag(delayed[k]) - 1)) for k in (2, 3))
    assert worst > 0.05


def test_loop_matches_independent_closed_loop_simulation(stage_fmu, tmp_path):
    """Sample by sample, the runner == plant_discrete + controller + FilterRunner written out here."""
    rate = 5000.0
    h = 1.0 / rate
    bank = FilterBank(
        {"x": [_peak_filter(8.0, 2.0), _peak_filter(16.0, 1.0)], "theta_y": [_peak_filter(5.0, 1.0)]}
    )
    with StageLoop(
        PARAMS, rate_hz=rate, fmu_path=stage_fmu, workdir=tmp_path, noise=False, disturbances=False
    ) as loop:
        start = loop.position.copy()
        scan = scan_plan(PARAMS, rate, start)
        n = 2500  # the first step of the scan: a 1 m move with the feedforward working
        exc = 1e-7 * np.random.default_rng(2).standard_normal((n, AXES_N))
        plan = Plan(
            "move", rate, scan.reference[:n], scan.acceleration[:n], exc, scan.region[:n], scan.phase[:n]
        )
        loop.install_filter(bank)
        sig, stats = _collect(loop, plan, batch=333)
        ctrl = loop.controller
    assert stats.samples == n and stats.batches == math.ceil(n / 333)
    Ad, Bd, Cp, _ = plant_discrete(PARAMS, h)
    Ac, Bc, Cc, Dc = ctrl.state_space()
    runner = FilterRunner(discretize(bank, rate), ("x", "y", "theta_z", "z", "theta_x", "theta_y"))
    x = np.zeros(Ad.shape[0])
    x[:6] = start
    xc = np.zeros(Ac.shape[0])
    ff = feedforward_wrench(PARAMS, plan.acceleration)
    e_ref, ug_ref = np.empty((n, 6)), np.empty((n, 6))
    for k in range(n):
        e = plan.reference[k] - Cp @ x
        ug = runner.step(e) + exc[k]
        u = Cc @ xc + Dc @ ug
        xc = Ac @ xc + Bc @ ug
        x = Ad @ x + Bd[:, :6] @ (u + ff[k])
        e_ref[k], ug_ref[k] = e, ug
    assert np.max(np.abs(e_ref)) > 1e-7  # the move and the excitation really drive the loop
    assert np.max(np.abs(sig["error"] - e_ref)) < 1e-7 * np.max(np.abs(e_ref))
    assert np.max(np.abs(sig["plant_input"] - ug_ref)) < 1e-7 * np.max(np.abs(ug_ref))
    assert np.allclose(sig["t"], np.arange(n) * h, rtol=0, atol=1e-12)
    assert np.array_equal(sig["reference"], plan.reference) and np.array_equal(sig["excitation"], exc)
    assert np.array_equal(sig["phase"], plan.phase) and np.array_equal(sig["region"], plan.region)


def test_resonant_filter_changes_scan_errors(stage_fmu, tmp_path):
    rate = 5000.0
    # peak filters at the ripple (8 Hz at 0.5 m/s) and cable-carrier (4 Hz) lines
    bank = FilterBank(
        {
            "x": [_peak_filter(8.0, 3.0), _peak_filter(16.0, 2.0), _peak_filter(4.0, 2.0)],
            "theta_z": [_peak_filter(8.0, 3.0)],
        }
    )
    fss = filter_state_space(discretize(bank, rate))
    A = closed_loop_matrix(PARAMS, rate, design_controller(PARAMS, rate), fss)
    assert np.max(np.abs(np.linalg.eigvals(A))) < 1.0  # the filtered loop is stable
    rms = {}
    with StageLoop(PARAMS, rate_hz=rate, fmu_path=stage_fmu, workdir=tmp_path, seed=3) as loop:
        for name, b in (("baseline", None), ("filtered", bank)):
            loop.install_filter(b)
            plan = scan_plan(PARAMS, rate, loop.position)
            sig, _ = _collect(loop, plan, batch=2500)
            e = np.concatenate([sig["error"][a:b] for _, a, b in region_windows(plan)])
            rms[name] = np.sqrt(np.mean(e**2, axis=0))
    assert rms["filtered"][0] < 0.7 * rms["baseline"][0]  # x: ripple and cable lines suppressed
    assert rms["filtered"][2] < 0.8 * rms["baseline"][2]  # theta_z: its ripple line
    # the other axes about the same
    assert np.allclose(rms["filtered"][[3, 4, 5]], rms["baseline"][[3, 4, 5]], rtol=0.3)


def test_paced_mode_counts_late_batches(stage_fmu, tmp_path):
    rate = 5000.0
    with StageLoop(PARAMS, rate_hz=rate, fmu_path=stage_fmu, workdir=tmp_path) as loop:
        plan = hold_plan("rest", rate, loop.position, np.zeros((500, AXES_N)))  # 0.1 s
        stats = loop.run(plan, batch_samples=100, on_batch=lambda b: None, paced=True)
        assert stats.batches == 5 and stats.samples == 500 and 0 <= stats.late_batches <= 5
        assert stats.worst_lateness_s >= 0.0
        assert stats.wall_s >= 0.9 * stats.stage_s  # sanity: pacing waits for the wall clock
        # a consumer slower than real time: every batch after the first is late
        slow = loop.run(plan, batch_samples=100, on_batch=lambda b: time.sleep(0.03), paced=True)
        assert slow.late_batches >= slow.batches - 1 and slow.worst_lateness_s > 0.0
        free = loop.run(plan, batch_samples=100, on_batch=lambda b: None)
        assert free.late_batches == 0 and free.worst_lateness_s == 0.0
        assert loop.t == pytest.approx(3 * 0.1)


def test_stop_event_ends_the_run_early_and_the_stage_holds(stage_fmu, tmp_path):
    rate = 5000.0
    stop = threading.Event()
    seen: list[LoopBatch] = []

    def on_batch(b: LoopBatch) -> None:
        seen.append(b)
        if len(seen) == 3:
            stop.set()

    with StageLoop(PARAMS, rate_hz=rate, fmu_path=stage_fmu, workdir=tmp_path) as loop:
        plan = scan_plan(PARAMS, rate, loop.position)
        stats = loop.run(plan, batch_samples=200, on_batch=on_batch, stop=stop)
        assert stats.stopped and stats.samples == 600 and stats.batches == 3
        assert loop.t == pytest.approx(600 / rate)
        assert np.array_equal(loop.position, plan.reference[599])
        assert np.allclose(np.concatenate([b.t for b in seen]), np.arange(600) / rate)
        # the held stage continues with the next plan; time did not advance in between
        stop.clear()
        rest, stats2 = _collect(loop, hold_plan("hold", rate, loop.position, np.zeros((100, AXES_N))))
        assert not stats2.stopped and rest["t"][0] == pytest.approx(600 / rate)


def test_starts_settled_against_the_static_disturbance(stage_fmu, tmp_path):
    """Preloaded integrators: at a far corner the cable slab and ripple push ~7 N in x and ~5 N in y (a
    step that, not preloaded, would give ~1 um error peaks), yet the error starts at the steady level of
    the floor vibration; the measured pose starts at the reference (sensor scale and Abbe errors)."""
    rate = 5000.0
    start = np.array([-0.9, -0.3, 0.0, 0.0, 0.0, 0.0])
    with StageLoop(
        PARAMS, rate_hz=rate, fmu_path=stage_fmu, workdir=tmp_path, noise=False, start=start
    ) as loop:
        assert np.array_equal(loop.position, start)
        sig, _ = _collect(loop, hold_plan("rest", rate, start, np.zeros((5000, AXES_N))))
    first, steady = np.abs(sig["error"][:1000]).max(0), np.abs(sig["error"][2500:]).max(0)
    assert np.all(first[:2] <= 1.2 * steady[:2]), (first, steady)
    assert np.max(steady[:2]) < 0.3e-6


def test_fmu_status_failures_raise_clear_errors(stage_fmu, tmp_path):
    rate = 5000.0
    with StageLoop(PARAMS, rate_hz=rate, fmu_path=stage_fmu, workdir=tmp_path) as loop:
        plan = hold_plan("rest", rate, loop.position, np.zeros((50, AXES_N)))
        loop.run(plan, batch_samples=10, on_batch=lambda b: None)
        loop._fmu.terminate()  # the FMU now rejects inputs
        with pytest.raises(FmuError, match=r"fmi2SetReal\(F\) at sample 50 .*fmi2Error: cannot set F\[1\]"):
            loop.run(plan, batch_samples=10, on_batch=lambda b: None)
        with pytest.raises(RuntimeError, match="failed earlier"):
            loop.run(plan, batch_samples=10, on_batch=lambda b: None)
    with StageFmu(stage_fmu, tmp_path) as fmu:
        fmu.initialize()
        with pytest.raises(FmuError, match=r"fmi2DoStep\(t = 0\) returned fmi2Error: .*communicationStep"):
            fmu.do_step(0.0)
        with pytest.raises(FmuError, match=r"fmi2SetReal\(F\[2\]\) returned fmi2Error: F\[2\] = nan must be"):
            fmu.set_real({"F[2]": math.nan})
    with pytest.raises(FmuError, match="setting start values returned fmi2Error: cannot set output y"):
        StageFmu(stage_fmu, tmp_path, real={"y[1]": 1.0})
    with pytest.raises(ValueError, match="no variable 'F\\[7\\]'"):
        StageFmu(stage_fmu, tmp_path, real={"F[7]": 1.0})
    bad = StageFmu(stage_fmu, tmp_path, real={"mass": -1.0})
    with bad, pytest.raises(FmuError, match="fmi2ExitInitializationMode returned fmi2Error: .*mass"):
        bad.initialize()
    assert not list(tmp_path.glob("fmu-instance-*"))  # every instance, failed or not, removed its unzip dir


def test_argument_checks(stage_fmu, tmp_path):
    with StageLoop(PARAMS, rate_hz=5000.0, fmu_path=stage_fmu, workdir=tmp_path) as loop:
        wrong = hold_plan("p", 10000.0, loop.position, np.zeros((10, AXES_N)))
        with pytest.raises(ValueError, match="sampled at 10000.0 Hz"):
            loop.run(wrong, batch_samples=10, on_batch=lambda b: None)
        ok = hold_plan("p", 5000.0, loop.position, np.zeros((10, AXES_N)))
        with pytest.raises(ValueError, match="batch_samples"):
            loop.run(ok, batch_samples=0, on_batch=lambda b: None)
        with pytest.raises(ValueError, match="discrete bank is for 10000.0 Hz"):
            loop.install_filter(discretize(FilterBank({"x": [_peak_filter(8.0, 1.0)]}), 10000.0))
        with pytest.raises(TypeError, match="install_filter"):
            loop.install_filter("x")  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="closed"):
        loop.run(ok, batch_samples=10, on_batch=lambda b: None)
    assert not list(tmp_path.glob("fmu-instance-*"))  # the unzip directory went with the instance


@pytest.mark.slow
def test_filters_are_armed_at_filter_from(stage_fmu):
    """Before ``filter_from`` the slot is identity (the error equals the unfiltered run's to rounding);
    from it on the filter acts, from zero state; without ``filter_from`` it acts from the start."""
    rng = np.random.default_rng(3)
    n, arm = 2000, 700
    exc = np.zeros((n, AXES_N))
    exc[:, 0] = 1e-6 * np.sin(2 * np.pi * 4.0 * np.arange(n) / 5000.0) + 1e-7 * rng.normal(size=n)
    base = hold_plan("h", 5000.0, np.zeros(AXES_N), exc)
    armed = Plan(
        base.name, 5000.0, base.reference, base.acceleration, base.excitation, base.region, base.phase, arm
    )
    bank = FilterBank({"x": [Resonance(4.0, 0.05, rho1=2 * 0.05 * 2 * math.pi * 4.0 * 1.5, rho2=0.0)]})
    runs = {}
    for name, plan, filt in (("none", base, None), ("armed", armed, bank), ("always", base, bank)):
        with StageLoop(PARAMS, fmu_path=stage_fmu, seed=1, noise=False) as loop:
            loop.install_filter(filt)
            runs[name], _ = _collect(loop, plan)
    e0, ea, e1 = (runs[k]["error"][:, 0] for k in ("none", "armed", "always"))
    np.testing.assert_allclose(ea[:arm], e0[:arm], rtol=1e-12, atol=1e-12 * np.max(np.abs(e0)))  # rounding
    assert np.max(np.abs(ea[arm + 10 :] - e0[arm + 10 :])) > 1e-3 * np.max(np.abs(e0))
    assert np.max(np.abs(e1[:arm] - e0[:arm])) > 1e-3 * np.max(np.abs(e0))
    with pytest.raises(ValueError, match="filter_from"):
        Plan(
            "bad", 5000.0, base.reference, base.acceleration, base.excitation, base.region, base.phase, n + 1
        )


@pytest.mark.slow
def test_plans_generated_on_demand_run_like_their_arrays(stage_fmu):
    """The loop's output with a plan generated a block at a time (the synchronized scan's segments,
    a multisine cut from one period) equals its output with the same plan as whole arrays: bitwise
    but for the mass feedforward, computed per block (tolerance 1e-12 of the error's range)."""
    from stagehil.multisine import MultisineSpec, Timing
    from stagehil.stage.trajectory import ExcitationPlan, disturbance_period_s, synchronized_scan_plan

    rng = np.random.default_rng(5)
    lines = np.arange(1, 30)
    spec = MultisineSpec(
        Timing(5000.0, 500, periods=3), lines, rng.uniform(0, 1e-6, (1, lines.size)),
        rng.uniform(-np.pi, np.pi, (1, lines.size)), ("z",),
    )
    runs = {}
    for form in ("lazy", "arrays"):
        with StageLoop(PARAMS, fmu_path=stage_fmu, seed=2) as loop:
            exc = ExcitationPlan("e", 5000.0, loop.position, spec, (3,))
            scan = synchronized_scan_plan(PARAMS, 5000.0, loop.position, loop.t, disturbance_period_s(PARAMS))
            plans = [exc, _head(scan, 30000)]  # the approach, the wait and the first region's start
            if form == "arrays":
                plans = [p.materialize() for p in plans]
            runs[form] = [_collect(loop, p, batch=50)[0] for p in plans]
    for lazy, arrays in zip(runs["lazy"], runs["arrays"], strict=True):
        for key in ("t", "reference", "excitation", "region", "phase"):
            assert np.array_equal(lazy[key], arrays[key]), key
        scale = np.max(np.abs(arrays["error"]))
        np.testing.assert_allclose(lazy["error"], arrays["error"], rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(lazy["plant_input"], arrays["plant_input"], rtol=0, atol=1e-12 * scale)


def _head(plan, n: int):
    """The first ``n`` samples of a segment plan, still generated on demand."""
    import dataclasses

    pieces, left = [], n
    for piece in plan.pieces:
        if left <= 0:
            break
        pieces.append(dataclasses.replace(piece, n=min(piece.n, left)))
        left -= piece.n
    return dataclasses.replace(plan, pieces=tuple(pieces), filter_from=min(plan.filter_from, n))
