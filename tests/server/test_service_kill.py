"""Kill -9 the service while 20 synthetic raters label (issue 11's proof that nothing is
lost): ``fapl rate --synthetic 20`` (separate processes, their own tokens, HTTP only)
labels stored segments through a real ``fapl serve``; once some judgements are in, the
service is killed with SIGKILL and started again on the same port and database. The raters
wait through the outage holding their pair and judgement and go on when it answers again.

Checked on both databases when they are done: every judgement a rater had acknowledged
(its own count, printed when it exits) is stored exactly once, no rater judged a pair twice,
every pair got its K judgements (the raters resumed), no lease is left open, and each
stored preference is the deterministic rater's answer on the segments' rater view."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import pytest
from conftest import REPO, fapl_serve
from sqlalchemy import func, select

from server.client import ApiClient
from server.db import Database
from server.db.models import Assignment, Judgement, Query, Rater
from server.store import SegmentStore
from server.store.synthetic import random_segment
from trainer.preference.score import step_scores

N_RATERS, N_QUERIES, K = 20, 30, 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _judgements(db_url: str) -> int:
    db = Database(db_url)
    try:
        with db.read() as s:
            return s.scalar(select(func.count(Judgement.id)))
    finally:
        db.dispose()


@pytest.mark.long
@pytest.mark.timeout(600)
def test_kill_9_the_service_while_20_synthetic_raters_label(db_url, tmp_path):
    port = _free_port()
    flags = ("--api-port", str(port), "--gold-rate", "0", "--lease-seconds", "30")
    store = tmp_path / "store"
    rng = np.random.default_rng(7)
    segs = [random_segment(rng, length=12, n_humans=3, episode=i) for i in range(2 * N_QUERIES)]
    with fapl_serve(db_url, tmp_path, *flags) as first:
        path = SegmentStore(store).write_segments(segs)
        with ApiClient(first.base_url, first.admin_token) as api:
            api.register_stored(segs, path.name)
            api.register_queries(
                [
                    {
                        "segment_a": segs[2 * i].segment_id,
                        "segment_b": segs[2 * i + 1].segment_id,
                        "required_judgements": K,
                    }
                    for i in range(N_QUERIES)
                ]
            )
        token_file = tmp_path / "admin-token"
        token_file.write_text(first.admin_token)
        rate_log = tmp_path / "rate.log"
        with open(rate_log, "w") as out:
            raters = subprocess.Popen(
                [sys.executable, "-m", "fapl", "rate", "--url", first.base_url,
                 "--token-file", str(token_file), "--synthetic", str(N_RATERS),
                 "--poll", "0.2", "--think-ms", "60", "--idle-exit", "3"],
                stdout=out, stderr=subprocess.STDOUT, cwd=REPO, text=True,
            )  # fmt: skip
        try:
            deadline = time.monotonic() + 180
            while _judgements(db_url) < 25:  # mid-labelling: about a fifth stored
                assert raters.poll() is None, rate_log.read_text()
                assert time.monotonic() < deadline, rate_log.read_text()
                time.sleep(0.1)
            first.process.send_signal(signal.SIGKILL)
            first.process.wait(timeout=10)
            at_kill = _judgements(db_url)
            time.sleep(1.0)  # the raters meet a service that is gone
            with fapl_serve(db_url, tmp_path, *flags, admin_name="root2", log_name="serve2.log"):
                assert raters.wait(timeout=300) == 0, rate_log.read_text()
                log = rate_log.read_text()
                db = Database(db_url)
                try:
                    with db.read() as s:
                        stored = Counter(
                            s.execute(
                                select(Rater.name)
                                .join(Judgement, Judgement.rater_id == Rater.id)
                                .where(Rater.role == "rater")
                            ).scalars()
                        )
                        pairs = s.execute(select(Judgement.query_id, Judgement.rater_id)).all()
                        per_query = Counter(q for q, _ in pairs)
                        open_leases = s.scalar(
                            select(func.count(Assignment.id)).where(Assignment.state == "leased")
                        )
                        rows = s.execute(
                            select(
                                Query.segment_a_id, Query.segment_b_id, Judgement.preference
                            ).join(Query, Query.id == Judgement.query_id)
                        ).all()
                finally:
                    db.dispose()
                with ApiClient(first.base_url, first.admin_token) as api:
                    ret = {
                        seg.segment_id: float(step_scores(api.segment_steps(seg.segment_id)).sum())
                        for seg in segs
                    }
        finally:
            if raters.poll() is None:
                raters.kill()
                raters.wait()

    assert 0 < at_kill < N_QUERIES * K
    assert "the service cannot answer" in log and "the service answers again" in log, log
    assert "HTTP Request" not in log  # what it says is its own lines, not httpx's per request
    # what each rater acknowledged (its count when it exits) is what the database holds
    m = re.search(r"stored (\d+) judgements: (.*)", log)
    assert m, log
    acked = {name: int(n) for name, n in re.findall(r"(synthetic-[\w-]+) (\d+)", m.group(2))}
    assert len(acked) == N_RATERS and sum(acked.values()) == int(m.group(1))
    assert dict(stored) == {k: v for k, v in acked.items() if v}
    assert len(pairs) == len(set(pairs))  # no rater judged a pair twice
    assert per_query == {q: K for q in per_query} and len(per_query) == N_QUERIES
    assert open_leases == 0
    for a, b, preference in rows:  # the deterministic rater's answer, in the DB's order
        assert preference == (1.0 if ret[a] > ret[b] else 0.0 if ret[a] < ret[b] else 0.5)
