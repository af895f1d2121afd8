"""Reference model of the simulated 6-DOF scan stage, from ``stage_fmu/stage.toml`` (``stage.params``).

The same file feeds the FMU (``stagehil.stage.fmu_build``); this module is the independent Python
truth the FMU and the measurement service are checked against.

Plant (axis order ``stagehil.axes.AXES``, SI units: m, rad, N, N·m)::

    M qdd = w,   w = allocation @ F + Fd + d                      applied wrench at the POC
    etadd_k + 2 zeta_k omega_k etad_k + omega_k^2 eta_k = input_k . w
    y = sensor @ (q + sum_k output_k eta_k)

State vector (n = 12 + 2 n_modes)::

    x = [q (6), qd (6), omega_1 eta_1 .. omega_m eta_m, etad_1 .. etad_m]

(the modal positions are scaled by omega_k so that the modal blocks of A are balanced).
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import scipy.linalg
from stagehil.stage.params import (  # re-exported: the model's parameters and their reader
    N_AXES,
    StageParams,
    default_params_path,
    load_stage_params,
    parse_stage_params,
    stage_fmu_dir,
)

__all__ = [
    "N_AXES",
    "StageParams",
    "closed_loop_matrix",
    "default_params_path",
    "load_stage_params",
    "mass_matrix",
    "parse_stage_params",
    "sampled_open_loop",
    "stage_fmu_dir",
]

# Permutation from axis order (x, y, theta_z, z, theta_x, theta_y) to the rigid-body order
# (x, y, z, theta_x, theta_y, theta_z) in which the mass matrix is written.
_AXIS_TO_BODY = (0, 1, 5, 2, 3, 4)


def mass_matrix(params: StageParams) -> np.ndarray:
    """Rigid-body mass matrix (6, 6) at the POC in axis order (kg, kg·m, kg·m²).

    With r the CoG offset and [r]x its cross-product matrix, in body order (v, omega)::

        M = [[m I, -m [r]x], [m [r]x, J + m (|r|^2 I - r r^T)]]
    """
    m = params.mass
    r = params.cog_offset
    rx = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    J = np.diag(params.inertia) + m * (float(r @ r) * np.eye(3) - np.outer(r, r))
    mb = np.block([[m * np.eye(3), -m * rx], [m * rx, J]])
    p = list(_AXIS_TO_BODY)
    return mb[np.ix_(p, p)]


def plant_state_space(params: StageParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Continuous-time plant ``(A, B, C, D)`` from inputs ``[F (6), Fd (6)]`` to measured ``y`` (6).

    Shapes: A (n, n), B (n, 12), C (6, n), D (6, 12) = 0 with n = 12 + 2 n_modes; state order as in
    the module docstring. Units SI (m, rad, N, N·m, s). Disturbances and noise are not included.
    """
    n, nm = params.n_states, params.n_modes
    minv = np.linalg.inv(mass_matrix(params))
    A = np.zeros((n, n))
    bw = np.zeros((n, 6))  # from the applied wrench w
    A[0:6, 6:12] = np.eye(6)
    bw[6:12, :] = minv
    C = np.zeros((6, n))
    C[:, 0:6] = params.sensor
    for k, mode in enumerate(params.modes):
        om = 2.0 * math.pi * mode.freq_hz
        ip, iv = 12 + k, 12 + nm + k
        A[ip, iv] = om
        A[iv, ip] = -om
        A[iv, iv] = -2.0 * mode.damping * om
        bw[iv, :] = mode.input
        C[:, ip] = params.sensor @ mode.output / om
    B = np.hstack([bw @ params.allocation, bw])
    D = np.zeros((6, 12))
    return A, B, C, D


def plant_discrete(params: StageParams, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation ``(Ad, Bd, C, D)`` of the plant for step ``h`` (s)."""
    A, B, C, D = plant_state_space(params)
    n, nu = B.shape
    aug = np.zeros((n + nu, n + nu))
    aug[:n, :n] = A * h
    aug[:n, n:] = B * h
    e = scipy.linalg.expm(aug)
    return e[:n, :n], e[:n, n:], C, D


def plant_frequency_response(params: StageParams, freq_hz: np.ndarray) -> np.ndarray:
    """Exact frequency response (n_f, 6, 6) complex from commanded wrench F to measured y.

    Entry ``[k, i, j]`` is the response of output ``AXES[i]`` to input ``AXES[j]`` at ``freq_hz[k]``
    (Hz, must be non-zero: the rigid body is a double integrator). Units m/N, rad/(N·m), ...
    """
    f = np.asarray(freq_hz, dtype=float).reshape(-1)
    if np.any(f == 0):
        raise ValueError("plant_frequency_response: freq_hz must be non-zero (double integrator)")
    s = 2j * math.pi * f
    minv = np.linalg.inv(mass_matrix(params))
    g = minv[None, :, :] / (s**2)[:, None, None]
    for mode in params.modes:
        om = 2.0 * math.pi * mode.freq_hz
        den = s**2 + 2.0 * mode.damping * om * s + om**2
        g = g + np.outer(mode.output, mode.input)[None, :, :] / den[:, None, None]
    return np.einsum("ij,fjk,kl->fil", params.sensor, g, params.allocation)


def normalized_position(params: StageParams, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised stroke coordinates ``(xi, eta)`` in [-1, 1] of POC positions x, y (m)."""
    x0, x1 = params.stroke_x
    y0, y1 = params.stroke_y
    xi = (2.0 * np.asarray(x, dtype=float) - (x0 + x1)) / (x1 - x0)
    eta = (2.0 * np.asarray(y, dtype=float) - (y0 + y1)) / (y1 - y0)
    return xi, eta


def ripple_force(params: StageParams, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Motor force ripple (..., 6) in N / N·m at POC positions x, y (m), unscaled."""
    r = params.disturbance.ripple
    x = np.asarray(x, dtype=float)
    xi, eta = normalized_position(params, x, y)
    p = r.profile
    amp = 1.0 + p[0] * xi + p[1] * xi * xi + p[2] * eta + p[3] * xi * eta
    th = 2.0 * math.pi * x / r.period_m
    s, c = np.sin(th), np.cos(th)
    s2, c2 = 2.0 * s * c, c * c - s * s
    shape = s[..., None] * r.sin1 + c[..., None] * r.cos1 + s2[..., None] * r.sin2 + c2[..., None] * r.cos2
    return amp[..., None] * shape


def cable_force(params: StageParams, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cable-slab wrench (..., 6) in N / N·m at POC positions x, y (m), unscaled."""
    cb = params.disturbance.cable
    x = np.asarray(x, dtype=float)
    xi, eta = normalized_position(params, x, y)
    per = np.sin(2.0 * math.pi * x / cb.period_m)
    xi_, eta_, per_ = xi[..., None], eta[..., None], per[..., None]
    return (
        cb.offset
        + cb.linear_x * xi_
        + cb.quadratic_x * xi_ * xi_
        + cb.linear_y * eta_
        + (cb.periodic + cb.periodic_x * xi_) * per_
    )


_MASK64 = (1 << 64) - 1


def _splitmix64(state: int) -> tuple[int, int]:
    state = (state + 0x9E3779B97F4A7C15) & _MASK64
    z = state
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return state, z ^ (z >> 31)


def floor_phases(params: StageParams, seed: int) -> np.ndarray:
    """Phases (n_floor, 6) in rad of the floor-vibration sinusoids for FMU parameter ``seed``.

    Same stream as the C code: splitmix64 started at ``uint32(seed) ^ 0xD1B54A32D192ED03``.
    """
    state = ((seed & 0xFFFFFFFF) ^ 0xD1B54A32D192ED03) & _MASK64
    n = params.disturbance.floor.freq_hz.size
    out = np.empty((n, 6))
    for k in range(n):
        for j in range(6):
            state, z = _splitmix64(state)
            out[k, j] = 2.0 * math.pi * ((z >> 11) * 2.0**-53)
    return out


def floor_force(params: StageParams, t: np.ndarray, seed: int) -> np.ndarray:
    """Floor-vibration wrench (..., 6) in N / N·m at times t (s), unscaled."""
    fl = params.disturbance.floor
    t = np.asarray(t, dtype=float)
    ph = floor_phases(params, seed)
    wt = 2.0 * math.pi * fl.freq_hz * t[..., None]  # (..., n)
    a = fl.amplitude * np.cos(ph)
    b = fl.amplitude * np.sin(ph)
    return np.sin(wt) @ a + np.cos(wt) @ b


def disturbance_wrench(
    params: StageParams,
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    seed: int,
    *,
    floor: bool = True,
    ripple: bool = True,
    cable: bool = True,
    scale: float | None = None,
) -> np.ndarray:
    """Total generated disturbance wrench (..., 6) in N / N·m at times t (s), POC positions x, y (m).

    Mirrors the FMU's ``d`` output (per-source switches, global ``scale``, default from the file).
    """
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(t.shape, np.shape(x), np.shape(y))
    d = np.zeros((*shape, 6))
    if floor:
        d = d + floor_force(params, np.broadcast_to(t, shape), seed)
    if ripple:
        d = d + ripple_force(params, np.broadcast_to(x, shape), np.broadcast_to(y, shape))
    if cable:
        d = d + cable_force(params, np.broadcast_to(x, shape), np.broadcast_to(y, shape))
    return (params.disturbance.scale if scale is None else scale) * d


class _DiscreteController(Protocol):
    rate_hz: float

    def response(self, freq_hz: np.ndarray) -> np.ndarray: ...  # (n_f, 6) diagonal, complex

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...


def sampled_plant_response(params: StageParams, freq_hz: np.ndarray, rate_hz: float) -> np.ndarray:
    """Exact sampled plant ``P(e^{jwT})`` (n_f, 6, 6) complex from the commanded wrench F, held by a
    zero-order hold over each sample interval ``T = 1 / rate_hz``, to the sampled measured y.

    ``P(z) = C (z I - Ad)^-1 Bd`` with ``(Ad, Bd)`` from :func:`plant_discrete`; ``y_{k+1}`` responds to
    ``F_k`` (one sample of delay from the hold, no feedthrough). ``freq_hz`` (n_f,) in Hz, non-zero.
    """
    f = np.asarray(freq_hz, dtype=float).reshape(-1)
    if np.any(f == 0):
        raise ValueError("sampled_plant_response: freq_hz must be non-zero (double integrator)")
    Ad, Bd, C, _ = plant_discrete(params, 1.0 / float(rate_hz))
    Bf = Bd[:, :N_AXES]
    z = np.exp(2j * math.pi * f / float(rate_hz))
    n = Ad.shape[0]
    out = np.empty((f.size, N_AXES, N_AXES), dtype=np.complex128)
    for i0 in range(0, f.size, 512):  # batched solves of (z I - Ad) X = Bd (Ad is not diagonalizable)
        zz = z[i0 : i0 + 512]
        lhs = zz[:, None, None] * np.eye(n) - Ad[None, :, :]
        x = np.linalg.solve(lhs, np.broadcast_to(Bf.astype(np.complex128), (zz.size, n, N_AXES)))
        out[i0 : i0 + zz.size] = np.einsum("in,fnj->fij", C, x)
    return out


def sampled_open_loop(
    params: StageParams, freq_hz: np.ndarray, rate_hz: float, controller: _DiscreteController
) -> np.ndarray:
    """Exact sampled open loop ``G(e^{jwT}) = P(e^{jwT}) C(e^{jwT})`` (n_f, 6, 6) complex, from the input
    of G (``u_G``, error units) to the measured y, for the timing of ``stagehil.stage.runner``: the
    command computed from ``y_k`` is applied over ``[t_k, t_k+1)`` by the zero-order hold.

    ``controller``: a discrete controller at ``rate_hz`` (``stagehil.stage.controller.Controller``) whose
    ``response`` gives the (n_f, 6) diagonal. ``freq_hz`` (n_f,) in Hz, non-zero.
    """
    if abs(float(controller.rate_hz) - float(rate_hz)) > 1e-9 * float(rate_hz):
        raise ValueError(f"controller is discretized at {controller.rate_hz} Hz, not at rate_hz = {rate_hz}")
    P = sampled_plant_response(params, freq_hz, rate_hz)
    return P * controller.response(np.asarray(freq_hz, dtype=float).reshape(-1))[:, None, :]


def closed_loop_matrix(
    params: StageParams,
    rate_hz: float,
    controller: _DiscreteController,
    filter_ss: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """State matrix of the discrete closed loop ``e = -y -> F -> C -> P -> y`` (the runner's timing).

    ``filter_ss``: optional discrete state space ``(A, B, C, D)`` of the resonant filter slot (6 -> 6);
    identity if ``None``. State order ``[plant (n_p), filter (n_f), controller (n_c)]``; the loop is
    stable iff every eigenvalue lies strictly inside the unit circle.
    """
    Ad, Bd, Cp, _ = plant_discrete(params, 1.0 / float(rate_hz))
    Bp = Bd[:, :N_AXES]
    Ac, Bc, Cc, Dc = controller.state_space()
    if filter_ss is None:
        Af, Bf, Cf, Df = np.zeros((0, 0)), np.zeros((0, N_AXES)), np.zeros((N_AXES, 0)), np.eye(N_AXES)
    else:
        Af, Bf, Cf, Df = (np.asarray(m, dtype=float) for m in filter_ss)
    n_p, n_f, n_c = Ad.shape[0], Af.shape[0], Ac.shape[0]
    # e = -Cp x;  v = Cf xf + Df e;  u = Cc xc + Dc v
    A = np.zeros((n_p + n_f + n_c,) * 2)
    p, fl, c = slice(0, n_p), slice(n_p, n_p + n_f), slice(n_p + n_f, n_p + n_f + n_c)
    A[p, p] = Ad - Bp @ Dc @ Df @ Cp
    A[p, fl] = Bp @ Dc @ Cf
    A[p, c] = Bp @ Cc
    A[fl, p] = -Bf @ Cp
    A[fl, fl] = Af
    A[c, p] = -Bc @ Df @ Cp
    A[c, fl] = Bc @ Cf
    A[c, c] = Ac
    return A
