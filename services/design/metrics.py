"""Disturbance estimate, predicted errors and the evaluation metrics of the papers (pure functions).

Shapes: ``G`` (n_f, n, n) open loop, ``F`` (n_f, n) diagonal filter values (None = identity),
``E0``/``D``/``E`` (n_f, n, n_e) line-amplitude spectra (see ``stagehil.spectra``), ``w`` (n,)
the diagonal of the scaling matrix ``W``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


def disturbance(G: np.ndarray, E0: np.ndarray) -> np.ndarray:
    """``D = (I + G) E0`` (journal eq. 6): the disturbance seen through the baseline loop."""
    return E0 + G @ E0


def sensitivity(G: np.ndarray, F: np.ndarray | None = None) -> np.ndarray:
    """``S = (I + G F)^-1`` per frequency, (n_f, n, n)."""
    n = G.shape[-1]
    GF = G if F is None else G * F[:, None, :]
    return np.linalg.inv(np.eye(n) + GF)


def predicted_error(G: np.ndarray, F: np.ndarray | None, D: np.ndarray) -> np.ndarray:
    """``E = (I + G F)^-1 D`` (journal eq. 9), (n_f, n, n_e)."""
    n = G.shape[-1]
    GF = G if F is None else G * F[:, None, :]
    return np.linalg.solve(np.eye(n) + GF, D)


def rms_from_spectra(E: np.ndarray) -> np.ndarray:
    """Per-output per-region RMS (n, n_e) by Parseval: ``sqrt(0.5 * sum_f |E|^2)``."""
    return np.sqrt(0.5 * np.sum(np.abs(E) ** 2, axis=0))


def rms_over_regions(E: np.ndarray) -> np.ndarray:
    """Per-output RMS over all regions together (n,): ``sqrt(mean_e rms_e^2)``."""
    return np.sqrt(np.mean(rms_from_spectra(E) ** 2, axis=1))


def cumulative_amplitude_spectrum(E: np.ndarray) -> np.ndarray:
    """Cumulative amplitude spectrum from high to low frequency (conference eq. 31), (n_f, n, n_e).

    ``cas[k] = sqrt(0.5 * sum_{j >= k} |E[j]|^2)``; ``cas[0]`` equals the RMS.
    """
    power = 0.5 * np.abs(E) ** 2
    return np.sqrt(np.cumsum(power[::-1], axis=0)[::-1])


SCALINGS = ("rms", "mean")


def scaling(E0: np.ndarray, method: str = "rms") -> np.ndarray:
    """Diagonal of ``W`` (n,) from the pre-experiment spectra.

    ``rms`` (journal): the RMS of each axis over all regions; ``mean`` (conference eq. 25): the
    mean line magnitude over all regions and frequencies.
    """
    if method == "rms":
        w = rms_over_regions(E0)
    elif method == "mean":
        w = np.mean(np.abs(E0), axis=(0, 2))
    else:
        raise ValueError(f"unknown scaling {method!r}; use one of {SCALINGS}")
    if np.any(w <= 0):
        raise ValueError(
            f"scaling {method!r} is zero for output index {int(np.argmin(w))}: no error measured"
        )
    return w


def frobenius_per_frequency(E: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``||W^-1 E(f)||_F^2`` for every frequency, (n_f,)."""
    return np.sum(np.abs(E / w[None, :, None]) ** 2, axis=(1, 2))


def fro_max(E: np.ndarray, w: np.ndarray) -> float:
    """``max_f ||W^-1 E||_F^2``."""
    return float(np.max(frobenius_per_frequency(E, w)))


def fro_integral(E: np.ndarray, w: np.ndarray) -> float:
    """``sum_f ||W^-1 E||_F^2``."""
    return float(np.sum(frobenius_per_frequency(E, w)))


@dataclass(frozen=True)
class Evaluation:
    """Metrics of one filter setting on the design data."""

    fro_integral: float
    fro_max: float
    rms: dict[str, float]  # per axis, over all regions (units of the spectra)

    def to_dict(self) -> dict:
        """JSON-ready: ``{"fro_integral", "fro_max", "rms": {axis: value}}``."""
        return {"fro_integral": self.fro_integral, "fro_max": self.fro_max, "rms": dict(self.rms)}


def evaluate(
    G: np.ndarray, F: np.ndarray | None, D: np.ndarray, w: np.ndarray, axes: Sequence[str]
) -> Evaluation:
    """Predicted metrics of ``E = (I + G F)^-1 D`` (F None = without filters)."""
    E = predicted_error(G, F, D)
    rms = rms_over_regions(E)
    return Evaluation(
        fro_integral(E, w), fro_max(E, w), {a: float(r) for a, r in zip(axes, rms, strict=True)}
    )


def comparison_table(
    evaluations: Mapping[str, Evaluation],
    axes: Sequence[str],
    reference: str = "without",
    unit_scale: float = 1.0,
) -> str:
    """A Table-I-style text table: a row per setting, the per-axis RMS, and the normalized Frobenius
    figure ``100 * sqrt(fro_integral / fro_integral[reference])`` in %.

    ``unit_scale`` multiplies the RMS values for display (e.g. 1e9 for nm).
    """
    ref = evaluations[reference].fro_integral
    name_w = max(len(k) for k in evaluations) + 2
    col_w = max(11, *(len(a) + 4 for a in axes))
    header = "".ljust(name_w) + "".join(f"e_{a}".rjust(col_w) for a in axes) + "||W^-1 E||_F".rjust(15)
    lines = [header, "-" * len(header)]
    for name, ev in evaluations.items():
        cells = "".join(f"{ev.rms[a] * unit_scale:{col_w}.4g}" for a in axes)
        pct = 100.0 * np.sqrt(ev.fro_integral / ref)
        lines.append(name.ljust(name_w) + cells + f"{pct:14.1f}%")
    return "\n".join(lines)
