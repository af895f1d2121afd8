"""``stagehil router``: a Zenoh router in this Python process (no ``zenohd`` binary needed).

Stands in for the ``eclipse/zenoh`` image on one machine. It listens only where told (a router
given no ``listen`` endpoint would bind every interface, so one is required).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence

from stagehil import bus

log = logging.getLogger("stagehil.router")


def serve(listen: Sequence[str], connect: Sequence[str] = (), stop: threading.Event | None = None) -> None:
    """Route between the sessions connected to ``listen`` (and the routers in ``connect``) until
    ``stop`` is set. Raises ValueError without a listen endpoint."""
    import zenoh

    if not listen:
        raise ValueError("a router needs at least one --listen endpoint (e.g. tcp/127.0.0.1:7447)")
    stop = stop if stop is not None else threading.Event()
    with zenoh.open(bus.zenoh_config("router", listen=tuple(listen), connect=tuple(connect))):
        log.info("zenoh router listening on %s", ", ".join(listen))
        stop.wait()
    log.info("zenoh router stopped")
