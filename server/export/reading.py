"""What the export reads from the database besides the judgements themselves (those come
from the one keyset reader, :func:`server.judgements.iter_batches`): the snapshot cursor,
the per-pair aggregate and the row counts."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from sqlalchemy import case, distinct, func, select

from server.agreement import pair_summary
from server.db.models import Judgement, Query
from server.judgements import max_id


def max_judgement_id(db: Any) -> int:
    """The largest judgement id stored (0 if none): the export's snapshot cursor."""
    with db.read() as session:
        return max_id(session)


def iter_pair_rows(db: Any, *, as_of: int, batch_size: int = 5000) -> Iterator[dict[str, Any]]:
    """One aggregate row per query with at least one judgement (id <= ``as_of``), by query id.

    Counts come from one GROUP BY per page of queries; agreement is
    :func:`server.agreement.pair_summary`'s within-pair fraction of agreeing rater pairs.
    """
    check_batch(batch_size)

    def n_with(value: float):
        return func.sum(case((Judgement.preference == value, 1), else_=0))

    last = 0
    while True:
        stmt = (
            select(
                Query.id,
                Query.segment_a_id,
                Query.segment_b_id,
                Query.is_gold,
                Query.gold_preference,
                n_with(1.0),
                n_with(0.5),
                n_with(0.0),
            )
            .join(Judgement, Judgement.query_id == Query.id)
            .where(Query.id > last, Judgement.id <= as_of)
            .group_by(
                Query.id,
                Query.segment_a_id,
                Query.segment_b_id,
                Query.is_gold,
                Query.gold_preference,
            )
            .order_by(Query.id)
            .limit(batch_size)
        )
        with db.read() as session:
            batch = session.execute(stmt).all()
        if not batch:
            return
        for qid, a, b, is_gold, gold, n_a, n_t, n_b in batch:
            s = pair_summary(int(n_a), int(n_t), int(n_b))
            yield {
                "query_id": qid,
                "segment_a_id": a,
                "segment_b_id": b,
                "is_gold": bool(is_gold),
                "gold_preference": None if gold is None else float(gold),
                "n_judgements": s.n,
                "mean_preference": s.mean_preference,
                "n_prefer_a": s.n_prefer_a,
                "n_tie": s.n_tie,
                "n_prefer_b": s.n_prefer_b,
                "agreement": s.agreement,
            }
        last = batch[-1][0]


def check_batch(batch_size: Any) -> None:
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")


def count_rows(db: Any, *, as_of: int) -> tuple[int, int]:
    """(judgements, judged pairs) with judgement id <= ``as_of``."""
    with db.read() as session:
        n_j, n_p = session.execute(
            select(func.count(Judgement.id), func.count(distinct(Judgement.query_id))).where(
                Judgement.id <= as_of
            )
        ).one()
    return int(n_j), int(n_p)
