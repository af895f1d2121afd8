"""The whole loop through the REST service: a real stage and its measurement service (separate
processes, Zenoh on loopback) and ``stagehil api serve`` connected to them. Over HTTP: list
them, measure the FRD and the spectra, design, deploy the design to the stage, scan again and see
the measured improvement; the stage's own refusal (an experiment running) and an uncertified
design are refused with 409; so is a result whose bank is not the one its certificate certifies."""

from __future__ import annotations

import time
import tomllib

import httpx
import numpy as np
import pytest
from api_helpers import read_events, start_api, stop_api, upload, wait_state
from certified_designs import model_design, scaled, with_added_axis
from stagehil.api.store import Store, new_id
from stagehil.design.metrics import fro_integral, scaling
from stagehil.examples import EXAMPLE_CONFIG, example_data
from stagehil.filters import FilterBank
from stagehil.frd import FRD
from stagehil.spectra import Spectra
from zenoh_helpers import start_listening, stop_all

pytestmark = pytest.mark.slow
STAGE = "api1"
MEASURE_TIMEOUT_S = 600.0


def _stage_entry(client: httpx.Client, timeout: float = 60.0) -> dict:
    """The ``GET /stages`` entry of STAGE once the stage and its measurement service answer."""
    deadline = time.monotonic() + timeout
    while True:
        entries = {e["id"]: e for e in client.get("/stages").json()}
        entry = entries.get(STAGE)
        if entry and entry["stage"]["status"] and entry["measurement"]["status"]:
            return entry
        assert time.monotonic() < deadline, f"stage {STAGE} not listed with status: {entries}"
        time.sleep(0.3)


def _measure(client: httpx.Client, body: dict) -> tuple[dict, dict]:
    r = client.post(f"/stages/{STAGE}/measurements", json=body)
    assert r.status_code == 202, r.text
    job = wait_state(
        client, f"/stages/{STAGE}/measurements/{r.json()['id']}", ("done", "failed"), MEASURE_TIMEOUT_S
    )
    assert job["state"] == "done", job
    return job, client.get(f"/datasets/{job['dataset']}").json()


def _spectra(client: httpx.Client, dataset: dict, tmp_path) -> Spectra:
    """Download a spectra dataset and read it with the library."""
    r = client.get(f"/datasets/{dataset['id']}/file")
    assert r.status_code == 200
    path = tmp_path / f"{dataset['id']}.npz"
    path.write_bytes(r.content)
    return Spectra.load(path)


def test_measure_design_deploy_and_scan_again_through_the_api(tmp_path):
    procs = []
    try:
        stage, p_stage = start_listening(
            lambda p: ["stage", "run", "--id", STAGE, "--listen", f"tcp/127.0.0.1:{p}"],
            tmp_path / "stage.log",
        )
        procs.append(stage)
        stage_ep = f"tcp/127.0.0.1:{p_stage}"
        measure, p_measure = start_listening(
            lambda p: [
                "measure", "serve", "--stage", STAGE, "--data", str(tmp_path / "measure-data"),
                "--listen", f"tcp/127.0.0.1:{p}", "--connect", stage_ep,
            ],
            tmp_path / "measure.log",
        )  # fmt: skip
        procs.append(measure)
        api, port = start_api(
            tmp_path / "data",
            tmp_path / "api.log",
            args=["--workers", "1", "--connect", stage_ep, "--connect", f"tcp/127.0.0.1:{p_measure}"],
        )
        procs.append(api)
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)

        entry = _stage_entry(client)
        assert entry["stage"]["alive"] and entry["stage"]["status"]["state"] == "idle"
        assert entry["stage"]["status"]["filter"] is None
        assert entry["measurement"]["alive"] and entry["measurement"]["status"]["stage"] == STAGE
        assert client.post("/stages/nobody/measurements", json={"kind": "frd"}).status_code == 404

        # the FRD; while its experiments run the stage refuses filters, and its words come through
        r = client.post(f"/stages/{STAGE}/measurements", json={"kind": "frd"})
        assert r.status_code == 202, r.text
        frd_url = f"/stages/{STAGE}/measurements/{r.json()['id']}"
        # (the six experiments are queued one after the other: a request between two of them is
        # installed, clearing nothing; ask until one meets an experiment)
        refusals = []
        while not refusals and client.get(frd_url).json()["state"] in ("queued", "running"):
            r = client.post(f"/stages/{STAGE}/filter", json={"clear": True})
            assert r.status_code in (200, 409), r.text
            if r.status_code == 409:
                refusals.append(r.json()["detail"])
        assert refusals, "no filter request met a running experiment"
        detail = refusals[0]
        assert detail.startswith("filter refused: experiment ") and detail.endswith(
            "; install filters between experiments"
        ), detail
        frd_job = wait_state(client, frd_url, ("done", "failed"), MEASURE_TIMEOUT_S)
        assert frd_job["state"] == "done", frd_job
        frd_ds = client.get(f"/datasets/{frd_job['dataset']}").json()
        assert (frd_ds["kind"], frd_ds["stage"], frd_ds["origin"]) == (
            "frd",
            STAGE,
            {"measurement": frd_job["id"]},
        )
        assert frd_ds["sidecar"]["lines"] == 333 and len(frd_ds["sidecar"]["experiments"]) == 6
        assert frd_ds["grid"]["n_f"] == 333 and frd_job["stage_s"] > 0

        _, scan0 = _measure(client, {"kind": "spectra"})
        assert scan0["sidecar"]["filter"] is None and scan0["regions"] == [f"r{k}" for k in range(1, 9)]
        listed = client.get("/datasets", params={"stage": STAGE}).json()
        assert {d["id"] for d in listed["items"]} == {frd_ds["id"], scan0["id"]}

        config = {
            "axes": {
                a: {"resonances_hz": "auto", "n_resonances": 3} for a in ("x", "z", "theta_x", "theta_y")
            }
        }
        job = client.post(
            "/designs", json={"frd": [frd_ds["id"]], "spectra": scan0["id"], "config": config}
        ).json()
        assert read_events(client, f"/designs/{job['id']}/events", timeout=300)[-1][0] == "done"
        result = client.get(f"/designs/{job['id']}").json()["result"]
        assert result["stability"]["optimized"]["verdict"] == "stable", result["stability"]["optimized"]
        bank = FilterBank.from_json(result["filters"]["optimized"])
        assert result["provenance"]["stages"] == [STAGE]  # from the measured datasets' sidecars

        deployed = client.post(f"/stages/{STAGE}/filter", json={"design": job["id"], "which": "optimized"})
        assert deployed.status_code == 200, deployed.text
        assert FilterBank.from_json(deployed.json()["filter"]) == bank
        status = _stage_entry(client)["stage"]["status"]
        assert FilterBank.from_json(status["filter"]) == bank
        assert status["design"]["provenance"] == result["provenance"] and not status["design"]["forced"]

        _, scan1 = _measure(client, {"kind": "spectra", "design": job["id"]})
        assert FilterBank.from_json(scan1["sidecar"]["filter"]) == bank
        before, after = _spectra(client, scan0, tmp_path), _spectra(client, scan1, tmp_path)
        w = scaling(before.spectra, "rms")
        measured = np.sqrt(fro_integral(after.spectra, w) / fro_integral(before.spectra, w))
        predicted = np.sqrt(
            result["metrics"]["optimized"]["fro_integral"] / result["metrics"]["without"]["fro_integral"]
        )
        print(
            f"normalized Frobenius figure: measured {100 * measured:.1f} %, predicted {100 * predicted:.1f} %"
        )
        assert measured < 0.97  # the prediction is ~0.89 (printed above)

        # an uncertified design is refused by the service before the stage sees it
        ex_frd, ex_spectra = example_data()
        keep = (ex_frd.freq_hz >= 0.9) & (ex_frd.freq_hz <= 60.0)
        FRD(ex_frd.freq_hz[keep], ex_frd.response[keep], ex_frd.outputs, ex_frd.inputs).save(
            tmp_path / "short.npz"
        )
        ex_spectra.save(tmp_path / "ex-spectra.npz")
        ids = [upload(client, tmp_path / n).json()["id"] for n in ("short.npz", "ex-spectra.npz")]
        bad = client.post(
            "/designs", json={"frd": [ids[0]], "spectra": ids[1], "config": tomllib.loads(EXAMPLE_CONFIG)}
        ).json()
        assert wait_state(client, f"/designs/{bad['id']}", ("done", "failed"))["state"] == "done"
        for which in ("optimized", "initial"):
            r = client.post(f"/stages/{STAGE}/filter", json={"design": bad["id"], "which": which})
            assert r.status_code == 409, r.text
            assert f"the {which} filters' certificate is 'inconclusive', not 'stable'" in r.json()["detail"]
        r = client.post(f"/stages/{STAGE}/measurements", json={"kind": "spectra", "design": bad["id"]})
        assert r.status_code == 409
        assert FilterBank.from_json(_stage_entry(client)["stage"]["status"]["filter"]) == bank  # untouched

        cleared = client.post(f"/stages/{STAGE}/filter", json={"clear": True})
        assert cleared.status_code == 200 and cleared.json()["filter"] is None
        url = f"/stages/{STAGE}/deployments"  # what reached the stage, oldest first
        total = client.get(url).json()["total"]
        history = client.get(url, params={"offset": max(0, total - 3)}).json()["items"]
        assert [(d["ok"], d["clear"], d["design"]) for d in history[-2:]] == [
            (True, False, job["id"]),
            (True, True, None),
        ]
        assert (
            history[-3]["ok"] is False and history[-3]["error"] == detail
        )  # the refusal, as the stage said it
        assert FilterBank.from_json(history[-2]["filter"]) == bank
        client.close()
    finally:
        if procs[2:]:
            stop_api(procs[2])
        stop_all(procs[:2][::-1])


def _stored_design(store: Store, result: dict) -> str:
    """A finished design job holding ``result`` in the service's catalog (as if edited there)."""
    job_id = new_id("design")
    request = {"frd": ["ds-0000000000000000"], "spectra": "ds-0000000000000001", "config": {}}
    store.add_job(job_id, "design", request)
    assert store.start_job(job_id)
    assert store.finish_job(job_id, "done", result=result, engine_s=0.1)
    return job_id


def test_the_api_refuses_a_bank_its_certificate_does_not_certify(tmp_path):
    """Issue 12's forgeries of a genuine result in the service's catalog: ``rho`` scaled x0.5, x2,
    x10 and a bank added on an axis the design did not certify are refused with 409 by the deploy,
    the filter export and a measurement, before the stage sees them; the untouched result and its
    initial bank (through ``with_bank_installed``) are installed on a real stage."""
    stage_id = "api2"
    design = model_design(5000.0)
    two_axes = model_design(5000.0, axes=("x", "y"), resonances={"x": (5.7,)})
    store = Store(tmp_path / "data")
    genuine = _stored_design(store, design)
    forged = {
        f"{which} x{factor}": (which, _stored_design(store, scaled(design, which, factor)))
        for which in ("optimized", "initial")
        for factor in (0.5, 2.0, 10.0)
    }
    added = _stored_design(store, with_added_axis(two_axes, "optimized", "z"))
    store.close()
    procs = []
    try:
        stage, p_stage = start_listening(
            lambda p: ["stage", "run", "--id", stage_id, "--listen", f"tcp/127.0.0.1:{p}"],
            tmp_path / "stage.log",
        )
        procs.append(stage)
        api, port = start_api(
            tmp_path / "data", tmp_path / "api.log", args=["--connect", f"tcp/127.0.0.1:{p_stage}"]
        )
        procs.append(api)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as client:
            deadline = time.monotonic() + 60
            while (
                not {e["id"]: e for e in client.get("/stages").json()}.get(stage_id, {})
                .get("stage", {})
                .get("alive")
            ):
                assert time.monotonic() < deadline, "the stage is not listed alive"
                time.sleep(0.3)
            url = f"/stages/{stage_id}/filter"
            for name, (which, job_id) in forged.items():
                r = client.post(url, json={"design": job_id, "which": which, "force": True})
                assert r.status_code == 409, (name, r.text)
                assert (
                    f"the {which} filters are not the ones their certificate certifies: its digest"
                    in (r.json()["detail"])
                ), name
                r = client.get(f"/designs/{job_id}/filter", params={"which": which})
                assert r.status_code == 409 and "not the ones their certificate" in r.json()["detail"], name
                r = client.post(
                    f"/stages/{stage_id}/measurements",
                    json={"kind": "spectra", "design": job_id, "which": which},
                )
                assert r.status_code == 409 and "not the ones their certificate" in r.json()["detail"], name
            r = client.post(url, json={"design": added, "which": "optimized", "force": True})
            assert (
                r.status_code == 409
                and "filters on axis 'z', which the certificate does not cover" in (r.json()["detail"])
            )
            assert client.get(f"/stages/{stage_id}/deployments").json()["total"] == 0  # none reached it

            for which in ("optimized", "initial"):
                r = client.post(url, json={"design": genuine, "which": which})
                assert r.status_code == 200, r.text
                bank = FilterBank.from_json(design["filters"][which])
                assert FilterBank.from_json(r.json()["filter"]) == bank
            assert client.post(url, json={"clear": True}).status_code == 200
    finally:
        if procs[1:]:
            stop_api(procs[1])
        stop_all(procs[:1])
