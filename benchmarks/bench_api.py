"""Benchmark: the REST design service (``stagehil api serve``, uvicorn on loopback, real SQLite).

Starts the server as a separate process with ``--workers W`` in a temporary data directory,
uploads the journal-sized 6-DOF case (``stagehil.examples.six_dof_data``, 3 resonances chosen
automatically on x, z, theta_x, theta_y, as ``bench_design.py``) and prints:

- design-job latency, submit to done, over sequential jobs: as the client sees it (polling the
  job every 5 ms), as the server records it (``finished - created``), and the engine's own time
  (``engine_s``, the same ``elapsed_s`` as ``stagehil design``): the difference is the service's cost;
- throughput (jobs/s) with 1, 2 and 4 concurrent clients, each submitting a job and waiting for
  it, in a loop;
- ``GET /designs/{id}`` latency (p50, p99, max) while every worker runs a long design job.

Run: ``python benchmarks/bench_api.py [--workers 2] [--jobs 8]``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from stagehil.axes import AXES
from stagehil.examples import six_dof_data

CONFIG = {"axes": {a: {"resonances_hz": "auto", "n_resonances": 3} for a in ("x", "z", "theta_x", "theta_y")}}
SLOW_CONFIG = {  # ~50 iterations: keeps a worker busy for seconds
    "design": {"objective": "row-l1", "v_u": 3.0, "tolerance": 1.0000001, "max_iterations": 400},
    "axes": {a: {"resonances_hz": "auto", "n_resonances": 5} for a in AXES},
}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(data: Path, workers: int) -> tuple[subprocess.Popen, str]:
    port = _port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "stagehil.cli", "api", "serve", "--port", str(port), "--data", str(data),
         "--workers", str(workers)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc, f"http://127.0.0.1:{port}"
        except OSError:
            if proc.poll() is not None:
                raise RuntimeError("stagehil api serve exited") from None
            time.sleep(0.1)
    raise RuntimeError("stagehil api serve did not start")


def _run_job(client: httpx.Client, body: dict, poll_s: float = 0.005) -> tuple[float, dict]:
    """Submit a job and poll until it is finished: (client-side seconds, final job)."""
    t0 = time.perf_counter()
    job = client.post("/designs", json=body).json()
    while job["state"] in ("queued", "running"):
        time.sleep(poll_s)
        job = client.get(f"/designs/{job['id']}").json()
    if job["state"] != "done":
        raise RuntimeError(f"job {job['id']} {job['state']}: {job['error']}")
    return time.perf_counter() - t0, job


def main(workers: int = 2, jobs: int = 8) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="stagehil-bench-api-"))
    frd, spectra = six_dof_data()
    frd.save(tmp / "frd6.npz")
    spectra.save(tmp / "spectra6.npz")
    proc, base = _start(tmp / "data", workers)
    try:
        with httpx.Client(base_url=base, timeout=120) as client:
            ids = {}
            for name in ("frd6.npz", "spectra6.npz"):
                with open(tmp / name, "rb") as fh:
                    ids[name] = client.post("/datasets", files={"file": (name, fh)}).json()["id"]
            body = {"frd": [ids["frd6.npz"]], "spectra": ids["spectra6.npz"], "config": CONFIG}
            for _ in range(workers):  # warm-up: every worker has imported the engine and run once
                _run_job(client, body)

            client_s, server_s, engine_s = [], [], []
            for _ in range(jobs):
                t, job = _run_job(client, body)
                client_s.append(t)
                server_s.append(job["finished"] - job["created"])
                engine_s.append(job["engine_s"])
            overhead = np.subtract(server_s, engine_s)
            print(
                f"6-DOF design job (n_f = {spectra.n_f} lines, {frd.n_f} FRD points, 12 resonances), "
                f"{workers} workers, {jobs} sequential jobs, medians:"
            )
            print(
                f"  submit -> done: client {1e3 * statistics.median(client_s):.1f} ms "
                f"(polling every 5 ms), server {1e3 * statistics.median(server_s):.1f} ms; "
                f"engine's own time {1e3 * statistics.median(engine_s):.1f} ms; "
                f"service overhead (server - engine) {1e3 * statistics.median(overhead):.1f} ms"
            )

            for n_clients in (1, 2, 4):
                per_client = max(2, jobs // n_clients)

                def loop(per_client=per_client) -> None:
                    with httpx.Client(base_url=base, timeout=120) as c:
                        for _ in range(per_client):
                            _run_job(c, body, poll_s=0.01)

                threads = [threading.Thread(target=loop) for _ in range(n_clients)]
                t0 = time.perf_counter()
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                wall = time.perf_counter() - t0
                total = per_client * n_clients
                rate = total / wall
                print(f"  throughput, {n_clients} concurrent client(s): {rate:.2f} jobs/s ({total} jobs)")

            slow = {"frd": body["frd"], "spectra": body["spectra"], "config": SLOW_CONFIG}
            busy = [client.post("/designs", json=slow).json()["id"] for _ in range(workers)]
            while sum(client.get(f"/designs/{j}").json()["state"] == "running" for j in busy) < workers:
                time.sleep(0.05)
            latencies, running_after = [], 0
            t_end = time.perf_counter() + 3.0
            while time.perf_counter() < t_end:
                t0 = time.perf_counter()
                r = client.get(f"/designs/{busy[0]}")
                latencies.append(time.perf_counter() - t0)
                r.raise_for_status()
            running_after = sum(client.get(f"/designs/{j}").json()["state"] == "running" for j in busy)
            ms = 1e3 * np.array(latencies)
            print(
                f"  GET /designs/{{id}} while {workers} workers run long jobs ({running_after} still running "
                f"after): p50 {np.percentile(ms, 50):.1f} ms, p99 {np.percentile(ms, 99):.1f} ms, "
                f"max {ms.max():.1f} ms over {ms.size} requests"
            )
            for j in busy:
                client.delete(f"/designs/{j}")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--jobs", type=int, default=8)
    args = parser.parse_args()
    main(args.workers, args.jobs)
