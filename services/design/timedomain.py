"""Time-domain prediction of a filtered scan from the recorded no-filter scan (pure functions).

The loop is linear with output disturbances, so the error of the same scan with filters ``F``
installed is ``e1 = (I + G F)^-1 (I + G) e0`` applied to the recorded no-filter error ``e0`` from
the sample where the stage arms the filters (the first region's first ``accelerate`` sample,
``ScanRecord.arm_index``; ``stagehil.stage.runner``) to the end: every ramp, step and
constant-velocity segment, filter state starting from zero there, as on the stage. Before it
``e1 = e0`` (the slot is identity).
With ``T = (I + G)^-1 G`` this is ``e1 = (I + T (F - I))^-1 e0``: only the designed axes' columns
of ``T`` enter, and ``F - I`` vanishes at DC.

Computation: ``F`` is the discrete bank the stage runs (Tustin, pre-warped, at the record's rate:
``stagehil.discrete``), ``G`` the measured FRD at ``z = e^{j w T}``; the record is zero-padded and
the loop equation solved bin by bin of its DFT, which is the exact linear (causal, zero initial
state) convolution as long as the padding holds the response's tail: the padding (from 20 s) is
doubled until the tail halfway through it is below ``TAIL_RTOL`` of each axis' in-window RMS
(slow lightly damped closed-loop modes need a minute or more; what wraps onto the record's start
is the tail at the padding's end, smaller still). Halfway, not at the end: with a measured FRD
the loop's response is not exactly causal (FRD noise), and its small pre-echo sits at the
buffer's end whatever the padding.
``G`` between FRD lines is interpolated (``FRD.at``); below the lowest line it is extrapolated
as ``G(f_min) (f_min / f)^2`` when the data shows ``T ~ I`` there (integral action; the same rule
as the certificate: ``FRD.extrapolate_below``). The equation is solved up to ``max_hz`` (default
``BAND_FACTOR`` times the top of the spectra grid, at least 100 Hz, at most the FRD's top); above
it ``e1 = e0`` is kept: ``|T| << 1`` there, and what the filters change above ``max_hz`` reaches
the windowed spectra only through the rectangular window's far sidelobes.

The predicted errors are then windowed and transformed exactly like a measurement
(``ScanRecord.spectra``), and the figure is the normalized Frobenius one of the README
(``100 sqrt(sum_f ||W^-1 E1||_F^2 / sum_f ||W^-1 E0||_F^2)``, W from the no-filter spectra),
per axis (W cancels) and overall.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from stagehil.bus import PHASES
from stagehil.datafile import DataError, read_arrays
from stagehil.design.metrics import fro_integral, scaling
from stagehil.discrete import DiscreteFilterBank, discretize
from stagehil.filters import FilterBank
from stagehil.frd import FRD, LOW_T_TOL
from stagehil.measure.spectra import DETRENDS, scan_spectra, scan_windows
from stagehil.spectra import Spectra

TAIL_RTOL = 1e-3  # the padded tail's end relative to the in-window RMS of the predicted error, per axis
MAX_PAD_S = 640.0  # give up (a mode too slow to predict, or an unstable loop) beyond this padding
BAND_FACTOR = 10.0  # the loop equation is solved up to BAND_FACTOR x the spectra grid's top (>= 100 Hz)
RECORD_KEYS = (
    "scan_rate_hz",
    "scan_t0_s",
    "scan_error",
    "scan_outputs",
    "scan_label_start",
    "scan_label_region",
    "scan_label_phase",
    "scan_window_s",
    "scan_detrend",
)


@dataclass(frozen=True, eq=False)
class ScanRecord:
    """The recorded error of one scan and how its spectra are computed.

    ``error`` (n, n_y) in error units (m, rad) at ``rate_hz`` (Hz), first sample at stage time
    ``t0_s`` (s); ``region`` (n,) 0 / 1..n_regions and ``phase`` (n,) index into
    ``stagehil.bus.PHASES`` per sample; ``window_s`` (s) and ``detrend`` the scan windows of
    ``stagehil.measure.spectra.scan_spectra``.
    """

    rate_hz: float
    error: np.ndarray
    region: np.ndarray
    phase: np.ndarray
    outputs: tuple[str, ...]
    window_s: float
    detrend: str
    t0_s: float = 0.0
    source: str = "<memory>"

    def __post_init__(self) -> None:
        e = np.asarray(self.error, dtype=float)
        n = e.shape[0] if e.ndim == 2 else -1
        if e.ndim != 2 or e.shape[1] != len(self.outputs):
            raise DataError(
                f"{self.source}: scan_error must be (n, {len(self.outputs)}) for outputs {self.outputs}, "
                f"got {e.shape}"
            )
        bad = np.argwhere(~np.isfinite(e))
        if bad.size:
            raise DataError(
                f"{self.source}: scan_error is not finite at sample {bad[0][0]}, axis {bad[0][1]}"
            )
        for key in ("region", "phase"):
            a = np.asarray(getattr(self, key))
            if a.shape != (n,):
                raise DataError(f"{self.source}: scan {key} must have shape ({n},), got {a.shape}")
            object.__setattr__(self, key, a.astype(np.int64))
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise DataError(f"{self.source}: scan_rate_hz must be > 0, got {self.rate_hz}")
        if not (np.isfinite(self.window_s) and self.window_s > 0):
            raise DataError(f"{self.source}: scan_window_s must be > 0 s, got {self.window_s}")
        if self.detrend not in DETRENDS:
            raise DataError(f"{self.source}: scan_detrend must be one of {DETRENDS}, got {self.detrend!r}")
        object.__setattr__(self, "error", e)
        object.__setattr__(self, "outputs", tuple(self.outputs))

    @property
    def n(self) -> int:
        return int(self.error.shape[0])

    @property
    def arm_index(self) -> int:
        """The sample at which the stage arms the filters: the first ``accelerate`` sample (0 if none)."""
        acc = np.flatnonzero(self.phase == PHASES.index("accelerate"))
        return int(acc[0]) if acc.size else 0

    @property
    def t(self) -> np.ndarray:
        """Stage time of every sample (n,), s."""
        return self.t0_s + np.arange(self.n) / self.rate_hz

    def spectra(self, error: np.ndarray | None = None, freq_hz: np.ndarray | None = None) -> Spectra:
        """The scan spectra of ``error`` (default: the recorded one), windowed like the measurement."""
        spectra, _ = scan_spectra(
            self.t,
            self.error if error is None else error,
            self.region,
            self.phase,
            self.rate_hz,
            freq_hz=freq_hz,
            last_s=self.window_s,
            outputs=self.outputs,
            detrend=self.detrend,
        )
        return spectra

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The ``scan_*`` arrays of a spectra ``.npz``: the error as float32 (7 significant digits),
        the per-sample labels run-length encoded (start sample, region, phase of each run)."""
        change = np.flatnonzero((np.diff(self.region) != 0) | (np.diff(self.phase) != 0)) + 1
        start = np.concatenate([[0], change]).astype(np.int64)
        return {
            "scan_rate_hz": np.float64(self.rate_hz),
            "scan_t0_s": np.float64(self.t0_s),
            "scan_error": self.error.astype(np.float32),
            "scan_outputs": np.array(self.outputs),
            "scan_label_start": start,
            "scan_label_region": self.region[start].astype(np.int16),
            "scan_label_phase": self.phase[start].astype(np.int16),
            "scan_window_s": np.float64(self.window_s),
            "scan_detrend": np.array(self.detrend),
        }

    @classmethod
    def from_arrays(cls, data: Mapping[str, np.ndarray], source: str = "<memory>") -> ScanRecord:
        """Inverse of :meth:`to_arrays`; DataError naming the source and key on inconsistent data."""
        missing = [k for k in RECORD_KEYS if k not in data]
        if missing:
            raise DataError(f"{source}: scan record incomplete, missing {missing}")
        error = np.asarray(data["scan_error"], dtype=float)
        start = np.asarray(data["scan_label_start"], dtype=np.int64)
        n = error.shape[0] if error.ndim == 2 else 0
        if (
            start.ndim != 1
            or start.size == 0
            or start[0] != 0
            or np.any(np.diff(start) <= 0)
            or start[-1] >= n
        ):
            raise DataError(f"{source}: scan_label_start must rise from 0 to below {n} samples")
        lengths = np.diff(np.concatenate([start, [n]]))
        labels = []
        for key in ("scan_label_region", "scan_label_phase"):
            v = np.asarray(data[key])
            if v.shape != start.shape:
                raise DataError(f"{source}: {key} must have shape {start.shape}, got {v.shape}")
            labels.append(np.repeat(v.astype(np.int64), lengths))
        return cls(
            float(data["scan_rate_hz"]),
            error,
            labels[0],
            labels[1],
            tuple(str(s) for s in np.atleast_1d(data["scan_outputs"])),
            float(data["scan_window_s"]),
            str(data["scan_detrend"]),
            float(data["scan_t0_s"]),
            source,
        )


def load_scan_record(path: Path | str) -> ScanRecord | None:
    """The scan record stored in a spectra ``.npz`` (None if the file has none, e.g. ``.mat``/``.csv``
    or a dataset written before records were kept). Read with the bounded reader
    (``stagehil.datafile.read_arrays``: sizes checked before anything is inflated)."""
    path = Path(path)
    if path.suffix.lower() != ".npz":
        return None
    try:
        with zipfile.ZipFile(path) as zf:
            names = {n.removesuffix(".npy") for n in zf.namelist()}
    except Exception as exc:  # a damaged archive fails in many ways (BadZipFile, OSError, EOFError, ...)
        raise DataError(f"{path}: not a valid .npz file ({type(exc).__name__}: {exc})") from None
    if "scan_error" not in names:
        return None
    return ScanRecord.from_arrays(read_arrays(path, RECORD_KEYS), str(path))


class LoopModel:
    """``T = (I + G)^-1 G`` (its designed-axes columns) on the DFT bins of a padded scan record.

    Built once per (FRD, record length, designed axes); :meth:`filtered_error` then costs one
    small solve per bin for each filter bank. ``axes``: the designed axes (columns of ``T``).
    """

    def __init__(self, frd: FRD, rate_hz: float, n_fft: int, axes: Sequence[str], max_hz: float) -> None:
        self.frd, self.rate_hz, self.n_fft = frd, float(rate_hz), int(n_fft)
        self.axes = tuple(axes)
        self.cols = [frd.outputs.index(a) for a in self.axes]
        f = np.arange(self.n_fft // 2 + 1) * self.rate_hz / self.n_fft
        top = min(float(max_hz), frd.freq_hz[-1] * (1 + 1e-12))
        self.active = np.flatnonzero((f > 0) & (f <= top))
        self.freq_hz = f[self.active]
        self.T = self._columns_of_T(self.freq_hz)  # (n_active, n_y, n_d)

    def _columns_of_T(self, f: np.ndarray, chunk: int = 8192) -> np.ndarray:
        frd, n_y = self.frd, self.frd.response.shape[1]
        below = f < frd.freq_hz[0]
        dev = frd.low_line_t_deviation() if below.any() else 0.0
        if not dev < LOW_T_TOL:
            raise DataError(
                f"{frd.source}: the scan record has DFT bins below the lowest FRD line "
                f"({frd.freq_hz[0]} Hz) and the FRD does not show T ~ I there (||T - I|| = "
                f"{dev:.3g}): measure the FRD lower"
            )
        out = np.empty((f.size, n_y, len(self.cols)), dtype=np.complex128)
        eye = np.eye(n_y)
        for s in range(0, f.size, chunk):
            fc = f[s : s + chunk]
            G = np.empty((fc.size, n_y, n_y), dtype=np.complex128)
            lo = fc < frd.freq_hz[0]
            G[lo] = frd.extrapolate_below(fc[lo])
            G[~lo] = frd.at(fc[~lo])
            out[s : s + fc.size] = np.linalg.solve(eye + G, G[:, :, self.cols])
        return out

    def filtered_error(self, e0_bins: np.ndarray, dbank: DiscreteFilterBank) -> np.ndarray:
        """``E1 = (I + T (F - I))^-1 E0`` on the bins: ``e0_bins`` (n_bins, n_y) rfft of the padded record."""
        phi = dbank.response(self.freq_hz, self.axes) - 1.0  # (n_active, n_d)
        T, e0 = self.T, e0_bins[self.active]
        # Woodbury: (I + U P)^-1 = I - U (I + P U)^-1 P, U = T diag(phi), P selects the designed rows
        U = T * phi[:, None, :]
        inner = np.eye(len(self.cols)) + U[:, self.cols, :]
        y = np.linalg.solve(inner, e0[:, self.cols, None])[..., 0]
        out = e0_bins.copy()
        out[self.active] = e0 - np.einsum("fij,fj->fi", U, y)
        return out


def _as_discrete(bank: FilterBank | DiscreteFilterBank, rate_hz: float) -> DiscreteFilterBank:
    if isinstance(bank, DiscreteFilterBank):
        if abs(bank.sample_rate_hz - rate_hz) > 1e-9 * rate_hz:
            raise ValueError(
                f"the discrete bank is for {bank.sample_rate_hz} Hz, the record is at {rate_hz} Hz"
            )
        return bank
    return discretize(bank, rate_hz)


@dataclass(frozen=True, eq=False)
class TimeDomainPrediction:
    """The predicted filtered scan: ``error`` (n, n_y), its ``spectra``, and the figures in %
    (no filter = 100): ``figure`` overall (W-normalized Frobenius), ``per_axis`` per output."""

    error: np.ndarray
    spectra: Spectra
    figure: float
    per_axis: dict[str, float]
    pad_s: float

    def to_dict(self) -> dict:
        """JSON-ready: ``{"figure_pct", "per_axis_pct": {axis: %}, "pad_s"}``."""
        return {"figure_pct": self.figure, "per_axis_pct": dict(self.per_axis), "pad_s": self.pad_s}


def figures(
    E1: np.ndarray, E0: np.ndarray, w: np.ndarray, outputs: Sequence[str]
) -> tuple[float, dict[str, float]]:
    """``(overall %, {axis: %})`` of spectra ``E1`` against ``E0`` (n_f, n_y, n_e) with scaling ``w``."""
    overall = 100.0 * float(np.sqrt(fro_integral(E1, w) / fro_integral(E0, w)))
    p1 = np.sum(np.abs(E1) ** 2, axis=(0, 2))
    p0 = np.sum(np.abs(E0) ** 2, axis=(0, 2))
    return overall, {a: 100.0 * float(np.sqrt(p1[i] / p0[i])) for i, a in enumerate(outputs)}


class ScanPredictor:
    """Predicts filtered scans of one record with one FRD (the loop model is built once and grown
    when a bank needs longer padding). ``freq_hz``: the spectra grid (default: the design grid);
    ``scaling_method``: W (``"rms"`` or ``"mean"``) from the record's no-filter spectra;
    ``pad_s`` the first padding (s); ``max_hz`` where the loop equation stops (module docstring)."""

    def __init__(
        self,
        record: ScanRecord,
        frd: FRD,
        freq_hz: np.ndarray | None = None,
        scaling_method: str = "rms",
        pad_s: float = 20.0,
        max_hz: float | None = None,
    ) -> None:
        if record.outputs != frd.outputs:
            raise DataError(
                f"{record.source} vs {frd.source}: scan record outputs {record.outputs} differ from the "
                f"FRD outputs {frd.outputs}"
            )
        self.record, self.frd = record, frd
        self.E0 = record.spectra(freq_hz=freq_hz)
        self.freq_hz = self.E0.freq_hz
        self.w = scaling(self.E0.spectra, scaling_method)
        self.pad_s = float(pad_s)
        self.max_hz = float(max_hz) if max_hz is not None else max(100.0, BAND_FACTOR * self.freq_hz[-1])
        windows = scan_windows(record.t, record.region, record.phase, record.rate_hz, record.window_s)
        self._in_windows = np.concatenate([np.arange(w.start, w.stop) for w in windows])
        self._models: dict[tuple[int, tuple[str, ...]], LoopModel] = {}

    def _model(self, n_fft: int, axes: tuple[str, ...]) -> LoopModel:
        key = (n_fft, axes)
        if key not in self._models:
            self._models.clear()  # one at a time: the columns of T are large
            self._models[key] = LoopModel(self.frd, self.record.rate_hz, n_fft, axes, self.max_hz)
        return self._models[key]

    def filtered_error(self, bank: FilterBank | DiscreteFilterBank) -> tuple[np.ndarray, float]:
        """``(e1 (n, n_y), pad_s)``: the record's error with ``bank`` installed at its first sample."""
        import scipy.fft  # imported here: only a spectra file with a scan record needs it

        rec = self.record
        dbank = _as_discrete(bank, rec.rate_hz)
        axes = tuple(a for a in dbank.axes if len(dbank.sections[a]))
        if not axes:
            return rec.error.copy(), 0.0
        missing = [a for a in axes if a not in rec.outputs]
        if missing:
            raise DataError(f"{rec.source}: filter axes {missing} are not in the scan record ({rec.outputs})")
        pad = self.pad_s
        tail_n = max(1, round(0.1 * rec.rate_hz))
        k0 = rec.arm_index
        n = rec.n - k0
        in_windows = self._in_windows[self._in_windows >= k0] - k0
        while pad <= MAX_PAD_S:
            n_fft = scipy.fft.next_fast_len(n + round(pad * rec.rate_hz), real=True)
            model = self._model(n_fft, axes)
            E0 = scipy.fft.rfft(rec.error[k0:], n=n_fft, axis=0)
            e1 = scipy.fft.irfft(model.filtered_error(E0, dbank), n=n_fft, axis=0)
            rms = np.sqrt(np.mean(e1[in_windows] ** 2, axis=0))
            mid = n + round(0.5 * pad * rec.rate_hz)  # the causal tail, halfway through the padding
            tail = np.max(np.abs(e1[mid : mid + tail_n]), axis=0)
            if np.all(tail <= TAIL_RTOL * np.maximum(rms, 1e-300)):
                self.pad_s = pad
                return np.concatenate([rec.error[:k0], e1[:n]]), pad
            pad *= 2.0
        raise ValueError(
            f"the predicted error does not decay within {MAX_PAD_S:.0f} s after the scan: the loop with "
            f"these filters is unstable or has closed-loop modes too slow to predict"
        )

    def predict(self, bank: FilterBank | DiscreteFilterBank | None) -> TimeDomainPrediction:
        """The predicted filtered scan (``None``: no filter, the record itself, 100 %)."""
        if bank is None:
            e1, pad = self.record.error.copy(), 0.0
        else:
            e1, pad = self.filtered_error(bank)
        E1 = self.record.spectra(e1, self.freq_hz)
        overall, per_axis = figures(E1.spectra, self.E0.spectra, self.w, self.record.outputs)
        return TimeDomainPrediction(e1, E1, overall, per_axis, pad)


def predict_scan(
    record: ScanRecord,
    frd: FRD,
    bank: FilterBank | DiscreteFilterBank | None,
    freq_hz: np.ndarray | None = None,
    scaling_method: str = "rms",
) -> TimeDomainPrediction:
    """One-shot :class:`ScanPredictor` ``(record, frd, freq_hz, scaling_method).predict(bank)``."""
    return ScanPredictor(record, frd, freq_hz, scaling_method).predict(bank)
