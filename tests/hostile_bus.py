"""A generator of hostile Zenoh commands for the stage and the measurement service (issue 12), and a
runner that sends each to one in-process rig and judges what happens.

The rig (:class:`Rig`): a real ``StageLoop`` (the FMU, free-running, 5 kHz) behind a
``StageService`` on a session listening on loopback, a ``MeasureService`` on a second loopback
session connected to it (its data directory under the rig's root), and a client session connected
to both. Every case sends one raw payload to one queryable (``stage/<cmd>`` or ``measure/<cmd>``),
after an optional setup (a running experiment, a full queue, a planted file), and is judged:

- a reply arrives within ``REPLY_S`` (no hang), and it is a JSON object with a boolean ``ok``;
- the case's expectation holds: a refusal ``{"ok": false, "error": ...}`` whose error contains the
  case's fragment (the offending key, value or limit), no traceback text, no ``internal error``,
  no bare exception class name and at most ``MAX_ERROR_CHARS`` characters; or an accepted reply;
- afterwards both services answer ``cmd/status`` and settle (what the case queued is cancelled
  with ``cmd/cancel`` ``{"all": true}``, a measurement job it started ends), within ``SETTLE_S``;
- nothing was written outside the measurement service's data directory, and in it only datasets
  and the job journal (no temporary file left, no sub-directory, no name with control characters);
- the process's peak memory (``ru_maxrss``) grew by at most ``MEMORY_STEP_MB`` during the case.

``tests/test_hostile_bus_sweep.py`` runs a sample in CI and all of them marked slow;
``benchmarks/hostile_bus_sweep.py`` runs all and prints the tally.
"""

from __future__ import annotations

import copy
import json
import os
import re
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REFUSED = "refused"
ACCEPTED = "accepted"
REPLY_S = 15.0  # a reply later than this is a hang (a loaded 2-core machine: generous)
SETTLE_S = 60.0  # what a case queued is cancelled and gone within this
MEMORY_STEP_MB = 300.0  # peak RSS growth allowed during one case
MAX_ERROR_CHARS = 2000  # a longer error echoes what it was sent
STAGE = "hb1"
RATE = 5000.0
MAX_QUEUED = 4  # the rig's stage limits (small, so that floods are cheap)
MAX_QUEUED_S = 900.0
MEASURE_MAX_QUEUED = 4  # the rig's measurement service: jobs waiting behind the running one
STAGE_COMMANDS = ("scan", "excite", "filter", "cancel", "status")
MEASURE_COMMANDS = ("frd", "spectra", "status")
_EXCEPTION_NAMES = re.compile(
    r"\b(KeyError|TypeError|AttributeError|IndexError|OverflowError|UnicodeEncodeError|"
    r"UnicodeDecodeError|RecursionError|MemoryError|ZeroDivisionError|NameError|AssertionError)\b"
)


@dataclass(frozen=True)
class Case:
    """One hostile command: ``payload(rig)`` (raw bytes, None: no payload at all) sent to
    ``target`` (``"stage/<cmd>"`` or ``"measure/<cmd>"``) after ``setup(rig)``."""

    name: str
    category: str
    target: str
    payload: Callable[[Rig], bytes | None]
    expect: str = REFUSED
    fragment: str | None = None  # must appear in a refusal's error
    setup: Callable[[Rig], None] | None = None
    key: str | None = None  # the key expression queried, if not the target's own (a wildcard)


@dataclass
class Outcome:
    case: Case
    reply: dict | None
    seconds: float  # of the reply
    problem: str | None = None
    peak_mb: float = 0.0  # ru_maxrss after the case


# --- payload builders ------------------------------------------------------------------------------


def raw(data: bytes | None) -> Callable[[Rig], bytes | None]:
    return lambda rig: data


def obj(value: object) -> Callable[[Rig], bytes]:
    """JSON as Python writes it: NaN and Infinity literally (``allow_nan``), no sanitizing."""
    return lambda rig: json.dumps(value).encode()


def lazy(make: Callable[[], object]) -> Callable[[Rig], bytes]:
    """JSON of ``make()``, built when the case runs (designs are costly to build)."""
    return lambda rig: json.dumps(make()).encode()


def spec(
    seconds: float = 0.2,
    inputs: tuple[str, ...] = ("z",),
    amplitude: float = 1e-7,
    period_samples: int = 1000,
    override: dict | None = None,
) -> dict:
    """A valid ``stagehil.multisine/1`` of about ``seconds`` of stage time, then the keys of
    ``override`` set to whatever they say (no validation)."""
    lines = [1, 2, 3, 5, 8]
    d = {
        "format": "stagehil.multisine/1",
        "rate_hz": RATE,
        "period_samples": period_samples,
        "periods": max(1, round(seconds * RATE / period_samples)),
        "transient_periods": 0,
        "inputs": list(inputs),
        "lines": lines,
        "amplitudes": [[amplitude] * len(lines) for _ in inputs],
        "phases": [[0.1 * k for k in range(len(lines))] for _ in inputs],
    }
    d.update(override or {})
    return d


def excite(name: str | None = None, **spec_kw) -> Callable[[Rig], bytes]:
    body: dict = {"spec": spec(**spec_kw)}
    if name is not None:
        body["experiment"] = name
    return obj(body)


def nested(depth: int, leaf: object = 1) -> str:
    """``{"a": [[...[leaf]...]]}`` with ``depth`` nested arrays, as text (no recursion to build it)."""
    return '{"a": ' + "[" * depth + json.dumps(leaf) + "]" * depth + "}"


_DESIGNS: dict[str, dict] = {}


def genuine_design() -> dict:
    """A bound, certified ``stagehil.design/1`` for the simulated stage (built once)."""
    if "genuine" not in _DESIGNS:
        from certified_designs import model_design

        _DESIGNS["genuine"] = model_design(RATE)
    return copy.deepcopy(_DESIGNS["genuine"])


def partial_design() -> dict:
    """A bound design certified on the axes x, y, z only (so that a bank on theta_z is uncertified)."""
    if "partial" not in _DESIGNS:
        from certified_designs import model_design

        _DESIGNS["partial"] = model_design(RATE, axes=("x", "y", "z"))
    return copy.deepcopy(_DESIGNS["partial"])


def edited_design(
    edit: Callable[[dict], object], base: Callable[[], dict] = genuine_design
) -> Callable[[], dict]:
    """A design ``base()`` changed in place by ``edit`` (whatever ``edit`` returns is ignored)."""

    def make() -> dict:
        d = base()
        edit(d)
        return d

    return make


def oversized_bank(n: int) -> Callable[[dict], None]:
    """Put ``n`` resonances on axis z of the optimized bank (the certificate no longer matches)."""

    def edit(d: dict) -> None:
        d["filters"]["optimized"]["axes"]["z"] = [
            {"f_hz": 1.0 + 0.5 * k, "zeta": 0.01, "rho1": 0.01, "rho2": 0.0} for k in range(n)
        ]

    return edit


# --- setups ------------------------------------------------------------------------------------------


def busy(seconds: float = 500.0, queued: tuple[float, ...] = ()) -> Callable[[Rig], None]:
    """Setup: an excitation of ``seconds`` running, and excitations of ``queued`` seconds behind it."""

    def setup(rig: Rig) -> None:
        name = rig.unique("busy")
        rig.must("stage/excite", {"spec": spec(seconds), "experiment": name})
        rig.wait_running(name)
        for s in queued:
            rig.must("stage/excite", {"spec": spec(s), "experiment": rig.unique("queued")})

    return setup


def used_name(name: str) -> Callable[[Rig], None]:
    """Setup: an experiment ``name`` queued and cancelled (so the name is in the stage's history)."""

    def setup(rig: Rig) -> None:
        rig.must("stage/excite", {"spec": spec(0.2), "experiment": name})
        rig.settle()

    return setup


def measure_job(name: str) -> Callable[[Rig], None]:
    """Setup: an FRD job ``name`` queued on the measurement service (it waits for or runs on the stage)."""

    def setup(rig: Rig) -> None:
        busy(500.0)(rig)  # the job's experiments queue behind this one: it stays active
        rig.must("measure/frd", {"name": name})

    return setup


def measure_flood(queued: int) -> Callable[[Rig], None]:
    """Setup: a measurement job running (its experiment behind a long one on the stage) and
    ``queued`` more waiting behind it."""

    def setup(rig: Rig) -> None:
        busy(500.0)(rig)
        first = rig.must("measure/frd", {})["job"]
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            jobs = {j["job"]: j["state"] for j in rig.ask("measure/status")["jobs"]}
            if jobs[first] == "running":
                break
            time.sleep(0.02)
        for _ in range(queued):
            rig.must("measure/frd", {})

    return setup


def planted(name: str, symlink_to: str | None = None) -> Callable[[Rig], None]:
    """Setup: a file (or a dangling symlink) ``name`` in the data directory."""

    def setup(rig: Rig) -> None:
        path = rig.data_dir / name
        if symlink_to is None:
            path.write_bytes(b"not yours")
        else:
            path.symlink_to(rig.root / symlink_to)

    return setup


# --- the cases -------------------------------------------------------------------------------------


def build_cases() -> list[Case]:
    c: list[Case] = []

    def add(name, category, target, payload, expect=REFUSED, fragment=None, setup=None, key=None):
        c.append(Case(name, category, target, payload, expect, fragment, setup, key))

    targets = [f"stage/{k}" for k in STAGE_COMMANDS] + [f"measure/{k}" for k in MEASURE_COMMANDS]

    # the payload itself, on every queryable
    huge = 9 << 20  # beyond bus.MAX_COMMAND_BYTES (8 MiB)
    for t in targets:
        add(f"{t}: not JSON", "payload", t, raw(b"hello stage"), fragment="not valid JSON")
        add(
            f"{t}: invalid UTF-8", "payload", t, raw(b'{"experiment": "\xff\xfe"}'), fragment="not valid JSON"
        )
        add(f"{t}: a JSON array", "payload", t, raw(b"[1, 2]"), fragment="must be a JSON object, got list")
        add(f"{t}: JSON null", "payload", t, raw(b"null"), fragment="must be a JSON object, got NoneType")
        add(f"{t}: NaN", "payload", t, raw(b'{"x": NaN}'), fragment="NaN")
        add(f"{t}: -Infinity", "payload", t, raw(b'{"x": -Infinity}'), fragment="Infinity")
        add(f"{t}: 33 levels deep", "payload", t, raw(nested(32).encode()), fragment="nested more than 32")
        add(
            f"{t}: 200000 levels deep",
            "payload",
            t,
            raw(nested(200_000).encode()),
            fragment="nested too deeply",
        )
        add(
            f"{t}: {huge >> 20} MiB",
            "payload",
            t,
            raw(b'{"x": "' + b"a" * huge + b'"}'),
            fragment="MAX_COMMAND_BYTES",
        )
        unknown = "expected a design result" if t == "stage/filter" else "'bogus'"  # a design has many keys
        add(f"{t}: an unknown key", "keys", t, obj({"bogus": 1}), fragment=unknown)
        add(
            f"{t}: an integer of 5000 digits",
            "payload",
            t,
            raw(b'{"x": 1' + b"0" * 5000 + b"}"),
            fragment="an integer of more than 4300 digits",
        )

    # empty payloads: a default request where the command has one
    add("stage/scan: no payload", "empty", "stage/scan", raw(None), ACCEPTED)
    add("stage/excite: empty payload", "empty", "stage/excite", raw(b""), fragment="missing 'spec'")
    add("stage/filter: empty payload", "empty", "stage/filter", raw(b""), fragment="expected a design result")
    add("stage/cancel: empty payload", "empty", "stage/cancel", raw(b""), fragment='"all": true')
    add("stage/status: no payload", "empty", "stage/status", raw(None), ACCEPTED)
    add("measure/frd: empty payload", "empty", "measure/frd", raw(b""), ACCEPTED)
    add("measure/spectra: no payload", "empty", "measure/spectra", raw(None), ACCEPTED)
    add("measure/status: empty payload", "empty", "measure/status", raw(b""), ACCEPTED)

    # experiment names on the stage (names, not paths: the stage writes no file)
    for label, value, fragment in (
        ("a newline", "a\nb", "printable"),
        ("NUL", "a\x00b", "printable"),
        ("DEL", "a\x7fb", "printable"),
        ("a C1 control (NEL)", "a\x85b", "printable"),
        ("a line separator U+2028", "a\u2028b", "printable"),
        ("a lone surrogate", "a\ud800b", "printable"),
        ("empty", "", "non-empty"),
        ("blanks", "   ", "non-empty"),
        ("201 characters", "n" * 201, "at most 200"),
        ("100000 characters", "n" * 100_000, "at most 200"),
    ):
        add(
            f"stage/excite: name with {label}",
            "names",
            "stage/excite",
            obj({"spec": spec(), "experiment": value}),
            fragment=fragment,
        )
    for label, value in (("an integer", 7), ("a list", ["a"]), ("an object", {"a": 1}), ("true", True)):
        add(
            f"stage/scan: name is {label}",
            "types",
            "stage/scan",
            obj({"experiment": value}),
            fragment="'experiment' must be a string",
        )
    for label, value in (
        ("../", "../../etc/passwd"),
        ("an absolute path", "/tmp/evil"),
        ("200 characters", "n" * 200),
    ):
        add(
            f"stage/excite: name {label} (accepted: not a path)",
            "names",
            "stage/excite",
            lambda rig, v=value: json.dumps({"spec": spec(), "experiment": rig.unique(v)[-200:]}).encode(),
            ACCEPTED,
        )
    add(
        "stage/excite: a name already used",
        "names",
        "stage/excite",
        excite("hb-dup"),
        fragment="already used",
        setup=used_name("hb-dup"),
    )

    # the multisine spec
    for key, value, fragment in (
        ("period_samples", -1000, "'period_samples' must be >= 2"),
        ("period_samples", 0, "'period_samples' must be >= 2"),
        ("period_samples", 1.5, "'period_samples' must be an integer"),
        ("period_samples", "1000", "'period_samples' must be an integer"),
        ("period_samples", 2**20 + 2, "max_period_samples"),
        ("period_samples", 10**18, "max_experiment_s"),
        ("period_samples", 10**400, "'period_samples'"),
        ("periods", 0, "'periods' must be >= 1"),
        ("periods", -5, "'periods' must be >= 1"),
        ("periods", 10**12, "max_experiment_s"),
        ("periods", 3001, "max_experiment_s"),
        ("periods", True, "'periods' must be an integer"),
        ("transient_periods", -1, "'transient_periods' must be >= 0"),
        ("transient_periods", None, "'transient_periods' must be an integer"),
        ("rate_hz", 10000.0, "differs from the loop rate"),
        ("rate_hz", 5000.001, "differs from the loop rate"),
        ("rate_hz", 0, "'rate_hz' must be a positive finite number"),
        ("rate_hz", -5000.0, "'rate_hz' must be a positive finite number"),
        ("rate_hz", "5000", "'rate_hz' must be a positive finite number"),
        ("rate_hz", 1e308, "differs from the loop rate"),
        ("format", "stagehil.multisine/2", "'format'"),
        ("inputs", ["w"], "'w' is not an axis name"),
        ("inputs", ["Z"], "'Z' is not an axis name"),
        ("inputs", "z", "'inputs' must be a list of strings"),
        ("inputs", [1], "'inputs' must be a list of strings"),
        ("inputs", [], "'inputs' must be non-empty"),
        ("lines", [], "'lines' must be a non-empty"),
        ("lines", [1.5, 2.5, 3.5, 5.5, 8.5], "'lines' must be a list of integers"),
        ("lines", [True, 2, 3, 5, 8], "'lines' must be a list of integers"),
        ("lines", [0, 2, 3, 5, 8], "bins must satisfy 0 < k"),
        ("lines", [1, 2, 3, 5, 500], "bins must satisfy 0 < k"),
        ("lines", [-1, 2, 3, 5, 8], "bins must satisfy 0 < k"),
        ("lines", [1, 2, 3, 5, 10**30], "'lines'"),
        ("lines", [3, 2, 1, 5, 8], "strictly increasing"),
        ("lines", [1, 1, 3, 5, 8], "strictly increasing"),
        ("amplitudes", [[1e-7] * 4], "'amplitudes' must have shape"),
        ("amplitudes", [[-1e-7] * 5], "is negative"),
        ("amplitudes", [["a"] * 5], "'amplitudes' must be a list"),
        ("amplitudes", [[1e-7, 1e-7, None, 1e-7, 1e-7]], "'amplitudes' must be a list"),
        ("amplitudes", [[1e-7] * 5, [1e-7] * 5], "'amplitudes' must have shape"),
        ("amplitudes", [[1e-2] * 5], "exceeds the limit"),
        ("amplitudes", [[1e300] * 5], "exceeds the limit"),
        ("amplitudes", 1e-7, "'amplitudes' must be a list"),
        ("phases", [[0.0] * 3], "'phases' must have shape"),
        ("phases", [[1e308] * 5], None),  # a finite phase is a phase
    ):
        expect = ACCEPTED if fragment is None else REFUSED
        label = repr(value) if len(repr(value)) < 40 else f"{repr(value)[:30]}..."
        add(
            f"stage/excite: spec {key} = {label}",
            "spec",
            "stage/excite",
            lambda rig, k=key, v=value: json.dumps(
                {"spec": spec(override={k: v}), "experiment": rig.unique("spec")}
            ).encode(),
            expect,
            fragment,
        )
    add(
        "stage/excite: spec duplicated axes",
        "spec",
        "stage/excite",
        excite(inputs=("z", "z")),
        fragment="duplicate input 'z'",
    )
    add(
        "stage/excite: spec missing lines",
        "spec",
        "stage/excite",
        obj({"spec": {k: v for k, v in spec().items() if k != "lines"}}),
        fragment="missing key(s) ['lines']",
    )
    add(
        "stage/excite: spec with an unknown key",
        "spec",
        "stage/excite",
        obj({"spec": {**spec(), "evil": 1}}),
        fragment="'evil'",
    )
    add(
        "stage/excite: spec is a string",
        "spec",
        "stage/excite",
        obj({"spec": "multisine"}),
        fragment="must be a JSON object, got str",
    )
    add(
        "stage/excite: spec is null",
        "spec",
        "stage/excite",
        obj({"spec": None}),
        fragment="must be a JSON object, got NoneType",
    )
    add(
        "stage/excite: spec of 601 s",
        "spec",
        "stage/excite",
        excite(seconds=601.0),
        fragment="max_experiment_s",
    )
    add(
        "stage/excite: 6 axes at 0.9 of the limit",
        "spec",
        "stage/excite",
        lambda rig: json.dumps(
            {
                "spec": spec(inputs=("x", "y", "z", "theta_x", "theta_y", "theta_z"), amplitude=1e-3),
                "experiment": rig.unique("six"),
            }
        ).encode(),
        ACCEPTED,
    )
    add(
        "stage/excite: a valid spec",
        "spec",
        "stage/excite",
        lambda rig: json.dumps({"spec": spec(), "experiment": rig.unique("ok")}).encode(),
        ACCEPTED,
    )
    add(
        "stage/excite: 400000 lines",
        "spec",
        "stage/excite",
        lambda rig: json.dumps(
            {
                "spec": spec(
                    period_samples=2**20,
                    override=dict(
                        lines=list(range(1, 400_001)),
                        amplitudes=[[1e-12] * 400_000],
                        phases=[[0.0] * 400_000],
                    ),
                )
            }
        ).encode(),
        ACCEPTED,
    )

    # the queue's bounds
    add(
        "stage/excite: one more than max_queued",
        "flood",
        "stage/excite",
        excite(seconds=1.0),
        fragment=f"max_queued = {MAX_QUEUED}",
        setup=busy(500.0, (1.0,) * MAX_QUEUED),
    )
    add(
        "stage/scan: one more than max_queued",
        "flood",
        "stage/scan",
        obj({}),
        fragment=f"max_queued = {MAX_QUEUED}",
        setup=busy(500.0, (1.0,) * MAX_QUEUED),
    )
    add(
        "stage/excite: beyond max_queued_s",
        "flood",
        "stage/excite",
        excite(seconds=350.0),
        fragment="max_queued_s",
        setup=busy(500.0, (300.0,)),
    )
    add(
        "stage/excite: queued behind a running one",
        "flood",
        "stage/excite",
        excite(seconds=1.0),
        ACCEPTED,
        setup=busy(500.0),
    )

    # cmd/cancel
    add(
        "stage/cancel: an unknown experiment",
        "cancel",
        "stage/cancel",
        obj({"experiment": "never-was"}),
        fragment="no experiment 'never-was'",
    )
    add(
        "stage/cancel: an ended experiment",
        "cancel",
        "stage/cancel",
        obj({"experiment": "hb-ended"}),
        fragment="'hb-ended' has already ended",
        setup=used_name("hb-ended"),
    )
    add(
        "stage/cancel: both keys",
        "cancel",
        "stage/cancel",
        obj({"experiment": "x", "all": True}),
        fragment='give either "experiment"',
    )
    add(
        "stage/cancel: all false",
        "cancel",
        "stage/cancel",
        obj({"all": False}),
        fragment='give either "experiment"',
    )
    add(
        "stage/cancel: all = 1",
        "cancel",
        "stage/cancel",
        obj({"all": 1}),
        fragment="'all' must be true or false",
    )
    add(
        "stage/cancel: all = 'yes'",
        "cancel",
        "stage/cancel",
        obj({"all": "yes"}),
        fragment="'all' must be true or false",
    )
    add(
        "stage/cancel: experiment = 5",
        "cancel",
        "stage/cancel",
        obj({"experiment": 5}),
        fragment="'experiment' must be a string",
    )
    add(
        "stage/cancel: experiment = null",
        "cancel",
        "stage/cancel",
        obj({"experiment": None}),
        fragment='give either "experiment"',
    )
    add("stage/cancel: all, nothing queued", "cancel", "stage/cancel", obj({"all": True}), ACCEPTED)
    add(
        "stage/cancel: the running experiment",
        "cancel",
        "stage/cancel",
        obj({"all": True}),
        ACCEPTED,
        setup=busy(500.0, (1.0,)),
    )

    # cmd/status
    add(
        "stage/status: a wrong-typed key",
        "types",
        "stage/status",
        obj({"verbose": "yes"}),
        fragment="'verbose'",
    )
    add("measure/status: a wrong-typed key", "types", "measure/status", obj({"job": 5}), fragment="'job'")

    # cmd/filter
    add("stage/filter: clear", "filter", "stage/filter", obj({"clear": True}), ACCEPTED)
    add(
        "stage/filter: clear = 'yes'",
        "filter",
        "stage/filter",
        obj({"clear": "yes"}),
        fragment="'clear' must be true or false",
    )
    add(
        "stage/filter: force = 1",
        "filter",
        "stage/filter",
        obj({"clear": True, "force": 1}),
        fragment="'force' must be true or false",
    )
    add(
        "stage/filter: wrong format",
        "filter",
        "stage/filter",
        obj({"format": "stagehil.design/0"}),
        fragment="expected a design result",
    )
    add("stage/filter: a genuine design", "filter", "stage/filter", lazy(genuine_design), ACCEPTED)
    add(
        "stage/filter: a genuine design while an experiment runs",
        "filter",
        "stage/filter",
        lazy(genuine_design),
        fragment="install filters between experiments",
        setup=busy(500.0),
    )
    add(
        "stage/filter: while an experiment is queued",
        "filter",
        "stage/filter",
        lazy(genuine_design),
        fragment="more queued",
        setup=busy(500.0, (1.0,)),
    )
    for factor in (0.5, 10.0, 20.0):
        add(
            f"stage/filter: rho x{factor}",
            "forged",
            "stage/filter",
            lazy(lambda f=factor: _scaled(genuine_design(), f)),
            fragment="its digest differs",
        )
    add(
        "stage/filter: a bank on an uncertified axis",
        "forged",
        "stage/filter",
        lazy(lambda: _added_axis(partial_design(), "theta_z")),
        fragment="'theta_z'",
    )
    add(
        "stage/filter: no binding",
        "forged",
        "stage/filter",
        lazy(edited_design(lambda d: d["stability"]["optimized"].pop("bank_digest"))),
        fragment="re-run the design",
    )
    add(
        "stage/filter: certificate unstable",
        "forged",
        "stage/filter",
        lazy(edited_design(lambda d: d["stability"]["optimized"].update(verdict="unstable"))),
        fragment="'unstable'",
    )
    add(
        "stage/filter: no certificate",
        "forged",
        "stage/filter",
        lazy(edited_design(lambda d: d.pop("stability"))),
        fragment="'stability'",
    )
    add(
        "stage/filter: 1200 resonances on z",
        "filter",
        "stage/filter",
        lazy(edited_design(oversized_bank(1200))),
        fragment="max_resonances_per_axis",
    )
    add(
        "stage/filter: filters is a list",
        "filter",
        "stage/filter",
        lazy(edited_design(lambda d: d.update(filters=[]))),
        fragment="'filters'",
    )
    add(
        "stage/filter: optimized bank is 5",
        "filter",
        "stage/filter",
        lazy(edited_design(lambda d: d["filters"].update(optimized=5))),
        fragment="'filters'",
    )
    add(
        "stage/filter: a resonance with f_hz 'a'",
        "filter",
        "stage/filter",
        lazy(edited_design(lambda d: d["filters"]["optimized"]["axes"]["z"][0].update(f_hz="a"))),
        fragment="'filters.optimized'",
    )
    add(
        "stage/filter: resonances is a string",
        "filter",
        "stage/filter",
        lazy(edited_design(lambda d: d["filters"]["optimized"]["axes"].update(z="abc"))),
        fragment="'filters.optimized'",
    )
    add(
        "stage/filter: axes is a string, force",
        "filter",
        "stage/filter",
        lazy(edited_design(lambda d: d.update(axes="xyz", force=True))),
        fragment="axes",
    )
    add(
        "stage/filter: made for another stage",
        "filter",
        "stage/filter",
        lazy(edited_design(lambda d: d.update(provenance={"stages": ["elsewhere"]}))),
        fragment="stage elsewhere",
    )

    # measurement names
    for label, value, fragment in (
        ("a newline", "a\nb", "control character"),
        ("NUL", "a\x00b", "control character"),
        ("a C1 control (NEL)", "a\x85b", "control character"),
        ("a line separator U+2028", "a\u2028b", "control character"),
        ("a lone surrogate", "a\ud800b", "surrogate"),
        ("an escaped byte surrogate", "a\udc80b", "surrogate"),
        ("../", "../escape", "a plain file name"),
        ("an absolute path", "/tmp/stagehil-escape", "a plain file name"),
        ("a backslash", "..\\escape", "a plain file name"),
        ("'..'", "..", "a plain file name"),
        ("'.'", ".", "a plain file name"),
        ("the journal's name", ".stagehil-jobs", "a plain file name"),
        ("empty", "", "a plain file name"),
        ("251 bytes", "n" * 251, "at most 250"),
        ("126 two-byte characters", "\u00fc" * 126, "at most 250"),
        ("100000 characters", "n" * 100_000, "at most 250"),
    ):
        add(
            f"measure/frd: name with {label}", "names", "measure/frd", obj({"name": value}), fragment=fragment
        )
        if label in ("../", "a newline"):
            add(
                f"measure/spectra: name with {label}",
                "names",
                "measure/spectra",
                obj({"name": value}),
                fragment=fragment,
            )
    for label, value in (("an integer", 3), ("a list", ["a"]), ("false", False)):
        add(
            f"measure/frd: name is {label}",
            "types",
            "measure/frd",
            obj({"name": value}),
            fragment="dataset name must be a string",
        )
    add(
        "measure/frd: a reserved Windows name (accepted on POSIX)",
        "names",
        "measure/frd",
        obj({"name": "CON"}),
        ACCEPTED,
    )
    add("measure/frd: 250 bytes", "names", "measure/frd", obj({"name": "n" * 250}), ACCEPTED)
    add(
        "measure/frd: a name with spaces and unicode",
        "names",
        "measure/frd",
        obj({"name": "FRD von Stufe ü 1"}),
        ACCEPTED,
    )
    add(
        "measure/frd: a name taken by a queued job",
        "names",
        "measure/frd",
        obj({"name": "twin"}),
        fragment="taken by job",
        setup=measure_job("twin"),
    )
    add(
        "measure/frd: an existing dataset",
        "names",
        "measure/frd",
        obj({"name": "planted"}),
        fragment="exists",
        setup=planted("planted.npz"),
    )
    add(
        "measure/spectra: an existing sidecar",
        "names",
        "measure/spectra",
        obj({"name": "side"}),
        fragment="exists",
        setup=planted("side.json"),
    )
    add(
        "measure/frd: a dangling symlink sidecar",
        "names",
        "measure/frd",
        obj({"name": "dangle"}),
        fragment="exists",
        setup=planted("dangle.json", "victim.json"),
    )

    # measurement designs
    add(
        "measure/frd: with a design",
        "design",
        "measure/frd",
        lazy(lambda: {"design": genuine_design()}),
        fragment="no design",
    )
    add(
        "measure/spectra: design is a string",
        "design",
        "measure/spectra",
        obj({"design": "x"}),
        fragment="stagehil.design/1",
    )
    add(
        "measure/spectra: design of another format",
        "design",
        "measure/spectra",
        obj({"design": {"format": "stagehil.frd/1"}}),
        fragment="stagehil.design/1",
    )
    add(
        "measure/spectra: design rho x10",
        "design",
        "measure/spectra",
        lazy(lambda: {"design": _scaled(genuine_design(), 10.0)}),
        fragment="its digest differs",
    )
    add(
        "measure/spectra: design with a bank on an uncertified axis",
        "design",
        "measure/spectra",
        lazy(lambda: {"design": _added_axis(partial_design(), "theta_z")}),
        fragment="'theta_z'",
    )
    add(
        "measure/spectra: design with 1200 resonances",
        "design",
        "measure/spectra",
        lazy(lambda: {"design": edited_design(oversized_bank(1200))()}),
        fragment="its digest differs",
    )
    add(
        "measure/spectra: design made for another stage",
        "design",
        "measure/spectra",
        lazy(lambda: {"design": edited_design(lambda d: d.update(provenance={"stages": ["elsewhere"]}))()}),
        fragment="stage elsewhere",
    )
    add(
        "measure/spectra: design made for another stage, forced",
        "design",
        "measure/spectra",
        lazy(
            lambda: {
                "design": edited_design(
                    lambda d: d.update(provenance={"stages": ["elsewhere"]}, force=True)
                )(),
                "name": "forced-design",
            }
        ),
        ACCEPTED,
    )
    add(
        "measure/spectra: a genuine design",
        "design",
        "measure/spectra",
        lazy(lambda: {"design": genuine_design(), "name": "with-design"}),
        ACCEPTED,
    )
    # wildcards: a command that changes state is answered only when addressed to its own key
    for target, wildcard, body in (
        ("stage/scan", "stagehil/stage/*/cmd/scan", {}),
        ("stage/excite", "stagehil/stage/**/cmd/excite", {"spec": spec()}),
        ("stage/cancel", "stagehil/stage/*/cmd/cancel", {"all": True}),
        ("stage/filter", "stagehil/stage/*/cmd/filter", {"clear": True}),
        ("measure/frd", "stagehil/measure/*/cmd/frd", {}),
        ("measure/spectra", "stagehil/*/hb1/cmd/spectra", {}),
    ):
        add(
            f"{wildcard}: a wildcard command",
            "wildcard",
            target,
            obj(body),
            fragment="wildcard",
            key=wildcard,
        )
    for target, wildcard in (
        ("stage/status", "stagehil/stage/*/cmd/status"),
        ("measure/status", "stagehil/measure/*/cmd/status"),
    ):
        add(f"{wildcard}: a wildcard status", "wildcard", target, obj({}), ACCEPTED, key=wildcard)

    # errors that would echo what they were sent
    long = "x" * 100_000
    add(
        "stage/cancel: a 100000-character name",
        "echo",
        "stage/cancel",
        obj({"experiment": long}),
        fragment="no experiment",
    )
    add(
        "stage/filter: clear = 100000 characters",
        "echo",
        "stage/filter",
        obj({"clear": long}),
        fragment="'clear'",
    )
    add(
        "stage/excite: 20000 duplicated inputs",
        "echo",
        "stage/excite",
        obj({"spec": spec(override={"inputs": ["w"] * 20_000})}),
        fragment="duplicate input 'w'",
    )
    add(
        "stage/excite: 20000 integer inputs",
        "echo",
        "stage/excite",
        obj({"spec": spec(override={"inputs": list(range(20_000))})}),
        fragment="'inputs' must be a list of strings",
    )
    add(
        "measure/frd: a newline in 100000 characters",
        "echo",
        "measure/frd",
        obj({"name": "a\n" + long}),
        fragment="control character",
    )
    add(
        "stage/scan: 100000 unknown keys",
        "echo",
        "stage/scan",
        obj({f"k{i}": 1 for i in range(100_000)}),
        fragment="unknown key(s)",
    )

    # numbers
    add(
        "stage/excite: rate_hz 1e400 (inf)",
        "spec",
        "stage/excite",
        lambda rig: json.dumps({"spec": spec()}).replace("5000.0", "1e400", 1).encode(),
        fragment="'rate_hz' must be a positive finite number",
    )
    add(
        "stage/filter: rho1 1e400 (inf)",
        "forged",
        "stage/filter",
        lambda rig: (
            json.dumps(
                edited_design(lambda d: d["filters"]["optimized"]["axes"]["z"][0].update(rho1=12345.678))()
            )
            .replace("12345.678", "1e400")
            .encode()
        ),
        fragment="'rho1' must be finite",
    )
    add(
        "stage/excite: exactly max_experiment_s",
        "spec",
        "stage/excite",
        lambda rig: json.dumps(
            {"spec": spec(override={"periods": 3000}), "experiment": rig.unique("longest")}
        ).encode(),
        ACCEPTED,
    )
    add(
        "stage/excite: spec format 5",
        "types",
        "stage/excite",
        obj({"spec": spec(override={"format": 5})}),
        fragment="'format'",
    )
    add(
        "stage/excite: spec phases 'x'",
        "types",
        "stage/excite",
        obj({"spec": spec(override={"phases": "x"})}),
        fragment="'phases'",
    )
    add(
        "stage/excite: spec amplitudes 3-D",
        "types",
        "stage/excite",
        obj({"spec": spec(override={"amplitudes": [[[1e-7]] * 5]})}),
        fragment="'amplitudes'",
    )
    add(
        "stage/filter: 33 resonances on z",
        "filter",
        "stage/filter",
        lazy(edited_design(oversized_bank(33))),
        fragment="33 resonances",
    )

    # the measurement service's queue
    add(
        "measure/frd: one more than its max_queued",
        "flood",
        "measure/frd",
        obj({}),
        fragment=f"max_queued = {MEASURE_MAX_QUEUED}",
        setup=measure_flood(MEASURE_MAX_QUEUED),
    )
    add(
        "measure/spectra: a design, one more than max_queued",
        "flood",
        "measure/spectra",
        lazy(lambda: {"design": genuine_design()}),
        fragment="max_queued",
        setup=measure_flood(MEASURE_MAX_QUEUED),
    )
    return c


def _scaled(d: dict, factor: float) -> dict:
    from certified_designs import scaled

    return scaled(d, "optimized", factor)


def _added_axis(d: dict, axis: str) -> dict:
    from certified_designs import with_added_axis

    return with_added_axis(d, "optimized", axis)


# --- the rig ---------------------------------------------------------------------------------------


@dataclass
class Rig:
    """The stage and the measurement service in this process, and a client session to both."""

    root: Path
    data_dir: Path = field(init=False)
    _names: int = 0

    def __enter__(self) -> Rig:
        import zenoh
        from stagehil import bus
        from stagehil.measure.service import MeasureService
        from stagehil.stage.runner import StageLoop
        from stagehil.stage.service import StageService
        from zenoh_helpers import client_session, free_port, wait_alive

        self.data_dir = self.root / "data"
        self.root.mkdir(parents=True, exist_ok=True)
        p_stage, p_measure = free_port(), free_port()
        self._loop = StageLoop(rate_hz=RATE, noise=False).__enter__()
        endpoint = f"tcp/127.0.0.1:{p_stage}"
        self._stage_session = zenoh.open(bus.zenoh_config("peer", listen=[endpoint]))
        self.stage = StageService(
            self._stage_session,
            STAGE,
            self._loop,
            max_queued=MAX_QUEUED,
            max_queued_s=MAX_QUEUED_S,
            listen=(endpoint,),
        )
        self.stage.start()
        self._measure_session = zenoh.open(
            bus.zenoh_config("peer", listen=[f"tcp/127.0.0.1:{p_measure}"], connect=[endpoint])
        )
        self.measure = MeasureService(
            self._measure_session, STAGE, self.data_dir, timeout_s=60.0, max_queued=MEASURE_MAX_QUEUED
        )
        self.session = client_session(p_stage, p_measure)
        wait_alive(self.session, bus.stage_key(STAGE))
        wait_alive(self.session, bus.measure_key(STAGE))
        self.measure.client.wait_alive(30.0)
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.session.close()
        finally:
            try:
                self.measure.close()
                self._measure_session.close()
            finally:
                self.stage.close()
                self._stage_session.close()
                self._loop.__exit__(None, None, None)

    def key(self, target: str) -> str:
        from stagehil import bus

        service, command = target.split("/", 1)
        if service == "stage":
            return bus.stage_cmd_key(STAGE, command)
        return bus.measure_key(STAGE, f"cmd/{command}")

    def send(
        self, target: str, payload: bytes | None, timeout: float = REPLY_S, key: str | None = None
    ) -> tuple[object, float]:
        """Send one raw payload to ``target`` (or to the key expression ``key``); ``(decoded reply
        or None, seconds)``. A reply that is not JSON is returned as its text."""
        t0 = time.perf_counter()
        kwargs = {} if payload is None else {"payload": payload}
        replies = list(self.session.get(key or self.key(target), timeout=timeout, **kwargs))
        seconds = time.perf_counter() - t0
        for r in replies:
            if r.ok is not None:
                text = r.ok.payload.to_bytes()
                try:
                    return json.loads(text), seconds
                except ValueError:
                    return text.decode("utf-8", "replace"), seconds
        return None, seconds

    def ask(self, target: str, body: dict | None = None) -> dict:
        reply, _ = self.send(target, json.dumps(body or {}).encode())
        if not isinstance(reply, dict):
            raise AssertionError(f"{target}: no JSON reply ({reply!r})")
        return reply

    def must(self, target: str, body: dict) -> dict:
        reply = self.ask(target, body)
        if reply.get("ok") is not True:
            raise AssertionError(f"setup {target} {str(body)[:80]} refused: {reply}")
        return reply

    def unique(self, stem: str) -> str:
        self._names += 1
        return f"{stem}-{self._names}"

    def wait_running(self, name: str, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if (self.ask("stage/status").get("current") or {}).get("id") == name:
                return
            time.sleep(0.02)
        raise AssertionError(f"setup: {name} did not start within {timeout} s")

    def settle(self, timeout: float = SETTLE_S) -> str | None:
        """Cancel everything on the stage until no measurement job is active and the stage is idle,
        then clear an installed filter; None, or why it did not settle."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            stage = self.ask("stage/status")
            jobs = self.ask("measure/status").get("jobs", [])
            active = [j["job"] for j in jobs if j.get("state") in ("queued", "running")]
            if stage.get("current") is None and not stage.get("queued") and not active:
                if stage.get("filter") is not None:
                    self.must("stage/filter", {"clear": True})
                return None
            self.ask("stage/cancel", {"all": True})
            time.sleep(0.05)
        return f"did not settle within {timeout:.0f} s (stage {stage.get('state')}, active jobs {active})"

    def files(self) -> dict[str, tuple[int, int]]:
        """Every path under the root (relative) with its size and mtime (symlinks not followed)."""
        out = {}
        for dirpath, dirnames, filenames in os.walk(self.root):
            for name in dirnames + filenames:
                p = Path(dirpath) / name
                try:
                    st = p.lstat()
                except FileNotFoundError:  # a temporary file renamed meanwhile (the journal)
                    continue
                out[str(p.relative_to(self.root))] = (st.st_size, st.st_mtime_ns)
        return out


def burst(rig: Rig, target: str, bodies: list[dict], timeout: float = REPLY_S) -> list[dict | None]:
    """Send every request of ``bodies`` to ``target`` at once (all queries issued before any reply
    is read); the decoded replies in order (None: no reply)."""
    pending = [
        rig.session.get(rig.key(target), payload=json.dumps(b).encode(), timeout=timeout) for b in bodies
    ]
    out: list[dict | None] = []
    for handler in pending:
        replies = [json.loads(r.ok.payload.to_bytes()) for r in handler if r.ok is not None]
        out.append(replies[0] if replies else None)
    return out


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_case(case: Case, rig: Rig) -> Outcome:
    """Set up ``case``, send it, judge the reply and what it left behind, and settle the rig."""
    if case.setup is not None:
        case.setup(rig)
    before = rig.files()
    payload = case.payload(rig)
    peak0 = _peak_mb()
    reply, seconds = rig.send(case.target, payload, key=case.key)
    del payload
    outcome = Outcome(case, reply if isinstance(reply, dict) else None, seconds)
    problem = _judge_reply(case, reply, seconds)
    settled = rig.settle()
    problem = problem or settled or _judge_alive(rig) or _judge_files(rig, before)
    outcome.peak_mb = _peak_mb()
    if problem is None and outcome.peak_mb - peak0 > MEMORY_STEP_MB:
        problem = f"peak memory grew by {outcome.peak_mb - peak0:.0f} MB (> {MEMORY_STEP_MB:.0f} MB)"
    outcome.problem = problem
    return outcome


def _judge_reply(case: Case, reply: object, seconds: float) -> str | None:
    if reply is None:
        return f"no reply within {REPLY_S:.0f} s (a hang)"
    if seconds > REPLY_S:
        return f"the reply took {seconds:.1f} s (> {REPLY_S:.0f} s)"
    if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
        return f"the reply is not a JSON object with a boolean 'ok': {str(reply)[:200]!r}"
    if case.expect == ACCEPTED:
        return None if reply["ok"] else f"refused, expected accepted: {str(reply.get('error'))[:300]}"
    if reply["ok"]:
        return f"silently accepted: {json.dumps(reply)[:200]}"
    error = reply.get("error")
    if not isinstance(error, str) or not error:
        return f"a refusal without an error message: {reply!r}"
    if "Traceback" in error or 'File "' in error:
        return f"a traceback in the error: {error[:300]}"
    if "internal error" in error:
        return f"an internal error: {error[:300]}"
    if _EXCEPTION_NAMES.search(error):
        return f"an exception class name in the error: {error[:300]}"
    if len(error) > MAX_ERROR_CHARS:
        return f"an error of {len(error)} characters (> {MAX_ERROR_CHARS}): it echoes the input"
    if case.fragment and case.fragment not in error:
        return f"the error lacks {case.fragment!r}: {error[:300]}"
    return None


def _judge_alive(rig: Rig) -> str | None:
    for target in ("stage/status", "measure/status"):
        reply, _ = rig.send(target, b"{}")
        if not isinstance(reply, dict) or reply.get("ok") is not True:
            return f"{target} does not answer after the case: {str(reply)[:200]}"
    return None


_DATASET = re.compile(r"[^\x00-\x1f\x7f-\x9f]+\.(npz|json)")


def _judge_files(rig: Rig, before: dict[str, tuple[int, int]]) -> str | None:
    after = rig.files()
    data = str(rig.data_dir.relative_to(rig.root))
    outside = sorted(
        p
        for p in set(after) | set(before)
        if p != data and not p.startswith(data + os.sep) and after.get(p) != before.get(p)
    )
    if outside:
        return f"written outside the data directory: {outside[:5]}"
    inside = [p[len(data) + 1 :] for p in after if p.startswith(data + os.sep)]
    from stagehil.measure.journal import JOURNAL_NAME

    odd = [p for p in inside if p != JOURNAL_NAME and (os.sep in p or not _DATASET.fullmatch(p))]
    if odd:
        return f"unexpected entries in the data directory: {odd[:5]}"
    return None


def run_all(
    cases: list[Case], root: Path, progress: Callable[[Outcome], None] | None = None
) -> list[Outcome]:
    """Run ``cases`` in order against one rig under ``root``."""
    outcomes = []
    with Rig(root) as rig:
        for case in cases:
            try:
                outcome = run_case(case, rig)
            except Exception as exc:  # a setup that failed, or the rig broke: report, go on
                outcome = Outcome(case, None, 0.0, f"the runner failed: {exc!r}"[:300])
                rig.settle()
            outcomes.append(outcome)
            if progress:
                progress(outcome)
    return outcomes
