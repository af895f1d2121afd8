"""Measured figure against a design's predictions: the README's normalized Frobenius figure."""

from __future__ import annotations

import numpy as np
import pytest
from stagehil.axes import AXES
from stagehil.design.metrics import fro_integral, rms_over_regions, scaling
from stagehil.measure.comparison import compare, describe
from stagehil.spectra import Spectra

F = np.linspace(1.0, 20.0, 50)
REGIONS = tuple(f"r{k}" for k in range(1, 9))


def _spectra(seed: int) -> Spectra:
    rng = np.random.default_rng(seed)
    e = (rng.normal(size=(F.size, 6, 8)) + 1j * rng.normal(size=(F.size, 6, 8))) * np.logspace(-7, -6, 6)[
        :, None
    ]
    return Spectra(F, e, AXES, REGIONS)


def _design(e0: Spectra, method: str) -> dict:
    w = scaling(e0.spectra, method)
    return {
        "axes": list(AXES),
        "metrics": {"without": {"rms": dict(zip(AXES, rms_over_regions(e0.spectra).tolist(), strict=True))}},
        "prediction": {
            "steady_state": {"figure_pct": 80.0, "per_axis_pct": dict.fromkeys(AXES, 80.0)},
            "time_domain": None,
            "scaling": {"method": method, "w": dict(zip(AXES, w.tolist(), strict=True))},
            "grid": {"f_min_hz": 1.0, "f_max_hz": 20.0, "lines": F.size},
        },
    }


@pytest.mark.parametrize("method", ["rms", "mean"])
def test_measured_figure_is_the_frobenius_ratio(method: str) -> None:
    e0, e1 = _spectra(0), _spectra(1)
    c = compare(_design(e0, method), e1)
    w = scaling(e0.spectra, method)
    assert c["measured"]["figure_pct"] == pytest.approx(
        100 * np.sqrt(fro_integral(e1.spectra, w) / fro_integral(e0.spectra, w)), rel=1e-12
    )
    half = Spectra(F, 0.5 * e0.spectra, AXES, REGIONS)
    c = compare(_design(e0, method), half)
    assert c["measured"]["figure_pct"] == pytest.approx(50.0, rel=1e-12)
    assert all(v == pytest.approx(50.0, rel=1e-12) for v in c["measured"]["per_axis_pct"].values())
    assert c["time_domain"] is None and c["steady_state"]["figure_pct"] == 80.0
    text = describe(c)
    assert "measured 50.0 %" in text and "time domain not predicted" in text and "steady state 80.0 %" in text


def test_incomparable_scans_say_why() -> None:
    e0 = _spectra(0)
    other = Spectra(np.linspace(1.0, 20.0, 40), e0.spectra[:40], AXES, REGIONS)
    c = compare(_design(e0, "rms"), other)
    assert "grid" in c["error"] and "not compared" in describe(c)
    assert "no prediction" in compare({"axes": list(AXES)}, e0)["error"]
