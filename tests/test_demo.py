"""``stagehil demo`` end to end (embedded stack), ``stagehil up`` stopped by SIGTERM, and the demo
against the processes of compose.yaml (two stages, one robust design)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

try:
    from tests.zenoh_helpers import free_port, start_listening, stop_all
except ImportError:  # tests/ is not a package: pytest puts tests/ itself on sys.path
    from zenoh_helpers import free_port, start_listening, stop_all

pytestmark = pytest.mark.slow  # every test runs the whole stack as real processes

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str, timeout: float = 600, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "stagehil.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


def _processes_mentioning(text: str) -> list[str]:
    """Command lines of live processes that mention ``text`` (zombies excluded)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if (d / "stat").read_text().split(")")[-1].split()[0] == "Z":
                continue
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and str(os.getpid()) != d.name:
            out.append(cmd)
    return out


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (children, their children, ...)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                parent[int(d.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier} - found
        found |= frontier
    return found


def _alive(pids: set[int]) -> set[int]:
    out = set()
    for p in pids:
        try:
            state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.add(p)
    return out


def _check_stage(summary: dict, stage: str) -> None:
    s = summary[stage]
    assert s["certificates"]["optimized"] == "stable"
    assert s["installed"]["optimized"], "the optimized bank was not installed during the scan"
    table = s["table"]
    opt, init = table["optimized"], table["initial"]
    assert opt["measured_pct"] < 100.0 and opt["measured_pct"] < init["measured_pct"], table
    for row in (opt, init):  # the promised figure is the measured one
        assert abs(row["measured_pct"] - row["time_domain_pct"]) <= 3.0, row


def test_demo_end_to_end_on_an_embedded_stack(tmp_path):
    out = tmp_path / "demo"
    res = _cli("demo", "--out", str(out))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    _check_stage(summary, "s1")
    assert "measured" in res.stdout and "certificate (optimized): stable" in res.stdout
    report = Path(summary["s1"]["report"]["md"])
    assert report.is_file() and "Table I" in report.read_text()
    assert Path(summary["s1"]["recording"]).stat().st_size > 0
    assert _processes_mentioning(str(out)) == []  # the embedded stack is gone


def test_up_stops_every_child_on_sigterm(tmp_path):
    data = tmp_path / "stack"
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stagehil.cli",
            "up",
            "--stages",
            "s1",
            "--data",
            str(data),
            "--port",
            str(port),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "ready" in line:
                break
        assert any("ready" in x for x in lines), "".join(lines)
        assert any(f"http://127.0.0.1:{port}" in x for x in lines)
        viz = [c for c in _processes_mentioning(str(data)) if " viz record " in c]
        assert len(viz) == 1, viz
        viz_pid = next(
            p
            for p in _descendants(proc.pid)
            if " viz record " in Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        )
        os.kill(viz_pid, signal.SIGKILL)  # a child that dies is reported and restarted once
        while not any("restarting" in x for x in lines):
            line = proc.stdout.readline()
            assert line, "".join(lines)
            lines.append(line)
        assert any("viz-s1 died (exit code -9)" in x for x in lines), "".join(lines)
        for _ in range(100):
            if len([c for c in _processes_mentioning(str(data)) if " viz record " in c]) == 1:
                break
            time.sleep(0.1)
        children = _descendants(proc.pid)
        assert viz_pid not in children and len(children) >= 5, children  # router, stage, measure, api, viz
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        assert time.monotonic() - t0 < 10.0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert _alive(children) == set() and _processes_mentioning(str(data)) == []
    assert sorted(p.name for p in (data / "logs").iterdir()) == sorted(
        f"{n}.log" for n in ("router", "stage-s1", "measure-s1", "api", "viz-s1")
    )
    assert not [p for p in data.rglob("*") if ".tmp" in p.name]  # nothing half-written


def _local(argv: list[str], router_port: int, api_port: int, data: Path) -> list[str]:
    """A compose command with the host names mapped to loopback ports and /data to ``data``."""
    out = []
    for a in argv:
        a = a.replace("tcp/router:7447", f"tcp/127.0.0.1:{router_port}").replace("0.0.0.0", "127.0.0.1")
        a = str(data) + a[len("/data") :] if a.startswith("/data") else a
        out.append(a)
    if out[:2] == ["api", "serve"]:
        out[out.index("--port") + 1] = str(api_port)
    return out


def test_demo_against_the_compose_commands_two_stages_robust(tmp_path):
    """Every service of compose.yaml runs its own command as a local process (the Python router in
    place of the image); the demo designs one bank from both stages' FRDs and deploys it to both."""
    doc = yaml.safe_load((ROOT / "compose.yaml").read_text())
    data = tmp_path / "data"
    api_port = free_port()
    procs = []
    try:
        router, port = start_listening(
            lambda p: ["router", "--listen", f"tcp/127.0.0.1:{p}"], log_path=tmp_path / "router.log"
        )
        procs.append(router)
        for name, svc in doc["services"].items():
            if name == "router":
                continue
            log = (tmp_path / f"{name}.log").open("wb")
            cmd = _local(svc["command"], port, api_port, data)
            procs.append(
                subprocess.Popen([sys.executable, "-m", "stagehil.cli", *cmd], stdout=log, stderr=log)
            )
        need = [x for s in ("s1", "s2") for x in ("--require", f"stage/{s}")]
        for _ in range(120):
            if _cli("status", "--connect", f"tcp/127.0.0.1:{port}", "--quiet", *need).returncode == 0:
                break
            time.sleep(1.0)
        out = tmp_path / "demo"
        res = _cli(
            "demo",
            "--api",
            f"http://127.0.0.1:{api_port}",
            "--stages",
            "s1,s2",
            "--robust",
            "--out",
            str(out),
        )
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    finally:
        stop_all(procs[::-1])
    summary = json.loads((out / "summary.json").read_text())
    for s in ("s1", "s2"):
        _check_stage(summary, s)
    assert summary["s1"]["design_job"] == summary["s2"]["design_job"]  # one robust design for both
    assert set(summary["s1"]["datasets"].values()).isdisjoint(summary["s2"]["datasets"].values())
    recordings = [data / "recordings" / f"{s}.rrd" for s in ("s1", "s2")]
    assert all(p.stat().st_size > 0 for p in recordings)
