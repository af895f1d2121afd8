"""Writing ``.rrd`` files and checking them with the rerun CLI that ships in the ``rerun-sdk`` wheel."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterable
from pathlib import Path

import rerun as rr
from stagehil.safefile import write_atomic
from stagehil.viz import analytics_off
from stagehil.viz.archetypes import Item, send

APPLICATION_ID = "stagehil"


def rerun_cli() -> Path:
    """The ``rerun`` executable of the installed ``rerun-sdk`` (the ``rerun_cli`` package)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if not exe.is_file():
        raise FileNotFoundError(f"the rerun CLI is not installed at {exe} (package rerun-sdk)")
    return exe


def cli_env() -> dict[str, str]:
    """The environment for rerun CLI processes: analytics off."""
    return dict(analytics_off(dict(os.environ)))


def new_recording(recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream of the ``stagehil`` application (no global state touched)."""
    return rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)


def recording_bytes(items: Iterable[Item], blueprint=None, recording_id: str | None = None) -> bytes:
    """``items`` (and the ``blueprint``) encoded as one ``.rrd`` recording, in memory."""
    rec = new_recording(recording_id)
    try:
        memory = rec.memory_recording()
        if blueprint is not None:
            rec.send_blueprint(blueprint)
        send(rec, items)
        rec.flush()
        return memory.drain_as_bytes()
    finally:
        rec.disconnect()


def write_rrd(
    path: Path | str, items: Iterable[Item], blueprint=None, recording_id: str | None = None
) -> Path:
    """Write ``items`` (and the ``blueprint``) to ``path`` as one recording with the product's one
    writer (``stagehil.safefile.write_atomic``); returns the path."""
    write_atomic(path, recording_bytes(items, blueprint, recording_id))
    return Path(path)


def verify(path: Path | str, timeout_s: float = 120.0) -> tuple[bool, str]:
    """``rerun rrd verify PATH``: (passed, its output)."""
    proc = subprocess.run(
        [str(rerun_cli()), "rrd", "verify", str(path)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=cli_env(),
        stdin=subprocess.DEVNULL,
    )
    return proc.returncode == 0, (proc.stdout + proc.stderr).strip()
