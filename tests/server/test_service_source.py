"""The service as a judgement source (trainer.preference.service.ServiceSource), on a real
service and both databases: segments published to the store and registered, pairs
requested with priorities, judged by synthetic raters through the API, polled back by pair
key in id order, resumed from state_dict without a miss or a repeat, withdrawn; the raters'
gold reliability read as of the cursor."""

from __future__ import annotations

import numpy as np
import pytest

from server.client import ApiClient
from server.store import SegmentStore
from server.store.synthetic import random_segment
from trainer.preference.rate import RaterProcessConfig, rate_loop
from trainer.preference.score import step_scores
from trainer.preference.service import ServiceSource
from trainer.preference.source import JudgementSource, Pair


def raters(s, api, n, prefix):
    tokens = [api.create_rater(f"{prefix}{i}", "rater").token for i in range(n)]
    return [
        RaterProcessConfig(
            index=i, name=f"{prefix}{i}", token=t, url=s.base_url, seed=0,
            knobs={}, labels=None, idle_exit=0.5, poll=0.1, think_ms=0,
        )
        for i, t in enumerate(tokens)
    ]  # fmt: skip


@pytest.fixture
def service(db_url, tmp_path, served):
    with served(db_url, tmp_path) as s, ApiClient(s.base_url, s.admin_token) as api:
        yield s, api, SegmentStore(tmp_path / "store")


def test_publish_request_poll_resume_withdraw(service):
    s, api, store = service
    run = api.create_job("sac", {}).id
    source = ServiceSource(api, run, store=store, raters_per_pair=2)
    assert isinstance(source, JudgementSource)
    rng = np.random.default_rng(0)
    segs = [random_segment(rng, length=10, n_humans=2, episode=i) for i in range(8)]
    first_file = source.publish(segs)
    ids = [x.segment_id for x in segs]
    # an attempt killed after publishing, before its checkpoint said so, publishes the same
    # segments again when it comes to that round: they stay where they are
    again = ServiceSource(api, run, store=SegmentStore(store.root))
    more_seg = random_segment(rng, length=10, n_humans=2, episode=8)
    assert again.publish(segs[:2]) is None
    other = again.publish([segs[2], more_seg])
    assert other not in (None, first_file) and len(SegmentStore(store.root)) == 9
    assert store.locate(ids[2]).path.name == first_file
    assert store.locate(more_seg.segment_id).path.name == other
    clash = random_segment(rng, length=10, n_humans=2, episode=0, segment_id=ids[0])
    with pytest.raises(ValueError, match="other metadata"):
        again.publish([clash])
    pairs = [Pair(f"p{i}", ids[2 * i], ids[2 * i + 1]) for i in range(3)]
    source.request(pairs, priorities=[0.1, 5.0, 1.0])
    source.request(pairs[:1])  # registering a pair again is a no-op

    first = raters(s, api, 1, "peek")[0]
    with ApiClient(s.base_url, first.token) as peek:
        offered = peek.next_pair()
        assert (offered.segment_a.id, offered.segment_b.id) == (ids[2], ids[3])  # priority 5
        peek.release(offered.query_id)

    for cfg in raters(s, api, 2, "r"):
        assert rate_loop(cfg) == 3
    got = source.poll()
    assert len(got) == 6 and [j.id for j in got] == sorted(j.id for j in got)
    assert {j.pair for j in got} == {"p0", "p1", "p2"}
    by_key = {p.key: p for p in pairs}
    records = {x.segment_id: x.records for x in segs}
    for j in got:
        a, b = (records[x] for x in (by_key[j.pair].segment_a, by_key[j.pair].segment_b))
        ra, rb = (step_scores([r.rater_view() for r in rec]).sum() for rec in (a, b))
        assert j.preference == (1.0 if ra > rb else 0.0 if ra < rb else 0.5)
    assert source.poll() == []

    # a run resuming from its checkpoint continues exactly at the cursor
    more = [Pair("p3", ids[6], ids[7])]
    source.request(more)
    state = source.state_dict()  # a checkpoint after the request
    for cfg in raters(s, api, 1, "late"):
        assert rate_loop(cfg) == 1
    resumed = ServiceSource(api, run, store=store)
    resumed.load_state_dict(state)
    resumed.request(more)  # a resumed loop asking again for what it asked before: a no-op
    assert resumed.state_dict() == state
    again = resumed.poll()
    assert [j.pair for j in again] == ["p3"] and again[0].id > max(j.id for j in got)
    with pytest.raises(ValueError, match="run"):
        ServiceSource(api, run + 1).load_state_dict(state)

    # withdrawn pairs are offered to nobody
    source.request([Pair("p4", ids[0], ids[7])])
    assert source.withdraw(["p4"]) == 1
    assert source.withdraw(["p0"]) == 0  # fully judged meanwhile: left as it is
    for cfg in raters(s, api, 1, "after"):
        assert rate_loop(cfg) == 1  # p3's second judgement (K = 2); p4 is never offered
    assert [j.pair for j in source.poll()] == ["p3", "p3"]
    st = api.run_status(run)
    assert st.queries["cancelled"] == 1


def test_bad_uses_are_refused(service):
    _, api, _ = service
    with pytest.raises(ValueError, match="raters_per_pair"):
        ServiceSource(api, 1, raters_per_pair=0)
    with pytest.raises(ValueError, match="store"):
        ServiceSource(api, 1).publish([object()])
    with pytest.raises(ValueError, match="priorities"):
        ServiceSource(api, 1).request([Pair("x", "a", "b")], priorities=[1.0, 2.0])


def test_reliability_is_the_gold_agreement_as_of_the_cursor(service):
    """The raters' weights come from the service's gold pairs (of any run), counted up to
    the source's cursor only: a gold judgement after it waits until the cursor passes it,
    so a source resumed at a cursor reads the weights the uninterrupted one read there."""
    from trainer.preference.aggregate import reliability

    s, api, store = service
    run = api.create_job("sac", {}).id
    source = ServiceSource(api, run, store=store, raters_per_pair=1)
    rng = np.random.default_rng(1)
    segs = [random_segment(rng, length=10, n_humans=2, episode=i) for i in range(4)]
    source.publish(segs)
    ids = [x.segment_id for x in segs]
    (rater,) = raters(s, api, 1, "g")
    source.request([Pair("p0", ids[0], ids[1])])
    assert rate_loop(rater) == 1 and [j.pair for j in source.poll()] == ["p0"]
    assert source.reliability() == {}  # no gold judgement yet

    # an operator's gold pair whose answer the rater gets wrong (or ties)
    ra, rb = (step_scores([r.rater_view() for r in x.records]).sum() for x in segs[2:])
    truth = 1.0 if ra > rb else 0.0 if ra < rb else 0.5
    gold = 0.0 if truth > 0.5 else 1.0
    api.register_queries(
        [{"segment_a": ids[2], "segment_b": ids[3], "is_gold": True, "gold_preference": gold}]
    )
    assert rate_loop(rater) == 1  # the gold pair, after the cursor: not counted yet
    assert source.reliability() == {}
    source.request([Pair("p1", ids[0], ids[2])])
    assert rate_loop(rater) == 1 and [j.pair for j in source.poll()] == ["p1"]
    (me,) = [r.id for r in api.list_raters() if r.name == "g0"]
    assert source.reliability() == {str(me): reliability(1, abs(truth - gold))}
    assert source.reliability()[str(me)] < 0.5
