"""Shared helpers for the stage-FMU tests: a session-built FMU and a fast low-level driver.

Import from a test module with::

    from fmu_fixtures import StageSim, stage_fmu  # noqa: F401  (``stage_fmu`` is a fixture)
"""

from __future__ import annotations

import ctypes
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
    fmi2True,
)

from services.stage.fmu_build import build_fmu

FMI2_OK, FMI2_ERROR = 0, 3


@pytest.fixture(scope="session")
def stage_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The stage FMU built once per session into a session-private cache (never under $HOME)."""
    cache = tmp_path_factory.getbasetemp() / "stagehil-cache"
    return build_fmu(out=None, params=None, cache_dir=cache)


_counter = [0]


class StageSim:
    """One instance of the stage FMU driven through fmpy's low-level API (own unzip directory).

    ``real``/``integer``/``boolean``: start values by variable name, set before initialisation.
    Construction leaves the instance in initialisation mode; call ``initialize()``.
    """

    def __init__(
        self,
        fmu_path: Path,
        workdir: Path,
        *,
        real: dict[str, float] | None = None,
        integer: dict[str, int] | None = None,
        boolean: dict[str, bool] | None = None,
        start_time: float = 0.0,
        logging_on: bool = False,
        categories: tuple[str, ...] = (),
    ) -> None:
        _counter[0] += 1
        self.unzip_dir = Path(workdir) / f"fmu-instance-{_counter[0]}"
        with zipfile.ZipFile(fmu_path) as zf:
            zf.extractall(self.unzip_dir)
        self.md = read_model_description(str(self.unzip_dir / "modelDescription.xml"))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.messages: list[tuple[int, str, str]] = []
        self._logger = fmi2CallbackLoggerTYPE(self._log)
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = self._logger
        self.fmu = FMU2Slave(
            guid=self.md.guid,
            unzipDirectory=str(self.unzip_dir),
            modelIdentifier=self.md.coSimulation.modelIdentifier,
            instanceName=f"stage{_counter[0]}",
        )
        self.fmu.instantiate(callbacks=self._callbacks, loggingOn=logging_on)
        if categories:
            arr = (ctypes.c_char_p * len(categories))(*[c.encode() for c in categories])
            self.fmu.dll.fmi2SetDebugLogging(self.fmu.component, fmi2True, len(categories), arr)
        self.dll = self.fmu.dll
        self.c = self.fmu.component
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        self.time = start_time
        self.status_set = FMI2_OK
        for name, value in (real or {}).items():
            self.status_set = max(self.status_set, self.set_real({name: value}))
        if integer:
            vrs = (ctypes.c_uint * len(integer))(*[self.vr[n] for n in integer])
            vals = (ctypes.c_int * len(integer))(*integer.values())
            self.status_set = max(self.status_set, self.dll.fmi2SetInteger(self.c, vrs, len(integer), vals))
        if boolean:
            vrs = (ctypes.c_uint * len(boolean))(*[self.vr[n] for n in boolean])
            vals = (ctypes.c_int * len(boolean))(*[int(b) for b in boolean.values()])
            self.status_set = max(self.status_set, self.dll.fmi2SetBoolean(self.c, vrs, len(boolean), vals))
        names = [f"{g}[{i}]" for g in ("F", "Fd") for i in range(1, 7)]
        self._in_vr = (ctypes.c_uint * 12)(*[self.vr[n] for n in names])
        self._in_val = (ctypes.c_double * 12)()
        self._in_np = np.ctypeslib.as_array(self._in_val)
        names = [f"{g}[{i}]" for g in ("y", "d", "pos") for i in range(1, 7)]
        self._out_vr = (ctypes.c_uint * 18)(*[self.vr[n] for n in names])
        self._out_val = (ctypes.c_double * 18)()
        self._out_np = np.ctypeslib.as_array(self._out_val)

    def _log(self, env, instance, status, category, message) -> None:
        self.messages.append((int(status), (category or b"").decode(), (message or b"").decode()))

    def set_real(self, values: dict[str, float]) -> int:
        """fmi2SetReal by name; returns the raw status."""
        vrs = (ctypes.c_uint * len(values))(*[self.vr[n] for n in values])
        vals = (ctypes.c_double * len(values))(*values.values())
        return self.dll.fmi2SetReal(self.c, vrs, len(values), vals)

    def get_real(self, names: list[str]) -> np.ndarray:
        """fmi2GetReal by name (raises on error)."""
        vrs = (ctypes.c_uint * len(names))(*[self.vr[n] for n in names])
        vals = (ctypes.c_double * len(names))()
        assert self.dll.fmi2GetReal(self.c, vrs, len(names), vals) == FMI2_OK
        return np.array(vals[:])

    def initialize(self) -> int:
        """fmi2ExitInitializationMode; returns the raw status."""
        return self.dll.fmi2ExitInitializationMode(self.c)

    def outputs(self) -> np.ndarray:
        """Current (y, d, pos) as an (18,) array."""
        assert self.dll.fmi2GetReal(self.c, self._out_vr, 18, self._out_val) == FMI2_OK
        return self._out_np.copy()

    def run(
        self,
        h: float | np.ndarray,
        n: int | None = None,
        F: np.ndarray | None = None,
        Fd: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Do n steps of size h (scalar or (n,)) with inputs F, Fd (n, 6) held over each step.

        Returns ``y``, ``d``, ``pos`` (n + 1, 6), including the values before the first step,
        and ``t`` (n + 1,).
        """
        hs = (
            np.broadcast_to(np.asarray(h, dtype=float), (n,)) if n is not None else np.asarray(h, dtype=float)
        )
        n = hs.size
        u = np.zeros((n, 12))
        if F is not None:
            u[:, :6] = F
        if Fd is not None:
            u[:, 6:] = Fd
        out = np.empty((n + 1, 18))
        t = np.empty(n + 1)
        out[0] = self.outputs()
        t[0] = self.time
        do_step, set_real, get_real = self.dll.fmi2DoStep, self.dll.fmi2SetReal, self.dll.fmi2GetReal
        c, in_vr, in_val, in_np = self.c, self._in_vr, self._in_val, self._in_np
        out_vr, out_val, out_np = self._out_vr, self._out_val, self._out_np
        time = t0 = self.time
        uniform = np.all(hs == hs[0])  # then use the grid t0 + k h, as fmpy.simulate_fmu does
        for k in range(n):
            in_np[:] = u[k]
            if set_real(c, in_vr, 12, in_val) != FMI2_OK:
                raise RuntimeError(f"fmi2SetReal failed at step {k}")
            if do_step(c, time, hs[k], fmi2True) != FMI2_OK:
                raise RuntimeError(f"fmi2DoStep failed at step {k}: {self.messages[-3:]}")
            time = t0 + (k + 1) * hs[0] if uniform else time + hs[k]
            if get_real(c, out_vr, 18, out_val) != FMI2_OK:
                raise RuntimeError(f"fmi2GetReal failed at step {k}")
            out[k + 1] = out_np
            t[k + 1] = time
        self.time = time
        return {"y": out[:, 0:6], "d": out[:, 6:12], "pos": out[:, 12:18], "t": t}

    def free(self) -> None:
        """Terminate (if possible) and free the instance."""
        if self.c is not None:
            self.dll.fmi2Terminate(self.c)
            self.fmu.freeInstance()
            self.c = None

    def __enter__(self) -> StageSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.free()


def disturbances(floor: bool = False, ripple: bool = False, cable: bool = False, noise: bool = False) -> dict:
    """Boolean start values switching each generated disturbance source and the noise."""
    return {"floor_on": floor, "ripple_on": ripple, "cable_on": cable, "noise_on": noise}


def tone_inputs(
    n: int, h: float, freqs_hz: list[float], amps: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """(n, 6) sum of cosines (zero-mean velocity for a double integrator) plus small random steps."""
    t = np.arange(n) * h
    u = np.zeros((n, 6))
    for f in freqs_hz:
        ph = rng.uniform(-0.2, 0.2, 6)
        u += amps * np.cos(2 * math.pi * f * t[:, None] + ph)
    return u + 0.05 * amps * rng.standard_normal((n, 6))
