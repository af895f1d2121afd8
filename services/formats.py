"""The versioned wire formats: each tag declared once, and the readers both sides of a wire use.

Tags: :data:`FILTERBANK` (``services.filters.FilterBank``), :data:`DISCRETE_FILTERBANK`
(``stagehil.discrete``), :data:`DESIGN` (the design result, ``result.json``), :data:`MULTISINE`
(``stagehil.multisine``), :data:`SIGNALS` and :data:`EXPERIMENT` (``stagehil.bus``).

:func:`read_design` is the one reader of a ``stagehil.design/1`` result, used by the stage's
``cmd/filter``, the measurement service, ``stagehil measure spectra --filter``, ``filters export``
and the REST service: it returns a filter bank only when its certificate says ``stable``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # filters imports its tag from here: import the class lazily
    from stagehil.filters import FilterBank

FILTERBANK = "stagehil.filterbank/1"
DISCRETE_FILTERBANK = "stagehil.discrete_filterbank/1"
DESIGN = "stagehil.design/1"
MULTISINE = "stagehil.multisine/1"
SIGNALS = "stagehil.signals/1"
EXPERIMENT = "stagehil.experiment/1"

BANKS = ("initial", "optimized")


class DesignFormatError(ValueError):
    """A payload is not a well-formed ``stagehil.design/1`` result (the message says where)."""


class UncertifiedBankError(ValueError):
    """The requested bank's certificate is not ``stable`` (``verdict`` and ``reason`` say why)."""

    def __init__(self, which: str, verdict: str, reason: str) -> None:
        self.which, self.verdict, self.reason = which, verdict, reason
        super().__init__(f"the {which} filters' certificate is {verdict!r}, not 'stable' ({reason})")


@dataclass(frozen=True)
class Certificate:
    """The stability verdict of one bank as recorded in a design result."""

    verdict: str
    reason: str


def check_design(data: Any) -> dict:
    """``data`` itself when it is a JSON object tagged ``stagehil.design/1``; DesignFormatError otherwise."""
    if not isinstance(data, dict):
        kind = type(data).__name__
        raise DesignFormatError(f"design must be a JSON object ({DESIGN}), got {kind}")
    if data.get("format") != DESIGN:
        raise DesignFormatError(f"design format is {data.get('format')!r}, expected {DESIGN!r}")
    return data


def design_certificate(data: Any, which: str = "optimized") -> Certificate:
    """The certificate of bank ``which`` (``initial`` | ``optimized``) of a design result."""
    if which not in BANKS:
        raise DesignFormatError(f"unknown bank {which!r}; use one of {BANKS}")
    stability = check_design(data).get("stability")
    cert = stability.get(which) if isinstance(stability, dict) else None
    if not isinstance(cert, dict) or not isinstance(cert.get("verdict"), str):
        raise DesignFormatError(
            f"'stability' must be an object with {which!r}: {{'verdict': ...}} "
            f"(the certificate of the design's {which} filters)"
        )
    reason = cert.get("reason")
    return Certificate(cert["verdict"], reason if isinstance(reason, str) and reason else "no reason given")


def design_bank(data: Any, which: str = "optimized") -> FilterBank:
    """The bank ``which`` of a design result, whatever its certificate (for display and reports)."""
    from stagehil.filters import FilterBank

    filters = check_design(data).get("filters")
    if not isinstance(filters, dict) or not isinstance(filters.get(which), dict):
        raise DesignFormatError(f"'filters' must be an object with {which!r}: <a {FILTERBANK}>")
    try:
        return FilterBank.from_json(filters[which])
    except (ValueError, KeyError, TypeError) as exc:
        raise DesignFormatError(f"'filters.{which}' is not a valid {FILTERBANK}: {exc}") from None


def read_design(data: Any, which: str = "optimized") -> FilterBank:
    """The bank ``which`` of a ``stagehil.design/1`` result, only if certified ``stable``.

    Raises :class:`DesignFormatError` for a malformed result and :class:`UncertifiedBankError` when the
    certificate is anything but ``stable`` (``unstable``, ``inconclusive``, ...).
    """
    cert = design_certificate(data, which)
    if cert.verdict != "stable":
        raise UncertifiedBankError(which, cert.verdict, cert.reason)
    return design_bank(data, which)


def with_bank_installed(data: Any, which: str) -> dict:
    """A design result whose ``optimized`` slots hold bank ``which`` (its filters, certificate,
    metrics and predictions): the stage installs a result's optimized bank, so this is how the
    initial filters of a design are deployed and scanned. ``which = "optimized"`` returns ``data``."""
    result = check_design(data)
    if which == "optimized":
        return result
    if which not in BANKS:
        raise DesignFormatError(f"unknown bank {which!r}; use one of {BANKS}")
    out = dict(result)
    for key in ("filters", "stability", "metrics"):
        if isinstance(result.get(key), dict) and which in result[key]:
            out[key] = {**result[key], "optimized": result[key][which]}
    pred = result.get("prediction")
    if isinstance(pred, dict):
        mine = pred.get(which) if isinstance(pred.get(which), dict) else {}
        out["prediction"] = {
            **{k: v for k, v in pred.items() if k not in BANKS},
            "steady_state": mine.get("steady_state"),
            "time_domain": mine.get("time_domain"),
            "time_domain_candidates_pct": None,
        }
    return out
