"""Benchmark: FRD + spectra measurement on the simulated stage over Zenoh on loopback, and the
measured effect of designs made from it: measured figure against both predictions.

Per seed (``--seeds``, default 0): starts ``stagehil stage run --seed S`` (free-running, 5 kHz, noise
and disturbances on) as a separate process, then, from this process: the FRD (six orthogonal
multisine experiments), the error spectra (and record) of an 8-region scan, a design on the
measured data (band 1-20 Hz, 3 resonances per axis, ``auto``) for 4 axes (x, z, theta_x, theta_y)
and for all 6, and a scan with each design's filters installed. Prints, for the first seed, the stage
and wall time of each step and the FRD's error against the exact sampled open loop; then a table
per seed and design of the normalized Frobenius figure (no filter = 100 %): measured, time-domain
predicted, steady-state predicted; and the mean and worst over seeds.

Run: ``python benchmarks/bench_measure.py [--seeds 0 7 11 42 3]``.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh
from stagehil import bus
from stagehil.axes import AXES
from stagehil.design.config import AxisConfig, DesignConfig
from stagehil.design.engine import design
from stagehil.measure.campaign import measure_frd, measure_spectra
from stagehil.measure.client import StageClient
from stagehil.measure.excitation import default_frd_experiments
from stagehil.stage.controller import design_controller
from stagehil.stage.model import load_stage_params, sampled_open_loop


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


DESIGNS = {"4 axes": ("x", "z", "theta_x", "theta_y"), "6 axes": AXES}


def _start_stage(port: int, seed: int, env: dict) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "stagehil.cli", "stage", "run", "--id", "bench", "--seed", str(seed)]
    cmd += ["--listen", f"tcp/127.0.0.1:{port}"]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=env)


def run_seed(seed: int, env: dict, verbose: bool) -> list[tuple[str, dict]]:
    """Measure, design and verify on a fresh stage with ``seed``; returns ``[(design, comparison)]``."""
    port = _port()
    stage = _start_stage(port, seed, env)
    rows = []
    try:
        with zenoh.open(bus.zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as session:
            client = StageClient(session, "bench")
            try:
                client.wait_alive(60.0)
                frd_m = measure_frd(client, default_frd_experiments())
                spec_m = measure_spectra(client)
                if verbose:
                    _print_measurement(frd_m, spec_m)
                frd = frd_m.estimate.frd
                for name, axes in DESIGNS.items():
                    config = DesignConfig(axes={a: AxisConfig(None, 3, 0.5) for a in axes})
                    t0 = time.perf_counter()
                    result = design([frd], spec_m.spectra, config, record=spec_m.record)
                    elapsed = time.perf_counter() - t0
                    after = measure_spectra(client, result.to_json())
                    comparison = after.comparison
                    assert comparison is not None and "error" not in comparison, comparison
                    comparison["design_s"] = elapsed
                    comparison["verdict"] = result.stability["optimized"].verdict
                    rows.append((name, comparison))
            finally:
                client.close()
    finally:
        stage.send_signal(signal.SIGTERM)
        stage.wait(10)
    return rows


def _print_measurement(frd_m, spec_m) -> None:
    total_stage, total_wall = frd_m.stage_s + spec_m.stage_s, frd_m.wall_s + spec_m.wall_s
    print(
        f"FRD: {len(frd_m.experiments)} experiments, {frd_m.estimate.frd.n_f} lines, "
        f"{frd_m.stage_s:.1f} s stage time, {frd_m.wall_s:.2f} s wall"
    )
    print(f"spectra: 8-region scan, {spec_m.stage_s:.1f} s stage time, {spec_m.wall_s:.2f} s wall")
    print(
        f"FRD + spectra measurement: {total_stage:.1f} s stage time, {total_wall:.2f} s wall "
        f"({total_stage / total_wall:.1f}x real time)"
    )
    frd = frd_m.estimate.frd
    params = load_stage_params()
    G = sampled_open_loop(params, frd.freq_hz, 5000.0, design_controller(params, 5000.0))
    band = (frd.freq_hz >= 1.0) & (frd.freq_hz <= 100.0)
    diag = np.abs(frd.response[band][:, range(6), range(6)] - G[band][:, range(6), range(6)])
    rel = diag / np.abs(G[band][:, range(6), range(6)])
    print(
        f"FRD vs exact sampled G, diagonal, 1-100 Hz: median {100 * np.median(rel):.3f} %, "
        f"95th percentile {100 * np.percentile(rel, 95):.3f} %"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="stage seeds (floor phases, noise)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="stagehil-bench-"))
    env = {**os.environ, "STAGEHIL_CACHE": os.environ.get("STAGEHIL_CACHE", str(tmp / "cache"))}
    print("normalized Frobenius figure with the optimized filters, band 1-20 Hz, 3 resonances/axis (auto),")
    print("no filter = 100 %: measured, time-domain predicted, steady-state predicted")
    results: dict[str, list[dict]] = {name: [] for name in DESIGNS}
    for i, seed in enumerate(args.seeds):
        for name, c in run_seed(seed, env, verbose=i == 0):
            results[name].append(c)
            m, td, ss = (c[k]["figure_pct"] for k in ("measured", "time_domain", "steady_state"))
            print(
                f"seed {seed:4d}  {name}: measured {m:6.1f} %  time domain {td:6.1f} %  "
                f"steady state {ss:6.1f} %"
                f"  (measured - time domain {m - td:+5.1f}; design {c['design_s']:.1f} s, {c['verdict']})",
                flush=True,
            )
    for name, cs in results.items():
        m = np.array([c["measured"]["figure_pct"] for c in cs])
        td = np.array([c["time_domain"]["figure_pct"] for c in cs])
        ss = np.array([c["steady_state"]["figure_pct"] for c in cs])
        print(
            f"{name}, {len(cs)} seeds: measured mean {m.mean():.1f} %, worst {m.max():.1f} %; "
            f"|measured - time domain| max {np.max(np.abs(m - td)):.1f} points; "
            f"|measured - steady state| max {np.max(np.abs(m - ss)):.1f} points"
        )


if __name__ == "__main__":
    main()
