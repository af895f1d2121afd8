"""``stagehil.api.stages.is_alive`` over real Zenoh sessions on loopback: a token that appears
within the timeout (a stage reconnecting after a dropped link) counts as alive; none does not."""

from __future__ import annotations

import threading
import time

import zenoh
from stagehil import bus
from stagehil.api.stages import is_alive
from zenoh_helpers import client_session, free_port


def _listening_peer() -> tuple[zenoh.Session, int]:
    port = free_port()
    return zenoh.open(bus.zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"])), port


def test_a_token_declared_while_is_alive_waits_counts_as_alive():
    stage, port = _listening_peer()
    api = client_session(port)
    tokens = []
    declare = threading.Timer(
        1.0, lambda: tokens.append(stage.liveliness().declare_token(bus.stage_key("late")))
    )
    try:
        declare.start()
        assert not is_alive(api, "late", 0.3)  # asked before the token exists: not alive
        assert is_alive(api, "late", 5.0)  # the token comes within the timeout
        assert is_alive(api, "late", 0.3)
    finally:
        declare.join()
        for t in tokens:
            t.undeclare()
        api.close()
        stage.close()


def test_no_token_is_not_alive_after_the_timeout():
    stage, port = _listening_peer()
    api = client_session(port)
    try:
        t0 = time.monotonic()
        assert not is_alive(api, "nobody", 1.0)
        assert time.monotonic() - t0 >= 0.8  # it kept asking, it did not give up at the first miss
    finally:
        api.close()
        stage.close()
