"""The measured figure of a filtered scan against the design's two predictions (pure).

A design result (``stagehil.design/1``) carries ``metrics.without.rms`` (per axis, the no-filter
scan it was designed on) and ``prediction`` (``scaling.w``, the spectra grid, the steady-state and
time-domain figures). The measured figure of a scan with its filters is the README's normalized
Frobenius figure against that no-filter scan: per axis ``100 rms1 / rms0`` and overall
``100 sqrt(sum_i (rms1_i / w_i)^2 / sum_i (rms0_i / w_i)^2)`` (= ``sqrt(fro_integral ratio)``, W
from the no-filter spectra), RMS over all regions by Parseval on the same grid.
"""

from __future__ import annotations

import numpy as np
from stagehil.design.metrics import rms_over_regions
from stagehil.spectra import Spectra


def compare(design: dict, measured: Spectra, which: str = "optimized") -> dict:
    """``{"measured", "time_domain", "steady_state"}`` figures (each ``{"figure_pct",
    "per_axis_pct"}`` or None) of ``measured`` (the scan's spectra with the design's ``which``
    filters, ``optimized`` or ``initial``) against ``design``'s predictions for them;
    ``{"error": reason}`` when they cannot be compared (no prediction, another grid or axes)."""
    pred = design.get("prediction")
    axes = design.get("axes") or []
    without = (design.get("metrics") or {}).get("without") or {}
    if not isinstance(pred, dict) or not axes or "rms" not in without:
        return {"error": "the design result has no prediction (made before predictions were reported)"}
    grid = pred.get("grid") or {}
    f = measured.freq_hz
    same_grid = (
        grid.get("lines") == f.size
        and np.isclose(grid.get("f_min_hz", np.nan), f[0])
        and np.isclose(grid.get("f_max_hz", np.nan), f[-1])
    )
    if not same_grid:
        return {
            "error": f"the scan's spectra grid ({f.size} lines on {f[0]:g}-{f[-1]:g} Hz) is not the "
            f"design's ({grid.get('lines')} lines on {grid.get('f_min_hz')}-{grid.get('f_max_hz')} Hz)"
        }
    missing = [a for a in axes if a not in measured.outputs]
    if missing:
        return {"error": f"the scan has no outputs {missing} of the design"}
    rms1 = rms_over_regions(measured.select(axes).spectra)
    rms0 = np.array([float(without["rms"][a]) for a in axes])
    w = np.array([float(pred["scaling"]["w"][a]) for a in axes])
    overall = 100.0 * float(np.sqrt(np.sum((rms1 / w) ** 2) / np.sum((rms0 / w) ** 2)))
    measured_fig = {
        "figure_pct": overall,
        "per_axis_pct": {a: 100.0 * float(r1 / r0) for a, r1, r0 in zip(axes, rms1, rms0, strict=True)},
    }
    predicted = pred if which == "optimized" else (pred.get(which) or {})
    return {
        "measured": measured_fig,
        "time_domain": _figure(predicted.get("time_domain")),
        "steady_state": _figure(predicted.get("steady_state")),
    }


def _figure(fig: dict | None) -> dict | None:
    if not isinstance(fig, dict):
        return None
    return {"figure_pct": fig.get("figure_pct"), "per_axis_pct": fig.get("per_axis_pct")}


def describe(comparison: dict) -> str:
    """``measured 84.9 % (no filter = 100 %); predicted: time domain 84.9 %, steady state 84.8 %``
    and a second line with the three figures per axis."""
    if "error" in comparison:
        return f"measured figure not compared: {comparison['error']}"

    def pct(fig: dict | None) -> str:
        if fig is None or fig.get("figure_pct") is None:
            return "not predicted"
        return f"{fig['figure_pct']:.1f} %"

    line = (
        f"measured {pct(comparison['measured'])} (no filter = 100 %); predicted: time domain "
        f"{pct(comparison['time_domain'])}, steady state {pct(comparison['steady_state'])}"
    )
    per_axis = [
        comparison[k] and comparison[k].get("per_axis_pct")
        for k in ("measured", "time_domain", "steady_state")
    ]
    if not per_axis[0]:
        return line

    def cell(table: dict | None, axis: str) -> str:
        value = (table or {}).get(axis)
        return "-" if value is None else f"{value:.1f}"

    cells = ", ".join(f"{a} {' / '.join(cell(t, a) for t in per_axis)}" for a in per_axis[0])
    return f"{line}\nper axis, measured / time domain / steady state %: {cells}"
