"""Job leases through the API, on SQLite and PostgreSQL: heartbeats renew, a dead worker's
job is taken over after its lease runs out (before a queued job starts), the old attempt is
fenced out, cancel reaches the worker at its next heartbeat."""

from __future__ import annotations

from sqlalchemy import select

from server.db.models import AuditLog

V = "/api/v1"


def claim(api, op, worker, **kw):
    r = api.client.post(f"{V}/jobs/claim", json={"worker": worker, **kw}, headers=op)
    assert r.status_code == 200, r.text
    return r.json()["job"]


def beat(api, op, job_id, worker, attempt, **kw):
    body = {"worker": worker, "attempt": attempt, **kw}
    return api.client.post(f"{V}/jobs/{job_id}/heartbeat", json=body, headers=op)


def test_a_dead_workers_job_is_taken_over_and_the_old_attempt_fenced_out(api):
    op = api.add_rater("op", "operator")
    job = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    assert job["attempt"] == 0 and job["lease_expires_at"] is None

    first = claim(api, op, "w1", lease_s=30)
    assert first["id"] == job["id"] and first["attempt"] == 1
    assert claim(api, op, "w2") is None  # leased

    api.clock.advance(20)
    r = beat(api, op, job["id"], "w1", 1, progress=0.25, message="episode 50", lease_s=30)
    assert r.status_code == 200, r.text
    assert r.json()["stop"] is False and r.json()["job"]["progress"] == 0.25
    api.clock.advance(20)  # 40 s after the claim, but 20 s after the heartbeat: still leased
    assert claim(api, op, "w2") is None

    api.clock.advance(11)  # w1 sent nothing for 31 s: its lease ran out
    second = claim(api, op, "w2", lease_s=30)
    assert second["id"] == job["id"] and second["attempt"] == 2 and second["worker"] == "w2"
    assert second["started_at"] == first["started_at"] and second["progress"] == 0.25

    # w1 was only slow: everything it sends now is refused, naming who holds the job
    late = beat(api, op, job["id"], "w1", 1)
    assert late.status_code == 409 and "attempt 2" in late.json()["detail"]
    report = {"status": "done", "worker": "w1", "attempt": 1}
    r = api.client.post(f"{V}/runs/{job['id']}/status", json=report, headers=op)
    assert r.status_code == 409
    assert beat(api, op, job["id"], "w2", 1).status_code == 409  # right worker, stale attempt

    report = {"status": "done", "worker": "w2", "attempt": 2, "message": "ok"}
    done = api.client.post(f"{V}/runs/{job['id']}/status", json=report, headers=op)
    assert done.status_code == 200 and done.json()["status"] == "done"
    final = api.client.get(f"{V}/jobs/{job['id']}", headers=op).json()
    assert final["lease_expires_at"] is None and final["progress"] == 1.0
    api.clock.advance(3600)
    assert claim(api, op, "w3") is None  # finished jobs are never claimed again
    assert beat(api, op, job["id"], "w2", 2).status_code == 409

    with api.database.read() as session:
        actions = [
            (a.action, a.details)
            for a in session.scalars(select(AuditLog).order_by(AuditLog.id))
            if a.action.startswith("job.")
        ]
    assert ("job.claim", {"worker": "w1", "attempt": 1}) in actions
    assert ("job.takeover", {"worker": "w2", "attempt": 2, "took_over_from": "w1"}) in actions


def test_cancel_reaches_the_worker_at_its_next_heartbeat(api):
    op = api.add_rater("op", "operator")
    job = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    claim(api, op, "w1")
    cancelled = api.client.post(f"{V}/jobs/{job['id']}/cancel", headers=op).json()
    assert cancelled["status"] == "cancelled" and cancelled["lease_expires_at"] is None
    r = beat(api, op, job["id"], "w1", 1, progress=0.5)
    assert r.status_code == 200 and r.json()["stop"] is True
    assert r.json()["job"]["status"] == "cancelled"
    api.clock.advance(3600)
    assert claim(api, op, "w2") is None  # a cancelled job is not taken over


def test_lease_and_progress_bounds_are_checked(api):
    op = api.add_rater("op", "operator")
    job = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    for bad in ({"lease_s": 1}, {"lease_s": 10_000}, {"lease_s": True}):
        r = api.client.post(f"{V}/jobs/claim", json={"worker": "w", **bad}, headers=op)
        assert r.status_code == 422, (bad, r.text)
    claim(api, op, "w1")
    for bad in ({"progress": 1.5}, {"progress": -0.1}, {"attempt": 0}, {"lease_s": 4}):
        body = {"worker": "w1", "attempt": 1, **bad}
        r = api.client.post(f"{V}/jobs/{job['id']}/heartbeat", json=body, headers=op)
        assert r.status_code == 422, (bad, r.text)
    assert beat(api, op, 999, "w1", 1).status_code == 404
    rater = api.add_rater("r")
    assert beat(api, rater, job["id"], "w1", 1).status_code == 403


def test_a_takeover_comes_before_a_queued_job(api):
    """A dead worker's job resumes before a newer one starts (on both backends alike)."""
    op = api.add_rater("op", "operator")
    old = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    claim(api, op, "w1", lease_s=30)
    newer = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    api.clock.advance(31)
    taken = claim(api, op, "w2")
    assert taken["id"] == old["id"] and taken["attempt"] == 2
    assert claim(api, op, "w3")["id"] == newer["id"]
    assert claim(api, op, "w4") is None
