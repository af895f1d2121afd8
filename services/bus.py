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
"columns": [...], "dropped": k, "last": bool, "wall_time": s}``: ``seq`` counts every batch the
stage produced (a gap means lost batches), ``dropped`` how many the publisher itself had to drop
so far (paced stage, full queue), ``last`` marks the final batch of an experiment, ``wall_time``
is the publisher's wall clock (Unix time, s) when the stage handed the batch over (receive time
minus ``wall_time`` is the latency, on one host or with synchronized clocks); every sample also
carries a Zenoh timestamp (``sample.timestamp``, taken when it is put). Columns, in order: ``t``
(stage time, s), ``reference.<axis>``, ``error.<axis>``, ``plant_input.<axis>`` (the input of the
open loop G, after the excitation is added), ``excitation.<axis>``, ``region`` (0 = none, 1..8)
and ``phase`` (see ``PHASES``), with axes in ``stagehil.axes.AXES`` order. Decode with
``np.frombuffer(payload, "<f8").reshape(rows, len(columns))``.

End-of-experiment record (``stagehil.experiment/1``), published once after every experiment
(done, stopped or failed), after the experiment's last batch and through the same FIFO, never
dropped: UTF-8 JSON ``{"format": "stagehil.experiment/1", "stage": id, "experiment": str,
"state": "done" | "stopped" | "failed", "error": str | null, "samples": n, "batches": k,
"filter": <the stagehil.filterbank/1 installed during the run> | null, "design": {"provenance",
"forced", "overridden"} | null}`` (``design``: where the installed filters' design came from, see
``stagehil.provenance``, and whether it was installed by force); ``samples`` and
``batches`` count what the stage produced (published or dropped), ``error`` says why an
experiment stopped or failed. A client waits for this record, not for the batch flagged ``last``
(which a stopped or failed experiment never sends, and a slow network may drop).

Commands take and return UTF-8 JSON: the reply is ``{"ok": true, ...}`` or ``{"ok": false,
"error": "..."}`` (:func:`answer_query` answers every queryable of the product). A command payload
is at most ``MAX_COMMAND_BYTES`` (8 MiB; a design result with its iteration log is ~100 kB) and
nested at most ``stagehil.safefile.MAX_DEPTH`` levels; NaN and Infinity are not JSON and refused.
A command that changes state (all but ``status``) is answered only when queried by its own key, not
by a wildcard; a refusal's error is at most ``MAX_ERROR_CHARS`` characters.

Sessions (:func:`zenoh_config`): multicast scouting off, explicit endpoints, Zenoh's shared-memory
transport off (with it, a slow subscriber in another process on the same host lost batches
silently once the publisher's 16 MB pool ran out), and a lease of ``LEASE_MS`` with
``KEEP_ALIVES`` keep-alives per lease: the other peers drop a session's links, and with them its
liveliness tokens, once the lease *it announced* passed in silence (Zenoh's default is 10 s).
Each link queues up to ``TX_QUEUE_BATCHES`` batches of data (Zenoh's default is 2).
"""

from __future__ import annotations

import json
import logging
import math
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from stagehil import formats
from stagehil.axes import AXES
from stagehil.datafile import json_safe

LEASE_MS = 2000  # a peer silent for this long is dead: its links and liveliness tokens are dropped
KEEP_ALIVES = 4  # keep-alive messages per lease
TX_QUEUE_BATCHES = 16  # Zenoh batches (<= 64 KB each) queued per link for data-priority messages
MAX_COMMAND_BYTES = 8 << 20  # largest JSON payload decoded (commands, replies, records)
MAX_ERROR_CHARS = 1000  # a refusal's error is clipped to this (head and tail kept)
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
    """A ``zenoh.Config``: ``mode`` peer/client/router, explicit endpoints, multicast scouting off,
    shared memory off, lease ``LEASE_MS`` (see the module docstring).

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
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    cfg.insert_json5("transport/link/tx/lease", json.dumps(LEASE_MS))
    cfg.insert_json5("transport/link/tx/keep_alive", json.dumps(KEEP_ALIVES))
    # room for ~0.5 s of 10 kHz batches per link (Zenoh's default: 2 batches), so that a paced
    # stage whose sending thread is briefly starved of CPU does not drop for its fast subscribers
    cfg.insert_json5("transport/link/tx/queue/size/data", json.dumps(TX_QUEUE_BATCHES))
    return cfg


@contextmanager
def open_session(config) -> Iterator:
    """``zenoh.open(config)`` closed on exit; a close that fails (e.g. "close operation timed out"
    while a peer is stopped) is logged, not raised, so a service still exits cleanly."""
    import zenoh

    session = zenoh.open(config)
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as exc:
            logging.getLogger(__name__).warning("closing the zenoh session: %s", exc)


@dataclass(frozen=True)
class SignalBatch:
    """A batch of ``rows`` samples of every signal; ``data`` is (rows, len(COLUMNS)) float64."""

    stage: str
    seq: int
    experiment: str
    data: np.ndarray
    dropped: int = 0  # batches the publisher dropped so far (slow subscriber)
    last: bool = False  # the final batch of the experiment
    wall_time: float | None = None  # publisher's wall clock (Unix time, s) when it was handed over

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
    if batch.wall_time is not None:
        meta["wall_time"] = float(batch.wall_time)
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
    wall_time = meta.get("wall_time")
    if wall_time is not None and not (
        isinstance(wall_time, (int, float)) and not isinstance(wall_time, bool) and math.isfinite(wall_time)
    ):
        raise ValueError(f"signal batch 'wall_time' must be a number (Unix time, s), got {wall_time!r}")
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
        meta["stage"],
        meta["seq"],
        meta["experiment"],
        raw.reshape(rows, len(cols)),
        dropped,
        last,
        None if wall_time is None else float(wall_time),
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
    design: dict | None = None,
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
        "design": design,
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
    for key in ("filter", "design"):
        if rec.get(key) is not None and not isinstance(rec[key], dict):
            raise ValueError(f"experiment record {key!r} must be an object or null")
    return rec


def encode_json(obj: object) -> bytes:
    """Command / reply payloads: compact UTF-8 JSON (non-finite numbers as null)."""
    return json.dumps(json_safe(obj), separators=(",", ":"), allow_nan=False).encode()


def decode_json(payload: bytes | None, what: str = "payload") -> dict:
    """Parse a JSON object payload (empty -> ``{}``) of at most ``MAX_COMMAND_BYTES``; raises
    ValueError naming ``what``."""
    if not payload:
        return {}
    if len(payload) > MAX_COMMAND_BYTES:
        raise ValueError(
            f"{what} is {len(payload)} bytes, more than the bus's limit of {MAX_COMMAND_BYTES} bytes "
            "(MAX_COMMAND_BYTES); refused unread"
        )
    from stagehil.safefile import MAX_DEPTH, InputLimitError, loads_json_bounded

    try:
        obj = loads_json_bounded(bytes(payload).decode(), what, MAX_DEPTH)  # depth-limited
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what} is not valid JSON: {exc}") from None
    except InputLimitError as exc:
        raise ValueError(str(exc)) from None
    except ValueError as exc:  # json turns integer literals into int: Python's digit limit
        if "integer string conversion" not in str(exc):
            raise
        limit = sys.get_int_max_str_digits()
        raise ValueError(f"{what} is not valid JSON here: an integer of more than {limit} digits") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{what} must be a JSON object, got {type(obj).__name__}")
    return obj


def check_keys(request: dict, allowed: Sequence[str]) -> None:
    """ValueError naming the keys of a command's ``request`` that are not in ``allowed``."""
    unknown = sorted(set(request) - set(allowed))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown}; expected {list(allowed)}")


def clip_error(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """``text`` if at most ``limit`` characters, else its head and tail around a note of how much
    was left out (an error must not echo megabytes of what it was sent)."""
    if len(text) <= limit:
        return text
    head, tail = (limit * 2) // 3, limit // 4
    return f"{text[:head]} ...[{len(text) - head - tail} characters omitted]... {text[-tail:]}"


def answer_query(
    query,
    command: str,
    handle: Callable[[dict], dict],
    logger: logging.Logger,
    exact_key: str | None = None,
) -> None:
    """Answer one query of a queryable with a JSON reply, whatever happens.

    ``handle(request) -> reply``: the request is the query's JSON object payload (empty -> ``{}``).
    A ValueError (or KeyError) from decoding or from ``handle`` is a refusal ``{"ok": false,
    "error": "<command>: ..."}`` (clipped to ``MAX_ERROR_CHARS``); any other exception, or a reply
    that cannot be encoded, is an ``internal error`` reply and its traceback goes to ``logger``.
    With ``exact_key`` (commands that change state) a query whose key expression is not exactly
    ``exact_key`` (a wildcard such as ``stagehil/stage/*/cmd/scan``, which would reach every stage)
    is refused unread. The query is ended at once (even if replying fails because the querier
    went away)."""
    try:
        asked = str(query.key_expr)
        if exact_key is not None and asked != exact_key:
            raise ValueError(
                f"refused: the wildcard {asked} reaches every service it matches; send a command "
                f"that changes state to {exact_key} itself"
            )
        payload = query.payload.to_bytes() if query.payload is not None else None
        request = decode_json(payload, f"{command} request")
        reply = handle(request)
    except ValueError as exc:
        reply = {"ok": False, "error": clip_error(f"{command}: {exc}")}
    except KeyError as exc:
        reply = {"ok": False, "error": clip_error(f"{command}: missing key {exc}")}
    except RecursionError:
        reply = {"ok": False, "error": f"{command}: the request is nested too deeply to parse"}
    except Exception as exc:  # every query gets an answer: the caller must not wait in vain
        logger.exception("%s request failed", command)
        reply = {"ok": False, "error": f"{command}: internal error: {exc!r}"}
    try:
        payload = encode_json(reply)
    except Exception as exc:
        logger.exception("%s reply not encodable", command)
        error = f"{command}: internal error: reply not encodable: {exc!r}"
        payload = encode_json({"ok": False, "error": error})
    try:
        query.reply(query.key_expr, payload)
    except Exception as exc:  # e.g. the querier's session is gone
        logger.warning("%s: reply not sent: %s", command, exc)
    finally:
        query.drop()  # end the query now (a logged traceback may keep a reference to it)


class ChannelReader:
    """A subscriber with a Zenoh FIFO channel handler, read on a thread of its own: Zenoh's receive
    path only queues the sample, and ``on_sample(sample)`` runs on the reader thread (so a slow
    ``on_sample`` delays only this subscriber; once ``capacity`` samples wait, Zenoh holds back
    further ones: a free-running stage then slows down, a paced one drops for this link).

    ``liveliness=True`` subscribes to liveliness tokens instead (``history``: also the tokens that
    exist already); their samples are ``SampleKind.PUT`` (appeared) or ``DELETE`` (gone)."""

    def __init__(
        self,
        session,
        key: str,
        on_sample: Callable[[object], None],
        *,
        capacity: int = 1024,
        liveliness: bool = False,
        history: bool = False,
        name: str = "",
        logger: logging.Logger | None = None,
    ) -> None:
        import threading

        import zenoh

        self._log = logger or logging.getLogger(__name__)
        handler = zenoh.handlers.FifoChannel(capacity)
        if liveliness:
            self._sub = session.liveliness().declare_subscriber(key, handler, history=history)
        else:
            self._sub = session.declare_subscriber(key, handler)
        self._rx = self._sub.handler  # read here, so that undeclare is not blocked by recv()
        self._on_sample = on_sample
        self._closed = False
        self._thread = threading.Thread(target=self._read, name=name or f"read {key}", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while True:
            try:
                sample = self._rx.recv()
            except Exception:  # the channel is closed: the subscriber was undeclared
                return
            try:
                self._on_sample(sample)
            except Exception:
                self._log.exception("handling a sample on %s failed", self._sub.key_expr)

    def close(self, timeout: float = 2.0) -> None:
        """Undeclare; the reader thread ends once the queued samples are handled (up to ``timeout``)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._sub.undeclare()
        except Exception as exc:  # the session may be closed already
            self._log.debug("undeclare: %r", exc)
        self._thread.join(timeout)


class DuplicateIdError(RuntimeError):
    """Another service with the same id is alive on the bus."""


def _locator(endpoint: str) -> str:
    """The locator part of an endpoint (without ``?metadata`` and ``#config``)."""
    return endpoint.split("#", 1)[0].split("?", 1)[0]


def _probe(endpoint: str) -> str | None:
    """Why a TCP endpoint refuses a plain connection (None: it accepts one, or it is not TCP)."""
    import socket

    locator = _locator(endpoint)
    if not locator.startswith("tcp/"):
        return None
    host, _, port = locator[4:].rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
            return None
    except (OSError, ValueError) as exc:
        return getattr(exc, "strerror", None) or str(exc)


def unreachable_endpoints(session, connect: Sequence[str], wait_s: float = 3.0) -> dict[str, str]:
    """The ``connect`` endpoints through which no link is established, each with the reason: a
    TCP endpoint that refuses a plain connection is reported at once (e.g. ``Connection
    refused``), any other gets ``wait_s`` s for its link. Zenoh keeps retrying them all."""
    import time

    out: dict[str, str] = {}
    deadline = time.monotonic() + wait_s
    while True:
        linked = {str(link.dst) for link in session.info.links()}
        missing = [e for e in connect if _locator(e) not in linked and e not in out]
        for endpoint in missing:
            if (reason := _probe(endpoint)) is not None:
                out[endpoint] = reason
        missing = [e for e in missing if e not in out]
        if not missing:
            return out
        if time.monotonic() >= deadline:
            break
        time.sleep(0.1)
    for endpoint in missing:
        if not _locator(endpoint).startswith("tcp/"):  # a TCP endpoint that accepts may still link
            out[endpoint] = f"no link established within {wait_s:g} s"
    return out


def reachability_warnings(
    session, what: str, listen: Sequence[str], connect: Sequence[str], wait_s: float = 3.0
) -> list[str]:
    """Warnings for a service that others may not reach: no endpoint at all, or ``connect``
    endpoints that cannot be reached (``what`` names the service in the messages)."""
    if not listen and not connect:
        return [
            f"{what}: no listen and no connect endpoint: no other process can reach it "
            "(multicast scouting is off); pass --listen tcp/127.0.0.1:PORT or --connect ENDPOINT"
        ]
    return [
        f"{what}: cannot reach connect endpoint {e}: {reason} (Zenoh keeps retrying)"
        for e, reason in unreachable_endpoints(session, connect, wait_s).items()
    ]


def refuse_duplicate(session, token_key: str, status_key: str, what: str, attempts: int = 3) -> None:
    """Raise :class:`DuplicateIdError` if the liveliness token ``token_key`` is alive on the bus,
    naming where its owner runs (host, pid, endpoints, from its ``status_key`` queryable)."""
    import time

    for attempt in range(attempts):  # tokens of peers just connected to may still be on their way
        if any(r.ok is not None for r in session.liveliness().get(token_key, timeout=1.0)):
            break
        if attempt + 1 < attempts:
            time.sleep(0.3)
    else:
        return
    where = "where it runs is unknown: its status did not answer"
    for reply in session.get(status_key, timeout=2.0):
        if reply.ok is None:
            continue
        try:
            status = decode_json(reply.ok.payload.to_bytes(), "status reply")
        except ValueError:
            continue
        endpoints = ", ".join(status.get("listen") or []) or "no explicit endpoint"
        where = f"host {status.get('host')}, pid {status.get('pid')}, listening on {endpoints}"
        break
    raise DuplicateIdError(f"{what} is already running on the bus ({where}); stop it or choose another id")
