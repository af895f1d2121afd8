"""``stagehil stage run`` / ``stagehil measure ...`` refuse bad input with a one-line message and
exit 2, before anything long starts (no FMU build, no measurement); no tracebacks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from stagehil.cli import main

BAD_ENDPOINT = "127.0.0.1:7447"  # without tcp/


def _run(capsys, *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ("stage", "run", "--id", "s1", "--listen", BAD_ENDPOINT),
        ("measure", "frd", "--stage", "s1", "--connect", BAD_ENDPOINT, "--out", "{tmp}/frd.npz"),
        ("measure", "spectra", "--stage", "s1", "--listen", BAD_ENDPOINT, "--out", "{tmp}/s.npz"),
        ("measure", "serve", "--stage", "s1", "--data", "{tmp}/data", "--listen", BAD_ENDPOINT),
    ],
)
def test_bad_endpoint_is_a_message_and_exit_2(capsys, tmp_path, argv):
    argv = [a.format(tmp=tmp_path) for a in argv]
    code, err = _run(capsys, *argv)
    prefix = f"stagehil {argv[0]} {argv[1]}: error: "
    assert code == 2 and err.startswith(prefix), err
    assert "bad zenoh endpoint" in err and BAD_ENDPOINT in err and "<protocol>/<address>" in err
    assert ".rs:" not in err  # no Rust source locations
    assert not (tmp_path / "frd.npz").exists()


def test_bad_endpoint_through_the_console_script_has_no_traceback():
    res = subprocess.run(
        [sys.executable, "-m", "stagehil.cli", "stage", "run", "--id", "s1", "--listen", BAD_ENDPOINT],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.startswith("stagehil stage run: error: bad zenoh endpoint")


def test_unusable_listen_port_is_a_message_and_exit_2(capsys, tmp_path):
    code, err = _run(
        capsys,
        "measure",
        "frd",
        "--stage",
        "s1",
        "--listen",
        "tcp/127.0.0.1:99999",
        "--out",
        f"{tmp_path}/f.npz",
    )
    assert code == 2 and err.startswith("stagehil measure frd: error: zenoh: invalid port"), err


@pytest.mark.parametrize("stage_id", ["a/b", "s*", " s1", "", "x?y"])
@pytest.mark.parametrize("command", ["stage run", "measure frd", "measure spectra", "measure serve"])
def test_invalid_stage_id_is_a_message_and_exit_2(capsys, tmp_path, command, stage_id):
    argv = command.split()
    if argv[0] == "stage":
        argv += ["--id", stage_id]
    else:
        argv += ["--stage", stage_id]
        argv += ["--data", str(tmp_path / "d")] if argv[1] == "serve" else ["--out", str(tmp_path / "o.npz")]
    code, err = _run(capsys, *argv)
    assert code == 2 and err.startswith(f"stagehil {command}: error: invalid stage id"), err
    assert not list(tmp_path.iterdir())  # nothing started, nothing written


def test_stage_run_refuses_a_non_positive_rate(capsys):
    code, err = _run(capsys, "stage", "run", "--id", "s1", "--rate", "0")
    assert code == 2 and "--rate" in err


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--max-queued", "0"), ("--max-queued-s", "0.0"), ("--max-queued-s", "nan"), ("--max-queued-s", "inf")],
)
def test_stage_run_refuses_unusable_queue_bounds(capsys, flag, value):
    code, err = _run(capsys, "stage", "run", "--id", "s1", flag, value)
    assert code == 2 and err.startswith(f"stagehil stage run: error: {flag} ({value}) must be"), err


def test_measure_serve_refuses_an_unusable_queue_bound(capsys, tmp_path):
    args = ("measure", "serve", "--stage", "s1", "--data", str(tmp_path), "--max-queued", "0")
    code, err = _run(capsys, *args)
    assert code == 2 and err.startswith("stagehil measure serve: error: --max-queued (0) must be >= 1"), err
    assert not list(tmp_path.iterdir())  # refused before the journal is opened


@pytest.mark.parametrize(
    ("out", "fragment"),
    [("missing/dir/frd.npz", "does not exist"), ("frd.mat", "written as .npz")],
)
def test_unusable_output_is_refused_before_measuring(capsys, tmp_path, out, fragment):
    # no stage on the bus: a measurement would wait and exit 1; the output is checked first
    code, err = _run(capsys, "measure", "frd", "--stage", "s1", "--wait", "30", "--out", str(tmp_path / out))
    assert code == 2 and err.startswith("stagehil measure frd: error: ") and fragment in err, err


def _unwritable_dir(tmp_path: Path) -> Path:
    """A directory this process cannot create files in: a mode-0500 one for a normal user; for
    root (whom modes do not stop) /sys, where sysfs refuses new files to everyone."""
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    return Path("/sys") if os.geteuid() == 0 else locked


def test_unwritable_output_directory_is_refused(capsys, tmp_path):
    target = _unwritable_dir(tmp_path)
    try:
        code, err = _run(capsys, "measure", "frd", "--stage", "s1", "--out", str(target / "frd.npz"))
        assert code == 2 and "not writable" in err, err
    finally:
        (tmp_path / "locked").chmod(0o700)


def test_output_under_a_file_is_refused(capsys, tmp_path):
    (tmp_path / "plain").write_text("a file, not a directory")
    code, err = _run(capsys, "measure", "frd", "--stage", "s1", "--out", str(tmp_path / "plain" / "frd.npz"))
    assert code == 2 and "is not a directory" in err, err


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (None, "No such file"),
        ("{not json", "not JSON"),
        (json.dumps([1, 2]), "design must be a JSON object"),
        (json.dumps({"format": "stagehil.filterbank/1"}), "expected 'stagehil.design/1'"),
    ],
)
def test_bad_filter_file_is_a_message_and_exit_2(capsys, tmp_path, content, fragment):
    path = tmp_path / "result.json"
    if content is not None:
        path.write_text(content)
    code, err = _run(
        capsys, "measure", "spectra", "--stage", "s1", "--filter", str(path), "--out", str(tmp_path / "s.npz")
    )
    assert code == 2 and err.startswith(f"stagehil measure spectra: error: --filter {path}: "), err
    assert fragment in err, err


def test_serve_refuses_an_unusable_data_directory(capsys, tmp_path):
    (tmp_path / "file").write_text("")
    code, err = _run(capsys, "measure", "serve", "--stage", "s1", "--data", str(tmp_path / "file" / "data"))
    assert code == 2 and err.startswith("stagehil measure serve: error: --data "), err


# --- failures after the stage answered: exit 1 with a message (no stage needed: campaign faked) ---


class _FakeResult:
    def __init__(self, frd, sidecar: dict) -> None:
        self.estimate = type("Estimate", (), {"frd": frd, "std": np.zeros(frd.response.shape)})()
        self.stage_s, self.wall_s, self._sidecar = 1.0, 0.5, sidecar

    def sidecar(self, stage: str) -> dict:
        return {**self._sidecar, "stage": stage}


@pytest.fixture
def alive(monkeypatch):
    """The stage counts as alive at once (nothing is sent to it: the campaign is faked)."""
    from stagehil.measure.client import StageClient

    monkeypatch.setattr(StageClient, "wait_alive", lambda self, timeout_s=0: None)


def test_estimation_failure_is_a_message_and_exit_1(capsys, tmp_path, monkeypatch, alive):
    import stagehil.measure.campaign as campaign

    def ill_conditioned(*args, **kwargs):
        raise ValueError("estimate_frd: U is ill-conditioned at 3.2 Hz (cond 1e17)")

    monkeypatch.setattr(campaign, "measure_frd", ill_conditioned)
    code, err = _run(capsys, "measure", "frd", "--stage", "s1", "--out", str(tmp_path / "frd.npz"))
    assert code == 1, err
    assert err.startswith(
        "stagehil measure frd: error: the measured data could not be evaluated: estimate_frd"
    )
    assert not list(tmp_path.iterdir())


def test_write_failure_is_a_message_and_exit_1(capsys, tmp_path, monkeypatch, alive, example):
    import stagehil.measure.campaign as campaign

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(campaign, "measure_frd", lambda *a, **k: _FakeResult(example[0], {"kind": "frd"}))
    monkeypatch.setattr(campaign, "write_dataset", full_disk)
    code, err = _run(capsys, "measure", "frd", "--stage", "s1", "--out", str(tmp_path / "frd.npz"))
    assert code == 1 and "could not write the dataset" in err and "No space left" in err, err


def test_non_finite_sidecar_values_are_written_as_null(capsys, tmp_path, monkeypatch, alive, example):
    import stagehil.measure.campaign as campaign

    sidecar = {"kind": "frd", "median_relative_std": float("nan"), "band_hz": [0.1, float("inf")]}
    monkeypatch.setattr(campaign, "measure_frd", lambda *a, **k: _FakeResult(example[0], sidecar))
    code, err = _run(capsys, "measure", "frd", "--stage", "s1", "--out", str(tmp_path / "frd.npz"))
    assert code == 0, err

    def refuse(token):
        raise AssertionError(f"invalid JSON token {token}")

    side = json.loads((tmp_path / "frd.json").read_text(), parse_constant=refuse)
    assert side["median_relative_std"] is None and side["band_hz"] == [0.1, None]
