"""FRD / spectra containers: validation messages, file formats, grid pairing and interpolation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
from stagehil.datafile import DataError
from stagehil.frd import FRD, interpolate_response
from stagehil.spectra import Spectra, pair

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


# --- damaged and mislabelled files: DataError naming the file and the key -------------------------


def _frd_arrays(n_f: int = 5, axes=AX2) -> dict[str, np.ndarray]:
    frd = _frd(n_f=n_f, axes=axes)
    return {
        "freq_hz": frd.freq_hz,
        "response": np.array(frd.response),
        "outputs": np.array(axes),
        "inputs": np.array(axes),
    }


def test_truncated_npz(tmp_path):
    good = tmp_path / "good.npz"
    np.savez(good, **_frd_arrays())
    path = tmp_path / "cut.npz"
    path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(DataError, match=r"cut\.npz: not a valid \.npz file \(BadZipFile"):
        FRD.load(path)


def test_damaged_npz_member_names_the_key(tmp_path):
    path = tmp_path / "crc.npz"
    np.savez(path, **_frd_arrays())
    raw = bytearray(path.read_bytes())
    start = raw.index(b"response.npy") + len(b"response.npy") + 200  # inside the member's data
    raw[start : start + 16] = bytes(16)
    path.write_bytes(bytes(raw))
    with pytest.raises(
        DataError, match=r"crc\.npz: key 'response' cannot be read, the \.npz file is damaged"
    ):
        FRD.load(path)


def test_text_file_named_npz(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("freq_hz,x/x:re,x/x:im\n1,2,3\n")
    with pytest.raises(DataError, match=r"notes\.npz: not a valid \.npz file \(not a zip archive\)"):
        FRD.load(path)
    path.write_bytes(b"")
    with pytest.raises(DataError, match=r"notes\.npz: not a valid \.npz file"):
        Spectra.load(path)


def test_npy_file_named_npz(tmp_path):
    path = tmp_path / "single.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.ones(3))
    with pytest.raises(DataError, match=r"single\.npz: not a valid \.npz file \(it is a single \.npy array"):
        FRD.load(path)


def test_npz_with_object_arrays_names_the_key(tmp_path):
    arrays = _frd_arrays()
    arrays["outputs"] = np.array(AX2, dtype=object)
    path = tmp_path / "obj.npz"
    np.savez(path, **arrays)
    with pytest.raises(
        DataError, match=r"obj\.npz: key 'outputs' holds Python objects \(save names as a string"
    ):
        FRD.load(path)


def test_npz_unused_object_key_is_ignored(tmp_path):
    arrays = _frd_arrays()
    path = tmp_path / "extra.npz"
    np.savez(path, notes=np.array([{"a": 1}], dtype=object), **arrays)
    assert FRD.load(path).outputs == AX2


@pytest.mark.parametrize(
    "content", [b"", b"hello world\n", b"MATLAB 5.0 MAT-file" + bytes(200)], ids=["empty", "text", "header"]
)
def test_not_a_mat_file(tmp_path, content):
    path = tmp_path / "fake.mat"
    path.write_bytes(content)
    with pytest.raises(DataError, match=r"fake\.mat: not a valid \.mat file"):
        FRD.load(path)
    with pytest.raises(DataError, match=r"fake\.mat: not a valid \.mat file"):
        Spectra.load(path)


def test_matlab_v73_file_is_refused_with_advice(tmp_path):
    path = tmp_path / "h5.mat"
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00 .".ljust(116, b" ")
    path.write_bytes(header + bytes(8) + b"\x00\x02IM" + bytes(400))  # version 0x0200 = HDF5
    with pytest.raises(
        DataError, match=r"h5\.mat: MATLAB v7\.3 \(HDF5\) \.mat files are not supported; save with -v7"
    ):
        FRD.load(path)


def test_truncated_mat(tmp_path):
    good = tmp_path / "good.mat"
    _frd().save(good)
    path = tmp_path / "cut.mat"
    path.write_bytes(good.read_bytes()[:-40])
    with pytest.raises(DataError, match=r"cut\.mat: not a valid \.mat file"):
        FRD.load(path)


def test_mat_missing_key(tmp_path):
    path = tmp_path / "m.mat"
    scipy.io.savemat(path, {"freq_hz": np.ones(3)})
    with pytest.raises(DataError, match=r"m\.mat: missing key 'response'"):
        FRD.load(path)


def _savemat(path, arrays: dict) -> None:
    """Save as MATLAB would: names as cell arrays of char."""
    scipy.io.savemat(
        path,
        {k: np.array(v, dtype=object) if np.asarray(v).dtype.kind == "U" else v for k, v in arrays.items()},
    )


def test_squeezed_mat_response_of_wrong_size(tmp_path):
    arrays = _frd_arrays(n_f=5)
    arrays["response"] = np.ones(7, dtype=complex)  # squeezed to 1-D, and 7 != 5 * 2 * 2
    _savemat(tmp_path / "g.mat", arrays)
    with pytest.raises(
        DataError, match=r"g\.mat: 'response' has 7 values .* expected \(n_f, n_y, n_u\) = \(5, 2, 2\)"
    ):
        FRD.load(tmp_path / "g.mat")


def test_squeezed_mat_spectra_of_wrong_size(tmp_path):
    arrays = {
        "freq_hz": np.linspace(1, 20, 4),
        "spectra": np.ones((4, 5), dtype=complex),  # 2-D, 20 values != 4 * 2 * 3
        "outputs": np.array(AX2),
        "regions": np.array(["r0", "r1", "r2"]),
    }
    _savemat(tmp_path / "s.mat", arrays)
    with pytest.raises(
        DataError, match=r"s\.mat: 'spectra' has 20 values .* expected \(n_f, n_y, n_e\) = \(4, 2, 3\)"
    ):
        Spectra.load(tmp_path / "s.mat")


def test_mat_response_not_numeric(tmp_path):
    arrays = _frd_arrays(axes=("z",))
    arrays["response"] = np.array(["abc"])
    _savemat(tmp_path / "t.mat", arrays)
    with pytest.raises(DataError, match=r"t\.mat: 'response' must be numeric"):
        FRD.load(tmp_path / "t.mat")


def test_single_output_single_region_spectra_mat_round_trip(tmp_path):
    s = _spectra(n_e=1, outputs=("z",))
    s.save(tmp_path / "s1.mat")
    assert Spectra.load(tmp_path / "s1.mat") == s


def test_empty_name_list(tmp_path):
    f = np.linspace(1, 2, 5)
    with pytest.raises(DataError, match=r"e\.npz: 'regions' is empty"):
        Spectra(f, np.ones((5, 2, 0)), AX2, (), source="e.npz")


# --- CSV: row-level errors name the line (1-based, header = line 1) -------------------------------

_CSV_HEADER = "freq_hz,z/z:re,z/z:im\n"


def test_csv_ragged_row_names_the_line(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text(_CSV_HEADER + "1,2,3\n2,3\n3,4,5\n")
    with pytest.raises(DataError, match=r"r\.csv: line 3 has 2 values, expected 3"):
        FRD.load(path)
    path.write_text(_CSV_HEADER + "1,2,3\n\n2,3,4,5\n")  # the blank line still counts
    with pytest.raises(DataError, match=r"r\.csv: line 4 has 4 values, expected 3"):
        FRD.load(path)


def test_csv_non_numeric_value_names_line_and_column(tmp_path):
    path = tmp_path / "n.csv"
    path.write_text(_CSV_HEADER + "1,2,3\n2,abc,4\n")
    with pytest.raises(DataError, match=r"n\.csv: line 3, column 2 \('z/z:re'\): not a number: 'abc'"):
        FRD.load(path)


def test_csv_non_finite_value_names_line_and_column(tmp_path):
    path = tmp_path / "i.csv"
    path.write_text("freq_hz,z@r0:re,z@r0:im\n1,2,3\n2,3,nan\n")
    with pytest.raises(DataError, match=r"i\.csv: line 3, column 3 \('z@r0:im'\): not finite: 'nan'"):
        Spectra.load(path)


def test_csv_header_only(tmp_path):
    path = tmp_path / "h.csv"
    path.write_text(_CSV_HEADER)
    with pytest.raises(DataError, match=r"h\.csv: no data rows"):
        FRD.load(path)
    path.write_text("")
    with pytest.raises(DataError, match=r"h\.csv: empty CSV file"):
        FRD.load(path)


def test_csv_not_text(tmp_path):
    path = tmp_path / "b.csv"
    path.write_bytes(b"\xff\xfe\x00\x81binary")
    with pytest.raises(DataError, match=r"b\.csv: not a UTF-8 text CSV file"):
        FRD.load(path)
    path.write_bytes(b"freq_hz,z/z:re,z/z:im\n1,2\x00,3\n")
    with pytest.raises(DataError, match=r"b\.csv: line 2"):
        FRD.load(path)


def test_csv_with_byte_order_mark_loads(tmp_path):
    path = tmp_path / "bom.csv"
    path.write_text("\ufeff" + _CSV_HEADER + "1,2,3\n2,3,4\n", encoding="utf-8")
    frd = FRD.load(path)
    np.testing.assert_array_equal(frd.response[:, 0, 0], [2 + 3j, 3 + 4j])


def test_frd_to_and_from_python_control():
    """Round trip through python-control's FrequencyResponseData: shape order (n_y, n_u, n_f) vs
    (n_f, n_y, n_u), rad/s vs Hz, names kept; its own evaluation agrees with ours."""
    control = pytest.importorskip("control")
    freq = np.array([0.5, 2.0, 10.0, 80.0])
    rng = np.random.default_rng(3)
    resp = rng.standard_normal((4, 2, 2)) + 1j * rng.standard_normal((4, 2, 2))
    frd = FRD(freq, resp, ("x", "theta_y"), ("x", "theta_y"))
    sys = frd.to_control()
    assert isinstance(sys, control.FrequencyResponseData)
    assert sys.output_labels == ["x", "theta_y"] and sys.input_labels == ["x", "theta_y"]
    np.testing.assert_allclose(sys.omega, 2 * np.pi * freq, rtol=1e-15)
    np.testing.assert_array_equal(sys.frdata[0, 1, 2], resp[2, 0, 1])  # G_{x, theta_y} at 10 Hz
    np.testing.assert_allclose(sys(2j * np.pi * 80.0), resp[3], rtol=1e-12)
    back = FRD.from_control(sys)
    assert back == frd
    tf = control.tf([1.0], [1.0, 2.0, 0.0])  # an independent SISO system, named like our axes
    siso = control.frd(tf, 2 * np.pi * freq)
    siso = control.FrequencyResponseData(siso.frdata, siso.omega, inputs=["z"], outputs=["z"])
    got = FRD.from_control(siso)
    s = 2j * np.pi * freq
    np.testing.assert_allclose(got.response[:, 0, 0], 1.0 / (s * s + 2.0 * s), rtol=1e-12)
    with pytest.raises(DataError, match="'inputs'"):
        FRD.from_control(control.FrequencyResponseData(siso.frdata, siso.omega, inputs=["a"], outputs=["z"]))
