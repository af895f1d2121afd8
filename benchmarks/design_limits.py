"""Wall time and peak memory of ``design`` at the size limits of ``stagehil.design.inputs`` (the
largest inputs it accepts), each case in its own process so the peak RSS is that case's.

    python benchmarks/design_limits.py
"""

from __future__ import annotations

import subprocess
import sys

CASE = """
import resource, sys, time
import numpy as np
from stagehil.design.config import AxisConfig, DesignConfig
from stagehil.design.engine import design
from stagehil.design.inputs import check_inputs
from stagehil.examples import six_dof_data
from stagehil.frd import FRD, interpolate_response
from stagehil.spectra import Spectra

n_frd, n_lines, n_e, objective = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
frd, sp = six_dof_data(n_regions=n_e)
f = np.logspace(np.log10(frd.freq_hz[0]), np.log10(frd.freq_hz[-1]), n_frd)
frd = FRD(f, frd.at(f), frd.outputs, frd.inputs)
fl = np.linspace(sp.freq_hz[0], sp.freq_hz[-1], n_lines)
sp = Spectra(fl, interpolate_response(sp.freq_hz, sp.spectra, fl), sp.outputs, sp.regions)
cfg = DesignConfig(axes={a: AxisConfig((3.3, 5.1, 8.9, 12.6, 16.2)) for a in frd.axes}, objective=objective)
check_inputs([frd], sp, cfg)  # accepted: at (not beyond) the limits
t0 = time.perf_counter()
r = design([frd], sp, cfg)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(f"6-DOF, FRD {n_frd} lines, spectra {n_lines} lines x {n_e} regions, {objective}: "
      f"{r.ccp.status}, {len(r.ccp.iterations) - 1} iterations, {time.perf_counter() - t0:.1f} s, "
      f"peak {peak:.0f} MB")
"""

CASES = [
    ("2000", "1000", "8", "frobenius"),  # the journal's size
    ("55000", "1000", "8", "frobenius"),  # MAX_FRD_VALUES: 55000 * 36 = 1.98e6
    ("2000", "25000", "8", "frobenius"),  # MAX_SPECTRA_CELLS: 25000 * 8
    ("2000", "2000", "100", "row-l1"),  # MAX_SPECTRA_CELLS with a row per line and region
]


def main() -> int:
    for case in CASES:
        res = subprocess.run(
            [sys.executable, "-W", "ignore", "-c", CASE, *case], capture_output=True, text=True
        )
        print(res.stdout.strip() or f"{case}: failed: {res.stderr.strip()[-300:]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
