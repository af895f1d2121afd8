"""``stagehil status``: the live stages and measurement services, from their liveliness tokens,
with each stage's own status reply."""

from __future__ import annotations

import json
from dataclasses import dataclass

from stagehil import bus

LIVELINESS_ROOT = "stagehil/**"


@dataclass(frozen=True)
class Live:
    """One live service: ``kind`` stage | measure, its stage id, and its status reply (or None)."""

    kind: str
    stage: str
    status: dict | None

    @property
    def token(self) -> str:
        """``stage/<id>`` or ``measure/<id>`` (the key below ``stagehil/``)."""
        return f"{self.kind}/{self.stage}"


def parse_token(key: str) -> tuple[str, str] | None:
    """``(kind, stage id)`` of a liveliness key ``stagehil/stage/<id>`` or ``stagehil/measure/<id>``."""
    parts = key.split("/")
    if len(parts) == 3 and parts[0] == "stagehil" and parts[1] in ("stage", "measure") and parts[2]:
        return parts[1], parts[2]
    return None


def live_tokens(session, pattern: str = LIVELINESS_ROOT, timeout_s: float = 2.0) -> set[tuple[str, str]]:
    """``(kind, stage id)`` of every liveliness token matching ``pattern`` seen within ``timeout_s`` (s)."""
    found: set[tuple[str, str]] = set()
    for reply in session.liveliness().get(pattern, timeout=timeout_s):
        if reply.ok is not None and (parsed := parse_token(str(reply.ok.key_expr))) is not None:
            found.add(parsed)
    return found


def status_key(kind: str, stage: str) -> str:
    """The ``cmd/status`` queryable of a live service of ``kind`` stage | measure."""
    return bus.stage_cmd_key(stage, "status") if kind == "stage" else bus.measure_key(stage, "cmd/status")


def live_services(session, timeout_s: float = 2.0, with_status: bool = True) -> list[Live]:
    """Every live stage and measurement service visible from ``session``, sorted by token."""
    out = []
    for kind, stage in sorted(live_tokens(session, timeout_s=timeout_s)):
        status = None
        if with_status:
            for reply in session.get(status_key(kind, stage), payload=bus.encode_json({}), timeout=timeout_s):
                if reply.ok is not None:
                    try:
                        status = json.loads(reply.ok.payload.to_bytes())
                    except ValueError:
                        status = None
                    break
        out.append(Live(kind, stage, status))
    return out


def describe(live: Live) -> str:
    """One line for a terminal: token, state and the essentials of its status."""
    st = live.status
    if st is None:
        return f"{live.token:<24} alive, no status reply"
    if live.kind == "stage":
        line = f"{st.get('state', '?')}, filter {'installed' if st.get('filter') else 'none'}"
        if isinstance(st.get("current"), dict):
            line += f", running {st['current'].get('id', '?')}"
        return f"{live.token:<24} {line}, {len(st.get('history') or [])} experiment(s) done"
    jobs = st.get("jobs") if isinstance(st.get("jobs"), list) else []
    active = sum(isinstance(j, dict) and j.get("state") in ("queued", "running") for j in jobs)
    return f"{live.token:<24} serving, {len(jobs)} job(s), {active} active"
