"""The stage FMU, compiled from C and run by fmpy: exactness, determinism, disturbances, API."""

from __future__ import annotations

import ctypes
import dataclasses
import math
import re

import numpy as np
import pytest
import scipy.signal
from fmpy import simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu
from stagehil.stage.fmu_build import fmi2_platform
from stagehil.stage.model import (
    disturbance_wrench,
    load_stage_params,
    plant_state_space,
    stage_fmu_dir,
)

try:
    from tests.fmu_fixtures import FMI2_ERROR, FMI2_OK, StageSim, disturbances, stage_fmu, tone_inputs
except ImportError:  # tests/ is not a package: pytest puts tests/ itself on sys.path
    from fmu_fixtures import FMI2_ERROR, FMI2_OK, StageSim, disturbances, stage_fmu, tone_inputs

__all__ = ["stage_fmu"]  # the fixture

PARAMS = load_stage_params()


def _reference_outputs(
    h: float, F: np.ndarray, Fd: np.ndarray, x0: np.ndarray | None = None, params=PARAMS
) -> np.ndarray:
    """y (n + 1, 6) of the Python reference model, discretised by scipy (ZOH) and run by dlsim."""
    A, B, C, D = plant_state_space(params)
    ad, bd, cd, dd, _ = scipy.signal.cont2discrete((A, B, C, D), h, method="zoh")
    u = np.vstack([np.hstack([F, Fd]), np.zeros((1, 12))])
    _, y, _ = scipy.signal.dlsim((ad, bd, cd, dd, h), u, x0=x0)
    return y


def test_validate_fmu_reports_no_problems(stage_fmu):
    assert validate_fmu(str(stage_fmu)) == []


def test_matches_reference_model_over_1e5_steps(stage_fmu, tmp_path):
    """Disturbances and noise off: FMU == scipy-discretised reference to 1e-9 relative."""
    n, h = 100_000, 1e-4
    rng = np.random.default_rng(3)
    amps = np.array([40.0, 40.0, 10.0, 40.0, 10.0, 10.0])
    F = tone_inputs(n, h, [1.3, 7.0, 33.0, 118.0, 172.0, 268.0, 415.0], amps, rng)
    Fd = tone_inputs(n, h, [2.1, 19.0, 250.0], 0.5 * amps, rng)
    with StageSim(stage_fmu, tmp_path, boolean=disturbances()) as sim:
        assert sim.initialize() == FMI2_OK
        y = sim.run(h, n, F, Fd)["y"]
    y_ref = _reference_outputs(h, F, Fd)
    scale = np.max(np.abs(y_ref), axis=0)
    rel = np.max(np.abs(y - y_ref), axis=0) / scale
    assert np.all(scale > 0)
    assert np.all(rel <= 1e-9), rel


def test_flexible_modes_excited_in_reference_check(stage_fmu, tmp_path):
    """A short burst at a mode: the modal part of y is large and still matches the reference."""
    n, h = 4000, 1e-4
    t = np.arange(n) * h
    F = np.zeros((n, 6))
    F[:, 3] = 50.0 * np.sin(2 * math.pi * 172.0 * t) * (t < 0.05)
    with StageSim(
        stage_fmu, tmp_path, boolean=disturbances(), real={"pos0[4]": 1e-4, "vel0[5]": -2e-5}
    ) as sim:
        assert sim.initialize() == FMI2_OK
        y = sim.run(h, n, F)["y"]
    x0 = np.zeros(PARAMS.n_states)
    x0[3], x0[6 + 4] = 1e-4, -2e-5
    y_ref = _reference_outputs(h, F, np.zeros_like(F), x0)
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-9 * np.max(np.abs(y_ref)))
    # the modes really are in the outputs: a rigid-only reference misses them by far more than 1e-9
    y_rigid = _reference_outputs(
        h, F, np.zeros_like(F), x0[:12], params=dataclasses.replace(PARAMS, modes=())
    )
    assert np.max(np.abs(y - y_rigid)) > 1e-4 * np.max(np.abs(y_ref))


def test_variable_step_size_and_tolerance_keyed_cache(stage_fmu, tmp_path):
    """Step sizes within the tolerance share one discretisation; a new size gets its own."""
    h = 1e-4
    hs = np.concatenate([np.full(50, h), h * (1 + 1e-13) * np.ones(50), np.full(50, 2 * h), np.full(50, h)])
    rng = np.random.default_rng(5)
    F = 20.0 * rng.standard_normal((hs.size, 6))
    with StageSim(
        stage_fmu, tmp_path, boolean=disturbances(), logging_on=True, categories=("logEvents",)
    ) as sim:
        assert sim.initialize() == FMI2_OK
        y = sim.run(hs, None, F)["y"]
        events = [m for _, cat, m in sim.messages if cat == "logEvents" and "discretised" in m]
    assert len(events) == 2, events
    A, B, C, _ = plant_state_space(PARAMS)
    x = np.zeros(A.shape[0])
    y_ref = [C @ x]
    for k, hk in enumerate(hs):
        ad, bd, *_ = scipy.signal.cont2discrete((A, B, C, np.zeros((6, 12))), hk, method="zoh")
        x = ad @ x + bd @ np.concatenate([F[k], np.zeros(6)])
        y_ref.append(C @ x)
    y_ref = np.array(y_ref)
    assert np.max(np.abs(y - y_ref)) <= 1e-9 * np.max(np.abs(y_ref))


def _full_run(stage_fmu, tmp_path, seed: int, n: int = 3000, **kw) -> dict[str, np.ndarray]:
    real = {"pos0[1]": -0.6, "pos0[2]": 0.2, "vel0[1]": 0.5}
    with StageSim(stage_fmu, tmp_path, real=real, integer={"seed": seed}, **kw) as sim:
        assert sim.initialize() == FMI2_OK
        return sim.run(1e-4, n)


def test_same_seed_bitwise_identical_different_seed_different_noise(stage_fmu, tmp_path):
    a = _full_run(stage_fmu, tmp_path, seed=11)
    b = _full_run(stage_fmu, tmp_path, seed=11)
    c = _full_run(stage_fmu, tmp_path, seed=12)
    for key in ("y", "d", "pos"):
        assert np.array_equal(a[key], b[key])
    assert np.all(a["y"] != c["y"])
    # the noise itself differs: noise-only runs, seed 11 vs 12, are uncorrelated
    na = _full_run(stage_fmu, tmp_path, 11, boolean=disturbances(noise=True))
    nb = _full_run(stage_fmu, tmp_path, 12, boolean=disturbances(noise=True))
    clean = _full_run(stage_fmu, tmp_path, 11, boolean=disturbances())
    ea, eb = na["y"] - clean["y"], nb["y"] - clean["y"]
    for j in range(6):
        assert abs(np.corrcoef(ea[:, j], eb[:, j])[0, 1]) < 0.1


def test_sensor_noise_is_white_with_configured_level(stage_fmu, tmp_path):
    n = 20_000
    with StageSim(stage_fmu, tmp_path, boolean=disturbances(noise=True)) as sim:
        assert sim.initialize() == FMI2_OK
        out = sim.run(1e-4, n)
    y = out["y"]
    assert np.all(out["pos"] == 0.0) and np.all(out["d"] == 0.0)
    std = y.std(axis=0)
    np.testing.assert_allclose(std, PARAMS.noise_std, rtol=0.05)
    assert np.all(np.abs(y.mean(axis=0)) < 5 * PARAMS.noise_std / math.sqrt(n))
    for j in range(6):
        lag1 = np.corrcoef(y[:-1, j], y[1:, j])[0, 1]
        assert abs(lag1) < 0.05


def test_generated_disturbance_matches_python_reference(stage_fmu, tmp_path):
    """All sources on, stage moving: the FMU's d equals stagehil.stage.model.disturbance_wrench."""
    seed = 21
    real = {"pos0[1]": -0.9, "pos0[2]": -0.2, "vel0[1]": 0.5, "vel0[2]": 0.01, "dist_scale": 1.7}
    with StageSim(stage_fmu, tmp_path, real=real, integer={"seed": seed}, start_time=3.0) as sim:
        assert sim.initialize() == FMI2_OK
        out = sim.run(1e-3, 3000)
    ref = disturbance_wrench(PARAMS, out["t"], out["pos"][:, 0], out["pos"][:, 1], seed, scale=1.7)
    np.testing.assert_allclose(out["d"], ref, rtol=0, atol=1e-12 * np.max(np.abs(ref)))


def _peak_frequency(sig: np.ndarray, h: float) -> float:
    sig = sig - sig.mean()
    nfft = 64 * sig.size
    spec = np.abs(np.fft.rfft(sig * np.hanning(sig.size), nfft))
    return float(np.fft.rfftfreq(nfft, h)[np.argmax(spec)])


def test_ripple_frequency_equals_velocity_over_period(stage_fmu, tmp_path):
    h, n, v = 1e-3, 2000, 0.5
    real = {"pos0[1]": -0.5, "vel0[1]": v}
    with StageSim(stage_fmu, tmp_path, real=real, boolean=disturbances(ripple=True)) as sim:
        assert sim.initialize() == FMI2_OK
        rip = sim.run(h, n)
    with StageSim(stage_fmu, tmp_path, real=real, boolean=disturbances()) as sim:
        assert sim.initialize() == FMI2_OK
        free = sim.run(h, n)
    expected = v / PARAMS.disturbance.ripple.period_m
    assert 1.0 <= expected <= 20.0
    assert abs(_peak_frequency(rip["d"][:, 0], h) - expected) < 0.02
    # ... and the stage really feels it: the ripple-induced acceleration seen in the measured x
    accel = np.diff(rip["y"][:, 0] - free["y"][:, 0], 2) / h**2
    assert abs(_peak_frequency(accel, h) - expected) < 0.05


def _region_run(stage_fmu, tmp_path, region, start_time: float, **sources) -> dict[str, np.ndarray]:
    v, h = PARAMS.scan.velocity, 1e-3
    n = round((region.x_end - region.x_start) / v / h)
    real = {"pos0[1]": region.x_start, "pos0[2]": region.y, "vel0[1]": v}
    with StageSim(
        stage_fmu, tmp_path, real=real, boolean=disturbances(**sources), start_time=start_time
    ) as sim:
        assert sim.initialize() == FMI2_OK
        return sim.run(h, n)


def test_disturbance_differs_between_regions_and_repeats_scan_after_scan(stage_fmu, tmp_path):
    regions = PARAMS.scan.regions()
    assert len(regions) == 8
    h = 1e-3
    spectra = []
    for region in regions:
        first = _region_run(stage_fmu, tmp_path, region, 0.0, ripple=True, cable=True)
        again = _region_run(stage_fmu, tmp_path, region, 47.3, ripple=True, cable=True)
        assert np.array_equal(first["d"], again["d"])  # position-locked: repeats every scan
        assert np.all(np.abs(first["pos"][:, 0] - region.x_start) <= region.x_end - region.x_start + 0.01)
        d = scipy.signal.detrend(first["d"], axis=0, type="linear")
        f = np.fft.rfftfreq(d.shape[0], h)
        mag = np.abs(np.fft.rfft(d * np.hanning(d.shape[0])[:, None], axis=0))
        band = (f >= 1.0) & (f <= 20.0)
        assert np.sum(mag[band] ** 2) > 0.9 * np.sum(mag[1:] ** 2)  # content in the design band
        spectra.append(mag[band])
    spectra = np.array(spectra)  # (8, n_band, 6)
    # the regions share their x range (8 rows of one column, stage.toml [scan]); neighbouring rows,
    # 0.1 m apart, differ least (4.8 % for rows 1 and 2); the floor vibration, time-locked, adds more
    for i in range(8):
        for j in range(i + 1, 8):
            diff = np.linalg.norm(spectra[i] - spectra[j]) / np.linalg.norm(spectra[i])
            assert diff > 0.03 * (j - i), (i + 1, j + 1, diff)


def test_floor_vibration_frequencies_and_seeded_phases(stage_fmu, tmp_path):
    h, n = 1e-3, 10_000
    runs = {}
    for seed in (1, 2):
        with StageSim(stage_fmu, tmp_path, boolean=disturbances(floor=True), integer={"seed": seed}) as sim:
            assert sim.initialize() == FMI2_OK
            runs[seed] = sim.run(h, n)["d"]
    f = np.fft.rfftfreq(n + 1, h)
    mag = np.abs(np.fft.rfft(runs[1][:, 3] * np.hanning(n + 1)))
    top = np.sort(f[np.argsort(mag)[-40:]])
    for ff in PARAMS.disturbance.floor.freq_hz:
        assert 1.0 <= ff <= 20.0
        assert np.min(np.abs(top - ff)) < 0.2
    assert not np.allclose(runs[1], runs[2])
    np.testing.assert_allclose(runs[1].std(axis=0), runs[2].std(axis=0), rtol=0.2)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("mass", -420.0),
        ("mode_damping[2]", 0.0),
        ("inertia[2]", math.nan),
        ("mode_freq[1]", -5.0),
        ("noise_std[3]", -1e-9),
        ("ripple_period", 0.0),
        ("cog_offset[1]", math.inf),
    ],
)
def test_bad_parameters_rejected_at_initialization(stage_fmu, tmp_path, name, value):
    with StageSim(stage_fmu, tmp_path, real={name: value}) as sim:
        assert sim.status_set == FMI2_OK
        assert sim.initialize() == FMI2_ERROR
        errors = [m for status, _, m in sim.messages if status == FMI2_ERROR]
        assert any(name in m for m in errors), sim.messages
        assert sim.dll.fmi2DoStep(sim.c, 0.0, 1e-4, 1) == FMI2_ERROR
        assert sim.dll.fmi2Reset(sim.c) == FMI2_OK  # recoverable: back to defaults
        sim.fmu.setupExperiment(startTime=0.0)
        sim.fmu.enterInitializationMode()
        assert sim.initialize() == FMI2_OK


def test_bad_parameter_through_simulate_fmu(stage_fmu):
    with pytest.raises(FMICallException, match="fmi2ExitInitializationMode"):
        simulate_fmu(
            str(stage_fmu), stop_time=0.01, step_size=1e-4, start_values={"mass": -1.0}, validate=False
        )


def test_mass_matrix_not_positive_definite_rejected(stage_fmu, tmp_path):
    with StageSim(stage_fmu, tmp_path, real={"inertia[1]": 1e-9, "cog_offset[2]": 0.0, "mass": 1.0}) as sim:
        assert sim.initialize() == FMI2_OK  # tiny but valid
    with StageSim(stage_fmu, tmp_path, real={"inertia[3]": -1e-3}) as sim:
        assert sim.initialize() == FMI2_ERROR
        assert any("inertia[3]" in m for _, _, m in sim.messages)


def test_setting_rules(stage_fmu, tmp_path):
    with StageSim(stage_fmu, tmp_path) as sim:
        assert sim.set_real({"y[1]": 1.0}) == FMI2_ERROR  # outputs are not settable
        assert sim.initialize() == FMI2_OK
        assert sim.set_real({"mass": 400.0}) == FMI2_ERROR  # fixed after initialisation
        assert sim.set_real({"F[1]": math.nan}) == FMI2_ERROR  # non-finite input
        assert sim.set_real({"dist_scale": 0.0}) == FMI2_OK  # tunable
        out = sim.run(1e-4, 3)
        assert np.all(out["d"][1:] == 0.0)
        assert not sim.messages or all(status == FMI2_ERROR for status, _, _ in sim.messages)


@pytest.mark.parametrize("name", ["Fd[1]", "F[4]"])
def test_overflowing_step_is_an_error_at_once(stage_fmu, tmp_path, name):
    """A finite but huge input makes the state overflow: that very step fails (fmi2Error, a logged
    message naming the step time) and the instance is in the error phase: no further steps."""
    h = 1e-4
    with StageSim(stage_fmu, tmp_path) as sim:
        assert sim.initialize() == FMI2_OK
        sim.run(h, 5)
        t = sim.time
        assert sim.set_real({name: 1e308}) == FMI2_OK  # finite: accepted as an input
        before = len(sim.messages)
        assert sim.dll.fmi2DoStep(sim.c, t, h, 1) == FMI2_ERROR
        errors = [m for status, _, m in sim.messages[before:] if status == FMI2_ERROR]
        assert errors and "not finite" in errors[0] and f"t = {t:.17g}" in errors[0], sim.messages
        assert sim.set_real({name: 0.0}) == FMI2_ERROR  # error phase: nothing settable
        for _ in range(2):  # further steps are refused cleanly, whatever the time
            assert sim.dll.fmi2DoStep(sim.c, t + h, h, 1) == FMI2_ERROR
        assert sim.dll.fmi2Terminate(sim.c) == FMI2_OK
        assert sim.dll.fmi2Reset(sim.c) == FMI2_OK  # recoverable: back to defaults
        sim.fmu.setupExperiment(startTime=0.0)
        sim.fmu.enterInitializationMode()
        assert sim.initialize() == FMI2_OK
        sim.time = 0.0
        assert np.all(np.isfinite(sim.run(h, 3)["y"]))


def test_get_set_and_serialize_fmu_state(stage_fmu, tmp_path):
    with StageSim(stage_fmu, tmp_path, real={"vel0[1]": 0.5, "pos0[1]": -0.5}) as sim:
        assert sim.initialize() == FMI2_OK
        rng = np.random.default_rng(0)
        F = 10.0 * rng.standard_normal((200, 6))
        sim.run(1e-4, 100, F[:100])
        t_saved = sim.time
        state = ctypes.c_void_p()
        assert sim.dll.fmi2GetFMUstate(sim.c, ctypes.byref(state)) == FMI2_OK
        first = sim.run(1e-4, 100, F[100:])
        # restore the in-memory state: identical continuation (PRNG included)
        assert sim.dll.fmi2SetFMUstate(sim.c, state) == FMI2_OK
        sim.time = t_saved
        second = sim.run(1e-4, 100, F[100:])
        # serialise, round-trip through bytes, restore
        size = ctypes.c_size_t()
        assert sim.dll.fmi2SerializedFMUstateSize(sim.c, state, ctypes.byref(size)) == FMI2_OK
        buf = (ctypes.c_char * size.value)()
        assert sim.dll.fmi2SerializeFMUstate(sim.c, state, buf, size) == FMI2_OK
        blob = bytes(buf)
        assert sim.dll.fmi2FreeFMUstate(sim.c, ctypes.byref(state)) == FMI2_OK
        restored = ctypes.c_void_p()
        assert sim.dll.fmi2DeSerializeFMUstate(sim.c, blob, len(blob), ctypes.byref(restored)) == FMI2_OK
        assert sim.dll.fmi2SetFMUstate(sim.c, restored) == FMI2_OK
        sim.time = t_saved
        third = sim.run(1e-4, 100, F[100:])
        assert sim.dll.fmi2FreeFMUstate(sim.c, ctypes.byref(restored)) == FMI2_OK
        bad = b"x" * len(blob)
        assert sim.dll.fmi2DeSerializeFMUstate(sim.c, bad, len(bad), ctypes.byref(restored)) == FMI2_ERROR
    for key in ("y", "d", "pos"):
        assert np.array_equal(first[key], second[key])
        assert np.array_equal(first[key], third[key])


def test_reset_reproduces_the_run(stage_fmu, tmp_path):
    with StageSim(stage_fmu, tmp_path, integer={"seed": 5}) as sim:
        assert sim.initialize() == FMI2_OK
        a = sim.run(1e-4, 500)
        assert sim.dll.fmi2Reset(sim.c) == FMI2_OK
        sim.fmu.setupExperiment(startTime=0.0)
        sim.fmu.enterInitializationMode()
        assert (
            sim.dll.fmi2SetInteger(sim.c, (ctypes.c_uint * 1)(sim.vr["seed"]), 1, (ctypes.c_int * 1)(5)) == 0
        )
        assert sim.initialize() == FMI2_OK
        sim.time = 0.0
        b = sim.run(1e-4, 500)
    assert np.array_equal(a["y"], b["y"])


def _fmi2_function_names() -> list[str]:
    text = (stage_fmu_dir() / "vendor" / "fmi2" / "fmi2Functions.h").read_text()
    return re.findall(r"FMI2_Export\s+fmi2\w+TYPE\s+(fmi2\w+);", text)


def test_every_fmi2_function_exported_unsupported_return_error(stage_fmu, tmp_path):
    names = _fmi2_function_names()
    assert len(names) == 44
    with StageSim(stage_fmu, tmp_path) as sim:
        for name in names:
            assert hasattr(sim.dll, name), name
        c = sim.c
        assert sim.initialize() == FMI2_OK
        raw = ctypes.CDLL(str(sim.unzip_dir / "binaries" / fmi2_platform() / "stage.so"))
        dummy = (ctypes.c_double * 8)()
        vrs = (ctypes.c_uint * 1)(0)
        orders = (ctypes.c_int * 1)(1)
        calls = {
            "fmi2GetDirectionalDerivative": (c, vrs, 1, vrs, 1, dummy, dummy),
            "fmi2SetRealInputDerivatives": (c, vrs, 1, orders, dummy),
            "fmi2GetRealOutputDerivatives": (c, vrs, 1, orders, dummy),
            "fmi2CancelStep": (c,),
            "fmi2EnterEventMode": (c,),
            "fmi2NewDiscreteStates": (c, dummy),
            "fmi2EnterContinuousTimeMode": (c,),
            "fmi2CompletedIntegratorStep": (c, 1, dummy, dummy),
            "fmi2SetTime": (c, ctypes.c_double(0.0)),
            "fmi2SetContinuousStates": (c, dummy, 1),
            "fmi2GetDerivatives": (c, dummy, 1),
            "fmi2GetEventIndicators": (c, dummy, 0),
            "fmi2GetContinuousStates": (c, dummy, 1),
            "fmi2GetNominalsOfContinuousStates": (c, dummy, 1),
            "fmi2GetIntegerStatus": (c, 0, dummy),
            "fmi2GetStringStatus": (c, 0, dummy),
            "fmi2GetString": (c, vrs, 1, dummy),
        }
        for name, args in calls.items():
            fn = getattr(raw, name)
            fn.restype = ctypes.c_int
            assert fn(ctypes.c_void_p(c), *args[1:]) == FMI2_ERROR, name
        t = ctypes.c_double()
        sim.run(1e-4, 3)
        assert (
            raw.fmi2GetRealStatus(ctypes.c_void_p(c), 2, ctypes.byref(t)) == FMI2_OK
        )  # last successful time
        assert t.value == pytest.approx(3e-4, rel=1e-12)


def test_logging_only_when_enabled(stage_fmu, tmp_path):
    with StageSim(stage_fmu, tmp_path, logging_on=False) as sim:
        assert sim.initialize() == FMI2_OK
        sim.run(1e-4, 10)
        assert sim.messages == []
    with StageSim(stage_fmu, tmp_path, logging_on=True) as sim:
        assert sim.initialize() == FMI2_OK
        sim.run(1e-4, 10)
        assert any(cat == "logEvents" for _, cat, _ in sim.messages)
