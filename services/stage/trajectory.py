"""Reference trajectories the HIL loop executes sample by sample: the 8-region scan and holds.

Scan (journal Fig. 2; geometry from ``stage.toml [scan]``): from the current position a point-to-point
``step`` to the start of region 1, then for each region ``i = 1..8`` (row-major)::

    accelerate   0 -> v along +x in accel_time_s, velocity 3 tau^2 - 2 tau^3 (acceleration continuous,
                 zero at both ends; peak 1.5 v / accel_time_s)
    constant     v, over a run-in of run_in_s * v before the region plus the region itself
                 (region_length / v), so the measured window (the last ``scan.window_s`` of the
                 constant phase) lies inside the region and starts
                 run_in_s + (region_length / v - window_s) s after the acceleration ends: 1.4 s with
                 stage.toml's 1.0 m regions and 1.0 s windows (why: the comment of its [scan]).
    decelerate   v -> 0, mirror of the acceleration
    step         to the start of the next region's acceleration (all six axes), quintic
                 10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity and acceleration at both ends), duration
                 from the step's peak acceleration / velocity limits

and a final ``idle`` hold of final_settle_s. Labels: the accelerate / constant / decelerate phases and the
step *after* region ``i`` carry region ``i`` (the step to region 1 carries 0, as does the final hold);
``phase`` indexes ``stagehil.bus.PHASES``. Axes other than x and y are brought to 0 by the first step.

Sampling: ``reference[k]`` is the position at ``t_k = k / rate_hz`` (relative to the plan start);
``acceleration[k]`` is the *mean* reference acceleration over ``[t_k, t_k+1)``, ``(v(t_k+1) - v(t_k)) /
T`` — with the zero-order hold of the loop, ``M acceleration[k]`` held over the interval reproduces the
reference velocity of the rigid body exactly at every sample, and its position within ``T^2 a_peak / 12``
(the jerk term; exact again wherever the acceleration returns to zero, e.g. in the constant phases).

Plans are generated incrementally: the loop asks a plan for its samples one block at a time
(``chunk(start, stop)``), so what a queued experiment holds is its description, not its samples.
``Plan`` holds arrays (tests, benchmarks, short plans); ``SegmentPlan`` (the synchronized scan) holds
its segments and samples them on demand, bit-identical to sampling the whole plan at once;
``ExcitationPlan`` (a hold with a periodic multisine) holds the multisine spec and, once it runs, one
period of its signal. ``AnyPlan`` is any of the three.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from stagehil.bus import PHASES
from stagehil.multisine import MultisineSpec
from stagehil.stage.model import N_AXES, StageParams

PHASE_INDEX = {name: i for i, name in enumerate(PHASES)}
SYNC_SETTLE_S = 0.5  # s: shortest hold between the approach step and the first acceleration
_QUINTIC_PEAK_ACC = 10.0 / math.sqrt(3.0)  # max |s''| of 10 t^3 - 15 t^4 + 6 t^5 on [0, 1]
_QUINTIC_PEAK_VEL = 1.875  # max |s'|


@dataclass(frozen=True, eq=False)
class PlanChunk:
    """Samples ``[start, stop)`` of a plan: ``reference``, ``acceleration``, ``excitation`` (n, 6) and
    ``region``, ``phase`` (n,) int, with the meaning of the fields of :class:`Plan`."""

    reference: np.ndarray
    acceleration: np.ndarray
    excitation: np.ndarray
    region: np.ndarray
    phase: np.ndarray


def _check_range(name: str, n: int, start: int, stop: int) -> None:
    if not 0 <= start < stop <= n:
        raise ValueError(f"plan {name!r}: chunk [{start}, {stop}) is not a non-empty range within [0, {n})")


@dataclass(frozen=True, eq=False)
class Plan:
    """What the loop executes, sample by sample at ``rate_hz`` (Hz); arrays are read-only copies.

    ``reference`` (n, 6) position (m, rad) in axis order; ``acceleration`` (n, 6) mean reference
    acceleration over each sample interval (for the mass feedforward); ``excitation`` (n, 6) added at the
    input of G (error units); ``region`` (n,) int, 0 = none, 1..8; ``phase`` (n,) int into
    ``stagehil.bus.PHASES``; ``filter_from``: the sample at which the loop arms the installed filters
    (``stagehil.stage.runner``), None = they act from the first sample.
    """

    name: str
    rate_hz: float
    reference: np.ndarray
    acceleration: np.ndarray
    excitation: np.ndarray
    region: np.ndarray
    phase: np.ndarray
    filter_from: int | None = None  # the sample the installed filters are armed at (None: all along)

    def __post_init__(self) -> None:
        rate = float(self.rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"Plan {self.name!r}: rate_hz must be a finite number > 0, got {self.rate_hz!r}")
        object.__setattr__(self, "rate_hz", rate)
        n = None
        for key in ("reference", "acceleration", "excitation"):
            a = np.array(getattr(self, key), dtype=float)
            if a.ndim != 2 or a.shape[1] != N_AXES or (n is not None and a.shape[0] != n):
                want = f"({n if n is not None else 'n'}, {N_AXES})"
                raise ValueError(f"Plan {self.name!r}: {key} must have shape {want}, got {a.shape}")
            n = a.shape[0]
            bad = np.argwhere(~np.isfinite(a))
            if bad.size:
                i, j = bad[0]
                raise ValueError(f"Plan {self.name!r}: {key} is not finite at sample {i}, axis {j}")
            a.setflags(write=False)
            object.__setattr__(self, key, a)
        for key, hi in (("region", None), ("phase", len(PHASES) - 1)):
            raw = np.asarray(getattr(self, key))
            a = raw.astype(np.int64)
            if a.shape != (n,) or not np.array_equal(a, raw):
                raise ValueError(f"Plan {self.name!r}: {key} must be ({n},) integers, got shape {raw.shape}")
            if a.size and (a.min() < 0 or (hi is not None and a.max() > hi)):
                raise ValueError(f"Plan {self.name!r}: {key} values must be in [0, {hi or 'n_regions'}]")
            a.setflags(write=False)
            object.__setattr__(self, key, a)
        k = self.filter_from
        if k is not None and (isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= n):
            raise ValueError(
                f"Plan {self.name!r}: filter_from must be None or an integer in [0, {n}], got {k!r}"
            )

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.reference.shape[0])

    @property
    def duration_s(self) -> float:
        """Duration ``n / rate_hz`` (s)."""
        return self.n / self.rate_hz

    @property
    def t(self) -> np.ndarray:
        """Sample times relative to the plan start (n,), s."""
        return np.arange(self.n) / self.rate_hz

    @property
    def end_position(self) -> np.ndarray:
        """The reference at the last sample (6,)."""
        return np.array(self.reference[-1])

    @property
    def nbytes(self) -> int:
        """Bytes of sample data this plan holds."""
        return sum(getattr(self, f).nbytes for f in _FIELDS)

    def chunk(self, start: int, stop: int) -> PlanChunk:
        """Samples ``[start, stop)`` (read-only views)."""
        _check_range(self.name, self.n, start, stop)
        return PlanChunk(*(getattr(self, f)[start:stop] for f in _FIELDS))

    def materialize(self) -> Plan:
        return self


@dataclass(frozen=True)
class ScanProfile:
    """Timing of the scan: ``accel_time_s`` of each 0 <-> v ramp; ``run_in_s`` of constant velocity before
    each region (settling); step limits ``step_acceleration`` (m/s²) and ``step_velocity`` (m/s) with a
    shortest step of ``min_step_s``; ``final_settle_s`` of hold at the end."""

    accel_time_s: float = 0.15
    run_in_s: float = 0.4
    step_acceleration: float = 5.0
    step_velocity: float = 2.0
    min_step_s: float = 0.1
    final_settle_s: float = 0.2

    def __post_init__(self) -> None:
        for key in ("accel_time_s", "step_acceleration", "step_velocity", "min_step_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ScanProfile.{key} must be > 0, got {v!r}")
        for key in ("run_in_s", "final_settle_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ScanProfile.{key} must be >= 0, got {v!r}")


@dataclass(frozen=True, eq=False)
class _Segment:
    t0: float
    duration: float
    kind: str  # accel | const | decel | move | hold
    phase: str
    region: int
    p0: np.ndarray  # (6,)
    vec: np.ndarray  # (6,): velocity (accel/const/decel) or displacement (move)

    def end(self) -> np.ndarray:
        T, v = self.duration, self.vec
        return {
            "accel": self.p0 + 0.5 * T * v,
            "const": self.p0 + T * v,
            "decel": self.p0 + 0.5 * T * v,
            "move": self.p0 + v,
            "hold": self.p0,
        }[self.kind]

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity (m, m/s) (len(t), 6) at absolute times t within the segment."""
        T = self.duration
        tau = np.clip((t - self.t0) / T, 0.0, 1.0)[:, None]
        v = self.vec[None, :]
        if self.kind == "accel":
            return self.p0 + v * T * (tau**3 - 0.5 * tau**4), v * (3 * tau**2 - 2 * tau**3)
        if self.kind == "decel":
            return self.p0 + v * T * (tau - tau**3 + 0.5 * tau**4), v * (1 - 3 * tau**2 + 2 * tau**3)
        if self.kind == "const":
            return self.p0 + v * T * tau, np.broadcast_to(v, (tau.shape[0], N_AXES))
        if self.kind == "move":
            s = tau**3 * (10 - 15 * tau + 6 * tau**2)
            ds = 30 * tau**2 * (1 - tau) ** 2 / T
            return self.p0 + v * s, v * ds
        return np.broadcast_to(self.p0, (tau.shape[0], N_AXES)).copy(), np.zeros((tau.shape[0], N_AXES))


def _move_time(d: np.ndarray, profile: ScanProfile) -> float:
    """Duration (s) of a quintic move by ``d`` (6,) within the step limits (largest axis sets the pace)."""
    dmax = float(np.max(np.abs(d)))
    return max(
        profile.min_step_s,
        math.sqrt(_QUINTIC_PEAK_ACC * dmax / profile.step_acceleration),
        _QUINTIC_PEAK_VEL * dmax / profile.step_velocity,
    )


def _sample_count(segments: list[_Segment], rate_hz: float) -> int:
    """Samples of the plan of ``segments``: every ``t_k = k / rate_hz`` up to the end, inclusive."""
    total = segments[-1].t0 + segments[-1].duration
    return math.floor(total * rate_hz + 1e-9) + 1


def _evaluate(
    segments: tuple[_Segment, ...], starts: np.ndarray, rate_hz: float, m0: int, m1: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Position (m1 - m0, 6), mean acceleration over each interval (m1 - m0, 6), region and phase
    (m1 - m0,) of samples ``m0..m1-1`` of the segments' sampling ``t_m = m / rate_hz``."""
    t = np.arange(m0, m1 + 1) / rate_hz  # one extra point for the mean acceleration of the last interval
    n = m1 - m0 + 1
    pos = np.empty((n, N_AXES))
    vel = np.empty((n, N_AXES))
    region = np.zeros(n, dtype=np.int64)
    phase = np.zeros(n, dtype=np.int64)
    idx = np.clip(np.searchsorted(starts, t + 1e-12, side="right") - 1, 0, len(segments) - 1)
    for j in range(int(idx[0]), int(idx[-1]) + 1):  # idx is non-decreasing
        sel = idx == j
        if np.any(sel):
            seg = segments[j]
            pos[sel], vel[sel] = seg.evaluate(t[sel])
            region[sel] = seg.region
            phase[sel] = PHASE_INDEX[seg.phase]
    acc = np.diff(vel, axis=0) * rate_hz
    return pos[:-1], acc, region[:-1], phase[:-1]


def _starts(segments: tuple[_Segment, ...]) -> np.ndarray:
    return np.array([s.t0 for s in segments])


def _sample(name: str, rate_hz: float, segments: list[_Segment]) -> Plan:
    segs = tuple(segments)
    n = _sample_count(segments, rate_hz)
    pos, acc, region, phase = _evaluate(segs, _starts(segs), rate_hz, 0, n)
    return Plan(name, rate_hz, pos, acc, np.zeros((n, N_AXES)), region, phase)


def scan_plan(
    params: StageParams, rate_hz: float, start: np.ndarray, profile: ScanProfile | None = None
) -> Plan:
    """The 8-region scan (module docstring) from ``start`` (6,) (m, rad), sampled at ``rate_hz`` (Hz).

    Raises ``ValueError`` if the scan would leave the stroke of ``stage.toml``.
    """
    segs = _scan_segments(params, start, profile or ScanProfile())
    plan = _sample("scan", float(rate_hz), segs)
    _check_stroke(params, plan.reference.min(axis=0), plan.reference.max(axis=0))
    return plan


def _scan_segments(params: StageParams, start: np.ndarray, profile: ScanProfile) -> list[_Segment]:
    """The segments of the 8-region scan from ``start`` (6,) (module docstring)."""
    start = np.asarray(start, dtype=float).reshape(N_AXES)
    if not np.all(np.isfinite(start)):
        raise ValueError(f"scan_plan: start must be finite, got {start.tolist()}")
    v = params.scan.velocity
    vel = np.zeros(N_AXES)
    vel[0] = v
    Ta = profile.accel_time_s
    segs: list[_Segment] = []
    t = 0.0
    p = start.copy()

    def add(duration: float, kind: str, phase: str, region: int, vec: np.ndarray) -> None:
        nonlocal t, p
        seg = _Segment(t, duration, kind, phase, region, p.copy(), vec)
        segs.append(seg)
        t += duration
        p = seg.end()

    prev_region = 0
    for reg in params.scan.regions():
        x_const = reg.x_start - profile.run_in_s * v
        target = np.zeros(N_AXES)
        target[0], target[1] = x_const - 0.5 * v * Ta, reg.y
        d = target - p
        add(_move_time(d, profile), "move", "step", prev_region, d)
        add(Ta, "accel", "accelerate", reg.index, vel)
        add((reg.x_end - x_const) / v, "const", "constant", reg.index, vel)
        add(Ta, "decel", "decelerate", reg.index, vel)
        prev_region = reg.index
    if profile.final_settle_s > 0:
        add(profile.final_settle_s, "hold", "idle", 0, np.zeros(N_AXES))
    return segs


def _check_stroke(params: StageParams, low: np.ndarray, high: np.ndarray) -> None:
    """ValueError if the sampled reference range ``[low, high]`` (6,) leaves the stroke in x or y."""
    for ax, (lo, hi) in ((0, params.stroke_x), (1, params.stroke_y)):
        if low[ax] < lo - 1e-12 or high[ax] > hi + 1e-12:
            raise ValueError(
                f"scan_plan: the scan leaves the stroke along axis {ax} ([{low[ax]:.4f}, {high[ax]:.4f}] m, "
                f"stroke [{lo}, {hi}] m); reduce ScanProfile.run_in_s or accel_time_s"
            )


def hold_plan(name: str, rate_hz: float, position: np.ndarray, excitation: np.ndarray) -> Plan:
    """Hold ``position`` (6,) while injecting ``excitation`` (n, 6) at the input of G; phase "excite"."""
    exc = np.asarray(excitation, dtype=float)
    if exc.ndim != 2 or exc.shape[1] != N_AXES:
        raise ValueError(f"hold_plan: excitation must have shape (n, {N_AXES}), got {exc.shape}")
    n = exc.shape[0]
    pos = np.broadcast_to(np.asarray(position, dtype=float).reshape(N_AXES), (n, N_AXES))
    return Plan(
        name,
        rate_hz,
        pos,
        np.zeros((n, N_AXES)),
        exc,
        np.zeros(n, dtype=np.int64),
        np.full(n, PHASE_INDEX["excite"], dtype=np.int64),
    )


def idle_plan(name: str, rate_hz: float, position: np.ndarray, duration_s: float) -> Plan:
    """Hold ``position`` (6,) for ``duration_s`` (s) without excitation; phase "idle"."""
    n = max(1, round(duration_s * rate_hz))
    pos = np.broadcast_to(np.asarray(position, dtype=float).reshape(N_AXES), (n, N_AXES))
    z = np.zeros((n, N_AXES))
    return Plan(name, rate_hz, pos, z, z, np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64))


def region_windows(plan: Plan, last_s: float = 0.5) -> list[tuple[int, int, int]]:
    """``(region, start, stop)`` sample ranges of the last ``last_s`` (s) of each region's constant phase,
    in region order. Raises ``ValueError`` if a constant phase is shorter than ``last_s``."""
    n_win = round(last_s * plan.rate_hz)
    const = plan.phase == PHASE_INDEX["constant"]
    out = []
    for reg in np.unique(plan.region[const & (plan.region > 0)]):
        idx = np.nonzero(const & (plan.region == reg))[0]
        # the last contiguous run of this region's constant phase
        breaks = np.nonzero(np.diff(idx) != 1)[0]
        run = idx[breaks[-1] + 1 :] if breaks.size else idx
        if run.size < n_win:
            raise ValueError(
                f"region_windows: region {int(reg)} has {run.size / plan.rate_hz:.3f} s of constant "
                f"velocity, shorter than last_s = {last_s} s"
            )
        stop = int(run[-1]) + 1
        out.append((int(reg), stop - n_win, stop))
    return out


def concatenate(name: str, plans: list[Plan]) -> Plan:
    """The plans one after the other (same rate), as one plan called ``name``."""
    rate = plans[0].rate_hz
    if any(abs(p.rate_hz - rate) > 1e-9 * rate for p in plans):
        raise ValueError("concatenate: plans have different rates")
    return Plan(name, rate, *(np.concatenate([getattr(p, f) for p in plans]) for f in _FIELDS))


_FIELDS = ("reference", "acceleration", "excitation", "region", "phase")


def _slice(plan: Plan, start: int, stop: int | None, name: str) -> Plan:
    return Plan(name, plan.rate_hz, *(getattr(plan, f)[start:stop] for f in _FIELDS))


def disturbance_period_s(params: StageParams, max_period_s: float = 60.0) -> float:
    """The common period (s) of the floor-vibration lines, ``1 / gcd(f_k)``: the smallest ``T`` with
    every ``f_k T`` an integer. Raises ValueError if it exceeds ``max_period_s``."""
    from fractions import Fraction

    freqs = [Fraction(float(f)).limit_denominator(1000) for f in params.disturbance.floor.freq_hz]
    if not freqs:
        return 0.0  # nothing time-locked to synchronize with
    gcd = Fraction(math.gcd(*(f.numerator for f in freqs)), math.lcm(*(f.denominator for f in freqs)))
    period = float(1 / gcd)
    if period > max_period_s:
        raise ValueError(
            f"floor vibration lines {[float(f) for f in freqs]} Hz have no common period "
            f"below {max_period_s} s"
        )
    return period


@dataclass(frozen=True, eq=False)
class _Piece:
    """Samples ``first .. first + n - 1`` of the sampling of ``segments`` (at the plan's rate)."""

    segments: tuple[_Segment, ...]
    first: int
    n: int
    starts: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "starts", _starts(self.segments))


@dataclass(frozen=True, eq=False)
class SegmentPlan:
    """A plan made of pieces of sampled segment sequences, one after the other, sampled on demand.

    ``chunk`` evaluates only the samples asked for, with the arithmetic of sampling each piece's
    segments whole (``scan_plan``), so the samples are the same as those of the array plan. Holds a
    few dozen segments (kilobytes) whatever its length.
    """

    name: str
    rate_hz: float
    pieces: tuple[_Piece, ...]
    filter_from: int | None = None

    @property
    def n(self) -> int:
        return sum(p.n for p in self.pieces)

    @property
    def duration_s(self) -> float:
        return self.n / self.rate_hz

    @property
    def end_position(self) -> np.ndarray:
        return self.chunk(self.n - 1, self.n).reference[0].copy()

    @property
    def nbytes(self) -> int:
        """Bytes of array data this plan holds (its segments)."""
        return sum(s.p0.nbytes + s.vec.nbytes for p in self.pieces for s in p.segments) + sum(
            p.starts.nbytes for p in self.pieces
        )

    def chunk(self, start: int, stop: int) -> PlanChunk:
        """Samples ``[start, stop)``: position, acceleration, zero excitation, region and phase."""
        _check_range(self.name, self.n, start, stop)
        parts = []
        offset = 0
        for piece in self.pieces:
            a, b = max(start, offset), min(stop, offset + piece.n)
            if a < b:
                m0 = piece.first + a - offset
                parts.append(_evaluate(piece.segments, piece.starts, self.rate_hz, m0, m0 + b - a))
            offset += piece.n
        columns = zip(*parts, strict=True)
        pos, acc, region, phase = (np.concatenate(x) if len(parts) > 1 else x[0] for x in columns)
        return PlanChunk(pos, acc, np.zeros_like(pos), region, phase)

    def materialize(self) -> Plan:
        """The whole plan as arrays (for tests and analysis; a scan at 5 kHz is ~30 MB)."""
        c = self.chunk(0, self.n)
        return Plan(self.name, self.rate_hz, *(getattr(c, f) for f in _FIELDS), filter_from=self.filter_from)


@dataclass(frozen=True, eq=False)
class ExcitationPlan:
    """Hold ``position`` (6,) while injecting the multisine ``spec`` at the input of G, its input ``i``
    on axis ``columns[i]`` (an index into the axis order); phase "excite", region 0.

    Queued, it holds the spec (its line amplitudes and phases); running, also one period of the
    signal (``period_samples x n_inputs`` floats), from which every chunk is cut: the samples are
    those of ``spec.signal()``.
    """

    name: str
    rate_hz: float
    position: np.ndarray
    spec: MultisineSpec
    columns: tuple[int, ...]
    filter_from: int | None = None
    _period: list = field(default_factory=list, init=False, repr=False)  # [one period], once running

    def __post_init__(self) -> None:
        pos = np.array(self.position, dtype=float).reshape(N_AXES)
        if not np.all(np.isfinite(pos)):
            raise ValueError(f"ExcitationPlan {self.name!r}: position must be finite, got {pos.tolist()}")
        pos.setflags(write=False)
        object.__setattr__(self, "position", pos)
        cols = tuple(int(c) for c in self.columns)
        distinct = len(set(cols)) == len(cols) and all(0 <= c < N_AXES for c in cols)
        if len(cols) != self.spec.n_inputs or not distinct:
            raise ValueError(
                f"ExcitationPlan {self.name!r}: columns {cols} must be {self.spec.n_inputs} distinct "
                f"axis indices in [0, {N_AXES})"
            )
        object.__setattr__(self, "columns", cols)
        if abs(self.spec.rate_hz - float(self.rate_hz)) > 1e-9 * float(self.rate_hz):
            raise ValueError(
                f"ExcitationPlan {self.name!r}: spec rate {self.spec.rate_hz} Hz differs from "
                f"{self.rate_hz} Hz"
            )

    @property
    def n(self) -> int:
        return self.spec.n_samples

    @property
    def duration_s(self) -> float:
        return self.n / self.rate_hz

    @property
    def end_position(self) -> np.ndarray:
        return self.position.copy()

    @property
    def nbytes(self) -> int:
        """Bytes of array data this plan holds (the spec, and one period once it ran)."""
        s = self.spec
        return (
            self.position.nbytes + s.lines.nbytes + s.amplitudes.nbytes + s.phases.nbytes
            + sum(a.nbytes for a in self._period)
        )

    def chunk(self, start: int, stop: int) -> PlanChunk:
        _check_range(self.name, self.n, start, stop)
        if not self._period:
            self._period.append(self.spec.period_signal())
        period = self._period[0]
        nb = stop - start
        exc = np.zeros((nb, N_AXES))
        exc[:, list(self.columns)] = period[np.arange(start, stop) % period.shape[0]]
        return PlanChunk(
            np.broadcast_to(self.position, (nb, N_AXES)),
            np.zeros((nb, N_AXES)),
            exc,
            np.zeros(nb, dtype=np.int64),
            np.full(nb, PHASE_INDEX["excite"], dtype=np.int64),
        )

    def materialize(self) -> Plan:
        c = self.chunk(0, self.n)
        return Plan(self.name, self.rate_hz, *(getattr(c, f) for f in _FIELDS), filter_from=self.filter_from)


AnyPlan = Plan | SegmentPlan | ExcitationPlan


def _first_sample_of(piece_segments: tuple[_Segment, ...], rate_hz: float, phase: str) -> int:
    """The first sample of the segments' sampling that belongs to a segment of ``phase``."""
    starts = _starts(piece_segments)
    j = next(i for i, s in enumerate(piece_segments) if s.phase == phase)
    guess = max(0, math.floor(starts[j] * rate_hz) - 2)
    m = np.arange(guess, guess + 6)
    idx = np.searchsorted(starts, m / rate_hz + 1e-12, side="right") - 1
    return int(m[np.argmax(idx >= j)])


def _sampled_range(piece: _Piece, rate_hz: float, block: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Minimum and maximum (6,) of the sampled position over the whole piece, a block at a time."""
    lo, hi = np.full(N_AXES, np.inf), np.full(N_AXES, -np.inf)
    for m0 in range(piece.first, piece.first + piece.n, block):
        pos = _evaluate(piece.segments, piece.starts, rate_hz, m0, min(m0 + block, piece.first + piece.n))[0]
        lo, hi = np.minimum(lo, pos.min(axis=0)), np.maximum(hi, pos.max(axis=0))
    return lo, hi


def _checked_scan(params: StageParams, rate_hz: float, start: np.ndarray, profile: ScanProfile) -> _Piece:
    """The whole scan from ``start`` as one piece, refused (as ``scan_plan``) if it leaves the stroke."""
    segs = tuple(_scan_segments(params, start, profile))
    piece = _Piece(segs, 0, _sample_count(list(segs), rate_hz))
    _check_stroke(params, *_sampled_range(piece, rate_hz))
    return piece


def synchronized_scan_plan(
    params: StageParams,
    rate_hz: float,
    start: np.ndarray,
    t_now: float,
    period_s: float,
    profile: ScanProfile | None = None,
) -> SegmentPlan:
    """The scan, its regions started on a grid of ``period_s`` of stage time, so that every scan
    sees the same time-locked (floor) disturbance, as the position-locked ones repeat anyway.

    ``start`` (6,) current position, ``t_now`` the stage time (s) at the plan's first sample. The plan:
    the step from ``start`` to the first region's run-up point, an ``idle`` hold there (at least
    ``SYNC_SETTLE_S``) until ``t_now + elapsed`` is a multiple of ``period_s``, then the regions of
    :func:`scan_plan`; ``filter_from`` is the first region's first ``accelerate`` sample (the loop
    arms the filters there). Its samples are those of the concatenation of the approach (the scan
    from ``start`` up to its first acceleration), ``idle_plan`` and the scan from the run-up point
    from its first acceleration on, generated on demand (:class:`SegmentPlan`).
    """
    rate_hz = float(rate_hz)
    profile = profile or ScanProfile()
    approach = _checked_scan(params, rate_hz, start, profile)
    first = _first_sample_of(approach.segments, rate_hz, "accelerate")
    home = _evaluate(approach.segments, approach.starts, rate_hz, first, first + 1)[0][0]
    regions = _checked_scan(params, rate_hz, home, profile)
    r_first = _first_sample_of(regions.segments, rate_hz, "accelerate")
    regions = _Piece(regions.segments, r_first, regions.n - r_first)
    steps = round(period_s * rate_hz)
    if steps and abs(steps - period_s * rate_hz) > 1e-6 * steps:
        raise ValueError(f"synchronized_scan_plan: period {period_s} s is not a whole number of samples")
    k_now = round(t_now * rate_hz)
    wait = (-(k_now + first)) % steps if steps else 0
    settle = round(SYNC_SETTLE_S * rate_hz)
    if steps and wait < settle:  # let the approach settle before the filters are armed
        wait += steps * math.ceil((settle - wait) / steps)
    pieces = [_Piece(approach.segments, 0, first)] if first else []
    if wait:
        hold = _Segment(0.0, wait / rate_hz, "hold", "idle", 0, home.copy(), np.zeros(N_AXES))
        pieces.append(_Piece((hold,), 0, wait))
    pieces.append(regions)
    plan = SegmentPlan("scan", rate_hz, tuple(pieces))
    return dataclasses.replace(plan, filter_from=plan.n - regions.n)
