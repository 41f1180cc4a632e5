"""Benchmark: the labelling service under 50 concurrent synthetic raters, SQLite and PostgreSQL.

Run with ``python bench/server.py`` (``make bench``); prints ONE JSON object per backend on
stdout (progress goes to stderr).

For each backend it

1. writes synthetic segments to a fresh MCAP segment store (``server.store.synthetic``);
2. makes a fresh database (a SQLite file; on PostgreSQL a new database on the server named
   by ``--pg-url``, dropped afterwards), runs ``fapl db upgrade`` and ``fapl raters add`` for
   an admin, and starts ``fapl serve`` as a subprocess on a free loopback port (the service's
   default settings: SQLite ``synchronous=FULL``, gold rate 0.1);
3. through the HTTP API: creates a trainer (operator) account, registers the segments and
   the queries (K judgements each, some gold), and creates the raters;
4. runs the raters for ``--duration`` seconds, each on its own keep-alive HTTP/1.1
   connection: by default every rater is a coroutine on one asyncio event loop in one thread
   (``--client asyncio``); ``--client stdlib`` (http.client) or ``--client httpx`` give each
   rater a thread instead. Each loops ``POST /pairs/next`` -> ``POST /judgements`` with a
   label drawn from a hidden ground-truth score (Bradley-Terry with a tie band; see :class:`SyntheticRater`);
5. stops the clients, then reads the judgements table directly (not through the API) and
   checks that every acknowledged judgement is stored exactly once.

Reported per backend: ``judgements_per_s`` (new judgements acknowledged per second between
the end of the warm-up and the end of the run: the sustained rate), latency percentiles of
next-pair and submit as the client measures them (request sent to response parsed, loopback),
``acknowledged`` (201 answers), ``stored`` (rows in the table), ``lost`` (acknowledged ids
missing from the table), ``duplicated`` (extra rows for one (query, rater), or an id
acknowledged twice as new), ``over_k`` (queries with more than K judgements), ``errors`` (by
HTTP status), ``correct`` and ``targets_met``. Targets: p99 submit <= 100 ms, >= 300
judgements/s on SQLite (issue 3) and >= 500 on PostgreSQL (issue 8), zero lost or
duplicated. ``--servers N`` runs N ``fapl serve`` processes on the one PostgreSQL database,
each rater keeping to one of them. The exit status is 1 if a judgement was lost, duplicated or stored
under the wrong (query, rater) -- missed speed targets only show in ``targets_met``.

The clients run in this process, on the same cores as the server: client CPU time is part
of what limits the numbers (``client_cpu_s`` / ``server_cpu_s`` / ``postgres_cpu_s`` say how
the time split, ``total_cpu_ms_per_judgement`` what one judgement costs the machine). The
asyncio client costs about a quarter of the CPU per judgement of 50 http.client threads.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import http.client
import json
import math
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run as `python bench/server.py` from a checkout

from fapl.machine import cpu_info  # noqa: E402

DEFAULT_PG = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
TARGET_P99_SUBMIT_MS = 100.0
# Issue 3 (SQLite) and issue 8 (PostgreSQL, a first-class backend).
TARGET_JUDGEMENTS_PER_S = {"sqlite": 300.0, "postgresql": 500.0}


def log(msg: str) -> None:
    print(f"[bench/server] {msg}", file=sys.stderr, flush=True)


# -- synthetic raters -----------------------------------------------------------------------


@dataclass
class SyntheticRater:
    """Labels a pair from hidden per-segment scores, with simple noise.

    ``P(A > B) = sigmoid((s_A - s_B) / temperature)``; when ``|s_A - s_B| < tie_band`` the
    rater says 0.5 (equally good); otherwise 1.0 with that probability, else 0.0. Labels are
    P(A > B) in the pair's DB order (A = ``segment_a``), as the API expects.
    """

    rng: np.random.Generator
    scores: dict[str, float]
    temperature: float = 0.5
    tie_band: float = 0.1

    def label(self, segment_a: str, segment_b: str) -> float:
        d = self.scores[segment_a] - self.scores[segment_b]
        if abs(d) < self.tie_band:
            return 0.5
        p = 1.0 / (1.0 + math.exp(-d / self.temperature))
        return 1.0 if self.rng.random() < p else 0.0


# -- the service under test -----------------------------------------------------------------


def run_fapl(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    out = subprocess.run(
        [sys.executable, "-m", "fapl", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"fapl {' '.join(args[:2])} failed ({out.returncode}): {out.stderr}")
    return out


class Served:
    """``fapl serve`` in a subprocess; ``base_url`` once it prints where it listens."""

    def __init__(self, db_url: str, store: Path, log_path: Path, extra: list[str]) -> None:
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "fapl", "serve", "--db", db_url, "--store", str(store)]
            + ["--host", "127.0.0.1", "--api-port", "0", *extra],
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            cwd=REPO,
        )
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, args=(lines,), daemon=True).start()
        deadline = time.monotonic() + 60
        self.base_url = None
        while self.base_url is None:
            try:
                line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                self.stop()
                raise RuntimeError(f"fapl serve did not start:\n{log_path.read_text()}") from None
            if "listening on " in line:
                self.base_url = line.split("listening on ", 1)[1].split()[0]

    def _pump(self, lines: queue.Queue[str]) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            lines.put(line)

    def cpu_seconds(self) -> float | None:
        """User + system CPU time of the server process so far (Linux /proc)."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def _fleet_cpu(fleet: list[Served]) -> float | None:
    times = [f.cpu_seconds() for f in fleet]
    return None if any(t is None for t in times) else sum(times)


def postgres_cpu(db_url: str) -> dict[int, float]:
    """CPU seconds (user + system) of each PostgreSQL backend connected to ``db_url``'s
    database, by pid (Linux /proc; the server runs on this machine). Empty if unreadable."""
    import psycopg
    from sqlalchemy.engine import make_url

    url = make_url(db_url)
    dsn = url.set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(dsn, autocommit=True) as conn:
        pids = [
            r[0]
            for r in conn.execute(
                "SELECT pid FROM pg_stat_activity WHERE datname = %s AND pid <> pg_backend_pid()",
                (url.database,),
            )
        ]
    out = {}
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[pid] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


class PostgresDatabase:
    """A brand-new database on the server of ``base_url``; ``drop()`` removes it."""

    def __init__(self, base_url: str) -> None:
        import psycopg
        from sqlalchemy.engine import make_url

        self._psycopg = psycopg
        base = make_url(base_url)
        self.name = f"fapl_bench_{uuid.uuid4().hex[:12]}"
        self._admin_dsn = base.set(drivername="postgresql").render_as_string(hide_password=False)
        with psycopg.connect(self._admin_dsn, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{self.name}"')
        self.url = base.set(drivername="postgresql+psycopg", database=self.name).render_as_string(
            hide_password=False
        )

    def drop(self) -> None:
        with self._psycopg.connect(self._admin_dsn, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{self.name}" WITH (FORCE)')


# -- one backend ----------------------------------------------------------------------------


@dataclass
class ClientStats:
    next_ms: list[float] = field(default_factory=list)
    submit_ms: list[float] = field(default_factory=list)
    acks: list[tuple[float, int, int, int]] = field(default_factory=list)  # t, id, query, rater
    repeats: int = 0  # 200 answers: an identical earlier submission
    errors: Counter = field(default_factory=Counter)
    exhausted: bool = False


class _Reply:
    """The two things the labelling loop reads from an answer (httpx.Response has both)."""

    __slots__ = ("status_code", "_body")

    def __init__(self, status_code: int, body: bytes) -> None:
        self.status_code = status_code
        self._body = body

    def json(self):
        return json.loads(self._body)

    def raise_for_status(self) -> None:
        if self.status_code >= 400:
            raise http.client.HTTPException(f"HTTP {self.status_code}: {self._body[:200]!r}")


class _NoDelayConnection(http.client.HTTPConnection):
    def connect(self) -> None:
        super().connect()
        # Like the server's sockets: no Nagle delay on a keep-alive request/response.
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class StdlibClient:
    """One keep-alive HTTP/1.1 connection through the standard library's http.client.

    The default client: the raters run in this process, on the same cores as the server,
    and httpx costs several times more CPU per request (and holds the GIL longer, so the 50
    client threads queue behind each other), which the latencies then include. Same
    requests, same measurement points (sent -> answer parsed). ``--client httpx`` measures
    with httpx instead.
    """

    def __init__(self, base_url: str, headers: dict[str, str], timeout: float) -> None:
        url = urlsplit(base_url)
        self._conn = _NoDelayConnection(url.hostname, url.port, timeout=timeout)
        self._headers = {**headers, "Content-Type": "application/json"}

    def _request(self, method: str, path: str, body: bytes | None) -> _Reply:
        self._conn.request(method, path, body=body, headers=self._headers)
        answer = self._conn.getresponse()
        return _Reply(answer.status, answer.read())

    def get(self, path: str) -> _Reply:
        return self._request("GET", path, None)

    def post(self, path: str, json: dict | None = None) -> _Reply:  # noqa: A002 - httpx's name
        return self._request("POST", path, b"" if json is None else _dumps(json))

    def __enter__(self) -> StdlibClient:
        return self

    def __exit__(self, *exc) -> None:
        self._conn.close()


def _dumps(body: dict) -> bytes:
    return json.dumps(body, separators=(",", ":")).encode()


CLIENT_ERRORS = (httpx.HTTPError, http.client.HTTPException, OSError)


def make_client(kind: str, base_url: str, token: str):
    headers = {"Authorization": f"Bearer {token}"}
    if kind == "httpx":
        return httpx.Client(base_url=base_url, headers=headers, timeout=60.0)
    return StdlibClient(base_url, headers, timeout=60.0)


def rater_loop(
    base_url: str,
    token: str,
    rater_id: int,
    rater: SyntheticRater,
    start: threading.Barrier,
    t0: list[float],
    stop_at: list[float],
    max_judgements: int,
    out: ClientStats,
    client_kind: str = "stdlib",
) -> None:
    """One rater in its own thread: next pair -> submit, until the deadline, the cap or no
    pair is left."""
    try:
        with make_client(client_kind, base_url, token) as client:
            client.get("/api/v1/me").raise_for_status()  # open the keep-alive connection first
            start.wait()
            loop = _labelling(rater, rater_id, t0, stop_at, max_judgements, out)
            with contextlib.suppress(StopIteration):
                request = next(loop)
                while True:
                    request = loop.send(client.post(*request))
    except (*CLIENT_ERRORS, threading.BrokenBarrierError) as exc:
        # Reported in the result (errors), never swallowed: a dead server shows up there.
        out.errors[f"{type(exc).__name__}: {exc}"[:200]] += 1
        start.abort()  # a rater that cannot start would leave the others waiting forever


class AsyncClient:
    """One keep-alive HTTP/1.1 connection on an asyncio event loop, for ``--client
    asyncio`` (the default): every rater's connection on one loop in one thread.

    Plain HTTP/1.1 over TCP (TCP_NODELAY, as asyncio sets on every TCP connection): the
    request is written whole, the answer read to the end of its headers and then its
    ``Content-Length`` bytes (the service's JSON answers all carry one). No thread per
    rater, so no 50 threads taking turns on the interpreter lock: the client costs the
    machine the least CPU per request, and a rater waiting for the loop to run it is part
    of the latency it measures.
    """

    def __init__(self, base_url: str, token: str) -> None:
        url = urlsplit(base_url)
        self._host, self._port = url.hostname, url.port
        self._head = (
            f"Host: {url.netloc}\r\nAuthorization: Bearer {token}\r\n"
            "Content-Type: application/json\r\n"
        ).encode()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def open(self) -> None:
        self._reader, self._writer = await asyncio.open_connection(self._host, self._port)

    async def request(self, method: str, path: str, body: bytes = b"") -> _Reply:
        assert self._reader is not None and self._writer is not None
        self._writer.write(
            b"%s %s HTTP/1.1\r\n%sContent-Length: %d\r\n\r\n%s"
            % (method.encode(), path.encode(), self._head, len(body), body)
        )
        head = await self._reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        lower = head.lower()
        at = lower.find(b"\r\ncontent-length:")
        if at < 0:
            raise http.client.HTTPException(f"an answer without Content-Length: {head[:200]!r}")
        length = int(lower[at + 17 : lower.index(b"\r\n", at + 2)])
        return _Reply(status, await self._reader.readexactly(length))

    async def post(self, path: str, json: dict | None = None) -> _Reply:  # noqa: A002
        return await self.request("POST", path, b"" if json is None else _dumps(json))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def async_raters(
    base_urls: list[str],
    raters: list[tuple[int, str]],
    synthetic: list[SyntheticRater],
    start: threading.Barrier,
    t0: list[float],
    stop_at: list[float],
    max_judgements: int,
    stats: list[ClientStats],
) -> None:
    """Every rater as a coroutine on one event loop (uvloop if installed), in this thread:
    connect all (the rater ``i`` to ``base_urls[i % n]``), wait for the start, label."""
    try:
        import uvloop

        loop = uvloop.new_event_loop()
    except ImportError:
        loop = asyncio.new_event_loop()

    async def one(i: int, client: AsyncClient) -> None:
        out = stats[i]
        try:
            labelling = _labelling(synthetic[i], raters[i][0], t0, stop_at, max_judgements, out)
            with contextlib.suppress(StopIteration):
                request = next(labelling)
                while True:
                    request = labelling.send(await client.post(*request))
        except (*CLIENT_ERRORS, asyncio.IncompleteReadError) as exc:
            out.errors[f"{type(exc).__name__}: {exc}"[:200]] += 1

    async def run() -> None:
        clients = [AsyncClient(base_urls[i % len(base_urls)], t) for i, (_, t) in enumerate(raters)]
        try:
            for client in clients:  # open the keep-alive connections first
                await client.open()
                (await client.request("GET", "/api/v1/me")).raise_for_status()
            await loop.run_in_executor(None, start.wait)
            await asyncio.gather(*(one(i, c) for i, c in enumerate(clients)))
        finally:
            for client in clients:
                client.close()

    try:
        loop.run_until_complete(run())
    except (*CLIENT_ERRORS, asyncio.IncompleteReadError, threading.BrokenBarrierError) as exc:
        stats[0].errors[f"{type(exc).__name__}: {exc}"[:200]] += 1
        start.abort()
    finally:
        loop.close()


def _labelling(
    rater: SyntheticRater,
    rater_id: int,
    t0: list[float],
    stop_at: list[float],
    max_judgements: int,
    out: ClientStats,
):
    """The labelling loop, as a generator: it yields each request (path, JSON body) and is
    sent the answer, so that thread and event-loop clients run the same loop. Latencies in
    ms (yield to answer), acknowledgement times in s since ``t0``."""
    clock = time.perf_counter
    while clock() < stop_at[0] and len(out.acks) < max_judgements:
        a = clock()
        r = yield ("/api/v1/pairs/next", None)
        b = clock()
        out.next_ms.append((b - a) * 1e3)
        if r.status_code != 200:
            out.errors[f"next {r.status_code}"] += 1
            continue
        pair = r.json()["pair"]
        if pair is None:
            out.exhausted = True
            return
        label = rater.label(pair["segment_a"]["id"], pair["segment_b"]["id"])
        body = {
            "query_id": pair["query_id"],
            "label": label,
            "display_order": pair["display_order"],
            "time_to_decide_ms": int(rater.rng.integers(500, 8000)),
        }
        a = clock()
        r = yield ("/api/v1/judgements", body)
        b = clock()
        out.submit_ms.append((b - a) * 1e3)
        if r.status_code == 201:
            j = r.json()
            out.acks.append((b - t0[0], j["id"], j["query_id"], rater_id))
        elif r.status_code == 200:
            out.repeats += 1
        else:
            out.errors[f"submit {r.status_code}"] += 1


def percentile(xs: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(xs), q)) if xs else None


def bench_backend(name: str, db_url: str, store: Path, segments, args, work: Path) -> dict:
    from sqlalchemy import create_engine, text
    from sqlalchemy.pool import NullPool

    run_fapl("db", "upgrade", "--db", db_url)
    admin = json.loads(
        run_fapl("raters", "add", "bench-admin", "--role", "admin", "--json", "--db", db_url).stdout
    )["token"]
    if args.servers > 1 and name == "sqlite":
        raise SystemExit("--servers > 1 is for PostgreSQL: a SQLite database has one server")
    fleet = [
        Served(db_url, store, work / f"serve-{name}-{i}.log", args.serve_arg)
        for i in range(args.servers)
    ]
    served = fleet[0]
    log(f"{name}: fapl serve at {', '.join(f.base_url for f in fleet)}")
    try:
        rng = np.random.default_rng(args.seed)
        scores = {s.segment_id: float(rng.normal()) for s in segments}
        ids = list(scores)
        with httpx.Client(base_url=served.base_url, timeout=120.0) as c:

            def call(method: str, path: str, token: str, **kw):
                r = c.request(method, path, headers={"Authorization": f"Bearer {token}"}, **kw)
                if r.status_code not in (200, 201):
                    raise RuntimeError(f"{method} {path}: {r.status_code} {r.text[:500]}")
                return r.json()

            trainer = call(
                "POST", "/api/v1/raters", admin, json={"name": "bench-trainer", "role": "operator"}
            )["token"]
            regs = [
                {
                    "id": s.segment_id,
                    "episode": s.meta.episode,
                    "source": s.meta.source,
                    "start_step": s.meta.start_step,
                    "length": s.meta.length,
                    "store_file": "bench.mcap",
                }
                for s in segments
            ]
            call("POST", "/api/v1/segments", trainer, json={"segments": regs})
            queries = []
            for k in range(args.queries):
                a, b = rng.choice(len(ids), size=2, replace=False)
                q = {
                    "segment_a": ids[a],
                    "segment_b": ids[b],
                    "priority": float(rng.random()),
                    "required_judgements": args.k,
                    "key": f"bench-{k}",
                }
                if k % 10 == 0:  # gold: the answer the ground truth gives without noise
                    d = scores[ids[a]] - scores[ids[b]]
                    q.update(is_gold=True, gold_preference=1.0 if d > 0 else 0.0)
                queries.append(q)
            for i in range(0, len(queries), 5000):
                call("POST", "/api/v1/queries", trainer, json={"queries": queries[i : i + 5000]})
            raters = []
            for i in range(args.raters):
                out = call(
                    "POST",
                    "/api/v1/raters",
                    admin,
                    json={"name": f"rater-{i:03d}", "role": "rater"},
                )
                raters.append((out["rater"]["id"], out["token"]))
        log(
            f"{name}: {len(segments)} segments, {len(queries)} queries (K={args.k}), "
            f"{len(raters)} raters; running {args.duration:g} s"
        )

        stats = [ClientStats() for _ in raters]
        t0, stop_at = [0.0], [math.inf]
        cap = args.max_judgements // len(raters) if args.max_judgements else 1 << 60
        synthetic = [
            SyntheticRater(np.random.default_rng([args.seed, i]), scores)
            for i in range(len(raters))
        ]
        urls = [f.base_url for f in fleet]  # rater i keeps to server i % N
        if args.client == "asyncio":
            barrier = threading.Barrier(2)
            threads = [
                threading.Thread(
                    target=async_raters,
                    args=(urls, raters, synthetic, barrier, t0, stop_at, cap, stats),
                    daemon=True,
                )
            ]
        else:
            barrier = threading.Barrier(len(raters) + 1)
            threads = [
                threading.Thread(
                    target=rater_loop,
                    args=(
                        urls[i % len(urls)],
                        token,
                        rid,
                        synthetic[i],
                        barrier,
                        t0,
                        stop_at,
                        cap,
                        stats[i],
                        args.client,
                    ),
                    daemon=True,
                )
                for i, (rid, token) in enumerate(raters)
            ]
        for t in threads:
            t.start()
        pg_cpu0 = postgres_cpu(db_url) if name == "postgresql" else None
        cpu_server0, cpu_client0 = _fleet_cpu(fleet), time.process_time()
        t0[0] = time.perf_counter()
        stop_at[0] = t0[0] + args.duration
        try:
            barrier.wait(timeout=120)
        except threading.BrokenBarrierError:
            errors = sum((s.errors for s in stats), Counter())
            raise RuntimeError(f"the raters could not start: {dict(errors)}") from None
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - t0[0]
        cpu_server, cpu_client = _fleet_cpu(fleet), time.process_time() - cpu_client0
        cpu_server = None if cpu_server is None or cpu_server0 is None else cpu_server - cpu_server0
        cpu_pg = None
        if pg_cpu0 is not None:
            pg_cpu1 = postgres_cpu(db_url)
            # Backends that started during the run count from zero.
            cpu_pg = sum(t - pg_cpu0.get(pid, 0.0) for pid, t in pg_cpu1.items())
    finally:
        for f in fleet:
            f.stop()

    # -- count check, straight from the database ------------------------------------------
    engine = create_engine(db_url, poolclass=NullPool)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text("SELECT id, query_id, rater_id FROM judgements")).all()
            over_k = conn.execute(
                text(
                    "SELECT count(*) FROM (SELECT q.id FROM queries q JOIN judgements j "
                    "ON j.query_id = q.id GROUP BY q.id, q.required_judgements "
                    "HAVING count(*) > q.required_judgements) t"
                )
            ).scalar_one()
    finally:
        engine.dispose()
    acks = [a for s in stats for a in s.acks]
    stored_ids = Counter(r.id for r in rows)
    per_pair = Counter((r.query_id, r.rater_id) for r in rows)
    acked_ids = Counter(a[1] for a in acks)
    lost = sum(1 for i in acked_ids if i not in stored_ids)
    duplicated = sum(c - 1 for c in per_pair.values() if c > 1)
    duplicated += sum(c - 1 for c in acked_ids.values() if c > 1)
    # An acknowledged id must be the row of that (query, rater), not someone else's.
    by_id = {r.id: (r.query_id, r.rater_id) for r in rows}
    mismatched = sum(1 for _t, i, q, r in acks if i in by_id and by_id[i] != (q, r))

    warm = min(args.warmup, elapsed / 4)
    end = max((a[0] for a in acks), default=elapsed)
    sustained = [a for a in acks if a[0] >= warm]
    next_ms = [x for s in stats for x in s.next_ms]
    submit_ms = [x for s in stats for x in s.submit_ms]
    errors = sum((s.errors for s in stats), Counter())

    def ms(xs, q):
        v = percentile(xs, q)
        return None if v is None else round(v, 2)

    p99_submit = ms(submit_ms, 99)
    rate = round(len(sustained) / max(end - warm, 1e-9), 1)
    correct = lost == 0 and duplicated == 0 and mismatched == 0 and over_k == 0
    return {
        "backend": name,
        **cpu_info(),
        "judgements_per_s": rate,
        "p50_next_ms": ms(next_ms, 50),
        "p99_next_ms": ms(next_ms, 99),
        "p50_submit_ms": ms(submit_ms, 50),
        "p99_submit_ms": p99_submit,
        "max_submit_ms": ms(submit_ms, 100),
        "acknowledged": len(acks),
        "stored": len(rows),
        "lost": lost,
        "duplicated": duplicated,
        "mismatched": mismatched,
        "unacknowledged_stored": sum(1 for i in stored_ids if i not in acked_ids),
        "over_k": int(over_k),
        "repeats": sum(s.repeats for s in stats),
        "errors": dict(errors),
        "raters": len(raters),
        "raters_out_of_pairs": sum(s.exhausted for s in stats),
        "queries": len(queries),
        "k": args.k,
        "duration_s": round(elapsed, 2),
        "warmup_s": round(warm, 2),
        "server_cpu_s": None if cpu_server is None else round(cpu_server, 2),
        "server_cpu_ms_per_judgement": None
        if cpu_server is None or not acks
        else round(1e3 * cpu_server / len(acks), 2),
        "servers": len(fleet),
        # PostgreSQL's own work: the CPU time of its backends serving this database.
        "postgres_cpu_s": None if cpu_pg is None else round(cpu_pg, 2),
        # Server + PostgreSQL + clients, per acknowledged judgement: with this much CPU per
        # judgement, ``cpus`` idle cores could sustain at most cpus / this judgements per ms.
        "total_cpu_ms_per_judgement": None
        if cpu_server is None or not acks
        else round(1e3 * (cpu_server + (cpu_pg or 0.0) + cpu_client) / len(acks), 2),
        "client": args.client,
        "client_cpu_s": round(cpu_client, 2),
        # Other work on the machine slows both sides: the 1-minute load average at the end.
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
        "correct": correct,
        "targets_met": correct
        and p99_submit is not None
        and p99_submit <= TARGET_P99_SUBMIT_MS
        and rate >= TARGET_JUDGEMENTS_PER_S[name],
        "targets": {
            "p99_submit_ms_max": TARGET_P99_SUBMIT_MS,
            "judgements_per_s_min": TARGET_JUDGEMENTS_PER_S[name],
            "lost": 0,
            "duplicated": 0,
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--backends", default="sqlite,postgresql", help="comma-separated")
    p.add_argument("--pg-url", default=os.environ.get("FAPL_BENCH_POSTGRES_URL", DEFAULT_PG),
                   help="PostgreSQL server to create the scratch database on "
                   f"[env FAPL_BENCH_POSTGRES_URL; default {DEFAULT_PG}]")  # fmt: skip
    p.add_argument("--raters", type=int, default=50)
    p.add_argument(
        "--servers",
        type=int,
        default=1,
        help="fapl serve processes on the one database, raters spread over them (PostgreSQL only)",
    )
    p.add_argument("--duration", type=float, default=15.0, help="seconds of labelling")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds excluded from the rate")
    p.add_argument("--max-judgements", type=int, default=0, help="stop after ~N (0: no cap)")
    p.add_argument("--queries", type=int, default=3000)
    p.add_argument("--k", type=int, default=3, help="judgements required per query")
    p.add_argument("--segments", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--serve-arg",
        action="append",
        default=[],
        help="extra argument for fapl serve (repeat), e.g. --serve-arg=--sqlite-synchronous=NORMAL",
    )
    p.add_argument(
        "--client",
        choices=("asyncio", "stdlib", "httpx"),
        default="asyncio",
        help="HTTP client of the synthetic raters: asyncio (default: every rater's keep-alive "
        "connection on one event loop, the least client CPU on the server's cores), the "
        "standard library's http.client or httpx (a thread per rater)",
    )
    p.add_argument("--keep", action="store_true", help="keep the scratch directory")
    args = p.parse_args(argv)

    from server.store import SegmentStore
    from server.store.synthetic import random_segment

    work = Path(tempfile.mkdtemp(prefix="fapl-bench-server-"))
    failed = False
    try:
        rng = np.random.default_rng(args.seed)
        segments = [
            random_segment(rng, length=20, n_humans=5, run="bench", episode=i)
            for i in range(args.segments)
        ]
        store = work / "store"
        SegmentStore(store, create=True).write_segments(segments, name="bench.mcap")
        for name in args.backends.split(","):
            name = name.strip()
            if name == "sqlite":
                result = bench_backend(
                    name, f"sqlite:///{work / 'bench.sqlite3'}", store, segments, args, work
                )
            elif name == "postgresql":
                try:
                    pg = PostgresDatabase(args.pg_url)
                except Exception as exc:  # no server here: say so and go on with the rest
                    reason = f"cannot create a scratch database on {args.pg_url}: {exc}"
                    print(
                        json.dumps({"backend": name, **cpu_info(), "skipped": reason[:500]}),
                        flush=True,
                    )
                    continue
                try:
                    result = bench_backend(name, pg.url, store, segments, args, work)
                finally:
                    pg.drop()
            else:
                raise SystemExit(f"unknown backend {name!r}: expected sqlite or postgresql")
            print(json.dumps(result), flush=True)
            if not result["correct"]:
                failed = True
    finally:
        if args.keep:
            log(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    # Missed speed targets are reported (targets_met), not fatal; a lost, duplicated or
    # misattributed judgement is a correctness failure and fails `make bench`.
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
