"""The ``stagehil.multisine/1`` wire format: one periodic multisine experiment (:class:`MultisineSpec`).

Neutral ground between the measurement package, which designs experiments
(``stagehil.measure.excitation``), and the stage, which runs them. Signal model: input ``i`` is
``x_i[n] = sum_l a[i, l] cos(2 pi k_l n / N + phi[i, l])`` with integer DFT bins ``0 < k_l < N/2``,
``N = period_samples``, ``a`` line amplitudes (signal units), ``phi`` phases (rad).

JSON (``stagehil.multisine/1``)::

    {"format": "stagehil.multisine/1", "rate_hz": 5000.0, "period_samples": 10000, "periods": 3,
     "transient_periods": 1, "inputs": ["x", ...], "lines": [1, 2, ...],
     "amplitudes": [[...n_l...], ...n_u...], "phases": [[...n_l...], ...n_u...]}

``lines`` are DFT bin indices (ints), ``amplitudes`` line amplitudes in signal units (m or rad
for the stage's error-unit excitation), ``phases`` radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from stagehil.formats import MULTISINE

_JSON_KEYS = (
    "format",
    "rate_hz",
    "period_samples",
    "periods",
    "transient_periods",
    "inputs",
    "lines",
    "amplitudes",
    "phases",
)


MAX_INT = 2**63 - 1  # integers of a spec (counts, bins) fit int64


def _int(v: Any, name: str, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer):
        raise ValueError(f"multisine spec: {name!r} must be an integer, got {v!r}")
    if int(v) < minimum:
        raise ValueError(f"multisine spec: {name!r} must be >= {minimum}, got {int(v)}")
    if int(v) > MAX_INT:
        bits = int(v).bit_length()
        raise ValueError(f"multisine spec: {name!r} must be at most 2**63 - 1, got a {bits}-bit integer")
    return int(v)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a



def crest_factor(x: np.ndarray) -> np.ndarray:
    """Peak / RMS per column of ``x`` (n,) or (n, n_ch) -> scalar array or (n_ch,); NaN where RMS = 0."""
    x = np.asarray(x, dtype=float)
    peak = np.max(np.abs(x), axis=0)
    rms = np.sqrt(np.mean(x**2, axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(rms > 0, peak / np.where(rms > 0, rms, 1.0), np.nan)


@dataclass(frozen=True)
class Timing:
    """The time base of a periodic experiment: ``periods`` measured periods after
    ``transient_periods`` discarded ones, each of ``period_samples`` samples at ``rate_hz`` (Hz)."""

    rate_hz: float
    period_samples: int
    periods: int = 1
    transient_periods: int = 0

    def __post_init__(self) -> None:
        rate = self.rate_hz
        if isinstance(rate, bool) or not isinstance(rate, int | float | np.number) or not (
            math.isfinite(rate) and rate > 0
        ):
            raise ValueError(f"multisine spec: 'rate_hz' must be a positive finite number, got {rate!r}")
        object.__setattr__(self, "rate_hz", float(rate))
        object.__setattr__(self, "period_samples", _int(self.period_samples, "period_samples", 2))
        object.__setattr__(self, "periods", _int(self.periods, "periods", 1))
        object.__setattr__(self, "transient_periods", _int(self.transient_periods, "transient_periods", 0))

    @property
    def f0_hz(self) -> float:
        """Frequency resolution ``rate_hz / period_samples`` (Hz)."""
        return self.rate_hz / self.period_samples

    @property
    def n_samples(self) -> int:
        """Samples of the whole experiment: ``(transient_periods + periods) * period_samples``."""
        return (self.transient_periods + self.periods) * self.period_samples

    @property
    def duration_s(self) -> float:
        """Stage time of the whole experiment (s)."""
        return self.n_samples / self.rate_hz


@dataclass(frozen=True, eq=False)
class MultisineSpec:
    """One excitation experiment for all inputs (see the module docstring for the signal model).

    ``lines`` (n_l,) int DFT bins, ``amplitudes`` / ``phases`` (n_u, n_l) line amplitudes (signal
    units) and phases (rad), ``inputs`` the n_u input (axis) names = the columns of :meth:`signal`.
    """

    timing: Timing
    lines: np.ndarray
    amplitudes: np.ndarray
    phases: np.ndarray
    inputs: tuple[str, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.timing, Timing):
            raise ValueError(f"multisine spec: 'timing' must be a Timing, got {type(self.timing).__name__}")
        n = self.timing.period_samples
        raw = np.asarray(self.lines)
        if raw.ndim != 1 or raw.size == 0:
            raise ValueError(f"multisine spec: 'lines' must be a non-empty 1-D array, got shape {raw.shape}")
        if raw.dtype.kind == "f":
            bad = np.flatnonzero(~np.isfinite(raw) | (raw != np.round(raw)))
            if bad.size:
                raise ValueError(
                    f"multisine spec: 'lines' must be integer DFT bins, index {bad[0]} is {raw[bad[0]]!r}"
                )
        elif raw.dtype.kind not in "iu":
            raise ValueError(f"multisine spec: 'lines' must be integer DFT bins, got dtype {raw.dtype}")
        lines = raw.astype(np.int64)
        if np.any(np.diff(lines) <= 0):
            i = int(np.flatnonzero(np.diff(lines) <= 0)[0]) + 1
            raise ValueError(
                f"multisine spec: 'lines' must be strictly increasing; index {i} (bin {lines[i]}) "
                f"is not above bin {lines[i - 1]}"
            )
        if lines[0] < 1 or 2 * lines[-1] >= n:
            i = 0 if lines[0] < 1 else lines.size - 1
            raise ValueError(
                f"multisine spec: line index {i} is bin {lines[i]}; bins must satisfy 0 < k < "
                f"period_samples / 2 = {n / 2:g} (no DC, no Nyquist line)"
            )
        inputs = tuple(self.inputs)
        if not inputs or any(not isinstance(s, str) or not s for s in inputs):
            raise ValueError(f"multisine spec: 'inputs' must be non-empty strings, got {inputs!r}")
        if len(set(inputs)) != len(inputs):
            dup = next(s for s in inputs if inputs.count(s) > 1)
            raise ValueError(f"multisine spec: duplicate input {dup!r} in {inputs}")
        shape = (len(inputs), lines.size)
        arrays = {}
        for name in ("amplitudes", "phases"):
            a = np.asarray(getattr(self, name))
            if a.shape != shape:
                raise ValueError(
                    f"multisine spec: {name!r} must have shape (n_u, n_l) = {shape}, got {a.shape}"
                )
            if a.dtype.kind not in "iuf":
                raise ValueError(f"multisine spec: {name!r} must be real numbers, got dtype {a.dtype}")
            a = a.astype(float)
            bad = np.argwhere(~np.isfinite(a))
            if bad.size:
                i, j = bad[0]
                raise ValueError(
                    f"multisine spec: {name!r}[{i}, {j}] ({inputs[i]}, bin {lines[j]}) is {a[i, j]}"
                )
            arrays[name] = a
        if np.any(arrays["amplitudes"] < 0):
            i, j = np.argwhere(arrays["amplitudes"] < 0)[0]
            raise ValueError(
                f"multisine spec: 'amplitudes'[{i}, {j}] ({inputs[i]}, bin {lines[j]}) is negative "
                f"({arrays['amplitudes'][i, j]}); put the sign in the phase"
            )
        object.__setattr__(self, "lines", _readonly(lines))
        object.__setattr__(self, "amplitudes", _readonly(arrays["amplitudes"]))
        object.__setattr__(self, "phases", _readonly(arrays["phases"]))
        object.__setattr__(self, "inputs", inputs)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MultisineSpec):
            return NotImplemented
        return (
            self.timing == other.timing
            and self.inputs == other.inputs
            and np.array_equal(self.lines, other.lines)
            and np.array_equal(self.amplitudes, other.amplitudes)
            and np.array_equal(self.phases, other.phases)
        )

    __hash__ = None  # type: ignore[assignment]

    # --- derived quantities -------------------------------------------------------------------

    @property
    def rate_hz(self) -> float:
        return self.timing.rate_hz

    @property
    def period_samples(self) -> int:
        return self.timing.period_samples

    @property
    def periods(self) -> int:
        return self.timing.periods

    @property
    def transient_periods(self) -> int:
        return self.timing.transient_periods

    @property
    def f0_hz(self) -> float:
        """Frequency resolution ``rate_hz / period_samples`` (Hz)."""
        return self.timing.f0_hz

    @property
    def freq_hz(self) -> np.ndarray:
        """Line frequencies (n_l,) in Hz."""
        return self.lines * self.f0_hz

    @property
    def n_inputs(self) -> int:
        return len(self.inputs)

    @property
    def n_lines(self) -> int:
        return int(self.lines.size)

    @property
    def n_samples(self) -> int:
        """Samples of the whole experiment: ``(transient_periods + periods) * period_samples``."""
        return self.timing.n_samples

    @property
    def duration_s(self) -> float:
        """Stage time of the whole experiment (s)."""
        return self.timing.duration_s

    @property
    def phasors(self) -> np.ndarray:
        """Line phasors ``a e^{j phi}`` (n_u, n_l) complex."""
        return self.amplitudes * np.exp(1j * self.phases)

    def rms(self) -> np.ndarray:
        """RMS of each input (n_u,), exact: ``sqrt(0.5 sum_l a^2)``."""
        return np.sqrt(0.5 * np.sum(self.amplitudes**2, axis=1))

    def period_signal(self) -> np.ndarray:
        """One period (period_samples, n_u), by an inverse real FFT (exact on the DFT lines)."""
        n = self.period_samples
        Z = np.zeros((n // 2 + 1, self.n_inputs), dtype=np.complex128)
        Z[self.lines, :] = 0.5 * n * self.phasors.T
        return np.fft.irfft(Z, n=n, axis=0)

    def signal(self) -> np.ndarray:
        """The whole experiment (n_samples, n_u): ``transient_periods + periods`` repeated periods."""
        return np.tile(self.period_signal(), (self.transient_periods + self.periods, 1))

    def crest_factor(self) -> np.ndarray:
        """Crest factor (peak / RMS) of each input (n_u,), from one period (NaN for an unexcited input)."""
        return crest_factor(self.period_signal())

    # --- JSON -----------------------------------------------------------------------------------

    def to_json(self) -> dict:
        """JSON-ready dict in the ``stagehil.multisine/1`` schema (see the module docstring)."""
        return {
            "format": MULTISINE,
            "rate_hz": self.timing.rate_hz,
            "period_samples": self.timing.period_samples,
            "periods": self.timing.periods,
            "transient_periods": self.timing.transient_periods,
            "inputs": list(self.inputs),
            "lines": [int(k) for k in self.lines],
            "amplitudes": self.amplitudes.tolist(),
            "phases": self.phases.tolist(),
        }

    @classmethod
    def from_json(cls, d: Any) -> MultisineSpec:
        """Parse and validate a ``stagehil.multisine/1`` dict; ValueError names the offending key."""
        if not isinstance(d, dict):
            raise ValueError(f"multisine spec must be a JSON object, got {type(d).__name__}")
        if d.get("format") != MULTISINE:
            raise ValueError(
                f"multisine spec: 'format' is {d.get('format')!r}, expected {MULTISINE!r}"
            )
        missing = [k for k in _JSON_KEYS if k not in d]
        if missing:
            raise ValueError(f"multisine spec: missing key(s) {missing}")
        unknown = sorted(set(d) - set(_JSON_KEYS))
        if unknown:
            raise ValueError(f"multisine spec: unknown key(s) {unknown}; expected {list(_JSON_KEYS)}")
        if not isinstance(d["inputs"], list) or not all(isinstance(s, str) for s in d["inputs"]):
            raise ValueError(f"multisine spec: 'inputs' must be a list of strings, got {d['inputs']!r}")
        lines = d["lines"]
        if not isinstance(lines, list) or not all(type(k) is int for k in lines):
            raise ValueError("multisine spec: 'lines' must be a list of integers (DFT bins)")
        big = next((i for i, k in enumerate(lines) if abs(k) > MAX_INT), None)
        if big is not None:
            raise ValueError(
                f"multisine spec: 'lines' index {big} is a {lines[big].bit_length()}-bit integer; bins must "
                "satisfy 0 < k < period_samples / 2"
            )
        arrays = {}
        for key in ("amplitudes", "phases"):
            v = d[key]
            ok = isinstance(v, list) and all(
                isinstance(row, list)
                and all(isinstance(x, int | float) and not isinstance(x, bool) for x in row)
                for row in v
            )
            if not ok:
                raise ValueError(f"multisine spec: {key!r} must be a list (per input) of lists of numbers")
            rows = {len(row) for row in v}
            if len(rows) > 1:
                raise ValueError(f"multisine spec: {key!r} rows have different lengths {sorted(rows)}")
            arrays[key] = np.array(v, dtype=float).reshape(len(v), -1)
        return cls(
            timing=Timing(d["rate_hz"], d["period_samples"], d["periods"], d["transient_periods"]),
            lines=np.array(lines, dtype=np.int64),
            amplitudes=arrays["amplitudes"],
            phases=arrays["phases"],
            inputs=tuple(d["inputs"]),
        )


