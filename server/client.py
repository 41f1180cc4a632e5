"""The one typed HTTP client of the labelling service's API (``/api/v1``).

Everything that talks to the service over HTTP — the web UI (``web/``), the benchmark's
raters, synthetic raters, scripts — goes through :class:`ApiClient`, with the caller's own
bearer token, so a client holds no privilege the API does not give that token.

    from server.client import ApiClient

    api = ApiClient("http://127.0.0.1:8000", token)
    pair = api.next_pair()                      # None when nothing waits for you
    left, right = pair.shown()                  # the segments in display order
    steps = api.segment_steps(left.id)          # list[envsim.record.RaterStep]
    stored = api.judge(pair, "left")            # maps the display order back: DB order
    assert stored.preference == (1.0 if pair.display_order == "AB" else 0.0)

Answers are frozen dataclasses; errors are :class:`ApiError` subclasses carrying the HTTP
status, the API's error ``code`` and its message (``detail``). A connection that fails
before an answer is :class:`ApiUnreachable`; a 503 (the service's database is stopped or
restarting, or its store is not ready) is :class:`ServiceUnavailable`. Both are
:data:`TRANSIENT`: wait and send the same request again (raters hold their judgement, the
worker keeps training). :meth:`ApiClient.submit` retries on connection failures and 5xx
answers: the API stores an identical repeat once (200 instead of 201), so a retried
judgement is never counted twice.

Thread-safe: one :class:`httpx.Client` (a connection pool) per ApiClient.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal

import httpx

from envsim.record import RaterStep, StepRecord

__all__ = [
    "API_PREFIX",
    "Choice",
    "CHOICES",
    "ApiClient",
    "ApiError",
    "ApiUnreachable",
    "Unauthorized",
    "Forbidden",
    "NotFound",
    "Conflict",
    "InvalidRequest",
    "ServiceUnavailable",
    "TRANSIENT",
    "Me",
    "SegmentRef",
    "PairHint",
    "Pair",
    "Judgement",
    "Progress",
    "Job",
    "RunStatus",
    "Rater",
    "RaterCreated",
    "RaterAgreement",
    "RaterGold",
    "StoredDemonstration",
    "MetricPoint",
    "label_for",
    "ago",
]

API_PREFIX = "/api/v1"

#: What a rater can answer about a pair as shown: the left one is better, the right one,
#: or they are equal (the paper's (1,0), (0,1), (0.5,0.5) in display order).
Choice = Literal["left", "right", "equal"]
CHOICES: tuple[Choice, ...] = ("left", "right", "equal")


def label_for(choice: Choice, display_order: str) -> float:
    """The stored label P(A better than B), in DB order, of a choice made on a pair shown in
    ``display_order`` ("AB": A on the left; "BA": B on the left)."""
    if display_order not in ("AB", "BA"):
        raise ValueError(f"display_order must be 'AB' or 'BA', got {display_order!r}")
    if choice == "equal":
        return 0.5
    if choice not in ("left", "right"):
        raise ValueError(f"choice must be one of {CHOICES}, got {choice!r}")
    a_on_left = display_order == "AB"
    return 1.0 if (choice == "left") == a_on_left else 0.0


# -- errors ---------------------------------------------------------------------------------


class ApiError(Exception):
    """The API answered with an error. ``status``: HTTP status; ``code``: the API's stable
    error kind (``conflict``, ``unauthenticated`` ...); ``detail``: its message."""

    def __init__(self, status: int, code: str, detail: Any, method: str = "", path: str = ""):
        self.status, self.code, self.detail = status, code, detail
        self.method, self.path = method, path
        where = f"{method} {path}: " if method else ""
        super().__init__(f"{where}{status} {code}: {detail}")


class Unauthorized(ApiError):
    """401: no token, an unknown one, or a disabled account's (a revoked invite)."""


class Forbidden(ApiError):
    """403: the token's role does not allow this."""


class NotFound(ApiError):
    """404: no such query, segment, job or rater."""


class Conflict(ApiError):
    """409: the request contradicts the stored state (a pair no longer yours, closed...)."""


class InvalidRequest(ApiError):
    """422 (or another 4xx): the request's values are not acceptable."""


class ServiceUnavailable(ApiError):
    """503: the service cannot serve this now (its database is down or restarting:
    ``code`` ``database_unavailable``; or its store is not ready). Send the same request
    again later (the answer's ``Retry-After`` says when): if the database went away during
    its commit, it may have been stored, and a repeated judgement is stored once."""


class ApiUnreachable(Exception):
    """No answer: the connection failed or timed out (nothing is known to be stored)."""


#: Errors after which the same request should simply be sent again later.
TRANSIENT = (ApiUnreachable, ServiceUnavailable)

_BY_STATUS = {
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    503: ServiceUnavailable,
}


# -- answers --------------------------------------------------------------------------------


def _time(value: str | None) -> datetime | None:
    return None if value is None else datetime.fromisoformat(value.replace("Z", "+00:00"))


def ago(when: datetime | None, now: datetime) -> str:
    """How long before ``now`` ``when`` was, for people: "12 s ago", "4 min ago", "3 h ago",
    "2 d ago" (rounded down; "—" for None). A job's heartbeat age in the UI's Runs tab and
    ``fapl jobs list``."""
    if when is None:
        return "—"
    seconds = max(0, int((now - when).total_seconds()))
    for unit, size in (("d", 86_400), ("h", 3_600), ("min", 60)):
        if seconds >= size:
            return f"{seconds // size} {unit} ago"
    return f"{seconds} s ago"


@dataclass(frozen=True)
class Me:
    id: int
    name: str
    role: str

    def has_role(self, minimum: str) -> bool:
        order = ("rater", "operator", "admin")
        return order.index(self.role) >= order.index(minimum)


@dataclass(frozen=True)
class SegmentRef:
    id: str
    length: int
    replay_url: str


@dataclass(frozen=True)
class Pair:
    """A leased pair; ``segment_a``/``segment_b`` in DB order, shown in ``display_order``."""

    query_id: int
    display_order: str
    segment_a: SegmentRef
    segment_b: SegmentRef
    leased_at: datetime
    expires_at: datetime

    def shown(self) -> tuple[SegmentRef, SegmentRef]:
        """(left, right) as the rater sees them."""
        if self.display_order == "AB":
            return self.segment_a, self.segment_b
        return self.segment_b, self.segment_a

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Pair:
        return cls(
            query_id=d["query_id"],
            display_order=d["display_order"],
            segment_a=SegmentRef(**d["segment_a"]),
            segment_b=SegmentRef(**d["segment_b"]),
            leased_at=_time(d["leased_at"]),
            expires_at=_time(d["expires_at"]),
        )


@dataclass(frozen=True)
class PairHint:
    """A pair you would likely be given next (``GET /pairs/upcoming``; nothing leased):
    segment ids in DB order, shown in ``display_order``."""

    query_id: int
    display_order: str
    segment_a: str
    segment_b: str

    def shown(self) -> tuple[str, str]:
        """(left, right) segment ids as the rater would see them."""
        if self.display_order == "AB":
            return self.segment_a, self.segment_b
        return self.segment_b, self.segment_a


@dataclass(frozen=True)
class Judgement:
    id: int
    query_id: int
    preference: float
    display_order: str
    created_at: datetime
    created: bool  # False: an identical earlier submission was stored instead


@dataclass(frozen=True)
class Progress:
    judged: int
    skipped: int
    available: int
    current: Pair | None


@dataclass(frozen=True)
class Job:
    id: int
    kind: str
    config: dict[str, Any]
    status: str
    created_by: int | None
    worker: str | None
    message: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempt: int = 0
    heartbeat_at: datetime | None = None
    lease_expires_at: datetime | None = None
    progress: float | None = None

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Job:
        times = ("created_at", "started_at", "finished_at", "heartbeat_at", "lease_expires_at")
        return cls(**{**d, **{k: _time(d.get(k)) for k in times}})


@dataclass(frozen=True)
class Heartbeat:
    """The answer to a heartbeat: the job, and whether the worker must stop (cancelled)."""

    job: Job
    stop: bool


@dataclass(frozen=True)
class RunStatus:
    id: int
    kind: str
    status: str
    message: str | None
    segments: int
    queries: dict[str, int]
    judgements: int
    last_judgement_id: int | None


@dataclass(frozen=True)
class Rater:
    id: int
    name: str
    role: str
    disabled: bool
    created_at: datetime


@dataclass(frozen=True)
class RaterCreated:
    rater: Rater
    token: str
    invite_url: str | None


@dataclass(frozen=True)
class RaterAgreement:
    rater_id: int
    name: str | None
    n_judgements: int
    consensus_agreement: float | None
    gold_agreement: float | None
    n_gold: int


@dataclass(frozen=True)
class RaterGold:
    """A rater's agreement with the gold pairs (``GET /gold-agreement``)."""

    rater_id: int
    n_gold: int
    gold_agreement: float
    gold_mean_abs_diff: float


@dataclass(frozen=True)
class StoredDemonstration:
    run: str
    segments: list[str]
    steps: int
    outcome: str | None
    created: bool


@dataclass(frozen=True)
class MetricPoint:
    """One value of a run's learning curve: ``name`` at training ``step``."""

    id: int
    step: int
    name: str
    value: float


def _rater(d: Mapping[str, Any]) -> Rater:
    return Rater(**{**d, "created_at": _time(d["created_at"])})


# -- the client -----------------------------------------------------------------------------


class ApiClient:
    """A client of one service (``base_url``, e.g. ``http://127.0.0.1:8000``) with one token.

    ``timeout``: seconds per request; ``transport``: an httpx transport (tests pass
    ``httpx.ASGITransport`` or a ``MockTransport``); ``sleep``: the pause between retries
    (tests pass a recorder).
    """

    def __init__(
        self,
        base_url: str,
        token: str | None,
        *,
        timeout: float = 10.0,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.token = token
        self._sleep = sleep
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=timeout, transport=transport
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> ApiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- plumbing -------------------------------------------------------------------------

    def _request(
        self,
        method: str,
        path: str,
        *,
        json_body: Any = None,
        params: Mapping[str, Any] | None = None,
        prefix: str = API_PREFIX,
    ) -> httpx.Response:
        url = prefix + path
        try:
            r = self._http.request(
                method,
                url,
                json=json_body,
                params={k: v for k, v in (params or {}).items() if v is not None},
            )
        except httpx.HTTPError as exc:
            raise ApiUnreachable(f"{method} {self.base_url}{url}: {exc}") from exc
        if r.status_code >= 400:
            try:
                body = r.json()
                code, detail = body.get("code", "error"), body.get("detail", r.text)
            except (ValueError, AttributeError):
                code, detail = "error", r.text[:500]
            cls = _BY_STATUS.get(r.status_code, InvalidRequest if r.status_code < 500 else ApiError)
            raise cls(r.status_code, code, detail, method, url)
        return r

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        return self._request(method, path, **kw).json()

    # -- anyone ---------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """``GET /healthz`` (no token needed): the process answers."""
        return self._json("GET", "/healthz", prefix="")

    def ready(self) -> dict[str, Any]:
        """``GET /readyz`` (no token needed): the process reaches its database
        (:class:`ServiceUnavailable` while it does not)."""
        return self._json("GET", "/readyz", prefix="")

    def me(self) -> Me:
        return Me(**self._json("GET", "/me"))

    # -- raters ---------------------------------------------------------------------------

    def next_pair(self) -> Pair | None:
        """Lease the next pair (or get the one you hold); None when none is available."""
        pair = self._json("POST", "/pairs/next")["pair"]
        return None if pair is None else Pair.from_json(pair)

    def release(self, query_id: int) -> bool:
        """Skip a leased pair; False if there was no live lease to release."""
        return bool(self._json("POST", f"/pairs/{query_id}/release")["released"])

    def upcoming_pairs(self, limit: int = 2) -> list[PairHint]:
        """The pairs you would likely get next, the likeliest first (nothing is leased)."""
        d = self._json("GET", "/pairs/upcoming", params={"limit": limit})
        return [PairHint(**p) for p in d["pairs"]]

    def progress(self) -> Progress:
        d = self._json("GET", "/me/progress")
        cur = d["current"]
        return Progress(
            judged=d["judged"],
            skipped=d["skipped"],
            available=d["available"],
            current=None if cur is None else Pair.from_json(cur),
        )

    def submit(
        self,
        query_id: int,
        preference: float,
        display_order: str,
        time_to_decide_ms: int,
        *,
        retries: int = 3,
        backoff: float = 0.2,
    ) -> Judgement:
        """Store a judgement (``preference`` = P(A better than B), DB order).

        Retries up to ``retries`` times on a failed connection or a 5xx answer, waiting
        ``backoff`` s, then twice that, ...: an identical repeat is stored once, so a
        retry whose first attempt did reach the database is answered with that judgement
        (``created`` False). 4xx answers are not retried (a conflict stays a conflict).
        """
        body = {
            "query_id": query_id,
            "label": preference,
            "display_order": display_order,
            "time_to_decide_ms": int(time_to_decide_ms),
        }
        attempt = 0
        while True:
            try:
                d = self._json("POST", "/judgements", json_body=body)
                return Judgement(**{**d, "created_at": _time(d["created_at"])})
            except (ApiUnreachable, ApiError) as exc:
                transient = isinstance(exc, ApiUnreachable) or exc.status >= 500
                if not transient or attempt >= retries:
                    raise
            self._sleep(backoff * 2**attempt)
            attempt += 1

    def judge(self, pair: Pair, choice: Choice, time_to_decide_ms: int = 0, **kw) -> Judgement:
        """Submit a choice made on ``pair`` as shown (left/right/equal), in DB order."""
        return self.submit(
            pair.query_id,
            label_for(choice, pair.display_order),
            pair.display_order,
            time_to_decide_ms,
            **kw,
        )

    def segment_steps(self, segment_id: str) -> list[RaterStep]:
        """A segment's steps in the rater view (what the replay draws)."""
        return [RaterStep.from_json(d) for d in self._lines(segment_id, "rater")]

    def segment_records(self, segment_id: str) -> list[StepRecord]:
        """A segment's full records (operator role: rewards and every event)."""
        return [StepRecord.from_json(d) for d in self._lines(segment_id, "full")]

    def _lines(self, segment_id: str, view: str) -> Iterable[dict[str, Any]]:
        from urllib.parse import quote

        r = self._request(
            "GET", f"/segments/{quote(segment_id, safe='')}/records", params={"view": view}
        )
        return [json.loads(line) for line in r.text.splitlines() if line]

    def store_demonstration(self, demo: Any) -> StoredDemonstration:
        """Store a tele-op episode (:class:`envsim.demonstration.Demonstration`) as expert
        experience; a retry of the same episode stores nothing new (``created`` False)."""
        d = demo.to_json()
        body = {"steps": d["steps"], "final": d["final"], "preset": d["preset"]}
        return StoredDemonstration(**self._json("POST", "/demonstrations", json_body=body))

    # -- operators ------------------------------------------------------------------------

    def list_jobs(self, status: str | None = None, limit: int = 100) -> list[Job]:
        return [
            Job.from_json(j)
            for j in self._json("GET", "/jobs", params={"status": status, "limit": limit})
        ]

    def create_job(self, kind: str, config: Mapping[str, Any]) -> Job:
        return Job.from_json(
            self._json("POST", "/jobs", json_body={"kind": kind, "config": config})
        )

    def cancel_job(self, job_id: int) -> Job:
        return Job.from_json(self._json("POST", f"/jobs/{job_id}/cancel"))

    def get_job(self, job_id: int) -> Job:
        return Job.from_json(self._json("GET", f"/jobs/{job_id}"))

    # -- workers --------------------------------------------------------------------------

    def claim_job(self, worker: str, kind: str | None = None, lease_s: float = 60.0) -> Job | None:
        """Lease the next claimable job: running with an expired lease, else the oldest queued."""
        body = {"worker": worker, "kind": kind, "lease_s": lease_s}
        job = self._json("POST", "/jobs/claim", json_body=body)["job"]
        return None if job is None else Job.from_json(job)

    def heartbeat(
        self,
        job: Job,
        *,
        progress: float | None = None,
        message: str | None = None,
        lease_s: float = 60.0,
    ) -> Heartbeat:
        """Renew ``job``'s lease (as claimed: its worker and attempt); 409 once it was lost."""
        body = {
            "worker": job.worker,
            "attempt": job.attempt,
            "progress": progress,
            "message": message,
            "lease_s": lease_s,
        }
        d = self._json("POST", f"/jobs/{job.id}/heartbeat", json_body=body)
        return Heartbeat(job=Job.from_json(d["job"]), stop=d["stop"])

    def report_status(self, job: Job, status: str, message: str | None = None) -> RunStatus:
        """running / done / failed, under ``job``'s lease (a stale attempt is 409)."""
        body = {"status": status, "message": message, "worker": job.worker, "attempt": job.attempt}
        return RunStatus(**self._json("POST", f"/runs/{job.id}/status", json_body=body))

    def run_status(self, run_id: int) -> RunStatus:
        return RunStatus(**self._json("GET", f"/runs/{run_id}/status"))

    def cancel_query(self, query_id: int) -> dict[str, Any]:
        return self._json("POST", f"/queries/{query_id}/cancel")

    def register_segments(self, segments: list[Mapping[str, Any]]) -> dict[str, int]:
        return self._json("POST", "/segments", json_body={"segments": list(segments)})

    def register_stored(self, segments: Iterable[Any], store_file: str) -> dict[str, int]:
        """Register segments (:class:`server.store.Segment`) already written to the store in
        ``store_file`` (the name ``SegmentStore.write_segments`` returned)."""
        return self.register_segments(
            [
                {
                    "id": s.segment_id,
                    "episode": s.meta.episode,
                    "source": s.meta.source,
                    "start_step": s.meta.start_step,
                    "length": s.meta.length,
                    "store_file": store_file,
                }
                for s in segments
            ]
        )

    def register_queries(self, queries: list[Mapping[str, Any]]) -> list[int]:
        d = self._json("POST", "/queries", json_body={"queries": list(queries)})
        return [q["id"] for q in d["queries"]]

    def judgements(
        self, after: int = 0, limit: int = 1000, run_id: int | None = None
    ) -> tuple[list[dict], int]:
        """Judgements with id > ``after`` (of ``run_id``'s queries, if given) and the next
        cursor (the trainer's poll)."""
        params = {"after": after, "limit": limit, "run_id": run_id}
        d = self._json("GET", "/judgements", params=params)
        return d["judgements"], d["next_cursor"]

    def gold_agreement(self, as_of: int | None = None) -> tuple[list[RaterGold], int]:
        """Each rater's agreement with the gold pairs over the judgements with id <=
        ``as_of`` (None: the newest), and the id it was counted as of."""
        d = self._json("GET", "/gold-agreement", params={"as_of": as_of})
        return [RaterGold(**r) for r in d["raters"]], d["as_of_judgement_id"]

    def report_metrics(self, run_id: int, points: Iterable[tuple[int, str, float]]) -> int:
        """Add learning-curve points ``(step, name, value)`` to a run; returns the count."""
        body = {"points": [{"step": s, "name": n, "value": v} for s, n, v in points]}
        return int(self._json("POST", f"/runs/{run_id}/metrics", json_body=body)["added"])

    def metrics(self, run_id: int, after: int = 0) -> tuple[list[MetricPoint], int]:
        """A run's learning-curve points with id > ``after``, and the next cursor."""
        d = self._json("GET", f"/runs/{run_id}/metrics", params={"after": after})
        return [MetricPoint(**p) for p in d["points"]], d["next_cursor"]

    # -- admins ---------------------------------------------------------------------------

    def list_raters(self) -> list[Rater]:
        return [_rater(r) for r in self._json("GET", "/raters")]

    def create_rater(self, name: str, role: str = "rater") -> RaterCreated:
        d = self._json("POST", "/raters", json_body={"name": name, "role": role})
        return RaterCreated(rater=_rater(d["rater"]), token=d["token"], invite_url=d["invite_url"])

    def disable_rater(self, rater_id: int) -> Rater:
        return _rater(self._json("POST", f"/raters/{rater_id}/disable"))

    def agreement(self) -> tuple[float | None, list[RaterAgreement]]:
        """Krippendorff's alpha and each rater's agreement (``GET /admin/agreement``)."""
        d = self._json("GET", "/admin/agreement")
        raters = [
            RaterAgreement(
                rater_id=r["rater_id"],
                name=r["name"],
                n_judgements=r["n_judgements"],
                consensus_agreement=r["consensus_agreement"],
                gold_agreement=r["gold_agreement"],
                n_gold=r["n_gold"],
            )
            for r in d["raters"]
        ]
        return d["alpha"], raters

    def export(self, table: str = "judgements", format: str = "parquet") -> tuple[bytes, str]:
        """One file of the dataset export and its file name (``GET /admin/export``)."""
        r = self._request("GET", "/admin/export", params={"table": table, "format": format})
        disposition = r.headers.get("content-disposition", "")
        name = (
            disposition.split("filename=", 1)[-1].strip('"')
            if "filename=" in disposition
            else (f"{table}.{format if format != 'jsonl' else 'jsonl'}")
        )
        return r.content, name
