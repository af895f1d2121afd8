"""Benchmark: the journal-sized 6-DOF design (n_f = 1000 objective lines on 1-20 Hz, >= 2000 FRD
points log-spaced 0.1-3000 Hz, n_e = 8 regions, 3 resonant filters on each of x, z, theta_x, theta_y).

Prints the median wall time over 5 runs (after one warm-up run), the iterations and the
improvement in fro_integral. Run: ``python benchmarks/bench_design.py``.
"""

from __future__ import annotations

import statistics
import time

from services.design.config import AxisConfig, DesignConfig
from services.design.engine import design
from services.examples import six_dof_data


def main(runs: int = 5) -> None:
    frd, spectra = six_dof_data()
    axes = {name: AxisConfig(None, 3, 0.5) for name in ("x", "z", "theta_x", "theta_y")}
    config = DesignConfig(axes=axes)
    design([frd], spectra, config)  # warm-up (imports, BLAS threads)
    times, result = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        result = design([frd], spectra, config)
        times.append(time.perf_counter() - t0)
    assert result is not None
    m = result.metrics
    gain = 100.0 * (1.0 - m["optimized"].fro_integral / m["initial"].fro_integral)
    gain0 = 100.0 * (1.0 - m["optimized"].fro_integral / m["without"].fro_integral)
    print(
        f"6-DOF design: n_f objective = {spectra.n_f}, n_f FRD = {frd.n_f}, n_e = {len(spectra.regions)}, "
        f"{sum(len(v) for v in result.optimized.filters.values())} resonant filters on {len(axes)} axes"
    )
    print(
        f"median wall time over {runs} runs: {statistics.median(times):.3f} s "
        f"(min {min(times):.3f} s, max {max(times):.3f} s)"
    )
    print(f"iterations: {len(result.ccp.iterations) - 1} ({result.ccp.status}: {result.ccp.message})")
    print(
        f"fro_integral: without {m['without'].fro_integral:.6g}, initial {m['initial'].fro_integral:.6g}, "
        f"optimized {m['optimized'].fro_integral:.6g}  "
        f"({gain:.1f} % below initial, {gain0:.1f} % below without)"
    )
    print(f"certificate (optimized): {result.stability['optimized'].verdict}")
    print(result.table(unit_scale=1e9))


if __name__ == "__main__":
    main()
