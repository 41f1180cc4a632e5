"""Pair assignment and submission rules, on SQLite and PostgreSQL (service layer, real DB)."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import func, select

from server import assignment, auth, registry
from server.assignment import display_order_for, is_gold_turn, preference_from_label
from server.db.models import Judgement, Query
from server.errors import Conflict, InvalidInput, NotFound

T0 = datetime(2026, 1, 1, 12, tzinfo=UTC)
LEASE = 60.0


@pytest.fixture
def world(database):
    """A database with 6 raters, 12 segments; returns a helper namespace."""

    class World:
        db = database

        def __init__(self):
            with database.write() as s:
                self.admin = auth.create_rater(s, "root", "admin", via="test")[0].id
                self.raters = [
                    auth.create_rater(s, f"r{i}", "rater", via="test")[0].id for i in range(6)
                ]
                registry.register_segments(
                    s,
                    [
                        registry.SegmentSpec(
                            id=f"s{i}",
                            episode=0,
                            source="exploration",
                            start_step=0,
                            length=5,
                            store_file="f.mcap",
                        )
                        for i in range(12)
                    ],
                    actor_id=self.admin,
                    now=T0,
                )

        def queries(self, *specs: dict) -> list[int]:
            with database.write() as s:
                out = registry.register_queries(
                    s,
                    [registry.QuerySpec(**spec) for spec in specs],
                    default_required=1,
                    actor_id=self.admin,
                    now=T0,
                )
            return [i for i, _ in out]

        def next(self, rater, now=T0, gold_rate=0.0):
            with database.write() as s:
                return assignment.next_pair(
                    s, rater, now=now, lease_seconds=LEASE, gold_rate=gold_rate
                )

        def submit(self, rater, lease_or_qid, preference=1.0, now=T0, order=None):
            qid = lease_or_qid if isinstance(lease_or_qid, int) else lease_or_qid.query_id
            if order is None:
                order = display_order_for(qid, rater)
            with database.write() as s:
                res = assignment.submit(
                    s,
                    rater,
                    qid,
                    preference=preference,
                    display_order=order,
                    time_to_decide_ms=100,
                    now=now,
                )
                return res.judgement.id, res.created

        def release(self, rater, qid, now=T0):
            with database.write() as s:
                return assignment.release(s, rater, qid, now=now)

        def status(self, qid):
            with database.read() as s:
                return s.get(Query, qid).status

    return World()


def pair(a: int, b: int, **kw) -> dict:
    return {"segment_a": f"s{a}", "segment_b": f"s{b}", **kw}


# -- label conversion -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "label, expected",
    [
        (1, 1.0),
        (1.0, 1.0),
        (0.5, 0.5),
        (0, 0.0),
        (0.0, 0.0),
        ([1, 0], 1.0),
        ([0, 1], 0.0),
        ([0.5, 0.5], 0.5),
        ((1.0, 0.0), 1.0),
    ],
)
def test_label_forms_convert_to_p_a_better(label, expected):
    assert preference_from_label(label) == expected


@pytest.mark.parametrize(
    "label",
    [
        0.7,
        -1,
        2,
        float("nan"),
        float("inf"),
        True,
        False,
        "1",
        None,
        [1, 1],
        [0, 0],
        [0.5, 0.4],
        [1],
        [1, 0, 0],
        [True, False],
        {"a": 1},
        ["1", "0"],
    ],
)
def test_other_labels_are_rejected_by_name(label):
    with pytest.raises(InvalidInput, match="label"):
        preference_from_label(label)


# -- pure helpers ----------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [0.0, 0.1, 0.25, 1 / 3, 0.5, 0.9, 1.0])
def test_gold_turns_hit_the_rate_exactly(rate):
    turns = [is_gold_turn(n, rate) for n in range(1, 301)]
    for n in range(1, 301):
        assert sum(turns[:n]) == math.floor(n * rate + 1e-9)


@pytest.mark.parametrize("rate", [0.0, 0.05, 0.1, 0.25, 0.29, 1 / 3, 0.5, 0.57, 0.9, 1.0])
def test_the_sql_gold_turn_is_is_gold_turn(database, rate):
    """PostgreSQL's claim asks for gold in SQL before the rater's count reaches Python: the
    database's float arithmetic must give the same turns (a mismatch costs a round trip)."""
    from sqlalchemy import Integer, literal

    base = select(literal(0, Integer()).label("n")).cte("counts", recursive=True)
    counts = base.union_all(select(base.c.n + 1).where(base.c.n < 299))
    with database.read() as s:
        rows = s.execute(
            select(counts.c.n, assignment.sql_gold_turn(counts.c.n)).order_by(counts.c.n),
            {"p_rate": rate},
        ).all()
    assert [bool(turn) for _, turn in rows] == [is_gold_turn(k + 1, rate) for k in range(300)]


def test_display_order_is_stable_per_rater_and_balanced():
    orders = [display_order_for(q, r) for q in range(1, 201) for r in range(1, 11)]
    assert orders == [display_order_for(q, r) for q in range(1, 201) for r in range(1, 11)]
    assert 0.4 < orders.count("AB") / len(orders) < 0.6
    # different raters see the same pair in different orders
    assert {display_order_for(7, r) for r in range(1, 11)} == {"AB", "BA"}


# -- assignment -----------------------------------------------------------------------------


def test_highest_priority_first_then_oldest(world):
    q_low, q_high, q_high2 = world.queries(
        pair(0, 1, priority=0.1), pair(2, 3, priority=0.9), pair(4, 5, priority=0.9)
    )
    got = [world.next(r).query_id for r in world.raters[:3]]
    assert got == [q_high, q_high2, q_low]
    assert world.next(world.raters[3]) is None


def test_live_leases_count_toward_k(world):
    (q,) = world.queries(pair(0, 1, required_judgements=2, priority=1.0))
    (other,) = world.queries(pair(2, 3))
    r = world.raters
    assert world.next(r[0]).query_id == q
    assert world.next(r[1]).query_id == q
    assert world.next(r[2]).query_id == other  # q has 0 judgements but 2 live leases


def test_next_is_idempotent_while_a_lease_is_held(world):
    world.queries(pair(0, 1), pair(2, 3))
    first = world.next(world.raters[0])
    again = world.next(world.raters[0], now=T0 + timedelta(seconds=30))
    assert again == first  # same pair, same expiry: asking does not extend the lease


def test_expired_lease_returns_the_pair_to_the_pool(world):
    (q,) = world.queries(pair(0, 1))
    r0, r1 = world.raters[:2]
    assert world.next(r0).query_id == q
    assert world.next(r1) is None
    later = T0 + timedelta(seconds=LEASE + 1)
    lease = world.next(r1, now=later)
    assert lease.query_id == q and lease.expires_at == later + timedelta(seconds=LEASE)
    # r0's lease lapsed and its only slot went to r1: r0 can no longer submit
    with pytest.raises(Conflict, match="went to other raters"):
        world.submit(r0, q, now=later)
    world.submit(r1, lease, now=later)
    assert world.status(q) == "closed"


def test_expired_lease_not_given_away_can_still_submit(world):
    (q,) = world.queries(pair(0, 1))
    r0 = world.raters[0]
    world.next(r0)
    jid, created = world.submit(r0, q, now=T0 + timedelta(hours=2))
    assert created and world.status(q) == "closed"


def test_a_lapsed_lease_may_be_renewed_by_the_same_rater(world):
    (q,) = world.queries(pair(0, 1))
    r0 = world.raters[0]
    first = world.next(r0)
    later = T0 + timedelta(seconds=LEASE + 5)
    again = world.next(r0, now=later)
    assert again.query_id == q and again.display_order == first.display_order
    assert again.expires_at > first.expires_at


def test_judged_and_skipped_pairs_are_not_offered_again(world):
    q1, q2, q3 = world.queries(
        pair(0, 1, required_judgements=3, priority=3),
        pair(2, 3, required_judgements=3, priority=2),
        pair(4, 5, required_judgements=3, priority=1),
    )
    r0, r1 = world.raters[:2]
    world.submit(r0, world.next(r0))  # judges q1
    lease = world.next(r0)
    assert lease.query_id == q2
    assert world.release(r0, q2) is True
    assert world.release(r0, q2) is False  # idempotent
    assert world.next(r0).query_id == q3  # q2 was skipped
    assert world.next(r1).query_id == q1  # the skip freed no slot of q1; r1 still gets it


def test_release_frees_the_slot(world):
    (q,) = world.queries(pair(0, 1))
    r0, r1 = world.raters[:2]
    world.next(r0)
    assert world.next(r1) is None
    world.release(r0, q)
    assert world.next(r1).query_id == q


def test_release_errors(world):
    (q,) = world.queries(pair(0, 1))
    r0, r1 = world.raters[:2]
    with pytest.raises(NotFound):
        world.release(r0, 999)
    with pytest.raises(Conflict, match="never assigned"):
        world.release(r0, q)
    world.submit(r0, world.next(r0))
    with pytest.raises(Conflict, match="already judged"):
        world.release(r0, q)


def test_gold_pairs_are_mixed_in_by_count(world):
    regular = world.queries(*[pair(0, 1 + i, required_judgements=6) for i in range(6)])
    gold = world.queries(
        *[
            pair(7, 8 + i, required_judgements=6, is_gold=True, gold_preference=1.0)
            for i in range(2)
        ]
    )
    r0 = world.raters[0]
    kinds, got = [], []
    for _ in range(8):
        lease = world.next(r0, gold_rate=0.25)
        kinds.append(lease.is_gold)
        got.append(lease.query_id)
        world.submit(r0, lease)
    assert kinds == [False, False, False, True, False, False, False, True]
    assert [got[3], got[7]] == gold and sorted(got[:3] + got[4:7]) == regular
    # rate 0: gold pairs are never handed out, even when nothing else is left
    r1 = world.raters[1]
    seen = []
    while (lease := world.next(r1, gold_rate=0.0)) is not None:
        seen.append(lease.is_gold)
        world.submit(r1, lease)
    assert seen == [False] * 6


def test_gold_turn_falls_back_to_regular_and_back(world):
    (g,) = world.queries(pair(0, 1, is_gold=True, gold_preference=0.0, required_judgements=5))
    (q,) = world.queries(pair(2, 3, required_judgements=5))
    r0 = world.raters[0]
    first = world.next(r0, gold_rate=1.0)  # gold turn, gold available
    assert first.query_id == g
    world.submit(r0, first)
    assert world.next(r0, gold_rate=1.0).query_id == q  # gold exhausted for r0: regular


# -- submission -----------------------------------------------------------------------------


def test_submission_is_idempotent_and_a_changed_label_conflicts(world):
    (q,) = world.queries(pair(0, 1, required_judgements=2))
    r0 = world.raters[0]
    lease = world.next(r0)
    jid, created = world.submit(r0, lease, 0.5)
    assert created
    assert world.submit(r0, lease, 0.5) == (jid, False)
    with pytest.raises(Conflict, match="cannot be changed"):
        world.submit(r0, lease, 1.0)
    other = "AB" if lease.display_order == "BA" else "BA"
    with pytest.raises(Conflict):
        world.submit(r0, lease, 0.5, order=other)
    with world.db.read() as s:
        assert s.scalar(select(func.count(Judgement.id))) == 1


def test_the_kth_judgement_closes_the_query_and_its_retry_still_answers(world):
    (q,) = world.queries(pair(0, 1, required_judgements=2))
    r0, r1, r2 = world.raters[:3]
    l0, l1 = world.next(r0), world.next(r1)
    world.submit(r0, l0)
    assert world.status(q) == "open"
    jid, _ = world.submit(r1, l1, 0.0)
    assert world.status(q) == "closed"
    assert world.submit(r1, l1, 0.0) == (jid, False)  # retry after close: same id
    with pytest.raises(Conflict, match="closed"):
        world.submit(r2, q)
    assert world.next(r2) is None


def test_submission_needs_an_assignment(world):
    (q,) = world.queries(pair(0, 1))
    with pytest.raises(Conflict, match="not assigned"):
        world.submit(world.raters[0], q)
    with pytest.raises(NotFound):
        world.submit(world.raters[0], 12345)


def test_display_order_must_match_the_one_shown(world):
    world.queries(pair(0, 1))
    r0 = world.raters[0]
    lease = world.next(r0)
    wrong = "AB" if lease.display_order == "BA" else "BA"
    with pytest.raises(Conflict, match="shown to you"):
        world.submit(r0, lease, order=wrong)


def test_cancelled_queries_are_not_assigned_or_judged(world):
    q1, q2 = world.queries(pair(0, 1, priority=2), pair(2, 3, priority=1))
    r0 = world.raters[0]
    lease = world.next(r0)
    assert lease.query_id == q1
    with world.db.write() as s:
        registry.cancel_query(s, q1, actor_id=world.admin, now=T0)
    with pytest.raises(Conflict, match="cancelled"):
        world.submit(r0, lease)
    assert world.next(r0).query_id == q2  # the lease on the cancelled pair no longer binds


def test_progress_counts_only_the_raters_own_work(world):
    world.queries(*[pair(0, 1 + i, required_judgements=2) for i in range(4)])
    r0, r1 = world.raters[:2]
    world.submit(r0, world.next(r0))
    world.submit(r0, world.next(r0))
    lease = world.next(r0)
    world.release(r0, lease.query_id)
    held = world.next(r0)
    with world.db.read() as s:
        p0 = assignment.progress(s, r0, now=T0)
        p1 = assignment.progress(s, r1, now=T0)
    assert (p0.judged, p0.skipped, p0.available) == (2, 1, 0)
    assert p0.current == held
    assert (p1.judged, p1.skipped, p1.current) == (0, 0, None)
    assert p1.available == 4  # each query has one slot left; r1 may take any
