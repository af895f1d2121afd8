"""The stage's physical parameters: dataclasses and the ``stage.toml`` parser (one per section).

``stage_fmu/stage.toml`` (the installed data package ``stagehil.stage_fmu``) is the single source
of truth: the FMU's C header (``stagehil.stage.fmu_build``) and the Python reference model
(``stagehil.stage.model``) are both generated from what this module reads. SI units throughout.
"""

from __future__ import annotations

import importlib.resources
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stagehil.axes import AXES
from stagehil.safefile import load_toml_file

N_AXES = len(AXES)


def stage_fmu_dir() -> Path:
    """Directory of the installed data package ``stagehil.stage_fmu``: ``stage.toml``, the C source
    and the vendored FMI headers (found with :mod:`importlib.resources`, so it works from a wheel)."""
    root = importlib.resources.files("stagehil.stage_fmu")
    if not isinstance(root, Path):  # a zipped install: gcc needs real files
        raise RuntimeError(f"stagehil.stage_fmu is not on the file system ({root!r}); install unzipped")
    return root


def default_params_path() -> Path:
    """Path of the default parameter file ``stage_fmu/stage.toml``."""
    return stage_fmu_dir() / "stage.toml"


def _ro(a: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.array(a, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"stage parameter {name!r} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"stage parameter {name!r} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _num(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"stage parameter {name!r} must be a number, got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ValueError(f"stage parameter {name!r} must be finite, got {x}")
    return x


def _positive(v: Any, name: str) -> float:
    x = _num(v, name)
    if x <= 0.0:
        raise ValueError(f"stage parameter {name!r} must be > 0, got {x}")
    return x


@dataclass(frozen=True, eq=False)
class Mode:
    """One flexible mode: frequency (Hz), relative damping, input/output participation (6,)."""

    name: str
    freq_hz: float
    damping: float
    input: np.ndarray
    output: np.ndarray


@dataclass(frozen=True, eq=False)
class FloorVibration:
    """Force-equivalent floor vibration: frequencies (n,) in Hz, amplitudes (n, 6) in N / N·m."""

    freq_hz: np.ndarray
    amplitude: np.ndarray


@dataclass(frozen=True, eq=False)
class Ripple:
    """Linear-motor force ripple with spatial period ``period_m`` (m) along x; vectors (6,)."""

    period_m: float
    sin1: np.ndarray
    cos1: np.ndarray
    sin2: np.ndarray
    cos2: np.ndarray
    profile: np.ndarray  # (4,): 1 + p1 xi + p2 xi^2 + p3 eta + p4 xi eta


@dataclass(frozen=True, eq=False)
class CableSlab:
    """Position-dependent cable-slab wrench; every coefficient is a (6,) vector in N / N·m."""

    offset: np.ndarray
    linear_x: np.ndarray
    quadratic_x: np.ndarray
    linear_y: np.ndarray
    period_m: float
    periodic: np.ndarray
    periodic_x: np.ndarray


@dataclass(frozen=True, eq=False)
class Disturbances:
    """The disturbance environment generated inside the FMU."""

    scale: float
    floor: FloorVibration
    ripple: Ripple
    cable: CableSlab


@dataclass(frozen=True)
class ScanRegion:
    """One scan region: constant-velocity travel from ``x_start`` to ``x_end`` (m) at row ``y`` (m)."""

    index: int
    x_start: float
    x_end: float
    y: float


@dataclass(frozen=True, eq=False)
class ScanGeometry:
    """Scan velocity (m/s), region length (m), row y positions (m), column x-centres (m), and the
    measured window (s): the last ``window_s`` of each region's constant-velocity segment."""

    velocity: float
    region_length: float
    rows_y: np.ndarray
    columns_x: np.ndarray
    window_s: float = 0.5

    def regions(self) -> tuple[ScanRegion, ...]:
        """The scan regions, numbered from 1 row-major (rows outer, columns inner)."""
        out = []
        for yr in self.rows_y:
            for xc in self.columns_x:
                half = 0.5 * self.region_length
                out.append(ScanRegion(len(out) + 1, float(xc - half), float(xc + half), float(yr)))
        return tuple(out)


@dataclass(frozen=True, eq=False)
class StageParams:
    """All physical parameters of the stage (see ``stage_fmu/stage.toml`` for meaning and units)."""

    mass: float
    inertia: np.ndarray  # (3,) Jxx, Jyy, Jzz about the CoG, kg·m²
    cog_offset: np.ndarray  # (3,) CoG relative to the POC, body x, y, z, m
    allocation: np.ndarray  # (6, 6) applied wrench per commanded wrench
    sensor: np.ndarray  # (6, 6) measured pose per true pose
    noise_std: np.ndarray  # (6,) m / rad
    modes: tuple[Mode, ...]
    stroke_x: np.ndarray  # (2,) m
    stroke_y: np.ndarray  # (2,) m
    scan: ScanGeometry
    disturbance: Disturbances
    source: Path | None = None

    @property
    def n_modes(self) -> int:
        """Number of flexible modes."""
        return len(self.modes)

    @property
    def n_states(self) -> int:
        """Dimension of the continuous state (12 + 2 n_modes)."""
        return 2 * N_AXES + 2 * len(self.modes)


def _section(d: dict[str, Any], key: str) -> dict[str, Any]:
    sec = d.get(key)
    if not isinstance(sec, dict):
        raise ValueError(f"stage parameter section [{key}] is missing")
    return sec


def _get(d: dict[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise ValueError(f"stage parameter {where}.{key} is missing")
    return d[key]


def _vectors(d: dict[str, Any], where: str, keys: tuple[str, ...], n: int = 6) -> dict[str, np.ndarray]:
    return {k: _ro(_get(d, k, where), (n,), f"{where}.{k}") for k in keys}


def parse_rigid(rigid: dict[str, Any]) -> tuple[float, np.ndarray, np.ndarray]:
    """``[rigid]``: mass (kg), inertia (3,) about the CoG (kg·m²), CoG offset (3,) from the POC (m).

    With both positive, the mass matrix at the POC is positive definite for any offset (it is a
    congruence of ``diag(m I, J)``), so no further check is needed."""
    mass = _positive(_get(rigid, "mass", "rigid"), "rigid.mass")
    inertia = _ro(_get(rigid, "inertia", "rigid"), (3,), "rigid.inertia")
    if np.any(inertia <= 0):
        raise ValueError(f"stage parameter 'rigid.inertia' must be > 0, got {inertia.tolist()}")
    return mass, inertia, _ro(_get(rigid, "cog_offset", "rigid"), (3,), "rigid.cog_offset")


def parse_sensing(sensing: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``[sensing]``: sensor matrix (6, 6) and noise standard deviations (6,) in m / rad."""
    sensor = _ro(_get(sensing, "sensor", "sensing"), (6, 6), "sensing.sensor")
    noise_std = _ro(_get(sensing, "noise_std", "sensing"), (6,), "sensing.noise_std")
    if np.any(noise_std < 0):
        raise ValueError(f"stage parameter 'sensing.noise_std' must be >= 0, got {noise_std.tolist()}")
    return sensor, noise_std


def parse_modes(raw_modes: Any) -> tuple[Mode, ...]:
    """``[[modes]]``: the flexible modes, numbered from 1 in messages."""
    if not isinstance(raw_modes, list):
        raise ValueError("stage parameter [[modes]] must be an array of tables")
    modes = []
    for k, m in enumerate(raw_modes, start=1):
        where = f"modes[{k}]"
        if not isinstance(m, dict):
            raise ValueError(f"stage parameter {where} must be a table")
        freq = _positive(_get(m, "freq_hz", where), f"{where}.freq_hz")
        zeta = _num(_get(m, "damping", where), f"{where}.damping")
        if not 0.0 < zeta < 1.0:
            raise ValueError(f"stage parameter '{where}.damping' must be in (0, 1), got {zeta}")
        vec = _vectors(m, where, ("input", "output"))
        modes.append(Mode(str(m.get("name", f"mode {k}")), freq, zeta, vec["input"], vec["output"]))
    return tuple(modes)


def parse_stroke(stroke: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``[stroke]``: x and y ranges ``[min, max]`` (m)."""
    out = []
    for axis in ("x", "y"):
        s = _ro(_get(stroke, axis, "stroke"), (2,), f"stroke.{axis}")
        if not s[1] > s[0]:
            raise ValueError(
                f"stage parameter 'stroke.{axis}' must be [min, max] with max > min, got {s.tolist()}"
            )
        out.append(s)
    return out[0], out[1]


def parse_scan(scan_d: dict[str, Any]) -> ScanGeometry:
    """``[scan]``: velocity (m/s), region length (m), row y and column x positions (m), and the
    measured window ``window_s`` (s, optional, default 0.5; at most a region's travel time)."""
    rows_y = np.array(_get(scan_d, "rows_y", "scan"), dtype=float)
    cols_x = np.array(_get(scan_d, "columns_x", "scan"), dtype=float)
    scan = ScanGeometry(
        velocity=_positive(_get(scan_d, "velocity", "scan"), "scan.velocity"),
        region_length=_positive(_get(scan_d, "region_length", "scan"), "scan.region_length"),
        rows_y=_ro(rows_y, rows_y.shape, "scan.rows_y"),
        columns_x=_ro(cols_x, cols_x.shape, "scan.columns_x"),
        window_s=_positive(scan_d.get("window_s", 0.5), "scan.window_s"),
    )
    if scan.window_s > scan.region_length / scan.velocity:
        raise ValueError(
            f"stage parameter 'scan.window_s' = {scan.window_s} s is longer than a region's "
            f"constant-velocity travel (region_length / velocity = {scan.region_length / scan.velocity} s)"
        )
    return scan


def parse_floor(floor_d: dict[str, Any]) -> FloorVibration:
    """``[disturbance.floor]``: frequencies (n,) in Hz and force amplitudes (n, 6) in N / N·m."""
    w = "disturbance.floor"
    ffreq = np.array(_get(floor_d, "freq_hz", w), dtype=float)
    if ffreq.ndim != 1 or ffreq.size < 1:
        raise ValueError(f"stage parameter '{w}.freq_hz' must be a non-empty list")
    ffreq = _ro(ffreq, ffreq.shape, f"{w}.freq_hz")
    if np.any(ffreq < 0):
        raise ValueError(f"stage parameter '{w}.freq_hz' must be >= 0, got {ffreq.tolist()}")
    return FloorVibration(ffreq, _ro(_get(floor_d, "amplitude", w), (ffreq.size, 6), f"{w}.amplitude"))


def parse_ripple(rip: dict[str, Any]) -> Ripple:
    """``[disturbance.ripple]``: spatial period (m), harmonic wrenches (6,), position profile (4,)."""
    w = "disturbance.ripple"
    vec = _vectors(rip, w, ("sin1", "cos1", "sin2", "cos2"))
    profile = _ro(_get(rip, "profile", w), (4,), f"{w}.profile")
    return Ripple(period_m=_positive(_get(rip, "period_m", w), f"{w}.period_m"), profile=profile, **vec)


def parse_cable(cab: dict[str, Any]) -> CableSlab:
    """``[disturbance.cable]``: cable-slab wrench coefficients (6,) and spatial period (m)."""
    w = "disturbance.cable"
    vec = _vectors(cab, w, ("offset", "linear_x", "quadratic_x", "linear_y", "periodic", "periodic_x"))
    return CableSlab(period_m=_positive(_get(cab, "period_m", w), f"{w}.period_m"), **vec)


def parse_disturbance(dist: dict[str, Any]) -> Disturbances:
    """``[disturbance]``: overall scale and its floor, ripple and cable sections."""
    return Disturbances(
        scale=_num(_get(dist, "scale", "disturbance"), "disturbance.scale"),
        floor=parse_floor(_section(dist, "floor")),
        ripple=parse_ripple(_section(dist, "ripple")),
        cable=parse_cable(_section(dist, "cable")),
    )


def parse_stage_params(data: dict[str, Any], source: Path | None = None) -> StageParams:
    """Validate a parsed ``stage.toml`` mapping and return the parameters, one parser per section.

    Raises ``ValueError`` naming the offending parameter (negative mass, zero damping, NaN, ...).
    """
    mass, inertia, cog = parse_rigid(_section(data, "rigid"))
    allocation = _ro(
        _get(_section(data, "actuation"), "allocation", "actuation"), (6, 6), "actuation.allocation"
    )
    sensor, noise_std = parse_sensing(_section(data, "sensing"))
    stroke_x, stroke_y = parse_stroke(_section(data, "stroke"))
    return StageParams(
        mass=mass,
        inertia=inertia,
        cog_offset=cog,
        allocation=allocation,
        sensor=sensor,
        noise_std=noise_std,
        modes=parse_modes(data.get("modes", [])),
        stroke_x=stroke_x,
        stroke_y=stroke_y,
        scan=parse_scan(_section(data, "scan")),
        disturbance=parse_disturbance(_section(data, "disturbance")),
        source=source,
    )


def load_stage_params(path: Path | None = None) -> StageParams:
    """Read and validate ``stage.toml`` (default: the installed ``stagehil.stage_fmu/stage.toml``)."""
    p = Path(path) if path is not None else default_params_path()
    return parse_stage_params(load_toml_file(p), source=p.resolve())


