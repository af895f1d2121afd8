"""Where data and designs come from: the ``provenance`` of a design result (``stagehil.design/1``).

A measured dataset has a JSON sidecar beside it (``<name>.json``, see ``stagehil.measure.campaign``)
naming the stage it was measured on. A design made from such files records, in its result's
``provenance`` field::

    {"frd": [{"file": "frd.npz", "stage": "s1", "kind": "frd", "created": 1.8e9}, ...],
     "spectra": {"file": "scan.npz", "stage": "s1", "kind": "spectra", "created": 1.8e9},
     "stages": ["s1"]}

``stage`` is null for a file without a (valid) sidecar, e.g. data from elsewhere; ``stages`` lists
the distinct stage ids found. A stage refuses a design whose ``stages`` name another stage.
Sidecars are read as data only (a regular file of at most 1 MB beside the dataset).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

MAX_SIDECAR_BYTES = 1 << 20


def dataset_origin(path: Path | str) -> dict:
    """``{"file", "stage", "kind", "created"}`` of a dataset file, from its sidecar if it has one."""
    path = Path(path)
    origin: dict = {"file": path.name, "stage": None, "kind": None, "created": None}
    sidecar = path.with_suffix(".json")
    try:
        if sidecar.is_symlink() or not sidecar.is_file() or sidecar.stat().st_size > MAX_SIDECAR_BYTES:
            return origin
        meta = json.loads(sidecar.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return origin
    if not isinstance(meta, dict) or meta.get("kind") not in ("frd", "spectra"):
        return origin
    stage, created = meta.get("stage"), meta.get("created")
    origin["stage"] = stage if isinstance(stage, str) else None
    origin["kind"] = meta["kind"]
    if isinstance(created, (int, float)) and not isinstance(created, bool):
        origin["created"] = created
    return origin


def design_provenance(frd_paths: Sequence[Path | str], spectra_path: Path | str) -> dict:
    """The ``provenance`` field of a design result made from these files (see the module docstring)."""
    frd = [dataset_origin(p) for p in frd_paths]
    spectra = dataset_origin(spectra_path)
    stages = sorted({o["stage"] for o in [*frd, spectra] if o["stage"] is not None})
    return {"frd": frd, "spectra": spectra, "stages": stages}
