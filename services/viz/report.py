"""The experiment report of a design: ``report.rrd``, ``report.md`` and PNG figures in one directory.

Inputs: a ``stagehil.design/1`` result and, optionally, the FRD it was designed from (curves of the
loop, the certificate's Nyquist curve, eigenvalue loci), the spectra before (``E0``: Table I
measured, CAS, inverse disturbance spectrum) and after (the scan with the filters installed).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from stagehil.frd import FRD
from stagehil.safefile import write_text_atomic
from stagehil.spectra import Spectra
from stagehil.viz import archetypes, figures
from stagehil.viz.analysis import (
    DesignSummary,
    check_comparable,
    design_curves,
    design_summary,
    inverse_disturbance,
    measured_table,
    predicted_spectra,
    resonance_frequencies,
    spectra_curves,
    time_series,
)
from stagehil.viz.blueprint import blueprint
from stagehil.viz.rrd import write_rrd

UNIT = 1e9  # m -> nm, rad -> nrad


@dataclass(frozen=True)
class ReportInputs:
    """What a report is made of; ``v_s``/``v_u``/``scaling`` are the design's settings (the bounds
    drawn and the ``W`` of the measured Table I); ``std``/``exact`` (n_f, n, n) on the FRD grid."""

    result: Mapping
    frd: FRD | None = None
    spectra: Spectra | None = None
    after: Spectra | None = None
    std: np.ndarray | None = None
    exact: np.ndarray | None = None
    v_s: float | None = None
    v_u: float | None = None
    scaling: str = "rms"


def _row(name: str, rms: Mapping[str, float], pct: float | None, axes) -> str:
    cells = " | ".join(f"{UNIT * rms[a]:.4g}" if rms.get(a) is not None else "-" for a in axes)
    return f"| {name} | {cells} | {'-' if pct is None else f'{pct:.1f} %'} |"


def markdown(summary: DesignSummary, measured: dict | None, figure_names: list[str]) -> str:
    """The report text: Table I predicted (and measured), certificates, filters, figures."""
    axes = summary.axes
    head = "| setting | " + " | ".join(f"e_{a}" for a in axes) + " | \\|\\|W^-1 E\\|\\|_F |"
    rule = "|---" * (len(axes) + 2) + "|"
    ref = summary.metrics["without"].get("fro_integral")
    lines = [
        "# stagehil design report",
        "",
        f"Status **{summary.status}** ({summary.message}); objective {summary.objective}; "
        f"{max(0, len(summary.iterations) - 1)} iterations.",
        "",
        "## Table I: RMS errors over all regions (nm, nrad)",
        "",
        "Predicted from the design data (`E = (I + G F)^-1 (I + G) E0`):",
        "",
        head,
        rule,
    ]
    for name in ("without", "initial", "optimized"):
        m = summary.metrics[name]
        fro = m.get("fro_integral")
        pct = 100.0 * np.sqrt(fro / ref) if ref and fro is not None else None  # null: not finite
        lines.append(_row(name, m.get("rms") or {}, pct, axes))
    if measured is not None:
        lines += ["", "Measured (the scans' spectra; `W` from the scan without filters):", "", head, rule]
        for name, row in measured.items():
            label = "without (before)" if name == "without" else "optimized (after)"
            lines.append(_row(label, row["rms"], row["fro_pct"], axes))
    lines += [
        "",
        "## MIMO stability certificates",
        "",
        "| filters | verdict | winding | min abs det | at (Hz) | reason |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("initial", "optimized"):
        c = summary.stability.get(name, {})
        md = c.get("min_distance")
        hz = c.get("min_distance_hz")
        reason = str(c.get("reason", "")).replace("|", "\\|")
        lines.append(
            f"| {name} | {c.get('verdict', '-')} | {c.get('winding_number', '-')} | "
            f"{'-' if md is None else f'{md:.3g}'} | {'-' if hz is None else f'{hz:.4g}'} | {reason} |"
        )
    lines += [
        "",
        "## Filters",
        "",
        "| filters | axis | f (Hz) | zeta | rho1 | rho2 |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("initial", "optimized"):
        for axis, res in summary.banks[name].filters.items():
            for r in res:
                lines.append(
                    f"| {name} | {axis} | {r.f_hz:.4g} | {r.zeta:.3g} | {r.rho1:.6g} | {r.rho2:.6g} |"
                )
    if figure_names:
        lines += ["", "## Figures", ""] + [f"![{n}]({n})" for n in figure_names]
    return "\n".join(lines) + "\n"


def write_report(out_dir: Path | str, inputs: ReportInputs) -> dict[str, Path]:
    """Write ``report.rrd``, ``report.md`` and the figures into ``out_dir`` (created; a symlinked
    ``out_dir`` is refused). Returns ``{name: path}``. Raises ValueError on inconsistent inputs."""
    out = Path(out_dir)
    if out.is_symlink():
        raise ValueError(f"{out}: the report directory is a symbolic link; refusing to write through it")
    summary = design_summary(inputs.result)
    frd, before, after = inputs.frd, inputs.spectra, inputs.after
    if after is not None and before is None:
        raise ValueError("--after needs --spectra (the scan without filters it is compared with)")
    for name, s in (("spectra", before), ("after", after)):
        if s is not None and s.outputs != summary.axes:
            raise ValueError(
                f"{s.source}: {name} outputs {s.outputs} differ from the design's axes {summary.axes}"
            )
    if after is not None:
        check_comparable(before, after)
    if frd is not None and frd.axes != summary.axes:
        raise ValueError(f"{frd.source}: FRD axes {frd.axes} differ from the design's axes {summary.axes}")
    out.mkdir(parents=True, exist_ok=True)
    chosen = resonance_frequencies(summary.banks["optimized"])
    designed = list(summary.banks["optimized"].axes)
    items: list = archetypes.gamma_items(summary)
    written: dict[str, Path] = {}
    figs: list[Path] = []
    curves = None
    if frd is not None:
        items += archetypes.frd_items(frd, inputs.std, inputs.exact)
        curves = design_curves(summary, frd, inputs.v_s, inputs.v_u)
        items += archetypes.sensitivity_items(curves, designed)
        items += archetypes.nyquist_items(curves, summary.stability)
        items += archetypes.loci_items(curves)
        if designed:  # a design without filtered axes has no SISO curves to compare
            figs.append(figures.sensitivity_figure(out / "fig09_sensitivity.png", curves, designed, chosen))
            figs.append(figures.nyquist_figure(out / "fig10_nyquist.png", curves, designed))
        figs.append(figures.loci_figure(out / "fig11_eigenvalue_loci.png", curves, summary.stability))
    measured = None
    labels = []
    if before is not None:
        measured = measured_table(before, after, inputs.scaling)
        b = spectra_curves(before)
        labels.append("before")
        items += archetypes.spectra_items("before", b)
        a = None
        if after is not None:
            a = spectra_curves(after)
            labels.append("after")
            items += archetypes.spectra_items("after", a)
        predicted = {}
        if frd is not None:
            inv = inverse_disturbance(frd, before)
            items += archetypes.inverse_disturbance_items(
                "before", before.freq_hz, inv, before.outputs, chosen
            )
            figs.insert(
                0,
                figures.inverse_disturbance_figure(
                    out / "fig08_inverse_disturbance.png", before.freq_hz, inv, before.outputs, chosen
                ),
            )
            predicted = {
                k: spectra_curves(predicted_spectra(frd, before, summary.banks[k]))
                for k in ("initial", "optimized")
            }
        worst = int(np.argmax(np.sum(np.abs(before.spectra) ** 2, axis=(0, 1))))
        t, e_before = time_series(before)
        e_after = time_series(after)[1][:, :, worst] if after is not None else None
        figs.append(
            figures.time_figure(
                out / "fig12_time_errors.png",
                t,
                e_before[:, :, worst],
                e_after,
                before.outputs,
                before.regions[worst],
            )
        )
        figs.append(figures.cas_figure(out / "fig13_cas.png", b, a, predicted, chosen))
    text = markdown(summary, measured, [p.name for p in figs])
    items.append(archetypes.table_item(text))
    bp = blueprint(
        frd=(frd.outputs, frd.inputs) if frd is not None else None,
        spectra_labels=labels,
        spectra_axes=summary.axes,
        inverse_disturbance=frd is not None and before is not None,
        design_axes=designed,
        design_curves=curves is not None,
    )
    written["rrd"] = write_rrd(out / "report.rrd", items, bp)
    md = out / "report.md"
    write_text_atomic(md, text)
    written["md"] = md
    for p in figs:
        written[p.stem] = p
    return written
