"""Initial resonant filters by stable resonant modes (journal Sec. III.C, eqs. 13-15; Atsumi 2007).

Each mode (eq. 13) is ``F_r(s) = (kappa s^2 + kappa psi s) / (s^2 + 2 zeta w_r s + w_r^2)``, i.e.
``rho1 = kappa psi`` (coefficient of ``s``) and ``rho2 = kappa`` (of ``s^2``). At ``s = j w_r``::

    F_r(j w_r) = kappa (psi + j w_r) / (2 zeta w_r).

With ``F = 1 + F_r`` the return difference factors as ``1 + G F = (1 + G)(1 + T F_r)``,
``T = G / (1 + G)``. The design asks ``1 + T F_r(j w_r) = K`` (a positive real: the locus is pushed
radially away from -1 by the factor K), i.e. ``F_r(j w_r) = (K - 1) T^-1(j w_r)``, hence
``|S(j w_r)| = |S0(j w_r)| / K``. Matching argument and modulus gives exactly eqs. 14-15:

* eq. 14: ``psi = w_r Re{T^-1} / Im{T^-1}`` (the direction ``(psi, w_r)`` is parallel to ``T^-1``);
* eq. 15: ``kappa = +- 2 zeta w_r (K - 1) |T^-1| / sqrt(psi^2 + w_r^2)``, with ``+`` when
  ``angle(T^-1) = atan2(w_r, psi)`` and ``-`` when ``angle(T^-1) = atan2(-w_r, -psi)``.

Because ``(psi, w_r) = (w_r / Im{T^-1}) (Re{T^-1}, Im{T^-1})``, the sign rule of eq. 15 is simply
``sign(kappa) = sign(Im{T^-1(j w_r)})``, and the pair simplifies to the closed form used here::

    rho2 = kappa       = 2 zeta (K - 1) Im{T^-1(j w_r)}
    rho1 = kappa psi   = 2 zeta w_r (K - 1) Re{T^-1(j w_r)}

which is identical to eqs. 14-15 whenever ``Im{T^-1} != 0`` and stays finite in the degenerate case
``Im{T^-1} = 0`` (real ``G(j w_r)``, where ``psi`` is infinite and the limit is ``rho2 = 0``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from stagehil.filters import FilterBank, Resonance, _check_axes_seq
from stagehil.frd import interpolate_response


def _check_positive(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    return v


def stable_resonant_mode(G_kk_at_wr: complex, f_hz: float, zeta: float, K: float) -> tuple[float, float]:
    """``(rho1, rho2) = (kappa psi, kappa)`` of one stable resonant mode (eqs. 13-15, sign rule above).

    ``G_kk_at_wr``: SISO open loop at ``w_r = 2 pi f_hz`` [Hz]; ``zeta`` > 0; ``K`` > 0 the factor by
    which ``|S(j w_r)|`` is divided (``K > 1`` improves rejection). Raises ValueError for ``G = 0`` or
    ``G = -1`` (``T^-1`` infinite / zero) and non-finite input.
    """
    f_hz = _check_positive("f_hz", f_hz)
    zeta = _check_positive("zeta", zeta)
    K = _check_positive("K", K)
    g = complex(G_kk_at_wr)
    if not (math.isfinite(g.real) and math.isfinite(g.imag)):
        raise ValueError(f"G_kk(j w_r) must be finite, got {g!r}")
    if g == 0:
        raise ValueError("G_kk(j w_r) = 0: T^-1 = 1 + 1/G is infinite, no resonant mode can be designed")
    if g == -1:
        raise ValueError("G_kk(j w_r) = -1: the baseline loop is singular at w_r (S0 infinite)")
    t_inv = 1.0 + 1.0 / g
    w = 2.0 * math.pi * f_hz
    rho1 = 2.0 * zeta * w * (K - 1.0) * t_inv.real
    rho2 = 2.0 * zeta * (K - 1.0) * t_inv.imag
    return rho1, rho2


def initial_filters(
    freq_hz: Any,
    G: np.ndarray,
    axes: Sequence[str],
    resonances_hz: Mapping[str, Sequence[float]],
    zeta: float,
    K: float,
    G_at: Callable[[float], np.ndarray] | None = None,
) -> FilterBank:
    """Initial :class:`FilterBank` by stable resonant modes.

    ``freq_hz`` (n_f,) strictly increasing [Hz]; ``G`` (n_f, n, n) open-loop FRD on it, rows/columns in
    ``axes`` order; ``resonances_hz`` axis -> centre frequencies [Hz]; ``zeta``, ``K`` shared by every mode.
    ``G_kk(j w_r)`` is ``G_at(f_r)[k, k]`` if ``G_at`` (f_hz -> (n, n) complex) is given, else the FRD
    interpolated as ``stagehil.frd.interpolate_response`` does (exact on grid points);
    f_r outside ``[freq_hz[0], freq_hz[-1]]`` is then a ValueError naming the axis.

    Each mode is designed independently from the SISO loop ``G_kk`` (as in the paper), so
    ``|S_kk(j w_r)| = |S0_kk(j w_r)| / K`` holds exactly for one mode per axis; with several modes on
    an axis the other modes' tails perturb ``F(j w_r)`` and it holds only approximately (well when the
    modes are separated by many bandwidths ``2 zeta w_r``). Axes with an empty list get no filter;
    the bank's axis order follows ``axes``.
    """
    f = np.asarray(freq_hz, dtype=float)
    if f.ndim != 1 or f.size < 1 or not np.all(np.isfinite(f)):
        raise ValueError(f"freq_hz must be a finite 1-D array, got shape {f.shape}")
    if f.size > 1 and not np.all(np.diff(f) > 0):
        raise ValueError("freq_hz must be strictly increasing")
    axes = _check_axes_seq(axes, "initial_filters")
    if len(set(axes)) != len(axes):
        raise ValueError(f"initial_filters: duplicate axis names in {axes}")
    Gm = np.asarray(G)
    n = len(axes)
    if Gm.shape != (f.size, n, n):
        raise ValueError(f"G must have shape (n_f, n, n) = ({f.size}, {n}, {n}), got {Gm.shape}")
    zeta = _check_positive("zeta", zeta)
    K = _check_positive("K", K)
    if not isinstance(resonances_hz, Mapping):
        raise ValueError("resonances_hz must be a mapping axis -> sequence of frequencies in Hz")
    for a in resonances_hz:
        if a not in axes:
            raise ValueError(f"resonances_hz: axis {a!r} is not among the FRD axes {axes}")

    pairs = []
    for k, axis in enumerate(axes):
        if axis not in resonances_hz:
            continue
        fr_list = [float(v) for v in np.asarray(resonances_hz[axis], dtype=float).reshape(-1)]
        if not fr_list:
            continue
        if len(set(fr_list)) != len(fr_list):
            raise ValueError(f"axis {axis!r}: duplicate resonance frequencies {fr_list}")
        res = []
        for i, fr in enumerate(fr_list):
            where = f"axis {axis!r} resonance {i} (f_r={fr} Hz)"
            if not math.isfinite(fr) or fr <= 0:
                raise ValueError(f"{where}: f_r must be finite and > 0")
            if G_at is None:
                if not (f[0] <= fr <= f[-1]):
                    raise ValueError(
                        f"{where}: outside the FRD band [{f[0]}, {f[-1]}] Hz; "
                        "cannot interpolate G (pass G_at to evaluate a model instead)"
                    )
                g = complex(interpolate_response(f, Gm[:, k, k], np.array([fr]))[0])
            else:
                gm = np.asarray(G_at(fr))
                if gm.shape != (n, n):
                    raise ValueError(f"{where}: G_at must return an ({n}, {n}) array, got shape {gm.shape}")
                g = complex(gm[k, k])
            try:
                rho1, rho2 = stable_resonant_mode(g, fr, zeta, K)
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from exc
            res.append(Resonance(fr, zeta, rho1, rho2))
        pairs.append((axis, tuple(res)))
    return FilterBank(tuple(pairs))
