"""Shared validation and file-format plumbing for the FRD and spectra containers.

Both containers store one frequency grid (Hz) and one complex array whose last two axes are
named channels. They are saved as ``.npz`` (the keys of ARCHITECTURE.md), MATLAB ``.mat``
(the same variable names) or CSV (a header row naming every column, see ``write_csv``).
"""

from __future__ import annotations

import array
import csv
import io
import math
import os
import re
import struct
import zipfile
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
from stagehil.axes import AXES
from stagehil.safefile import (  # noqa: F401  (write_json_atomic, unwritable_reason: re-exported)
    unreadable_reason,
    unwritable_reason,
    write_atomic,
    write_json_atomic,
    write_text_atomic,
)

FORMATS = (".npz", ".mat", ".csv")
MAX_INPUT_BYTES_ENV = "STAGEHIL_MAX_INPUT_BYTES"
DEFAULT_MAX_INPUT_BYTES = 256 << 20  # 256 MiB of array data per file (a 6-DOF FRD of 1e5 lines: 58 MB)
MAX_NAME_LENGTH = 64  # channel and region names are labels
REAL_KINDS = "iuf"  # numpy dtype kinds accepted for frequencies: no bool, no timedelta, no strings
NUMERIC_KINDS = "iufc"  # ... and for responses and spectra
CSV_BYTES_PER_VALUE = 4  # a CSV may be at most max_input_bytes / 4 long: parsing costs more per byte


class DataError(ValueError):
    """Invalid FRD / spectra data; the message names the source, the key and the offending index."""


def check_frequency_grid(freq_hz: np.ndarray, source: str, key: str = "freq_hz") -> np.ndarray:
    """Return ``freq_hz`` as a read-only float64 (n_f,) array, or raise naming the first bad index."""
    freq = np.asarray(freq_hz)
    if freq.ndim != 1:
        raise DataError(f"{source}: '{key}' must be 1-D (n_f,), got shape {freq.shape}")
    if freq.size == 0:
        raise DataError(f"{source}: '{key}' is empty")
    if freq.dtype.kind not in REAL_KINDS:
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
        if any(ord(ch) < 0x20 or ord(ch) == 0x7F for ch in name) or len(name) > MAX_NAME_LENGTH:
            raise DataError(
                f"{source}: '{key}' has a name with a control character or longer than "
                f"{MAX_NAME_LENGTH} characters at index {i}: {name[:40]!r}"
            )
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
    if arr.dtype.kind not in NUMERIC_KINDS:
        raise DataError(
            f"{source}: '{key}' must be numeric (integer, real or complex), got dtype {arr.dtype}"
        )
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


def max_input_bytes() -> int:
    """The cap on the uncompressed bytes a reader loads from one data file: ``$STAGEHIL_MAX_INPUT_BYTES``
    (an integer number of bytes) or ``DEFAULT_MAX_INPUT_BYTES`` (256 MiB)."""
    raw = os.environ.get(MAX_INPUT_BYTES_ENV)
    if raw is None or not raw.strip():
        return DEFAULT_MAX_INPUT_BYTES
    try:
        value = int(raw)
    except ValueError:
        value = 0
    if value <= 0:
        raise DataError(f"${MAX_INPUT_BYTES_ENV} must be a positive integer number of bytes, got {raw!r}")
    return value


def _too_large(path: Path, what: str, size: int, cap: int) -> DataError:
    return DataError(
        f"{path}: {what} is {size} bytes uncompressed, more than the limit of {cap} bytes "
        f"(set ${MAX_INPUT_BYTES_ENV} to raise it); refused before reading"
    )


def read_arrays(
    path: Path, keys: Sequence[str], max_bytes: int | None = None, numeric: Sequence[str] = ()
) -> dict[str, np.ndarray]:
    """Read ``keys`` from a ``.npz`` or ``.mat`` file; every failure is a DataError naming file and key.

    At most ``max_bytes`` (default ``max_input_bytes()``) are decompressed: the sizes the file
    declares are checked before any array is read, so a decompression bomb is refused at once."""
    path = Path(path)
    if (reason := unreadable_reason(path)) is not None:
        raise DataError(reason)
    cap = max_input_bytes() if max_bytes is None else max_bytes
    if suffix_of(path) == ".npz":
        return _read_npz(path, keys, cap)
    return _read_mat(path, keys, cap, numeric)


def _missing(path: Path, keys: Sequence[str], found: Sequence[str]) -> None:
    missing = [k for k in keys if k not in found]
    if missing:
        raise DataError(f"{path}: missing key {missing[0]!r} (found {sorted(found)})")


def _check_npz_sizes(path: Path, keys: Sequence[str], cap: int) -> None:
    """Refuse members whose declared uncompressed size (zip header) or whose ``.npy`` header shape
    exceeds the cap, or whose header promises more data than the member holds."""
    try:
        zf = zipfile.ZipFile(path)
    except Exception as exc:
        raise DataError(f"{path}: not a valid .npz file ({_reason(exc)})") from None
    with zf:
        names = set(zf.namelist())
        total = 0
        for k in keys:
            # numpy's lookup: a member named exactly ``k`` first, then ``k.npy``
            member = k if k in names else f"{k}.npy" if f"{k}.npy" in names else None
            if member is None:
                continue  # reported as missing by the caller
            info = zf.getinfo(member)
            total += info.file_size
            if info.file_size > cap:
                raise _too_large(path, f"key {k!r}", info.file_size, cap)
            if total > cap:
                raise _too_large(path, f"the keys {list(keys)}", total, cap)
            try:
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                    else:
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            except Exception as exc:
                raise DataError(
                    f"{path}: key {k!r} cannot be read, the .npz file is damaged ({_reason(exc)})"
                ) from None
            declared = math.prod(shape) * dtype.itemsize
            if declared > info.file_size:
                raise DataError(
                    f"{path}: key {k!r} declares shape {shape} of {dtype} ({declared} bytes) but holds "
                    f"only {info.file_size} bytes: the .npz file is damaged"
                )


def _read_npz(path: Path, keys: Sequence[str], cap: int) -> dict[str, np.ndarray]:
    # A damaged archive can fail in many ways (BadZipFile, zlib.error, EOFError, ValueError,
    # NotImplementedError, OSError, ...), both when opening and when reading a member.
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic.startswith(b"\x93NUMPY"):
        raise DataError(f"{path}: not a valid .npz file (it is a single .npy array, not named arrays)")
    if not magic.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        raise DataError(f"{path}: not a valid .npz file (not a zip archive)")
    _check_npz_sizes(path, keys, cap)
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


NUMERIC_MAT_CLASSES = (
    "double",
    "single",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
)
_MAT_HEADER = 128
_MI_COMPRESSED = 15
_MAT_CELL_MAX = 10_000  # names are short cell arrays; scipy allocates a cell array before its data


def _mat_uncompressed_size(path: Path, cap: int) -> None:
    """Walk the top-level elements of a MAT v5 file and decompress every compressed one in bounded
    chunks, counting bytes: refuse once the total passes ``cap`` (before scipy inflates anything).
    Files that are not MAT v5 are left to scipy (which refuses them or reads them within their size)."""
    with open(path, "rb") as fh:
        head = fh.read(_MAT_HEADER)
        if len(head) < _MAT_HEADER or head[126:128] not in (b"IM", b"MI"):
            return
        order = "<" if head[126:128] == b"IM" else ">"
        total = 0
        while len(tag := fh.read(8)) == 8:
            mdtype, nbytes = struct.unpack(order + "II", tag)
            if mdtype >> 16:  # small data element: the data is inside the tag
                continue
            if mdtype != _MI_COMPRESSED:
                total += nbytes
                fh.seek(nbytes + (-nbytes % 8), os.SEEK_CUR)
            else:
                inflate, left = zlib.decompressobj(), nbytes
                try:
                    while left > 0 and (chunk := fh.read(min(left, 1 << 20))):
                        left -= len(chunk)
                        while chunk:
                            total += len(inflate.decompress(chunk, 1 << 22))
                            chunk = inflate.unconsumed_tail
                            if total > cap:
                                raise _too_large(path, "its data", total, cap)
                except zlib.error:
                    return  # damaged: scipy says so
            if total > cap:
                raise _too_large(path, "its data", total, cap)


def _check_mat_variables(path: Path, keys: Sequence[str], numeric: Sequence[str], cap: int) -> None:
    """Refuse, from the variable headers alone: too large a declared shape, a non-numeric class
    (e.g. MATLAB ``logical``) for the keys in ``numeric``, and huge cell arrays."""
    import scipy.io  # imported here: ~0.1 s, only .mat files need it

    try:
        listing = scipy.io.whosmat(path)
    except Exception:
        return  # damaged or not a MAT file: loadmat reports it
    for name, shape, cls in listing:
        if name not in keys:
            continue
        count = math.prod(shape)
        if count * 16 > cap:
            raise _too_large(path, f"variable {name!r} (shape {shape})", count * 16, cap)
        if name in numeric and cls not in NUMERIC_MAT_CLASSES:
            raise DataError(
                f"{path}: '{name}' must be numeric (a double or single array), got MATLAB class {cls!r}"
            )
        if cls == "cell" and count > _MAT_CELL_MAX:
            raise DataError(f"{path}: '{name}' is a cell array of {count} names; at most {_MAT_CELL_MAX}")


def _read_mat(path: Path, keys: Sequence[str], cap: int, numeric: Sequence[str]) -> dict[str, np.ndarray]:
    # scipy raises MatReadError, OSError, zlib.error, ValueError, TypeError, IndexError, ... on
    # damaged or non-MAT files; MATLAB v7.3 (HDF5) files raise NotImplementedError.
    _mat_uncompressed_size(path, cap)
    _check_mat_variables(path, keys, numeric, cap)
    import scipy.io

    try:
        raw = scipy.io.loadmat(path, squeeze_me=True, variable_names=list(keys))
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
    if arr.dtype.kind not in NUMERIC_KINDS:
        raise DataError(
            f"{source}: '{key}' must be numeric (integer, real or complex), got dtype {arr.dtype}"
        )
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


def write_arrays(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write arrays to ``.npz`` or ``.mat`` atomically (``safefile.write_atomic``); returns the sha256."""
    path = Path(path)
    buf = io.BytesIO()
    if suffix_of(path) == ".npz":
        np.savez(buf, **arrays)
    else:
        import scipy.io

        mat = {k: (np.array(v, dtype=object) if v.dtype.kind == "U" else v) for k, v in arrays.items()}
        scipy.io.savemat(buf, mat, do_compression=True)
    return write_atomic(path, buf.getvalue())


def write_csv(
    path: Path, freq_hz: np.ndarray, values: np.ndarray, rows: Sequence[str], cols: Sequence[str], sep: str
) -> str:
    """Write CSV: column ``freq_hz``, then ``<row><sep><col>:re`` and ``...:im`` per channel pair.

    Channel pairs are ordered row-major (rows outer, columns inner); ``values`` is (n_f, n_rows, n_cols).
    Written atomically; returns the sha256 of the file.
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
    buf = io.StringIO(newline="")
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows([repr(float(v)) for v in row] for row in table)
    return write_text_atomic(path, buf.getvalue())


def read_csv(path: Path, sep: str) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], tuple[str, ...]]:
    """Read the CSV written by ``write_csv``: returns (freq_hz, values (n_f, n_rows, n_cols), rows, cols).

    Errors name the file and, for the data, the 1-based line number (the header is line 1).
    """
    path = Path(path)
    if (reason := unreadable_reason(path)) is not None:
        raise DataError(reason)
    limit = max_input_bytes() // CSV_BYTES_PER_VALUE
    if path.stat().st_size > limit:
        raise DataError(
            f"{path}: the CSV file is {path.stat().st_size} bytes, more than the limit of {limit} bytes "
            f"(${MAX_INPUT_BYTES_ENV} / {CSV_BYTES_PER_VALUE}); refused before reading"
        )
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            records = _csv_lines(path, fh)
            first = next(records, None)
            if first is None:
                raise DataError(f"{path}: empty CSV file")
            header, rows, cols = _csv_header(path, first[1], sep)
            flat = array.array("d")  # 8 bytes per value, parsed row by row (bounded memory)
            for line, cells in records:
                _csv_row(path, line, cells, header, flat)
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a UTF-8 text CSV file ({exc})") from None
    if not flat:
        raise DataError(f"{path}: no data rows (only the header line)")
    table = np.frombuffer(flat, dtype=np.float64).reshape(-1, len(header))
    values = (table[:, 1::2] + 1j * table[:, 2::2]).reshape(table.shape[0], len(rows), len(cols))
    return table[:, 0].copy(), values, rows, cols


def _csv_header(path: Path, cells: list[str], sep: str) -> tuple[list[str], tuple[str, ...], tuple[str, ...]]:
    """The header's column names and the row and column channel names it declares."""
    header = [h.strip() for h in cells]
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
    return header, rows, cols


def _csv_row(path: Path, line: int, cells: list[str], header: list[str], out: array.array) -> None:
    """Append one data row's numbers to ``out``; refuse a ragged row or a cell that is not a plain
    finite decimal number, naming the line and the column."""
    if len(cells) != len(header):
        raise DataError(
            f"{path}: line {line} has {len(cells)} values, expected {len(header)} (one per header column)"
        )
    for j, cell in enumerate(cells):
        text = cell.strip(" \t\r\n")  # ASCII blanks only: no-break and other Unicode spaces are refused
        if not _DECIMAL.fullmatch(text):
            what = "not finite" if text.lower().lstrip("+-") in _NON_FINITE else "not a number"
            raise DataError(
                f"{path}: line {line}, column {j + 1} ({header[j]!r}): {what}: {cell!r} "
                f"(plain decimal numbers only, e.g. -1.25e-3)"
            )
        value = float(text)
        if not math.isfinite(value):
            raise DataError(
                f"{path}: line {line}, column {j + 1} ({header[j]!r}): not finite: {cell!r} "
                f"(overflows float64)"
            )
        out.append(value)


# a plain decimal number: no digit underscores, hex, inf/nan or other Python literal spellings
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_NON_FINITE = ("nan", "inf", "infinity")


def _csv_lines(path: Path, fh: TextIO) -> Iterator[tuple[int, list[str]]]:
    """Non-blank CSV records with the 1-based line number each starts on (a generator)."""
    reader = csv.reader(fh)
    start = 1
    try:
        for cells in reader:
            if any(c.strip() for c in cells):
                yield start, cells
            start = reader.line_num + 1
    except csv.Error as exc:
        raise DataError(f"{path}: line {reader.line_num}: malformed CSV ({exc})") from None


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
) -> str:
    """Write a container to ``.npz``, ``.mat`` or ``.csv`` (by suffix), atomically; returns the sha256.
    ``extra`` arrays (e.g. a spectra dataset's scan record) go into the ``.npz`` too and are refused
    for other formats."""
    path = Path(path)
    if extra and suffix_of(path) != ".npz":
        raise DataError(f"{path}: only a .npz file can hold {sorted(extra)}")
    if suffix_of(path) == ".csv":
        return write_csv(path, freq_hz, values, rows, cols, sep=layout.csv_sep)
    return write_arrays(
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
    data = read_arrays(
        path,
        ("freq_hz", layout.values_key, layout.rows_key, layout.cols_key),
        numeric=("freq_hz", layout.values_key),
    )
    freq = data["freq_hz"]
    if path.suffix.lower() == ".mat":  # MATLAB drops singleton dimensions: one line is a scalar
        freq = np.atleast_1d(freq)
    freq = check_frequency_grid(freq, src)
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
