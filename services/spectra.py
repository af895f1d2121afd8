"""Error spectra per scan region: an immutable, validated container, and its pairing with an FRD.

Scaling convention (conference paper eq. 31): ``spectra[k, i, e]`` is the complex *line
amplitude* of output ``i`` in region ``e`` at ``freq_hz[k]``, so that the RMS of that error is
``sqrt(0.5 * sum_k |spectra[k, i, e]|^2)`` (Parseval). A sinusoid ``A sin(2 pi f t)`` on a grid
line contributes ``|A|``.

File formats (same fields):

- ``.npz``: ``freq_hz (n_f,)``, ``spectra (n_f, n_y, n_e)`` complex, ``outputs (n_y,)``,
  ``regions (n_e,)`` string arrays.
- ``.mat``: variables ``freq_hz``, ``spectra``, ``outputs``, ``regions`` (cell arrays of char).
- ``.csv``: header ``freq_hz, <y>@<region>:re, <y>@<region>:im, ...`` row-major (outputs outer).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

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
from stagehil.frd import FRD

LAYOUT = FileLayout("spectra", "outputs", "regions", csv_sep="@", dims="(n_f, n_y, n_e)", cols_are_axes=False)


@dataclass(frozen=True)
class Spectra:
    """Error spectra ``E0``: ``spectra[k, i, e]`` for output ``i``, region ``e`` (line amplitudes)."""

    freq_hz: np.ndarray
    spectra: np.ndarray
    outputs: tuple[str, ...]
    regions: tuple[str, ...]
    source: str = field(default="<memory>", compare=False)

    def __post_init__(self) -> None:
        src = self.source
        freq = check_frequency_grid(self.freq_hz, src)
        outputs = check_names(self.outputs, src, "outputs")
        regions = check_names(self.regions, src, "regions", axes_only=False)
        values = check_complex_array(
            self.spectra, src, "spectra", (freq.size, len(outputs), len(regions)), "(n_f, n_y, n_e)"
        )
        object.__setattr__(self, "freq_hz", freq)
        object.__setattr__(self, "spectra", values)
        object.__setattr__(self, "outputs", outputs)
        object.__setattr__(self, "regions", regions)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Spectra):
            return NotImplemented
        return (
            self.outputs == other.outputs
            and self.regions == other.regions
            and np.array_equal(self.freq_hz, other.freq_hz)
            and np.array_equal(self.spectra, other.spectra)
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def n_f(self) -> int:
        return self.freq_hz.size

    def select(self, outputs: Sequence[str]) -> Spectra:
        """The spectra of the given outputs (in that order)."""
        idx = []
        for name in outputs:
            if name not in self.outputs:
                raise DataError(
                    f"{self.source}: no output {name!r} in these spectra (outputs {self.outputs})"
                )
            idx.append(self.outputs.index(name))
        return Spectra(self.freq_hz, self.spectra[:, idx, :], tuple(outputs), self.regions, self.source)

    def band(self, band_hz: tuple[float, float]) -> Spectra:
        """The lines with ``band_hz[0] <= f <= band_hz[1]`` (raise if none)."""
        keep = (self.freq_hz >= band_hz[0]) & (self.freq_hz <= band_hz[1])
        if not keep.any():
            raise DataError(
                f"{self.source}: no spectral line in the band {band_hz} Hz "
                f"(spectra cover [{self.freq_hz[0]}, {self.freq_hz[-1]}] Hz)"
            )
        return Spectra(self.freq_hz[keep], self.spectra[keep], self.outputs, self.regions, self.source)

    def save(self, path: Path | str, extra: dict[str, np.ndarray] | None = None) -> str:
        """Write to ``.npz``, ``.mat`` or ``.csv`` (by suffix), atomically; returns the file's sha256.
        ``extra`` arrays (``.npz`` only) are stored beside, e.g. the scan record of
        ``stagehil.design.timedomain.ScanRecord``."""
        return save_container(path, LAYOUT, self.freq_hz, self.spectra, self.outputs, self.regions, extra)

    @classmethod
    def load(cls, path: Path | str) -> Spectra:
        """Read ``.npz``, ``.mat`` or ``.csv`` (by suffix) and validate; errors name the file and key."""
        freq, values, outputs, regions, src = load_container(path, LAYOUT)
        return cls(freq, values, outputs, regions, source=src)


def pair(frd: FRD, spectra: Spectra) -> np.ndarray:
    """``G`` on the spectra grid (n_f_spectra, n_y, n_y), ready for the design.

    Refuses: different output names/order, fewer regions than outputs (``n_e < n_y`` makes the
    Moore-Penrose step ill-posed), and a spectra band outside the FRD band. Grid points that match
    an FRD frequency use the measured value; others are interpolated (see ``stagehil.frd``).
    """
    where = f"{spectra.source} vs {frd.source}"
    if spectra.outputs != frd.outputs:
        raise DataError(f"{where}: spectra outputs {spectra.outputs} differ from FRD outputs {frd.outputs}")
    n_y, n_e = len(spectra.outputs), len(spectra.regions)
    if n_e < n_y:
        raise DataError(
            f"{where}: {n_e} regions < {n_y} outputs: the Moore-Penrose inverse D^+ needs "
            f"n_e >= n_y (measure more scan regions)"
        )
    f_lo, f_hi = spectra.freq_hz[0], spectra.freq_hz[-1]
    if f_lo < frd.freq_hz[0] * (1 - 1e-9) or f_hi > frd.freq_hz[-1] * (1 + 1e-9):
        raise DataError(
            f"{where}: spectra band [{f_lo}, {f_hi}] Hz is outside the FRD band "
            f"[{frd.freq_hz[0]}, {frd.freq_hz[-1]}] Hz"
        )
    return frd.at(spectra.freq_hz)
