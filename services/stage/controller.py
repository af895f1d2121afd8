"""The stage's pre-designed decentralized feedback: per axis PID + lead + low-pass + notches.

Per axis ``k`` (continuous prototype, ``w_c = 2 pi bandwidth_hz[k]``, ``s`` in rad/s)::

    C_k(s) = K_k * (s + w_i)/s                                     PI, w_i = integrator_ratio * w_c
               * (1 + s/w_z)/(1 + s/w_p)                           lead, w_z = w_c/sqrt(a), w_p = w_c sqrt(a),
                                                                   a = (1 + sin phi)/(1 - sin phi)
               * w_l^2/(s^2 + 2 zeta_l w_l s + w_l^2)              low-pass, w_l = lowpass_ratio * w_c
               * prod_r (s^2 + 2 d zeta_n w_r s + w_r^2)/(s^2 + 2 zeta_n w_r s + w_r^2)    notches

The lead's maximum phase ``phi`` sits at ``w_c``. Notches sit at the flexible modes of ``stage.toml`` that
matter for the axis: mode ``r`` is notched on axis ``k`` when its resonant peak in the loop,
``|C_k(j w_r)| |g_kkr| / (2 zeta_r w_r^2)`` (``g_kkr`` the ``(k, k)`` entry of ``sensor @ output input^T @
allocation``, ``C_k`` without notches), exceeds ``notch_threshold``. ``K_k`` gives ``|P_k C_k| = 1`` at
``w_c`` for the rigid-body plant ``1/(M_kk s^2)`` (``M`` the mass matrix), sampled exactly (ZOH).

Discretization at the loop rate ``fs``: every factor by the Tustin transform pre-warped at its own
characteristic frequency (PI and lead at ``w_c``, low-pass at ``w_l``, each notch at ``w_r``, so the
notch centres are exact). The discrete controller is a cascade of second-order sections per axis,
``(n_k, 6)`` rows ``[b0, b1, b2, 1, a1, a2]`` (scipy ``sos`` convention); its state space is the
series connection of the sections in direct form II transposed.

Mass feedforward: ``F_ff = M a_ref`` (:func:`feedforward_wrench`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.signal
from stagehil.axes import AXES
from stagehil.stage.model import N_AXES, StageParams, mass_matrix, sampled_open_loop

DEFAULT_BANDWIDTH_HZ = (30.0, 25.0, 20.0, 35.0, 30.0, 30.0)


@dataclass(frozen=True)
class ControllerTuning:
    """Tuning knobs of the baseline controller (physical data come from ``stage.toml``).

    ``bandwidth_hz``: crossover per axis (6,) in axis order; ``lead_phase_deg``: maximum lead phase at
    crossover; ``integrator_ratio``: integrator zero / crossover; ``lowpass_ratio``, ``lowpass_damping``:
    second-order low-pass corner / crossover and its damping; ``notch_damping``: pole damping of each notch
    (its width), ``notch_depth``: gain at the notch centre (zero damping / pole damping);
    ``notch_threshold``: notch a mode whose resonant loop-gain peak exceeds this; ``notches_hz``: optional
    explicit notch frequencies per axis name (replaces the automatic choice for that axis).
    """

    bandwidth_hz: tuple[float, ...] = DEFAULT_BANDWIDTH_HZ
    lead_phase_deg: float = 60.0
    integrator_ratio: float = 0.15
    lowpass_ratio: float = 8.0
    lowpass_damping: float = 0.5
    notch_damping: float = 0.1
    notch_depth: float = 0.1
    notch_threshold: float = 0.04
    notches_hz: Mapping[str, tuple[float, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        bw = tuple(float(b) for b in self.bandwidth_hz)
        if len(bw) != N_AXES or not all(math.isfinite(b) and b > 0 for b in bw):
            raise ValueError(f"ControllerTuning.bandwidth_hz must be {N_AXES} positive numbers, got {bw}")
        object.__setattr__(self, "bandwidth_hz", bw)
        if not 0.0 < self.lead_phase_deg < 90.0:
            raise ValueError(f"ControllerTuning.lead_phase_deg must be in (0, 90), got {self.lead_phase_deg}")
        for name in ("integrator_ratio", "lowpass_ratio", "lowpass_damping", "notch_damping"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ControllerTuning.{name} must be > 0, got {v}")
        if not 0.0 < self.notch_depth <= 1.0:
            raise ValueError(f"ControllerTuning.notch_depth must be in (0, 1], got {self.notch_depth}")
        if not self.notch_threshold >= 0.0:
            raise ValueError(f"ControllerTuning.notch_threshold must be >= 0, got {self.notch_threshold}")
        notches = {}
        for axis, freqs in dict(self.notches_hz).items():
            if axis not in AXES:
                raise ValueError(f"ControllerTuning.notches_hz: unknown axis {axis!r}; expected {AXES}")
            fr = tuple(float(f) for f in freqs)
            if not all(math.isfinite(f) and f > 0 for f in fr):
                raise ValueError(f"ControllerTuning.notches_hz[{axis!r}] must be frequencies > 0, got {fr}")
            notches[axis] = fr
        object.__setattr__(self, "notches_hz", notches)


def _sos_response(sos: np.ndarray, zinv: np.ndarray) -> np.ndarray:
    """Product of the sections' responses at ``zinv = exp(-j w T)`` (n_f,) -> (n_f,) complex."""
    out = np.ones(zinv.shape, dtype=np.complex128)
    for b0, b1, b2, _, a1, a2 in sos:
        out *= (b0 + zinv * (b1 + zinv * b2)) / (1.0 + zinv * (a1 + zinv * a2))
    return out


def _sections_state_space(sos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """SISO state space (A (n, n), B (n, 1), C (1, n), D (1, 1)) of a cascade of DF2T sections.

    Each section ``y = b0 x + z1; z1' = b1 x - a1 y + z2; z2' = b2 x - a2 y`` (1 state if b2 = a2 = 0).
    """
    A = np.zeros((0, 0))
    B = np.zeros((0, 1))
    C = np.zeros((1, 0))
    D = np.ones((1, 1))
    for b0, b1, b2, _, a1, a2 in sos:
        if b2 == 0.0 and a2 == 0.0:
            As = np.array([[-a1]])
            Bs = np.array([[b1 - a1 * b0]])
            Cs = np.array([[1.0]])
        else:
            As = np.array([[-a1, 1.0], [-a2, 0.0]])
            Bs = np.array([[b1 - a1 * b0], [b2 - a2 * b0]])
            Cs = np.array([[1.0, 0.0]])
        Ds = np.array([[b0]])
        # series: previous (A, B, C, D) feeds this section
        n0, n1 = A.shape[0], As.shape[0]
        An = np.zeros((n0 + n1, n0 + n1))
        An[:n0, :n0] = A
        An[n0:, :n0] = Bs @ C
        An[n0:, n0:] = As
        Bn = np.vstack([B, Bs @ D])
        Cn = np.hstack([Ds @ C, Cs])
        A, B, C, D = An, Bn, Cn, Ds @ D
    return A, B, C, D


@dataclass(frozen=True, eq=False)
class Controller:
    """Discrete decentralized controller at ``rate_hz`` (Hz): per axis a cascade of biquads.

    ``sections[k]`` is ``(n_k, 6)`` ``[b0, b1, b2, 1, a1, a2]`` for axis ``AXES[k]`` (gain included);
    ``crossover_hz`` (6,) the design crossovers, ``notches_hz`` the notch centres per axis (Hz).
    """

    rate_hz: float
    sections: tuple[np.ndarray, ...]
    crossover_hz: tuple[float, ...]
    notches_hz: tuple[tuple[float, ...], ...]
    tuning: ControllerTuning

    @property
    def axes(self) -> tuple[str, ...]:
        """Axis names, in order (always ``stagehil.axes.AXES``)."""
        return AXES

    def response(self, freq_hz: Sequence[float] | np.ndarray) -> np.ndarray:
        """Discrete response ``C_k(exp(j 2 pi f / rate_hz))``: ``(n_f, 6)`` complex128 (diagonal)."""
        f = np.asarray(freq_hz, dtype=float).reshape(-1)
        zinv = np.exp(-2j * math.pi * f / self.rate_hz)
        return np.column_stack([_sos_response(s, zinv) for s in self.sections])

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Block-diagonal discrete state space ``(A (n, n), B (n, 6), C (6, n), D (6, 6))``, u_G -> u_c."""
        blocks = [_sections_state_space(s) for s in self.sections]
        A = scipy.linalg.block_diag(*[b[0] for b in blocks])
        B = scipy.linalg.block_diag(*[b[1] for b in blocks])
        C = scipy.linalg.block_diag(*[b[2] for b in blocks])
        D = np.diag([float(b[3][0, 0]) for b in blocks])
        return A, B, C, D

    def hold_state(self, u0: np.ndarray) -> np.ndarray:
        """Controller state (n,) of ``state_space()`` that outputs the constant ``u0`` (6,) at zero input.

        The state lies on each axis's integrator mode (eigenvalue 1); used to start the loop settled
        against a known static disturbance.
        """
        u0 = np.asarray(u0, dtype=float).reshape(N_AXES)
        parts = []
        for k, sos in enumerate(self.sections):
            A, _, C, _ = _sections_state_space(sos)
            ns = scipy.linalg.null_space(A - np.eye(A.shape[0]), rcond=1e-9)
            if ns.shape[1] != 1:
                raise ValueError(f"axis {AXES[k]!r}: {ns.shape[1]} controller integrator modes, expected 1")
            v = ns[:, 0]
            parts.append(v * (u0[k] / float(C[0] @ v)))
        return np.concatenate(parts)


def _first_order(num: Sequence[float], den: Sequence[float], w0: float, fs: float) -> np.ndarray:
    """Tustin pre-warped first-order section ``(n1 s + n0)/(d1 s + d0)`` as an SOS row."""
    c = w0 / math.tan(w0 / (2.0 * fs))  # s = c (1 - z^-1)/(1 + z^-1)
    n1, n0 = num
    d1, d0 = den
    b0, b1 = n1 * c + n0, -n1 * c + n0
    a0, a1 = d1 * c + d0, -d1 * c + d0
    return np.array([b0 / a0, b1 / a0, 0.0, 1.0, a1 / a0, 0.0])


def _second_order(num: Sequence[float], den: Sequence[float], w0: float, fs: float) -> np.ndarray:
    """Tustin pre-warped second-order section ``(n2 s^2 + n1 s + n0)/(d2 s^2 + d1 s + d0)``."""
    if not 0.0 < w0 < math.pi * fs:
        raise ValueError(f"pre-warp frequency {w0 / (2 * math.pi):.6g} Hz must be below Nyquist {fs / 2} Hz")
    c = w0 / math.tan(w0 / (2.0 * fs))
    c2 = c * c
    n2, n1, n0 = num
    d2, d1, d0 = den
    b = (n2 * c2 + n1 * c + n0, 2.0 * (n0 - n2 * c2), n2 * c2 - n1 * c + n0)
    a = (d2 * c2 + d1 * c + d0, 2.0 * (d0 - d2 * c2), d2 * c2 - d1 * c + d0)
    return np.array([b[0] / a[0], b[1] / a[0], b[2] / a[0], 1.0, a[1] / a[0], a[2] / a[0]])


def modal_loop_peak(params: StageParams, axis: int, mode: int, c_gain: float) -> float:
    """Resonant peak ``c_gain |g_kkr| / (2 zeta_r w_r^2)`` of mode ``mode`` in the loop of axis ``axis``,
    for a controller gain ``c_gain = |C_k(j w_r)|``; ``g = sensor @ output input^T @ allocation``."""
    m = params.modes[mode]
    g = float((params.sensor @ np.outer(m.output, m.input) @ params.allocation)[axis, axis])
    w = 2.0 * math.pi * m.freq_hz
    return c_gain * abs(g) / (2.0 * m.damping * w * w)


def _crossover_gain(sos: np.ndarray, wc: float, h: float, mass: float) -> float:
    """Gain K with ``|K C(z) P(z)| = 1`` at ``wc`` (rad/s) for the ZOH-sampled rigid body ``1/(mass s^2)``,
    ``P(z) = h^2 (z + 1) / (2 mass (z - 1)^2)``."""
    zinv = np.exp(-1j * wc * h)
    rigid = abs(h * h * (1 + zinv) * zinv / (2.0 * (1 - zinv) ** 2)) / mass
    return 1.0 / (abs(_sos_response(sos, np.array([zinv]))[0]) * rigid)


def design_controller(
    params: StageParams, rate_hz: float = 5000.0, tuning: ControllerTuning | None = None
) -> Controller:
    """The baseline decentralized controller for ``params``, discretized at ``rate_hz`` (Hz)."""
    tuning = tuning or ControllerTuning()
    fs = float(rate_hz)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
    h = 1.0 / fs
    mdiag = np.diag(mass_matrix(params))
    sphi = math.sin(math.radians(tuning.lead_phase_deg))
    alpha = (1.0 + sphi) / (1.0 - sphi)
    sections, notches_all = [], []
    for k, axis in enumerate(AXES):
        wc = 2.0 * math.pi * tuning.bandwidth_hz[k]
        wi = tuning.integrator_ratio * wc
        wz, wp = wc / math.sqrt(alpha), wc * math.sqrt(alpha)
        wl = tuning.lowpass_ratio * wc
        if wl >= math.pi * fs or wp >= math.pi * fs:
            raise ValueError(
                f"axis {axis!r}: bandwidth {tuning.bandwidth_hz[k]} Hz is too high for rate_hz = {fs} "
                "(lead pole or low-pass at or above Nyquist)"
            )
        base = [
            _first_order((1.0, wi), (1.0, 0.0), wc, fs),
            _first_order((1.0 / wz, 1.0), (1.0 / wp, 1.0), wc, fs),
            _second_order((0.0, 0.0, wl * wl), (1.0, 2.0 * tuning.lowpass_damping * wl, wl * wl), wl, fs),
        ]
        if axis in tuning.notches_hz:
            notch_f = list(tuning.notches_hz[axis])
        else:
            # automatic: modes whose resonant loop peak (with the un-notched, unit-crossover gain) is large
            gain = _crossover_gain(np.array(base), wc, h, mdiag[k])
            notch_f = []
            for r, m in enumerate(params.modes):
                if m.freq_hz >= 0.5 * fs:
                    continue
                zr = np.array([np.exp(-2j * math.pi * m.freq_hz * h)])
                c_gain = gain * abs(_sos_response(np.array(base), zr)[0])
                if modal_loop_peak(params, k, r, c_gain) > tuning.notch_threshold:
                    notch_f.append(m.freq_hz)
        for f in notch_f:
            wr = 2.0 * math.pi * f
            zp = tuning.notch_damping
            zz = zp * tuning.notch_depth
            base.append(_second_order((1.0, 2.0 * zz * wr, wr * wr), (1.0, 2.0 * zp * wr, wr * wr), wr, fs))
        sos = np.array(base)
        sos[0, :3] *= _crossover_gain(sos, wc, h, mdiag[k])
        sos.setflags(write=False)
        sections.append(sos)
        notches_all.append(tuple(notch_f))
    return Controller(fs, tuple(sections), tuning.bandwidth_hz, tuple(notches_all), tuning)


def feedforward_wrench(params: StageParams, acceleration: np.ndarray) -> np.ndarray:
    """Mass feedforward ``M a`` (..., 6) in N / N·m for reference accelerations (..., 6) (m/s², rad/s²)."""
    a = np.asarray(acceleration, dtype=float)
    return a @ mass_matrix(params).T


@dataclass(frozen=True)
class LoopMargins:
    """SISO figures of axis ``axis``: crossover (Hz), phase margin (deg), peak |S| and where (Hz)."""

    axis: str
    crossover_hz: float
    phase_margin_deg: float
    sensitivity_peak: float
    sensitivity_peak_hz: float


def siso_margins(
    params: StageParams, controller: Controller, freq_hz: np.ndarray | None = None
) -> dict[str, LoopMargins]:
    """Per-axis margins of the diagonal loops ``L_kk`` of the exact sampled open loop (see
    :func:`stagehil.stage.model.sampled_open_loop`). ``freq_hz``: evaluation grid (default 1 Hz ..
    0.45 rate_hz, 20000 log-spaced points). The phase margin is the smallest over all unity crossings."""
    if freq_hz is None:
        freq_hz = np.geomspace(1.0, 0.45 * controller.rate_hz, 20000)
    f = np.asarray(freq_hz, dtype=float)
    G = sampled_open_loop(params, f, controller.rate_hz, controller)
    out = {}
    for k, axis in enumerate(AXES):
        L = G[:, k, k]
        mag = np.abs(L)
        s = 1.0 / np.abs(1.0 + L)
        i_pk = int(np.argmax(s))
        cross = np.nonzero((mag[:-1] >= 1.0) & (mag[1:] < 1.0) | (mag[:-1] < 1.0) & (mag[1:] >= 1.0))[0]
        pms, fcs = [], []
        for i in cross:
            t = math.log(mag[i]) / (math.log(mag[i]) - math.log(mag[i + 1]))
            lc = L[i] + t * (L[i + 1] - L[i])
            pms.append(math.degrees(float(np.angle(-lc))))  # 180 deg + angle(L), wrapped to (-180, 180]
            fcs.append(f[i] * (f[i + 1] / f[i]) ** t)
        j = int(np.argmin(pms)) if pms else -1
        out[axis] = LoopMargins(
            axis=axis,
            crossover_hz=float(fcs[0]) if fcs else float("nan"),
            phase_margin_deg=float(pms[j]) if pms else float("nan"),
            sensitivity_peak=float(s[i_pk]),
            sensitivity_peak_hz=float(f[i_pk]),
        )
    return out
