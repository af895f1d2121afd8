"""Writing files safely, checking output paths up front, and reading untrusted text within bounds.

Every file the product writes goes through ``write_atomic``: the bytes go to a new temporary file
in the target directory, created with a random name and ``O_CREAT | O_EXCL | O_NOFOLLOW``
(``tempfile.mkstemp``), so nothing planted at a predictable name (a symlink, a FIFO) is followed
or reused; it is fsync'ed, made ``0o644`` and renamed over the target with ``os.replace`` (which
replaces a symlink at the target itself, never its target). A kill at any moment leaves either the
old file or the new one, plus at most a stray ``.stagehil-*.tmp``. The temporary name has a fixed
length (``TEMP_NAME_LENGTH``), so any target name the filesystem allows can be written.

Untrusted text inputs (TOML configs, JSON files and payloads) are refused above a size and a
nesting depth (``MAX_CONFIG_BYTES``, ``MAX_JSON_BYTES``, ``MAX_DEPTH``) with a message naming the
file; a ``RecursionError`` never escapes.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import stat
import tempfile
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

TEMP_PREFIX = ".stagehil-"
TEMP_SUFFIX = ".tmp"
TEMP_NAME_LENGTH = len(TEMP_PREFIX) + 8 + len(TEMP_SUFFIX)  # mkstemp's 8 random characters
FILE_MODE = 0o644
MAX_CONFIG_BYTES = 1 << 20  # 1 MiB: a design.toml is a few hundred bytes
MAX_JSON_BYTES = 64 << 20  # 64 MiB: a design result with a long iteration log is ~100 kB
MAX_DEPTH = 32  # nesting of tables/arrays/objects; our formats need 5


class InputLimitError(ValueError):
    """An untrusted input is too large, too deeply nested or not decodable; names the source."""


# --- writing --------------------------------------------------------------------------------------


def write_atomic(path: Path | str, data: bytes) -> str:
    """Write ``data`` to ``path`` atomically (see the module docstring); returns its sha256 (hex).

    Raises OSError (e.g. ``IsADirectoryError`` if ``path`` is a directory, ``ENOSPC``); the
    temporary file is removed on any failure and the previous ``path`` is left as it was.
    """
    path = Path(path)
    parent = path.parent
    try:
        fd, tmp = tempfile.mkstemp(prefix=TEMP_PREFIX, suffix=TEMP_SUFFIX, dir=parent)
    except OSError as exc:  # name the file asked for, not the temporary one
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_directory(parent)
    return hashlib.sha256(data).hexdigest()


def _fsync_directory(directory: Path) -> None:
    """Make the rename durable (best effort: not every filesystem lets a directory be fsync'ed)."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_text_atomic(path: Path | str, text: str) -> str:
    """``write_atomic`` of UTF-8 text; returns the sha256 of the bytes."""
    return write_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: Path | str, data: dict) -> str:
    """Write ``data`` as indented JSON (non-finite numbers as null) atomically; returns the sha256."""
    from stagehil.datafile import json_safe

    return write_text_atomic(path, json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")


def open_append(path: Path | str):
    """Open a log file for appending (created 0o644 if missing) without following a symlink planted
    at ``path`` (``O_NOFOLLOW``: OSError ELOOP instead). Returns a binary file object."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), FILE_MODE)
    return os.fdopen(fd, "ab")


def sha256_of(path: Path | str, chunk: int = 1 << 20) -> str:
    """sha256 (hex) of a file's contents, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


# --- output paths, checked before any work starts ----------------------------------------------


def _name_max(directory: Path) -> int:
    try:
        return int(os.pathconf(directory, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def _path_max(directory: Path) -> int:
    try:
        return int(os.pathconf(directory, "PC_PATH_MAX"))
    except (OSError, ValueError, AttributeError):
        return 4096


_CONTROL_CATEGORIES = ("Cc", "Zl", "Zp")  # C0, DEL, C1; line separator; paragraph separator


def control_character(text: str) -> str | None:
    """What makes ``text`` unfit for a name or a log line, or None: the first control character
    (C0, DEL, C1: newlines, NUL, NEL), Unicode line/paragraph separator (U+2028, U+2029) or lone
    surrogate (not UTF-8: ``"\\ud800"``, or a byte smuggled in as ``"\\udc80"``), with its index."""
    import unicodedata

    for i, c in enumerate(text):
        category = unicodedata.category(c)
        if category in _CONTROL_CATEGORIES:
            return f"a control character ({c!r} at index {i})"
        if category == "Cs":
            return f"a lone surrogate, not UTF-8 ({c!r} at index {i})"
    return None


def bad_name_reason(name: str) -> str | None:
    """Why ``name`` (one path component) is not a usable file name, or None: empty, ``.``/``..``,
    control characters (newlines, NUL, U+2028, ...: :func:`control_character`), lone surrogates or a
    path separator."""
    if not name or name in (".", ".."):
        return f"{name!r} is not a file name"
    bad = control_character(name)
    if bad:
        return f"the name {name!r} contains {bad}"
    if "/" in name:
        return f"the name {name!r} contains '/'"
    return None


def unwritable_reason(path: Path | str) -> str | None:
    """None if ``path`` can be written by ``write_atomic``, else why not (checked before a long
    computation): the name (control characters, longer than the filesystem allows), the directory
    (missing, not a directory, not writable: probed by creating a file, since ``os.access`` says yes
    to root also on read-only mounts), ``path`` itself an existing directory, the total length."""
    path = Path(path)
    name = path.name
    reason = bad_name_reason(name)
    if reason:
        return f"{path}: {reason}"
    parent = path.parent.resolve()
    if parent.exists() and not parent.is_dir():
        return f"{path}: {parent} is not a directory"
    if not parent.is_dir():
        return f"{path}: the directory {parent} does not exist"
    limit = _name_max(parent)
    if len(os.fsencode(name)) > limit:
        return (
            f"{path}: the file name is {len(os.fsencode(name))} bytes long; this filesystem allows "
            f"at most {limit}"
        )
    longest = len(os.fsencode(str(parent))) + 1 + max(len(os.fsencode(name)), TEMP_NAME_LENGTH)
    if longest >= _path_max(parent):
        return f"{path}: the path is {longest} bytes long; this system allows fewer than {_path_max(parent)}"
    if path.is_dir():
        return f"{path}: is a directory (give a file name)"
    try:
        mode = os.lstat(path).st_mode
    except OSError:
        mode = None
    if mode is not None and not (stat.S_ISREG(mode) or stat.S_ISLNK(mode)):
        return f"{path}: exists and is not a regular file ({_kind(mode)}); refused"
    try:
        with tempfile.NamedTemporaryFile(dir=parent, prefix=TEMP_PREFIX, suffix=TEMP_SUFFIX):
            pass
    except OSError as exc:
        return f"{path}: the directory {parent} is not writable ({exc.strerror})"
    return None


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a plain file"


def unreadable_reason(path: Path | str) -> str | None:
    """None if ``path`` is a regular file (after symlinks), else why it cannot be read as an input
    file (missing, a symlink loop, a name too long, a directory, a FIFO or a device: reading those
    could block or never end)."""
    try:
        st = os.stat(path)
    except OSError as exc:
        if exc.errno == errno.ENOENT:
            return f"{path}: no such file"
        return f"{path}: cannot be opened ({exc.strerror})"
    if not stat.S_ISREG(st.st_mode):
        return f"{path}: not a regular file ({_kind(st.st_mode)})"
    return None


def same_file_reason(out: Path | str, inputs: Iterable[tuple[str, Path | str]]) -> str | None:
    """None unless ``out`` is (by device and inode: also through symlinks and hard links) one of
    ``inputs`` (``(option, path)`` pairs); then why the command refuses."""
    try:
        st = os.stat(out)
    except OSError:
        return None  # does not exist yet (or cannot be stat'ed: unwritable_reason reports that)
    for option, path in inputs:
        try:
            other = os.stat(path)
        except OSError:
            continue
        if (st.st_dev, st.st_ino) == (other.st_dev, other.st_ino):
            return f"{out} is the same file as the input {option} {path}; choose another output"
    return None


# --- bounded reading of untrusted text -----------------------------------------------------------


def read_text_bounded(path: Path | str, max_bytes: int, what: str = "file") -> str:
    """The UTF-8 text of ``path`` (a leading byte-order mark dropped), refusing more than ``max_bytes``.

    Raises InputLimitError (too large, not UTF-8, not a regular file: a FIFO would block) or OSError."""
    path = Path(path)
    reason = unreadable_reason(path)
    if reason is not None and os.path.lexists(path):
        raise InputLimitError(reason)
    with open(path, "rb") as fh:
        raw = fh.read(max_bytes + 1)
    if len(raw) > max_bytes:
        raise InputLimitError(f"{path}: the {what} is larger than {max_bytes} bytes (the limit); refused")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputLimitError(f"{path}: not a UTF-8 text file ({exc})") from None


def nesting_depth(obj: Any) -> int:
    """Depth of nested dicts/lists (a scalar is 0), computed without recursion."""
    depth, stack = 0, [(obj, 0)]
    while stack:
        item, level = stack.pop()
        if isinstance(item, dict):
            children = item.values()
        elif isinstance(item, list | tuple):
            children = item
        else:
            depth = max(depth, level)
            continue
        depth = max(depth, level + 1)
        stack.extend((c, level + 1) for c in children)
    return depth


def _check_depth(obj: Any, source: str, max_depth: int) -> Any:
    if nesting_depth(obj) > max_depth:
        raise InputLimitError(f"{source}: nested more than {max_depth} levels deep; refused")
    return obj


def loads_json_bounded(text: str | bytes, source: str, max_depth: int = MAX_DEPTH) -> Any:
    """``json.loads`` that refuses non-standard constants (NaN, Infinity) and deep nesting.

    Raises InputLimitError for depth, ``json.JSONDecodeError`` (a ValueError) for bad syntax."""

    def constant(token: str) -> Any:
        raise json.JSONDecodeError(f"non-standard JSON constant {token}", str(token), 0)

    try:
        obj = json.loads(text, parse_constant=constant)
    except RecursionError:
        raise InputLimitError(f"{source}: nested too deeply to parse; refused") from None
    return _check_depth(obj, source, max_depth)


def load_json_file(path: Path | str, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_DEPTH) -> Any:
    """Read a JSON file within ``max_bytes`` and ``max_depth`` (errors: InputLimitError, OSError,
    json.JSONDecodeError)."""
    return loads_json_bounded(read_text_bounded(path, max_bytes, "JSON file"), str(path), max_depth)


def load_toml_file(path: Path | str, max_bytes: int = MAX_CONFIG_BYTES, max_depth: int = MAX_DEPTH) -> dict:
    """Parse a TOML file within ``max_bytes`` and ``max_depth``; a UTF-8 byte-order mark is accepted.

    Raises InputLimitError (size, depth, not UTF-8), ``tomllib.TOMLDecodeError``, OSError."""
    text = read_text_bounded(path, max_bytes, "TOML file")
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise InputLimitError(f"{path}: nested too deeply to parse; refused") from None
    return _check_depth(data, str(path), max_depth)
