"""Measurement campaigns on a running stage: the FRD (orthogonal multisines) and the error spectra
(an 8-region scan), and the dataset files they produce.

A dataset is a ``.npz`` in the foundation's format plus a JSON sidecar (same name, ``.json``)
saying how it was measured, published as one unit (see ``stagehil.dataset``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from stagehil import dataset
from stagehil.axes import AXES
from stagehil.dataset import publish_dataset
from stagehil.design.timedomain import ScanRecord
from stagehil.frd import FRD
from stagehil.measure.client import StageClient, StageError, experiment_name
from stagehil.measure.comparison import compare
from stagehil.measure.excitation import default_frd_experiments
from stagehil.measure.frd import FRDEstimate, estimate_frd
from stagehil.measure.spectra import scan_spectra
from stagehil.multisine import MultisineSpec
from stagehil.spectra import Spectra
from stagehil.stage.model import load_stage_params

SCAN_DETREND = "linear"  # see stagehil.measure.spectra: the quasi-static trend is not the filters' job


@dataclass(frozen=True)
class FRDMeasurement:
    estimate: FRDEstimate
    experiments: tuple[str, ...]
    stage_s: float  # stage time spent
    wall_s: float

    def sidecar(self, stage: str) -> dict:
        est = self.estimate
        rel = est.std / np.maximum(np.abs(est.frd.response), 1e-300)
        return {
            "kind": "frd",
            "stage": stage,
            "experiments": list(self.experiments),
            "periods": est.periods,
            "stage_s": self.stage_s,
            "wall_s": self.wall_s,
            "lines": int(est.frd.n_f),
            "band_hz": [float(est.frd.freq_hz[0]), float(est.frd.freq_hz[-1])],
            "median_relative_std": float(np.median(rel)),
            "method": "orthogonal multisines, G = Y U^-1 per line (closed-loop two-signal), period-averaged",
        }


@dataclass(frozen=True)
class SpectraMeasurement:
    spectra: Spectra
    rms: np.ndarray  # (n_y, n_e) time-domain RMS of each window
    experiment: str
    filter: dict | None  # the filter bank the stage ran the scan with (its end record; None = none)
    stage_s: float
    wall_s: float
    record: ScanRecord | None = None  # the scan's whole error record (stored in the npz: scan_*)
    comparison: dict | None = None  # with a design: measured figure vs its predictions (comparison.py)

    def sidecar(self, stage: str) -> dict:
        window_s = self.record.window_s if self.record is not None else 0.5
        return {
            "kind": "spectra",
            "stage": stage,
            "experiment": self.experiment,
            "stage_s": self.stage_s,
            "wall_s": self.wall_s,
            "regions": list(self.spectra.regions),
            "outputs": list(self.spectra.outputs),
            "rms_time": self.rms.tolist(),
            "filter": self.filter,
            "window": f"rectangular, last {window_s:g} s of each region's constant-velocity segment",
            "window_s": window_s,
            "detrend": SCAN_DETREND,
            "scan_record": None
            if self.record is None
            else {"samples": self.record.n, "rate_hz": self.record.rate_hz, "t0_s": self.record.t0_s},
            "comparison": self.comparison,
        }


def measure_frd(
    client: StageClient, specs: Sequence[MultisineSpec], timeout_s: float = 600.0
) -> FRDMeasurement:
    """Run one excitation experiment per spec (no resonant filter must be needed: G excludes F) and
    estimate ``G`` from the plant input and output of all of them."""
    t0 = time.perf_counter()
    runs, names, stage_s = [], [], 0.0
    for spec in specs:
        data = client.run("excite", {"spec": spec.to_json(), "experiment": experiment_name("frd")}, timeout_s)
        inputs = [AXES.index(a) for a in spec.inputs]
        runs.append((data.plant_input[:, inputs], data.output))
        names.append(data.experiment)
        stage_s += data.t.size / data.rate_hz
    estimate = estimate_frd(runs, specs, source=f"stage {client.stage_id}")
    return FRDMeasurement(estimate, tuple(names), stage_s, time.perf_counter() - t0)


def measure_spectra(
    client: StageClient,
    design: dict | None = None,
    timeout_s: float = 600.0,
    freq_hz: np.ndarray | None = None,
    window_s: float | None = None,
) -> SpectraMeasurement:
    """Scan the 8 regions (after installing ``design``'s filters, or clearing them) and return the
    error spectra of the last ``window_s`` (default ``stage.toml [scan] window_s``) of each region,
    with the scan's whole error record (for the time-domain prediction of a design).

    The sidecar's ``filter`` is the bank the stage says it ran the scan with (its end-of-experiment
    record); if that is not the bank installed here (another client changed it in between), the
    measurement fails rather than be attributed to the wrong filter."""
    t0 = time.perf_counter()
    installed = client.command("filter", design if design is not None else {"clear": True})["filter"]
    data = client.run("scan", {"experiment": experiment_name("scan")}, timeout_s)
    if data.filter != installed:
        raise StageError(
            f"scan {data.experiment} on stage {client.stage_id} ran with another filter than the one "
            f"installed for it (changed by another client in between): {_describe(data.filter)} instead "
            f"of {_describe(installed)}"
        )
    if window_s is None:
        window_s = load_stage_params().scan.window_s
    spectra, rms = scan_spectra(
        data.t,
        data.error,
        data.region,
        data.phase,
        data.rate_hz,
        freq_hz=freq_hz,
        last_s=window_s,
        detrend=SCAN_DETREND,
    )
    record = ScanRecord(
        data.rate_hz, data.error, data.region, data.phase, AXES, window_s, SCAN_DETREND, float(data.t[0])
    )
    return SpectraMeasurement(
        spectra,
        rms,
        data.experiment,
        data.filter,
        data.t.size / data.rate_hz,
        time.perf_counter() - t0,
        record,
        compare(design, spectra) if design is not None else None,
    )


def _describe(bank: dict | None) -> str:
    if not bank:
        return "no filter"
    axes = bank.get("axes") or {}
    return "filters on " + ", ".join(f"{a} ({len(r)} resonances)" for a, r in axes.items())


def measure_dataset(
    client: StageClient,
    kind: str,
    directory: Path,
    name: str,
    design: dict | None = None,
    timeout_s: float = 600.0,
) -> tuple[Path, FRDMeasurement | SpectraMeasurement]:
    """One measurement job, as the CLI and the measurement service run it: measure ``kind``
    (``frd``: the default orthogonal multisines, no design; ``spectra``: a scan with ``design``'s
    filters or none), then write ``<directory>/<name>.npz`` and its sidecar. Returns the path and
    the measurement. Raises StageError (the stage), ValueError (the estimation), DatasetWriteError
    (writing); nothing is written unless the measurement succeeded."""
    if kind == "frd":
        if design is not None:
            raise ValueError("the FRD is measured without filters (G excludes F): no design")
        result: FRDMeasurement | SpectraMeasurement = measure_frd(
            client, default_frd_experiments(), timeout_s
        )
        data: FRD | Spectra = result.estimate.frd
    elif kind == "spectra":
        result = measure_spectra(client, design, timeout_s)
        data = result.spectra
    else:
        raise ValueError(f"measurement kind must be 'frd' or 'spectra', got {kind!r}")
    try:
        record = getattr(result, "record", None)  # spectra: the scan's error record (scan_* arrays)
        extra = None
        if kind == "frd" and np.all(np.isfinite(result.estimate.std)):  # the per-line standard error
            extra = {"std": result.estimate.std}
        path = write_dataset(directory, name, data, result.sidecar(client.stage_id), record, extra)
    except (OSError, ValueError) as exc:
        raise DatasetWriteError(f"could not write the dataset {name!r} in {directory}: {exc}") from exc
    return path, result


class DatasetWriteError(RuntimeError):
    """The measurement succeeded but its dataset could not be written (disk, name, permissions)."""


def write_dataset(
    directory: Path,
    name: str,
    obj: FRD | Spectra,
    sidecar: dict,
    record: ScanRecord | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> Path:
    """Publish ``<directory>/<name>.npz`` (with a spectra's scan ``record``, if given: the ``scan_*``
    arrays, and any ``extra`` arrays, e.g. an FRD's ``std``) and its ``.json`` sidecar
    (``stagehil.dataset``: the npz first, then the sidecar carrying its sha256); returns the npz path."""
    arrays = {**(record.to_arrays() if record is not None else {}), **(extra or {})}
    return publish_dataset(directory, name, obj, sidecar, arrays or None)


def load_sidecar(path: Path) -> dict:
    """The sidecar of a dataset ``.npz``, verified against the npz's digest (DataError otherwise)."""
    return dataset.load_sidecar(path)
