"""One convex subproblem of the CCP, solved on a working set of rows (HiGHS simplex on the LP's
dual for a pure LP, Clarabel when there are cones).

The subproblem is ``maximize c @ x`` subject to linear rows ``A x <= b`` (grouped in blocks that
run along a frequency grid) and optional second-order cones ``||M_i x - m_i||_2 <= r_i`` (2-D,
one per frequency). Most rows are far from active, so the problem is solved on a small working
set (the rows nearest to activity at the current point, plus local minima of their slack along
frequency); the solution is then checked against *every* row and the violated ones are added
until none is violated. The result is the optimum of the full problem. A pure LP (no cones) is
solved by HiGHS as its dual (one row per variable, a column per working-set row), the added rows
appended to the same model so each round continues from the previous basis, and each CCP step
starts from the previous step's optimal basis (``WorkingSet.basis``); with cones (``v_u``,
``hf_gain_max``) Clarabel solves every round."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class RowBlock:
    """Linear rows ``A x[cols] <= b`` along one frequency grid; ``name`` identifies them in messages.

    ``cols``: the variables the rows involve (e.g. one axis' parameters), so ``A`` holds only those
    columns; None: all of ``x``."""

    name: str
    A: np.ndarray  # (m, n_x), or (m, width of cols)
    b: np.ndarray  # (m,)
    keep_all: bool = False  # always in the working set (e.g. variable bounds)
    axis: str | None = None  # the designed axis these rows constrain (None: shared, e.g. objective)
    cols: slice | None = None

    def slack(self, x: np.ndarray) -> np.ndarray:
        """``b - A x`` (m,): >= 0 where the rows hold."""
        return self.b - self.A @ (x if self.cols is None else x[self.cols])

    def dense(self, idx: np.ndarray, n_x: int) -> np.ndarray:
        """Rows ``idx`` over all ``n_x`` variables, (len(idx), n_x)."""
        if self.cols is None:
            return self.A[idx]
        out = np.zeros((idx.size, n_x))
        out[:, self.cols] = self.A[idx]
        return out


@dataclass(frozen=True)
class ConeBlock:
    """2-D second-order cones ``|| M[i] x + m[i] ||_2 <= r[i]``, one per frequency."""

    name: str
    M: np.ndarray  # (m, 2, n_x)
    m: np.ndarray  # (m, 2)
    r: np.ndarray  # (m,)
    axis: str | None = None  # the designed axis these cones constrain


@dataclass(frozen=True)
class LPBasis:
    """An optimal simplex basis by row identity, to warm-start the next subproblem (same blocks,
    nearby coefficients): per row block the indices of the rows at their bound (active), and per
    variable whether it is basic."""

    at_bound: tuple[np.ndarray, ...]
    basic_vars: tuple[bool, ...]


@dataclass(frozen=True)
class WorkingSet:
    """Selected row indices per block (``rows``) and per cone block (``cones``); ``basis``: the HiGHS
    basis at the solution (None from Clarabel)."""

    rows: tuple[np.ndarray, ...]
    cones: tuple[np.ndarray, ...]
    basis: LPBasis | None = None

    @property
    def size(self) -> int:
        return sum(s.size for s in self.rows) + sum(s.size for s in self.cones)


@dataclass(frozen=True)
class SubproblemSolution:
    x: np.ndarray
    rounds: int  # working-set rounds
    working_set: WorkingSet  # the final working set (the rows near activity at x)


class SubproblemError(RuntimeError):
    """The subproblem could not be solved (infeasible or numerical failure)."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status


def _pick(slack: np.ndarray, k_smallest: int, window: float) -> np.ndarray:
    """Rows worth keeping: the ``k_smallest`` slacks and local slack minima below ``window``."""
    m = slack.size
    if m <= k_smallest:
        return np.arange(m)
    keep = np.zeros(m, dtype=bool)
    keep[np.argpartition(slack, k_smallest)[:k_smallest]] = True
    interior = (slack[1:-1] <= slack[:-2]) & (slack[1:-1] <= slack[2:])
    local = np.flatnonzero(interior) + 1
    keep[local[slack[local] < window]] = True
    return np.flatnonzero(keep)


def _violated(viol: np.ndarray, tol: float, limit: int = 8, stencil: int = 1) -> np.ndarray:
    """Violated rows to add: each local maximum of the violation along frequency (one per bump)
    with ``stencil`` neighbours on each side, so the bump's peak cannot just slide to the next row."""
    bad = viol > tol
    if not bad.any():
        return np.empty(0, dtype=int)
    padded = np.concatenate([[-np.inf], viol, [-np.inf]])
    peak = np.flatnonzero(bad & (padded[1:-1] >= padded[:-2]) & (padded[1:-1] >= padded[2:]))
    peak = peak[np.argsort(viol[peak])[::-1][:limit]]
    return _widen(peak, viol.size, stencil)


def _widen(idx: np.ndarray, size: int, stencil: int) -> np.ndarray:
    """``idx`` and its ``stencil`` neighbours on each side (within ``range(size)``)."""
    around = (idx[:, None] + np.arange(-stencil, stencil + 1)[None, :]).ravel()
    return np.unique(around[(around >= 0) & (around < size)])


def _cone_slack(blk: ConeBlock, x: np.ndarray) -> np.ndarray:
    """Relative slack ``(r - ||M x + m||) / r`` of every cone of the block."""
    return (blk.r - np.linalg.norm(blk.M @ x + blk.m, axis=1)) / np.maximum(blk.r, 1e-300)


def _add(mask: np.ndarray, idx: np.ndarray) -> int:
    """Set ``mask[idx]``; return how many were not set before."""
    new = int(np.count_nonzero(~mask[idx]))
    mask[idx] = True
    return new


# HiGHS statuses of the dual LP -> the primal's: the dual of an infeasible LP is unbounded or infeasible
_HIGHS_STATUS = {
    "kUnbounded": "PrimalInfeasible",
    "kInfeasible": "PrimalInfeasible",
    "kUnboundedOrInfeasible": "PrimalInfeasible",
}
_highs_started = False


def _new_highs():
    """A silent HiGHS instance, or None if highspy is not installed."""
    global _highs_started
    try:
        import highspy
    except ImportError:
        return None
    if _highs_started:
        h = highspy.Highs()
    else:
        # the first instance prints a banner on the C-level stdout: keep it out of our output
        sys.stdout.flush()
        saved = os.dup(1)
        try:
            with open(os.devnull, "wb") as null:
                os.dup2(null.fileno(), 1)
                h = highspy.Highs()
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        _highs_started = True
    h.setOptionValue("output_flag", False)
    h.setOptionValue("presolve", "off")
    h.setOptionValue("primal_feasibility_tolerance", 1e-10)
    h.setOptionValue("dual_feasibility_tolerance", 1e-10)
    return h


class _HighsLP:
    """The working-set LP ``max c @ x, A x <= b`` (x free) solved as its dual in one HiGHS model:
    ``min b @ y, A^T y = c, y >= 0``, whose ``n`` rows (one per variable, ~25) are far fewer than the
    working set's rows (hundreds), so each simplex step is cheap; ``x`` is the dual of the equality
    rows. A working-set row is a column of the dual: columns are only ever appended (at ``y = 0``,
    keeping the dual feasible), so every re-solve continues from the previous basis (primal simplex).
    """

    def __init__(self, h, c: np.ndarray, sizes: list[int]) -> None:
        import highspy

        self.hs = highspy
        self.h, self.n, self.inf = h, c.size, highspy.kHighsInf
        self.optimal = highspy.HighsModelStatus.kOptimal
        h.setOptionValue("simplex_strategy", 4)  # primal simplex: appended columns keep y feasible
        c = np.asarray(c, dtype=float)
        h.addRows(self.n, c, c, 0, np.zeros(self.n, dtype=np.int32), np.zeros(0, dtype=np.int32), np.zeros(0))
        self.block = np.empty(0, dtype=np.intp)  # block of every working-set row (dual column), in order
        self.index = np.empty(0, dtype=np.intp)  # its index within the block
        self.offset = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)  # block j: rows offset[j]...

    def add_rows(self, rows: list[RowBlock], idx: list[np.ndarray]) -> None:
        """Append rows ``idx[j]`` of every block ``rows[j]`` (remembering each row's block and index)."""
        self.block = np.concatenate([self.block, *(np.full(i.size, j) for j, i in enumerate(idx))])
        self.index = np.concatenate([self.index, *idx])
        values, entries, lengths, b = [], [], [], []
        for blk, i in zip(rows, idx, strict=True):
            if i.size:
                span = np.arange(self.n)[blk.cols if blk.cols is not None else slice(None)]
                values.append(blk.A[i].ravel())
                entries.append(np.tile(span.astype(np.int32), i.size))
                lengths.append(np.full(i.size, span.size))
                b.append(blk.b[i])
        if b:
            lengths = np.concatenate(lengths)
            starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int32)
            b = np.concatenate(b)
            k, nnz = b.size, int(lengths.sum())
            self.h.addCols(
                k,
                b,
                np.zeros(k),
                np.full(k, self.inf),
                nnz,
                starts,
                np.concatenate(entries),
                np.concatenate(values),
            )

    def solve(self, rounds: int) -> np.ndarray:
        self.h.run()
        status = self.h.getModelStatus()
        if status != self.optimal:
            name = str(status).split(".")[-1]
            name = _HIGHS_STATUS.get(name, name)
            rows = self.h.getNumCol()
            raise SubproblemError(name, f"HiGHS: {name} on {rows} rows (working-set round {rounds})")
        return np.asarray(self.h.getSolution().row_dual)

    def basis(self) -> LPBasis:
        """The current basis by row identity: the working-set rows whose dual columns are basic (the
        active rows) and the variables whose dual rows are not."""
        b = self.h.getBasis()
        basic = self.hs.HighsBasisStatus.kBasic
        active = np.array([s == basic for s in b.col_status], dtype=bool)
        at = tuple(self.index[active & (self.block == j)] for j in range(self.offset.size - 1))
        return LPBasis(at, tuple(s != basic for s in b.row_status))

    def set_basis(self, basis: LPBasis) -> bool:
        """Start from ``basis`` (an earlier model's, mapped onto these rows by identity); False (and a
        cold start) if it does not fit this model."""
        sizes = np.diff(self.offset)
        if len(basis.at_bound) != sizes.size or any(
            idx.size and idx.max() >= size for idx, size in zip(basis.at_bound, sizes, strict=True)
        ):
            return False
        at = np.zeros(int(self.offset[-1]), dtype=bool)  # every row of every block, by global id
        for j, idx in enumerate(basis.at_bound):
            at[self.offset[j] + idx] = True
        active = at[self.offset[self.block] + self.index]
        # a basis of the dual has n basic entries: the active rows' columns and the nonbasic variables' rows
        if len(basis.basic_vars) != self.n or active.sum() != sum(basis.basic_vars):
            return False
        st = self.hs.HighsBasisStatus
        hb = self.hs.HighsBasis()
        hb.col_status = [st.kBasic if v else st.kLower for v in active.tolist()]
        hb.row_status = [st.kLower if v else st.kBasic for v in basis.basic_vars]
        hb.valid = True
        return self.h.setBasis(hb) == self.hs.HighsStatus.kOk


def solve_subproblem(
    c: np.ndarray,
    rows: list[RowBlock],
    cones: list[ConeBlock],
    x_current: np.ndarray,
    *,
    warm: WorkingSet | None = None,
    k_smallest: int = 16,
    window: float = 0.05,
    check_tol: float = 1e-8,
    max_rounds: int = 30,
    stencil: int = 2,
) -> SubproblemSolution:
    """Maximize ``c @ x`` over all ``rows`` and ``cones`` (see the module docstring).

    Rows are expected to be normalized (unit coefficient norm) so slacks are comparable; a
    violation below ``check_tol`` is accepted. ``warm`` (the previous solution's working set,
    same blocks) seeds the working set. Raises SubproblemError when Clarabel reports
    infeasibility or fails.
    """
    n_x = c.size
    # working sets as boolean masks, one per block
    lin_mask = []
    for j, blk in enumerate(rows):
        mask = np.zeros(blk.b.size, dtype=bool)
        mask[np.arange(blk.b.size) if blk.keep_all else _pick(blk.slack(x_current), k_smallest, window)] = (
            True
        )
        if warm is not None and j < len(warm.rows):
            mask[warm.rows[j]] = True
        lin_mask.append(mask)
    cone_mask = []
    for j, blk in enumerate(cones):
        mask = np.zeros(blk.r.size, dtype=bool)
        mask[_pick(_cone_slack(blk, x_current), k_smallest, window)] = True
        if warm is not None and j < len(warm.cones):
            mask[warm.cones[j]] = True
        cone_mask.append(mask)

    highs = _new_highs() if not cones else None
    lp = _HighsLP(highs, c, [blk.b.size for blk in rows]) if highs is not None else None
    in_model = [np.zeros_like(mask) for mask in lin_mask]  # rows already in the HiGHS model
    if lp is None:  # imported here: scipy.sparse alone is ~0.1 s of a `stagehil design` start
        import clarabel
        import scipy.sparse as sp

        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        P = sp.csc_matrix((n_x, n_x))
    for rounds in range(1, max_rounds + 1):
        if lp is not None:
            new = [mask & ~done for mask, done in zip(lin_mask, in_model, strict=True)]
            lp.add_rows(rows, [np.flatnonzero(m) for m in new])
            for done, mask in zip(in_model, lin_mask, strict=True):
                done |= mask
            if rounds == 1 and warm is not None and warm.basis is not None:
                lp.set_basis(warm.basis)
            x = lp.solve(rounds)
            near = _settle(rows, lin_mask, cones, cone_mask, x, check_tol, window, stencil)
            if near is not None:
                return SubproblemSolution(x, rounds, replace(near, basis=lp.basis()))
            continue
        A_parts = [blk.dense(np.flatnonzero(mask), n_x) for blk, mask in zip(rows, lin_mask, strict=True)]
        b_parts = [blk.b[mask] for blk, mask in zip(rows, lin_mask, strict=True)]
        n_lin = sum(a.shape[0] for a in A_parts)
        cone_types: list = [clarabel.NonnegativeConeT(n_lin)] if n_lin else []
        for blk, mask in zip(cones, cone_mask, strict=True):
            # s = b - A x in SOC(3): s = [r, M x + m] -> A = [0; -M], b = [r; m]
            k = int(mask.sum())
            A_c = np.zeros((k, 3, n_x))
            A_c[:, 1:, :] = -blk.M[mask]
            A_parts.append(A_c.reshape(-1, n_x))
            b_parts.append(np.column_stack([blk.r[mask], blk.m[mask]]).ravel())
            cone_types += [clarabel.SecondOrderConeT(3)] * k
        A = sp.csc_matrix(np.vstack(A_parts))
        b = np.concatenate(b_parts)
        solver = clarabel.DefaultSolver(P, -c, A, b, cone_types, settings)
        sol = solver.solve()
        status = str(sol.status).split(".")[-1]
        if status not in ("Solved", "AlmostSolved"):
            raise SubproblemError(status, f"Clarabel: {status} on {b.size} rows (working-set round {rounds})")
        x = np.asarray(sol.x)
        near = _settle(rows, lin_mask, cones, cone_mask, x, check_tol, window, stencil)
        if near is not None:
            return SubproblemSolution(x, rounds, near)
    raise SubproblemError("MaxRounds", f"working set did not settle in {max_rounds} rounds")


def _settle(
    rows: list[RowBlock],
    lin_mask: list[np.ndarray],
    cones: list[ConeBlock],
    cone_mask: list[np.ndarray],
    x: np.ndarray,
    check_tol: float,
    window: float,
    stencil: int,
) -> WorkingSet | None:
    """Add the rows and cones ``x`` violates to the working set; if there are none, the final working
    set (the rows near activity at ``x``), else None."""
    added = 0
    slacks = [blk.slack(x) for blk in rows]
    cone_slacks = [_cone_slack(blk, x) for blk in cones]
    for slack, mask in zip(slacks, lin_mask, strict=True):
        added += _add(mask, _violated(-slack, check_tol))
    for slack, mask in zip(cone_slacks, cone_mask, strict=True):
        added += _add(mask, _violated(-slack, check_tol))
    if added:
        return None
    near = tuple(
        _widen(np.flatnonzero(mask & (slack < window)), slack.size, stencil)
        for slack, mask in zip(slacks, lin_mask, strict=True)
    )
    near_c = tuple(
        np.flatnonzero(mask & (slack < window)) for slack, mask in zip(cone_slacks, cone_mask, strict=True)
    )
    return WorkingSet(near, near_c)
