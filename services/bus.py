"""Everything on the Zenoh bus in one place: session configuration, key expressions and codecs.

Key expressions (``<id>`` is a stage id, e.g. ``s1``):

- ``stagehil/stage/<id>``                liveliness token while the stage service runs
- ``stagehil/stage/<id>/signals``        signal batches (see below)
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
``phase`` (see ``PHASES``), with axes in ``services.axes.AXES`` order. Decode with
``np.frombuffer(payload, "<f8").reshape(rows, len(columns))``.

Commands take and return UTF-8 JSON: the reply is ``{"ok": true, ...}`` or ``{"ok": false,
"error": "..."}``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.axes import AXES

SIGNALS_FORMAT = "stagehil.signals/1"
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
    """Inverse of :func:`encode_signals`; raises ValueError on a malformed message."""
    try:
        meta = json.loads(bytes(attachment).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"signal batch attachment is not JSON: {exc}") from None
    if meta.get("format") != SIGNALS_FORMAT:
        raise ValueError(f"signal batch format {meta.get('format')!r}, expected {SIGNALS_FORMAT!r}")
    cols = meta["columns"]
    raw = np.frombuffer(bytes(payload), dtype="<f8")
    if raw.size != meta["rows"] * len(cols):
        raise ValueError(f"signal batch payload has {raw.size} values, expected {meta['rows']} x {len(cols)}")
    if tuple(cols) != COLUMNS:
        raise ValueError("signal batch columns differ from this version's COLUMNS")
    return SignalBatch(
        meta["stage"],
        int(meta["seq"]),
        meta["experiment"],
        raw.reshape(meta["rows"], len(cols)),
        int(meta.get("dropped", 0)),
        bool(meta.get("last", False)),
    )


def encode_json(obj: object) -> bytes:
    """Command / reply payloads: compact UTF-8 JSON."""
    return json.dumps(obj, separators=(",", ":")).encode()


def decode_json(payload: bytes | None, what: str = "payload") -> dict:
    """Parse a JSON object payload (empty -> ``{}``); raises ValueError naming ``what``."""
    if not payload:
        return {}
    try:
        obj = json.loads(bytes(payload).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what} is not valid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{what} must be a JSON object, got {type(obj).__name__}")
    return obj
