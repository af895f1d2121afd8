"""Data-only MIMO stability certificate for the loop with resonant filters.

Convention (ARCHITECTURE.md): ``G(jw)`` is the stage with its decentralized controllers, loop broken at
the error, ``e -> F -> C -> P -> y``, so ``S = (I + G F)^-1``.  With the baseline loop (``F = I``)
stable and ``F`` stable,

    I + G F = (I + G) (I + T (F - I)),      T = (I + G)^-1 G,

and the loop with ``F`` is stable iff ``det(I + T(jw)(F(jw) - I))`` does not encircle the origin as
``w`` runs over the whole imaginary axis.  For a real system ``det(-jw) = conj(det(jw))``, so the
FRD band ``[f_min, f_max]`` gives half of the curve; the other half is its mirror image.  The curve is
closed by straight segments between ``det(j w_max)`` and its conjugate (top) and between
``conj(det(j w_min))`` and ``det(j w_min)`` (bottom).  That closure is only trustworthy when ``det``
is close to 1 at both band ends (``F -> I`` below the band, ``T -> 0`` above it), so otherwise the
verdict is ``inconclusive``.

The winding number is reported as the number of *clockwise* encirclements of 0 as ``w`` goes from
``-inf`` to ``+inf``; by the Nyquist argument principle it equals the number of closed-loop poles in
the open right half plane (the factor has no unstable poles under the assumptions above).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.optimize import linear_sum_assignment
from stagehil.axes import AXES

__all__ = [
    "StabilityCertificate",
    "certify",
    "certify_many",
    "eigenvalue_loci",
]

_VERDICTS = ("stable", "unstable", "inconclusive")


@dataclass(frozen=True)
class StabilityCertificate:
    """Outcome of :func:`certify`.

    ``winding_number`` counts clockwise encirclements of 0 by ``det(I + T(F - I))`` over the whole
    imaginary axis (= number of right-half-plane closed-loop poles); ``None`` if not computable.
    Frequencies are in Hz.
    """

    verdict: str
    reason: str
    winding_number: int | None
    min_distance: float
    min_distance_hz: float
    siso_sensitivity_peaks: dict[str, float]
    # diagnostics (all frequencies in Hz)
    siso_sensitivity_peaks_hz: dict[str, float] = field(default_factory=dict)
    band_hz: tuple[float, float] = (math.nan, math.nan)
    t_norm_top: float = math.nan  # max singular value of T at the top of the band
    det_low: complex = complex(math.nan, math.nan)  # det(I + T(F - I)) at f_min
    det_high: complex = complex(math.nan, math.nan)  # det(I + T(F - I)) at f_max
    max_phase_step_deg: float = math.nan  # largest |phase change| of det between adjacent points
    max_phase_step_hz: float = math.nan  # where it occurs (midpoint of the interval)
    checks: dict[str, bool] = field(default_factory=dict)
    frd_index: int | None = None  # set by certify_many: which FRD decided the verdict

    def __post_init__(self) -> None:
        if self.verdict not in _VERDICTS:
            raise ValueError(f"verdict must be one of {_VERDICTS}, got {self.verdict!r}")

    @property
    def is_stable(self) -> bool:
        """True only for a conclusive ``stable`` verdict."""
        return self.verdict == "stable"

    def to_dict(self) -> dict:
        """JSON-ready dict: floats, ints, strs, bools, lists, dicts; non-finite floats become None,
        complex numbers become ``[re, im]``."""
        return {k: _jsonable(v) for k, v in asdict(self).items()}


def _jsonable(v: object) -> object:
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (complex, np.complexfloating)):
        return [_jsonable(float(v.real)), _jsonable(float(v.imag))]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    raise TypeError(f"cannot make {type(v).__name__} JSON-ready")


# ----------------------------------------------------------------------------------------------
# input validation


def _check_finite(name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name} contains a non-finite value (NaN/inf) at index {idx}")


def _validate_G(G: np.ndarray, name: str = "G") -> np.ndarray:
    G = np.asarray(G)
    if G.ndim != 3:
        raise ValueError(f"{name} must have shape (n_f, n, n), got shape {G.shape}")
    if G.shape[1] != G.shape[2]:
        raise ValueError(f"{name} must be square per frequency (n_f, n, n), got shape {G.shape}")
    if G.shape[0] < 1 or G.shape[1] < 1:
        raise ValueError(f"{name} must be non-empty, got shape {G.shape}")
    G = G.astype(np.complex128, copy=False)
    _check_finite(name, G)
    return G


def _validate_F(F: np.ndarray | None, n_f: int, n: int) -> np.ndarray:
    if F is None:
        return np.ones((n_f, n), dtype=np.complex128)
    F = np.asarray(F)
    if F.ndim != 2 or F.shape != (n_f, n):
        raise ValueError(
            f"F must have shape (n_f, n) = ({n_f}, {n}) (diagonal filter entries per frequency), "
            f"got shape {F.shape}"
        )
    F = F.astype(np.complex128, copy=False)
    _check_finite("F", F)
    return F


def _validate_freq(freq_hz: np.ndarray, n_f: int) -> np.ndarray:
    f = np.asarray(freq_hz)
    if f.ndim != 1:
        raise ValueError(f"freq_hz must be 1-D (n_f,), got shape {f.shape}")
    if f.shape[0] != n_f:
        raise ValueError(f"freq_hz has {f.shape[0]} points but G has n_f = {n_f}")
    if np.iscomplexobj(f):
        raise ValueError("freq_hz must be real (Hz)")
    f = f.astype(np.float64, copy=False)
    _check_finite("freq_hz", f)
    if n_f < 2:
        raise ValueError(f"freq_hz needs at least 2 points, got {n_f}")
    if f[0] < 0:
        raise ValueError(f"freq_hz must be >= 0, got {f[0]} at index 0")
    steps = np.diff(f)
    if (steps <= 0).any():
        i = int(np.argmax(steps <= 0)) + 1
        raise ValueError(
            f"freq_hz must be strictly increasing; index {i} ({f[i]} Hz) is not above {f[i - 1]} Hz"
        )
    return f


def _axis_names(axes: Sequence[str] | None, n: int) -> list[str]:
    if axes is None:
        return list(AXES[:n]) if n <= len(AXES) else [f"axis{k}" for k in range(n)]
    names = [str(a) for a in axes]
    if len(names) != n:
        raise ValueError(f"axes has {len(names)} names but G has n = {n} channels")
    if len(set(names)) != n:
        raise ValueError(f"axes names must be unique, got {names}")
    return names


# ----------------------------------------------------------------------------------------------
# the certificate


def _fmt_hz(f: float) -> str:
    return f"{f:.4g} Hz"


def _fmt_c(z: complex) -> str:
    return f"{z.real:.3g}{z.imag:+.3g}j"


def certify(
    freq_hz: np.ndarray,
    G: np.ndarray,
    F: np.ndarray | None = None,
    axes: Sequence[str] | None = None,
    *,
    t_small: float = 0.1,
    end_tol: float = 0.5,
    max_phase_step: float = math.pi / 4,
    min_distance_tol: float = 1e-9,
) -> StabilityCertificate:
    """Certify closed-loop stability of ``e -> F -> C -> P -> y`` from FRD alone.

    Parameters
    ----------
    freq_hz : (n_f,) strictly increasing frequencies in Hz (>= 0).
    G : (n_f, n, n) complex open loop (stage with its controllers), baseline loop ``F = I`` assumed stable.
    F : (n_f, n) complex diagonal entries of the (stable) filter; ``None`` = identity.
    axes : n axis names (default: the canonical ``AXES[:n]``).
    t_small : the top of the band must have ``max singular value of T < t_small``.
    end_tol : ``|det - 1|`` must be below this at both band ends (closure of the half curve).
    max_phase_step : radians; a larger phase change of ``det`` between adjacent points means the grid
        is too coarse to resolve the curve.
    min_distance_tol : ``min |det|`` below this is treated as marginal (pole on the axis).

    Returns a :class:`StabilityCertificate`.  ``stable`` only when the winding is 0, the curve is
    resolved, the band top has ``||T|| < t_small`` and ``det`` is within ``end_tol`` of 1 at both ends;
    ``unstable`` when the winding is nonzero under the same resolution and end conditions; otherwise
    ``inconclusive`` with the failed conditions in ``reason``.
    """
    G = _validate_G(G)
    n_f, n, _ = G.shape
    f = _validate_freq(freq_hz, n_f)
    Fd = _validate_F(F, n_f, n)
    names = _axis_names(axes, n)
    for pname, val in (("t_small", t_small), ("end_tol", end_tol), ("max_phase_step", max_phase_step)):
        if not (math.isfinite(val) and val > 0):
            raise ValueError(f"{pname} must be a positive finite number, got {val}")
    if not (math.isfinite(min_distance_tol) and min_distance_tol >= 0):
        raise ValueError(f"min_distance_tol must be >= 0 and finite, got {min_distance_tol}")

    # SISO sensitivity peaks: max_w |1 / (1 + G_kk F_k)|
    gkk = np.diagonal(G, axis1=1, axis2=2)  # (n_f, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_siso = 1.0 / np.abs(1.0 + gkk * Fd)
    s_siso = np.where(np.isnan(s_siso), np.inf, s_siso)
    i_pk = np.argmax(s_siso, axis=0)
    siso_peaks = {names[k]: float(s_siso[i_pk[k], k]) for k in range(n)}
    siso_peaks_hz = {names[k]: float(f[i_pk[k]]) for k in range(n)}
    k_worst = int(np.argmax([s_siso[i_pk[k], k] for k in range(n)]))
    siso_note = (
        f"largest SISO sensitivity peak: axis {names[k_worst]!r} "
        f"|S| = {siso_peaks[names[k_worst]]:.3g} at {_fmt_hz(siso_peaks_hz[names[k_worst]])}"
    )
    band = (float(f[0]), float(f[-1]))

    # T = (I + G)^-1 G, stacked over frequency
    eye = np.eye(n, dtype=np.complex128)
    IG = eye + G
    det_ig = np.linalg.det(IG)
    scale = np.prod(np.linalg.norm(IG, axis=2), axis=1)  # Hadamard bound on |det(I + G)|
    sing = ~(np.abs(det_ig) > 1e-13 * scale)
    if sing.any():
        i = int(np.argmax(sing))
        return StabilityCertificate(
            verdict="inconclusive",
            reason=(
                f"I + G is (numerically) singular at {_fmt_hz(f[i])} (index {i}): the baseline loop has a "
                f"pole on the imaginary axis, so the factorization I + GF = (I + G)(I + T(F - I)) fails"
            ),
            winding_number=None,
            min_distance=math.nan,
            min_distance_hz=math.nan,
            siso_sensitivity_peaks=siso_peaks,
            siso_sensitivity_peaks_hz=siso_peaks_hz,
            band_hz=band,
            checks={"baseline_regular": False},
        )
    T = np.linalg.solve(IG, G)
    M = eye + T * (Fd - 1.0)[:, None, :]  # I + T diag(F - 1)
    d = np.linalg.det(M)
    absd = np.abs(d)
    i_min = int(np.argmin(absd))
    min_dist = float(absd[i_min])
    min_dist_hz = float(f[i_min])
    t_top = float(np.linalg.norm(T[-1], 2))
    d_lo, d_hi = complex(d[0]), complex(d[-1])

    # phase increments between adjacent grid points (exact when each step is < pi)
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.angle(d[1:] / d[:-1])
    steps = np.where(np.isfinite(steps), steps, math.pi)
    i_step = int(np.argmax(np.abs(steps)))
    max_step = float(abs(steps[i_step]))
    step_hz = float(0.5 * (f[i_step] + f[i_step + 1]))

    marginal = min_dist <= min_distance_tol
    top_ok = t_top < t_small
    hi_ok = abs(d_hi - 1.0) < end_tol
    lo_ok = abs(d_lo - 1.0) < end_tol

    # close the half curve with straight segments (valid when Re(det) > 0 at both ends)
    winding: int | None = None
    if d_lo.real > 0 and d_hi.real > 0 and not marginal:
        total = 2.0 * (float(np.sum(steps)) + np.angle(d_lo) - np.angle(d_hi))  # counter-clockwise
        winding = -round(total / (2.0 * math.pi))  # clockwise encirclements = RHP closed-loop poles
    checks = {
        "baseline_regular": True,
        "resolved": bool(max_step < max_phase_step),
        "not_marginal": bool(not marginal),
        "band_top_T_small": bool(top_ok),
        "det_near_1_at_top": bool(hi_ok),
        "det_near_1_at_bottom": bool(lo_ok),
    }

    problems: list[str] = []
    if marginal:
        problems.append(
            f"det(I + T(F - I)) passes within {min_dist:.3g} of 0 at {_fmt_hz(min_dist_hz)} "
            f"(marginal: closed-loop pole on or next to the imaginary axis)"
        )
    if max_step >= max_phase_step:
        problems.append(
            f"grid too coarse: the phase of det(I + T(F - I)) changes by {math.degrees(max_step):.0f} deg "
            f"(limit {math.degrees(max_phase_step):.0f} deg) between {_fmt_hz(f[i_step])} and "
            f"{_fmt_hz(f[i_step + 1])}; |det| = {absd[i_step]:.3g} there"
        )
    if not top_ok:
        problems.append(
            f"the FRD band does not reach where |T| << 1: max singular value of T is {t_top:.3g} "
            f"at the top of the band ({_fmt_hz(f[-1])}), needs < {t_small:g}"
        )
    if not hi_ok:
        problems.append(
            f"det(I + T(F - I)) = {_fmt_c(d_hi)} at the top of the band ({_fmt_hz(f[-1])}) is not within "
            f"{end_tol:g} of 1 (max |F - 1| there = {np.max(np.abs(Fd[-1] - 1.0)):.3g})"
        )
    if not lo_ok:
        problems.append(
            f"det(I + T(F - I)) = {_fmt_c(d_lo)} at the bottom of the band ({_fmt_hz(f[0])}) is not within "
            f"{end_tol:g} of 1 (max |F - 1| there = {np.max(np.abs(Fd[0] - 1.0)):.3g}); the band must "
            f"start where F ~ 1"
        )

    where = f"over {_fmt_hz(f[0])} .. {_fmt_hz(f[-1])}"
    dist_note = f"min |det(I + T(F - I))| = {min_dist:.3g} at {_fmt_hz(min_dist_hz)}"
    if not problems and winding is not None:
        if winding == 0:
            verdict = "stable"
            reason = f"no encirclement of 0 by det(I + T(F - I)) {where}; {dist_note}; {siso_note}"
        else:
            verdict = "unstable"
            cross = _negative_real_crossings(d, f)
            cross_note = (
                f"; it crosses the negative real axis at {', '.join(_fmt_hz(c) for c in cross[:5])}"
                + (" ..." if len(cross) > 5 else "")
                if cross
                else ""
            )
            reason = (
                f"det(I + T(F - I)) encircles 0 {winding} time(s) clockwise {where} "
                f"(mirrored to the full axis): {winding} closed-loop pole(s) in the right half plane"
                f"{cross_note}; {dist_note}; {siso_note}"
            )
    else:
        verdict = "inconclusive"
        if winding is None and not problems:  # pragma: no cover - defensive, implied by the checks
            problems.append("det(I + T(F - I)) is not near the positive real axis at both band ends")
        hint = ""
        if winding:
            hint = f" (the closed half curve would give {winding} clockwise encirclement(s))"
        reason = "; ".join(problems) + hint
    return StabilityCertificate(
        verdict=verdict,
        reason=reason,
        winding_number=winding,
        min_distance=min_dist,
        min_distance_hz=min_dist_hz,
        siso_sensitivity_peaks=siso_peaks,
        siso_sensitivity_peaks_hz=siso_peaks_hz,
        band_hz=band,
        t_norm_top=t_top,
        det_low=d_lo,
        det_high=d_hi,
        max_phase_step_deg=math.degrees(max_step),
        max_phase_step_hz=step_hz,
        checks=checks,
    )


def _negative_real_crossings(d: np.ndarray, f: np.ndarray) -> list[float]:
    """Frequencies (Hz, linear interpolation) where the curve ``d`` crosses the negative real axis."""
    im = d.imag
    sc = np.nonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (d.real[:-1] + d.real[1:] < 0))[0]
    out = []
    for i in sc:
        a, b = im[i], im[i + 1]
        t = a / (a - b) if a != b else 0.5
        out.append(float(f[i] + t * (f[i + 1] - f[i])))
    return out


def certify_many(
    freq_hz: np.ndarray,
    Gs: Sequence[np.ndarray],
    F: np.ndarray | None = None,
    axes: Sequence[str] | None = None,
    **kwargs: float,
) -> StabilityCertificate:
    """Robust certificate: worst case over several FRDs ``Gs`` (each (n_f, n, n)) on one grid ``freq_hz``
    (Hz) with one filter ``F`` (n_f, n).  Any unstable -> unstable; else any inconclusive ->
    inconclusive; else stable.  ``reason`` and ``frd_index`` name the deciding FRD (0-based index).
    ``kwargs`` are passed to :func:`certify`.
    """
    if isinstance(Gs, np.ndarray) and Gs.ndim == 3:
        raise ValueError("Gs must be a sequence of (n_f, n, n) FRDs, got a single 3-D array")
    Gs = list(Gs)
    if not Gs:
        raise ValueError("Gs is empty: need at least one FRD")
    certs: list[StabilityCertificate] = []
    for i, G in enumerate(Gs):
        try:
            certs.append(certify(freq_hz, G, F, axes, **kwargs))
        except ValueError as exc:
            raise ValueError(f"Gs[{i}]: {exc}") from exc
    m = len(certs)
    for bad in ("unstable", "inconclusive"):
        idx = [i for i, c in enumerate(certs) if c.verdict == bad]
        if idx:
            i0 = idx[0]
            others = f" (also {bad}: FRD {', '.join(str(j) for j in idx[1:])})" if len(idx) > 1 else ""
            c = certs[i0]
            return replace(c, reason=f"FRD {i0} of {m} is {bad}{others}: {c.reason}", frd_index=i0)
    # all stable: aggregate the worst numbers
    i_d = int(np.argmin([c.min_distance for c in certs]))
    peaks = {k: max(c.siso_sensitivity_peaks[k] for c in certs) for k in certs[0].siso_sensitivity_peaks}
    peaks_hz = {
        k: certs[int(np.argmax([c.siso_sensitivity_peaks[k] for c in certs]))].siso_sensitivity_peaks_hz[k]
        for k in peaks
    }
    c = certs[i_d]
    reason = (
        f"all {m} FRDs stable (no encirclement of 0 by det(I + T(F - I))); smallest min |det| = "
        f"{c.min_distance:.3g} in FRD {i_d} at {_fmt_hz(c.min_distance_hz)}"
    )
    return replace(
        c,
        reason=reason,
        siso_sensitivity_peaks=peaks,
        siso_sensitivity_peaks_hz=peaks_hz,
        t_norm_top=max(x.t_norm_top for x in certs),
        max_phase_step_deg=max(x.max_phase_step_deg for x in certs),
        frd_index=i_d,
    )


# ----------------------------------------------------------------------------------------------
# eigenvalue loci


def eigenvalue_loci(G: np.ndarray, F: np.ndarray | None = None, *, track: bool = True) -> np.ndarray:
    """Eigenvalues of ``G(jw) diag(F(jw))`` per frequency, shape (n_f, n) complex128.

    G : (n_f, n, n); F : (n_f, n) diagonal filter entries or ``None`` (identity).  With ``track`` the
    columns follow continuous branches along frequency (each step matched to the previous one by a
    minimum-total-distance assignment), so ``loci[:, k]`` can be drawn as one Nyquist-style curve.
    """
    G = _validate_G(G)
    n_f, n, _ = G.shape
    Fd = _validate_F(F, n_f, n)
    lam = np.linalg.eigvals(G * Fd[:, None, :])
    if not track or n == 1 or n_f == 1:
        return lam
    # match raw eigenvalue sets of neighbouring frequencies, then compose the permutations
    dist = np.abs(lam[:-1, :, None] - lam[1:, None, :])  # (n_f-1, n, n)
    # where every eigenvalue's nearest successor is distinct, that matching is optimal (it attains
    # the lower bound "sum of row minima"); solve the assignment problem only elsewhere
    col = np.argmin(dist, axis=2)  # (n_f-1, n): raw i at k -> raw col[k, i] at k+1
    ambiguous = np.nonzero((np.sort(col, axis=1) != np.arange(n)).any(axis=1))[0]
    for k in ambiguous:
        col[k] = linear_sum_assignment(dist[k])[1]
    order = np.empty((n_f, n), dtype=np.intp)
    order[0] = np.arange(n)
    for k in range(n_f - 1):
        order[k + 1] = col[k, order[k]]
    return np.take_along_axis(lam, order, axis=1)
