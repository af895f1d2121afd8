"""Writing ``.rrd`` files and checking them with the rerun CLI that ships in the ``rerun-sdk`` wheel."""

from __future__ import annotations

import contextlib
import os
import subprocess
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import rerun as rr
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


@contextlib.contextmanager
def replacing(path: Path | str) -> Iterator[Path]:
    """A fresh temporary file beside ``path`` (created exclusively, so never a planted symlink) that
    replaces ``path`` when the block succeeds (a symlink at ``path`` is replaced, not followed) and
    is removed when it fails."""
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_rrd(
    path: Path | str, items: Iterable[Item], blueprint=None, recording_id: str | None = None
) -> Path:
    """Write ``items`` (and the ``blueprint``) to ``path`` as one recording; returns the path
    (written to a temporary file first, see :func:`replacing`)."""
    path = Path(path)
    with replacing(path) as tmp:
        rec = new_recording(recording_id)
        try:
            rec.save(tmp, default_blueprint=blueprint)
            send(rec, items)
            rec.flush()
        finally:
            rec.disconnect()
    return path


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
