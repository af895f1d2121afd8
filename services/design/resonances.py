"""Automatic choice of resonance frequencies from the inverse disturbance spectrum (journal Fig. 8).

For axis ``k`` the inverse disturbance spectrum is ``q_k(f) = ||D^+(f)[:, k]||_2`` (over the regions):
where the disturbance seen by that axis is large, ``q_k`` dips. The resonances are the ``n``
deepest dips, i.e. the largest peaks of ``1 / q_k``, at least ``min_separation_hz`` apart.
"""

from __future__ import annotations

import numpy as np


def local_maxima(x: np.ndarray) -> np.ndarray:
    """Indices of the local maxima of ``x`` (n,): strictly above the left neighbour and above the
    right one after an optional plateau (its middle index, rounded down), as
    ``scipy.signal.find_peaks(x)`` without options (not imported: it costs ~0.4 s of start-up)."""
    x = np.asarray(x)
    up = np.flatnonzero(x[1:-1] > x[:-2]) + 1  # candidate plateau starts
    out = []
    n = x.size
    for i in up.tolist():
        j = i + 1
        while j < n - 1 and x[j] == x[i]:
            j += 1
        if j < n and x[j] < x[i] and (not out or i > out[-1][1]):
            out.append(((i + j - 1) // 2, j - 1))
    return np.array([m for m, _ in out], dtype=np.intp)


def inverse_disturbance_spectrum(D_pinv: np.ndarray) -> np.ndarray:
    """``||D^+(f)[:, k]||_2`` for every frequency and output, (n_f, n_y); ``D_pinv`` is ``D^+``
    (n_f, n_e, n_y), the Moore-Penrose inverse of the disturbance spectra."""
    return np.linalg.norm(D_pinv, axis=1)


def select_resonances(
    freq_hz: np.ndarray, inverse_spectrum: np.ndarray, n: int, min_separation_hz: float
) -> tuple[float, ...]:
    """The ``n`` largest local peaks of ``1 / inverse_spectrum`` (n_f,), greedily kept at least
    ``min_separation_hz`` apart, returned in increasing frequency (Hz).

    Raises ValueError if fewer than ``n`` separated peaks exist.
    """
    height = 1.0 / inverse_spectrum
    peaks = local_maxima(height)
    order = peaks[np.argsort(height[peaks])[::-1]]
    chosen: list[float] = []
    for idx in order:
        f = float(freq_hz[idx])
        if all(abs(f - c) >= min_separation_hz for c in chosen):
            chosen.append(f)
            if len(chosen) == n:
                break
    if len(chosen) < n:
        raise ValueError(
            f"only {len(chosen)} peaks at least {min_separation_hz} Hz apart were found in the "
            f"inverse disturbance spectrum on [{freq_hz[0]}, {freq_hz[-1]}] Hz, {n} requested"
        )
    return tuple(sorted(chosen))
