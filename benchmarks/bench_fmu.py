"""Microseconds per step of the stage FMU through fmpy's low-level API.

Usage: ``python benchmarks/bench_fmu.py [--steps N] [--step-size H]``

Builds the FMU (cached), loads it with fmpy from its own unzip directory and times loops of raw
``fmi2SetReal`` (the 6 forces F) + ``fmi2DoStep`` + ``fmi2GetReal`` (the 6 measured y) with the full
model (all disturbances and sensor noise on), checking every status code.
"""

from __future__ import annotations

import argparse
import ctypes
import tempfile
import time
import zipfile
from pathlib import Path

from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave, fmi2True
from stagehil.stage.fmu_build import build_fmu


def _bench(fmu_path: Path, steps: int, h: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="stagehil-bench-") as tmp:
        with zipfile.ZipFile(fmu_path) as zf:
            zf.extractall(tmp)
        md = read_model_description(str(Path(tmp) / "modelDescription.xml"))
        vr = {v.name: v.valueReference for v in md.modelVariables}
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=tmp, modelIdentifier=md.coSimulation.modelIdentifier)
        fmu.instantiate(loggingOn=False)
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([vr["pos0[1]"], vr["vel0[1]"]], [-0.6, 0.5])
        fmu.exitInitializationMode()
        dll, c = fmu.dll, fmu.component
        do_step, set_real, get_real = dll.fmi2DoStep, dll.fmi2SetReal, dll.fmi2GetReal
        f_vr = (ctypes.c_uint * 6)(*[vr[f"F[{i}]"] for i in range(1, 7)])
        y_vr = (ctypes.c_uint * 6)(*[vr[f"y[{i}]"] for i in range(1, 7)])
        f_val = (ctypes.c_double * 6)(1.0, -2.0, 0.1, 3.0, 0.05, -0.02)
        y_val = (ctypes.c_double * 6)()
        t = 0.0
        results = {}

        t0 = time.perf_counter()
        for k in range(steps):
            if do_step(c, t, h, fmi2True) != 0:
                raise RuntimeError(f"fmi2DoStep failed at step {k}")
            t = (k + 1) * h
        results["fmi2DoStep only"] = (time.perf_counter() - t0) / steps * 1e6

        base = t
        t0 = time.perf_counter()
        for k in range(steps):
            if set_real(c, f_vr, 6, f_val) != 0:
                raise RuntimeError(f"fmi2SetReal failed at step {k}")
            if do_step(c, t, h, fmi2True) != 0:
                raise RuntimeError(f"fmi2DoStep failed at step {k}")
            if get_real(c, y_vr, 6, y_val) != 0:
                raise RuntimeError(f"fmi2GetReal failed at step {k}")
            t = base + (k + 1) * h
        results["fmi2SetReal(F) + fmi2DoStep + fmi2GetReal(y)"] = (time.perf_counter() - t0) / steps * 1e6

        t0 = time.perf_counter()
        for _ in range(steps):
            if get_real(c, y_vr, 6, y_val) != 0:
                raise RuntimeError("fmi2GetReal failed")
        results["ctypes call overhead (fmi2GetReal alone)"] = (time.perf_counter() - t0) / steps * 1e6

        fmu.terminate()
        fmu.freeInstance()
    return results


def main() -> None:
    """Print microseconds per step for the full stage model."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--step-size", type=float, default=1e-4)
    args = ap.parse_args()
    fmu_path = build_fmu()
    md = read_model_description(str(fmu_path))
    n_states = sum(1 for v in md.modelVariables if v.name.startswith("mode_freq")) * 2 + 12
    print(f"stage FMU {fmu_path} ({n_states} states, all disturbances and noise on)")
    print(f"h = {args.step_size:g} s, {args.steps} steps per loop")
    for name, us in _bench(fmu_path, args.steps, args.step_size).items():
        print(f"  {name:48s} {us:6.2f} us/step")


if __name__ == "__main__":
    main()
