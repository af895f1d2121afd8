"""Test helpers: design results whose certificates are bound to their banks, and forgeries of them.

A correctly bound result is written through ``stagehil.formats.bind_certificate``, the function the
design engine itself uses, so tests and engine share one code path. The forgeries are what issue 12's
probe installed: a genuine result with a bank's ``rho`` scaled, or with a bank added on an axis the
design never certified.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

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
