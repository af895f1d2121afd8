"""The REST service as a real server (``stagehil api serve``: uvicorn on a loopback port, SQLite in a
temporary data directory, design jobs in worker processes), called over HTTP: uploads, design
jobs against an in-process run of the same engine, filter exports against the library's own
discretization, cancellation, refusals, path safety, the OpenAPI contract (schemathesis), and a
SIGKILL in the middle of a design job."""

from __future__ import annotations

import hashlib
import os
import signal
import time
import tomllib

import httpx
import numpy as np
import pytest
import schemathesis
from api_helpers import kill_group, read_events, start_api, stop_api, upload, wait_state
from hypothesis import HealthCheck, settings
from schemathesis.checks import negative_data_rejection, positive_data_acceptance
from stagehil.axes import AXES
from stagehil.design.config import config_from_dict
from stagehil.design.engine import design
from stagehil.discrete import discretize
from stagehil.examples import EXAMPLE_CONFIG, example_data, six_dof_data
from stagehil.filters import FilterBank
from stagehil.frd import FRD
from stagehil.spectra import Spectra

pytestmark = pytest.mark.slow
TOKEN = "test-token-7f3a"
UPLOAD_LIMIT = 4 << 20
EXAMPLE_TABLES = tomllib.loads(EXAMPLE_CONFIG)
# ~50 CCP iterations of ~0.1 s on the 6-DOF data: long enough to cancel or kill mid-run
SLOW_TABLES = {
    "design": {"objective": "row-l1", "v_u": 3.0, "tolerance": 1.0000001, "max_iterations": 400},
    "axes": {a: {"resonances_hz": "auto", "n_resonances": 5} for a in AXES},
}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The 2-DOF example (npz, and the spectra also as CSV and the FRD as .mat), the 6-DOF case,
    and a truncated FRD whose certificate cannot be conclusive."""
    root = tmp_path_factory.mktemp("files")
    frd, spectra = example_data()
    frd.save(root / "frd.npz")
    frd.save(root / "frd.mat")
    spectra.save(root / "spectra.npz")
    spectra.save(root / "spectra.csv")
    keep = (frd.freq_hz >= 0.9) & (frd.freq_hz <= 60.0)  # |T| not << 1 at the top: inconclusive
    FRD(frd.freq_hz[keep], frd.response[keep], frd.outputs, frd.inputs).save(root / "frd-short.npz")
    frd6, spectra6 = six_dof_data()
    frd6.save(root / "frd6.npz")
    spectra6.save(root / "spectra6.npz")
    return root, frd, spectra


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    env = {"STAGEHIL_API_TOKEN": TOKEN, "STAGEHIL_API_MAX_UPLOAD_BYTES": str(UPLOAD_LIMIT)}
    proc, port = start_api(root / "data", root / "api.log", env=env, args=["--workers", "2"])
    client = httpx.Client(
        base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60
    )
    try:
        yield client, root / "data"
    finally:
        client.close()
        stop_api(proc)


@pytest.fixture(scope="module")
def datasets(api, files):
    client, _ = api
    root, _, _ = files
    out = {}
    for name in (
        "frd.npz",
        "frd.mat",
        "spectra.npz",
        "spectra.csv",
        "frd-short.npz",
        "frd6.npz",
        "spectra6.npz",
    ):
        r = upload(client, root / name)
        assert r.status_code == 201, r.text
        out[name] = r.json()
    return out


@pytest.fixture(scope="module")
def done_design(api, datasets):
    client, _ = api
    body = {
        "frd": [datasets["frd.npz"]["id"]],
        "spectra": datasets["spectra.npz"]["id"],
        "config": EXAMPLE_TABLES,
    }
    r = client.post("/designs", json=body)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["state"] in ("queued", "running") and job["result"] is None
    events = read_events(client, f"/designs/{job['id']}/events")
    final = client.get(f"/designs/{job['id']}").json()
    return job["id"], events, final


def test_health_and_docs_are_open_every_other_route_needs_the_token(api):
    client, _ = api
    base = str(client.base_url)
    assert httpx.get(f"{base}/health").json()["auth"] is True
    assert "swagger" in httpx.get(f"{base}/docs").text.lower()
    spec = httpx.get(f"{base}/openapi.json").json()
    assert {"/datasets", "/designs/{job_id}/filter", "/stages/{stage_id}/filter"} <= set(spec["paths"])
    cancel = spec["paths"]["/stages/{stage_id}/measurements/{job_id}"]["delete"]  # as DELETE /designs/{id}
    assert cancel["summary"].startswith("Cancel a measurement job")
    assert {"404", "409"} <= set(cancel["responses"])
    missing = httpx.get(f"{base}/datasets")
    assert missing.status_code == 401 and missing.headers["www-authenticate"] == "Bearer"
    assert httpx.get(f"{base}/designs", headers={"Authorization": "Bearer nope"}).status_code == 403
    assert httpx.get(f"{base}/stages", headers={"Authorization": "Basic dTpw"}).status_code == 401
    assert (
        "access-control-allow-origin"
        not in httpx.get(f"{base}/health", headers={"Origin": "http://evil.example"}).headers
    )


def test_uploads_are_detected_described_listed_and_downloaded_as_sent(api, files, datasets):
    client, _ = api
    root, frd, spectra = files
    for name, obj in (("frd.npz", frd), ("frd.mat", frd), ("spectra.npz", spectra), ("spectra.csv", spectra)):
        ds = datasets[name]
        assert ds["kind"] == ("frd" if name.startswith("frd") else "spectra")
        assert ds["filename"] == name and ds["origin"] == {"upload": name} and ds["sidecar"] is None
        assert ds["axes"] == list(obj.outputs)
        assert ds["grid"] == {"n_f": obj.n_f, "f_min_hz": obj.freq_hz[0], "f_max_hz": obj.freq_hz[-1]}
        assert ds["regions"] == (list(spectra.regions) if ds["kind"] == "spectra" else None)
        sent = (root / name).read_bytes()
        got = client.get(f"/datasets/{ds['id']}/file")
        assert got.status_code == 200 and got.content == sent
        assert ds["sha256"] == hashlib.sha256(sent).hexdigest() and ds["size_bytes"] == len(sent)
        assert client.get(f"/datasets/{ds['id']}").json() == ds
    page = client.get("/datasets", params={"kind": "spectra", "limit": 2}).json()
    assert (
        {d["kind"] for d in page["items"]} == {"spectra"} and page["total"] == 3 and len(page["items"]) == 2
    )
    second = client.get("/datasets", params={"kind": "spectra", "limit": 2, "offset": 2}).json()
    assert len(second["items"]) == 1 and second["items"][0]["id"] not in {d["id"] for d in page["items"]}
    assert client.get("/datasets", params={"stage": "nowhere"}).json()["total"] == 0


def test_bad_uploads_are_refused_with_the_readers_message_and_not_listed(api, files, datasets, tmp_path):
    client, data = api
    _, frd, _ = files
    total = client.get("/datasets").json()["total"]
    response = np.array(frd.response)
    response[3, 0, 1] = np.nan
    bad = tmp_path / "bad-frd.npz"
    np.savez(
        bad,
        freq_hz=frd.freq_hz,
        response=response,
        outputs=np.array(frd.outputs),
        inputs=np.array(frd.inputs),
    )
    r = upload(client, bad)
    assert r.status_code == 422
    assert r.json()["detail"].startswith("bad-frd.npz: 'response' is not finite (NaN/Inf) at index (3, 0, 1)")
    neither = tmp_path / "other.npz"
    np.savez(neither, freq_hz=frd.freq_hz, gains=np.ones(3))
    r = upload(client, neither)
    assert r.status_code == 422 and "other.npz: neither an FRD" in r.json()["detail"], r.text
    (tmp_path / "notes.txt").write_text("hello")
    r = upload(client, tmp_path / "notes.txt")
    assert r.status_code == 422 and "unknown format '.txt'" in r.json()["detail"]
    big = tmp_path / "big.npz"
    big.write_bytes(os.urandom(UPLOAD_LIMIT + 1))
    r = upload(client, big)
    assert r.status_code == 413 and "limit" in r.json()["detail"]
    assert client.get("/datasets").json()["total"] == total
    assert not list((data / "tmp").iterdir())  # nothing left behind


def test_a_design_job_streams_to_done_and_equals_the_engine_run_in_process(api, files, done_design):
    client, _ = api
    _, frd, spectra = files
    _, events, job = done_design
    assert job["state"] == "done" and job["error"] is None, job
    names = [e for e, _ in events]
    assert names[-1] == "done" and "progress" in names
    progress = [d for e, d in events if e == "progress"]
    result = job["result"]
    assert result["format"] == "stagehil.design/1" and result["status"] == "converged"
    # the stream carries every accepted iterate, in order, as the result lists them
    assert [p["iteration"] for p in progress] == [it["k"] for it in result["iterations"][1:]]
    np.testing.assert_allclose(
        [p["gamma"] for p in progress], [it["gamma"] for it in result["iterations"][1:]]
    )
    assert job["iterations"] == len(progress) and job["progress"]["iteration"] == progress[-1]["iteration"]
    assert job["id"] in {j["id"] for j in client.get("/designs", params={"limit": 500}).json()["items"]}
    resumed = read_events(client, f"/designs/{job['id']}/events", headers={"Last-Event-ID": "2"})
    assert [d["iteration"] for e, d in resumed if e == "progress"] == [p["iteration"] for p in progress[3:]]
    # a second code path: the same engine called in this process on the same data
    local = design([frd], spectra, config_from_dict(EXAMPLE_TABLES)).to_json()
    for which in ("initial", "optimized"):
        a = FilterBank.from_json(result["filters"][which])
        b = FilterBank.from_json(local["filters"][which])
        for axis in a.filters:
            np.testing.assert_allclose(a.rho(axis), b.rho(axis), rtol=1e-6, atol=1e-12)
        assert result["stability"][which]["verdict"] == local["stability"][which]["verdict"] == "stable"
    assert result["metrics"]["optimized"]["fro_integral"] == pytest.approx(
        local["metrics"]["optimized"]["fro_integral"], rel=1e-6
    )
    assert 0 < job["engine_s"] == result["elapsed_s"]
    assert (
        result["provenance"]["stages"] == [] and result["provenance"]["spectra"]["stage"] is None
    )  # uploads


def test_each_filter_format_equals_the_librarys_export(api, done_design):
    client, _ = api
    job_id, _, job = done_design
    bank = FilterBank.from_json(job["result"]["filters"]["optimized"])
    url = f"/designs/{job_id}/filter"
    assert FilterBank.from_json(client.get(url).json()) == bank
    initial = client.get(url, params={"which": "initial"}).json()
    assert FilterBank.from_json(initial) == FilterBank.from_json(job["result"]["filters"]["initial"])
    expected = discretize(bank, 5000.0)
    sos = client.get(url, params={"format": "sos", "rate_hz": 5000}).json()
    assert sos["format"] == "stagehil.discrete_filterbank/1" and sos["sample_rate_hz"] == 5000.0
    for axis, rows in expected.to_json()["axes"].items():
        np.testing.assert_array_equal(np.array(sos["axes"][axis]), np.array(rows))
    header = client.get(url, params={"format": "c-header", "rate_hz": 5000})
    assert header.headers["content-type"].startswith("text/x-c") and header.text == expected.c_header()
    r = client.get(url, params={"format": "sos"})
    assert r.status_code == 422 and "needs rate_hz" in r.json()["detail"]
    r = client.get(url, params={"format": "sos", "rate_hz": 10})  # Nyquist 5 Hz < resonances
    assert r.status_code == 422 and "Nyquist" in r.json()["detail"]


def test_bad_design_requests_name_the_field(api, datasets):
    client, _ = api
    frd, spectra = datasets["frd.npz"]["id"], datasets["spectra.npz"]["id"]
    bad_config = {"design": {"tolerance": 0.9}, "axes": EXAMPLE_TABLES["axes"]}
    r = client.post("/designs", json={"frd": [frd], "spectra": spectra, "config": bad_config})
    assert r.status_code == 422 and r.json()["detail"].startswith("config: design.tolerance must be > 1"), (
        r.text
    )
    r = client.post("/designs", json={"frd": [spectra], "spectra": spectra, "config": EXAMPLE_TABLES})
    assert r.status_code == 422 and r.json()["detail"] == f"frd[0]: dataset {spectra} is spectra, not frd"
    r = client.post(
        "/designs", json={"frd": [frd], "spectra": "ds-0123456789abcdef", "config": EXAMPLE_TABLES}
    )
    assert r.status_code == 422 and "spectra: no dataset ds-0123456789abcdef" in r.json()["detail"]
    r = client.post(
        "/designs", json={"frd": [frd], "spectra": spectra, "config": {"axes": {"x": {"zeta": "a"}}}}
    )
    assert r.status_code == 422 and isinstance(r.json()["detail"], list)  # shape errors list every field


def test_several_frds_make_a_robust_design_as_in_process(api, files, datasets):
    client, _ = api
    _, frd, spectra = files
    frds = [datasets["frd.npz"]["id"], datasets["frd.mat"]["id"]]
    job = client.post(
        "/designs", json={"frd": frds, "spectra": datasets["spectra.csv"]["id"], "config": EXAMPLE_TABLES}
    ).json()
    job = wait_state(client, f"/designs/{job['id']}", ("done", "failed"))
    assert job["state"] == "done" and job["frd"] == frds, job
    local = design([frd, frd], spectra, config_from_dict(EXAMPLE_TABLES)).to_json()
    assert job["result"]["status"] == local["status"]
    assert job["result"]["metrics"]["optimized"]["fro_integral"] == pytest.approx(
        local["metrics"]["optimized"]["fro_integral"], rel=1e-6
    )


def test_a_design_refused_by_the_design_input_bounds_fails_naming_the_file(api, files, datasets, tmp_path):
    client, _ = api
    _, _, spectra = files
    values = np.array(spectra.spectra)
    values[:, :, 0] = 0.0
    Spectra(spectra.freq_hz, values, spectra.outputs, spectra.regions).save(tmp_path / "zero-r1.npz")
    zero = upload(client, tmp_path / "zero-r1.npz").json()["id"]
    job = client.post(
        "/designs", json={"frd": [datasets["frd.npz"]["id"]], "spectra": zero, "config": EXAMPLE_TABLES}
    ).json()
    job = wait_state(client, f"/designs/{job['id']}", ("done", "failed"))
    assert job["state"] == "failed" and job["result"] is None
    assert job["error"] == (
        f"{zero} (zero-r1.npz): 'spectra' is zero for region 'r1' (index 0) on every output and line: "
        "no error measured in that region"
    )


def test_an_uncertified_design_is_done_but_its_filters_are_refused_409(api, datasets):
    client, _ = api
    body = {
        "frd": [datasets["frd-short.npz"]["id"]],
        "spectra": datasets["spectra.npz"]["id"],
        "config": EXAMPLE_TABLES,
    }
    job = client.post("/designs", json=body).json()
    job = wait_state(client, f"/designs/{job['id']}", ("done", "failed"))
    assert job["result"]["stability"]["optimized"]["verdict"] == "inconclusive"
    for fmt in ("json", "sos", "c-header"):
        r = client.get(f"/designs/{job['id']}/filter", params={"format": fmt, "rate_hz": 5000})
        assert r.status_code == 409, r.text
        assert "certificate is 'inconclusive', not 'stable'" in r.json()["detail"]


def test_delete_cancels_a_running_job_within_one_iteration(api, datasets):
    client, _ = api
    body = {
        "frd": [datasets["frd6.npz"]["id"]],
        "spectra": datasets["spectra6.npz"]["id"],
        "config": SLOW_TABLES,
    }
    job = client.post("/designs", json=body).json()
    deadline = time.monotonic() + 120
    while (seen := client.get(f"/designs/{job['id']}").json())["iterations"] < 2:
        assert seen["state"] in ("queued", "running") and time.monotonic() < deadline, seen
        time.sleep(0.02)
    r = client.delete(f"/designs/{job['id']}")
    assert r.status_code == 200 and r.json()["cancel_requested"] is True
    at_cancel = r.json()["iterations"]
    final = wait_state(client, f"/designs/{job['id']}", ("done", "failed", "cancelled"))
    assert (
        final["state"] == "cancelled" and final["error"] == "cancelled by request" and final["result"] is None
    )
    assert final["iterations"] <= at_cancel + 1  # the iterate in flight at most
    assert client.get(f"/designs/{job['id']}/filter").status_code == 409
    assert client.delete("/designs/dj-0123456789abcdef").status_code == 404


def test_path_parameters_never_reach_the_filesystem_unchecked(api, datasets, tmp_path):
    client, data = api
    secret = tmp_path / "secret.txt"
    secret.write_text("do not serve")
    for path in (
        "/datasets/..%2F..%2Fcatalog.sqlite3",
        "/datasets/ds-..%2F..%2Fx/file",
        "/datasets/DS-1/file",
    ):
        assert client.get(path).status_code in (404, 422), path
    assert client.get("/datasets/ds-0123456789abcdef/file").status_code == 404
    # a planted symbolic link in place of a stored file is not followed
    victim = datasets["frd-short.npz"]
    stored = data / "datasets" / f"{victim['id']}.npz"
    stored.unlink()
    stored.symlink_to(secret)
    r = client.get(f"/datasets/{victim['id']}/file")
    assert r.status_code == 404 and "do not serve" not in r.text
    body = {"frd": [victim["id"]], "spectra": datasets["spectra.npz"]["id"], "config": EXAMPLE_TABLES}
    r = client.post("/designs", json=body)
    assert r.status_code == 422 and "unreadable" in r.json()["detail"]


@pytest.fixture(scope="module")
def api_schema(api, datasets, done_design):
    client, _ = api
    return schemathesis.openapi.from_url(f"{client.base_url}/openapi.json")


@schemathesis.pytest.from_fixture("api_schema").parametrize()
@settings(max_examples=8, deadline=None, suppress_health_check=list(HealthCheck), database=None)
def test_the_openapi_contract_holds_no_5xx_responses_match_schemas(case, datasets, done_design):
    """schemathesis over every route, a few examples each; every other case with existing ids."""
    known = {"dataset_id": datasets["spectra.npz"]["id"], "job_id": done_design[0]}
    if case.path_parameters and hash(repr(case.query)) % 2 and "measurements/" not in case.path:
        case.path_parameters = {k: known.get(k, v) for k, v in case.path_parameters.items()}
    case.call_and_validate(
        headers={"Authorization": f"Bearer {TOKEN}"},
        # semantic rules (an id must exist, a configuration's bounds) are not in the schema:
        # refusing such schema-valid requests with 404/409/422 is right
        excluded_checks=[positive_data_acceptance, negative_data_rejection],
    )


def test_sigkill_mid_job_then_restart_keeps_results_and_fails_unfinished_jobs(files, tmp_path):
    root, _, _ = files
    data = tmp_path / "data"
    proc, port = start_api(data, tmp_path / "api.log", args=["--workers", "1"])
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
    try:
        ids = {
            name: upload(client, root / name).json()["id"]
            for name in ("frd.npz", "spectra.npz", "frd6.npz", "spectra6.npz")
        }
        quick = client.post(
            "/designs",
            json={"frd": [ids["frd.npz"]], "spectra": ids["spectra.npz"], "config": EXAMPLE_TABLES},
        ).json()
        done = wait_state(client, f"/designs/{quick['id']}", ("done",))
        slow_body = {"frd": [ids["frd6.npz"]], "spectra": ids["spectra6.npz"], "config": SLOW_TABLES}
        running = client.post("/designs", json=slow_body).json()
        queued = client.post("/designs", json=slow_body).json()  # one worker: waits
        deadline = time.monotonic() + 120
        while client.get(f"/designs/{running['id']}").json()["iterations"] < 1:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        assert client.get(f"/designs/{queued['id']}").json()["state"] == "queued"
        os.kill(proc.pid, signal.SIGKILL)  # the server only: its worker is orphaned mid-job
        proc.wait()
    finally:
        client.close()
    # debris of interrupted writes: a temporary file, a dataset file whose row never was, an upload
    (data / "datasets" / ".ds-00000000000000aa.npz.tmp.npz").write_bytes(b"half")
    (data / "datasets" / "ds-00000000000000bb.npz").write_bytes(b"orphan")
    (data / "tmp" / "0123").mkdir()
    try:
        proc2, port2 = start_api(data, tmp_path / "api2.log", args=["--workers", "1"])
        client = httpx.Client(base_url=f"http://127.0.0.1:{port2}", timeout=60)
        try:
            again = client.get(f"/designs/{quick['id']}").json()
            assert again == done  # the finished result, intact
            for job in (running, queued):
                j = client.get(f"/designs/{job['id']}").json()
                assert (j["state"], j["error"], j["result"]) == ("failed", "service restarted", None), j
            before = client.get(f"/designs/{running['id']}").json()["iterations"]
            time.sleep(1.0)  # the orphaned worker must neither write on nor overwrite the verdict
            after = client.get(f"/designs/{running['id']}").json()
            assert after["iterations"] == before and after["state"] == "failed"
            listed = client.get("/datasets").json()
            assert sorted(d["id"] for d in listed["items"]) == sorted(ids.values())
            assert sorted(p.name for p in (data / "datasets").iterdir()) == sorted(
                f"{i}.npz" for i in ids.values()
            )
            assert not list((data / "tmp").iterdir())
            # and the restarted service works
            again = client.post(
                "/designs",
                json={"frd": [ids["frd.npz"]], "spectra": ids["spectra.npz"], "config": EXAMPLE_TABLES},
            ).json()
            assert wait_state(client, f"/designs/{again['id']}", ("done", "failed"))["state"] == "done"
            # a normal stop (SIGTERM) ends a running job at its next iterate, as "service stopped"
            stopped = client.post("/designs", json=slow_body).json()
            while client.get(f"/designs/{stopped['id']}").json()["iterations"] < 1:
                time.sleep(0.02)
        finally:
            client.close()
            stop_api(proc2)
        proc3, port3 = start_api(data, tmp_path / "api3.log", args=["--workers", "1"])
        try:
            j = httpx.get(f"http://127.0.0.1:{port3}/designs/{stopped['id']}", timeout=60).json()
            assert (j["state"], j["error"]) == ("failed", "service stopped"), j
        finally:
            stop_api(proc3)
    finally:
        kill_group(proc)  # the first server's orphaned worker, if still there
