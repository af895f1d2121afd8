"""Request (``...In``) and response (``...Out``) models of the HTTP API.

Request models only check shapes and types; the meaning (a design configuration's bounds, a data
file's contents) is validated by the library (``stagehil.design.config``, the FRD/spectra
readers), whose messages are returned as they are.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints
from stagehil.api.store import ID_PATTERNS

DatasetId = Annotated[str, StringConstraints(pattern=ID_PATTERNS["dataset"])]
DesignId = Annotated[str, StringConstraints(pattern=ID_PATTERNS["design"])]
JobState = Literal["queued", "running", "done", "failed", "cancelled"]
Which = Literal["initial", "optimized"]


class ErrorOut(BaseModel):
    """Every error: ``detail`` says what is wrong and where (a list for request-shape errors)."""

    detail: str | list[dict[str, Any]]


class HealthOut(BaseModel):
    status: Literal["ok"]
    version: str
    workers: int = Field(description="design worker processes")
    auth: bool = Field(description="whether a bearer token is required")


# --- datasets --------------------------------------------------------------------------------


class GridOut(BaseModel):
    n_f: int
    f_min_hz: float
    f_max_hz: float


class DatasetOut(BaseModel):
    """A dataset in the catalog (an FRD or error spectra)."""

    id: str
    kind: Literal["frd", "spectra"]
    filename: str = Field(description="the uploaded file's name, or <kind>-<job>.npz when measured")
    stage: str | None
    origin: dict[str, str] = Field(description='{"upload": filename} or {"measurement": job id}')
    axes: list[str]
    grid: GridOut
    regions: list[str] | None = Field(description="scan regions (spectra only)")
    sidecar: dict[str, Any] | None = Field(description="how a measured dataset was measured")
    size_bytes: int
    sha256: str
    created: float = Field(description="Unix time, s")


class DatasetPage(BaseModel):
    items: list[DatasetOut]
    total: int
    limit: int
    offset: int


# --- design jobs -----------------------------------------------------------------------------

_Strict = ConfigDict(extra="forbid", strict=True)


class DesignSectionIn(BaseModel):
    """The ``[design]`` table of ``design.toml`` (every key optional; defaults as there)."""

    model_config = _Strict
    objective: Literal["frobenius", "row-l1"] | None = None
    band_hz: list[float] | None = Field(None, description="[low, high] in Hz")
    tolerance: float | None = None
    max_iterations: int | None = None
    zeta: float | None = None
    K: float | None = None
    v_s: float | None = None
    v_u: float | None = None
    scaling: Literal["rms", "mean"] | None = None
    hf_gain_max: float | None = Field(None, description="|F_k(jw)| <= hf_gain_max above hf_from_hz")
    hf_from_hz: float | None = None
    solver: str | None = Field(None, description='"working-set" (default) or "cvxpy:<SOLVER>"')


class AxisSectionIn(BaseModel):
    """An ``[axes.<name>]`` table of ``design.toml``."""

    model_config = _Strict
    resonances_hz: list[float] | Literal["auto"]
    n_resonances: int | None = None
    min_separation_hz: float | None = None
    zeta: float | None = None


class DesignConfigIn(BaseModel):
    """The fields of ``design.toml`` as JSON: ``{"design": {...}, "axes": {"x": {...}}}``."""

    model_config = _Strict
    design: DesignSectionIn = Field(default_factory=DesignSectionIn)
    axes: dict[str, AxisSectionIn]

    def as_toml_tables(self) -> dict:
        """The dict ``stagehil.design.config.config_from_dict`` reads (unset keys left out)."""
        return {
            "design": self.design.model_dump(exclude_unset=True),
            "axes": {name: ax.model_dump(exclude_unset=True) for name, ax in self.axes.items()},
        }


class DesignIn(BaseModel):
    """A design job: FRD datasets (several = robust design, the first nominal), spectra, config."""

    model_config = ConfigDict(extra="forbid")
    frd: list[DatasetId] = Field(min_length=1, max_length=16)
    spectra: DatasetId
    config: DesignConfigIn


class ProgressOut(BaseModel):
    """The latest accepted CCP iterate."""

    iteration: int
    gamma: float | None
    step_s: float = Field(description="wall time of the step, s")
    rows: int = Field(description="working-set rows carried into the next step")
    note: str


class ResonanceOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    f_hz: float
    zeta: float
    rho1: float
    rho2: float


class FilterBankOut(BaseModel):
    """``stagehil.filterbank/1``: per axis, its resonant sections."""

    model_config = ConfigDict(extra="allow")
    format: Literal["stagehil.filterbank/1"]
    axes: dict[str, list[ResonanceOut]]


class DesignResultOut(BaseModel):
    """``stagehil.design/1`` (the ``result.json`` of ``stagehil design``, see the README)."""

    model_config = ConfigDict(extra="allow")
    format: Literal["stagehil.design/1"]
    status: Literal["converged", "max_iterations", "failed"]
    message: str
    axes: list[str]
    objective: str
    filters: dict[str, FilterBankOut]
    metrics: dict[str, dict[str, Any]]
    iterations: list[dict[str, Any]]
    stability: dict[str, dict[str, Any]]
    elapsed_s: float


class DesignJobOut(BaseModel):
    id: str
    state: JobState
    frd: list[str]
    spectra: str
    config: dict[str, Any]
    progress: ProgressOut | None = Field(description="the latest iterate (None before the first)")
    iterations: int = Field(description="iterates recorded so far")
    error: str | None = Field(description="why the job failed or was cancelled")
    cancel_requested: bool
    engine_s: float | None = Field(description="the engine's own elapsed time, s (when finished)")
    created: float
    started: float | None
    finished: float | None
    result: DesignResultOut | None = Field(description="stagehil.design/1, when finished with a result")


class DesignJobPage(BaseModel):
    items: list[DesignJobOut]
    total: int
    limit: int
    offset: int


class DiscreteFilterBankOut(BaseModel):
    """``stagehil.discrete_filterbank/1``: per axis, SOS rows ``[b0, b1, b2, 1, a1, a2]``."""

    model_config = ConfigDict(extra="allow")
    format: Literal["stagehil.discrete_filterbank/1"]
    sample_rate_hz: float
    form: str
    axes: dict[str, list[list[float]]]


# --- stages ----------------------------------------------------------------------------------


class ServiceOut(BaseModel):
    alive: bool
    status: dict[str, Any] | None = Field(description="its cmd/status reply (None: no answer)")


class StageOut(BaseModel):
    id: str
    stage: ServiceOut
    measurement: ServiceOut = Field(description="the measurement service of this stage id")


class FrdMeasurementIn(BaseModel):
    """Measure the FRD: six orthogonal multisine experiments, no filter (G excludes F)."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["frd"]


class SpectraMeasurementIn(BaseModel):
    """Measure the error spectra of an 8-region scan, with ``design``'s ``which`` filters (default
    the optimized ones) installed first, or with none."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["spectra"]
    design: DesignId | None = None
    which: Literal["initial", "optimized"] = "optimized"


MeasurementIn = Annotated[FrdMeasurementIn | SpectraMeasurementIn, Field(discriminator="kind")]


class MeasurementJobOut(BaseModel):
    id: str
    stage: str
    kind: Literal["frd", "spectra"]
    design: str | None
    state: JobState
    error: str | None
    dataset: str | None = Field(description="the measured dataset (when done)")
    stage_s: float | None = Field(description="stage time spent, s")
    wall_s: float | None
    cancel_requested: bool = Field(description="whether this service was asked to cancel it (DELETE)")
    created: float
    started: float | None
    finished: float | None


class MeasurementJobPage(BaseModel):
    items: list[MeasurementJobOut]
    total: int
    limit: int
    offset: int


class DeployIn(BaseModel):
    """Install a design's bank on the stage."""

    model_config = ConfigDict(extra="forbid")
    design: DesignId
    which: Which = "optimized"
    force: bool = Field(
        False, description="install even if the design was made for other axes or from another stage's data"
    )


class ClearIn(BaseModel):
    """Remove the stage's resonant filters."""

    model_config = ConfigDict(extra="forbid")
    clear: Literal[True]


FilterIn = DeployIn | ClearIn


class DeploymentOut(BaseModel):
    """A filter request sent to a stage's ``cmd/filter`` and the stage's answer."""

    id: str
    stage: str
    design: str | None
    which: Which | None
    clear: bool
    ok: bool = Field(description="whether the stage installed it")
    filter: dict[str, Any] | None = Field(description="the bank the stage reports installed")
    error: str | None = Field(description="the stage's refusal, verbatim")
    created: float


class DeploymentPage(BaseModel):
    items: list[DeploymentOut]
    total: int
    limit: int
    offset: int


class CancelOneIn(BaseModel):
    """Cancel one experiment of the stage, queued or running, by its name."""

    model_config = ConfigDict(extra="forbid")
    experiment: str = Field(min_length=1, max_length=200, description="the experiment's name on the stage")


class CancelAllIn(BaseModel):
    """Cancel every queued experiment of the stage and the running one."""

    model_config = ConfigDict(extra="forbid")
    all: Literal[True]


CancelIn = CancelOneIn | CancelAllIn


class CancelledOut(BaseModel):
    experiment: str
    was: Literal["queued", "running"] = Field(description="its state when it was cancelled")


class CancelOut(BaseModel):
    """What the stage's ``cmd/cancel`` cancelled: queued ones have ended (``stopped``), the running
    one stops before its next batch; each gets its end record on the bus."""

    stage: str
    cancelled: list[CancelledOut]
