"""Data package: the stage plant's C source, ``stage.toml`` and the vendored FMI 2.0 headers.

Found at run time with :mod:`importlib.resources` (``stagehil.stage.model.stage_fmu_dir``).
"""
