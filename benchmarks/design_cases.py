"""Design cases shared by the benchmarks: the 6-DOF shape of issue 10 and a stage-like case.

- ``six_dof_case(seed, model_seed)``: the synthetic 6-DOF stage (``stagehil.examples``), FRD of 4,000
  points on 0.1-3,000 Hz (3,000 log points merged with the 1,000 spectra lines: the union of two
  measurement grids), spectra of 8 regions on 1-20 Hz.
- ``stage_case(seed)``: the simulated stage's exact sampled open loop (``stagehil.stage.model``) on
  its 333-line measurement grid (0.5 Hz bins to 20 Hz, 300 log lines to 2 kHz), with synthetic error
  spectra ``E0 = S0 D`` (Lorentzian disturbance peaks, as ``stagehil.examples``) on 1-20 Hz.
"""

from __future__ import annotations

import numpy as np
from stagehil.axes import AXES
from stagehil.examples import six_dof_model, synthetic_data
from stagehil.frd import FRD
from stagehil.spectra import Spectra

SIX_DOF_PEAKS_HZ = (3.3, 5.1, 8.9, 12.6, 16.2)
SIX_DOF_SCALE = np.array([5e-8, 8e-8, 2e-7, 6e-8, 2e-7, 2e-7])


def six_dof_case(seed: int = 0, model_seed: int = 1):
    """(model, FRD, Spectra) of the 6-DOF shape: 4,000 FRD points, 1,000 lines, n_e = 8."""
    model = six_dof_model(model_seed)
    frd, spectra = synthetic_data(model, SIX_DOF_PEAKS_HZ, SIX_DOF_SCALE, seed, 8, n_log=3000)
    return model, frd, spectra


def stage_case(seed: int = 0) -> tuple[FRD, Spectra]:
    """FRD and spectra of the simulated stage (exact sampled loop on the measurement grid)."""
    from stagehil.measure.excitation import line_grid
    from stagehil.stage.controller import design_controller
    from stagehil.stage.model import sampled_open_loop
    from stagehil.stage.params import load_stage_params

    params = load_stage_params()
    controller = design_controller(params, 5000.0)
    freq = 0.5 * line_grid(5000.0, 10000, (0.5, 2000.0)).astype(float)
    G = sampled_open_loop(params, freq, 5000.0, controller)
    frd = FRD(freq, G, AXES, AXES, source="stage-model")
    rng = np.random.default_rng(seed)
    lines = np.linspace(1.0, 20.0, 1000)
    n, n_e = 6, 8
    D = np.zeros((lines.size, n, n_e), complex)
    for f_p in (3.1, 6.4, 9.7, 14.2):
        amp = SIX_DOF_SCALE[None, :, None] * rng.uniform(0.3, 1.0, (1, n, n_e))
        D += (
            amp
            * np.exp(2j * np.pi * rng.uniform(size=(1, n, n_e)))
            / (1 + 1j * (lines - f_p) / 0.12)[:, None, None]
        )
    D += 0.01 * SIX_DOF_SCALE[None, :, None] * (rng.normal(size=D.shape) + 1j * rng.normal(size=D.shape))
    E0 = np.linalg.solve(np.eye(n) + frd.at(lines), D)
    return frd, Spectra(lines, E0, AXES, tuple(f"r{k + 1}" for k in range(n_e)), source="stage-model")
