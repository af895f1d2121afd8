"""The Zenoh side of ``/stages``: who is alive (liveliness tokens), their status (the existing
``cmd/status`` queryables) and the stage's ``cmd/filter`` and ``cmd/cancel``, their replies passed
on as they are."""

from __future__ import annotations

import time

from stagehil import bus
from stagehil.stack.status import live_tokens, status_key

STAGE_TOKENS = "stagehil/stage/*"
ALIVE_POLL_S = 0.2  # how often is_alive asks again while the token is missing
MEASURE_TOKENS = "stagehil/measure/*"


class StageUnavailableError(RuntimeError):
    """No reply from the stage (not alive, or not reachable from this server's session)."""


def alive(session, pattern: str, timeout_s: float) -> list[str]:
    """The ids of the liveliness tokens matching ``pattern`` (``stagehil/<role>/*``), sorted."""
    return sorted({stage for _, stage in live_tokens(session, pattern, timeout_s)})


def is_alive(session, stage_id: str, timeout_s: float) -> bool:
    """Whether stage ``stage_id``'s liveliness token is seen within ``timeout_s`` (s). Asked again
    every ``ALIVE_POLL_S`` while it is missing: a stage whose link was dropped (a lease missed on a
    loaded machine) and that reconnects within the timeout counts as alive, not as gone."""
    key = bus.stage_key(stage_id)
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = max(deadline - time.monotonic(), ALIVE_POLL_S)
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=remaining)):
            return True
        if time.monotonic() + ALIVE_POLL_S >= deadline:
            return False
        time.sleep(ALIVE_POLL_S)


def query_all(session, keys: list[str], payload: dict, timeout_s: float) -> list[dict | None]:
    """Send every query at once, then collect: one JSON reply per key (None: no reply)."""
    handlers = [session.get(key, payload=bus.encode_json(payload), timeout=timeout_s) for key in keys]
    out: list[dict | None] = []
    for key, handler in zip(keys, handlers, strict=True):
        answer = None
        for reply in handler:
            if reply.ok is not None and answer is None:
                try:
                    answer = bus.decode_json(reply.ok.payload.to_bytes(), f"reply of {key}")
                except ValueError as exc:
                    answer = {"ok": False, "error": str(exc)}
        out.append(answer)
    return out


def overview(session, timeout_s: float) -> list[dict]:
    """Every alive stage and measurement service with its status: ``[{"id", "stage": {"alive",
    "status"}, "measurement": {"alive", "status"}}]`` (status None when it did not answer)."""
    stages = alive(session, STAGE_TOKENS, timeout_s)
    measures = alive(session, MEASURE_TOKENS, timeout_s)
    ids = sorted(set(stages) | set(measures))
    keys = [status_key("stage", i) for i in stages] + [status_key("measure", i) for i in measures]
    replies = dict(zip(keys, query_all(session, keys, {}, timeout_s), strict=True))
    return [
        {
            "id": i,
            "stage": {"alive": i in stages, "status": replies.get(status_key("stage", i))},
            "measurement": {"alive": i in measures, "status": replies.get(status_key("measure", i))},
        }
        for i in ids
    ]


def send_command(session, stage_id: str, command: str, payload: dict, timeout_s: float) -> dict:
    """Send the stage's ``cmd/<command>`` (``filter``, ``cancel``) and return its reply (``{"ok":
    true, ...}`` or ``{"ok": false, "error"}``) unchanged; StageUnavailableError if nobody answers."""
    key = bus.stage_cmd_key(stage_id, command)
    (answer,) = query_all(session, [key], payload, timeout_s)
    if answer is None:
        raise StageUnavailableError(f"stage {stage_id} did not answer {key} within {timeout_s} s")
    return answer
