"""One whole design run: data -> initial filters -> CCP -> certificates and metrics.

``design(frds, spectra, config)`` is the single entry point used by the CLI and the REST service.
The first FRD is the nominal plant (objective and disturbance estimate); every FRD constrains the
filters (robust design).
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from stagehil import formats
from stagehil.datafile import DataError
from stagehil.design.acceptance import candidate_indices, choose_by_time_domain, steady_state_figures
from stagehil.design.ccp import (
    CCPResult,
    DesignedAxis,
    DesignProblem,
    HighFrequencyBound,
    Iterate,
    LoopConstraints,
    StepSolver,
    build_problem,
    cvxpy_step,
    run_ccp,
    sensitivity_weights,
)
from stagehil.design.config import ConfigError, DesignConfig
from stagehil.design.initial import initial_filters
from stagehil.design.inputs import possibly_singular
from stagehil.design.metrics import Evaluation, comparison_table, disturbance, evaluate, scaling
from stagehil.design.resonances import inverse_disturbance_spectrum, select_resonances
from stagehil.design.stability import StabilityCertificate, certify_response, unresolved_intervals, worst_of
from stagehil.design.timedomain import ScanPredictor, ScanRecord, TimeDomainPrediction
from stagehil.filters import FilterBank, Resonance, resonant_basis
from stagehil.frd import FRD, LOW_T_TOL, interpolate_response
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
    # worst ratio of each constraint to its bound on the check grid, per bank ("initial" | "optimized")
    constraints: dict[str, dict] = field(default_factory=dict)
    prediction: dict | None = None  # "prediction" of result.json: steady-state and time-domain figures
    frd_digest: str = ""  # formats.frd_digest of the FRDs the banks were certified on
    projected: FilterBank | None = None  # the infeasible initial bank projected onto the feasible set

    @property
    def ok(self) -> bool:
        return self.ccp.status != "failed"

    def table(self, unit_scale: float = 1.0) -> str:
        """Table-I-style comparison (per-axis RMS and normalized Frobenius figure)."""
        return comparison_table(self.metrics, self.axes, unit_scale=unit_scale)

    def _projection_json(self) -> dict | None:
        proj = self.ccp.projection
        if proj is None:
            return None
        assert self.projected is not None  # set by design() with the projection
        return {
            "violation": proj.violation,
            "max_deviation": proj.max_deviation,
            "lps": proj.lps,
            "note": proj.note,
            "filters": self.projected.to_json(),
        }

    def _hf_guard_json(self) -> dict | None:
        """The ``hf_gain_max`` option: its settings, the largest ``|F_k|`` above ``hf_from_hz`` of each
        bank (on the constraint grid) and the FRD intervals above it the certificate found unresolved."""
        if self.config.hf_gain_max is None:
            return None
        v = self.config.hf_gain_max
        return {
            "hf_gain_max": v,
            "hf_from_hz": self.config.hf_from_hz,
            "max_gain": {k: c["hf_gain"]["ratio"] * v for k, c in self.constraints.items() if "hf_gain" in c},
            "unresolved_hz": [
                list(iv)
                for iv in self.stability["optimized"].unresolved_hz
                if iv[1] >= self.config.hf_from_hz
            ],
        }

    def to_json(self) -> dict:
        """``result.json``; each certificate bound to its bank (``formats.bind_certificate``)."""
        out = {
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
            "constraints": self.constraints,
            "initial_projection": self._projection_json(),
            "hf_guard": self._hf_guard_json(),
            "prediction": self.prediction,
            "elapsed_s": self.elapsed_s,
        }
        for which in self.stability:
            out = formats.bind_certificate(out, which, self.frd_digest)
        return out


def _check_frds(frds: Sequence[FRD]) -> None:
    if not frds:
        raise DataError("design needs at least one FRD")
    for i, frd in enumerate(frds[1:], start=1):
        if frd.axes != frds[0].axes:
            raise DataError(f"{frd.source}: FRD {i} axes {frd.axes} differ from FRD 0 axes {frds[0].axes}")


def _check_baseline_invertible(
    freq_hz: np.ndarray, G: np.ndarray, source: str, max_condition: float = 1e12
) -> None:
    """Refuse ``G`` (n_f, n, n) where ``I + G`` is singular: ``S0 = (I + G)^-1`` and ``D`` need it.

    The 2-norm condition number (an SVD per line) is computed only where the cheap upper bound
    ``||A||_F ||A^-1||_F`` (``A = I + G``) does not already keep it below half the limit
    (``inputs.possibly_singular``)."""
    A = np.eye(G.shape[1]) + G
    suspect = possibly_singular(A, max_condition)
    cond = np.linalg.cond(A[suspect]) if suspect.size else np.empty(0)
    bad = np.flatnonzero(~(cond < max_condition))
    if bad.size:
        i = int(suspect[bad[0]])
        raise DataError(
            f"{source}: I + G is singular at {freq_hz[i]} Hz (spectra line {i}, condition number "
            f"{cond[bad[0]]:.3g}): the baseline loop must be stable, S0 = (I + G)^-1 finite"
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
        # every FRD interval that overlaps the peak window counts (not only the one holding f_r)
        i0 = int(np.clip(np.searchsorted(f, r.f_hz - widths * bandwidth), 1, f.size - 1))
        i1 = int(np.clip(np.searchsorted(f, r.f_hz + widths * bandwidth), 1, f.size - 1))
        if np.max(f[i0 : i1 + 1] - f[i0 - 1 : i1]) > bandwidth / points_per_bandwidth:
            n = int(2 * widths * points_per_bandwidth) + 1
            extra.append(r.f_hz + bandwidth * np.linspace(-widths, widths, n))
    grid = np.unique(np.concatenate(extra))
    return grid[(grid >= f[0]) & (grid <= f[-1])]


def check_grid(
    grid: np.ndarray, resonances: Sequence[Resonance], widths: float = 10.0, per_interval: int = 8
) -> np.ndarray:
    """The finer grid the constraints are checked on after every solve (Hz): every interval of the
    constraint ``grid`` split in two, and in ``per_interval`` parts within ``+- widths`` half-power
    bandwidths of a filter peak (where ``F`` changes fastest)."""
    lo, hi = grid[:-1], grid[1:]
    near = np.zeros(lo.size, dtype=bool)
    for r in resonances:
        bw = 2.0 * r.zeta * r.f_hz
        near |= (hi >= r.f_hz - widths * bw) & (lo <= r.f_hz + widths * bw)
    t = np.linspace(0.0, 1.0, per_interval + 1)[1:-1]
    parts = [grid, 0.5 * (lo + hi), (lo[near, None] + t[None, :] * (hi - lo)[near, None]).ravel()]
    return np.unique(np.concatenate(parts))


LOW_EXTENSION_DECADES = 3.0


def low_frequency_extension(frd: FRD, points: int = 200) -> tuple[np.ndarray, np.ndarray] | None:
    """``(freq_hz, G)`` below the lowest measured line, or None if the data does not justify it.

    A motion loop with integral action has ``T -> I`` towards DC. If the FRD's lowest line already
    shows it (``||T - I||_2 < LOW_T_TOL``, ``FRD.low_line_t_deviation``), ``G`` is extrapolated over
    three decades by ``FRD.extrapolate_below``, so the certificate can follow
    ``det(I + T(F - I)) ~ det F`` down to where ``F = I``. Typical use: a measured FRD starting at
    its multisine's first line (0.5 Hz).
    """
    if frd.low_line_t_deviation() >= LOW_T_TOL or frd.freq_hz[0] <= 0:
        return None
    f = np.logspace(np.log10(frd.freq_hz[0]) - LOW_EXTENSION_DECADES, np.log10(frd.freq_hz[0]), points)[:-1]
    return f, frd.extrapolate_below(f)


def certify_bank(
    frds: Sequence[FRD], bank: FilterBank, unresolved: Sequence[dict] | None = None
) -> StabilityCertificate:
    """Worst-case certificate over every FRD: each on its measured lines plus points across the
    filter peaks, refined adaptively (``stability.certify_response``) and, where the data allow,
    extended below the lowest line (``low_frequency_extension``). ``unresolved``: per FRD its
    ``stability.unresolved_intervals`` (data only: computed once when certifying several banks)."""
    certs = []
    resonances = [r for res in bank.filters.values() for r in res]
    for i, frd in enumerate(frds):
        low = low_frequency_extension(frd)
        extend = None if low is None else (float(low[0][0]), frd.extrapolate_below)
        cert = certify_response(
            frd.freq_hz,
            frd.response,
            lambda f, frd=frd: bank.response(f, frd.axes),
            frd.axes,
            grid_hz=certification_grid(frd, resonances),
            extend_below=extend,
            unresolved=None if unresolved is None else unresolved[i],
        )
        if len(frds) > 1:
            cert = cert.with_note(f"FRD {i} ({frd.source})")
        certs.append(cert)
    return certs[0] if len(certs) == 1 else worst_of(certs)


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
    loops, checks = [], []
    for m, frd in enumerate(frds):
        for i, a in enumerate(designed):
            grid = certification_grid(frd, init.filters[a.name])  # densified across this axis' peaks
            g = interpolate_response(frd.freq_hz, frd.response[:, a.index, a.index], grid, frd.source)
            ws, wu = sensitivity_weights(g, config.v_s, config.v_u)
            loops.append(LoopConstraints(m, i, grid, g, resonant_basis(grid, a.f_hz, a.zeta), ws, wu))
            peak = int(np.argmin(np.abs(1.0 + g)))
            fine = check_grid(grid, init.filters[a.name])
            g_f = interpolate_response(frd.freq_hz, frd.response[:, a.index, a.index], fine, frd.source)
            ws_f, wu_f = sensitivity_weights(
                g_f, config.v_s, config.v_u, fine, (float(grid[peak]), float(abs(1.0 + g[peak])))
            )
            checks.append(LoopConstraints(m, i, fine, g_f, resonant_basis(fine, a.f_hz, a.zeta), ws_f, wu_f))
    hf = []
    if config.hf_gain_max is not None:
        for i, a in enumerate(designed):
            grid = loops[i].freq_hz  # the nominal FRD's constraint grid of this axis
            above = grid[grid >= config.hf_from_hz]
            if above.size:
                above = np.union1d([config.hf_from_hz], above)
            if above.size == 0:
                raise DataError(
                    f"design.hf_from_hz = {config.hf_from_hz} Hz is above the FRD band (top "
                    f"{nominal.freq_hz[-1]} Hz): no frequency to bound |F| on"
                )
            hf.append(HighFrequencyBound(i, above, resonant_basis(above, a.f_hz, a.zeta), config.hf_gain_max))
    problem = build_problem(config.objective, designed, G_obj, D_pinv, w, phi_obj, loops, checks, hf)
    return PreparedDesign(
        problem, init, designed, spectra.freq_hz, G_all, disturbance(G_all, spectra.spectra), w
    )


Certify = Callable[[FilterBank], StabilityCertificate]  # certify_bank on the design's FRDs


def _certified_fallback(
    certify: Certify, prep: PreparedDesign, result: CCPResult, rejected: StabilityCertificate
) -> tuple[FilterBank, StabilityCertificate]:
    """The latest earlier iterate certified ``stable``, or no filter (``rho = 0``, the baseline loop,
    stable by assumption) with ``result`` marked failed. Updates ``result.rho`` and its message."""
    for rho in reversed(result.history[:-1]):
        cert = certify(prep.bank(rho))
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
    return bank, certify(bank)


def step_solver(solver: str) -> StepSolver | None:
    """The CCP step of ``design.solver``: None (the working-set LP) or the cvxpy formulation with an
    installed cvxpy solver; ConfigError naming the installed ones otherwise."""
    if solver == "working-set":
        return None
    name = solver.split(":", 1)[1].strip().upper()
    import cvxpy

    installed = cvxpy.installed_solvers()
    if name not in installed:
        raise ConfigError(
            f"design.solver = {solver!r}: cvxpy solver {name!r} is not installed; installed: {installed}"
        )
    return cvxpy_step(name)


def _accept_by_time_domain(
    certify: Certify, prep: PreparedDesign, result: CCPResult, predictor: ScanPredictor
) -> tuple[FilterBank, StabilityCertificate, TimeDomainPrediction, list[float | None]]:
    """Iterate acceptance by the time-domain prediction (``stagehil.design.acceptance``); updates
    ``result.rho`` and its message."""
    history = result.history
    same = [i for i, rho in enumerate(history) if np.array_equal(rho, result.rho)]
    current = same[-1] if same else None
    if current is None:  # the certified fallback returned no filter
        history, current = [*history, result.rho], len(history)
    idx = candidate_indices(len(history), current)
    zero = np.zeros(prep.problem.n_rho)
    choice = choose_by_time_domain(predictor, [prep.bank(history[i]) for i in idx], certify, prep.bank(zero))
    figs = ", ".join("-" if f is None else f"{f:.1f} %" for f in choice.figures)
    if choice.index < 0:
        result.rho = zero
        result.message += f"; time-domain acceptance: {choice.note} (candidates {figs})"
        cert = certify(choice.bank)
    else:
        result.rho = history[idx[choice.index]]
        result.message += (
            f"; time-domain acceptance: accepted iterate {idx[choice.index]} of {len(history) - 1} "
            f"(predicted {choice.prediction.figure:.1f} %; candidates {figs})"
        )
        cert = choice.certificate
    assert cert is not None
    return choice.bank, cert, choice.prediction, choice.figures


def design(
    frds: Sequence[FRD],
    spectra: Spectra,
    config: DesignConfig,
    progress: Callable[[Iterate], None] | None = None,
    record: ScanRecord | None = None,
) -> DesignResult:
    """Run the whole design. Raises DataError/ConfigError on bad input; a failed optimization is
    reported in ``result.ccp.status == "failed"`` with the best feasible filters found.

    ``record``: the no-filter scan's error record behind ``spectra`` (a spectra dataset's
    ``scan_*`` arrays): the filters are then accepted by the time-domain prediction of the
    measured figure (``stagehil.design.acceptance``) and ``prediction["time_domain"]`` reports it.
    """
    t0 = time.perf_counter()
    step = step_solver(config.solver)
    prep = prepare(frds, spectra, config)
    axes = frds[0].axes
    result = run_ccp(
        prep.problem,
        prep.rho0,
        tolerance=config.tolerance,
        max_iterations=config.max_iterations,
        progress=progress,
        step=step,
    )
    optimized = prep.bank(result.rho)
    unresolved = [unresolved_intervals(frd.freq_hz, frd.response, frd.axes) for frd in frds]

    @functools.cache  # a bank is certified once: the last iterate, the initial filters and no filter
    def certify(bank: FilterBank) -> StabilityCertificate:  # recur among the acceptance's candidates
        return certify_bank(frds, bank, unresolved)

    cert_opt = certify(optimized)
    if cert_opt.verdict == "unstable":
        optimized, cert_opt = _certified_fallback(certify, prep, result, cert_opt)
    td, candidates, td_initial = None, None, None
    if record is not None:
        predictor = ScanPredictor(record, frds[0], spectra.freq_hz, config.scaling)
        optimized, cert_opt, td, candidates = _accept_by_time_domain(certify, prep, result, predictor)
        with contextlib.suppress(ValueError):  # no decaying response: the initial filters are unstable
            td_initial = predictor.predict(prep.initial)
    metrics = {
        "without": prep.evaluate(None, axes),
        "initial": prep.evaluate(prep.initial, axes),
    }
    projected = None if result.projection is None else prep.bank(result.projection.rho)
    if projected is not None:
        metrics["projected"] = prep.evaluate(projected, axes)
    metrics["optimized"] = prep.evaluate(optimized, axes)
    stability = {"initial": certify(prep.initial), "optimized": cert_opt}
    constraints = {
        "initial": prep.problem.worst_ratios(prep.rho0),
        "optimized": prep.problem.worst_ratios(result.rho),
    }
    prediction = {
        "steady_state": steady_state_figures(metrics["optimized"], metrics["without"], axes),
        "time_domain": None if td is None else td.to_dict(),
        "time_domain_candidates_pct": candidates,
        "initial": {  # the same two predictions for the initial filters (Table I's middle row)
            "steady_state": steady_state_figures(metrics["initial"], metrics["without"], axes),
            "time_domain": None if td_initial is None else td_initial.to_dict(),
        },
        "scaling": {"method": config.scaling, "w": dict(zip(axes, prep.w.tolist(), strict=True))},
        "grid": {
            "f_min_hz": float(spectra.freq_hz[0]),
            "f_max_hz": float(spectra.freq_hz[-1]),
            "lines": int(spectra.n_f),
        },
    }
    return DesignResult(
        axes,
        prep.initial,
        optimized,
        metrics,
        stability,
        result,
        time.perf_counter() - t0,
        config,
        constraints,
        prediction,
        formats.frd_digest(frds),
        projected,
    )
