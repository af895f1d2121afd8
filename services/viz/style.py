"""Colours shared by the rerun recordings and the matplotlib figures (RGB, 0-255)."""

from __future__ import annotations

from stagehil.axes import AXES

COLORS: dict[str, tuple[int, int, int]] = {
    "without": (127, 127, 127),  # grey
    "initial": (31, 119, 180),  # blue
    "optimized": (214, 39, 40),  # red
    "before": (127, 127, 127),
    "after": (214, 39, 40),
    "measured": (31, 119, 180),
    "band": (158, 202, 225),  # light blue
    "exact": (255, 127, 14),  # orange
    "bound": (0, 0, 0),
    "bound_vu": (148, 103, 189),  # purple
    "resonance": (44, 160, 44),  # green
    "marker": (140, 86, 75),  # brown
}

_TAB10 = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75))
AXIS_COLORS: dict[str, tuple[int, int, int]] = dict(zip(AXES, _TAB10, strict=True))


def mpl(name: str) -> tuple[float, float, float]:
    """A colour of :data:`COLORS` for matplotlib (0-1)."""
    return tuple(c / 255.0 for c in COLORS[name])  # type: ignore[return-value]
