"""The curves the recordings and figures show, computed from the product's objects (pure).

Shapes: ``G`` (n_f, n, n) open loop on ``freq_hz`` (Hz); filter values ``F`` (n_f, n) diagonal;
spectra ``E`` (n_f, n_y, n_e) line amplitudes (see ``stagehil.spectra``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from stagehil import formats
from stagehil.design.ccp import sensitivity_weights
from stagehil.design.metrics import (
    cumulative_amplitude_spectrum,
    disturbance,
    fro_integral,
    predicted_error,
    rms_over_regions,
    scaling,
)
from stagehil.design.resonances import inverse_disturbance_spectrum
from stagehil.design.stability import eigenvalue_loci
from stagehil.filters import FilterBank
from stagehil.frd import FRD
from stagehil.spectra import Spectra, pair

DESIGNED = ("initial", "optimized")


@dataclass(frozen=True)
class DesignSummary:
    """The parts of a ``stagehil.design/1`` result the report uses."""

    axes: tuple[str, ...]
    banks: dict[str, FilterBank]  # "initial" | "optimized"
    metrics: dict[str, dict]  # "without" | "initial" | "optimized" -> {"fro_integral", "rms": {...}}
    stability: dict[str, dict]  # "initial" | "optimized" -> certificate dict
    iterations: tuple[dict, ...]
    status: str
    message: str
    objective: str


def design_summary(result: Mapping) -> DesignSummary:
    """Parse a ``stagehil.design/1`` dict (both banks whatever their certificates: this is for
    display, ``stagehil.formats.design_bank``); raises ValueError naming the missing or bad key."""
    data = formats.check_design(dict(result) if isinstance(result, Mapping) else result)
    banks = {k: formats.design_bank(data, k) for k in DESIGNED}
    try:
        axes = tuple(data["axes"])
        metrics = {k: dict(data["metrics"][k]) for k in ("without", *DESIGNED)}
        stability = {k: dict(data.get("stability", {}).get(k) or {}) for k in DESIGNED}
        iterations = tuple(dict(it) for it in data.get("iterations", []))
    except KeyError as exc:
        raise ValueError(f"design result lacks {exc}") from None
    except (TypeError, AttributeError, ValueError) as exc:
        raise ValueError(f"design result is malformed: {exc}") from None
    for it in iterations:
        if not isinstance(it.get("k"), int) or not isinstance(it.get("gamma"), (int, float, type(None))):
            raise ValueError(f"design result iteration {it!r} needs an integer 'k' and a number 'gamma'")
    return DesignSummary(
        axes,
        banks,
        metrics,
        stability,
        iterations,
        str(data.get("status", "")),
        str(data.get("message", "")),
        str(data.get("objective", "")),
    )


def resonance_frequencies(bank: FilterBank) -> dict[str, tuple[float, ...]]:
    """Centre frequencies (Hz) per filtered axis."""
    return {axis: tuple(r.f_hz for r in res) for axis, res in bank.filters.items()}


def plot_grid(frd: FRD, banks: Sequence[FilterBank], points_per_decade: int = 200) -> np.ndarray:
    """The FRD grid plus log-spaced points and 41 points across +-5 bandwidths of every filter peak
    (a ``zeta = 0.01`` peak is narrower than most FRD spacings), inside the FRD band (Hz)."""
    f = frd.freq_hz
    lo = max(f[0], 1e-6)
    parts = [
        f,
        np.logspace(np.log10(lo), np.log10(f[-1]), max(2, int(points_per_decade * np.log10(f[-1] / lo)))),
    ]
    for bank in banks:
        for res in bank.filters.values():
            for r in res:
                parts.append(r.f_hz + 2 * r.zeta * r.f_hz * np.linspace(-5, 5, 41))
    grid = np.unique(np.concatenate(parts))
    return grid[(grid >= f[0]) & (grid <= f[-1])]


@dataclass(frozen=True)
class DesignCurves:
    """Frequency-domain curves of the loop without / with the initial / optimized filters."""

    freq_hz: np.ndarray  # (n_f,)
    axes: tuple[str, ...]
    G: np.ndarray  # (n_f, n, n)
    F: dict[str, np.ndarray]  # setting -> (n_f, n)
    siso_s: dict[str, np.ndarray]  # setting -> (n_f, n) |1 / (1 + G_kk F_k)|
    s_max: dict[str, np.ndarray]  # designed axis -> (n_f,) upper bound on |S| (1 / |w_s|)
    s_min: dict[str, np.ndarray]  # designed axis -> (n_f,) lower bound on |S| (1 / |w_u|; NaN where none)
    det: dict[str, np.ndarray]  # "initial" | "optimized" -> (n_f,) det(I + T (F - I))
    loci: dict[str, np.ndarray]  # setting -> (n_f, n) eigenvalues of G F, tracked


def design_curves(
    summary: DesignSummary, frd: FRD, v_s: float | None, v_u: float | None = None
) -> DesignCurves:
    """Curves on :func:`plot_grid` of ``frd`` (G interpolated between lines, F exact).

    ``v_s``/``v_u`` the design's gain bounds (None: no bound drawn)."""
    if frd.axes != summary.axes:
        raise ValueError(f"{frd.source}: FRD axes {frd.axes} differ from the design's axes {summary.axes}")
    banks = summary.banks
    freq = plot_grid(frd, list(banks.values()))
    G = frd.at(freq)
    n = len(frd.axes)
    F = {"without": np.ones((freq.size, n), dtype=complex)}
    F.update({k: banks[k].response(freq, frd.axes) for k in DESIGNED})
    gkk = np.diagonal(G, axis1=1, axis2=2)
    siso = {k: 1.0 / np.abs(1.0 + gkk * v) for k, v in F.items()}
    s_max, s_min = {}, {}
    if v_s is not None:
        for axis in banks["optimized"].axes:
            ws, wu = sensitivity_weights(gkk[:, frd.axes.index(axis)], v_s, v_u)
            s_max[axis] = 1.0 / ws
            if wu is not None:  # the bound holds below the sensitivity peak only
                s_min[axis] = np.where(np.isfinite(wu), 1.0 / wu, np.nan)
    T = np.linalg.solve(np.eye(n) + G, G)
    det = {k: np.linalg.det(np.eye(n) + T * (F[k] - 1.0)[:, None, :]) for k in DESIGNED}
    loci = {k: eigenvalue_loci(G, v) for k, v in F.items()}
    return DesignCurves(freq, frd.axes, G, F, siso, s_max, s_min, det, loci)


@dataclass(frozen=True)
class SpectraCurves:
    """Magnitudes, cumulative amplitude spectra and RMS of one set of error spectra."""

    freq_hz: np.ndarray  # (n_f,)
    outputs: tuple[str, ...]
    regions: tuple[str, ...]
    magnitude: np.ndarray  # (n_f, n_y, n_e) |E|
    cas: np.ndarray  # (n_f, n_y, n_e) from high to low frequency
    cas_all: np.ndarray  # (n_f, n_y) over all regions: sqrt(mean_e cas_e^2)
    rms: np.ndarray  # (n_y,) over all regions


def spectra_curves(spectra: Spectra) -> SpectraCurves:
    E = spectra.spectra
    cas = cumulative_amplitude_spectrum(E)
    return SpectraCurves(
        spectra.freq_hz,
        spectra.outputs,
        spectra.regions,
        np.abs(E),
        cas,
        np.sqrt(np.mean(cas**2, axis=2)),
        rms_over_regions(E),
    )


def inverse_disturbance(frd: FRD, spectra: Spectra) -> np.ndarray:
    """``||D^+(f)[:, k]||_2`` on the spectra grid (n_f, n_y), ``D = (I + G) E0`` (journal Fig. 8)."""
    G = pair(frd, spectra)
    return inverse_disturbance_spectrum(np.linalg.pinv(disturbance(G, spectra.spectra)))


def predicted_spectra(frd: FRD, before: Spectra, bank: FilterBank | None) -> Spectra:
    """``E = (I + G F)^-1 (I + G) E0``: the errors the design predicts with ``bank`` (None: E0)."""
    G = pair(frd, before)
    F = None if bank is None else bank.response(before.freq_hz, before.outputs)
    E = predicted_error(G, F, disturbance(G, before.spectra))
    return Spectra(
        before.freq_hz, E, before.outputs, before.regions, source=f"predicted from {before.source}"
    )


def check_comparable(before: Spectra, after: Spectra) -> None:
    """Refuse (ValueError) ``after`` spectra whose outputs or grid differ from ``before``'s."""
    same_grid = after.freq_hz.shape == before.freq_hz.shape and np.allclose(
        after.freq_hz, before.freq_hz, rtol=1e-9, atol=0
    )
    if after.outputs != before.outputs or not same_grid:
        raise ValueError(
            f"{after.source}: the 'after' spectra must have the outputs and grid of {before.source} "
            f"({len(after.freq_hz)} lines on {after.freq_hz[0]:g}-{after.freq_hz[-1]:g} Hz vs "
            f"{len(before.freq_hz)} on {before.freq_hz[0]:g}-{before.freq_hz[-1]:g} Hz)"
        )


def measured_table(before: Spectra, after: Spectra | None, method: str = "rms") -> dict[str, dict]:
    """Measured Table I rows: ``{"without": {"rms": {axis: v}, "fro_pct": 100}, "optimized": ...}``.

    ``W`` from ``before`` (``method`` as in the design config); ``fro_pct`` =
    ``100 sqrt(fro_integral(after) / fro_integral(before))`` on the common grid."""
    w = scaling(before.spectra, method)
    ref = fro_integral(before.spectra, w)
    rows = {
        "without": {
            "rms": dict(zip(before.outputs, rms_over_regions(before.spectra).tolist(), strict=True)),
            "fro_pct": 100.0,
        }
    }
    if after is not None:
        check_comparable(before, after)
        rows["optimized"] = {
            "rms": dict(zip(after.outputs, rms_over_regions(after.spectra).tolist(), strict=True)),
            "fro_pct": 100.0 * float(np.sqrt(fro_integral(after.spectra, w) / ref)),
        }
    return rows


def time_series(
    spectra: Spectra, window_s: float = 0.5, samples: int = 1000
) -> tuple[np.ndarray, np.ndarray]:
    """``(t, e)``: the in-band error of each ``window_s``-second scan window rebuilt from its line
    spectra, (samples,) s and (samples, n_y, n_e).

    The spectra are line amplitudes ``E_k = (2/N) X(f_k) sqrt(w_k T)`` of a window of ``T = window_s``
    (``stagehil.measure.spectra``; ``w_k`` the line's cell width), so the inverse DTFT restricted to
    the band, as a Riemann sum, is ``e(t) = sum_k Re(E_k e^{j 2 pi f_k t}) sqrt(w_k T)`` on
    ``[0, T)`` (on the DFT bins, ``w_k T = 1``: the plain sum of the lines)."""
    from stagehil.measure.spectra import cell_widths

    t = np.linspace(0.0, window_s, samples, endpoint=False)
    weight = np.sqrt(cell_widths(spectra.freq_hz, np.inf, window_s) * window_s)
    phase = np.exp(2j * np.pi * np.outer(t, spectra.freq_hz)) * weight[None, :]  # (n_t, n_f)
    e = np.einsum("tk,kie->tie", phase, spectra.spectra).real
    return t, e
