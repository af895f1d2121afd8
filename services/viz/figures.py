"""PNG figures of a design report (matplotlib, Agg canvas; no global backend state), mirroring the
journal's Figs. 8-13 (Mae et al., IEEE/ASME TMECH 2024). Colours: :mod:`stagehil.viz.style`."""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from stagehil.safefile import write_atomic
from stagehil.viz.analysis import DesignCurves, SpectraCurves
from stagehil.viz.style import mpl

SETTING_LABEL = {"without": "w/o", "initial": "ini", "optimized": "opt"}
WIDTH = {"without": 2.6, "initial": 1.8, "optimized": 1.0}  # drawn in this order: each one stays visible


def _figure(n: int, width: float = 6.0, height: float = 2.4, cols: int = 1) -> tuple[Figure, list]:
    rows = int(np.ceil(n / cols))
    fig = Figure(figsize=(width * cols, height * rows + 0.6), dpi=100)
    FigureCanvasAgg(fig)
    axs = [fig.add_subplot(rows, cols, i + 1) for i in range(n)]
    return fig, axs


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    write_atomic(path, buffer.getvalue())
    return path


def _resonance_lines(ax, freqs: Sequence[float]) -> None:
    for f in freqs:
        ax.axvline(f, color="k", linestyle=":", linewidth=0.8)


def inverse_disturbance_figure(
    path: Path,
    freq_hz: np.ndarray,
    inverse: np.ndarray,
    axes: Sequence[str],
    resonances: Mapping[str, Sequence[float]],
) -> Path:
    """Fig. 8: ``||D^+[:, k]||`` per axis, the chosen resonances dotted and marked."""
    fig, axs = _figure(len(axes))
    for ax, axis in zip(axs, axes, strict=True):
        k = axes.index(axis)
        ax.semilogx(freq_hz, inverse[:, k], color=mpl("measured"), linewidth=1.2)
        fr = np.asarray(resonances.get(axis, ()), dtype=float)
        _resonance_lines(ax, fr)
        if fr.size:
            ax.plot(fr, np.interp(fr, freq_hz, inverse[:, k]), "D", color=mpl("resonance"), markersize=5)
        ax.set_ylabel(f"||D+[:, {axis}]||")
        ax.grid(True, which="both", alpha=0.3)
    axs[-1].set_xlabel("frequency (Hz)")
    fig.suptitle("inverse disturbance spectrum")
    return _save(fig, path)


def sensitivity_figure(
    path: Path, curves: DesignCurves, axes: Sequence[str], resonances: Mapping[str, Sequence[float]]
) -> Path:
    """Fig. 9: SISO ``|S|`` without / initial / optimized and the bounds, per designed axis."""
    fig, axs = _figure(len(axes))
    f = curves.freq_hz
    for ax, axis in zip(axs, axes, strict=True):
        k = curves.axes.index(axis)
        for setting in ("without", "initial", "optimized"):
            ax.semilogx(
                f,
                20 * np.log10(curves.siso_s[setting][:, k]),
                color=mpl(setting),
                linewidth=WIDTH[setting],
                label=SETTING_LABEL[setting],
            )
        bounds = ((curves.s_max, "bound", "1/|w_s|"), (curves.s_min, "bound_vu", "1/|w_u|"))
        for bound, colour, label in bounds:
            if axis in bound:
                s_db = 20 * np.log10(bound[axis])
                ax.semilogx(f, s_db, color=mpl(colour), linestyle="--", linewidth=1.0, label=label)
        _resonance_lines(ax, resonances.get(axis, ()))
        ax.set_ylabel(f"|S| {axis} (dB)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axs[-1].set_xlabel("frequency (Hz)")
    fig.suptitle("SISO sensitivity")
    return _save(fig, path)


def _limits(ax, r: float = 3.0) -> None:
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_aspect("equal")
    ax.axhline(0, color="k", linewidth=0.5)
    ax.axvline(0, color="k", linewidth=0.5)
    ax.grid(True, alpha=0.3)


def nyquist_figure(path: Path, curves: DesignCurves, axes: Sequence[str]) -> Path:
    """Fig. 10: SISO Nyquist curves ``G_kk F_k`` per designed axis, with the circle of the optimized
    sensitivity peak around -1."""
    fig, axs = _figure(len(axes), width=3.6, height=3.6, cols=min(len(axes), 3))
    gkk = np.diagonal(curves.G, axis1=1, axis2=2)
    for ax, axis in zip(axs, axes, strict=True):
        k = curves.axes.index(axis)
        for setting in ("without", "initial", "optimized"):
            L = gkk[:, k] * curves.F[setting][:, k]
            ax.plot(
                L.real, L.imag, color=mpl(setting), linewidth=WIDTH[setting], label=SETTING_LABEL[setting]
            )
        peak = float(np.max(curves.siso_s["optimized"][:, k]))
        t = np.linspace(0, 2 * np.pi, 200)
        ax.plot(
            -1 + np.cos(t) / peak, np.sin(t) / peak, color=mpl("bound"), linewidth=0.8, label="1/max|S| opt"
        )
        ax.plot([-1], [0], "k+", markersize=8)
        _limits(ax)
        ax.set_title(axis)
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle("Nyquist (SISO loops)")
    return _save(fig, path)


def loci_figure(path: Path, curves: DesignCurves, stability: Mapping[str, Mapping]) -> Path:
    """Fig. 11: eigenvalue loci of ``G F`` (w/o, ini, opt) and the MIMO certificate's curve
    ``det(I + T(F - I))`` with its mirror image."""
    fig, axs = _figure(4, width=3.6, height=3.6, cols=2)
    for ax, setting in zip(axs[:3], ("without", "initial", "optimized"), strict=True):
        lam = curves.loci[setting]
        for k in range(lam.shape[1]):
            ax.plot(lam[:, k].real, lam[:, k].imag, color=mpl(setting), linewidth=1.0)
        ax.plot([-1], [0], "k+", markersize=8)
        _limits(ax)
        ax.set_title(f"eigenvalue loci ({SETTING_LABEL[setting]})")
    ax = axs[3]
    for setting, d in curves.det.items():
        closed = np.concatenate([d, np.conj(d[::-1])])
        cert = stability.get(setting, {})
        ax.plot(
            closed.real,
            closed.imag,
            color=mpl(setting),
            linewidth=1.0,
            label=f"{SETTING_LABEL[setting]}: winding {cert.get('winding_number')}",
        )
    ax.plot([0], [0], "k+", markersize=8)
    _limits(ax, 2.5)
    ax.set_title("det(I + T(F - I))")
    ax.legend(fontsize=7, loc="upper right")
    return _save(fig, path)


def time_figure(
    path: Path,
    t: np.ndarray,
    before: np.ndarray,
    after: np.ndarray | None,
    outputs: Sequence[str],
    region: str,
) -> Path:
    """Fig. 12: the in-band error of one region rebuilt from its line spectra, before / after;
    ``before``/``after`` (n_t, n_y) in m or rad (drawn in nm / nrad)."""
    fig, axs = _figure(len(outputs))
    for k, (ax, axis) in enumerate(zip(axs, outputs, strict=True)):
        ax.plot(t, 1e9 * before[:, k], color=mpl("before"), linewidth=1.0, label="before")
        if after is not None:
            ax.plot(t, 1e9 * after[:, k], color=mpl("after"), linewidth=1.0, label="after")
        ax.set_ylabel(f"e_{axis} (n)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axs[-1].set_xlabel("time (s)")
    fig.suptitle(f"in-band error of region {region}, one scan window rebuilt from its spectra")
    return _save(fig, path)


def cas_figure(
    path: Path,
    before: SpectraCurves,
    after: SpectraCurves | None,
    predicted: Mapping[str, SpectraCurves],
    resonances: Mapping[str, Sequence[float]],
) -> Path:
    """Fig. 13: cumulative amplitude spectrum over all regions per axis (nm / nrad): measured
    before (grey) and after (red), predicted initial / optimized dashed."""
    fig, axs = _figure(len(before.outputs))
    for k, (ax, axis) in enumerate(zip(axs, before.outputs, strict=True)):
        ax.semilogx(
            before.freq_hz,
            1e9 * before.cas_all[:, k],
            color=mpl("before"),
            linewidth=1.4,
            label="measured w/o",
        )
        for setting, curves in predicted.items():
            ax.semilogx(
                curves.freq_hz,
                1e9 * curves.cas_all[:, k],
                color=mpl(setting),
                linestyle="--",
                linewidth=1.2,
                label=f"predicted {SETTING_LABEL[setting]}",
            )
        if after is not None:
            ax.semilogx(
                after.freq_hz,
                1e9 * after.cas_all[:, k],
                color=mpl("after"),
                linewidth=1.4,
                label="measured after",
            )
        _resonance_lines(ax, resonances.get(axis, ()))
        ax.set_ylabel(f"CAS {axis} (n)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axs[-1].set_xlabel("frequency (Hz)")
    fig.suptitle("cumulative amplitude spectrum, high to low frequency")
    return _save(fig, path)
