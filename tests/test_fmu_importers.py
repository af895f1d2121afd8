"""The stage FMU under two independent FMI importers: fmpy.simulate_fmu and libcosim (libcosimpy)."""

from __future__ import annotations

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu

try:
    from tests.fmu_fixtures import stage_fmu
except ImportError:  # tests/ is not a package: pytest puts tests/ itself on sys.path
    from fmu_fixtures import stage_fmu

__all__ = ["stage_fmu"]  # the fixture

pytestmark = pytest.mark.slow  # runs the FMU under a second importer (libcosim)

STEP = 1e-4
N_STEPS = 2000
START = {"pos0[1]": -0.6, "pos0[2]": 0.2, "vel0[1]": 0.5, "dist_scale": 1.3}
SEED = 7
OUTPUTS = [f"{g}[{i}]" for g in ("y", "d") for i in range(1, 7)]


def _run_fmpy(fmu) -> np.ndarray:
    res = simulate_fmu(
        str(fmu),
        start_time=0.0,
        stop_time=N_STEPS * STEP,
        step_size=STEP,
        output_interval=STEP,
        start_values={**START, "seed": SEED},
        output=OUTPUTS,
        fmi_call_logger=None,
    )
    return np.column_stack([res[name] for name in OUTPUTS])


def _run_libcosim(fmu, tmp_path, monkeypatch) -> np.ndarray:
    libcosim = pytest.importorskip("libcosimpy")
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    assert libcosim is not None
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # libcosim unpacks FMUs under the temp directory
    log_output_level(CosimLogLevel.WARNING)
    vr = {v.name: v.valueReference for v in read_model_description(str(fmu)).modelVariables}
    step_ns = round(STEP * 1e9)
    execution = CosimExecution.from_step_size(step_size=step_ns)
    index = execution.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(fmu), instance_name="stage"))
    observer = CosimObserver.create_time_series()
    execution.add_observer(observer=observer)
    for name, value in START.items():
        assert execution.real_initial_value(index, vr[name], value)
    assert execution.integer_initial_value(index, vr["seed"], SEED)
    for name in OUTPUTS:
        observer.start_time_series(index, vr[name], CosimVariableType.REAL)
    # the time-series observer records the values at the start of each step: run one step more
    assert execution.simulate_until(target_time=(N_STEPS + 1) * step_ns)
    cols = []
    for name in OUTPUTS:
        times, steps, values = (
            list(a)[: N_STEPS + 1]
            for a in observer.time_series_real_samples(
                index, vr[name], from_step=0, sample_count=N_STEPS + 100
            )
        )
        assert list(steps) == list(range(N_STEPS + 1))
        assert list(times) == [k * step_ns for k in range(N_STEPS + 1)]
        cols.append(values)
    return np.column_stack(cols)


def test_fmpy_and_libcosim_give_identical_outputs(stage_fmu, tmp_path, monkeypatch):
    """All disturbances and noise on, same seed: both importers see the same trajectories."""
    a = _run_fmpy(stage_fmu)
    b = _run_libcosim(stage_fmu, tmp_path, monkeypatch)
    assert a.shape == b.shape == (N_STEPS + 1, len(OUTPUTS))
    scale = np.max(np.abs(a), axis=0)
    assert np.all(scale > 0)
    # identical up to the importers' different rounding of the communication time points
    assert np.all(np.max(np.abs(a - b), axis=0) <= 1e-12 * scale), np.max(np.abs(a - b), axis=0) / scale
    print("bit-identical columns:", int(np.sum(np.all(a == b, axis=0))), "of", a.shape[1])
