"""stagehil.viz: recordings read back with rerun's own reader and checked against the source arrays
(and independent computations); figures checked by image statistics; bad input refused."""

from __future__ import annotations

import json
import os

import matplotlib.image
import numpy as np
import pytest
from rrd_helpers import blueprint_count, blueprint_names, read_rrd
from stagehil import bus
from stagehil.axes import AXES
from stagehil.cli import main
from stagehil.design.config import load_config
from stagehil.design.engine import design
from stagehil.examples import EXAMPLE_CONFIG
from stagehil.viz import paths
from stagehil.viz.analysis import predicted_spectra
from stagehil.viz.recorder import StageRecorder
from stagehil.viz.report import ReportInputs, write_report
from stagehil.viz.rrd import cli_env, new_recording, verify, write_rrd
from stagehil.viz.style import COLORS

# --- the live recorder's conversion, in-process -------------------------------------------------


def _batches(n_batches: int = 12, rows: int = 100, rate: float = 10_000.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    data = rng.normal(size=(n_batches * rows, len(bus.COLUMNS)))
    k = np.arange(n_batches * rows)
    data[:, 0] = 3.0 + k / rate
    data[:, bus.COLUMNS.index("region")] = (k // 450) % 3
    data[:, bus.COLUMNS.index("phase")] = (k // 160) % 4
    return data


def test_stage_recording_holds_every_sample_per_axis_and_marks_each_transition_once(tmp_path):
    data = _batches()
    out = tmp_path / "stage.rrd"
    rec = new_recording()
    rec.save(out)
    recorder = StageRecorder(rec, "s1", flush_rows=250)  # flushes mid-batch-run: transitions span blocks
    sig, exp = bus.signals_key("s1"), bus.experiments_key("s1")
    for s in range(12):
        if s == 7:
            continue  # a lost batch
        payload, att = bus.encode_signals(bus.SignalBatch("s1", s, "e1", data[s * 100 : (s + 1) * 100]))
        recorder.ingest(sig, payload, att)
    recorder.ingest(sig, b"\x00" * 8, b"{}")  # undecodable: counted, not fatal
    recorder.ingest("stagehil/stage/s1/other", b"", None)  # another key: ignored
    end = bus.experiment_record(
        "s1", "e1", "stopped", error="stop requested", samples=1200, batches=12, filter=None
    )
    recorder.ingest(exp, bus.encode_json(end), None)
    rec.flush()
    rec.disconnect()
    assert (recorder.stats.batches, recorder.stats.samples, recorder.stats.lost_batches) == (11, 1100, 1)
    assert recorder.stats.undecodable == 1 and recorder.stats.records == 1
    kept = np.concatenate([data[:700], data[800:]])
    ents = read_rrd(out)
    expected = {f"/stage/s1/{g}" for g in bus.SIGNAL_GROUPS}
    expected |= {
        "/stage/s1/region",
        "/stage/s1/phase",
        "/stage/s1/state/region",
        "/stage/s1/state/phase",
        "/stage/s1/experiments",
    }
    assert set(ents) == expected
    t_ns = np.round(kept[:, 0] * 1e9).astype(np.int64)
    for group in bus.SIGNAL_GROUPS:
        ent = ents[f"/stage/s1/{group}"]
        idx, values = ent.vectors(paths.STAGE_TIME)
        np.testing.assert_array_equal(idx, t_ns)
        start = bus.COLUMNS.index(f"{group}.x")
        np.testing.assert_array_equal(values, kept[:, start : start + 6])
        assert [f"{group}.{a}" for a in AXES] == list(bus.COLUMNS[start : start + 6])
        assert ent.static["SeriesLines:names"] == [[f"{group} {a}" for a in AXES]]
    for name in ("region", "phase"):
        column = np.round(kept[:, bus.COLUMNS.index(name)]).astype(int)
        change = np.flatnonzero(np.diff(np.concatenate([[-1], column])))  # independent: every change
        ent = ents[f"/stage/s1/state/{name}"]
        assert ent.rows == change.size
        np.testing.assert_array_equal(np.sort(ent.index[paths.STAGE_TIME]), t_ns[change])
    assert ents["/stage/s1/state/phase"].data["StateChange:state"][:3] == [
        ["idle"],
        ["accelerate"],
        ["constant"],
    ]
    assert ents["/stage/s1/experiments"].data["TextLog:text"] == [
        ["e1: stopped, 1200 samples, 12 batches (stop requested)"]
    ]
    assert ents["/stage/s1/experiments"].data["TextLog:level"] == [["WARN"]]
    ok, text = verify(out)
    assert ok, text


# --- the report ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def designed(example, tmp_path_factory):
    cfg_path = tmp_path_factory.mktemp("cfg") / "design.toml"
    cfg_path.write_text(EXAMPLE_CONFIG.replace("scaling", "v_u = 3.0\nscaling"))
    config = load_config(cfg_path)
    frd, spectra = example
    return frd, spectra, config, design([frd], spectra, config)


def _filter(bank_json: dict, axis: str, f_hz: np.ndarray) -> np.ndarray:
    """``F_k(j w)`` straight from the formula (independent of stagehil.filters)."""
    s = 2j * np.pi * f_hz
    out = np.ones_like(s)
    for r in bank_json["axes"].get(axis, []):
        w = 2 * np.pi * r["f_hz"]
        out += (r["rho1"] * s + r["rho2"] * s**2) / (s**2 + 2 * r["zeta"] * w * s + w**2)
    return out


@pytest.fixture(scope="module")
def report(designed, tmp_path_factory):
    frd, spectra, config, result = designed
    after = predicted_spectra(frd, spectra, result.optimized)
    std = 0.1 * np.abs(frd.response)
    out = tmp_path_factory.mktemp("report")
    inputs = ReportInputs(result.to_json(), frd, spectra, after, std, frd.response, config.v_s, config.v_u)
    return write_report(out, inputs), result.to_json(), after


def test_report_rrd_holds_the_frd_spectra_and_design_curves(designed, report):
    frd, spectra, config, _ = designed
    written, res, after = report
    ents = read_rrd(written["rrd"])
    assert blueprint_count(written["rrd"]) == 1
    names = blueprint_names(written["rrd"])
    assert {"FRD", "Spectra", "Design", "Table I", "det(I + T(F - I))", "eigenvalue loci of G F"} <= names
    assert {"cas x before", "cas x after", "|S| theta_y (dB)", "gamma per iteration"} <= names  # side by side
    # FRD: magnitude and band per element against the source arrays
    idx_f = paths.log_frequency_index(frd.freq_hz)
    keep = np.concatenate([[True], np.diff(idx_f) != 0])
    for i, y in enumerate(frd.outputs):
        for j, u in enumerate(frd.inputs):
            idx, mag = ents[f"/frd/{y}/{u}/magnitude_db"].scalars(paths.LOG_FREQUENCY)
            np.testing.assert_array_equal(idx, idx_f[keep])
            g = np.abs(frd.response[keep, i, j])
            np.testing.assert_allclose(mag, 20 * np.log10(g), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(
                ents[f"/frd/{y}/{u}/lower_db"].scalars(paths.LOG_FREQUENCY)[1],
                20 * np.log10(0.9 * g),
                rtol=1e-12,
                atol=1e-12,
            )
            np.testing.assert_allclose(
                ents[f"/frd/{y}/{u}/upper_db"].scalars(paths.LOG_FREQUENCY)[1],
                20 * np.log10(1.1 * g),
                rtol=1e-12,
                atol=1e-12,
            )
            np.testing.assert_array_equal(
                ents[f"/frd/{y}/{u}/exact_magnitude_db"].scalars(paths.LOG_FREQUENCY)[1], mag
            )
    # gamma per iteration
    idx, gamma = ents["/design/gamma"].scalars(paths.ITERATION)
    np.testing.assert_array_equal(idx, [it["k"] for it in res["iterations"]])
    np.testing.assert_allclose(gamma, [it["gamma"] for it in res["iterations"]], rtol=1e-15)
    # SISO sensitivity at the FRD lines, against the formula
    for axis in ("x", "theta_y"):
        k = frd.axes.index(axis)
        idx, s_db = ents[f"/design/sensitivity/{axis}/optimized"].scalars(paths.LOG_FREQUENCY)
        at = np.isin(idx, idx_f[keep])
        lines = np.isin(idx_f[keep], idx[at])
        f = frd.freq_hz[keep][lines]
        ref = 1 / np.abs(1 + frd.response[keep][lines, k, k] * _filter(res["filters"]["optimized"], axis, f))
        assert f.size > 1000
        np.testing.assert_allclose(s_db[at], 20 * np.log10(ref), rtol=1e-9, atol=1e-9)
        # the bound 1/|w_s| = 1/(v_s |1 + G_kk|) up to the sensitivity peak, flat above it
        _, bound = ents[f"/design/sensitivity/{axis}/bound_ws"].scalars(paths.LOG_FREQUENCY)
        s0 = 1 / np.abs(1 + frd.response[keep][lines, k, k])
        low = f < 10.0
        np.testing.assert_allclose(bound[at][low], 20 * np.log10(s0[low] / config.v_s), rtol=1e-9)
        assert f"/design/sensitivity/{axis}/bound_vu" in ents
    # Nyquist curve of the certificate: closed, winding as certified, nearest approach as certified
    for setting in ("initial", "optimized"):
        strip = np.asarray(ents[f"/design/nyquist/{setting}"].static["LineStrips2D:strips"][0][0])
        z = strip[:, 0] - 1j * strip[:, 1]
        np.testing.assert_allclose(z[: z.size // 2], np.conj(z[z.size // 2 :][::-1]))
        turns = np.sum(np.angle(np.roll(z, -1) / z)) / (2 * np.pi)
        assert round(-turns) == res["stability"][setting]["winding_number"] == 0
        assert np.min(np.abs(z)) == pytest.approx(res["stability"][setting]["min_distance"], rel=0.02)
    assert len([e for e in ents if e.startswith("/design/loci/optimized/")]) == len(frd.axes)
    # spectra: the CAS at the lowest line is the RMS (Parseval), per axis and region
    rms = np.sqrt(0.5 * np.sum(np.abs(spectra.spectra) ** 2, axis=0))
    for i, axis in enumerate(spectra.outputs):
        for e, region in enumerate(spectra.regions[:3]):
            _, cas = ents[f"/spectra/before/cas/{axis}/{region}"].scalars(paths.LOG_FREQUENCY)
            assert cas[0] == pytest.approx(rms[i, e], rel=1e-12)
            _, mag = ents[f"/spectra/after/error/{axis}/{region}"].scalars(paths.LOG_FREQUENCY)
            np.testing.assert_allclose(mag, np.abs(after.spectra[:, i, e]), rtol=1e-12)
    # inverse disturbance spectrum ||D^+[:, k]|| with the chosen resonances marked
    G = frd.at(spectra.freq_hz)
    D = spectra.spectra + np.einsum("fij,fje->fie", G, spectra.spectra)
    inv = np.linalg.norm(np.linalg.pinv(D), axis=1)
    for k, axis in enumerate(spectra.outputs):
        _, q = ents[f"/spectra/before/inverse_disturbance/{axis}"].scalars(paths.LOG_FREQUENCY)
        np.testing.assert_allclose(q, inv[:, k], rtol=1e-8)
        marks = ents[f"/spectra/before/inverse_disturbance/{axis}/resonances"]
        assert marks.rows == len(res["filters"]["optimized"]["axes"][axis])
    ok, text = verify(written["rrd"])
    assert ok, text


def test_report_markdown_has_table_i_predicted_and_measured(report):
    written, res, _ = report
    text = written["md"].read_text()
    ents = read_rrd(written["rrd"])
    assert ents["/design/table"].static["TextDocument:text"] == [[text]]
    m = res["metrics"]
    pct = 100 * np.sqrt(m["optimized"]["fro_integral"] / m["without"]["fro_integral"])
    opt = m["optimized"]["rms"]
    row = f"| optimized | {1e9 * opt['x']:.4g} | {1e9 * opt['theta_y']:.4g} | "
    assert row + f"{pct:.1f} % |" in text
    # the "after" scan is the predicted optimized error: the measured row must equal the prediction
    assert f"| optimized (after) | {1e9 * m['optimized']['rms']['x']:.4g} | " in text
    assert f"{pct:.1f} % |" in text.split("optimized (after)")[1].splitlines()[0]
    assert "| optimized | stable | 0 |" in text
    f0 = res["filters"]["optimized"]["axes"]["x"][0]
    assert f"| optimized | x | {f0['f_hz']:.4g} | {f0['zeta']:.3g} | {f0['rho1']:.6g} |" in text


def _share(img: np.ndarray, rgb: tuple[int, int, int], tol: float = 0.06) -> int:
    """Pixels within ``tol`` (0-1 per channel) of ``rgb``."""
    return int(np.sum(np.all(np.abs(img[:, :, :3] - np.asarray(rgb) / 255.0) < tol, axis=2)))


def _check_png(path, colors: tuple[str, ...], absent: tuple[str, ...] = ()) -> None:
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    assert img[:, :, :3].std() > 0.05, f"{path.name} is blank"
    dark = np.all(img[:, :, :3] < 0.3, axis=2)
    assert dark.mean(axis=1).max() > 0.3, f"{path.name}: no horizontal axis line drawn"
    assert dark.mean(axis=0).max() > 0.15, f"{path.name}: no vertical axis line drawn"
    for name in colors:
        assert _share(img, COLORS[name]) > 40, f"{path.name}: no {name} curve"
    for name in absent:
        assert _share(img, COLORS[name]) < 5, f"{path.name}: unexpected {name} pixels"


def test_report_figures_draw_the_expected_curves(report):
    written, _, _ = report
    _check_png(written["fig08_inverse_disturbance"], ("measured", "resonance"))
    _check_png(written["fig09_sensitivity"], ("without", "initial", "optimized", "bound_vu"))
    _check_png(written["fig10_nyquist"], ("without", "initial", "optimized"))
    _check_png(written["fig11_eigenvalue_loci"], ("without", "initial", "optimized"))
    _check_png(written["fig12_time_errors"], ("before", "after"))
    _check_png(written["fig13_cas"], ("before", "initial", "after"))


def test_design_report_flag_and_report_command(tmp_path, example):
    frd, spectra = example
    frd.save(tmp_path / "frd.npz")
    spectra.save(tmp_path / "spectra.npz")
    (tmp_path / "design.toml").write_text(EXAMPLE_CONFIG)
    common = ["--frd", str(tmp_path / "frd.npz"), "--spectra", str(tmp_path / "spectra.npz")]
    assert (
        main(
            [
                "design",
                *common,
                "--config",
                str(tmp_path / "design.toml"),
                "--out",
                str(tmp_path / "r.json"),
                "--quiet",
                "--report",
                str(tmp_path / "rep"),
            ]
        )
        == 0
    )
    names = sorted(p.name for p in (tmp_path / "rep").iterdir())
    assert names == [
        "fig08_inverse_disturbance.png",
        "fig09_sensitivity.png",
        "fig10_nyquist.png",
        "fig11_eigenvalue_loci.png",
        "fig12_time_errors.png",
        "fig13_cas.png",
        "report.md",
        "report.rrd",
    ]
    _check_png(tmp_path / "rep" / "fig12_time_errors.png", ("before",), absent=("after",))  # no --after scan
    res = json.loads((tmp_path / "r.json").read_text())
    _, gamma = read_rrd(tmp_path / "rep" / "report.rrd")["/design/gamma"].scalars(paths.ITERATION)
    np.testing.assert_allclose(gamma, [it["gamma"] for it in res["iterations"]])
    # the report command on the result alone: Table I and gamma, no curves
    assert main(["report", "--design", str(tmp_path / "r.json"), "--out", str(tmp_path / "only")]) == 0
    assert sorted(p.name for p in (tmp_path / "only").iterdir()) == ["report.md", "report.rrd"]
    for path in (tmp_path / "rep" / "report.rrd", tmp_path / "only" / "report.rrd"):
        ok, text = verify(path)
        assert ok, text


def test_bad_report_and_record_input_is_refused(tmp_path, capsys, example):
    spectra = example[1]
    spectra.save(tmp_path / "s.npz")
    (tmp_path / "bad.json").write_text("{")
    (tmp_path / "other.json").write_text('{"format": "stagehil.filterbank/1"}')
    assert main(["report", "--design", str(tmp_path / "bad.json"), "--out", str(tmp_path / "o")]) == 2
    assert f"--design {tmp_path / 'bad.json'}: not JSON" in capsys.readouterr().err
    assert main(["report", "--design", str(tmp_path / "other.json"), "--out", str(tmp_path / "o")]) == 2
    assert "design format is 'stagehil.filterbank/1', expected 'stagehil.design/1'" in capsys.readouterr().err
    assert (
        main(
            [
                "report",
                "--design",
                str(tmp_path / "bad.json"),
                "--after",
                str(tmp_path / "s.npz"),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )
    assert "--after needs --spectra" in capsys.readouterr().err
    os.symlink(tmp_path / "elsewhere", tmp_path / "link")
    assert main(["report", "--design", str(tmp_path / "bad.json"), "--out", str(tmp_path / "link")]) == 2
    assert "is a symbolic link" in capsys.readouterr().err
    from stagehil.viz.cli import next_free_recording

    (tmp_path / "old.rrd").write_bytes(b"kept")  # a restarted recorder never overwrites: next free name
    (tmp_path / "old-2.rrd").write_bytes(b"kept too")
    assert next_free_recording(tmp_path / "old.rrd") == tmp_path / "old-3.rrd"
    assert next_free_recording(tmp_path / "new.rrd") == tmp_path / "new.rrd"
    assert (tmp_path / "old.rrd").read_bytes() == b"kept"
    assert main(["viz", "record", "--stage", "s1", "--out", str(tmp_path / "run.txt")]) == 2
    assert "a recording is written as .rrd" in capsys.readouterr().err
    assert main(["viz", "record", "--stage", "a/b", "--out", str(tmp_path / "run.rrd")]) == 2
    assert "invalid stage id" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / "elsewhere").exists()


def test_rerun_analytics_are_off_for_this_process_and_the_cli():
    assert "FORCE_RERUN_ANALYTICS" not in os.environ and os.environ["CI"]
    env = cli_env()
    assert env["CI"] and env["TELEMETRY_ENABLED"] == "false" and "FORCE_RERUN_ANALYTICS" not in env


def test_report_replaces_planted_symlinks_instead_of_following_them(tmp_path, report):
    _, res, _ = report
    (tmp_path / "r.json").write_text(json.dumps(res))
    out = tmp_path / "rep"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for name in ("report.md", "report.rrd"):
        os.symlink(victim, out / name)
    assert main(["report", "--design", str(tmp_path / "r.json"), "--out", str(out)]) == 0
    assert victim.read_text() == "precious"
    assert not (out / "report.md").is_symlink() and "Table I" in (out / "report.md").read_text()
    assert sorted(p.name for p in out.iterdir()) == ["report.md", "report.rrd"]  # no temporary left


def test_report_overlays_the_exact_stage_open_loop(tmp_path):
    from stagehil.frd import FRD
    from stagehil.stage.controller import design_controller
    from stagehil.stage.model import load_stage_params, sampled_open_loop

    params = load_stage_params()
    f = np.logspace(0, 3, 60)
    G6 = sampled_open_loop(params, f, 5000.0, design_controller(params, 5000.0))
    idx = [AXES.index("x"), AXES.index("z")]
    measured = G6[:, idx][:, :, idx] * 1.05  # a "measurement" 5 % off the truth
    FRD(f, measured, ("x", "z"), ("x", "z")).save(tmp_path / "frd.npz")
    empty = {"format": "stagehil.filterbank/1", "axes": {}}
    metrics = {"fro_integral": 1.0, "fro_max": 1.0, "rms": {"x": 1e-9, "z": 2e-9}}
    result = {
        "format": "stagehil.design/1",
        "status": "converged",
        "message": "",
        "axes": ["x", "z"],
        "objective": "frobenius",
        "filters": {"initial": empty, "optimized": empty},
        "metrics": {k: metrics for k in ("without", "initial", "optimized")},
        "iterations": [{"k": 0, "gamma": 1.0}],
        "stability": {},
    }
    (tmp_path / "r.json").write_text(json.dumps(result))
    args = [
        "report",
        "--design",
        str(tmp_path / "r.json"),
        "--frd",
        str(tmp_path / "frd.npz"),
        "--stage-rate",
        "5000",
        "--out",
        str(tmp_path / "rep"),
    ]
    assert main(args) == 0
    ents = read_rrd(tmp_path / "rep" / "report.rrd")
    for i, y in enumerate(("x", "z")):
        for j, u in enumerate(("x", "z")):
            _, exact = ents[f"/frd/{y}/{u}/exact_magnitude_db"].scalars(paths.LOG_FREQUENCY)
            _, mag = ents[f"/frd/{y}/{u}/magnitude_db"].scalars(paths.LOG_FREQUENCY)
            np.testing.assert_allclose(
                exact, 20 * np.log10(np.abs(G6[:, idx[i], idx[j]])), rtol=1e-9, atol=1e-9
            )
            np.testing.assert_allclose(mag - exact, 20 * np.log10(1.05), rtol=1e-9)
    assert main([*args[:-1], str(tmp_path / "rep2"), "--stage-rate", "-1"]) == 2


def test_time_series_rebuilds_a_scan_window_from_its_spectra():
    from stagehil.measure.spectra import design_grid, window_spectrum
    from stagehil.spectra import Spectra
    from stagehil.viz.analysis import time_series

    rate, T = 5000.0, 0.5
    t = np.arange(round(rate * T)) / rate
    x = 3e-7 * np.sin(2 * np.pi * 8.0 * t + 0.3) + 1e-7 * np.cos(2 * np.pi * 12.5 * t)  # in band
    f = design_grid()
    E = window_spectrum(x, rate, f)
    spectra = Spectra(f, E[:, None, None].copy(), ("x",), ("r1",))
    tt, e = time_series(spectra, window_s=T, samples=t.size)
    np.testing.assert_allclose(tt, t, atol=1e-12)
    r = e[:, 0, 0]
    assert (r @ x) / (x @ x) == pytest.approx(1.0, abs=0.02)  # the scale of the line amplitudes
    # what is left: the window's leakage outside 1-20 Hz (Gibbs ripple at the window's ends)
    assert np.sqrt(np.mean((r - x) ** 2)) < 0.08 * np.sqrt(np.mean(x**2))


def test_grpc_server_refuses_a_taken_port():
    import socket

    from stagehil.viz.recorder import start_grpc_server

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(OSError, match=r"cannot serve on 127\.0\.0\.1:\d+"):
            start_grpc_server(taken.getsockname()[1])


def test_report_refuses_inputs_that_do_not_fit_the_design(tmp_path, capsys, designed, report):
    frd, spectra, _, _ = designed
    _, res, _ = report
    (tmp_path / "r.json").write_text(json.dumps(res))
    frd.select(["x"]).save(tmp_path / "frd_x.npz")
    spectra.save(tmp_path / "s.npz")
    spectra.band((1.0, 10.0)).save(tmp_path / "short.npz")
    base = ["report", "--design", str(tmp_path / "r.json"), "--out", str(tmp_path / "o")]
    assert main([*base, "--frd", str(tmp_path / "frd_x.npz")]) == 2
    assert "FRD axes ('x',) differ from the design's axes ('x', 'theta_y')" in capsys.readouterr().err
    assert main([*base, "--spectra", str(tmp_path / "s.npz"), "--after", str(tmp_path / "short.npz")]) == 2
    assert "must have the outputs and grid of" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything is written


def test_the_rerun_cli_started_by_the_product_writes_no_analytics(tmp_path):
    import subprocess

    from stagehil.viz.rrd import rerun_cli

    out = tmp_path / "r.rrd"
    write_rrd(out, [])

    def run(env: dict, home) -> list:
        env = {
            **env,
            **{k: str(home / k.lower()) for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME")},
        }
        subprocess.run(
            [str(rerun_cli()), "rrd", "verify", str(out)],
            env=env,
            check=True,
            capture_output=True,
            stdin=subprocess.DEVNULL,
            timeout=60,
        )
        return sorted(p.relative_to(home) for p in home.rglob("*") if p.is_file())

    assert run(cli_env(), tmp_path / "product") == []
    # control: the same CLI with analytics left on records its usage (here into the temporary home;
    # a fresh home is a first session, in which rerun sends nothing, so the control sends nothing)
    plain = {k: v for k, v in os.environ.items() if k not in ("CI", "TELEMETRY_ENABLED")}
    assert any("analytics" in str(p) for p in run(plain, tmp_path / "plain"))
