"""``stagehil design``: load files, run the design with a live progress line, print the table, write JSON."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from stagehil.datafile import DataError
from stagehil.dataset import check_sidecar, sidecar_path
from stagehil.design.ccp import Iterate
from stagehil.design.config import ConfigError, load_config
from stagehil.design.engine import DesignResult, design
from stagehil.design.inputs import check_inputs
from stagehil.design.timedomain import load_scan_record
from stagehil.frd import FRD
from stagehil.provenance import design_provenance
from stagehil.safefile import (
    InputLimitError,
    load_json_file,
    same_file_reason,
    unwritable_reason,
    write_json_atomic,
    write_text_atomic,
)
from stagehil.spectra import Spectra


def _progress(it: Iterate) -> None:
    note = f"  {it.note}" if it.note else ""
    print(
        f"  iteration {it.k:3d}  gamma = {it.gamma:.6g}  step {1e3 * it.step_s:7.1f} ms  "
        f"rows {it.rows}{note}",
        flush=True,
    )


def prediction_table(result: DesignResult) -> str:
    """The predicted figures of the optimized filters, per axis and overall (no filter = 100 %)."""
    pred = result.prediction or {}
    rows = [("steady state", pred.get("steady_state"))]
    td = pred.get("time_domain")
    rows.append(("time domain", td))
    axes = result.axes
    head = "predicted figure %".ljust(20) + "".join(a.rjust(9) for a in axes) + "overall".rjust(9)
    lines = [head, "-" * len(head)]
    for name, fig in rows:
        if fig is None:
            lines.append(name.ljust(20) + "(the spectra file has no scan record: not predicted)")
            continue
        cells = "".join(f"{fig['per_axis_pct'][a]:9.1f}" for a in axes)
        lines.append(name.ljust(20) + cells + f"{fig['figure_pct']:9.1f}")
    if td is not None:
        lines.append("time domain: the whole recorded scan through the filtered loop (what a scan measures)")
    return "\n".join(lines)


def run_design(
    frd_paths: Sequence[Path],
    spectra_path: Path,
    config_path: Path,
    out: Path,
    quiet: bool = False,
    report_dir: Path | None = None,
) -> int:
    """CLI body: returns the exit code (0 ok, 1 optimization failed, 2 bad input). ``report_dir``:
    also write the report there (``stagehil.viz.report``) right after the design."""
    inputs = [("--frd", p) for p in frd_paths] + [("--spectra", spectra_path), ("--config", config_path)]
    inputs += [(f"{opt} (its dataset sidecar)", sidecar_path(p)) for opt, p in inputs[:-1]]
    problem = unwritable_reason(out) or same_file_reason(out, inputs)
    if problem is None and report_dir is not None:
        from stagehil.viz.cli import report_dir_problem

        problem = report_dir_problem(report_dir)
        problem = problem and f"--report {report_dir}: {problem}"
    if problem:
        print(f"stagehil design: error: {problem}", file=sys.stderr)
        return 2
    try:
        frds = [FRD.load(p) for p in frd_paths]
        spectra = Spectra.load(spectra_path)
        record = load_scan_record(spectra_path)
        config = load_config(config_path)
        for path in [*frd_paths, spectra_path]:
            check_sidecar(path)
        check_inputs(frds, spectra, config)
        if not quiet:
            print(
                f"design: {config.objective}, band {config.band_hz[0]}-{config.band_hz[1]} Hz, "
                f"{len(frds)} FRD(s), {len(spectra.regions)} regions, axes {', '.join(config.axes)}"
                + (f"; scan record of {record.n} samples" if record is not None else "; no scan record")
            )
        result = design(frds, spectra, config, progress=None if quiet else _progress, record=record)
    except np.linalg.LinAlgError as exc:
        print(f"stagehil design: error: numerical failure ({exc})", file=sys.stderr)
        return 1
    except (DataError, ConfigError, ValueError) as exc:
        print(f"stagehil design: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print("stagehil design: error: out of memory (the input data is too large)", file=sys.stderr)
        return 2
    data = result.to_json()
    try:
        write_json_atomic(out, {**data, "provenance": design_provenance(frd_paths, spectra_path)})
    except OSError as exc:
        print(f"stagehil design: error: {out}: could not write the result ({exc})", file=sys.stderr)
        return 1
    proj = result.ccp.projection
    if proj is not None:
        worst = ", ".join(
            f"{name} {v['ratio']:.4g} x its bound (axis {v['axis']}, {v['f_hz']:.4g} Hz)"
            for name, v in proj.violation.items()
            if v["ratio"] > 1
        )
        print(f"initial filters violate the constraints: {worst}; {proj.note}")
    print("RMS errors over all regions in nm (translations) and nrad (rotations):")
    print(result.table(unit_scale=1e9))
    print(prediction_table(result))
    for name, cert in result.stability.items():
        print(f"stability ({name}): {cert.verdict} - {cert.reason}")
    print(
        f"{result.ccp.status}: {result.ccp.message}; {len(result.ccp.iterations) - 1} iterations, "
        f"{result.elapsed_s:.3f} s -> {out}"
    )
    if report_dir is not None:
        from stagehil.viz.report import ReportInputs, write_report

        cfg = result.config
        report_inputs = ReportInputs(data, frds[0], spectra, v_s=cfg.v_s, v_u=cfg.v_u, scaling=cfg.scaling)
        try:
            written = write_report(report_dir, report_inputs)
        except (OSError, ValueError) as exc:
            print(f"stagehil design: error: --report {report_dir}: {exc}", file=sys.stderr)
            return 1
        print(f"report -> {written['md']}, {written['rrd']} and {len(written) - 2} figures")
    if not result.ok:
        print(f"stagehil design: error: {result.ccp.message}", file=sys.stderr)
        return 1
    if "time-domain acceptance: no candidate" in result.ccp.message:
        print(
            "stagehil design: warning: no designed filter is predicted to lower the measured figure; "
            "the result carries no filter (rho = 0)",
            file=sys.stderr,
        )
    if result.stability["optimized"].verdict != "stable":
        print(
            f"stagehil design: warning: the optimized filters are not certified stable "
            f"({result.stability['optimized'].verdict}); a stage will refuse them",
            file=sys.stderr,
        )
    return 0


def run_export(
    design_path: Path,
    which: str,
    sample_rate_hz: float,
    json_out: Path | None,
    header_out: Path | None,
    band_hz: tuple[float, float],
) -> int:
    """``stagehil filters export``: discretize a designed bank (Tustin, pre-warped) and write it.

    ``sample_rate_hz`` in Hz; ``band_hz`` (Hz) where the discrete/continuous deviation is reported.
    Refuses (exit 2) a bank whose certificate is not ``stable`` or a band above Nyquist."""
    from stagehil import formats
    from stagehil.discrete import discretize, max_relative_deviation

    where = f"stagehil filters export: error: {design_path}"
    lo, hi = band_hz
    if not 0 < lo < hi <= sample_rate_hz / 2:
        print(
            f"stagehil filters export: error: --band {lo} {hi} must satisfy 0 < low < high <= rate / 2 "
            f"= {sample_rate_hz / 2} Hz",
            file=sys.stderr,
        )
        return 2
    outputs = [(opt, p) for opt, p in (("--json", json_out), ("--header", header_out)) if p is not None]
    if len(outputs) == 2 and Path(json_out).resolve() == Path(header_out).resolve():
        print(f"stagehil filters export: error: --json and --header are both {json_out}", file=sys.stderr)
        return 2
    for _, path in outputs:
        problem = unwritable_reason(path) or same_file_reason(path, [("--design", design_path)])
        if problem:
            print(f"stagehil filters export: error: {problem}", file=sys.stderr)
            return 2
    try:
        bank = formats.read_design(load_json_file(design_path), which)
        dbank = discretize(bank, sample_rate_hz)
    except OSError as exc:
        print(f"{where}: {exc.strerror}", file=sys.stderr)
        return 2
    except json.JSONDecodeError as exc:
        print(f"{where}: not JSON ({exc})", file=sys.stderr)
        return 2
    except InputLimitError as exc:
        print(f"stagehil filters export: error: {exc}", file=sys.stderr)
        return 2
    except formats.CertificateMismatchError as exc:
        print(f"{where}: {exc}; not exported", file=sys.stderr)
        return 2
    except formats.UncertifiedBankError as exc:
        print(
            f"{where}: the {which} filters are certified {exc.verdict!r}, not 'stable'; not exported",
            file=sys.stderr,
        )
        return 2
    except ValueError as exc:
        print(f"{where}: not a stagehil design result with filters.{which} ({exc})", file=sys.stderr)
        return 2
    for axis, dev in max_relative_deviation(bank, dbank, band_hz).items():
        print(
            f"{axis}: {len(bank.filters[axis])} sections, max |F_d - F_c| / |F_c| on {lo}-{hi} Hz = {dev:.3g}"
        )
    try:
        if json_out is not None:
            write_json_atomic(json_out, dbank.to_json())
            print(f"coefficients -> {json_out}")
        if header_out is not None:
            write_text_atomic(header_out, dbank.c_header())
            print(f"C header -> {header_out}")
    except OSError as exc:
        print(f"stagehil filters export: error: could not write ({exc})", file=sys.stderr)
        return 1
    return 0
