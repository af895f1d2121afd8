"""``stagehil up``: the whole stack on one machine as supervised child processes.

A Zenoh router (this package's Python router, listening on loopback only), then every service of
:func:`stagehil.stack.topology.services` as a Zenoh client behind it. Each child runs
``python -m stagehil.cli ...`` in its own process group with its output in ``<data>/logs/<name>.log``;
a child that dies is reported with the last lines of its log and restarted once (a second death
is reported and the child stays down). SIGINT/SIGTERM (or :meth:`Stack.stop`) ends every child
within 10 s (SIGTERM, then SIGKILL), and children are asked by the kernel to stop if the
supervisor itself dies (``PR_SET_PDEATHSIG``), so no orphan survives.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from stagehil import bus
from stagehil.safefile import open_append
from stagehil.stack.topology import Placement, Service, recording_path, services

STOP_GRACE_S = 8.0  # SIGTERM -> SIGKILL; the whole stop stays under 10 s
TAIL_LINES = 15
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def log_tail(path: Path, lines: int = TAIL_LINES) -> list[str]:
    """The last ``lines`` lines of a child's log (empty if there is none)."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return []
    return text.splitlines()[-lines:]


@dataclass
class Child:
    """One supervised process: its service, log file, process and restart count."""

    service: Service
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    down: bool = False  # died after its one restart
    exits: list[int] = field(default_factory=list)


class Stack:
    """The running stack (see the module docstring). ``report`` receives one line per event."""

    def __init__(
        self,
        stages: tuple[str, ...],
        data_dir: Path,
        api_port: int = 8000,
        router_port: int | None = None,
        report: Callable[[str], None] = print,
        with_viz: bool = True,
    ) -> None:
        self.data_dir = Path(data_dir).resolve()
        self.router_port = router_port or free_port()
        self.router = f"tcp/127.0.0.1:{self.router_port}"
        self.api_port = api_port
        self.report = report
        where = Placement(router=self.router, data_dir=str(self.data_dir), api_port=api_port)
        planned = [s for s in services(stages, where) if with_viz or s.role != "viz"]
        self.stages = stages
        self.logs = self.data_dir / "logs"
        router = Service("router", "router", ("router", "--listen", self.router))
        self.children = [Child(s, self.logs / f"{s.name}.log") for s in (router, *planned)]
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._watcher: threading.Thread | None = None

    # --- where things are ------------------------------------------------------------------

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    def recordings(self) -> dict[str, Path]:
        return {s: Path(recording_path(str(self.data_dir), s)) for s in self.stages}

    def summary(self) -> list[str]:
        """Where everything is, for the terminal."""
        lines = [
            f"router     {self.router} (loopback only)",
            f"REST API   {self.api_url}  (docs: {self.api_url}/docs)",
            f"data       {self.data_dir}",
            f"logs       {self.logs}",
        ]
        lines += [f"recording  {p}  (stage {s})" for s, p in self.recordings().items()]
        lines += [
            f"child      {c.service.name:<12} pid {c.proc.pid if c.proc else '-'}" for c in self.children
        ]
        return lines

    # --- lifecycle --------------------------------------------------------------------------

    def start(self, ready_timeout_s: float = 120.0) -> None:
        """Start the router and every service in order, each ready before the next; then watch
        them. Raises RuntimeError (after stopping what was started) if one does not come up."""
        self.logs.mkdir(parents=True, exist_ok=True)
        (self.data_dir / "recordings").mkdir(parents=True, exist_ok=True)
        import zenoh

        router, *services_ = self.children
        try:
            self._spawn(router)
            self._wait_ready(router, ready_timeout_s)
            # one client session of the router watches the services' liveliness tokens appear
            with zenoh.open(bus.zenoh_config("client", connect=[self.router])) as session:
                for child in services_:
                    self._spawn(child)
                    self._wait_ready(child, ready_timeout_s, session)
        except BaseException:
            self.stop()
            raise
        self._watcher = threading.Thread(target=self._watch, name="stagehil-up-watch", daemon=True)
        self._watcher.start()

    def _spawn(self, child: Child) -> None:
        child.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open_append(child.log_path) as log:  # a symlink planted at the log is not followed
            child.proc = subprocess.Popen(
                [sys.executable, "-m", "stagehil.cli", *child.service.argv],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                preexec_fn=_die_with_parent,  # prctl only: safe between fork and exec
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )

    def _wait_ready(self, child: Child, timeout_s: float, session=None) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            assert child.proc is not None
            if child.proc.poll() is not None:
                tail = "\n    ".join(log_tail(child.log_path))
                code = child.proc.returncode
                name = child.service.name
                raise RuntimeError(f"{name} exited with code {code} while starting:\n    {tail}")
            if self._is_ready(child, session):
                return
            time.sleep(0.2)
        raise RuntimeError(
            f"{child.service.name} was not ready within {timeout_s:.0f} s (log: {child.log_path})"
        )

    def _is_ready(self, child: Child, session) -> bool:
        svc = child.service
        if svc.role == "router":
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.router_port), 0.2):
                return True
            return False
        if svc.role == "api":
            try:
                with urllib.request.urlopen(f"{self.api_url}/health", timeout=1.0) as r:
                    return r.status == 200
            except OSError:
                return False
        if svc.role in ("stage", "measure"):
            key = bus.stage_key(svc.stage) if svc.role == "stage" else bus.measure_key(svc.stage)
            return any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0))
        return True  # viz: running is ready

    def _watch(self) -> None:
        while not self._stopping.wait(0.5):
            for child in self.children:
                with self._lock:
                    if self._stopping.is_set() or child.down or child.proc is None:
                        continue
                    code = child.proc.poll()
                    if code is None:
                        continue
                    child.exits.append(code)
                    tail = log_tail(child.log_path)
                    self.report(
                        f"{child.service.name} died (exit code {code}); last lines of {child.log_path}:"
                    )
                    for line in tail:
                        self.report(f"    {line}")
                    if child.restarts >= 1:
                        child.down = True
                        self.report(f"{child.service.name} died again after its restart: left down")
                        continue
                    child.restarts += 1
                    self.report(f"{child.service.name}: restarting (once)")
                    self._spawn(child)

    def alive(self) -> dict[str, bool]:
        """Which children are running now."""
        return {c.service.name: c.proc is not None and c.proc.poll() is None for c in self.children}

    def stop(self) -> None:
        """SIGTERM every child (services first, the router last), SIGKILL after the grace time."""
        self._stopping.set()
        with self._lock:
            running = [
                c.proc for c in reversed(self.children) if c.proc is not None and c.proc.poll() is None
            ]
            for proc in running:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
            deadline = time.monotonic() + STOP_GRACE_S
            for proc in running:
                try:
                    proc.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.report(f"pid {proc.pid} ignored SIGTERM for {STOP_GRACE_S:.0f} s: killed")
            for proc in running:  # whatever is left, and any grandchild in the groups
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=1.0)
        if self._watcher is not None and self._watcher is not threading.current_thread():
            self._watcher.join(timeout=2.0)
