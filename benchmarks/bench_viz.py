"""Cost of the live rerun recorder (stagehil.viz.recorder) and its effect on a free-running stage.

Usage: ``python benchmarks/bench_viz.py [--seconds S] [--repeat N] [--scans K] [--rate HZ]``

1. In-process: ``--seconds`` of synthetic stage data at ``--rate`` (10 kHz) in 10 ms batches, encoded
   as on the bus, fed through the recorder into an ``.rrd`` file; prints the CPU time of the whole
   process (Python and rerun's encoder threads) and the wall time per second of stage data.
2. Processes: a stage (``stagehil stage run``, free-running at ``--rate``) runs the 8-region scan
   ``--scans`` times in a row, with nobody subscribed to its signals and with ``stagehil viz record``
   attached (alternating, ``--repeat`` times each); prints the real-time factor (stage time / wall
   time from the first command to the last end-of-experiment record) of each, and the slowdown of
   the medians (the machine's load makes single runs noisy).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from stagehil import bus
from stagehil.viz.recorder import StageRecorder
from stagehil.viz.rrd import new_recording


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def recorder_cost(seconds: float, rate: float, directory: Path) -> tuple[float, float]:
    """(CPU s, wall s) per second of stage data for the in-process recorder."""
    rows = round(0.01 * rate)
    n = round(seconds * rate / rows)
    rng = np.random.default_rng(0)
    messages = []
    for s in range(n):
        data = rng.normal(size=(rows, len(bus.COLUMNS)))
        data[:, 0] = (s * rows + np.arange(rows)) / rate
        data[:, -2] = (s // 100) % 9
        data[:, -1] = (s // 37) % 6
        messages.append(bus.encode_signals(bus.SignalBatch("b1", s, "bench", data)))
    key = bus.signals_key("b1")
    rec = new_recording()
    rec.save(directory / "cost.rrd")
    c0, w0 = time.process_time(), time.perf_counter()
    recorder = StageRecorder(rec, "b1")
    for payload, attachment in messages:
        recorder.ingest(key, payload, attachment)
    recorder.flush()
    rec.flush()
    rec.disconnect()
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return cpu / seconds, wall / seconds


def _scan(session: zenoh.Session, stage: str, name: str, timeout: float = 900.0) -> tuple[float, float]:
    """Run the scan; (stage s, wall s from the command to the end record)."""
    done = threading.Event()

    def on_record(sample: zenoh.Sample) -> None:
        if bus.decode_experiment_record(sample.payload.to_bytes())["experiment"] == name:
            done.set()

    sub = session.declare_subscriber(bus.experiments_key(stage), on_record)
    try:
        t0 = time.perf_counter()
        replies = list(
            session.get(
                bus.stage_cmd_key(stage, "scan"), payload=bus.encode_json({"experiment": name}), timeout=30.0
            )
        )
        reply = next(bus.decode_json(r.ok.payload.to_bytes()) for r in replies if r.ok is not None)
        if not reply.get("ok"):
            raise RuntimeError(f"scan refused: {reply}")
        if not done.wait(timeout):
            raise RuntimeError(f"no end record of {name} within {timeout} s")
        return float(reply["stage_s"]), time.perf_counter() - t0
    finally:
        sub.undeclare()


def _wait_port(port: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"nothing listens on {port}")


def _wait_line(path: Path, text: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in path.read_text():
            return
        if proc.poll() is not None:
            raise RuntimeError(f"recorder exited: {path.read_text()}")
        time.sleep(0.1)
    raise RuntimeError(f"recorder not ready: {path.read_text()}")


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _reap(proc: subprocess.Popen, timeout: float = 60.0) -> float:
    """Wait for ``proc`` (SIGTERM after ``timeout``); its total CPU seconds from the kernel's rusage."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pid, _, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = 0
            return usage.ru_utime + usage.ru_stime
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, _, usage = os.wait4(proc.pid, 0)
    proc.returncode = 0
    return usage.ru_utime + usage.ru_stime


def stage_rtf(
    rate: float, repeat: int, scans: int, directory: Path
) -> tuple[dict[str, list[float]], list[float]]:
    port = _free_port()
    cli = [sys.executable, "-m", "stagehil.cli"]
    stage = subprocess.Popen(
        [*cli, "stage", "run", "--id", "b1", "--rate", str(rate), "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    results: dict[str, list[float]] = {"without recorder": [], "with recorder": []}
    costs: list[float] = []  # recorder process CPU s per stage s
    try:
        _wait_port(port, stage)
        with zenoh.open(bus.zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as session:
            time.sleep(1.0)
            for r in range(repeat):
                for label in ("without recorder", "with recorder"):
                    recorder = None
                    if label == "with recorder":
                        log = directory / f"record{r}.log"
                        with open(log, "w") as f:
                            recorder = subprocess.Popen(
                                [
                                    *cli,
                                    "viz",
                                    "record",
                                    "--stage",
                                    "b1",
                                    "--connect",
                                    f"tcp/127.0.0.1:{port}",
                                    "--out",
                                    str(directory / f"run{r}.rrd"),
                                    "--experiments",
                                    str(scans),
                                ],
                                stdout=f,
                                stderr=subprocess.STDOUT,
                            )
                        _wait_line(log, "recording stage b1", recorder)
                        time.sleep(0.5)
                        cpu0 = _cpu_s(recorder.pid)
                    stage_s = wall_s = 0.0
                    for k in range(scans):
                        dt_stage, dt_wall = _scan(session, "b1", f"bench-{r}-{k}-{label.split()[0]}")
                        stage_s, wall_s = stage_s + dt_stage, wall_s + dt_wall
                    results[label].append(stage_s / wall_s)
                    if recorder is not None:  # it exits after the last end record
                        cpu = _reap(recorder) - cpu0
                        costs.append(cpu / stage_s)
                        summary = [ln for ln in log.read_text().splitlines() if ln.startswith("recorded")]
                        print(f"    recorder: {summary[-1] if summary else log.read_text()[-300:]}")
                        per_s = 1e3 * cpu / stage_s
                        print(
                            f"    recorder process: {cpu:.2f} s CPU ({per_s:.1f} ms per second of stage data)"
                        )
                    print(
                        f"  run {r + 1} {label:16s}: {stage_s:.1f} s stage in {wall_s:.2f} s wall, "
                        f"{stage_s / wall_s:.2f}x real time",
                        flush=True,
                    )
    finally:
        stage.send_signal(signal.SIGTERM)
        try:
            stage.wait(30)
        except subprocess.TimeoutExpired:
            stage.kill()
    return results, costs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="stage seconds of the in-process run")
    ap.add_argument("--repeat", type=int, default=5, help="measurements with and without the recorder")
    ap.add_argument("--scans", type=int, default=2, help="8-region scans per measurement")
    ap.add_argument("--rate", type=float, default=10_000.0, help="stage loop rate (Hz)")
    args = ap.parse_args()
    print(f"pid {os.getpid()}, {os.cpu_count()} cores; wall-clock figures depend on the machine's load")
    with tempfile.TemporaryDirectory(prefix="bench-viz-") as tmp:
        directory = Path(tmp)
        best = min(recorder_cost(args.seconds, args.rate, directory) for _ in range(2))
        print(
            f"recorder, in-process: {1e3 * best[0]:.1f} ms CPU and {1e3 * best[1]:.1f} ms wall per second of "
            f"{args.rate / 1e3:g} kHz stage data ({100 * best[0]:.1f} % of one core)"
        )
        rtf, costs = stage_rtf(args.rate, args.repeat, args.scans, directory)
    print(
        f"recorder process (Zenoh, decoding, rerun), live: {1e3 * float(np.median(costs)):.1f} ms CPU per "
        f"second of {args.rate / 1e3:g} kHz stage data (median of {len(costs)})"
    )
    without, with_ = (float(np.median(rtf[k])) for k in ("without recorder", "with recorder"))
    best_without, best_with = max(rtf["without recorder"]), max(rtf["with recorder"])
    print(
        f"free-running stage at {args.rate / 1e3:g} kHz, {args.scans} x 8-region scan, "
        f"median of {args.repeat} (best): {without:.2f}x ({best_without:.2f}x) real time without the "
        f"recorder, {with_:.2f}x ({best_with:.2f}x) with it attached: "
        f"{100 * (1 - with_ / without):.1f} % slower"
    )


if __name__ == "__main__":
    main()
