"""Benchmark: one full FRD + spectra measurement on the simulated stage, over Zenoh on loopback.

Starts ``stagehil stage run`` (free-running, 5 kHz, noise and disturbances on) as a separate process,
then, from this process: the FRD (six orthogonal multisine experiments), the error spectra of an
8-region scan, a design on the measured data (x, z, theta_x, theta_y, 3 resonances each, auto), the
spectra of a new scan with the designed filters installed. Prints the stage time and wall time of
each step and of the FRD + spectra measurement, the FRD's error against the exact sampled open loop
(1-100 Hz) and the normalized Frobenius figure, predicted and measured.

Run: ``python benchmarks/bench_measure.py``.
"""

from __future__ import annotations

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
from stagehil.design.config import AxisConfig, DesignConfig
from stagehil.design.engine import design
from stagehil.design.metrics import fro_integral, scaling
from stagehil.measure.campaign import measure_frd, measure_spectra
from stagehil.measure.client import StageClient
from stagehil.measure.excitation import default_frd_experiments
from stagehil.stage.controller import design_controller
from stagehil.stage.model import load_stage_params, sampled_open_loop


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    port = _port()
    tmp = Path(tempfile.mkdtemp(prefix="stagehil-bench-"))
    env = {**os.environ, "STAGEHIL_CACHE": os.environ.get("STAGEHIL_CACHE", str(tmp / "cache"))}
    stage = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stagehil.cli",
            "stage",
            "run",
            "--id",
            "bench",
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
        env=env,
    )
    try:
        with zenoh.open(bus.zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as session:
            client = StageClient(session, "bench")
            client.wait_alive(60.0)
            frd_m = measure_frd(client, default_frd_experiments())
            spec_m = measure_spectra(client)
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

            config = DesignConfig(
                axes={a: AxisConfig(None, 3, 0.5) for a in ("x", "z", "theta_x", "theta_y")}
            )
            t0 = time.perf_counter()
            result = design([frd], spec_m.spectra, config)
            print(
                f"design on measured data: {result.ccp.status}, {len(result.ccp.iterations) - 1} iterations, "
                f"{time.perf_counter() - t0:.3f} s, certificate {result.stability['optimized'].verdict}"
            )
            after = measure_spectra(client, result.to_json())
            w = scaling(spec_m.spectra.spectra, "rms")
            measured = np.sqrt(
                fro_integral(after.spectra.spectra, w) / fro_integral(spec_m.spectra.spectra, w)
            )
            predicted = np.sqrt(
                result.metrics["optimized"].fro_integral / result.metrics["without"].fro_integral
            )
            print(
                f"normalized Frobenius figure with the optimized filters: measured {100 * measured:.1f} %, "
                f"predicted {100 * predicted:.1f} % (no filter = 100 %)"
            )
            rms0 = np.sqrt(np.mean(spec_m.rms**2, axis=1))
            rms1 = np.sqrt(np.mean(after.rms**2, axis=1))
            print("RMS over regions (nm / nrad, detrended windows), without -> optimized:")
            print(
                "  "
                + ", ".join(
                    f"{a} {1e9 * r0:.1f} -> {1e9 * r1:.1f}"
                    for a, r0, r1 in zip(frd.axes, rms0, rms1, strict=True)
                )
            )
            client.close()
    finally:
        stage.send_signal(signal.SIGTERM)
        stage.wait(10)


if __name__ == "__main__":
    main()
