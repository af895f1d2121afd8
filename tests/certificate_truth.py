"""Truth harness of the MIMO stability certificate: random loops with python-control as the reference.

Each case is a random coupled plant (per-axis suspension modes plus 1-3 flexible modes, some of them
lightly damped and placed between two lines of the FRD grid, where the data cannot see their peak),
decentralized lead(-integral) controllers and a resonant filter bank (random, destabilizing, or
shaped like the engine's optimized banks). The truth is the number of right-half-plane poles of the
closed loop ``e -> F -> C -> P -> y`` built and closed by python-control from state-space
realizations; the certificate sees only the FRD of ``G = P C`` on one of several grids and the bank.

Used by ``tests/test_certificate_truth.py`` (a few hundred cases) and
``benchmarks/bench_certificate.py`` (thousands). Frequencies in Hz unless named ``w`` (rad/s).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import control
import numpy as np
from stagehil.axes import AXES
from stagehil.filters import FilterBank, Resonance
from stagehil.frd import FRD

POLE_MARGIN = 1e-6  # skip draws with a closed-loop pole this close to the axis (relative): ambiguous truth


def stage_grid() -> np.ndarray:
    """The stage's measurement grid: every 0.5 Hz bin up to 20 Hz, 300 log lines 20 Hz - 2 kHz."""
    return np.union1d(np.arange(1, 41) * 0.5, np.geomspace(20.0, 2000.0, 300))


GRIDS = {
    "log300": np.geomspace(0.01, 3000.0, 300),
    "log1000": np.geomspace(0.01, 3000.0, 1000),
    "stage": stage_grid(),
    "union": np.union1d(np.geomspace(0.1, 3000.0, 2000), np.linspace(1.0, 20.0, 1000)),
}
FILTER_KINDS = ("random", "destabilizing", "optimized-like", "none")


@dataclass(frozen=True)
class Mode:
    w: float  # rad/s
    zeta: float
    b: np.ndarray  # (n,) input participation / modal mass
    c: np.ndarray  # (n,) output participation


@dataclass(frozen=True)
class TruthCase:
    n: int
    grid: str
    filters: str
    unresolved: bool  # a lightly damped flexible mode sits between two FRD lines
    frd: FRD
    bank: FilterBank
    n_rhp: int  # closed-loop poles in the open right half plane (python-control)
    modes: tuple[Mode, ...] = ()
    controllers: tuple[tuple[np.ndarray, np.ndarray], ...] = ()  # (num, den) per axis, s in rad/s

    def open_loop(self, freq_hz: np.ndarray) -> np.ndarray:
        """The true ``G = P C`` (n_f, n, n) at any frequencies (Hz)."""
        s = 2j * np.pi * np.asarray(freq_hz, dtype=float)
        C = np.stack([np.polyval(nu, s) / np.polyval(de, s) for nu, de in self.controllers], axis=1)
        return plant_frd(list(self.modes), np.asarray(freq_hz, dtype=float)) * C[:, None, :]


def _tf_ss(num: np.ndarray, den: np.ndarray) -> control.StateSpace:
    return control.tf2ss(control.tf(list(num), list(den)))


def plant_ss(modes: list[Mode], n: int) -> control.StateSpace:
    """Modal state space: ``y = sum_i c_i b_i^T u / (s^2 + 2 zeta_i w_i s + w_i^2)``."""
    m = len(modes)
    A, B, C = np.zeros((2 * m, 2 * m)), np.zeros((2 * m, n)), np.zeros((n, 2 * m))
    for i, md in enumerate(modes):
        A[2 * i, 2 * i + 1] = 1.0
        A[2 * i + 1, 2 * i] = -(md.w**2)
        A[2 * i + 1, 2 * i + 1] = -2 * md.zeta * md.w
        B[2 * i + 1] = md.b
        C[:, 2 * i] = md.c
    return control.ss(A, B, C, np.zeros((n, n)))


def plant_frd(modes: list[Mode], freq_hz: np.ndarray) -> np.ndarray:
    s = 2j * np.pi * freq_hz
    out = np.zeros((s.size, modes[0].b.size, modes[0].b.size), complex)
    for md in modes:
        out += np.outer(md.c, md.b)[None] / (s**2 + 2 * md.zeta * md.w * s + md.w**2)[:, None, None]
    return out


def filter_tf(res: tuple[Resonance, ...]) -> tuple[np.ndarray, np.ndarray]:
    num, den = np.array([1.0]), np.array([1.0])
    for r in res:
        w = r.w_rad_s
        d = np.array([1.0, 2 * r.zeta * w, w * w])
        num = np.polyadd(np.polymul(num, d), np.polymul(den, [r.rho2, r.rho1, 0.0]))
        den = np.polymul(den, d)
    return num, den


def _between_lines(grid: np.ndarray, lo_hz: float, hi_hz: float, rng: np.random.Generator) -> float:
    """A frequency in [lo, hi] Hz at the geometric middle of two adjacent grid lines."""
    i = np.flatnonzero((grid[:-1] >= lo_hz) & (grid[1:] <= hi_hz))
    k = int(rng.choice(i))
    return float(math.sqrt(grid[k] * grid[k + 1]))


def _draw_bank(rng: np.random.Generator, kind: str, axes: tuple[str, ...], fc: np.ndarray) -> FilterBank:
    pairs = []
    for k, axis in enumerate(axes):
        res = []
        if kind == "none":
            count = 0
        elif kind == "destabilizing":
            count = int(rng.integers(1, 3))
        else:
            count = int(rng.integers(0, 3))
        for j in range(count):
            f = fc[k] * math.exp(rng.uniform(math.log(0.2), math.log(3.0)))
            if kind == "optimized-like":
                z = rng.uniform(0.01, 0.1)
                g = math.exp(rng.uniform(math.log(0.3), math.log(3.0)))  # peak |F - 1|
                th = rng.uniform(-0.6 * math.pi, 0.6 * math.pi)
                rho1, rho2 = g * 2 * z * math.cos(th) * 2 * math.pi * f, rng.uniform(0.1, 0.3)
            else:
                z = rng.uniform(0.01, 0.3)
                g = math.exp(rng.uniform(math.log(0.1), math.log(4.0)))
                th = rng.uniform(0, 2 * math.pi)
                rho1, rho2 = g * 2 * z * math.cos(th) * 2 * math.pi * f, g * 2 * z * math.sin(th)
                if kind == "destabilizing" and j == 0:
                    rho2 = rng.uniform(0.5, 4.0)  # raises the loop gain above f by 1 + rho2
            res.append(Resonance(f, z, rho1, rho2))
        pairs.append((axis, tuple(res)))
    return FilterBank(tuple(pairs))


def draw_case(rng: np.random.Generator, n: int, grid: str, kind: str) -> TruthCase | None:
    """One random case, or None when the baseline loop is unstable or the truth is ambiguous."""
    freq = GRIDS[grid]
    axes = AXES[:n]
    coup = rng.uniform(0.0, 0.4)
    modes = []
    for i in range(n):
        e = np.eye(n)[i]
        m = rng.uniform(0.5, 5.0)
        modes.append(
            Mode(
                2 * np.pi * rng.uniform(0.2, 2.0),
                rng.uniform(0.02, 0.1),
                (e + coup * rng.standard_normal(n)) / m,
                e + coup * rng.standard_normal(n),
            )
        )
    unresolved = bool(rng.random() < 0.5)
    for j in range(int(rng.integers(1, 4))):
        if unresolved and j == 0:
            f = _between_lines(freq, 40.0, 400.0, rng)
            zeta = rng.uniform(0.002, 0.006)
        else:
            f = rng.uniform(40.0, 400.0)
            zeta = math.exp(rng.uniform(math.log(0.003), math.log(0.03)))
        strength = math.exp(rng.uniform(math.log(0.02), math.log(1.0)))
        modes.append(
            Mode(
                2 * np.pi * f,
                zeta,
                strength * rng.standard_normal(n) / rng.uniform(0.5, 5.0),
                rng.standard_normal(n),
            )
        )
    fc = rng.uniform(5.0, 30.0, size=n)
    integral = bool(rng.random() < 0.5)
    ctf = []
    for k in range(n):
        wc = 2 * np.pi * fc[k]
        num, den = np.array([3 / wc, 1.0]), np.array([1 / (3 * wc), 1.0])
        if integral:
            num, den = np.polymul(num, [1.0, wc / 10]), np.polymul(den, [1.0, 0.0])
        pkk = plant_frd(modes, np.array([fc[k]]))[0, k, k]
        s = 1j * wc
        ctf.append((num / abs(pkk * np.polyval(num, s) / np.polyval(den, s)), den))
    P = plant_ss(modes, n)
    Cd = control.append(*[_tf_ss(nu, de) for nu, de in ctf])
    eye = np.eye(n)
    p0 = control.feedback(P * Cd, eye).poles()
    if p0.real.max() > -POLE_MARGIN * max(1.0, float(np.abs(p0).max())):
        return None
    bank = _draw_bank(rng, kind, axes, fc)
    blocks = []
    for axis in axes:
        res = bank.filters[axis]
        blocks.append(_tf_ss(*filter_tf(res)) if res else control.ss([], [], [], [[1.0]]))
    Fd = control.append(*blocks)
    poles = control.feedback(P * Cd * Fd, eye).poles()
    if np.min(np.abs(poles.real) / np.maximum(1.0, np.abs(poles))) < POLE_MARGIN:
        return None
    s = 2j * np.pi * freq
    Cf = np.stack([np.polyval(nu, s) / np.polyval(de, s) for nu, de in ctf], axis=1)
    G = plant_frd(modes, freq) * Cf[:, None, :]
    frd = FRD(freq, G, axes, axes, source=f"truth-{grid}")
    return TruthCase(
        n, grid, kind, unresolved, frd, bank, int(np.sum(poles.real > 0)), tuple(modes), tuple(ctf)
    )


def cases(seed: int, count: int) -> Iterator[TruthCase]:
    """``count`` cases cycling through 2-6 axes, the grids and the filter kinds."""
    rng = np.random.default_rng(seed)
    made = 0
    while made < count:
        n = 2 + made % 5
        grid = tuple(GRIDS)[(made // 5) % len(GRIDS)]
        kind = FILTER_KINDS[(made // 20) % len(FILTER_KINDS)]
        case = draw_case(rng, n, grid, kind)
        if case is not None:
            made += 1
            yield case


def _lead_integral(modes: list[Mode], fc: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Lead + integral controller per axis, unit loop gain at ``fc`` (Hz) on the rigid modes."""
    ctf = []
    for j, f in enumerate(fc):
        wc = 2 * np.pi * f
        num = np.polymul([3 / wc, 1.0], [1.0, wc / 10])
        den = np.polymul([1 / (3 * wc), 1.0], [1.0, 0.0])
        pkk = plant_frd(modes, np.array([f]))[0, j, j]
        s = 1j * wc
        ctf.append((num / abs(pkk * np.polyval(num, s) / np.polyval(den, s)), den))
    return ctf


def issue_case() -> TruthCase:
    """The false ``stable`` of issue 10: 2 axes, a 180 Hz zeta 0.005 flexible mode between two lines
    of a 300-point log FRD (0.1-3000 Hz), and a filter raising the loop gain above 15 Hz (F(inf) = 4.5);
    the loop with it has poles at +0.79 +- j 2 pi 179.8 rad/s, the certificate used to say ``stable``."""
    freq = np.geomspace(0.1, 3000.0, 300)
    k = int(np.searchsorted(freq, 180.0))
    f_mode = float(freq[k - 1] ** (1 - 0.5257) * freq[k] ** 0.5257)
    axes = ("x", "theta_y")
    rigid = [
        Mode(2 * np.pi * 0.5, 0.05, np.array([1.0, 0.1]), np.array([1.0, -0.05])),
        Mode(2 * np.pi * 0.7, 0.05, np.array([0.05, 0.5]), np.array([0.1, 1.0])),
    ]
    ctf = _lead_integral(rigid, np.array([30.0, 25.0]))
    b, c = np.array([1.0021, 0.7898]), np.array([-0.1753, 0.1294])
    s_m = 2j * np.pi * f_mode
    Cf = np.array([np.polyval(nu, s_m) / np.polyval(de, s_m) for nu, de in ctf])
    peak = np.outer(c, b) * Cf[None, :] / (2 * 0.005 * (2 * np.pi * f_mode) ** 2)
    b = 0.2853 * b / float(np.max(np.abs(np.linalg.eigvals(peak))))  # loop-gain peak of the mode 0.285
    modes = [*rigid, Mode(2 * np.pi * f_mode, 0.005, b, c)]
    res = (Resonance(15.487, 0.3, 0.0, 3.5),)
    bank = FilterBank((("x", res), ("theta_y", res)))
    P = plant_ss(modes, 2)
    Cd = control.append(*[_tf_ss(nu, de) for nu, de in ctf])
    Fd = control.append(*[_tf_ss(*filter_tf(bank.filters[a])) for a in axes])
    p0 = control.feedback(P * Cd, np.eye(2)).poles()
    poles = control.feedback(P * Cd * Fd, np.eye(2)).poles()
    assert p0.real.max() < 0, "issue case: the baseline loop must be stable"
    s = 2j * np.pi * freq
    C = np.stack([np.polyval(nu, s) / np.polyval(de, s) for nu, de in ctf], axis=1)
    frd = FRD(freq, plant_frd(modes, freq) * C[:, None, :], axes, axes, source="issue-10")
    return TruthCase(
        2, "log300", "destabilizing", True, frd, bank, int(np.sum(poles.real > 0)), tuple(modes), tuple(ctf)
    )
