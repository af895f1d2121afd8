"""The iterative convex optimization of the journal paper (Algorithm 1): the concave-convex
procedure (CCP), each step a linear program (plus cones for the optional upper bound).

Decision variables: the numerator coefficients ``rho`` of every designed axis, stacked axis after
axis as ``[rho1_1, rho2_1, rho1_2, ...]`` (``stagehil.filters`` ordering). With ``phi_j`` the
resonant basis of axis ``j``, ``F_j = 1 + phi_j @ rho_j``, and on the objective grid

    X(rho) = D^+ (I + G F(rho)) W = X0 + A1 * (F(rho) - 1)      (column j scaled by F_j - 1)

with ``X0 = D^+ (I + G) W`` and ``A1 = D^+ G W`` (n_f, n_e, n_y): affine in ``rho``.

Objectives (maximized over the design band):

- ``frobenius`` (journal 19-21a): ``min_f ||X(f)||_F^2``; tangent lower bound
  ``||X||_F^2 >= 2 Re<X_k, X> - ||X_k||_F^2``;
- ``row-l1`` (conference 13, 23): ``min_{f, e} ||X(f)[e, :]||_1``; tangent lower bound
  ``|x| >= Re(conj(x_k)/|x_k| x)`` per entry.

Constraints per designed axis ``j``, on the whole FRD band of every FRD (robust design), with
``z = 1 + G_jj F_j``:

- gain (journal 11, 22-23): ``|z| >= |w_s|``; tangent ``Re(conj(z_k)/|z_k| z) >= |w_s|`` (inner);
- phase (journal 12), exactly: ``Re(conj(1 + G_jj) z) >= 0``;
- optional (conference 15, 28): ``|z| <= |w_u|`` below the sensitivity peak: a second-order cone.

Every inner approximation keeps each LP solution feasible for the true constraints, so the
objective increases monotonically from the first feasible iterate on. Variables are scaled by the
peak magnitude of their basis column and every row is normalized (the raw LP spans ~7 decades).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
from stagehil.design.lp import ConeBlock, RowBlock, SubproblemError, WorkingSet, solve_subproblem

_BOX = 1e4  # |rho_scaled| bound: keeps a working-set LP bounded; far outside any useful filter
_REFINE_ROUNDS = 8  # re-solves of one step after adding violated check-grid points
_MARGIN = 1e-7  # strict margin on normalized linear rows, so solver tolerance never violates them


def _cmv(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Complex matrix times real vector. Not ``@``: mixed complex/real has no BLAS path, and
    OpenBLAS's threaded zgemv is pathologically slow on a loaded 2-core machine."""
    return np.einsum("ij,j->i", M, x)


@dataclass(frozen=True)
class DesignedAxis:
    """One designed axis: its index in the loop and its fixed resonance frequencies/dampings."""

    name: str
    index: int
    f_hz: tuple[float, ...]
    zeta: tuple[float, ...]


@dataclass(frozen=True)
class LoopConstraints:
    """The SISO constraint data of one designed axis on one FRD (whole FRD band)."""

    frd: int  # index of the FRD (robust design)
    axis: int  # position in ``DesignProblem.axes``
    freq_hz: np.ndarray  # (n_c,)
    g: np.ndarray  # G_jj (n_c,)
    phi: np.ndarray  # basis (n_c, p_j)
    ws: np.ndarray  # |w_s| (n_c,)
    wu: np.ndarray | None  # |w_u| (n_c,), inf where not bounded; None without an upper bound (v_u)

    @cached_property
    def z0(self) -> np.ndarray:
        """``z = 1 + G_jj`` without filter (rho = 0), (n_c,)."""
        return 1.0 + self.g

    @cached_property
    def dz(self) -> np.ndarray:
        """``dz/drho_j = G_jj phi`` as a real matrix (2 n_c, p_j): rows ``2i`` and ``2i + 1`` the real
        and imaginary parts at point ``i``, so ``(dz @ rho_j).view(complex)`` is ``G_jj phi rho_j``
        (a real matrix-vector product: BLAS, unlike complex @ real)."""
        d = self.g[:, None] * self.phi
        return np.stack([d.real, d.imag], axis=1).reshape(-1, d.shape[1])

    def with_points(self, idx: np.ndarray, other: LoopConstraints) -> LoopConstraints:
        """This loop with the points ``idx`` of ``other`` (same axis, finer grid) appended (not sorted:
        the existing rows keep their indices, so a working set stays valid)."""
        wu = None if self.wu is None else np.concatenate([self.wu, other.wu[idx]])
        return replace(
            self,
            freq_hz=np.concatenate([self.freq_hz, other.freq_hz[idx]]),
            g=np.concatenate([self.g, other.g[idx]]),
            phi=np.concatenate([self.phi, other.phi[idx]]),
            ws=np.concatenate([self.ws, other.ws[idx]]),
            wu=wu,
        )


@dataclass(frozen=True)
class HighFrequencyBound:
    """``|F_j(jw)| <= value`` for one designed axis on ``freq_hz`` (the grid above ``hf_from_hz``)."""

    axis: int  # position in ``DesignProblem.axes``
    freq_hz: np.ndarray  # (n_h,)
    phi: np.ndarray  # basis (n_h, p_j)
    value: float


def sensitivity_weights(
    g: np.ndarray,
    v_s: float,
    v_u: float | None,
    freq_hz: np.ndarray | None = None,
    peak: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """``|w_s|`` (journal 22-23) and ``|w_u|`` (conference 28) from ``G_jj`` (n_c,).

    Above the SISO sensitivity peak ``|w_s|`` holds the peak's value and ``|w_u|`` is unbounded. The
    peak is the minimum of ``|1 + G_jj|`` on this grid, or ``peak = (f_hz, |1 + G_jj|)`` given (with
    ``freq_hz``), so that a finer check grid uses the same weights as the constraint grid.
    """
    mag = np.abs(1.0 + g)
    if peak is None:
        i = int(np.argmin(mag))
        above = np.arange(mag.size) > i
        peak_mag = mag[i]
    else:
        above = np.asarray(freq_hz) > peak[0]
        peak_mag = peak[1]
    ws = np.where(above, v_s * peak_mag, v_s * mag)
    wu = None
    if v_u is not None:
        wu = np.where(above, np.inf, v_u * mag)
    return ws, wu


@dataclass
class _LoopRows:
    """Linearization data of one loop, reused while the loop is unchanged: ``dz`` = dz/dx
    (n_c, re/im, p_j) in scaled variables, the phase rows, and the gain rows at ``gain_at`` (the
    bytes of the rho they were linearized at)."""

    loop: LoopConstraints
    dz: np.ndarray
    phase: RowBlock
    gain: RowBlock | None = None
    gain_at: bytes | None = None


@dataclass
class DesignProblem:
    """Precomputed data of the CCP: arrays, no solver state (plus caches of linearization rows)."""

    objective: str
    axes: tuple[DesignedAxis, ...]
    X0: np.ndarray  # (n_o, n_e, n_y)
    A1: np.ndarray  # (n_o, n_e, n_y)
    phi_obj: tuple[np.ndarray, ...]  # per designed axis (n_o, p_j)
    loops: tuple[LoopConstraints, ...]
    # the same constraints on a finer grid (parallel to ``loops``): checked after every solve, the
    # violated points are added to ``loops`` (so the bank holds between the constraint grid's points)
    checks: tuple[LoopConstraints, ...] = ()
    hf: tuple[HighFrequencyBound, ...] = ()  # design option hf_gain_max
    scale: np.ndarray = field(init=False)  # (p,) variable scaling: rho_scaled = rho * scale
    slices: tuple[slice, ...] = field(init=False)
    # linearization caches: per loop (frd, axis) -> _LoopRows; the objective rows of the last rho_k
    _row_cache: dict = field(init=False, default_factory=dict, repr=False)
    _objective_cache: tuple | None = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        sizes = [2 * len(a.f_hz) for a in self.axes]
        bounds = np.cumsum([0, *sizes])
        self.slices = tuple(slice(int(bounds[i]), int(bounds[i + 1])) for i in range(len(sizes)))
        peak = np.zeros(int(bounds[-1]))
        for loop in self.loops:
            peak[self.slices[loop.axis]] = np.maximum(
                peak[self.slices[loop.axis]], np.abs(loop.phi).max(axis=0)
            )
        for i, phi in enumerate(self.phi_obj):
            peak[self.slices[i]] = np.maximum(peak[self.slices[i]], np.abs(phi).max(axis=0))
        self.scale = peak

    @property
    def n_rho(self) -> int:
        """Number of decision variables ``p`` (two per resonance)."""
        return self.scale.size

    # --- true functions of rho -----------------------------------------------------------------

    def X(self, rho: np.ndarray) -> np.ndarray:
        """``D^+ (I + G F(rho)) W`` on the objective grid, (n_o, n_e, n_y)."""
        fm1 = np.zeros(self.X0.shape[::2], dtype=complex)  # (n_o, n_y)
        for a, sl, phi in zip(self.axes, self.slices, self.phi_obj, strict=True):
            fm1[:, a.index] = _cmv(phi, rho[sl])
        return self.X0 + self.A1 * fm1[:, None, :]

    def gamma(self, rho: np.ndarray, X: np.ndarray | None = None) -> float:
        """The true objective: ``min_f ||X||_F^2`` or ``min_{f,e} ||X[e, :]||_1`` (``X``: ``X(rho)``
        if already computed)."""
        X = self.X(rho) if X is None else X
        if self.objective == "frobenius":
            return float(np.min(np.sum(np.abs(X) ** 2, axis=(1, 2))))
        return float(np.min(np.sum(np.abs(X), axis=2)))

    def z(self, loop: LoopConstraints, rho: np.ndarray) -> np.ndarray:
        """``1 + G_jj F_j(rho)`` on the FRD grid, (n_c,)."""
        return loop.z0 + (loop.dz @ rho[self.slices[loop.axis]]).view(np.complex128)

    def violation(self, rho: np.ndarray) -> str | None:
        """None if ``rho`` satisfies every true constraint, else a message naming the worst one."""
        for loop in self.loops:
            z = self.z(loop, rho)
            name = self.axes[loop.axis].name
            checks = [
                ("gain |1 + G F| >= |w_s|", np.abs(z) - loop.ws, loop.ws, "|w_s|"),
                (
                    "phase Re(conj(1 + G)(1 + G F)) >= 0",
                    np.real(np.conj(loop.z0) * z) / np.abs(loop.z0),
                    np.ones_like(loop.ws),
                    None,
                ),
            ]
            if loop.wu is not None:
                checks.append(("upper bound |1 + G F| <= |w_u| (v_u)", loop.wu - np.abs(z), loop.ws, "|w_u|"))
            for what, margin, ref, bound in checks:
                i = int(np.argmin(margin / ref))
                if margin[i] < 0:
                    value = {"|w_s|": loop.ws, "|w_u|": loop.wu}.get(bound) if bound else None
                    limit = f", {bound} = {value[i]:.4g}" if value is not None else ""
                    return (
                        f"axis {name}: {what} violated at {loop.freq_hz[i]:.4g} Hz (FRD {loop.frd}, "
                        f"|1 + G F| = {abs(z[i]):.4g}{limit})"
                    )
        for hf in self.hf:
            mag = np.abs(self.F(hf, rho))
            i = int(np.argmax(mag))
            if mag[i] > hf.value:
                return (
                    f"axis {self.axes[hf.axis].name}: hf_gain_max |F| <= {hf.value:g} violated at "
                    f"{hf.freq_hz[i]:.4g} Hz (|F| = {mag[i]:.4g})"
                )
        return None

    def F(self, hf: HighFrequencyBound, rho: np.ndarray) -> np.ndarray:
        """``F_j(rho)`` on the grid of ``hf``, (n_h,)."""
        return 1.0 + _cmv(hf.phi, rho[self.slices[hf.axis]])

    def margins(self, loop: LoopConstraints, rho: np.ndarray) -> dict[str, np.ndarray]:
        """Per constraint the ratio to its bound (<= 1 satisfied) along ``loop``'s grid: ``gain``
        ``|w_s| / |z|``, ``phase`` ``|angle(z / (1 + G))| / 90 deg``, ``v_u`` ``|z| / |w_u|``."""
        z = self.z(loop, rho)
        out = {
            "gain": loop.ws / np.maximum(np.abs(z), 1e-300),
            "phase": np.abs(np.angle(z / loop.z0)) / (0.5 * math.pi),
        }
        if loop.wu is not None:
            out["v_u"] = np.abs(z) / loop.wu
        return out

    def worst_margin(self, loop: LoopConstraints, rho: np.ndarray) -> np.ndarray:
        """The largest of the :meth:`margins` ratios per point (n_c,) where it exceeds 1; elsewhere a
        value <= 1 (the phase ratio, the slowest, is evaluated only where it can exceed 1:
        ``|angle(z / (1 + G))| > 90 deg`` iff ``Re(conj(1 + G) z) < 0``)."""
        z = self.z(loop, rho)
        mag = np.abs(z)
        worst = loop.ws / np.maximum(mag, 1e-300)
        if loop.wu is not None:
            worst = np.maximum(worst, mag / loop.wu)
        back = np.flatnonzero(np.real(np.conj(loop.z0) * z) < 0)
        if back.size:
            phase = np.abs(np.angle(z[back] / loop.z0[back])) / (0.5 * math.pi)
            worst[back] = np.maximum(worst[back], phase)
        return worst

    def add_violated_points(self, rho: np.ndarray, tol: float = 1e-9, stencil: int = 1) -> int:
        """Check ``rho`` on the finer ``checks`` grids; add every violated point (the peak of each
        violation bump and ``stencil`` neighbours) to ``loops``. Returns the number added."""
        added = 0
        loops = list(self.loops)
        for j, check in enumerate(self.checks):
            worst = self.worst_margin(check, rho)
            bad = worst > 1.0 + tol
            if not bad.any():
                continue
            padded = np.concatenate([[-np.inf], worst, [-np.inf]])
            peaks = np.flatnonzero(bad & (padded[1:-1] >= padded[:-2]) & (padded[1:-1] >= padded[2:]))
            around = (peaks[:, None] + np.arange(-stencil, stencil + 1)).ravel()
            idx = np.unique(np.clip(around, 0, worst.size - 1))
            idx = idx[~np.isin(check.freq_hz[idx], loops[j].freq_hz)]
            if idx.size:
                loops[j] = loops[j].with_points(idx, check)
                added += idx.size
        self.loops = tuple(loops)
        return added

    def worst_ratios(self, rho: np.ndarray) -> dict[str, dict]:
        """The worst ratio of every constraint to its bound over the check grids (or the constraint
        grids without checks): ``{name: {"ratio", "axis", "f_hz", "frd"}}``; <= 1 means satisfied."""
        out: dict[str, dict] = {}
        for hf in self.hf:
            r = np.abs(self.F(hf, rho)) / hf.value
            i = int(np.argmax(r))
            if "hf_gain" not in out or r[i] > out["hf_gain"]["ratio"]:
                out["hf_gain"] = {
                    "ratio": float(r[i]),
                    "axis": self.axes[hf.axis].name,
                    "f_hz": float(hf.freq_hz[i]),
                    "frd": None,
                }
        for loop in self.checks or self.loops:
            for name, r in self.margins(loop, rho).items():
                i = int(np.argmax(r))
                if name not in out or r[i] > out[name]["ratio"]:
                    out[name] = {
                        "ratio": float(r[i]),
                        "axis": self.axes[loop.axis].name,
                        "f_hz": float(loop.freq_hz[i]),
                        "frd": loop.frd,
                    }
        return out

    # --- the linearized subproblem ------------------------------------------------------------

    def linearize(self, rho_k: np.ndarray) -> tuple[np.ndarray, list[RowBlock], list[ConeBlock], float]:
        """The LP around ``rho_k`` in scaled variables ``x = [rho * scale, gamma / gamma_ref]``.

        Returns ``(c, rows, cones, gamma_ref)``; maximize ``c @ x``.
        """
        n = self.n_rho
        inv = 1.0 / self.scale
        key = rho_k.tobytes()
        if self._objective_cache is None or self._objective_cache[0] != key:
            X_k = self.X(rho_k)
            gamma_ref = max(self.gamma(rho_k, X_k), 1e-300)
            self._objective_cache = (key, gamma_ref, self._objective_rows(X_k, inv, gamma_ref))
        _, gamma_ref, objective = self._objective_cache
        rows = [objective]
        cones = []
        for loop in self.loops:
            sl = self.slices[loop.axis]
            name = self.axes[loop.axis].name
            cached = self._loop_rows(loop, inv)
            dz, z0 = cached.dz, loop.z0  # dz/dx (n_c, re/im, p_j); z at rho = 0 (x = 0)
            if cached.gain_at != key:
                z_k = self.z(loop, rho_k)
                u = np.conj(z_k) / np.abs(z_k)
                cached.gain = _rows(
                    f"gain {name} FRD {loop.frd}",
                    _neg_real_product(u, dz),
                    np.real(u * z0) - loop.ws,
                    sl,
                    margin=True,
                    axis=name,
                )
                cached.gain_at = key
            rows += [cached.gain, cached.phase]
            if loop.wu is not None:
                keep = np.isfinite(loop.wu)
                M = np.zeros((int(keep.sum()), 2, n + 1))
                M[:, :, sl] = dz[keep]
                m = np.stack([np.real(z0[keep]), np.imag(z0[keep])], axis=1)
                cones.append(
                    ConeBlock(
                        f"upper bound (v_u) {name} FRD {loop.frd}",
                        M,
                        m,
                        loop.wu[keep] * (1 - _MARGIN),
                        axis=name,
                    )
                )
        for hf in self.hf:
            sl = self.slices[hf.axis]
            name = self.axes[hf.axis].name
            dphi = hf.phi * inv[sl][None, :]
            M = np.zeros((hf.freq_hz.size, 2, n + 1))
            M[:, 0, sl] = np.real(dphi)
            M[:, 1, sl] = np.imag(dphi)
            m = np.tile([1.0, 0.0], (hf.freq_hz.size, 1))
            r = np.full(hf.freq_hz.size, hf.value * (1 - _MARGIN))
            cones.append(ConeBlock(f"hf gain {name}", M, m, r, axis=name))
        box = np.zeros((2 * n, n + 1))
        box[:n, :n], box[n:, :n] = np.eye(n), -np.eye(n)
        rows.append(RowBlock("box", box, np.full(2 * n, _BOX), keep_all=True))
        c = np.zeros(n + 1)
        c[-1] = 1.0
        return c, rows, cones, gamma_ref

    def _loop_rows(self, loop: LoopConstraints, inv: np.ndarray) -> _LoopRows:
        """The cached rows of ``loop``: its scaled derivative and phase rows (independent of the
        linearization point) and its latest gain rows; rebuilt when the loop gains points."""
        cached = self._row_cache.get((loop.frd, loop.axis))
        if cached is not None and cached.loop is loop:
            return cached
        sl = self.slices[loop.axis]
        dz = loop.dz.reshape(-1, 2, sl.stop - sl.start) * inv[sl]
        v = np.conj(loop.z0) / np.abs(loop.z0)
        name = self.axes[loop.axis].name
        phase = _rows(
            f"phase {name} FRD {loop.frd}", _neg_real_product(v, dz), np.abs(loop.z0), sl, True, axis=name
        )
        cached = _LoopRows(loop, dz, phase)
        self._row_cache[(loop.frd, loop.axis)] = cached
        return cached

    def _objective_rows(self, X_k: np.ndarray, inv: np.ndarray, gamma_ref: float) -> RowBlock:
        n = self.n_rho
        if self.objective == "frobenius":
            # gamma <= 2 Re<X_k, X0> - ||X_k||^2 + sum_j 2 Re(c_fj phi_j) rho_j,  c_fj = sum_e conj(X_k) A1
            const = 2 * np.real(np.sum(np.conj(X_k) * self.X0, axis=(1, 2))) - np.sum(
                np.abs(X_k) ** 2, axis=(1, 2)
            )
            cfj = np.sum(np.conj(X_k) * self.A1, axis=1)  # (n_o, n_y)
            coef = np.zeros((const.size, n))
            for a, sl, phi in zip(self.axes, self.slices, self.phi_obj, strict=True):
                coef[:, sl] = 2 * np.real(cfj[:, a.index, None] * phi) * inv[sl]
        else:
            # gamma <= sum_j Re(u X0) + sum_j Re(u A1 phi_j) rho_j per (f, e),  u = conj(X_k)/|X_k|
            mag = np.abs(X_k)
            u = np.where(mag > 0, np.conj(X_k) / np.where(mag > 0, mag, 1.0), 0.0)
            const = np.real(np.sum(u * self.X0, axis=2)).ravel()  # (n_o * n_e,)
            ua = u * self.A1  # (n_o, n_e, n_y)
            coef = np.zeros((const.size, n))
            for a, sl, phi in zip(self.axes, self.slices, self.phi_obj, strict=True):
                block = np.real(ua[:, :, a.index, None] * phi[:, None, :]) * inv[sl]  # (n_o, n_e, p_j)
                coef[:, sl] = block.reshape(-1, block.shape[-1])
        A = np.concatenate([-coef, np.full((const.size, 1), gamma_ref)], axis=1)
        norm = _row_norms(A)
        return RowBlock("objective", A / norm[:, None], const / norm)


def _neg_real_product(u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``-Re(u[:, None] * D)`` for complex ``u`` (m,) and ``D`` given as real/imaginary parts
    ``d`` (m, 2, k): (m, k)."""
    return np.einsum("ik,ikj->ij", np.stack([-u.real, u.imag], axis=1), d)


def _row_norms(A: np.ndarray) -> np.ndarray:
    """Euclidean norm of every row of ``A`` (m, k), 1 for a zero row."""
    norm = np.sqrt(np.einsum("ij,ij->i", A, A))
    return np.where(norm > 0, norm, 1.0)


def _rows(
    name: str, coef: np.ndarray, b: np.ndarray, sl: slice, margin: bool, axis: str | None = None
) -> RowBlock:
    """Normalized rows ``coef @ x[sl] <= b`` (``coef`` (m, width of sl)) of the variables
    ``x = [rho_scaled, gamma]``."""
    norm = _row_norms(coef)
    b_n = b / norm - (_MARGIN if margin else 0.0)
    return RowBlock(name, coef / norm[:, None], b_n, axis=axis, cols=sl)


@dataclass(frozen=True)
class Iterate:
    """One accepted CCP iterate: index, true objective, wall time of the step (s), the working-set
    rows near activity at its solution (carried into the next step), and a note (restart, backtrack)."""

    k: int
    gamma: float
    step_s: float
    rows: int
    note: str = ""


@dataclass
class CCPResult:
    """Outcome of :func:`run_ccp`; ``rho`` (p,) unscaled, the last accepted (or fallback) iterate."""

    rho: np.ndarray
    iterations: list[Iterate]
    status: str  # "converged" | "max_iterations" | "failed"
    message: str
    history: list[np.ndarray]  # every accepted rho, in order (for certification fallback)
    projection: Projection | None = None  # set when the initial design was infeasible


def feasible_start(problem: DesignProblem, rho0: np.ndarray, steps: int = 40) -> tuple[np.ndarray, float]:
    """The largest ``alpha`` in [0, 1] with ``alpha * rho0`` feasible (bisection), and that point.

    Raises ValueError naming the violated constraint if even ``rho = 0`` is infeasible.
    """
    if problem.violation(rho0) is None:
        return rho0, 1.0
    msg = problem.violation(np.zeros_like(rho0))
    if msg is not None:
        raise ValueError(f"no feasible filter: already without filters, {msg}")
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if problem.violation(mid * rho0) is None:
            lo = mid
        else:
            hi = mid
    return lo * rho0, lo


@dataclass(frozen=True)
class Projection:
    """An infeasible initial design moved onto the feasible set (:func:`project_feasible`).

    ``violation``: the initial's worst ratio to each bound (``DesignProblem.worst_ratios``);
    ``max_deviation``: ``max_i |rho_i - rho0_i| * scale_i`` of the projection (each parameter in units
    of its basis column's peak, so ``|F - F0| <= max_deviation`` per resonance); ``lps``: LPs solved.
    """

    rho: np.ndarray
    violation: dict[str, dict]
    max_deviation: float
    lps: int
    note: str


def project_feasible(
    problem: DesignProblem, rho0: np.ndarray, *, max_lps: int = 20, rtol: float = 1e-3
) -> Projection:
    """The feasible filter nearest to ``rho0`` in the max-deviation sense (scaled parameters).

    Each LP minimizes ``t`` with ``|x - x0| <= t`` (``x = rho * scale``) subject to the constraints
    linearized at the current point (the gain tangent is inner, phase exact, the ``v_u`` cones): its
    solution is feasible. Started at ``rho0`` (or, if that LP is infeasible, at the largest feasible
    ``alpha * rho0``) and re-linearized at each solution until ``t`` improves by less than ``rtol``.
    Raises ValueError (naming the constraint) if even ``rho = 0`` is infeasible.
    """
    rho0 = np.asarray(rho0, dtype=float)
    violation = problem.worst_ratios(rho0)
    n = problem.n_rho
    x0 = rho0 * problem.scale
    dev = np.zeros((2 * n, n + 1))
    dev[:n, :n], dev[n:, :n] = np.eye(n), -np.eye(n)
    dev[:, -1] = -1.0
    dev_rows = RowBlock(
        "deviation", dev / np.sqrt(2.0), np.concatenate([x0, -x0]) / np.sqrt(2.0), keep_all=True
    )
    c = np.zeros(n + 1)
    c[-1] = -1.0
    point, start_note = rho0, ""
    best: tuple[np.ndarray, float] | None = None
    lps = 0
    for _ in range(max_lps):
        _, rows, cones, _ = problem.linearize(point)
        rows = [r for r in rows if r.name != "objective"] + [dev_rows]
        x_cur = np.concatenate([point * problem.scale, [np.max(np.abs(point * problem.scale - x0))]])
        try:
            for _ in range(_REFINE_ROUNDS + 1):
                sol = solve_subproblem(c, rows, cones, x_cur)
                lps += 1
                if not problem.add_violated_points(sol.x[:-1] / problem.scale):
                    break
                _, rows, cones, _ = problem.linearize(point)
                rows = [r for r in rows if r.name != "objective"] + [dev_rows]
        except SubproblemError as exc:
            if best is not None or point is not rho0:
                break
            point, alpha = feasible_start(problem, rho0)
            start_note = f" (linearized first at {alpha:.3g} x initial: {exc.status} at the initial point)"
            continue
        rho = sol.x[:-1] / problem.scale
        if problem.violation(rho) is not None:
            rho, _ = _backtrack(problem, point, rho) if problem.violation(point) is None else (point, 0.0)
        t = float(np.max(np.abs(rho * problem.scale - x0)))
        if problem.violation(rho) is None and (best is None or t < best[1]):
            improved = best is None or t < best[1] * (1 - rtol)
            best = (rho, t)
            point = rho
            if not improved:
                break
        else:
            break
    if best is None:
        point, alpha = feasible_start(problem, rho0)
        best = (point, float(np.max(np.abs(point * problem.scale - x0))))
        start_note = f" (no LP solution: scaled back to {alpha:.3g} x initial)"
    note = f"projected onto the feasible set: max deviation {best[1]:.3g} in {lps} LP(s){start_note}"
    return Projection(best[0], violation, best[1], lps, note)


def run_ccp(
    problem: DesignProblem,
    rho0: np.ndarray,
    *,
    tolerance: float = 1.001,
    max_iterations: int = 100,
    progress: Callable[[Iterate], None] | None = None,
    step: StepSolver | None = None,
) -> CCPResult:
    """Algorithm 1: iterate linearize -> solve -> accept until ``gamma_k / gamma_(k-1) < tolerance``.

    ``step(problem, rho, warm) -> (x, warm)`` solves one subproblem (default: the working-set LP,
    :func:`_solve_step`; :func:`cvxpy_step` for ``solver = "cvxpy:<NAME>"``).

    ``rho0`` (p,) is the initial design; if it violates the constraints it is first projected onto
    the feasible set (:func:`project_feasible`, recorded in ``CCPResult.projection``). Each accepted
    iterate satisfies the true constraints on the grid; on failure the last accepted iterate (or no
    filter, ``rho = 0``) is returned with a message naming the axis.
    """
    rho = np.asarray(rho0, dtype=float).copy()
    feasible = problem.violation(rho) is None
    iterations = [Iterate(0, problem.gamma(rho), 0.0, 0, "initial" + ("" if feasible else " (infeasible)"))]
    history: list[np.ndarray] = [rho.copy()] if feasible else []
    projection = None
    if not feasible:
        t0 = time.perf_counter()
        try:
            projection = project_feasible(problem, rho)
        except ValueError as exc:
            return _failed(problem, history, iterations, 1, exc)  # before the first step
        rho = projection.rho.copy()
        history.append(rho.copy())
        iterations.append(Iterate(0, problem.gamma(rho), time.perf_counter() - t0, 0, projection.note))
        if progress is not None:
            progress(iterations[-1])
    prev_gamma = problem.gamma(rho)
    status, message = "max_iterations", f"stopped after max_iterations = {max_iterations}"
    warm: WorkingSet | None = None
    solve = step or _solve_step
    for k in range(1, max_iterations + 1):
        t0 = time.perf_counter()
        note = ""
        try:
            x_new, warm = solve(problem, rho, warm)
            for _ in range(_REFINE_ROUNDS):  # the solution must hold between the grid's points too
                if not problem.add_violated_points(x_new[:-1] / problem.scale):
                    break
                x_new, warm = solve(problem, rho, warm)  # appended rows: the working set stays valid
        except (SubproblemError, ValueError) as exc:
            return _failed(problem, history, iterations, k, exc, projection)
        candidate = x_new[:-1] / problem.scale
        violated = problem.violation(candidate)
        if violated is not None:
            candidate, t = _backtrack(problem, rho, candidate)
            note = f"backtracked to t = {t:.3g} ({violated})"
        gamma = problem.gamma(candidate)
        if gamma < prev_gamma * (1 - 1e-9):
            status, message = "converged", f"no further improvement at iteration {k}"
            break
        step = Iterate(k, gamma, time.perf_counter() - t0, warm.size, note)
        iterations.append(step)
        if progress is not None:
            progress(step)
        rho = candidate
        history.append(rho.copy())
        if prev_gamma > 0 and gamma / prev_gamma < tolerance:
            status, message = "converged", f"gamma_k / gamma_(k-1) = {gamma / prev_gamma:.6f} < {tolerance}"
            break
        prev_gamma = gamma
    return CCPResult(history[-1], iterations, status, message, history, projection)


StepSolver = Callable[["DesignProblem", np.ndarray, "WorkingSet | None"], tuple[np.ndarray, "WorkingSet"]]


def cvxpy_step(solver: str) -> StepSolver:
    """A step solver running the cvxpy formulation of every row (``stagehil.design.reference``) with
    the cvxpy solver ``solver`` (a name in ``cvxpy.installed_solvers()``)."""

    def step(
        problem: DesignProblem, rho: np.ndarray, warm: WorkingSet | None
    ) -> tuple[np.ndarray, WorkingSet]:
        from stagehil.design.reference import reference_step

        try:
            gamma, rho_new = reference_step(problem, rho, solver)
        except Exception as exc:  # cvxpy raises SolverError, RuntimeError for a bad status
            raise SubproblemError(type(exc).__name__, f"cvxpy with {solver}: {exc}") from exc
        return np.concatenate([rho_new * problem.scale, [gamma]]), WorkingSet((), ())

    return step


def _solve_step(
    problem: DesignProblem, rho: np.ndarray, warm: WorkingSet | None
) -> tuple[np.ndarray, WorkingSet]:
    """Solve the subproblem linearized at ``rho``; returns ``x = [rho, gamma]`` (unscaled gamma)."""
    c, rows, cones, gamma_ref = problem.linearize(rho)
    x0 = np.concatenate([rho * problem.scale, [1.0]])
    sol = solve_subproblem(c, rows, cones, x0, warm=warm)
    x = sol.x.copy()
    x[-1] *= gamma_ref
    return x, sol.working_set


def _backtrack(problem: DesignProblem, rho: np.ndarray, candidate: np.ndarray) -> tuple[np.ndarray, float]:
    """Halve the step ``rho -> candidate`` until the true constraints hold (t = 0 keeps ``rho``)."""
    t = 1.0
    for _ in range(30):
        t *= 0.5
        trial = rho + t * (candidate - rho)
        if problem.violation(trial) is None:
            return trial, t
    return rho.copy(), 0.0


def _diagnose(problem: DesignProblem, rho: np.ndarray) -> str:
    """Name the designed axis whose constraints alone make the subproblem fail at ``rho``."""
    c, rows, cones, _ = problem.linearize(rho)
    x0 = np.concatenate([rho * problem.scale, [1.0]])
    for axis in problem.axes:
        mine = [r for r in rows if r.axis in (None, axis.name)]
        mine_c = [cn for cn in cones if cn.axis == axis.name]
        try:
            solve_subproblem(c, mine, mine_c, x0)
        except SubproblemError:
            return f"the constraints of axis {axis.name} cannot be met"
    return "no single axis is infeasible on its own (the axes conflict, or the solver failed numerically)"


def _failed(
    problem: DesignProblem,
    history: list[np.ndarray],
    iterations: list[Iterate],
    k: int,
    exc: Exception,
    projection: Projection | None = None,
) -> CCPResult:
    """A failed run: the last accepted iterate (or no filter) and a message naming axis and iteration."""
    rho = history[-1] if history else np.zeros(problem.n_rho)
    if isinstance(exc, SubproblemError):
        message = f"iteration {k}: subproblem failed ({exc.status}): {exc}; {_diagnose(problem, rho)}"
    else:
        message = f"iteration {k}: {exc}"
    if history:
        last = iterations[-1]
        label = f"iteration {last.k}" + (f", {last.note}" if last.note else "")
        message += f"; returning the last feasible iterate ({label})"
    else:
        message += "; returning no filter (rho = 0)"
    return CCPResult(rho, iterations, "failed", message, history or [rho], projection)


def build_problem(
    objective: str,
    axes: Sequence[DesignedAxis],
    G_obj: np.ndarray,
    D_pinv: np.ndarray,
    w: np.ndarray,
    phi_obj: Sequence[np.ndarray],
    loops: Sequence[LoopConstraints],
    checks: Sequence[LoopConstraints] = (),
    hf: Sequence[HighFrequencyBound] = (),
) -> DesignProblem:
    """Precompute ``X0 = D^+ (I + G) W`` and ``A1 = D^+ G W`` on the objective grid.

    ``G_obj`` (n_o, n_y, n_y), ``D_pinv`` = ``D^+`` (n_o, n_e, n_y), ``w`` (n_y,) the diagonal of W.
    """
    A1 = (D_pinv @ G_obj) * w[None, None, :]
    X0 = D_pinv * w[None, None, :] + A1
    return DesignProblem(
        objective, tuple(axes), X0, A1, tuple(phi_obj), tuple(loops), tuple(checks), tuple(hf)
    )
