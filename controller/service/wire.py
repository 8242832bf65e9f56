"""The daemon's wire shapes, once: what the store reads out, the daemon returns, the API sends and
the clients get back, and what the OpenAPI document's schemas are generated from.

Answers are TypedDicts that pydantic validates (`check`), so they stay the plain JSON objects
they always were (`job["status"]`, `json.dumps(job)`) while mypy and the clients know their
fields; request bodies and query strings are pydantic models (they validate what comes in). A
lab narrows the requests to what its daemon accepts (`LabLimits`): `material` one of its
library's names or aliases, targets within its `[dispense]` range, no more vials than its rack.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal, NotRequired, TypeVar, get_args

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, create_model, with_config
from pydantic.json_schema import JsonSchemaMode
from typing_extensions import TypedDict

from powderbot.controller.modes import Mode
from powderbot.controller.results import Outcome

JobStatus = Literal["queued", "running", "done", "failed", "aborted", "cancelled", "interrupted"]
STATUSES: tuple[JobStatus, ...] = get_args(JobStatus)
OutcomeName = Literal["ok", "out_of_tolerance", "depleted", "aborted", "fault"]
ModeName = Literal["adaptive-dual", "adaptive-dual-pitch", "adaptive-high", "fixed-high", "fixed-low"]
VialStatus = Literal["done", "failed", "aborted", "interrupted", "queued", "not_started"]
VIAL_STATUSES: tuple[VialStatus, ...] = get_args(VialStatus)
assert set(get_args(OutcomeName)) == {o.value for o in Outcome}, "OutcomeName must list every Outcome"
assert set(get_args(ModeName)) == {m.value for m in Mode}, "ModeName must list every Mode"

MAX_SEQ = 2**63 - 1  # SQLite's largest integer: no cursor or event seq beyond it
MAX_EVENT_AFTER = 2**62  # a job's events: `after` beyond any seq a store reaches
MAX_VIALS = 1000  # a bound on the body; the lab's rack (`[locations] vials`) is the real limit
MAX_MG = 1e6  # the bound of a target or tolerance when no lab narrows it
CLOSED = ConfigDict(extra="forbid")
OPEN = ConfigDict(extra="allow")  # the controller's full record: more diagnostics than listed

OptionalFloat = float | None


# --- answers -----------------------------------------------------------------------------------
@with_config(CLOSED)
class VialTarget(TypedDict):
    target_mg: float
    tolerance_mg: float | None


@with_config(CLOSED)
class JobRequest(TypedDict):
    """The request a job was queued with (a batch's lists its vials)."""

    id: str
    material: str
    target_mg: Annotated[float, Field(description="a batch's: the total of its vials")]
    tolerance_mg: float | None
    mode: str
    label: str
    seed: int | None
    vials: NotRequired[Annotated[list[VialTarget], Field(description="a batch only: its vials, in dosing order")]]
    first_vial: NotRequired[
        Annotated[
            int,
            Field(ge=0, description="a batch only: the rack position (index into [locations] vials) of its first vial"),
        ]
    ]
    remainder_of: NotRequired[
        Annotated[str | None, Field(description="a batch only: the batch whose vials left undosed this job doses")]
    ]


@with_config(OPEN)
class SimWorld(TypedDict):
    """The simulated world the job ran in, to replay it: seed and starting container."""

    seed: NotRequired[int]
    container_mass_g: NotRequired[float | None]


@with_config(OPEN)
class JobResult(TypedDict):
    """One dose's record (the controller's `JobResult.to_dict()`)."""

    job_id: str
    material: str
    target_mg: float
    tolerance_mg: float
    mode: str
    outcome: OutcomeName
    reason: NotRequired[str]
    final_mg: NotRequired[float | None]
    error_mg: NotRequired[float | None]
    state_trace: NotRequired[list[str]]
    scoop_attempts: NotRequired[list[dict[str, Any]]]
    dispense_steps: NotRequired[list[dict[str, Any]]]
    durations_s: NotRequired[dict[str, float]]


@with_config(CLOSED)
class VialRecord(TypedDict):
    """One vial of a batch's record: its fate in the batch and its own result."""

    vial: Annotated[int, Field(ge=0, description="index in the batch (events' `vial`)")]
    rack: Annotated[int, Field(ge=0, description="index into [locations] vials")]
    target_mg: float
    tolerance_mg: NotRequired[float | None]
    status: VialStatus
    outcome: OutcomeName | None
    final_mg: float | None
    error_mg: float | None
    reason: NotRequired[str]
    total_s: NotRequired[float | None]
    queued_as: Annotated[str | None, Field(description="the remainder job that doses this vial")]
    result: JobResult | None


@with_config(OPEN)
class BatchResult(TypedDict):
    """A batch's record: the trip's totals and one entry per vial (its attempts, steps, stage durations too)."""

    job_id: str
    material: str
    target_mg: Annotated[float, Field(description="the vials' total")]
    outcome: OutcomeName
    reason: NotRequired[str]
    final_mg: NotRequired[Annotated[float | None, Field(description="the total dosed")]]
    error_mg: NotRequired[Annotated[float | None, Field(description="null: each vial has its own error")]]
    total_s: NotRequired[Annotated[float, Field(description="robot time of the whole trip")]]
    first_vial: Annotated[int, Field(ge=0)]
    remainder: Annotated[str | None, Field(description="the queued job dosing the vials left")]
    vials: list[VialRecord]


@with_config(CLOSED)
class JobFields(TypedDict):
    """The fields a job has in every answer (`Job`, `JobSummary`): one place, so the two agree."""

    id: str
    status: JobStatus
    request: JobRequest
    created_at: Annotated[float, Field(description="Unix time")]
    started_at: float | None
    finished_at: float | None
    outcome: OutcomeName | None
    note: str | None
    sim: SimWorld | None


@with_config(CLOSED)
class Job(JobFields):
    """A job as the store keeps it: its request, status, times and result."""

    result: BatchResult | JobResult | None


@with_config(CLOSED)
class JobSummary(JobFields):
    """A job in a page of GET /jobs: without its result, with the result's mass and error."""

    final_mg: float | None
    error_mg: float | None


@with_config(CLOSED)
class JobPage(TypedDict):
    jobs: list[JobSummary]
    next: Annotated[str | None, Field(description="opaque cursor of the next page (null: the last page)")]


@with_config(CLOSED)
class Event(TypedDict):
    """A stored event (the SSE stream's `data`); a job's own events leave out `job_id`."""

    seq: Annotated[int, Field(ge=1)]
    at: float
    kind: str
    job_id: NotRequired[str | None]
    data: dict[str, Any]


@with_config(CLOSED)
class JobEvents(TypedDict):
    job_id: str
    events: list[Event]


@with_config(OPEN)
class ServerSentEvent(TypedDict):
    """One frame of GET /events as SSE parsers (and schemathesis) see it; its `data` is JSON text."""

    event: Annotated[str, Field(description="the kind: state, transition, scale_reading, …, closing")]
    id: NotRequired[Annotated[str, Field(pattern="^[0-9]+$", description="the event's seq (not on state and closing)")]]
    data: Annotated[str, Field(json_schema_extra={"contentMediaType": "application/json"})]


@with_config(OPEN)
class Closing(TypedDict):
    """The event stream's last event on an orderly close (one that ends without it broke off)."""

    reason: str


@with_config(CLOSED)
class JobCreated(TypedDict):
    id: str
    status: JobStatus


@with_config(CLOSED)
class AbortAccepted(TypedDict):
    aborting: Annotated[str, Field(description="the job's id")]


@with_config(CLOSED)
class State(TypedDict):
    """The cell: its statechart state, its hold, the running job, the queue, the simulated stock."""

    state: Annotated[str, Field(description="the statechart's current (leaf) state")]
    held: bool
    held_reason: str
    hold_pending: bool
    current_job: str | None
    queued: Annotated[int, Field(ge=0)]
    lab: str
    simulated: bool
    speedup: float
    containers_g: Annotated[
        dict[str, float], Field(description="grams in each simulated source container a job has used")
    ]


@with_config(CLOSED)
class RefillResult(TypedDict):
    material: str
    before_g: float
    container_mass_g: float


@with_config(CLOSED)
class Metrics(TypedDict):
    loop_lag_ms: dict[str, float | int]


@with_config(CLOSED)
class ProblemError(TypedDict):
    field: str | None
    message: str


@with_config(CLOSED)
class Problem(TypedDict):
    """An RFC 9457 problem with this API's extensions `field` and `errors`."""

    type: Annotated[str, Field(json_schema_extra={"format": "uri"}, description="urn:powderbot:problem:<slug>")]
    title: str
    status: int
    detail: str
    instance: NotRequired[str]
    field: Annotated[str | None, Field(description="the request field, header or parameter at fault")]
    errors: list[ProblemError]


@with_config(OPEN)
class OpenAPI(TypedDict):
    openapi: str
    paths: dict[str, Any]


# --- requests ------------------------------------------------------------------------------------
Seed = Annotated[int | None, Field(default=None, ge=0, le=2**32 - 1, description="simulated lab seed")]
Label = Annotated[str, Field(default="", max_length=200)]
Material = Annotated[str, Field(min_length=1, max_length=100, description="powder name or alias (flour, NaCl, …)")]


class JobSubmission(BaseModel):
    """Body of POST /jobs. The lab's own limits (target range, materials) are checked after this."""

    model_config = ConfigDict(extra="forbid", strict=True)

    material: Material
    target_mg: float = Field(gt=0, le=MAX_MG, allow_inf_nan=False, description="mass to dispense, mg")
    tolerance_mg: float | None = Field(default=None, gt=0, le=MAX_MG, allow_inf_nan=False)
    mode: ModeName = Field(default="adaptive-dual", description="method of Tables 2–3")
    label: Label
    seed: Seed


class VialSubmission(BaseModel):
    """One vial of a batch (POST /jobs with `vials`)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    target_mg: float = Field(gt=0, le=MAX_MG, allow_inf_nan=False, description="mass to dispense into this vial, mg")
    tolerance_mg: float | None = Field(
        default=None,
        gt=0,
        le=MAX_MG,
        allow_inf_nan=False,
        description="this vial's accepted |error| (default: batch's)",
    )


class BatchSubmission(BaseModel):
    """Body of POST /jobs for a batch: one powder into the rack's vials, in order, in one trip.

    The lab's own limits are checked after this: no more vials than `[locations] vials` lists,
    and each target within the lab's range (a refusal names `vials.<i>.target_mg`)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    material: Material
    vials: list[VialSubmission] = Field(
        min_length=1, max_length=MAX_VIALS, description="the vials, dosed into `[locations] vials` in this order"
    )
    tolerance_mg: float | None = Field(
        default=None, gt=0, le=MAX_MG, allow_inf_nan=False, description="accepted |error| of a vial without its own"
    )
    mode: ModeName = Field(default="adaptive-dual", description="method of Tables 2–3")
    label: Label
    seed: Seed


class ResumeRequest(BaseModel):
    """`POST /resume` takes no fields: an empty object (or no body)."""

    model_config = ConfigDict(extra="forbid", strict=True)


class HoldRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    reason: str = Field(default="", max_length=500)


class RefillRequest(BaseModel):
    """Body of POST /refill: the operator refilled a simulated lab's source container."""

    model_config = ConfigDict(extra="forbid", strict=True)

    material: Annotated[str, Field(min_length=1, max_length=100, description="powder name or alias")]
    mass_g: float | None = Field(
        default=None, gt=0, le=1000, allow_inf_nan=False, description="grams now in it (default: the lab's fill)"
    )


# The query strings: the OpenAPI parameters and the handlers' bounds both come from these.
class ListJobsQuery(BaseModel):
    status: JobStatus | None = None
    limit: int = Field(default=200, ge=1, le=1000, description="page size (default 200)")
    cursor: str | None = Field(
        default=None,
        min_length=1,
        pattern="^[A-Za-z0-9_-]+$",
        description="the `next` of the previous page (opaque; omit it for the first page)",
    )
    order: Literal["asc", "desc"] = Field(
        default="asc", description="submission order (default asc); desc: newest first"
    )


class JobEventsQuery(BaseModel):
    after: int = Field(default=0, ge=0, le=MAX_EVENT_AFTER, description="only the events after this seq")
    limit: int = Field(default=10000, ge=1, le=100000, description="at most this many events (default 10000)")


class EventStreamQuery(BaseModel):
    job: str | None = Field(default=None, description="only this job's events")
    after: int | None = Field(default=None, ge=0, le=MAX_SEQ, description="replay the stored events after this seq")


def bounds(model: type[BaseModel], name: str) -> tuple[int, int]:
    """The (ge, le) of an integer query field: what the handler enforces is what the schema says."""
    lo = hi = None
    for item in model.model_fields[name].metadata:
        lo = getattr(item, "ge", None) if getattr(item, "ge", None) is not None else lo
        hi = getattr(item, "le", None) if getattr(item, "le", None) is not None else hi
    if lo is None or hi is None:
        raise TypeError(f"{model.__name__}.{name} has no ge/le bounds")
    return int(lo), int(hi)


# --- a lab's limits --------------------------------------------------------------------------------
@dataclass(frozen=True)
class LabLimits:
    """What one daemon accepts beyond the shapes: its library's names and aliases, its target
    range (`[dispense] target_min_mg`/`target_max_mg`) and its rack's vials."""

    materials: tuple[str, ...]
    target_min_mg: float
    target_max_mg: float
    vials: int


def lab_requests(limits: LabLimits | None) -> dict[str, type[BaseModel]]:
    """The request bodies' models, narrowed to `limits` (None: the shapes alone), by schema name.

    The narrowed models only describe (the daemon checks the lab's limits itself and names what
    is wrong); every bound the daemon enforces is stated in them, so that generated requests
    (schemathesis, a generated client) are ones the daemon takes."""
    base: dict[str, type[BaseModel]] = {
        "JobSubmission": JobSubmission,
        "BatchSubmission": BatchSubmission,
        "VialSubmission": VialSubmission,
        "HoldRequest": HoldRequest,
        "RefillRequest": RefillRequest,
    }
    if limits is None:
        return base
    names = Literal[tuple(limits.materials)]  # type: ignore[valid-type]
    lo, hi = limits.target_min_mg, limits.target_max_mg
    material: Any = (names, Field(description="one of this lab's powders, by name or alias"))
    target: Any = (
        float,
        Field(ge=lo, le=hi, allow_inf_nan=False, description=f"mass to dispense, mg: this lab doses {lo:g}–{hi:g} mg"),
    )
    tolerance: Any = (
        float | None,
        Field(default=None, gt=0, le=hi, allow_inf_nan=False, description="accepted |error|, mg: at most the target"),
    )
    vial = create_model(
        "VialSubmission",
        __base__=VialSubmission,
        __doc__=VialSubmission.__doc__,
        target_mg=target,
        tolerance_mg=(
            float | None,
            Field(
                default=None,
                gt=0,
                le=hi,
                allow_inf_nan=False,
                description="this vial's accepted |error|: at most its target",
            ),
        ),
    )
    return {
        "JobSubmission": create_model(
            "JobSubmission",
            __base__=JobSubmission,
            __doc__=JobSubmission.__doc__,
            material=material,
            target_mg=target,
            tolerance_mg=tolerance,
        ),
        "BatchSubmission": create_model(
            "BatchSubmission",
            __base__=BatchSubmission,
            __doc__=BatchSubmission.__doc__,
            material=material,
            tolerance_mg=tolerance,
            vials=(
                list[vial],  # type: ignore[valid-type]
                Field(
                    min_length=1,
                    max_length=limits.vials,
                    description="the vials, dosed into `[locations] vials` in this order",
                ),
            ),
        ),
        "VialSubmission": vial,
        "HoldRequest": HoldRequest,
        "RefillRequest": create_model(
            "RefillRequest", __base__=RefillRequest, __doc__=RefillRequest.__doc__, material=material
        ),
    }


ANSWERS: tuple[type, ...] = (
    Job, JobSummary, JobPage, JobRequest, JobCreated, JobResult, BatchResult, VialRecord, Event, JobEvents,
    AbortAccepted, State, RefillResult, Metrics, Problem, OpenAPI, ServerSentEvent,
)  # fmt: skip


def component_schemas(limits: LabLimits | None, ref_template: str) -> dict[str, Any]:
    """Every schema of the API, by name, generated from the models above (`$ref`s by `ref_template`)."""
    requests = lab_requests(limits)
    inputs: list[tuple[str, JsonSchemaMode, TypeAdapter[Any]]] = [
        *((name, "validation", TypeAdapter(model)) for name, model in requests.items()),
        *((kind.__name__, "serialization", _adapter(kind)) for kind in ANSWERS),
    ]
    keyed, top = TypeAdapter.json_schemas(inputs, ref_template=ref_template)
    schemas: dict[str, Any] = dict(top.get("$defs", {}))
    for (name, _mode), schema in keyed.items():  # each is a $ref into the $defs, or the schema itself
        if "$ref" not in schema:
            schemas[name] = schema
    return schemas


# --- checking answers ------------------------------------------------------------------------------
T = TypeVar("T")
_ADAPTERS: dict[Any, TypeAdapter[Any]] = {}


def _adapter(kind: Any) -> TypeAdapter[Any]:
    if kind not in _ADAPTERS:
        _ADAPTERS[kind] = TypeAdapter(kind)
    return _ADAPTERS[kind]


class WireError(ValueError):
    """A JSON value is not the wire shape it should be; says which field and why."""


def check(kind: type[T], value: object) -> T:
    """`value` as `kind` (a copy, checked field by field); WireError naming the first bad field."""
    try:
        result: T = _adapter(kind).validate_python(value)
        return result
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(the whole value)"
        raise WireError(f"not a {getattr(kind, '__name__', kind)}: {where}: {first['msg']}") from None


def check_all(kind: type[T], values: Sequence[object]) -> list[T]:
    """Each of `values` as `kind`."""
    return [check(kind, v) for v in values]
