"""Where data and designs come from: the ``provenance`` of a design result (``stagehil.design/1``).

A measured dataset has a JSON sidecar beside it (``<name>.json``, see ``stagehil.measure.campaign``)
naming the stage it was measured on. A design made from such files records, in its result's
``provenance`` field::

    {"frd": [{"file": "frd.npz", "stage": "s1", "kind": "frd", "created": 1.8e9, "sha256": "..."}],
     "spectra": {"file": "scan.npz", "stage": "s1", "kind": "spectra", "created": 1.8e9, ...},
     "stages": ["s1"]}

``stage`` (and the rest) is null for a file without a verified sidecar (``stagehil.dataset``), e.g.
data from elsewhere; ``sha256`` is the digest of the file the design was made from; ``stages``
lists the distinct stage ids found. A stage refuses a design whose ``stages`` name another stage.
Sidecars are read as data only (``stagehil.dataset``; a symlinked sidecar is ignored).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from stagehil import dataset
from stagehil.datafile import DataError


def dataset_origin(path: Path | str) -> dict:
    """``{"file", "stage", "kind", "created", "sha256"}`` of a dataset file, from its sidecar if it
    has a verified one (``stagehil.dataset``: the sidecar's digest matches the file); else only
    the file name."""
    path = Path(path)
    origin: dict = {"file": path.name, "stage": None, "kind": None, "created": None, "sha256": None}
    try:
        if dataset.sidecar_path(path).is_symlink():
            return origin
        meta = dataset.load_sidecar(path)
    except (DataError, OSError, ValueError):
        return origin
    if meta.get("kind") not in ("frd", "spectra"):
        return origin
    stage, created = meta.get("stage"), meta.get("created")
    origin["stage"] = stage if isinstance(stage, str) else None
    origin["kind"] = meta["kind"]
    if isinstance(created, (int, float)) and not isinstance(created, bool):
        origin["created"] = created
    origin["sha256"] = meta.get(dataset.DIGEST_KEY)
    return origin


def design_provenance(frd_paths: Sequence[Path | str], spectra_path: Path | str) -> dict:
    """The ``provenance`` field of a design result made from these files (see the module docstring)."""
    frd = [dataset_origin(p) for p in frd_paths]
    spectra = dataset_origin(spectra_path)
    stages = sorted({o["stage"] for o in [*frd, spectra] if o["stage"] is not None})
    return {"frd": frd, "spectra": spectra, "stages": stages}


def design_mismatches(design: dict, stage_id: str, stage_axes: Sequence[str]) -> list[str]:
    """Why design result ``design`` was not made for stage ``stage_id`` with axes ``stage_axes``:
    another axis set (its ``axes``), or data of other stages only (its ``provenance.stages``; a
    robust design made from several stages is made for each of them). Empty if it was."""
    out = []
    axes = design.get("axes")
    if isinstance(axes, list) and set(axes) != set(stage_axes):
        out.append(f"the design was made for axes {axes}, this stage has {list(stage_axes)}")
    provenance = design.get("provenance")
    stages = provenance.get("stages") if isinstance(provenance, dict) else None
    if isinstance(stages, list) and stages and stage_id not in stages:
        names = ", ".join(str(s) for s in stages)
        out.append(f"the design was made from data of stage {names}, this is stage {stage_id}")
    return out
