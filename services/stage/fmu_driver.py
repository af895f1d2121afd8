"""A fast driver of the stage FMU through fmpy's low-level FMI 2.0 calls.

One :class:`StageFmu` is one FMU instance with its own unzip directory. fmpy's call logger is off;
the FMU's logger callback collects messages in ``messages`` (errors are always logged by the FMU,
debug messages only with ``logging_on``). Every call's status is checked: anything but ``fmi2OK``
raises :class:`FmuError` naming the call, the step and the FMU's last messages.

For tight loops, :attr:`StageFmu.fast` gives ctypes functions whose array arguments are plain
addresses (``int``), so values can be read into / written from preallocated numpy buffers without
creating ctypes objects per call (about 3 us per ``SetReal + DoStep + GetReal`` on this machine).
"""

from __future__ import annotations

import ctypes
import itertools
import os
import shutil
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2True

FMI2_OK, FMI2_WARNING, FMI2_DISCARD, FMI2_ERROR, FMI2_FATAL, FMI2_PENDING = range(6)
STATUS_NAMES = ("fmi2OK", "fmi2Warning", "fmi2Discard", "fmi2Error", "fmi2Fatal", "fmi2Pending")
AXIS_VARS = tuple(range(1, 7))

_counter = itertools.count(1)


class FmuError(RuntimeError):
    """An FMI call returned a status other than ``fmi2OK``."""


@dataclass(frozen=True)
class FastCalls:
    """Raw ctypes entry points with address arguments (see module docstring).

    ``get_real(c, vr_addr, n, value_addr)``, ``set_real(c, vr_addr, n, value_addr)`` and
    ``do_step(c, t, h, no_set_prior)`` return the raw FMI status (int).
    """

    component: ctypes.c_void_p
    get_real: Callable[..., int]
    set_real: Callable[..., int]
    do_step: Callable[..., int]


def status_name(status: int) -> str:
    """``fmi2OK`` ... for a raw status (or ``status <n>``)."""
    return STATUS_NAMES[status] if 0 <= status < len(STATUS_NAMES) else f"status {status}"


class StageFmu:
    """One instance of the stage FMU (own unzip directory under ``workdir``).

    ``real``/``integer``/``boolean``: start values by variable name, set in initialisation mode.
    The instance is left in initialisation mode; call :meth:`initialize`. ``strict``: raise on a
    failing start value (else its status is kept in ``status_set``).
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
        strict: bool = True,
    ) -> None:
        n = next(_counter)
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        self.unzip_dir = Path(tempfile.mkdtemp(prefix=f"fmu-instance-{n}-", dir=workdir))
        self.c = None
        try:
            self._open(fmu_path, n, real, integer, boolean, start_time, logging_on, categories, strict)
        except BaseException:
            self.free()
            shutil.rmtree(self.unzip_dir, ignore_errors=True)
            raise

    def _open(self, fmu_path, n, real, integer, boolean, start_time, logging_on, categories, strict) -> None:
        with zipfile.ZipFile(fmu_path) as zf:
            zf.extractall(self.unzip_dir)
        self.md = read_model_description(str(self.unzip_dir / "modelDescription.xml"))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.messages: list[tuple[int, str, str]] = []
        self._reported = 0  # messages already attached to an FmuError
        self._logger = fmi2CallbackLoggerTYPE(self._log)
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = self._logger
        self.fmu = FMU2Slave(
            guid=self.md.guid,
            unzipDirectory=str(self.unzip_dir),
            modelIdentifier=self.md.coSimulation.modelIdentifier,
            instanceName=f"stage-{os.getpid()}-{n}",
            fmiCallLogger=None,
        )
        self.fmu.instantiate(callbacks=self._callbacks, loggingOn=logging_on)
        self.dll = self.fmu.dll
        self.c = self.fmu.component
        if categories:
            arr = (ctypes.c_char_p * len(categories))(*[c.encode() for c in categories])
            status = self.dll.fmi2SetDebugLogging(self.c, fmi2True, len(categories), arr)
            self._check(status, "fmi2SetDebugLogging")
        self._check(self.dll.fmi2SetupExperiment(self.c, 0, 0.0, start_time, 0, 0.0), "fmi2SetupExperiment")
        self._check(self.dll.fmi2EnterInitializationMode(self.c), "fmi2EnterInitializationMode")
        self.time = float(start_time)
        status = FMI2_OK
        for name, value in (real or {}).items():
            status = max(status, self.set_real_status({name: value}))
        if integer:
            vrs = (ctypes.c_uint * len(integer))(*[self._vr(n) for n in integer])
            vals = (ctypes.c_int * len(integer))(*integer.values())
            status = max(status, self.dll.fmi2SetInteger(self.c, vrs, len(integer), vals))
        if boolean:
            vrs = (ctypes.c_uint * len(boolean))(*[self._vr(n) for n in boolean])
            vals = (ctypes.c_int * len(boolean))(*[int(b) for b in boolean.values()])
            status = max(status, self.dll.fmi2SetBoolean(self.c, vrs, len(boolean), vals))
        self.status_set = status
        if strict:
            self._check(status, "setting start values")
        names = [f"{g}[{i}]" for g in ("F", "Fd") for i in AXIS_VARS]
        self._in_vr = (ctypes.c_uint * 12)(*[self.vr[n] for n in names])
        self._in_val = (ctypes.c_double * 12)()
        self._in_np = np.ctypeslib.as_array(self._in_val)
        names = [f"{g}[{i}]" for g in ("y", "d", "pos") for i in AXIS_VARS]
        self._out_vr = (ctypes.c_uint * 18)(*[self.vr[n] for n in names])
        self._out_val = (ctypes.c_double * 18)()
        self._out_np = np.ctypeslib.as_array(self._out_val)
        addr = ctypes.c_void_p
        proto_rw = ctypes.CFUNCTYPE(ctypes.c_int, addr, addr, ctypes.c_size_t, addr)
        proto_step = ctypes.CFUNCTYPE(ctypes.c_int, addr, ctypes.c_double, ctypes.c_double, ctypes.c_int)
        self.fast = FastCalls(
            component=self.c,
            get_real=proto_rw(("fmi2GetReal", self.dll)),
            set_real=proto_rw(("fmi2SetReal", self.dll)),
            do_step=proto_step(("fmi2DoStep", self.dll)),
        )

    # --- helpers -------------------------------------------------------------------------------

    def _vr(self, name: str) -> int:
        try:
            return self.vr[name]
        except KeyError:
            raise ValueError(f"the stage FMU has no variable {name!r}") from None

    def _log(self, env, instance, status, category, message) -> None:
        self.messages.append((int(status), (category or b"").decode(), (message or b"").decode()))

    def error(self, status: int, what: str) -> FmuError:
        """The :class:`FmuError` for a failed call ``what`` (with the FMU's last error messages)."""
        recent = [m for s, _, m in self.messages[self._reported :] if s >= FMI2_WARNING][-5:]
        self._reported = len(self.messages)
        detail = f": {'; '.join(recent)}" if recent else ""
        return FmuError(f"stage FMU: {what} returned {status_name(status)}{detail}")

    def _check(self, status: int, what: str) -> None:
        if status != FMI2_OK:
            raise self.error(status, what)

    def vrs(self, names: list[str]) -> ctypes.Array:
        """A ``c_uint`` array of the value references of ``names``."""
        return (ctypes.c_uint * len(names))(*[self._vr(n) for n in names])

    # --- FMI calls -----------------------------------------------------------------------------

    def set_real_status(self, values: dict[str, float]) -> int:
        """fmi2SetReal by name; returns the raw status."""
        vrs = self.vrs(list(values))
        vals = (ctypes.c_double * len(values))(*values.values())
        return self.dll.fmi2SetReal(self.c, vrs, len(values), vals)

    def set_real(self, values: dict[str, float]) -> None:
        """fmi2SetReal by name (raises :class:`FmuError`)."""
        self._check(self.set_real_status(values), f"fmi2SetReal({', '.join(values)})")

    def get_real(self, names: list[str]) -> np.ndarray:
        """fmi2GetReal by name -> (len(names),) (raises :class:`FmuError`)."""
        vals = (ctypes.c_double * len(names))()
        self._check(self.dll.fmi2GetReal(self.c, self.vrs(names), len(names), vals), "fmi2GetReal")
        return np.array(vals[:])

    def exit_initialization_status(self) -> int:
        """fmi2ExitInitializationMode; returns the raw status."""
        return self.dll.fmi2ExitInitializationMode(self.c)

    def initialize(self) -> None:
        """fmi2ExitInitializationMode (raises :class:`FmuError`, e.g. on a rejected parameter)."""
        self._check(self.exit_initialization_status(), "fmi2ExitInitializationMode")

    def outputs(self) -> np.ndarray:
        """Current ``(y, d, pos)`` as an (18,) array."""
        self._check(self.dll.fmi2GetReal(self.c, self._out_vr, 18, self._out_val), "fmi2GetReal")
        return self._out_np.copy()

    def do_step(self, h: float) -> None:
        """One fmi2DoStep of size ``h`` (s) from ``self.time``."""
        self._check(self.dll.fmi2DoStep(self.c, self.time, h, fmi2True), f"fmi2DoStep(t = {self.time:.9g})")
        self.time += h

    def run(
        self,
        h: float | np.ndarray,
        n: int | None = None,
        F: np.ndarray | None = None,
        Fd: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Open loop: n steps of size h (scalar or (n,)) with inputs F, Fd (n, 6) held over each step.

        Returns ``y``, ``d``, ``pos`` (n + 1, 6), including the values before the first step, and
        ``t`` (n + 1,). With a constant step the time grid is ``t0 + k h``.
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
        uniform = bool(np.all(hs == hs[0])) if n else True  # then the grid t0 + k h (as fmpy.simulate_fmu)
        for k in range(n):
            in_np[:] = u[k]
            if (s := set_real(c, in_vr, 12, in_val)) != FMI2_OK:
                raise self.error(s, f"fmi2SetReal(F, Fd) at step {k} (t = {time:.9g})")
            if (s := do_step(c, time, hs[k], fmi2True)) != FMI2_OK:
                raise self.error(s, f"fmi2DoStep at step {k} (t = {time:.9g})")
            time = t0 + (k + 1) * hs[0] if uniform else time + hs[k]
            if (s := get_real(c, out_vr, 18, out_val)) != FMI2_OK:
                raise self.error(s, f"fmi2GetReal at step {k}")
            out[k + 1] = out_np
            t[k + 1] = time
        self.time = time
        return {"y": out[:, 0:6], "d": out[:, 6:12], "pos": out[:, 12:18], "t": t}

    def terminate(self) -> None:
        """fmi2Terminate (raises :class:`FmuError`)."""
        self._check(self.dll.fmi2Terminate(self.c), "fmi2Terminate")

    def free(self) -> None:
        """Terminate (if possible), free the instance and remove the unzip directory."""
        if self.c is not None:
            self.dll.fmi2Terminate(self.c)
            self.fmu.freeInstance()
            self.c = None
            shutil.rmtree(self.unzip_dir, ignore_errors=True)

    close = free

    def __enter__(self) -> StageFmu:
        return self

    def __exit__(self, *exc: object) -> None:
        self.free()
