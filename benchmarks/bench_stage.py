"""Real-time factor of the HIL loop (stagehil.stage.runner) with 3 resonant filters on 4 axes.

Usage: ``python benchmarks/bench_stage.py [--paced-seconds S] [--batch-ms MS] [--repeat N]``

Builds the FMU (cached), runs the 8-region scan free-running at 5 kHz and 10 kHz (all disturbances and
sensor noise on, a 3-resonance filter bank on x, y, theta_z and theta_y installed) and prints the
real-time factor (stage time / wall time, best of ``--repeat``) and microseconds per sample including the
FMU; then runs ``--paced-seconds`` of the scan paced to the wall clock at 5 kHz and prints the share of
late batches and the worst lateness. One Python thread (the loop is single-threaded).
"""

from __future__ import annotations

import argparse
import math
import os

from stagehil.filters import FilterBank, Resonance
from stagehil.stage.fmu_build import build_fmu
from stagehil.stage.model import load_stage_params
from stagehil.stage.runner import LoopBatch, StageLoop
from stagehil.stage.service import closed_loop_radius
from stagehil.stage.trajectory import Plan, scan_plan

FILTER_AXES = ("x", "y", "theta_z", "theta_y")
FILTER_HZ = (4.0, 8.0, 16.0)  # cable-carrier and motor-ripple lines at 0.5 m/s


def _bank() -> FilterBank:
    def peak(f: float, gain: float, zeta: float = 0.05) -> Resonance:
        return Resonance(f, zeta, rho1=2 * zeta * 2 * math.pi * f * gain, rho2=0.0)

    return FilterBank({axis: [peak(f, 1.5) for f in FILTER_HZ] for axis in FILTER_AXES})


def _truncate(plan: Plan, seconds: float) -> Plan:
    n = min(plan.n, round(seconds * plan.rate_hz))
    return Plan(
        plan.name,
        plan.rate_hz,
        plan.reference[:n],
        plan.acceleration[:n],
        plan.excitation[:n],
        plan.region[:n],
        plan.phase[:n],
    )


def main() -> None:
    """Print the free-running real-time factors and the paced-mode lateness."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--paced-seconds", type=float, default=10.0, help="stage seconds of the paced run")
    ap.add_argument("--batch-ms", type=float, default=20.0, help="batch length (stage ms)")
    ap.add_argument("--repeat", type=int, default=3, help="free-running repetitions (best is reported)")
    args = ap.parse_args()
    params = load_stage_params()
    fmu = build_fmu()
    bank = _bank()
    print(f"stage FMU {fmu}; all disturbances and noise on; pid {os.getpid()}")
    print(
        f"filters: {len(FILTER_HZ)} resonances ({', '.join(f'{f:g}' for f in FILTER_HZ)} Hz) on "
        f"{', '.join(FILTER_AXES)}; batches of {args.batch_ms:g} ms"
    )
    kept: list[LoopBatch] = []

    def consume(b: LoopBatch) -> None:  # a minimal consumer: keep the latest batch
        kept[:] = [b]

    for rate in (5000.0, 10000.0):
        batch = max(1, round(args.batch_ms * 1e-3 * rate))
        with StageLoop(params, rate_hz=rate, fmu_path=fmu) as loop:
            rho = closed_loop_radius(loop, bank)
            for label, b in (("no filter", None), ("3 x 4 filters", bank)):
                loop.install_filter(b)
                best = None
                for _ in range(max(1, args.repeat)):
                    plan = scan_plan(params, rate, loop.position)
                    stats = loop.run(plan, batch_samples=batch, on_batch=consume)
                    if best is None or stats.wall_s < best.wall_s:
                        best = stats
                us = best.wall_s / best.samples * 1e6
                extra = f"  [closed loop max |eig| {rho:.6f}]" if b is not None else ""
                rtf = best.real_time_factor
                print(
                    f"  free-running {rate / 1e3:4.0f} kHz, {label:13s}: {rtf:6.2f}x real time "
                    f"({us:5.2f} us/sample, {best.stage_s:.1f} s stage in {best.wall_s:.2f} s){extra}"
                )

    rate = 5000.0
    batch = max(1, round(args.batch_ms * 1e-3 * rate))
    with StageLoop(params, rate_hz=rate, fmu_path=fmu) as loop:
        loop.install_filter(bank)
        plan = scan_plan(params, rate, loop.position)
        plan = _truncate(plan, args.paced_seconds)
        stats = loop.run(plan, batch_samples=batch, on_batch=consume, paced=True)
    share = stats.late_batches / max(1, stats.batches)
    print(
        f"  paced 5 kHz, 3 x 4 filters, {stats.stage_s:.1f} s: {stats.late_batches}/{stats.batches} late "
        f"batches ({100 * share:.1f} %), worst lateness {stats.worst_lateness_s * 1e3:.3f} ms, "
        f"wall {stats.wall_s:.2f} s"
    )


if __name__ == "__main__":
    main()
