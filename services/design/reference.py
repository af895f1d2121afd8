"""An independent, straightforward cvxpy formulation of one CCP step over *every* row.

Written directly from the papers' equations (complex affine expressions, no scaling, no working
set), it is slow by design: the tests use it to check that the working-set Clarabel solver of
``stagehil.design.lp`` reaches the same optimum, and ``benchmarks/bench_design.py`` uses it as
the "rebuild the cvxpy problem every iteration" baseline. Both objectives and the optional
upper-bound (v_u) cones are covered.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
from stagehil.design.ccp import DesignProblem


def _X_columns(problem: DesignProblem, rho: cp.Variable) -> list:
    """Column ``j`` of ``X(rho) = D^+ (I + G F(rho)) W`` as a complex cvxpy expression (n_o, n_e)."""
    cols = []
    for j in range(problem.X0.shape[2]):
        owners = [i for i, a in enumerate(problem.axes) if a.index == j]
        if owners:
            i = owners[0]
            fm1 = problem.phi_obj[i] @ rho[problem.slices[i]]  # F_j - 1 on the objective grid (n_o,)
            cols.append(
                problem.X0[:, :, j] + cp.multiply(problem.A1[:, :, j], cp.reshape(fm1, (-1, 1), order="C"))
            )
        else:
            cols.append(problem.X0[:, :, j])
    return cols


def reference_step(
    problem: DesignProblem, rho_k: np.ndarray, solver: str = "CLARABEL"
) -> tuple[float, np.ndarray]:
    """Solve the subproblem linearized at ``rho_k`` over every row; returns ``(gamma, rho)``.

    Objective rows from the papers: ``frobenius`` (journal 21a) ``gamma <= 2 Re<X_k, X> - ||X_k||^2``
    per frequency; ``row-l1`` (conference 23) ``gamma <= sum_j Re(conj(x_k)/|x_k| x)`` per frequency
    and region. Constraints: gain tangent (21b / 24), exact phase, the ``|w_u|`` cones and the
    ``hf_gain_max`` cones ``|F_j| <= value``. ``solver``: any name in ``cvxpy.installed_solvers()``.
    """
    rho = cp.Variable(problem.n_rho)
    gamma = cp.Variable()
    X_k = problem.X(rho_k)
    cols = _X_columns(problem, rho)
    if problem.objective == "frobenius":
        bound = -np.sum(np.abs(X_k) ** 2, axis=(1, 2))
        for j, col in enumerate(cols):
            bound = bound + cp.sum(2 * cp.real(cp.multiply(np.conj(X_k[:, :, j]), col)), axis=1)
        constraints = [gamma <= bound]
    else:
        mag = np.abs(X_k)
        u = np.where(mag > 0, np.conj(X_k) / np.where(mag > 0, mag, 1.0), 0.0)
        row_sum = sum(cp.real(cp.multiply(u[:, :, j], col)) for j, col in enumerate(cols))  # (n_o, n_e)
        constraints = [gamma <= row_sum]
    for loop in problem.loops:
        z = 1 + loop.g + cp.multiply(loop.g, loop.phi @ rho[problem.slices[loop.axis]])
        z_k = problem.z(loop, rho_k)
        constraints.append(cp.real(cp.multiply(np.conj(z_k) / np.abs(z_k), z)) >= loop.ws)
        constraints.append(cp.real(cp.multiply(np.conj(1 + loop.g), z)) >= 0)
        if loop.wu is not None:
            keep = np.isfinite(loop.wu)
            constraints.append(cp.abs(z[keep]) <= loop.wu[keep])
    for hf in problem.hf:
        constraints.append(cp.abs(1 + hf.phi @ rho[problem.slices[hf.axis]]) <= hf.value)
    prob = cp.Problem(cp.Maximize(gamma), constraints)
    prob.solve(solver=solver)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        raise RuntimeError(f"reference step: cvxpy status {prob.status}")
    return float(prob.value), np.asarray(rho.value)


def reference_ccp(
    problem: DesignProblem, rho0: np.ndarray, tolerance: float = 1.001, max_iterations: int = 100
) -> tuple[np.ndarray, list[float]]:
    """Algorithm 1 with :func:`reference_step` (no safeguards): returns the last rho and the gammas."""
    rho = np.asarray(rho0, dtype=float)
    gammas = [problem.gamma(rho)]
    for _ in range(max_iterations):
        _, rho = reference_step(problem, rho)
        gammas.append(problem.gamma(rho))
        if len(gammas) > 2 and gammas[-1] / gammas[-2] < tolerance:
            break
    return rho, gammas
