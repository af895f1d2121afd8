"""The README's typical session ships its 6-DOF design configuration inside the repository."""

from __future__ import annotations

from pathlib import Path

from stagehil.axes import AXES
from stagehil.design.config import load_config

ROOT = Path(__file__).resolve().parent.parent


def test_the_shipped_stage_design_config_designs_all_six_axes_on_the_band() -> None:
    config = load_config(ROOT / "examples" / "stage" / "design.toml")
    assert tuple(config.axes) == AXES
    assert config.band_hz == (1.0, 20.0)
    assert all(ax.auto and ax.n_resonances == 3 for ax in config.axes.values())
    readme = (ROOT / "README.md").read_text()
    assert "--config examples/stage/design.toml" in readme and "mkdir -p data" in readme
