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
    side = json.loads(a.with_suffix(".json").read_text())
    assert dataset_origin(a) == {
        "file": "frd-a.npz",
        "stage": "s1",
        "kind": "frd",
        "created": side["created"],
        "sha256": side["npz_sha256"],
    }
    prov = design_provenance([a, b, ex["frd"]], scan)
    assert [o["stage"] for o in prov["frd"]] == ["s1", "s2", None]  # the example has no sidecar
    assert prov["spectra"]["stage"] == "s1" and prov["stages"] == ["s1", "s2"]


def test_a_planted_foreign_or_stale_sidecar_is_not_trusted(tmp_path):
    ex = write_example(tmp_path / "ex")
    frd = FRD.load(ex["frd"])
    real = write_dataset(tmp_path / "m", "real", frd, {"kind": "frd", "stage": "s9"})
    for name in ("planted", "stale", "other", "junk"):
        frd.save(tmp_path / f"{name}.npz")
    os.symlink(real.with_suffix(".json"), tmp_path / "planted.json")  # a symlinked sidecar is ignored
    stale = {**json.loads(real.with_suffix(".json").read_text()), "file": "stale.npz"}
    stale["npz_sha256"] = "0" * 64  # the digest of another file
    (tmp_path / "stale.json").write_text(json.dumps(stale))
    (tmp_path / "other.json").write_text(json.dumps({"kind": "frd", "stage": "s9"}))  # no digest
    (tmp_path / "junk.json").write_bytes(b"\xff\x00")
    for name in ("planted", "stale", "other", "junk"):
        origin = dataset_origin(tmp_path / f"{name}.npz")
        assert origin == {"file": f"{name}.npz", "stage": None, "kind": None, "created": None, "sha256": None}
