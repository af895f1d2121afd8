"""Scan and hold plans: geometry from stage.toml, labels, continuity, settled windows."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from stagehil.axes import AXES
from stagehil.bus import PHASES
from stagehil.multisine import MultisineSpec, Timing
from stagehil.stage.model import load_stage_params
from stagehil.stage.trajectory import (
    SYNC_SETTLE_S,
    ExcitationPlan,
    Plan,
    ScanProfile,
    concatenate,
    disturbance_period_s,
    hold_plan,
    idle_plan,
    region_windows,
    scan_plan,
    synchronized_scan_plan,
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


# --- plans generated incrementally (what a queued experiment holds) -------------------------------


def _eager_synchronized_scan(start: np.ndarray, t_now: float, period_s: float) -> Plan:
    """The synchronized scan composed from whole array plans (the way it was built before it was
    generated on demand): approach + idle hold + regions, each sampled whole."""
    import dataclasses
    import math

    approach = scan_plan(PARAMS, RATE, start)
    first = int(np.argmax(approach.phase == PH["accelerate"]))
    home = approach.reference[first]
    whole = scan_plan(PARAMS, RATE, home)
    r_first = int(np.argmax(whole.phase == PH["accelerate"]))
    fields = ("reference", "acceleration", "excitation", "region", "phase")
    regions = Plan("r", RATE, *(getattr(whole, f)[r_first:] for f in fields))
    steps = round(period_s * RATE)
    wait = (-(round(t_now * RATE) + first)) % steps
    settle = round(SYNC_SETTLE_S * RATE)
    if wait < settle:
        wait += steps * math.ceil((settle - wait) / steps)
    head = Plan("a", RATE, *(getattr(approach, f)[:first] for f in fields))
    plan = concatenate("scan", [head, idle_plan("s", RATE, home, wait / RATE), regions])
    return dataclasses.replace(plan, filter_from=plan.n - regions.n)


@pytest.mark.parametrize("t_now", [0.0, 3.2106, 17.0])
def test_synchronized_scan_generated_on_demand_equals_the_whole_arrays(t_now):
    period = disturbance_period_s(PARAMS)
    lazy = synchronized_scan_plan(PARAMS, RATE, START, t_now, period)
    eager = _eager_synchronized_scan(START, t_now, period)
    assert (lazy.n, lazy.filter_from) == (eager.n, eager.filter_from)
    fields = ("reference", "acceleration", "excitation", "region", "phase")
    whole = lazy.materialize()
    for f in fields:  # bit for bit: the same arithmetic per sample
        assert np.array_equal(getattr(whole, f), getattr(eager, f)), f
    for k0 in range(0, lazy.n, 7919):  # blocks of a prime length, across the pieces' borders
        c = lazy.chunk(k0, min(lazy.n, k0 + 7919))
        for f in fields:
            assert np.array_equal(getattr(c, f), getattr(eager, f)[k0 : k0 + 7919]), (f, k0)
    assert np.array_equal(lazy.end_position, eager.reference[-1])
    assert lazy.nbytes < 16_000 < eager.nbytes / 1000  # kilobytes instead of ~30 MB


def test_excitation_plan_cuts_spec_signal_sample_for_sample():
    rng = np.random.default_rng(3)
    lines = np.arange(1, 40)
    spec = MultisineSpec(
        Timing(RATE, 1000, periods=3, transient_periods=1),
        lines,
        rng.uniform(0, 1e-6, (2, lines.size)),
        rng.uniform(-np.pi, np.pi, (2, lines.size)),
        ("theta_z", "x"),
    )
    plan = ExcitationPlan("e", RATE, START, spec, (2, 0))
    expected = np.zeros((spec.n_samples, 6))
    expected[:, [2, 0]] = spec.signal()
    got = np.concatenate([plan.chunk(k, min(plan.n, k + 613)).excitation for k in range(0, plan.n, 613)])
    assert np.array_equal(got, expected)  # tolerance 0: cut from the same period
    whole = plan.materialize()
    assert np.all(whole.reference == START) and np.all(whole.phase == PH["excite"]) and not whole.region.any()
    assert np.array_equal(plan.end_position, START) and plan.n == 4000


def test_a_queued_ten_minute_excitation_holds_kilobytes():
    lines = np.arange(1, 200)
    spec = MultisineSpec(Timing(RATE, 10000, periods=299, transient_periods=1), lines,
                         np.full((6, lines.size), 1e-7), np.zeros((6, lines.size)), tuple(AXES))
    plan = ExcitationPlan("long", RATE, START, spec, tuple(range(6)))
    assert plan.duration_s == 600.0
    assert plan.nbytes < 25_000  # the spec: 6 x 199 amplitudes and phases (an array plan: ~500 MB)
    plan.chunk(0, 50)
    assert plan.nbytes < 25_000 + 10000 * 6 * 8  # running: plus one period


def test_chunk_ranges_are_checked():
    plan = hold_plan("h", RATE, START, np.zeros((10, 6)))
    for a, b in ((0, 0), (-1, 3), (5, 11)):
        with pytest.raises(ValueError, match=r"chunk \[.*\) is not a non-empty range within \[0, 10\)"):
            plan.chunk(a, b)
