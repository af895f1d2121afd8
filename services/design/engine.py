"""One whole design run: data -> initial filters -> CCP -> certificates and metrics.

``design(frds, spectra, config)`` is the single entry point used by the CLI and the REST service.
The first FRD is the nominal plant (objective and disturbance estimate); every FRD constrains the
filters (robust design).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from stagehil import formats
from stagehil.datafile import DataError
from stagehil.design.ccp import (
    CCPResult,
    DesignedAxis,
    DesignProblem,
    Iterate,
    LoopConstraints,
    build_problem,
    run_ccp,
    sensitivity_weights,
)
from stagehil.design.config import DesignConfig
from stagehil.design.initial import initial_filters
from stagehil.design.metrics import Evaluation, comparison_table, disturbance, evaluate, scaling
from stagehil.design.resonances import inverse_disturbance_spectrum, select_resonances
from stagehil.design.stability import StabilityCertificate, certify
from stagehil.filters import FilterBank, Resonance, resonant_basis
from stagehil.frd import FRD, interpolate_response
from stagehil.spectra import Spectra, pair

RESULT_FORMAT = formats.DESIGN


@dataclass(frozen=True)
class DesignResult:
    """Everything a design run produces (``to_json`` gives the documented ``result.json``)."""

    axes: tuple[str, ...]
    initial: FilterBank
    optimized: FilterBank
    metrics: dict[str, Evaluation]  # "without" | "initial" | "optimized"
    stability: dict[str, StabilityCertificate]  # "initial" | "optimized"
    ccp: CCPResult
    elapsed_s: float
    config: DesignConfig

    @property
    def ok(self) -> bool:
        return self.ccp.status != "failed"

    def table(self, unit_scale: float = 1.0) -> str:
        """Table-I-style comparison (per-axis RMS and normalized Frobenius figure)."""
        return comparison_table(self.metrics, self.axes, unit_scale=unit_scale)

    def to_json(self) -> dict:
        return {
            "format": RESULT_FORMAT,
            "status": self.ccp.status,
            "message": self.ccp.message,
            "axes": list(self.axes),
            "objective": self.config.objective,
            "filters": {"initial": self.initial.to_json(), "optimized": self.optimized.to_json()},
            "metrics": {k: v.to_dict() for k, v in self.metrics.items()},
            "iterations": [
                {"k": it.k, "gamma": it.gamma, "step_s": it.step_s, "rows": it.rows, "note": it.note}
                for it in self.ccp.iterations
            ],
            "stability": {k: v.to_dict() for k, v in self.stability.items()},
            "elapsed_s": self.elapsed_s,
        }


def _check_frds(frds: Sequence[FRD]) -> None:
    if not frds:
        raise DataError("design needs at least one FRD")
    for i, frd in enumerate(frds[1:], start=1):
        if frd.axes != frds[0].axes:
            raise DataError(f"{frd.source}: FRD {i} axes {frd.axes} differ from FRD 0 axes {frds[0].axes}")


def _check_baseline_invertible(
    freq_hz: np.ndarray, G: np.ndarray, source: str, max_condition: float = 1e12
) -> None:
    """Refuse ``G`` (n_f, n, n) where ``I + G`` is singular: ``S0 = (I + G)^-1`` and ``D`` need it."""
    cond = np.linalg.cond(np.eye(G.shape[1]) + G)
    bad = np.flatnonzero(~(cond < max_condition))
    if bad.size:
        i = int(bad[0])
        raise DataError(
            f"{source}: I + G is singular at {freq_hz[i]} Hz (spectra line {i}, condition number "
            f"{cond[i]:.3g}): the baseline loop must be stable, S0 = (I + G)^-1 finite"
        )


def _resonances(
    config: DesignConfig, freq: np.ndarray, D_pinv: np.ndarray, axes: tuple[str, ...], frd: FRD
) -> dict[str, tuple[float, ...]]:
    inverse = None
    chosen: dict[str, tuple[float, ...]] = {}
    for name, ax in config.axes.items():
        if name not in axes:
            raise DataError(f"config axis {name!r} is not in the FRD (axes {axes})")
        if ax.auto:
            if inverse is None:
                inverse = inverse_disturbance_spectrum(D_pinv)
            try:
                chosen[name] = select_resonances(
                    freq, inverse[:, axes.index(name)], ax.n_resonances, ax.min_separation_hz
                )
            except ValueError as exc:
                raise DataError(f'axes.{name}: resonances_hz = "auto": {exc}') from None
        else:
            chosen[name] = ax.resonances_hz
        for f in chosen[name]:
            if not frd.freq_hz[0] <= f <= frd.freq_hz[-1]:
                raise DataError(
                    f"axis {name}: resonance {f} Hz is outside the FRD band "
                    f"[{frd.freq_hz[0]}, {frd.freq_hz[-1]}] Hz"
                )
    return chosen


def initial_bank(frd: FRD, resonances: dict[str, tuple[float, ...]], config: DesignConfig) -> FilterBank:
    """Initial filters by stable resonant modes (journal eqs. 13-15), ``G_kk(j w_r)`` from ``frd.at``."""

    def g_at(f_hz: float) -> np.ndarray:
        return frd.at(np.array([f_hz]))[0]

    pairs = []
    for name, freqs in resonances.items():
        try:
            bank = initial_filters(
                frd.freq_hz, frd.response, frd.axes, {name: freqs}, config.zeta_of(name), config.K, G_at=g_at
            )
        except ValueError as exc:
            raise DataError(f"axis {name}: initial design: {exc}") from None
        pairs.append((name, bank.filters[name]))
    return FilterBank(tuple(pairs))


def certification_grid(
    frd: FRD,
    resonances: Sequence[Resonance],
    points_per_bandwidth: int = 8,
    widths: float = 5.0,
    points_per_decade: int = 100,
) -> np.ndarray:
    """The FRD grid, densified where ``F`` changes faster than the FRD resolves.

    A measured FRD is often coarser than a lightly damped filter peak (half-power bandwidth
    ``2 zeta f_r``: 0.1 Hz at 5 Hz for ``zeta = 0.01``) or than the filter's skirts. The grid gets
    ``points_per_decade`` log-spaced points over the FRD band and, where the FRD has fewer than
    ``points_per_bandwidth`` lines per bandwidth, points across ``+- widths`` bandwidths of each
    peak (both only where the FRD itself is sparser). ``F`` is known exactly there; ``G``, smooth,
    is interpolated (``FRD.at``). Returns the
    sorted grid (Hz) inside the FRD band.
    """
    f = frd.freq_hz
    lo = max(f[0], 1e-6)
    log = np.logspace(np.log10(lo), np.log10(f[-1]), max(2, int(points_per_decade * np.log10(f[-1] / lo))))
    j = np.clip(np.searchsorted(f, log), 1, f.size - 1)
    sparse = (f[j] - f[j - 1]) > log * (10.0 ** (1.0 / points_per_decade) - 1.0)  # FRD coarser than log
    extra = [f, log[sparse]]
    for r in resonances:
        bandwidth = 2.0 * r.zeta * r.f_hz
        i = int(np.clip(np.searchsorted(f, r.f_hz), 1, f.size - 1))
        if f[i] - f[i - 1] > bandwidth / points_per_bandwidth:
            n = int(2 * widths * points_per_bandwidth) + 1
            extra.append(r.f_hz + bandwidth * np.linspace(-widths, widths, n))
    grid = np.unique(np.concatenate(extra))
    return grid[(grid >= f[0]) & (grid <= f[-1])]


LOW_EXTENSION_DECADES = 3.0
LOW_EXTENSION_T_TOL = 0.05


def low_frequency_extension(frd: FRD, points: int = 200) -> tuple[np.ndarray, np.ndarray] | None:
    """``(freq_hz, G)`` below the lowest measured line, or None if the data does not justify it.

    A motion loop with integral action has ``T -> I`` towards DC. If the FRD's lowest line already
    shows it (``||T - I||_2 < LOW_EXTENSION_T_TOL``), ``G`` is extrapolated over three decades as
    ``G(f_min) (f_min / f)^2`` (a loop gain rising at least that fast, i.e. ``T`` no further from
    ``I`` than at ``f_min``), so the certificate can follow ``det(I + T(F - I)) ~ det F`` down to
    where ``F = I``. Typical use: a measured FRD starting at its multisine's first line (0.5 Hz).
    """
    g0 = frd.response[0]
    n = g0.shape[0]
    T0 = np.linalg.solve(np.eye(n) + g0, g0)
    if np.linalg.norm(T0 - np.eye(n), 2) >= LOW_EXTENSION_T_TOL or frd.freq_hz[0] <= 0:
        return None
    f = np.logspace(np.log10(frd.freq_hz[0]) - LOW_EXTENSION_DECADES, np.log10(frd.freq_hz[0]), points)[:-1]
    return f, g0[None, :, :] * ((frd.freq_hz[0] / f) ** 2)[:, None, None]


def certify_bank(frds: Sequence[FRD], bank: FilterBank) -> StabilityCertificate:
    """Worst-case certificate over every FRD (each on its own grid, densified at the resonances and,
    where the data allows, extended below the lowest line: ``low_frequency_extension``)."""
    worst: StabilityCertificate | None = None
    rank = {"stable": 0, "inconclusive": 1, "unstable": 2}
    for i, frd in enumerate(frds):
        grid = certification_grid(frd, [r for res in bank.filters.values() for r in res])
        G = frd.at(grid)
        low = low_frequency_extension(frd)
        if low is not None:
            grid, G = np.concatenate([low[0], grid]), np.concatenate([low[1], G])
        cert = certify(grid, G, bank.response(grid, frd.axes), frd.axes)
        if low is not None:
            cert = dataclasses.replace(
                cert, reason=f"{cert.reason} [G extrapolated below {frd.freq_hz[0]:.3g} Hz, where T ~ I]"
            )
        if len(frds) > 1:
            cert = dataclasses.replace(cert, reason=f"FRD {i} ({frd.source}): {cert.reason}")
        if worst is None or rank[cert.verdict] > rank[worst.verdict]:
            worst = cert
    assert worst is not None
    return worst


@dataclass(frozen=True)
class PreparedDesign:
    """Everything computed before the optimization: the CCP problem, the initial filters, and the
    data the metrics are evaluated on (the nominal FRD on the full spectra grid)."""

    problem: DesignProblem
    initial: FilterBank
    designed: tuple[DesignedAxis, ...]
    freq_hz: np.ndarray  # (n_f,) the spectra grid
    G_all: np.ndarray  # (n_f, n_y, n_y) on the spectra grid
    D_all: np.ndarray  # (n_f, n_y, n_e) disturbance estimate on the spectra grid
    w: np.ndarray  # (n_y,) scaling

    @property
    def rho0(self) -> np.ndarray:
        """The initial filters' parameters, stacked as the CCP variables."""
        return np.concatenate([self.initial.rho(a.name) for a in self.designed])

    def bank(self, rho: np.ndarray) -> FilterBank:
        """The filter bank of the stacked parameters ``rho``."""
        bank = self.initial
        for a, sl in zip(self.designed, self.problem.slices, strict=True):
            bank = bank.with_rho(a.name, rho[sl])
        return bank

    def evaluate(self, bank: FilterBank | None, axes: Sequence[str]) -> Evaluation:
        """Predicted metrics with ``bank`` (None = without filters) on the spectra grid."""
        F = None if bank is None else bank.response(self.freq_hz, axes)
        return evaluate(self.G_all, F, self.D_all, self.w, axes)


def prepare(frds: Sequence[FRD], spectra: Spectra, config: DesignConfig) -> PreparedDesign:
    """Validate the data, choose resonances, design the initial filters and build the CCP problem."""
    _check_frds(frds)
    nominal = frds[0]
    axes = nominal.axes
    G_all = pair(nominal, spectra)  # validates names, n_e >= n_y and the band
    _check_baseline_invertible(spectra.freq_hz, G_all, nominal.source)
    band = spectra.band(config.band_hz)
    G_obj = nominal.at(band.freq_hz)
    D_pinv = np.linalg.pinv(disturbance(G_obj, band.spectra))  # D^+ (n_o, n_e, n_y)
    w = scaling(spectra.spectra, config.scaling)
    resonances = _resonances(config, band.freq_hz, D_pinv, axes, nominal)
    init = initial_bank(nominal, resonances, config)
    designed = tuple(
        DesignedAxis(name, axes.index(name), freqs, tuple(r.zeta for r in init.filters[name]))
        for name, freqs in resonances.items()
    )
    phi_obj = [resonant_basis(band.freq_hz, a.f_hz, a.zeta) for a in designed]
    loops = []
    for m, frd in enumerate(frds):
        for i, a in enumerate(designed):
            grid = certification_grid(frd, init.filters[a.name])  # densified across this axis' peaks
            g = interpolate_response(frd.freq_hz, frd.response[:, a.index, a.index], grid, frd.source)
            ws, wu = sensitivity_weights(g, config.v_s, config.v_u)
            loops.append(LoopConstraints(m, i, grid, g, resonant_basis(grid, a.f_hz, a.zeta), ws, wu))
    problem = build_problem(config.objective, designed, G_obj, D_pinv, w, phi_obj, loops)
    return PreparedDesign(
        problem, init, designed, spectra.freq_hz, G_all, disturbance(G_all, spectra.spectra), w
    )


def _certified_fallback(
    frds: Sequence[FRD], prep: PreparedDesign, result: CCPResult, rejected: StabilityCertificate
) -> tuple[FilterBank, StabilityCertificate]:
    """The latest earlier iterate certified ``stable``, or no filter (``rho = 0``, the baseline loop,
    stable by assumption) with ``result`` marked failed. Updates ``result.rho`` and its message."""
    for rho in reversed(result.history[:-1]):
        cert = certify_bank(frds, prep.bank(rho))
        if cert.verdict == "stable":
            result.message += (
                f"; the last iterate failed the MIMO certificate ({rejected.reason}), returned an earlier one"
            )
            result.rho = rho
            return prep.bank(rho), cert
    result.rho = np.zeros(prep.problem.n_rho)
    result.status = "failed"
    result.message += (
        f"; no iterate passed the MIMO certificate (last: {rejected.reason}); returning no filter (rho = 0)"
    )
    bank = prep.bank(result.rho)
    return bank, certify_bank(frds, bank)


def design(
    frds: Sequence[FRD],
    spectra: Spectra,
    config: DesignConfig,
    progress: Callable[[Iterate], None] | None = None,
) -> DesignResult:
    """Run the whole design. Raises DataError/ConfigError on bad input; a failed optimization is
    reported in ``result.ccp.status == "failed"`` with the best feasible filters found.
    """
    t0 = time.perf_counter()
    prep = prepare(frds, spectra, config)
    axes = frds[0].axes
    result = run_ccp(
        prep.problem,
        prep.rho0,
        tolerance=config.tolerance,
        max_iterations=config.max_iterations,
        progress=progress,
    )
    optimized = prep.bank(result.rho)
    cert_opt = certify_bank(frds, optimized)
    if cert_opt.verdict == "unstable":
        optimized, cert_opt = _certified_fallback(frds, prep, result, cert_opt)
    metrics = {
        "without": prep.evaluate(None, axes),
        "initial": prep.evaluate(prep.initial, axes),
        "optimized": prep.evaluate(optimized, axes),
    }
    stability = {"initial": certify_bank(frds, prep.initial), "optimized": cert_opt}
    return DesignResult(
        axes, prep.initial, optimized, metrics, stability, result, time.perf_counter() - t0, config
    )
