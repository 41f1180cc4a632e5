"""Bearer tokens, roles and rater accounts.

- A token is ``fapl_`` + 32 random bytes (URL-safe base64). Only its SHA-256 hex digest is
  stored; the token itself is shown once, when the rater is created.
- Roles are ordered ``rater < operator < admin``: a role may do everything the roles below it
  may. The trainer authenticates with an operator token (it registers segments and queries,
  reads judgements and updates its run; see docs/server.md).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import bindparam, select
from sqlalchemy.engine import Connection
from sqlalchemy.orm import Session

from server.db.models import ROLES, AuditLog, Rater, utcnow
from server.errors import Conflict, Forbidden, InvalidInput, NotFound, Unauthenticated

TOKEN_PREFIX = "fapl_"
# How long the API trusts a token it has looked up (see PrincipalCache for the bound).
TOKEN_CACHE_SECONDS = 5.0
ROLE_RANK = {role: rank for rank, role in enumerate(ROLES)}


@dataclass(frozen=True)
class Principal:
    """The authenticated caller of a request (a plain value, detached from any session)."""

    id: int
    name: str
    role: str

    def has_role(self, minimum: str) -> bool:
        """True if this caller's role is ``minimum`` or above it."""
        return ROLE_RANK[self.role] >= ROLE_RANK[minimum]


def new_token() -> str:
    """A fresh random bearer token (43 URL-safe characters after the prefix)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """SHA-256 hex digest of a token: what the raters table stores."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def check_role(role: str) -> str:
    """Return ``role`` if it is one of :data:`ROLES`, else raise InvalidInput naming it."""
    if role not in ROLE_RANK:
        raise InvalidInput(f"role {role!r} is not one of {', '.join(ROLES)}")
    return role


def parse_authorization(header: str | None) -> str:
    """The token from an ``Authorization: Bearer <token>`` header value."""
    if not header:
        raise Unauthenticated("missing Authorization header: expected 'Bearer <token>'")
    scheme, _, token = header.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise Unauthenticated("malformed Authorization header: expected 'Bearer <token>'")
    return token


_BY_TOKEN_HASH = select(Rater.id, Rater.name, Rater.role, Rater.disabled, Rater.token_hash).where(
    Rater.token_hash == bindparam("p_hash")
)


def authenticate(conn: Session | Connection, token: str) -> Principal:
    """The rater owning ``token``; raises Unauthenticated for unknown or disabled tokens.

    ``conn``: a Session or a Connection (the API uses a bare connection: it is cheaper).
    """
    return authenticate_digest(conn, hash_token(token))


def authenticate_digest(conn: Session | Connection, digest: str) -> Principal:
    """:func:`authenticate` for a token already hashed with :func:`hash_token`."""
    row = conn.execute(_BY_TOKEN_HASH, {"p_hash": digest}).first()
    # The lookup is by digest (an index); the constant-time compare guards against any
    # backend that would match case-insensitively or by prefix.
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        raise Unauthenticated("unknown token")
    if row.disabled:
        raise Unauthenticated(f"rater {row.name!r} is disabled")
    return Principal(id=row.id, name=row.name, role=row.role)


class PrincipalCache:
    """Recently authenticated tokens (by digest) → their :class:`Principal`, for ``ttl``
    seconds, so that a busy rater's every request does not look their token up again.

    Staleness bound: a change made *through this cache's process* (an admin disabling a
    rater over the API) takes effect at once, because the route calls :meth:`forget`. A
    change made by another process (``fapl raters disable`` on the command line, a second
    server) takes effect within ``ttl`` seconds. Unknown and disabled tokens are never
    cached, so a new account or a re-enabled one works at once, and a flood of bad tokens
    cannot fill the cache. At most ``max_entries`` tokens are kept (the oldest go first).

    Thread-safe: ``get`` is a lock-free dict read; writers take a lock.
    """

    def __init__(
        self,
        ttl: float = TOKEN_CACHE_SECONDS,
        max_entries: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if ttl < 0:
            raise ValueError(f"ttl={ttl!r}: expected seconds >= 0")
        if max_entries < 1:
            raise ValueError(f"max_entries={max_entries!r}: expected at least 1")
        self.ttl = ttl
        self.max_entries = max_entries
        self._clock = clock
        self._entries: dict[str, tuple[Principal, float]] = {}
        self._lock = threading.Lock()
        # Bumped by forget(): a look-up that started before it must not store its result.
        self.generation = 0

    def get(self, digest: str) -> Principal | None:
        """The cached principal of a token digest, or None (unknown, expired or forgotten)."""
        entry = self._entries.get(digest)
        if entry is None:
            return None
        principal, expires = entry
        if self._clock() >= expires:
            with self._lock:
                if self._entries.get(digest) is entry:
                    del self._entries[digest]
            return None
        return principal

    def put(self, digest: str, principal: Principal, generation: int) -> None:
        """Remember a principal looked up from the database when ``generation`` was current;
        ignored if :meth:`forget` ran since (the look-up may predate the change)."""
        if self.ttl == 0:
            return
        with self._lock:
            if generation != self.generation:
                return
            entries = self._entries
            while len(entries) >= self.max_entries:
                del entries[next(iter(entries))]  # dicts keep insertion order: the oldest
            entries[digest] = (principal, self._clock() + self.ttl)

    def forget(self, rater_id: int | None = None) -> None:
        """Drop a rater's cached tokens (all tokens if ``rater_id`` is None): call after
        disabling a rater or changing their role."""
        with self._lock:
            self.generation += 1
            if rater_id is None:
                self._entries.clear()
                return
            for digest in [d for d, (p, _) in self._entries.items() if p.id == rater_id]:
                del self._entries[digest]

    def __len__(self) -> int:
        return len(self._entries)


def require_role(principal: Principal, minimum: str) -> Principal:
    """Return ``principal`` if its role is at least ``minimum``, else raise Forbidden."""
    if not principal.has_role(minimum):
        raise Forbidden(
            f"this action needs the {minimum!r} role or higher; "
            f"rater {principal.name!r} has {principal.role!r}"
        )
    return principal


def audit(
    session: Session,
    actor_id: int | None,
    action: str,
    target: str,
    details: dict | None = None,
    at: datetime | None = None,
) -> None:
    """Append one row to the audit log (inside the caller's transaction)."""
    session.add(
        AuditLog(
            actor_id=actor_id,
            action=action,
            target=target,
            details=details or {},
            at=at or utcnow(),
        )
    )


def audit_entries(session: Session, after: int, limit: int) -> list[AuditLog]:
    """Audit log rows with id > ``after``, oldest first, at most ``limit``."""
    stmt = select(AuditLog).where(AuditLog.id > after).order_by(AuditLog.id).limit(limit)
    return list(session.scalars(stmt))


def rater_names(session: Session, ids: list[int]) -> dict[int, str]:
    """Rater id -> name for the given ids (unknown ids are left out)."""
    if not ids:
        return {}
    return dict(session.execute(select(Rater.id, Rater.name).where(Rater.id.in_(ids))).all())


def create_rater(
    session: Session,
    name: str,
    role: str,
    *,
    actor_id: int | None = None,
    via: str = "api",
    now: datetime | None = None,
) -> tuple[Rater, str]:
    """Create a rater and return it with its one-time token (the only time it is known).

    Raises Conflict if the name is taken, InvalidInput for an empty name or unknown role.
    """
    name = name.strip()
    if not name or len(name) > 100:
        raise InvalidInput(f"rater name {name!r}: expected 1 to 100 characters")
    if name.isdigit():
        raise InvalidInput(f"rater name {name!r} is all digits, which reads as an id")
    check_role(role)
    if session.scalar(select(Rater.id).where(Rater.name == name)) is not None:
        raise Conflict(f"a rater named {name!r} already exists")
    token = new_token()
    rater = Rater(
        name=name,
        role=role,
        token_hash=hash_token(token),
        disabled=False,
        created_at=now or utcnow(),
    )
    session.add(rater)
    session.flush()
    audit(
        session,
        actor_id,
        "rater.create",
        f"rater:{rater.id}",
        {"name": name, "role": role, "via": via},
        now,
    )
    return rater, token


def find_rater(session: Session, ref: str | int) -> Rater:
    """A rater by id (int or digits) or by name; raises NotFound naming the reference."""
    if isinstance(ref, int) or (isinstance(ref, str) and ref.isdigit()):
        rater = session.get(Rater, int(ref))
    else:
        rater = session.scalar(select(Rater).where(Rater.name == ref))
    if rater is None:
        raise NotFound(f"no rater {ref!r}")
    return rater


def disable_rater(
    session: Session,
    ref: str | int,
    *,
    actor_id: int | None = None,
    via: str = "api",
    now: datetime | None = None,
) -> Rater:
    """Disable a rater: their token stops working at once. Idempotent.

    An admin cannot disable themselves (there would be nobody left to undo it).
    """
    rater = find_rater(session, ref)
    if actor_id is not None and rater.id == actor_id:
        raise Conflict("you cannot disable your own account")
    if not rater.disabled:
        rater.disabled = True
        audit(
            session,
            actor_id,
            "rater.disable",
            f"rater:{rater.id}",
            {"name": rater.name, "via": via},
            now,
        )
    return rater


def list_raters(session: Session) -> list[Rater]:
    """All raters, oldest first."""
    return list(session.scalars(select(Rater).order_by(Rater.id)))
