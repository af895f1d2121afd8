"""Run every case of the hostile-input generator (tests/hostile.py) against ``stagehil design``
in-process and print the tally: cases per category and exit code, problems (tracebacks, wrong exit
codes, vague messages, followed symlinks, overwritten inputs, leftovers, > 60 s), the slowest case
and the process's peak memory.

    python benchmarks/hostile_sweep.py [--sample]   # --sample: the third CI runs
"""

from __future__ import annotations

import argparse
import collections
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import hostile


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--sample", action="store_true", help="only the CI sample (every third case, small bombs)"
    )
    args = parser.parse_args()
    cases = hostile.build_cases(full=not args.sample)
    if args.sample:
        cases = cases[::3]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="stagehil-hostile-") as root:
        outcomes = hostile.run_all(cases, Path(root))
    wall = time.perf_counter() - t0
    tally: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for o in outcomes:
        tally[o.case.category][o.code] += 1
    print(f"{len(outcomes)} hostile cases against stagehil design ({wall:.1f} s wall):")
    for category, codes in sorted(tally.items()):
        described = ", ".join(f"exit {k}: {n}" for k, n in sorted(codes.items(), key=lambda kv: str(kv[0])))
        print(f"  {category:10s} {sum(codes.values()):4d}  ({described})")
    problems = [o for o in outcomes if o.problem]
    slowest = max(outcomes, key=lambda o: o.seconds)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"slowest case: {slowest.case.name} ({slowest.seconds:.2f} s)")
    print(f"peak memory of the whole sweep (max RSS): {peak_mb:.0f} MB")
    print(f"problems: {len(problems)}")
    for o in problems:
        print(f"  [{o.case.category}] {o.case.name}: {o.problem}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
