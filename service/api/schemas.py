"""Pydantic models of the HTTP API (API.md): what goes in and what comes out.

Output models read ORM rows with ``from_attributes=True``; public ids are the opaque strings
(``c_…``, ``j_…``) the tables carry in ``public_id``, never the integer keys.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import TYPE_CHECKING, Annotated, Any, Generic, Literal, TypeVar

import annotated_types
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    InstanceOf,
    ValidationError,
    ValidationInfo,
    ValidatorFunctionWrapHandler,
    WithJsonSchema,
    field_validator,
    model_serializer,
    model_validator,
)

from kinemetric.features import N_GPD_FEATURES
from kinemetric.learn.trace_ratio import PARAM_CHOICES
from kinemetric.rocchio import DEFAULT_NEGATIVE_WEIGHT
from service.api.inputs import ASCII_FORM_INT, has_control_characters, shown
from service.api.uploads import UploadedFile
from service.core.filters import ClipFilter
from service.core.refine import DEFAULT_CANDIDATES as DEFAULT_REFINE_CANDIDATES
from service.core.refine import MAX_CANDIDATES as MAX_REFINE_CANDIDATES
from service.core.settings import DEFAULT_FEEDBACK_WEIGHT, MAX_SEARCH_K

__all__ = [
    "NOT_TRAINING_PARAMS",
    "ActivateMode",
    "BlobCollectionOut",
    "MAX_LABEL_BATCH",
    "ClipLabelBatch",
    "ClipLabelItem",
    "ClipLabelResult",
    "ClipOut",
    "ClipPatch",
    "ClipItems",
    "ToLabelOut",
    "ClipUploadForm",
    "ErrorOut",
    "ExplainShare",
    "FeedbackIn",
    "FeedbackItemIn",
    "FeedbackOut",
    "FeedbackPostOut",
    "FeedbackReport",
    "FeedbackRecorded",
    "FilePart",
    "FormModel",
    "HealthOut",
    "JobItems",
    "JobOut",
    "LabelCount",
    "LabelItems",
    "MAX_EXAMPLES",
    "MetricName",
    "ClassCount",
    "FittedConfig",
    "LeftOutClass",
    "ModelItems",
    "ModelOut",
    "ModelReport",
    "PairedDifference",
    "TrainingSet",
    "ValidationReport",
    "Page",
    "PrintableText",
    "ReadyOut",
    "ReindexIn",
    "ReindexOut",
    "RetrainIn",
    "RetrainOut",
    "SearchBatchIn",
    "SearchBatchOut",
    "SearchFilter",
    "filter_problems",
    "SearchHit",
    "SearchIn",
    "SearchOut",
    "SearchQuery",
    "SearchSegmentHit",
    "SearchSegmentsOut",
    "SearchTarget",
    "SearchUploadForm",
    "SkeletonOut",
    "TrainingParams",
]

T = TypeVar("T")
MetricName = Literal["learned", "euclidean"]
SearchTarget = Literal["clips", "segments"]
ActivateMode = Literal["auto", "always", "never"]
MAX_K = MAX_SEARCH_K
MAX_TEXT = 255
_K_RULE = Field(
    ge=1,
    le=MAX_K,
    description=f"Number of results, 1..{MAX_K}; default `KINEMETRIC_SEARCH_DEFAULT_K` (10), "
    f"at most `KINEMETRIC_SEARCH_MAX_K` ({MAX_K}, the schema's bound; the setting may only "
    "lower it).",
)
"""The one rule of a search's ``k`` (JSON body and upload form); the route applies the settings."""
MAX_SEARCH_WINDOW = 10_000
"""Deepest rank a search pages to: ``offset + k`` at most this (as Elasticsearch's window)."""
MAX_FILTER_VALUES = 256
"""Most values of one list of a filter (``labels``, ``formats``, ``source_joints``)."""
MAX_BATCH_QUERIES = 100
"""Most queries of one ``POST /v1/search/batch``."""
CLIP_FORMATS = ("bvh", "amc", "c3d", "joints")
_OFFSET_RULE = Field(
    ge=0,
    le=MAX_SEARCH_WINDOW - 1,
    description="Skip this many of the nearest first (0-based rank of the first result): "
    "`offset: k` gives the next page of the same ranking. `offset + k` at most "
    f"{MAX_SEARCH_WINDOW:,}.",
)
DEFAULT_EXPLAIN_TOP = 3
MAX_EXPLAIN_TOP = 200
_REFINE_RULE = Field(
    default=None,
    description="With `target: segments`: refine the best hits' start and end from their "
    "clips' frames and rank them again (the second stage; default false, docs/API.md "
    '"Refining segment hits"). `false`: the window grid\'s ranges only.',
)
_REFINE_CANDIDATES_RULE = Field(
    ge=1,
    le=MAX_REFINE_CANDIDATES,
    description=f"With `refine`: how many of the first pass's hits are refined, "
    f"1..{MAX_REFINE_CANDIDATES} (default {DEFAULT_REFINE_CANDIDATES}).",
)
_EXPLAIN_RULE = Field(
    default=False,
    description="Give each hit `explain`: the feature groups that contribute most to its "
    'distance, with their exact signed shares of the squared distance (API.md, "Why a hit '
    'is near").',
)
_EXPLAIN_TOP_RULE = Field(
    ge=1,
    le=MAX_EXPLAIN_TOP,
    description="How many groups `explain` lists per hit, largest share first, "
    f"1..{MAX_EXPLAIN_TOP} (default {DEFAULT_EXPLAIN_TOP}); more than the descriptor has lists "
    "them all (their shares then sum to 1). Used only with `explain`.",
)


class ErrorOut(BaseModel):
    """Every error answer: one message a person can act on (API.md)."""

    model_config = ConfigDict(title="Error")

    detail: str = Field(description="What went wrong, where.")


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class SkeletonOut(_Out):
    """How the file's skeleton maps onto the 15 canonical joints."""

    source_joints: int = Field(description="Joints (or marker groups) of the file's own skeleton.")
    mapped: dict[str, str] = Field(description="Canonical joint name -> source joint name.")


class ClipOut(_Out):
    """One uploaded motion file (API.md ``Clip``)."""

    id: str = Field(description="Opaque clip id, `c_…`.", examples=["c_3k9x0q1v7m2a8d4f"])
    name: str = Field(description="Display name; by default the uploaded file name.")
    label: str | None = Field(description="Class label used for training, or null.")
    format: str = Field(description="`bvh`, `amc`, `c3d` or `joints` (sniffed from content).")
    sha256: str = Field(description="SHA-256 of the uploaded bytes (hex).")
    status: Literal["queued", "processing", "ready", "failed"]
    error: str | None = Field(
        description="When `failed`: what is wrong and where (line or frame). On a `ready` clip: "
        "why a reindex could not compute its vector of the configured descriptor (the clip "
        "stays searchable under the descriptor it has)."
    )
    frames: int | None = Field(description="Frames in the file, once ingested.")
    fps: float | None = Field(description="Frame rate of the file, once ingested.")
    duration_s: float | None = Field(description="Duration in seconds, once ingested.")
    skeleton: SkeletonOut | None = Field(description="Skeleton mapping, once ingested.")
    created_at: datetime
    updated_at: datetime
    duplicate: bool = Field(
        default=False,
        description="True when the upload's bytes were already stored: this is the earlier clip.",
    )
    descriptors: list[str] | None = Field(
        default=None,
        description="Descriptors (`name@version`) the clip has vectors of; given by "
        "`GET /v1/clips/{id}`, null in listings.",
    )
    label_source: Literal["human", "accepted_suggestion"] | None = Field(
        default=None,
        description="How the last label change was made through the API: `human` (PATCH, or a "
        "batch item that differs from the suggestion) or `accepted_suggestion`; null when not "
        "recorded (a label given at upload, or set before this was recorded).",
    )
    labeled_by: str | None = Field(
        default=None,
        description="Who made the last label change (`X-Kinemetric-User` header, else "
        "`api-key:<n>`), null when unknown.",
    )
    labeled_at: datetime | None = Field(default=None, description="When the label last changed.")
    suggested_label: str | None = Field(
        default=None,
        description="For a ready unlabeled clip: the label the metric suggests (nearest labeled "
        "clips' vote), null otherwise or while nothing is labeled.",
    )
    suggestion_confidence: float | None = Field(
        default=None,
        description="Calibrated probability that `suggested_label` is right, in [0, 1].",
    )
    suggestion_model_version: int | None = Field(
        default=None,
        description="Model whose metric made the suggestion; null with a suggestion means the "
        "Euclidean metric (no active model).",
    )

    @classmethod
    def from_row(
        cls,
        row: Any,
        *,
        duplicate: bool = False,
        descriptors: list[str] | None = None,
        suggestion: Any = None,
    ) -> ClipOut:
        """Build from a :class:`service.core.db.models.Clip` row (and its suggestion, if any)."""
        if row.label is not None:
            suggestion = None  # a suggestion is only ever for an unlabeled clip
        return cls(
            id=row.public_id,
            name=row.name,
            label=row.label,
            format=row.format,
            sha256=row.sha256,
            status=row.status,
            error=row.error,
            frames=row.frames,
            fps=row.fps,
            duration_s=row.duration_s,
            skeleton=SkeletonOut.model_validate(row.skeleton) if row.skeleton else None,
            created_at=row.created_at,
            updated_at=row.updated_at,
            duplicate=duplicate,
            descriptors=descriptors,
            label_source=row.label_source,
            labeled_by=row.labeled_by,
            labeled_at=row.labeled_at,
            suggested_label=None if suggestion is None else suggestion.label,
            suggestion_confidence=None if suggestion is None else suggestion.confidence,
            suggestion_model_version=None if suggestion is None else suggestion.model_version,
        )


class Page(_Out, Generic[T]):
    """One page of a listing."""

    items: list[T]
    next_cursor: str | None = Field(
        description="Pass as `cursor` to get the next page; null on the last page."
    )


class ClipItems(_Out):
    """The clips created from one zip upload."""

    items: list[ClipOut]


def _clean_text(value: str | None, field: str) -> str | None:
    if value is None:
        return None
    value = value.strip()
    if not value:
        raise ValueError(f"{field} must not be empty or blank")
    if len(value) > MAX_TEXT:
        raise ValueError(f"{field} may hold at most {MAX_TEXT} characters, got {len(value)}")
    if has_control_characters(value):
        raise ValueError(f"{field} must not contain control characters")
    return value


def _printable(value: str | None, field: str) -> str | None:
    """Refuse text with a control character (NUL breaks Postgres; see service.api.inputs)."""
    if value is not None and has_control_characters(value):
        raise ValueError(f"{field} must not contain control characters (NUL, tabs, line breaks…)")
    return value


def _printable_json(value: Any, where: str) -> None:
    """Refuse a control character in any key or string of a JSON value, naming where it is."""
    if isinstance(value, str):
        _printable(value, where)
    elif isinstance(value, dict):
        for key, item in value.items():
            _printable(str(key), f"{where} key")
            _printable_json(item, f"{where}.{key}")
    elif isinstance(value, list):
        for pos, item in enumerate(value):
            _printable_json(item, f"{where}[{pos}]")


class ClipPatch(BaseModel):
    """Fields of a clip a client may change; absent fields stay as they are."""

    model_config = ConfigDict(extra="forbid")

    label: str | None = Field(
        default=None, description="New label, or null to remove it. Feeds the next training."
    )
    name: str | None = Field(default=None, description="New display name (not null).")

    @field_validator("label")
    @classmethod
    def _label(cls, value: str | None) -> str | None:
        return _clean_text(value, "label")

    @field_validator("name")
    @classmethod
    def _name(cls, value: str | None) -> str | None:
        if value is None:
            raise ValueError("name cannot be null; leave it out to keep the current name")
        return _clean_text(value, "name")


class SearchFilter(BaseModel):
    """Conditions on the clips a search (or listing) may return; all must hold.

    A field left out (or null) does not filter. Lists match any of their values (Qdrant's
    `match any`); ranges are inclusive, times strict. A clip whose value is unknown (a clip
    without a recorded fps, say) matches no condition on that value.
    """

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [{"labels": ["walk", "run"], "formats": ["bvh"], "max_duration_s": 5.0}]
        },
    )

    labels: list[str] | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_FILTER_VALUES,
        description="The clip's label is one of these; a label no searchable clip has is 422 "
        "naming the closest existing ones.",
    )
    unlabeled: bool | None = Field(
        default=None, description="`true`: only clips without a label; `false`: only labeled ones."
    )
    formats: list[Literal["bvh", "amc", "c3d", "joints"]] | None = Field(
        default=None,
        min_length=1,
        max_length=len(CLIP_FORMATS),
        description="The clip's format is one of these.",
    )
    source_joints: list[Annotated[int, Field(ge=1, le=100_000)]] | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_FILTER_VALUES,
        description="The clip's own skeleton has one of these numbers of joints "
        "(`skeleton.source_joints` of the clip: 31 for an HDM05 ASF, for example): selects "
        "clips by skeleton, that is by capture source.",
    )
    min_duration_s: float | None = Field(default=None, ge=0, description="Duration ≥ this (s).")
    max_duration_s: float | None = Field(default=None, ge=0, description="Duration ≤ this (s).")
    min_fps: float | None = Field(default=None, ge=0, description="Frame rate ≥ this (fps).")
    max_fps: float | None = Field(default=None, ge=0, description="Frame rate ≤ this (fps).")
    name_contains: str | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_TEXT,
        description="The clip's name contains this text, ignoring case.",
    )
    created_after: datetime | None = Field(
        default=None, description="Uploaded strictly after this time (no zone: UTC)."
    )
    created_before: datetime | None = Field(
        default=None, description="Uploaded strictly before this time (no zone: UTC)."
    )

    @field_validator("labels")
    @classmethod
    def _labels(cls, value: list[str] | None) -> list[str] | None:
        for pos, label in enumerate(value or ()):
            _printable(label, f"labels[{pos}]")
            if not label.strip():
                raise ValueError(f"labels[{pos}] must not be empty or blank")
        return value

    @field_validator("name_contains")
    @classmethod
    def _name(cls, value: str | None) -> str | None:
        return _printable(value, "name_contains")

    @model_validator(mode="after")
    def _consistent(self) -> SearchFilter:
        for low, high in (
            ("min_duration_s", "max_duration_s"),
            ("min_fps", "max_fps"),
            ("created_after", "created_before"),
        ):
            a, b = getattr(self, low), getattr(self, high)
            if isinstance(a, datetime) and isinstance(b, datetime):
                a, b = _utc(a), _utc(b)
            if a is not None and b is not None and a > b:
                raise ValueError(f"{low}={a} > {high}={b}: the range is reversed")
        if self.unlabeled and self.labels is not None:
            raise ValueError("labels and unlabeled=true exclude each other: send one of them")
        return self

    def to_core(self) -> ClipFilter:
        """Return the service-core filter (lists become sorted tuples: equal filters match)."""
        return ClipFilter(
            labels=None if self.labels is None else tuple(sorted(set(self.labels))),
            unlabeled=self.unlabeled,
            formats=None if self.formats is None else tuple(sorted(set(self.formats))),
            source_joints=(
                None if self.source_joints is None else tuple(sorted(set(self.source_joints)))
            ),
            min_duration_s=self.min_duration_s,
            max_duration_s=self.max_duration_s,
            min_fps=self.min_fps,
            max_fps=self.max_fps,
            name_contains=self.name_contains,
            created_after=None if self.created_after is None else _utc(self.created_after),
            created_before=None if self.created_before is None else _utc(self.created_before),
        )


def filter_problems(exc: ValidationError, prefix: str | None = None) -> str:
    """Say what is wrong with a filter: ``<prefix>.<field>: <what>`` per problem, by ``; ``.

    Parameters
    ----------
    exc : ValidationError
        The error of :class:`SearchFilter`.
    prefix : str, optional
        Where the filter was (``"filter"`` for the upload form's JSON field); none for the
        listing's query parameters, which are the filter's fields themselves.
    """
    parts = []
    for err in exc.errors():
        loc = ".".join([*([prefix] if prefix else []), *(str(p) for p in err.get("loc", ()))])
        msg = str(err.get("msg", "invalid value")).removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


def _utc(when: datetime) -> datetime:
    """Return a filter time as an aware UTC datetime (a naive one is read as UTC)."""
    return when.replace(tzinfo=UTC) if when.tzinfo is None else when.astimezone(UTC)


MAX_EXAMPLES = 100
"""Most clip ids in ``positive``, and in ``negative``, of one search."""
MAX_NEGATIVE_WEIGHT = 10.0
"""Largest ``negative_weight`` a search accepts."""


def _example_ids(value: list[str] | None, field: str) -> list[str] | None:
    """Check a list of example clip ids: 1..MAX_EXAMPLES printable ids, none twice."""
    if value is None:
        return None
    if len(value) > MAX_EXAMPLES:
        raise ValueError(f"{field} may hold at most {MAX_EXAMPLES} clip ids, got {len(value)}")
    seen: set[str] = set()
    for pos, clip_id in enumerate(value):
        where = f"{field}[{pos}]"
        if not clip_id:
            raise ValueError(f"{where} must not be empty")
        _printable(clip_id, where)
        if clip_id in seen:
            raise ValueError(f"{where}: {shown(clip_id)} is listed twice in {field}")
        seen.add(clip_id)
    return value


MAX_LABEL_BATCH = 1000
"""Most items of one ``POST /v1/clips/labels``."""


class ClipLabelItem(BaseModel):
    """One clip to label in a batch."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(description="Clip id, `c_…`.", examples=["c_3k9x0q1v7m2a8d4f"])
    label: str = Field(description="The label (1-255 characters, no control character).")

    @field_validator("id")
    @classmethod
    def _id(cls, value: str) -> str:
        return _printable(value, "id") or value

    @field_validator("label")
    @classmethod
    def _label(cls, value: str) -> str:
        return _clean_text(value, "label") or value  # never None for a str


class ClipLabelBatch(BaseModel):
    """Labels for many clips, applied all together or not at all."""

    model_config = ConfigDict(extra="forbid")

    items: list[ClipLabelItem] = Field(
        description=f"1 to {MAX_LABEL_BATCH} clips, each at most once.",
        min_length=1,
        max_length=MAX_LABEL_BATCH,
    )

    @field_validator("items")
    @classmethod
    def _unique(cls, items: list[ClipLabelItem]) -> list[ClipLabelItem]:
        seen: set[str] = set()
        for item in items:
            if item.id in seen:
                raise ValueError(f"clip {shown(item.id)} appears more than once in items")
            seen.add(item.id)
        return items


class ClipLabelResult(_Out):
    """What a label batch did."""

    items: list[ClipOut] = Field(description="The clips after the change, in request order.")
    n_changed: int = Field(description="Clips whose label changed (the others had it already).")
    n_accepted_suggestions: int = Field(
        description="Changed clips whose new label was their suggestion (`accepted_suggestion`)."
    )


class ToLabelOut(_Out):
    """The "to label" queue: unlabeled ready clips, the most useful to label first."""

    items: list[ClipOut] = Field(description="Clips with their suggestions, best first.")
    n_unlabeled: int = Field(description="Unlabeled ready clips in the search index.")
    model_version: int | None = Field(
        description="Model whose metric ordered the queue; null: Euclidean."
    )


class SearchIn(BaseModel):
    """A k-NN search by a stored clip (``clip_id`` or ``clip_name``) or by examples."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"clip_id": "c_3k9x0q1v7m2a8d4f", "k": 10, "metric": "learned", "label": None},
                {"positive": ["c_3k9x0q1v7m2a8d4f", "c_8d4f3k9x0q1v7m2a"], "negative": []},
                {"clip_name": "HDM_bd_squat1Reps_001_120"},
            ]
        },
    )

    clip_id: str | None = Field(
        default=None,
        description="The query clip; it must be `ready`. Exactly one of `clip_id`, `clip_name` "
        "and `positive` is given.",
        min_length=1,
    )
    clip_name: str | None = Field(
        default=None,
        description="The query clip by its name, when exactly one live clip has it (404 when "
        "none does, 422 listing the candidates when several do).",
    )
    positive: list[str] | None = Field(
        default=None,
        description=f"More like these: 1..{MAX_EXAMPLES} ready clip ids, combined into one "
        "query in the space of the metric (the mean of their embeddings).",
    )
    negative: list[str] | None = Field(
        default=None,
        description=f"With `positive`: 0..{MAX_EXAMPLES} ready clip ids the results should not "
        "resemble; the query moves away from their mean by `negative_weight`.",
    )
    negative_weight: float = Field(
        default=DEFAULT_NEGATIVE_WEIGHT,
        ge=0.0,
        le=MAX_NEGATIVE_WEIGHT,
        allow_inf_nan=False,
        description="With `negative`: the query is `(1 + w) mean(positive) - w mean(negative)` "
        f"in the embedding; 0..{MAX_NEGATIVE_WEIGHT:g}, default {DEFAULT_NEGATIVE_WEIGHT} "
        "(measured, RESULTS.md).",
    )
    k: Annotated[int, _K_RULE] = 10
    metric: MetricName = Field(
        default="learned",
        description="`learned`: the active model (falls back to `euclidean` when none exists); "
        "`euclidean`: identity metric on the same normalised VGPD vectors.",
    )
    label: str | None = Field(
        default=None,
        description="Only return clips with this label (v1; an unknown one matches nothing). "
        "ANDed with `filter`.",
    )
    exclude_self: bool = Field(
        default=True,
        description="Leave the query clip out (with `positive`: every positive and negative).",
    )
    filter: SearchFilter | None = Field(
        default=None, description="Only return clips meeting every condition (see SearchFilter)."
    )
    offset: Annotated[int, _OFFSET_RULE] = 0
    cursor: str | None = Field(
        default=None,
        max_length=512,
        description="`next_cursor` of the previous page of this same query (instead of "
        "`offset`): 409 when the model changed since that page.",
    )
    explain: bool = _EXPLAIN_RULE
    explain_top: Annotated[int, _EXPLAIN_TOP_RULE] = DEFAULT_EXPLAIN_TOP
    target: SearchTarget = Field(
        default="clips",
        description="`clips`: the nearest clips; `segments`: the nearest time ranges inside "
        "the clips (windows of long takes), one per moment (added with issue 16).",
    )
    start_s: float | None = Field(
        default=None,
        allow_inf_nan=False,
        description="With `end_s` and `target: segments`: query by this time range of the "
        "clip, seconds from its first frame.",
    )
    end_s: float | None = Field(
        default=None,
        allow_inf_nan=False,
        description="End of the query range (exclusive), seconds; after `start_s`, within the "
        "clip.",
    )
    refine: bool | None = _REFINE_RULE
    refine_candidates: Annotated[int, _REFINE_CANDIDATES_RULE] | None = None

    @field_validator("clip_id", "label", "cursor")
    @classmethod
    def _text(cls, value: str | None, info: Any) -> str | None:
        return _printable(value, info.field_name)

    @field_validator("clip_name")
    @classmethod
    def _name(cls, value: str | None) -> str | None:
        return _clean_text(value, "clip_name")

    @field_validator("positive", "negative")
    @classmethod
    def _examples(cls, value: list[str] | None, info: Any) -> list[str] | None:
        return _example_ids(value, info.field_name)

    @model_validator(mode="after")
    def _one_query(self) -> SearchIn:
        given = [f for f in ("clip_id", "clip_name", "positive") if getattr(self, f) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of clip_id, clip_name and positive (the query), got "
                + (" and ".join(given) if given else "none")
            )
        if self.positive is not None and not self.positive:
            raise ValueError("positive must hold at least one clip id")
        if self.negative is not None and self.positive is None:
            raise ValueError("negative goes with positive (more like these), not with " + given[0])
        both = sorted(set(self.positive or ()) & set(self.negative or ()))
        if both:
            raise ValueError(
                f"clip {shown(both[0])} is both positive and negative"
                + (f" ({len(both)} clips are)" if len(both) > 1 else "")
            )
        return self

    @model_validator(mode="after")
    def _one_position(self) -> SearchIn:
        if self.cursor is not None and "offset" in self.model_fields_set:
            raise ValueError("send offset or cursor, not both (the cursor holds the offset)")
        return self

    @model_validator(mode="after")
    def _range(self) -> SearchIn:
        if (self.start_s is None) != (self.end_s is None):
            raise ValueError("start_s and end_s go together: give both, or neither")
        if self.start_s is not None and self.target != "segments":
            raise ValueError("start_s/end_s: a query range needs target 'segments'")
        if self.target != "segments":
            _refine_needs_segments(self.refine, self.refine_candidates)
        if self.target == "segments":
            unsupported = [
                f
                for f in ("positive", "filter", "cursor", "explain")
                if getattr(self, f) not in (None, False)
            ]
            if "offset" in self.model_fields_set and self.offset:
                unsupported.append("offset")
            if unsupported:
                raise ValueError(
                    f"target 'segments' takes a clip_id or clip_name query (with label, k, "
                    f"metric, exclude_self, start_s/end_s), not {', '.join(unsupported)}"
                )
        if self.start_s is not None and self.end_s is not None:
            if self.start_s < 0:
                raise ValueError(f"start_s: must be >= 0, got {self.start_s:g}")
            if self.end_s <= self.start_s:
                raise ValueError(
                    f"end_s: must be after start_s ({self.start_s:g}), got {self.end_s:g}"
                )
        return self


class SearchBatchIn(BaseModel):
    """Several searches by stored clips, answered together under one model version."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "queries": [
                        {"clip_id": "c_3k9x0q1v7m2a8d4f", "k": 5},
                        {"clip_id": "c_8d4f3k9x0q1v7m2a", "k": 5, "filter": {"labels": ["run"]}},
                    ]
                }
            ]
        },
    )

    queries: list[SearchIn] = Field(
        min_length=1,
        max_length=MAX_BATCH_QUERIES,
        description=f"1..{MAX_BATCH_QUERIES} searches, each as the body of `POST /v1/search`.",
    )


# ------------------------------------------------------------------------- multipart forms

FilePart = Annotated[
    InstanceOf[UploadedFile], WithJsonSchema({"type": "string", "format": "binary"})
]
"""A file part of a multipart form (read under the upload limit by :mod:`service.api.uploads`)."""


def _form_text(value: str, info: ValidationInfo) -> str:
    return _clean_text(value, info.field_name or "value") or value


def _form_printable(value: str, info: ValidationInfo) -> str:
    return _printable(value, info.field_name or "value") or value


FormText = Annotated[str, AfterValidator(_form_text)]
"""A label or name: at most ``MAX_TEXT`` characters (the column's size), no control character."""

PrintableText = Annotated[str, AfterValidator(_form_printable)]
"""A filter value: no control character, any length (a long one matches nothing)."""


class FormModel(BaseModel):
    """Base of the model of a multipart form: its files and text fields, by part name.

    The route reads the body itself, under the upload limit
    (:func:`service.api.routes._forms.read_form`), and validates the parts with the model; a blank
    text field counts as absent, and the ``/docs`` body is generated from the model
    (:func:`service.api.routes._forms.multipart_body`).
    With ``extra="forbid"`` a part the model does not name is refused with 422.
    """

    model_config = ConfigDict(extra="forbid")

    @field_validator("*", mode="before")
    @classmethod
    def _strip(cls, value: Any) -> Any:
        return value.strip() if isinstance(value, str) else value


class ClipUploadForm(FormModel):
    """The multipart form of ``POST /v1/clips``."""

    file: FilePart = Field(
        description="The motion: BVH, AMC (with `skeleton`), C3D, joint arrays (NPZ/JSON), "
        "or a zip of one .asf and its .amc files."
    )
    skeleton: FilePart | None = Field(
        default=None, description="The .asf skeleton of an AMC `file`."
    )
    label: FormText | None = Field(default=None, description="Class label (optional).")
    name: FormText | None = Field(
        default=None, description="Display name (default: the file name)."
    )


def _refine_needs_segments(refine: bool | None, candidates: int | None) -> None:
    if refine is not None or candidates is not None:
        name = "refine" if refine is not None else "refine_candidates"
        raise ValueError(f"{name}: refining hits needs target 'segments'")


class SearchUploadForm(FormModel):
    """The multipart form of ``POST /v1/search/upload``."""

    file: FilePart = Field(description="The query motion.")
    skeleton: FilePart | None = Field(default=None, description="ASF of an AMC.")
    k: Annotated[int, _K_RULE, ASCII_FORM_INT] = 10
    metric: MetricName = Field(default="learned", description="As for `POST /v1/search`.")
    label: PrintableText | None = Field(
        default=None, description="Only return clips with this label."
    )
    name: FormText | None = Field(
        default=None, description="Name echoed in `query` (default: file name)."
    )
    target: SearchTarget = Field(
        default="clips", description="As for `POST /v1/search` (added with issue 16)."
    )
    refine: bool | None = _REFINE_RULE
    refine_candidates: Annotated[int, _REFINE_CANDIDATES_RULE, ASCII_FORM_INT] | None = None
    filter: PrintableText | None = Field(
        default=None,
        description='The JSON of a SearchFilter, as in `POST /v1/search` (`{"labels": ["walk"]}`).',
    )
    offset: Annotated[int, _OFFSET_RULE, ASCII_FORM_INT] = 0
    cursor: PrintableText | None = Field(
        default=None, description="`next_cursor` of the previous page of this query and file."
    )

    @field_validator("filter")
    @classmethod
    def _filter_json(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                SearchFilter.model_validate_json(value)
            except ValidationError as exc:
                raise ValueError(filter_problems(exc, "filter")) from None
        return value

    @model_validator(mode="after")
    def _one_position(self) -> SearchUploadForm:
        if self.cursor is not None and "offset" in self.model_fields_set:
            raise ValueError("send offset or cursor, not both (the cursor holds the offset)")
        return self

    @model_validator(mode="after")
    def _refine_target(self) -> SearchUploadForm:
        if self.target != "segments":
            _refine_needs_segments(self.refine, self.refine_candidates)
        return self

    def search_filter(self) -> SearchFilter | None:
        """Return the parsed ``filter`` field."""
        return None if self.filter is None else SearchFilter.model_validate_json(self.filter)

    explain: bool = _EXPLAIN_RULE
    explain_top: Annotated[int, _EXPLAIN_TOP_RULE, ASCII_FORM_INT] = DEFAULT_EXPLAIN_TOP


class ExplainShare(BaseModel):
    """One feature group's part of a hit's distance (``explain``)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "group": "left arm angles (variation)",
                    "share": 0.41,
                    "block": "vgpd",
                    "key": "vgpd.angles.left_arm",
                }
            ]
        }
    )

    group: str = Field(description="The group's readable name, unique within the descriptor.")
    share: float = Field(
        description="Its signed share of the squared distance: c_g / d^2 with "
        "c_g = delta_g^T M delta; the shares of all the descriptor's groups sum to 1, and a "
        "negative one pulls the clips together under the learned metric."
    )
    block: str = Field(description="The descriptor block of its features (`vgpd`, `pose_mean`, …).")
    key: str = Field(description="Stable identifier of the group (`vgpd.angles.left_arm`).")


class SearchHit(BaseModel):
    """One result of a search."""

    clip_id: str
    distance: float = Field(description="Distance under the answer's metric; non-decreasing.")
    label: str | None
    name: str
    explain: list[ExplainShare] | None = Field(
        default=None,
        exclude_if=lambda value: value is None,  # absent unless the search asked for it
        description="Only with `explain` (absent otherwise): the `explain_top` groups of largest "
        "share, largest first; empty when the distance is 0.",
    )


class SearchQuery(BaseModel):
    """What the answer was computed for: a stored clip, an upload's name, or the examples.

    ``{"clip_id": …}``; ``{"name": …}`` of an upload; ``{"clip_id": …, "clip_name": …}`` for a
    search by name; ``{"positive": […], "negative": […]}`` for one by examples.
    """

    model_config = ConfigDict(json_schema_extra={"examples": [{"clip_id": "c_3k9x0q1v7m2a8d4f"}]})

    clip_id: str | None = Field(default=None, description="The stored query clip.")
    name: str | None = Field(default=None, description="The uploaded query file's name.")
    start_s: float | None = Field(default=None, description="Start of the query range, s.")
    end_s: float | None = Field(default=None, description="End of the query range, s.")
    clip_name: str | None = Field(
        default=None, description="The name searched by (`clip_id` is the clip it names)."
    )
    positive: list[str] | None = Field(default=None, description="The positive examples.")
    negative: list[str] | None = Field(
        default=None, description="The negative examples, when any were given."
    )

    @model_serializer(mode="wrap")
    def _drop_unset(self, handler: Any) -> dict[str, Any]:
        return {k: v for k, v in handler(self).items() if v is not None}


class SearchOut(BaseModel):
    """A search answer, computed wholly under the model version it names."""

    model_version: int | None = Field(
        description="The model whose scale (and W for `learned`) was used; null when no model "
        "exists yet (then the scale is fitted on all ready clips)."
    )
    descriptor: str = Field(
        description="The clip descriptor (`name@version`) of every vector compared: the model's, "
        "or without one the library's Euclidean descriptor.",
        examples=["vgpd@1"],
    )
    metric: MetricName = Field(description="The metric actually used.")
    query: SearchQuery
    results: list[SearchHit]
    offset: int = Field(default=0, description="Rank (0-based) of the first result.")
    next_cursor: str | None = Field(
        default=None,
        description="Pass as `cursor` (with the same query) for the next page; null when this "
        "page was not full or the next would pass the paging window.",
    )


class SearchBatchOut(BaseModel):
    """The answers of a batch, in the order of its queries, all under one model version."""

    model_version: int | None = Field(description="As in `SearchOut`: the same for every answer.")
    descriptor: str = Field(description="As in `SearchOut`.")
    answers: list[SearchOut]


class SearchSegmentHit(BaseModel):
    """One result of a segment search: a time range of a clip (added with issue 16)."""

    clip_id: str
    start_s: float = Field(description="Start of the range, seconds from the clip's first frame.")
    end_s: float = Field(description="End of the range (exclusive), seconds.")
    distance: float = Field(description="Distance under the answer's metric; non-decreasing.")
    label: str | None = Field(description="The clip's label.")
    name: str = Field(description="The clip's name.")


class SearchSegmentsOut(BaseModel):
    """A segment search answer, computed wholly under the model version it names."""

    model_version: int | None = Field(
        description="The model whose scale (and W for `learned`) embedded the query and every "
        "window; null when no model exists yet."
    )
    descriptor: str = Field(description="The clip descriptor of the query and the windows.")
    metric: MetricName = Field(description="The metric actually used.")
    target: Literal["segments"] = "segments"
    query: SearchQuery
    results: list[SearchSegmentHit]
    windows: int = Field(description="Windows searched (of the clips that have windows).")
    clips_without_windows: int = Field(
        description="Indexed clips whose windows are not computed yet (ingested before "
        "segment search, or made under another window layout): `POST /v1/admin/reindex` "
        "computes them."
    )
    refined: int = Field(
        default=0,
        description="Hits of the answer whose range was refined from their clip's frames (0 "
        "with `refine: false`; fewer than `refine_candidates` when a budget ran out, a clip's "
        "file could not be read, or the second suppression dropped a refined hit).",
    )


class FittedConfig(_Out):
    """The configuration the stored model was actually fitted with."""

    params: dict[str, Any] = Field(
        description="The parameters asked for (grid entry, then the retrain's overrides)."
    )
    applied: dict[str, Any] = Field(
        default_factory=dict,
        description="What the fit applied (the learner's `fitted_config_`): β weights as used "
        "(0 for a term that was off), `semi_supervised`, `n_components`, `rank`, clip counts, "
        "`fallback`, and the caps `max_rank`, `max_unlabeled`.",
    )
    semi_supervised: bool | None = Field(
        default=None, description="False when the fit fell back to supervised-only."
    )
    fallback: str | None = Field(
        default=None,
        description="Why a requested term was dropped (e.g. no unlabeled clips), None if none.",
    )


class ClassCount(_Out):
    """Labeled clips of one class in the training snapshot."""

    label: str
    n_clips: int = Field(description="Labeled clips of the class the training used.")
    n_fit: int = Field(description="Of them, fitted during model selection.")
    n_validation: int = Field(description="Of them, held back as validation queries.")


class LeftOutClass(_Out):
    """A class the training could not use fully, and why."""

    label: str
    n_clips: int = Field(description="Labeled ready clips of the class.")
    reason: str


class PairedDifference(_Out):
    """Mean per-query difference of validation R-precision (new minus other), same queries."""

    mean: float
    se: float | None = Field(
        description="Standard error `std(d, ddof=1) / sqrt(n)`; None below two queries."
    )
    n_queries: int
    tie_se: float = Field(description="A tie when `|mean| <= tie_se * se` (METHOD.md sec 5.4).")
    verdict: Literal["better", "worse", "tie"]


class ValidationReport(_Out):
    """Validation R-precision of the new model, the active one and Euclidean on the same queries.

    Every figure is measured on labeled clips held back from the fits, never on training clips.
    """

    n_queries: int = Field(description="Held-back labeled clips scored.")
    new: float = Field(description="R-precision of the new model's configuration.")
    euclidean: float = Field(description="R-precision of Euclidean on the same queries.")
    active: float | None = Field(
        default=None, description="R-precision of the active model's configuration (see basis)."
    )
    active_version: int | None = None
    active_basis: str | None = Field(
        default=None,
        description="How `active` was measured: the active model's configuration refitted on "
        "the same clips (the stored model was fitted on these queries, so its own score on them "
        "would be a training-set figure), or why there is no paired comparison.",
    )
    new_minus_euclidean: PairedDifference
    new_minus_active: PairedDifference | None = None


class TrainingSet(_Out):
    """Which clips the model was fitted on, as a fingerprint."""

    sha256: str = Field(description="Hash of the sorted (clip, label) pairs fitted.")
    n_labeled: int
    n_unlabeled: int
    n_classes: int


class FeedbackReport(_Out):
    """What a training did with the stored feedback pairs (METHOD.md sec 5.7)."""

    n_must_link: int = Field(description="Must-link pairs used (both clips in the snapshot).")
    n_cannot_link: int = Field(description="Cannot-link pairs used.")
    n_skipped: int = Field(
        description="Pairs left out: a clip not in the training snapshot (not ready, deleted "
        "since, no vector of the descriptor, or unusable features)."
    )
    weight: float = Field(description="`feedback_weight` applied (0: the pairs were ignored).")


class LongTakesReport(_Out):
    """Unlabeled clips the training left out for their length (METHOD.md sec 5.9)."""

    n_clips: int = Field(
        description="Unlabeled clips longer than `threshold_s` left out of the training (long "
        "takes: searched by their segments, never an atom of the semi-supervised terms)."
    )
    clips: list[str] = Field(description="Their public ids (at most 20).")
    threshold_s: float | None = Field(
        description="`factor` x `longest_labeled_s`: an unlabeled clip longer than this is left "
        "out; null without labeled clips (nothing is left out)."
    )
    longest_labeled_s: float | None = Field(description="The longest labeled clip, seconds.")
    factor: float = Field(description="The rule's factor (2.5).")
    note: str | None = Field(description="What was left out and why; null when nothing was.")


class ModelReport(_Out):
    """What a training run fitted and measured (API.md ``ModelReport``)."""

    fitted: FittedConfig
    classes: list[ClassCount] = Field(description="Per-class label counts, by label.")
    left_out: list[LeftOutClass] = Field(
        description="Classes without a validation query, or left out of the training, and why."
    )
    validation: ValidationReport
    training_set: TrainingSet
    feedback: FeedbackReport | None = Field(
        default=None,
        description="The feedback pairs the training used and skipped; absent for a model "
        "trained before feedback existed (its report is answered as it was stored).",
    )
    long_takes: LongTakesReport | None = Field(
        default=None,
        description="The unlabeled clips left out for their length (long takes); absent for a "
        "model trained before the rule existed.",
    )

    @model_serializer(mode="wrap")
    def _drop_missing_feedback(self, handler: Any) -> dict[str, Any]:
        out = handler(self)
        for key in ("feedback", "long_takes"):
            if out.get(key) is None:
                out.pop(key, None)
        return out


class ModelOut(_Out):
    """One trained metric (API.md ``Model``)."""

    version: int
    status: Literal["training", "ready", "failed"]
    active: bool
    descriptor: str = Field(
        description="The clip descriptor (`name@version`) the model was trained on; searches "
        "under it use the clips' vectors of that descriptor only.",
        examples=["vgpd@1"],
    )
    created_at: datetime
    finished_at: datetime | None
    params: dict[str, Any]
    n_labeled: int | None
    n_unlabeled: int | None
    n_classes: int | None
    metrics: dict[str, Any] | None = Field(
        description="`validation` and `euclidean_baseline` scores (R-precision, mAP, 1-NN)."
    )
    error: str | None
    activation_note: str | None = Field(
        default=None, description="Why the training job did or did not activate this model."
    )
    report: ModelReport | None = Field(
        default=None,
        description="What the training fitted and measured on held-back clips; None for a "
        "model still training, failed, or trained before reports were recorded.",
    )


class ModelItems(_Out):
    """Every model, newest first."""

    items: list[ModelOut]


MAX_ITER = 1000
"""Largest ``max_iter`` a retrain accepts: beyond it a fit only burns the training lane."""
MIN_TOL = 1e-12
"""Smallest ``tol`` a retrain accepts: below it the stopping test cannot pass in float64, so
every fit would run to ``max_iter``."""
MAX_BETA = 1e3
"""Largest weight of a term (``beta_s``, ``beta_g``, ``beta_sr``) a retrain accepts."""
MAX_RIDGE = 10.0
"""Largest ``ridge`` (the γ of METHOD.md sec 7.3) a retrain accepts."""

if TYPE_CHECKING:  # the choices are the library's data; a type checker sees plain strings
    _Residuals = str
    _TermScaling = str
    _Norm = str
    _SrDictionary = str
    _Init = str
else:
    _Residuals = Literal[PARAM_CHOICES["residuals"]]
    _TermScaling = Literal[PARAM_CHOICES["term_scaling"]]
    _Norm = Literal[PARAM_CHOICES["norm"]]
    _SrDictionary = Literal[PARAM_CHOICES["sr_dictionary"]]
    _Init = Literal[PARAM_CHOICES["init"]]

_Beta = Annotated[float, Field(ge=0.0, le=MAX_BETA)]
_Share = Annotated[float, Field(gt=0.0, lt=1.0)]

_BOUNDS = (
    (annotated_types.Gt, "gt", ">"),
    (annotated_types.Ge, "ge", ">="),
    (annotated_types.Lt, "lt", "<"),
    (annotated_types.Le, "le", "<="),
)
_TYPE_RULES = {
    "int_type": "must be an integer",
    "float_type": "must be a finite number",
    "finite_number": "must be a finite number",
    "bool_type": "must be true or false",
}


NOT_TRAINING_PARAMS = frozenset({"progress", "augment_weight", "augment_terms"})
"""Learner parameters a retrain cannot set: the job's progress callback, and the weight and terms
of augmented samples, which the train job has none of (RESULTS.md, "Train-time augmentation")."""


class TrainingParams(BaseModel):
    """Learner parameters of a retrain (METHOD.md secs 5-7); only the ones sent override the grid.

    A bad value is 422 naming the parameter, the value and the rule, e.g.
    `params.max_iter=10000 is out of range (must be >= 1 and <= 1000)`.
    """

    # Types, lower bounds and string choices are the learner's (SemiSupervisedTraceRatio.
    # _validate_params; the choices are kinemetric.learn.trace_ratio.PARAM_CHOICES). The service
    # adds only caps on what one request may cost or ask: max_iter <= MAX_ITER, tol >= MIN_TOL,
    # the term weights <= MAX_BETA, ridge in (0, MAX_RIDGE], n_components below the GPD length.
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    n_components: int | None = Field(
        default=None,
        ge=1,
        le=N_GPD_FEATURES - 1,
        description="Dimension of the learned space; null: chosen from the data.",
    )
    beta_s: Annotated[float, Field(gt=0.0, le=MAX_BETA)] = Field(
        default=1.0, description="Weight of the same-class term (B needs it: > 0)."
    )
    beta_g: _Beta = Field(default=0.03, description="Weight of the group-lasso term.")
    beta_sr: _Beta = Field(default=0.1, description="Weight of the sparse-coding term.")
    rho_g: _Share = Field(default=0.1, description="Group-lasso penalty share, in (0, 1).")
    rho_s: _Share = Field(default=0.1, description="Sparse-coding penalty share, in (0, 1).")
    ridge: Annotated[float, Field(gt=0.0, le=MAX_RIDGE)] = Field(
        default=1e-2, description="Ridge γ added to B (METHOD.md sec 7.3)."
    )
    residuals: _Residuals = "debiased"
    term_scaling: _TermScaling = "mean"
    norm: _Norm = "global_robust"
    sr_dictionary: _SrDictionary = "unlabeled"
    sr_exclude_group_atoms: bool = False
    positive: bool = False
    max_rank: int | None = Field(
        default=512, ge=2, description="Rank of the reduced span; null: full."
    )
    max_unlabeled: int | None = Field(
        default=2000, ge=2, description="Unlabeled clips sampled into the terms; null: all."
    )
    nullspace_first: bool = False
    init: _Init = "zero"
    tol: Annotated[float, Field(ge=MIN_TOL, le=1.0)] = Field(
        default=1e-10, description="Stopping tolerance of the trace-ratio iteration."
    )
    max_iter: Annotated[int, Field(ge=1, le=MAX_ITER)] = Field(
        default=100, description="Most trace-ratio iterations."
    )
    feedback_weight: _Beta = Field(
        default=DEFAULT_FEEDBACK_WEIGHT,
        description="Weight of one feedback pair against one pair of labeled clips "
        "(METHOD.md sec 5.7); 0 ignores the feedback. When not sent, the server's "
        "`KINEMETRIC_FEEDBACK_WEIGHT`.",
    )

    @model_validator(mode="wrap")
    @classmethod
    def _one_message(cls, data: Any, handler: ValidatorFunctionWrapHandler) -> TrainingParams:
        if isinstance(data, dict):
            unknown = sorted(set(data) - set(cls.model_fields), key=str)
            if unknown:
                raise ValueError(
                    f"params.{unknown[0]}: unknown training parameter {shown(unknown[0])}; "
                    f"known: {', '.join(cls.model_fields)}"
                )
        try:
            return handler(data)
        except ValidationError as exc:
            raise ValueError(cls._message(exc.errors()[0], data)) from None

    @classmethod
    def _message(cls, error: Any, data: Any) -> str:
        """Say what is wrong with one parameter in the words of the rule it broke."""
        if not error["loc"] or not isinstance(data, dict):
            return f"params: {error['msg']}"
        name = str(error["loc"][0])
        where = f"params.{name}={shown(data.get(name))}"
        kind = error["type"]
        if kind == "literal_error":
            choices = PARAM_CHOICES.get(name, ())
            return f"{where} is not one of {', '.join(choices)}"
        if kind in _TYPE_RULES:
            return f"{where} {_TYPE_RULES[kind]}"
        if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
            bounds = [
                f"{sign} {getattr(rule, attr)}"
                for rule in cls.model_fields[name].metadata
                for rule_type, attr, sign in _BOUNDS
                if isinstance(rule, rule_type)
            ]
            return f"{where} is out of range (must be {' and '.join(bounds)})"
        return f"{where}: {error['msg']}"


class RetrainIn(BaseModel):
    """Options of a training run."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"params": {"n_components": 50}, "activate": "auto"}]},
    )

    params: TrainingParams | None = Field(
        default=None,
        description="Learner parameters overriding the model-selection grid (only the ones "
        "sent count); unknown names and out-of-range values are refused with 422.",
    )
    activate: ActivateMode = Field(
        default="auto",
        description="`auto`: activate when training succeeds, validation R-precision is not "
        "below Euclidean's, and it beats the active model's configuration on the same held-back "
        "queries by more than 2 standard errors (a tie keeps the active model unless the clips "
        "changed since it was fitted; see `activation_note`); `always`; `never`.",
    )
    descriptor: str | None = Field(
        default=None,
        max_length=64,
        description="The clip descriptor to train on, a name (`motion`, `vgpd`) or `name@version`; "
        "by default the configured one (`KINEMETRIC_DESCRIPTOR`). The ready clips need vectors "
        "of it (`POST /v1/admin/reindex`).",
        examples=["motion"],
    )

    @field_validator("descriptor")
    @classmethod
    def _descriptor_text(cls, value: str | None) -> str | None:
        return _printable(value, "descriptor")

    @field_validator("params", mode="before")
    @classmethod
    def _params_text(cls, value: Any) -> Any:
        _printable_json(value, "params")
        return value


class RetrainOut(BaseModel):
    """The accepted training job and the version it will write."""

    job_id: str
    model_version: int


class ReindexIn(BaseModel):
    """Options of a reindex."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"descriptor": "motion"}]}
    )

    descriptor: str | None = Field(
        default=None,
        max_length=64,
        description="The clip descriptor to compute, a name (`motion`, `vgpd`) or `name@version`; "
        "by default the configured one (`KINEMETRIC_DESCRIPTOR`). An unknown name is refused "
        "with 422 naming the known ones.",
        examples=["motion"],
    )

    @field_validator("descriptor")
    @classmethod
    def _descriptor_text(cls, value: str | None) -> str | None:
        return _printable(value, "descriptor")


class ReindexOut(BaseModel):
    """The accepted reindex job."""

    job_id: str
    descriptor: str = Field(description="The descriptor (`name@version`) the job computes.")
    clips: int = Field(
        description="Ready clips without a vector of that descriptor, which the job computes."
    )
    windows: int = Field(
        default=0,
        description="Ready clips without windows of that descriptor (segment search), which "
        "the job computes too (added with issue 16).",
    )


class JobOut(_Out):
    """A background job (ingest, train or reindex)."""

    id: str
    kind: Literal["ingest", "train", "reindex"]
    status: Literal["queued", "running", "done", "failed", "cancelled"]
    attempts: int
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    progress: float = Field(ge=0.0, le=1.0)
    message: str | None = Field(default=None, description="What the job is doing now.")
    clip_id: str | None = Field(default=None, description="The clip an ingest job reads.")
    model_version: int | None = Field(default=None, description="The model a train job writes.")
    descriptor: str | None = Field(
        default=None,
        description="The descriptor (`name@version`) a reindex job computes, or a train job "
        "trains on.",
    )
    trigger: Literal["admin", "reindex", "auto"] | None = Field(
        default=None,
        description="Who queued a train job: `admin` (`POST /v1/admin/retrain`), `reindex` (the "
        "end of a reindex) or `auto` (the worker's auto-retrain policy); null for other kinds "
        "and for train jobs queued before this field existed.",
    )
    reason: str | None = Field(
        default=None,
        description="Why a train job was queued, when its trigger said "
        "(`auto: 12 labels changed since model 3`).",
    )


class JobItems(_Out):
    """The newest jobs, newest first."""

    items: list[JobOut]


class HealthOut(BaseModel):
    """Liveness."""

    status: Literal["ok"] = "ok"
    version: str | None = Field(
        default=None, description="The server's package version (`kinemetric` on PyPI terms)."
    )


class ReadyOut(BaseModel):
    """Readiness: the database answers and its schema is at the newest migration."""

    status: Literal["ready"] = "ready"
    schema_revision: str | None = None


class BlobCollectionOut(BaseModel):
    """What one collection of unreferenced blobs did (``POST /v1/admin/blobs/gc``)."""

    checked: int = Field(ge=0, description="Blobs looked at.")
    deleted: int = Field(ge=0, description="Blobs removed: no live clip or running job names them.")
    bytes_freed: int = Field(ge=0, description="Their total size in bytes.")
    kept_young: int = Field(
        ge=0, description="Unreferenced blobs kept because they are younger than `grace_s`."
    )


# ------------------------------------------------------------------------- relevance feedback

MAX_FEEDBACK_ITEMS = 200
"""Most judged hits one ``POST /v1/feedback`` may carry (a search answer has at most
``MAX_SEARCH_K`` hits; a UI posts one or a page of them)."""
MAX_ID_CHARS = 64
"""Longest clip id a feedback body may name (public ids are 18 characters)."""


class FeedbackItemIn(BaseModel):
    """One judged hit of a search answer."""

    model_config = ConfigDict(extra="forbid")

    clip_id: str = Field(
        min_length=1, max_length=MAX_ID_CHARS, description="The hit (a stored clip)."
    )
    relevant: bool = Field(
        strict=True,
        description="true: relevant to the query (a must-link pair); false: not relevant (a "
        "cannot-link pair).",
    )

    @field_validator("clip_id")
    @classmethod
    def _text(cls, value: str) -> str:
        return _printable(value, "clip_id") or value


class FeedbackIn(BaseModel):
    """Relevance judgements on the hits of one search answer by a stored clip."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "query_clip_id": "c_3k9x0q1v7m2a8d4f",
                    "model_version": 3,
                    "items": [
                        {"clip_id": "c_8w1m0c5t2z9y4e7r", "relevant": True},
                        {"clip_id": "c_0p4n7s2k6v1b9q3x", "relevant": False},
                    ],
                }
            ]
        },
    )

    query_clip_id: str = Field(
        min_length=1,
        max_length=MAX_ID_CHARS,
        description="The stored query clip of the answer (an uploaded query has no stored clip, "
        "so it cannot be judged).",
    )
    model_version: int | None = Field(
        default=None,
        ge=1,
        description="The answer's `model_version` (null for a Euclidean answer without a model).",
    )
    items: list[FeedbackItemIn] = Field(
        min_length=1,
        max_length=MAX_FEEDBACK_ITEMS,
        description=f"The judged hits, 1..{MAX_FEEDBACK_ITEMS}; a clip at most once.",
    )

    @field_validator("query_clip_id")
    @classmethod
    def _query_text(cls, value: str) -> str:
        return _printable(value, "query_clip_id") or value

    @model_validator(mode="after")
    def _consistent(self) -> FeedbackIn:
        seen: dict[str, bool] = {}
        for pos, item in enumerate(self.items):
            if item.clip_id == self.query_clip_id:
                raise ValueError(
                    f"items[{pos}].clip_id {shown(item.clip_id)} is the query clip itself: a "
                    "clip cannot be paired with itself"
                )
            if seen.get(item.clip_id, item.relevant) != item.relevant:
                raise ValueError(
                    f"items[{pos}]: clip {shown(item.clip_id)} is marked both relevant and not "
                    "relevant in one call"
                )
            seen[item.clip_id] = item.relevant
        return self


class FeedbackOut(BaseModel):
    """One stored feedback pair (API.md "Feedback")."""

    id: str = Field(description="`f_…`; `DELETE /v1/feedback/{id}` removes the pair.")
    query_clip_id: str = Field(description="The clip that was the query.")
    clip_id: str = Field(description="The judged hit.")
    relevant: bool
    kind: Literal["must_link", "cannot_link"] = Field(
        description="How training uses the pair: `must_link` (relevant) joins the same-class "
        "pairs, `cannot_link` the different-class pairs (METHOD.md sec 5.7)."
    )
    model_version: int | None = Field(description="The model of the answer judged.")
    principal: str = Field(
        description="Who judged: `admin`, `key:<first 12 hex digits of the API key's SHA-256>`, "
        "or `anonymous` on a server without API keys."
    )
    created_at: datetime = Field(description="When the pair was first judged.")
    updated_at: datetime = Field(description="When its current judgement was recorded.")


class FeedbackRecorded(FeedbackOut):
    """A stored pair and what this call did to it."""

    outcome: Literal["created", "replaced", "unchanged"] = Field(
        description="`created`: a new pair; `replaced`: the pair was stored with the opposite "
        "judgement, which this one replaced (the newest wins); `unchanged`: stored already with "
        "the same judgement (a repeat changes nothing)."
    )


class FeedbackPostOut(BaseModel):
    """What ``POST /v1/feedback`` stored, item by item in the order sent."""

    items: list[FeedbackRecorded]
    created: int
    replaced: int
    unchanged: int


class LabelCount(BaseModel):
    """One label and how many live clips carry it."""

    label: str
    n_clips: int = Field(ge=0, description="Live clips with this label, whatever their status.")
    n_ready: int = Field(ge=0, description="Of them, `ready` (searchable and used by training).")


class LabelItems(BaseModel):
    """Every label of the live clips, sorted by label (code point order)."""

    items: list[LabelCount]
