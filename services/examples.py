"""Synthetic 2-DOF (``x``, ``theta_y``) example: FRD + error spectra + a design config.

A translation/pitch stage (rigid body with a centre-of-gravity offset that couples the axes, one
flexible mode at 180 Hz) under decentralized PI + lead + low-pass control, as in the conference
paper's simulation. Disturbance peaks at a few frequencies in 1-20 Hz vary in amplitude and phase
over 12 scan regions; a weak broadband floor is added. Everything is deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.signal
from stagehil.axes import AXES
from stagehil.frd import FRD
from stagehil.safefile import write_text_atomic
from stagehil.spectra import Spectra

EXAMPLE_AXES = ("x", "theta_y")
MASS_KG = 60.0
INERTIA_KGM2 = 8.0
COG_OFFSET_M = 0.05
MODE_HZ, MODE_ZETA = 180.0, 0.02
BANDWIDTH_HZ = (30.0, 25.0)
PEAKS_HZ = (4.8, 6.7, 8.8, 12.6)

EXAMPLE_CONFIG = """\
# Design of resonant filters for the synthetic 2-DOF example (see README).
[design]
objective = "frobenius"        # or "row-l1"
band_hz = [1.0, 20.0]
tolerance = 1.001
max_iterations = 100
zeta = 0.01
K = 2.0
v_s = 0.9090909090909091
scaling = "rms"

[axes.x]
resonances_hz = [4.8, 6.7, 8.8]

[axes.theta_y]
resonances_hz = "auto"
n_resonances = 3
"""


@dataclass(frozen=True)
class StateSpace:
    """Continuous-time ``dx = A x + B u, y = C x + D u``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    def response(self, freq_hz: np.ndarray) -> np.ndarray:
        """``C (sI - A)^-1 B + D`` at ``s = j 2 pi f``, (n_f, n_out, n_in)."""
        s = 2j * np.pi * np.asarray(freq_hz)
        n = self.A.shape[0]
        X = np.linalg.solve(
            s[:, None, None] * np.eye(n) - self.A, np.broadcast_to(self.B, (s.size, *self.B.shape))
        )
        return self.C @ X + self.D


@dataclass(frozen=True)
class StageModel:
    """A synthetic stage: rigid body with coupling, flexible modes, decentralized controllers."""

    axes: tuple[str, ...]
    rigid_gain: np.ndarray  # (n, n): y = rigid_gain u / s^2
    mode_hz: tuple[float, ...]
    mode_zeta: tuple[float, ...]
    mode_b: np.ndarray  # (n_modes, n) modal input participation
    mode_c: np.ndarray  # (n, n_modes) modal output participation
    bandwidth_hz: tuple[float, ...]

    def plant(self) -> StateSpace:
        """Plant from actuator forces/torques to measured positions (state: positions, velocities, modes)."""
        n, n_m = len(self.axes), len(self.mode_hz)
        A = np.zeros((2 * n + 2 * n_m, 2 * n + 2 * n_m))
        B = np.zeros((A.shape[0], n))
        C = np.zeros((n, A.shape[0]))
        A[0:n, n : 2 * n] = np.eye(n)
        B[n : 2 * n] = self.rigid_gain
        C[:, 0:n] = np.eye(n)
        for i, (f, z) in enumerate(zip(self.mode_hz, self.mode_zeta, strict=True)):
            w, o = 2 * np.pi * f, 2 * n + 2 * i
            A[o, o + 1] = 1.0
            A[o + 1, o], A[o + 1, o + 1] = -(w**2), -2 * z * w
            B[o + 1] = self.mode_b[i]
            C[:, o] = self.mode_c[:, i]
        return StateSpace(A, B, C, np.zeros((n, n)))

    def controller(self) -> StateSpace:
        """Decentralized PI + lead + 2nd-order low-pass per axis, crossover at ``bandwidth_hz``."""
        blocks = []
        for g, f_c in zip(np.diag(self.rigid_gain), self.bandwidth_hz, strict=True):
            wc, a = 2 * np.pi * f_c, 12.0
            k = wc**2 / (g * np.sqrt(a))
            num = np.polymul([k / (wc / np.sqrt(a)), k], [1.0, wc / 8])  # lead zero, integrator zero
            den = np.polymul([1.0 / (wc * np.sqrt(a)), 1.0], [1.0, 0.0])  # lead pole, integrator
            wl = 8 * wc
            blocks.append(
                scipy.signal.tf2ss(np.polymul(num, [wl**2]), np.polymul(den, [1.0, 1.4 * wl, wl**2]))
            )
        n = len(blocks)
        sizes = [b[0].shape[0] for b in blocks]
        A = scipy.linalg.block_diag(*[b[0] for b in blocks])
        B = np.zeros((sum(sizes), n))
        C = np.zeros((n, sum(sizes)))
        o = 0
        for i, (_, b_, c_, _) in enumerate(blocks):
            B[o : o + sizes[i], i] = b_[:, 0]
            C[i, o : o + sizes[i]] = c_[0]
            o += sizes[i]
        return StateSpace(A, B, C, np.diag([b[3][0, 0] for b in blocks]))

    def closed_loop_poles(self) -> np.ndarray:
        """Poles of the baseline loop (F = I), e = -y."""
        p, c = self.plant(), self.controller()
        A = np.block([[p.A - p.B @ c.D @ p.C, p.B @ c.C], [-c.B @ p.C, c.A]])
        return np.linalg.eigvals(A)

    def open_loop(self, freq_hz: np.ndarray) -> np.ndarray:
        """``G = P C`` (loop broken at the error), (n_f, n, n)."""
        return self.plant().response(freq_hz) @ self.controller().response(freq_hz)


def two_dof_model() -> StageModel:
    """The 2-DOF translation/pitch stage of the README example."""
    act = np.array([[1.0, 0.0], [COG_OFFSET_M, 1.0]])  # frame force/torque -> CoG force/torque
    sens = np.array([[1.0, -COG_OFFSET_M], [0.0, 1.0]])  # CoG motion -> measured x, theta_y
    gain = sens @ np.diag([1.0 / MASS_KG, 1.0 / INERTIA_KGM2]) @ act
    return StageModel(
        EXAMPLE_AXES,
        gain,
        (MODE_HZ,),
        (MODE_ZETA,),
        np.array([[0.4, 0.3]]) / np.sqrt(MASS_KG),
        np.array([[0.5], [0.8]]) / np.sqrt(MASS_KG),
        BANDWIDTH_HZ,
    )


def six_dof_model(seed: int = 1) -> StageModel:
    """A 6-DOF FPD-like stage (axes ``AXES``): 400 kg, CoG offset coupling x/theta_y and y/theta_x,
    1-2 % random actuator/sensor cross-coupling, three flexible modes at 120/180/260 Hz."""
    rng = np.random.default_rng(seed)
    m, jx, jy, jz, h = 400.0, 60.0, 90.0, 120.0, 0.04
    inv = np.diag([1 / m, 1 / m, 1 / jz, 1 / m, 1 / jx, 1 / jy])
    act = np.eye(6) + 0.015 * rng.standard_normal((6, 6))
    act[5, 0] += h  # x force at the frame -> pitch torque about the CoG
    act[4, 1] -= h
    sens = np.eye(6) + 0.01 * rng.standard_normal((6, 6))
    sens[0, 5] -= h
    sens[1, 4] += h
    b = rng.uniform(-1, 1, (3, 6)) / np.sqrt(m) * np.array([1, 1, 3, 1, 3, 3])
    c = rng.uniform(-1, 1, (6, 3)) / np.sqrt(m) * np.array([1, 1, 0.3, 1, 0.3, 0.3])[:, None]
    return StageModel(
        AXES,
        sens @ inv @ act,
        (120.0, 180.0, 260.0),
        (0.02, 0.015, 0.03),
        b,
        c,
        (30.0, 25.0, 20.0, 35.0, 30.0, 25.0),
    )


def synthetic_data(
    model: StageModel,
    peaks_hz: tuple[float, ...],
    scale: np.ndarray,
    seed: int,
    n_regions: int,
    n_lines: int = 1000,
    band_hz: tuple[float, float] = (1.0, 20.0),
    n_log: int = 2000,
    log_band_hz: tuple[float, float] = (0.1, 3000.0),
) -> tuple[FRD, Spectra]:
    """FRD on a log grid merged with the spectra lines, and error spectra ``E0 = S0 D`` with
    Lorentzian disturbance peaks (random amplitude/phase per region) on a weak broadband floor."""
    rng = np.random.default_rng(seed)
    lines = np.linspace(band_hz[0], band_hz[1], n_lines)
    freq = np.union1d(np.logspace(np.log10(log_band_hz[0]), np.log10(log_band_hz[1]), n_log), lines)
    n = len(model.axes)
    frd = FRD(freq, model.open_loop(freq), model.axes, model.axes, source="example")
    D = np.zeros((n_lines, n, n_regions), dtype=complex)
    width = 0.12
    for f_p in peaks_hz:
        amp = scale[None, :, None] * rng.uniform(0.3, 1.0, (1, n, n_regions))
        phase = np.exp(2j * np.pi * rng.uniform(size=(1, n, n_regions)))
        D += amp * phase * (1.0 / (1.0 + 1j * (lines - f_p) / width))[:, None, None]
    D += 0.01 * scale[None, :, None] * (rng.normal(size=D.shape) + 1j * rng.normal(size=D.shape))
    E0 = np.linalg.solve(np.eye(n) + frd.at(lines), D)
    regions = tuple(f"r{k + 1}" for k in range(n_regions))
    return frd, Spectra(lines, E0, model.axes, regions, source="example")


def example_data(seed: int = 0, n_regions: int = 12, n_lines: int = 1000) -> tuple[FRD, Spectra]:
    """The README example: 2-DOF, 12 regions, FRD 0.1-3000 Hz, spectra 1000 lines on 1-20 Hz."""
    return synthetic_data(two_dof_model(), PEAKS_HZ, np.array([1e-7, 2e-7]), seed, n_regions, n_lines)


def six_dof_data(seed: int = 0, n_regions: int = 8) -> tuple[FRD, Spectra]:
    """The journal-sized 6-DOF case: 8 regions, 1000 lines on 1-20 Hz, FRD >= 2000 log points."""
    peaks = (3.3, 5.1, 8.9, 12.6, 16.2)
    return synthetic_data(
        six_dof_model(), peaks, np.array([5e-8, 8e-8, 2e-7, 6e-8, 2e-7, 2e-7]), seed, n_regions
    )


def write_example(directory: Path | str, seed: int = 0) -> dict[str, Path]:
    """Write ``frd.npz``, ``spectra.npz`` and ``design.toml`` into ``directory``; return their paths."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    frd, spectra = example_data(seed)
    paths = {"frd": out / "frd.npz", "spectra": out / "spectra.npz", "config": out / "design.toml"}
    frd.save(paths["frd"])
    spectra.save(paths["spectra"])
    write_text_atomic(paths["config"], EXAMPLE_CONFIG)
    return paths
