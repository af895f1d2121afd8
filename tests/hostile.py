"""A generator of hostile inputs for ``stagehil design``: corrupted, hostile and extreme data files,
configs and paths (issue 12), and an in-process runner that checks each outcome.

Every case writes its files into a fresh directory, runs ``stagehil design`` through
``stagehil.cli.main`` (in-process: no interpreter start per case) and is judged:

- no exception escapes (a traceback would be a bug), and the exit code is one the case allows
  (bad input: 2, naming what is wrong; accepted input: 0 or 1 with a ``stagehil.design/1`` JSON);
- a refusal's message starts with ``stagehil design: error:`` and contains the case's fragment
  (the offending file, key or cause);
- post-conditions: planted symlink targets and inputs are unchanged, no temporary file is left;
- it finishes within ``HANG_S`` seconds (checked after the fact: the runner never kills a case).

``tests/test_hostile_sweep.py`` runs a sample in CI; ``benchmarks/hostile_sweep.py`` runs all of
them and prints the tally with the process's peak memory.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
import time
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.io

HANG_S = 60.0
REFUSED = frozenset({2})
ACCEPTED = frozenset({0, 1})
ANY = frozenset({0, 1, 2})
AX2 = ("x", "theta_y")


@dataclass
class Run:
    """One invocation: the design's arguments, plus a post-condition returning a problem or None."""

    frd: list[Path]
    spectra: Path
    config: Path
    out: Path
    check: Callable[[], str | None] | None = None


@dataclass(frozen=True)
class Case:
    name: str
    category: str
    setup: Callable[[Path, Base], Run]
    expect: frozenset[int] = REFUSED
    fragment: str | None = None  # must appear in stderr when refused


@dataclass
class Outcome:
    case: Case
    code: int | None
    stderr: str
    seconds: float
    problem: str | None = None


@dataclass
class Base:
    """The README example's data, as arrays (to be broken) and as file bytes."""

    frd: dict[str, np.ndarray]
    spectra: dict[str, np.ndarray]
    config: str
    frd_npz: bytes = field(repr=False, default=b"")
    spectra_npz: bytes = field(repr=False, default=b"")

    @classmethod
    def build(cls) -> Base:
        from stagehil.examples import EXAMPLE_CONFIG, example_data

        frd, spectra = example_data()
        f = {
            "freq_hz": frd.freq_hz,
            "response": np.array(frd.response),
            "outputs": np.array(AX2),
            "inputs": np.array(AX2),
        }
        s = {
            "freq_hz": spectra.freq_hz,
            "spectra": np.array(spectra.spectra),
            "outputs": np.array(AX2),
            "regions": np.array(spectra.regions),
        }
        return cls(f, s, EXAMPLE_CONFIG, _npz_bytes(f), _npz_bytes(s))


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _default(d: Path, base: Base) -> Run:
    (d / "frd.npz").write_bytes(base.frd_npz)
    (d / "spectra.npz").write_bytes(base.spectra_npz)
    (d / "design.toml").write_text(base.config)
    return Run([d / "frd.npz"], d / "spectra.npz", d / "design.toml", d / "result.json")


# --- builders ---------------------------------------------------------------------------------------


def frd_arrays(mutate: Callable[[dict], None], name: str = "frd.npz") -> Callable[[Path, Base], Run]:
    """Case setup: the FRD's arrays changed by ``mutate`` (in place), saved raw (no validation)."""

    def setup(d: Path, base: Base) -> Run:
        run = _default(d, base)
        arrays = {k: np.array(v) for k, v in base.frd.items()}
        mutate(arrays)
        run.frd = [d / name]
        _save_raw(d / name, arrays)
        return run

    return setup


def spectra_arrays(mutate: Callable[[dict], None], name: str = "spectra.npz") -> Callable[[Path, Base], Run]:
    def setup(d: Path, base: Base) -> Run:
        run = _default(d, base)
        arrays = {k: np.array(v) for k, v in base.spectra.items()}
        mutate(arrays)
        run.spectra = d / name
        _save_raw(d / name, arrays)
        return run

    return setup


def _save_raw(path: Path, arrays: dict) -> None:
    if path.suffix == ".mat":
        scipy.io.savemat(
            path,
            {
                k: np.array(v, dtype=object) if np.asarray(v).dtype.kind == "U" else v
                for k, v in arrays.items()
            },
        )
    elif path.suffix == ".csv":
        from stagehil.datafile import write_csv

        write_csv(path, arrays["freq_hz"], arrays["response"], AX2, AX2, "/")
    else:
        np.savez(path, **arrays)


def frd_bytes(make: Callable[[bytes], bytes], name: str = "frd.npz") -> Callable[[Path, Base], Run]:
    """Case setup: the FRD file's bytes replaced by ``make(original npz bytes)``."""

    def setup(d: Path, base: Base) -> Run:
        run = _default(d, base)
        (d / name).write_bytes(make(base.frd_npz))
        run.frd = [d / name]
        run.check = _unchanged_or_refused(d / name)
        return run

    return setup


def _unchanged_or_refused(path: Path) -> Callable[[], str | None]:
    """Post-condition of a corrupted file that was accepted: the design must have seen the true data."""

    def check() -> str | None:
        result = path.parent / "result.json"
        if not result.exists():
            return None
        from stagehil.frd import FRD

        ref = _cached()
        got = FRD.load(path)
        if not np.array_equal(got.response, ref.frd["response"]):
            return f"{path.name}: corrupted data was accepted as different numbers"
        return None

    return check


def config_text(text: str | bytes) -> Callable[[Path, Base], Run]:
    def setup(d: Path, base: Base) -> Run:
        run = _default(d, base)
        if isinstance(text, bytes):
            run.config.write_bytes(text)
        else:
            run.config.write_text(text, encoding="utf-8")
        return run

    return setup


def config_edit(old: str, new: str) -> Callable[[Path, Base], Run]:
    def setup(d: Path, base: Base) -> Run:
        assert old in base.config, old
        return config_text(base.config.replace(old, new))(d, base)

    return setup


def csv_frd(edit: Callable[[str], str]) -> Callable[[Path, Base], Run]:
    """Case setup: the FRD as CSV, its text changed by ``edit``."""

    def setup(d: Path, base: Base) -> Run:
        from stagehil.datafile import write_csv

        run = _default(d, base)
        write_csv(d / "frd.csv", base.frd["freq_hz"], base.frd["response"], AX2, AX2, "/")
        text = (d / "frd.csv").read_text()
        (d / "frd.csv").write_text(edit(text), encoding="utf-8", newline="")
        run.frd = [d / "frd.csv"]
        return run

    return setup


def _cell(row: int, col: int, value: str) -> Callable[[str], str]:
    def edit(text: str) -> str:
        lines = text.split("\n")
        cells = lines[row].split(",")
        cells[col] = value
        lines[row] = ",".join(cells)
        return "\n".join(lines)

    return edit


def path_case(prepare: Callable[[Path, Run], Run]) -> Callable[[Path, Base], Run]:
    def setup(d: Path, base: Base) -> Run:
        return prepare(d, _default(d, base))

    return setup


# --- bombs ----------------------------------------------------------------------------------------


_BOMBS: dict[tuple, bytes] = {}


def npz_bomb(inflated: int, declared_rows: int | None = None) -> bytes:
    """An .npz whose 'response' inflates to ``inflated`` bytes of zeros (generated once, streamed)."""
    key = ("npz", inflated, declared_rows)
    if key not in _BOMBS:
        rows = declared_rows if declared_rows is not None else inflated // 64
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
            with zf.open("response.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array_header_1_0(
                    fh, {"descr": "<c16", "fortran_order": False, "shape": (rows, 2, 2)}
                )
                chunk = bytes(1 << 22)
                for _ in range(inflated >> 22):
                    fh.write(chunk)
            for k, arr in (
                ("freq_hz", np.linspace(1, 2, 4)),
                ("outputs", np.array(AX2)),
                ("inputs", np.array(AX2)),
            ):
                with zf.open(f"{k}.npy", "w") as fh:
                    np.lib.format.write_array(fh, arr)
        _BOMBS[key] = buf.getvalue()
    return _BOMBS[key]


def mat_bomb(inflated: int) -> bytes:
    key = ("mat", inflated)
    if key not in _BOMBS:
        head = b"MATLAB 5.0 MAT-file, hostile".ljust(116, b" ") + bytes(8) + struct.pack("<H", 0x0100) + b"IM"
        comp = zlib.compressobj(9)
        chunk = bytes(1 << 22)
        body = b"".join(comp.compress(chunk) for _ in range(inflated >> 22)) + comp.flush()
        _BOMBS[key] = head + struct.pack("<II", 15, len(body)) + body
    return _BOMBS[key]


def _raw_member_bomb(inflated: int) -> bytes:
    """A zip whose member 'response' (no .npy suffix: numpy reads it as raw bytes) inflates to zeros."""
    key = ("raw", inflated)
    if key not in _BOMBS:
        buf = io.BytesIO()
        with (
            zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf,
            zf.open("response", "w", force_zip64=True) as fh,
        ):
            chunk = bytes(1 << 22)
            for _ in range(inflated >> 22):
                fh.write(chunk)
        _BOMBS[key] = buf.getvalue()
    return _BOMBS[key]


def many_members_zip(n: int) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i in range(n):
            zf.writestr(f"m{i}.npy", b"")
    return buf.getvalue()


# --- the cases ------------------------------------------------------------------------------------


def _set(key: str, value) -> Callable[[dict], None]:
    def mutate(a: dict) -> None:
        a[key] = value(a[key]) if callable(value) else value

    return mutate


def _drop(key: str) -> Callable[[dict], None]:
    return lambda a: a.pop(key)


def _at(key: str, index, value) -> Callable[[dict], None]:
    def mutate(a: dict) -> None:
        a[key][index] = value

    return mutate


def _flip(seed: int, n: int = 8) -> Callable[[bytes], bytes]:
    def make(raw: bytes) -> bytes:
        rng = np.random.default_rng(seed)
        b = bytearray(raw)
        for i in rng.integers(0, len(b), n):
            b[i] ^= 1 << int(rng.integers(0, 8))
        return bytes(b)

    return make


def _singular_at(f_hz: float) -> Callable[[dict], None]:
    def mutate(a: dict) -> None:
        k = int(np.argmin(np.abs(a["freq_hz"] - f_hz)))
        a["response"][k] = -np.eye(2)
        a["response"][k, 0, 1] = 0.25

    return mutate


def build_cases(full: bool = True) -> list[Case]:
    """Every case (``full``: the 2.4 MB decompression bomb of the issue, else a 64 kB one)."""
    c: list[Case] = []

    def add(name, category, setup, expect=REFUSED, fragment=None):
        c.append(Case(name, category, setup, expect, fragment))

    # corrupted .npz bytes
    for frac in (0.0, 0.001, 0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99, 0.999):
        add(
            f"npz truncated to {frac:g}",
            "corrupt",
            frd_bytes(lambda r, f=frac: r[: int(len(r) * f)]),
            fragment="frd.npz",
        )
    for seed in range(16):
        add(f"npz with 8 flipped bits (seed {seed})", "corrupt", frd_bytes(_flip(seed)), ANY)
    add(
        "npz random bytes",
        "corrupt",
        frd_bytes(lambda r: np.random.default_rng(1).bytes(4096)),
        fragment="frd.npz",
    )
    add("npz is text", "corrupt", frd_bytes(lambda r: b"freq_hz,x/x:re\n1,2\n"), fragment="not a valid .npz")
    add("npz is a .npy", "corrupt", frd_bytes(lambda r: _npy(np.ones(3))), fragment="single .npy array")
    add("npz is an empty zip", "corrupt", frd_bytes(lambda r: many_members_zip(0)), fragment="frd.npz")
    add(
        "npz with 20000 empty members",
        "corrupt",
        frd_bytes(lambda r: many_members_zip(20000)),
        fragment="frd.npz",
    )
    add(
        "npz zip with a text member",
        "corrupt",
        frd_bytes(lambda r: _zip({"response.npy": b"hello"})),
        fragment="frd.npz",
    )
    add(
        "npz is a zip of the npz",
        "corrupt",
        frd_bytes(lambda r: _zip({"frd.npz": r})),
        fragment="missing key",
    )
    add("npz with garbage appended", "corrupt", frd_bytes(lambda r: r + bytes(1000)), ANY)
    add("npz with garbage prepended", "corrupt", frd_bytes(lambda r: b"JUNK" + r), fragment="frd.npz")

    # keys, dtypes, shapes of the FRD
    for key in ("freq_hz", "response", "outputs", "inputs"):
        add(f"frd missing {key}", "keys", frd_arrays(_drop(key)), fragment=f"missing key '{key}'")
    for key in ("freq_hz", "spectra", "outputs", "regions"):
        add(f"spectra missing {key}", "keys", spectra_arrays(_drop(key)), fragment=f"missing key '{key}'")
    add("frd with an extra key", "keys", frd_arrays(_set("notes", np.array(["hello"]))), ACCEPTED)
    add(
        "frd with an extra pickled key",
        "keys",
        frd_arrays(_set("evil", np.array([{"a": 1}], dtype=object))),
        ACCEPTED,
    )
    for dtype in (bool, "U8", "M8[s]", "m8[s]", [("a", "f8"), ("b", "f8")]):
        add(
            f"response as {dtype}",
            "dtype",
            frd_arrays(_set("response", lambda v, t=dtype: np.ones(v.shape).astype(t))),
            fragment="'response'",
        )
        add(
            f"spectra as {dtype}",
            "dtype",
            spectra_arrays(_set("spectra", lambda v, t=dtype: np.ones(v.shape).astype(t))),
            fragment="'spectra'",
        )
    add(
        "response as pickled objects",
        "dtype",
        frd_arrays(_set("response", lambda v: v.astype(object))),
        fragment="Python objects",
    )
    add(
        "outputs as pickled objects",
        "dtype",
        frd_arrays(_set("outputs", lambda v: v.astype(object))),
        fragment="Python objects",
    )
    for dtype in (bool, "U8", complex, "M8[s]"):
        add(
            f"freq_hz as {dtype}",
            "dtype",
            frd_arrays(_set("freq_hz", lambda v, t=dtype: v.astype(t) if t is not bool else v > 1)),
            fragment="'freq_hz'",
        )
    add(
        "response as complex64",
        "dtype",
        frd_arrays(_set("response", lambda v: v.astype(np.complex64))),
        ACCEPTED,
    )
    add(
        "outputs as integers",
        "dtype",
        frd_arrays(_set("outputs", np.array([1, 2]))),
        fragment="unknown axis name '1'",
    )
    add(
        "outputs as bytes",
        "dtype",
        frd_arrays(_set("outputs", np.array([b"x", b"theta_y"]))),
        fragment="'outputs'",
    )
    add("response 2-D", "shape", frd_arrays(_set("response", lambda v: v[:, :, 0])), fragment="must be 3-D")
    add("response 4-D", "shape", frd_arrays(_set("response", lambda v: v[..., None])), fragment="must be 3-D")
    add(
        "response one line short",
        "shape",
        frd_arrays(_set("response", lambda v: v[:-1])),
        fragment="expected (n_f, n_y, n_u)",
    )
    add(
        "response non-square",
        "shape",
        frd_arrays(_set("response", lambda v: v[:, :, :1])),
        fragment="not square",
    )
    add(
        "response with no lines",
        "shape",
        frd_arrays(lambda a: a.update(response=a["response"][:0], freq_hz=a["freq_hz"][:0])),
        fragment="is empty",
    )
    add("freq_hz 2-D", "shape", frd_arrays(_set("freq_hz", lambda v: v[:, None])), fragment="must be 1-D")
    add("freq_hz scalar", "shape", frd_arrays(_set("freq_hz", np.float64(3.0))), fragment="'freq_hz'")
    add(
        "names 2-D",
        "shape",
        frd_arrays(lambda a: a.update(outputs=np.array([AX2]), inputs=np.array([AX2]))),
        ACCEPTED,
    )
    add(
        "spectra with one region",
        "shape",
        spectra_arrays(lambda a: a.update(spectra=a["spectra"][:, :, :1], regions=a["regions"][:1])),
        fragment="regions < 2 outputs",
    )
    add(
        "spectra with no regions",
        "shape",
        spectra_arrays(lambda a: a.update(spectra=a["spectra"][:, :, :0], regions=a["regions"][:0])),
        fragment="'regions' is empty",
    )
    add("spectra 2-D", "shape", spectra_arrays(_set("spectra", lambda v: v[:, 0])), fragment="must be 3-D")

    # values
    for where in (0, 500, -1):
        add(
            f"response NaN at line {where}",
            "values",
            frd_arrays(_at("response", (where, 0, 1), np.nan)),
            fragment="not finite",
        )
        add(
            f"spectra NaN at line {where}",
            "values",
            spectra_arrays(_at("spectra", (where, 1, 2), np.nan)),
            fragment="not finite",
        )
        add(
            f"response Inf at line {where}",
            "values",
            frd_arrays(_at("response", (where, 1, 1), np.inf)),
            fragment="not finite",
        )
    add(
        "freq NaN",
        "values",
        frd_arrays(_at("freq_hz", 7, np.nan)),
        fragment="'freq_hz' is not finite at index 7",
    )
    add(
        "freq decreasing",
        "values",
        frd_arrays(_set("freq_hz", lambda v: v[::-1].copy())),
        fragment="not increasing",
    )
    add(
        "freq duplicate",
        "values",
        frd_arrays(
            _at("freq_hz", 3, None) if False else _set("freq_hz", lambda v: np.r_[v[:3], v[2], v[4:]])
        ),
        fragment="duplicate frequency",
    )
    add("freq negative", "values", frd_arrays(_set("freq_hz", lambda v: v - v[0] - 1.0)), fragment="negative")
    add(
        "freq all zero",
        "values",
        frd_arrays(_set("freq_hz", lambda v: np.zeros_like(v))),
        fragment="duplicate",
    )
    add(
        "freq x 1e300",
        "values",
        frd_arrays(_set("freq_hz", lambda v: v * 1e300)),
        fragment="outside the FRD band",
    )
    add(
        "freq x 1e-300",
        "values",
        frd_arrays(_set("freq_hz", lambda v: v * 1e-300)),
        fragment="outside the FRD band",
    )
    add(
        "spectra freq beyond the FRD",
        "values",
        spectra_arrays(_set("freq_hz", lambda v: v * 1e4)),
        fragment="outside the FRD band",
    )

    # magnitudes that make the design meaningless
    for scale, frag in (
        (1e-300, "|G_kk|"),
        (1e-12, "|G_kk|"),
        (1e-8, "|G_kk|"),
        (1e13, "would overflow"),
        (1e300, "would overflow"),
        (0.0, "|G_kk|"),
    ):
        add(
            f"G x {scale:g}",
            "magnitude",
            frd_arrays(_set("response", lambda v, s=scale: v * s)),
            fragment=frag,
        )
    for f_hz in (0.1, 5.0, 200.0, 2900.0):
        add(
            f"I + G singular at {f_hz} Hz",
            "magnitude",
            frd_arrays(_singular_at(f_hz)),
            fragment="I + G is singular",
        )
    add(
        "G = -I everywhere",
        "magnitude",
        frd_arrays(_set("response", lambda v: np.broadcast_to(-np.eye(2), v.shape).copy())),
        fragment="I + G is singular",
    )
    add(
        "G = -I + 1e-14",
        "magnitude",
        frd_arrays(_set("response", lambda v: np.broadcast_to(-np.eye(2) + 1e-14, v.shape).copy())),
        fragment="I + G is singular",
    )
    for scale, frag in (
        (1e-150, "underflow"),
        (1e-70, "underflow"),
        (1e70, "overflow"),
        (1e200, "overflow"),
        (0.0, "is zero for region"),
    ):
        add(
            f"spectra x {scale:g}",
            "magnitude",
            spectra_arrays(_set("spectra", lambda v, s=scale: v * s)),
            fragment=frag,
        )
    for scale in (1e-20, 1e20):
        add(
            f"spectra x {scale:g} (valid: scale invariant)",
            "magnitude",
            spectra_arrays(_set("spectra", lambda v, s=scale: v * s)),
            ACCEPTED,
        )
    add(
        "spectra output zero",
        "magnitude",
        spectra_arrays(_at("spectra", (slice(None), 0, slice(None)), 0)),
        fragment="is zero for output 'x'",
    )
    add(
        "spectra region zero",
        "magnitude",
        spectra_arrays(_at("spectra", (slice(None), slice(None), 5), 0)),
        fragment="is zero for region 'r6'",
    )
    add(
        "spectra one line huge",
        "magnitude",
        spectra_arrays(_at("spectra", (10, 0, 0), 1e100)),
        fragment="overflow",
    )

    # names
    for bad, frag in (
        ("q", "unknown axis name 'q'"),
        ("x", "duplicate name 'x'"),
        ("", "'outputs'"),
        ("x\n", "'outputs'"),
        ("х", "unknown axis name"),
        ("x" * 10000, "unknown axis name"),
    ):
        add(
            f"outputs name {bad[:12]!r}",
            "names",
            frd_arrays(lambda a, b=bad: a.update(outputs=np.array(["x", b]), inputs=np.array(["x", b]))),
            fragment=frag,
        )
    add(
        "inputs reversed",
        "names",
        frd_arrays(_set("inputs", np.array(AX2[::-1]))),
        fragment="must equal 'outputs'",
    )
    add(
        "spectra outputs differ",
        "names",
        spectra_arrays(_set("outputs", np.array(["x", "z"]))),
        fragment="differ from FRD outputs",
    )
    add(
        "spectra outputs reversed",
        "names",
        spectra_arrays(_set("outputs", np.array(AX2[::-1]))),
        fragment="differ from FRD outputs",
    )
    add("regions duplicate", "names", spectra_arrays(_at("regions", 1, "r1")), fragment="duplicate name 'r1'")
    add(
        "region name with newline",
        "names",
        spectra_arrays(_at("regions", 1, "r\n2")),
        fragment="control character",
    )

    # bombs and oversized declarations
    if full:
        add(
            "npz bomb 2.4 MB -> 2.4 GB",
            "bomb",
            frd_bytes(lambda r: npz_bomb(2400 << 20)),
            fragment="uncompressed, more than the limit",
        )
        add(
            "mat bomb 2.4 MB -> 2.4 GB",
            "bomb",
            frd_bytes(lambda r: mat_bomb(2400 << 20), "frd.mat"),
            fragment="more than the limit",
        )
    add(
        "npz bomb 300 kB -> 300 MB",
        "bomb",
        frd_bytes(lambda r: npz_bomb(300 << 20)),
        fragment="uncompressed, more than the limit",
    )
    add(
        "npz bomb in a member without .npy",
        "bomb",
        frd_bytes(lambda r: _raw_member_bomb(300 << 20)),
        fragment="uncompressed, more than the limit",
    )
    add(
        "npz header promising 64 TB",
        "bomb",
        frd_bytes(lambda r: npz_bomb(4 << 20, 10**12)),
        fragment="declares shape",
    )
    add(
        "mat bomb 300 kB -> 300 MB",
        "bomb",
        frd_bytes(lambda r: mat_bomb(300 << 20), "frd.mat"),
        fragment="more than the limit",
    )

    # MATLAB files
    add("mat round trip", "mat", frd_arrays(lambda a: None, "frd.mat"), ACCEPTED)
    add(
        "mat logical response",
        "mat",
        frd_arrays(_set("response", lambda v: np.abs(v) > 1), "frd.mat"),
        fragment="MATLAB class 'logical'",
    )
    add(
        "mat char response",
        "mat",
        frd_arrays(_set("response", np.array(["abc"])), "frd.mat"),
        fragment="'response'",
    )
    add(
        "mat cell response",
        "mat",
        frd_arrays(_set("response", np.array([1.0, "a"], dtype=object)), "frd.mat"),
        fragment="'response'",
    )
    add(
        "mat struct response",
        "mat",
        frd_arrays(_set("response", {"a": 1.0}), "frd.mat"),
        fragment="'response'",
    )
    add(
        "mat missing response",
        "mat",
        frd_arrays(_drop("response"), "frd.mat"),
        fragment="missing key 'response'",
    )
    add(
        "mat v7.3 header",
        "mat",
        frd_bytes(
            lambda r: b"MATLAB 7.3 MAT-file, HDF5".ljust(116, b" ") + bytes(8) + b"\x00\x02IM" + bytes(400),
            "frd.mat",
        ),
        fragment="v7.3",
    )
    add(
        "mat random bytes after header",
        "mat",
        frd_bytes(
            lambda r: (
                b"MATLAB 5.0 MAT-file".ljust(116, b" ")
                + bytes(8)
                + b"\x00\x01IM"
                + np.random.default_rng(2).bytes(2000)
            ),
            "frd.mat",
        ),
        fragment="frd.mat",
    )
    add(
        "mat tag claiming 4 GB",
        "mat",
        frd_bytes(
            lambda r: (
                b"MATLAB 5.0 MAT-file".ljust(116, b" ")
                + bytes(8)
                + b"\x00\x01IM"
                + struct.pack("<II", 14, 0xFFFFFFF0)
                + bytes(64)
            ),
            "frd.mat",
        ),
        fragment="frd.mat",
    )
    add("mat empty", "mat", frd_bytes(lambda r: b"", "frd.mat"), fragment="not a valid .mat")

    # CSV
    for row, col, value, frag in (
        (3, 1, "1_2", "not a number: '1_2'"),
        (3, 1, "0x10", "not a number"),
        (3, 2, "inf", "not finite"),
        (3, 2, "nan", "not finite"),
        (3, 2, "-Infinity", "not finite"),
        (3, 2, "1e999", "not finite"),
        (3, 3, "\u0663", "not a number"),
        (3, 3, "1j", "not a number"),
        (3, 3, "", "not a number"),
        (3, 3, "1,5", "has 10 values"),
        (3, 0, "0x1p-3", "not a number"),
        (3, 4, "\u00a01.0", "not a number"),
    ):
        add(f"csv cell {value!r}", "csv", csv_frd(_cell(row, col, value)), fragment=frag)
    add("csv with BOM", "csv", csv_frd(lambda t: "\ufeff" + t), ACCEPTED)
    add("csv with CRLF", "csv", csv_frd(lambda t: t.replace("\n", "\r\n")), ACCEPTED)
    add("csv with spaces", "csv", csv_frd(lambda t: t.replace(",", " , ")), ACCEPTED)
    add(
        "csv with quoted numbers",
        "csv",
        csv_frd(
            lambda t: "\n".join(
                t.split("\n")[:1]
                + [",".join(f'"{v}"' for v in ln.split(",")) if ln else ln for ln in t.split("\n")[1:]]
            )
        ),
        ACCEPTED,
    )
    add("csv ragged row", "csv", csv_frd(_cell(3, 4, "1,1")), fragment="has 10 values")
    add("csv NUL byte", "csv", csv_frd(lambda t: t.replace("1", "1\0", 1)), fragment="frd.csv")
    add("csv huge field", "csv", csv_frd(lambda t: t + "1" * 200_000 + "\n"), fragment="frd.csv")
    add("csv header only", "csv", csv_frd(lambda t: t.split("\n")[0] + "\n"), fragment="no data rows")
    add("csv empty", "csv", csv_frd(lambda t: ""), fragment="empty CSV")
    add("csv binary", "csv", lambda d, b: _binary_csv(d, b), fragment="not a UTF-8 text CSV")
    add(
        "csv header without freq_hz",
        "csv",
        csv_frd(lambda t: t.replace("freq_hz", "f", 1)),
        fragment="first CSV column must be 'freq_hz'",
    )
    add(
        "csv columns swapped",
        "csv",
        csv_frd(
            lambda t: (
                t.replace("x/x:re", "x/x:tmp", 1)
                .replace("x/x:im", "x/x:re", 1)
                .replace("x/x:tmp", "x/x:im", 1)
            )
        ),
        fragment="must be '<channel>:re'",
    )
    add(
        "csv 100000 columns",
        "csv",
        csv_frd(
            lambda t: (
                "freq_hz,"
                + ",".join(f"x/a{i}:re,x/a{i}:im" for i in range(50000))
                + "\n1,"
                + ",".join(["0"] * 100000)
                + "\n"
            )
        ),
        fragment="frd.csv",
    )
    add(
        "csv non-numeric header cell",
        "csv",
        csv_frd(lambda t: t.replace("theta_y/theta_y:re", "theta_y/theta_y:re\n", 1)),
        fragment="frd.csv",
    )

    # configs
    base_cfg = "[design]\nband_hz = [1.0, 20.0]\n[axes.x]\nresonances_hz = [4.8]\n"
    add(
        "config deep arrays",
        "config",
        config_text("a = " + "[" * 5000 + "]" * 5000 + "\n"),
        fragment="nested too deeply",
    )
    add(
        "config deep inline tables",
        "config",
        config_text("a = " + "{b = " * 3000 + "1" + "}" * 3000 + "\n"),
        fragment="nested too deeply",
    )
    add(
        "config deep dotted table",
        "config",
        config_text("[" + ".".join(["t"] * 200) + "]\n"),
        fragment="nested more than",
    )
    add("config with BOM", "config", config_text(b"\xef\xbb\xbf" + base_cfg.encode()), ACCEPTED)
    add(
        "config 2 MB", "config", config_text("# " + "x" * (2 << 20) + "\n" + base_cfg), fragment="larger than"
    )
    add("config binary", "config", config_text(b"\xff\xfe\x00\x00binary"), fragment="not a UTF-8 text file")
    add("config invalid TOML", "config", config_text("[design\n"), fragment="not valid TOML")
    add("config empty", "config", config_text(""), fragment="no [axes")
    add(
        "config unknown section",
        "config",
        config_text(base_cfg + "[evil]\na = 1\n"),
        fragment="unknown section [evil]",
    )
    add(
        "config unknown key",
        "config",
        config_edit("tolerance", "tolerancee"),
        fragment="unknown key design.tolerancee",
    )
    for key, value, frag in (
        ("objective", '"rms"', "design.objective"),
        ("objective", "1", "design.objective"),
        ("band_hz", '"1-20"', "design.band_hz"),
        ("band_hz", "[20.0, 1.0]", "design.band_hz"),
        ("band_hz", "[0.0, 20.0]", "design.band_hz[0]"),
        ("band_hz", "[1.0, inf]", "design.band_hz[1]"),
        ("band_hz", "[1.0, nan]", "design.band_hz[1]"),
        ("band_hz", "[1.0, 2.0, 3.0]", "design.band_hz"),
        ("band_hz", "[1e-300, 1e-299]", "no spectral line"),
        ("tolerance", "1.0", "design.tolerance"),
        ("tolerance", "true", "design.tolerance"),
        ("tolerance", "nan", "design.tolerance"),
        ("tolerance", '"1.01"', "design.tolerance"),
        ("max_iterations", "0", "design.max_iterations"),
        ("max_iterations", "1.5", "design.max_iterations"),
        ("max_iterations", "-9223372036854775808", "design.max_iterations"),
        ("zeta", "0.0", "design.zeta"),
        ("zeta", "1.0", "design.zeta"),
        ("zeta", "-0.01", "design.zeta"),
        ("K", "0.5", "design.K"),
        ("K", "inf", "design.K"),
        ("v_s", "0.0", "design.v_s"),
        ("v_s", "-1.0", "design.v_s"),
        ("scaling", '"max"', "design.scaling"),
    ):
        add(f"config {key} = {value}", "config", config_edit(_line(key), f"{key} = {value}"), fragment=frag)
    add("config v_u = 0", "config", config_edit("scaling =", "v_u = 0.0\nscaling ="), fragment="design.v_u")
    add("config v_u = 1e-9 (infeasible)", "config", config_edit("scaling =", "v_u = 1e-9\nscaling ="), ANY)
    for value, frag in (
        ("[]", "resonances_hz"),
        ("[0.0]", "resonances_hz[0]"),
        ("[-4.8]", "resonances_hz[0]"),
        ("[1e300]", "outside the FRD band"),
        ("[4.8, 4.8]", "duplicate frequency"),
        ('["4.8"]', "resonances_hz[0]"),
        ("[true]", "resonances_hz[0]"),
        ("[nan]", "resonances_hz[0]"),
        ("4.8", "resonances_hz"),
        ('"manual"', "resonances_hz"),
    ):
        add(f"config resonances_hz = {value}", "config", config_edit("[4.8, 6.7, 8.8]", value), fragment=frag)
    add("config auto without n", "config", config_edit("n_resonances = 3", ""), fragment="n_resonances")
    for n, frag in (
        ("0", "n_resonances"),
        ("true", "n_resonances"),
        ("1000000", "at most 50 per axis"),
        ("3.5", "n_resonances"),
    ):
        add(
            f"config n_resonances = {n}",
            "config",
            config_edit("n_resonances = 3", f"n_resonances = {n}"),
            fragment=frag,
        )
    add(
        "config min_separation -1",
        "config",
        config_edit("n_resonances = 3", "n_resonances = 3\nmin_separation_hz = -1.0"),
        fragment="min_separation_hz",
    )
    add(
        "config axis zeta 2",
        "config",
        config_edit("[4.8, 6.7, 8.8]", "[4.8, 6.7, 8.8]\nzeta = 2.0"),
        fragment="axes.x.zeta",
    )
    add(
        "config unknown axis",
        "config",
        config_text(base_cfg.replace("axes.x", "axes.q")),
        fragment="[axes.q]: unknown axis",
    )
    add(
        "config axis not in the FRD",
        "config",
        config_text(base_cfg.replace("axes.x", "axes.z")),
        fragment="not in the FRD",
    )
    add(
        "config 2000 resonances",
        "config",
        config_edit("[4.8, 6.7, 8.8]", "[" + ", ".join(f"{1.0 + 0.009 * i:.4f}" for i in range(2000)) + "]"),
        fragment="2000 resonances, at most 50",
    )
    add("config resonance at the FRD's lowest line", "config", config_edit("[4.8, 6.7, 8.8]", "[0.1]"), ANY)
    add(
        "config 10^6 iterations, tolerance 1 + 1e-15",
        "config",
        config_edit(
            "tolerance = 1.001\nmax_iterations = 100",
            "tolerance = 1.000000000000001\nmax_iterations = 1000000",
        ),
        ACCEPTED,
    )
    add("config row-l1", "config", config_edit('objective = "frobenius"', 'objective = "row-l1"'), ACCEPTED)

    # paths
    add(
        "out is a directory",
        "paths",
        path_case(lambda d, r: _mkdir(d / "out.json", r)),
        fragment="is a directory",
    )
    add(
        "out in a missing directory",
        "paths",
        path_case(lambda d, r: _out(r, d / "missing" / "r.json")),
        fragment="does not exist",
    )
    add(
        "out under a file",
        "paths",
        path_case(lambda d, r: _out(r, r.config / "r.json")),
        fragment="is not a directory",
    )
    add("out name 255 bytes", "paths", path_case(lambda d, r: _out(r, d / ("r" * 250 + ".json"))), ACCEPTED)
    add(
        "out name 256 bytes",
        "paths",
        path_case(lambda d, r: _out(r, d / ("r" * 251 + ".json"))),
        fragment="at most 255",
    )
    add(
        "out name 4000 bytes",
        "paths",
        path_case(lambda d, r: _out(r, d / ("r" * 4000 + ".json"))),
        fragment="at most 255",
    )
    add(
        "out name with a newline",
        "paths",
        path_case(lambda d, r: _out(r, d / "r\n.json")),
        fragment="control character",
    )
    add(
        "out name with an escape",
        "paths",
        path_case(lambda d, r: _out(r, d / "r\x1b[2J.json")),
        fragment="control character",
    )
    add(
        "out == frd",
        "paths",
        path_case(lambda d, r: _keep(_out(r, r.frd[0]), r.frd[0])),
        fragment="same file as the input --frd",
    )
    add(
        "out == spectra",
        "paths",
        path_case(lambda d, r: _keep(_out(r, r.spectra), r.spectra)),
        fragment="same file as the input --spectra",
    )
    add(
        "out == config",
        "paths",
        path_case(lambda d, r: _keep(_out(r, r.config), r.config)),
        fragment="same file as the input --config",
    )
    add(
        "out symlink to frd",
        "paths",
        path_case(lambda d, r: _keep(_link(r, d / "l.json", r.frd[0]), r.frd[0])),
        fragment="same file as the input --frd",
    )
    add(
        "out hard link to frd",
        "paths",
        path_case(lambda d, r: _keep(_hard(r, d / "h.json", r.frd[0]), r.frd[0])),
        fragment="same file as the input --frd",
    )
    add(
        "out symlink to a victim",
        "paths",
        path_case(lambda d, r: _victim_link(d, r, "result.json")),
        ACCEPTED,
    )
    for tmp in (".result.json.tmp", "result.json.tmp", ".result.json.tmp.json", ".stagehil-probe-x"):
        add(f"planted symlink {tmp}", "paths", path_case(lambda d, r, t=tmp: _victim_link(d, r, t)), ACCEPTED)
    add("out is a dangling symlink", "paths", path_case(lambda d, r: _dangling(d, r)), ACCEPTED)
    add(
        "out is a FIFO",
        "paths",
        path_case(lambda d, r: _fifo(r, d / "out.json", "out")),
        fragment="not a regular file",
    )
    add(
        "frd is a FIFO",
        "paths",
        path_case(lambda d, r: _fifo(r, d / "f.npz", "frd")),
        fragment="not a regular file",
    )
    add(
        "config is a FIFO",
        "paths",
        path_case(lambda d, r: _fifo(r, d / "c.toml", "config")),
        fragment="not a regular file",
    )
    add(
        "frd is a directory",
        "paths",
        path_case(lambda d, r: _set_frd(r, _mkdir_only(d / "dir.npz"))),
        fragment="not a regular file",
    )
    add(
        "config is a directory",
        "paths",
        path_case(lambda d, r: _set_config(r, _mkdir_only(d / "dir.toml"))),
        fragment="not a regular file",
    )
    add("frd missing", "paths", path_case(lambda d, r: _set_frd(r, d / "none.npz")), fragment="no such file")
    add(
        "frd symlink loop",
        "paths",
        path_case(lambda d, r: _set_frd(r, _loop(d / "loop.npz"))),
        fragment="loop.npz",
    )
    add(
        "frd path 5000 bytes",
        "paths",
        path_case(lambda d, r: _set_frd(r, d / ("a" * 5000 + ".npz"))),
        fragment=".npz",
    )
    add(
        "frd unknown suffix",
        "paths",
        path_case(lambda d, r: _set_frd(r, _copy(r.frd[0], d / "frd.txt"))),
        fragment="unknown format '.txt'",
    )
    add(
        "frd suffix upper case",
        "paths",
        path_case(lambda d, r: _set_frd(r, _copy(r.frd[0], d / "frd.NPZ"))),
        ACCEPTED,
    )
    add(
        "config /dev/zero",
        "paths",
        path_case(lambda d, r: _set_config(r, Path("/dev/zero"))),
        fragment="not a regular file",
    )
    add(
        "frd /dev/urandom",
        "paths",
        path_case(lambda d, r: _set_frd(r, Path("/dev/urandom"))),
        fragment="/dev/urandom",
    )
    add(
        "out is a socket",  # never a system device: a regression would replace it (as root)
        "paths",
        path_case(lambda d, r: _out(r, _socket(d / "out.sock"))),
        fragment="not a regular file",
    )

    # several FRDs
    add(
        "robust: 2 FRDs with different axes",
        "robust",
        _two_frds(lambda a: a.update(outputs=np.array(["x", "z"]), inputs=np.array(["x", "z"]))),
        fragment="differ from FRD 0 axes",
    )
    add("robust: second FRD corrupt", "robust", _two_frds(None, corrupt=True), fragment="frd2.npz")
    add("robust: second FRD singular", "robust", _two_frds(_singular_at(300.0)), fragment="I + G is singular")
    add(
        "robust: second FRD on another grid",
        "robust",
        _two_frds(lambda a: a.update(freq_hz=a["freq_hz"][::3], response=a["response"][::3])),
        ACCEPTED,
    )
    add("robust: 8 copies", "robust", _copies(8), ACCEPTED)
    add(
        "extreme: FRD of 600000 lines (2.4e6 values)",
        "extreme",
        frd_arrays(lambda a: _resample(a, 600_000)),
        fragment="more than 2000000",
    )
    add(
        "extreme: 1000 lines x 300 regions",
        "extreme",
        spectra_arrays(
            lambda a: a.update(
                spectra=np.tile(a["spectra"], (1, 1, 25)), regions=np.array([f"r{i}" for i in range(300)])
            )
        ),
        fragment="more than 200000",
    )
    add("extreme: 200 FRDs", "extreme", _copies(200), fragment="more than 2000000")
    add(
        "extreme: FRD of 20000 lines (accepted)",
        "extreme",
        frd_arrays(lambda a: _resample(a, 20_000)),
        ACCEPTED,
    )
    add("baseline: the example", "robust", _default, ACCEPTED)
    return c


def _resample(a: dict, n: int) -> None:
    """The FRD arrays on ``n`` log-spaced lines over the same band (interpolated)."""
    from stagehil.frd import interpolate_response

    f = np.logspace(np.log10(a["freq_hz"][0]), np.log10(a["freq_hz"][-1]), n)
    a["response"] = interpolate_response(a["freq_hz"], a["response"], f)
    a["freq_hz"] = f


def _line(key: str) -> str:
    from stagehil.examples import EXAMPLE_CONFIG

    for line in EXAMPLE_CONFIG.splitlines():
        if line.split("=")[0].strip() == key:
            return line
    raise KeyError(key)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in members.items():
            zf.writestr(k, v)
    return buf.getvalue()


def _binary_csv(d: Path, base: Base) -> Run:
    run = _default(d, base)
    (d / "frd.csv").write_bytes(b"\xff\xfe\x00\x81binary" * 10)
    run.frd = [d / "frd.csv"]
    return run


def _out(run: Run, out: Path) -> Run:
    run.out = out
    return run


def _set_frd(run: Run, path: Path) -> Run:
    run.frd = [path]
    return run


def _set_config(run: Run, path: Path) -> Run:
    run.config = path
    return run


def _mkdir(path: Path, run: Run) -> Run:
    path.mkdir()
    run.out = path
    return run


def _mkdir_only(path: Path) -> Path:
    path.mkdir()
    return path


def _copy(src: Path, dst: Path) -> Path:
    dst.write_bytes(src.read_bytes())
    return dst


def _loop(path: Path) -> Path:
    path.symlink_to(path)
    return path


def _keep(run: Run, path: Path) -> Run:
    """Post-condition: ``path`` (an input) is unchanged."""
    before = path.read_bytes()
    run.check = lambda: None if path.read_bytes() == before else f"the input {path.name} was overwritten"
    return run


def _link(run: Run, link: Path, target: Path) -> Run:
    link.symlink_to(target)
    run.out = link
    return run


def _hard(run: Run, link: Path, target: Path) -> Run:
    os.link(target, link)
    run.out = link
    return run


def _victim_link(d: Path, run: Run, name: str) -> Run:
    victim = d / "victim.txt"
    victim.write_text("precious")
    (d / name).symlink_to(victim)

    def check() -> str | None:
        if victim.read_text() != "precious":
            return f"the symlink {name} was followed: its target was overwritten"
        if json.loads(run.out.read_text()).get("format") != "stagehil.design/1":
            return "no design result written"
        return None

    run.check = check
    return run


def _dangling(d: Path, run: Run) -> Run:
    (d / "result.json").symlink_to(d / "nowhere" / "x.json")
    run.check = lambda: (
        None if (d / "result.json").is_file() and not (d / "result.json").is_symlink() else "not replaced"
    )
    return run


def _socket(path: Path) -> Path:
    """A Unix socket file at ``path`` (``mknod``: no privileges, no AF_UNIX path length limit)."""
    import stat

    os.mknod(path, 0o600 | stat.S_IFSOCK)
    return path


def _fifo(run: Run, path: Path, which: str) -> Run:
    os.mkfifo(path)
    if which == "out":
        run.out = path
    elif which == "frd":
        run.frd = [path]
    else:
        run.config = path
    return run


def _two_frds(mutate: Callable[[dict], None] | None, corrupt: bool = False) -> Callable[[Path, Base], Run]:
    def setup(d: Path, base: Base) -> Run:
        run = _default(d, base)
        arrays = {k: np.array(v) for k, v in base.frd.items()}
        if mutate:
            mutate(arrays)
        if corrupt:
            (d / "frd2.npz").write_bytes(base.frd_npz[: len(base.frd_npz) // 2])
        else:
            np.savez(d / "frd2.npz", **arrays)
        run.frd.append(d / "frd2.npz")
        return run

    return setup


def _copies(n: int) -> Callable[[Path, Base], Run]:
    def setup(d: Path, base: Base) -> Run:
        run = _default(d, base)
        for i in range(1, n):
            (d / f"frd{i}.npz").write_bytes(base.frd_npz)
            run.frd.append(d / f"frd{i}.npz")
        return run

    return setup


# --- running and judging ------------------------------------------------------------------------------

_BASE: Base | None = None


def _cached() -> Base:
    global _BASE
    if _BASE is None:
        _BASE = Base.build()
    return _BASE


def run_case(case: Case, directory: Path) -> Outcome:
    """Set up ``case`` in the (empty) ``directory``, run the design in-process and judge it."""
    from stagehil.cli import main

    directory.mkdir(parents=True, exist_ok=True)
    run = case.setup(directory, _cached())
    argv = ["design", *[a for p in run.frd for a in ("--frd", str(p))]]
    argv += ["--spectra", str(run.spectra), "--config", str(run.config), "--out", str(run.out), "--quiet"]
    out, err = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(argv)
    except BaseException as exc:  # the point: nothing may escape
        return Outcome(case, None, err.getvalue(), time.perf_counter() - t0, f"escaped: {exc!r}"[:300])
    seconds = time.perf_counter() - t0
    stderr = err.getvalue()
    outcome = Outcome(case, code, stderr, seconds)
    outcome.problem = _judge(case, run, code, stderr, seconds)
    return outcome


def _judge(case: Case, run: Run, code: int, stderr: str, seconds: float) -> str | None:
    if seconds > HANG_S:
        return f"took {seconds:.0f} s (> {HANG_S:.0f} s)"
    if code not in case.expect:
        return f"exit {code}, expected {sorted(case.expect)}: {stderr.strip()[:300]}"
    if "Traceback" in stderr:
        return "a traceback on stderr"
    if code == 2:
        if not stderr.startswith("stagehil design: error: "):
            return f"refusal without the error prefix: {stderr[:200]!r}"
        if case.fragment and case.fragment not in stderr:
            return f"message lacks {case.fragment!r}: {stderr.strip()[:300]}"
        if "internal error" in stderr or "Errno" in stderr:
            return f"vague message: {stderr.strip()[:300]}"
    else:
        try:
            result = json.loads(Path(run.out).read_text())
        except (OSError, ValueError) as exc:
            return f"exit {code} without a readable result: {exc}"
        if result.get("format") != "stagehil.design/1":
            return "the result is not stagehil.design/1"
    leftovers = (
        [p.name for p in Path(run.out).parent.glob(".stagehil-*.tmp")]
        if Path(run.out).parent.is_dir()
        else []
    )
    if leftovers:
        return f"temporary files left: {leftovers}"
    return run.check() if run.check else None


def run_all(
    cases: list[Case], root: Path, progress: Callable[[Outcome], None] | None = None
) -> list[Outcome]:
    outcomes = []
    for i, case in enumerate(cases):
        outcome = run_case(case, root / f"case{i:03d}")
        outcomes.append(outcome)
        if progress:
            progress(outcome)
    return outcomes
