"""Measurement library (pure): multisine excitation design, FRD estimation, scan error spectra.

- :mod:`stagehil.measure.excitation`: periodic multisines on exact DFT lines, orthogonal MIMO
  experiment sets, the stage's default FRD experiment design, JSON (``stagehil.multisine/1``).
- :mod:`stagehil.measure.frd`: closed-loop two-signal FRD estimate ``G = Y U^-1`` per line,
  averaged over periods, with a per-line standard error from the period-to-period spread.
- :mod:`stagehil.measure.spectra`: DTFT line-amplitude spectra of scan windows (README scaling).
"""
