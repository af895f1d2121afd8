"""Everything on the Zenoh bus in one place: session configuration, key expressions and codecs.

Key expressions (``<id>`` is a stage id, e.g. ``s1``):

- ``stagehil/stage/<id>``                liveliness token while the stage service runs
- ``stagehil/stage/<id>/signals``        signal batches (see below)
- ``stagehil/stage/<id>/experiments``    one end-of-experiment record per experiment (see below)
- ``stagehil/stage/<id>/cmd/<name>``     queryables: ``scan``, ``excite``, ``filter``, ``status``
- ``stagehil/measure/<id>``              liveliness token while its measurement service runs
- ``stagehil/measure/<id>/datasets``     notices of datasets written by the measurement service
- ``stagehil/measure/<id>/cmd/<name>``   queryables of the measurement service

Signal batch encoding (``stagehil.signals/1``), for subscribers that are not ours: the payload is
a row-major ``(rows, len(columns))`` matrix of little-endian float64; the attachment is UTF-8
JSON ``{"format": "stagehil.signals/1", "stage": id, "seq": n, "experiment": str, "rows": r,
"columns": [...], "dropped": k, "last": bool}``: ``seq`` counts every batch the stage produced
(a gap means lost batches), ``dropped`` how many the publisher itself had to drop so far (slow
subscriber), ``last`` marks the final batch of an experiment. Columns, in order: ``t`` (stage
time, s), ``reference.<axis>``, ``error.<axis>``, ``plant_input.<axis>`` (the input of the open
loop G, after the excitation is added), ``excitation.<axis>``, ``region`` (0 = none, 1..8) and
``phase`` (see ``PHASES``), with axes in ``stagehil.axes.AXES`` order. Decode with
``np.frombuffer(payload, "<f8").reshape(rows, len(columns))``.

End-of-experiment record (``stagehil.experiment/1``), published once after every experiment
(done, stopped or failed), after the experiment's last batch and through the same FIFO, never
dropped: UTF-8 JSON ``{"format": "stagehil.experiment/1", "stage": id, "experiment": str,
"state": "done" | "stopped" | "failed", "error": str | null, "samples": n, "batches": k,
"filter": <the stagehil.filterbank/1 installed during the run> | null}``; ``samples`` and
``batches`` count what the stage produced (published or dropped), ``error`` says why an
experiment stopped or failed. A client waits for this record, not for the batch flagged ``last``
(which a stopped or failed experiment never sends, and a slow network may drop).

Commands take and return UTF-8 JSON: the reply is ``{"ok": true, ...}`` or ``{"ok": false,
"error": "..."}``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from stagehil import formats
from stagehil.axes import AXES
from stagehil.datafile import json_safe

SIGNALS_FORMAT = formats.SIGNALS
EXPERIMENT_FORMAT = formats.EXPERIMENT
EXPERIMENT_STATES = ("done", "stopped", "failed")
PHASES = ("idle", "accelerate", "constant", "decelerate", "step", "excite")
SIGNAL_GROUPS = ("reference", "error", "plant_input", "excitation")
COLUMNS: tuple[str, ...] = (
    "t",
    *(f"{group}.{axis}" for group in SIGNAL_GROUPS for axis in AXES),
    "region",
    "phase",
)


def stage_key(stage_id: str) -> str:
    """The liveliness key of a stage."""
    _check_id(stage_id)
    return f"stagehil/stage/{stage_id}"


def signals_key(stage_id: str) -> str:
    return f"{stage_key(stage_id)}/signals"


def experiments_key(stage_id: str) -> str:
    """The end-of-experiment records of a stage (``stagehil.experiment/1``)."""
    return f"{stage_key(stage_id)}/experiments"


def stage_cmd_key(stage_id: str, command: str) -> str:
    return f"{stage_key(stage_id)}/cmd/{command}"


def measure_key(stage_id: str, leaf: str = "") -> str:
    """``stagehil/measure/<id>/<leaf>`` (``datasets`` or ``cmd/<name>``); without ``leaf`` the
    liveliness token of the measurement service of stage ``<id>``."""
    _check_id(stage_id)
    return f"stagehil/measure/{stage_id}" + (f"/{leaf}" if leaf else "")


def _check_id(stage_id: str) -> None:
    if not stage_id or any(c in stage_id for c in "/*$?#") or stage_id.strip() != stage_id:
        raise ValueError(f"invalid stage id {stage_id!r}: no '/', '*', '$', '?', '#' or surrounding spaces")


def zenoh_config(
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
):
    """A ``zenoh.Config``: ``mode`` peer/client/router, explicit endpoints, multicast scouting off.

    Without ``listen`` a router would bind every interface: callers running a router should pass
    an explicit loopback endpoint, e.g. ``tcp/127.0.0.1:7447``.
    """
    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return cfg


@dataclass(frozen=True)
class SignalBatch:
    """A batch of ``rows`` samples of every signal; ``data`` is (rows, len(COLUMNS)) float64."""

    stage: str
    seq: int
    experiment: str
    data: np.ndarray
    dropped: int = 0  # batches the publisher dropped so far (slow subscriber)
    last: bool = False  # the final batch of the experiment

    def column(self, name: str) -> np.ndarray:
        """One column by name, (rows,)."""
        return self.data[:, COLUMNS.index(name)]

    def group(self, group: str) -> np.ndarray:
        """All axes of one signal group, (rows, 6)."""
        start = COLUMNS.index(f"{group}.{AXES[0]}")
        return self.data[:, start : start + len(AXES)]

    @property
    def t(self) -> np.ndarray:
        return self.data[:, 0]


def encode_signals(batch: SignalBatch) -> tuple[bytes, bytes]:
    """``(payload, attachment)`` of a batch in the ``stagehil.signals/1`` encoding."""
    data = np.ascontiguousarray(batch.data, dtype="<f8")
    if data.ndim != 2 or data.shape[1] != len(COLUMNS):
        raise ValueError(f"signal batch data must be (rows, {len(COLUMNS)}), got {data.shape}")
    meta = {
        "format": SIGNALS_FORMAT,
        "stage": batch.stage,
        "seq": batch.seq,
        "experiment": batch.experiment,
        "rows": data.shape[0],
        "columns": list(COLUMNS),
        "dropped": batch.dropped,
        "last": batch.last,
    }
    return data.tobytes(), json.dumps(meta).encode()


def decode_signals(payload: bytes, attachment: bytes) -> SignalBatch:
    """Inverse of :func:`encode_signals`; raises ValueError (only) on a malformed message."""
    try:
        meta = json.loads(bytes(attachment).decode())
    except (TypeError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"signal batch attachment is not JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise ValueError(f"signal batch attachment must be a JSON object, got {type(meta).__name__}")
    if meta.get("format") != SIGNALS_FORMAT:
        raise ValueError(f"signal batch format {meta.get('format')!r}, expected {SIGNALS_FORMAT!r}")
    missing = [k for k in ("stage", "seq", "experiment", "rows", "columns") if k not in meta]
    if missing:
        raise ValueError(f"signal batch attachment lacks {missing}")
    cols, rows = meta["columns"], meta["rows"]
    if not isinstance(cols, list) or not all(isinstance(c, str) for c in cols):
        raise ValueError("signal batch 'columns' must be a list of strings")
    for key in ("rows", "seq"):
        if not _is_count(meta[key]):
            raise ValueError(f"signal batch {key!r} must be an integer >= 0, got {meta[key]!r}")
    dropped = meta.get("dropped", 0)
    if not _is_count(dropped):
        raise ValueError(f"signal batch 'dropped' must be an integer >= 0, got {dropped!r}")
    last = meta.get("last", False)
    if not isinstance(last, bool):
        raise ValueError(f"signal batch 'last' must be true or false, got {last!r}")
    for key in ("stage", "experiment"):
        if not isinstance(meta[key], str):
            raise ValueError(f"signal batch {key!r} must be a string, got {meta[key]!r}")
    try:
        buf = bytes(payload)
    except TypeError as exc:
        raise ValueError(f"signal batch payload is not bytes: {exc}") from None
    if len(buf) % 8:
        raise ValueError(f"signal batch payload has {len(buf)} bytes, not a whole number of float64")
    raw = np.frombuffer(buf, dtype="<f8")
    if raw.size != rows * len(cols):
        raise ValueError(f"signal batch payload has {raw.size} values, expected {rows} x {len(cols)}")
    if tuple(cols) != COLUMNS:
        raise ValueError("signal batch columns differ from this version's COLUMNS")
    return SignalBatch(
        meta["stage"], meta["seq"], meta["experiment"], raw.reshape(rows, len(cols)), dropped, last
    )


def _is_count(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def experiment_record(
    stage: str,
    experiment: str,
    state: str,
    *,
    error: str | None,
    samples: int,
    batches: int,
    filter: dict | None,
) -> dict:
    """An end-of-experiment record (``stagehil.experiment/1``, see the module docstring)."""
    if state not in EXPERIMENT_STATES:
        raise ValueError(f"experiment state must be one of {EXPERIMENT_STATES}, got {state!r}")
    return {
        "format": EXPERIMENT_FORMAT,
        "stage": stage,
        "experiment": experiment,
        "state": state,
        "error": error,
        "samples": int(samples),
        "batches": int(batches),
        "filter": filter,
    }


def decode_experiment_record(payload: bytes) -> dict:
    """Parse and check an end-of-experiment record; raises ValueError on a malformed one."""
    rec = decode_json(payload, "experiment record")
    if rec.get("format") != EXPERIMENT_FORMAT:
        raise ValueError(f"experiment record format {rec.get('format')!r}, expected {EXPERIMENT_FORMAT!r}")
    if not isinstance(rec.get("experiment"), str):
        raise ValueError(f"experiment record 'experiment' must be a string, got {rec.get('experiment')!r}")
    if rec.get("state") not in EXPERIMENT_STATES:
        raise ValueError(
            f"experiment record 'state' must be one of {EXPERIMENT_STATES}, got {rec.get('state')!r}"
        )
    for key in ("samples", "batches"):
        if not _is_count(rec.get(key)):
            raise ValueError(f"experiment record {key!r} must be an integer >= 0, got {rec.get(key)!r}")
    if rec.get("error") is not None and not isinstance(rec["error"], str):
        raise ValueError(f"experiment record 'error' must be a string or null, got {rec['error']!r}")
    if rec.get("filter") is not None and not isinstance(rec["filter"], dict):
        raise ValueError("experiment record 'filter' must be an object or null")
    return rec


def encode_json(obj: object) -> bytes:
    """Command / reply payloads: compact UTF-8 JSON (non-finite numbers as null)."""
    return json.dumps(json_safe(obj), separators=(",", ":"), allow_nan=False).encode()


def decode_json(payload: bytes | None, what: str = "payload") -> dict:
    """Parse a JSON object payload (empty -> ``{}``); raises ValueError naming ``what``."""
    if not payload:
        return {}
    from stagehil.safefile import MAX_DEPTH, InputLimitError, loads_json_bounded

    try:
        obj = loads_json_bounded(bytes(payload).decode(), what, MAX_DEPTH)  # depth-limited
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what} is not valid JSON: {exc}") from None
    except InputLimitError as exc:
        raise ValueError(str(exc)) from None
    if not isinstance(obj, dict):
        raise ValueError(f"{what} must be a JSON object, got {type(obj).__name__}")
    return obj
