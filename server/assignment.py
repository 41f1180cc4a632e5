"""Pair assignment with leases, and judgement submission.

The rules (docs/server.md, "Assignment"):

- A rater holds at most one live lease. Asking for a pair while holding one returns the
  same pair with the same expiry (asking is idempotent; polling does not extend a lease).
- Otherwise the rater gets an open query that (a) they have not judged, skipped or
  completed, and (b) has fewer than K judgements *plus live leases*, so that no pair is out
  with more than K raters at once. Highest ``priority`` first, ties to the oldest id.
- A lease lasts ``lease_seconds``; when it lapses its slot returns to the pool (the same
  rater may be offered the pair again, renewing their row).
- Gold queries are mixed in by counting, not by chance: a rater's n-th assignment
  (n = 1, 2, …) is a gold turn when ``floor(n·rate) > floor((n−1)·rate)``, so exactly
  ``floor(N·rate)`` of their first N assignments are gold turns. A turn of one kind falls
  back to the other kind when none is available (unless the rate is 0: then never gold).
- Submitting needs the rater's assignment of that query: a live lease, or a lapsed/skipped
  one whose slot has not been given away meanwhile. The same answer twice stores one
  judgement and returns its id; a different answer is a conflict. The K-th judgement
  closes the query.

Every statement is built once, with bind parameters (``:p_rater``, ``:p_now``…), compiled
once per dialect and run on the DB-API connection of the caller's transaction
(:class:`server.db.engine.Prepared`): building SQLAlchemy expressions, or even executing
cached ones through SQLAlchemy, cost more than running them.

Concurrency: every function runs inside one write transaction (:meth:`Database.run_write`).
Inside one service process all writes go through one writer (``server.db.engine``), which
serialises them; the locks below are what keeps *several* processes (or a CLI next to the
server) correct on PostgreSQL. Each function first locks the rater's row, so one rater's
requests are serialised. Candidate queries are locked with ``FOR UPDATE SKIP LOCKED`` (two
raters never wait on the same pair) and the capacity is re-counted after the lock is held
(READ COMMITTED: a new statement sees everything committed before the lock was granted).
Judgement inserts take a transaction-level advisory lock right before the INSERT, held to
the commit, so that judgement ids commit in increasing order: a trainer polling
``id > cursor`` can never skip a judgement that commits late with a smaller id. On SQLite
the database-wide write lock (``BEGIN IMMEDIATE``) gives the same guarantees.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import (
    BigInteger,
    Boolean,
    Float,
    Integer,
    String,
    all_,
    and_,
    bindparam,
    exists,
    func,
    insert,
    literal,
    or_,
    select,
    true,
    update,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Connection
from sqlalchemy.orm import Session, aliased
from sqlalchemy.sql.elements import ColumnElement

from server.db.engine import BATCH_LOCK_KEY, Prepared, WriteConnection, rows_together
from server.db.models import Assignment, Judgement, Query, Rater, Segment, UTCDateTime
from server.errors import Conflict, InvalidInput, NotFound
from server.judgements import JudgementRecord

# The "judgement ids commit in order" advisory lock (PostgreSQL): the writer's batch lock,
# which a batch already holds from its start (server.db.engine); taken here as well for
# transactions outside the writer (Database.write(): the CLI, tests).
JUDGEMENT_ORDER_LOCK = BATCH_LOCK_KEY
# How many locked-but-full candidates to step over before giving up on one request.
_MAX_CANDIDATES = 64

_PAIR_FORMS = {(1.0, 0.0): 1.0, (0.5, 0.5): 0.5, (0.0, 1.0): 0.0}


def preference_from_label(label: object) -> float:
    """Convert a submitted label to the stored preference P(A ≻ B), in DB order.

    This is the single place where the API's label forms are interpreted:

    - a number: ``1`` / ``1.0`` → 1.0 (A better), ``0.5`` → 0.5 (equal), ``0`` / ``0.0`` → 0.0
      (B better);
    - a pair ``[pA, pB]`` as in the paper's (1,0), (0.5,0.5), (0,1): → pA.

    A and B are the query's ``segment_a`` and ``segment_b`` (DB order), *not* the screen's
    left and right: a client that showed the pair as "BA" maps the click back first.
    Anything else (other numbers, booleans, strings, NaN, pairs of another shape) raises
    InvalidInput naming the value.
    """
    allowed = "1, 0.5 or 0, or one of the pairs [1, 0], [0.5, 0.5], [0, 1]"
    if isinstance(label, bool):
        raise InvalidInput(f"label {label!r} is a boolean: expected {allowed}")
    if isinstance(label, int | float):
        value = float(label)
        if value in (1.0, 0.5, 0.0):
            return value
        raise InvalidInput(f"label {label!r} is not a valid preference: expected {allowed}")
    if isinstance(label, list | tuple) and len(label) == 2:
        if all(isinstance(x, int | float) and not isinstance(x, bool) for x in label):
            pair = (float(label[0]), float(label[1]))
            if pair in _PAIR_FORMS:
                return _PAIR_FORMS[pair]
        raise InvalidInput(f"label {list(label)!r} is not a valid pair: expected {allowed}")
    raise InvalidInput(f"label {label!r}: expected {allowed}")


def display_order_for(query_id: int, rater_id: int) -> str:
    """The screen order ("AB": A on the left, or "BA") a rater sees a query in.

    A hash of (query, rater): balanced over many pairs, different between raters, and the
    same every time one rater is shown one pair, with no random state to keep.
    """
    digest = hashlib.blake2b(f"{query_id}:{rater_id}".encode(), digest_size=1).digest()
    return "AB" if digest[0] & 1 == 0 else "BA"


def is_gold_turn(n: int, rate: float) -> bool:
    """Whether a rater's n-th assignment (n ≥ 1) should be a gold pair at ``rate``."""
    if n < 1:
        raise ValueError(f"n={n}: assignments are counted from 1")
    return math.floor(n * rate + 1e-9) > math.floor((n - 1) * rate + 1e-9)


@dataclass(frozen=True)
class Lease:
    """A pair leased to a rater. Segment ids and lengths (steps) are in DB order (A, B)."""

    query_id: int
    segment_a_id: str
    segment_b_id: str
    length_a: int
    length_b: int
    display_order: str
    leased_at: datetime
    expires_at: datetime
    is_gold: bool


@dataclass(frozen=True)
class Submitted:
    """The stored judgement, and whether this call created it (False: an identical repeat)."""

    judgement: JudgementRecord
    created: bool


@dataclass(frozen=True)
class Progress:
    """A rater's own counts. ``available``: open pairs they could still be given now."""

    judged: int
    skipped: int
    available: int
    current: Lease | None


# -- the statements -------------------------------------------------------------------------

_RATER = bindparam("p_rater", type_=Integer())
_QUERY = bindparam("p_query", type_=Integer())
_NOW = bindparam("p_now", type_=UTCDateTime())


def judgement_count(query_id: ColumnElement) -> ColumnElement:
    """COUNT of judgements of ``query_id`` (a correlated scalar subquery)."""
    return select(func.count(Judgement.id)).where(Judgement.query_id == query_id).scalar_subquery()


def live_lease_count(query_id: ColumnElement, now: ColumnElement | datetime) -> ColumnElement:
    """COUNT of live (unexpired, unfinished) leases on ``query_id`` at ``now``."""
    return (
        select(func.count(Assignment.id))
        .where(
            Assignment.query_id == query_id,
            Assignment.state == "leased",
            Assignment.expires_at > now,
        )
        .scalar_subquery()
    )


def _eligible() -> list[ColumnElement]:
    """WHERE clauses: an open query that :rater_id may be given at :now."""
    judged = exists().where(Judgement.query_id == Query.id, Judgement.rater_id == _RATER)
    held = exists().where(
        Assignment.query_id == Query.id,
        Assignment.rater_id == _RATER,
        or_(
            # Two comparisons, not IN (...): a fixed SQL string for Prepared.
            Assignment.state == "released",
            Assignment.state == "completed",
            and_(Assignment.state == "leased", Assignment.expires_at > _NOW),
        ),
    )
    return [
        Query.status == "open",
        ~judged,
        ~held,
        judgement_count(Query.id) + live_lease_count(Query.id, _NOW) < Query.required_judgements,
    ]


_SegA, _SegB = aliased(Segment, name="seg_a"), aliased(Segment, name="seg_b")
_PAIR_COLUMNS = (
    Query.id.label("query_id"),
    Query.segment_a_id,
    Query.segment_b_id,
    _SegA.length.label("length_a"),
    _SegB.length.label("length_b"),
    Query.is_gold,
)


def _with_segments(stmt):
    return stmt.join(_SegA, _SegA.id == Query.segment_a_id).join(
        _SegB, _SegB.id == Query.segment_b_id
    )


_LOCK_RATER = Prepared(select(Rater.id).where(Rater.id == _RATER).with_for_update())

_LIVE_LEASE = Prepared(
    _with_segments(
        select(
            *_PAIR_COLUMNS, Assignment.display_order, Assignment.leased_at, Assignment.expires_at
        )
        .select_from(Assignment)
        .join(Query, Query.id == Assignment.query_id)
    )
    .where(
        Assignment.rater_id == _RATER,
        Assignment.state == "leased",
        Assignment.expires_at > _NOW,
        Query.status == "open",
    )
    .order_by(Assignment.leased_at.desc(), Assignment.id.desc())
    .limit(1)
)

_N_ASSIGNED = Prepared(select(func.count(Assignment.id)).where(Assignment.rater_id == _RATER))

# The best eligible query (of one kind, below), skipping rows another transaction has locked.
_CLAIM_ANY = (
    _with_segments(select(*_PAIR_COLUMNS, Query.required_judgements).select_from(Query))
    .where(*_eligible())
    .order_by(Query.priority.desc(), Query.id.asc())
    .limit(1)
    .with_for_update(skip_locked=True, of=Query)
)
_CLAIM_BASE = _CLAIM_ANY.where(Query.is_gold == bindparam("p_gold", type_=Boolean()))
_HeldQuery = aliased(Query, name="held_query")  # not the candidate Query of the claim
_HOLDS_A_LEASE = (
    select(Assignment.id)
    .join(_HeldQuery, _HeldQuery.id == Assignment.query_id)
    .where(
        Assignment.rater_id == _RATER,
        Assignment.state == "leased",
        Assignment.expires_at > _NOW,
        _HeldQuery.status == "open",  # as _LIVE_LEASE: a cancelled query's lease is no lease
    )
    .exists()
)
# PostgreSQL: candidates found full on a re-count are stepped over (:p_tried). And nothing
# is claimed for a rater who holds a lease: the rater-state statement read their lease with
# the snapshot it took *before* its wait for their row lock, so a lease another process
# committed meanwhile is seen only here (a new statement).
_PG_CLAIM_RULES = (
    Query.id != all_(bindparam("p_tried", type_=postgresql.ARRAY(Integer()))),
    ~_HOLDS_A_LEASE,
)
_CLAIM = {
    # SQLite: the one writer holds the database from the SELECT on; the first row stands.
    "sqlite": Prepared(_CLAIM_BASE),
    "postgresql": Prepared(_CLAIM_BASE.where(*_PG_CLAIM_RULES)),
}


def sql_gold_turn(n: ColumnElement) -> ColumnElement:
    """:func:`is_gold_turn` of assignment ``n + 1`` at rate :p_rate, in SQL with the same
    float arithmetic (``n``: the assignments the rater already has)."""
    rate, eps = bindparam("p_rate", type_=Float()), literal(1e-9, Float())
    return func.floor((n + 1) * rate + eps) > func.floor(n * rate + eps)


# The claim of the kind the rater's turn asks for: sent together with _PG_RATER_STATE, before
# the rater's count is known here, so the count is the statement's own subquery.
_ASSIGNED = select(func.count(Assignment.id)).where(Assignment.rater_id == _RATER)
_PG_CLAIM_TURN = Prepared(
    _CLAIM_ANY.where(Query.is_gold == sql_gold_turn(_ASSIGNED.scalar_subquery()), *_PG_CLAIM_RULES)
)

_USED = Prepared(
    select(judgement_count(Query.id) + live_lease_count(Query.id, _NOW)).where(Query.id == _QUERY)
)


def _renewing_lease(stmt) -> Prepared:
    """An INSERT of an assignment row that, when (query, rater) already has one, renews it
    as a live lease instead (same display order); returns the row's display order."""
    return Prepared(
        stmt.on_conflict_do_update(
            index_elements=[Assignment.query_id, Assignment.rater_id],
            set_={
                "state": "leased",
                "leased_at": stmt.excluded.leased_at,
                "expires_at": stmt.excluded.expires_at,
                "ended_at": None,
            },
        ).returning(Assignment.display_order)
    )


def _upsert_lease(dialect: str):
    """INSERT the lease, or renew this rater's lapsed row (keeping its display order)."""
    make = postgresql.insert if dialect == "postgresql" else sqlite.insert
    stmt = make(Assignment).values(
        query_id=_QUERY,
        rater_id=_RATER,
        display_order=bindparam("p_order"),
        state="leased",
        leased_at=_NOW,
        expires_at=bindparam("p_expires", type_=UTCDateTime()),
    )
    return _renewing_lease(stmt)


_UPSERT_LEASE = {d: _upsert_lease(d) for d in ("sqlite", "postgresql")}

_ASSIGNMENT_STATE = Prepared(
    select(Assignment.state).where(Assignment.query_id == _QUERY, Assignment.rater_id == _RATER)
)
_RELEASE = Prepared(
    update(Assignment)
    .where(Assignment.query_id == _QUERY, Assignment.rater_id == _RATER)
    .values(state="released", ended_at=_NOW)
)
_QUERY_EXISTS = Prepared(select(Query.id).where(Query.id == _QUERY))

# Everything submit() decides on, in one row, with the query row locked.
_SUBMIT_STATE = Prepared(
    select(
        Query.status,
        Query.required_judgements,
        Query.segment_a_id,
        Query.segment_b_id,
        Query.is_gold,
        Query.run_id,
        Assignment.display_order.label("a_order"),
        Assignment.state.label("a_state"),
        Assignment.expires_at.label("a_expires"),
        Judgement.id.label("j_id"),
        Judgement.preference.label("j_preference"),
        Judgement.display_order.label("j_order"),
        Judgement.time_to_decide_ms.label("j_ms"),
        Judgement.created_at.label("j_created"),
    )
    .select_from(Query)
    .outerjoin(Assignment, and_(Assignment.query_id == Query.id, Assignment.rater_id == _RATER))
    .outerjoin(Judgement, and_(Judgement.query_id == Query.id, Judgement.rater_id == _RATER))
    .where(Query.id == _QUERY)
    .with_for_update(of=Query)
)
_INSERT_JUDGEMENT = Prepared(
    insert(Judgement)
    .values(
        query_id=_QUERY,
        rater_id=_RATER,
        preference=bindparam("p_preference"),
        display_order=bindparam("p_order"),
        time_to_decide_ms=bindparam("p_ms"),
        created_at=_NOW,
    )
    .returning(Judgement.id)
)
_COMPLETE = Prepared(
    update(Assignment)
    .where(Assignment.query_id == _QUERY, Assignment.rater_id == _RATER)
    .values(state="completed", ended_at=_NOW)
)
_CLOSE_IF_FULL = Prepared(
    update(Query)
    .where(
        Query.id == _QUERY,
        Query.status == "open",
        select(func.count(Judgement.id)).where(Judgement.query_id == _QUERY).scalar_subquery()
        >= Query.required_judgements,
    )
    .values(status="closed")
)

# PostgreSQL: the same steps in fewer round trips (each statement is one; SQLite runs
# in-process, where they cost next to nothing, and has no data-modifying CTEs).

# Lock the rater's row, and read their live lease and their assignment count with it.
_pg_lease = _LIVE_LEASE.statement.lateral("held")
_PG_RATER_STATE = Prepared(
    select(
        Rater.id.label("rater_id"),
        *(_pg_lease.c[c.key] for c in _LIVE_LEASE.statement.selected_columns),
        select(func.count(Assignment.id))
        .where(Assignment.rater_id == Rater.id)
        .scalar_subquery()
        .label("n_assigned"),
    )
    .select_from(Rater)
    .outerjoin(_pg_lease, true())
    .where(Rater.id == _RATER)
    .with_for_update(of=Rater)
)


def _pg_lease_if_room():
    """INSERT (or renew) the lease only if the query still has room, counted by this new
    statement (a snapshot taken after the claim's row lock was granted)."""
    values = select(
        _QUERY,
        _RATER,
        bindparam("p_order", type_=String()),
        literal("leased"),
        _NOW,
        bindparam("p_expires", type_=UTCDateTime()),
    ).where(
        judgement_count(_QUERY) + live_lease_count(_QUERY, _NOW)
        < bindparam("p_required", type_=Integer())
    )
    cols = ["query_id", "rater_id", "display_order", "state", "leased_at", "expires_at"]
    stmt = postgresql.insert(Assignment).from_select(cols, values)
    return _renewing_lease(stmt)


_PG_LEASE_IF_ROOM = _pg_lease_if_room()


def _pg_record_judgement():
    """The judgement-order lock, the INSERT, completing the lease and closing a full query:
    one statement. The lock is a MATERIALIZED CTE the INSERT selects from, so it is held
    before the id is drawn from the sequence. All parts share one snapshot, which does not
    hold the new row yet: the query is full when the count so far + 1 reaches K."""
    order_lock = (
        select(func.pg_advisory_xact_lock(bindparam("k", type_=BigInteger())).label("locked"))
        .cte("order_lock")
        .prefix_with("MATERIALIZED")
    )
    new = (
        insert(Judgement)
        .from_select(
            [
                "query_id",
                "rater_id",
                "preference",
                "display_order",
                "time_to_decide_ms",
                "created_at",
            ],
            select(
                _QUERY,
                _RATER,
                bindparam("p_preference", type_=Float()),
                bindparam("p_order", type_=String()),
                bindparam("p_ms", type_=Integer()),
                _NOW,
            ).select_from(order_lock),
        )
        .returning(Judgement.id)
        .cte("new_judgement")
    )
    completed = (
        update(Assignment)
        .where(Assignment.query_id == _QUERY, Assignment.rater_id == _RATER)
        .values(state="completed", ended_at=_NOW)
        .returning(Assignment.id)
        .cte("completed")
    )
    closed = (
        update(Query)
        .where(
            Query.id == _QUERY,
            Query.status == "open",
            judgement_count(_QUERY) + 1 >= Query.required_judgements,
        )
        .values(status="closed")
        .returning(Query.id)
        .cte("closed")
    )
    return Prepared(select(new.c.id).add_cte(completed, closed))


_PG_RECORD_JUDGEMENT = _pg_record_judgement()

_N_JUDGED = Prepared(select(func.count(Judgement.id)).where(Judgement.rater_id == _RATER))
_N_SKIPPED = Prepared(
    select(func.count(Assignment.id)).where(
        Assignment.rater_id == _RATER, Assignment.state == "released"
    )
)
_N_AVAILABLE = Prepared(select(func.count(Query.id)).where(*_eligible()))


# -- the operations -------------------------------------------------------------------------
# Each takes a Session (or a Connection) inside a write transaction and executes Core SQL
# only (no ORM unit of work), so the writer may run it as an ``orm=False`` job.

Conn = Session | Connection | WriteConnection


def _connection(session: Conn) -> Connection | WriteConnection:
    return session.connection() if isinstance(session, Session) else session


def _lock_rater(conn: Connection | WriteConnection, dialect: str, rater_id: int) -> None:
    """Serialise one rater's requests across processes (a row lock on PostgreSQL; on SQLite
    the process's one writer and SQLite's database lock already serialise every write)."""
    if dialect != "postgresql":
        return
    if _LOCK_RATER.scalar(conn, {"p_rater": rater_id}) is None:
        raise NotFound(f"no rater with id {rater_id}")


def _live_lease(conn: Connection | WriteConnection, rater_id: int, now: datetime) -> Lease | None:
    row = _LIVE_LEASE.first(conn, {"p_rater": rater_id, "p_now": now})
    return None if row is None else Lease(**row._asdict())


def _lease_best(
    conn: Connection | WriteConnection,
    dialect: str,
    rater_id: int,
    gold: bool,
    now: datetime,
    expires: datetime,
    claimed=None,
) -> Lease | None:
    """Lease the rater the best eligible query of one kind; None if there is none.
    ``claimed``: a row of that kind already claimed (locked) for them, tried first."""
    params = {"p_rater": rater_id, "p_now": now, "p_gold": gold}
    if dialect != "postgresql":
        # The one writer holds the database from the SELECT on: the first row stands.
        row = _CLAIM[dialect].first(conn, params)
        if row is None:
            return None
        order = _UPSERT_LEASE[dialect].scalar(conn, _lease_params(row, rater_id, now, expires))
        return _lease(row, order, now, expires)
    tried: list[int] = []
    for _ in range(_MAX_CANDIDATES):
        if claimed is None:
            row = _CLAIM[dialect].first(conn, {**params, "p_tried": tried})  # locks the row
        else:
            row, claimed = claimed, None
        if row is None:
            return None
        # The claim's snapshot predates its row lock: the lease is written only if a count
        # taken now (by the INSERT's own, newer snapshot) still finds room.
        order = _PG_LEASE_IF_ROOM.scalar(
            conn,
            {**_lease_params(row, rater_id, now, expires), "p_required": row.required_judgements},
        )
        if order is not None:
            return _lease(row, order, now, expires)
        tried.append(row.query_id)
    return None


def _lease_params(row, rater_id: int, now: datetime, expires: datetime) -> dict:
    return {
        "p_query": row.query_id,
        "p_rater": rater_id,
        "p_order": display_order_for(row.query_id, rater_id),
        "p_now": now,
        "p_expires": expires,
    }


def _lease(row, order: str, now: datetime, expires: datetime) -> Lease:
    return Lease(
        query_id=row.query_id,
        segment_a_id=row.segment_a_id,
        segment_b_id=row.segment_b_id,
        length_a=row.length_a,
        length_b=row.length_b,
        display_order=order,
        leased_at=now,
        expires_at=expires,
        is_gold=row.is_gold,
    )


_LEASE_FIELDS = tuple(f.name for f in dataclasses.fields(Lease))


def next_pair(
    session: Conn,
    rater_id: int,
    *,
    now: datetime,
    lease_seconds: float,
    gold_rate: float,
) -> Lease | None:
    """Lease the rater a pair (or return the one they already hold); None if none is left."""
    conn = _connection(session)
    dialect = conn.dialect.name
    claimed = None
    if dialect == "postgresql":
        # Lock the rater, and read their lease and assignment count; then (a statement of
        # its own, so it sees what committed while the lock was awaited) claim the best
        # pair of the kind their turn asks for: both in one round trip. A rater holding a
        # lease claims nothing.
        states, claims = rows_together(
            conn,
            (_PG_RATER_STATE, {"p_rater": rater_id, "p_now": now}),
            (
                _PG_CLAIM_TURN,
                {"p_rater": rater_id, "p_now": now, "p_rate": gold_rate, "p_tried": []},
            ),
        )
        if not states:
            raise NotFound(f"no rater with id {rater_id}")
        state = states[0]
        if state.query_id is not None:
            return Lease(**{name: getattr(state, name) for name in _LEASE_FIELDS})
        n_assigned = state.n_assigned
        claimed = claims[0] if claims else None
    else:
        held = _live_lease(conn, rater_id, now)
        if held is not None:
            return held
        n_assigned = _N_ASSIGNED.scalar(conn, {"p_rater": rater_id}) if gold_rate > 0 else 0
    if gold_rate > 0:
        # Turns are counted over distinct pairs ever assigned; renewing a lapse is no turn.
        gold_first = is_gold_turn(n_assigned + 1, gold_rate)
        kinds: tuple[bool, ...] = (gold_first, not gold_first)
    else:
        kinds = (False,)
    expires = now + timedelta(seconds=lease_seconds)
    for gold in kinds:
        # (A claim found nothing, or one of the other kind: the kinds are tried as usual.)
        first = claimed if claimed is not None and claimed.is_gold == gold else None
        lease = _lease_best(conn, dialect, rater_id, gold, now, expires, first)
        if lease is not None:
            return lease
    if dialect == "postgresql":
        # Nothing claimed: none left, or (see _CLAIM) a lease this rater was given by
        # another process while this request waited for the rater's row lock.
        return _live_lease(conn, rater_id, now)
    return None


def release(session: Conn, rater_id: int, query_id: int, *, now: datetime) -> bool:
    """Give back (skip) a leased pair; the rater is not offered it again.

    Returns True if a lease was released, False if it already was: releasing is
    idempotent. A lapsed lease can be released too (the rater declines it for good).
    """
    conn = _connection(session)
    _lock_rater(conn, conn.dialect.name, rater_id)
    params = {"p_query": query_id, "p_rater": rater_id, "p_now": now}
    state = _ASSIGNMENT_STATE.scalar(conn, params)
    if state is None:
        if _QUERY_EXISTS.scalar(conn, params) is None:
            raise NotFound(f"query {query_id} does not exist")
        raise Conflict(f"query {query_id} was never assigned to you")
    if state == "completed":
        raise Conflict(f"query {query_id} is already judged by you; it cannot be skipped")
    if state == "released":
        return False
    _RELEASE.rows(conn, params)
    return True


def submit(
    session: Conn,
    rater_id: int,
    query_id: int,
    *,
    preference: float,
    display_order: str,
    time_to_decide_ms: int,
    now: datetime,
) -> Submitted:
    """Store a rater's judgement of a query (see the module docstring for the rules)."""
    if preference not in (1.0, 0.5, 0.0):
        raise InvalidInput(f"preference {preference!r}: expected 1.0, 0.5 or 0.0")
    if display_order not in ("AB", "BA"):
        raise InvalidInput(f"display_order {display_order!r}: expected 'AB' or 'BA'")
    if time_to_decide_ms < 0:
        raise InvalidInput(f"time_to_decide_ms {time_to_decide_ms!r}: expected >= 0")
    conn = _connection(session)
    dialect = conn.dialect.name
    params = {"p_query": query_id, "p_rater": rater_id, "p_now": now}
    if dialect == "postgresql":
        # The rater's row lock, then (a new statement: it sees what was committed while
        # the lock was awaited) the state: in one round trip.
        locked, state = rows_together(
            conn, (_LOCK_RATER, {"p_rater": rater_id}), (_SUBMIT_STATE, params)
        )
        if not locked:
            raise NotFound(f"no rater with id {rater_id}")
        st = state[0] if state else None
    else:
        st = _SUBMIT_STATE.first(conn, params)
    if st is None:
        raise NotFound(f"query {query_id} does not exist")

    # A repeat is answered before the status check: the K-th judgement closes the query,
    # and its retry must still get its id back.
    if st.j_id is not None:
        if st.j_preference != preference or st.j_order != display_order:
            raise Conflict(
                f"query {query_id} already has your judgement {st.j_id} (preference "
                f"{st.j_preference}, display order {st.j_order}); it cannot be changed to "
                f"preference {preference}, display order {display_order}"
            )
        stored = _record(
            st, st.j_id, rater_id, query_id, st.j_preference, st.j_order, st.j_ms, st.j_created
        )
        return Submitted(stored, created=False)

    if st.status != "open":
        raise Conflict(f"query {query_id} is {st.status}: it takes no more judgements")
    if st.a_state is None:
        raise Conflict(
            f"query {query_id} was not assigned to you: ask POST /api/v1/pairs/next for a pair"
        )
    if st.a_order != display_order:
        raise Conflict(
            f"display_order {display_order!r} does not match {st.a_order!r}, "
            f"the order query {query_id} was shown to you in"
        )
    live = st.a_state == "leased" and st.a_expires > now
    if not live:
        used = _USED.scalar(conn, params)
        if used >= st.required_judgements:
            raise Conflict(
                f"your lease on query {query_id} ended and its "
                f"{st.required_judgements} judgement slot(s) went to other raters"
            )

    values = {
        **params,
        "p_preference": preference,
        "p_order": display_order,
        "p_ms": time_to_decide_ms,
    }
    if dialect == "postgresql":
        # The order lock is taken in the statement that inserts, right before the id is
        # drawn, and held until commit: judgement ids are allocated and committed in the
        # same order, also against other processes' writers.
        judgement_id = _PG_RECORD_JUDGEMENT.scalar(conn, {**values, "k": JUDGEMENT_ORDER_LOCK})
    else:
        judgement_id = _INSERT_JUDGEMENT.scalar(conn, values)
        _COMPLETE.rows(conn, params)
        _CLOSE_IF_FULL.rows(conn, params)
    stored = _record(
        st, judgement_id, rater_id, query_id, preference, display_order, time_to_decide_ms, now
    )
    return Submitted(stored, created=True)


def _record(
    st,
    judgement_id: int,
    rater_id: int,
    query_id: int,
    preference: float,
    order: str,
    ms: int,
    created_at: datetime,
) -> JudgementRecord:
    """The judgement as stored; ``st`` is the submit state row (the query's facts)."""
    return JudgementRecord(
        id=judgement_id,
        query_id=query_id,
        rater_id=rater_id,
        segment_a=st.segment_a_id,
        segment_b=st.segment_b_id,
        preference=preference,
        display_order=order,
        time_to_decide_ms=ms,
        is_gold=st.is_gold,
        run_id=st.run_id,
        created_at=created_at,
    )


def progress(session: Conn, rater_id: int, *, now: datetime) -> Progress:
    """The rater's own counts, computed (never stored)."""
    conn = _connection(session)
    params = {"p_rater": rater_id, "p_now": now}
    return Progress(
        judged=_N_JUDGED.scalar(conn, params),
        skipped=_N_SKIPPED.scalar(conn, params),
        available=_N_AVAILABLE.scalar(conn, params),
        current=_live_lease(conn, rater_id, now),
    )


# The next few queries :rater_id would be given (best first), read without locking anything:
# what a UI may prefetch (and show) while the rater judges the pair they hold.
_UPCOMING = (
    select(Query.id, Query.segment_a_id, Query.segment_b_id)
    .where(*_eligible(), Query.is_gold == bindparam("p_gold", type_=Boolean()))
    .order_by(Query.priority.desc(), Query.id.asc())
    .limit(bindparam("p_limit", type_=Integer()))
)


@dataclass(frozen=True)
class Upcoming:
    """A pair a rater would likely be given (nothing leased): ids in DB order (A, B) and the
    display order the rater would see it in."""

    query_id: int
    segment_a_id: str
    segment_b_id: str
    display_order: str


def upcoming_pairs(
    session: Session, rater_id: int, *, now: datetime, limit: int, gold_rate: float = 0.0
) -> list[Upcoming]:
    """The pairs ``rater_id`` would most likely be given next, after the one they hold: the
    best ``limit`` eligible ordinary pairs and, at a ``gold_rate`` above 0, the best gold
    one. The pair of the kind the rater's next turn asks for (as :func:`next_pair` counts
    turns) comes first: it is what :func:`next_pair` leases next unless another rater takes
    it meanwhile. A hint for prefetching only: nothing is leased or locked."""
    conn = _connection(session)
    kinds: list[tuple[bool, int]] = [(False, limit)]
    if gold_rate > 0:
        n_assigned = _N_ASSIGNED.scalar(conn, {"p_rater": rater_id})
        gold_first = is_gold_turn(n_assigned + 1, gold_rate)
        kinds = [(True, 1), (False, limit)] if gold_first else [(False, limit), (True, 1)]
    out = []
    for gold, n in kinds:
        params = {"p_rater": rater_id, "p_now": now, "p_gold": gold, "p_limit": n}
        for q, a, b in session.execute(_UPCOMING, params):
            out.append(Upcoming(q, a, b, display_order_for(q, rater_id)))
    return out
