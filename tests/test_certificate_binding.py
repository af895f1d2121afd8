"""A design result's certificate is bound to the bank it certifies (issue 12).

Each ``stability.<bank>`` of a ``stagehil.design/1`` result records the axes it certified, the
digest of the FRD data it was certified on and a ``bank_digest`` of (bank, axes, FRD digest,
verdict); ``stagehil.formats.read_design`` recomputes it from the bank it is about to return. The
probe's forgeries (a genuine ``stable`` result with ``rho`` scaled x0.5 to x10, a bank added on an
axis the design never certified) are refused; the untouched result, and its initial bank moved into
the optimized slot by ``with_bank_installed``, are not.
"""

from __future__ import annotations

import copy
import hashlib
import json
import tomllib

import numpy as np
import pytest
from certified_designs import forgeries, scaled, with_added_axis
from stagehil import formats
from stagehil.cli import main
from stagehil.design.config import config_from_dict
from stagehil.design.engine import design
from stagehil.examples import EXAMPLE_CONFIG
from stagehil.filters import FilterBank
from stagehil.frd import FRD
from stagehil.measure.service import check_design
from stagehil.safefile import load_json_file, write_json_atomic


@pytest.fixture(scope="module")
def genuine(example) -> dict:
    """A real engine result on the README example (both banks certified ``stable``)."""
    frd, spectra = example
    result = design([frd], spectra, config_from_dict(tomllib.loads(EXAMPLE_CONFIG))).to_json()
    assert all(result["stability"][w]["verdict"] == "stable" for w in formats.BANKS)
    return result


def _refusal(result: dict, which: str = "optimized") -> str:
    with pytest.raises(formats.CertificateMismatchError) as info:
        formats.read_design(result, which)
    assert isinstance(info.value, formats.UncertifiedBankError)  # every caller's refusal path
    return str(info.value)


def test_the_engine_records_what_each_certificate_certifies(genuine, example, tmp_path):
    frd, _ = example
    frd.save(tmp_path / "frd.npz")
    again = FRD.load(tmp_path / "frd.npz")  # the same data through a file: the same digest
    for which in formats.BANKS:
        cert = genuine["stability"][which]
        assert cert["axes"] == genuine["axes"] == ["x", "theta_y"]
        assert cert["frd_digest"] == formats.frd_digest([again]) == formats.frd_digest([frd])
        # an independent serialization of the documented canonical form
        canonical = json.dumps(
            {
                "format": "stagehil.certified-bank/1",
                "filters": FilterBank.from_json(genuine["filters"][which]).to_json(),
                "axes": cert["axes"],
                "frd_digest": cert["frd_digest"],
                "verdict": cert["verdict"],
            },
            sort_keys=True,
            separators=(",", ":"),
        )
        assert cert["bank_digest"] == "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()
    # one ulp of one response value, or another axis order, is another FRD
    bumped = frd.response.copy()
    bumped[7, 0, 1] = complex(np.nextafter(bumped[7, 0, 1].real, np.inf), bumped[7, 0, 1].imag)
    assert formats.frd_digest([FRD(frd.freq_hz, bumped, frd.outputs, frd.inputs)]) != formats.frd_digest(
        [frd]
    )
    swapped = FRD(frd.freq_hz, frd.response[:, ::-1, ::-1], frd.outputs[::-1], frd.inputs[::-1])
    assert formats.frd_digest([swapped]) != formats.frd_digest([frd])
    assert formats.frd_digest([frd, frd]) != formats.frd_digest([frd])


def test_the_untouched_result_installs_after_a_json_round_trip(genuine, tmp_path):
    write_json_atomic(tmp_path / "result.json", genuine)
    back = load_json_file(tmp_path / "result.json")
    for which in formats.BANKS:
        assert formats.read_design(back, which) == FilterBank.from_json(genuine["filters"][which])
    assert check_design(back) is back  # the measurement service's check
    # the initial bank deployed through the optimized slot still verifies
    initial = formats.with_bank_installed(back, "initial")
    assert formats.read_design(initial, "optimized") == FilterBank.from_json(genuine["filters"]["initial"])
    # the digest is of the bank as parsed: an integral value written as an int is the same bank
    respelled = copy.deepcopy(back)
    res = respelled["filters"]["optimized"]["axes"]["x"][0]
    res["f_hz"] = float(round(res["f_hz"]))
    rebound = formats.bind_certificate(respelled, "optimized", back["stability"]["optimized"]["frd_digest"])
    res["f_hz"] = int(res["f_hz"])
    assert formats.read_design(rebound).filters["x"][0].f_hz == float(res["f_hz"])


@pytest.mark.parametrize("factor", [0.5, 2.0, 10.0])
@pytest.mark.parametrize("which", formats.BANKS)
def test_a_scaled_bank_is_refused(genuine, which, factor):
    message = _refusal(scaled(genuine, which, factor), which)
    assert message.startswith(f"the {which} filters are not the ones their certificate certifies")
    assert "edited, or taken from another design" in message
    # ... and through with_bank_installed, as the REST service sends a bank to the stage
    message = _refusal(formats.with_bank_installed(scaled(genuine, which, factor), which))
    assert "not the ones their certificate certifies" in message


def test_one_ulp_of_one_coefficient_is_another_bank(genuine):
    forged = copy.deepcopy(genuine)
    res = forged["filters"]["optimized"]["axes"]["theta_y"][-1]
    res["rho2"] = float(np.nextafter(res["rho2"], np.inf))
    assert "not the ones their certificate certifies" in _refusal(forged)


def test_a_bank_on_an_axis_the_design_did_not_certify_is_refused(genuine):
    forged = with_added_axis(genuine, "optimized", "z")
    assert _refusal(forged) == (
        "the optimized filters are not the ones their certificate certifies: they have filters on "
        "axis 'z', which the certificate does not cover (certified axes ['x', 'theta_y']); "
        "re-run the design with that axis"
    )
    # also when the forger recomputes the digest: a digest is no signature, the axis rule still holds
    rebound = formats.bind_certificate(forged, "optimized", genuine["stability"]["optimized"]["frd_digest"])
    assert "filters on axis 'z'" in _refusal(rebound)
    # an added resonance on a certified axis is a changed bank
    more = with_added_axis(genuine, "optimized", "x")
    assert "not the ones their certificate certifies" in _refusal(more)


def test_a_certificate_without_its_binding_is_refused(genuine):
    for key in ("bank_digest", "frd_digest", "axes"):
        old = copy.deepcopy(genuine)
        del old["stability"]["optimized"][key]
        message = _refusal(old)
        assert f"its certificate records no {key!r}" in message
        assert "made by an older stagehil, or edited; re-run the design" in message
    initial = copy.deepcopy(genuine)
    del initial["stability"]["initial"]["bank_digest"]
    assert formats.read_design(initial) is not None  # the optimized bank's own binding decides
    _refusal(initial, "initial")


def test_edited_axes_verdicts_and_pasted_certificates_are_refused(genuine):
    axes = copy.deepcopy(genuine)
    axes["axes"] = ["x", "theta_y", "z"]
    assert "the result's axes ['x', 'theta_y', 'z'] are not the axes its certificate covers" in _refusal(axes)
    cert_axes = copy.deepcopy(genuine)
    cert_axes["stability"]["optimized"]["axes"] = ["x", "theta_y", "z"]
    assert "are not the axes its certificate covers" in _refusal(cert_axes)
    # an unstable verdict edited to stable: the verdict is part of the digest
    unstable = copy.deepcopy(genuine)
    unstable["stability"]["optimized"]["verdict"] = "unstable"
    digest = genuine["stability"]["optimized"]["frd_digest"]
    unstable = formats.bind_certificate(unstable, "optimized", digest)
    with pytest.raises(formats.UncertifiedBankError, match="certificate is 'unstable'"):
        formats.read_design(unstable)
    unstable["stability"]["optimized"]["verdict"] = "stable"
    assert "not the ones their certificate certifies" in _refusal(unstable)
    # a bank pasted with its own (self-consistent) certificate from a design on other data
    pasted = formats.bind_certificate(copy.deepcopy(genuine), "optimized", "sha256:" + "0" * 64)
    message = _refusal(pasted)
    assert "the initial and optimized certificates name different FRD data" in message
    _refusal(pasted, "initial")


def test_filters_export_refuses_a_forged_result(genuine, tmp_path, capsys):
    write_json_atomic(tmp_path / "forged.json", scaled(genuine, "optimized", 2.0))
    code = main(["filters", "export", "--design", str(tmp_path / "forged.json"), "--rate", "5000"])
    err = capsys.readouterr().err
    assert code == 2
    assert f"{tmp_path / 'forged.json'}: the optimized filters are not the ones their certificate" in err
    assert "not exported" in err
    # measure spectra --filter refuses it before it opens a session (--connect names no listener)
    argv = ["measure", "spectra", "--stage", "s1", "--out", str(tmp_path / "scan.npz")]
    argv += ["--filter", str(tmp_path / "forged.json"), "--connect", "tcp/127.0.0.1:9", "--force-design"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"--filter {tmp_path / 'forged.json'}: the optimized filters are not the ones their" in err
    assert not (tmp_path / "scan.npz").exists()
    write_json_atomic(tmp_path / "genuine.json", genuine)
    out = tmp_path / "c.json"
    assert (
        main(
            [
                "filters",
                "export",
                "--design",
                str(tmp_path / "genuine.json"),
                "--rate",
                "5000",
                "--json",
                str(out),
            ]
        )
        == 0
    )


def test_every_forgery_of_a_genuine_result_is_refused_by_every_reader(genuine, tmp_path, capsys):
    """A sweep of edits (``certified_designs.forgeries``): read_design, the measurement service's
    check and ``filters export`` refuse each, naming the bank and what is wrong."""
    cases = forgeries(genuine)
    assert len(cases) >= 50 and len({name for name, *_ in cases}) == len(cases)
    for name, forged, which, fragment in cases:
        assert forged != genuine, name  # each case really edits the result
        message = _refusal(forged, which)
        assert message.startswith(f"the {which} filters are not the ones their certificate certifies: ")
        assert fragment in message, (name, message)
        if which == "optimized":
            with pytest.raises(formats.CertificateMismatchError):
                check_design(forged)
    for name, forged, which, fragment in cases[::5]:  # the CLI's message, for a sample
        write_json_atomic(tmp_path / "f.json", forged)
        argv = ["filters", "export", "--design", str(tmp_path / "f.json"), "--which", which, "--rate", "5000"]
        assert main(argv) == 2, name
        err = capsys.readouterr().err
        assert fragment in err and err.rstrip().endswith("; not exported"), (name, err)
