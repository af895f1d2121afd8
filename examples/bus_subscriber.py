"""A subscriber to a stagehil stage's signals, written as a third party would: only zenoh and numpy.

    python examples/bus_subscriber.py --connect tcp/127.0.0.1:7447 --stage s1 [--delay-ms 20]

It prints ``ready`` once it follows the stage, collects the batches of the next experiment, and
when the experiment's end record arrives (or it is told it lost the link: the stage's liveliness
token disappeared) prints one JSON line: batches and samples received, ``seq`` gaps, the end
record, ``lost_link``, the time from the first to the last batch (``wall_s``), and the latency
(arrival minus the batch's ``wall_time``) p50/p99 in ms.

The pattern that keeps every subscriber whole: samples go into a Zenoh FIFO channel
(``zenoh.handlers.FifoChannel``) and are handled here, on the application's thread, never in a
callback on Zenoh's receive path. ``--delay-ms`` makes it a slow subscriber (sleeps per batch).
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np
import zenoh


def config(connect: list[str]) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    cfg.insert_json5("transport/link/tx/lease", "2000")  # the stage notices within 2 s if we die
    return cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", required=True, help="zenoh endpoint of the stage")
    ap.add_argument("--stage", required=True, help="stage id")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="time spent per batch (a slow subscriber)")
    ap.add_argument("--timeout", type=float, default=120.0, help="give up after this many seconds")
    ap.add_argument(
        "--ring",
        type=int,
        default=0,
        metavar="N",
        help="keep only the newest N samples (zenoh.handlers.RingChannel): a slow subscriber then drops "
        "the oldest itself (seq gaps) instead of lagging behind",
    )
    args = ap.parse_args()
    stage = f"stagehil/stage/{args.stage}"

    lost = threading.Event()  # the stage's liveliness token disappeared: our link to it is lost
    seen = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:  # tiny and non-blocking: fine as a callback
        (lost if sample.kind == zenoh.SampleKind.DELETE else seen).set()

    with zenoh.open(config(args.connect)) as session:
        token = session.liveliness().declare_subscriber(stage, on_token, history=True)
        handler = zenoh.handlers.RingChannel(args.ring) if args.ring else zenoh.handlers.FifoChannel(1024)
        sub = session.declare_subscriber(f"{stage}/*", handler)
        if not seen.wait(30):
            raise SystemExit(f"stage {args.stage} not found")
        print("ready", flush=True)
        seqs, latencies, samples, record, experiment = [], [], 0, None, None
        first = last = None  # arrival (wall clock, s) of the first and the last batch
        stamped = 0  # batches with a Zenoh timestamp (sample.timestamp, set by the stage)
        deadline = time.monotonic() + args.timeout
        while record is None and not lost.is_set() and time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.001)
                continue
            arrived = time.time()
            if str(sample.key_expr).endswith("/experiments"):
                rec = json.loads(sample.payload.to_bytes())
                if rec["experiment"] == experiment:
                    record = rec
                continue
            meta = json.loads(sample.attachment.to_bytes())
            if experiment is None:
                experiment = meta["experiment"]
            elif meta["experiment"] != experiment:
                continue
            data = np.frombuffer(sample.payload.to_bytes(), "<f8").reshape(meta["rows"], len(meta["columns"]))
            samples += data.shape[0]
            seqs.append(meta["seq"])
            latencies.append(arrived - meta["wall_time"])
            first, last = first or arrived, arrived
            stamped += sample.timestamp is not None
            if args.delay_ms:
                time.sleep(args.delay_ms / 1000.0)
        sub.undeclare()
        token.undeclare()
    lat_ms = 1000.0 * np.array(latencies) if latencies else np.array([np.nan])
    print(
        json.dumps(
            {
                "experiment": experiment,
                "batches": len(seqs),
                "samples": samples,
                "seq_gaps": int(np.sum(np.diff(seqs) - 1)) if len(seqs) > 1 else 0,
                "record": record,
                "lost_link": lost.is_set(),
                "wall_s": (last - first) if first is not None else 0.0,
                "timestamped": stamped,
                "latency_p50_ms": float(np.percentile(lat_ms, 50)),
                "latency_p99_ms": float(np.percentile(lat_ms, 99)),
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    main()
