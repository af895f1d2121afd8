"""Benchmark: the 6-DOF design shape of issue 10 (FRD of 4,000 points on 0.1-3,000 Hz, the union of
3,000 log points and the 1,000 spectra lines; n_e = 8 regions; 12 resonant filters at 3-20 Hz, three
on each of x, z, theta_x, theta_y, chosen automatically).

Prints, for the same data and configuration:

- engine: the wall time of ``stagehil.design.engine.design`` (data checks, initial design, CCP,
  certificates, metrics), median and min over ``--runs`` runs after one warm-up, and its CPU time;
- process: the wall time of a whole ``stagehil design`` process on the same files (interpreter start,
  imports, file reading, the design, writing result.json), median over ``--runs``, and how much of it
  is above the engine's own time (``elapsed_s`` in its result.json);
- naive port: the straightforward cvxpy port (every row, problem rebuilt every iteration,
  ``stagehil.design.reference.reference_ccp``) from the same start, its time (median over
  ``--baseline-runs``, default 1), the ratio to the engine and the relative difference of the final
  objective (skip with ``--no-baseline``);
- targets: whether each target of issue 10 is met, from the numbers above: engine median <= 0.3 s,
  naive port / engine >= 15x (wall-clock medians; the CPU-time ratio beside it), process time above
  the engine's own <= 0.6 s (median).

Run: ``python benchmarks/bench_design.py [--runs 5] [--baseline-runs 1] [--no-baseline]``.
Wall-clock figures depend on the machine's load (both sides of the ratio alike); the CPU time is
less sensitive to it.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from design_cases import six_dof_case
from stagehil.design.config import AxisConfig, DesignConfig
from stagehil.design.engine import design, prepare

DESIGN_TOML = """\
[design]
objective = "frobenius"
band_hz = [1.0, 20.0]
[axes.x]
resonances_hz = "auto"
n_resonances = 3
[axes.z]
resonances_hz = "auto"
n_resonances = 3
[axes.theta_x]
resonances_hz = "auto"
n_resonances = 3
[axes.theta_y]
resonances_hz = "auto"
n_resonances = 3
"""


def _stagehil_command() -> list[str]:
    script = Path(sys.executable).with_name("stagehil")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from stagehil.cli import main; sys.exit(main())"]


ENGINE_MAX_S = 0.3  # issue 10's targets
RATIO_MIN = 15.0
ABOVE_ENGINE_MAX_S = 0.6


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def main(runs: int = 5, baseline: bool = True, baseline_runs: int = 1) -> int:
    """Print the figures; returns 0 if every measured target is met, else 1."""
    _, frd, spectra = six_dof_case()
    config = DesignConfig(axes={name: AxisConfig(None, 3, 0.5) for name in ("x", "z", "theta_x", "theta_y")})
    design([frd], spectra, config)  # warm-up (first-call overheads)
    times, cpu, result = [], [], None
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        result = design([frd], spectra, config)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    assert result is not None
    m = result.metrics
    n_filters = sum(len(v) for v in result.optimized.filters.values())
    engine = statistics.median(times)
    print(
        f"6-DOF design: FRD {frd.n_f} points, {spectra.n_f} spectra lines, n_e = {len(spectra.regions)}, "
        f"{n_filters} resonant filters on {len(config.axes)} axes"
    )
    print(
        f"engine:  median {engine:.3f} s, min {min(times):.3f} s over {runs} runs "
        f"(CPU median {statistics.median(cpu):.3f} s); {len(result.ccp.iterations) - 1} iterations, "
        f"{result.ccp.status}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        frd.save(d / "frd.npz")
        spectra.save(d / "spectra.npz")
        (d / "design.toml").write_text(DESIGN_TOML)
        cmd = [
            *_stagehil_command(),
            "design",
            "--frd",
            str(d / "frd.npz"),
            "--spectra",
            str(d / "spectra.npz"),
        ]
        cmd += ["--config", str(d / "design.toml"), "--out", str(d / "result.json")]
        walls, above, child_cpu = [], [], []
        for _ in range(runs):
            t0, c0 = time.perf_counter(), _children_cpu_s()
            done = subprocess.run(cmd, capture_output=True, text=True, check=False)
            walls.append(time.perf_counter() - t0)
            child_cpu.append(_children_cpu_s() - c0)
            if done.returncode != 0:
                raise SystemExit(f"stagehil design failed ({done.returncode}): {done.stderr}")
            above.append(walls[-1] - json.loads((d / "result.json").read_text())["elapsed_s"])
    above_engine = statistics.median(above)
    print(
        f"process: median {statistics.median(walls):.3f} s (`stagehil design` on the same files, CPU "
        f"{statistics.median(child_cpu):.3f} s), {above_engine:.3f} s above the engine's own time "
        f"(min {min(above):.3f} s)"
    )
    print(
        f"improvement: fro_integral "
        f"{100 * (1 - m['optimized'].fro_integral / m['initial'].fro_integral):.1f} % below initial; "
        f"certificate (optimized): {result.stability['optimized'].verdict}"
    )
    print(result.table(unit_scale=1e9))
    ratio = None
    if baseline:
        from stagehil.design.reference import reference_ccp

        naive_wall, naive_cpu = [], []
        for _ in range(baseline_runs):
            prep = prepare([frd], spectra, config)
            t0, c0 = time.perf_counter(), time.process_time()
            _, gammas = reference_ccp(prep.problem, prep.rho0, config.tolerance, config.max_iterations)
            naive_wall.append(time.perf_counter() - t0)
            naive_cpu.append(time.process_time() - c0)
        naive = statistics.median(naive_wall)
        ratio = naive / engine
        cpu_ratio = statistics.median(naive_cpu) / statistics.median(cpu)
        gamma = result.ccp.iterations[-1].gamma
        print(
            f"naive cvxpy port (all rows, rebuilt each iteration): {naive:.2f} s "
            f"(CPU {statistics.median(naive_cpu):.2f} s; median of {baseline_runs}), {len(gammas) - 1} "
            f"iterations -> engine {ratio:.1f}x faster (CPU {cpu_ratio:.1f}x); final gamma "
            f"{gammas[-1]:.8g} vs engine {gamma:.8g} "
            f"(relative difference {abs(gammas[-1] - gamma) / gammas[-1]:.1e})"
        )
    checks = [
        (f"engine <= {ENGINE_MAX_S} s", f"{engine:.3f} s (median)", engine <= ENGINE_MAX_S),
        (
            f"process above the engine <= {ABOVE_ENGINE_MAX_S} s",
            f"{above_engine:.3f} s (median)",
            above_engine <= ABOVE_ENGINE_MAX_S,
        ),
    ]
    if ratio is not None:
        checks.insert(1, (f"naive port / engine >= {RATIO_MIN:.0f}x", f"{ratio:.1f}x", ratio >= RATIO_MIN))
    print("targets (issue 10):")
    for what, value, ok in checks:
        print(f"  {what:<34} {value:>16}  {_verdict(ok)}")
    if ratio is None:
        print(f"  naive port / engine >= {RATIO_MIN:.0f}x: not measured (--no-baseline)")
    return 0 if all(ok for _, _, ok in checks) else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--no-baseline", action="store_true", help="skip the naive cvxpy port")
    parser.add_argument("--baseline-runs", type=int, default=1, help="runs of the naive port (median)")
    args = parser.parse_args()
    sys.exit(main(args.runs, not args.no_baseline, args.baseline_runs))
