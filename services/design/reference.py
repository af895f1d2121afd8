"""An independent, straightforward cvxpy formulation of one CCP step over *every* row.

Written directly from the papers' equations (complex affine expressions, no scaling, no working
set), it is slow by design: the tests use it to check that the working-set Clarabel solver of
``services.design.lp`` reaches the same optimum, and ``benchmarks/bench_design.py`` uses it as
the "rebuild the cvxpy problem every iteration" baseline. Only the ``frobenius`` objective with
gain and phase constraints is covered.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from services.design.ccp import DesignProblem


def reference_step(problem: DesignProblem, rho_k: np.ndarray) -> tuple[float, np.ndarray]:
    """Solve the subproblem linearized at ``rho_k``; returns ``(gamma, rho)``."""
    if problem.objective != "frobenius":
        raise ValueError("the reference formulation covers the 'frobenius' objective only")
    rho = cp.Variable(problem.n_rho)
    gamma = cp.Variable()
    X_k = problem.X(rho_k)
    n_y = X_k.shape[2]
    bound = -np.sum(np.abs(X_k) ** 2, axis=(1, 2))
    for j in range(n_y):
        col = problem.X0[:, :, j]
        owners = [i for i, a in enumerate(problem.axes) if a.index == j]
        # 2 Re<X_k, X(rho)> summed over column j, X(rho)[:, :, j] = X0 + A1 (F_j - 1)
        term = 2 * np.real(np.sum(np.conj(X_k[:, :, j]) * col, axis=1))
        if owners:
            i = owners[0]
            fm1 = problem.phi_obj[i] @ rho[problem.slices[i]]
            c = np.sum(np.conj(X_k[:, :, j]) * problem.A1[:, :, j], axis=1)
            bound = bound + term + 2 * cp.real(cp.multiply(c, fm1))
        else:
            bound = bound + term
    constraints = [gamma <= bound]
    for loop in problem.loops:
        z = 1 + loop.g + cp.multiply(loop.g, loop.phi @ rho[problem.slices[loop.axis]])
        z_k = problem.z(loop, rho_k)
        constraints.append(cp.real(cp.multiply(np.conj(z_k) / np.abs(z_k), z)) >= loop.ws)
        constraints.append(cp.real(cp.multiply(np.conj(1 + loop.g), z)) >= 0)
    prob = cp.Problem(cp.Maximize(gamma), constraints)
    prob.solve(solver=cp.CLARABEL)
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
