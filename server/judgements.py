"""Judgements as the rest of the code reads them: one record type, one keyset reader.

:class:`JudgementRecord` is a stored judgement with the facts of its query that every
reader needs (the pair in DB order, gold or not, the run). ``POST /judgements`` answers
with one (``server.assignment.submit``), the trainer's cursor route pages through them
(:func:`read_after`), and the dataset export streams them (:func:`iter_batches`); the API
schemas and the export's columns are views of it (``server.api.convert``,
``server.export.tables``).

The reader pages by id (``id > cursor ORDER BY id LIMIT n``). Judgement ids are committed
in increasing order (``server.assignment``), so a reader that passes back the last id it saw
never skips one that commits late.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.db.models import Judgement, Query

__all__ = ["JudgementRecord", "iter_batches", "max_id", "read_after"]


@dataclass(frozen=True, slots=True)
class JudgementRecord:
    """One stored judgement. ``preference`` = P(A ≻ B) with A = ``segment_a``, B =
    ``segment_b`` (DB order); ``display_order`` what the rater saw ("AB": A on the left);
    ``time_to_decide_ms`` the client's measured time; ``created_at`` aware UTC."""

    id: int
    query_id: int
    rater_id: int
    segment_a: str
    segment_b: str
    preference: float
    display_order: str
    time_to_decide_ms: int
    is_gold: bool
    run_id: int | None
    created_at: datetime


# The columns of a JudgementRecord, in field order.
COLUMNS = (
    Judgement.id,
    Judgement.query_id,
    Judgement.rater_id,
    Query.segment_a_id,
    Query.segment_b_id,
    Judgement.preference,
    Judgement.display_order,
    Judgement.time_to_decide_ms,
    Query.is_gold,
    Query.run_id,
    Judgement.created_at,
)


def read_after(
    session: Session,
    after: int,
    limit: int,
    *,
    run_id: int | None = None,
    as_of: int | None = None,
) -> list[JudgementRecord]:
    """Judgements with ``after < id`` (and ``id <= as_of`` if given), in id order, at most
    ``limit``; only those of queries of ``run_id`` if given."""
    stmt = (
        select(*COLUMNS)
        .join(Query, Query.id == Judgement.query_id)
        .where(Judgement.id > after)
        .order_by(Judgement.id)
        .limit(limit)
    )
    if as_of is not None:
        stmt = stmt.where(Judgement.id <= as_of)
    if run_id is not None:
        stmt = stmt.where(Query.run_id == run_id)
    return [
        JudgementRecord(
            r[0], r[1], r[2], r[3], r[4], float(r[5]), r[6], r[7], bool(r[8]), r[9], r[10]
        )
        for r in session.execute(stmt)
    ]


def iter_batches(
    db: Any, *, as_of: int, batch_size: int = 500, after: int = 0, run_id: int | None = None
) -> Iterator[list[JudgementRecord]]:
    """Every judgement with ``after < id <= as_of`` in id order, ``batch_size`` at a time.

    ``db`` is a :class:`server.db.Database`; each batch is read in its own short read
    transaction, so a long reader (an export) never holds one open (or the SQLite WAL).
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    while True:
        with db.read() as session:
            batch = read_after(session, after, batch_size, run_id=run_id, as_of=as_of)
        if not batch:
            return
        yield batch
        after = batch[-1].id


def max_id(session: Session) -> int:
    """The largest judgement id stored (0 if none): a snapshot cursor."""
    return int(session.scalar(select(func.max(Judgement.id))) or 0)
