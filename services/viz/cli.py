"""``stagehil report`` and ``stagehil viz record``: argument checking and error messages; the work is
in :mod:`stagehil.viz.report` and :mod:`stagehil.viz.recorder`."""

from __future__ import annotations

import json
import os
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from stagehil.datafile import DataError
from stagehil.safefile import load_json_file, unwritable_reason

if TYPE_CHECKING:
    import zenoh


def _error(command: str, message: object, code: int) -> int:
    print(f"stagehil {command}: error: {message}", file=sys.stderr)
    return code


def read_frd_std(path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
    """The optional per-line standard error ``std`` (n_f, n_y, n_u) stored beside ``response`` in an
    FRD ``.npz``; None if the file has none."""
    if path.suffix.lower() != ".npz":
        return None
    with np.load(path, allow_pickle=False) as data:
        if "std" not in data.files:
            return None
        std = np.asarray(data["std"], dtype=float)
    if std.shape != shape or np.any(~np.isfinite(std)) or np.any(std < 0):
        raise DataError(
            f"{path}: 'std' must be finite, >= 0 and of the response's shape {shape}, got {std.shape}"
        )
    return std


def report_dir_problem(out: Path) -> str | None:
    """None if ``out`` can hold a report (an existing directory, or a new one in an existing one)."""
    if out.is_symlink():
        return "is a symbolic link; refusing to write through it"
    if out.exists() and not out.is_dir():
        return "exists and is not a directory"
    return unwritable_reason(out / "report.md") if out.is_dir() else unwritable_reason(out)


def exact_open_loop(freq_hz: np.ndarray, axes: tuple[str, ...], rate_hz: float) -> np.ndarray:
    """The exact sampled open loop ``G(e^{jwT})`` of the simulated stage (``stage_fmu/stage.toml``,
    the default controllers at ``rate_hz``) on ``freq_hz`` for ``axes``, (n_f, n, n)."""
    from stagehil.axes import AXES
    from stagehil.stage.controller import design_controller
    from stagehil.stage.model import load_stage_params, sampled_open_loop

    params = load_stage_params()
    G = sampled_open_loop(params, freq_hz, rate_hz, design_controller(params, rate_hz))
    idx = [AXES.index(a) for a in axes]
    return G[:, idx][:, :, idx]


def run_report(
    design: Path,
    out: Path,
    frd_path: Path | None = None,
    spectra_path: Path | None = None,
    after_path: Path | None = None,
    config_path: Path | None = None,
    stage_rate_hz: float | None = None,
) -> int:
    """``stagehil report``: 0 written, 2 bad input (the message names the file and what is wrong)."""
    from stagehil.design.config import ConfigError, DesignConfig, load_config
    from stagehil.frd import FRD
    from stagehil.spectra import Spectra
    from stagehil.viz.analysis import design_summary
    from stagehil.viz.report import ReportInputs, write_report

    cmd = "report"
    problem = report_dir_problem(out)
    if problem:
        return _error(cmd, f"--out {out}: {problem}", 2)
    if after_path is not None and spectra_path is None:
        return _error(cmd, "--after needs --spectra (the scan without filters it is compared with)", 2)
    if stage_rate_hz is not None and not (np.isfinite(stage_rate_hz) and stage_rate_hz > 0):
        return _error(cmd, f"--stage-rate must be > 0 Hz, got {stage_rate_hz}", 2)
    try:
        result = load_json_file(design)
    except OSError as exc:
        return _error(cmd, f"--design {design}: {exc.strerror or exc}", 2)
    except json.JSONDecodeError as exc:
        return _error(cmd, f"--design {design}: not JSON ({exc})", 2)
    except ValueError as exc:  # too large, nested too deeply, not UTF-8 (the message names the file)
        return _error(cmd, f"--design: {exc}", 2)
    try:
        design_summary(result)
    except ValueError as exc:
        return _error(cmd, f"--design {design}: {exc}", 2)
    try:
        if config_path is not None:
            config = load_config(config_path)
            v_s, v_u, scaling = config.v_s, config.v_u, config.scaling
        else:  # the design defaults
            fields = DesignConfig.__dataclass_fields__
            v_s, v_u, scaling = fields["v_s"].default, fields["v_u"].default, fields["scaling"].default
        frd = FRD.load(frd_path) if frd_path is not None else None
        std = read_frd_std(Path(frd_path), frd.response.shape) if frd is not None else None
        exact = None
        if stage_rate_hz is not None:
            if frd is None:
                return _error(cmd, "--stage-rate needs --frd (the exact G is drawn over the measured one)", 2)
            exact = exact_open_loop(frd.freq_hz, frd.axes, stage_rate_hz)
        spectra = Spectra.load(spectra_path) if spectra_path is not None else None
        after = Spectra.load(after_path) if after_path is not None else None
        inputs = ReportInputs(result, frd, spectra, after, std, exact, v_s, v_u, scaling)
    except (DataError, ConfigError, ValueError) as exc:  # the messages name the file
        return _error(cmd, exc, 2)
    except OSError as exc:
        return _error(cmd, f"{exc.filename or ''}: {exc.strerror or exc}", 2)
    try:
        written = write_report(out, inputs)
    except ValueError as exc:  # inputs that do not fit together (axes, grids); the message names them
        return _error(cmd, exc, 2)
    except OSError as exc:
        return _error(cmd, f"--out {out}: {exc}", 1)
    if config_path is None and frd is not None:
        print(f"sensitivity bounds drawn with the default v_s = {v_s:.6g} (pass --config for the design's)")
    for name, path in written.items():
        print(f"{name}: {path}")
    return 0


def next_free_recording(out: Path) -> Path:
    """``out`` if nothing is there, else ``<stem>-2.rrd``, ``<stem>-3.rrd``, ... (the first free)."""
    k, path = 1, out
    while path.is_symlink() or path.exists():
        k += 1
        path = out.with_name(f"{out.stem}-{k}{out.suffix}")
    return path


def run_record(
    stage: str,
    out: Path,
    zenoh_config: zenoh.Config,
    serve_port: int | None,
    experiments: int | None,
    stop: threading.Event,
    nice: int = 10,
) -> int:
    """``stagehil viz record``: 0 when stopped (SIGINT/SIGTERM or ``experiments`` records), 2 bad
    input, 1 failure (the gRPC server or Zenoh could not start). The process lowers its own CPU
    priority by ``nice`` (it only observes; a stage on the same machine keeps its speed)."""
    import zenoh
    from stagehil.viz.recorder import record

    cmd = "viz record"
    if out.suffix != ".rrd":
        return _error(cmd, f"--out {out}: a recording is written as .rrd", 2)
    if out.parent.is_symlink():
        return _error(cmd, f"--out {out}: its directory is a symbolic link; refusing to write through it", 2)
    if not out.parent.exists():  # a fresh data volume: the recordings directory is ours to make
        try:
            out.parent.mkdir(parents=True)
        except OSError as exc:
            return _error(cmd, f"--out {out}: cannot create its directory ({exc.strerror or exc})", 2)
    out = next_free_recording(out)  # a restarted recorder never overwrites the previous recording
    problem = unwritable_reason(out)
    if problem:
        return _error(cmd, f"--out {out}: {problem}", 2)
    if serve_port is not None and not 0 < serve_port < 65536:
        return _error(cmd, f"--serve-port must be in 1..65535, got {serve_port}", 2)
    if experiments is not None and experiments < 1:
        return _error(cmd, f"--experiments must be >= 1, got {experiments}", 2)

    if nice and hasattr(os, "nice"):
        os.nice(nice)  # an observer: on a shared machine the stage keeps the CPU, the FIFO absorbs bursts

    def ready(url: str | None, alive: bool) -> None:
        where = f"; viewer: rerun --connect {url}" if url else ""
        print(f"recording stage {stage} -> {out}{where}", flush=True)
        if not alive:
            print(
                f"stagehil {cmd}: warning: stage {stage} is not visible on the bus yet; waiting for it",
                file=sys.stderr,
                flush=True,
            )

    try:
        stats = record(
            stage, out, zenoh_config, stop, serve_port=serve_port, experiments=experiments, on_ready=ready
        )
    except zenoh.ZError as exc:
        return _error(cmd, f"zenoh: {exc}", 1)
    except OSError as exc:
        return _error(cmd, exc, 1)
    names = f" ({', '.join(stats.experiments)})" if stats.experiments else ""
    print(
        f"recorded {stats.samples} samples in {stats.batches} batches, {stats.records} experiment(s){names}; "
        f"{stats.lost_batches} batch(es) lost, {stats.undecodable} undecodable -> {out}",
        flush=True,
    )
    return 0
