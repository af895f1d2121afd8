"""Tests of the data-only MIMO stability certificate against closed-loop pole computations.

The reference is independent of the certificate: random plants (suspension + flexible modes with
cross-coupling), decentralized lead(-integral) controllers and resonant filters are realized in state
space, the loop ``e -> F -> C -> P -> y`` is closed with unity negative feedback and its poles come from
``numpy.linalg.eigvals`` of the closed-loop A matrix.  The FRD fed to the certificate is evaluated from
the modal/transfer-function formulas on a log grid.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from stagehil.design.stability import (
    StabilityCertificate,
    certify,
    certify_many,
    eigenvalue_loci,
)

N_RANDOM = 60
N_F = 3000
# a draw is only used when no closed-loop pole is this close to the imaginary axis (relative to its
# magnitude): the truth "stable/unstable" must be unambiguous
POLE_MARGIN = 1e-6

SS = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


# ----------------------------------------------------------------------------------------------
# state-space reference model


def tf2ss(num: np.ndarray, den: np.ndarray) -> SS:
    """Controllable canonical realization of a proper SISO transfer function (0 states if static)."""
    num = np.atleast_1d(np.asarray(num, float))
    den = np.atleast_1d(np.asarray(den, float))
    num, den = num / den[0], den / den[0]
    m = len(den) - 1
    num = np.concatenate([np.zeros(m + 1 - len(num)), num])
    A = np.zeros((m, m))
    B = np.zeros((m, 1))
    if m:
        A[0, :] = -den[1:]
        A[1:, :-1] = np.eye(m - 1)
        B[0, 0] = 1.0
    C = (num[1:] - num[0] * den[1:]).reshape(1, m)
    return A, B, C, np.array([[num[0]]])


def diag_ss(tfs: list[tuple[np.ndarray, np.ndarray]]) -> SS:
    """Diagonal MIMO system from SISO transfer functions."""
    mats = [tf2ss(num, den) for num, den in tfs]
    n, nx = len(mats), sum(a.shape[0] for a, _, _, _ in mats)
    A, B, C, D = np.zeros((nx, nx)), np.zeros((nx, n)), np.zeros((n, nx)), np.zeros((n, n))
    o = 0
    for k, (a, b, c, d) in enumerate(mats):
        m = a.shape[0]
        A[o : o + m, o : o + m] = a
        B[o : o + m, k] = b[:, 0]
        C[k, o : o + m] = c[0]
        D[k, k] = d[0, 0]
        o += m
    return A, B, C, D


def series(s1: SS, s2: SS) -> SS:
    """u -> s1 -> s2 -> y."""
    A1, B1, C1, D1 = s1
    A2, B2, C2, D2 = s2
    A = np.block([[A1, np.zeros((A1.shape[0], A2.shape[0]))], [B2 @ C1, A2]])
    return A, np.vstack([B1, B2 @ D1]), np.hstack([D2 @ C1, C2]), D2 @ D1


def feedback_poles(L: SS) -> np.ndarray:
    """Poles of the unity negative feedback loop around L."""
    A, B, C, D = L
    return np.linalg.eigvals(A - B @ np.linalg.solve(np.eye(D.shape[0]) + D, C))


def ss_frd(sys: SS, s: np.ndarray) -> np.ndarray:
    A, B, C, D = sys
    X = np.linalg.solve(s[:, None, None] * np.eye(A.shape[0]) - A, np.broadcast_to(B, (len(s), *B.shape)))
    return C @ X + D


@dataclass
class Loop:
    modes: list[dict]
    ctf: list[tuple[np.ndarray, np.ndarray]]  # controller per axis (num, den) in s (rad/s)
    plant: SS
    fc: np.ndarray  # crossover targets per axis, Hz


def draw_loop(rng: np.random.Generator, n: int) -> Loop | None:
    """Random coupled plant (n suspension modes + 1..3 flexible modes) with a decentralized lead
    (+ integral) controller per axis; None if the baseline closed loop is not stable."""
    coup = rng.uniform(0.0, 0.4)
    modes = []
    for i in range(n):
        e = np.eye(n)[i]
        modes.append(
            dict(
                w=2 * np.pi * rng.uniform(0.2, 2.0),
                z=rng.uniform(0.02, 0.1),
                m=rng.uniform(0.5, 5.0),
                b=e + coup * rng.standard_normal(n),
                c=e + coup * rng.standard_normal(n),
            )
        )
    for _ in range(int(rng.integers(1, 4))):
        modes.append(
            dict(
                w=2 * np.pi * rng.uniform(40, 400),
                z=rng.uniform(0.005, 0.03),
                m=rng.uniform(0.5, 5.0),
                b=0.5 * rng.standard_normal(n),
                c=0.5 * rng.standard_normal(n),
            )
        )
    fc = rng.uniform(5.0, 30.0, size=n)
    integral = rng.random() < 0.5
    ctf = []
    for k in range(n):
        wc = 2 * np.pi * fc[k]
        num, den = np.array([3 / wc, 1.0]), np.array([1 / (3 * wc), 1.0])
        if integral:
            num, den = np.polymul(num, [1.0, wc / 10]), np.polymul(den, [1.0, 0.0])
        s = 1j * wc
        pkk = sum(
            md["c"][k] * md["b"][k] / (md["m"] * (s**2 + 2 * md["z"] * md["w"] * s + md["w"] ** 2))
            for md in modes
        )
        ctf.append((num / abs(pkk * np.polyval(num, s) / np.polyval(den, s)), den))
    nm = len(modes)
    A, B, C = np.zeros((2 * nm, 2 * nm)), np.zeros((2 * nm, n)), np.zeros((n, 2 * nm))
    for i, md in enumerate(modes):
        A[2 * i, 2 * i + 1] = 1.0
        A[2 * i + 1, 2 * i] = -(md["w"] ** 2)
        A[2 * i + 1, 2 * i + 1] = -2 * md["z"] * md["w"]
        B[2 * i + 1] = md["b"] / md["m"]
        C[:, 2 * i] = md["c"]
    loop = Loop(modes, ctf, (A, B, C, np.zeros((n, n))), fc)
    p0 = feedback_poles(series(diag_ss(ctf), loop.plant))
    return loop if p0.real.max() < -POLE_MARGIN * max(1.0, np.abs(p0).max()) else None


Resonances = list[tuple[float, float, float, float]]  # (rho1, rho2, zeta, w [rad/s]) per resonance


def draw_filter(rng: np.random.Generator, n: int, fc: np.ndarray, gmax: float = 4.0) -> list[Resonances]:
    """0..2 resonances per axis near crossover; peak gain of each term log-uniform in [0.1, gmax]."""
    out = []
    for k in range(n):
        res = []
        for _ in range(int(rng.integers(0, 3))):
            w = 2 * np.pi * fc[k] * math.exp(rng.uniform(math.log(0.2), math.log(3.0)))
            z = rng.uniform(0.02, 0.3)
            g = math.exp(rng.uniform(math.log(0.1), math.log(gmax)))
            th = rng.uniform(0, 2 * np.pi)
            res.append((g * 2 * z * math.cos(th) * w, g * 2 * z * math.sin(th), z, w))
        out.append(res)
    return out


def filter_tf(res: Resonances) -> tuple[np.ndarray, np.ndarray]:
    num, den = np.array([1.0]), np.array([1.0])
    for rho1, rho2, z, w in res:
        d = np.array([1.0, 2 * z * w, w**2])
        num = np.polyadd(np.polymul(num, d), np.polymul(den, [rho2, rho1, 0.0]))
        den = np.polymul(den, d)
    return num, den


def filter_frd(res: Resonances, s: np.ndarray) -> np.ndarray:
    F = np.ones_like(s)
    for rho1, rho2, z, w in res:
        F = F + (rho1 * s + rho2 * s**2) / (s**2 + 2 * z * w * s + w**2)
    return F


def loop_frd(loop: Loop, filt: list[Resonances], freq_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """G = P C (n_f, n, n) and the filter diagonal F (n_f, n), from the modal / tf formulas."""
    s = 2j * np.pi * freq_hz
    n = len(loop.ctf)
    P = np.zeros((len(s), n, n), complex)
    for md in loop.modes:
        den = s**2 + 2 * md["z"] * md["w"] * s + md["w"] ** 2
        P += np.outer(md["c"], md["b"] / md["m"]) / den[:, None, None]
    Cd = np.stack([np.polyval(num, s) / np.polyval(den, s) for num, den in loop.ctf], axis=1)
    F = np.stack([filter_frd(r, s) for r in filt], axis=1)
    return P * Cd[:, None, :], F


def full_loop_ss(loop: Loop, filt: list[Resonances]) -> SS:
    return series(series(diag_ss([filter_tf(r) for r in filt]), diag_ss(loop.ctf)), loop.plant)


def loop_grid(loop: Loop, filt: list[Resonances], n_f: int = N_F) -> np.ndarray:
    """Log grid from 0.01x the lowest dynamics to 100x the highest crossover, Hz."""
    lows = [md["w"] for md in loop.modes] + [2 * np.pi * f / 10 for f in loop.fc]
    lows += [r[3] for rr in filt for r in rr]
    return np.geomspace(0.01 * min(lows) / (2 * np.pi), 100 * float(np.max(loop.fc)), n_f)


@dataclass
class Case:
    n: int
    n_rhp: int
    cert: StabilityCertificate


@pytest.fixture(scope="module")
def random_cases() -> list[Case]:
    rng = np.random.default_rng(20240611)
    cases: list[Case] = []
    while len(cases) < N_RANDOM:
        n = 2 + len(cases) % 5  # 2..6 channels, evenly
        loop = draw_loop(rng, n)
        if loop is None:
            continue
        filt = draw_filter(rng, n, loop.fc)
        poles = feedback_poles(full_loop_ss(loop, filt))
        if np.min(np.abs(poles.real) / np.maximum(1.0, np.abs(poles))) < POLE_MARGIN:
            continue  # ambiguous truth
        f = loop_grid(loop, filt)
        G, F = loop_frd(loop, filt, f)
        cases.append(Case(n, int(np.sum(poles.real > 0)), certify(f, G, F)))
    return cases


# ----------------------------------------------------------------------------------------------
# random cases


def test_reference_frd_matches_state_space() -> None:
    """The FRD formulas and the state-space model used for the poles describe the same loop."""
    rng = np.random.default_rng(7)
    loop = None
    while loop is None:
        loop = draw_loop(rng, 4)
    filt = draw_filter(rng, 4, loop.fc)
    f = np.geomspace(0.05, 2000, 25)
    G, F = loop_frd(loop, filt, f)
    L = ss_frd(full_loop_ss(loop, filt), 2j * np.pi * f)
    np.testing.assert_allclose(L, G * F[:, None, :], rtol=1e-8, atol=1e-10 * np.abs(L).max())


def test_random_loops_conclusive_verdicts_agree_with_poles(random_cases: list[Case]) -> None:
    bad = [
        (i, c.n, c.n_rhp, c.cert.verdict, c.cert.winding_number, c.cert.reason)
        for i, c in enumerate(random_cases)
        if c.cert.verdict != "inconclusive"
        and (c.cert.verdict != ("stable" if c.n_rhp == 0 else "unstable") or c.cert.winding_number != c.n_rhp)
    ]
    assert not bad, f"certificate disagrees with closed-loop poles: {bad}"


def test_random_loops_mostly_conclusive_and_mixed(random_cases: list[Case]) -> None:
    conclusive = [c for c in random_cases if c.cert.verdict != "inconclusive"]
    assert len(random_cases) >= 50
    assert len(conclusive) >= 0.8 * len(random_cases), [c.cert.reason for c in random_cases]
    # the sample exercises both outcomes, on every channel count
    assert sum(c.n_rhp == 0 for c in conclusive) >= 10
    assert sum(c.n_rhp > 0 for c in conclusive) >= 10
    assert {c.n for c in conclusive} == {2, 3, 4, 5, 6}
    for c in random_cases:
        if c.cert.verdict == "inconclusive":
            assert c.cert.reason
        json.dumps(c.cert.to_dict(), allow_nan=False)


# ----------------------------------------------------------------------------------------------
# targeted cases


@pytest.fixture(scope="module")
def base() -> tuple[Loop, np.ndarray, np.ndarray]:
    """A 3-channel stable baseline loop, its grid (Hz) and G."""
    rng = np.random.default_rng(11)
    loop = None
    while loop is None:
        loop = draw_loop(rng, 3)
    f = loop_grid(loop, [[], [], []])
    G, _ = loop_frd(loop, [[], [], []], f)
    return loop, f, G


def test_identity_filter_is_stable_with_zero_winding(base) -> None:
    _, f, G = base
    c = certify(f, G)
    assert c.verdict == "stable", c.reason
    assert c.winding_number == 0
    c1 = certify(f, G, np.ones((len(f), 3)))
    assert c1.verdict == "stable" and c1.min_distance == pytest.approx(1.0, abs=1e-9)
    assert set(c.siso_sensitivity_peaks) == {"x", "y", "theta_z"}


def _cubic_case(rho2: float, n_f: int = 3000, f_hi: float = 30.0) -> tuple[np.ndarray, ...]:
    """G = V diag(K_i/(s+1)^3) V^-1 (coupled, 2 channels), F = (1 + rho2 s^2/(s^2 + 2 zeta w s + w^2)) I."""
    f = np.geomspace(1e-5, f_hi, n_f)
    s = 2j * np.pi * f
    K = np.array([2.0, 1.0])
    V = np.array([[1.0, 0.6], [-0.3, 1.0]])
    lam = K[None, :] / (s[:, None] + 1) ** 3
    G = V[None] @ (lam[:, :, None] * np.linalg.inv(V)[None])
    Fk = 1 + rho2 * s**2 / (s**2 + 2 * 0.5 * 0.1 * s + 0.01)
    return f, G, np.stack([Fk, Fk], axis=1)


def _cubic_rhp(rho2: float) -> int:
    """RHP closed-loop poles of the cubic case: roots of (s+1)^3 d_F + K n_F per channel."""
    dF = np.array([1.0, 0.1, 0.01])
    nF = np.polyadd(dF, [rho2, 0.0, 0.0])
    chars = [np.polyadd(np.polymul([1, 3, 3, 1], dF), k * nF) for k in (2.0, 1.0)]
    return sum(int(np.sum(np.roots(p).real > 0)) for p in chars)


@pytest.mark.parametrize("rho2", [0.5, 1.0, 2.0, 4.0, 6.0])
def test_known_gain_increase(rho2: float) -> None:
    """F ~ 1 + rho2 above 0.1 rad/s multiplies the loop gain; K/(s+1)^3 has gain margin 8, so the
    K = 2 channel goes unstable for rho2 > 3 and the K = 1 channel for rho2 > 7."""
    f, G, F = _cubic_case(rho2)
    c = certify(f, G, F, axes=["a", "b"])
    n_rhp = _cubic_rhp(rho2)
    assert n_rhp == (2 if rho2 > 3 else 0)
    assert c.verdict == ("unstable" if n_rhp else "stable"), c.reason
    assert c.winding_number == n_rhp
    if n_rhp:
        assert "right half plane" in c.reason and "axis '" in c.reason


def test_band_stopping_too_low_is_inconclusive(base) -> None:
    loop, f, G = base
    top = np.searchsorted(f, 1.5 * float(np.max(loop.fc)))  # just above crossover: |T| ~ 1
    c = certify(f[:top], G[:top])
    assert c.verdict == "inconclusive"
    assert "does not reach where |T| << 1" in c.reason
    assert c.t_norm_top > 0.1 and not c.checks["band_top_T_small"]
    # the same on an unstable loop: a nonzero in-band winding is not enough
    f2, G2, F2 = _cubic_case(4.0, f_hi=0.2)
    c2 = certify(f2, G2, F2)
    assert c2.verdict == "inconclusive" and "does not reach where |T| << 1" in c2.reason


def test_band_starting_too_high_is_inconclusive() -> None:
    f, G, F = _cubic_case(4.0)
    keep = f > 0.1  # above the filter's corner (0.016 Hz): F ~ 1 + rho2 at the bottom
    c = certify(f[keep], G[keep], F[keep])
    assert c.verdict == "inconclusive"
    assert "bottom of the band" in c.reason


def test_coarse_grid_is_inconclusive() -> None:
    f, G, F = _cubic_case(4.0, n_f=3000)
    fine = certify(f, G, F)
    assert fine.verdict == "unstable"
    idx = np.linspace(0, len(f) - 1, 12).round().astype(int)
    c = certify(f[idx], G[idx], F[idx])
    assert c.verdict == "inconclusive"
    assert "grid too coarse" in c.reason and "Hz" in c.reason
    assert c.max_phase_step_deg >= 45


def test_singular_baseline_is_inconclusive(base) -> None:
    _, f, G = base
    G = G.copy()
    G[100] = -np.eye(3)
    c = certify(f, G)
    assert c.verdict == "inconclusive" and "singular" in c.reason and c.winding_number is None


def test_min_distance_and_siso_peaks_match_direct_computation(base) -> None:
    loop, f, G = base
    rng = np.random.default_rng(3)
    filt = draw_filter(rng, 3, loop.fc)
    _, F = loop_frd(loop, filt, f)
    c = certify(f, G, F, axes=["a", "b", "c"])
    eye = np.eye(3)
    d = np.array(
        [
            np.linalg.det(eye + np.linalg.inv(eye + g) @ g @ np.diag(fk - 1))
            for g, fk in zip(G, F, strict=True)
        ]
    )
    # independent form of the same factor: det(I + G F) / det(I + G)
    d2 = np.linalg.det(np.eye(3) + G * F[:, None, :]) / np.linalg.det(np.eye(3) + G)
    np.testing.assert_allclose(d, d2, rtol=1e-8)
    i = int(np.argmin(np.abs(d)))
    assert c.min_distance == pytest.approx(abs(d[i]), rel=1e-9)
    assert c.min_distance_hz == f[i]
    for k, name in enumerate("abc"):
        direct = max(1 / abs(1 + G[j, k, k] * F[j, k]) for j in range(len(f)))
        assert c.siso_sensitivity_peaks[name] == pytest.approx(direct, rel=1e-12)


def test_eigenvalue_loci_are_the_eigenvalues_of_GF(base) -> None:
    loop, f, G = base
    filt = draw_filter(np.random.default_rng(5), 3, loop.fc)
    _, F = loop_frd(loop, filt, f)
    loci = eigenvalue_loci(G, F)
    assert loci.shape == (len(f), 3) and loci.dtype == np.complex128
    for j in range(0, len(f), 7):
        ref = np.linalg.eigvals(G[j] @ np.diag(F[j]))
        dist = np.abs(loci[j][:, None] - ref[None, :])
        r, cidx = linear_sum_assignment(dist)
        assert dist[r, cidx].max() <= 1e-9 * max(1.0, np.abs(ref).max())


def test_eigenvalue_loci_track_branches() -> None:
    """For a coupled G = V diag(l_i) V^-1 the tracked loci are exactly the branches l_i."""
    f = np.geomspace(0.01, 10, 2000)
    s = 2j * np.pi * f
    branches = ((1.0, 0.0), (2.0, 0.05), (4.0, 0.1))
    lam = np.stack([k / (s + 1) ** 3 * np.exp(-s * tau) for k, tau in branches], axis=1)
    V = np.array([[1.0, 0.5, 0.2], [0.1, 1.0, -0.4], [0.3, 0.0, 1.0]])
    G = V[None] @ (lam[:, :, None] * np.linalg.inv(V)[None])
    loci = eigenvalue_loci(G)
    perm = [int(np.argmin(np.abs(lam[0] - z))) for z in loci[0]]
    assert sorted(perm) == [0, 1, 2]
    np.testing.assert_allclose(loci, lam[:, perm], rtol=1e-8, atol=1e-12)


def test_certify_many_takes_the_worst() -> None:
    f, G_ok, F_ok = _cubic_case(1.0)
    _, G_bad, _ = _cubic_case(1.0)
    # same filter, a plant with 3x the gain: unstable
    G_bad = 3.0 * G_bad
    assert certify(f, G_bad, F_ok).verdict == "unstable"
    c = certify_many(f, [G_ok, G_bad, G_ok], F_ok)
    assert c.verdict == "unstable" and c.frd_index == 1 and "FRD 1 of 3" in c.reason
    half = f < 0.3
    c2 = certify_many(f[half], [G_ok[half], G_ok[half]], F_ok[half])
    assert c2.verdict == "inconclusive" and c2.frd_index == 0 and "FRD 0 of 2" in c2.reason
    G_ok2 = 1.2 * G_ok
    c3 = certify_many(f, [G_ok, G_ok2], F_ok)
    singles = [certify(f, g, F_ok) for g in (G_ok, G_ok2)]
    assert c3.verdict == "stable" and c3.winding_number == 0
    assert c3.min_distance == min(x.min_distance for x in singles)
    for k in c3.siso_sensitivity_peaks:
        assert c3.siso_sensitivity_peaks[k] == max(x.siso_sensitivity_peaks[k] for x in singles)
    with pytest.raises(ValueError, match="Gs"):
        certify_many(f, [], F_ok)


def test_to_dict_is_json_ready(base) -> None:
    _, f, G = base
    d = certify(f, G).to_dict()
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    assert back["verdict"] == "stable" and back["winding_number"] == 0
    assert isinstance(back["min_distance"], float)
    assert set(back["siso_sensitivity_peaks"]) == {"x", "y", "theta_z"}


# ----------------------------------------------------------------------------------------------
# bad input


def test_bad_input_raises_value_error(base) -> None:
    _, f, G = base
    n_f = len(f)
    G_nan = G.copy()
    G_nan[17, 1, 2] = np.nan
    with pytest.raises(ValueError, match=r"G .*index \(17, 1, 2\)"):
        certify(f, G_nan)
    with pytest.raises(ValueError, match="freq_hz has"):
        certify(f[:-1], G)
    with pytest.raises(ValueError, match="F must have shape"):
        certify(f, G, np.ones((n_f, 2)))
    with pytest.raises(ValueError, match="F must have shape"):
        certify(f, G, np.ones((n_f - 1, 3)))
    F_nan = np.ones((n_f, 3), complex)
    F_nan[5, 0] = np.nan
    with pytest.raises(ValueError, match=r"F .*index \(5, 0\)"):
        certify(f, G, F_nan)
    with pytest.raises(ValueError, match="square"):
        certify(f, G[:, :, :2])
    with pytest.raises(ValueError, match="G must have shape"):
        certify(f, G[:, 0, :])
    f_bad = f.copy()
    f_bad[10] = f_bad[9]
    with pytest.raises(ValueError, match="index 10"):
        certify(f_bad, G)
    with pytest.raises(ValueError, match="axes"):
        certify(f, G, axes=["x", "y"])
    with pytest.raises(ValueError, match="square"):
        eigenvalue_loci(G[:, :2, :])
    with pytest.raises(ValueError, match="t_small"):
        certify(f, G, t_small=-1.0)
