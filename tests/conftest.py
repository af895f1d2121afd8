"""Shared test setup: nothing is written to the home directory; example data built once."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_HOME = Path(tempfile.mkdtemp(prefix="stagehil-test-home-"))
for _var in ("XDG_CACHE_HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_STATE_HOME"):
    os.environ[_var] = str(_HOME / _var.lower())


@pytest.fixture(scope="session")
def example():
    """The README's 2-DOF example (FRD, spectra)."""
    from services.examples import example_data

    return example_data()
