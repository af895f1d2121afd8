"""Benchmark: the bus at 10 kHz with 1, 4 and 16 subscribers, free-running and paced.

Starts ``stagehil stage run --rate 10000`` (free-running, then ``--paced``) as a separate process
and N copies of the README's example subscriber (``examples/bus_subscriber.py``, separate
processes, all fast), runs one excitation experiment of ``--seconds`` of stage time and prints, per
subscriber, the throughput (samples received per wall second, between its first and last batch),
the loss (batches missing from its ``seq`` sequence or the end record's count) and the latency
(arrival minus the batch's ``wall_time``) p50/p99; finally how long after a SIGSTOP the stage's
liveliness token disappears (the bus lease).

Run: ``python benchmarks/bench_bus.py [--seconds 5] [--subscribers 1 4 16]``. On a loaded machine
the figures are pessimistic (every subscriber is a Python process on the same cores as the stage).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import zenoh
from stagehil import bus
from zenoh_helpers import REPO, client_session, free_port, multisine_spec, query, wait_alive

RATE = 10000.0
EXAMPLE = REPO / "examples" / "bus_subscriber.py"


def _run(paced: bool, counts: list[int], seconds: int) -> None:
    port = free_port()
    args = ["stage", "run", "--id", "bench", "--rate", str(RATE), "--listen", f"tcp/127.0.0.1:{port}"]
    stage = subprocess.Popen(
        [sys.executable, "-m", "stagehil.cli", *args, *(["--paced"] if paced else [])],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
    )
    mode = "paced" if paced else "free-running"
    try:
        with client_session(port) as session:
            wait_alive(session, bus.stage_key("bench"), timeout=120)
            for n in counts:
                subs = [
                    subprocess.Popen(
                        [
                            sys.executable,
                            str(EXAMPLE),
                            "--connect",
                            f"tcp/127.0.0.1:{port}",
                            "--stage",
                            "bench",
                        ],
                        stdout=subprocess.PIPE,
                        text=True,
                    )
                    for _ in range(n)
                ]
                for sub in subs:
                    if sub.stdout.readline().strip() != "ready":
                        raise RuntimeError("a subscriber did not start")
                reply = query(
                    session, bus.stage_cmd_key("bench", "excite"), {"spec": multisine_spec(seconds, RATE)}
                )
                if not reply.get("ok"):
                    raise RuntimeError(reply)
                results = [
                    json.loads(sub.communicate(timeout=300)[0].strip().splitlines()[-1]) for sub in subs
                ]
                history = query(session, bus.stage_cmd_key("bench", "status"))["history"][-1]
                print(
                    f"{mode}, {n} subscriber(s), {seconds} s of stage time: the stage took "
                    f"{history['wall_s']:.2f} s wall ({seconds / history['wall_s']:.1f}x real time)"
                )
                print(f"  {'sub':>3} {'samples/s':>10} {'lost':>5} {'p50 ms':>8} {'p99 ms':>8}")
                for i, r in enumerate(results):
                    expected = (r["record"] or {}).get("batches", seconds * 100)
                    lost = max(r["seq_gaps"], expected - r["batches"])
                    rate = r["samples"] / r["wall_s"] if r["wall_s"] > 0 else float("nan")
                    p50, p99 = r["latency_p50_ms"], r["latency_p99_ms"]
                    told = "  (told: link lost)" if r["lost_link"] else ""
                    print(f"  {i:>3} {rate:>10.0f} {lost:>5d} {p50:>8.1f} {p99:>8.1f}{told}")
            if paced:  # last: how long a stopped (SIGSTOP) stage's token outlives it
                gone: list[float] = []
                token = session.liveliness().declare_subscriber(
                    bus.stage_key("bench"),
                    lambda s: gone.append(time.monotonic()) if s.kind == zenoh.SampleKind.DELETE else None,
                )
                time.sleep(1.0)
                stage.send_signal(signal.SIGSTOP)
                stopped = time.monotonic()
                while not gone and time.monotonic() - stopped < 30:
                    time.sleep(0.01)
                stage.send_signal(signal.SIGCONT)
                token.undeclare()
                after = f"{gone[0] - stopped:.2f} s" if gone else "more than 30 s"
                lease = f"lease {bus.LEASE_MS} ms"
                print(f"a stopped stage (SIGSTOP): its liveliness token was gone after {after} ({lease})")
    finally:
        stage.send_signal(signal.SIGTERM)
        try:
            stage.wait(10)
        except subprocess.TimeoutExpired:
            stage.kill()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=5, help="stage time per experiment (s)")
    ap.add_argument("--subscribers", type=int, nargs="+", default=[1, 4, 16])
    args = ap.parse_args()
    print(f"bus benchmark: {RATE:g} Hz, 10 ms batches, {os.cpu_count()} cores")
    for paced in (False, True):
        _run(paced, args.subscribers, args.seconds)


if __name__ == "__main__":
    main()
