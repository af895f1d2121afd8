"""Shared test setup: nothing is written to the home directory; example data built once.

The XDG directories and ``STAGEHIL_CACHE`` (inherited by the service subprocesses the tests start)
point into a temporary home, removed at the end of the session.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

_HOME = Path(tempfile.mkdtemp(prefix="stagehil-test-home-"))
for _var in ("XDG_CACHE_HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_STATE_HOME"):
    os.environ[_var] = str(_HOME / _var.lower())
# a user's STAGEHIL_CACHE (possibly under $HOME) would win over XDG_CACHE_HOME: replace it
os.environ["STAGEHIL_CACHE"] = str(_HOME / "stagehil-cache")


@pytest.fixture(scope="session", autouse=True)
def _temporary_home():
    """The temporary home of the session; removed when the session ends."""
    yield _HOME
    shutil.rmtree(_HOME, ignore_errors=True)


@pytest.fixture(scope="session")
def example():
    """The README's 2-DOF example (FRD, spectra)."""
    from stagehil.examples import example_data

    return example_data()
