"""Cost of the certificate binding (``stagehil.formats``): the FRD digest a design computes once, and
the check ``read_design`` runs on every read, at the largest inputs ``stagehil.design.inputs`` accepts
(a 6-DOF FRD of 55,000 lines; 50 resonances on each of the 6 axes).

    python benchmarks/bench_binding.py
"""

from __future__ import annotations

import time

import numpy as np
from stagehil import formats
from stagehil.axes import AXES
from stagehil.filters import FilterBank, Resonance
from stagehil.frd import FRD


def best_of(fn, repeat: int = 5) -> float:
    """The fastest of ``repeat`` calls, s."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    rng = np.random.default_rng(0)
    n_f = 55_000
    freq = np.logspace(-1, 3.4, n_f)
    G = rng.standard_normal((n_f, 6, 6)) + 1j * rng.standard_normal((n_f, 6, 6))
    frd = FRD(freq, G, AXES, AXES)
    t_frd = best_of(lambda: formats.frd_digest([frd]))
    f_hz = np.linspace(1.0, 200.0, 50)
    bank = FilterBank(
        tuple(
            (
                a,
                tuple(
                    Resonance(float(f), 0.01, float(r1), float(r2))
                    for f, r1, r2 in zip(f_hz, rng.standard_normal(50), rng.standard_normal(50), strict=True)
                ),
            )
            for a in AXES
        )
    )
    result = {
        "format": formats.DESIGN,
        "axes": list(AXES),
        "filters": {"optimized": bank.to_json()},
        "stability": {"optimized": {"verdict": "stable", "reason": "benchmark"}},
    }
    result = formats.bind_certificate(result, "optimized", formats.frd_digest([frd]))
    t_read = best_of(lambda: formats.read_design(result), repeat=20)
    t_parse = best_of(lambda: formats.design_bank(result), repeat=20)
    print(f"frd_digest of a 6-DOF FRD of {n_f} lines ({G.nbytes / 1e6:.1f} MB): {1e3 * t_frd:.1f} ms")
    print(
        f"read_design of a bound 6 x 50-resonance bank: {1e3 * t_read:.2f} ms "
        f"(parsing the bank {1e3 * t_parse:.2f} ms, the binding check {1e3 * (t_read - t_parse):.2f} ms)"
    )


if __name__ == "__main__":
    main()
