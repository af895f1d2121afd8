"""Time-domain prediction of a filtered scan, checked against a python-control simulation of the
stage's exact discrete loop (an independent code path: state space in the time domain vs the
FRD on DFT bins)."""

from __future__ import annotations

import functools
import math

import control
import numpy as np
import pytest
from stagehil.axes import AXES
from stagehil.bus import PHASES
from stagehil.datafile import DataError
from stagehil.design.acceptance import candidate_indices, choose_by_time_domain
from stagehil.design.config import AxisConfig, DesignConfig
from stagehil.design.engine import certify_bank, design
from stagehil.design.timedomain import ScanPredictor, ScanRecord, load_scan_record, predict_scan
from stagehil.discrete import discretize
from stagehil.filters import FilterBank, Resonance
from stagehil.frd import FRD
from stagehil.spectra import Spectra
from stagehil.stage.controller import design_controller
from stagehil.stage.model import closed_loop_matrix, load_stage_params, plant_discrete, sampled_open_loop
from stagehil.stage.runner import filter_state_space

RATE = 5000.0
PARAMS = load_stage_params()
CONTROLLER = design_controller(PARAMS, RATE)


@functools.cache
def _exact_frd() -> FRD:
    f = np.concatenate([np.arange(0.05, 20.0, 0.05), np.logspace(np.log10(20.0), np.log10(2400.0), 600)[1:]])
    return FRD(f, sampled_open_loop(PARAMS, f, RATE, CONTROLLER), AXES, AXES, source="exact G")


def _open_loop_ss() -> control.StateSpace:
    """``G`` (u_G -> y) of the runner's loop: ZOH plant after the discrete controller, dt = 1 / RATE."""
    Ad, Bd, Cp, _ = plant_discrete(PARAMS, 1.0 / RATE)
    Bp = Bd[:, :6]
    Ac, Bc, Cc, Dc = CONTROLLER.state_space()
    n_p, n_c = Ad.shape[0], Ac.shape[0]
    A = np.block([[Ad, Bp @ Cc], [np.zeros((n_c, n_p)), Ac]])
    B = np.vstack([Bp @ Dc, Bc])
    C = np.hstack([Cp, np.zeros((6, n_c))])
    return control.ss(A, B, C, np.zeros((6, 6)), 1.0 / RATE)


def _bank(zeta: float) -> FilterBank:
    def peak(f: float, gain: float) -> Resonance:
        return Resonance(f, zeta, rho1=2 * zeta * 2 * math.pi * f * gain, rho2=0.0)

    return FilterBank(
        {"x": [peak(3.1, 1.5), peak(8.0, 1.0)], "z": [peak(5.7, 1.5)], "theta_y": [peak(4.0, 1.0)]}
    )


def _record(seed: int = 0) -> ScanRecord:
    """A scan-like record: 8 regions of ramp / 1.5 s constant / ramp / step, large smooth transients
    outside the constant phases, disturbance lines and noise everywhere (m / rad)."""
    rng = np.random.default_rng(seed)
    parts = [("idle", 0, 0.3)]
    for r in range(1, 9):
        parts += [("accelerate", r, 0.15), ("constant", r, 1.5), ("decelerate", r, 0.15), ("step", r, 0.5)]
    region = np.concatenate([np.full(round(d * RATE), r) for _, r, d in parts])
    phase = np.concatenate([np.full(round(d * RATE), PHASES.index(p)) for p, _, d in parts])
    n = region.size
    t = np.arange(n) / RATE
    transient = np.where(phase != PHASES.index("constant"), 1.0, 0.0)
    transient = np.convolve(transient, np.hanning(501) / 250.0, mode="same")
    e = np.empty((n, 6))
    for j in range(6):
        lines = sum(
            a * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
            for f, a in ((3.1, 20e-9), (5.7, 15e-9), (8.0, 10e-9), (12.4, 5e-9))
        )
        e[:, j] = lines + 80e-9 * transient * rng.normal() + 2e-9 * rng.normal(size=n)
    return ScanRecord(RATE, e, region, phase, AXES, window_s=1.0, detrend="linear", t0_s=12.0)


def _simulate(record: ScanRecord, bank: FilterBank) -> np.ndarray:
    """``e1 = (I + G F)^-1 (I + G) e0`` simulated in the time domain from the arming sample (the
    first acceleration) on, every state starting at zero there; ``e1 = e0`` before."""
    G = _open_loop_ss()
    F = control.ss(*filter_state_space(discretize(bank, RATE)), 1.0 / RATE)
    eye = control.ss(np.zeros((0, 0)), np.zeros((0, 6)), np.zeros((6, 0)), np.eye(6), 1.0 / RATE)
    sys = control.feedback(eye, G * F) * (eye + G)
    k0 = int(np.argmax(record.phase == PHASES.index("accelerate")))
    resp = control.forced_response(sys, U=record.error[k0:].T)
    return np.concatenate([record.error[:k0], np.asarray(resp.outputs).T])


@pytest.mark.slow
@pytest.mark.parametrize("zeta", [0.05, 0.01])
def test_prediction_matches_time_domain_simulation(zeta: float) -> None:
    record, bank = _record(), _bank(zeta)
    radius = np.max(
        np.abs(
            np.linalg.eigvals(
                closed_loop_matrix(PARAMS, RATE, CONTROLLER, filter_state_space(discretize(bank, RATE)))
            )
        )
    )
    assert radius < 1.0  # a stable loop (else neither path means anything)
    predictor = ScanPredictor(record, _exact_frd())
    e1, _ = predictor.filtered_error(bank)
    assert record.arm_index == round(0.3 * RATE)
    np.testing.assert_array_equal(e1[: record.arm_index], record.error[: record.arm_index])
    reference = _simulate(record, bank)
    scale = np.max(np.abs(reference), axis=0)
    assert (
        np.max(np.abs(e1 - reference) / scale) < 1e-4
    )  # measured here: 5e-7 (zeta 0.05), 7e-6 (zeta 0.01): FRD interpolation
    assert np.max(np.abs(e1[:, [1, 2, 4]] - record.error[:, [1, 2, 4]])) < 0.2 * np.max(np.abs(record.error))
    pred = predictor.predict(bank)
    sim = record.spectra(reference)
    w = predictor.w
    fig_sim = 100 * np.sqrt(
        np.sum(np.abs(sim.spectra / w[None, :, None]) ** 2)
        / np.sum(np.abs(predictor.E0.spectra / w[None, :, None]) ** 2)
    )
    assert abs(pred.figure - fig_sim) < 0.05  # points of %
    for i, a in enumerate(AXES):
        p0 = np.sum(np.abs(predictor.E0.spectra[:, i]) ** 2)
        assert abs(pred.per_axis[a] - 100 * np.sqrt(np.sum(np.abs(sim.spectra[:, i]) ** 2) / p0)) < 0.05
    assert pred.per_axis["y"] == pytest.approx(100.0, abs=0.5)  # unfiltered, weakly coupled axis


def test_no_filter_is_the_record() -> None:
    record = _record(1)
    pred = predict_scan(record, _exact_frd(), None)
    np.testing.assert_array_equal(pred.error, record.error)
    assert pred.figure == pytest.approx(100.0, abs=1e-9)
    assert all(v == pytest.approx(100.0, abs=1e-9) for v in pred.per_axis.values())
    empty = ScanPredictor(record, _exact_frd()).predict(FilterBank({}))
    assert empty.figure == pytest.approx(100.0, abs=1e-9)


def test_record_round_trip_in_spectra_npz(tmp_path) -> None:
    record = _record(2)
    spectra = record.spectra()
    path = tmp_path / "scan.npz"
    spectra.save(path, extra=record.to_arrays())
    assert Spectra.load(path) == spectra
    back = load_scan_record(path)
    assert back is not None
    np.testing.assert_array_equal(back.region, record.region)
    np.testing.assert_array_equal(back.phase, record.phase)
    np.testing.assert_allclose(back.error, record.error, rtol=1e-6, atol=1e-15)  # float32 storage
    assert (back.window_s, back.detrend, back.t0_s, back.outputs) == (1.0, "linear", 12.0, AXES)
    np.testing.assert_allclose(
        back.spectra().spectra, spectra.spectra, rtol=1e-5, atol=1e-6 * np.abs(spectra.spectra).max()
    )
    plain = tmp_path / "plain.npz"
    spectra.save(plain)
    assert load_scan_record(plain) is None


def test_bad_record_is_refused() -> None:
    record = _record(3)
    arrays = record.to_arrays()
    arrays["scan_label_start"] = arrays["scan_label_start"][::-1]
    with pytest.raises(DataError, match="scan_label_start"):
        ScanRecord.from_arrays(arrays, "bad.npz")
    arrays = record.to_arrays()
    arrays["scan_detrend"] = np.array("cubic")
    with pytest.raises(DataError, match="scan_detrend must be one of"):
        ScanRecord.from_arrays(arrays, "bad.npz")
    del arrays["scan_error"]
    with pytest.raises(DataError, match=r"bad.npz: scan record incomplete, missing \['scan_error'\]"):
        ScanRecord.from_arrays(arrays, "bad.npz")
    with pytest.raises(DataError, match="scan_error must be"):
        ScanRecord(RATE, record.error[:, :3], record.region, record.phase, AXES, 1.0, "linear")
    frd = _exact_frd().select(["x", "y", "theta_z", "z", "theta_y", "theta_x"])
    with pytest.raises(DataError, match="differ from the FRD outputs"):
        ScanPredictor(record, frd)


@pytest.mark.slow
def test_acceptance_keeps_the_best_time_domain_figure_and_never_worse_than_no_filter() -> None:
    record, frd = _record(4), _exact_frd()
    predictor = ScanPredictor(record, frd)
    good = _bank(0.05)
    zeta = 0.05
    worse = FilterBank({"x": [Resonance(3.1, zeta, rho1=-2 * zeta * 2 * math.pi * 3.1 * 0.5, rho2=0.0)]})
    calls = []

    def certify(bank: FilterBank):
        calls.append(bank)
        return certify_bank([frd], bank)

    assert predictor.predict(worse).figure > 100.0 > predictor.predict(good).figure
    only_worse = choose_by_time_domain(predictor, [worse], certify, FilterBank({}))
    assert only_worse.index == -1 and only_worse.prediction.figure == pytest.approx(100.0)
    assert "returning no filter" in only_worse.note and calls == []  # worse than none: not even certified
    both = choose_by_time_domain(predictor, [worse, good], certify, FilterBank({}))
    assert both.index == 1 and both.bank == good and both.certificate.verdict == "stable"
    assert both.figures[0] > 100.0 and both.figures[1] == pytest.approx(predictor.predict(good).figure)
    assert candidate_indices(8, 7) == [1, 3, 5, 7] and candidate_indices(1, 0) == [0]


@pytest.mark.slow
def test_design_reports_and_accepts_by_the_time_domain_prediction() -> None:
    record, frd = _record(5), _exact_frd()
    spectra = record.spectra()
    config = DesignConfig(axes={a: AxisConfig(None, 2, 0.5) for a in ("x", "z")})
    plain = design([frd], spectra, config).to_json()["prediction"]
    assert plain["time_domain"] is None and plain["time_domain_candidates_pct"] is None
    result = design([frd], spectra, config, record=record)
    pred = result.to_json()["prediction"]
    independent = ScanPredictor(record, frd, spectra.freq_hz).predict(result.optimized)
    assert pred["time_domain"]["figure_pct"] == pytest.approx(independent.figure, abs=1e-9)
    assert pred["time_domain"]["figure_pct"] == pytest.approx(min(pred["time_domain_candidates_pct"]))
    assert pred["time_domain"]["figure_pct"] < 100.0
    m = result.metrics
    assert pred["steady_state"]["figure_pct"] == pytest.approx(
        100 * math.sqrt(m["optimized"].fro_integral / m["without"].fro_integral)
    )
    assert pred["grid"] == {"f_min_hz": 1.0, "f_max_hz": 20.0, "lines": 1000}
    assert "time-domain acceptance" in result.ccp.message
