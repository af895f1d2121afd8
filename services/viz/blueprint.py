"""The viewer layout: four tabs, Stage, FRD, Spectra and Design, over the entity paths of
:mod:`stagehil.viz.paths` (only the parts that a recording holds)."""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb
from stagehil import bus
from stagehil.viz import paths


def _stage_tab(stages: Sequence[str]) -> rrb.Container:
    parts = []
    for stage in stages:
        root = f"/stage/{stage}"
        views = [
            rrb.TimeSeriesView(origin=f"{root}/{group}", name=f"{stage} {group}")
            for group in bus.SIGNAL_GROUPS
        ]
        views.append(
            rrb.TimeSeriesView(contents=[f"{root}/region", f"{root}/phase"], name=f"{stage} region, phase")
        )
        views.append(rrb.StateTimelineView(origin=f"{root}/state", name=f"{stage} region / phase"))
        views.append(rrb.TextLogView(origin=paths.stage_experiments(stage), name=f"{stage} experiments"))
        parts.append(rrb.Grid(*views, grid_columns=2, name=stage))
    return rrb.Tabs(*parts, name="Stage") if len(parts) > 1 else rrb.Vertical(*parts, name="Stage")


def _frd_tab(outputs: Sequence[str], inputs: Sequence[str]) -> rrb.Container:
    mags, phases = [], []
    for y in outputs:
        for u in inputs:
            root = f"/frd/{y}/{u}"
            mags.append(
                rrb.TimeSeriesView(
                    contents=[
                        f"{root}/{q}" for q in ("magnitude_db", "upper_db", "lower_db", "exact_magnitude_db")
                    ],
                    name=f"|G| {y}/{u} (dB)",
                )
            )
            phases.append(
                rrb.TimeSeriesView(
                    contents=[f"{root}/phase_deg", f"{root}/exact_phase_deg"], name=f"phase {y}/{u} (deg)"
                )
            )
    cols = len(inputs)
    return rrb.Tabs(
        rrb.Grid(*mags, grid_columns=cols, name="magnitude"),
        rrb.Grid(*phases, grid_columns=cols, name="phase"),
        name="FRD",
    )


def _spectra_tab(labels: Sequence[str], axes: Sequence[str], inverse: bool) -> rrb.Container:
    parts = []
    if inverse:
        parts.append(
            rrb.Grid(
                *[
                    rrb.TimeSeriesView(
                        origin=paths.spectra(labels[0], "inverse_disturbance", a), name=f"||D+[:, {a}]||"
                    )
                    for a in axes
                ],
                name="inverse disturbance spectrum",
            )
        )
    for kind in ("cas", "error"):
        rows = [
            rrb.Horizontal(
                *[
                    rrb.TimeSeriesView(origin=paths.spectra(label, kind, a), name=f"{kind} {a} {label}")
                    for label in labels
                ],
                name=f"{kind} {a}",
            )
            for a in axes
        ]
        parts.append(
            rrb.Vertical(*rows, name="cumulative amplitude spectra" if kind == "cas" else "error spectra")
        )
    return rrb.Tabs(*parts, name="Spectra")


def _design_tab(axes: Sequence[str], curves: bool) -> rrb.Container:
    views: list = [rrb.TimeSeriesView(origin=paths.design("gamma"), name="gamma per iteration")]
    if curves:
        views += [
            rrb.TimeSeriesView(origin=paths.design("sensitivity", a), name=f"|S| {a} (dB)") for a in axes
        ]
        views.append(rrb.Spatial2DView(origin=paths.design("nyquist"), name="det(I + T(F - I))"))
        views.append(rrb.Spatial2DView(origin=paths.design("loci"), name="eigenvalue loci of G F"))
    views.append(rrb.TextDocumentView(origin=paths.design("table"), name="Table I"))
    return rrb.Grid(*views, name="Design")


def blueprint(
    *,
    stages: Sequence[str] = (),
    frd: tuple[Sequence[str], Sequence[str]] | None = None,
    spectra_labels: Sequence[str] = (),
    spectra_axes: Sequence[str] = (),
    inverse_disturbance: bool = False,
    design_axes: Sequence[str] | None = None,
    design_curves: bool = False,
) -> rrb.Blueprint:
    """Tabs Stage / FRD / Spectra / Design for what is recorded: ``stages`` ids, ``frd`` (outputs,
    inputs), spectra ``labels`` over ``spectra_axes``, the designed axes (None: no design)."""
    tabs = []
    if stages:
        tabs.append(_stage_tab(stages))
    if frd is not None:
        tabs.append(_frd_tab(*frd))
    if spectra_labels:
        tabs.append(_spectra_tab(spectra_labels, spectra_axes, inverse_disturbance))
    if design_axes is not None:
        tabs.append(_design_tab(design_axes, design_curves))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)
