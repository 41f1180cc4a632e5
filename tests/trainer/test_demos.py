"""Demonstrations: the recorded-state observation equals the env's, JSONL and store loading,
and the (s, a, s') rows the buffers get."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from envsim.env import observation
from envsim.record import StepEvents
from envsim.vector import CrowdVectorEnv
from trainer.demos import (
    Demonstration,
    FinalState,
    final_state_of,
    load_demonstrations,
    read_jsonl,
    records_of_step,
    to_transitions,
    write_jsonl,
)
from trainer.expert import generate_demonstrations
from trainer.obs import ObsSpec


def _same_obs(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_final_state_and_vector_records_give_the_vector_envs_observations():
    venv = CrowdVectorEnv(4, "fapl", 5, seed=5)
    obs, _ = venv.reset()
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(400):
        state = venv.full_state()
        pending = venv.autoreset_pending
        actions = rng.uniform(-1, 1, (4, 2))
        nxt, rew, term, trunc, info = venv.step(actions)
        after = venv.full_state()
        for i in np.flatnonzero(~pending):
            rec = records_of_step(state, i, actions[i], rew[i], info)
            _same_obs(observation(rec.robot, rec.humans), {k: v[i] for k, v in obs.items()})
            assert rec.events.collision == info["collision"][i]
            if term[i] or trunc[i]:
                fin = final_state_of(after, i)
                _same_obs(observation(fin.robot, fin.humans), {k: v[i] for k, v in nxt.items()})
                ended += 1
        obs = nxt
    assert ended >= 4


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations(5, humans=5, seed=21, num_envs=5)


def test_transitions_chain_states_and_flag_the_end(demos):
    spec = ObsSpec(5)
    tr = to_transitions(demos, spec)
    assert len(tr) == sum(len(d) for d in demos)
    start = 0
    for k, d in enumerate(demos):
        n = len(d)
        rows = slice(start, start + n)
        np.testing.assert_array_equal(tr.episode[rows], k)
        np.testing.assert_array_equal(tr.step[rows], np.arange(n))
        # s'_t = s_{t+1} inside an episode, and s'_T is the final state's observation
        np.testing.assert_array_equal(
            tr.next_obs[start : start + n - 1], tr.obs[start + 1 : start + n]
        )
        fin = spec.flatten(observation(d.final.robot, d.final.humans))
        np.testing.assert_array_equal(tr.next_obs[start + n - 1], fin)
        last = d.steps[-1].events
        assert tr.terminated[start + n - 1] == (last.goal or last.collision)
        assert tr.truncated[start + n - 1] == (last.timeout and not (last.goal or last.collision))
        assert not tr.terminated[start : start + n - 1].any()
        np.testing.assert_array_equal(
            tr.actions[rows], np.array([r.action for r in d.steps], np.float32)
        )
        start += n


def test_transitions_without_final_state(demos):
    spec = ObsSpec(5)
    d = demos[0]
    assert d.outcome == "success"
    cut = Demonstration(steps=d.steps, final=None)
    tr = to_transitions([cut], spec)
    assert len(tr) == len(d)  # terminal: kept, s' = s (never bootstrapped)
    np.testing.assert_array_equal(tr.next_obs[-1], tr.obs[-1])
    # a recording cut before the end loses its last step (no s')
    partial = Demonstration(steps=d.steps[:10], final=None)
    assert len(to_transitions([partial], spec)) == 9
    with pytest.raises(ValueError, match="has 5 humans; the env being trained has 10"):
        to_transitions([d], ObsSpec(10))


def test_jsonl_round_trip_with_headers(demos, tmp_path):
    path = tmp_path / "demos.jsonl"
    assert write_jsonl(path, demos) == len(demos)
    back = read_jsonl(path)
    assert back == demos
    assert load_demonstrations(tmp_path, limit=2) == demos[:2]


def test_headerless_jsonl_splits_at_step_zero(demos, tmp_path):
    path = tmp_path / "bare.jsonl"
    with open(path, "w") as f:
        for d in demos[:3]:
            for r in d.steps:
                f.write(json.dumps(r.to_json()) + "\n")
    back = read_jsonl(path)
    assert [b.steps for b in back] == [d.steps for d in demos[:3]]
    assert [(b.run, b.episode, b.final) for b in back] == [("bare", i, None) for i in range(3)]


def test_jsonl_errors_name_file_and_line(demos, tmp_path):
    path = tmp_path / "bad.jsonl"
    lines = list(demos[0].to_jsonl_lines())
    lines[3] = "{not json"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"bad.jsonl:4: not JSON"):
        read_jsonl(path)
    rec = json.loads(lines[2])
    rec["step"] = 7
    lines[3] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="consecutive"):
        read_jsonl(path)
    with pytest.raises(ValueError, match="does not exist"):
        load_demonstrations(tmp_path / "missing")


def test_demonstration_validation(demos):
    d = demos[0]
    with pytest.raises(ValueError, match="at least one step"):
        Demonstration(steps=())
    with pytest.raises(ValueError, match="humans is 4"):
        Demonstration(steps=d.steps, humans=4)
    with pytest.raises(ValueError, match="episode"):
        Demonstration(steps=d.steps, episode=-1)
    fin = FinalState.from_json(d.final.to_json())
    assert fin == d.final
    assert math.isfinite(d.steps[0].events.min_distance)
    assert isinstance(d.steps[0].events, StepEvents)


def test_segment_store_demonstrations_are_loaded(demos, tmp_path):
    from server.store import Segment, SegmentStore

    store = SegmentStore(tmp_path / "store", create=True)
    segs = []
    for d in demos[:3]:
        half = len(d) // 2  # a long tele-op episode may be split into consecutive segments
        extra = {"who": "alice", "final_state": json.dumps(d.final.to_json())}
        segs.append(Segment.build(d.steps[:half], run="teleop", episode=d.episode, source="expert"))
        segs.append(
            Segment.build(
                d.steps[half:], run="teleop", episode=d.episode, source="expert", extra=extra
            )
        )
    other = demos[3]
    segs.append(Segment.build(other.steps, run="teleop", episode=9, source="exploration"))
    store.write_segments(segs)
    back = load_demonstrations(tmp_path / "store")
    assert [b.steps for b in back] == [d.steps for d in demos[:3]]
    assert [b.final for b in back] == [d.final for d in demos[:3]]
    assert {b.who for b in back} == {"alice"} and {b.run for b in back} == {"teleop"}


def test_the_format_lives_in_envsim_and_trainer_demos_re_exports_it():
    import envsim.demonstration as fmt
    import server.store.demos as stored
    import trainer.demos as td

    for name in ("Demonstration", "FinalState", "records_of_step", "final_state_of"):
        assert getattr(td, name) is getattr(fmt, name)
    assert td.read_jsonl is fmt.read_jsonl and td.write_jsonl is fmt.write_jsonl
    assert td.read_store is stored.read_store


def test_a_demonstration_round_trips_through_json_and_the_store(tmp_path):
    from envsim.demonstration import Demonstration
    from server.store import SegmentStore
    from server.store.demos import demonstration_segments
    from trainer.expert import generate_demonstrations

    demo = generate_demonstrations(1, humans=3, seed=4)[0]
    back = Demonstration.from_json(json.loads(json.dumps(demo.to_json())))
    assert back == demo
    with pytest.raises(ValueError, match="unknown demonstration field"):
        Demonstration.from_json({**demo.to_json(), "reward_total": 1.0})
    store = SegmentStore(tmp_path / "store", create=True)
    store.write_segments(demonstration_segments(demo))
    (loaded,) = load_demonstrations(tmp_path / "store")
    assert loaded.steps == demo.steps and loaded.final == demo.final
    assert (loaded.run, loaded.episode, loaded.who) == (demo.run, demo.episode, demo.who)
