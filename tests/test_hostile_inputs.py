"""Hostile input and faults (issue 12): one test per hole found by the probe. Nothing follows a
planted symlink, an output never replaces an input, readers refuse decompression bombs before
inflating them, datasets and sidecars are checked against each other, and every bad number, name,
file or endpoint is refused with a message naming the file, the key and the first offending index."""

from __future__ import annotations

import json
import os
import resource
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from stagehil import dataset, examples
from stagehil.cli import main
from stagehil.datafile import DataError
from stagehil.design.config import ConfigError, load_config
from stagehil.frd import FRD
from stagehil.safefile import TEMP_PREFIX, same_file_reason, unwritable_reason, write_atomic
from stagehil.spectra import Spectra

AX2 = ("x", "theta_y")


@pytest.fixture
def files(tmp_path, example):
    """The README example written to ``tmp_path``: (frd.npz, spectra.npz, design.toml)."""
    frd, spectra = example
    frd.save(tmp_path / "frd.npz")
    spectra.save(tmp_path / "spectra.npz")
    (tmp_path / "design.toml").write_text(examples.EXAMPLE_CONFIG)
    return tmp_path / "frd.npz", tmp_path / "spectra.npz", tmp_path / "design.toml"


def _design(capsys, frd, spectra, config, out, *more: str) -> tuple[int, str]:
    argv = ["design", "--frd", str(frd), "--spectra", str(spectra), "--config", str(config)]
    code = main([*argv, "--out", str(out), "--quiet", *more])
    return code, capsys.readouterr().err


# --- the safe writer ----------------------------------------------------------------------------------


def _plant_links(directory: Path, name: str, victim: Path) -> list[Path]:
    """Symlinks to ``victim`` at every temporary name the old writers used for ``name``."""
    links = []
    for tmp in dict.fromkeys(
        (f".{name}.tmp", f".{name}.tmp{Path(name).suffix}", f"{name}.tmp", f".{name}.tmp.json")
    ):
        link = directory / tmp
        link.symlink_to(victim)
        links.append(link)
    return links


@pytest.mark.parametrize("suffix", [".json", ".npz", ".mat", ".csv"])
def test_planted_symlinks_are_never_followed(tmp_path, suffix, example):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    name = f"out{suffix}"
    links = _plant_links(tmp_path, name, victim)
    if suffix == ".json":
        from stagehil.safefile import write_json_atomic

        write_json_atomic(tmp_path / name, {"a": 1})
        assert json.loads((tmp_path / name).read_text()) == {"a": 1}
    else:
        example[0].save(tmp_path / name)
        assert FRD.load(tmp_path / name) == example[0]
    assert victim.read_text() == "precious"
    assert all(link.is_symlink() for link in links)  # untouched, not reused
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(TEMP_PREFIX)]  # no temp left


def test_a_symlink_at_the_target_is_replaced_not_written_through(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "result.json").symlink_to(victim)
    write_atomic(tmp_path / "result.json", b"{}\n")
    assert victim.read_text() == "precious"
    assert not (tmp_path / "result.json").is_symlink() and (tmp_path / "result.json").read_bytes() == b"{}\n"


def test_design_through_a_planted_temp_symlink_leaves_its_target_alone(capsys, files, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    _plant_links(tmp_path, "result.json", victim)
    code, err = _design(capsys, *files, tmp_path / "result.json")
    assert code == 0, err
    assert victim.read_text() == "precious"
    assert json.loads((tmp_path / "result.json").read_text())["format"] == "stagehil.design/1"


def test_written_files_get_normal_permissions(tmp_path):
    write_atomic(tmp_path / "f.bin", b"x")
    assert (tmp_path / "f.bin").stat().st_mode & 0o777 == 0o644


# --- outputs equal to inputs, and output paths checked before work ----------------------------------


@pytest.mark.parametrize("how", ["same path", "symlink", "hard link"])
def test_out_equal_to_an_input_is_refused_up_front(capsys, files, tmp_path, how):
    frd = files[0]
    before = frd.read_bytes()
    out = {"same path": frd, "symlink": tmp_path / "link.npz", "hard link": tmp_path / "hard.npz"}[how]
    if how == "symlink":
        out.symlink_to(frd)
    elif how == "hard link":
        os.link(frd, out)
    code, err = _design(capsys, *files, out)
    assert code == 2 and "is the same file as the input --frd" in err, err
    assert frd.read_bytes() == before


def test_out_equal_to_the_config_is_refused(capsys, files):
    code, err = _design(capsys, *files, files[2])
    assert code == 2 and "same file as the input --config" in err, err


def test_out_over_an_input_dataset_sidecar_is_refused(capsys, files, tmp_path, example):
    dataset.publish_dataset(tmp_path / "data", "frd", example[0], {"kind": "frd"})
    npz, side = tmp_path / "data" / "frd.npz", tmp_path / "data" / "frd.json"
    before = side.read_bytes()
    code, err = _design(capsys, npz, files[1], files[2], side)
    assert code == 2 and "same file as the input --frd (its dataset sidecar)" in err, err
    assert side.read_bytes() == before


def test_out_naming_a_directory_is_refused_before_the_design(capsys, files, tmp_path):
    (tmp_path / "dir.json").mkdir()
    code, err = _design(capsys, *files, tmp_path / "dir.json")
    assert code == 2 and "is a directory" in err and "RMS" not in capsys.readouterr().out, err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(TEMP_PREFIX)]


def test_a_legal_255_byte_out_name_is_written(capsys, files, tmp_path):
    out = tmp_path / ("r" * 250 + ".json")
    code, err = _design(capsys, *files, out)
    assert code == 0, err
    assert json.loads(out.read_text())["format"] == "stagehil.design/1"


def test_a_too_long_out_name_is_refused_up_front(capsys, files, tmp_path):
    out = tmp_path / ("r" * 251 + ".json")
    code, err = _design(capsys, *files, out)
    assert code == 2 and "256 bytes long; this filesystem allows at most 255" in err, err


def test_out_name_with_a_newline_is_refused(tmp_path):
    assert "control character" in unwritable_reason(tmp_path / "a\nb.json")


def test_same_file_reason_is_none_for_distinct_files(tmp_path):
    (tmp_path / "a").write_text("1")
    (tmp_path / "b").write_text("1")
    assert same_file_reason(tmp_path / "a", [("--x", tmp_path / "b")]) is None
    assert same_file_reason(tmp_path / "new", [("--x", tmp_path / "b")]) is None


def test_export_refuses_writing_over_its_design(capsys, files, tmp_path):
    out = tmp_path / "result.json"
    assert _design(capsys, *files, out)[0] == 0
    before = out.read_bytes()
    code = main(["filters", "export", "--design", str(out), "--rate", "5000", "--header", str(out)])
    assert code == 2 and "same file as the input --design" in capsys.readouterr().err
    assert out.read_bytes() == before


# --- decompression bombs and bounded readers ----------------------------------------------------------


def _npz_bomb(path: Path, declared_rows: int, member_bytes: int) -> None:
    """An .npz whose 'response' member inflates to ``member_bytes`` of zeros (streamed: the test
    itself never holds them), with an .npy header declaring ``(declared_rows, 2, 2)`` complex."""
    header = {"descr": "<c16", "fortran_order": False, "shape": (declared_rows, 2, 2)}
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("response.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(fh, header)
            chunk = bytes(1 << 20)
            for _ in range(member_bytes >> 20):
                fh.write(chunk)
        for key, arr in (
            ("freq_hz", np.linspace(1, 2, 4)),
            ("outputs", np.array(AX2)),
            ("inputs", np.array(AX2)),
        ):
            with zf.open(f"{key}.npy", "w") as fh:
                np.lib.format.write_array(fh, arr)


def test_npz_bomb_is_refused_before_inflating(tmp_path, monkeypatch):
    monkeypatch.setenv("STAGEHIL_MAX_INPUT_BYTES", str(4 << 20))
    path = tmp_path / "bomb.npz"
    _npz_bomb(path, (64 << 20) // 64, 64 << 20)  # 64 MiB inflated, 64 kB on disk
    assert path.stat().st_size < 1 << 20
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(
        DataError,
        match=r"bomb\.npz: key 'response' is \d+ bytes uncompressed, more than the limit of 4194304",
    ):
        FRD.load(path)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak < 32 << 10  # kB: < 32 MiB more


def test_npz_bomb_in_a_member_without_the_npy_suffix_is_refused(tmp_path, monkeypatch):
    """numpy also reads a member named exactly 'response' (as raw bytes if it is no .npy)."""
    monkeypatch.setenv("STAGEHIL_MAX_INPUT_BYTES", str(4 << 20))
    path = tmp_path / "raw.npz"
    with (
        zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf,
        zf.open("response", "w", force_zip64=True) as fh,
    ):
        for _ in range(16):
            fh.write(bytes(1 << 20))
    with pytest.raises(DataError, match=r"raw\.npz: key 'response' is \d+ bytes uncompressed"):
        FRD.load(path)


def test_npz_header_declaring_more_than_the_member_holds(tmp_path):
    path = tmp_path / "lie.npz"
    _npz_bomb(path, 10**12, 1 << 20)  # the header promises 64 TB
    with pytest.raises(DataError, match=r"lie\.npz: key 'response' declares shape \(1000000000000, 2, 2\)"):
        FRD.load(path)


def test_the_cap_is_configurable_and_checked(tmp_path, monkeypatch, example):
    example[0].save(tmp_path / "frd.npz")
    monkeypatch.setenv("STAGEHIL_MAX_INPUT_BYTES", "1000")
    with pytest.raises(DataError, match="more than the limit of 1000 bytes"):
        FRD.load(tmp_path / "frd.npz")
    monkeypatch.setenv("STAGEHIL_MAX_INPUT_BYTES", "lots")
    with pytest.raises(DataError, match=r"STAGEHIL_MAX_INPUT_BYTES must be a positive integer"):
        FRD.load(tmp_path / "frd.npz")
    monkeypatch.delenv("STAGEHIL_MAX_INPUT_BYTES")
    assert FRD.load(tmp_path / "frd.npz") == example[0]


def _mat_with_compressed(path: Path, inflated: int) -> None:
    """A MAT v5 file holding one miCOMPRESSED element that inflates to ``inflated`` zero bytes."""
    head = b"MATLAB 5.0 MAT-file, hostile".ljust(116, b" ") + bytes(8) + struct.pack("<H", 0x0100) + b"IM"
    comp = zlib.compressobj()
    body = b"".join(comp.compress(bytes(1 << 20)) for _ in range(inflated >> 20)) + comp.flush()
    path.write_bytes(head + struct.pack("<II", 15, len(body)) + body)


def test_mat_bomb_is_refused_before_scipy_inflates_it(tmp_path, monkeypatch):
    monkeypatch.setenv("STAGEHIL_MAX_INPUT_BYTES", str(4 << 20))
    path = tmp_path / "bomb.mat"
    _mat_with_compressed(path, 32 << 20)
    with pytest.raises(
        DataError, match=r"bomb\.mat: its data is \d+ bytes uncompressed, more than the limit"
    ):
        FRD.load(path)


def test_mat_variable_declaring_a_huge_shape_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("STAGEHIL_MAX_INPUT_BYTES", str(1 << 20))
    names = np.array(["x"], dtype=object)
    scipy.io.savemat(
        tmp_path / "big.mat",
        {
            "freq_hz": np.linspace(1, 2, 3),
            "response": np.zeros((1 << 17, 1, 1)),
            "outputs": names,
            "inputs": names,
        },
        do_compression=True,
    )
    with pytest.raises(DataError, match=r"big\.mat: (variable 'response'|its data) .* more than the limit"):
        FRD.load(tmp_path / "big.mat")


def test_csv_larger_than_its_cap_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("STAGEHIL_MAX_INPUT_BYTES", "4000")
    path = tmp_path / "big.csv"
    path.write_text("freq_hz,z/z:re,z/z:im\n" + "".join(f"{i + 1},1,0\n" for i in range(300)))
    with pytest.raises(DataError, match=r"big\.csv: the CSV file is \d+ bytes, more than the limit of 1000"):
        FRD.load(path)


# --- exact dtype rules and plain numbers --------------------------------------------------------------


def test_matlab_logical_response_is_refused(tmp_path):
    names = np.array(["x"], dtype=object)
    f = np.linspace(1, 10, 5)
    scipy.io.savemat(
        tmp_path / "l.mat",
        {"freq_hz": f, "response": np.ones((5, 1, 1), dtype=bool), "outputs": names, "inputs": names},
    )
    with pytest.raises(DataError, match=r"l\.mat: 'response' must be numeric .* got MATLAB class 'logical'"):
        FRD.load(tmp_path / "l.mat")


@pytest.mark.parametrize("dtype", [bool, "timedelta64[s]", "datetime64[s]", "U3"])
def test_non_numeric_npz_arrays_are_refused(tmp_path, dtype):
    f = np.linspace(1, 10, 5)
    np.savez(
        tmp_path / "b.npz",
        freq_hz=f,
        response=np.ones((5, 1, 1)).astype(dtype),
        outputs=np.array(["x"]),
        inputs=np.array(["x"]),
    )
    with pytest.raises(DataError, match=r"b\.npz: 'response' must be numeric"):
        FRD.load(tmp_path / "b.npz")


def test_boolean_frequencies_are_refused():
    with pytest.raises(DataError, match=r"'freq_hz' must be real numbers, got dtype bool"):
        FRD(np.array([False, True]), np.ones((2, 1, 1)), ("x",), ("x",))


@pytest.mark.parametrize(
    ("cell", "what"),
    [
        ("1215_14", "not a number"),
        ("0x10", "not a number"),
        ("inf", "not finite"),
        ("-Infinity", "not finite"),
        ("NaN", "not finite"),
        ("1e999", "not finite"),
        ("\u0661", "not a number"),  # an Arabic-Indic digit, which float() accepts
        ("1.5j", "not a number"),
        ("", "not a number"),
    ],
)
def test_csv_accepts_only_plain_decimal_numbers(tmp_path, cell, what):
    path = tmp_path / "n.csv"
    path.write_text(f"freq_hz,z/z:re,z/z:im\n1,2,3\n2,{cell},4\n", encoding="utf-8")
    with pytest.raises(DataError, match=rf"n\.csv: line 3, column 2 \('z/z:re'\): {what}: "):
        FRD.load(path)


def test_csv_plain_numbers_still_load(tmp_path):
    path = tmp_path / "ok.csv"
    path.write_text("freq_hz,z/z:re,z/z:im\n1,-2.5e-3,+3\n2.,.5,4E2\n")
    frd = FRD.load(path)
    np.testing.assert_array_equal(frd.response[:, 0, 0], [-2.5e-3 + 3j, 0.5 + 400j])


# --- numbers that make the design meaningless ------------------------------------------------------


def _scaled(files, tmp_path, g=1.0, e=1.0, edit=None):
    frd, spectra = FRD.load(files[0]), Spectra.load(files[1])
    resp, spec = np.array(frd.response) * g, np.array(spectra.spectra) * e
    if edit:
        edit(frd, resp, spec)
    FRD(frd.freq_hz, resp, frd.outputs, frd.inputs).save(tmp_path / "g2.npz")
    Spectra(spectra.freq_hz, spec, spectra.outputs, spectra.regions).save(tmp_path / "s2.npz")
    return tmp_path / "g2.npz", tmp_path / "s2.npz", files[2]


def test_i_plus_g_singular_on_an_frd_line_outside_the_spectra_is_refused(capsys, files, tmp_path):
    frd = FRD.load(files[0])
    k = int(np.searchsorted(frd.freq_hz, 200.0))  # far above the 1-20 Hz spectra band

    def singular(frd, resp, spec):
        resp[k] = -np.eye(2)
        resp[k, 0, 1] = 0.3

    code, err = _design(capsys, *_scaled(files, tmp_path, edit=singular), tmp_path / "r.json")
    assert code == 2, err
    assert f"g2.npz: 'response' line {k} ({frd.freq_hz[k]} Hz): I + G is singular" in err, err


@pytest.mark.parametrize(
    ("g", "e", "fragment"),
    [
        (1e-300, 1.0, "|G_kk| = "),
        (1e300, 1.0, "G is the dimensionless loop gain e -> y and the design would overflow"),
        (1.0, 1e-150, "which would underflow"),
        (1.0, 1e200, "which would overflow"),
    ],
)
def test_magnitudes_that_make_the_design_meaningless_are_refused(capsys, files, tmp_path, g, e, fragment):
    code, err = _design(capsys, *_scaled(files, tmp_path, g, e), tmp_path / "r.json")
    assert code == 2 and fragment in err, err
    assert ("g2.npz: 'response' index" if g != 1.0 else "s2.npz: 'spectra' for output 'x' (index 0)") in err
    assert not (tmp_path / "r.json").exists()


def test_all_zero_spectra_are_named(capsys, files, tmp_path):
    def zero_output(frd, resp, spec):
        spec[:, 1, :] = 0

    code, err = _design(capsys, *_scaled(files, tmp_path, edit=zero_output), tmp_path / "r.json")
    assert code == 2 and "s2.npz: 'spectra' is zero for output 'theta_y' (index 1) in every region" in err, (
        err
    )

    def zero_region(frd, resp, spec):
        spec[:, :, 3] = 0

    code, err = _design(capsys, *_scaled(files, tmp_path, edit=zero_region), tmp_path / "r.json")
    assert code == 2 and "s2.npz: 'spectra' is zero for region 'r4' (index 3)" in err, err


# --- configs and JSON: size, depth, BOM ---------------------------------------------------------------


def test_deeply_nested_toml_is_a_config_error(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ConfigError, match=r"deep\.toml: nested too deeply to parse"):
        load_config(path)
    path.write_text("[" + ".".join(["t"] * 100) + "]\n")  # deep tables, parsed without recursion
    with pytest.raises(ConfigError, match=r"deep\.toml: nested more than 32 levels deep"):
        load_config(path)


def test_toml_with_a_byte_order_mark_is_accepted(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + examples.EXAMPLE_CONFIG.encode())
    assert load_config(path).axes.keys() == {"x", "theta_y"}


def test_huge_toml_is_refused(tmp_path):
    path = tmp_path / "big.toml"
    path.write_text("# " + "x" * (2 << 20) + "\n")
    with pytest.raises(ConfigError, match=r"big\.toml: the TOML file is larger than 1048576 bytes"):
        load_config(path)


def test_deeply_nested_filter_json_is_bad_input(capsys, tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100000 + "]" * 100000)
    code = main(["filters", "export", "--design", str(path), "--rate", "5000"])
    err = capsys.readouterr().err
    assert code == 2 and "deep.json: nested too deeply to parse" in err, err
    code = main(
        ["measure", "spectra", "--stage", "s1", "--filter", str(path), "--out", str(tmp_path / "s.npz")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "nested too deeply" in err, err


# --- datasets: the npz and its sidecar as one unit -----------------------------------------------------


def test_sidecar_carries_the_npz_digest_and_readers_check_it(tmp_path, example):
    path = dataset.publish_dataset(tmp_path, "frd", example[0], {"kind": "frd"})
    side = dataset.load_sidecar(path)
    assert side["npz_sha256"] == dataset.sha256_of(path) and side["file"] == "frd.npz"
    # a kill between the two renames of an overwrite: the new npz with the previous sidecar
    FRD(example[0].freq_hz, np.array(example[0].response) * 2, AX2, AX2).save(path)
    with pytest.raises(
        DataError, match=r"frd\.npz does not match its sidecar .*frd\.json .*interrupted write"
    ):
        dataset.load_sidecar(path)
    with pytest.raises(DataError, match="does not match its sidecar"):
        dataset.check_sidecar(path)
    (tmp_path / "frd.json").unlink()  # a kill before the sidecar of a new dataset
    with pytest.raises(DataError, match=r"no sidecar frd\.json \(the dataset was not published completely\)"):
        dataset.load_sidecar(path)
    dataset.check_sidecar(path)  # a plain .npz without sidecar is a plain input file


def test_design_refuses_a_dataset_that_disagrees_with_its_sidecar(capsys, files, tmp_path, example):
    dataset.publish_dataset(tmp_path / "data", "frd", example[0], {"kind": "frd"})
    npz = tmp_path / "data" / "frd.npz"
    FRD(example[0].freq_hz, np.array(example[0].response) * 1.01, AX2, AX2).save(npz)
    code, err = _design(capsys, npz, files[1], files[2], tmp_path / "r.json")
    assert code == 2 and "does not match its sidecar" in err, err


@pytest.mark.parametrize(
    ("name", "fragment"),
    [("a\nb", "control character"), ("x" * 300, "300 bytes long, at most 250"), (".hidden", "leading '.'")],
)
def test_bad_dataset_names_are_refused_clearly(name, fragment):
    from stagehil.measure.service import check_name

    with pytest.raises(ValueError, match=fragment):
        check_name(name)


# --- the measure CLI: never overwrites without --force, bad endpoints are bad input --------------------


class _Result:
    def __init__(self, frd) -> None:
        self.estimate = type("Estimate", (), {"frd": frd, "std": np.zeros(frd.response.shape)})()
        self.stage_s, self.wall_s = 1.0, 0.5

    def sidecar(self, stage: str) -> dict:
        return {"kind": "frd", "stage": stage}


@pytest.fixture
def fake_campaign(monkeypatch, example):
    """The stage counts as alive and the FRD campaign returns the example at once (nothing measured)."""
    import stagehil.measure.campaign as campaign
    from stagehil.measure.client import StageClient

    monkeypatch.setattr(StageClient, "wait_alive", lambda self, timeout_s=0: None)
    monkeypatch.setattr(campaign, "measure_frd", lambda *a, **k: _Result(example[0]))


def test_measure_does_not_overwrite_a_dataset_without_force(capsys, tmp_path, fake_campaign):
    out = tmp_path / "frd.npz"
    argv = ["measure", "frd", "--stage", "s1", "--out", str(out)]
    assert main(argv) == 0
    first = out.read_bytes()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "the dataset exists (frd.npz or frd.json); not overwritten without --force" in err, err
    assert out.read_bytes() == first
    (tmp_path / "frd.npz").unlink()  # only the sidecar left: still taken
    assert main(argv) == 2
    assert main([*argv, "--force"]) == 0
    assert dataset.load_sidecar(out)["stage"] == "s1"


def test_measure_refuses_out_whose_sidecar_is_the_filter(capsys, tmp_path, files):
    result = tmp_path / "scan.json"
    assert _design(capsys, *files, result)[0] == 0
    code = main(
        ["measure", "spectra", "--stage", "s1", "--filter", str(result), "--out", str(tmp_path / "scan.npz")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "scan.json is the same file as the input --filter" in err, err


@pytest.mark.parametrize("name", ["a\nb.npz", "x" * 300 + ".npz"])
def test_measure_refuses_bad_dataset_names_up_front(capsys, tmp_path, name):
    code = main(["measure", "frd", "--stage", "s1", "--out", str(tmp_path / name)])
    err = capsys.readouterr().err
    assert code == 2 and "invalid dataset name" in err and "OSError" not in err, err


@pytest.mark.parametrize("endpoint", ["tcp/999.1.1.1:7447", "tcp/1.2.3:7447", "udp/[::zz]:7447"])
def test_literal_ip_endpoints_that_are_not_addresses_are_bad_input(capsys, tmp_path, endpoint):
    code = main(["measure", "frd", "--stage", "s1", "--connect", endpoint, "--out", str(tmp_path / "f.npz")])
    err = capsys.readouterr().err
    assert code == 2 and "is not a valid IP address" in err and endpoint in err, err


@pytest.mark.parametrize(
    "argv",
    [
        ["filters", "export", "--design", "{fifo}", "--rate", "5000"],
        ["measure", "spectra", "--stage", "s1", "--filter", "{fifo}", "--out", "{tmp}/s.npz"],
        [
            "design",
            "--frd",
            "{fifo}.npz",
            "--spectra",
            "{fifo}.npz",
            "--config",
            "{fifo}",
            "--out",
            "{tmp}/r.json",
        ],
    ],
)
def test_a_fifo_as_input_is_refused_without_blocking(capsys, tmp_path, argv):
    os.mkfifo(tmp_path / "in.json.npz")
    fifo = tmp_path / "in.json"
    os.mkfifo(fifo)
    code = main([a.format(fifo=fifo, tmp=tmp_path) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and "not a regular file (a FIFO)" in err, err


def test_fmu_build_with_a_deeply_nested_params_file_is_bad_input(capsys, tmp_path):
    path = tmp_path / "stage.toml"
    path.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    code = main(["fmu", "build", "--params", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and "nested too deeply to parse" in err, err


_PUBLISHER = """
import sys
import numpy as np
from stagehil.dataset import publish_dataset
from stagehil.examples import example_data

frd = example_data()[0]
from stagehil.frd import FRD
i = 0
print("ready", flush=True)
while True:
    i += 1
    scaled = FRD(frd.freq_hz, np.array(frd.response) * (1 + i * 1e-3), frd.outputs, frd.inputs)
    publish_dataset(sys.argv[1], "d", scaled, {"i": i})
"""


@pytest.mark.slow
def test_killed_publisher_never_leaves_a_silently_inconsistent_dataset(tmp_path, example):
    """SIGKILL a process that keeps overwriting one dataset, 20 times at random moments: the npz is
    always whole, and its sidecar either describes it or is refused as not matching."""
    import signal
    import subprocess
    import sys
    import time

    rng = np.random.default_rng(12)
    seen = {"consistent": 0, "refused": 0}
    for _ in range(20):
        proc = subprocess.Popen([sys.executable, "-c", _PUBLISHER, str(tmp_path)], stdout=subprocess.PIPE)
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(float(rng.uniform(0.05, 0.4)))
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        proc.stdout.close()
        npz = tmp_path / "d.npz"
        if not npz.exists():
            continue
        frd = FRD.load(npz)  # atomic: never a partial file
        try:
            side = dataset.load_sidecar(npz)
        except DataError as exc:
            assert "does not match its sidecar" in str(exc) or "no sidecar" in str(exc), exc
            seen["refused"] += 1
            continue
        expected = np.array(example[0].response) * (1 + side["i"] * 1e-3)
        np.testing.assert_array_equal(frd.response, expected)  # the sidecar describes this npz
        seen["consistent"] += 1
    assert seen["consistent"] + seen["refused"] == 20, seen


def test_example_with_an_unusable_out_is_bad_input(capsys, tmp_path):
    (tmp_path / "plain").write_text("a file")
    code = main(["example", "--out", str(tmp_path / "plain" / "ex")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("stagehil example: error: --out ") and "Not a directory" in err, err


def test_fmu_build_checks_its_out_before_compiling(capsys, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    target = Path("/sys") if os.geteuid() == 0 else locked  # root: sysfs refuses new files to everyone
    try:
        code = main(["fmu", "build", "--out", str(target / "stage.fmu")])
    finally:
        locked.chmod(0o700)
    err = capsys.readouterr().err
    assert code == 2 and "is not writable" in err and "stagehil-" not in err, err


def test_bus_payloads_are_depth_limited():
    from stagehil import bus

    with pytest.raises(ValueError, match="cmd/filter request: nested more than 32 levels deep"):
        bus.decode_json(b'{"a": ' + b"[" * 40 + b"]" * 40 + b"}", "cmd/filter request")
    with pytest.raises(ValueError, match="nested too deeply to parse"):
        bus.decode_json(b'{"a": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "cmd/filter request")
    with pytest.raises(ValueError, match="not valid JSON"):
        bus.decode_json(b'{"a": NaN}', "request")
    assert bus.decode_json(b'{"a": [[1]]}') == {"a": [[1]]}


def test_the_longest_dataset_name_is_published(tmp_path, example):
    name = "d" * dataset.MAX_NAME_BYTES
    assert dataset.dataset_name_reason(name) is None
    path = dataset.publish_dataset(tmp_path, name, example[0], {"kind": "frd"})
    assert dataset.load_sidecar(path)["file"] == f"{name}.npz"
    assert dataset.dataset_name_reason(name + "d") is not None


def test_channel_and_region_names_with_control_characters_are_refused():
    f = np.linspace(1, 2, 3)
    with pytest.raises(DataError, match=r"s\.npz: 'regions' has a name with a control character .* index 1"):
        Spectra(f, np.ones((3, 1, 2)), ("x",), ("r1", "r\n2"), source="s.npz")
    with pytest.raises(DataError, match=r"'regions' has a name .* longer than 64 characters at index 0"):
        Spectra(f, np.ones((3, 1, 1)), ("x",), ("r" * 65,), source="s.npz")


def test_logs_are_appended_without_following_a_planted_symlink(tmp_path):
    from stagehil.safefile import open_append

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "stage.log").symlink_to(victim)
    with pytest.raises(OSError):
        open_append(tmp_path / "stage.log")
    assert victim.read_text() == "precious"
    with open_append(tmp_path / "new.log") as fh:
        fh.write(b"a\n")
    with open_append(tmp_path / "new.log") as fh:
        fh.write(b"b\n")
    assert (tmp_path / "new.log").read_bytes() == b"a\nb\n"


def test_fmu_build_with_a_fifo_as_params_is_bad_input_not_a_hang(capsys, tmp_path):
    fifo = tmp_path / "stage.toml"
    os.mkfifo(fifo)
    code = main(["fmu", "build", "--params", str(fifo)])
    err = capsys.readouterr().err
    assert code == 2 and f"{fifo}" in err and "not a regular file (a FIFO)" in err, err
    assert err.count(str(fifo)) == 1, err  # the path named once
