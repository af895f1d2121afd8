"""A design's provenance, read from the sidecars the measurement writes beside its datasets."""

from __future__ import annotations

import json
import os

from stagehil.examples import write_example
from stagehil.frd import FRD
from stagehil.measure.campaign import write_dataset
from stagehil.provenance import dataset_origin, design_provenance
from stagehil.spectra import Spectra


def test_provenance_names_the_stages_of_the_measured_files(tmp_path):
    ex = write_example(tmp_path / "ex")
    frd, spectra = FRD.load(ex["frd"]), Spectra.load(ex["spectra"])
    a = write_dataset(tmp_path / "m", "frd-a", frd, {"kind": "frd", "stage": "s1"})
    b = write_dataset(tmp_path / "m", "frd-b", frd, {"kind": "frd", "stage": "s2"})
    scan = write_dataset(tmp_path / "m", "scan", spectra, {"kind": "spectra", "stage": "s1"})
    created = json.loads(a.with_suffix(".json").read_text())["created"]
    assert dataset_origin(a) == {"file": "frd-a.npz", "stage": "s1", "kind": "frd", "created": created}
    prov = design_provenance([a, b, ex["frd"]], scan)
    assert [o["stage"] for o in prov["frd"]] == ["s1", "s2", None]  # the example has no sidecar
    assert prov["spectra"]["stage"] == "s1" and prov["stages"] == ["s1", "s2"]


def test_a_planted_or_foreign_sidecar_is_not_trusted(tmp_path):
    target = tmp_path / "elsewhere.json"
    target.write_text(json.dumps({"kind": "frd", "stage": "s9"}))
    os.symlink(target, tmp_path / "planted.json")
    assert dataset_origin(tmp_path / "planted.npz")["stage"] is None  # symlinked sidecar ignored
    (tmp_path / "other.json").write_text(json.dumps({"kind": "config", "stage": "s9"}))
    assert dataset_origin(tmp_path / "other.npz")["stage"] is None  # not a measurement sidecar
    (tmp_path / "junk.json").write_bytes(b"\xff\x00")
    assert dataset_origin(tmp_path / "junk.npz") == {
        "file": "junk.npz",
        "stage": None,
        "kind": None,
        "created": None,
    }
