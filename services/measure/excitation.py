"""Periodic multisine excitation design: line grids, phases, orthogonal MIMO experiments.

The experiment itself and its JSON (``stagehil.multisine/1``) live in :mod:`stagehil.multisine`.

Signal model. One period has ``N = period_samples`` samples at ``rate_hz``; ``f0 = rate_hz / N``.
Input ``i`` of an experiment is

    x_i[n] = sum_l a[i, l] cos(2 pi k_l n / N + phi[i, l]),    n = 0 .. (transient + periods) N - 1

with integer DFT bins ``0 < k_l < N / 2`` (frequency ``k_l f0``), so every whole period is
leakage-free. ``a`` is the *line amplitude* (peak of each cosine, signal units, README convention:
the RMS of input ``i`` is ``sqrt(0.5 sum_l a[i, l]^2)``) and ``a e^{j phi}`` is the line phasor
that ``stagehil.measure.frd.period_spectra`` returns for the signal itself.

MIMO. With ``n_u`` inputs, ``n_u`` experiments are run; experiment ``j`` excites input ``i`` with
``T[i, j] * a[i] e^{j phi[i]}`` where ``T`` (n_u x n_u) is a DFT (``T[i, j] = exp(-2 pi j i j / n_u)``)
or Hadamard (``+-1``, n_u a power of 2) matrix, ``T T^H = n_u I``: every input is excited in
every experiment, and the per-line input matrix ``U`` (n_u x n_exp) is as well conditioned as the
loop allows.

"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg
from stagehil.axes import AXES
from stagehil.multisine import MultisineSpec, Timing, _int

PHASE_METHODS = ("low-crest", "schroeder", "random")
ORTHOGONAL_METHODS = ("dft", "hadamard")

# Default per-line amplitudes of the stage's FRD experiments (signal units of the excitation, which
# is added to the error: m for x, y, z, rad for theta_z, theta_x, theta_y). See default_frd_experiments.
DEFAULT_LINE_AMPLITUDE: dict[str, float] = {
    "x": 1.0e-6,
    "y": 1.0e-6,
    "theta_z": 1.0e-6,
    "z": 1.0e-6,
    "theta_x": 1.0e-6,
    "theta_y": 1.0e-6,
}


# --- line grids, phases, crest factor ---------------------------------------------------------------


def line_grid(
    rate_hz: float,
    period_samples: int,
    band_hz: tuple[float, float] = (0.5, 1000.0),
    design_band_hz: tuple[float, float] = (1.0, 20.0),
    design_lines: int | None = None,
    log_lines: int = 300,
) -> np.ndarray:
    """Excited DFT bins (sorted, unique int64): dense in the design band, log-spaced elsewhere.

    - design band (clipped to ``band_hz``): every bin (``design_lines=None``) or ``design_lines``
      evenly spaced bins;
    - above it: ``log_lines`` log-spaced points from the top of the design band to ``band_hz[1]``;
      below it the same log ratio continues down to ``band_hz[0]`` (which is always included).
      Points are rounded to the nearest bin, so where the log spacing is below ``f0`` the grid has
      every bin and fewer distinct lines than requested.

    Frequencies in Hz; ``band_hz`` must lie in ``[f0, rate_hz / 2)`` (no DC, no Nyquist line).
    """
    n = _int(period_samples, "period_samples", 2)
    f0 = rate_hz / n
    lo, hi = float(band_hz[0]), float(band_hz[1])
    dlo, dhi = float(design_band_hz[0]), float(design_band_hz[1])
    if not (0 < lo < hi):
        raise ValueError(f"line_grid: band_hz must satisfy 0 < lo < hi, got {band_hz}")
    if dlo > dhi:
        raise ValueError(f"line_grid: design_band_hz must satisfy lo <= hi, got {design_band_hz}")
    k_lo = max(1, math.ceil(lo / f0 - 1e-9))
    k_hi = math.floor(hi / f0 + 1e-9)
    k_max = (n - 1) // 2  # highest bin below Nyquist
    if k_hi > k_max:
        raise ValueError(
            f"line_grid: band top {hi} Hz is at or above the highest line below Nyquist "
            f"({k_max * f0:g} Hz for rate {rate_hz} Hz, {n} samples per period)"
        )
    if k_hi < k_lo:
        raise ValueError(f"line_grid: band {band_hz} Hz holds no DFT line (f0 = {f0:g} Hz)")
    kd_lo = max(k_lo, math.ceil(dlo / f0 - 1e-9))
    kd_hi = min(k_hi, math.floor(dhi / f0 + 1e-9))
    parts = [np.array([k_lo], dtype=np.int64)]
    if kd_hi >= kd_lo:
        dense = np.arange(kd_lo, kd_hi + 1)
        if design_lines is not None:
            m = _int(design_lines, "design_lines", 1)
            if m < dense.size:
                dense = np.unique(np.round(np.linspace(kd_lo, kd_hi, m)).astype(np.int64))
        parts.append(dense)
        f_top, f_bottom = kd_hi * f0, kd_lo * f0
    else:  # design band outside the band: log spacing over the whole band
        f_top = f_bottom = lo
    m = _int(log_lines, "log_lines", 0)
    if m and hi > f_top:
        ratio = (hi / f_top) ** (1.0 / m)
        parts.append(np.round(f_top * ratio ** np.arange(1, m + 1) / f0).astype(np.int64))
        if f_bottom > lo:
            n_down = math.floor(math.log(f_bottom / lo) / math.log(ratio))
            parts.append(np.round(f_bottom / ratio ** np.arange(1, n_down + 1) / f0).astype(np.int64))
    k = np.unique(np.concatenate(parts))
    return k[(k >= k_lo) & (k <= k_hi)]


def random_phases(n_u: int, n_l: int, seed: int = 0) -> np.ndarray:
    """Independent uniform phases in [0, 2 pi), (n_u, n_l), reproducible for a seed."""
    return np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, size=(n_u, n_l))


def schroeder_phases(lines: np.ndarray, amplitudes: np.ndarray) -> np.ndarray:
    """Schroeder phases for arbitrary bins: ``phi_l = -2 pi sum_{m<l} (k_l - k_m) p_m``, ``p = a^2/sum a^2``.

    ``lines`` (n_l,) bins, ``amplitudes`` (n_l,) or (n_u, n_l) -> phases of the same shape in [0, 2 pi).
    For consecutive bins ``1..n`` with equal amplitudes this is Schroeder's ``-pi l (l - 1) / n``:
    a sweep whose dwell time at each line is proportional to its power (low crest factor).
    """
    k = np.asarray(lines, dtype=float)
    a = np.asarray(amplitudes, dtype=float)
    a2 = np.atleast_2d(a) ** 2
    total = a2.sum(axis=1, keepdims=True)
    p = np.divide(a2, total, out=np.full_like(a2, 1.0 / a2.shape[1]), where=total > 0)
    c = np.cumsum(p, axis=1) - p  # sum_{m<l} p_m
    mk = np.cumsum(p * k, axis=1) - p * k  # sum_{m<l} k_m p_m
    # (k_l c_l - mk_l) mod 1 keeps the phase accurate for large bin numbers
    phi = -2.0 * np.pi * np.mod(k * c - mk, 1.0)
    phi = np.mod(phi, 2.0 * np.pi)
    return phi.reshape(a.shape) if a.ndim == 2 else phi[0]


def low_crest_phases(
    lines: np.ndarray,
    amplitudes: np.ndarray,
    period_samples: int,
    iterations: int = 1000,
    level: float = 1.6,
    init: np.ndarray | None = None,
) -> np.ndarray:
    """Phases (same shape as ``amplitudes``, (n_l,) or (n_u, n_l)) minimizing the *envelope* crest factor.

    Iterative envelope clipping (after Van der Ouderaa et al., 1988): the analytic signal
    ``z[n] = sum_l a_l e^{j phi_l} e^{j 2 pi k_l n / N}`` is clipped in magnitude at ``level`` times
    its RMS, projected back onto the lines (amplitudes kept, phases taken over), repeated
    ``iterations`` times from ``init`` (default Schroeder); the phases with the lowest
    ``max|z| / rms|z|`` are returned. Because ``x_theta = Re(e^{j theta} z)`` for every constant
    rotation ``theta``, the crest factor of *every* rotated signal (the DFT experiments of
    :func:`orthogonal_experiments`) is at most ``sqrt(2) max|z| / rms|z|``.
    """
    k = np.asarray(lines, dtype=np.int64)
    a = np.asarray(amplitudes, dtype=float)
    a2 = np.atleast_2d(a)
    n = _int(period_samples, "period_samples", 2)
    if k.ndim != 1 or a2.shape[1] != k.size or np.any(k < 1) or np.any(2 * k >= n):
        raise ValueError(f"low_crest_phases: need bins 0 < k < {n}/2 and amplitudes (..., {k.size})")
    ph = schroeder_phases(k, a2) if init is None else np.atleast_2d(np.asarray(init, dtype=float)).copy()
    best, best_c = ph.copy(), np.full(a2.shape[0], np.inf)
    Z = np.zeros((a2.shape[0], n), dtype=np.complex128)
    for _ in range(max(int(iterations), 1)):
        Z[:] = 0.0
        Z[:, k] = a2 * np.exp(1j * ph)
        z = np.fft.ifft(Z, axis=1)
        env = np.abs(z)
        rms = np.sqrt(np.mean(env**2, axis=1, keepdims=True))
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.where(rms[:, 0] > 0, env.max(axis=1) / rms[:, 0], np.inf)
        better = c < best_c
        best[better], best_c[better] = ph[better], c[better]
        lim = level * rms
        z = np.where(env > lim, z * (lim / np.where(env > 0, env, 1.0)), z)
        ph = np.angle(np.fft.fft(z, axis=1)[:, k])
    best = np.mod(best, 2.0 * np.pi)
    return best.reshape(a.shape) if a.ndim == 2 else best[0]


def _amplitude_matrix(amplitude: Any, n_u: int, n_l: int) -> np.ndarray:
    a = np.asarray(amplitude, dtype=float)
    if a.ndim == 0:
        a = np.full((n_u, n_l), float(a))
    elif a.shape == (n_u,):
        a = np.repeat(a[:, None], n_l, axis=1)
    elif a.shape != (n_u, n_l):
        raise ValueError(
            f"amplitude must be a scalar, (n_u,) = ({n_u},) per input or (n_u, n_l) = ({n_u}, {n_l}), "
            f"got shape {a.shape}"
        )
    return a


def _base_phases(
    lines: np.ndarray, amplitudes: np.ndarray, phase_method: str, seed: int, period_samples: int
) -> np.ndarray:
    if phase_method == "low-crest":
        # inputs with the same normalized amplitude profile share their phases: optimize each once
        peak = np.max(amplitudes, axis=1, keepdims=True)
        shapes = np.divide(amplitudes, peak, out=np.zeros_like(amplitudes), where=peak > 0)
        uniq, inverse = np.unique(shapes, axis=0, return_inverse=True)
        return low_crest_phases(lines, uniq, period_samples)[np.ravel(inverse)]
    if phase_method == "schroeder":
        return schroeder_phases(lines, amplitudes)
    if phase_method == "random":
        return random_phases(amplitudes.shape[0], amplitudes.shape[1], seed)
    raise ValueError(f"unknown phase_method {phase_method!r}; use one of {PHASE_METHODS}")


def _multisine(
    timing: Timing, lines: np.ndarray, amplitude: Any, inputs: Sequence[str], phase_method: str, seed: int
) -> MultisineSpec:
    lines = np.asarray(lines)
    a = _amplitude_matrix(amplitude, len(inputs), lines.size)
    phases = _base_phases(lines, a, phase_method, seed, timing.period_samples)
    return MultisineSpec(timing, lines, a, phases, tuple(inputs))


def random_phase_multisine(
    timing: Timing, lines: np.ndarray, amplitude: Any, inputs: Sequence[str], seed: int = 0
) -> MultisineSpec:
    """A multisine with independent random phases per input and line (seeded)."""
    return _multisine(timing, lines, amplitude, inputs, "random", seed)


def schroeder_multisine(
    timing: Timing, lines: np.ndarray, amplitude: Any, inputs: Sequence[str]
) -> MultisineSpec:
    """A multisine with Schroeder phases (per input, from that input's amplitude profile)."""
    return _multisine(timing, lines, amplitude, inputs, "schroeder", 0)


def orthogonal_matrix(n: int, method: str = "dft") -> np.ndarray:
    """The n x n phase matrix ``T`` with ``T T^H = n I``: DFT ``exp(-2 pi j i k / n)`` or Hadamard (+-1)."""
    n = _int(n, "n_u", 1)
    if method == "dft":
        i = np.arange(n)
        return np.exp(-2j * np.pi * np.outer(i, i) / n)
    if method == "hadamard":
        if n & (n - 1):
            raise ValueError(
                f"a Hadamard matrix needs n_u a power of 2 (1, 2, 4, 8, ...), got n_u = {n}; use method='dft'"
            )
        return scipy.linalg.hadamard(n).astype(np.complex128)
    raise ValueError(f"unknown orthogonal method {method!r}; use one of {ORTHOGONAL_METHODS}")


def orthogonal_experiments(
    lines: np.ndarray,
    amplitude: Any,
    inputs: Sequence[str],
    timing: Timing,
    method: str = "dft",
    seed: int = 0,
    phase_method: str = "low-crest",
) -> list[MultisineSpec]:
    """``n_u`` experiments; experiment ``j`` excites input ``i`` with ``T[i, j] * a[i] e^{j phi[i]}``.

    ``amplitude``: scalar, (n_u,) per-input or (n_u, n_l) line amplitudes (signal units); base
    phases ``phi``: ``"low-crest"`` (:func:`low_crest_phases`: minimal envelope crest, so every
    rotation ``T[i, j]`` keeps a low crest factor), ``"schroeder"`` or ``"random"`` (``seed``);
    ``T`` from :func:`orthogonal_matrix`.
    """
    inputs = tuple(inputs)
    lines = np.asarray(lines)
    a = _amplitude_matrix(amplitude, len(inputs), lines.size)
    T = orthogonal_matrix(len(inputs), method)
    base = _base_phases(lines, a, phase_method, seed, timing.period_samples)
    specs = []
    for j in range(len(inputs)):
        ph = np.mod(base + np.angle(T[:, j])[:, None], 2.0 * np.pi)
        specs.append(MultisineSpec(timing, lines, a, ph, inputs))
    return specs


def amplitude_profile(
    freq_hz: np.ndarray,
    low_knee_hz: float = 20.0,
    high_knee_hz: float = 300.0,
    low_gain_max: float = 100.0,
    high_gain_max: float = 10.0,
) -> np.ndarray:
    """Relative line amplitude (n_l,) for an excitation added at the loop's input (error units).

    ``min((low_knee / f)^2, low_gain_max)`` below ``low_knee_hz``, 1 up to ``high_knee_hz``,
    ``min((f / high_knee)^2, high_gain_max)`` above. Why: below the bandwidth the plant-input part
    of ``u_G`` is ``S exc`` with ``|S| ~ (f / f_c)^2..3``, so the excitation must grow towards low
    frequencies to stay above the fed-back disturbance (a constant-force profile, ``~ 1 / f^2``);
    far above the bandwidth the output is ``G exc`` with ``|G| ~ (f_c / f)^2..4``, so it must grow
    to stay above the sensor noise, which costs little force because the controller rolls off there.
    """
    f = np.asarray(freq_hz, dtype=float)
    if np.any(f <= 0):
        raise ValueError("amplitude_profile: frequencies must be > 0")
    low = np.minimum((low_knee_hz / f) ** 2, low_gain_max)
    high = np.minimum((f / high_knee_hz) ** 2, high_gain_max)
    return np.where(f < low_knee_hz, low, np.where(f > high_knee_hz, high, 1.0))


def default_frd_experiments(
    rate_hz: float = 5000.0,
    inputs: Sequence[str] = AXES,
    amplitude: Sequence[float] | None = None,
    *,
    f0_hz: float = 0.5,
    periods: int = 3,
    transient_periods: int = 1,
    band_hz: tuple[float, float] | None = None,
    design_band_hz: tuple[float, float] = (1.0, 20.0),
    log_lines: int = 300,
    shaped: bool = True,
    method: str = "dft",
    phase_method: str = "low-crest",
    seed: int = 0,
) -> list[MultisineSpec]:
    """The stage's FRD experiment set: ``len(inputs)`` orthogonal multisine experiments.

    Defaults at 5 kHz and why:

    - ``f0 = 0.5 Hz`` (periods of 10000 samples = 2 s): 39 lines on the 1-20 Hz design band, where
      ``G`` (rigid body + controller) is smooth and is interpolated onto the 1000-line spectra grid;
      1 transient + 3 measured periods = 8 s per experiment, 48 s for six inputs. (0.25 Hz would
      double that; the ``zeta = 0.01`` resonant filters are evaluated analytically, not measured.)
    - lines: the 0.5 Hz line, every bin in the design band, and 300 log-spaced points from 20 Hz to
      ``0.4 rate_hz`` = 2000 Hz (1.55 % spacing, ~150 per decade: 2-3 lines per half-power width
      ``2 zeta f`` of the 1.2-2.5 %-damped modes at 118-415 Hz) -> 333 lines;
    - amplitudes (line amplitude, error units m / rad, added at the input of ``G``):
      ``amplitude[i]`` (default :data:`DEFAULT_LINE_AMPLITUDE`, 1 um / 1 urad) times
      :func:`amplitude_profile` (``shaped=True``): x (20 / f)^2 below 20 Hz up to x100 (100 um at
      <= 2 Hz, where ``|S|`` ~ 1e-3 leaves little excitation in ``u_G`` against the fed-back floor
      vibration), x1 on 20-300 Hz, x (f / 300)^2 above up to x10 (10 um at >= 950 Hz, against the
      1-3 nm sensor noise where ``|G| < 1e-3``). The stage moves by about the excitation below its
      bandwidth: ~0.2 mm RMS (0.3 mm peak) per axis during the experiments.
    - phases: ``"low-crest"`` (crest factor ~2.4-2.8 for every rotation of the DFT set).
    """
    inputs = tuple(inputs)
    n = round(rate_hz / f0_hz)
    if n < 4 or abs(n * f0_hz - rate_hz) > 1e-9 * rate_hz:
        raise ValueError(f"f0_hz = {f0_hz} must divide rate_hz = {rate_hz} into a whole number of samples")
    band = band_hz if band_hz is not None else (f0_hz, 0.4 * rate_hz)
    lines = line_grid(rate_hz, n, band, design_band_hz, None, log_lines)
    if amplitude is None:
        missing = [s for s in inputs if s not in DEFAULT_LINE_AMPLITUDE]
        if missing:
            raise ValueError(f"no default excitation amplitude for input(s) {missing}; pass amplitude")
        amp = np.array([DEFAULT_LINE_AMPLITUDE[s] for s in inputs])
    else:
        amp = np.asarray(amplitude, dtype=float)
        if amp.shape != (len(inputs),) or not np.all(np.isfinite(amp)) or np.any(amp < 0):
            raise ValueError(
                f"amplitude must be one finite value >= 0 per input ({len(inputs)}), got {amplitude!r}"
            )
    freq = lines * (rate_hz / n)
    shape = amplitude_profile(freq, low_knee_hz=design_band_hz[1]) if shaped else np.ones(lines.size)
    return orthogonal_experiments(
        lines,
        amp[:, None] * shape,
        inputs,
        Timing(rate_hz, n, periods, transient_periods),
        method,
        seed,
        phase_method,
    )
