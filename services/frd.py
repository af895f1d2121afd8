"""Frequency response data (FRD) of the open loop ``G(jw)``: an immutable, validated container.

File formats (all hold the same four fields):

- ``.npz``: ``freq_hz (n_f,)`` float, ``response (n_f, n_y, n_u)`` complex, ``outputs (n_y,)`` and
  ``inputs (n_u,)`` string arrays.
- ``.mat`` (MATLAB, scipy.io): variables ``freq_hz``, ``response`` (complex, n_f x n_y x n_u),
  ``outputs`` and ``inputs`` (cell arrays of char).
- ``.csv``: header ``freq_hz, <y>/<u>:re, <y>/<u>:im, ...`` with the channels row-major
  (outputs outer, inputs inner), one row per frequency.

Interpolation onto another grid (``FRD.at``): exact grid matches are returned as stored; between
grid points each element is interpolated linearly in frequency on log-magnitude and unwrapped
phase (the usual Bode-plot interpolation), falling back to linear real/imaginary interpolation
where a neighbour is exactly zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stagehil.datafile import (
    DataError,
    FileLayout,
    check_complex_array,
    check_frequency_grid,
    check_names,
    load_container,
    save_container,
)

LAYOUT = FileLayout("response", "outputs", "inputs", csv_sep="/", dims="(n_f, n_y, n_u)")
_MATCH_RTOL = 1e-9
LOW_T_TOL = 0.05  # FRD.low_line_t_deviation below which G is extrapolated below the lowest line


@dataclass(frozen=True)
class FRD:
    """Open-loop FRD: ``response[k, i, j] = G_ij(j 2 pi freq_hz[k])`` (output i, input j).

    The loop is broken at the error, so ``G`` must be square with ``inputs == outputs``.
    """

    freq_hz: np.ndarray
    response: np.ndarray
    outputs: tuple[str, ...]
    inputs: tuple[str, ...]
    source: str = field(default="<memory>", compare=False)

    def __post_init__(self) -> None:
        src = self.source
        freq = check_frequency_grid(self.freq_hz, src)
        outputs = check_names(self.outputs, src, "outputs")
        inputs = check_names(self.inputs, src, "inputs")
        resp = np.asarray(self.response)
        if resp.ndim == 3 and resp.shape[1] != resp.shape[2]:
            raise DataError(
                f"{src}: 'response' is not square: {resp.shape[1]} outputs x {resp.shape[2]} "
                f"inputs (the open loop G must be square)"
            )
        resp = check_complex_array(
            resp, src, "response", (freq.size, len(outputs), len(inputs)), "(n_f, n_y, n_u)"
        )
        if inputs != outputs:
            raise DataError(
                f"{src}: 'inputs' {inputs} must equal 'outputs' {outputs} "
                f"(loop broken at the error, same axis order)"
            )
        object.__setattr__(self, "freq_hz", freq)
        object.__setattr__(self, "response", resp)
        object.__setattr__(self, "outputs", outputs)
        object.__setattr__(self, "inputs", inputs)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FRD):
            return NotImplemented
        return (
            self.outputs == other.outputs
            and self.inputs == other.inputs
            and np.array_equal(self.freq_hz, other.freq_hz)
            and np.array_equal(self.response, other.response)
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def n_f(self) -> int:
        return self.freq_hz.size

    @property
    def axes(self) -> tuple[str, ...]:
        """The loop's axis names (== outputs == inputs)."""
        return self.outputs

    def select(self, axes: Sequence[str]) -> FRD:
        """The sub-FRD of the given axes (in that order)."""
        idx = [self._index(a) for a in axes]
        return FRD(self.freq_hz, self.response[:, idx][:, :, idx], tuple(axes), tuple(axes), self.source)

    def _index(self, axis: str) -> int:
        try:
            return self.outputs.index(axis)
        except ValueError:
            raise DataError(f"{self.source}: no axis {axis!r} in this FRD (axes {self.outputs})") from None

    def at(self, freq_hz: np.ndarray) -> np.ndarray:
        """``G`` on another grid (n_q, n_y, n_u); see the module docstring for the method.

        Raises DataError if any requested frequency lies outside the FRD band.
        """
        return interpolate_response(
            self.freq_hz, self.response, np.asarray(freq_hz, dtype=float), self.source
        )

    # --- below the lowest line ------------------------------------------------------------------

    def low_line_t_deviation(self) -> float:
        """``||T - I||_2`` at the lowest line (``T = (I + G)^-1 G``): below ``LOW_T_TOL`` the loop
        shows integral action there and :meth:`extrapolate_below` may continue it towards DC."""
        g0 = self.response[0]
        eye = np.eye(g0.shape[0])
        return float(np.linalg.norm(np.linalg.solve(eye + g0, g0) - eye, 2))

    def extrapolate_below(self, freq_hz: np.ndarray) -> np.ndarray:
        """``G`` below the lowest line as ``G(f_min) (f_min / f)^2`` (a loop gain rising at least that
        fast towards DC, so ``T`` no further from ``I`` than at ``f_min``): (n_q, n_y, n_u) for
        ``freq_hz`` (n_q,) Hz, each > 0."""
        f = np.asarray(freq_hz, dtype=float)
        return self.response[0][None] * ((self.freq_hz[0] / f) ** 2)[:, None, None]

    # --- python-control interop (optional: python-control is not a dependency) -------------

    def to_control(self) -> Any:
        """This FRD as python-control's ``FrequencyResponseData`` (response (n_y, n_u, n_f),
        omega in rad/s, input and output names kept). Needs ``pip install control``."""
        control = _python_control()
        return control.FrequencyResponseData(
            np.moveaxis(self.response, 0, -1),
            2.0 * np.pi * self.freq_hz,
            inputs=list(self.inputs),
            outputs=list(self.outputs),
        )

    @classmethod
    def from_control(cls, sys: Any) -> FRD:
        """An FRD from python-control's ``FrequencyResponseData`` (omega in rad/s -> Hz; its
        input/output names are the axis names and are validated like a file's)."""
        resp = np.asarray(sys.frdata if hasattr(sys, "frdata") else sys.fresp)  # (n_y, n_u, n_f)
        return cls(
            np.asarray(sys.omega, dtype=float) / (2.0 * np.pi),
            np.moveaxis(resp, -1, 0),
            tuple(sys.output_labels),
            tuple(sys.input_labels),
            source="<python-control FrequencyResponseData>",
        )

    # --- files -------------------------------------------------------------------------------

    def save(self, path: Path | str, extra: dict[str, np.ndarray] | None = None) -> str:
        """Write to ``.npz``, ``.mat`` or ``.csv`` (by suffix), atomically; returns the file's sha256.
        ``extra`` arrays (``.npz`` only) are stored beside, e.g. a measured FRD's ``std``."""
        return save_container(path, LAYOUT, self.freq_hz, self.response, self.outputs, self.inputs, extra)

    @classmethod
    def load(cls, path: Path | str) -> FRD:
        """Read ``.npz``, ``.mat`` or ``.csv`` (by suffix) and validate; errors name the file and key."""
        freq, response, outputs, inputs, src = load_container(path, LAYOUT)
        return cls(freq, response, outputs, inputs, source=src)


def _python_control() -> Any:
    try:
        import control
    except ImportError as exc:
        raise ImportError("FRD <-> python-control needs the 'control' package: pip install control") from exc
    return control


def interpolate_response(
    freq_hz: np.ndarray, values: np.ndarray, query_hz: np.ndarray, source: str = "<memory>"
) -> np.ndarray:
    """Interpolate complex ``values`` (n_f, ...) given on ``freq_hz`` onto ``query_hz`` (n_q,).

    Exact matches (relative 1e-9) are copied; elsewhere log-magnitude and unwrapped phase are
    interpolated linearly in frequency (real/imaginary where a neighbour is zero).
    """
    q = np.atleast_1d(query_hz)
    lo, hi = freq_hz[0], freq_hz[-1]
    tol = _MATCH_RTOL * max(abs(hi), 1.0)
    outside = np.flatnonzero((q < lo - tol) | (q > hi + tol))
    if outside.size:
        i = outside[0]
        raise DataError(f"{source}: frequency {q[i]} Hz (index {i}) is outside the FRD band [{lo}, {hi}] Hz")
    q = np.clip(q, lo, hi)
    right = (
        np.clip(np.searchsorted(freq_hz, q), 1, freq_hz.size - 1)
        if freq_hz.size > 1
        else np.zeros_like(q, dtype=int)
    )
    out = np.empty((q.size, *values.shape[1:]), dtype=np.complex128)
    if freq_hz.size == 1:
        out[:] = values[0]
        return out
    left = right - 1
    f0, f1 = freq_hz[left], freq_hz[right]
    t = ((q - f0) / (f1 - f0)).reshape(-1, *([1] * (values.ndim - 1)))
    v0, v1 = values[left], values[right]
    with np.errstate(divide="ignore", invalid="ignore"):
        dphi = np.angle(v1 / v0)  # phase increment in (-pi, pi]: the unwrapped step
        polar = v0 * np.exp(t * (np.log(np.abs(v1) / np.abs(v0)) + 1j * dphi))
    linear = v0 + t * (v1 - v0)
    nonzero = (v0 != 0) & (v1 != 0)
    out[:] = np.where(nonzero, polar, linear)
    exact_left = np.isclose(q, f0, rtol=_MATCH_RTOL, atol=0.0)
    exact_right = np.isclose(q, f1, rtol=_MATCH_RTOL, atol=0.0)
    out[exact_left] = v0[exact_left]
    out[exact_right] = v1[exact_right]
    return out
