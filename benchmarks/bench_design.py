"""Benchmark: the journal-sized 6-DOF design (n_f = 1000 objective lines on 1-20 Hz, 3000 FRD
points: 2000 log-spaced on 0.1-3000 Hz merged with the lines, n_e = 8 regions, 3 resonant
filters on each of x, z, theta_x, theta_y, chosen automatically).

Prints the median wall time of the whole design (data checks, initial design, CCP, certificates,
metrics) over 5 runs after one warm-up, the iterations and the improvement in fro_integral.
``--baseline`` also runs the straightforward cvxpy port (every row, problem rebuilt every
iteration, ``stagehil.design.reference``) from the same start and compares the optimum.

Run: ``python benchmarks/bench_design.py [--baseline]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

from stagehil.design.config import AxisConfig, DesignConfig
from stagehil.design.engine import design, prepare
from stagehil.design.reference import reference_ccp
from stagehil.examples import six_dof_data


def main(runs: int = 5, baseline: bool = False) -> None:
    frd, spectra = six_dof_data()
    axes = {name: AxisConfig(None, 3, 0.5) for name in ("x", "z", "theta_x", "theta_y")}
    config = DesignConfig(axes=axes)
    design([frd], spectra, config)  # warm-up (imports, first-call overheads)
    times, result = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        result = design([frd], spectra, config)
        times.append(time.perf_counter() - t0)
    assert result is not None
    m = result.metrics
    gain = 100.0 * (1.0 - m["optimized"].fro_integral / m["initial"].fro_integral)
    gain0 = 100.0 * (1.0 - m["optimized"].fro_integral / m["without"].fro_integral)
    n_filters = sum(len(v) for v in result.optimized.filters.values())
    print(
        f"6-DOF design: n_f objective = {spectra.n_f}, n_f FRD = {frd.n_f}, n_e = {len(spectra.regions)}, "
        f"{n_filters} resonant filters on {len(axes)} axes"
    )
    print(
        f"median wall time over {runs} runs: {statistics.median(times):.3f} s "
        f"(min {min(times):.3f} s, max {max(times):.3f} s)"
    )
    print(f"iterations: {len(result.ccp.iterations) - 1} ({result.ccp.status}: {result.ccp.message})")
    print(f"final gamma: {result.ccp.iterations[-1].gamma:.8g}")
    print(
        f"fro_integral: without {m['without'].fro_integral:.6g}, initial {m['initial'].fro_integral:.6g}, "
        f"optimized {m['optimized'].fro_integral:.6g}"
    )
    print(f"improvement: {gain:.1f} % below initial, {gain0:.1f} % below without filters")
    print(f"certificate (optimized): {result.stability['optimized'].verdict}")
    print(result.table(unit_scale=1e9))
    if baseline:
        prep = prepare([frd], spectra, config)
        t0 = time.perf_counter()
        _, gammas = reference_ccp(prep.problem, prep.rho0, config.tolerance, config.max_iterations)
        elapsed = time.perf_counter() - t0
        print(
            f"baseline cvxpy (all rows, rebuilt each iteration): {elapsed:.2f} s, "
            f"{len(gammas) - 1} iterations, "
            f"final gamma {gammas[-1]:.8g} (relative difference "
            f"{abs(gammas[-1] - result.ccp.iterations[-1].gamma) / gammas[-1]:.1e})"
        )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--baseline", action="store_true", help="also run the straightforward cvxpy port")
    args = parser.parse_args()
    main(args.runs, args.baseline)
