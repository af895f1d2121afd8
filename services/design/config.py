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
[axes.x]
resonances_hz = [3.3, 8.9, 12.6]     # or "auto" with n_resonances = 3 (and min_separation_hz)
```
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.axes import AXES
from services.design.metrics import SCALINGS

OBJECTIVES = ("frobenius", "row-l1")


class ConfigError(ValueError):
    """Invalid design configuration; the message names the key."""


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

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"design.objective must be one of {OBJECTIVES}, got {self.objective!r}")
        lo, hi = self.band_hz
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ConfigError(
                f"design.band_hz must be [low, high] with 0 < low < high, got {list(self.band_hz)}"
            )
        if not self.tolerance > 1.0:
            raise ConfigError(
                f"design.tolerance must be > 1 (ratio of successive gammas), got {self.tolerance}"
            )
        if self.max_iterations < 1:
            raise ConfigError(f"design.max_iterations must be >= 1, got {self.max_iterations}")
        if not 0 < self.zeta < 1:
            raise ConfigError(f"design.zeta must be in (0, 1), got {self.zeta}")
        if not self.K >= 1.0:
            raise ConfigError(f"design.K must be >= 1, got {self.K}")
        if not self.v_s > 0:
            raise ConfigError(f"design.v_s must be > 0, got {self.v_s}")
        if self.v_u is not None and not self.v_u > 0:
            raise ConfigError(f"design.v_u must be > 0, got {self.v_u}")
        if self.scaling not in SCALINGS:
            raise ConfigError(f"design.scaling must be one of {SCALINGS}, got {self.scaling!r}")
        if not self.axes:
            raise ConfigError("no [axes.<name>] section: nothing to design")
        for name, ax in self.axes.items():
            if name not in AXES:
                raise ConfigError(f"[axes.{name}]: unknown axis; known axes are {AXES}")
            if ax.zeta is not None and not 0 < ax.zeta < 1:
                raise ConfigError(f"axes.{name}.zeta must be in (0, 1), got {ax.zeta}")

    def zeta_of(self, axis: str) -> float:
        z = self.axes[axis].zeta
        return self.zeta if z is None else z


def _axis_from_toml(name: str, table: Mapping[str, Any]) -> AxisConfig:
    allowed = {"resonances_hz", "n_resonances", "min_separation_hz", "zeta"}
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"[axes.{name}]: unknown key {unknown[0]!r}; allowed {sorted(allowed)}")
    if "resonances_hz" not in table:
        raise ConfigError(f"[axes.{name}]: missing 'resonances_hz' (a list of Hz or \"auto\")")
    res = table["resonances_hz"]
    zeta = table.get("zeta")
    sep = float(table.get("min_separation_hz", 0.5))
    if res == "auto":
        n = table.get("n_resonances")
        if not isinstance(n, int) or n < 1:
            raise ConfigError(f'[axes.{name}]: resonances_hz = "auto" needs n_resonances >= 1, got {n!r}')
        return AxisConfig(None, n, sep, zeta)
    if not isinstance(res, list) or not res or not all(isinstance(f, int | float) for f in res):
        raise ConfigError(f'axes.{name}.resonances_hz must be a non-empty list of Hz or "auto", got {res!r}')
    freqs = tuple(float(f) for f in res)
    for i, f in enumerate(freqs):
        if not (f > 0 and math.isfinite(f)):
            raise ConfigError(f"axes.{name}.resonances_hz[{i}] must be a positive frequency, got {f}")
    if len(set(freqs)) != len(freqs):
        raise ConfigError(f"axes.{name}.resonances_hz has duplicate frequencies: {list(freqs)}")
    return AxisConfig(freqs, len(freqs), sep, zeta)


def config_from_dict(data: Mapping[str, Any], source: str = "<config>") -> DesignConfig:
    """Build a DesignConfig from parsed TOML/JSON (``{"design": {...}, "axes": {...}}``)."""
    unknown = sorted(set(data) - {"design", "axes"})
    if unknown:
        raise ConfigError(f"{source}: unknown section [{unknown[0]}]; expected [design] and [axes.<name>]")
    design = dict(data.get("design", {}))
    known = {"objective", "band_hz", "tolerance", "max_iterations", "zeta", "K", "v_s", "v_u", "scaling"}
    bad = sorted(set(design) - known)
    if bad:
        raise ConfigError(f"{source}: unknown key design.{bad[0]}; allowed {sorted(known)}")
    if "band_hz" in design:
        band = design["band_hz"]
        if not isinstance(band, list | tuple) or len(band) != 2:
            raise ConfigError(f"{source}: design.band_hz must be [low, high], got {band!r}")
        design["band_hz"] = (float(band[0]), float(band[1]))
    axes_table = data.get("axes", {})
    if not isinstance(axes_table, Mapping):
        raise ConfigError(f"{source}: [axes] must be tables [axes.<name>]")
    axes = {name: _axis_from_toml(name, table) for name, table in axes_table.items()}
    try:
        return DesignConfig(axes=axes, **design)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_config(path: Path | str) -> DesignConfig:
    """Read and validate a ``design.toml``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return config_from_dict(data, str(path))
