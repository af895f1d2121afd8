"""Smoke test of an installed (non-editable) stagehil, run by .ci/run from outside the checkout.

Checks: ``import stagehil`` resolves to site-packages; no top-level ``services``/``api`` installed;
``stagehil fmu build`` works from the installed package data; a 1 s ``stagehil stage run`` answers a
status query over Zenoh and exits 0 on SIGTERM; the offline example design and the README's main
command (``stagehil demo``, an embedded stack and the whole experiment over REST) run.
Usage: python smoke_installed.py  (with the venv's python; the cwd must be outside the checkout)
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def step(msg: str) -> None:
    print(f"smoke: {msg}", flush=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    import stagehil

    bin_dir = Path(sys.executable).parent
    exe = shutil.which("stagehil", path=str(bin_dir)) or "stagehil"
    where = Path(stagehil.__file__).resolve()
    assert "site-packages" in where.parts, f"stagehil imported from {where}, not an installed wheel"
    show = subprocess.run(
        [sys.executable, "-m", "pip", "show", "-f", "stagehil"], capture_output=True, text=True, check=True
    ).stdout
    tops = {line.strip().split("/")[0] for line in show.splitlines() if line.startswith("  ")}
    assert not tops & {"services", "api"}, f"top-level services/api installed: {sorted(tops)}"
    step(f"import stagehil -> {where.parent}; top-level entries {sorted(tops)}")

    work = Path(tempfile.mkdtemp(prefix="stagehil-smoke-"))
    env = {**os.environ, "STAGEHIL_CACHE": str(work / "cache"), "XDG_CACHE_HOME": str(work / "xdg")}
    subprocess.run([exe, "fmu", "build"], check=True, env=env, cwd=work)
    step("stagehil fmu build: ok")

    import zenoh
    from stagehil import bus

    port = free_port()
    proc = subprocess.Popen(
        [exe, "stage", "run", "--id", "smoke", "--listen", f"tcp/127.0.0.1:{port}"], env=env, cwd=work
    )
    try:
        cfg = bus.zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])
        status = None
        deadline = time.monotonic() + 60
        with zenoh.open(cfg) as session:
            while status is None and time.monotonic() < deadline and proc.poll() is None:
                for reply in session.get(bus.stage_cmd_key("smoke", "status"), timeout=2.0):
                    if reply.ok is not None:
                        status = json.loads(reply.ok.payload.to_bytes())
                if status is None:
                    time.sleep(0.2)
        assert status is not None and status.get("state") == "idle", f"no idle status: {status}"
        step(f"stage run: status {status['state']}")
        time.sleep(1.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=20)
    assert code == 0, f"stage run exited {code} on SIGTERM"
    step("stage run: SIGTERM -> exit 0")

    subprocess.run([exe, "example", "--out", "example"], check=True, env=env, cwd=work)
    subprocess.run(
        [
            exe,
            "design",
            "--frd",
            "example/frd.npz",
            "--spectra",
            "example/spectra.npz",
            "--config",
            "example/design.toml",
            "--out",
            "example/result.json",
            "--quiet",
        ],
        check=True,
        env=env,
        cwd=work,
    )
    result = json.loads((work / "example" / "result.json").read_text())
    assert result["stability"]["optimized"]["verdict"] == "stable", result["stability"]
    verdict = result["stability"]["optimized"]["verdict"]
    step(f"offline example design: {result['status']}, optimized filters {verdict}")
    res = subprocess.run([exe, "demo", "--out", "demo"], env=env, cwd=work, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    summary = json.loads((work / "demo" / "summary.json").read_text())["s1"]
    figure = summary["table"]["optimized"]["measured_pct"]
    verdict = summary["certificates"]["optimized"]
    step(f"README main command (stagehil demo): optimized filters {verdict}, measured {figure:.1f} %")
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
