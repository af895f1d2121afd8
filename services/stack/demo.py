"""``stagehil demo``: the whole experiment over REST only, on an embedded stack or a running one.

Per stage: measure the FRD, scan without filters, design (the shipped 6-DOF configuration,
``resonances_hz = "auto"``), install the initial filters and scan, install the optimized filters
and scan; then print Table I, measured and predicted, and the certificates, and write the report.
``robust``: one design from every stage's FRD (the first stage's scan is the objective), deployed
to every stage. Everything the demo fetches is kept under ``out``: the design result, the
datasets and the report.
"""

from __future__ import annotations

import importlib.resources
import time
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
from stagehil.safefile import write_atomic, write_json_atomic

POLL_S = 0.25
FRD_STAGE_S = 48.0  # six 8 s experiments (README, Measurement)
JOB_TIMEOUT_S = 900.0


class DemoError(RuntimeError):
    """A step of the demo failed; the message says which and why."""


def design_config() -> dict:
    """The shipped 6-DOF design configuration (``stagehil/stack/demo_design.toml``) as JSON tables."""
    text = importlib.resources.files("stagehil.stack").joinpath("demo_design.toml").read_text()
    return tomllib.loads(text)


@dataclass
class StageRun:
    """What the demo measured on one stage: dataset ids, their local copies and comparisons."""

    stage: str
    design_job: str | None = None  # the design job whose filters were scanned
    datasets: dict[str, str] = field(default_factory=dict)  # frd, without, initial, optimized -> id
    files: dict[str, Path] = field(default_factory=dict)
    comparison: dict[str, dict] = field(default_factory=dict)  # initial, optimized -> measured vs predicted
    installed: dict[str, dict | None] = field(default_factory=dict)  # scan -> the bank the stage ran


class Api:
    """A thin client of the REST service: JSON in and out, errors as DemoError naming the call."""

    def __init__(self, base_url: str, token: str | None = None) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=base_url, headers=headers, timeout=30.0)

    def call(self, method: str, path: str, **kw) -> dict | list:
        try:
            r = self.http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            raise DemoError(f"{method} {path}: {exc}") from None
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail")
            except ValueError:
                detail = r.text
            raise DemoError(f"{method} {path}: HTTP {r.status_code}: {detail}")
        return r.json()

    def download(self, path: str, dest: Path) -> Path:
        r = self.http.get(path)
        if r.status_code != 200:
            raise DemoError(f"GET {path}: HTTP {r.status_code}")
        dest.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(dest, r.content)
        return dest

    def close(self) -> None:
        self.http.close()


Step = Callable[[str, float | None], Callable[[float, str], None]]  # (title, total) -> update(done, note)


def _wait(
    api: Api, path: str, update: Callable[[float, str], None], progress_of: Callable[[dict], float]
) -> dict:
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while time.monotonic() < deadline:
        job = api.call("GET", path)
        assert isinstance(job, dict)
        update(progress_of(job), job["state"])
        if job["state"] in ("done", "failed", "cancelled"):
            if job["state"] != "done":
                raise DemoError(f"{path}: {job['state']}: {job.get('error')}")
            return job
        time.sleep(POLL_S)
    raise DemoError(f"{path}: not finished within {JOB_TIMEOUT_S:.0f} s")


def _stage_time(api: Api, stage: str) -> float:
    """Stage time of the experiment running on ``stage`` now (s), from its status."""
    for item in api.call("GET", "/stages"):
        if item["id"] == stage and item["stage"]["status"]:
            cur = item["stage"]["status"].get("current") or {}
            return float(cur.get("stage_s") or 0.0)
    return 0.0


def wait_for_stages(api: Api, stages: tuple[str, ...], timeout_s: float = 90.0) -> None:
    """Until the REST service answers and sees every stage alive on the bus (DemoError after
    ``timeout_s``, naming the missing ones)."""
    deadline = time.monotonic() + timeout_s
    missing: list[str] = list(stages)
    while time.monotonic() < deadline:
        try:
            live = {item["id"] for item in api.call("GET", "/stages") if item["stage"]["alive"]}
            missing = [s for s in stages if s not in live]
            if not missing:
                return
        except DemoError:
            pass  # not answering yet
        time.sleep(0.5)
    names = ", ".join(missing)
    raise DemoError(f"stage(s) {names} not alive on the REST service's bus after {timeout_s:.0f} s")


def measure(api: Api, stage: str, step: Step, title: str, total_s: float | None, **body) -> dict:
    """One measurement job to done; the dataset's metadata (with its sidecar)."""
    job = api.call("POST", f"/stages/{stage}/measurements", json=body)
    update = step(f"{stage}: {title}", total_s)
    done = 0.0

    def progress_of(j: dict) -> float:
        nonlocal done
        if j["state"] == "done":
            return total_s or 0.0
        done = max(done, _stage_time(api, stage))
        return done

    finished = _wait(api, f"/stages/{stage}/measurements/{job['id']}", update, progress_of)
    meta = api.call("GET", f"/datasets/{finished['dataset']}")
    assert isinstance(meta, dict)
    return meta


def run(
    api: Api,
    stages: tuple[str, ...],
    out: Path,
    step: Step,
    robust: bool = False,
    config: dict | None = None,
) -> tuple[list[dict], dict[str, StageRun]]:
    """The experiment (see the module docstring). Returns the design results and the per-stage runs."""
    config = config if config is not None else design_config()
    wait_for_stages(api, stages)
    runs = {s: StageRun(s) for s in stages}
    for s in stages:
        frd = measure(api, s, step, "FRD (six multisine experiments)", FRD_STAGE_S, kind="frd")
        runs[s].datasets["frd"] = frd["id"]
        scan = measure(api, s, step, "scan without filters", None, kind="spectra")
        runs[s].datasets["without"] = scan["id"]
    groups = design_groups(stages, robust)
    results = []
    for group in groups:
        body = {
            "frd": [runs[s].datasets["frd"] for s in group],
            "spectra": runs[group[0]].datasets["without"],
            "config": config,
        }
        job = api.call("POST", "/designs", json=body)
        name = "robust design over " + ", ".join(group) if robust else f"{group[0]}: design"
        update = step(name, float(config.get("design", {}).get("max_iterations", 100)))
        done = _wait(
            api,
            f"/designs/{job['id']}",
            update,
            lambda j: float((j.get("progress") or {}).get("iteration", 0)),
        )
        result = done["result"]
        results.append(result)
        write_json_atomic(out / f"result-{'-'.join(group)}.json", result)
        cert = result["stability"]["optimized"]
        if cert["verdict"] != "stable":
            why = f"certificate {cert['verdict']} ({cert['reason']})"
            raise DemoError(f"the optimized filters of {name}: {why}")
        for s in group:
            runs[s].design_job = job["id"]
            for which in ("initial", "optimized"):
                meta = measure(
                    api,
                    s,
                    step,
                    f"scan with the {which} filters",
                    None,
                    kind="spectra",
                    design=job["id"],
                    which=which,
                )
                runs[s].datasets[which] = meta["id"]
                sidecar = meta.get("sidecar") or {}
                runs[s].comparison[which] = sidecar.get("comparison") or {}
                runs[s].installed[which] = sidecar.get("filter")
    for s, r in runs.items():
        for key, ds in r.datasets.items():
            r.files[key] = api.download(f"/datasets/{ds}/file", out / s / f"{key}.npz")
    return results, runs


def design_groups(stages: tuple[str, ...], robust: bool) -> list[tuple[str, ...]]:
    """The stages each design is made for: all together (robust) or one each."""
    return [stages] if robust else [(s,) for s in stages]


Row = tuple[str, dict[str, float], float | None, float | None, float | None]


def summary(
    result: dict, run: StageRun, rows: list[Row], report: dict[str, Path], recording: Path | None
) -> dict:
    """What ``summary.json`` keeps of one stage: Table I (``rows``, measured and predicted),
    certificates, paths."""
    return {
        "design_job": run.design_job,
        "datasets": run.datasets,
        "table": {
            name: {"rms": rms, "measured_pct": meas, "time_domain_pct": td, "steady_state_pct": ss}
            for name, rms, meas, td, ss in rows
        },
        "certificates": {w: result["stability"][w]["verdict"] for w in ("initial", "optimized")},
        "installed": run.installed,
        "report": {k: str(v) for k, v in report.items()},
        "recording": None if recording is None else str(recording),
    }


def table_rows(result: dict, run: StageRun) -> list[Row]:
    """Table I rows ``(name, measured RMS per axis, measured %, time-domain %, steady-state %)``."""
    from stagehil.design.metrics import rms_over_regions
    from stagehil.spectra import Spectra

    axes = result["axes"]
    rows = []
    for key in ("without", "initial", "optimized"):
        spectra = Spectra.load(run.files[key]).select(axes)
        rms = dict(zip(axes, rms_over_regions(spectra.spectra).tolist(), strict=True))
        if key == "without":
            rows.append(("without", rms, 100.0, 100.0, 100.0))
            continue
        c = run.comparison.get(key) or {}

        def pct(name: str, c=c) -> float | None:
            fig = c.get(name)
            return None if not fig else fig.get("figure_pct")

        rows.append((key, rms, pct("measured"), pct("time_domain"), pct("steady_state")))
    return rows


def format_table(result: dict, run: StageRun, rows: list[Row]) -> str:
    """Table I of one stage (``rows``): measured RMS per axis (nm / nrad) and the normalized
    Frobenius figure, measured against the time-domain and steady-state predictions."""
    axes = result["axes"]
    unit = {a: 1e9 for a in axes}
    head = "".join(f"{'e_' + a:>11}" for a in axes)
    lines = [
        f"stage {run.stage}: measured RMS over all regions in nm (translations) and nrad (rotations)",
        f"{'':10}{head}   {'measured':>9} {'pred. time':>11} {'pred. steady':>13}",
    ]
    for name, rms, meas, td, ss in rows:
        cells = "".join(f"{rms[a] * unit[a]:>11.4g}" for a in axes)

        def f(v: float | None) -> str:
            return "-" if v is None else f"{v:.1f}%"

        lines.append(f"{name:10}{cells}   {f(meas):>9} {f(td):>11} {f(ss):>13}")
    return "\n".join(lines)


def write_report(result: dict, run: StageRun, out_dir: Path) -> dict[str, Path]:
    """The report (``report.md``, ``report.rrd``, figures) of one stage's experiment."""
    from stagehil.frd import FRD
    from stagehil.spectra import Spectra
    from stagehil.viz.report import ReportInputs
    from stagehil.viz.report import write_report as write

    axes = tuple(result["axes"])
    inputs = ReportInputs(
        result=result,
        frd=FRD.load(run.files["frd"]).select(axes),
        spectra=Spectra.load(run.files["without"]).select(axes),
        after=Spectra.load(run.files["optimized"]).select(axes),
    )
    return write(out_dir, inputs)


@contextmanager
def rich_steps() -> Iterator[Step]:
    """A progress bar per step (rich): stage time or iterations, elapsed time and ETA."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    with Progress(
        TextColumn("{task.description:<48}"),
        BarColumn(),
        TextColumn("{task.fields[note]:>14}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        transient=False,
    ) as bar:
        last: list[int] = []

        def step(title: str, total: float | None) -> Callable[[float, str], None]:
            if last:
                bar.update(last[-1], completed=bar.tasks[last[-1]].total or 1, note="done")
            task = bar.add_task(title, total=total, note="")
            last.append(task)

            def update(done: float, state: str) -> None:
                note = f"{done:.1f} s stage" if total != 0 and "design" not in title else f"iter {done:.0f}"
                bar.update(task, completed=done, note=note if state == "running" else state)

            return update

        yield step
        if last:
            bar.update(last[-1], completed=bar.tasks[last[-1]].total or 1, note="done")
