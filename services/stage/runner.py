"""The HIL loop: the stage FMU in closed loop with the resonant filter slot and the baseline controller.

Per sample ``k`` (stage time ``t_k = k T``, ``T = 1 / rate_hz``)::

    y_k    = measured position, read from the FMU (its output at t_k)
    e_k    = r_k - y_k                                  tracking error
    v_k    = F(e_k)                                     resonant filter slot (identity when empty)
    u_G,k  = v_k + exc_k                                input of the open loop G (excitation added here)
    u_c,k  = C(u_G,k)                                   decentralized controller
    F_k    = u_c,k + M a_k                              commanded wrench, with the mass feedforward
    fmi2SetReal(F = F_k); fmi2DoStep(t_k, T)            held over [t_k, t_k+1) (ZOH), gives y_k+1

Timing convention: no extra computation delay; the command computed from ``y_k`` is applied over
``[t_k, t_k+1)`` by the FMU's zero-order hold. ``stagehil.stage.model.sampled_open_loop`` is exact for
this timing (``G = P C`` from ``u_G`` to ``y``, ``P`` the ZOH-sampled plant).

Filter arming: a plan with ``filter_from = k_a`` (a scan: its first ``accelerate`` sample) runs the slot
as identity, its state held at zero, before sample ``k_a`` and the installed filter from zero state at
``k_a`` on, as a scanner's controller enables its scan filters when the scan starts: whatever the stage
did before (an approach from anywhere, a synchronization wait of any length) does not reach them, so
every scan with the same filters starts them alike and the time-domain prediction of a filtered scan
(``stagehil.design.timedomain``) holds for it. Plans without ``filter_from`` run the filter throughout.

Implementation: filter slot and controller form one discrete state space; a sample is a single
matrix-vector product on a preallocated row ``[x (n) | e | u_G | F | y | r | exc | ff]`` whose outputs
land in the next row, with the FMU reading and writing the same buffer by address (no per-sample
allocation). Stage time only advances while a plan runs; between plans the stage (and its state) is held.
At construction the controller integrators are preloaded with the static force balancing the FMU's
initial disturbance wrench, so the stage starts settled.
"""

from __future__ import annotations

import ctypes
import math
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from stagehil.axes import AXES
from stagehil.discrete import DiscreteFilterBank, discretize
from stagehil.filters import FilterBank
from stagehil.stage.controller import Controller, ControllerTuning, design_controller, feedforward_wrench
from stagehil.stage.fmu_build import build_fmu
from stagehil.stage.fmu_driver import FMI2_OK, FmuError, StageFmu
from stagehil.stage.model import N_AXES, StageParams, load_stage_params
from stagehil.stage.trajectory import AnyPlan, PlanChunk

__all__ = ["FmuError", "LoopBatch", "RunStats", "StageLoop", "filter_state_space"]

BLOCK_SAMPLES = 2000  # the loop asks its plan for this many samples at a time (at least one batch)
# Filter bank limits. A sample is one dense matrix-vector product whose rows and columns grow with the
# bank's second-order sections (2 states each): (n + 18) x (n + 42), n = 2 sections + controller
# states, so the cost grows with the square of the bank. Measured at 5 kHz (a loaded 2-core machine):
# 3-4 us per sample without filters, 19-22 us with 192 sections (32 on each axis), 39-248 us with
# 384, 334-350 us with 1,200: more than the 200 us sample period (benchmarks/bench_stage_limits.py).
MAX_RESONANCES_PER_AXIS = 32
MAX_STEP_MULADDS_PER_S = 1.2e9  # multiply-adds of the step per second of stage time: rate x rows x cols


@dataclass(frozen=True, eq=False)
class LoopBatch:
    """A batch of consecutive samples: ``t`` (n,) stage time (s); ``reference``, ``error``,
    ``plant_input`` (u_G), ``excitation`` (n, 6); ``region``, ``phase`` (n,) int (see ``Plan``)."""

    t: np.ndarray
    reference: np.ndarray
    error: np.ndarray
    plant_input: np.ndarray
    excitation: np.ndarray
    region: np.ndarray
    phase: np.ndarray


@dataclass(frozen=True)
class RunStats:
    """Outcome of :meth:`StageLoop.run`: samples and batches executed, stage time covered (s), wall time
    (s), late batches and the worst lateness (s, paced mode only), whether ``stop`` ended it early."""

    samples: int
    batches: int
    stage_s: float
    wall_s: float
    late_batches: int
    worst_lateness_s: float
    stopped: bool

    @property
    def real_time_factor(self) -> float:
        """Stage time per wall time."""
        return self.stage_s / self.wall_s if self.wall_s > 0 else math.inf


def filter_state_space(
    dbank: DiscreteFilterBank | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Discrete state space ``(A (n, n), B (n, 6), C (6, n), D (6, 6))`` of the filter slot, 6 axes in
    ``AXES`` order: per axis ``x + sum_r biquad_r(x)``, each section DF2T (2 states); identity if empty."""
    rows = []
    if dbank is not None:
        for axis, sos in dbank.sections.items():
            rows += [(AXES.index(axis), r) for r in sos]
    n = 2 * len(rows)
    A, B, C, D = np.zeros((n, n)), np.zeros((n, N_AXES)), np.zeros((N_AXES, n)), np.eye(N_AXES)
    for i, (j, (b0, b1, b2, _, a1, a2)) in enumerate(rows):
        s = 2 * i
        A[s, s], A[s, s + 1], A[s + 1, s] = -a1, 1.0, -a2
        B[s, j], B[s + 1, j] = b1 - a1 * b0, b2 - a2 * b0
        C[j, s] = 1.0
        D[j, j] += b0
    return A, B, C, D


class StageLoop:
    """The stage FMU in closed loop (see module docstring); one FMU instance, own unzip directory.

    ``params``: stage parameters (default ``stage_fmu/stage.toml``; the FMU is built from
    ``params.source`` unless ``fmu_path`` is given); ``rate_hz``: loop rate (Hz); ``seed``: FMU noise and
    floor-vibration seed; ``noise`` / ``disturbances``: switch the sensor noise / all generated
    disturbances; ``start``: initial measured pose and reference (6,) (default: stroke centre; the FMU starts
    at rest at the true pose ``sensor^-1 start``, so the error starts at 0); ``tuning``: controller tuning;
    ``workdir``: where the FMU is unzipped (default: a private temporary directory).
    Not thread-safe: call ``run``, ``install_filter`` and ``close`` from one thread (between runs).
    """

    def __init__(
        self,
        params: StageParams | None = None,
        *,
        rate_hz: float = 5000.0,
        seed: int = 0,
        fmu_path: Path | None = None,
        workdir: Path | None = None,
        noise: bool = True,
        disturbances: bool = True,
        start: np.ndarray | None = None,
        tuning: ControllerTuning | None = None,
    ) -> None:
        self.params = params if params is not None else load_stage_params()
        rate = float(rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"StageLoop: rate_hz must be a finite number > 0, got {rate_hz!r}")
        self.rate_hz = rate
        self.h = 1.0 / rate
        self.controller: Controller = design_controller(self.params, rate, tuning)
        self._controller_states = int(self.controller.state_space()[0].shape[0])
        if fmu_path is None:
            if params is not None and params.source is None:
                raise ValueError("StageLoop: params without a source file; pass fmu_path for its FMU")
            fmu_path = build_fmu(params=self.params.source)
        if start is None:
            start = np.zeros(N_AXES)
            start[0], start[1] = float(np.mean(self.params.stroke_x)), float(np.mean(self.params.stroke_y))
        start = np.asarray(start, dtype=float).reshape(N_AXES)
        if not np.all(np.isfinite(start)):
            raise ValueError(f"StageLoop: start must be finite, got {start.tolist()}")
        self._own_workdir = workdir is None
        self._workdir = Path(tempfile.mkdtemp(prefix="stagehil-loop-")) if workdir is None else Path(workdir)
        pos0 = np.linalg.solve(self.params.sensor, start)  # true pose whose *measured* pose is start
        real = {f"pos0[{i + 1}]": float(pos0[i]) for i in range(N_AXES)}
        on = bool(disturbances)
        boolean = {"floor_on": on, "ripple_on": on, "cable_on": on, "noise_on": bool(noise)}
        self._fmu: StageFmu | None = None
        self._failed: str | None = None
        try:
            self._fmu = StageFmu(
                fmu_path, self._workdir, real=real, integer={"seed": int(seed)}, boolean=boolean
            )
            self._fmu.initialize()
            d0 = self._fmu.get_real([f"d[{i + 1}]" for i in range(N_AXES)])
        except Exception:
            self.close()
            raise
        self._k = 0
        self.position = start.copy()
        self._xc = self.controller.hold_state(np.linalg.solve(self.params.allocation, -d0))
        self.dbank: DiscreteFilterBank | None = None
        self.install_filter(None)
        f = self._fmu.fast
        self._y_vr = self._fmu.vrs([f"y[{i + 1}]" for i in range(N_AXES)])
        self._f_vr = self._fmu.vrs([f"F[{i + 1}]" for i in range(N_AXES)])
        self._y_vr_addr = ctypes.addressof(self._y_vr)
        self._f_vr_addr = ctypes.addressof(self._f_vr)
        self._calls = (f.component, f.get_real, f.set_real, f.do_step)
        self._buf: np.ndarray | None = None

    # --- state -----------------------------------------------------------------------------------

    @property
    def failure(self) -> str | None:
        """Why the loop cannot run any more (an FMI call failed), or None."""
        return self._failed

    @property
    def t(self) -> float:
        """Stage time (s): samples executed so far times the sample interval."""
        return self._k * self.h

    def install_filter(self, bank: FilterBank | DiscreteFilterBank | None) -> None:
        """Install a resonant filter bank in the slot (a continuous bank is discretized at ``rate_hz``
        by ``stagehil.discrete.discretize``); ``None`` = identity. The filter starts from zero state;
        the controller state is kept."""
        if isinstance(bank, FilterBank):
            bank = discretize(bank, self.rate_hz)
        elif bank is not None and not isinstance(bank, DiscreteFilterBank):
            raise TypeError(
                f"install_filter: expected FilterBank, DiscreteFilterBank or None, got {type(bank).__name__}"
            )
        if bank is not None and abs(bank.sample_rate_hz - self.rate_hz) > 1e-9 * self.rate_hz:
            raise ValueError(
                f"install_filter: the discrete bank is for {bank.sample_rate_hz} Hz, "
                f"the loop runs at {self.rate_hz} Hz"
            )
        self.dbank = bank
        self._filter_ss = filter_state_space(bank)
        self._xf = np.zeros(self._filter_ss[0].shape[0])
        self._build_step()

    def _build_step(self) -> None:
        """The fused step matrices: row ``[xs | e | u_G | F | y | r | exc | ff]`` -> ``[xs' | e | u_G | F]``;
        ``_M`` with the filter slot, ``_M_bypass`` with the slot as identity and its state held at 0."""
        Af, Bf, Cf, Df = self._filter_ss
        nf = Af.shape[0]
        self._M = self._step_matrix(Af, Bf, Cf, Df)
        self._M_bypass = self._step_matrix(
            np.zeros_like(Af), np.zeros_like(Bf), np.zeros_like(Cf), np.eye(N_AXES)
        )
        nc = self._M.shape[0] - 18 - nf
        n = nf + nc
        o_e, o_ug, o_f, o_y, o_r, o_x, o_ff = (n + 6 * i for i in range(7))
        self._layout = (n, nf, o_e, o_ug, o_f, o_y, o_r, o_x, o_ff, n + 42)
        self._buf = None

    def _step_matrix(self, Af: np.ndarray, Bf: np.ndarray, Cf: np.ndarray, Df: np.ndarray) -> np.ndarray:
        Ac, Bc, Cc, Dc = self.controller.state_space()
        nf, nc = Af.shape[0], Ac.shape[0]
        n = nf + nc
        o_e, o_ug, o_f, o_y, o_r, o_x, o_ff = (n + 6 * i for i in range(7))
        width = n + 42
        M = np.zeros((n + 18, width))
        xf, xc = slice(0, nf), slice(nf, n)
        six = np.eye(N_AXES)

        def put(rows: slice, xf_m, xc_m, e_m, exc_m, ff_m) -> None:
            M[rows, xf] = xf_m
            M[rows, xc] = xc_m
            M[rows, o_r : o_r + 6] = e_m  # e = r - y
            M[rows, o_y : o_y + 6] = -e_m
            M[rows, o_x : o_x + 6] = exc_m
            M[rows, o_ff : o_ff + 6] = ff_m

        z = np.zeros
        put(xf, Af, z((nf, nc)), Bf, z((nf, 6)), z((nf, 6)))
        put(xc, Bc @ Cf, Ac, Bc @ Df, Bc, z((nc, 6)))
        put(slice(o_e, o_e + 6), z((6, nf)), z((6, nc)), six, z((6, 6)), z((6, 6)))
        put(slice(o_ug, o_ug + 6), Cf, z((6, nc)), Df, six, z((6, 6)))
        put(slice(o_f, o_f + 6), Dc @ Cf, Cc, Dc @ Df, Dc, six)
        return np.ascontiguousarray(M)

    def _buffer(self, rows: int) -> tuple[np.ndarray, list, list, list[int], list[int]]:
        n, _, _, _, o_f, o_y, _, _, _, width = self._layout
        if self._buf is None or self._buf.shape[0] != rows + 1:
            W = np.zeros((rows + 1, width))
            base, stride = W.ctypes.data, W.strides[0]
            self._buf = W
            self._views = (
                [W[i] for i in range(rows + 1)],
                [W[i, : n + 18] for i in range(rows + 1)],
                [base + i * stride + 8 * o_y for i in range(rows + 1)],
                [base + i * stride + 8 * o_f for i in range(rows + 1)],
            )
        return (self._buf, *self._views)

    # --- filter limits -----------------------------------------------------------------------------

    def step_muladds_per_s(self, sections: int) -> float:
        """Multiply-adds per second of stage time of the loop's step with ``sections`` filter sections."""
        n = 2 * sections + self._controller_states
        return self.rate_hz * (n + 18) * (n + 42)

    @property
    def max_filter_sections(self) -> int:
        """The most filter sections (resonances, all axes) within ``MAX_STEP_MULADDS_PER_S`` at this rate."""
        lo, hi = 0, N_AXES * MAX_RESONANCES_PER_AXIS
        if self.step_muladds_per_s(0) > MAX_STEP_MULADDS_PER_S:
            return 0
        while lo < hi:  # the largest count within the budget
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if self.step_muladds_per_s(mid) <= MAX_STEP_MULADDS_PER_S else (lo, mid - 1)
        return lo

    def filter_limit_error(self, bank: FilterBank | DiscreteFilterBank | None) -> str | None:
        """Why this loop does not take ``bank`` (too many resonances on an axis, or in all for the
        per-sample cost at this rate), or None. One resonance is one second-order section."""
        if bank is None:
            return None
        sizes = (
            {a: bank.n_resonances(a) for a in bank.axes}
            if isinstance(bank, FilterBank)
            else {a: int(sos.shape[0]) for a, sos in bank.sections.items()}
        )
        for axis, k in sizes.items():
            if k > MAX_RESONANCES_PER_AXIS:
                return (
                    f"axis {axis!r} has {k} resonances, more than the stage's limit of "
                    f"{MAX_RESONANCES_PER_AXIS} per axis (max_resonances_per_axis)"
                )
        total, most = sum(sizes.values()), self.max_filter_sections
        if total > most:
            return (
                f"the bank has {total} resonances (second-order sections) in all, more than the "
                f"{most} the loop takes at {self.rate_hz:g} Hz: its per-sample cost would be "
                f"{self.step_muladds_per_s(total):.3g} multiply-adds per second of stage time, above the "
                f"limit of {MAX_STEP_MULADDS_PER_S:.3g} (max_step_muladds_per_s)"
            )
        return None

    # --- running ---------------------------------------------------------------------------------

    def run(
        self,
        plan: AnyPlan,
        *,
        batch_samples: int,
        on_batch: Callable[[LoopBatch], None],
        paced: bool = False,
        stop: threading.Event | None = None,
    ) -> RunStats:
        """Execute ``plan`` from the current state; ``on_batch`` gets every ``batch_samples`` samples (and
        the final partial batch) from the calling thread. ``paced``: sleep so that each batch is handed
        over no earlier than its stage time after the run start (wall clock), counting late batches;
        ``stop``: checked before each batch, ends the run early: the reference stays where it stopped
        (a motion is not ramped down) and the next plan starts from ``position``. Raises ``FmuError``
        if an FMI call fails (the loop cannot run again), ``ValueError`` for a plan at another rate."""
        if self._fmu is None:
            raise RuntimeError("StageLoop.run: the loop is closed")
        if self._failed is not None:
            raise RuntimeError(f"StageLoop.run: the FMU failed earlier and cannot continue ({self._failed})")
        if abs(plan.rate_hz - self.rate_hz) > 1e-9 * self.rate_hz:
            raise ValueError(
                f"plan {plan.name!r} is sampled at {plan.rate_hz} Hz, the loop runs at {self.rate_hz} Hz"
            )
        if isinstance(batch_samples, bool) or not isinstance(batch_samples, int) or batch_samples < 1:
            raise ValueError(f"batch_samples must be an integer >= 1, got {batch_samples!r}")
        n_s, nf, o_e, o_ug, _, _, o_r, o_x, o_ff, _ = self._layout
        W, rows_in, rows_out, y_addr, f_addr = self._buffer(batch_samples)
        arm = 0 if plan.filter_from is None else plan.filter_from  # filter slot identity before it
        W[0, :nf] = self._xf if plan.filter_from is None else 0.0
        W[0, nf:n_s] = self._xc
        M, M_bypass, h = self._M, self._M_bypass, self.h
        c, get_real, set_real, do_step = self._calls
        y_vr, f_vr = self._y_vr_addr, self._f_vr_addr
        dot = np.dot
        late, worst, batches, done, stopped = 0, 0.0, 0, 0, False
        wall0 = time.perf_counter()
        try:
            block: PlanChunk | None = None  # the plan's samples [b0, b0 + len), BLOCK_SAMPLES or more
            b0, per_block = 0, batch_samples * max(1, BLOCK_SAMPLES // batch_samples)
            while done < plan.n:
                if stop is not None and stop.is_set():
                    stopped = True
                    break
                nb = min(batch_samples, plan.n - done)
                k0, k1 = done, done + nb
                if block is None or k1 > b0 + block.phase.shape[0]:
                    b0 = k0
                    block = plan.chunk(b0, min(plan.n, b0 + per_block))
                    ff_block = feedforward_wrench(self.params, block.acceleration)
                j0, j1 = k0 - b0, k1 - b0
                W[:nb, o_r : o_r + 6] = block.reference[j0:j1]
                W[:nb, o_x : o_x + 6] = block.excitation[j0:j1]
                W[:nb, o_ff : o_ff + 6] = ff_block[j0:j1]
                kg = self._k
                for i in range(nb):
                    if (s := get_real(c, y_vr, 6, y_addr[i])) != FMI2_OK:
                        self._fail(s, "fmi2GetReal(y)", kg + i)
                    dot(M if k0 + i >= arm else M_bypass, rows_in[i], out=rows_out[i + 1])
                    if (s := set_real(c, f_vr, 6, f_addr[i + 1])) != FMI2_OK:
                        self._fail(s, "fmi2SetReal(F)", kg + i)
                    if (s := do_step(c, (kg + i) * h, h, 1)) != FMI2_OK:
                        self._fail(s, "fmi2DoStep", kg + i)
                self._k = kg + nb
                batch = LoopBatch(
                    t=(kg + np.arange(nb)) * h,
                    reference=block.reference[j0:j1],
                    error=W[1 : nb + 1, o_e : o_e + 6].copy(),
                    plant_input=W[1 : nb + 1, o_ug : o_ug + 6].copy(),
                    excitation=block.excitation[j0:j1],
                    region=block.region[j0:j1],
                    phase=block.phase[j0:j1],
                )
                W[0, :n_s] = W[nb, :n_s]
                done = k1
                self.position = np.array(block.reference[j1 - 1])
                batches += 1
                if paced:
                    lateness = time.perf_counter() - (wall0 + k1 * h)
                    if lateness > 0:
                        late += 1
                        worst = max(worst, lateness)
                    else:
                        time.sleep(-lateness)
                on_batch(batch)
        finally:
            self._xf = W[0, :nf].copy()
            self._xc = W[0, nf:n_s].copy()
        return RunStats(
            samples=done,
            batches=batches,
            stage_s=done * h,
            wall_s=time.perf_counter() - wall0,
            late_batches=late,
            worst_lateness_s=worst,
            stopped=stopped,
        )

    def _fail(self, status: int, what: str, k: int) -> None:
        assert self._fmu is not None
        err = self._fmu.error(status, f"{what} at sample {k} (t = {k * self.h:.9g} s)")
        self._failed = str(err)
        raise err

    # --- lifetime --------------------------------------------------------------------------------

    def close(self) -> None:
        """Free the FMU instance and remove the private unzip directory (idempotent)."""
        if self._fmu is not None:
            self._fmu.free()
            self._fmu = None
        if self._own_workdir:
            shutil.rmtree(self._workdir, ignore_errors=True)

    def __enter__(self) -> StageLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
