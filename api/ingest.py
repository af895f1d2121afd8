"""Datasets entering the catalog: kind detection, validation with the library's readers, metadata.

The kind is told by the file itself: an FRD has the key ``response`` (CSV: channels
``<y>/<u>``), error spectra the key ``spectra`` (CSV: ``<y>@<region>``). The file is then read by
``FRD.load`` / ``Spectra.load``, whose DataError names the file, the key and the index.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import stat
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from stagehil.datafile import DataError, suffix_of
from stagehil.frd import FRD
from stagehil.spectra import Spectra


def detect_kind(path: Path) -> str:
    """``"frd"`` or ``"spectra"`` from the file's keys (or CSV header). A file too damaged to tell
    is handed to the FRD reader, whose error then names what is wrong with it."""
    suffix = suffix_of(path)
    names: list[str] = []
    try:
        if suffix == ".npz":
            with zipfile.ZipFile(path) as z:
                names = [n.removesuffix(".npy") for n in z.namelist()]
        elif suffix == ".mat":
            import scipy.io  # only for .mat uploads: it costs ~0.1 s of the service's start-up

            names = [entry[0] for entry in scipy.io.whosmat(path)]
        else:
            with open(path, newline="", encoding="utf-8-sig") as fh:
                header = next(csv.reader(fh), [])
            channels = [h.strip() for h in header[1:]]
            if channels and all("@" in c for c in channels):
                return "spectra"
            return "frd"
    except Exception:
        return "frd"
    if "response" in names:
        return "frd"
    if "spectra" in names:
        return "spectra"
    raise DataError(
        f"{path}: neither an FRD (key 'response') nor error spectra (key 'spectra'); "
        f"found keys {sorted(names)}"
    )


def read_dataset(path: Path, kind: str | None = None, source: str | None = None) -> FRD | Spectra:
    """Read and validate ``path`` (a regular file, not a link) as ``kind`` (detected if None);
    messages name ``source`` (default: the path) instead of the path."""
    where = source or str(path)
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):  # a planted symbolic link is not followed
            raise DataError(f"{where}: not a regular file")
    except OSError as exc:
        raise DataError(f"{where}: {exc.strerror or exc}") from None
    kind = kind or detect_kind(path)
    obj = named(FRD.load if kind == "frd" else Spectra.load, path, source)
    return obj if source is None else dataclasses.replace(obj, source=source)


def named(call: Callable[[Any], Any], path: Path | str, source: str | None) -> Any:
    """``call(path)``, a DataError it raises naming ``source`` instead of the path (None: as it is)."""
    try:
        return call(path)
    except DataError as exc:
        if source is None:
            raise
        raise DataError(str(exc).replace(str(path), source)) from None


def metadata(obj: FRD | Spectra) -> dict:
    """``{"axes", "grid": {"n_f", "f_min_hz", "f_max_hz"}, "regions"}`` of a dataset."""
    f = obj.freq_hz
    return {
        "axes": list(obj.outputs),
        "grid": {"n_f": int(f.size), "f_min_hz": float(f[0]), "f_max_hz": float(f[-1])},
        "regions": list(obj.regions) if isinstance(obj, Spectra) else None,
    }
