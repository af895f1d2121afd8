"""``/designs``: design jobs (submit, status, server-sent progress, cancel) and filter export."""

from __future__ import annotations

import asyncio
import json
import time
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Header, HTTPException, Query
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import PlainTextResponse, StreamingResponse
from stagehil import formats
from stagehil.api.deps import AUTH_RESPONSES, Limit, Offset, Service, ServiceDep, error, require_token
from stagehil.api.schemas import DesignIn, DesignJobOut, DesignJobPage, DiscreteFilterBankOut, FilterBankOut
from stagehil.api.store import FINAL, ID_PATTERNS, new_id
from stagehil.design.config import ConfigError, config_from_dict

router = APIRouter(
    prefix="/designs", tags=["designs"], dependencies=[Depends(require_token)], responses=AUTH_RESPONSES
)
DesignIdPath = Annotated[str, PathParam(pattern=ID_PATTERNS["design"], description="design job id")]
EVENT_POLL_S = 0.1
SSE_EVENT_SCHEMA = {  # one event (Open API 3.1: the schema of a text/event-stream describes each event)
    "type": "object",
    "properties": {
        "event": {"type": "string", "enum": ["state", "progress", "done", "failed", "cancelled"]},
        "data": {"type": "string", "description": "a JSON object"},
        "id": {"type": "string", "description": "progress events: the iterate's sequence number"},
    },
    "required": ["event", "data"],
}
KEEPALIVE_S = 15.0


def progress_view(row: dict) -> dict:
    """A recorded CCP iterate as the API shows it (``ProgressOut``, the ``progress`` event's data)."""
    return {"iteration": row["k"]} | {k: row[k] for k in ("gamma", "step_s", "rows", "note")}


def public(job: dict, last: dict | None) -> DesignJobOut:
    """The public view of a design job; ``last``: its latest recorded iterate (None before the first)."""
    request = job["request"]
    return DesignJobOut(
        id=job["id"],
        state=job["state"],
        frd=request["frd"],
        spectra=request["spectra"],
        config=request["config"],
        progress=None if last is None else progress_view(last),
        iterations=0 if last is None else last["seq"] + 1,
        error=job["error"],
        cancel_requested=job["cancel"],
        engine_s=job["engine_s"],
        created=job["created"],
        started=job["started"],
        finished=job["finished"],
        result=job["result"],
    )


def load_job(svc: Service, job_id: str, with_result: bool = True) -> dict:
    job = svc.store.get_job(job_id, "design", with_result)
    if job is None:
        raise HTTPException(404, f"no design job {job_id}")
    return job


def job_view(svc: Service, job_id: str) -> DesignJobOut:
    return public(load_job(svc, job_id), svc.store.last_progress(job_id))


def certified_result(svc: Service, job_id: str, which: str) -> dict:
    """The job's ``stagehil.design/1`` result if bank ``which`` is certified ``stable`` and its
    certificate is bound to it (``stagehil.formats.read_design``), else HTTPException 409 saying why."""
    job = load_job(svc, job_id)
    result = job["result"]
    if result is None:
        why = f" ({job['error']})" if job["error"] else ""
        raise HTTPException(409, f"design job {job_id} is {job['state']} and has no result{why}")
    try:
        formats.read_design(result, which)
    except formats.UncertifiedBankError as exc:
        raise HTTPException(409, f"design job {job_id}: {exc}; refused") from None
    return result


@router.post(
    "",
    status_code=202,
    response_model=DesignJobOut,
    summary="Submit a design job",
    responses=error(
        422, "unknown dataset, wrong kind, or an invalid configuration (the message names the key)"
    ),
)
def submit(body: DesignIn, svc: ServiceDep) -> DesignJobOut:
    files = []
    for field, dataset_id, kind in [
        *((f"frd[{i}]", d, "frd") for i, d in enumerate(body.frd)),
        ("spectra", body.spectra, "spectra"),
    ]:
        ds = svc.store.get_dataset(dataset_id)
        if ds is None:
            raise HTTPException(422, f"{field}: no dataset {dataset_id}")
        if ds["kind"] != kind:
            raise HTTPException(422, f"{field}: dataset {dataset_id} is {ds['kind']}, not {kind}")
        try:
            path = svc.store.dataset_path(ds)
        except OSError as exc:
            raise HTTPException(
                422, f"{field}: the file of dataset {dataset_id} is unreadable ({exc})"
            ) from None
        files.append((str(path), f"{dataset_id} ({ds['filename']})"))
    tables = body.config.as_toml_tables()
    try:
        config_from_dict(tables, "config")
    except ConfigError as exc:
        raise HTTPException(422, str(exc)) from None
    job_id = new_id("design")
    request = {"frd": list(body.frd), "spectra": body.spectra, "config": tables}
    svc.store.add_job(job_id, "design", request)
    svc.designs.submit(job_id, files[:-1], files[-1], tables)
    return job_view(svc, job_id)


@router.get("", response_model=DesignJobPage, summary="List design jobs (paged, without results)")
def list_designs(
    svc: ServiceDep,
    limit: Limit = 50,
    offset: Offset = 0,
) -> DesignJobPage:
    jobs, total = svc.store.list_jobs("design", None, limit, offset)
    items = [public(job, svc.store.last_progress(job["id"])) for job in jobs]
    return DesignJobPage(items=items, total=total, limit=limit, offset=offset)


@router.get(
    "/{job_id}",
    response_model=DesignJobOut,
    summary="A design job: state, progress, the stagehil.design/1 result when finished",
    responses=error(404, "no such design job"),
)
def get_design(job_id: DesignIdPath, svc: ServiceDep) -> DesignJobOut:
    return job_view(svc, job_id)


def _event(name: str, data: dict, event_id: int | None = None) -> str:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {name}\ndata: {json.dumps(data, allow_nan=False)}\n\n"


@router.get(
    "/{job_id}/events",
    response_model=None,
    response_class=StreamingResponse,
    summary="Progress as server-sent events",
    description=(
        "Events: `state` (`{state}`, when it changes to queued or running), `progress` (one per CCP "
        "iterate: `{iteration, gamma, step_s, rows, note}`, id = its sequence number), and a last event "
        "named after the final state (`done`, `failed` or `cancelled`: `{state, error, engine_s}`), "
        "after which the stream ends. A client reconnecting with `Last-Event-ID` gets the iterates after it."
    ),
    responses={
        200: {
            "content": {"text/event-stream": {"schema": SSE_EVENT_SCHEMA}},
            "description": "the event stream",
        },
        **error(404, "no such design job"),
    },
)
async def events(
    job_id: DesignIdPath,
    svc: ServiceDep,
    last_event_id: Annotated[
        int | None, Header(ge=-1, le=2**62, description="resume after this progress event (reconnection)")
    ] = None,
) -> StreamingResponse:
    store = svc.store
    await run_in_threadpool(load_job, svc, job_id, False)

    async def stream():
        seen, state, quiet_since = -1 if last_event_id is None else last_event_id, None, time.monotonic()
        while True:
            job = await run_in_threadpool(store.get_job, job_id, "design", False)
            rows = await run_in_threadpool(store.progress, job_id, seen)  # after the state: complete if final
            if job["state"] != state and job["state"] not in FINAL:
                state = job["state"]
                yield _event("state", {"state": state})
            for r in rows:
                seen = r["seq"]
                yield _event("progress", progress_view(r), r["seq"])
            if job["state"] in FINAL:
                yield _event(
                    job["state"], {"state": job["state"], "error": job["error"], "engine_s": job["engine_s"]}
                )
                return
            if rows:
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since > KEEPALIVE_S:
                quiet_since = time.monotonic()
                yield ": keep-alive\n\n"
            await asyncio.sleep(EVENT_POLL_S)

    return StreamingResponse(stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})


@router.delete(
    "/{job_id}",
    response_model=DesignJobOut,
    summary="Cancel a design job (a running one stops within one CCP iteration)",
    responses={**error(404, "no such design job"), **error(409, "the job has finished already")},
)
def cancel(job_id: DesignIdPath, svc: ServiceDep) -> DesignJobOut:
    load_job(svc, job_id, with_result=False)
    state = svc.store.request_cancel(job_id)
    if state in FINAL and state != "cancelled":
        raise HTTPException(409, f"design job {job_id} is {state} already; nothing to cancel")
    return job_view(svc, job_id)


@router.get(
    "/{job_id}/filter",
    response_model=None,
    summary="Export a designed filter bank (continuous JSON, discrete SOS JSON, or a C99 header)",
    description=(
        "`format=json`: the continuous bank (`stagehil.filterbank/1`); `sos`: the Tustin-discretized "
        "bank at `rate_hz` (`stagehil.discrete_filterbank/1`); `c-header`: the same as a C99 header. "
        "Refused (409) unless the chosen bank's certificate is `stable`."
    ),
    responses={
        200: {
            "model": FilterBankOut | DiscreteFilterBankOut,
            "content": {"text/x-c": {"schema": {"type": "string"}}},
            "description": "the bank",
        },
        **error(404, "no such design job"),
        **error(
            409,
            "no result yet, or the bank is not certified stable (or not the bank its certificate certifies)",
        ),
    },
)
def export_filter(
    svc: ServiceDep,
    job_id: DesignIdPath,
    which: Literal["initial", "optimized"] = "optimized",
    format: Literal["json", "sos", "c-header"] = "json",
    rate_hz: Annotated[
        float | None, Query(gt=0, le=1e9, description="sample rate, Hz (sos, c-header)")
    ] = None,
):
    from stagehil.discrete import discretize

    bank = formats.read_design(certified_result(svc, job_id, which), which)
    if format == "json":
        return FilterBankOut.model_validate(bank.to_json())
    if rate_hz is None:
        raise HTTPException(422, f"format={format} needs rate_hz (the DSP's sample rate in Hz)")
    try:
        dbank = discretize(bank, rate_hz)
    except ValueError as exc:
        raise HTTPException(422, f"rate_hz={rate_hz}: {exc}") from None
    if format == "sos":
        return DiscreteFilterBankOut.model_validate(dbank.to_json())
    return PlainTextResponse(dbank.c_header(), media_type="text/x-c")
