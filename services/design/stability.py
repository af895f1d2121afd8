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

Two things make the winding number the true count of unstable closed-loop poles:

- **Adaptive grid** (:func:`certify_response`): ``F`` is known exactly and ``G`` is interpolated
  between FRD lines, so every grid interval where the phase of ``det`` steps by ``max_phase_step`` or
  more (or ``|det|`` or some ``F_k`` changes by a factor > 2) is bisected until none does or the
  refinement budget (``max_refine_points`` new points, ``max_refine_rounds`` bisection rounds) is
  spent; a step left above the limit makes the verdict ``inconclusive``.
- **Resolution guard** (:func:`unresolved_intervals`): between two adjacent FRD lines the data
  cannot vouch for ``G`` when, for ``G_kk``, ``1 + G_kk`` or the coupling's share of the baseline
  ``det(I + G) / prod_k (1 + G_kk)``, the phase steps by more than ``data_phase_step``, the magnitude
  peaks (or dips) at one line with both neighbours beyond a factor ``sqrt(2)``, or it changes
  between the lines by more than a factor 1.8 beyond what a slope of 80 dB/decade explains (next
  to a phase step: that mode's flank, bounded by its step): a lightly damped mode may sit there.
  Nothing
  measured is interpolated across such an interval. Its contribution is taken from its end lines
  alone, which is exact when ``||T(F - I)|| < 1`` throughout it (every eigenvalue
  of ``I + T(F - I)`` then stays in the right half plane, so the phase change of ``det`` is the sum
  of the eigenvalues' principal phase changes). The data bound ``||T||`` there only under an
  **assumption**: an unresolved peak of ``||G||`` is at most ``kappa`` times the larger of the end
  lines' ``||G||`` (``kappa = 1 / cos(step / 2)`` for a mode centred between the lines that turns the
  phase by ``step``, ``peak_factor`` otherwise: the line spacing is at most ``peak_factor``
  half-bandwidths), or the lines' ``||G||`` plus ``peak_factor`` times their difference (a weaker
  mode, whose part flips between the lines), whichever is smaller; an unresolved dip of
  ``sigma_min(G)`` is at most ``kappa`` deep; and
  ``||T|| <= t_max`` (the baseline's sensitivity ``||S|| <= t_max - 1``) wherever that does not
  already bound it below 1. If ``max_k |F_k - 1| * ||T||_bound >= 1`` anywhere in the interval the
  filter changes the loop where the data cannot vouch for it: ``inconclusive``, naming the interval.

The winding number is reported as the number of *clockwise* encirclements of 0 as ``w`` goes from
``-inf`` to ``+inf``; by the Nyquist argument principle it equals the number of closed-loop poles in
the open right half plane (the factor has no unstable poles under the assumptions above).

:func:`certify` and :func:`certify_response` compute a :class:`StabilityCertificate` (numbers,
checks and structured :class:`Finding` s); :func:`explain` builds the human-readable ``reason`` from
that record alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from stagehil.axes import AXES

__all__ = [
    "Finding",
    "StabilityCertificate",
    "certify",
    "certify_many",
    "certify_response",
    "eigenvalue_loci",
    "explain",
    "unresolved_intervals",
]

_VERDICTS = ("stable", "unstable", "inconclusive")
_INF = float("inf")


@dataclass(frozen=True)
class Finding:
    """One failed condition of the certificate (the data behind a sentence of the reason).

    ``kind``: ``singular`` | ``marginal`` | ``coarse`` | ``band_top`` | ``det_top`` | ``det_bottom`` |
    ``unresolved``. ``f_lo_hz``/``f_hi_hz`` the frequency or interval (Hz), ``value`` and ``limit`` the
    measured quantity and its bound, ``what`` a short name of the quantity.
    """

    kind: str
    f_lo_hz: float
    f_hi_hz: float
    value: float = math.nan
    limit: float = math.nan
    what: str = ""


@dataclass(frozen=True)
class StabilityCertificate:
    """Outcome of :func:`certify` / :func:`certify_response`.

    ``winding_number`` counts clockwise encirclements of 0 by ``det(I + T(F - I))`` over the whole
    imaginary axis (= number of right-half-plane closed-loop poles); ``None`` if not computable.
    Frequencies are in Hz. ``reason`` is :func:`explain` of the record.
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
    findings: tuple[Finding, ...] = ()  # the failed conditions (empty for stable/unstable)
    unresolved_hz: tuple[tuple[float, float], ...] = ()  # FRD intervals the data do not resolve
    grid_points: int = 0  # points of the final grid
    refined_points: int = 0  # of which added by the adaptive refinement
    crossings_hz: tuple[float, ...] = ()  # negative-real-axis crossings of det (first few)
    notes: tuple[str, ...] = ()  # context prepended to the reason (FRD index, extrapolation)

    def __post_init__(self) -> None:
        if self.verdict not in _VERDICTS:
            raise ValueError(f"verdict must be one of {_VERDICTS}, got {self.verdict!r}")

    @property
    def is_stable(self) -> bool:
        """True only for a conclusive ``stable`` verdict."""
        return self.verdict == "stable"

    def with_note(self, note: str, *, front: bool = True) -> StabilityCertificate:
        """A copy with ``note`` added to the context and the reason rebuilt."""
        notes = (note, *self.notes) if front else (*self.notes, note)
        return explained(replace(self, notes=notes))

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

DATA_PHASE_STEP = math.pi / 4  # a larger phase step between adjacent FRD lines: not resolved
MAGNITUDE_STEP = 1.8  # a larger factor between adjacent lines (beyond the slope): not resolved
MAX_SLOPE = 4.0  # the steepest smooth slope of |G_kk|, 1/|1 + G_kk| (decades per decade, 80 dB/dec)
PEAK_FACTOR = 10.0  # assumed bound of an unresolved peak of ||G|| relative to its end lines
T_MAX = 10.0  # assumed bound of ||T|| between lines where the peak bound does not bound it below 1
MAX_REFINE_POINTS = 20000  # refinement budget: new points per certificate
MAX_REFINE_ROUNDS = 40  # refinement budget: bisection rounds
UNCERTAINTY_FACTOR = 4.0  # |det| must exceed this many interpolation-uncertainty estimates


def _fmt_hz(f: float) -> str:
    return f"{f:.4g} Hz"


def _fmt_c(z: complex) -> str:
    return f"{z.real:.3g}{z.imag:+.3g}j"


def _phase_steps(v: np.ndarray) -> np.ndarray:
    """|principal phase change| between neighbours of ``v`` (n,) -> (n - 1,); pi where undefined."""
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.abs(np.angle(v[1:] / v[:-1]))
    return np.where(np.isfinite(steps) & (v[1:] != 0) & (v[:-1] != 0), steps, math.pi)


def unresolved_intervals(
    freq_hz: np.ndarray,
    G: np.ndarray,
    axes: Sequence[str] | None = None,
    *,
    data_phase_step: float = DATA_PHASE_STEP,
) -> dict[int, tuple[str, float]]:
    """FRD intervals ``[freq_hz[i], freq_hz[i + 1]]`` whose data do not resolve the baseline loop.

    ``freq_hz`` (n_f,) Hz, ``G`` (n_f, n, n) measured lines. An interval is unresolved when the phase
    of one of the quantities below steps by more than ``data_phase_step`` (rad)
    between its lines, when ``|G_kk|`` peaks (``|det(I + G)|`` dips) at one of its lines with both
    neighbours beyond a factor ``sqrt(2)`` (a peak narrower than the line spacing), or when one of
    them changes by more than ``MAGNITUDE_STEP`` beyond a slope of ``MAX_SLOPE`` between the two
    lines. The quantities: ``G_kk``, ``1 + G_kk`` and ``det(I + G) / prod_k (1 + G_kk)``. Returns
    ``{i: (what, step)}``: ``what`` names the quantity, ``step`` the largest phase step (rad; pi for
    a narrow peak).
    """
    n_f, n, _ = G.shape
    names = _axis_names(axes, n)
    eye = np.eye(n)
    gkk = np.diagonal(G, axis1=1, axis2=2)
    det_ig = np.linalg.det(eye + G)
    out: dict[int, tuple[float, str]] = {}

    def flag(idx: np.ndarray, size: np.ndarray, what: Callable[[int], str]) -> None:
        for i, v in zip(idx.tolist(), size.tolist(), strict=True):
            if i not in out or v > out[i][0]:
                out[i] = (v, what(i))

    one_g = 1.0 + gkk  # the SISO return differences
    with np.errstate(divide="ignore", invalid="ignore"):
        coupling = det_ig / np.prod(one_g, axis=1)  # the coupling's share of det(I + G)
    coupling = np.where(np.isfinite(coupling), coupling, 0.0)
    series = [(f"G[{names[k]}, {names[k]}]", gkk[:, k]) for k in range(n)]
    series += [(f"1 + G[{names[k]}, {names[k]}]", one_g[:, k]) for k in range(n)]
    if n > 1:
        series += [("det(I + G) / prod_k (1 + G_kk)", coupling)]
    for label, v in series:
        st = _phase_steps(v)
        bad = np.flatnonzero(st > data_phase_step)
        flag(
            bad,
            st[bad],
            lambda i, lab=label, st=st: f"the phase of {lab} steps by {math.degrees(st[i]):.0f} deg",
        )
    phase_steps = {i: v for i, (v, _) in out.items()}
    peaks = [(f"|G[{names[k]}, {names[k]}]|", np.abs(gkk[:, k])) for k in range(n)]
    with np.errstate(divide="ignore"):
        peaks += [(f"1/|1 + G[{names[k]}, {names[k]}]|", 1.0 / np.abs(one_g[:, k])) for k in range(n)]
        if n > 1:
            peaks.append(("1/|det(I + G) / prod_k (1 + G_kk)|", 1.0 / np.abs(coupling)))
    if n_f >= 3:
        r2 = math.sqrt(2.0)
        for label, v in peaks:
            mid = v[1:-1]
            pk = np.flatnonzero((mid > r2 * v[:-2]) & (mid > r2 * v[2:])) + 1
            for i in pk.tolist():
                text = f"{label} peaks at {_fmt_hz(float(freq_hz[i]))}, narrower than the line spacing"
                flag(np.array([i - 1, i]), np.array([math.pi, math.pi]), lambda _i, t=text: t)
        log_df = np.abs(np.log(freq_hz[1:] / np.maximum(freq_hz[:-1], 1e-300)))
        for label, v in peaks:
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.abs(np.log(v[1:] / v[:-1]))
            # beyond what a smooth slope of up to MAX_SLOPE decades per decade explains
            jump = np.flatnonzero(ratio - MAX_SLOPE * log_df > math.log(MAGNITUDE_STEP))
            for i in jump.tolist():
                if i in out:  # its own phase step or a narrow peak already decides
                    continue
                # a jump next to a phase step is the flank of that mode (whose step bounds its peak);
                # elsewhere it may be a weak mode whose peak the phase does not show
                near = [phase_steps[j] for j in (i - 1, i + 1) if j in phase_steps]
                text = f"{label} changes by a factor {math.exp(ratio[i]):.3g}"
                out[i] = (max(near), f"{text} next to a phase step") if near else (math.pi, text)
    return {i: (w, v) for i, (v, w) in sorted(out.items())}


def _factor(G: np.ndarray, Fd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``T = (I + G)^-1 G``, ``M = I + T diag(F - 1)`` and ``det M`` per frequency."""
    eye = np.eye(G.shape[1], dtype=np.complex128)
    T = np.linalg.solve(eye + G, G)
    M = eye + T * (Fd - 1.0)[:, None, :]
    return T, M, np.linalg.det(M)


def _loop_det(G: np.ndarray, Fd: np.ndarray, det_ig: np.ndarray) -> np.ndarray:
    """``det(I + T diag(F - 1))`` per frequency (n_f,) as ``det(I + G diag F) / det(I + G)``, from
    ``I + G F = (I + G)(I + T(F - I))``: one LU per frequency instead of a solve and an LU.
    ``G`` (n_f, n, n), ``Fd`` (n_f, n), ``det_ig`` = ``det(I + G)`` (n_f,)."""
    eye = np.eye(G.shape[1], dtype=np.complex128)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.linalg.det(eye + G * Fd[:, None, :]) / det_ig


def _options(**opts: float) -> dict[str, float]:
    """The certificate's options (name -> value) once each is checked (ValueError naming a bad one)."""
    for name, val in opts.items():
        if name == "min_distance_tol":
            if not (math.isfinite(val) and val >= 0):
                raise ValueError(f"min_distance_tol must be >= 0 and finite, got {val}")
        elif not (math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a positive finite number, got {val}")
    return opts


@dataclass(frozen=True)
class _Guard:
    """One unresolved FRD interval on the final grid: grid indices of its end lines and the bound."""

    a: int
    b: int
    what: str
    max_f_dev: float  # max_k |F_k - 1| inside
    t_bound: float  # the bound of ||T|| inside (data + assumption)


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
    data_phase_step: float = DATA_PHASE_STEP,
    peak_factor: float = PEAK_FACTOR,
    t_max: float = T_MAX,
) -> StabilityCertificate:
    """Certify closed-loop stability of ``e -> F -> C -> P -> y`` from FRD alone, on a fixed grid.

    Parameters
    ----------
    freq_hz : (n_f,) strictly increasing frequencies in Hz (>= 0); every point is a measured line.
    G : (n_f, n, n) complex open loop (stage with its controllers), baseline loop ``F = I`` assumed stable.
    F : (n_f, n) complex diagonal entries of the (stable) filter; ``None`` = identity.
    axes : n axis names (default: the canonical ``AXES[:n]``).
    t_small : the top of the band must have ``max singular value of T < t_small``.
    end_tol : ``|det - 1|`` must be below this at both band ends (closure of the half curve).
    max_phase_step : radians; a larger phase change of ``det`` between adjacent points means the grid
        is too coarse to resolve the curve.
    min_distance_tol : ``min |det|`` below this is treated as marginal (pole on the axis).
    data_phase_step, peak_factor, t_max : the resolution guard (module docstring).

    ``stable`` only when the winding is 0, the curve is resolved, the band top has ``||T|| < t_small``,
    ``det`` is within ``end_tol`` of 1 at both ends and the filter leaves the loop nearly unchanged
    wherever the data are not resolved; ``unstable`` when the winding is nonzero under the same
    conditions; otherwise ``inconclusive`` with the failed conditions (``findings``, ``reason``).
    :func:`certify_response` refines the grid adaptively; this function takes it as given.
    """
    G = _validate_G(G)
    n_f, n, _ = G.shape
    f = _validate_freq(freq_hz, n_f)
    Fd = _validate_F(F, n_f, n)
    names = _axis_names(axes, n)
    opts = _options(
        t_small=t_small,
        end_tol=end_tol,
        max_phase_step=max_phase_step,
        min_distance_tol=min_distance_tol,
        data_phase_step=data_phase_step,
        peak_factor=peak_factor,
        t_max=t_max,
    )
    lines = np.arange(n_f)
    unresolved = unresolved_intervals(f, G, names, data_phase_step=data_phase_step)
    return _assess(f, G, Fd, names, lines, unresolved, None, 0, opts, ())


def certify_response(
    freq_hz: np.ndarray,
    G: np.ndarray,
    filter_response: Callable[[np.ndarray], np.ndarray],
    axes: Sequence[str] | None = None,
    *,
    grid_hz: np.ndarray | None = None,
    extend_below: tuple[float, Callable[[np.ndarray], np.ndarray]] | None = None,
    unresolved: dict[int, tuple[str, float]] | None = None,
    max_refine_points: int = MAX_REFINE_POINTS,
    max_refine_rounds: int = MAX_REFINE_ROUNDS,
    t_small: float = 0.1,
    end_tol: float = 0.5,
    max_phase_step: float = math.pi / 4,
    min_distance_tol: float = 1e-9,
    data_phase_step: float = DATA_PHASE_STEP,
    peak_factor: float = PEAK_FACTOR,
    t_max: float = T_MAX,
) -> StabilityCertificate:
    """The certificate of a measured FRD with a known filter, on an adaptively refined grid.

    ``freq_hz`` (n_l,) Hz and ``G`` (n_l, n, n): the measured lines. ``filter_response(f_hz)`` returns
    the filter diagonal (len(f), n) at any frequencies (``F`` is known exactly). ``grid_hz``: extra
    starting points inside the band (e.g. across the filter peaks); between lines ``G`` is
    interpolated (``stagehil.frd.interpolate_response``). ``extend_below = (f_start_hz, model)``
    continues the band down to ``f_start_hz`` with ``G = model(f)`` (trusted as resolved).
    ``unresolved``: :func:`unresolved_intervals` of these lines with ``data_phase_step`` if already
    computed (it depends on the data alone: one FRD certified with several banks). Every grid
    interval where the phase of ``det`` steps by ``max_phase_step`` or more, or ``|det|`` or some
    ``F_k`` changes by a factor > 2, is bisected (geometric midpoint) until none does, at most
    ``max_refine_rounds`` rounds and ``max_refine_points`` new points. Other parameters: :func:`certify`.
    """
    from stagehil.frd import interpolate_response

    G = _validate_G(G)
    n_l, n, _ = G.shape
    lines_hz = _validate_freq(freq_hz, n_l)
    names = _axis_names(axes, n)
    opts = _options(
        t_small=t_small,
        end_tol=end_tol,
        max_phase_step=max_phase_step,
        min_distance_tol=min_distance_tol,
        data_phase_step=data_phase_step,
        peak_factor=peak_factor,
        t_max=t_max,
    )
    lo_model = None
    if extend_below is not None:
        f_start, lo_model = extend_below
        if not (0 < f_start < lines_hz[0]):
            raise ValueError(f"extend_below starts at {f_start} Hz, must be in (0, {lines_hz[0]}) Hz")

    def G_of(q: np.ndarray) -> np.ndarray:
        out = np.empty((q.size, n, n), dtype=np.complex128)
        below = q < lines_hz[0]
        if below.any():
            assert lo_model is not None
            out[below] = lo_model(q[below])
        if (~below).any():
            out[~below] = interpolate_response(lines_hz, G, q[~below])
        return out

    def F_of(q: np.ndarray) -> np.ndarray:
        Fq = np.asarray(filter_response(q), dtype=np.complex128)
        if Fq.shape != (q.size, n):
            raise ValueError(f"filter_response must return shape ({q.size}, {n}), got {Fq.shape}")
        _check_finite("F", Fq)
        return Fq

    parts = [lines_hz]
    if grid_hz is not None:
        g = np.asarray(grid_hz, dtype=float)
        g = g[(g > lines_hz[0]) & (g < lines_hz[-1])]
        j = np.clip(np.searchsorted(lines_hz, g), 1, n_l - 1)
        near = np.minimum(np.abs(g - lines_hz[j - 1]), np.abs(g - lines_hz[j])) <= 1e-9 * g
        parts.append(g[~near])  # a point on top of a line is that line
    if lo_model is not None:
        parts.append(np.geomspace(extend_below[0], lines_hz[0], 200)[:-1])
    f = np.unique(np.concatenate(parts))
    is_line = np.isin(f, lines_hz)
    Gf = np.empty((f.size, n, n), dtype=np.complex128)
    Gf[is_line] = G  # measured values exactly
    if (~is_line).any():
        Gf[~is_line] = G_of(f[~is_line])
    Fd = F_of(f)

    def G_alt(q: np.ndarray, Gq: np.ndarray) -> np.ndarray:
        """A second interpolant (linear in real/imaginary parts) at ``q`` beside ``Gq = G_of(q)``: its
        distance to ``Gq`` is the interpolation uncertainty estimate (0 on lines and below the band)."""
        out = Gq.copy()
        inband = q >= lines_hz[0]
        if inband.any():
            qi = q[inband]
            j = np.clip(np.searchsorted(lines_hz, qi), 1, n_l - 1)
            t = ((qi - lines_hz[j - 1]) / (lines_hz[j] - lines_hz[j - 1]))[:, None, None]
            out[inband] = G[j - 1] + t * (G[j] - G[j - 1])
        return out

    Ga = Gf.copy()
    if (~is_line).any():
        Ga[~is_line] = G_alt(f[~is_line], Gf[~is_line])
    if unresolved is None:
        unresolved = unresolved_intervals(lines_hz, G, names, data_phase_step=data_phase_step)
    bad_lines = np.array(sorted(unresolved), dtype=int)
    added = 0
    eye = np.eye(n, dtype=np.complex128)
    det_ig = np.linalg.det(eye + Gf)
    d = _loop_det(Gf, Fd, det_ig)
    for _ in range(max_refine_rounds):
        inside = _inside_unresolved(f, lines_hz, bad_lines)
        with np.errstate(divide="ignore", invalid="ignore"):
            jump = (_phase_steps(d) >= max_phase_step) | (
                np.abs(np.log(np.abs(d[1:] / d[:-1]))) > math.log(2)
            )
            ratio = np.abs(Fd[1:] / Fd[:-1])
            fjump = ((ratio > 2) | (ratio < 0.5) | ~np.isfinite(ratio)).any(axis=1)
        split = np.flatnonzero((jump | fjump) & ~inside & (np.diff(f) > 1e-9 * f[1:]))
        if split.size == 0 or added >= max_refine_points:
            break
        split = split[: max_refine_points - added]
        lo, hi = f[split], f[split + 1]
        mids = np.where(lo > 0, np.sqrt(lo * np.maximum(hi, lo)), 0.5 * (lo + hi))
        order = np.argsort(np.concatenate([f, mids]), kind="stable")
        G_m, F_m = G_of(mids), F_of(mids)
        dig_m = np.linalg.det(eye + G_m)
        f = np.concatenate([f, mids])[order]
        d = np.concatenate([d, _loop_det(G_m, F_m, dig_m)])[order]  # det only at the new points
        det_ig = np.concatenate([det_ig, dig_m])[order]
        Gf = np.concatenate([Gf, G_m])[order]
        Fd = np.concatenate([Fd, F_m])[order]
        Ga = np.concatenate([Ga, G_alt(mids, G_m)])[order]
        is_line = np.concatenate([is_line, np.zeros(mids.size, dtype=bool)])[order]
        added += mids.size
    line_idx = np.flatnonzero(is_line)
    # inside each unresolved interval, F is sampled densely (it is known) for the guard
    probes = {}
    for i in bad_lines.tolist():
        a, b = lines_hz[i], lines_hz[i + 1]
        q = np.geomspace(a, b, 65) if a > 0 else np.linspace(a, b, 65)
        probes[i] = float(np.max(np.abs(F_of(q) - 1.0)))
    d_alt = d.copy()  # lines are measured: no interpolation uncertainty there
    between = ~is_line
    if between.any():
        d_alt[between] = _loop_det(Ga[between], Fd[between], np.linalg.det(eye + Ga[between]))
    return _assess(
        f,
        Gf,
        Fd,
        names,
        line_idx,
        unresolved,
        probes,
        added,
        opts,
        () if lo_model is None else (f"G extrapolated below {_fmt_hz(lines_hz[0])}, where T ~ I",),
        d_alt=d_alt,
        d=d,
        det_ig=det_ig,
    )


def _inside_unresolved(f: np.ndarray, lines_hz: np.ndarray, bad_lines: np.ndarray) -> np.ndarray:
    """Per grid interval (n - 1,): True if it lies inside an unresolved FRD interval."""
    if bad_lines.size == 0:
        return np.zeros(f.size - 1, dtype=bool)
    k = np.searchsorted(lines_hz, f[:-1], side="right") - 1  # data interval of each left point
    bad = np.zeros(lines_hz.size, dtype=bool)
    bad[bad_lines] = True
    return (k >= 0) & (k < lines_hz.size - 1) & bad[np.clip(k, 0, lines_hz.size - 1)]


def _assess(
    f: np.ndarray,
    G: np.ndarray,
    Fd: np.ndarray,
    names: list[str],
    line_idx: np.ndarray,
    unresolved: dict[int, tuple[str, float]],
    probes: dict[int, float] | None,
    refined: int,
    opts: dict[str, float],
    notes: tuple[str, ...],
    d_alt: np.ndarray | None = None,
    d: np.ndarray | None = None,
    det_ig: np.ndarray | None = None,
) -> StabilityCertificate:
    """The verdict and its numbers on the final grid ``f`` (``line_idx``: grid indices of the lines;
    ``d_alt``: ``det`` with a second interpolant of ``G``, whose distance is the uncertainty; ``d``
    and ``det_ig``: ``det(I + T(F - I))`` and ``det(I + G)`` on ``f`` if already computed; ``opts``: the
    checked options of :func:`certify`)."""
    min_distance_tol, peak_factor, t_max = opts["min_distance_tol"], opts["peak_factor"], opts["t_max"]
    n = G.shape[1]
    band = (float(f[0]), float(f[-1]))
    # SISO sensitivity peaks: max_w |1 / (1 + G_kk F_k)|
    gkk = np.diagonal(G, axis1=1, axis2=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_siso = 1.0 / np.abs(1.0 + gkk * Fd)
    s_siso = np.where(np.isnan(s_siso), np.inf, s_siso)
    i_pk = np.argmax(s_siso, axis=0)
    siso_peaks = {names[k]: float(s_siso[i_pk[k], k]) for k in range(n)}
    siso_peaks_hz = {names[k]: float(f[i_pk[k]]) for k in range(n)}
    common = dict(
        siso_sensitivity_peaks=siso_peaks,
        siso_sensitivity_peaks_hz=siso_peaks_hz,
        band_hz=band,
        grid_points=int(f.size),
        refined_points=int(refined),
        notes=notes,
    )
    eye = np.eye(n, dtype=np.complex128)
    if det_ig is None:
        det_ig = np.linalg.det(eye + G)
    scale = np.prod(np.linalg.norm(eye + G, axis=2), axis=1)  # Hadamard bound on |det(I + G)|
    sing = ~(np.abs(det_ig) > 1e-13 * scale)
    if sing.any():
        i = int(np.argmax(sing))
        cert = StabilityCertificate(
            "inconclusive",
            "",
            None,
            math.nan,
            math.nan,
            checks={"baseline_regular": False},
            findings=(Finding("singular", float(f[i]), float(f[i]), value=float(i)),),
            **common,
        )
        return explained(cert)
    if d is None:
        d = _loop_det(G, Fd, det_ig)
    absd = np.abs(d)
    i_min = int(np.argmin(absd))
    min_dist, min_dist_hz = float(absd[i_min]), float(f[i_min])
    t_top = float(np.linalg.norm(_factor(G[-1:], Fd[-1:])[0][0], 2))
    d_lo, d_hi = complex(d[0]), complex(d[-1])
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.angle(d[1:] / d[:-1])
    steps = np.where(np.isfinite(steps), steps, math.pi)

    # unresolved FRD intervals: the contribution comes from the end lines, guarded
    lines_hz = f[line_idx]
    inside = _inside_unresolved(f, lines_hz, np.array(sorted(unresolved), dtype=int))
    guards: list[_Guard] = []
    ends = sorted({int(line_idx[i]) for i in unresolved} | {int(line_idx[i + 1]) for i in unresolved})
    T_end, M_end = {}, {}
    if ends:
        T_e, M_e, _ = _factor(G[ends], Fd[ends])
        T_end = dict(zip(ends, T_e, strict=True))
        M_end = dict(zip(ends, M_e, strict=True))
    for i, (what, step) in unresolved.items():
        a, b = int(line_idx[i]), int(line_idx[i + 1])
        dev = float(np.max(np.abs(Fd[a : b + 1] - 1.0)))
        if probes is not None:
            dev = max(dev, probes[i])
        # a mode of damping zeta centred between lines s apart turns the phase by 2 atan(s / (2 zeta))
        # and peaks 1 / cos(step / 2) above its nearer line; at most peak_factor
        kappa = peak_factor if step >= math.pi * (1 - 1e-9) else min(peak_factor, 1.0 / math.cos(step / 2))
        g_line = max(np.linalg.norm(G[a], 2), np.linalg.norm(G[b], 2))
        # the peak of ||G||: kappa times the lines' (a mode dominating G), or the lines' plus
        # peak_factor times the change between them (a weaker mode: its part flips between the lines)
        g_b = min(kappa * g_line, g_line + peak_factor * np.linalg.norm(G[b] - G[a], 2))
        t_b = min(t_max, g_b / (1.0 - g_b)) if g_b < 1.0 else t_max
        # high loop gain: an unresolved dip of the smallest singular value of G is at most kappa deep,
        # and ||T|| <= 1 + ||S|| <= 1 + 1 / (sigma_min(G) - 1) while sigma_min(G) > 1
        s_lo = (
            min(np.linalg.svd(G[a], compute_uv=False)[-1], np.linalg.svd(G[b], compute_uv=False)[-1]) / kappa
        )
        if s_lo > 1.0:
            t_b = min(t_b, 1.0 + 1.0 / (s_lo - 1.0))
        t_b = max(t_b, float(np.linalg.norm(T_end[a], 2)), float(np.linalg.norm(T_end[b], 2)))
        guards.append(_Guard(a, b, what, dev, t_b))
    guard_steps = 0.0
    failed_guards = [g for g in guards if g.max_f_dev * g.t_bound >= 1.0]
    for g in guards:
        if g.max_f_dev * g.t_bound < 1.0:
            guard_steps += float(np.sum(np.angle(np.linalg.eigvals(M_end[g.b]))))
            guard_steps -= float(np.sum(np.angle(np.linalg.eigvals(M_end[g.a]))))
    resolved_steps = np.where(inside, 0.0, steps)
    i_step = int(np.argmax(np.abs(resolved_steps)))
    max_step = float(abs(resolved_steps[i_step]))
    # marginal: det within the tolerance, or within the interpolation uncertainty, of 0 (only in
    # resolved intervals: the unresolved ones are decided by their guard)
    uncertainty = np.zeros_like(absd) if d_alt is None else UNCERTAINTY_FACTOR * np.abs(d - d_alt)
    point_inside = np.zeros(absd.size, dtype=bool)
    point_inside[1:] |= inside
    point_inside[:-1] |= inside
    point_inside[line_idx] = False
    close = (absd <= min_distance_tol + uncertainty) & ~point_inside
    marginal = bool(close.any())
    if marginal:
        i_close = int(np.argmax(np.where(close, uncertainty + min_distance_tol - absd, -np.inf)))
        close_at, close_unc = float(f[i_close]), float(uncertainty[i_close])
    top_ok = t_top < opts["t_small"]
    hi_ok = abs(d_hi - 1.0) < opts["end_tol"]
    lo_ok = abs(d_lo - 1.0) < opts["end_tol"]
    winding: int | None = None
    if d_lo.real > 0 and d_hi.real > 0 and not marginal:
        total = 2.0 * (float(np.sum(resolved_steps)) + guard_steps + np.angle(d_lo) - np.angle(d_hi))
        winding = -round(total / (2.0 * math.pi))  # clockwise encirclements = RHP closed-loop poles
    checks = {
        "baseline_regular": True,
        "resolved": bool(max_step < opts["max_phase_step"]),
        "data_resolved_where_filtered": not failed_guards,
        "not_marginal": bool(not marginal),
        "band_top_T_small": bool(top_ok),
        "det_near_1_at_top": bool(hi_ok),
        "det_near_1_at_bottom": bool(lo_ok),
    }
    findings: list[Finding] = []
    if marginal:
        findings.append(
            Finding("marginal", close_at, close_at, float(absd[i_close]), min_distance_tol + close_unc)
        )
    for g in failed_guards:
        findings.append(
            Finding("unresolved", float(f[g.a]), float(f[g.b]), g.max_f_dev, 1.0 / g.t_bound, g.what)
        )
    if max_step >= opts["max_phase_step"]:
        findings.append(
            Finding(
                "coarse",
                float(f[i_step]),
                float(f[i_step + 1]),
                max_step,
                opts["max_phase_step"],
                f"{absd[i_step]:.3g}",
            )
        )
    if not top_ok:
        findings.append(Finding("band_top", band[1], band[1], t_top, opts["t_small"]))
    if not hi_ok:
        findings.append(
            Finding(
                "det_top",
                band[1],
                band[1],
                abs(d_hi - 1.0),
                opts["end_tol"],
                f"{_fmt_c(d_hi)}|{np.max(np.abs(Fd[-1] - 1.0)):.3g}",
            )
        )
    if not lo_ok:
        findings.append(
            Finding(
                "det_bottom",
                band[0],
                band[0],
                abs(d_lo - 1.0),
                opts["end_tol"],
                f"{_fmt_c(d_lo)}|{np.max(np.abs(Fd[0] - 1.0)):.3g}",
            )
        )
    if not findings and winding is not None:
        verdict = "stable" if winding == 0 else "unstable"
    else:
        verdict = "inconclusive"
    cert = StabilityCertificate(
        verdict,
        "",
        winding,
        min_dist,
        min_dist_hz,
        t_norm_top=t_top,
        det_low=d_lo,
        det_high=d_hi,
        max_phase_step_deg=math.degrees(max_step),
        max_phase_step_hz=float(0.5 * (f[i_step] + f[i_step + 1])),
        checks=checks,
        findings=tuple(findings),
        unresolved_hz=tuple((float(f[g.a]), float(f[g.b])) for g in guards),
        crossings_hz=tuple(_negative_real_crossings(d, f)[:6]),
        **common,
    )
    return explained(cert)


def explained(cert: StabilityCertificate) -> StabilityCertificate:
    """``cert`` with ``reason`` = :func:`explain` of it."""
    return replace(cert, reason=explain(cert))


def explain(cert: StabilityCertificate) -> str:
    """The reason of a verdict, in words, from the record's numbers and findings alone."""
    peaks = cert.siso_sensitivity_peaks
    siso_note = ""
    if peaks:
        worst = max(peaks, key=lambda k: peaks[k])
        siso_note = (
            f"; largest SISO sensitivity peak: axis {worst!r} |S| = {peaks[worst]:.3g} at "
            f"{_fmt_hz(cert.siso_sensitivity_peaks_hz.get(worst, math.nan))}"
        )
    where = f"over {_fmt_hz(cert.band_hz[0])} .. {_fmt_hz(cert.band_hz[1])}"
    dist_note = f"; min |det(I + T(F - I))| = {cert.min_distance:.3g} at {_fmt_hz(cert.min_distance_hz)}"
    guard_note = ""
    if cert.unresolved_hz:
        guard_note = (
            f"; {len(cert.unresolved_hz)} FRD interval(s) not resolved by the data, where the filter "
            f"leaves the loop nearly unchanged"
        )
    context = "".join(f"{note}: " for note in cert.notes if note.startswith("FRD"))
    tail = "".join(f" [{note}]" for note in cert.notes if not note.startswith("FRD"))
    w = cert.winding_number
    if cert.verdict == "stable" and not cert.findings:
        body = f"no encirclement of 0 by det(I + T(F - I)) {where}{dist_note}{guard_note}{siso_note}"
    elif cert.verdict == "unstable" and not cert.findings:
        cross = cert.crossings_hz
        cross_note = (
            f"; it crosses the negative real axis at {', '.join(_fmt_hz(c) for c in cross[:5])}"
            + (" ..." if len(cross) > 5 else "")
            if cross
            else ""
        )
        body = (
            f"det(I + T(F - I)) encircles 0 {w} time(s) clockwise {where} (mirrored to the full axis): "
            f"{w} closed-loop pole(s) in the right half plane{cross_note}{dist_note}{siso_note}"
        )
    else:
        shown = [x for x in cert.findings if x.kind != "unresolved"]
        unres = sorted(  # the worst first: furthest beyond what the data vouch for
            (x for x in cert.findings if x.kind == "unresolved"), key=lambda x: -x.value / x.limit
        )
        parts = [_explain_finding(x) for x in unres[:3]]
        if len(unres) > 3:
            parts.append(f"and {len(unres) - 3} more such intervals")
        parts += [_explain_finding(x) for x in shown]
        if not parts:
            parts = [f"verdict set to {cert.verdict!r}"]
        body = "; ".join(parts)
        if w:
            body += f" (the closed half curve would give {w} clockwise encirclement(s))"
    return context + body + tail


def _explain_finding(x: Finding) -> str:
    if x.kind == "singular":
        return (
            f"I + G is (numerically) singular at {_fmt_hz(x.f_lo_hz)} (index {int(x.value)}): the baseline "
            f"loop has a pole on the imaginary axis: the factorization I + GF = (I + G)(I + T(F - I)) fails"
        )
    if x.kind == "marginal":
        return (
            f"det(I + T(F - I)) passes within {x.value:.3g} of 0 at {_fmt_hz(x.f_lo_hz)}, inside the "
            f"tolerance {x.limit:.3g} (incl. the interpolation uncertainty of G between lines): marginal, "
            f"a closed-loop pole on or next to the imaginary axis"
        )
    if x.kind == "unresolved":
        return (
            f"the FRD does not resolve the loop between {_fmt_hz(x.f_lo_hz)} and {_fmt_hz(x.f_hi_hz)} "
            f"({x.what} between adjacent lines) and the filter changes the loop there: "
            f"max |F - 1| = {x.value:.3g}, needs < {x.limit:.3g} (1 / the bound of ||T|| there)"
        )
    if x.kind == "coarse":
        return (
            f"grid too coarse: the phase of det(I + T(F - I)) changes by {math.degrees(x.value):.0f} deg "
            f"(limit {math.degrees(x.limit):.0f} deg) between {_fmt_hz(x.f_lo_hz)} and "
            f"{_fmt_hz(x.f_hi_hz)} after refinement; |det| = {x.what} there"
        )
    if x.kind == "band_top":
        return (
            f"the FRD band does not reach where |T| << 1: max singular value of T is {x.value:.3g} "
            f"at the top of the band ({_fmt_hz(x.f_lo_hz)}), needs < {x.limit:g}"
        )
    d, dev = x.what.split("|")
    if x.kind == "det_top":
        return (
            f"det(I + T(F - I)) = {d} at the top of the band ({_fmt_hz(x.f_lo_hz)}) is not within "
            f"{x.limit:g} of 1 (max |F - 1| there = {dev})"
        )
    return (
        f"det(I + T(F - I)) = {d} at the bottom of the band ({_fmt_hz(x.f_lo_hz)}) is not within "
        f"{x.limit:g} of 1 (max |F - 1| there = {dev}); the band must start where F ~ 1"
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
    return worst_of(certs)


def worst_of(certs: Sequence[StabilityCertificate]) -> StabilityCertificate:
    """The deciding certificate of several FRDs' (any unstable, else any inconclusive, else the stable
    one with the smallest ``min_distance``); ``frd_index`` and a note name the FRD."""
    m = len(certs)
    for bad in ("unstable", "inconclusive"):
        idx = [i for i, c in enumerate(certs) if c.verdict == bad]
        if idx:
            i0 = idx[0]
            others = f" (also {bad}: FRD {', '.join(str(j) for j in idx[1:])})" if len(idx) > 1 else ""
            return replace(certs[i0], frd_index=i0).with_note(f"FRD {i0} of {m} is {bad}{others}")
    i_d = int(np.argmin([c.min_distance for c in certs]))
    peaks = {k: max(c.siso_sensitivity_peaks[k] for c in certs) for k in certs[0].siso_sensitivity_peaks}
    peaks_hz = {
        k: certs[int(np.argmax([c.siso_sensitivity_peaks[k] for c in certs]))].siso_sensitivity_peaks_hz[k]
        for k in peaks
    }
    c = replace(
        certs[i_d],
        siso_sensitivity_peaks=peaks,
        siso_sensitivity_peaks_hz=peaks_hz,
        t_norm_top=max(x.t_norm_top for x in certs),
        max_phase_step_deg=max(x.max_phase_step_deg for x in certs),
        frd_index=i_d,
    )
    if m == 1:
        return c
    return c.with_note(f"FRD {i_d} of {m} has the smallest min |det|; all {m} FRDs stable")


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
    if ambiguous.size:
        from scipy.optimize import linear_sum_assignment
    for k in ambiguous:
        col[k] = linear_sum_assignment(dist[k])[1]
    order = np.empty((n_f, n), dtype=np.intp)
    order[0] = np.arange(n)
    for k in range(n_f - 1):
        order[k + 1] = col[k, order[k]]
    return np.take_along_axis(lam, order, axis=1)
