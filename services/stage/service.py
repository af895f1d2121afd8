"""The stage service: the HIL loop (``StageLoop``) behind Zenoh.

- publishes signal batches on ``stagehil/stage/<id>/signals`` (``stagehil.bus`` encoding) through
  ``stagehil.stage.publisher.SignalPublisher``. Free-running, a slow subscriber makes the loop
  wait: the simulation slows to its pace and nothing is lost. Paced (real time), the loop never
  waits for the network: a slow subscriber's link drops its own batches (``seq`` shows the gap);
- after every experiment (done, stopped or failed) publishes one end-of-experiment record on
  ``stagehil/stage/<id>/experiments``, through the same FIFO after the experiment's batches,
  never dropped;
- answers ``stagehil/stage/<id>/cmd/{scan,excite,filter,cancel,status}`` (JSON in, JSON out);
- holds the liveliness token ``stagehil/stage/<id>`` while it runs.

Experiments run one at a time on a worker thread, in the order they were asked for. Stage time
advances only while an experiment runs (the plant is held in between). Experiment names are
unique per stage run; an experiment is at most ``max_experiment_s`` of stage time. Once the FMU
has failed the stage refuses new experiments and its status says ``failed`` with the reason.

Bounds: at most ``max_queued`` experiments wait behind the running one, and the experiments
queued and running hold at most ``max_queued_s`` of stage time; a queued experiment holds its
description (a multisine spec, a scan's segments: kilobytes), never its samples, which the loop
generates a block at a time. ``cmd/cancel`` ends a queued experiment at once and the running one
before its next batch, both ``stopped`` with their end record and the reason. An experiment queued
behind one that was cancelled is planned again, when it starts, from where the stage then is.
A filter bank is limited to ``MAX_RESONANCES_PER_AXIS`` resonances per axis and, in all, to what
keeps the loop's per-sample cost within ``MAX_STEP_MULADDS_PER_S`` (``stagehil.stage.runner``).
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import queue
import socket
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from stagehil import bus, formats
from stagehil.axes import AXES
from stagehil.discrete import discretize
from stagehil.filters import FilterBank
from stagehil.multisine import MultisineSpec
from stagehil.provenance import design_mismatches
from stagehil.safefile import control_character
from stagehil.stage.model import closed_loop_matrix
from stagehil.stage.publisher import SignalPublisher
from stagehil.stage.runner import (
    MAX_RESONANCES_PER_AXIS,
    MAX_STEP_MULADDS_PER_S,
    FmuError,
    LoopBatch,
    RunStats,
    StageLoop,
    filter_state_space,
)
from stagehil.stage.trajectory import AnyPlan, ExcitationPlan, disturbance_period_s, synchronized_scan_plan

log = logging.getLogger(__name__)
COMMANDS = ("scan", "excite", "filter", "cancel", "status")
MAX_EXPERIMENT_S = 600.0  # default cap of one experiment's stage time (s)
MAX_QUEUED = 16  # default cap of the experiments waiting behind the running one
MAX_QUEUED_S = 1800.0  # default cap of the stage time (s) of the experiments queued and running
CANCELLED_QUEUED = "cancelled (cmd/cancel) before it started"
CANCELLED_RUNNING = "cancelled (cmd/cancel) during the experiment"
SHUT_DOWN_RUNNING = "the stage was shut down during the experiment"
MAX_EXCITATION = 1e-2  # default cap of a multisine's peak per axis (m or rad, error units)
MAX_NAME_LENGTH = 200
MAX_PERIOD_SAMPLES = 2**20  # longest multisine period (samples): a running excitation holds one period


def closed_loop_radius(loop: StageLoop, bank: FilterBank) -> float:
    """Spectral radius of the stage's exact sampled closed loop with ``bank`` installed (< 1: stable).

    A second, model-based check on top of the design's data-based certificate: the simulated stage
    knows its true plant, so it never runs an unstable loop.
    """
    dbank = discretize(bank, loop.rate_hz)
    A = closed_loop_matrix(loop.params, loop.rate_hz, loop.controller, filter_state_space(dbank))
    return float(np.max(np.abs(np.linalg.eigvals(A))))


@dataclass(eq=False)
class Experiment:
    """One queued, running or ended experiment. ``plan`` was made for ``start_position`` (6,) at
    stage time ``t_start`` (s); ``replan(position, t)`` makes it again for another start."""

    id: str
    kind: str
    plan: AnyPlan | None  # released when the experiment ends
    t_start: float  # stage time (s) at which the plan starts
    start_position: np.ndarray
    replan: Callable[[np.ndarray, float], AnyPlan] | None
    state: str = "queued"  # queued | running | done | stopped | failed
    cancel: threading.Event = field(default_factory=threading.Event, repr=False)  # stop it
    stop_reason: str | None = None  # why ``cancel`` was set
    stats: RunStats | None = None
    error: str | None = None
    filter: dict | None = None  # the filter bank installed while it ran
    design: dict | None = None  # and the provenance of its design
    record: dict | None = None  # its end-of-experiment record, once it ended
    samples: int = field(init=False)
    rate_hz: float = field(init=False)
    end_position: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        assert self.plan is not None
        self.samples = int(self.plan.n)
        self.rate_hz = float(self.plan.rate_hz)
        self.end_position = self.plan.end_position

    @property
    def t_end(self) -> float:
        return self.t_start + self.samples / self.rate_hz

    def summary(self) -> dict:
        out = {
            "id": self.id,
            "kind": self.kind,
            "state": self.state,
            "samples": self.samples,
            "stage_s": self.samples / self.rate_hz,
        }
        if self.stats is not None:
            s = self.stats
            out.update(
                wall_s=s.wall_s,
                batches=s.batches,
                late_batches=s.late_batches,
                worst_lateness_s=s.worst_lateness_s,
            )
        if self.error:
            out["error"] = self.error
        if self.record is not None:
            out["record"] = self.record
        return out


def _flag(request: dict, key: str) -> bool:
    """The boolean ``request[key]`` (absent: False); ValueError if it is not true or false."""
    value = request.get(key, False)
    if value is not True and value is not False:
        raise ValueError(f"'{key}' must be true or false, got {value!r}")
    return value


def _experiment_name(request: dict) -> str | None:
    """The requested experiment name (None: the stage picks one); ValueError if it is not usable."""
    name = request.get("experiment")
    if name is None:
        return None
    if not isinstance(name, str):
        raise ValueError(f"'experiment' must be a string, got {type(name).__name__} {name!r}")
    bad = control_character(name)
    if not name.strip() or len(name) > MAX_NAME_LENGTH or bad:
        shown = repr(name) if len(name) <= MAX_NAME_LENGTH else f"{name[:40]!r}... ({len(name)} characters)"
        raise ValueError(
            f"'experiment' must be a non-empty printable string of at most {MAX_NAME_LENGTH} "
            f"characters, got {shown}" + (f": it contains {bad}" if bad else "")
        )
    return name


@dataclass
class StageService:
    """Zenoh front of one ``StageLoop``; ``start()`` declares everything, ``close()`` undoes it.

    ``max_experiment_s``: longest experiment accepted (stage time, s); ``max_excitation``: largest
    multisine peak accepted per axis (m or rad); ``max_queued``: most experiments waiting behind the
    running one; ``max_queued_s``: most stage time (s) of the experiments queued and running (the
    running one counts with what is left of it).
    """

    session: object
    stage_id: str
    loop: StageLoop
    paced: bool = False
    batch_s: float = 0.01
    max_experiment_s: float = MAX_EXPERIMENT_S
    max_excitation: float = MAX_EXCITATION
    max_queued: int = MAX_QUEUED
    max_queued_s: float = MAX_QUEUED_S
    listen: tuple[str, ...] = ()  # the session's listen endpoints (reported in status)
    _jobs: queue.Queue = field(default_factory=queue.Queue, init=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False)  # the state below
    _plan_lock: threading.Lock = field(default_factory=threading.Lock, init=False)  # plan + enqueue
    _stop: threading.Event = field(default_factory=threading.Event, init=False)
    _current: Experiment | None = field(default=None, init=False)
    _active: list = field(default_factory=list, init=False)  # queued and running, in order
    _history: deque = field(default_factory=lambda: deque(maxlen=50), init=False)
    _names: set = field(default_factory=set, init=False)  # every name used since start
    _counter: itertools.count = field(default_factory=lambda: itertools.count(1), init=False)
    _filter_json: dict | None = field(default=None, init=False)
    _design: dict | None = field(default=None, init=False)  # provenance of the installed design
    _failure: str | None = field(default=None, init=False)

    @property
    def sync_period_s(self) -> float:
        """Scans start their regions on this grid of stage time (the floor vibration's period)."""
        return disturbance_period_s(self.loop.params)

    def __post_init__(self) -> None:
        q = self.max_queued
        if isinstance(q, bool) or not isinstance(q, int) or q < 1:
            raise ValueError(f"max_queued must be an integer >= 1, got {q!r}")
        for key in ("max_experiment_s", "max_queued_s"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{key} must be a finite number of seconds > 0, got {v!r}")

    def start(self) -> None:
        self.publisher = SignalPublisher(self.session, self.stage_id, block=not self.paced)
        self._queryables = [
            self.session.declare_queryable(bus.stage_cmd_key(self.stage_id, c), self._handler(c))
            for c in COMMANDS
        ]
        self._token = self.session.liveliness().declare_token(bus.stage_key(self.stage_id))
        self._worker = threading.Thread(target=self._work, name=f"stage-{self.stage_id}", daemon=True)
        self._worker.start()

    def close(self) -> None:
        """Stop the running experiment (and end the queued ones) with their end records, stop the
        worker and the publisher, undeclare everything."""
        with self._plan_lock:  # no experiment is being queued now, and none will be
            self._stop.set()
        with self._lock:  # the worker checks the stop event under this lock before it starts one
            if (exp := self._current) is not None:
                exp.stop_reason = exp.stop_reason or SHUT_DOWN_RUNNING
                exp.cancel.set()
        self._jobs.put(None)
        for q in self._queryables:
            q.undeclare()
        self._worker.join(1.0)  # (the loop checks the stop event before every batch)
        if self._worker.is_alive():  # waiting to hand a batch to a network that takes nothing
            self.publisher.abort()
            self._worker.join(1.0)
        self.publisher.close(timeout=1.0)  # SIGTERM to exit: well under 5 s even then
        self._token.undeclare()

    # --- commands --------------------------------------------------------------------------

    def _handler(self, command: str):
        method = getattr(self, f"cmd_{command}")
        exact = None if command == "status" else bus.stage_cmd_key(self.stage_id, command)

        def handle(query) -> None:
            bus.answer_query(query, command, method, log, exact)

        return handle

    def failure(self) -> str | None:
        """Why the stage cannot run experiments any more (the FMU failed), or None."""
        # StageLoop keeps its own failure (it refuses to run after an FMI error)
        return self._failure or self.loop.failure

    def cmd_scan(self, request: dict) -> dict:
        """Queue the 8-region scan, its regions started on the floor vibration's period (so every
        scan sees the same disturbance, apart from noise)."""
        bus.check_keys(request, ("experiment",))
        name = _experiment_name(request)
        with self._plan_lock:
            name = self._admit("scan", name)
            params, rate, period = self.loop.params, self.loop.rate_hz, self.sync_period_s

            def plan(position: np.ndarray, t_start: float) -> AnyPlan:
                return synchronized_scan_plan(params, rate, position, t_start, period)

            return self._enqueue("scan", plan, name)

    def cmd_excite(self, request: dict) -> dict:
        """Queue an excitation experiment: ``{"spec": <stagehil.multisine/1>, "experiment": name?}``."""
        bus.check_keys(request, ("spec", "experiment"))
        name = _experiment_name(request)
        if "spec" not in request:
            raise ValueError("missing 'spec' (a stagehil.multisine/1 object)")
        try:
            spec = MultisineSpec.from_json(request["spec"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"'spec' is not a valid stagehil.multisine/1 object: {exc!r}") from None
        for axis in spec.inputs:
            if axis not in AXES:
                raise ValueError(f"spec input {axis!r} is not an axis name ({', '.join(AXES)})")
        if abs(spec.rate_hz - self.loop.rate_hz) > 1e-9 * self.loop.rate_hz:
            raise ValueError(f"spec rate {spec.rate_hz} Hz differs from the loop rate {self.loop.rate_hz} Hz")
        self._check_length(spec.duration_s)
        if spec.period_samples > MAX_PERIOD_SAMPLES:  # the running experiment holds one period
            raise ValueError(
                f"spec period_samples {spec.period_samples} is more than this stage's limit of "
                f"{MAX_PERIOD_SAMPLES} samples per period (max_period_samples)"
            )
        peak = np.max(np.abs(spec.period_signal()), axis=0)
        for axis, p in zip(spec.inputs, peak, strict=True):
            if not (math.isfinite(p) and p <= self.max_excitation):
                raise ValueError(
                    f"spec input {axis!r}: peak excitation {p:.3g} exceeds the limit of "
                    f"{self.max_excitation:g} (m or rad) per axis"
                )
        columns = tuple(AXES.index(axis) for axis in spec.inputs)
        with self._plan_lock:
            name = self._admit("excite", name)
            rate = self.loop.rate_hz

            def plan(position: np.ndarray, t_start: float) -> AnyPlan:
                del t_start  # a hold starts whenever it starts
                return ExcitationPlan(name, rate, position, spec, columns)

            return self._enqueue("excite", plan, name)

    def cmd_filter(self, request: dict) -> dict:
        """Install the optimized filters of a design result (``stagehil.design/1``), or ``{"clear": true}``.

        Refused while an experiment runs or is queued, after an FMU failure, and unless the design's
        optimized filters carry a ``stable`` certificate and the stage's exact closed loop with them
        is stable. Refused, unless the request also says ``"force": true``, if the design was made
        for another axis set or from another stage's data (its ``axes`` and ``provenance``, see
        ``stagehil.provenance``). What was installed, and from where, is in ``status["design"]``.
        """
        clear, force = _flag(request, "clear"), _flag(request, "force")
        bank, design = None, None
        if not clear:
            if request.get("format") != formats.DESIGN:
                return {
                    "ok": False,
                    "error": f"filter refused: expected a design result (format {formats.DESIGN}) "
                    'or {"clear": true}',
                }
            if (refusal := self._bank_size_refusal(request)) is not None:  # before any costly check
                return refusal
            try:
                bank = formats.read_design(request, "optimized")
            except formats.UncertifiedBankError as exc:
                return {"ok": False, "error": f"filter refused: {exc}"}
            unknown = [a for a in bank.axes if a not in AXES]
            if unknown:
                raise ValueError(f"'filters.optimized' has axes {unknown} that this stage does not have")
            mismatches = design_mismatches(request, self.stage_id, AXES)
            if mismatches and not force:
                return {
                    "ok": False,
                    "error": "filter refused: " + "; ".join(mismatches) + ' (send it with "force": true '
                    "to install it anyway)",
                }
            provenance = request.get("provenance")
            design = {
                "provenance": provenance if isinstance(provenance, dict) else None,
                "forced": bool(mismatches),
                "overridden": mismatches,
            }
            if (refusal := self._filter_refusal()) is not None:  # before the costly check
                return refusal
            radius = closed_loop_radius(self.loop, bank)
            if not radius < 1.0:
                return {
                    "ok": False,
                    "error": f"filter refused: the certificate says stable, but with this stage's "
                    f"exact model the loop is unstable (spectral radius {radius:.6f})",
                }
        with self._lock:  # no experiment can be queued while this is held
            if (refusal := self._filter_refusal(locked=True)) is not None:
                return refusal
            self.loop.install_filter(bank)
            self._filter_json = None if bank is None else bank.to_json()
            self._design = design
            if design is not None and design["forced"]:
                log.warning(
                    "stage %s: design installed by force: %s", self.stage_id, "; ".join(design["overridden"])
                )
            return {"ok": True, "filter": self._filter_json, "design": design}

    def _bank_size_refusal(self, request: dict) -> dict | None:
        """A refusal if the design's optimized bank is larger than the loop takes (see
        ``StageLoop.filter_limit_error``); None if it is not, or is malformed (read_design says how)."""
        try:
            bank = formats.design_bank(request, "optimized")
        except ValueError:
            return None
        if (error := self.loop.filter_limit_error(bank)) is not None:
            return {"ok": False, "error": f"filter refused: {error}"}
        return None

    def cmd_cancel(self, request: dict) -> dict:
        """Cancel ``{"experiment": name}`` or ``{"all": true}`` (every queued and the running one).

        A queued experiment ends at once: ``stopped``, reason ``CANCELLED_QUEUED``, its end record
        published; the running one stops before its next batch: ``stopped``, ``CANCELLED_RUNNING``,
        its record after its batches. Reply ``{"ok": true, "cancelled": [{"experiment", "was":
        "queued" | "running"}]}``; an experiment that is not queued or running is refused by name.
        """
        bus.check_keys(request, ("experiment", "all"))
        everything = _flag(request, "all")
        name = request.get("experiment")
        if everything == (name is not None):
            raise ValueError('give either "experiment": <name> or "all": true')
        if name is not None and not isinstance(name, str):
            raise ValueError(f"'experiment' must be a string, got {type(name).__name__} {name!r}")
        cancelled, records = [], []
        with self._lock:
            if everything:
                targets = list(self._active)
            else:
                targets = [e for e in self._active if e.id == name]
                if not targets:
                    known = next((e for e in reversed(self._history) if e.id == name), None)
                    if known is not None:
                        raise ValueError(f"experiment {name!r} has already ended ({known.state})")
                    raise ValueError(f"no experiment {name!r} is queued or running on this stage")
            for exp in targets:
                cancelled.append({"experiment": exp.id, "was": exp.state})
                if exp.state == "queued":  # the worker skips it when it comes to it
                    none = {"samples": 0, "batches": 0}
                    records.append(self._mark_ended(exp, "stopped", CANCELLED_QUEUED, none))
                else:
                    exp.stop_reason = exp.stop_reason or CANCELLED_RUNNING
                    exp.cancel.set()
        if records:  # published without waiting here: a slow subscriber may hold the publisher
            threading.Thread(target=self._publish_records, args=(records,), daemon=True).start()
        if cancelled:
            log.info("stage %s: cancelled %s", self.stage_id, ", ".join(c["experiment"] for c in cancelled))
        return {"ok": True, "cancelled": cancelled}

    def _publish_records(self, records: list[dict]) -> None:
        for record in records:
            self.publisher.finish(record)

    def _filter_refusal(self, locked: bool = False) -> dict | None:
        if not locked:
            with self._lock:
                return self._filter_refusal(locked=True)
        if (failure := self.failure()) is not None:
            return {"ok": False, "error": f"filter refused: the stage has failed ({failure})"}
        if self._active:
            exp = self._active[0]
            return {
                "ok": False,
                "error": f"filter refused: experiment {exp.id} is {exp.state}"
                + (f" (and {len(self._active) - 1} more queued)" if len(self._active) > 1 else "")
                + "; install filters between experiments",
            }
        return None

    def cmd_status(self, request: dict) -> dict:
        """The stage's state, limits, filter and history; the request takes no keys."""
        bus.check_keys(request, ())
        with self._lock:
            current = self._current.summary() if self._current else None
            failure = self.failure()
            return {
                "ok": True,
                "stage": self.stage_id,
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "listen": list(self.listen),
                "state": "failed" if failure else ("running" if current else "idle"),
                "error": failure,
                "current": current,
                "queued": sum(e.state == "queued" for e in self._active),
                "queued_s": self._held_stage_s(),
                "t": self.loop.t,
                "rate_hz": self.loop.rate_hz,
                "paced": self.paced,
                "max_experiment_s": self.max_experiment_s,
                "max_queued": self.max_queued,
                "max_queued_s": self.max_queued_s,
                "filter_limits": {
                    "max_resonances_per_axis": MAX_RESONANCES_PER_AXIS,
                    "max_sections": self.loop.max_filter_sections,
                    "max_step_muladds_per_s": MAX_STEP_MULADDS_PER_S,
                },
                "filter": self._filter_json,
                "design": self._design,
                "published": self.publisher.published,
                "dropped": self.publisher.dropped,
                "history": [e.summary() for e in self._history],
            }

    # --- queueing (callers hold _plan_lock) ----------------------------------------------------

    def _admit(self, kind: str, name: str | None) -> str:
        """The experiment's name, if the stage takes a new experiment now; else ValueError."""
        if self._stop.is_set():
            raise ValueError("the stage is shutting down")
        if (failure := self.failure()) is not None:
            raise ValueError(f"refused: the stage has failed and runs no more experiments ({failure})")
        with self._lock:
            queued = sum(e.state == "queued" for e in self._active)
            if queued >= self.max_queued:
                raise ValueError(
                    f"refused: {queued} experiments are queued already, this stage's limit "
                    f"(max_queued = {self.max_queued}); wait for them to run, or cancel some (cmd/cancel)"
                )
            if name is None:
                name = next(n for k in self._counter if (n := f"{kind}-{k}") not in self._names)
            elif name in self._names:
                known = next((e for e in reversed(self._history) if e.id == name), None)
                where = f"{known.state}" if known is not None else "in this stage's history"
                raise ValueError(f"experiment name {name!r} is already used on this stage ({where})")
        return name

    def _check_length(self, stage_s: float) -> None:
        if stage_s > self.max_experiment_s:
            raise ValueError(
                f"the experiment would run {stage_s:.6g} s of stage time, more than this stage's limit "
                f"of {self.max_experiment_s:g} s (max_experiment_s); split it into shorter experiments"
            )

    def _queued_end(self) -> tuple[np.ndarray, float]:
        """Position and stage time at which the next queued experiment will start (call locked)."""
        last = self._active[-1] if self._active else None
        if last is None:  # nothing queued or running: the loop is where the last one left it
            return self.loop.position.copy(), self.loop.t
        return last.end_position, last.t_end

    def _held_stage_s(self) -> float:
        """Stage time (s) of the experiments queued, and what is left of the running one (locked)."""
        t = self.loop.t
        return sum(
            max(0.0, e.t_end - t) if e.state == "running" else e.samples / e.rate_hz for e in self._active
        )

    def _enqueue(self, kind: str, make_plan: Callable[[np.ndarray, float], AnyPlan], name: str) -> dict:
        """Plan the experiment from where the queue ends and queue it, within the stage's bounds."""
        with self._lock:
            position, t_start = self._queued_end()
        plan = make_plan(position, t_start)
        stage_s = plan.n / plan.rate_hz
        self._check_length(stage_s)
        exp = Experiment(name, kind, plan, t_start, position, make_plan)
        with self._lock:
            held = self._held_stage_s()
            if held + stage_s > self.max_queued_s * (1 + 1e-12):
                raise ValueError(
                    f"refused: the experiments queued and running hold {held:.6g} s of stage time; with "
                    f"this one's {stage_s:.6g} s that is more than this stage's limit of "
                    f"{self.max_queued_s:g} s (max_queued_s); wait for them to run, or cancel some "
                    "(cmd/cancel)"
                )
            self._names.add(name)
            self._active.append(exp)
            self._history.append(exp)
            queued = len(self._active)
        self._jobs.put(exp)
        return {
            "ok": True,
            "experiment": name,
            "samples": exp.samples,
            "stage_s": exp.samples / exp.rate_hz,
            "queued": queued,
        }

    # --- the worker ---------------------------------------------------------------------------

    def _work(self) -> None:
        while True:
            exp = self._jobs.get()
            if exp is None:
                return
            counts = {"samples": 0, "batches": 0}
            with self._lock:
                if exp.state != "queued":  # cancelled while it waited: it has ended already
                    continue
                shutting_down = self._stop.is_set()
                if not shutting_down:  # from here on the experiment is no longer "queued"
                    self._current, exp.state, exp.filter = exp, "running", self._filter_json
                    exp.design = self._design
            if shutting_down:
                self._end(exp, "stopped", "the stage shut down before the experiment started", counts)
                continue
            try:
                self._replan_if_moved(exp)
                exp.stats = self._run(exp, counts)
                if exp.stats.stopped:
                    state, error = "stopped", exp.stop_reason or SHUT_DOWN_RUNNING
                else:
                    state, error = "done", None
            except Exception as exc:
                log.exception("experiment %s failed", exp.id)
                state, error = "failed", f"{type(exc).__name__}: {exc}"
                if isinstance(exc, FmuError):
                    with self._lock:
                        self._failure = f"the FMU failed during {exp.id}: {exc}"
            self._end(exp, state, error, counts)

    def _replan_if_moved(self, exp: Experiment) -> None:
        """Plan ``exp`` again from where the stage is if that is not where it was planned to start
        (an experiment before it was cancelled or stopped)."""
        rate = exp.rate_hz
        here, t = self.loop.position.copy(), self.loop.t
        if round(t * rate) == round(exp.t_start * rate) and np.array_equal(here, exp.start_position):
            return
        assert exp.replan is not None
        plan = exp.replan(here, t)
        with self._lock:
            exp.plan, exp.t_start, exp.start_position = plan, t, here
            exp.samples, exp.end_position = plan.n, plan.end_position
        log.info("stage %s: %s planned again from where the stage is (t = %.6g s)", self.stage_id, exp.id, t)

    def _end(self, exp: Experiment, state: str, error: str | None, counts: dict) -> None:
        """Mark the experiment ended (so it no longer counts as busy, and ``status`` shows its end
        record), then queue the record behind its batches."""
        with self._lock:
            record = self._mark_ended(exp, state, error, counts)
        self.publisher.finish(record)

    def _mark_ended(self, exp: Experiment, state: str, error: str | None, counts: dict) -> dict:
        """Make ``exp``'s end record and mark it ended with it (call locked); returns the record."""
        record = bus.experiment_record(
            self.stage_id,
            exp.id,
            state,
            error=error,
            samples=counts["samples"],
            batches=counts["batches"],
            filter=exp.filter,
            design=exp.design,
        )
        exp.state, exp.error, exp.record = state, error, record
        if exp in self._active:
            self._active.remove(exp)
        if self._current is exp:
            self._current = None
        exp.plan = exp.replan = None  # the history keeps summaries, not plans
        return record

    def _run(self, exp: Experiment, counts: dict) -> RunStats:
        """Run one experiment, publishing every batch; the final batch is flagged ``last``."""
        assert exp.plan is not None

        def on_batch(batch: LoopBatch) -> None:
            counts["samples"] += batch.t.shape[0]
            counts["batches"] += 1
            self.publisher.submit(exp.id, batch, last=counts["samples"] >= exp.samples)

        batch_samples = max(1, round(self.batch_s * self.loop.rate_hz))
        return self.loop.run(
            exp.plan, batch_samples=batch_samples, on_batch=on_batch, paced=self.paced, stop=exp.cancel
        )


def serve(
    stage_id: str,
    *,
    rate_hz: float = 5000.0,
    paced: bool = False,
    mode: str = "peer",
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    seed: int = 0,
    noise: bool = True,
    disturbances: bool = True,
    batch_s: float = 0.01,
    max_queued: int = MAX_QUEUED,
    max_queued_s: float = MAX_QUEUED_S,
    stop: threading.Event | None = None,
) -> None:
    """Run one stage service until ``stop`` is set (the CLI sets it on SIGINT/SIGTERM).

    Raises ``bus.DuplicateIdError`` (before the FMU is built) if a stage with this id is alive on
    the bus; warns if nobody can reach it (no endpoint) or a connect endpoint is unreachable."""
    stop = stop or threading.Event()
    with bus.open_session(bus.zenoh_config(mode, listen, connect)) as session:
        for warning in bus.reachability_warnings(session, f"stage {stage_id}", listen, connect):
            log.warning("%s", warning)
        bus.refuse_duplicate(
            session, bus.stage_key(stage_id), bus.stage_cmd_key(stage_id, "status"), f"stage {stage_id}"
        )
        with StageLoop(rate_hz=rate_hz, seed=seed, noise=noise, disturbances=disturbances) as loop:
            service = StageService(
                session,
                stage_id,
                loop,
                paced=paced,
                batch_s=batch_s,
                max_queued=max_queued,
                max_queued_s=max_queued_s,
                listen=tuple(listen),
            )
            service.start()
            log.info("stage %s running (%s Hz, %s)", stage_id, rate_hz, "paced" if paced else "free-running")
            try:
                stop.wait()
            finally:
                service.close()
