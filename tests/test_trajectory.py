"""Scan and hold plans: geometry from stage.toml, labels, continuity, settled windows."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from stagehil.bus import PHASES
from stagehil.stage.model import load_stage_params
from stagehil.stage.trajectory import (
    Plan,
    ScanProfile,
    hold_plan,
    idle_plan,
    region_windows,
    scan_plan,
)

PARAMS = load_stage_params()
RATE = 5000.0
START = np.array([0.1, -0.05, 1e-4, 2e-5, -1e-5, 3e-5])
PH = {name: i for i, name in enumerate(PHASES)}


@pytest.fixture(scope="module")
def plan() -> Plan:
    return scan_plan(PARAMS, RATE, START)


def test_plan_starts_at_start_and_returns_other_axes_to_zero(plan):
    assert np.array_equal(plan.reference[0], START)
    const = plan.phase == PH["constant"]
    assert np.all(plan.reference[const][:, 2:] == 0.0)
    assert np.all(plan.excitation == 0.0)
    assert plan.rate_hz == RATE and plan.n == plan.reference.shape[0]
    assert plan.phase[-1] == PH["idle"] and plan.region[-1] == 0


def test_labels_follow_the_scan_sequence(plan):
    runs = [(int(r), PHASES[p]) for (r, p), _ in itertools.groupby(zip(plan.region, plan.phase, strict=True))]
    expected = [(0, "step")]
    for i in range(1, 9):
        expected += [(i, "accelerate"), (i, "constant"), (i, "decelerate")]
        if i < 8:
            expected.append((i, "step"))
    expected.append((0, "idle"))
    assert runs == expected


def test_constant_phases_scan_each_region_at_scan_velocity(plan):
    v = PARAMS.scan.velocity
    regions = PARAMS.scan.regions()
    assert len(regions) == 8
    vel = np.diff(plan.reference, axis=0) * RATE  # mean velocity over each interval
    for reg in regions:
        idx = np.nonzero((plan.region == reg.index) & (plan.phase == PH["constant"]))[0]
        inner = idx[:-1]  # intervals that start and end in the constant phase
        assert np.allclose(vel[inner, 0], v, rtol=1e-9, atol=0)
        assert np.allclose(vel[inner, 1:], 0.0, atol=1e-12)
        x = plan.reference[idx, 0]
        assert np.allclose(plan.reference[idx, 1], reg.y)
        # the constant phase covers the region (and a run-in before it)
        assert x[0] <= reg.x_start + 1e-12 and abs(x[-1] - reg.x_end) <= v / RATE + 1e-12
        assert x[0] == pytest.approx(reg.x_start - ScanProfile().run_in_s * v, abs=v / RATE)
    # geometry as stage.toml: 8 rows y -0.35 .. 0.35 of one column centred at 0; 1.0 m long
    assert [r.y for r in regions] == pytest.approx([-0.35, -0.25, -0.15, -0.05, 0.05, 0.15, 0.25, 0.35])
    assert [0.5 * (r.x_start + r.x_end) for r in regions] == pytest.approx([0.0] * 8)
    assert all(r.x_end - r.x_start == pytest.approx(1.0) for r in regions)


def test_position_velocity_continuous_and_acceleration_consistent(plan):
    h = 1.0 / RATE
    prof = ScanProfile()
    dx = np.diff(plan.reference, axis=0)
    # position continuous: no jump larger than the fastest step velocity allows
    assert np.max(np.abs(dx)) <= prof.step_velocity * h * (1 + 1e-9)
    # velocity continuous: its change per sample is bounded by the peak acceleration
    ddx = np.diff(dx, axis=0) / h**2
    a_peak = max(1.5 * PARAMS.scan.velocity / prof.accel_time_s, prof.step_acceleration)
    assert np.max(np.abs(ddx)) <= a_peak * (1 + 1e-3)
    assert np.max(np.abs(plan.acceleration)) <= a_peak * (1 + 1e-9)
    # acceleration[k] = mean over [t_k, t_k+1): its running sum is the sampled velocity; at rest at the end
    vel = np.cumsum(plan.acceleration, axis=0) * h  # v(t_k+1)
    const = plan.phase[1:] == PH["constant"]
    assert np.allclose(vel[:-1][const, 0], PARAMS.scan.velocity, atol=1e-9)
    assert np.allclose(vel[-1], 0.0, atol=1e-9)
    # ... and consistent with the second differences of the position (within the jerk term)
    assert np.max(np.abs(ddx - 0.5 * (plan.acceleration[1:-1] + plan.acceleration[:-2]))) < 0.05 * a_peak
    # a ZOH double integrator driven by the mean accelerations matches the sampled velocity exactly and
    # the position within h^2 a_peak / 12 (the jerk term), exactly again wherever the acceleration is 0
    v_before = np.vstack([np.zeros((1, 6)), vel[:-1]])  # v(t_k)
    pos = plan.reference[0] + np.cumsum(h * v_before + 0.5 * h * h * plan.acceleration, axis=0)  # x(t_k+1)
    dev = np.max(np.abs(pos[:-1] - plan.reference[1:]), axis=1)
    err, err_const = float(dev.max()), float(dev[const].max())
    assert err <= h * h * a_peak / 12 * 1.01
    assert err_const < 1e-10  # rounding over ~1e5 steps


def test_last_half_second_windows(plan):
    wins = region_windows(plan, 0.5)
    assert [w[0] for w in wins] == list(range(1, 9))
    for reg, a, b in wins:
        assert b - a == round(0.5 * RATE)
        assert np.all(plan.phase[a:b] == PH["constant"]) and np.all(plan.region[a:b] == reg)
        r = PARAMS.scan.regions()[reg - 1]
        assert r.x_start <= plan.reference[a, 0] and plan.reference[b - 1, 0] <= r.x_end
        assert plan.phase[b] == PH["decelerate"]
    with pytest.raises(ValueError, match="shorter than last_s"):
        region_windows(plan, 5.0)


def test_rate_and_profile_change_the_sampling_not_the_geometry():
    p10 = scan_plan(PARAMS, 10000.0, START)
    p5 = scan_plan(PARAMS, RATE, START)
    assert p10.n == pytest.approx(2 * p5.n, abs=2)
    assert np.allclose(p10.reference[::2][: p5.n], p5.reference[: p10.reference[::2].shape[0]], atol=1e-12)
    with pytest.raises(ValueError, match="leaves the stroke"):
        scan_plan(PARAMS, RATE, START, ScanProfile(run_in_s=1.0))
    with pytest.raises(ValueError, match="accel_time_s"):
        ScanProfile(accel_time_s=0.0)


def test_hold_and_idle_plans():
    exc = np.random.default_rng(1).standard_normal((300, 6)) * 1e-7
    h = hold_plan("frd-x", RATE, START, exc)
    assert h.n == 300 and np.all(h.reference == START) and np.array_equal(h.excitation, exc)
    assert np.all(h.phase == PH["excite"]) and np.all(h.region == 0) and np.all(h.acceleration == 0)
    assert not h.reference.flags.writeable
    i = idle_plan("rest", RATE, START, 0.1)
    assert i.n == 500 and np.all(i.phase == PH["idle"]) and i.duration_s == pytest.approx(0.1)
    with pytest.raises(ValueError, match="excitation must have shape"):
        hold_plan("bad", RATE, START, np.zeros((10, 5)))


def test_plan_validation_names_the_problem():
    n = 4
    z = np.zeros((n, 6))
    ok = dict(
        name="p",
        rate_hz=RATE,
        reference=z,
        acceleration=z,
        excitation=z,
        region=np.zeros(n, int),
        phase=np.zeros(n, int),
    )
    Plan(**ok)
    bad = z.copy()
    bad[2, 3] = np.nan
    with pytest.raises(ValueError, match="excitation is not finite at sample 2, axis 3"):
        Plan(**{**ok, "excitation": bad})
    with pytest.raises(ValueError, match=r"acceleration must have shape \(4, 6\)"):
        Plan(**{**ok, "acceleration": np.zeros((3, 6))})
    with pytest.raises(ValueError, match="phase values"):
        Plan(**{**ok, "phase": np.full(n, len(PHASES))})
    with pytest.raises(ValueError, match="rate_hz"):
        Plan(**{**ok, "rate_hz": 0.0})
