"""Which filters the design returns, judged by the figure that will be measured (pure glue).

The CCP maximizes the steady-state objective on the scan windows. What the stage measures is the
same windows of the *whole* scan run with the filters: the ramp and step transients before each
window also pass through the filtered loop, and lightly damped slow closed-loop modes created by
the filters carry them into the windows. With a recorded scan, the time-domain prediction
(``stagehil.design.timedomain``) gives that measured figure. Acceptance: among the CCP's
accepted iterates (a few, evenly spaced along the path, always the last), the design returns the
certified-stable one with the best time-domain figure; if none beats no filter (100 %), it
returns no filter. Without a record it returns the CCP's last certified iterate, as before.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from stagehil.design.metrics import Evaluation
from stagehil.design.stability import StabilityCertificate
from stagehil.design.timedomain import ScanPredictor, TimeDomainPrediction
from stagehil.filters import FilterBank

MAX_CANDIDATES = 4  # time-domain predictions per design (~1 s each for a 40 s scan at 5 kHz)


@dataclass(frozen=True)
class Choice:
    """The accepted filters: ``index`` into the candidates (-1 = no filter), its bank, certificate
    and time-domain prediction, and every candidate's time-domain figure in % (None = not stable)."""

    index: int
    bank: FilterBank
    certificate: StabilityCertificate | None
    prediction: TimeDomainPrediction
    figures: list[float | None]
    note: str


def candidate_indices(n_history: int, last_certified: int, max_candidates: int = MAX_CANDIDATES) -> list[int]:
    """History indices to judge: ``last_certified`` and up to ``max_candidates - 1`` earlier iterates
    evenly spaced after the initial one (index 0), in increasing order."""
    if n_history <= 1:
        return [max(0, last_certified)]
    earlier = np.unique(np.linspace(1, last_certified, max_candidates).round().astype(int))
    return sorted({*earlier.tolist(), last_certified})


def choose_by_time_domain(
    predictor: ScanPredictor,
    banks: Sequence[FilterBank],
    certify: Callable[[FilterBank], StabilityCertificate],
    no_filter: FilterBank,
) -> Choice:
    """The certified-stable bank of ``banks`` with the lowest time-domain figure, or ``no_filter``
    if none predicts below 100 %. ``certify`` is called only on the banks tried, best first."""
    preds = []
    for bank in banks:
        try:
            preds.append(predictor.predict(bank))
        except ValueError:  # no decaying response: unstable with these filters
            preds.append(None)
    order = sorted((i for i, p in enumerate(preds) if p is not None), key=lambda i: preds[i].figure)
    figures: list[float | None] = [None if p is None else p.figure for p in preds]
    for i in order:
        if preds[i].figure >= 100.0:
            break
        cert = certify(banks[i])
        if cert.verdict == "stable":
            return Choice(i, banks[i], cert, preds[i], figures, "")
        figures[i] = None
    best = min((f for f in figures if f is not None), default=None)
    if best is None:
        note = "no candidate filter is certified stable; returning no filter"
    else:
        note = (
            "no candidate filter is predicted to lower the measured figure (best time-domain "
            f"figure {best:.1f} %); returning no filter"
        )
    return Choice(-1, no_filter, None, predictor.predict(None), figures, note)


def steady_state_figures(
    optimized: Evaluation, without: Evaluation, axes: Sequence[str]
) -> dict[str, float | dict[str, float]]:
    """``{"figure_pct", "per_axis_pct"}`` of the steady-state prediction (W-normalized Frobenius
    overall, RMS ratio per axis), no filter = 100."""
    return {
        "figure_pct": 100.0 * float(np.sqrt(optimized.fro_integral / without.fro_integral)),
        "per_axis_pct": {a: 100.0 * optimized.rms[a] / without.rms[a] for a in axes},
    }
