"""Product objects -> rerun archetypes and columns (pure: nothing is sent here).

Every function returns a list of :class:`Columns` (one ``send_columns`` call: an entity, one
timeline and its component columns) and :class:`Static` (one static ``log``) items, on the entity
paths of :mod:`stagehil.viz.paths`; :func:`send` hands them to a recording stream.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
from stagehil import bus
from stagehil.axes import AXES
from stagehil.frd import FRD
from stagehil.viz import paths
from stagehil.viz.analysis import DesignCurves, DesignSummary, SpectraCurves
from stagehil.viz.style import AXIS_COLORS, COLORS

GROUPS = bus.SIGNAL_GROUPS


@dataclass(frozen=True)
class Columns:
    """One ``send_columns`` call: ``times`` on ``timeline`` (``kind`` "duration" in s or "sequence")."""

    entity: str
    timeline: str
    kind: str
    times: np.ndarray
    columns: Any  # rerun ComponentColumnList


@dataclass(frozen=True)
class Static:
    entity: str
    archetype: Any


Item = Columns | Static


def send(rec: rr.RecordingStream, items: Iterable[Item]) -> None:
    """Send the items to ``rec`` (columns batched per call, statics logged once)."""
    for item in items:
        if isinstance(item, Static):
            rec.log(item.entity, item.archetype, static=True)
        else:
            index = (
                rr.TimeColumn(item.timeline, duration=item.times)
                if item.kind == "duration"
                else rr.TimeColumn(item.timeline, sequence=item.times)
            )
            rec.send_columns(item.entity, indexes=[index], columns=item.columns)


def _scalars(entity: str, timeline: str, kind: str, times: np.ndarray, values: np.ndarray) -> Columns:
    return Columns(entity, timeline, kind, times, rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


def _line(entity: str, name: str, color: Sequence[int], width: float = 1.5) -> Static:
    return Static(entity, rr.SeriesLines(names=name, colors=[tuple(color)], widths=width))


def _on_frequency(entity: str, freq_hz: np.ndarray, values: np.ndarray) -> Columns:
    """Scalars on ``log_frequency``; lines that round to the same micro-decade keep the first,
    non-finite values (a bound that does not apply there) are left out."""
    idx = paths.log_frequency_index(freq_hz)
    keep = np.concatenate([[True], np.diff(idx) != 0]) & np.isfinite(values)
    return _scalars(entity, paths.LOG_FREQUENCY, "sequence", idx[keep], np.asarray(values)[keep])


def db(x: np.ndarray) -> np.ndarray:
    """``20 log10 |x|``."""
    with np.errstate(divide="ignore"):
        return 20.0 * np.log10(np.abs(x))


# --- stage time series -------------------------------------------------------------------------


def stage_styles(stage: str) -> list[Static]:
    """Series names and colours of a stage's signals (static): one series per axis in each group."""
    out = []
    for group in GROUPS:
        out.append(
            Static(
                paths.stage_signal(stage, group),
                rr.SeriesLines(
                    names=[f"{group} {axis}" for axis in AXES],
                    colors=[AXIS_COLORS[axis] for axis in AXES],
                    widths=[1.0] * len(AXES),
                ),
            )
        )
    for name in ("region", "phase"):
        out.append(_line(paths.stage_scalar(stage, name), name, COLORS["marker"], 1.0))
    return out


def stage_columns(
    stage: str, data: np.ndarray, previous: tuple[int, int] | None = None
) -> tuple[list[Columns], tuple[int, int] | None]:
    """Columns of consecutive signal batches ``data`` (rows, len(bus.COLUMNS)) of one stage.

    Returns the items and the last ``(region, phase)``, to pass as ``previous`` with the next
    block so a transition across blocks is marked once."""
    if data.ndim != 2 or data.shape[1] != len(bus.COLUMNS):
        raise ValueError(f"signal data must be (rows, {len(bus.COLUMNS)}), got {data.shape}")
    if data.shape[0] == 0:
        return [], previous
    t = data[:, 0]
    items = []
    n = data.shape[0]
    lengths = np.full(n, len(AXES))
    for group in GROUPS:  # one entity per group, one scalar per axis in each row (AXES order)
        start = bus.COLUMNS.index(f"{group}.{AXES[0]}")
        block = np.ascontiguousarray(data[:, start : start + len(AXES)]).ravel()
        columns = rr.Scalars.columns(scalars=block).partition(lengths)
        items.append(Columns(paths.stage_signal(stage, group), paths.STAGE_TIME, "duration", t, columns))
    region = np.round(data[:, bus.COLUMNS.index("region")]).astype(int)
    phase = np.round(data[:, bus.COLUMNS.index("phase")]).astype(int)
    items.append(_scalars(paths.stage_scalar(stage, "region"), paths.STAGE_TIME, "duration", t, region))
    items.append(_scalars(paths.stage_scalar(stage, "phase"), paths.STAGE_TIME, "duration", t, phase))
    for name, values, label in (("region", region, region_label), ("phase", phase, phase_label)):
        prev = None if previous is None else previous[0 if name == "region" else 1]
        change = np.flatnonzero(np.diff(np.concatenate([[values[0] - 1 if prev is None else prev], values])))
        if change.size:
            states = [label(int(v)) for v in values[change]]
            items.append(
                Columns(
                    paths.stage_state(stage, name),
                    paths.STAGE_TIME,
                    "duration",
                    t[change],
                    rr.StateChange.columns(state=states),
                )
            )
    return items, (int(region[-1]), int(phase[-1]))


def region_label(region: int) -> str:
    return "none" if region == 0 else f"r{region}"


def phase_label(phase: int) -> str:
    return bus.PHASES[phase] if 0 <= phase < len(bus.PHASES) else f"phase {phase}"


def experiment_columns(stage: str, records: Sequence[dict], t: Sequence[float]) -> list[Columns]:
    """TextLog lines of end-of-experiment records at stage times ``t`` (s)."""
    if not records:
        return []
    text = [
        f"{r['experiment']}: {r['state']}, {r['samples']} samples, {r['batches']} batches"
        + (f" ({r['error']})" if r.get("error") else "")
        for r in records
    ]
    level = [
        "INFO" if r["state"] == "done" else "WARN" if r["state"] == "stopped" else "ERROR" for r in records
    ]
    return [
        Columns(
            paths.stage_experiments(stage),
            paths.STAGE_TIME,
            "duration",
            np.asarray(t, dtype=float),
            rr.TextLog.columns(text=text, level=level),
        )
    ]


# --- FRD ---------------------------------------------------------------------------------------


def frd_items(frd: FRD, std: np.ndarray | None = None, exact: np.ndarray | None = None) -> list[Item]:
    """Magnitude (dB) and phase (deg, unwrapped) of every element of ``frd`` on ``log_frequency``;
    ``std`` (n_f, n_y, n_u) adds the band ``|G| +- std`` (the lower edge left out where std >= |G|); ``exact``
    (n_f, n_y, n_u) the true ``G`` on the same grid."""
    G = frd.response
    for name, arr in (("std", std), ("exact", exact)):
        if arr is not None and np.shape(arr) != G.shape:
            raise ValueError(f"FRD {name} must have the response's shape {G.shape}, got {np.shape(arr)}")
    f = frd.freq_hz
    items: list[Item] = []
    phase = np.degrees(np.unwrap(np.angle(G), axis=0))
    exact_phase = None if exact is None else np.degrees(np.unwrap(np.angle(exact), axis=0))
    for i, y in enumerate(frd.outputs):
        for j, u in enumerate(frd.inputs):
            p = functools.partial(paths.frd_element, y, u)
            items += [
                _line(p("magnitude_db"), f"|G| {y}/{u}", COLORS["measured"]),
                _on_frequency(p("magnitude_db"), f, db(G[:, i, j])),
                _line(p("phase_deg"), f"phase {y}/{u}", COLORS["measured"]),
                _on_frequency(p("phase_deg"), f, phase[:, i, j]),
            ]
            if std is not None:
                mag = np.abs(G[:, i, j])
                items += [
                    _line(p("upper_db"), "|G| + std", COLORS["band"], 1.0),
                    _on_frequency(p("upper_db"), f, db(mag + std[:, i, j])),
                    _line(p("lower_db"), "|G| - std", COLORS["band"], 1.0),
                    _on_frequency(
                        p("lower_db"), f, db(np.where(mag > std[:, i, j], mag - std[:, i, j], np.nan))
                    ),
                ]
            if exact is not None:
                items += [
                    _line(p("exact_magnitude_db"), "exact |G|", COLORS["exact"], 1.0),
                    _on_frequency(p("exact_magnitude_db"), f, db(exact[:, i, j])),
                    _line(p("exact_phase_deg"), "exact phase", COLORS["exact"], 1.0),
                    _on_frequency(p("exact_phase_deg"), f, exact_phase[:, i, j]),
                ]
    return items


# --- spectra -----------------------------------------------------------------------------------


def spectra_items(label: str, curves: SpectraCurves) -> list[Item]:
    """``|E|`` and the CAS per axis and region (line amplitudes, error units)."""
    items: list[Item] = []
    color = COLORS["after"] if label == "after" else COLORS["before"]
    for i, axis in enumerate(curves.outputs):
        for e, region in enumerate(curves.regions):
            for kind, values in (("error", curves.magnitude), ("cas", curves.cas)):
                entity = paths.spectra(label, kind, axis, region)
                items += [
                    _line(entity, f"{kind} {axis} {region} ({label})", color, 1.0),
                    _on_frequency(entity, curves.freq_hz, values[:, i, e]),
                ]
    return items


def inverse_disturbance_items(
    label: str,
    freq_hz: np.ndarray,
    inverse: np.ndarray,
    axes: Sequence[str],
    resonances: Mapping[str, Sequence[float]],
) -> list[Item]:
    """``||D^+[:, k]||`` per axis and the chosen resonances as points on it (journal Fig. 8)."""
    items: list[Item] = []
    for k, axis in enumerate(axes):
        entity = paths.spectra(label, "inverse_disturbance", axis)
        items += [
            _line(entity, f"||D+[:, {axis}]||", COLORS["measured"]),
            _on_frequency(entity, freq_hz, inverse[:, k]),
        ]
        fr = np.asarray(sorted(resonances.get(axis, ())), dtype=float)
        fr = fr[(fr >= freq_hz[0]) & (fr <= freq_hz[-1])]
        if fr.size:
            marks = f"{entity}/resonances"
            items += [
                Static(
                    marks,
                    rr.SeriesPoints(
                        names="resonances", colors=[COLORS["resonance"]], markers="diamond", marker_sizes=6.0
                    ),
                ),
                _on_frequency(marks, fr, np.interp(fr, freq_hz, inverse[:, k])),
            ]
    return items


# --- design ------------------------------------------------------------------------------------


def gamma_items(summary: DesignSummary) -> list[Item]:
    its = [it for it in summary.iterations if it.get("gamma") is not None]
    if not its:
        return []
    return [
        _line(paths.design("gamma"), "gamma", COLORS["optimized"]),
        _scalars(
            paths.design("gamma"),
            paths.ITERATION,
            "sequence",
            np.array([it["k"] for it in its], dtype=np.int64),
            np.array([it["gamma"] for it in its]),
        ),
    ]


def sensitivity_items(curves: DesignCurves, axes: Sequence[str]) -> list[Item]:
    """SISO ``|S|`` (dB) without / initial / optimized and the bounds, per designed axis."""
    items: list[Item] = []
    for axis in axes:
        k = curves.axes.index(axis)
        for setting in paths.SETTINGS:
            entity = paths.design("sensitivity", axis, setting)
            items += [
                _line(entity, f"|S| {setting}", COLORS[setting]),
                _on_frequency(entity, curves.freq_hz, db(curves.siso_s[setting][:, k])),
            ]
        for name, bounds in (("bound_ws", curves.s_max), ("bound_vu", curves.s_min)):
            if axis in bounds:
                entity = paths.design("sensitivity", axis, name)
                items += [
                    _line(
                        entity,
                        "1 / |w_s|" if name == "bound_ws" else "1 / |w_u|",
                        COLORS["bound"] if name == "bound_ws" else COLORS["bound_vu"],
                        1.0,
                    ),
                    _on_frequency(entity, curves.freq_hz, db(bounds[axis])),
                ]
    return items


def _plane(z: np.ndarray) -> np.ndarray:
    """Complex -> 2D points (x = Re, y = -Im: the 2D view's y axis points down)."""
    return np.column_stack([z.real, -z.imag])


def nyquist_items(curves: DesignCurves, stability: Mapping[str, Mapping]) -> list[Item]:
    """``det(I + T(F - I))`` over the band and its mirror image, with the winding number."""
    items: list[Item] = [
        Static(
            paths.design("nyquist", "origin"),
            rr.Points2D([[0.0, 0.0]], colors=[COLORS["bound"]], radii=0.01, labels="0"),
        )
    ]
    for setting, d in curves.det.items():
        cert = stability.get(setting, {})
        label = f"{setting}: winding {cert.get('winding_number')}, {cert.get('verdict', '?')}"
        closed = np.concatenate([d, np.conj(d[::-1])])
        items.append(
            Static(
                paths.design("nyquist", setting),
                rr.LineStrips2D([_plane(closed)], colors=[COLORS[setting]], labels=label, radii=0.002),
            )
        )
    return items


def loci_items(curves: DesignCurves) -> list[Item]:
    """Eigenvalue loci of ``G F`` per setting (one strip per tracked eigenvalue) and the point -1."""
    items: list[Item] = [
        Static(
            paths.design("loci", "critical"),
            rr.Points2D([[-1.0, 0.0]], colors=[COLORS["bound"]], radii=0.02, labels="-1"),
        )
    ]
    for setting, lam in curves.loci.items():
        for k in range(lam.shape[1]):
            items.append(
                Static(
                    paths.design("loci", setting, str(k)),
                    rr.LineStrips2D(
                        [_plane(lam[:, k])],
                        colors=[COLORS[setting]],
                        labels=f"{setting} eigenvalue {k}",
                        radii=0.002,
                    ),
                )
            )
    return items


def table_item(markdown: str) -> Static:
    return Static(paths.design("table"), rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))
