"""Checks of loaded design inputs that the containers cannot make alone: data whose numbers make the
design meaningless or overflow, refused with the file, the key and the first offending index.

Bounds (documented in the README):

- ``I + G`` must be invertible on every line of every FRD: condition number below
  ``MAX_CONDITION`` and smallest singular value at least ``MIN_RETURN_DIFFERENCE`` (the baseline
  loop's ``S0 = (I + G)^-1`` and the certificate's ``T = (I + G)^-1 G`` are evaluated on the
  whole band);
- ``G`` is the dimensionless loop gain (``e -> y``): every ``|G_ij| <= MAX_LOOP_GAIN`` (beyond,
  products and squares in the LP overflow), and on the objective band every designed axis'
  ``|G_kk| >= MIN_DESIGN_LOOP_GAIN`` (a filter acting through a smaller gain needs ``rho ~ 1/|G|``);
- at most ``MAX_RESONANCES_PER_AXIS`` resonances per axis, ``MAX_FRD_VALUES`` FRD values (all FRDs)
  and ``MAX_SPECTRA_CELLS`` spectra lines x regions (beyond, minutes and gigabytes);
- spectra: every output's peak ``|E|`` (over lines and regions) in ``[MIN_SPECTRUM, MAX_SPECTRUM]``
  (the design squares and inverts them), no output and no region that is zero everywhere.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from stagehil.datafile import DataError
from stagehil.design.config import DesignConfig
from stagehil.frd import FRD
from stagehil.spectra import Spectra

MAX_CONDITION = 1e12
MIN_RETURN_DIFFERENCE = 1e-6  # smallest singular value of I + G: |S0| <= 1e6
MAX_LOOP_GAIN = 1e12
MIN_DESIGN_LOOP_GAIN = 1e-6
MIN_SPECTRUM = 1e-60
MAX_SPECTRUM = 1e60
MAX_RESONANCES_PER_AXIS = 50  # the journal uses 5; each adds 2 LP variables and a grid block per FRD
MAX_FRD_VALUES = 2_000_000  # sum over the FRDs of n_f * n_y * n_u (6-DOF: 55k lines; 27k lines ~0.4 GB)
MAX_SPECTRA_CELLS = 200_000  # n_f * n_e of the spectra: the row-l1 LP has a row per cell (~0.5 GB at 6-DOF)


def possibly_singular(A: np.ndarray, max_condition: float, min_sigma: float = 0.0) -> np.ndarray:
    """Indices of the matrices of ``A`` (m, n, n) whose 2-norm condition number may reach
    ``max_condition`` or whose smallest singular value may fall below ``min_sigma``; every other one is
    proven within both by the cheap bounds ``cond <= ||A||_F ||A^-1||_F < max_condition / 2`` and
    ``sigma_min >= 1 / ||A^-1||_F > 2 min_sigma``, so an SVD (the exact values) is needed only here."""
    try:
        with np.errstate(all="ignore"):
            inv_norm = np.linalg.norm(np.linalg.inv(A), axis=(1, 2))
            ok = np.linalg.norm(A, axis=(1, 2)) * inv_norm < 0.5 * max_condition
            if min_sigma > 0:
                ok &= inv_norm < 0.5 / min_sigma
        return np.flatnonzero(~ok)
    except np.linalg.LinAlgError:  # exactly singular somewhere
        return np.arange(A.shape[0])


def check_sizes(frds: Sequence[FRD], spectra: Spectra) -> None:
    """Refuse data so large that the design would take minutes and gigabytes: more than
    ``MAX_FRD_VALUES`` FRD values in total, or more than ``MAX_SPECTRA_CELLS`` lines x regions."""
    total = sum(f.response.size for f in frds)
    if total > MAX_FRD_VALUES:
        sizes = ", ".join(f"{f.source}: {f.n_f} lines x {len(f.outputs)}x{len(f.inputs)}" for f in frds[:3])
        raise DataError(
            f"the FRD(s) hold {total} values ({sizes}), more than {MAX_FRD_VALUES}: resample to fewer "
            f"lines (the certificate densifies the grid where filters need it)"
        )
    cells = spectra.n_f * len(spectra.regions)
    if cells > MAX_SPECTRA_CELLS:
        raise DataError(
            f"{spectra.source}: 'spectra' has {spectra.n_f} lines x {len(spectra.regions)} regions = "
            f"{cells},"
            f" more than {MAX_SPECTRA_CELLS} (the design has a row per line and region)"
        )


def check_config_size(config: DesignConfig) -> None:
    """Refuse more than ``MAX_RESONANCES_PER_AXIS`` resonances on an axis (explicit or ``auto``):
    the LP and the certification grid grow with them, a huge bank would run for hours."""
    for name, axis in config.axes.items():
        n = axis.n_resonances if axis.auto else len(axis.resonances_hz)
        if n > MAX_RESONANCES_PER_AXIS:
            key = "n_resonances" if axis.auto else "resonances_hz"
            raise DataError(f"axes.{name}.{key}: {n} resonances, at most {MAX_RESONANCES_PER_AXIS} per axis")


def check_frd(frd: FRD) -> None:
    """Refuse an FRD with ``|G_ij| > MAX_LOOP_GAIN`` anywhere or ``I + G`` (nearly) singular on any line."""
    mag = np.abs(frd.response)
    big = np.argwhere(mag > MAX_LOOP_GAIN)
    if big.size:
        k, i, j = (int(v) for v in big[0])
        raise DataError(
            f"{frd.source}: 'response' index ({k}, {i}, {j}) ({frd.freq_hz[k]} Hz, {frd.outputs[i]}/"
            f"{frd.inputs[j]}): |G| = {mag[k, i, j]:.3g} > {MAX_LOOP_GAIN:g}; G is the dimensionless "
            f"loop gain e -> y and the design would overflow"
        )
    A = np.eye(len(frd.outputs)) + frd.response
    suspect = possibly_singular(A, MAX_CONDITION, MIN_RETURN_DIFFERENCE)
    if suspect.size == 0:
        return
    with np.errstate(all="ignore"):
        sv = np.linalg.svd(A[suspect], compute_uv=False)  # (n_suspect, n)
        cond = sv[:, 0] / sv[:, -1]
    bad = np.flatnonzero(~((cond < MAX_CONDITION) & (sv[:, -1] >= MIN_RETURN_DIFFERENCE)))
    if bad.size:
        i, k = int(bad[0]), int(suspect[bad[0]])
        raise DataError(
            f"{frd.source}: 'response' line {k} ({frd.freq_hz[k]} Hz): I + G is singular (condition "
            f"number {cond[i]:.3g}, limit {MAX_CONDITION:g}; smallest singular value {sv[i, -1]:.3g}, "
            f"limit {MIN_RETURN_DIFFERENCE:g}); the baseline loop must be stable with S0 = (I + G)^-1 "
            f"finite on every line"
        )


def check_design_loop_gain(frd: FRD, config: DesignConfig) -> None:
    """Refuse a designed axis whose ``|G_kk|`` on the objective band is below ``MIN_DESIGN_LOOP_GAIN``."""
    lo, hi = config.band_hz
    lines = np.flatnonzero((frd.freq_hz >= lo) & (frd.freq_hz <= hi))
    for name in config.axes:
        if name not in frd.outputs:
            continue  # the engine names a config axis missing from the FRD
        k = frd.outputs.index(name)
        g = np.abs(frd.response[lines, k, k])
        small = np.flatnonzero(g < MIN_DESIGN_LOOP_GAIN)
        if small.size:
            line = int(lines[small[0]])
            raise DataError(
                f"{frd.source}: 'response' index ({line}, {k}, {k}) ({frd.freq_hz[line]} Hz, axis "
                f"{name}): |G_kk| = {g[small[0]]:.3g} < {MIN_DESIGN_LOOP_GAIN:g} on the design band "
                f"{config.band_hz} Hz; a resonant filter cannot act through so small a loop gain "
                f"(is the file the open loop e -> y?)"
            )


def check_spectra(spectra: Spectra) -> None:
    """Refuse spectra with an output or a region that is zero everywhere, or an output whose peak
    magnitude is outside ``[MIN_SPECTRUM, MAX_SPECTRUM]``."""
    mag = np.abs(spectra.spectra)  # (n_f, n_y, n_e)
    for e in np.flatnonzero(~mag.any(axis=(0, 1))):
        raise DataError(
            f"{spectra.source}: 'spectra' is zero for region {spectra.regions[e]!r} (index {e}) on "
            f"every output and line: no error measured in that region"
        )
    peak = mag.max(axis=(0, 2))  # (n_y,)
    for i, p in enumerate(peak):
        name = spectra.outputs[i]
        if p == 0:
            raise DataError(
                f"{spectra.source}: 'spectra' is zero for output {name!r} (index {i}) in every region "
                f"and line: no error measured on that axis"
            )
        if not MIN_SPECTRUM <= p <= MAX_SPECTRUM:
            k, e = np.unravel_index(int(np.argmax(mag[:, i, :])), mag[:, i, :].shape)
            raise DataError(
                f"{spectra.source}: 'spectra' for output {name!r} (index {i}) peaks at {p:.3g} (index "
                f"({k}, {i}, {e})), outside [{MIN_SPECTRUM:g}, {MAX_SPECTRUM:g}]: the design squares and "
                f"inverts these values, which would {'underflow' if p < MIN_SPECTRUM else 'overflow'}"
            )


def check_inputs(frds: Sequence[FRD], spectra: Spectra, config: DesignConfig) -> None:
    """All of the above, for every FRD (the loop-gain floor for the nominal one, which the objective uses)."""
    check_config_size(config)
    check_sizes(frds, spectra)
    for frd in frds:
        check_frd(frd)
    if frds:
        check_design_loop_gain(frds[0], config)
    check_spectra(spectra)
