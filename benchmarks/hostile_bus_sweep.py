"""Send every hostile Zenoh command of the generator (tests/hostile_bus.py) to one in-process stage
(real FMU) and measurement service over loopback Zenoh, and print the tally: cases per category and
outcome, problems by kind (hangs, tracebacks, vague errors, silent acceptances, files outside the
data directory, memory), the slowest reply and the process's peak memory.

    python benchmarks/hostile_bus_sweep.py [--verbose]
"""

from __future__ import annotations

import argparse
import collections
import logging
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import hostile_bus


def _kind(problem: str) -> str:
    """The kind of a problem: its text up to the first colon or parenthesis."""
    return problem.split(":", 1)[0].split("(", 1)[0].strip()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--verbose", action="store_true", help="print every case as it is judged, with the error it got"
    )
    args = parser.parse_args()
    cases = hostile_bus.build_cases()
    logging.getLogger("stagehil").setLevel(logging.ERROR)  # cancelled jobs are warnings; errors show

    def progress(o: hostile_bus.Outcome) -> None:
        if o.problem:
            print(f"  PROBLEM {o.case.name} ({o.seconds:.2f} s): {o.problem}", flush=True)
        elif args.verbose:
            said = "accepted" if o.reply and o.reply.get("ok") else str((o.reply or {}).get("error"))[:150]
            print(f"  {o.case.name} ({o.seconds:.3f} s): {said}", flush=True)

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="stagehil-hostile-bus-") as root:
        outcomes = hostile_bus.run_all(cases, Path(root), progress)
    wall = time.perf_counter() - t0
    tally: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for o in outcomes:
        got = "no reply" if o.reply is None else ("accepted" if o.reply.get("ok") else "refused")
        tally[o.case.category][got] += 1
    print(
        f"{len(outcomes)} hostile commands against stage {hostile_bus.STAGE} and its measurement "
        f"service ({wall:.1f} s wall):"
    )
    for category, got in sorted(tally.items()):
        described = ", ".join(f"{k}: {n}" for k, n in sorted(got.items()))
        print(f"  {category:8s} {sum(got.values()):4d}  ({described})")
    problems = [o for o in outcomes if o.problem]
    kinds = collections.Counter(_kind(o.problem) for o in problems)
    slowest = max(outcomes, key=lambda o: o.seconds)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"slowest reply: {slowest.case.name} ({slowest.seconds:.3f} s)")
    print(f"peak memory of the whole sweep (max RSS): {peak_mb:.0f} MB")
    print(
        f"problems: {len(problems)}"
        + (f" ({', '.join(f'{k}: {n}' for k, n in kinds.most_common())})" if kinds else "")
    )
    for o in problems:
        print(f"  [{o.case.category}] {o.case.name}: {o.problem}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
