"""Shared helpers for the stage-FMU tests: a session-built FMU and the low-level driver.

Import from a test module with::

    from fmu_fixtures import StageSim, stage_fmu  # noqa: F401  (``stage_fmu`` is a fixture)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from stagehil.stage.fmu_build import build_fmu
from stagehil.stage.fmu_driver import FMI2_ERROR, FMI2_OK, StageFmu

__all__ = ["FMI2_ERROR", "FMI2_OK", "StageSim", "disturbances", "stage_fmu", "tone_inputs"]


@pytest.fixture(scope="session")
def stage_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The stage FMU built once per session into a session-private cache (never under $HOME)."""
    cache = tmp_path_factory.getbasetemp() / "stagehil-cache"
    return build_fmu(out=None, params=None, cache_dir=cache)


class StageSim(StageFmu):
    """The production driver with the raw-status conventions these tests use.

    ``set_real`` and ``initialize`` return the raw FMI status instead of raising; start values that
    fail are recorded in ``status_set``. Construction leaves the instance in initialisation mode.
    """

    def __init__(self, fmu_path: Path, workdir: Path, **kwargs) -> None:
        super().__init__(fmu_path, workdir, strict=False, **kwargs)

    def set_real(self, values: dict[str, float]) -> int:  # type: ignore[override]
        """fmi2SetReal by name; returns the raw status."""
        return self.set_real_status(values)

    def initialize(self) -> int:  # type: ignore[override]
        """fmi2ExitInitializationMode; returns the raw status."""
        return self.exit_initialization_status()


def disturbances(floor: bool = False, ripple: bool = False, cable: bool = False, noise: bool = False) -> dict:
    """Boolean start values switching each generated disturbance source and the noise."""
    return {"floor_on": floor, "ripple_on": ripple, "cable_on": cable, "noise_on": noise}


def tone_inputs(
    n: int, h: float, freqs_hz: list[float], amps: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """(n, 6) sum of cosines (zero-mean velocity for a double integrator) plus small random steps."""
    t = np.arange(n) * h
    u = np.zeros((n, 6))
    for f in freqs_hz:
        ph = rng.uniform(-0.2, 0.2, 6)
        u += amps * np.cos(2 * math.pi * f * t[:, None] + ph)
    return u + 0.05 * amps * rng.standard_normal((n, 6))
