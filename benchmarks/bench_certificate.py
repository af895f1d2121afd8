"""Benchmark: the MIMO stability certificate against state-space truth (python-control).

Random 2-6 axis loops with lightly damped flexible modes (half of them with one mode between two FRD
lines), decentralized lead(-integral) controllers and random / destabilizing / optimized-like /
no filter banks, on four grids (log 300, log 1000, the stage's measurement grid, a union grid); the
generator is ``tests/certificate_truth.py``. Prints the confusion matrix (truth x verdict), the
inconclusive rates, the winding check on ``unstable`` verdicts, per grid and filter kind, and the
time per certificate.

Run: ``python benchmarks/bench_certificate.py [--cases 2000] [--seed 1]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from certificate_truth import FILTER_KINDS, GRIDS, cases
from stagehil.design.engine import certify_bank

VERDICTS = ("stable", "unstable", "inconclusive")


def main(count: int, seed: int) -> int:
    table: Counter = Counter()
    by: Counter = Counter()
    wrong_winding, false_stable = [], []
    t_cert = 0.0
    for case in cases(seed, count):
        t0 = time.perf_counter()
        cert = certify_bank([case.frd], case.bank)
        t_cert += time.perf_counter() - t0
        truth = "unstable" if case.n_rhp else "stable"
        table[truth, cert.verdict] += 1
        by[case.grid, truth, cert.verdict] += 1
        by[case.filters, truth, cert.verdict] += 1
        by["unresolved" if case.unresolved else "resolved", truth, cert.verdict] += 1
        if truth == "unstable" and cert.verdict == "stable":
            false_stable.append((case.grid, case.filters, case.n, cert.reason))
        if cert.verdict == "unstable" and cert.winding_number != case.n_rhp:
            wrong_winding.append((case.grid, case.n, case.n_rhp, cert.winding_number))
    print(f"{count} cases (seed {seed}); {1e3 * t_cert / count:.1f} ms per certificate")
    print(f"{'truth / verdict':>16}" + "".join(f"{v:>14}" for v in VERDICTS))
    for truth in ("stable", "unstable"):
        print(f"{truth:>16}" + "".join(f"{table[truth, v]:14d}" for v in VERDICTS))
    for truth in ("stable", "unstable"):
        total = sum(table[truth, v] for v in VERDICTS)
        print(f"inconclusive rate, truly {truth}: {100 * table[truth, 'inconclusive'] / max(total, 1):.1f} %")
    print(
        "\nby group (truly stable: stable/unstable/inconclusive | truly unstable: the same)"
    )
    for group in (*GRIDS, *FILTER_KINDS, "resolved", "unresolved"):
        s = "/".join(str(by[group, "stable", v]) for v in VERDICTS)
        u = "/".join(str(by[group, "unstable", v]) for v in VERDICTS)
        print(f"  {group:>15}: {s:>14} | {u:>14}")
    print(f"\nfalse 'stable': {len(false_stable)}")
    for item in false_stable[:10]:
        print("  ", item)
    n_unstable = table["stable", "unstable"] + table["unstable", "unstable"]
    print(f"'unstable' verdicts whose winding != number of RHP poles: {len(wrong_winding)} of {n_unstable}")
    for item in wrong_winding[:10]:
        print("  ", item)
    return 1 if false_stable else 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    raise SystemExit(main(args.cases, args.seed))
