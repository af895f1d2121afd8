"""Shared validation and file-format plumbing for the FRD and spectra containers.

Both containers store one frequency grid (Hz) and one complex array whose last two axes are
named channels. They are saved as ``.npz`` (the keys of ARCHITECTURE.md), MATLAB ``.mat``
(the same variable names) or CSV (a header row naming every column, see ``write_csv``).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
import scipy.io
from stagehil.axes import AXES

FORMATS = (".npz", ".mat", ".csv")


class DataError(ValueError):
    """Invalid FRD / spectra data; the message names the source, the key and the offending index."""


def check_frequency_grid(freq_hz: np.ndarray, source: str, key: str = "freq_hz") -> np.ndarray:
    """Return ``freq_hz`` as a read-only float64 (n_f,) array, or raise naming the first bad index."""
    freq = np.asarray(freq_hz)
    if freq.ndim != 1:
        raise DataError(f"{source}: '{key}' must be 1-D (n_f,), got shape {freq.shape}")
    if freq.size == 0:
        raise DataError(f"{source}: '{key}' is empty")
    if not np.issubdtype(freq.dtype, np.number) or np.iscomplexobj(freq):
        raise DataError(f"{source}: '{key}' must be real numbers, got dtype {freq.dtype}")
    freq = freq.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(freq))
    if bad.size:
        raise DataError(f"{source}: '{key}' is not finite at index {bad[0]} (value {freq[bad[0]]})")
    if freq[0] < 0.0:
        raise DataError(f"{source}: '{key}' is negative at index 0 (value {freq[0]})")
    step = np.diff(freq)
    dup = np.flatnonzero(step == 0.0)
    if dup.size:
        raise DataError(
            f"{source}: '{key}' has a duplicate frequency {freq[dup[0]]} Hz at index {dup[0] + 1}"
        )
    dec = np.flatnonzero(step < 0.0)
    if dec.size:
        i = dec[0] + 1
        raise DataError(
            f"{source}: '{key}' is not increasing at index {i} ({freq[i - 1]} Hz then {freq[i]} Hz)"
        )
    freq.setflags(write=False)
    return freq


def check_names(names: Sequence[str], source: str, key: str, *, axes_only: bool = True) -> tuple[str, ...]:
    """Return channel names as a tuple; refuse duplicates and (if ``axes_only``) names not in AXES."""
    if isinstance(names, str):
        raise DataError(f"{source}: '{key}' must be a list of names, got the string {names!r}")
    out = tuple(str(n).strip() for n in np.asarray(names, dtype=object).ravel())
    if not out:
        raise DataError(f"{source}: '{key}' is empty (at least one name is needed)")
    seen: dict[str, int] = {}
    for i, name in enumerate(out):
        if name in seen:
            raise DataError(
                f"{source}: '{key}' has duplicate name {name!r} at index {i} (first at {seen[name]})"
            )
        seen[name] = i
        if axes_only and name not in AXES:
            raise DataError(f"{source}: '{key}' has unknown axis name {name!r} at index {i}; known: {AXES}")
        if not name:
            raise DataError(f"{source}: '{key}' has an empty name at index {i}")
    return out


def check_complex_array(
    values: np.ndarray, source: str, key: str, shape: tuple[int, int, int], dims: str
) -> np.ndarray:
    """Return a read-only complex128 copy of ``values`` with exactly ``shape``; refuse NaN/Inf."""
    arr = np.asarray(values)
    if arr.ndim != 3:
        raise DataError(f"{source}: '{key}' must be 3-D {dims}, got shape {arr.shape}")
    if arr.shape != shape:
        raise DataError(f"{source}: '{key}' has shape {arr.shape}, expected {dims} = {shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise DataError(f"{source}: '{key}' must be numeric, got dtype {arr.dtype}")
    arr = np.array(arr, dtype=np.complex128)
    bad = np.argwhere(~np.isfinite(arr))
    if bad.size:
        idx = tuple(int(i) for i in bad[0])
        raise DataError(f"{source}: '{key}' is not finite (NaN/Inf) at index {idx} (value {arr[idx]})")
    arr.setflags(write=False)
    return arr


def suffix_of(path: Path) -> str:
    """Return the lower-case file suffix, refusing unknown formats."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise DataError(f"{path}: unknown format {suffix!r}; use one of {FORMATS}")
    return suffix


def read_arrays(path: Path, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """Read ``keys`` from a ``.npz`` or ``.mat`` file; every failure is a DataError naming file and key."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    if suffix_of(path) == ".npz":
        return _read_npz(path, keys)
    return _read_mat(path, keys)


def _missing(path: Path, keys: Sequence[str], found: Sequence[str]) -> None:
    missing = [k for k in keys if k not in found]
    if missing:
        raise DataError(f"{path}: missing key {missing[0]!r} (found {sorted(found)})")


def _read_npz(path: Path, keys: Sequence[str]) -> dict[str, np.ndarray]:
    # A damaged archive can fail in many ways (BadZipFile, zlib.error, EOFError, ValueError,
    # NotImplementedError, OSError, ...), both when opening and when reading a member.
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic.startswith(b"\x93NUMPY"):
        raise DataError(f"{path}: not a valid .npz file (it is a single .npy array, not named arrays)")
    if not magic.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        raise DataError(f"{path}: not a valid .npz file (not a zip archive)")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise DataError(f"{path}: not a valid .npz file ({_reason(exc)})") from None
    with data:
        _missing(path, keys, data.files)
        out = {}
        for k in keys:
            try:
                out[k] = data[k]
            except Exception as exc:
                if isinstance(exc, ValueError) and "allow_pickle" in str(exc):
                    raise DataError(
                        f"{path}: key {k!r} holds Python objects (save names as a string array, "
                        f"numbers as a numeric array)"
                    ) from None
                raise DataError(
                    f"{path}: key {k!r} cannot be read, the .npz file is damaged ({_reason(exc)})"
                ) from None
    return out


def _read_mat(path: Path, keys: Sequence[str]) -> dict[str, np.ndarray]:
    # scipy raises MatReadError, OSError, zlib.error, ValueError, TypeError, IndexError, ... on
    # damaged or non-MAT files; MATLAB v7.3 (HDF5) files raise NotImplementedError.
    try:
        raw = scipy.io.loadmat(path, squeeze_me=True)
    except Exception as exc:
        if isinstance(exc, NotImplementedError) and "v7.3" in str(exc):
            raise DataError(
                f"{path}: MATLAB v7.3 (HDF5) .mat files are not supported; save with -v7 (or -v6)"
            ) from None
        raise DataError(f"{path}: not a valid .mat file ({_reason(exc)})") from None
    raw = {k: v for k, v in raw.items() if not k.startswith("__")}
    _missing(path, keys, list(raw))
    return {k: np.asarray(raw[k]) for k in keys}


def _reason(exc: Exception) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def mat_array(
    values: np.ndarray, source: str, key: str, shape: tuple[int, int, int], dims: str
) -> np.ndarray:
    """Undo MATLAB's / ``squeeze_me``'s dropping of singleton dimensions of a (n_f, n_a, n_b) array.

    ``shape`` is the expected ``(n_f, n_a, n_b)`` (from the frequency grid and the name lists) and
    ``dims`` its names, e.g. ``"(n_f, n_y, n_u)"``. Arrays that are already 3-D are returned as they
    are (``check_complex_array`` reports a wrong shape); a squeezed array must hold exactly
    ``n_f * n_a * n_b`` numbers, else DataError names the file and the key.
    """
    arr = np.asarray(values)
    if arr.ndim >= 3:
        return arr
    if not np.issubdtype(arr.dtype, np.number):
        raise DataError(f"{source}: '{key}' must be numeric, got dtype {arr.dtype}")
    n = int(np.prod(shape))
    if arr.size != n:
        raise DataError(
            f"{source}: '{key}' has {arr.size} values (shape {arr.shape} as read); expected "
            f"{dims} = {shape}, i.e. {n} values"
        )
    return arr.reshape(shape)


def names_from_mat(value: np.ndarray) -> list[str]:
    """MATLAB cell arrays / char matrices of names -> list of str."""
    arr = np.atleast_1d(np.asarray(value, dtype=object))
    return [str(v).strip() for v in arr.ravel()]


def write_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write arrays to ``.npz`` or ``.mat`` atomically (temp file, then rename)."""
    path = Path(path)
    suffix = suffix_of(path)
    tmp = path.with_name(f".{path.name}.tmp{suffix}")
    if suffix == ".npz":
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    else:
        mat = {k: (np.array(v, dtype=object) if v.dtype.kind == "U" else v) for k, v in arrays.items()}
        scipy.io.savemat(tmp, mat, do_compression=True)
    tmp.replace(path)


def write_csv(
    path: Path, freq_hz: np.ndarray, values: np.ndarray, rows: Sequence[str], cols: Sequence[str], sep: str
) -> None:
    """Write CSV: column ``freq_hz``, then ``<row><sep><col>:re`` and ``...:im`` per channel pair.

    Channel pairs are ordered row-major (rows outer, columns inner); ``values`` is (n_f, n_rows, n_cols).
    """
    header = ["freq_hz"]
    for r in rows:
        for c in cols:
            header += [f"{r}{sep}{c}:re", f"{r}{sep}{c}:im"]
    flat = values.reshape(values.shape[0], -1)
    table = np.empty((values.shape[0], 1 + 2 * flat.shape[1]))
    table[:, 0] = freq_hz
    table[:, 1::2] = flat.real
    table[:, 2::2] = flat.imag
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        writer.writerows([repr(float(v)) for v in row] for row in table)
    tmp.replace(path)


def read_csv(path: Path, sep: str) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], tuple[str, ...]]:
    """Read the CSV written by ``write_csv``: returns (freq_hz, values (n_f, n_rows, n_cols), rows, cols).

    Errors name the file and, for the data, the 1-based line number (the header is line 1).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            lines = _csv_lines(path, fh)
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a UTF-8 text CSV file ({exc})") from None
    if not lines:
        raise DataError(f"{path}: empty CSV file")
    header = [h.strip() for h in lines[0][1]]
    body = lines[1:]
    if not header or header[0] != "freq_hz":
        raise DataError(f"{path}: first CSV column must be 'freq_hz', got {header[:1]}")
    if len(header) < 3 or (len(header) - 1) % 2:
        raise DataError(f"{path}: expected freq_hz then re/im column pairs, got {len(header)} columns")
    pairs: list[tuple[str, str]] = []
    for j in range(1, len(header), 2):
        re_name, im_name = header[j], header[j + 1]
        if not (re_name.endswith(":re") and im_name == re_name[:-3] + ":im"):
            raise DataError(
                f"{path}: CSV columns {j} and {j + 1} must be '<channel>:re', '<channel>:im', "
                f"got {re_name!r}, {im_name!r}"
            )
        channel = re_name[:-3]
        if sep not in channel:
            raise DataError(f"{path}: CSV column {j} {channel!r} must be '<row>{sep}<column>'")
        row, col = channel.split(sep, 1)
        pairs.append((row, col))
    rows = tuple(dict.fromkeys(p[0] for p in pairs))
    cols = tuple(dict.fromkeys(p[1] for p in pairs))
    expected = [(r, c) for r in rows for c in cols]
    if pairs != expected:
        raise DataError(f"{path}: CSV channel columns must be row-major over {rows} x {cols}")
    if not body:
        raise DataError(f"{path}: no data rows (only the header line)")
    table = np.empty((len(body), len(header)), dtype=np.float64)
    for i, (line, cells) in enumerate(body):
        if len(cells) != len(header):
            raise DataError(
                f"{path}: line {line} has {len(cells)} values, expected {len(header)} (one per header column)"
            )
        for j, cell in enumerate(cells):
            try:
                table[i, j] = float(cell)
            except ValueError:
                raise DataError(
                    f"{path}: line {line}, column {j + 1} ({header[j]!r}): not a number: {cell!r}"
                ) from None
            if not np.isfinite(table[i, j]):
                raise DataError(f"{path}: line {line}, column {j + 1} ({header[j]!r}): not finite: {cell!r}")
    values = (table[:, 1::2] + 1j * table[:, 2::2]).reshape(len(body), len(rows), len(cols))
    return table[:, 0], values, rows, cols


def _csv_lines(path: Path, fh: TextIO) -> list[tuple[int, list[str]]]:
    """Non-blank CSV records with the 1-based line number each starts on."""
    reader = csv.reader(fh)
    out: list[tuple[int, list[str]]] = []
    start = 1
    try:
        for cells in reader:
            if any(c.strip() for c in cells):
                out.append((start, cells))
            start = reader.line_num + 1
    except csv.Error as exc:
        raise DataError(f"{path}: line {reader.line_num}: malformed CSV ({exc})") from None
    return out


def write_json_atomic(path: Path, data: dict) -> None:
    """Write ``data`` as JSON via a temporary file and rename, so a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


@dataclass(frozen=True)
class FileLayout:
    """How a (frequency grid, (n_f, n_rows, n_cols) complex array, row names, column names) container
    maps onto the file formats: the array's key, the two name keys, the CSV channel separator."""

    values_key: str
    rows_key: str
    cols_key: str
    csv_sep: str
    dims: str  # e.g. "(n_f, n_y, n_u)", for messages
    cols_are_axes: bool = True


def save_container(
    path: Path | str,
    layout: FileLayout,
    freq_hz: np.ndarray,
    values: np.ndarray,
    rows: Sequence[str],
    cols: Sequence[str],
    extra: dict[str, np.ndarray] | None = None,
) -> None:
    """Write a container to ``.npz``, ``.mat`` or ``.csv`` (by suffix), atomically; ``extra`` arrays
    (e.g. a spectra dataset's scan record) go into the ``.npz`` too and are refused for other formats."""
    path = Path(path)
    if extra and suffix_of(path) != ".npz":
        raise DataError(f"{path}: only a .npz file can hold {sorted(extra)}")
    if suffix_of(path) == ".csv":
        write_csv(path, freq_hz, values, rows, cols, sep=layout.csv_sep)
        return
    write_arrays(
        path,
        {
            "freq_hz": freq_hz,
            layout.values_key: values,
            layout.rows_key: np.array(rows),
            layout.cols_key: np.array(cols),
            **(extra or {}),
        },
    )


def load_container(path: Path | str, layout: FileLayout) -> tuple[np.ndarray, np.ndarray, tuple, tuple, str]:
    """Read ``(freq_hz, values, rows, cols, source)`` from ``.npz``, ``.mat`` or ``.csv``; grid, names and
    (for MATLAB's squeezed arrays) the shape are checked here, the rest by the container."""
    path = Path(path)
    src = str(path)
    if suffix_of(path) == ".csv":
        freq, values, rows, cols = read_csv(path, sep=layout.csv_sep)
        return freq, values, rows, cols, src
    data = read_arrays(path, ("freq_hz", layout.values_key, layout.rows_key, layout.cols_key))
    freq = check_frequency_grid(np.atleast_1d(data["freq_hz"]), src)
    rows = check_names(names_from_mat(data[layout.rows_key]), src, layout.rows_key)
    cols = check_names(
        names_from_mat(data[layout.cols_key]), src, layout.cols_key, axes_only=layout.cols_are_axes
    )
    values = data[layout.values_key]
    if path.suffix.lower() == ".mat":  # MATLAB drops singleton dimensions
        values = mat_array(values, src, layout.values_key, (freq.size, len(rows), len(cols)), layout.dims)
    return freq, values, rows, cols, src


def json_safe(obj: object) -> object:
    """``obj`` with non-finite floats replaced by None and numpy scalars/arrays made plain, so that
    ``json.dumps`` writes valid JSON (it would write ``NaN``/``Infinity`` otherwise)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def unwritable_reason(path: Path) -> str | None:
    """None if ``path`` can be written, else why not (checked before a long computation)."""
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        return f"{path}: the directory {parent} does not exist"
    if not os.access(parent, os.W_OK):
        return f"{path}: the directory {parent} is not writable"
    return None
