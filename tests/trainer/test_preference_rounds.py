"""When a preference round with people in the loop (rater "service") closes: every pair
has its K judgements, or ``round_timeout`` passed with ``round_min_labels`` pairs answered
(the pairs short of K are withdrawn); below that it keeps waiting; the pairs still out when
the run ends are withdrawn; and the policy trains on while a round is out. How a closed
round labels its pairs: the plain mean, or (``rater_weights="gold"``) the mean weighted by
the raters' gold reliability.

No service: :class:`ScriptedSource` implements what the loop uses of
:class:`trainer.preference.service.ServiceSource` (publish, request with priorities, poll,
withdraw, reliability, state) and answers as each test scripts it; the loop's clock is a
fake one that only the test moves."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pytest
import torch
from tiny import tiny_config

import trainer.preference.loop as loop_module
from trainer.buffers import ReplayBuffer
from trainer.obs import ObsSpec
from trainer.preference.loop import PoolSegment, PreferenceReward
from trainer.preference.segments import input_width
from trainer.preference.source import Judgement, Pair

SERVICE = dict(rater="service", service_url="http://fake", service_run=7, service_store="/nowhere")


class ScriptedSource:
    """A judgement source as the loop sees the service's (module docstring): it records
    what the loop asks (``requested``, ``withdrawn``, ``published``) and hands out the
    judgements the test gives with :meth:`judge`, at the next :meth:`poll`, and the raters'
    reliability ``gold`` (rater -> weight) at :meth:`reliability`, or fails while ``down``.
    ``on_poll(source)``: called at every poll before answering (a script)."""

    def __init__(self, on_poll: Callable[[ScriptedSource], None] | None = None) -> None:
        self.requested: list[list[str]] = []
        self.priorities: list[list[float]] = []
        self.withdrawn: list[list[str]] = []
        self.published: list[str] = []
        self.asked_segments: set[str] = set()
        self.polls = 0
        self.on_poll = on_poll
        self.gold: dict[str, float] = {}
        self.down = False
        self.reliability_asked = 0
        self._ready: list[Judgement] = []
        self._next_id = 1

    def publish(self, segments: Sequence[Any]) -> str:
        self.published.extend(s.segment_id for s in segments)
        return "scripted.mcap"

    def request(self, pairs: Sequence[Pair], priorities: Sequence[float] | None = None) -> None:
        self.requested.append([p.key for p in pairs])
        self.asked_segments.update(s for p in pairs for s in (p.segment_a, p.segment_b))
        self.priorities.append(list(priorities or ()))

    def judge(
        self, key: str, times: int = 1, preference: float = 1.0, rater: str | None = None
    ) -> None:
        """``times`` more raters (new ones, or ``rater``) judge pair ``key`` (seen at the
        next poll)."""
        for _ in range(times):
            who = rater or f"r{self._next_id}"
            self._ready.append(Judgement(self._next_id, key, who, preference))
            self._next_id += 1

    def poll(self) -> list[Judgement]:
        self.polls += 1
        if self.on_poll is not None:
            self.on_poll(self)
        out, self._ready = self._ready, []
        return out

    def withdraw(self, keys: Sequence[str]) -> int:
        self.withdrawn.append(list(keys))
        return len(keys)

    def reliability(self) -> dict[str, float]:
        from server.client import ApiUnreachable

        self.reliability_asked += 1
        if self.down:
            raise ApiUnreachable("GET /gold-agreement: connection refused")
        return dict(self.gold)

    def state_dict(self) -> dict[str, Any]:
        return {"next_id": self._next_id}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self._next_id = int(state["next_id"])


class FakeTime:
    """The loop's ``time`` module: wall and monotonic time move only with :meth:`advance`."""

    def __init__(self) -> None:
        self.now = 1_000_000.0
        self.perf_counter = time.perf_counter

    def time(self) -> float:
        return self.now

    def monotonic(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def clock(monkeypatch) -> FakeTime:
    fake = FakeTime()
    monkeypatch.setattr(loop_module, "time", fake)
    return fake


@pytest.fixture
def one_thread():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def round_reward(monkeypatch, tmp_path, source: ScriptedSource, **kw) -> PreferenceReward:
    """An APL reward labelled by ``source`` (K = 2 raters, 4 pairs a round, 60 s time-out
    with 2 pairs answered, by default), with 12 candidate segments in its pool, already in
    the store (nothing to publish)."""
    base = dict(
        algo="apl",
        humans=2,
        labels=20,
        labels_per_round=4,
        segment_length=5,
        reward_hidden=8,
        reward_epochs=2,
        heldout_segments=0,
        raters_per_pair=2,
        round_timeout=60.0,
        round_min_labels=2,
        poll_every=0.0,
        **SERVICE,
    )
    cfg = tiny_config(tmp_path / "run", **{**base, **kw})
    monkeypatch.setattr(loop_module, "_service_source", lambda cfg: source)
    spec = ObsSpec(cfg.humans)
    reward = PreferenceReward(cfg, spec, math.pi / 2)
    rng = np.random.default_rng(0)
    width = input_width(cfg.reward_inputs, spec.dim) + 2  # what the model reads, the action
    for i in range(12):
        features = rng.normal(size=(cfg.segment_length, width)).astype(np.float32)
        reward.recorder.pool.append(
            PoolSegment(f"s{i}", features, rng.normal(size=cfg.segment_length), False)
        )
    reward.published.update(p.segment_id for p in reward.recorder.pool)
    return reward


def buffers(reward: PreferenceReward) -> list[ReplayBuffer]:
    return [ReplayBuffer(64, reward.spec.dim, name=n) for n in ("EB", "B")]


def ask(reward: PreferenceReward, source: ScriptedSource) -> tuple[list[ReplayBuffer], list[str]]:
    """Ask a round (nothing answers yet): the buffers and the round's pair keys."""
    bufs = buffers(reward)
    assert reward.run_round(bufs, 100, 1.0) is None and reward.waiting
    return bufs, source.requested[-1]


def test_a_round_closes_once_every_pair_has_its_k_judgements(monkeypatch, tmp_path, clock):
    source = ScriptedSource()
    reward = round_reward(monkeypatch, tmp_path, source, round_min_labels=1)
    bufs, keys = ask(reward, source)
    assert len(keys) == 4
    for key in keys[:3]:
        source.judge(key, times=2)
    source.judge(keys[3], times=1)  # one pair short of K: the round waits
    assert reward.collect(bufs, 110, 2.0) is None and reward.waiting
    source.judge(keys[3], times=1, preference=0.0)
    metrics = reward.collect(bufs, 120, 3.0)  # no time passed: complete, not timed out
    assert metrics is not None and not reward.waiting
    assert metrics["charts/pref_rounds"] == 1 and metrics["charts/pref_judgements"] == 8
    assert source.withdrawn == []  # nothing short of K
    assert reward.prefs == [1.0, 1.0, 1.0, 0.5] and reward.fitted
    assert sorted(reward.labelled) == sorted(keys)


def test_after_the_timeout_a_round_closes_with_enough_pairs_and_withdraws_the_short_ones(
    monkeypatch, tmp_path, clock
):
    source = ScriptedSource()
    reward = round_reward(monkeypatch, tmp_path, source, round_timeout=60.0, round_min_labels=2)
    bufs, keys = ask(reward, source)
    source.judge(keys[0], times=2)
    source.judge(keys[1], times=1)  # answered, short of K = 2
    clock.advance(59.0)
    assert reward.collect(bufs, 110, 2.0) is None  # 2 pairs answered, but not timed out yet
    assert source.withdrawn == []
    clock.advance(1.0)
    metrics = reward.collect(bufs, 120, 3.0)
    assert metrics is not None and not reward.waiting
    assert metrics["charts/pref_wait_s"] == 60.0
    assert source.withdrawn == [keys[1:]]  # every pair short of K, answered once or never
    assert sorted(reward.labelled) == sorted(keys[:2])  # the answered ones are labels
    assert len(reward.prefs) == 2 and reward.labels_used == 4


def test_below_round_min_labels_a_timed_out_round_keeps_waiting(monkeypatch, tmp_path, clock):
    source = ScriptedSource()
    reward = round_reward(monkeypatch, tmp_path, source, round_timeout=60.0, round_min_labels=3)
    bufs, keys = ask(reward, source)
    source.judge(keys[0], times=2)
    source.judge(keys[1], times=1)
    for _ in range(3):
        clock.advance(600.0)  # long past the time-out, two pairs answered of the three needed
        assert reward.collect(bufs, 110, 2.0) is None and reward.waiting
    assert source.withdrawn == [] and reward.rounds == 0
    source.judge(keys[2], times=1)  # the third: it closes at once
    assert reward.collect(bufs, 120, 3.0) is not None and not reward.waiting
    assert source.withdrawn == [keys[1:]]
    assert sorted(reward.labelled) == sorted(keys[:3])


def test_the_pairs_still_out_when_the_run_ends_are_withdrawn(monkeypatch, tmp_path, clock):
    source = ScriptedSource()
    reward = round_reward(monkeypatch, tmp_path, source)
    bufs, keys = ask(reward, source)
    source.judge(keys[0], times=1)
    assert reward.collect(bufs, 110, 2.0) is None
    reward.finish()
    assert source.withdrawn == [keys] and not reward.waiting


def test_the_policy_trains_on_while_a_round_is_out(monkeypatch, tmp_path, one_thread):
    """A whole (tiny) APL run on the scripted source: the first round is answered at once
    (SAC starts once the reward was fitted), the second only after 40 polls -- one per
    environment step (poll_every 0) -- meanwhile the worlds step and SAC updates; the third
    is never answered and is withdrawn when the episodes are done."""
    from trainer.sac import SAC
    from trainer.train import train

    def script(source: ScriptedSource) -> None:
        rounds = len(source.requested)
        asked_at.setdefault(rounds, source.polls)
        if rounds == 1 or (rounds == 2 and source.polls - asked_at[2] >= 40):
            for key in source.requested[-1]:
                if key not in answered:
                    answered.add(key)
                    source.judge(key, times=2)

    asked_at: dict[int, int] = {}  # round -> the first poll (1, 2, ...) after it was asked
    answered: set[str] = set()
    source = ScriptedSource(on_poll=script)
    monkeypatch.setattr(loop_module, "_service_source", lambda cfg: source)
    updates: list[int] = []
    real_update = SAC.update

    def counted(self, *args, **kw):
        updates.append(1)
        return real_update(self, *args, **kw)

    monkeypatch.setattr(SAC, "update", counted)
    seen: list[tuple[int, int, bool]] = []  # (env step, SAC updates, round closed) per poll
    real_collect = PreferenceReward.collect

    def collect(self, bufs, global_step, wall_seconds):
        metrics = real_collect(self, bufs, global_step, wall_seconds)
        seen.append((global_step, len(updates), metrics is not None))
        if len(seen) > 50 and all(step == global_step for step, _, _ in seen[-50:]):
            raise AssertionError(f"50 polls at step {global_step}: the loop waits for raters")
        return metrics

    monkeypatch.setattr(PreferenceReward, "collect", collect)
    cfg = tiny_config(
        tmp_path / "run",
        algo="apl",
        humans=2,
        num_envs=2,
        episodes=10,
        random_steps=40,
        buffer_capacity=4000,
        eval_every=0,
        checkpoint_minutes=0,
        labels=12,
        labels_per_round=4,
        round_every=60,
        segment_length=8,
        reward_hidden=16,
        reward_epochs=3,
        heldout_segments=0,
        raters_per_pair=2,
        round_timeout=1e6,
        poll_every=0.0,
        end_wait=0.0,
        **SERVICE,
    )
    train(cfg)
    assert len(source.requested) == 3, (source.requested, seen)
    closed = [i for i, (_, _, c) in enumerate(seen) if c]  # seen[i]: poll i + 1
    assert closed == [asked_at[1] - 1, asked_at[2] - 1 + 40], (closed, asked_at)
    step_asked, updates_asked, _ = seen[asked_at[2] - 1]
    step_closed, updates_closed, _ = seen[closed[1]]
    assert step_closed - step_asked >= 40, seen  # the worlds stepped on (one poll a step)
    assert updates_closed - updates_asked >= 10, seen  # and SAC updated meanwhile
    assert source.withdrawn == [source.requested[2]]  # the run's end: the third round's
    assert source.asked_segments <= set(source.published)  # in the store before asked


def _labels(reward: PreferenceReward) -> dict[str, float]:
    return {key: reward.prefs[i] for key, i in reward.labelled.items()}


def test_a_round_labels_each_pair_with_the_plain_mean_by_default(monkeypatch, tmp_path, clock):
    source = ScriptedSource()
    reward = round_reward(monkeypatch, tmp_path, source)
    bufs, keys = ask(reward, source)
    for key in keys:
        source.judge(key, rater="good", preference=1.0)
        source.judge(key, rater="bad", preference=0.0)
    assert reward.collect(bufs, 110, 2.0) is not None
    assert reward.prefs == [0.5] * 4 and reward.weights is None
    assert source.reliability_asked == 0  # the gold agreement is never asked for


def test_gold_weights_make_the_labels_follow_the_reliable_rater(monkeypatch, tmp_path, clock):
    """rater_weights "gold": a closed round labels every pair so far with the mean weighted
    by the reliability the source reports then (a rater it does not know weighs NO_GOLD =
    0.5); a late judgement is weighted alike; the weights are in the checkpointed state."""
    source = ScriptedSource()
    source.gold = {"good": 0.9, "bad": 0.1}
    reward = round_reward(monkeypatch, tmp_path, source, rater_weights="gold")
    bufs, keys = ask(reward, source)
    for key in keys[:3]:
        source.judge(key, rater="good", preference=1.0)
        source.judge(key, rater="bad", preference=0.0)
    source.judge(keys[3], rater="new", preference=0.0)  # answered once, short of K
    clock.advance(60.0)  # timed out with 4 pairs answered: it closes ...
    source.down = True  # ... once the weights can be read: until then it waits
    assert reward.collect(bufs, 110, 2.0) is None and reward.waiting and reward.service_error
    source.down = False
    assert reward.collect(bufs, 120, 3.0) is not None and not reward.waiting
    assert reward.weights == {"good": 0.9, "bad": 0.1} and source.withdrawn == [keys[3:]]
    assert _labels(reward) == pytest.approx({**dict.fromkeys(keys[:3], 0.9), keys[3]: 0.0})
    # a judgement of the withdrawn pair given before the withdrawal arrives late
    source.judge(keys[3], rater="bad", preference=1.0)
    reward.collect(bufs, 130, 4.0)
    assert _labels(reward)[keys[3]] == pytest.approx(0.1 / (0.5 + 0.1))
    # the next round: the reliability learnt meanwhile weights every label anew
    bufs, later = ask(reward, source)
    source.gold = {"good": 0.2, "bad": 0.8}
    for key in later:
        source.judge(key, rater="good", preference=0.0)
        source.judge(key, rater="bad", preference=1.0)
    assert reward.collect(bufs, 140, 5.0) is not None
    assert _labels(reward) == pytest.approx(
        {**dict.fromkeys(keys[:3], 0.2), keys[3]: 0.8 / 1.3, **dict.fromkeys(later, 0.8)}
    )
    # resumed from its state, it weighs a late judgement as the uninterrupted one does
    again = ScriptedSource()
    resumed = round_reward(monkeypatch, tmp_path, again, rater_weights="gold")
    resumed.load_state_dict(reward.state_dict())
    assert resumed.weights == reward.weights and resumed.prefs == reward.prefs
    for src, r in ((source, reward), (again, resumed)):
        src._next_id = 100
        src.judge(keys[3], rater="good", preference=1.0)
        r.collect(bufs, 150, 6.0)
    assert resumed.prefs == reward.prefs
    assert _labels(resumed)[keys[3]] == pytest.approx((0.8 + 0.2) / 1.5)
