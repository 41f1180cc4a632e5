"""Admin routes over the collected data: agreement statistics and the dataset export.

``GET /api/v1/admin/agreement`` and ``GET /api/v1/admin/export`` (docs/export.md). Both need
the admin role; a rater or operator gets 403 before anything is read.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from pydantic import BaseModel, Field

from server import auth
from server.agreement import DEFAULT_METRIC, agreement_from_db
from server.api.deps import AdminUser, AppContext, Ctx, StrictRoute
from server.api.errors import ERROR_RESPONSES
from server.api.schemas import INT32_MAX, Digits
from server.export import dataset, pseudonyms, reading, scratch, segments, tables
from server.judgements import iter_batches

router = APIRouter(
    prefix="/admin", tags=["admin"], responses=ERROR_RESPONSES, route_class=StrictRoute
)

MetricName = Literal["nominal", "ordinal", "interval"]


class AlphaOut(BaseModel):
    alpha: float | None = Field(description="Krippendorff's alpha; null when undefined")
    metric: MetricName
    pairable_units: int = Field(description="queries with judgements from at least two raters")
    pairable_values: int = Field(description="judgements on those queries")
    observed_disagreement: float | None
    expected_disagreement: float | None
    undefined_reason: str | None = Field(
        description="why alpha is null: no pairable values, or no variation at all"
    )


class RaterAgreementOut(BaseModel):
    rater_id: int
    name: str | None
    n_judgements: int
    n_compared: int = Field(description="judged pairs that another rater judged too")
    n_consensus: int = Field(description="of those, pairs whose other raters have a plurality")
    consensus_agreement: float | None = Field(
        description="fraction equal to the other raters' plurality label (leave-one-out)"
    )
    consensus_mean_abs_diff: float | None = Field(
        description="mean |preference - mean of the other raters'|"
    )
    n_gold: int
    gold_agreement: float | None = Field(description="fraction equal to the gold answer")
    gold_mean_abs_diff: float | None


class AgreementOut(BaseModel):
    label_convention: str
    metric: MetricName
    alpha: float | None = Field(description="alpha for `metric`")
    alphas: dict[str, AlphaOut]
    n_judgements: int
    n_units: int = Field(description="queries with at least one judgement")
    n_gold_units: int
    as_of_judgement_id: int
    raters: list[RaterAgreementOut]


@router.get("/agreement", response_model=AgreementOut)
def agreement(
    user: AdminUser,
    ctx: Ctx,
    metric: MetricName = DEFAULT_METRIC,
    include_gold: Annotated[
        bool, Query(description="count gold pairs in alpha and the consensus scores")
    ] = True,
) -> AgreementOut:
    """Krippendorff's alpha over raters (interval metric by default; nominal and ordinal
    beside it) and each rater's agreement with the leave-one-out consensus and gold pairs.
    Raters are listed by id and name."""
    as_of = reading.max_judgement_id(ctx.db)
    report = agreement_from_db(
        ctx.db, metric=metric, include_gold=include_gold, as_of_judgement_id=as_of
    ).to_json()
    ids = [r["rater"] for r in report["raters"]]
    with ctx.db.read() as session:
        names = auth.rater_names(session, ids)
    raters = [
        RaterAgreementOut(
            rater_id=r["rater"],
            name=names.get(r["rater"]),
            **{k: v for k, v in r.items() if k != "rater"},
        )
        for r in report["raters"]
    ]
    report.update(raters=raters, as_of_judgement_id=as_of)
    return AgreementOut(**report)


_MEDIA = {"jsonl": "application/x-ndjson", "parquet": "application/vnd.apache.parquet"}


@router.get(
    "/export",
    response_class=StreamingResponse,
    responses={
        200: {
            "description": "one table of the export (docs/export.md)",
            "content": {
                "application/x-ndjson": {},
                "application/vnd.apache.parquet": {},
                "application/json": {},
            },
        }
    },
)
def export_table(
    user: AdminUser,
    ctx: Ctx,
    format: Annotated[Literal["jsonl", "parquet"], Query(description="file format")] = "parquet",
    table: Annotated[
        Literal["judgements", "pairs", "metadata"], Query(description="which file of the export")
    ] = "judgements",
    as_of: Annotated[
        int | None,
        Query(ge=0, le=INT32_MAX, description="include judgements with id <= this (snapshot)"),
        Digits,
    ] = None,
):
    """One file of the dataset export: every judgement with both segments' arrays, the
    per-pair aggregate, or the metadata. The response header ``X-Fapl-As-Of-Judgement-Id``
    names the snapshot; pass it as ``as_of`` to fetch the other tables of the same set."""
    db = ctx.db
    snapshot = reading.max_judgement_id(db) if as_of is None else as_of
    deployment_salt = pseudonyms.salt_from_env()
    salt = deployment_salt if deployment_salt is not None else pseudonyms.new_salt()
    meta = dataset.base_metadata(format, snapshot, deployment_salt=deployment_salt is not None)
    headers = {"X-Fapl-As-Of-Judgement-Id": str(snapshot)}

    if table == "metadata":
        n_j, n_p = reading.count_rows(db, as_of=snapshot)
        meta.update(
            n_judgements=n_j,
            n_pairs=n_p,
            agreement=dataset.pseudonymous_agreement(db, salt, as_of=snapshot),
        )
        return JSONResponse(meta, headers=headers)

    filename = meta["files"][table]
    headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    if table == "pairs":
        pairs = reading.iter_pair_rows(db, as_of=snapshot)
        if format == "jsonl":
            return StreamingResponse(
                (tables.pair_jsonl_line(p).encode() for p in pairs),
                media_type=_MEDIA[format],
                headers=headers,
            )
        return _parquet_file(
            ctx, lambda path: tables.write_pairs(path, "parquet", pairs, meta), headers
        )

    # The store's own errors name no server path (AppContext.segment_store).
    cache = segments.SegmentCache(ctx.segment_store().read)
    names = pseudonyms.Pseudonyms(salt)
    batches = iter_batches(db, as_of=snapshot)
    if format == "jsonl":

        def lines() -> Iterator[bytes]:
            for rows in batches:
                yield "".join(tables.judgement_jsonl_lines(rows, names, cache)).encode()

        return StreamingResponse(lines(), media_type=_MEDIA[format], headers=headers)

    def write(path: Any) -> None:
        writer = tables.JudgementWriter(path, "parquet", cache, names, metadata=meta)
        try:
            for rows in batches:
                writer.write(rows)
        except BaseException:
            writer.abort()
            raise
        writer.close()

    return _parquet_file(ctx, write, headers)


class _ScratchFileResponse(FileResponse):
    """A FileResponse whose scratch directory is removed once the response ends, however it
    ends: sent, the client gone, the server shutting down."""

    def __init__(self, path: Path, scratch_dir: Path, **kwargs: Any) -> None:
        super().__init__(path, **kwargs)
        self.scratch_dir = scratch_dir

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            scratch.remove(self.scratch_dir)


def _parquet_file(ctx: AppContext, write, headers: dict[str, str]) -> FileResponse:
    """Write a Parquet file into a scratch directory of its own (Parquet's footer comes
    last: it cannot be streamed as it grows), then send it; the directory is removed when
    writing fails and when the response ends (:mod:`server.export.scratch`)."""
    with ctx.scratch.directory() as tmpdir:
        path = tmpdir / "table.parquet"
        write(path)
    return _ScratchFileResponse(path, tmpdir, media_type=_MEDIA["parquet"], headers=headers)
