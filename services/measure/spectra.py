"""Error spectra of scan windows on an arbitrary frequency grid (pure), in the README's scaling.

Window: rectangular, the last ``last_s`` seconds (``N`` samples, ``T = N / rate_hz``) of a region's
constant-velocity segment, no detrending by default (optional ``"mean"`` / ``"linear"``), time origin at the
window's first sample. Transform: the DTFT ``X(f) = sum_n x[n] e^{-j 2 pi f n / rate_hz}`` evaluated
at the grid frequencies (real cos/sin matrices, real matmuls). Scaling, per line ``k``:

    e_k = (2 / N) X(f_k) sqrt(w_k T)

with ``w_k`` the width of the frequency cell of line ``k``: the interval between the midpoints to
its neighbours (the end lines extend by half their adjacent spacing; a single line gets ``1 / T``),
clipped to ``[0, rate_hz / 2]``. Then ``0.5 sum_k |e_k|^2 = (2 / (N rate_hz)) sum_k w_k |X(f_k)|^2``,
a Riemann sum of the one-sided DTFT Parseval ``rms^2 = (2 / (N rate_hz)) int_0^{rate/2} |X|^2 df``.

- On the DFT bins ``f_k = k / T``, ``k = 0 .. floor(N/2)``: ``w_k = 1 / T`` inside, ``1 / (2T)`` for DC
  and (N even) Nyquist, so ``e_k = (2/N) X_k`` inside and ``sqrt(2) X_k / N`` at DC/Nyquist: the
  discrete Parseval holds exactly, ``sqrt(0.5 sum |e|^2)`` is the RMS of the window, and a sinusoid
  ``A sin(2 pi f t)`` on a bin gives ``|e| = A`` (the README line-amplitude convention).
- On a denser or band-limited grid (the design grid, 1000 lines on 1-20 Hz, spacing 0.019 Hz for a
  0.5 s window whose bins are 2 Hz apart) the sum approximates the DTFT energy in the covered band
  ``[f_1 - w_1/2, f_n + w_n/2]``: the RMS of the window's content in that band up to the leakage of
  the rectangular window across the band edges (sidelobes ``~ 1 / (pi T |f - f_edge|)``).
  A window mean leaks strongly into the lowest lines (a 0.5 s window's DC main lobe reaches 2 Hz),
  and so does a ramp: ``detrend="mean"`` removes the mean, ``detrend="linear"`` the least-squares
  line. The measurement service uses ``"linear"`` (the quasi-static part of a scan error, the
  cable-slab force under integral action, is a trend over 0.5 s, which resonant filters neither
  can nor should reject; with it the predicted and the measured improvement agree); Parseval then
  holds for the detrended window, whose RMS ``rms_time`` reports.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from stagehil.axes import AXES
from stagehil.bus import PHASES
from stagehil.spectra import Spectra

DESIGN_BAND_HZ = (1.0, 20.0)
DESIGN_LINES = 1000
DETRENDS = ("none", "mean", "linear")


def design_grid(band_hz: tuple[float, float] = DESIGN_BAND_HZ, n_lines: int = DESIGN_LINES) -> np.ndarray:
    """The default spectra grid: ``n_lines`` equally spaced frequencies (Hz) on ``band_hz`` inclusive."""
    return np.linspace(float(band_hz[0]), float(band_hz[1]), int(n_lines))


def cell_widths(freq_hz: np.ndarray, rate_hz: float, window_s: float) -> np.ndarray:
    """Frequency cell width ``w_k`` (Hz) of each line (see the module docstring), (n_f,)."""
    f = np.asarray(freq_hz, dtype=float)
    if f.size == 1:
        w_single = 1.0 / window_s
        lo, hi = f[0] - w_single / 2, f[0] + w_single / 2
    else:
        mid = 0.5 * (f[1:] + f[:-1])
        lo = np.concatenate([[f[0] - (f[1] - f[0]) / 2], mid])
        hi = np.concatenate([mid, [f[-1] + (f[-1] - f[-2]) / 2]])
    return np.clip(hi, 0.0, rate_hz / 2) - np.clip(lo, 0.0, rate_hz / 2)


def _check_grid(freq_hz: np.ndarray, rate_hz: float) -> np.ndarray:
    f = np.asarray(freq_hz)
    if f.ndim != 1 or f.size == 0:
        raise ValueError(f"freq_hz must be a non-empty 1-D array (n_f,), got shape {f.shape}")
    if f.dtype.kind not in "iuf":
        raise ValueError(f"freq_hz must be real (Hz), got dtype {f.dtype}")
    f = f.astype(float)
    bad = np.flatnonzero(~np.isfinite(f) | (f < 0) | (f > rate_hz / 2))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"freq_hz[{i}] = {f[i]} Hz is not in [0, rate_hz / 2] = [0, {rate_hz / 2}] Hz")
    steps = np.flatnonzero(np.diff(f) <= 0)
    if steps.size:
        i = int(steps[0]) + 1
        raise ValueError(
            f"freq_hz must be strictly increasing; index {i} ({f[i]} Hz) is not above {f[i - 1]} Hz"
        )
    return f


def window_spectrum(x: np.ndarray, rate_hz: float, freq_hz: np.ndarray, detrend: str = "none") -> np.ndarray:
    """Line-amplitude spectrum of one rectangular window: ``x`` (n,) or (n, n_ch) -> (n_f,) or (n_f, n_ch).

    ``e_k = (2 / N) X(f_k) sqrt(w_k T)`` with ``X`` the DTFT at ``freq_hz`` (Hz) relative to the
    window's first sample, ``T = N / rate_hz`` and ``w_k`` the cell widths (:func:`cell_widths`); RMS
    of the window ``= sqrt(0.5 sum_k |e_k|^2)`` exactly on the full DFT-bin grid (module docstring).
    ``detrend="mean"`` subtracts each channel's mean first.
    """
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive finite number, got {rate_hz}")
    a = np.asarray(x)
    one_d = a.ndim == 1
    if one_d:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] < 1:
        raise ValueError(f"x must be (n_samples,) or (n_samples, n_ch), got shape {np.shape(x)}")
    if a.dtype.kind not in "iuf":
        raise ValueError(f"x must be real, got dtype {a.dtype}")
    a = a.astype(float)
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        r, c = bad[0]
        raise ValueError(f"x has a non-finite value {a[r, c]} at sample {r}, channel {c}")
    a = _detrend(a, detrend)
    f = _check_grid(freq_hz, rate_hz)
    n = a.shape[0]
    T = n / rate_hz
    # phase in cycles reduced mod 1 before the trig functions (accuracy for long windows / high f)
    cycles = np.mod(np.outer(f / rate_hz, np.arange(n, dtype=float)), 1.0)
    arg = 2.0 * np.pi * cycles
    re = np.cos(arg) @ a  # Re X
    im = -(np.sin(arg) @ a)  # Im X
    scale = (2.0 / n) * np.sqrt(cell_widths(f, rate_hz, T) * T)
    e = (re + 1j * im) * scale[:, None]
    return e[:, 0] if one_d else e


def _detrend(a: np.ndarray, detrend: str) -> np.ndarray:
    """Remove each column's mean (``"mean"``) or least-squares line (``"linear"``), or nothing."""
    if detrend == "mean":
        return a - a.mean(axis=0)
    if detrend == "linear":
        import scipy.signal  # imported here: ~0.3 s, and `stagehil design` reaches this module

        return scipy.signal.detrend(a, axis=0, type="linear")
    if detrend != "none":
        raise ValueError(f"unknown detrend {detrend!r}; use one of {DETRENDS}")
    return a


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs [start, stop) of True in a boolean array."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def scan_windows(
    t: np.ndarray,
    region: np.ndarray,
    phase: np.ndarray,
    rate_hz: float,
    last_s: float = 0.5,
    n_regions: int = 8,
) -> list[slice]:
    """Sample slices of the last ``last_s`` s of each region's constant-velocity segment, regions 1..n.

    A region's segment is its last contiguous run of samples with ``region == r`` and
    ``phase == PHASES.index("constant")``. Raises ValueError naming the region if it is missing,
    shorter than ``last_s``, or its window has a time step other than ``1 / rate_hz`` (a gap from
    dropped samples).
    """
    t = np.asarray(t, dtype=float)
    reg = np.asarray(region, dtype=float)
    ph = np.asarray(phase, dtype=float)
    if t.ndim != 1 or reg.shape != t.shape or ph.shape != t.shape:
        raise ValueError(
            f"t, region and phase must be 1-D of equal length, got {t.shape}, {reg.shape}, {ph.shape}"
        )
    n_win = round(last_s * rate_hz)
    if n_win < 2:
        raise ValueError(f"last_s = {last_s} s is fewer than 2 samples at {rate_hz} Hz")
    constant = PHASES.index("constant")
    windows = []
    for r in range(1, int(n_regions) + 1):
        runs = _runs((np.round(reg) == r) & (np.round(ph) == constant))
        if not runs:
            raise ValueError(f"region r{r}: no constant-velocity samples (region == {r}, phase 'constant')")
        start, stop = runs[-1]
        if stop - start < n_win:
            raise ValueError(
                f"region r{r}: the constant-velocity segment has {stop - start} samples "
                f"({(stop - start) / rate_hz:.4g} s), shorter than last_s = {last_s} s ({n_win} samples)"
            )
        sl = slice(stop - n_win, stop)
        dt = np.diff(t[sl])
        off = np.flatnonzero(np.abs(dt * rate_hz - 1.0) > 1e-3)
        if off.size:
            i = sl.start + int(off[0])
            raise ValueError(
                f"region r{r}: time step {dt[off[0]]:.6g} s at t = {t[i]:.6g} s in its window, expected "
                f"1 / rate_hz = {1.0 / rate_hz:.6g} s (dropped samples?)"
            )
        windows.append(sl)
    return windows


def scan_spectra(
    t: np.ndarray,
    error: np.ndarray,
    region: np.ndarray,
    phase: np.ndarray,
    rate_hz: float,
    freq_hz: np.ndarray | None = None,
    last_s: float = 0.5,
    outputs: Sequence[str] = AXES,
    n_regions: int = 8,
    detrend: str = "none",
) -> tuple[Spectra, np.ndarray]:
    """Error spectra of a scan: ``(Spectra (n_f, n_y, n_e), rms_time (n_y, n_e))``.

    ``t`` (n,) s, ``error`` (n, n_y) in error units, ``region`` (n,) 0 / 1..n_regions, ``phase`` (n,)
    index into ``stagehil.bus.PHASES``; windows from :func:`scan_windows`, regions named
    ``"r1" .. "r<n_regions>"``. Spectra by :func:`window_spectrum` on ``freq_hz`` (default
    :func:`design_grid`: 1000 lines on 1-20 Hz); ``rms_time`` is the time-domain RMS of each window
    (after the same detrending).
    """
    outputs = tuple(outputs)
    err = np.asarray(error)
    if err.ndim != 2 or err.shape != (np.shape(t)[0], len(outputs)):
        raise ValueError(
            f"error must have shape (n, n_y) = ({np.shape(t)[0]}, {len(outputs)}) for outputs {outputs}, "
            f"got {err.shape}"
        )
    f = design_grid() if freq_hz is None else np.asarray(freq_hz, dtype=float)
    windows = scan_windows(t, region, phase, rate_hz, last_s, n_regions)
    for r, sl in enumerate(windows, start=1):  # name the region of a non-finite sample
        bad = np.argwhere(~np.isfinite(err[sl]))
        if bad.size:
            i, c = bad[0]
            raise ValueError(
                f"region r{r}: error.{outputs[c]} is {err[sl][i, c]} at t = {np.asarray(t)[sl.start + i]} s"
            )
    stacked = np.concatenate([err[sl] for sl in windows], axis=1).astype(float)  # (n_win, n_e * n_y)
    stacked = _detrend(stacked, detrend)
    e = window_spectrum(stacked, rate_hz, f)
    n_e, n_y = len(windows), len(outputs)
    spectra = e.reshape(f.size, n_e, n_y).transpose(0, 2, 1)
    rms = np.sqrt(np.mean(stacked**2, axis=0)).reshape(n_e, n_y).T
    regions = tuple(f"r{r}" for r in range(1, n_e + 1))
    return Spectra(f, spectra, outputs, regions, source="scan"), rms
