"""Design configuration (the ``design.toml`` file) and its validation.

```toml
[design]
objective = "frobenius"        # or "row-l1"
band_hz = [1.0, 20.0]          # objective band; gain/phase constraints hold on the whole FRD band
tolerance = 1.001              # stop when gamma_k / gamma_(k-1) < tolerance
max_iterations = 100
zeta = 0.01                    # damping of every resonant filter
K = 2.0                        # initial design: |S| reduced K times at each resonance
v_s = 0.9090909090909091       # gain constraint |1 + G_kk F_k| >= v_s |1 + G_kk| (clipped at the peak)
# v_u = 3.0                    # optional bound |1 + G_kk F_k| <= v_u |1 + G_kk| below the peak
scaling = "rms"                # W: "rms" (journal) or "mean" (conference eq. 25)
# hf_gain_max = 1.05           # optional: |F_k(jw)| <= hf_gain_max above hf_from_hz
# hf_from_hz = 60.0
# solver = "working-set"       # or "cvxpy:<NAME>" (any installed cvxpy solver, e.g. "cvxpy:MOSEK")
[axes.x]
resonances_hz = [3.3, 8.9, 12.6]     # or "auto" with n_resonances = 3 (and min_separation_hz)
```
"""

from __future__ import annotations

import math
import numbers
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stagehil.axes import AXES
from stagehil.design.metrics import SCALINGS
from stagehil.safefile import InputLimitError, load_toml_file, unreadable_reason

OBJECTIVES = ("frobenius", "row-l1")


class ConfigError(ValueError):
    """Invalid design configuration; the message names the file (if any) and the key."""


def _show(value: Any) -> str:
    """A value as the user wrote it (TOML/JSON spelling for booleans)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


def _number(
    value: Any,
    name: str,
    *,
    kind: type = float,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    finite: bool = True,
) -> Any:
    """Return ``value`` as ``kind`` (float or int) if it is such a number within the bounds.

    Booleans and strings are refused (``true`` is not 1, ``"1.01"`` is not 1.01); ``kind=int``
    refuses non-integers; ``finite`` refuses NaN and +-Inf. ``name`` is the key, e.g. ``design.tolerance``,
    and the message reads ``design.tolerance must be > 1 (a finite number), got '1.01'``.
    """
    if gt is not None and lt is not None:
        bound = f"in ({gt:g}, {lt:g})"
    else:
        parts = [f"> {gt:g}" if gt is not None else "", f">= {ge:g}" if ge is not None else ""]
        parts.append(f"< {lt:g}" if lt is not None else "")
        bound = " and ".join(p for p in parts if p)
    noun = "an integer" if kind is int else "a finite number" if finite else "a number"
    want = f"{bound} ({noun})" if bound else noun

    def fail() -> ConfigError:
        return ConfigError(f"{name} must be {want}, got {_show(value)}")

    is_number = isinstance(value, numbers.Integral if kind is int else numbers.Real)
    if isinstance(value, bool) or not is_number:
        raise fail()
    out = kind(value)
    if math.isnan(out) or (finite and not math.isfinite(out)):
        raise fail()
    if (
        (gt is not None and not out > gt)
        or (ge is not None and not out >= ge)
        or (lt is not None and not out < lt)
    ):
        raise fail()
    return out


def _choice(value: Any, name: str, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ConfigError(f"{name} must be one of {choices}, got {_show(value)}")
    return value


@dataclass(frozen=True)
class AxisConfig:
    """Resonances of one axis: explicit frequencies (Hz) or ``auto`` selection of ``n_resonances``."""

    resonances_hz: tuple[float, ...] | None  # None = auto
    n_resonances: int = 0
    min_separation_hz: float = 0.5
    zeta: float | None = None  # overrides the design-wide zeta

    @property
    def auto(self) -> bool:
        return self.resonances_hz is None

    def checked(self, name: str) -> AxisConfig:
        """This axis with every field validated and normalized; errors name ``axes.<name>.<key>``."""
        where = f"axes.{name}"
        sep = _number(self.min_separation_hz, f"{where}.min_separation_hz", ge=0.0)
        zeta = None if self.zeta is None else _number(self.zeta, f"{where}.zeta", gt=0.0, lt=1.0)
        if self.resonances_hz is None:
            n = self.n_resonances
            if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
                raise ConfigError(
                    f'{where}.n_resonances must be an integer >= 1 for resonances_hz = "auto", got {_show(n)}'
                )
            return AxisConfig(None, int(self.n_resonances), sep, zeta)
        res = self.resonances_hz
        if isinstance(res, str | bytes) or not isinstance(res, Sequence) or not res:
            raise ConfigError(
                f'{where}.resonances_hz must be a non-empty list of Hz or "auto", got {_show(res)}'
            )
        freqs = []
        for i, f in enumerate(res):
            try:
                freqs.append(_number(f, f"{where}.resonances_hz[{i}]", gt=0.0))
            except ConfigError:
                raise ConfigError(
                    f"{where}.resonances_hz[{i}] must be a positive frequency (Hz), got {_show(f)}"
                ) from None
        seen: dict[float, int] = {}
        for i, f in enumerate(freqs):
            if f in seen:
                raise ConfigError(
                    f"{where}.resonances_hz has duplicate frequency {f} Hz at index {i} "
                    f"(first at {seen[f]}): {freqs}"
                )
            seen[f] = i
        return AxisConfig(tuple(freqs), self.n_resonances, sep, zeta)  # n_resonances unused here


@dataclass(frozen=True)
class DesignConfig:
    """Every setting of one design run (see the module docstring for meaning and units)."""

    axes: Mapping[str, AxisConfig]
    objective: str = "frobenius"
    band_hz: tuple[float, float] = (1.0, 20.0)
    tolerance: float = 1.001
    max_iterations: int = 100
    zeta: float = 0.01
    K: float = 2.0
    v_s: float = 1.0 / 1.1
    v_u: float | None = None
    scaling: str = "rms"
    hf_gain_max: float | None = (
        None  # |F_k(jw)| <= hf_gain_max above hf_from_hz (keeps F ~ 1 where data are thin)
    )
    hf_from_hz: float | None = None
    solver: str = "working-set"  # or "cvxpy:<NAME>": each step through the cvxpy formulation

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "objective", _choice(self.objective, "design.objective", OBJECTIVES))
        put(self, "band_hz", _band(self.band_hz))
        put(self, "tolerance", _number(self.tolerance, "design.tolerance", gt=1.0))
        put(self, "max_iterations", _number(self.max_iterations, "design.max_iterations", kind=int, ge=1))
        put(self, "zeta", _number(self.zeta, "design.zeta", gt=0.0, lt=1.0))
        put(self, "K", _number(self.K, "design.K", ge=1.0))
        put(self, "v_s", _number(self.v_s, "design.v_s", gt=0.0))
        if self.v_u is not None:
            put(self, "v_u", _number(self.v_u, "design.v_u", gt=0.0))
        put(self, "scaling", _choice(self.scaling, "design.scaling", SCALINGS))
        if not isinstance(self.solver, str) or not (
            self.solver == "working-set"
            or (self.solver.startswith("cvxpy:") and self.solver[len("cvxpy:") :].strip())
        ):
            raise ConfigError(
                f'design.solver must be "working-set" or "cvxpy:<NAME>" (a cvxpy solver, e.g. '
                f'"cvxpy:CLARABEL"), got {_show(self.solver)}'
            )
        if (self.hf_gain_max is None) != (self.hf_from_hz is None):
            raise ConfigError("design.hf_gain_max and design.hf_from_hz go together: set both or neither")
        if self.hf_gain_max is not None:
            put(self, "hf_gain_max", _number(self.hf_gain_max, "design.hf_gain_max", ge=1.0))
            put(self, "hf_from_hz", _number(self.hf_from_hz, "design.hf_from_hz", gt=0.0))
        if not isinstance(self.axes, Mapping):
            raise ConfigError(f"axes must map axis names to AxisConfig, got {_show(self.axes)}")
        if not self.axes:
            raise ConfigError("no [axes.<name>] section: nothing to design")
        axes = {}
        for name, ax in self.axes.items():
            if name not in AXES:
                raise ConfigError(f"[axes.{name}]: unknown axis; known axes are {AXES}")
            if not isinstance(ax, AxisConfig):
                raise ConfigError(f"[axes.{name}] must be an AxisConfig, got {_show(ax)}")
            axes[name] = ax.checked(name)
        put(self, "axes", axes)

    def zeta_of(self, axis: str) -> float:
        z = self.axes[axis].zeta
        return self.zeta if z is None else z


def _band(band: Any) -> tuple[float, float]:
    if isinstance(band, str | bytes) or not isinstance(band, Sequence) or len(band) != 2:
        raise ConfigError(f"design.band_hz must be [low, high] in Hz, got {_show(band)}")
    lo = _number(band[0], "design.band_hz[0]", gt=0.0)
    hi = _number(band[1], "design.band_hz[1]", gt=0.0)
    if not lo < hi:
        raise ConfigError(f"design.band_hz must be [low, high] with 0 < low < high, got {[lo, hi]}")
    return (lo, hi)


_AXIS_KEYS = ("resonances_hz", "n_resonances", "min_separation_hz", "zeta")
_DESIGN_KEYS = (
    "objective",
    "band_hz",
    "tolerance",
    "max_iterations",
    "zeta",
    "K",
    "v_s",
    "v_u",
    "scaling",
    "hf_gain_max",
    "hf_from_hz",
    "solver",
)


def _axis_from_toml(name: str, table: Any) -> AxisConfig:
    if not isinstance(table, Mapping):
        raise ConfigError(f"[axes.{name}] must be a table (with resonances_hz = ...), got {_show(table)}")
    unknown = sorted(set(table) - set(_AXIS_KEYS))
    if unknown:
        raise ConfigError(f"[axes.{name}]: unknown key {unknown[0]!r}; allowed {sorted(_AXIS_KEYS)}")
    if "resonances_hz" not in table:
        raise ConfigError(f"[axes.{name}]: missing 'resonances_hz' (a list of Hz or \"auto\")")
    res = table["resonances_hz"]
    sep = table.get("min_separation_hz", 0.5)
    zeta = table.get("zeta")
    if res == "auto":
        if "n_resonances" not in table:
            raise ConfigError(f'[axes.{name}]: resonances_hz = "auto" needs n_resonances >= 1 (missing)')
        return AxisConfig(None, table["n_resonances"], sep, zeta)
    if isinstance(res, str) or not isinstance(res, list) or not res:
        raise ConfigError(
            f'axes.{name}.resonances_hz must be a non-empty list of Hz or "auto", got {_show(res)}'
        )
    axis = AxisConfig(tuple(res), len(res), sep, zeta).checked(name)
    if "n_resonances" in table:
        n = _number(table["n_resonances"], f"axes.{name}.n_resonances", kind=int, ge=1)
        if n != len(res):
            raise ConfigError(
                f"axes.{name}.n_resonances = {n} disagrees with the {len(res)} frequencies in "
                f"resonances_hz (omit n_resonances with an explicit list)"
            )
    return axis


def config_from_dict(data: Mapping[str, Any], source: str = "<config>") -> DesignConfig:
    """Build a DesignConfig from parsed TOML/JSON (``{"design": {...}, "axes": {...}}``).

    Every error is a ConfigError whose message starts with ``source`` and names the key.
    """
    try:
        return _config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _config_from_dict(data: Any) -> DesignConfig:
    if not isinstance(data, Mapping):
        raise ConfigError(f"expected a table with [design] and [axes.<name>], got {_show(data)}")
    unknown = sorted(set(data) - {"design", "axes"})
    if unknown:
        raise ConfigError(f"unknown section [{unknown[0]}]; expected [design] and [axes.<name>]")
    design = data.get("design", {})
    if not isinstance(design, Mapping):
        raise ConfigError(f"[design] must be a table of settings, got design = {_show(design)}")
    bad = sorted(set(design) - set(_DESIGN_KEYS))
    if bad:
        raise ConfigError(f"unknown key design.{bad[0]}; allowed {sorted(_DESIGN_KEYS)}")
    axes_table = data.get("axes", {})
    if not isinstance(axes_table, Mapping):
        raise ConfigError(f"[axes] must be tables [axes.<name>], got axes = {_show(axes_table)}")
    axes = {name: _axis_from_toml(name, table) for name, table in axes_table.items()}
    return DesignConfig(axes=axes, **design)


def load_config(path: Path | str) -> DesignConfig:
    """Read and validate a ``design.toml``."""
    path = Path(path)
    if (reason := unreadable_reason(path)) is not None:
        raise ConfigError(reason)
    try:
        data = load_toml_file(path)  # bounded size and nesting depth; a UTF-8 BOM is accepted
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except InputLimitError as exc:
        raise ConfigError(str(exc)) from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    return config_from_dict(data, str(path))
