"""Scan error spectra (stagehil.measure.spectra): scaling, Parseval, windows, errors."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.signal
from stagehil.axes import AXES
from stagehil.bus import PHASES
from stagehil.design.metrics import rms_from_spectra
from stagehil.measure.spectra import cell_widths, design_grid, scan_spectra, scan_windows, window_spectrum

FS = 5000.0


def _rms(e: np.ndarray) -> np.ndarray:
    return np.sqrt(0.5 * np.sum(np.abs(e) ** 2, axis=0))


@pytest.mark.parametrize("n", [2500, 2501])
def test_parseval_is_exact_on_the_dft_bins(n):
    """Grid k / T, k = 0..floor(N/2) (DC and, for even N, Nyquist included): RMS exact; rfft agrees."""
    rng = np.random.default_rng(n)
    x = rng.standard_normal((n, 3)) + np.array([0.0, 2.0, -1.0])  # with DC offsets
    f = np.arange(n // 2 + 1) * FS / n
    e = window_spectrum(x, FS, f)
    np.testing.assert_allclose(_rms(e), np.sqrt(np.mean(x**2, axis=0)), rtol=1e-10)
    X = np.fft.rfft(x, axis=0)  # second code path: interior lines are (2/N) X_k, DC sqrt(2) X_0 / N
    np.testing.assert_allclose(e[1 : (n - 1) // 2 + 1], 2 / n * X[1 : (n - 1) // 2 + 1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(e[0], np.sqrt(2) / n * X[0], rtol=1e-12)
    if n % 2 == 0:
        np.testing.assert_allclose(e[-1], np.sqrt(2) / n * X[-1], rtol=0, atol=1e-12)


def test_parseval_is_exact_on_an_oversampled_full_band_grid():
    """Uniform grid 0..rate/2 with spacing 1/(4T): the Riemann sum of the trigonometric polynomial
    |X|^2 (degree N-1) over a whole period with >= N points is exact."""
    n = 1000
    x = np.random.default_rng(1).standard_normal(n)
    f = np.arange(2 * n + 1) * FS / (4 * n)
    assert f[-1] == FS / 2
    assert _rms(window_spectrum(x, FS, f)) == pytest.approx(np.sqrt(np.mean(x**2)), rel=1e-10)


def test_sinusoid_on_a_bin_has_its_amplitude():
    t = np.arange(2500) / FS  # T = 0.5 s: bins every 2 Hz
    x = 3e-8 * np.sin(2 * np.pi * 10.0 * t + 0.4)
    f = np.arange(1251) * 2.0
    e = window_spectrum(x, FS, f)
    assert abs(e[5]) == pytest.approx(3e-8, rel=1e-10)
    assert np.max(np.abs(np.delete(e, 5))) < 1e-20
    # the phase is relative to the window's first sample: sin(w t + 0.4) = cos(w t + 0.4 - pi/2)
    assert np.angle(e[5]) == pytest.approx(0.4 - np.pi / 2)


def test_dense_design_grid_band_limited_rms():
    """1000 lines on 1-20 Hz, a 0.5 s window (bins 2 Hz apart).

    (a) The line sum is a midpoint rule of the DTFT energy on [1 - df/2, 20 + df/2]: it matches an
        independent quadrature (256x zero-padded FFT, trapezoid) to 1e-4.
    (b) It equals the RMS of the window's band-limited part (its in-band DFT components) up to the
        rectangular window's leakage across the band edges. Tolerance (energy): a component A at
        f_c (on a bin) has density (A^2/2) T sinc^2(T (f - f_c)) <= (A^2/2) / (pi^2 T (f - f_c)^2)
        beyond its main lobe, so it loses at most (A^2/2) / (pi^2 T) (1/(f_c - f_lo) + 1/(f_hi - f_c));
        the out-of-band components (150, 600 Hz) gain less than 1e-3 of their energy inside.
        For the components used (6-14 Hz) the bound is 5 % of the energy (2.5 % of the RMS).
    """
    t = np.arange(2500) / FS
    T = 0.5
    rng = np.random.default_rng(0)
    f_in = np.array([6.0, 8.0, 10.0, 12.0, 14.0])
    A = rng.uniform(0.5, 1.5, f_in.size)
    x_in = np.sum(
        A[:, None] * np.sin(2 * np.pi * f_in[:, None] * t + rng.uniform(0, 6, (f_in.size, 1))), axis=0
    )
    x_out = np.sin(2 * np.pi * 150.0 * t + 0.3) + 0.7 * np.sin(2 * np.pi * 600.0 * t + 1.0)
    x = x_in + x_out
    f = design_grid()
    assert f.size == 1000 and f[0] == 1.0 and f[-1] == 20.0
    energy = _rms(window_spectrum(x, FS, f)) ** 2
    # (a) independent quadrature of (2 / (N rate)) |X(f)|^2 over the covered band
    df = f[1] - f[0]
    lo, hi = f[0] - df / 2, f[-1] + df / 2
    m = 2500 * 256
    X = np.fft.rfft(x, n=m)
    ff = np.arange(X.size) * FS / m
    sel = (ff >= lo) & (ff <= hi)
    quad = scipy.integrate.trapezoid(2 / (2500 * FS) * np.abs(X[sel]) ** 2, ff[sel])
    assert energy == pytest.approx(quad, rel=1e-4)
    # (b) against the band-limited part, with the leakage bound as tolerance
    band_energy = np.mean(x_in**2)
    assert band_energy == pytest.approx(0.5 * np.sum(A**2), rel=1e-12)
    bound = np.sum(0.5 * A**2 / (np.pi**2 * T) * (1 / (f_in - lo) + 1 / (hi - f_in))) / band_energy
    assert bound < 0.05
    assert abs(energy / band_energy - 1) < bound + 1e-3


def test_detrend_mean_removes_the_dc_leak():
    """A window mean leaks into the lowest design lines (the 0.5 s DC main lobe reaches 2 Hz)."""
    t = np.arange(2500) / FS
    x = 1e-7 + 1e-9 * np.sin(2 * np.pi * 10.0 * t)
    f = design_grid()
    raw = window_spectrum(x, FS, f)
    clean = window_spectrum(x, FS, f, detrend="mean")
    assert np.abs(raw[0]) > 100 * np.abs(clean[0])
    full = np.arange(1251) * 2.0
    assert _rms(window_spectrum(x, FS, full, detrend="mean")) == pytest.approx(np.std(x), rel=1e-9)
    ramp = x + 3e-6 * np.arange(x.size) / x.size
    detrended = scipy.signal.detrend(ramp, type="linear")
    assert _rms(window_spectrum(ramp, FS, full, detrend="linear")) == pytest.approx(
        np.sqrt(np.mean(detrended**2)), rel=1e-9
    )
    with pytest.raises(ValueError, match="unknown detrend"):
        window_spectrum(x, FS, f, detrend="quadratic")


def test_cell_widths():
    np.testing.assert_allclose(cell_widths(np.array([0.0, 2.0, 4.0]), FS, 0.5), [1.0, 2.0, 2.0])
    np.testing.assert_allclose(cell_widths(np.array([1.0, 2.0, 4.0]), FS, 0.5), [1.0, 1.5, 2.0])
    np.testing.assert_allclose(cell_widths(np.array([3.0]), FS, 0.5), [2.0])
    np.testing.assert_allclose(cell_widths(np.array([2496.0, 2498.0, 2500.0]), FS, 0.5), [2.0, 2.0, 1.0])


def test_window_spectrum_errors():
    x = np.zeros(100)
    with pytest.raises(ValueError, match="strictly increasing; index 1"):
        window_spectrum(x, FS, np.array([2.0, 1.0]))
    with pytest.raises(ValueError, match=r"freq_hz\[1\] = 2600.0 Hz is not in"):
        window_spectrum(x, FS, np.array([2.0, 2600.0]))
    bad = np.zeros((100, 2))
    bad[7, 1] = np.inf
    with pytest.raises(ValueError, match="non-finite value inf at sample 7, channel 1"):
        window_spectrum(bad, FS, np.array([2.0]))


# --- scans ------------------------------------------------------------------------------------

CONST = PHASES.index("constant")
LINES = {"accelerate": 0.1, "constant": 0.7, "decelerate": 0.1, "step": 0.1}


def _scan(order=range(1, 9), const_s=None, seed=0):
    """A synthetic scan: per region accelerate / constant / decelerate / step; known sinusoidal errors.

    Returns (t, error (n, 6), region, phase, windows {r: (start, stop)}, amplitudes {r: (6,)}).
    """
    rng = np.random.default_rng(seed)
    t_parts, reg, ph, err, windows, amps = [], [], [], [], {}, {}
    n0 = 0
    for r in order:
        for name, dur in LINES.items():
            if name == "constant" and const_s is not None and r in const_s:
                dur = const_s[r]
            n = round(dur * FS)
            reg.append(np.full(n, r))
            ph.append(np.full(n, PHASES.index(name)))
            tt = (n0 + np.arange(n)) / FS
            e = 1e-9 * rng.standard_normal((n, 6))
            if name == "constant":
                amps[r] = rng.uniform(1e-8, 5e-8, 6)
                e = e + amps[r] * np.sin(2 * np.pi * 10.0 * tt[:, None] + rng.uniform(0, 6, 6))
                windows[r] = (n0 + n - 2500, n0 + n)
            t_parts.append(tt)
            err.append(e)
            n0 += n
    return (
        np.concatenate(t_parts),
        np.concatenate(err),
        np.concatenate(reg),
        np.concatenate(ph),
        windows,
        amps,
    )


def test_scan_spectra_windows_rms_and_parseval():
    t, err, reg, ph, windows, amps = _scan(order=[3, 1, 2, 4, 8, 6, 5, 7])  # regions out of time order
    spectra, rms = scan_spectra(t, err, reg, ph, FS)
    assert spectra.regions == tuple(f"r{i}" for i in range(1, 9)) and spectra.outputs == AXES
    assert spectra.spectra.shape == (1000, 6, 8) and rms.shape == (6, 8)
    np.testing.assert_allclose(spectra.freq_hz, np.linspace(1.0, 20.0, 1000))
    for r in range(1, 9):
        a, b = windows[r]
        np.testing.assert_allclose(rms[:, r - 1], np.sqrt(np.mean(err[a:b] ** 2, axis=0)), rtol=1e-12)
        np.testing.assert_allclose(
            spectra.spectra[:, :, r - 1],
            window_spectrum(err[a:b], FS, spectra.freq_hz),
            rtol=1e-12,
            atol=1e-25,
        )
    # Parseval on the full DFT-bin grid of the 0.5 s windows: spectra RMS == time-domain RMS
    full = np.arange(1251) * 2.0
    s_full, rms_full = scan_spectra(t, err, reg, ph, FS, freq_hz=full)
    np.testing.assert_allclose(rms_from_spectra(s_full.spectra), rms_full, rtol=1e-9)
    # the 10 Hz error sinusoid of each region appears with its amplitude (1 nm noise aside)
    np.testing.assert_allclose(
        np.abs(s_full.spectra[5]), np.stack([amps[r] for r in range(1, 9)], axis=1), rtol=0.05
    )


def test_scan_windows_match_their_own_slices():
    t, _, reg, ph, windows, _ = _scan()
    sl = scan_windows(t, reg, ph, FS, last_s=0.5)
    assert [(s.start, s.stop) for s in sl] == [windows[r] for r in range(1, 9)]


def test_scan_spectra_refuses_short_missing_gappy_or_nan_regions():
    t, err, reg, ph, _, _ = _scan(const_s={3: 0.4})
    with pytest.raises(
        ValueError, match=r"region r3: the constant-velocity segment has 2000 samples \(0.4 s\)"
    ):
        scan_spectra(t, err, reg, ph, FS)
    t, err, reg, ph, _, _ = _scan(order=[1, 2, 3, 4, 6, 7, 8])
    with pytest.raises(ValueError, match="region r5: no constant-velocity samples"):
        scan_spectra(t, err, reg, ph, FS)
    t, err, reg, ph, windows, _ = _scan()
    t_gap = t.copy()
    a = windows[6][0]
    t_gap[a + 100 :] += 0.01  # dropped samples inside r6's window
    with pytest.raises(ValueError, match="region r6: time step 0.0102 s"):
        scan_spectra(t_gap, err, reg, ph, FS)
    bad = err.copy()
    bad[windows[2][0] + 10, 1] = np.nan
    with pytest.raises(ValueError, match="region r2: error.y is nan"):
        scan_spectra(t, bad, reg, ph, FS)
    with pytest.raises(ValueError, match=r"error must have shape \(n, n_y\)"):
        scan_spectra(t, err[:, :2], reg, ph, FS)
    # fewer regions are fine when asked for
    spectra, _ = scan_spectra(t, err, reg, ph, FS, n_regions=2, outputs=AXES)
    assert spectra.regions == ("r1", "r2")
