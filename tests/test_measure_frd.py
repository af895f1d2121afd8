"""Closed-loop FRD estimation on a simulated discrete-time 3-axis loop (stagehil.measure.frd).

The loop mirrors the stage's signal flow at 1 kHz: ``u_G = exc + F(e)`` with ``F = I``,
``e = r - y`` (``r = 0``), ``u_c = C(u_G)``, ``y = P(u_c) + d``: a coupled 3-axis rigid body with
a 120 Hz mode (ZOH-discretized), decentralized PID + lead + low-pass controllers (Tustin), and an
output disturbance ``d`` (white sensor noise, low-pass coloured noise, a sinusoid off the line
grid) that is uncorrelated with the excitation but fed back through the loop. The exact open loop
is ``G(z) = P(z) C(z)`` on the unit circle. Realizations are simulated in one batched state loop.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from stagehil.measure.excitation import (
    amplitude_profile,
    line_grid,
    orthogonal_experiments,
    random_phases,
)
from stagehil.measure.frd import estimate_frd, period_spectra
from stagehil.multisine import MultisineSpec, Timing

FS = 1000.0
N = 500  # f0 = 2 Hz
AX = ("x", "y", "theta_z")
PERIODS = 8


def _plant_and_controller():
    h = 1.0 / FS
    minv = np.array([[1 / 20, 0.002, 0.004], [0.001, 1 / 25, -0.003], [0.003, -0.002, 1 / 4]])
    wm, zm = 2 * np.pi * 120.0, 0.02
    A = np.zeros((8, 8))
    B = np.zeros((8, 3))
    C = np.zeros((3, 8))
    A[0:3, 3:6] = np.eye(3)
    B[3:6] = minv
    C[:, 0:3] = np.eye(3)
    A[6, 7], A[7, 6], A[7, 7] = wm, -wm, -2 * zm * wm
    B[7] = [0.05, 0.03, 0.2]
    C[:, 6] = np.array([0.05, 0.04, 0.2]) / wm
    Ap, Bp, Cp, _, _ = scipy.signal.cont2discrete((A, B, C, np.zeros((3, 3))), h, "zoh")
    blocks = []
    for g, fc in zip(np.diag(minv), (20.0, 20.0, 25.0), strict=True):
        wc, a = 2 * np.pi * fc, 10.0
        k = wc**2 / (g * np.sqrt(a))
        num = np.polymul([k / (wc / np.sqrt(a)), k], [1.0, wc / 6])
        den = np.polymul([1 / (wc * np.sqrt(a)), 1.0], [1.0, 0.0])
        wl = 6 * wc
        bd, ad = scipy.signal.bilinear(np.polymul(num, [wl**2]), np.polymul(den, [1, 1.4 * wl, wl**2]), FS)
        blocks.append(scipy.signal.tf2ss(bd, ad))
    Ac = scipy.linalg.block_diag(*[b[0] for b in blocks])
    nc = Ac.shape[0]
    Bc, Cc = np.zeros((nc, 3)), np.zeros((3, nc))
    Dc = np.diag([b[3][0, 0] for b in blocks])
    o = 0
    for i, b in enumerate(blocks):
        m = b[0].shape[0]
        Bc[o : o + m, i], Cc[i, o : o + m] = b[1][:, 0], b[2][0]
        o += m
    return (Ap, Bp, Cp), (Ac, Bc, Cc, Dc)


class Loop:
    """Closed loop with inputs ``[exc (3), d (3)]`` and outputs ``[u_G (3), y (3)]``."""

    def __init__(self):
        (Ap, Bp, Cp), (Ac, Bc, Cc, Dc) = _plant_and_controller()
        self.P, self.K = (Ap, Bp, Cp), (Ac, Bc, Cc, Dc)
        nc = Ac.shape[0]
        z3 = np.zeros((3, 3))
        self.A = np.block([[Ap - Bp @ Dc @ Cp, Bp @ Cc], [-Bc @ Cp, Ac]])
        self.B = np.block([[Bp @ Dc, -Bp @ Dc], [Bc, -Bc]])
        self.C = np.block([[-Cp, np.zeros((3, nc))], [Cp, np.zeros((3, nc))]])
        self.D = np.block([[np.eye(3), -np.eye(3)], [z3, np.eye(3)]])

    def simulate(self, u: np.ndarray) -> np.ndarray:
        """``u`` (T, 6, batch) -> outputs (T, 6, batch), zero initial state."""
        x = np.zeros((self.A.shape[0], u.shape[2]))
        out = np.empty_like(u)
        for k in range(u.shape[0]):
            out[k] = self.C @ x + self.D @ u[k]
            x = self.A @ x + self.B @ u[k]
        return out

    def G(self, freq_hz: np.ndarray) -> np.ndarray:
        """Exact open loop ``P(z) C(z)`` (n_f, 3, 3) at ``z = exp(j 2 pi f / FS)``."""
        (Ap, Bp, Cp), (Ac, Bc, Cc, Dc) = self.P, self.K
        z = np.exp(2j * np.pi * np.asarray(freq_hz) / FS)
        zI = z[:, None, None]
        Pz = Cp @ np.linalg.solve(zI * np.eye(Ap.shape[0]) - Ap, np.broadcast_to(Bp, (z.size, *Bp.shape)))
        Cz = Cc @ np.linalg.solve(zI * np.eye(Ac.shape[0]) - Ac, np.broadcast_to(Bc, (z.size, *Bc.shape)))
        return Pz @ (Cz + Dc)


@pytest.fixture(scope="module")
def loop():
    lp = Loop()
    assert np.max(np.abs(np.linalg.eigvals(lp.A))) < 0.995  # the baseline loop is stable
    return lp


def _specs(transient_periods: int, method: str = "dft", axes=AX, periods: int = PERIODS):
    lines = line_grid(FS, N, (2.0, 400.0), (2.0, 20.0), None, 40)
    amp = 1e-6 * amplitude_profile(lines * FS / N, 20.0, 150.0)
    amps = np.tile(amp, (len(axes), 1))
    return orthogonal_experiments(lines, amps, axes, Timing(FS, N, periods, transient_periods), method=method)


def _disturbance(rng, T, batch, colored=2e-7, white=2e-9, sinus=1e-7):
    t = np.arange(T) / FS
    d = white * rng.standard_normal((T, 3, batch))
    if colored:
        b, a = scipy.signal.butter(2, 15.0, fs=FS)
        d += colored * scipy.signal.lfilter(b, a, rng.standard_normal((T, 3, batch)), axis=0)
    if sinus:  # 7.3 Hz is between the 2 Hz lines: leaks into its neighbours
        d += sinus * np.sin(2 * np.pi * 7.3 * t[:, None, None] + rng.uniform(0, 2 * np.pi, (1, 3, batch)))
    return d


def _run(loop, specs, d=None, realizations=1):
    """Simulate every experiment for ``realizations`` disturbance draws -> list (per draw) of recordings."""
    exc = np.stack([s.signal() for s in specs], axis=-1)  # (T, 3, n_exp)
    exc = np.tile(exc, (1, 1, realizations))
    d = np.zeros_like(exc) if d is None else d
    out = loop.simulate(np.concatenate([exc, d], axis=1))
    n_exp = len(specs)
    cols = [[m * n_exp + j for j in range(n_exp)] for m in range(realizations)]
    return [[(out[:, :3, c], out[:, 3:, c]) for c in draw] for draw in cols]


def _rel_err(Ghat, G):
    """Per-line relative error ``||Ghat - G||_F / ||G||_F``."""
    return np.linalg.norm(Ghat - G, axis=(1, 2)) / np.linalg.norm(G, axis=(1, 2))


def test_period_spectra_return_the_excitation_phasors():
    spec = _specs(2)[1]
    X = period_spectra(spec.signal(), spec)
    assert X.shape == (PERIODS, spec.n_lines, 3)
    expected = np.broadcast_to(spec.phasors.T, X.shape)
    np.testing.assert_allclose(X, expected, rtol=0, atol=1e-12 * spec.amplitudes.max())
    # 1-D input, and an independent DFT at one line by direct summation
    k = spec.lines[5]
    x0 = spec.signal()[spec.transient_periods * N : (spec.transient_periods + 1) * N, 2]
    direct = 2 / N * np.sum(x0 * np.exp(-2j * np.pi * k * np.arange(N) / N))
    assert period_spectra(spec.signal()[:, 2], spec)[0, 5] == pytest.approx(direct, abs=1e-15)


def test_noise_free_estimate_is_exact(loop):
    """Transients discarded (closed-loop pole radius < 0.9925: 0.9925^4000 < 1e-13), G exact on every line."""
    specs = _specs(8)
    est = estimate_frd(_run(loop, specs)[0], specs, AX, source="sim")
    G = loop.G(specs[0].freq_hz)
    assert est.frd.axes == AX and est.frd.source == "sim" and est.periods == PERIODS
    np.testing.assert_allclose(est.frd.freq_hz, specs[0].lines * FS / N)
    assert np.max(_rel_err(est.frd.response, G)) < 1e-9
    assert np.max(est.std / np.abs(G)) < 1e-9


def test_more_experiments_than_inputs_is_least_squares(loop):
    """A fourth experiment (random phases) on the 3-axis loop: G = Y U^+ is still exact."""
    specs = _specs(8)
    s1 = specs[1]
    extra = MultisineSpec(
        s1.timing,
        s1.lines,
        s1.amplitudes,
        random_phases(3, s1.n_lines, seed=5),
        s1.inputs,
    )
    specs4 = [*specs, extra]
    est = estimate_frd(_run(loop, specs4)[0], specs4, AX)
    assert np.max(_rel_err(est.frd.response, loop.G(s1.freq_hz))) < 1e-9


def test_orthogonal_sets_have_orthogonal_phasor_matrices():
    """Per line, the excitation matrix R (n_u x n_exp) satisfies R R^H = n_u diag(a^2) (DFT and Hadamard)."""
    for method, axes in (("dft", AX), ("hadamard", ("x", "y")), ("hadamard", ("x", "y", "z", "theta_z"))):
        specs = _specs(1, method=method, axes=axes, periods=1)
        R = np.stack([s.phasors for s in specs], axis=-1)  # (n_u, n_l, n_exp)
        gram = np.einsum("ile,jle->lij", R, R.conj())
        n_u = len(axes)
        expected = n_u * np.einsum("il,ij->lij", specs[0].amplitudes ** 2, np.eye(n_u))
        np.testing.assert_allclose(gram, expected, rtol=0, atol=1e-12 * expected.max())


def test_two_signal_estimate_meets_accuracy_where_naive_fails(loop):
    """With noise and a fed-back disturbance: 1 % median, 5 % 95th percentile on 1-100 Hz.

    The disturbance level is chosen so that the median error is ~0.55 % (margin ~2x).
    """
    specs = _specs(4)
    T = specs[0].n_samples
    d = _disturbance(np.random.default_rng(1), T, 3, colored=1e-6, white=1e-8, sinus=1e-6)
    rec = _run(loop, specs, d)[0]
    est = estimate_frd(rec, specs, AX)
    f = est.frd.freq_hz
    band = (f >= 1.0) & (f <= 100.0)
    G = loop.G(f)
    err = _rel_err(est.frd.response, G)[band]
    assert np.median(err) < 0.01 and np.percentile(err, 95) < 0.05
    # naive output / excitation: Y R^-1 estimates the closed-loop G (I + G)^-1, not G
    R = np.stack([s.phasors for s in specs], axis=-1).transpose(1, 0, 2)  # (n_l, n_u, n_exp)
    Y = np.stack([period_spectra(y, s).mean(axis=0) for (_, y), s in zip(rec, specs, strict=True)], axis=-1)
    naive = _rel_err(Y @ np.linalg.inv(R), G)[band]
    assert np.median(naive) > 0.5
    closed = G @ np.linalg.inv(np.eye(3) + G)  # what it does estimate, to the same accuracy
    assert np.median(_rel_err(Y @ np.linalg.inv(R), closed)[band]) < 0.01


def test_unbiased_and_calibrated_where_direct_estimate_is_biased(loop):
    """Monte Carlo (M = 40 draws) with a strong fed-back coloured disturbance (8 periods each).

    Per line, ``z = ||mean_m (G_hat - G)||_F / se`` with ``se = sqrt(sum std^2 / M)`` the predicted
    standard error of the M-draw mean: for an unbiased estimate z is O(1) (median ~1); a bias
    shows as z >> 1 growing like sqrt(M).

    - ours (averaged, then ``Y U^-1``): median z < 1.5 on the lines up to 40 Hz;
    - the direct per-period cross-spectral ``S_yu S_uu^-1`` (errors-in-variables: the disturbance
      fed back into ``u`` is correlated with the output noise): median z > 4 and a relative bias
      above 10 %;
    - the standard error is calibrated: empirical RMS error / predicted std = 1 within 15 % (median
      over elements) for ``std_method="nonexcited"``; ``"periods"`` is conservative (ratio < 0.95).
    """
    M = 40
    specs = _specs(4)
    T = specs[0].n_samples
    d = _disturbance(np.random.default_rng(2), T, 3 * M, colored=3e-5, sinus=0.0)
    recs = _run(loop, specs, d, M)
    f = specs[0].freq_hz
    G = loop.G(f)
    errs, stds, stds_p, direct = [], [], [], []
    for rec in recs:
        est = estimate_frd(rec, specs, AX)
        errs.append(est.frd.response - G)
        stds.append(est.std)
        stds_p.append(estimate_frd(rec, specs, AX, std_method="periods").std)
        Up = np.stack([period_spectra(u, s) for (u, _), s in zip(rec, specs, strict=True)], axis=-1)
        Yp = np.stack([period_spectra(y, s) for (_, y), s in zip(rec, specs, strict=True)], axis=-1)
        Syu = np.einsum("plie,plje->lij", Yp, Up.conj())
        Suu = np.einsum("plie,plje->lij", Up, Up.conj())
        direct.append(Syu @ np.linalg.inv(Suu) - G)
    errs, direct = np.array(errs), np.array(direct)
    std = np.sqrt(np.mean(np.array(stds) ** 2, axis=0))
    std_p = np.sqrt(np.mean(np.array(stds_p) ** 2, axis=0))
    se = np.sqrt(np.sum(std**2, axis=(1, 2)) / M)
    low = f <= 40.0
    z_ours = np.linalg.norm(errs.mean(axis=0), axis=(1, 2)) / se
    z_direct = np.linalg.norm(direct.mean(axis=0), axis=(1, 2)) / se
    assert np.median(z_ours[low]) < 1.5
    assert np.median(z_direct[low]) > 4.0
    assert np.median(_rel_err(G + direct.mean(axis=0), G)[low]) > 0.10
    empirical = np.sqrt(np.mean(np.abs(errs) ** 2, axis=0))
    assert np.median(empirical / std) == pytest.approx(1.0, abs=0.15)
    assert np.median(empirical / std_p) < 0.95


def test_std_is_nan_for_one_period(loop):
    specs = _specs(8, periods=1)
    est = estimate_frd(_run(loop, specs)[0], specs, AX)
    assert np.all(np.isnan(est.std))
    assert np.max(_rel_err(est.frd.response, loop.G(specs[0].freq_hz))) < 1e-9


def test_errors_name_the_problem():
    specs = _specs(1, periods=2)
    n = specs[0].n_samples
    ok = [(np.ones((n, 3)), np.ones((n, 3))) for _ in specs]
    with pytest.raises(ValueError, match="2 recordings for 3"):
        estimate_frd(ok[:2], specs, AX)
    with pytest.raises(ValueError, match="need at least n_u"):
        estimate_frd(ok[:2], specs[:2], AX)
    with pytest.raises(ValueError, match=r"experiment 1 u_G must have shape .*\(1500, 3\)"):
        estimate_frd([ok[0], (np.ones((n - 1, 3)), np.ones((n, 3))), ok[2]], specs, AX)
    bad = np.ones((n, 3))
    bad[700, 2] = np.nan
    with pytest.raises(ValueError, match="experiment 2 y has a non-finite value nan at sample 700, column 2"):
        estimate_frd([ok[0], ok[1], (np.ones((n, 3)), bad)], specs, AX)
    with pytest.raises(ValueError, match="excite inputs"):
        estimate_frd(ok, specs, ("x", "y", "z"))
    with pytest.raises(ValueError, match="std_method"):
        estimate_frd(ok, specs, AX, std_method="bootstrap")
    other = _specs(1, periods=3)
    with pytest.raises(ValueError, match="experiment 1 has periods = 3"):
        estimate_frd(ok, [specs[0], other[1], specs[2]], AX)
    # every experiment excites the inputs identically -> U has rank 1 at every line
    same = [specs[0]] * 3
    u = specs[0].signal()
    with pytest.raises(ValueError, match=r"ill-conditioned at 2 Hz \(line 0"):
        estimate_frd([(u, u)] * 3, same, AX)


def test_an_frd_dataset_keeps_its_per_line_standard_error(tmp_path):
    """The measured FRD's ``std`` is stored beside ``response`` (so the report can draw the
    uncertainty band), the FRD still loads as before, and the report's reader finds it."""
    from stagehil.frd import FRD
    from stagehil.measure.campaign import write_dataset
    from stagehil.viz.cli import read_frd_std

    freq = np.array([1.0, 2.0, 5.0])
    resp = np.tile(np.eye(2, dtype=complex), (3, 1, 1)) * (1.0 + 0.5j)
    std = np.full((3, 2, 2), 1e-3)
    frd = FRD(freq, resp, ("x", "z"), ("x", "z"))
    path = write_dataset(tmp_path, "frd", frd, {"kind": "frd"}, extra={"std": std})
    assert FRD.load(path) == frd
    np.testing.assert_array_equal(read_frd_std(path, resp.shape), std)
