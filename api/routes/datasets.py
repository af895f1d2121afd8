"""``/datasets``: upload (FRD or spectra, kind detected), list, metadata, download."""

from __future__ import annotations

import os
import re
import secrets
import shutil
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, File, Form, HTTPException, UploadFile
from fastapi import Path as PathParam
from fastapi.responses import StreamingResponse
from stagehil.api.deps import AUTH_RESPONSES, Limit, Offset, Service, ServiceDep, error, require_token
from stagehil.api.ingest import metadata, read_dataset
from stagehil.api.schemas import DatasetOut, DatasetPage
from stagehil.api.store import ID_PATTERNS, STAGE_ID_PATTERN, new_id
from stagehil.datafile import FORMATS, DataError
from stagehil.frd import FRD
from stagehil.safefile import sha256_of

router = APIRouter(
    prefix="/datasets", tags=["datasets"], dependencies=[Depends(require_token)], responses=AUTH_RESPONSES
)
DatasetIdPath = Annotated[str, PathParam(pattern=ID_PATTERNS["dataset"], description="dataset id")]
_CHUNK = 1 << 20


def public(ds: dict) -> DatasetOut:
    """The public view of a catalog row."""
    meta = ds["meta"]
    return DatasetOut(
        id=ds["id"],
        kind=ds["kind"],
        filename=ds["filename"],
        stage=ds["stage"],
        origin=ds["origin"],
        axes=meta["axes"],
        grid=meta["grid"],
        regions=meta["regions"],
        sidecar=ds["sidecar"],
        size_bytes=ds["size"],
        sha256=ds["sha256"],
        created=ds["created"],
    )


def _safe_name(filename: str) -> str:
    """The upload's base name, reduced to ``[A-Za-z0-9._-]`` and not hidden (for messages and
    the temporary copy; the stored file is named by its id)."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", Path(filename.replace("\\", "/")).name).lstrip(".")
    return name[-120:] or "upload"


def get_dataset(svc: Service, dataset_id: str) -> dict:
    ds = svc.store.get_dataset(dataset_id)
    if ds is None:
        raise HTTPException(404, f"no dataset {dataset_id}")
    return ds


@router.post(
    "",
    status_code=201,
    response_model=DatasetOut,
    summary="Upload an FRD or error spectra (.npz, .mat, .csv)",
    responses={
        **error(413, "file larger than the upload limit"),
        **error(422, "not a valid FRD or spectra file"),
    },
)
def upload(
    svc: ServiceDep,
    file: Annotated[UploadFile, File(description="the FRD or spectra file; the kind is detected")],
    stage: Annotated[
        str | None, Form(pattern=STAGE_ID_PATTERN, description="the stage it was measured on (for filtering)")
    ] = None,
) -> DatasetOut:
    name = _safe_name(file.filename or "")
    suffix = Path(name).suffix.lower()
    if suffix not in FORMATS:
        raise HTTPException(
            422, f"file {name!r}: unknown format {suffix or '(none)'!r}; use one of {FORMATS}"
        )
    limit = svc.settings.max_upload_bytes
    tmp = svc.store.tmp_dir / secrets.token_hex(8)
    tmp.mkdir()
    try:
        path = tmp / name
        size = 0
        with open(path, "wb") as out:
            while chunk := file.file.read(_CHUNK):
                size += len(chunk)
                if size > limit:
                    raise HTTPException(
                        413, f"file {name!r} is larger than the upload limit of {limit} bytes"
                    )
                out.write(chunk)
        try:
            obj = read_dataset(path, None, source=name)
        except DataError as exc:
            raise HTTPException(422, str(exc)) from None
        kind = "frd" if isinstance(obj, FRD) else "spectra"
        dataset_id = new_id("dataset")
        stored = f"{dataset_id}{suffix}"
        digest = sha256_of(path)
        os.replace(path, svc.store.datasets_dir / stored)  # complete before the row exists
        ds = svc.store.add_dataset(
            dataset_id,
            kind=kind,
            file=stored,
            filename=name,
            stage=stage,
            origin={"upload": name},
            meta=metadata(obj),
            sidecar=None,
            size=size,
            sha256=digest,
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return public(ds)


@router.get("", response_model=DatasetPage, summary="List datasets (paged, filtered by kind and stage)")
def list_datasets(
    svc: ServiceDep,
    kind: Literal["frd", "spectra"] | None = None,
    stage: str | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> DatasetPage:
    items, total = svc.store.list_datasets(kind, stage, limit, offset)
    return DatasetPage(items=[public(d) for d in items], total=total, limit=limit, offset=offset)


@router.get(
    "/{dataset_id}",
    response_model=DatasetOut,
    summary="A dataset's metadata",
    responses=error(404, "no such dataset"),
)
def dataset(dataset_id: DatasetIdPath, svc: ServiceDep) -> DatasetOut:
    return public(get_dataset(svc, dataset_id))


@router.get(
    "/{dataset_id}/file",
    response_model=None,
    response_class=StreamingResponse,
    summary="Download a dataset's file as stored",
    responses={
        200: {
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
            "description": "the file (.npz, .mat or .csv)",
        },
        **error(404, "no such dataset, or its file is missing"),
    },
)
def dataset_file(dataset_id: DatasetIdPath, svc: ServiceDep) -> StreamingResponse:
    ds = get_dataset(svc, dataset_id)
    try:
        fh = svc.store.open_dataset_file(ds)
    except OSError as exc:
        raise HTTPException(404, f"the file of dataset {dataset_id} is missing ({exc})") from None

    def chunks():
        with fh:
            while chunk := fh.read(_CHUNK):
                yield chunk

    name = _safe_name(ds["filename"])
    return StreamingResponse(
        chunks(),
        media_type="application/octet-stream",
        headers={
            "Content-Disposition": f'attachment; filename="{name}"',
            "Content-Length": str(os.fstat(fh.fileno()).st_size),
        },
    )
