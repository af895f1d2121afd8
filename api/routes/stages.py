"""``/stages``: stages and measurement services on the Zenoh bus, measurements, filter deployment."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException
from fastapi import Path as PathParam
from stagehil import bus, formats
from stagehil.api import stages as zstages
from stagehil.api.deps import AUTH_RESPONSES, Limit, Offset, Service, ServiceDep, error, require_token
from stagehil.api.routes.designs import certified_result
from stagehil.api.schemas import (
    CancelAllIn,
    CancelIn,
    CancelOut,
    ClearIn,
    DeploymentOut,
    DeploymentPage,
    FilterIn,
    MeasurementIn,
    MeasurementJobOut,
    MeasurementJobPage,
    StageOut,
)
from stagehil.api.store import FINAL, ID_PATTERNS, STAGE_ID_PATTERN, new_id

router = APIRouter(
    prefix="/stages", tags=["stages"], dependencies=[Depends(require_token)], responses=AUTH_RESPONSES
)
StageIdPath = Annotated[
    str,
    PathParam(
        pattern=STAGE_ID_PATTERN,
        description="stage id (as given to stagehil stage run --id): letters, digits, '_', '.', '-'",
    ),
]
JobIdPath = Annotated[str, PathParam(pattern=ID_PATTERNS["measurement"], description="measurement job id")]
FILTER_TIMEOUT_S = 30.0  # the stage checks the exact closed loop before installing
CANCEL_TIMEOUT_S = 10.0


def _stage_key(stage_id: str) -> None:
    try:
        bus.stage_key(stage_id)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None


def _require_alive(svc: Service, stage_id: str) -> None:
    _stage_key(stage_id)
    if not zstages.is_alive(svc.session, stage_id, svc.settings.stage_query_timeout_s):
        raise HTTPException(
            404, f"stage {stage_id} is not alive on the bus (no token {bus.stage_key(stage_id)})"
        )


def _ask_stage(svc: Service, stage_id: str, command: str, payload: dict, timeout_s: float) -> dict:
    """The stage's reply to ``cmd/<command>``, as it is; 404 if the stage is not alive, 503 if it
    does not answer within ``timeout_s`` (s)."""
    _require_alive(svc, stage_id)
    try:
        return zstages.send_command(svc.session, stage_id, command, payload, timeout_s)
    except zstages.StageUnavailableError as exc:
        raise HTTPException(503, str(exc)) from None


def public_measurement(job: dict) -> MeasurementJobOut:
    request, result = job["request"], job["result"] or {}
    return MeasurementJobOut(
        id=job["id"],
        stage=job["stage"],
        kind=request["kind"],
        design=request["design"],
        state=job["state"],
        error=job["error"],
        dataset=job["dataset"],
        stage_s=result.get("stage_s"),
        wall_s=result.get("wall_s"),
        cancel_requested=job["cancel"],
        created=job["created"],
        started=job["started"],
        finished=job["finished"],
    )


@router.get("", response_model=list[StageOut], summary="Alive stages and measurement services, with status")
def list_stages(svc: ServiceDep) -> list[StageOut]:
    return [
        StageOut.model_validate(s) for s in zstages.overview(svc.session, svc.settings.stage_query_timeout_s)
    ]


@router.post(
    "/{stage_id}/measurements",
    status_code=202,
    response_model=MeasurementJobOut,
    summary="Measure an FRD or error spectra on a stage (the dataset lands in the catalog)",
    responses={
        **error(404, "the stage is not alive, or no such design job"),
        **error(
            409,
            "the design has no result, or the chosen bank is not certified stable (or not the bank its "
            "certificate certifies)",
        ),
        **error(422, "invalid request"),
    },
)
def measure(stage_id: StageIdPath, body: MeasurementIn, svc: ServiceDep) -> MeasurementJobOut:
    _stage_key(stage_id)
    design_id = getattr(body, "design", None)
    which = getattr(body, "which", "optimized")
    design = None
    if design_id is not None:  # the stage installs a result's optimized slot: put bank `which` there
        design = formats.with_bank_installed(certified_result(svc, design_id, which), which)
    _require_alive(svc, stage_id)
    job_id = new_id("measurement")
    request = {"kind": body.kind, "design": design_id, "which": which if design_id else None}
    svc.store.add_job(job_id, "measurement", request, stage=stage_id)
    svc.measurements.submit(job_id, stage_id, body.kind, design)
    job = svc.store.get_job(job_id, "measurement")
    assert job is not None
    return public_measurement(job)


@router.get(
    "/{stage_id}/measurements",
    response_model=MeasurementJobPage,
    summary="Measurement jobs of a stage (paged)",
)
def list_measurements(
    svc: ServiceDep,
    stage_id: StageIdPath,
    limit: Limit = 50,
    offset: Offset = 0,
) -> MeasurementJobPage:
    jobs, total = svc.store.list_jobs("measurement", stage_id, limit, offset)
    return MeasurementJobPage(
        items=[public_measurement(j) for j in jobs], total=total, limit=limit, offset=offset
    )


@router.get(
    "/{stage_id}/measurements/{job_id}",
    response_model=MeasurementJobOut,
    summary="A measurement job",
    responses=error(404, "no such measurement job on this stage"),
)
def get_measurement(stage_id: StageIdPath, job_id: JobIdPath, svc: ServiceDep) -> MeasurementJobOut:
    return public_measurement(_load_measurement(svc, stage_id, job_id))


def _load_measurement(svc: Service, stage_id: str, job_id: str) -> dict:
    job = svc.store.get_job(job_id, "measurement")
    if job is None or job["stage"] != stage_id:
        raise HTTPException(404, f"no measurement job {job_id} on stage {stage_id}")
    return job


@router.delete(
    "/{stage_id}/measurements/{job_id}",
    response_model=MeasurementJobOut,
    summary="Cancel a measurement job (a running one: its experiment on the stage, cmd/cancel)",
    description=(
        "A queued job is cancelled at once and never starts. For a running one the stage is sent "
        "`cmd/cancel` for the experiment the job waits for, and the job starts no other; it ends "
        "`cancelled` with the stage's reason in `error` once the stage has stopped the experiment "
        "(the reply may still say `running`, with `cancel_requested`). Nothing of a cancelled job is "
        "stored. A job that is cancelled already is returned as it is; one that is done or failed "
        "is refused (409)."
    ),
    responses={
        **error(404, "no such measurement job on this stage"),
        **error(409, "the job is done or failed already (the message names its state)"),
    },
)
def cancel_measurement(stage_id: StageIdPath, job_id: JobIdPath, svc: ServiceDep) -> MeasurementJobOut:
    _load_measurement(svc, stage_id, job_id)
    state = svc.store.request_cancel(job_id)
    if state in FINAL and state != "cancelled":
        raise HTTPException(409, f"measurement job {job_id} is {state} already; nothing to cancel")
    if state == "running":
        svc.measurements.cancel(job_id)
    return public_measurement(_load_measurement(svc, stage_id, job_id))


@router.post(
    "/{stage_id}/filter",
    response_model=DeploymentOut,
    summary="Install a design's bank on the stage (cmd/filter), or clear it",
    description=(
        "Refused (409) unless the chosen bank's certificate is `stable` and bound to that bank (its "
        "`bank_digest`, see the README's certificate binding; `force` does not override it); a refusal "
        "by the stage itself (an experiment running, its exact closed loop unstable, a failed FMU) is "
        "passed through verbatim in `detail`. `which=initial` sends the design result with its initial "
        "bank and certificate in the places of the optimized ones (the stage installs a result's "
        "optimized bank)."
    ),
    responses={
        **error(404, "the stage is not alive, or no such design job"),
        **error(
            409,
            "not certified stable, not the bank its certificate certifies, or refused by the stage "
            "(its message verbatim)",
        ),
        **error(503, "the stage did not answer"),
    },
)
def deploy(stage_id: StageIdPath, body: FilterIn, svc: ServiceDep) -> DeploymentOut:
    _stage_key(stage_id)
    clear = isinstance(body, ClearIn)
    design_id, which = (None, None) if clear else (body.design, body.which)
    if clear:
        payload: dict = {"clear": True}
    else:
        payload = formats.with_bank_installed(certified_result(svc, design_id, which), which)
        if body.force:
            payload = {**payload, "force": True}
    reply = _ask_stage(svc, stage_id, "filter", payload, FILTER_TIMEOUT_S)
    dep = svc.store.add_deployment(stage_id, design_id, which, clear, bool(reply.get("ok")), reply)
    if not reply.get("ok"):
        raise HTTPException(409, str(reply.get("error")))
    return public_deployment(dep)


@router.post(
    "/{stage_id}/cancel",
    response_model=CancelOut,
    summary="Cancel an experiment on the stage (cmd/cancel), or all of them",
    description=(
        "A queued experiment ends at once, the running one before its next batch; both end `stopped` "
        "with their end record. The stage's refusal (no such experiment queued or running, or it has "
        "ended already) is passed through verbatim in `detail` (409)."
    ),
    responses={
        **error(404, "the stage is not alive"),
        **error(409, "refused by the stage (its message verbatim)"),
        **error(503, "the stage did not answer"),
    },
)
def cancel(stage_id: StageIdPath, body: CancelIn, svc: ServiceDep) -> CancelOut:
    payload = {"all": True} if isinstance(body, CancelAllIn) else {"experiment": body.experiment}
    reply = _ask_stage(svc, stage_id, "cancel", payload, CANCEL_TIMEOUT_S)
    if not reply.get("ok"):
        raise HTTPException(409, str(reply.get("error")))
    return CancelOut.model_validate({"stage": stage_id, "cancelled": reply.get("cancelled", [])})


def public_deployment(dep: dict) -> DeploymentOut:
    reply = dep["reply"]
    return DeploymentOut(
        id=dep["id"],
        stage=dep["stage"],
        design=dep["design"],
        which=dep["which"],
        clear=dep["clear"],
        ok=dep["ok"],
        filter=reply.get("filter") if dep["ok"] else None,
        error=None if dep["ok"] else str(reply.get("error")),
        created=dep["created"],
    )


@router.get(
    "/{stage_id}/deployments",
    response_model=DeploymentPage,
    summary="The filter requests sent to a stage through this service (paged, refused ones too)",
)
def list_deployments(
    svc: ServiceDep,
    stage_id: StageIdPath,
    limit: Limit = 50,
    offset: Offset = 0,
) -> DeploymentPage:
    items, total = svc.store.list_deployments(stage_id, limit, offset)
    return DeploymentPage(
        items=[public_deployment(d) for d in items], total=total, limit=limit, offset=offset
    )
