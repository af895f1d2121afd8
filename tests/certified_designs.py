"""Test helpers: design results whose certificates are bound to their banks, and forgeries of them.

A correctly bound result is written through ``stagehil.formats.bind_certificate``, the function the
design engine itself uses, so tests and engine share one code path. The forgeries are what issue 12's
probe installed: a genuine result with a bank's ``rho`` scaled, or with a bank added on an axis the
design never certified.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import numpy as np
from stagehil import formats
from stagehil.axes import AXES


def model_design(
    rate_hz: float = 5000.0,
    K: dict[str, float] | None = None,
    axes: Sequence[str] = AXES,
    resonances: dict[str, tuple[float, ...]] | None = None,
) -> dict:
    """A ``stagehil.design/1`` result for the simulated stage from its exact sampled model: stable
    resonant modes (journal eqs. 13-15) at the floor-vibration lines, an ``initial`` (gain
    ``K["initial"]``) and an ``optimized`` (``K["optimized"]``) bank, each certified on the model's
    FRD of ``axes`` (``stagehil.design.stability.certify``) and bound to it as the engine does."""
    from stagehil.design.config import AxisConfig, DesignConfig
    from stagehil.design.engine import initial_bank
    from stagehil.design.stability import certify
    from stagehil.frd import FRD
    from stagehil.stage.controller import design_controller
    from stagehil.stage.model import load_stage_params, sampled_open_loop

    K = K or {"initial": 3.0, "optimized": 2.0}
    resonances = resonances or {"z": (5.7, 12.4)}
    axes = tuple(axes)
    params = load_stage_params()
    freq = np.logspace(-1, np.log10(0.45 * rate_hz), 3000)
    G = sampled_open_loop(params, freq, rate_hz, design_controller(params, rate_hz))
    idx = [AXES.index(a) for a in axes]
    frd = FRD(freq, G[:, idx][:, :, idx], axes, axes, source="model")
    result: dict = {"format": formats.DESIGN, "axes": list(axes), "filters": {}, "stability": {}}
    for which, gain in K.items():
        cfg = DesignConfig(axes={a: AxisConfig(f) for a, f in resonances.items()}, K=gain, zeta=0.01)
        bank = initial_bank(frd, resonances, cfg)
        result["filters"][which] = bank.to_json()
        result["stability"][which] = certify(freq, frd.response, bank.response(freq, axes), axes).to_dict()
    digest = formats.frd_digest([frd])
    for which in K:
        result = formats.bind_certificate(result, which, digest)
    return result


def scaled(result: dict, which: str, factor: float) -> dict:
    """``result`` with every ``rho1``/``rho2`` of bank ``which`` multiplied by ``factor`` (nothing else
    changed: the certificate still says what it said)."""
    out = copy.deepcopy(result)
    for resonances in out["filters"][which]["axes"].values():
        for r in resonances:
            r["rho1"] *= factor
            r["rho2"] *= factor
    return out


def with_added_axis(result: dict, which: str, axis: str, resonance: dict | None = None) -> dict:
    """``result`` with a resonance on ``axis`` added to bank ``which`` (an axis it did not certify)."""
    out = copy.deepcopy(result)
    res = resonance or {"f_hz": 8.0, "zeta": 0.01, "rho1": 1.0, "rho2": 0.01}
    out["filters"][which]["axes"].setdefault(axis, []).append(dict(res))
    return out


EXTRA_RESONANCE = {"f_hz": 9.9, "zeta": 0.02, "rho1": 0.1, "rho2": 0.0}


def forgeries(result: dict) -> list[tuple[str, dict, str, str]]:
    """Edits of a genuine, bound two-bank ``result`` that a reader must refuse: ``(name, forged,
    which, fragment)``, ``which`` the bank read and ``fragment`` a part of the refusal's message.
    Each leaves the verdict ``stable``: a reader that looks only at the verdict accepts them all."""
    changed = "not the ones their certificate certifies: its digest differs"
    unbound = "made by an older stagehil, or edited; re-run the design"
    not_axes = "are not the axes its certificate covers"
    out: list[tuple[str, dict, str, str]] = []
    for which in ("initial", "optimized"):
        other = "optimized" if which == "initial" else "initial"

        def edited(name: str, fragment: str, edit: Callable[[dict, dict, list], None], which=which) -> None:
            """``edit(forged, its certificate, the resonances of its first filtered axis)``."""
            forged = copy.deepcopy(result)
            bank = forged["filters"][which]["axes"]
            first = next(res for res in bank.values() if res)
            edit(forged, forged["stability"][which], first)
            out.append((f"{which}: {name}", forged, which, fragment))

        for factor in (0.5, 0.9, 1.0000001, 2.0, 10.0, 20.0, -1.0):
            out.append((f"{which}: rho x{factor}", scaled(result, which, factor), which, changed))
        for key in ("f_hz", "zeta", "rho1", "rho2"):
            edited(f"one ulp of {key}", changed, lambda d, c, res, k=key: res[0].update({k: _ulp(res[0][k])}))
        for axis in (a for a in AXES if a not in result["axes"]):
            out.append(
                (f"{which}: bank on {axis}", with_added_axis(result, which, axis), which, f"axis {axis!r}")
            )
        edited("an extra resonance", changed, lambda d, c, res: res.append(dict(EXTRA_RESONANCE)))
        edited("a resonance removed", changed, lambda d, c, res: res.pop())
        edited("resonances reversed", changed, lambda d, c, res: res.reverse())  # the same sum, other JSON
        edited(
            "the other bank's filters",
            changed,
            lambda d, c, res, w=which, o=other: _put(d["filters"], w, d["filters"][o]),
        )
        edited(
            "the other bank's certificate",
            changed,
            lambda d, c, res, w=which, o=other: _put(d["stability"], w, d["stability"][o]),
        )
        for key in ("bank_digest", "frd_digest", "axes"):
            edited(f"no {key}", unbound, lambda d, c, res, k=key: c.pop(k))
        edited(
            "bank_digest of all zeros", changed, lambda d, c, res: c.update(bank_digest="sha256:" + "0" * 64)
        )
        edited(
            "frd_digest of other data",
            "different FRD data",
            lambda d, c, res: c.update(frd_digest="sha256:" + "1" * 64),
        )
        edited("result axes reversed", not_axes, lambda d, c, res: d["axes"].reverse())
        edited("certified axes reversed", not_axes, lambda d, c, res: c["axes"].reverse())
    return out


def _ulp(v: float) -> float:
    return float(np.nextafter(v, np.inf))


def _put(section: dict, which: str, value: dict) -> None:
    section[which] = copy.deepcopy(value)
