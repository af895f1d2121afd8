"""Discrete-time implementation of a :class:`~stagehil.filters.FilterBank`.

Form: per axis, a **parallel** bank of biquads, ``y = x + sum_r H_r(z) x`` with::

    H_r(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2)

each obtained from ``(rho2 s^2 + rho1 s) / (s^2 + 2 zeta w_r s + w_r^2)`` by the Tustin transform
pre-warped at its own ``w_r``: ``s = c (1 - z^-1) / (1 + z^-1)``, ``c = w_r / tan(w_r T / 2)``
(= ``scipy.signal.bilinear`` with ``fs' = w_r / (2 tan(w_r / (2 fs)))``), so ``H_r`` matches the
continuous section exactly at ``w_r``. Sections are realised in direct form II transposed (DF2T),
the structure of ``scipy.signal.lfilter``.

JSON schema (``DiscreteFilterBank.to_json`` / ``from_json``)::

    {
      "format": "stagehil.discrete_filterbank/1",
      "sample_rate_hz": 10000.0,
      "form": "parallel",           # informative: y = x + sum_r biquad_r(x); DF2T; Tustin pre-warped
      "axes": {"x": [[b0, b1, b2, 1.0, a1, a2], ...], ...}   # sos rows, one per resonance, in order
    }

Rows must be finite with ``a0 == 1`` and stable poles.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from stagehil import formats
from stagehil.filters import FilterBank, FrozenMap, _as_freq, _check_axes_seq, _check_axis_name

FORMAT = formats.DISCRETE_FILTERBANK
_C_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _check_sos(rows: Any, where: str) -> np.ndarray:
    sos = np.array(rows, dtype=float)  # copy
    if sos.size == 0:
        sos = sos.reshape(0, 6)
    if sos.ndim != 2 or sos.shape[1] != 6:
        raise ValueError(f"{where}: sections must have shape (n_r, 6), got {sos.shape}")
    if not np.all(np.isfinite(sos)):
        raise ValueError(f"{where}: sections contain non-finite values")
    for i, row in enumerate(sos):
        if row[3] != 1.0:
            raise ValueError(f"{where} section {i}: a0 (column 3) must be 1, got {row[3]!r}")
        a1, a2 = row[4], row[5]
        # Jury conditions for z^2 + a1 z + a2: both roots strictly inside the unit circle.
        if not (abs(a2) < 1.0 and abs(a1) < 1.0 + a2):
            raise ValueError(f"{where} section {i}: unstable denominator (a1={a1!r}, a2={a2!r})")
    sos.setflags(write=False)
    return sos


@dataclass(frozen=True, eq=False)
class DiscreteFilterBank:
    """Biquad sections per axis at ``sample_rate_hz`` [Hz]; ``sections[axis]`` is ``(n_r, 6)`` with rows
    ``[b0, b1, b2, 1, a1, a2]`` (parallel form, see module docstring). Arrays are stored read-only."""

    sample_rate_hz: float
    sections: Mapping[str, np.ndarray]

    def __post_init__(self) -> None:
        fs = self.sample_rate_hz
        if (
            isinstance(fs, bool)
            or not isinstance(fs, (int, float, np.integer, np.floating))
            or not math.isfinite(fs)
            or fs <= 0
        ):
            raise ValueError(f"sample_rate_hz must be a finite number > 0, got {fs!r}")
        object.__setattr__(self, "sample_rate_hz", float(fs))
        if not isinstance(self.sections, Mapping):
            raise ValueError("sections must be a mapping axis -> (n_r, 6) array")
        checked = {}
        for axis, rows in self.sections.items():
            _check_axis_name(axis, "DiscreteFilterBank.sections")
            checked[axis] = _check_sos(rows, f"axis {axis!r}")
        object.__setattr__(self, "sections", FrozenMap(checked.items()))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DiscreteFilterBank):
            return NotImplemented
        return (
            self.sample_rate_hz == other.sample_rate_hz
            and list(self.sections) == list(other.sections)
            and all(np.array_equal(self.sections[a], other.sections[a]) for a in self.sections)
        )

    __hash__ = None  # type: ignore[assignment]

    def __reduce__(self) -> tuple:
        return (type(self), (self.sample_rate_hz, dict(self.sections)))  # re-validated, arrays read-only

    @property
    def axes(self) -> tuple[str, ...]:
        """The filtered axes, in order."""
        return tuple(self.sections)

    def response(self, freq_hz: Any, axes: Sequence[str]) -> np.ndarray:
        """Discrete response at ``z = exp(j 2 pi freq_hz / fs)``: ``(n_f, len(axes))`` complex128."""
        f = _as_freq(freq_hz)
        zinv = np.exp(-2j * np.pi * f / self.sample_rate_hz)[:, None]
        axes = _check_axes_seq(axes, "DiscreteFilterBank.response")
        out = np.ones((f.size, len(axes)), dtype=np.complex128)
        for j, axis in enumerate(axes):
            sos = self.sections.get(axis)
            if sos is None or len(sos) == 0:
                continue
            num = sos[:, 0] + zinv * (sos[:, 1] + zinv * sos[:, 2])
            den = 1.0 + zinv * (sos[:, 4] + zinv * sos[:, 5])
            out[:, j] += (num / den).sum(axis=1)
        return out

    def to_json(self) -> dict:
        """JSON-ready dict (schema in the module docstring)."""
        return {
            "format": FORMAT,
            "sample_rate_hz": self.sample_rate_hz,
            "form": "parallel",
            "axes": {axis: [[float(v) for v in row] for row in sos] for axis, sos in self.sections.items()},
        }

    @classmethod
    def from_json(cls, data: dict) -> DiscreteFilterBank:
        """Parse and validate a ``stagehil.discrete_filterbank/1`` dict (ValueError on bad input)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"discrete filter bank JSON must be an object, got {type(data).__name__}")
        if data.get("format") != FORMAT:
            raise ValueError(
                f"discrete filter bank JSON: 'format' must be {FORMAT!r}, got {data.get('format')!r}"
            )
        unknown = set(data) - {"format", "sample_rate_hz", "form", "axes"}
        if unknown:
            raise ValueError(f"discrete filter bank JSON: unknown top-level key(s) {sorted(unknown)}")
        if data.get("form", "parallel") != "parallel":
            raise ValueError(
                f"discrete filter bank JSON: 'form' must be 'parallel', got {data.get('form')!r}"
            )
        fs = data.get("sample_rate_hz")
        if isinstance(fs, bool) or not isinstance(fs, (int, float)):
            raise ValueError(f"discrete filter bank JSON: 'sample_rate_hz' must be a number, got {fs!r}")
        axes = data.get("axes")
        if not isinstance(axes, Mapping):
            raise ValueError(
                "discrete filter bank JSON: 'axes' must be an object mapping axis -> list of rows"
            )
        sections = {}
        for axis, rows in axes.items():
            _check_axis_name(axis, "discrete filter bank JSON 'axes'")
            if not isinstance(rows, list):
                raise ValueError(f"discrete filter bank JSON: axes[{axis!r}] must be a list of 6-number rows")
            for i, row in enumerate(rows):
                if (
                    not isinstance(row, list)
                    or len(row) != 6
                    or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in row)
                ):
                    raise ValueError(
                        f"discrete filter bank JSON: axes[{axis!r}][{i}] must be a list "
                        "of 6 numbers [b0, b1, b2, 1, a1, a2]"
                    )
            sections[axis] = np.array(rows, dtype=float).reshape(len(rows), 6)
        return cls(float(fs), sections)

    def c_header(self, name: str = "stagehil_filters") -> str:
        """A self-contained C99 header: coefficients as ``static const double`` arrays and an inline DF2T
        step function. ``name`` (a C identifier) prefixes every symbol."""
        if not isinstance(name, str) or not _C_IDENT.match(name):
            raise ValueError(f"c_header: name must be a C identifier, got {name!r}")
        up = name.upper()
        axes = self.axes
        rows: list[tuple[str, int, np.ndarray]] = [
            (a, i, row) for a in axes for i, row in enumerate(self.sections[a])
        ]
        offsets = [0]
        for a in axes:
            offsets.append(offsets[-1] + len(self.sections[a]))
        n_sec = len(rows)
        fs = self.sample_rate_hz

        def g(v: float) -> str:  # a C double literal that round-trips exactly
            t = f"{float(v):.17g}"
            return t if any(c in t for c in ".eEn") else t + ".0"

        L: list[str] = []
        L.append(f"/* {name}.h -- resonant filter bank generated by stagehil ({FORMAT}). Do not edit. */")
        L.append("/*")
        L.append(f" * Sample rate: {g(fs)} Hz (T = {g(1.0 / fs)} s); coefficients valid at this rate only.")
        L.append(" * Form: per axis, PARALLEL biquads added to the input:")
        L.append(" *     y[n] = x[n] + sum_r H_r(z) x[n],")
        L.append(" *     H_r(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2),")
        L.append(" * each from the continuous (rho2 s^2 + rho1 s)/(s^2 + 2 zeta w_r s + w_r^2) by Tustin")
        L.append(" * pre-warped at its own w_r. Realisation: direct form II transposed (2 states/section).")
        L.append(" * Use double precision: direct-form coefficients of low f_r/fs modes need it.")
        L.append(f" * Row layout of {name}_sos: {{b0, b1, b2, a1, a2}} (a0 = 1 omitted).")
        L.append(" * Axis order (index: name, sections):")
        for k, a in enumerate(axes):
            n_k = len(self.sections[a])
            span = f"rows {offsets[k]}..{offsets[k + 1] - 1}" if n_k else "pass-through"
            L.append(f" *   {k}: {a} ({n_k} section(s), {span})")
        L.append(f" * Usage: zero-initialise {name}_state st[{up}_N_SECTIONS] once, then per sample")
        L.append(f" *   y = {name}_axis_step({up}_AXIS_<NAME>, st, x);")
        L.append(" */")
        L.append(f"#ifndef {up}_H")
        L.append(f"#define {up}_H")
        L.append("")
        L.append(f"#define {up}_SAMPLE_RATE_HZ {g(fs)}")
        L.append(f"#define {up}_N_AXES {len(axes)}")
        L.append(f"#define {up}_N_SECTIONS {n_sec}")
        for k, a in enumerate(axes):
            L.append(f"#define {up}_AXIS_{a.upper()} {k}")
        L.append("")
        L.append("typedef struct { double z1, z2; } " + f"{name}_state;")
        L.append("")
        names = ", ".join(f'"{a}"' for a in axes) if axes else '""'
        L.append(f"static const char *const {name}_axis_name[{max(1, len(axes))}] = {{{names}}};")
        L.append(f"/* sections of axis k are rows {name}_axis_offset[k] .. {name}_axis_offset[k+1]-1 */")
        offs = ", ".join(map(str, offsets))
        L.append(f"static const int {name}_axis_offset[{len(axes) + 1}] = {{{offs}}};")
        L.append(f"static const double {name}_sos[{max(1, n_sec)}][5] = {{")
        if n_sec == 0:
            L.append("    {0.0, 0.0, 0.0, 0.0, 0.0} /* placeholder: no sections */")
        for j, (a, i, row) in enumerate(rows):
            sep = "," if j < n_sec - 1 else ""
            vals = ", ".join(g(row[c]) for c in (0, 1, 2, 4, 5))
            L.append(f"    {{{vals}}}{sep} /* {a}, resonance {i} */")
        L.append("};")
        L.append("")
        L.append("/* One DF2T biquad step: c = {b0, b1, b2, a1, a2}. */")
        L.append(f"static inline double {name}_biquad_step(const double c[5], {name}_state *s, double x)")
        L.append("{")
        L.append("    const double y = c[0] * x + s->z1;")
        L.append("    s->z1 = c[1] * x - c[3] * y + s->z2;")
        L.append("    s->z2 = c[2] * x - c[4] * y;")
        L.append("    return y;")
        L.append("}")
        L.append("")
        L.append(f"/* One sample of axis `axis` (0..{up}_N_AXES-1): y = x + sum of its sections. */")
        L.append(f"static inline double {name}_axis_step(int axis, {name}_state state[], double x)")
        L.append("{")
        L.append("    double y = x;")
        L.append(f"    for (int k = {name}_axis_offset[axis]; k < {name}_axis_offset[axis + 1]; ++k)")
        L.append(f"        y += {name}_biquad_step({name}_sos[k], &state[k], x);")
        L.append("    return y;")
        L.append("}")
        L.append("")
        L.append(f"#endif /* {up}_H */")
        return "\n".join(L) + "\n"


def tustin_prewarped_section(
    rho1: float, rho2: float, f_hz: float, zeta: float, sample_rate_hz: float
) -> np.ndarray:
    """SOS row ``[b0, b1, b2, 1, a1, a2]`` of ``(rho2 s^2 + rho1 s)/(s^2 + 2 zeta w s + w^2)``, Tustin
    pre-warped at ``w = 2 pi f_hz``; requires ``0 < f_hz < sample_rate_hz / 2``."""
    w = 2.0 * math.pi * f_hz
    c = w / math.tan(w / (2.0 * sample_rate_hz))
    c2 = c * c
    a0 = c2 + 2.0 * zeta * w * c + w * w
    b = np.array([rho2 * c2 + rho1 * c, -2.0 * rho2 * c2, rho2 * c2 - rho1 * c]) / a0
    a = np.array([2.0 * (w * w - c2), c2 - 2.0 * zeta * w * c + w * w]) / a0
    return np.array([b[0], b[1], b[2], 1.0, a[0], a[1]])


def discretize(bank: FilterBank, sample_rate_hz: float) -> DiscreteFilterBank:
    """Tustin (pre-warped per resonance) discretization of ``bank`` at ``sample_rate_hz`` [Hz].

    Raises ValueError naming the axis and resonance if a centre frequency is at or above Nyquist.
    """
    ok = (
        isinstance(sample_rate_hz, (int, float, np.integer, np.floating))
        and not isinstance(sample_rate_hz, bool)
        and math.isfinite(sample_rate_hz)
        and sample_rate_hz > 0
    )
    if not ok:
        raise ValueError(f"sample_rate_hz must be a finite number > 0, got {sample_rate_hz!r}")
    fs = float(sample_rate_hz)
    sections = {}
    for axis, res in bank.filters.items():
        rows = []
        for i, r in enumerate(res):
            if r.f_hz >= fs / 2.0:
                raise ValueError(
                    f"axis {axis!r} resonance {i}: f_hz={r.f_hz} Hz is at or above the Nyquist "
                    f"frequency {fs / 2.0} Hz of sample_rate_hz={fs}"
                )
            rows.append(tustin_prewarped_section(r.rho1, r.rho2, r.f_hz, r.zeta, fs))
        sections[axis] = np.array(rows, dtype=float).reshape(len(rows), 6)
    return DiscreteFilterBank(fs, sections)


def max_relative_deviation(
    bank: FilterBank, dbank: DiscreteFilterBank, band_hz: tuple[float, float], n: int = 2000
) -> dict[str, float]:
    """Per axis ``max |Fd - Fc| / |Fc|`` over ``n`` linearly spaced frequencies of ``band_hz`` [Hz]
    (plus the resonance frequencies inside the band). Axes of either bank are reported, in order."""
    try:
        lo, hi = (float(v) for v in band_hz)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"band_hz must be a pair (f_lo, f_hi) in Hz, got {band_hz!r}") from exc
    nyq = dbank.sample_rate_hz / 2.0
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi <= nyq):
        raise ValueError(f"band_hz must satisfy 0 <= f_lo < f_hi <= Nyquist ({nyq} Hz), got {band_hz!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    axes = list(bank.axes) + [a for a in dbank.axes if a not in bank.filters]
    fr = [r.f_hz for a in bank.axes for r in bank.filters[a] if lo <= r.f_hz <= hi]
    f = np.unique(np.concatenate([np.linspace(lo, hi, int(n)), np.asarray(fr, dtype=float)]))
    fc = bank.response(f, axes)
    fd = dbank.response(f, axes)
    dev = np.abs(fd - fc) / np.abs(fc)
    return {a: float(np.max(dev[:, j])) for j, a in enumerate(axes)}


class FilterRunner:
    """Sample-by-sample (or batch) runner of a :class:`DiscreteFilterBank` over a multichannel signal.

    ``axes`` names every channel of the signal (e.g. the 6 stage axes); channels without sections pass
    through unchanged. The DF2T state ``(z1, z2)`` of every section is kept between calls and shared by
    :meth:`process` (``scipy.signal.lfilter`` per section) and :meth:`step` (one precomputed
    ``(2 n_sec + n_axes)``-square matrix-vector product), so the two may be interleaved; they agree to
    rounding (~1e-15 relative).
    """

    def __init__(self, dbank: DiscreteFilterBank, axes: Sequence[str]) -> None:
        axes = _check_axes_seq(axes, "FilterRunner")
        if len(set(axes)) != len(axes):
            raise ValueError(f"FilterRunner: duplicate axis names in {axes}")
        missing = [a for a in dbank.axes if len(dbank.sections[a]) and a not in axes]
        if missing:
            raise ValueError(
                f"FilterRunner: filtered axes {missing} are not among the signal channels {axes}"
            )
        self.dbank = dbank
        self.axes = axes
        ch, rows = [], []
        for a in dbank.axes:
            for row in dbank.sections[a]:
                ch.append(axes.index(a))
                rows.append(row)
        self._ch = np.array(ch, dtype=np.intp)
        self._sos = np.array(rows, dtype=float).reshape(len(rows), 6)
        ns, na = len(rows), len(axes)
        self._ns, self._na = ns, na
        self._nx = 2 * ns
        # Step as one linear map: [z1'; z2'; y] = M @ [z1; z2; x] (DF2T of every section, summed per channel).
        b0, b1, b2, a1, a2 = (self._sos[:, k] for k in (0, 1, 2, 4, 5))
        m = np.zeros((2 * ns + na, 2 * ns + na))
        i1, i2, ix = np.arange(ns), ns + np.arange(ns), 2 * ns + self._ch
        m[i1, i1] = -a1  # z1' = b1 x - a1 (b0 x + z1) + z2
        m[i1, i2] = 1.0
        m[i1, ix] = b1 - a1 * b0
        m[i2, i1] = -a2  # z2' = b2 x - a2 (b0 x + z1)
        m[i2, ix] = b2 - a2 * b0
        out_rows = 2 * ns + self._ch  # y = x + sum_sections (b0 x + z1)
        m[2 * ns + np.arange(na), 2 * ns + np.arange(na)] = 1.0
        np.add.at(m, (out_rows, i1), 1.0)
        np.add.at(m, (out_rows, ix), b0)
        self._m = m
        self._v = np.zeros(2 * ns + na)  # [z1 (ns); z2 (ns); x (na)]

    def reset(self) -> None:
        """Zero every section state."""
        self._v[:] = 0.0

    def step(self, x: np.ndarray) -> np.ndarray:
        """One sample ``x`` ``(n_axes,)`` -> filtered ``(n_axes,)`` (new array); advances the state."""
        v = self._v
        if len(x) != self._na:
            raise ValueError(f"step: expected {self._na} channels {self.axes}, got {len(x)}")
        v[self._nx :] = x
        r = self._m @ v
        v[: self._nx] = r[: self._nx]
        return r[self._nx :]

    def process(self, x: np.ndarray) -> np.ndarray:
        """A batch ``x`` ``(n_samples, n_axes)`` -> filtered, same shape; continues the state."""
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self._na:
            raise ValueError(
                f"process: x must have shape (n_samples, {self._na}) for channels {self.axes}, got {x.shape}"
            )
        y = x.copy()
        if x.shape[0] == 0:
            return y
        import scipy.signal  # imported here: ~0.3 s, and `stagehil design` reaches this module

        ns = self._ns
        for k in range(ns):
            row = self._sos[k]
            zi = np.array([self._v[k], self._v[ns + k]])
            yk, zf = scipy.signal.lfilter(row[:3], row[3:], x[:, self._ch[k]], zi=zi)
            y[:, self._ch[k]] += yk
            self._v[k], self._v[ns + k] = zf
        return y
