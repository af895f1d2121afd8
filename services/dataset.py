"""A measured dataset: ``<name>.npz`` (an FRD or spectra file) plus its ``<name>.json`` sidecar
(how it was measured), published as one unit.

Publication order: the ``.npz`` is written atomically first, then the sidecar, which carries the
sha256 of the ``.npz`` it describes (``npz_sha256``), atomically last. A kill at any moment leaves
one of: nothing new; a new ``.npz`` without a sidecar (or with the previous one, when overwriting);
or both, consistent. Readers (``load_sidecar``, and ``stagehil design`` for every input file that
has a sidecar: ``check_sidecar``) compare the digest and refuse a mismatch or a missing sidecar
with a message saying what happened, so a dataset is never attributed to another measurement.
"""

from __future__ import annotations

import time
from pathlib import Path

from stagehil.datafile import DataError
from stagehil.safefile import (
    InputLimitError,
    bad_name_reason,
    load_json_file,
    sha256_of,
    write_json_atomic,
)

DIGEST_KEY = "npz_sha256"
MAX_NAME_BYTES = 255 - len(".json")  # portable NAME_MAX (255) with the longer suffix, of the sidecar


def sidecar_path(npz: Path | str) -> Path:
    """``<name>.json`` beside ``<name>.npz``."""
    return Path(npz).with_suffix(".json")


def dataset_name_reason(name: object) -> str | None:
    """Why ``name`` cannot name a dataset (``<name>.npz`` + ``<name>.json``), or None: not a string,
    empty, a path (``/``, ``\\``), a leading ``.``, control characters (newlines, NUL), or longer
    than ``MAX_NAME_BYTES`` bytes in UTF-8."""
    if not isinstance(name, str):
        return f"dataset name must be a string, got {type(name).__name__}"
    if not name or "/" in name or "\\" in name or name.startswith("."):
        return f"invalid dataset name {name!r}: a plain file name, no '/', '\\' or leading '.'"
    reason = bad_name_reason(name)
    if reason:
        return f"invalid dataset name: {reason}"
    size = len(name.encode("utf-8", "surrogatepass"))
    if size > MAX_NAME_BYTES:
        return f"invalid dataset name {name[:40]!r}...: {size} bytes long, at most {MAX_NAME_BYTES}"
    return None


def publish_dataset(directory: Path | str, name: str, obj, sidecar: dict, extra: dict | None = None) -> Path:
    """Write ``<directory>/<name>.npz`` (``obj.save``: an FRD or Spectra; ``extra`` arrays beside, e.g.
    a spectra's scan record) and then its sidecar with the npz digest; returns the npz path. Raises
    ValueError for a bad name, OSError on write errors."""
    reason = dataset_name_reason(name)
    if reason:
        raise ValueError(reason)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.npz"
    digest = obj.save(path) if extra is None else obj.save(path, extra=extra)
    write_json_atomic(
        sidecar_path(path), {**sidecar, "file": path.name, DIGEST_KEY: digest, "created": time.time()}
    )
    return path


def _read_sidecar(npz: Path) -> dict | None:
    side = sidecar_path(npz)
    if not side.is_file():
        return None
    try:
        data = load_json_file(side)
    except (OSError, ValueError, InputLimitError) as exc:
        raise DataError(f"{side}: the sidecar of {npz} cannot be read ({exc})") from None
    return data if isinstance(data, dict) else None


def _verify(npz: Path, data: dict) -> None:
    side = sidecar_path(npz)
    expected = data.get(DIGEST_KEY)
    if not isinstance(expected, str):
        raise DataError(f"{side}: no {DIGEST_KEY!r}: not the sidecar of a stagehil dataset")
    actual = sha256_of(npz)
    if actual != expected:
        raise DataError(
            f"{npz} does not match its sidecar {side} (sha256 {actual[:12]}... vs {expected[:12]}... "
            f"recorded): the dataset was replaced without its sidecar (an interrupted write?); "
            f"measure it again, or remove {side.name} to use {npz.name} as a plain file"
        )


def check_sidecar(path: Path | str) -> None:
    """For an input file ``path``: if it is a ``.npz`` whose sidecar is a stagehil dataset sidecar
    (it has ``npz_sha256``), refuse (DataError) a digest mismatch; other files pass unchanged."""
    path = Path(path)
    if path.suffix.lower() != ".npz" or not path.is_file():
        return
    data = _read_sidecar(path)
    if data is not None and DIGEST_KEY in data:
        _verify(path, data)


def load_sidecar(path: Path | str) -> dict:
    """The verified sidecar of the dataset ``path`` (DataError if missing, unreadable or mismatched)."""
    path = Path(path)
    data = _read_sidecar(path)
    if data is None:
        raise DataError(
            f"{path}: no sidecar {sidecar_path(path).name} (the dataset was not published completely)"
        )
    _verify(path, data)
    return data


def dataset_exists(directory: Path | str, name: str) -> bool:
    """True if either file of dataset ``name`` exists in ``directory`` (also a dangling symlink)."""
    d = Path(directory)
    return any(p.exists() or p.is_symlink() for p in (d / f"{name}.npz", d / f"{name}.json"))
