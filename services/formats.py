"""The versioned wire formats: each tag declared once, and the readers both sides of a wire use.

Tags: :data:`FILTERBANK` (``services.filters.FilterBank``), :data:`DISCRETE_FILTERBANK`
(``stagehil.discrete``), :data:`DESIGN` (the design result, ``result.json``), :data:`MULTISINE`
(``stagehil.multisine``), :data:`SIGNALS` and :data:`EXPERIMENT` (``stagehil.bus``).

:func:`read_design` is the one reader of a ``stagehil.design/1`` result, used by the stage's
``cmd/filter``, the measurement service, ``stagehil measure spectra --filter``, ``filters export``
and the REST service: it returns a filter bank only when its certificate says ``stable`` and is
bound to that very bank.

**Binding.** Each certificate ``stability.<bank>`` (bank ``initial`` | ``optimized``) records what
it certifies, written by :func:`bind_certificate` (the design engine's and the tests' one code path)::

    "axes": ["x", "theta_y"],           # the axes it certified: the design's axes, in order
    "frd_digest": "sha256:<64 hex>",    # frd_digest() of the FRD data it was certified on
    "bank_digest": "sha256:<64 hex>"    # bank_digest() of (bank, axes, frd_digest, verdict)

:func:`frd_digest` hashes, per FRD in order, a JSON header ``{"axes", "shape"}`` and the raw
little-endian bytes of ``freq_hz`` (float64) and ``response`` (complex128). :func:`bank_digest` is
the sha256 of ``json.dumps({"format": CERTIFIED_BANK, "filters": <bank>, "axes", "frd_digest",
"verdict"}, sort_keys=True, separators=(",", ":"))`` where ``<bank>`` is the bank as parsed
(``FilterBank.from_json(...).to_json()``: every number a float, written by ``repr``, which
round-trips exactly through JSON). :func:`read_design` refuses (:class:`CertificateMismatchError`,
a :class:`UncertifiedBankError`, so every caller's "not certified" path refuses it) a bank whose
certificate records no binding, whose digest differs, that has filters on an axis the certificate
does not cover, in a result whose ``axes`` are not the certified ones, or whose two certificates
name different FRD data. A digest is not a signature: it catches edits, mix-ups and a bank pasted
from another design, not a forger who recomputes it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:  # filters imports its tag from here: import the class lazily
    from stagehil.filters import FilterBank

FILTERBANK = "stagehil.filterbank/1"
DISCRETE_FILTERBANK = "stagehil.discrete_filterbank/1"
DESIGN = "stagehil.design/1"
MULTISINE = "stagehil.multisine/1"
SIGNALS = "stagehil.signals/1"
EXPERIMENT = "stagehil.experiment/1"
CERTIFIED_BANK = "stagehil.certified-bank/1"  # tag inside the serialization a bank_digest hashes
DIGEST_PREFIX = "sha256:"
BINDING_KEYS = ("axes", "frd_digest", "bank_digest")

BANKS = ("initial", "optimized")


class DesignFormatError(ValueError):
    """A payload is not a well-formed ``stagehil.design/1`` result (the message says where)."""


class UncertifiedBankError(ValueError):
    """The requested bank's certificate is not ``stable`` (``verdict`` and ``reason`` say why)."""

    def __init__(self, which: str, verdict: str, reason: str) -> None:
        self.which, self.verdict, self.reason = which, verdict, reason
        super().__init__(f"the {which} filters' certificate is {verdict!r}, not 'stable' ({reason})")


class CertificateMismatchError(UncertifiedBankError):
    """The bank's certificate is ``stable`` but does not certify this bank (``reason`` says how):
    no binding recorded, another bank's digest, filters on an uncertified axis, or other axes/FRD."""

    def __init__(self, which: str, verdict: str, reason: str) -> None:
        self.which, self.verdict, self.reason = which, verdict, reason
        ValueError.__init__(
            self, f"the {which} filters are not the ones their certificate certifies: {reason}"
        )


class _FRDLike(Protocol):
    freq_hz: Any
    response: Any

    @property
    def axes(self) -> tuple[str, ...]: ...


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


def frd_digest(frds: Sequence[_FRDLike]) -> str:
    """``"sha256:<hex>"`` of the FRD data a design was certified on: per FRD, in order, a JSON header
    ``{"axes": [...], "shape": [n_f, n, n]}`` and the little-endian bytes of ``freq_hz`` (float64, Hz)
    and ``response`` (complex128). Any changed value, axis name or order is another digest."""
    import numpy as np

    h = hashlib.sha256(b"stagehil.frd-digest/1\n")
    for frd in frds:
        freq = np.ascontiguousarray(frd.freq_hz, dtype="<f8")
        resp = np.ascontiguousarray(frd.response, dtype="<c16")
        header = json.dumps({"axes": list(frd.axes), "shape": list(resp.shape)}, separators=(",", ":"))
        h.update(header.encode() + b"\n")
        h.update(freq.tobytes())
        h.update(resp.tobytes())
    return DIGEST_PREFIX + h.hexdigest()


def bank_digest(bank: FilterBank, axes: Sequence[str], frd: str, verdict: str) -> str:
    """``"sha256:<hex>"`` of the canonical serialization of what a certificate certifies: ``bank``
    (as ``to_json`` writes it), the certified ``axes`` (in order), the ``frd`` digest and ``verdict``."""
    payload = {
        "format": CERTIFIED_BANK,
        "filters": bank.to_json(),
        "axes": list(axes),
        "frd_digest": frd,
        "verdict": verdict,
    }
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return DIGEST_PREFIX + hashlib.sha256(text.encode()).hexdigest()


def bind_certificate(data: Any, which: str, frd: str) -> dict:
    """A copy of design result ``data`` whose certificate of bank ``which`` records what it certifies:
    the result's ``axes``, the ``frd`` digest (:func:`frd_digest`) and the :func:`bank_digest` of
    ``filters.<which>``. The design engine writes every result through this."""
    result = check_design(data)
    axes = result.get("axes")
    if not (isinstance(axes, list) and axes and all(isinstance(a, str) for a in axes)):
        raise DesignFormatError("'axes' must be a non-empty list of axis names to bind a certificate")
    verdict = design_certificate(result, which).verdict
    bank = design_bank(result, which)
    binding = {"axes": list(axes), "frd_digest": frd, "bank_digest": bank_digest(bank, axes, frd, verdict)}
    stability = result["stability"]
    return {**result, "stability": {**stability, which: {**stability[which], **binding}}}


def _check_binding(data: dict, which: str, bank: FilterBank, verdict: str) -> None:
    """CertificateMismatchError unless the certificate of bank ``which`` certifies ``bank``."""
    cert = data["stability"][which]
    for key in BINDING_KEYS:
        value = cert.get(key)
        if key == "axes":
            ok = isinstance(value, list) and bool(value) and all(isinstance(a, str) for a in value)
        else:
            ok = isinstance(value, str) and value.startswith(DIGEST_PREFIX)
        if not ok:
            raise CertificateMismatchError(
                which,
                verdict,
                f"its certificate records no {key!r} (what it certifies): made by an older stagehil, "
                "or edited; re-run the design",
            )
    axes = cert["axes"]
    for axis, resonances in bank.filters.items():
        if resonances and axis not in axes:
            raise CertificateMismatchError(
                which,
                verdict,
                f"they have filters on axis {axis!r}, which the certificate does not cover (certified axes "
                f"{axes}); re-run the design with that axis",
            )
    if data.get("axes") != axes:
        raise CertificateMismatchError(
            which,
            verdict,
            f"the result's axes {data.get('axes')} are not the axes its certificate covers {axes}",
        )
    other = data["stability"].get(next(b for b in BANKS if b != which))
    theirs = other.get("frd_digest") if isinstance(other, dict) else None
    if isinstance(theirs, str) and theirs != cert["frd_digest"]:
        raise CertificateMismatchError(
            which,
            verdict,
            "the initial and optimized certificates name different FRD data: a bank and its certificate "
            "were taken from another design",
        )
    if bank_digest(bank, axes, cert["frd_digest"], verdict) != cert["bank_digest"]:
        raise CertificateMismatchError(
            which,
            verdict,
            "its digest differs from the one its certificate records: edited, or taken from another "
            "design; re-run the design",
        )


def read_design(data: Any, which: str = "optimized") -> FilterBank:
    """The bank ``which`` of a ``stagehil.design/1`` result, only if certified ``stable`` and bound.

    Raises :class:`DesignFormatError` for a malformed result, :class:`UncertifiedBankError` when the
    certificate is anything but ``stable`` (``unstable``, ``inconclusive``, ...) and its subclass
    :class:`CertificateMismatchError` when the certificate does not certify this bank (see the
    module docstring).
    """
    cert = design_certificate(data, which)
    if cert.verdict != "stable":
        raise UncertifiedBankError(which, cert.verdict, cert.reason)
    bank = design_bank(data, which)
    _check_binding(data, which, bank, cert.verdict)
    return bank


def with_bank_installed(data: Any, which: str) -> dict:
    """A design result whose ``optimized`` slots hold bank ``which`` (its filters, certificate,
    metrics and predictions): the stage installs a result's optimized bank, so this is how the
    initial filters of a design are deployed and scanned. ``which = "optimized"`` returns ``data``.
    The certificate moves with its binding, so the moved bank verifies (:func:`read_design`) as is."""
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
