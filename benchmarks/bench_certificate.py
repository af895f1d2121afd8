"""Benchmark: the MIMO stability certificate against state-space truth (python-control).

Random 2-6 axis loops with lightly damped flexible modes (half of them with one mode between two FRD
lines), decentralized lead(-integral) controllers and random / destabilizing / optimized-like /
no filter banks, on four grids (log 300, log 1000, the stage's measurement grid, a union grid); the
generator is ``tests/certificate_truth.py``. Prints the confusion matrix (truth x verdict), the
inconclusive rates, the winding check on ``unstable`` verdicts, per grid and filter kind, and the
time per certificate.

Second part (``--designs N``, default 12 per case family): the engine's optimized designs on the
6-DOF shape of issue 10 (4,000-point FRD, 12 filters at 3-20 Hz or three axes with a zeta = 0.01
filter at 3.3 Hz, n_e = 8; truth from python-control poles of the model's state space) and on the
simulated stage's exact sampled loop on its 333-line measurement grid (truth: the certificate on a
200,000-point grid of the exact loop); prints the verdicts and the inconclusive rate.

Run: ``python benchmarks/bench_certificate.py [--cases 2000] [--seed 1] [--designs 12]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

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
    print(f"{count} cases (seed {seed}); {1e3 * t_cert / max(count, 1):.1f} ms per certificate")
    print(f"{'truth / verdict':>16}" + "".join(f"{v:>14}" for v in VERDICTS))
    for truth in ("stable", "unstable"):
        print(f"{truth:>16}" + "".join(f"{table[truth, v]:14d}" for v in VERDICTS))
    for truth in ("stable", "unstable"):
        total = sum(table[truth, v] for v in VERDICTS)
        print(f"inconclusive rate, truly {truth}: {100 * table[truth, 'inconclusive'] / max(total, 1):.1f} %")
    print("\nby group (truly stable: stable/unstable/inconclusive | truly unstable: the same)")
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


def _six_dof_truth(model, bank) -> int:
    """RHP closed-loop poles of the 6-DOF model's state space with the bank (python-control)."""
    import control
    from certificate_truth import filter_tf

    p, c = model.plant(), model.controller()
    P = control.ss(p.A, p.B, p.C, p.D)
    C = control.ss(c.A, c.B, c.C, c.D)
    blocks = []
    for axis in model.axes:
        res = bank.filters.get(axis, ())
        blocks.append(
            control.tf2ss(control.tf(*map(list, filter_tf(res)))) if res else control.ss([], [], [], [[1.0]])
        )
    loop = P * C * control.append(*blocks)
    return int(np.sum(control.feedback(loop, np.eye(len(model.axes))).poles().real > 0))


def designs(count: int) -> None:
    from design_cases import six_dof_case, stage_case
    from stagehil.design.config import AxisConfig, DesignConfig
    from stagehil.design.engine import design
    from stagehil.design.stability import certify

    configs = {
        "6dof auto 4x3 frobenius": DesignConfig(
            axes={a: AxisConfig(None, 3, 0.5) for a in ("x", "z", "theta_x", "theta_y")}
        ),
        "6dof auto 4x3 row-l1": DesignConfig(
            axes={a: AxisConfig(None, 3, 0.5) for a in ("x", "z", "theta_x", "theta_y")}, objective="row-l1"
        ),
        "6dof 3 axes at 3.3 Hz": DesignConfig(
            axes={a: AxisConfig((3.3, 8.9, 12.6)) for a in ("x", "y", "z")}
        ),
    }
    stage_configs = {
        "stage auto 6x3 frobenius": DesignConfig(
            axes={a: AxisConfig(None, 3, 0.5) for a in ("x", "y", "theta_z", "z", "theta_x", "theta_y")}
        ),
        "stage auto 6x2 row-l1": DesignConfig(
            axes={a: AxisConfig(None, 2, 0.5) for a in ("x", "y", "theta_z", "z", "theta_x", "theta_y")},
            objective="row-l1",
        ),
    }
    table: Counter = Counter()
    notes = []
    t0 = time.perf_counter()
    n_designs = 0
    for i in range(count):
        model, frd, spectra = six_dof_case(seed=i, model_seed=1 + i % 3)
        for name, cfg in configs.items():
            res = design([frd], spectra, cfg)
            cert = res.stability["optimized"]
            truth = "unstable" if _six_dof_truth(model, res.optimized) else "stable"
            table[name, truth, cert.verdict] += 1
            n_designs += 1
            if cert.verdict != "stable":
                notes.append((name, i, truth, cert.verdict, cert.reason[:200]))
    if count:
        from stagehil.stage.controller import design_controller
        from stagehil.stage.model import sampled_open_loop
        from stagehil.stage.params import load_stage_params

        params = load_stage_params()
        ctrl = design_controller(params, 5000.0)
        dense = np.geomspace(0.5, 2000.0, 200000)
        G_dense = sampled_open_loop(params, dense, 5000.0, ctrl)
    for i in range(count):
        frd, spectra = stage_case(seed=i)
        for name, cfg in stage_configs.items():
            res = design([frd], spectra, cfg)
            cert = res.stability["optimized"]
            ref = certify(dense, G_dense, res.optimized.response(dense, frd.axes), frd.axes)
            truth = ref.verdict if ref.verdict != "inconclusive" else "reference inconclusive"
            table[name, truth, cert.verdict] += 1
            n_designs += 1
            if cert.verdict != "stable":
                notes.append((name, i, truth, cert.verdict, cert.reason[:200]))
    elapsed = time.perf_counter() - t0
    print(
        f"\noptimized designs of the engine: {n_designs} "
        f"({elapsed / max(n_designs, 1):.2f} s per design incl. truth)"
    )
    total_inc = 0
    for name in (*configs, *stage_configs):
        rows = {k: v for k, v in table.items() if k[0] == name}
        inc = sum(v for k, v in rows.items() if k[2] == "inconclusive")
        total_inc += inc
        parts = ", ".join(f"truly {k[1]} -> {k[2]}: {v}" for k, v in sorted(rows.items()))
        print(f"  {name}: {parts}")
    print(f"inconclusive: {total_inc} of {n_designs} ({100 * total_inc / max(n_designs, 1):.1f} %)")
    for item in notes[:10]:
        print("  ", item)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--designs", type=int, default=12, help="designs per case family (0: none)")
    args = parser.parse_args()
    code = main(args.cases, args.seed)
    designs(args.designs)
    raise SystemExit(code)
