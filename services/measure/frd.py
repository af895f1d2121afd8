"""Closed-loop FRD estimate from periodic multisine experiments (pure).

Per experiment ``j`` the stage records the input of the open loop ``u_G`` (n, n_u) and the output
``y = reference - error`` (n, n_y). After discarding the transient periods, each measured period is
transformed at the excited lines (``period_spectra``: ``X = (2/N) DFT``, so a cosine of amplitude
``a`` and phase ``phi`` gives ``a e^{j phi}``), the spectra are averaged over periods, and per line

    G = Y U^-1,      Y = [Y_1 .. Y_n_exp] (n_y x n_exp),  U = [U_1 .. U_n_exp] (n_u x n_exp)

(least squares ``Y U^H (U U^H)^-1`` if ``n_exp > n_u``). Because only the period-synchronous part
of the signals survives the averaging, ``Y = G_yr R`` and ``U = G_ur R`` with ``R`` the excitation,
and ``Y U^-1 = G_yr G_ur^-1 = G``: the two-signal (indirect) closed-loop estimate, unbiased with
respect to disturbances and noise that are uncorrelated with the excitation, even though they are
fed back through the loop (averaging *before* the division avoids the errors-in-variables bias of
a per-period or cross-spectral ``S_yu S_uu^-1`` estimate).

Standard error (``std``, per element, ``sqrt(E|G_hat - G|^2)`` to first order; NaN if P = 1). The
error of the estimate is ``N U^-1`` with ``N`` the period-averaged non-periodic part of
``Y - G U``, so ``std[i, j]^2 = sum_e var(N[i, e]) |U^-1[e, j]|^2`` (experiments independent).
``var(N)`` is estimated from what does not repeat from period to period:

- ``std_method="nonexcited"`` (default): the DFT of the whole measured record (P periods) has its
  excited lines at bins ``k P`` and only non-periodic content at the bins ``k P + r`` in between;
  ``var(N)`` is the mean of ``|Y - G_hat U|^2`` over ``r = +-1 .. +-floor(P/2)`` (same scaling as the
  period average). Leakage terms of the loop's slow states and of non-synchronous sinusoids appear
  there with the weight they have in the average, so this is calibrated.
- ``std_method="periods"``: the sample variance of the per-period residuals ``V_p = Y_p - G_hat U_p``,
  ``var(N) = sum_p |V_p|^2 / (P (P - 1))``. Conservative in closed loop: each period's spectrum
  carries a leakage term of the (stationary) loop states at its boundaries, which telescopes in the
  average but not in the spread, and a non-synchronous sinusoid rotates from period to period;
  both inflate the spread (3-5x in std in the tests' simulated loop).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from stagehil.axes import AXES
from stagehil.frd import FRD
from stagehil.multisine import MultisineSpec

# A per-line input matrix with a larger condition number is refused (the inputs are not
# independently excited there: the estimate would amplify noise by this factor).
MAX_CONDITION = 1e8
STD_METHODS = ("nonexcited", "periods")


@dataclass(frozen=True, eq=False)
class FRDEstimate:
    """A measured FRD with its per-line standard error.

    ``frd.response`` (n_l, n_y, n_u) = ``G`` at ``frd.freq_hz`` (= the specs' lines, Hz);
    ``std`` (n_l, n_y, n_u) real, the standard error of each element (same units as ``G``);
    ``periods`` the number of averaged periods per experiment.
    """

    frd: FRD
    std: np.ndarray
    periods: int

    @property
    def relative_std(self) -> np.ndarray:
        """``std / |G|`` per element (n_l, n_y, n_u) (inf where ``G`` is 0)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return self.std / np.abs(self.frd.response)


def period_spectra(x: np.ndarray, spec: MultisineSpec) -> np.ndarray:
    """Line spectra of each measured period: (periods, n_l, n_ch) complex, transients discarded.

    ``x`` (n_samples, n_ch) or (n_samples,) with ``n_samples = spec.n_samples``, aligned with the
    excitation's first sample. Scaling ``(2 / N) DFT``: a cosine ``a cos(2 pi k n / N + phi)`` on
    line ``k`` gives ``a e^{j phi}``, i.e. the spec's own phasors for its signal.
    """
    a = np.asarray(x, dtype=float)
    one_d = a.ndim == 1
    if one_d:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"period_spectra: x must be (n_samples, n_ch), got shape {np.shape(x)}")
    if a.shape[0] != spec.n_samples:
        raise ValueError(
            f"period_spectra: x has {a.shape[0]} samples, the experiment has {spec.n_samples} "
            f"(({spec.transient_periods} transient + {spec.periods} measured) x {spec.period_samples})"
        )
    n = spec.period_samples
    measured = a[spec.transient_periods * n :].reshape(spec.periods, n, a.shape[1])
    X = np.fft.rfft(measured, axis=1)[:, spec.lines, :] * (2.0 / n)
    return X[:, :, 0] if one_d else X


def _check_specs(specs: Sequence[MultisineSpec], n_axes: int) -> MultisineSpec:
    if len(specs) == 0:
        raise ValueError("estimate_frd: no experiments")
    ref = specs[0]
    for j, s in enumerate(specs[1:], start=1):
        for attr in ("rate_hz", "period_samples", "periods", "transient_periods", "inputs"):
            if getattr(s, attr) != getattr(ref, attr):
                raise ValueError(
                    f"estimate_frd: experiment {j} has {attr} = {getattr(s, attr)!r}, experiment 0 has "
                    f"{getattr(ref, attr)!r} (all experiments must share timing, inputs and lines)"
                )
        if not np.array_equal(s.lines, ref.lines):
            raise ValueError(f"estimate_frd: experiment {j} excites other lines than experiment 0")
    if len(specs) < n_axes:
        raise ValueError(
            f"estimate_frd: {len(specs)} experiment(s) for {n_axes} inputs: need at least n_u "
            f"experiments to separate the inputs"
        )
    return ref


def _check_signal(x: np.ndarray, n: int, n_ch: int, what: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 2 or a.shape != (n, n_ch):
        raise ValueError(
            f"estimate_frd: {what} must have shape (n_samples, n_ch) = ({n}, {n_ch}), got {a.shape}"
        )
    if a.dtype.kind not in "iuf":
        raise ValueError(f"estimate_frd: {what} must be real, got dtype {a.dtype}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        r, c = bad[0]
        raise ValueError(f"estimate_frd: {what} has a non-finite value {a[r, c]} at sample {r}, column {c}")
    return a.astype(float, copy=False)


def estimate_frd(
    experiments: Sequence[tuple[np.ndarray, np.ndarray]],
    specs: Sequence[MultisineSpec],
    axes: Sequence[str] = AXES,
    source: str = "measured",
    std_method: str = "nonexcited",
) -> FRDEstimate:
    """The open loop ``G`` (u_G -> y) at the specs' lines from ``n_exp >= n_u`` experiments.

    ``experiments[j] = (u_G (n, n_u), y (n, n_y))`` with ``n = specs[j].n_samples``, aligned with
    the excitation's first sample; ``axes`` names the columns of both (square ``G``, the FRD's
    inputs == outputs). Raises ValueError for mismatched specs, wrong shapes, non-finite samples,
    or an input matrix ``U`` whose condition number exceeds :data:`MAX_CONDITION` at a line
    (naming its frequency). ``std_method``: ``"nonexcited"`` or ``"periods"``. See the module
    docstring for the method and the standard error.
    """
    if std_method not in STD_METHODS:
        raise ValueError(f"estimate_frd: unknown std_method {std_method!r}; use one of {STD_METHODS}")
    axes = tuple(axes)
    n_ax = len(axes)
    if len(experiments) != len(specs):
        raise ValueError(f"estimate_frd: {len(experiments)} recordings for {len(specs)} experiment specs")
    ref = _check_specs(specs, n_ax)
    if ref.inputs != axes:
        raise ValueError(
            f"estimate_frd: the experiments excite inputs {ref.inputs}, expected the axes {axes}"
        )
    Us, Ys, signals = [], [], []
    for j, (rec, spec) in enumerate(zip(experiments, specs, strict=True)):
        if not isinstance(rec, tuple | list) or len(rec) != 2:
            raise ValueError(f"estimate_frd: experiment {j} must be a pair (u_G, y)")
        u = _check_signal(rec[0], spec.n_samples, n_ax, f"experiment {j} u_G")
        y = _check_signal(rec[1], spec.n_samples, n_ax, f"experiment {j} y")
        Us.append(period_spectra(u, spec))
        Ys.append(period_spectra(y, spec))
        signals.append((u, y, spec))
    Up = np.stack(Us, axis=-1)  # (P, n_l, n_u, n_exp)
    Yp = np.stack(Ys, axis=-1)  # (P, n_l, n_y, n_exp)
    U, Y = Up.mean(axis=0), Yp.mean(axis=0)
    freq = ref.freq_hz
    sv = np.linalg.svd(U, compute_uv=False)  # (n_l, n_u)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.where(sv[:, -1] > 0, sv[:, 0] / sv[:, -1], np.inf)
    bad = np.flatnonzero(~(cond <= MAX_CONDITION))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"estimate_frd: the input matrix U is ill-conditioned at {freq[i]:g} Hz (line {i}, "
            f"condition number {cond[i]:.3g} > {MAX_CONDITION:g}; {bad.size} line(s) affected): "
            f"the inputs are not independently excited there"
        )
    # right inverse: U^-1, or the least-squares U^H (U U^H)^-1 = pinv(U) for more experiments than inputs
    Upinv = np.linalg.inv(U) if U.shape[-1] == U.shape[-2] else np.linalg.pinv(U)
    G = Y @ Upinv  # (n_l, n_y, n_u)
    P = ref.periods
    if P < 2:
        std = np.full(G.shape, np.nan)
    elif std_method == "periods":
        V = Yp - G[None] @ Up  # (P, n_l, n_y, n_exp)
        var = np.sum(np.abs(V) ** 2, axis=0) / (P * (P - 1))  # (n_l, n_y, n_exp)
        std = np.sqrt(np.einsum("lie,lej->lij", var, np.abs(Upinv) ** 2))
    else:
        var = np.stack([_nonexcited_variance(u, y, spec, G) for u, y, spec in signals], axis=-1)
        std = np.sqrt(np.einsum("lie,lej->lij", var, np.abs(Upinv) ** 2))
    return FRDEstimate(FRD(freq, G, axes, axes, source=source), std, P)


def _nonexcited_variance(u: np.ndarray, y: np.ndarray, spec: MultisineSpec, G: np.ndarray) -> np.ndarray:
    """Variance (n_l, n_y) of the period-averaged noise ``Y - G U`` from the bins between the lines."""
    n, P = spec.period_samples, spec.periods
    start = spec.transient_periods * n
    scale = 2.0 / (n * P)  # whole-record DFT scaled like the period average
    U = np.fft.rfft(u[start:], axis=0) * scale
    Y = np.fft.rfft(y[start:], axis=0) * scale
    k = spec.lines * P
    offsets = [r for r in range(-(P // 2), P // 2 + 1) if r != 0]
    res = np.stack([Y[k + r] - np.einsum("lij,lj->li", G, U[k + r]) for r in offsets])
    return np.mean(np.abs(res) ** 2, axis=0)
