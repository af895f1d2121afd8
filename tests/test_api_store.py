"""The REST service's catalog (SQLite, real files in a temporary directory) and its settings."""

from __future__ import annotations

import re

import pytest
from stagehil.api.settings import DEFAULT_MAX_UPLOAD_BYTES, SettingsError, load_settings
from stagehil.api.store import ID_PATTERNS, Store, new_id


def test_ids_are_opaque_and_match_their_patterns():
    ids = {new_id("design") for _ in range(100)}
    assert len(ids) == 100 and all(re.match(ID_PATTERNS["design"], i) for i in ids)
    assert not re.match(ID_PATTERNS["dataset"], new_id("design"))


def test_job_state_only_moves_forward(tmp_path):
    store = Store(tmp_path)
    store.add_job("dj-0000000000000001", "design", {"x": 1})
    assert store.finish_job("dj-0000000000000001", "done") is True
    assert store.start_job("dj-0000000000000001") is False  # final: no way back
    assert store.finish_job("dj-0000000000000001", "failed", error="late") is False
    assert store.get_job("dj-0000000000000001")["state"] == "done"
    with pytest.raises(ValueError, match="final state"):
        store.finish_job("dj-0000000000000001", "running")


def test_cancel_a_queued_job_at_once_a_running_one_at_its_next_iterate(tmp_path):
    store = Store(tmp_path)
    store.add_job("dj-0000000000000001", "design", {})
    assert store.request_cancel("dj-0000000000000001") == "cancelled"
    assert store.start_job("dj-0000000000000001") is False
    store.add_job("dj-0000000000000002", "design", {})
    assert store.start_job("dj-0000000000000002")
    assert store.add_progress("dj-0000000000000002", 1, 3.0, 0.1, 10, "") == "running"
    assert store.request_cancel("dj-0000000000000002") == "running"
    assert store.add_progress("dj-0000000000000002", 2, 4.0, 0.1, 10, "") == "cancel"
    assert [p["k"] for p in store.progress("dj-0000000000000002")] == [1]  # not recorded
    assert store.request_cancel("dj-nope") is None


def test_a_measured_dataset_is_stored_with_its_done_job_unless_the_job_was_cancelled(tmp_path):
    store = Store(tmp_path)
    ids = {state: f"mj-000000000000000{i}" for i, state in enumerate(("running", "cancel", "failed"))}
    for job_id in ids.values():
        store.add_job(job_id, "measurement", {"kind": "frd"}, stage="s1")
        assert store.start_job(job_id)
    assert store.request_cancel(ids["cancel"]) == "running"
    assert store.finish_job(ids["failed"], "failed", error="service stopped")
    stored = {}
    for i, (state, job_id) in enumerate(ids.items()):
        ds = f"ds-00000000000000a{i}"
        stored[state] = store.finish_measurement(
            job_id, ds, {"stage_s": 8.0, "wall_s": 2.0}, kind="frd", file=f"{ds}.npz",
            filename=f"frd-{job_id}.npz", stage="s1", origin={"measurement": job_id}, meta={"axes": []},
            sidecar={"kind": "frd"}, size=1, sha256="0",
        )  # fmt: skip
    assert stored == {"running": True, "cancel": False, "failed": False}
    assert [d["id"] for d in store.list_datasets()[0]] == ["ds-00000000000000a0"]
    done = store.get_job(ids["running"])
    assert (done["state"], done["dataset"], done["result"]) == ("done", "ds-00000000000000a0", {
        "stage_s": 8.0, "wall_s": 2.0})  # fmt: skip
    assert [store.get_job(ids[s])["state"] for s in ("cancel", "failed")] == ["running", "failed"]
    assert store.get_job(ids["cancel"])["dataset"] is None


def test_recover_fails_active_jobs_and_drops_unreferenced_files(tmp_path):
    store = Store(tmp_path)
    for i, state in enumerate(("queued", "running", "done")):
        store.add_job(f"dj-000000000000000{i}", "design", {})
        if state != "queued":
            store.start_job(f"dj-000000000000000{i}")
        if state == "done":
            store.finish_job(f"dj-000000000000000{i}", "done", result={"a": float("nan")})
    (store.datasets_dir / "ds-00000000000000aa.npz").write_bytes(b"x")
    store.add_dataset(
        "ds-00000000000000aa", kind="frd", file="ds-00000000000000aa.npz", filename="f.npz", stage=None,
        origin={"upload": "f.npz"}, meta={"axes": []}, sidecar=None, size=1, sha256="0",
    )  # fmt: skip
    (store.datasets_dir / "ds-00000000000000bb.npz").write_bytes(b"orphan")
    (store.datasets_dir / ".ds-00000000000000cc.npz.tmp.npz").write_bytes(b"half")
    (store.datasets_dir / "README").write_text("not ours: kept")
    (store.tmp_dir / "upload").mkdir()
    store.close()
    again = Store(tmp_path)  # a new server on the same directory
    assert again.recover() == 2
    states = [again.get_job(f"dj-000000000000000{i}") for i in range(3)]
    assert [(j["state"], j["error"]) for j in states[:2]] == [("failed", "service restarted")] * 2
    assert states[2]["state"] == "done" and states[2]["result"] == {"a": None}  # non-finite -> null
    assert sorted(p.name for p in again.datasets_dir.iterdir()) == ["README", "ds-00000000000000aa.npz"]
    assert not list(again.tmp_dir.iterdir())


def test_stored_files_are_opened_without_following_links(tmp_path):
    store = Store(tmp_path / "data")
    secret = tmp_path / "secret"
    secret.write_text("no")
    (store.datasets_dir / "ds-00000000000000aa.npz").symlink_to(secret)
    with pytest.raises(OSError):
        store.open_dataset_file({"file": "ds-00000000000000aa.npz"})
    with pytest.raises(OSError, match="not one this service writes"):
        store.open_dataset_file({"file": "../secret"})
    with pytest.raises(ValueError, match="does not belong"):
        store.add_dataset(
            "ds-00000000000000aa", kind="frd", file="../x.npz", filename="x", stage=None, origin={},
            meta={}, sidecar=None, size=0, sha256="",
        )  # fmt: skip


def test_settings_come_from_the_environment_then_the_command_line(tmp_path):
    env = {"STAGEHIL_API_WORKERS": "3", "STAGEHIL_API_CONNECT": "tcp/127.0.0.1:1, tcp/127.0.0.1:2"}
    s = load_settings({"data_dir": tmp_path}, env)
    assert (s.workers, s.connect, s.data_dir, s.host) == (
        3,
        ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"),
        tmp_path,
        "127.0.0.1",
    )
    assert s.max_upload_bytes == DEFAULT_MAX_UPLOAD_BYTES and s.token is None
    assert load_settings({"workers": 1}, env).workers == 1
    assert load_settings({}, {"STAGEHIL_API_TOKEN": ""}).token is None
    with pytest.raises(SettingsError, match=r"^STAGEHIL_API_WORKERS: .*integer.*'many'"):
        load_settings({}, {"STAGEHIL_API_WORKERS": "many"})
    with pytest.raises(SettingsError, match=r"^--workers: .*greater than or equal to 1"):
        load_settings({"workers": 0}, {})
    with pytest.raises(SettingsError, match=r"^--connect: .*'localhost' must look like tcp/127.0.0.1:7447"):
        load_settings({"connect": ["localhost"]}, {})
    with pytest.raises(SettingsError, match=r"^STAGEHIL_API_MAX_UPLOAD_BYTES: "):
        load_settings({}, {"STAGEHIL_API_MAX_UPLOAD_BYTES": "0"})


def test_api_serve_refuses_bad_settings_with_exit_code_2(tmp_path):
    import subprocess
    import sys

    res = subprocess.run(
        [sys.executable, "-m", "stagehil.cli", "api", "serve", "--data", str(tmp_path), "--workers", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and res.stderr.startswith("stagehil api serve: error: --workers: "), res.stderr


def test_the_api_design_section_has_every_design_toml_key():
    """The REST config schema and design.toml accept the same keys (one cannot drift from the other)."""
    from stagehil.api.schemas import AxisSectionIn, DesignSectionIn
    from stagehil.design import config

    assert set(DesignSectionIn.model_fields) == set(config._DESIGN_KEYS)
    assert set(AxisSectionIn.model_fields) == set(config._AXIS_KEYS)
