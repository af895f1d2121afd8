"""The MIMO certificate against state-space truth (python-control): never ``stable`` for an unstable
loop, the winding equals the number of right-half-plane poles when it says ``unstable``.

The cases (``tests/certificate_truth.py``) are random 2-6 axis loops with lightly damped flexible
modes, a share of them unresolved by the FRD grid, on four grids (log 300 / 1000, the stage's
measurement grid, a union grid) with random, destabilizing and optimized-like filter banks.
"""

from __future__ import annotations

import json

import control
import numpy as np
import pytest
from certificate_truth import cases, filter_tf, issue_case
from stagehil.design.engine import certify_bank
from stagehil.design.stability import explain

N_CASES = 300  # ~3-8 s on a loaded 2-core machine: the tests using them are marked slow


@pytest.fixture(scope="module")
def verdicts():
    out = []
    for case in cases(seed=10, count=N_CASES):
        out.append((case, certify_bank([case.frd], case.bank)))
    return out


def test_issue_case_is_not_certified_stable():
    """180 Hz, zeta 0.005, between two lines of a 300-point log FRD, F(inf) = 4.5: truly unstable."""
    case = issue_case()
    assert case.n_rhp == 2
    cert = certify_bank([case.frd], case.bank)
    assert cert.verdict != "stable", cert.reason
    assert cert.verdict == "inconclusive" and "Hz" in cert.reason
    # the record names the interval holding the mode; the text is built from the record alone
    hit = [x for x in cert.findings if x.kind == "unresolved" and x.f_lo_hz < 179.8 < x.f_hi_hz]
    assert hit and hit[0].value > hit[0].limit
    assert explain(cert) == cert.reason and f"{hit[0].f_lo_hz:.4g} Hz" in cert.reason


def test_harness_frd_is_the_state_space_response():
    """The FRD handed to the certificate is the frequency response of the state-space loop whose poles
    are the truth (python-control evaluates it independently)."""
    case = next(cases(seed=3, count=1))
    f = case.frd.freq_hz[::37]
    G = case.frd.at(f)
    F = case.bank.response(f, case.frd.axes)
    blocks = []
    for axis in case.frd.axes:
        res = case.bank.filters[axis]
        blocks.append(
            control.tf2ss(control.tf(*map(list, filter_tf(res)))) if res else control.ss([], [], [], [[1.0]])
        )
    Fd = control.append(*blocks)
    resp = Fd(2j * np.pi * f)  # (n, n, n_f)
    np.testing.assert_allclose(np.diagonal(resp, axis1=0, axis2=1), F, rtol=1e-9)
    assert G.shape == (f.size, case.n, case.n)


@pytest.mark.slow
def test_zero_false_stable(verdicts):
    false_stable = [
        (c.grid, c.filters, c.n, c.n_rhp, v.reason) for c, v in verdicts if c.n_rhp and v.verdict == "stable"
    ]
    assert not false_stable, false_stable


@pytest.mark.slow
def test_unstable_verdicts_count_the_poles(verdicts):
    wrong = [
        (c.grid, c.filters, c.n, c.n_rhp, v.winding_number, v.reason)
        for c, v in verdicts
        if v.verdict == "unstable" and v.winding_number != c.n_rhp
    ]
    assert not wrong, wrong


@pytest.mark.slow
def test_sample_is_mixed_and_reasons_are_given(verdicts):
    truth = [c.n_rhp > 0 for c, _ in verdicts]
    assert sum(truth) >= 50 and len(truth) - sum(truth) >= 50
    assert sum(c.unresolved for c, _ in verdicts) >= 100
    for _, v in verdicts:
        assert v.reason
        json.dumps(v.to_dict(), allow_nan=False)


@pytest.mark.slow
def test_two_identical_loops_count_every_pole(verdicts):
    """A loop and its copy side by side (block diagonal, 2x the axes): twice the unstable poles, and the
    certificate's winding counts all of them (it reported half when the phase steps doubled)."""
    from stagehil.axes import AXES
    from stagehil.filters import FilterBank
    from stagehil.frd import FRD

    checked = 0
    for case, cert in verdicts:
        if case.n > 3 or cert.verdict != "unstable":
            continue
        n = case.n
        G = case.frd.response
        big = np.zeros((G.shape[0], 2 * n, 2 * n), complex)
        big[:, :n, :n], big[:, n:, n:] = G, G
        axes = AXES[: 2 * n]
        frd = FRD(case.frd.freq_hz, big, axes, axes)
        res = [case.bank.filters[a] for a in case.frd.axes]
        bank = FilterBank(tuple(zip(axes, res + res, strict=True)))
        twice = certify_bank([frd], bank)
        assert twice.verdict == "unstable" and twice.winding_number == 2 * case.n_rhp, twice.reason
        checked += 1
    assert checked >= 3
