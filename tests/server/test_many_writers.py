"""Assignment and submission from many concurrent *transactions*, as several server
processes (or the CLI next to a server) would run them: each thread uses its own
``Database.write()`` transaction, bypassing the process's one writer. On PostgreSQL this
is what the row locks, SKIP LOCKED, the re-count and the judgement-order advisory lock are
for; on SQLite the database's write lock serialises the same code.

Checked: no pair to more than K raters, none twice to one rater, every acknowledged
judgement stored once, and a trainer polling ``id > cursor`` while judgements commit
never skips one (ids commit in increasing order)."""

from __future__ import annotations

import threading
import time
from collections import Counter, defaultdict
from datetime import UTC, datetime

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError

from server import assignment, auth, registry
from server.db.models import Assignment, Judgement
from server.judgements import read_after

T0 = datetime(2026, 1, 1, 12, tzinfo=UTC)
N_THREADS, N_QUERIES, K = 8, 24, 3


def _retrying(database, fn):
    """One transaction, run again if PostgreSQL chose it as a deadlock victim (as the
    writer does for its own jobs)."""
    for _ in range(20):
        try:
            with database.write() as s:
                return fn(s)
        except OperationalError as exc:
            if getattr(exc.orig, "sqlstate", None) not in ("40P01", "40001"):
                raise
    raise AssertionError("still deadlocking after 20 tries")


def test_concurrent_transactions_keep_every_guarantee(database):
    with database.write() as s:
        admin = auth.create_rater(s, "root", "admin", via="test")[0].id
        raters = [auth.create_rater(s, f"w{i}", "rater", via="test")[0].id for i in range(12)]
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
                for i in range(2 * N_QUERIES)
            ],
            actor_id=admin,
            now=T0,
        )
        registry.register_queries(
            s,
            [
                registry.QuerySpec(
                    segment_a=f"s{2 * i}",
                    segment_b=f"s{2 * i + 1}",
                    priority=float(i % 4),
                    required_judgements=K,
                )
                for i in range(N_QUERIES)
            ],
            default_required=1,
            actor_id=admin,
            now=T0,
        )

    given: dict[int, list[int]] = defaultdict(list)
    acked: list[int] = []
    errors: list[BaseException] = []
    done = threading.Event()
    start = threading.Barrier(N_THREADS + 1)

    def worker(t: int) -> None:
        rng = np.random.default_rng(t)
        mine = raters[t::N_THREADS]  # two threads never act for the same rater... except:
        mine = mine + [raters[0]]  # every thread also acts for rater 0, concurrently
        try:
            start.wait()
            active = list(mine)
            while active:
                rater = active[int(rng.integers(len(active)))]
                lease = _retrying(
                    database,
                    lambda s, r=rater: assignment.next_pair(
                        s, r, now=T0, lease_seconds=600, gold_rate=0.0
                    ),
                )
                if lease is None:
                    active.remove(rater)
                    continue
                given[rater].append(lease.query_id)
                res = _retrying(
                    database,
                    lambda s, r=rater, q=lease: assignment.submit(
                        s,
                        r,
                        q.query_id,
                        preference=1.0,
                        display_order=q.display_order,
                        time_to_decide_ms=10,
                        now=T0,
                    ),
                )
                if res.created:
                    acked.append(res.judgement.id)
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    seen: list[int] = []

    def poller() -> None:
        cursor = 0
        try:
            while True:
                finished = done.is_set()  # read before the last poll: it sees everything
                with database.read() as s:
                    rows = read_after(s, cursor, 1000)
                seen.extend(r.id for r in rows)
                if rows:
                    cursor = rows[-1].id
                elif finished:
                    return
                time.sleep(0.001)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(t,)) for t in range(N_THREADS)]
    watcher = threading.Thread(target=poller)
    for t in threads:
        t.start()
    watcher.start()
    start.wait()
    for t in threads:
        t.join(timeout=120)
    done.set()
    watcher.join(timeout=60)
    assert errors == []
    assert not any(t.is_alive() for t in threads) and not watcher.is_alive()

    per_query = Counter()
    for rater, qids in given.items():
        if rater != raters[0]:
            assert len(qids) == len(set(qids)), f"rater {rater} got a pair twice: {qids}"
        # Rater 0's threads may be handed the lease rater 0 already holds (asking again
        # returns it), so count distinct pairs.
        per_query.update(set(qids))
    assert max(per_query.values()) <= K
    assert sum(per_query.values()) == N_QUERIES * K  # every slot was used
    assert len(acked) == len(set(acked)) == N_QUERIES * K
    with database.read() as s:
        stored = list(s.scalars(select(Judgement.id).order_by(Judgement.id)))
        dupes = s.execute(
            select(Judgement.query_id, Judgement.rater_id)
            .group_by(Judgement.query_id, Judgement.rater_id)
            .having(func.count() > 1)
        ).all()
    assert stored == sorted(acked) and dupes == []
    # The cursor never skipped a judgement that committed after a larger id was polled.
    assert seen == stored


def test_one_lease_per_rater_when_two_processes_ask_at_once(database):
    """A rater asks two servers for a pair at the same moment: the second request waits
    for the rater's row lock while the first leases a pair and commits; it must then return
    that lease, not lease a second pair. (On PostgreSQL the first statement's snapshot
    predates the lock: the claim itself re-checks, see assignment._CLAIM.)"""
    with database.write() as s:
        admin = auth.create_rater(s, "root", "admin", via="test")[0].id
        rater = auth.create_rater(s, "twice", "rater", via="test")[0].id
        specs = [
            registry.SegmentSpec(
                id=f"o{i}", episode=0, source="policy", start_step=0, length=3, store_file="f"
            )
            for i in range(4)
        ]
        registry.register_segments(s, specs, actor_id=admin, now=T0)
        registry.register_queries(
            s,
            [registry.QuerySpec("o0", "o1", required_judgements=3), registry.QuerySpec("o2", "o3")],
            default_required=3,
            actor_id=admin,
            now=T0,
        )
    holding, leases, errors = threading.Event(), {}, []

    def ask(name: str, hold: float) -> None:
        try:
            with database.write() as s:
                leases[name] = assignment.next_pair(
                    s, rater, now=T0, lease_seconds=600, gold_rate=0
                )
                holding.set()
                time.sleep(hold)  # the transaction (and the rater's lock) stays open
        except BaseException as exc:
            errors.append(exc)

    first = threading.Thread(target=ask, args=("first", 0.8))
    second = threading.Thread(target=lambda: (holding.wait(), ask("second", 0)))
    first.start()
    second.start()
    first.join()
    second.join()
    assert errors == []
    assert leases["first"].query_id == leases["second"].query_id
    with database.read() as s:
        live = s.execute(
            select(func.count()).select_from(Assignment).where(Assignment.rater_id == rater)
        ).scalar_one()
    assert live == 1
