"""The entity-path scheme of every stagehil recording, and its timelines (one place, see README).

Timelines:

- ``stage_time`` (duration): the stage's own clock (column ``t`` of a signal batch);
- ``log_frequency`` (sequence): ``round(1e6 * log10(f / 1 Hz))``, micro-decades, so a
  time-series view over it is a plot on a logarithmic frequency axis (0 = 1 Hz, 1 000 000 = 10 Hz);
- ``iteration`` (sequence): the CCP iteration ``k`` of a design.

Entities (``<id>`` a stage id, ``<axis>`` an axis name, ``<y>/<u>`` an FRD element, ``<label>`` a
spectra set such as ``before`` or ``after``, ``<setting>`` one of ``without``, ``initial``,
``optimized``):

- ``/stage/<id>/<group>``  Scalars on ``stage_time`` with one value per axis in each row (six
  series named ``<group> <axis>``, axes in ``stagehil.axes.AXES`` order), ``<group>`` in ``error``,
  ``reference``, ``plant_input``, ``excitation`` (signal units: m or rad); one entity per group
  rather than per axis halves the file and the recorder's CPU time (one time column per group)
- ``/stage/<id>/region``, ``/stage/<id>/phase``  Scalars (0 = none / 1..8; index into the phases)
- ``/stage/<id>/state/region``, ``/stage/<id>/state/phase``  StateChange at each transition
  (``r3``, ``constant``, ...)
- ``/stage/<id>/experiments``  TextLog: one line per end-of-experiment record
- ``/frd/<y>/<u>/{magnitude_db, upper_db, lower_db, phase_deg, exact_magnitude_db, exact_phase_deg}``
  Scalars on ``log_frequency`` (``upper``/``lower``: ``|G| +- std``, the per-line uncertainty band)
- ``/spectra/<label>/error/<axis>/<region>``  Scalars ``|E|`` (line amplitude) on ``log_frequency``
- ``/spectra/<label>/cas/<axis>/<region>``  the cumulative amplitude spectrum (high to low)
- ``/spectra/<label>/inverse_disturbance/<axis>``  ``||D^+[:, k]||``; ``.../resonances`` the chosen
  resonances as points
- ``/design/gamma``  Scalars on ``iteration``
- ``/design/sensitivity/<axis>/{<setting>, bound_ws, bound_vu}``  ``|S|`` in dB on ``log_frequency``
- ``/design/nyquist/<setting>``  LineStrips2D of ``det(I + T(F - I))`` (x = Re, y = -Im: the 2D
  view's y axis points down), ``/design/nyquist/origin`` the point 0
- ``/design/loci/<setting>/<k>``  LineStrips2D of eigenvalue ``k`` of ``G F`` (same convention),
  ``/design/loci/critical`` the point -1
- ``/design/table``  TextDocument (markdown): Table I, certificates, filters
"""

from __future__ import annotations

import numpy as np

STAGE_TIME = "stage_time"
LOG_FREQUENCY = "log_frequency"
ITERATION = "iteration"
LOG_FREQUENCY_SCALE = 1e6  # sequence units per decade
SETTINGS = ("without", "initial", "optimized")


def _part(name: str) -> str:
    """One path segment; refuses what would change the path's structure."""
    if not name or any(c in name for c in "/ \t\n\\") or name in (".", ".."):
        raise ValueError(f"invalid entity path part {name!r}")
    return name


def stage_signal(stage: str, group: str) -> str:
    """``/stage/<id>/<group>``: Scalars with one value per axis (``stagehil.axes.AXES`` order)."""
    return f"/stage/{_part(stage)}/{_part(group)}"


def stage_scalar(stage: str, name: str) -> str:
    """``/stage/<id>/region`` or ``/stage/<id>/phase``."""
    return f"/stage/{_part(stage)}/{_part(name)}"


def stage_state(stage: str, name: str) -> str:
    return f"/stage/{_part(stage)}/state/{_part(name)}"


def stage_experiments(stage: str) -> str:
    return f"/stage/{_part(stage)}/experiments"


def frd_element(output: str, input_: str, quantity: str) -> str:
    return f"/frd/{_part(output)}/{_part(input_)}/{_part(quantity)}"


def spectra(label: str, kind: str, axis: str, region: str | None = None) -> str:
    tail = f"/{_part(region)}" if region is not None else ""
    return f"/spectra/{_part(label)}/{_part(kind)}/{_part(axis)}{tail}"


def design(*parts: str) -> str:
    return "/design/" + "/".join(_part(p) for p in parts)


def log_frequency_index(freq_hz: np.ndarray) -> np.ndarray:
    """``round(1e6 * log10(f))`` as int64 (the ``log_frequency`` timeline) for ``freq_hz`` > 0 (Hz)."""
    f = np.asarray(freq_hz, dtype=float)
    if np.any(~(f > 0)):
        raise ValueError("log_frequency needs frequencies > 0 Hz")
    return np.round(LOG_FREQUENCY_SCALE * np.log10(f)).astype(np.int64)
