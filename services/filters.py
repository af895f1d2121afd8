"""Decentralized resonant filter bank: evaluation, linear basis and JSON codec.

Per axis ``k`` (continuous time, ``s = j w``, ``w_r = 2 pi f_hz``)::

    F_k(s) = 1 + sum_r (rho1_r s + rho2_r s^2) / (s^2 + 2 zeta_r w_r s + w_r^2)

``rho1`` multiplies ``s`` and ``rho2`` multiplies ``s^2`` (journal eq. 3). ``F_k`` is affine in the
parameters: ``F_k(jw) = 1 + phi_k(jw) @ rho_k`` with ``rho_k = [rho1_1, rho2_1, rho1_2, rho2_2, ...]``
and ``phi_k`` from :func:`resonant_basis` (journal eq. 16). Frequencies are in Hz, responses complex128.

JSON schema (``FilterBank.to_json`` / ``FilterBank.from_json``)::

    {
      "format": "stagehil.filterbank/1",
      "axes": {                               # axis name (stagehil.axes.AXES) -> resonances, in order
        "x": [{"f_hz": 12.5, "zeta": 0.01, "rho1": 3.1, "rho2": 0.02}, ...],
        "z": [...]
      }
    }

``f_hz`` (> 0) and ``zeta`` (> 0) are required; ``rho1``/``rho2`` default to 0. All values are finite
JSON numbers; unknown keys are rejected. The axis order of the object is preserved.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from stagehil import formats
from stagehil.axes import AXES

FORMAT = formats.FILTERBANK
_V = TypeVar("_V")
_RES_KEYS = ("f_hz", "zeta", "rho1", "rho2")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


@dataclass(frozen=True)
class Resonance:
    """One resonant mode: centre frequency ``f_hz`` [Hz] (> 0), damping ``zeta`` (> 0), numerator
    coefficients ``rho1`` (of ``s``) and ``rho2`` (of ``s^2``)."""

    f_hz: float
    zeta: float
    rho1: float = 0.0
    rho2: float = 0.0

    def __post_init__(self) -> None:
        for key in _RES_KEYS:
            v = getattr(self, key)
            if not _is_number(v):
                raise ValueError(f"Resonance.{key} must be a real number, got {v!r}")
            if not math.isfinite(float(v)):
                raise ValueError(f"Resonance.{key} must be finite, got {v!r}")
            object.__setattr__(self, key, float(v))
        if self.f_hz <= 0.0:
            raise ValueError(f"Resonance.f_hz must be > 0, got {self.f_hz!r}")
        if self.zeta <= 0.0:
            raise ValueError(f"Resonance.zeta must be > 0, got {self.zeta!r}")

    @property
    def w_rad_s(self) -> float:
        """Centre angular frequency ``2 pi f_hz`` [rad/s]."""
        return 2.0 * math.pi * self.f_hz


class FrozenMap(Mapping[str, _V], Generic[_V]):
    """Immutable, ordered, picklable mapping ``axis -> value`` (hashable when the values are).

    Equality with another ``FrozenMap`` is order-sensitive (the axis order is part of the bank).
    """

    __slots__ = ("_dict", "_items")

    def __init__(self, items: Iterable[tuple[str, _V]]) -> None:
        self._items = tuple(items)
        self._dict = dict(self._items)

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self._items,))

    def __getitem__(self, key: str) -> _V:
        return self._dict[key]

    def __iter__(self) -> Iterator[str]:
        return (k for k, _ in self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, FrozenMap):
            return self._items == other._items
        return Mapping.__eq__(self, other)

    def __hash__(self) -> int:
        return hash(self._items)

    def __repr__(self) -> str:
        return f"FrozenMap({dict(self._items)!r})"


def _as_freq(freq_hz: Any) -> np.ndarray:
    f = np.asarray(freq_hz, dtype=float)
    if f.ndim == 0:
        f = f.reshape(1)
    if f.ndim != 1:
        raise ValueError(f"freq_hz must be 1-D, got shape {f.shape}")
    if not np.all(np.isfinite(f)):
        raise ValueError("freq_hz contains non-finite values")
    return f


def _check_axes_seq(axes: Any, where: str) -> tuple[str, ...]:
    if isinstance(axes, str):
        raise ValueError(f"{where}: axes must be a sequence of axis names, not the string {axes!r}")
    out = tuple(axes)
    for j, a in enumerate(out):
        _check_axis_name(a, f"{where} axes[{j}]")
    return out


def _check_axis_name(axis: Any, where: str) -> str:
    if not isinstance(axis, str) or axis not in AXES:
        raise ValueError(f"{where}: unknown axis {axis!r}; expected one of {AXES}")
    return axis


def resonant_basis(freq_hz: Any, f_hz: Sequence[float], zeta: Sequence[float]) -> np.ndarray:
    """Linear basis of the resonant part: ``(n_f, 2 n_r)`` complex128.

    Columns ``[s/den_1, s^2/den_1, s/den_2, s^2/den_2, ...]`` with ``s = j 2 pi freq_hz`` and
    ``den_r = s^2 + 2 zeta_r w_r s + w_r^2``, so that ``F(jw) = 1 + basis @ rho``.
    ``freq_hz`` (n_f,) [Hz]; ``f_hz``, ``zeta`` (n_r,) centre frequencies [Hz] and dampings.
    """
    f = _as_freq(freq_hz)
    fr = np.asarray(f_hz, dtype=float).reshape(-1)
    zr = np.asarray(zeta, dtype=float).reshape(-1)
    if fr.shape != zr.shape:
        raise ValueError(f"f_hz and zeta must have the same length, got {fr.size} and {zr.size}")
    if not (np.all(np.isfinite(fr)) and np.all(fr > 0)):
        raise ValueError("resonance f_hz must be finite and > 0")
    if not (np.all(np.isfinite(zr)) and np.all(zr > 0)):
        raise ValueError("resonance zeta must be finite and > 0")
    s = (2j * np.pi * f)[:, None]
    wr = (2.0 * np.pi * fr)[None, :]
    den = s * s + 2.0 * zr[None, :] * wr * s + wr * wr
    out = np.empty((f.size, 2 * fr.size), dtype=np.complex128)
    out[:, 0::2] = s / den
    out[:, 1::2] = (s * s) / den
    return out


def _rho_vector(resonances: Sequence[Resonance]) -> np.ndarray:
    rho = np.empty(2 * len(resonances))
    rho[0::2] = [r.rho1 for r in resonances]
    rho[1::2] = [r.rho2 for r in resonances]
    return rho


def axis_response(freq_hz: Any, resonances: Sequence[Resonance]) -> np.ndarray:
    """``F_k(j 2 pi freq_hz)`` of one axis: ``(n_f,)`` complex128 (``1`` when there is no resonance)."""
    f = _as_freq(freq_hz)
    if len(resonances) == 0:
        return np.ones(f.size, dtype=np.complex128)
    phi = resonant_basis(f, [r.f_hz for r in resonances], [r.zeta for r in resonances])
    # einsum, not @: complex @ real has no BLAS path and threaded zgemv stalls on a loaded machine
    return 1.0 + np.einsum("ij,j->i", phi, _rho_vector(resonances))


def _coerce_resonance(item: Any, where: str) -> Resonance:
    if isinstance(item, Resonance):
        return item
    if isinstance(item, Mapping):
        unknown = set(item) - set(_RES_KEYS)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; allowed {list(_RES_KEYS)}")
        for key in ("f_hz", "zeta"):
            if key not in item:
                raise ValueError(f"{where}: missing required key {key!r}")
        values = {k: item[k] for k in _RES_KEYS if k in item}
    elif isinstance(item, (tuple, list)) and 2 <= len(item) <= 4:
        values = dict(zip(_RES_KEYS, item, strict=False))
    else:
        raise ValueError(
            f"{where}: expected a Resonance, a mapping or a (f_hz, zeta, rho1, rho2) tuple, got {item!r}"
        )
    for key, v in values.items():
        if not _is_number(v):
            raise ValueError(f"{where}: {key!r} must be a number, got {v!r}")
        if not math.isfinite(float(v)):
            raise ValueError(f"{where}: {key!r} must be finite, got {v!r}")
    if float(values["f_hz"]) <= 0:
        raise ValueError(f"{where}: 'f_hz' must be > 0, got {values['f_hz']!r}")
    if float(values["zeta"]) <= 0:
        raise ValueError(f"{where}: 'zeta' must be > 0, got {values['zeta']!r}")
    return Resonance(**{k: float(v) for k, v in values.items()})


@dataclass(frozen=True)
class FilterBank:
    """Resonant filters per axis. ``filters``: axis name -> tuple of :class:`Resonance` (any mapping or
    iterable of ``(axis, resonances)`` pairs is accepted and frozen; axis order is preserved)."""

    filters: Mapping[str, tuple[Resonance, ...]]

    def __post_init__(self) -> None:
        raw = self.filters
        pairs = list(raw.items()) if isinstance(raw, Mapping) else list(raw)
        items: list[tuple[str, tuple[Resonance, ...]]] = []
        seen: set[str] = set()
        for pair in pairs:
            if not (isinstance(pair, tuple) and len(pair) == 2):
                raise ValueError(f"FilterBank.filters: expected (axis, resonances) pairs, got {pair!r}")
            axis, res = pair
            _check_axis_name(axis, "FilterBank.filters")
            if axis in seen:
                raise ValueError(f"FilterBank.filters: axis {axis!r} given twice")
            seen.add(axis)
            if isinstance(res, (str, bytes, Mapping)) or not isinstance(res, Iterable):
                raise ValueError(f"FilterBank.filters[{axis!r}]: expected a sequence of resonances")
            items.append(
                (axis, tuple(_coerce_resonance(r, f"axis {axis!r} resonance {i}") for i, r in enumerate(res)))
            )
        object.__setattr__(self, "filters", FrozenMap(items))

    @property
    def axes(self) -> tuple[str, ...]:
        """The filtered axes, in order."""
        return tuple(self.filters)

    def n_resonances(self, axis: str) -> int:
        """Number of resonances on ``axis`` (0 if the axis has no filter)."""
        return len(self.filters.get(axis, ()))

    def response(self, freq_hz: Any, axes: Sequence[str]) -> np.ndarray:
        """Diagonal of ``F(j 2 pi freq_hz)``: ``(n_f, len(axes))`` complex128; unfiltered axes give 1."""
        f = _as_freq(freq_hz)
        axes = _check_axes_seq(axes, "FilterBank.response")
        out = np.ones((f.size, len(axes)), dtype=np.complex128)
        for j, axis in enumerate(axes):
            res = self.filters.get(axis, ())
            if res:
                out[:, j] = axis_response(f, res)
        return out

    def response_matrix(self, freq_hz: Any, axes: Sequence[str]) -> np.ndarray:
        """Full diagonal ``F``: ``(n_f, n, n)`` complex128 with ``n = len(axes)``."""
        d = self.response(freq_hz, axes)
        out = np.zeros((d.shape[0], d.shape[1], d.shape[1]), dtype=np.complex128)
        idx = np.arange(d.shape[1])
        out[:, idx, idx] = d
        return out

    def basis(self, freq_hz: Any, axis: str) -> np.ndarray:
        """``phi_axis(jw)``: ``(n_f, 2 n_r)`` complex128 so that ``F_axis = 1 + basis @ rho(axis)``."""
        res = self._resonances(axis)
        return resonant_basis(freq_hz, [r.f_hz for r in res], [r.zeta for r in res])

    def rho(self, axis: str) -> np.ndarray:
        """Parameters of ``axis``: ``(2 n_r,)`` ordered ``[rho1_1, rho2_1, rho1_2, rho2_2, ...]``."""
        return _rho_vector(self._resonances(axis))

    def with_rho(self, axis: str, rho: np.ndarray) -> FilterBank:
        """A copy with the parameters of ``axis`` replaced; ``rho`` ``(2 n_r,)`` ordered as :meth:`rho`."""
        res = self._resonances(axis)
        r = np.asarray(rho, dtype=float)
        if r.shape != (2 * len(res),):
            raise ValueError(f"with_rho({axis!r}): rho must have shape ({2 * len(res)},), got {r.shape}")
        if not np.all(np.isfinite(r)):
            raise ValueError(f"with_rho({axis!r}): rho contains non-finite values")
        new = tuple(
            Resonance(x.f_hz, x.zeta, float(r[2 * i]), float(r[2 * i + 1])) for i, x in enumerate(res)
        )
        return FilterBank(tuple((a, new if a == axis else v) for a, v in self.filters.items()))

    def _resonances(self, axis: str) -> tuple[Resonance, ...]:
        if axis not in self.filters:
            raise ValueError(f"axis {axis!r} has no filter in this bank (filtered axes: {self.axes})")
        return self.filters[axis]

    def to_json(self) -> dict:
        """JSON-ready dict (schema in the module docstring)."""
        return {
            "format": FORMAT,
            "axes": {
                axis: [{"f_hz": r.f_hz, "zeta": r.zeta, "rho1": r.rho1, "rho2": r.rho2} for r in res]
                for axis, res in self.filters.items()
            },
        }

    @classmethod
    def from_json(cls, data: dict) -> FilterBank:
        """Parse and validate a dict in the ``stagehil.filterbank/1`` schema (ValueError on bad input)."""
        if not isinstance(data, Mapping):
            raise ValueError(f"filter bank JSON must be an object, got {type(data).__name__}")
        if data.get("format") != FORMAT:
            raise ValueError(f"filter bank JSON: 'format' must be {FORMAT!r}, got {data.get('format')!r}")
        unknown = set(data) - {"format", "axes"}
        if unknown:
            raise ValueError(f"filter bank JSON: unknown top-level key(s) {sorted(unknown)}")
        axes = data.get("axes")
        if not isinstance(axes, Mapping):
            raise ValueError("filter bank JSON: 'axes' must be an object mapping axis name -> list")
        pairs = []
        for axis, res in axes.items():
            _check_axis_name(axis, "filter bank JSON 'axes'")
            if not isinstance(res, list):
                raise ValueError(f"filter bank JSON: axes[{axis!r}] must be a list, got {type(res).__name__}")
            items = []
            for i, item in enumerate(res):
                where = f"filter bank JSON axes[{axis!r}][{i}]"
                if not isinstance(item, Mapping):
                    raise ValueError(f"{where}: must be an object with keys {list(_RES_KEYS)}")
                items.append(_coerce_resonance(item, where))
            pairs.append((axis, tuple(items)))
        return cls(tuple(pairs))
