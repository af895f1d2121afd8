"""FRD / spectra containers: validation messages, file formats, grid pairing and interpolation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from services.datafile import DataError
from services.frd import FRD, interpolate_response
from services.spectra import Spectra, pair

AX2 = ("x", "theta_y")


def _frd(n_f: int = 50, axes=AX2, freq=None, seed: int = 0) -> FRD:
    rng = np.random.default_rng(seed)
    f = np.logspace(-1, 3, n_f) if freq is None else freq
    n = len(axes)
    resp = rng.normal(size=(f.size, n, n)) + 1j * rng.normal(size=(f.size, n, n))
    return FRD(f, resp, axes, axes, source="test.npz")


def _spectra(n_f: int = 40, n_e: int = 3, outputs=AX2, freq=None) -> Spectra:
    rng = np.random.default_rng(1)
    f = np.linspace(1, 20, n_f) if freq is None else freq
    values = rng.normal(size=(f.size, len(outputs), n_e)) + 1j * rng.normal(size=(f.size, len(outputs), n_e))
    return Spectra(f, values, outputs, tuple(f"r{i}" for i in range(n_e)), source="spec.npz")


# --- validation: every error names the problem ----------------------------------------------------


def test_nan_in_response_names_key_and_index():
    frd = _frd()
    resp = np.array(frd.response)
    resp[7, 1, 0] = np.nan
    with pytest.raises(DataError, match=r"test\.npz: 'response' is not finite .* index \(7, 1, 0\)"):
        FRD(frd.freq_hz, resp, AX2, AX2, source="test.npz")


def test_inf_in_spectra_names_key_and_index():
    s = _spectra()
    vals = np.array(s.spectra)
    vals[3, 0, 2] = np.inf
    with pytest.raises(DataError, match=r"'spectra' is not finite .* index \(3, 0, 2\)"):
        Spectra(s.freq_hz, vals, s.outputs, s.regions, source="spec.npz")


@pytest.mark.parametrize(
    ("freq", "pattern"),
    [
        (np.array([1.0, 2.0, np.nan, 4.0]), r"'freq_hz' is not finite at index 2"),
        (np.array([1.0, 3.0, 2.0, 4.0]), r"'freq_hz' is not increasing at index 2"),
        (np.array([1.0, 2.0, 2.0, 4.0]), r"'freq_hz' has a duplicate frequency 2.0 Hz at index 2"),
        (np.array([-1.0, 2.0, 3.0, 4.0]), r"'freq_hz' is negative at index 0"),
        (np.ones((2, 2)), r"'freq_hz' must be 1-D"),
    ],
)
def test_bad_frequency_grids(freq, pattern):
    resp = np.ones((freq.shape[0], 2, 2), dtype=complex)
    with pytest.raises(DataError, match=pattern):
        FRD(freq, resp, AX2, AX2, source="g.npz")


def test_wrong_rank_and_shape():
    f = np.linspace(1, 2, 5)
    with pytest.raises(DataError, match=r"'response' must be 3-D"):
        FRD(f, np.ones((5, 2)), AX2, AX2)
    with pytest.raises(DataError, match=r"'response' has shape \(4, 2, 2\), expected \(n_f, n_y, n_u\)"):
        FRD(f, np.ones((4, 2, 2)), AX2, AX2)
    with pytest.raises(DataError, match=r"'spectra' has shape"):
        Spectra(f, np.ones((5, 3, 2)), AX2, ("a", "b"))


def test_non_square_frd():
    f = np.linspace(1, 2, 5)
    with pytest.raises(DataError, match=r"not square: 2 outputs x 3 inputs"):
        FRD(f, np.ones((5, 2, 3)), AX2, ("x", "theta_y", "z"))


def test_inputs_must_match_outputs():
    f = np.linspace(1, 2, 5)
    with pytest.raises(DataError, match=r"'inputs' \('theta_y', 'x'\) must equal 'outputs'"):
        FRD(f, np.ones((5, 2, 2)), AX2, ("theta_y", "x"))


def test_unknown_and_duplicate_names():
    f = np.linspace(1, 2, 5)
    with pytest.raises(DataError, match=r"'outputs' has unknown axis name 'q' at index 1"):
        FRD(f, np.ones((5, 2, 2)), ("x", "q"), ("x", "q"))
    with pytest.raises(DataError, match=r"'outputs' has duplicate name 'x' at index 1"):
        FRD(f, np.ones((5, 2, 2)), ("x", "x"), ("x", "x"))
    with pytest.raises(DataError, match=r"'regions' has duplicate name 'r1' at index 1"):
        Spectra(f, np.ones((5, 2, 2)), AX2, ("r1", "r1"))


def test_pair_refuses_different_outputs():
    frd = _frd(axes=("x", "z"))
    with pytest.raises(DataError, match=r"spectra outputs \('x', 'theta_y'\) differ from FRD outputs"):
        pair(frd, _spectra())


def test_pair_refuses_fewer_regions_than_outputs():
    with pytest.raises(
        DataError, match=r"1 regions < 2 outputs: the Moore-Penrose inverse D\^\+ needs n_e >= n_y"
    ):
        pair(_frd(), _spectra(n_e=1))


def test_pair_refuses_spectra_outside_frd_band():
    frd = _frd(freq=np.linspace(2.0, 100.0, 50))
    with pytest.raises(
        DataError, match=r"spectra band \[1.0, 20.0\] Hz is outside the FRD band \[2.0, 100.0\]"
    ):
        pair(frd, _spectra())


def test_missing_key_and_unknown_format(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, freq_hz=np.ones(3), response=np.ones((3, 1, 1)))
    with pytest.raises(DataError, match=r"bad.npz: missing key 'outputs'"):
        FRD.load(path)
    with pytest.raises(DataError, match=r"unknown format '.txt'"):
        FRD.load(tmp_path / "a.txt")
    with pytest.raises(DataError, match=r"no such file"):
        Spectra.load(tmp_path / "none.npz")


def test_load_reports_file_name(tmp_path):
    frd = _frd()
    resp = np.array(frd.response)
    resp[0, 0, 0] = np.nan
    path = tmp_path / "meas.npz"
    np.savez(path, freq_hz=frd.freq_hz, response=resp, outputs=np.array(AX2), inputs=np.array(AX2))
    with pytest.raises(DataError, match=r"meas\.npz: 'response' is not finite"):
        FRD.load(path)


def test_bad_csv_header(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("freq_hz,x/x:re,x/y:im\n1,2,3\n")
    with pytest.raises(DataError, match=r"columns 1 and 2 must be '<channel>:re', '<channel>:im'"):
        FRD.load(path)


def test_containers_are_immutable():
    frd = _frd()
    with pytest.raises(ValueError, match="read-only"):
        frd.response[0, 0, 0] = 1.0


# --- formats: .npz, .mat and .csv give identical objects ------------------------------------------


@pytest.mark.parametrize("suffix", [".npz", ".mat", ".csv"])
def test_frd_round_trip(tmp_path, suffix):
    frd = _frd()
    frd.save(tmp_path / f"g{suffix}")
    assert FRD.load(tmp_path / f"g{suffix}") == frd


@pytest.mark.parametrize("suffix", [".npz", ".mat", ".csv"])
def test_spectra_round_trip(tmp_path, suffix):
    s = _spectra()
    s.save(tmp_path / f"s{suffix}")
    assert Spectra.load(tmp_path / f"s{suffix}") == s


def test_single_axis_mat_round_trip(tmp_path):
    frd = _frd(axes=("z",))
    frd.save(tmp_path / "z.mat")
    assert FRD.load(tmp_path / "z.mat") == frd


def test_matlab_written_file_loads(tmp_path):
    """A file as MATLAB would write it (cell arrays of char) loads to the same object."""
    frd = _frd()
    names = np.empty((1, 2), dtype=object)
    names[0, 0], names[0, 1] = "x", "theta_y"
    scipy.io.savemat(
        tmp_path / "m.mat",
        {
            "freq_hz": frd.freq_hz[None, :],
            "response": np.array(frd.response),
            "outputs": names,
            "inputs": names,
        },
    )
    assert FRD.load(tmp_path / "m.mat") == frd


# --- grids ------------------------------------------------------------------------------------------


def test_pair_uses_exact_matches():
    spectra = _spectra(freq=np.linspace(1, 20, 40))
    frd = _frd(freq=np.union1d(np.logspace(-1, 3, 30), spectra.freq_hz))
    G = pair(frd, spectra)
    idx = np.searchsorted(frd.freq_hz, spectra.freq_hz)
    np.testing.assert_array_equal(G, frd.response[idx])


def test_interpolation_of_a_resonance_against_the_analytic_response():
    """Log-magnitude / phase interpolation of a lightly damped mode, vs the exact formula."""

    def h(f):
        s = 2j * np.pi * f
        w = 2 * np.pi * 10.0
        return (w**2 / (s**2 + 2 * 0.02 * w * s + w**2))[:, None, None]

    grid = np.linspace(1, 20, 400)
    query = np.linspace(1.01, 19.99, 997)
    approx = interpolate_response(grid, h(grid), query)
    rel = np.abs(approx - h(query)) / np.abs(h(query))
    # second-order error ~ (step / half-bandwidth)^2 / 8 = (0.048 / 0.2)^2 / 8 = 0.7 %
    assert rel.max() < 1e-2
    lin = h(grid)[:-1] + 0.5 * (h(grid)[1:] - h(grid)[:-1])
    mid = 0.5 * (grid[:-1] + grid[1:])
    assert np.max(np.abs(interpolate_response(grid, h(grid), mid) - h(mid))) <= np.max(np.abs(lin - h(mid)))


def test_interpolation_outside_band_is_refused():
    frd = _frd(freq=np.linspace(1, 10, 20))
    with pytest.raises(DataError, match=r"frequency 11.0 Hz \(index 1\) is outside the FRD band"):
        frd.at(np.array([5.0, 11.0]))


def test_select_axes():
    frd = _frd(axes=("x", "theta_y", "z"))
    sub = frd.select(["z", "x"])
    np.testing.assert_array_equal(sub.response[:, 0, 1], frd.response[:, 2, 0])
    with pytest.raises(DataError, match="no axis 'y'"):
        frd.select(["y"])
