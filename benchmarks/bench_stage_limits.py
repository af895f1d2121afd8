"""What a queued experiment holds, and what a filter bank costs the HIL loop per sample.

Usage: ``python benchmarks/bench_stage_limits.py [--seconds S]``

Prints (1) the array bytes a queued 600 s six-axis excitation and a queued scan hold as the stage
queues them (``ExcitationPlan``, ``SegmentPlan``) against the same plans as whole arrays (``Plan``),
(2) the wall time of running the scan with the plan generated a block at a time and as whole
arrays, and (3) microseconds per loop sample (FMU included, free-running at 5 kHz) against the
number of filter sections, with the loop's cost model (multiply-adds per second of stage time) and
the limit ``stagehil.stage.runner`` derives from it. Wall-clock figures depend on the machine's load.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from stagehil.axes import AXES
from stagehil.filters import FilterBank, Resonance
from stagehil.multisine import MultisineSpec, Timing
from stagehil.stage.model import load_stage_params
from stagehil.stage.runner import MAX_STEP_MULADDS_PER_S, StageLoop
from stagehil.stage.trajectory import ExcitationPlan, disturbance_period_s, hold_plan, synchronized_scan_plan

RATE = 5000.0


def _bank(per_axis: int) -> FilterBank | None:
    if per_axis == 0:
        return None
    fs = np.geomspace(2.0, 40.0, per_axis)
    res = [Resonance(float(f), 0.05, rho1=2 * 0.05 * 2 * math.pi * f * 0.1, rho2=0.0) for f in fs]
    return FilterBank(dict.fromkeys(AXES, res))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="stage seconds per filter size")
    args = ap.parse_args()
    params = load_stage_params()
    lines = np.arange(1, 200)
    spec = MultisineSpec(
        Timing(RATE, 10000, periods=299, transient_periods=1), lines,
        np.full((6, lines.size), 1e-7), np.zeros((6, lines.size)), tuple(AXES),
    )
    start = np.zeros(6)
    queued = ExcitationPlan("long", RATE, start, spec, tuple(range(6)))
    n = spec.n_samples
    whole = n * (3 * 6 * 8 + 2 * 8)  # reference, acceleration, excitation (n, 6) + region, phase (n,)
    print(f"queued 600 s excitation (6 axes, {lines.size} lines): {queued.nbytes / 1e3:.1f} kB "
          f"(as whole arrays {whole / 1e6:.0f} MB, plus {n * 6 * 8 / 1e6:.0f} MB for spec.signal())")
    scan = synchronized_scan_plan(params, RATE, start, 0.0, disturbance_period_s(params))
    arrays = scan.materialize()
    print(f"queued scan ({scan.duration_s:.1f} s): {scan.nbytes / 1e3:.1f} kB (as whole arrays "
          f"{arrays.nbytes / 1e6:.1f} MB)")
    with StageLoop(rate_hz=RATE) as loop:
        for label, plan in (("generated a block at a time", scan), ("whole arrays", arrays)):
            t0 = time.perf_counter()
            loop.run(plan, batch_samples=50, on_batch=lambda b: None)
            print(f"scan run, plan {label}: {time.perf_counter() - t0:.2f} s wall")
        print(f"loop cost at {RATE:g} Hz (limit {MAX_STEP_MULADDS_PER_S:.3g} multiply-adds/s; "
              f"{loop.max_filter_sections} sections here):")
        steps = round(args.seconds * RATE)
        for per_axis in (0, 4, 8, 16, 32, 64, 200):
            bank = _bank(per_axis)
            loop.install_filter(bank)
            plan = hold_plan("h", RATE, loop.position, np.zeros((steps, 6)))
            t0 = time.perf_counter()
            loop.run(plan, batch_samples=50, on_batch=lambda b: None)
            us = (time.perf_counter() - t0) / steps * 1e6
            sections = 6 * per_axis
            cost = loop.step_muladds_per_s(sections)
            verdict = "within" if loop.filter_limit_error(bank) is None else "refused"  # the stage's rule
            print(f"  {sections:5d} sections ({per_axis:3d} per axis): {us:7.1f} us/sample "
                  f"(period {1e6 / RATE:.0f} us), {cost:.3g} multiply-adds/s: {verdict}")


if __name__ == "__main__":
    main()
