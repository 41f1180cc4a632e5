"""Request and response bodies of the HTTP API (pydantic), kept apart from the ORM models.

Every request model forbids unknown fields, so a misspelt field is an error rather than
silently ignored, and is strict: a value must have its JSON type (no boolean or float
where an id is expected). Free-form JSON fields follow :mod:`server.json_fields`.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictFloat,
    StrictInt,
    StringConstraints,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
)

from server.assignment import preference_from_label
from server.errors import InvalidInput
from server.json_fields import MAX_BYTES, MAX_DEPTH, check_json_object

Role = Literal["rater", "operator", "admin"]
DisplayOrder = Literal["AB", "BA"]
Source = Literal["expert", "exploration", "temporary", "policy"]
RunStatusName = Literal["queued", "running", "done", "failed", "cancelled"]
QueryStatusName = Literal["open", "closed", "cancelled"]
Preference = Literal[1.0, 0.5, 0.0]

INT32_MAX = 2**31 - 1  # ids and counters are 32-bit INTEGER columns on both backends


def _text(max_length: int, min_length: int = 1) -> Any:
    """A string without NUL characters (PostgreSQL text cannot hold them)."""
    return Annotated[
        str, StringConstraints(min_length=min_length, max_length=max_length, pattern=r"^[^\x00]*$")
    ]


def _free_form(value: dict[str, Any], info: ValidationInfo) -> dict[str, Any]:
    """The free-form JSON rule (:mod:`server.json_fields`), naming the field."""
    try:
        return check_json_object(value, info.field_name or "value")
    except InvalidInput as exc:
        raise ValueError(exc.message) from None


def _decimal_digits(value: Any) -> Any:
    """A path or query id as plain decimal digits: ``1.0``, ``+1``, `` 1`` or ``true`` are
    no ids (pydantic would read the first three as 1)."""
    if isinstance(value, str) and not (value.isascii() and value.isdigit()):
        raise ValueError(f"{value[:40]!r} is not an id: expected decimal digits, e.g. 12")
    return value


def _not_a_boolean(value: Any) -> Any:
    # Literal[1.0, ...] would take true for 1.0 (True == 1.0 in Python).
    if isinstance(value, bool):
        raise ValueError(f"{value!r} is a boolean: expected 1.0, 0.5 or 0.0")
    return value


Number = StrictFloat | StrictInt
LabelPair = Annotated[list[Number], Field(min_length=2, max_length=2)]
SegmentId = _text(200)
Id = Annotated[int, Field(ge=1, le=INT32_MAX)]
# An id (or cursor) in a path or query string: decimal digits only.
Digits = BeforeValidator(_decimal_digits)
Count = Annotated[int, Field(ge=0, le=INT32_MAX)]
Name = _text(100)
# A free-form JSON object: bounded depth and size, finite numbers (server.json_fields).
JSONObject = Annotated[
    dict[str, Any],
    AfterValidator(_free_form),
    Field(
        description=f"a JSON object nested at most {MAX_DEPTH} levels deep, at most "
        f"{MAX_BYTES} bytes as JSON, finite numbers only"
    ),
]

# What the schema promises for a label: exactly the accepted values (validation itself is
# server.assignment.preference_from_label, which names anything else).
LABEL_JSON_SCHEMA = {
    "anyOf": [
        {"type": "number", "enum": [1, 0.5, 0]},
        {"type": "array", "items": {"type": "number"}, "enum": [[1, 0], [0.5, 0.5], [0, 1]]},
    ]
}


class Request(BaseModel):
    """A request body: unknown fields are errors, and values are taken as their JSON type
    only (strict: ``true`` is no id, ``1.0`` no count, ``"1"`` no number)."""

    model_config = ConfigDict(extra="forbid", strict=True)


class ErrorBody(BaseModel):
    """Every 4xx/5xx answer: a message for people and a stable code for programs."""

    detail: Any = Field(description="what was wrong, naming the offending value")
    code: str = Field(description="machine-readable error kind, e.g. 'conflict'")


# -- raters ---------------------------------------------------------------------------------


class Me(BaseModel):
    id: int
    name: str
    role: Role


class SegmentRef(BaseModel):
    """A segment as a rater sees it: no source or stats, which could bias the judgement."""

    id: str
    length: int = Field(description="number of time steps")
    replay_url: str = Field(description="GET this (same bearer token) for the step records")


class Pair(BaseModel):
    """A leased pair. ``segment_a``/``segment_b`` are in DB order; show them in
    ``display_order`` ("BA": segment_b on the left) and submit the label in DB order."""

    query_id: int
    display_order: DisplayOrder
    segment_a: SegmentRef
    segment_b: SegmentRef
    leased_at: datetime
    expires_at: datetime


class NextPair(BaseModel):
    pair: Pair | None = Field(description="null when no pair is available for you now")


class JudgementIn(Request):
    query_id: Id
    label: Annotated[Number | LabelPair, WithJsonSchema(LABEL_JSON_SCHEMA)] = Field(
        description="P(A better than B) in DB order: 1, 0.5 or 0, or the pair forms "
        "[1, 0], [0.5, 0.5], [0, 1]"
    )
    display_order: DisplayOrder = Field(description="the order the pair was shown in")
    time_to_decide_ms: Annotated[int, Field(ge=0, le=86_400_000)] = Field(
        description="milliseconds from showing the pair to the answer"
    )

    @field_validator("label")
    @classmethod
    def _known_label(cls, value: object) -> object:
        try:
            preference_from_label(value)
        except InvalidInput as exc:
            raise ValueError(exc.message) from None
        return value

    @property
    def preference(self) -> float:
        return preference_from_label(self.label)


class JudgementOut(BaseModel):
    id: int = Field(description="judgement id (also the trainer's cursor)")
    query_id: int
    preference: Preference = Field(description="stored P(A better than B), DB order")
    display_order: DisplayOrder
    created_at: datetime
    created: bool = Field(description="false if this repeats an identical earlier submission")


class Released(BaseModel):
    query_id: int
    released: bool = Field(description="false if there was no live lease to release")


class Progress(BaseModel):
    judged: int
    skipped: int
    available: int = Field(description="open pairs you could still be given now")
    current: Pair | None


# -- trainer --------------------------------------------------------------------------------


class SegmentIn(Request):
    id: SegmentId = Field(description="the segment's id in the MCAP store")
    run_id: Id | None = None
    episode: Count
    source: Source
    start_step: Count
    length: Annotated[int, Field(ge=1, le=1_000_000)]
    stats: JSONObject = Field(default_factory=dict)
    store_file: _text(500) = Field(
        description="MCAP file holding the segment, relative to the store directory"
    )


class SegmentsIn(Request):
    segments: Annotated[list[SegmentIn], Field(min_length=1, max_length=10_000)]


class SegmentsOut(BaseModel):
    registered: int
    existing: int


class QueryIn(Request):
    segment_a: SegmentId
    segment_b: SegmentId
    priority: Annotated[float, Field(allow_inf_nan=False)] = 0.0
    required_judgements: Annotated[int, Field(ge=1, le=1000)] | None = Field(
        default=None, description="K; omitted: the service default"
    )
    is_gold: bool = False
    gold_preference: Annotated[Preference, BeforeValidator(_not_a_boolean)] | None = None
    run_id: Id | None = None
    key: _text(200) | None = Field(
        default=None, description="optional unique name: re-registering it is a no-op"
    )


class QueriesIn(Request):
    queries: Annotated[list[QueryIn], Field(min_length=1, max_length=10_000)]


class QueryRegistered(BaseModel):
    id: int
    created: bool


class QueriesOut(BaseModel):
    queries: list[QueryRegistered]


class QueryOut(BaseModel):
    id: int
    segment_a: str
    segment_b: str
    priority: float
    required_judgements: int
    status: QueryStatusName
    is_gold: bool
    run_id: int | None
    judgements: int


class JudgementRecord(BaseModel):
    id: int
    query_id: int
    rater_id: int
    segment_a: str
    segment_b: str
    preference: Preference = Field(description="P(A better than B), DB order")
    display_order: DisplayOrder
    time_to_decide_ms: int
    is_gold: bool
    run_id: int | None
    created_at: datetime


class JudgementPage(BaseModel):
    judgements: list[JudgementRecord]
    next_cursor: int = Field(description="pass as ?after= to get the judgements after these")


class GoldRaterOut(BaseModel):
    rater_id: int
    n_gold: int = Field(description="the rater's judgements on gold pairs")
    gold_agreement: float = Field(description="fraction equal to the gold answer")
    gold_mean_abs_diff: float = Field(description="mean |preference - gold answer|")


class GoldAgreementOut(BaseModel):
    as_of_judgement_id: int = Field(description="judgements with id <= this were counted")
    raters: list[GoldRaterOut] = Field(description="raters with a gold judgement, by id")


class RunStatusOut(BaseModel):
    id: int
    kind: str
    status: RunStatusName
    message: str | None
    segments: int
    queries: dict[str, int]
    judgements: int
    last_judgement_id: int | None


LeaseSeconds = Annotated[
    float,
    Field(
        ge=5.0,
        le=3600.0,
        allow_inf_nan=False,
        description="seconds the job stays leased to this worker without another heartbeat",
    ),
]
Attempt = Annotated[int, Field(ge=1, description="the claim's attempt number (fencing token)")]


class RunStatusIn(Request):
    status: Literal["running", "done", "failed"]
    message: _text(10_000, min_length=0) | None = None
    worker: _text(200) | None = Field(None, description="the reporting worker, with attempt")
    attempt: Attempt | None = Field(
        None, description="the lease the report is made under; a stale one is refused (409)"
    )


class ClaimIn(Request):
    worker: _text(200)
    kind: _text(64) | None = None
    lease_s: LeaseSeconds = 60.0


class HeartbeatIn(Request):
    worker: _text(200)
    attempt: Attempt
    progress: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] | None = None
    message: _text(10_000, min_length=0) | None = None
    lease_s: LeaseSeconds = 60.0


# -- operators ------------------------------------------------------------------------------


class JobIn(Request):
    kind: _text(64)
    config: JSONObject = Field(default_factory=dict)


class Job(BaseModel):
    id: int
    kind: str
    config: dict[str, Any]
    status: RunStatusName
    created_by: int | None
    worker: str | None
    message: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempt: int
    heartbeat_at: datetime | None
    lease_expires_at: datetime | None
    progress: float | None


class JobClaim(BaseModel):
    job: Job | None


class HeartbeatOut(BaseModel):
    job: Job
    stop: bool = Field(description="true when the job was cancelled: checkpoint and stop")


# -- admins ---------------------------------------------------------------------------------


class RaterIn(Request):
    name: Name
    role: Role = "rater"


class RaterOut(BaseModel):
    id: int
    name: str
    role: Role
    disabled: bool
    created_at: datetime


class RaterCreated(BaseModel):
    rater: RaterOut
    token: str = Field(description="the bearer token; shown only now, store it safely")
    invite: str = Field(description="how to use the token")
    invite_url: str | None = Field(description="link for the web UI, if a public URL is set")


class AuditEntry(BaseModel):
    id: int
    actor_id: int | None
    action: str
    target: str
    details: dict[str, Any]
    at: datetime


class AuditPage(BaseModel):
    entries: list[AuditEntry]
    next_cursor: int
