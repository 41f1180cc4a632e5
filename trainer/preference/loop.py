"""The FAPL and APL loops' preference part (paper Algorithms 2-3) inside ``trainer.train``.

:class:`PreferenceReward` is the reward object of a run with ``algo="fapl"`` or ``"apl"``
(:func:`trainer.train.train` drives it exactly like the handcrafted and the entropy reward:
``label``, ``sample``, ``state_dict``), plus the preference rounds:

- **phases** (FAPL): ``"explore"`` -- Algorithm 1's curious exploration, the entropy reward
  of :class:`trainer.hybrid.EntropyReward`, the first ``temporary_episodes`` online episodes
  into B and the rest into EB -- until ``exploration_episodes`` episodes have finished; then
  ``"learn"``: the first preference round runs at once (it moves B into EB, Algorithm 2's
  "EB <- EB U B"), every later online episode goes to EB (source ``policy``) and SAC trains on
  the learnt reward. APL is ``"learn"`` from the start, from a random policy (no
  demonstrations, no exploration): its first round comes once ``learning_starts``
  transitions were collected, and SAC does not update before the reward model was fitted
  once (:attr:`PreferenceReward.ready`).
- **a round** (:meth:`PreferenceReward.run_round`), every ``round_every`` transitions until
  ``labels`` queries were asked: ``labels_per_round`` pairs of segments are chosen from the
  pool of recent segments (``selection``; the first round uniform), judged by the
  judgement source (the in-process :class:`~trainer.preference.synthetic.SyntheticSource`,
  or the service's raters), a pair's label is the mean of its judgements (with
  ``rater_weights="gold"`` weighted by each rater's reliability on the service's gold pairs,
  read as of the source's cursor when the round closes; every label so far is then weighted
  anew, and the weights are checkpointed), the ensemble is refitted (warm start, :class:`~trainer.preference.learn.RewardLearner`) on
  every label so far, and every row of EB and B is relabelled with the new reward
  (``ReplayBuffer.relabel``). New rows are labelled by the current model when stored.
- **what the rater sees** (:class:`SegmentRecorder`): the buffers keep the masked
  observation only (humans outside the field of view are zeros), so they cannot be
  replayed. The recorder keeps, beside them, each live world's per-step batched
  :class:`envsim.state.FullState` (taken before the step), action, reward, info, flat
  observation and action for the episode being collected; when an episode ends it is cut
  into end-aligned, non-overlapping ``segment_length``-step segments
  (:func:`~trainer.preference.segments.cut_windows`), each segment's step records
  (:func:`envsim.demonstration.records_of_step`) are seen through their rater view (every
  human, in the field of view or not) and scored
  (:func:`~trainer.preference.score.step_scores`); the pool keeps the ``segment_pool`` most
  recent segments as (id, model inputs, per-step scores, collided); the demonstrations'
  segments (their records are the demonstrations themselves) are candidates throughout,
  as the paper has raters judge demonstrations too. Its limit: the other candidates come
  only from episodes that finished in the last ``segment_pool`` segments (not from all of
  EB), and episodes shorter than a segment give none.
  The model inputs of a segment are exactly the rows its transitions have in the buffers,
  so the relabelled reward is the one the fit saw.

Diagnostics of every round (metrics.csv / TensorBoard, and one progress line):
``charts/pref_labels`` (queries asked so far), ``charts/pref_rounds``,
``charts/pref_judgements`` (judgements received so far), ``charts/pref_wait_s`` (rater
"service": seconds from asking the round to closing it),
``charts/pref_val_accuracy`` (the fit's held-out judgements),
``charts/pref_spearman``, ``charts/pref_collision_auc`` and ``charts/pref_accuracy`` (the
learnt return against the ground-truth score on a fixed set of held-out segments: 8
scripted behaviours x ``heldout_segments``, :func:`~trainer.preference.segments.rollout_segments`,
drawn from the run's seed, never labelled), ``charts/pref_fit_epochs``, and the wall-clock
ones ``charts/pref_fit_s``, ``charts/pref_relabel_s``, ``charts/pref_relabel_share`` (all
relabelling so far over the run's wall time so far, a resumed run's earlier processes
included).

Everything random comes from generators derived from the run's seed and is checkpointed
(selection / fitting generator, the source's state, the entropy statistics, the learner's
weights, Adam state and validation split, the judgements, the labelled segments' inputs,
the pool and the in-progress episodes), so a resumed run is the uninterrupted one bit for
bit.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from envsim.demonstration import records_of_step
from trainer.buffers import ReplayBatch, ReplayBuffer, Source, sample_union
from trainer.hybrid import Destination, EntropyReward, destination
from trainer.obs import ObsSpec
from trainer.preference.aggregate import NO_GOLD, aggregate
from trainer.preference.learn import FitConfig, RewardLearner, inputs_reward_fn, segment_returns
from trainer.preference.metrics import collision_auc, label_accuracy, spearman
from trainer.preference.raters import RaterKnobs, SyntheticRater
from trainer.preference.score import step_scores
from trainer.preference.segments import cut_windows, input_rows, input_width
from trainer.preference.selection import pair_probabilities, select_pairs
from trainer.preference.source import Judgement, Pair
from trainer.preference.synthetic import SyntheticSource
from trainer.reward_model import RewardEnsemble

if TYPE_CHECKING:
    from trainer.config import TrainConfig
    from trainer.preference.service import ServiceSource

__all__ = ["PREFERENCE_ALGOS", "PoolSegment", "SegmentRecorder", "PreferenceReward"]

#: ``TrainConfig.algo`` values that learn the reward from preferences.
PREFERENCE_ALGOS = ("fapl", "apl")


@dataclass(frozen=True)
class PoolSegment:
    """A candidate segment: ``features`` (L, D + 2) float32 model inputs (the buffer rows'
    observation and action), ``scores`` (L,) the ground-truth score per step from the rater
    view, ``collided`` whether a step is a collision."""

    segment_id: str
    features: np.ndarray
    scores: np.ndarray
    collided: bool
    records: tuple[Any, ...] | None = None  # kept for the service (it replays them)
    episode: int = 0
    source: str = "policy"


class SegmentRecorder:
    """Per-world step records of the episodes being collected, cut into a bounded pool of
    recent segments when they end (module docstring). ``keep_records``: each segment keeps
    its step records (to be published for people to replay); ``prefix`` starts every
    segment id (the service's ids are unique across runs)."""

    def __init__(
        self,
        num_envs: int,
        length: int,
        capacity: int,
        fov: float,
        *,
        keep_records: bool = False,
        prefix: str = "",
        inputs: str = "observation",
    ) -> None:
        self.length = length
        self.inputs = inputs  # what the model reads of a step (TrainConfig.reward_inputs)
        self.fov = fov
        self.keep_records = keep_records
        self.prefix = prefix
        self.phase = "policy"  # the pool segments' source: "exploration" while exploring
        self.steps: list[list[tuple[Any, ...]]] = [[] for _ in range(num_envs)]
        self.pool: deque[PoolSegment] = deque(maxlen=capacity)
        self.fixed: list[PoolSegment] = []  # demonstrations' segments: always candidates
        self.cut = 0  # segments cut so far

    def observe(
        self,
        state: Any,
        actions: np.ndarray,
        rewards: np.ndarray,
        info: dict[str, np.ndarray],
        flat: np.ndarray,
        live: np.ndarray,
        done: np.ndarray,
        episodes: np.ndarray,
    ) -> None:
        """One vector step: ``state`` the batched FullState before it, ``flat`` the flat
        observations stored as the rows' obs; ``live`` worlds stored a transition, ``done``
        ones ended their episode ``episodes[i]`` with it."""
        for i in np.flatnonzero(live):
            self.steps[i].append((state, actions, rewards, info, flat[i], actions[i]))
            if done[i]:
                self._finish(int(i), int(episodes[i]))
                self.steps[i] = []

    def candidates(self) -> list[PoolSegment]:
        """The segments queries are chosen from: the demonstrations', then the recent ones."""
        return [*self.fixed, *self.pool]

    def _segment(
        self, episode: int, start: int, records: Sequence[Any], features, source: str
    ) -> PoolSegment:
        scores = step_scores([rec.rater_view(self.fov) for rec in records])
        collided = any(rec.events.collision for rec in records)
        return PoolSegment(
            f"{self.prefix}ep{episode}.{start}",
            features.astype(np.float32),
            scores,
            collided,
            tuple(records) if self.keep_records else None,
            episode,
            source,
        )

    def _finish(self, i: int, episode: int) -> None:
        steps = self.steps[i]
        for start in cut_windows(len(steps), self.length):
            window = steps[start : start + self.length]
            records = [records_of_step(st, i, a[i], r[i], inf) for st, a, r, inf, _, _ in window]
            obs = np.stack([w[4] for w in window])
            actions = np.stack([w[5] for w in window])
            info = [w[3] for w in window]
            rows = input_rows(
                self.inputs,
                obs,
                actions,
                np.array([inf["collision"][i] for inf in info]),
                np.array([inf["goal"][i] for inf in info]),
                np.array([inf["min_distance"][i] for inf in info]),
            )
            features = np.concatenate([rows, actions], axis=1)
            self.pool.append(self._segment(episode, start, records, features, self.phase))
            self.cut += 1

    def add_episode(self, episode: int, records: Sequence[Any], features: np.ndarray) -> None:
        """A stored episode (a demonstration) whose segments stay candidates: ``records``
        its step records, ``features`` (T, D + 2) its buffer rows' inputs (T <= len(records))."""
        n = len(features)
        for start in cut_windows(n, self.length):
            stop = start + self.length
            self.fixed.append(
                self._segment(episode, start, records[start:stop], features[start:stop], "expert")
            )
            self.cut += 1

    def state_dict(self) -> dict[str, Any]:
        return {
            "steps": [list(s) for s in self.steps],
            "pool": list(self.pool),
            "fixed": list(self.fixed),
            "cut": self.cut,
            "phase": self.phase,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.steps = [list(s) for s in state["steps"]]
        self.pool = deque(state["pool"], maxlen=self.pool.maxlen)
        self.fixed = list(state["fixed"])
        self.cut = int(state["cut"])
        self.phase = state.get("phase", "policy")


def _service_source(cfg: TrainConfig) -> ServiceSource:
    """The labelling service as the judgement source of ``cfg`` (rater "service"), with
    the operator token of the environment variable FAPL_TOKEN."""
    import os

    from server.client import ApiClient
    from server.store import SegmentStore
    from trainer.preference.service import ServiceSource

    token = os.environ.get("FAPL_TOKEN")
    if not token:
        raise ValueError(
            "TrainConfig.rater 'service' needs an operator token in the environment variable "
            "FAPL_TOKEN (a fapl worker passes its own)"
        )
    return ServiceSource(
        ApiClient(cfg.service_url, token),
        cfg.service_run,
        store=SegmentStore(cfg.service_store),
        raters_per_pair=cfg.raters_per_pair,
    )


def _service_down(exc: BaseException) -> bool:
    """Whether ``exc`` means the service cannot answer now (unreachable, or a 5xx such as
    its database being down): the loop trains on and asks again later."""
    from server.client import ApiError, ApiUnreachable

    return isinstance(exc, ApiUnreachable) or (isinstance(exc, ApiError) and exc.status >= 500)


def _seeds(seed: int) -> dict[str, int]:
    model, rng, rater, heldout = np.random.SeedSequence([seed, 10]).generate_state(4)
    return {
        "model": int(model) >> 1,
        "rng": int(rng),
        "rater": int(rater),
        "heldout": int(heldout),
    }


class PreferenceReward:
    """The learnt reward of FAPL / APL as a training reward (:class:`trainer.reward.Reward`),
    with its preference rounds (module docstring).

    ``cfg``: the run's :class:`trainer.config.TrainConfig`; ``fov`` the robot's field of
    view (the rater view's wedge)."""

    name = "learnt"

    def __init__(self, cfg: TrainConfig, spec: ObsSpec, fov: float) -> None:
        self.cfg = cfg
        self.spec = spec
        self.fov = fov
        seeds = _seeds(cfg.seed)
        self.phase = "explore" if cfg.algo == "fapl" else "learn"
        self.entropy = (
            EntropyReward(spec, cfg.entropy_k, cfg.entropy_reference, cfg.entropy_ends)
            if cfg.algo == "fapl"
            else None
        )
        self.inputs = cfg.reward_inputs
        self.model = RewardEnsemble(
            input_width(self.inputs, spec.dim),
            2,
            members=cfg.reward_members,
            hidden=cfg.reward_hidden,
            output=cfg.reward_output,
            seed=seeds["model"],
        )
        epochs = cfg.reward_epochs
        self.learner = RewardLearner(
            self.model,
            FitConfig(max_epochs=epochs, min_epochs=min(5, epochs), patience=10),
        )
        self.rng = np.random.default_rng(seeds["rng"])
        self._scores: dict[str, np.ndarray] = {}
        knobs = RaterKnobs(
            beta=cfg.rater_beta,
            gamma=cfg.rater_gamma,
            mistake=cfg.rater_mistake,
            tie_threshold=cfg.rater_tie,
        )
        service = cfg.rater == "service"
        # the in-process raters, or the service (which also publishes and withdraws)
        self.source: SyntheticSource | ServiceSource = (
            _service_source(cfg)
            if service
            else SyntheticSource(
                self._scores,
                [SyntheticRater("synthetic", knobs)],
                np.random.default_rng(seeds["rater"]),
            )
        )
        self.recorder = SegmentRecorder(
            cfg.num_envs,
            cfg.segment_length,
            cfg.segment_pool,
            fov,
            keep_records=service,
            prefix=f"run{cfg.service_run}." if service else "",
            inputs=self.inputs,
        )
        if self.phase == "explore":
            self.recorder.phase = "exploration"
        self.fitted = False
        self.labels_used = 0  # queries asked (the budget ``labels`` counts these)
        self.rounds = 0
        self.next_round = cfg.learning_starts if cfg.algo == "apl" else None
        self.asked: set[tuple[str, str]] = set()
        self.judgements: list[Judgement] = []
        self.lab_ids: list[str] = []
        self.lab_feats: list[np.ndarray] = []
        self.pairs: list[tuple[int, int]] = []
        self.prefs: list[float] = []
        self.relabel_seconds = 0.0
        # the relabel share's wall time: earlier processes' (a resumed run) + this one's
        self.wall_before = 0.0
        self._started = time.perf_counter()
        self.last_metrics: dict[str, float] = {}  # the latest round's (summary.json)
        # the round being answered (a source that answers at once closes it when asked)
        self.pending: dict[str, tuple[PoolSegment, PoolSegment]] = {}
        self.asked_at = 0.0  # time.time() the pending round was asked
        self.published: set[str] = set()  # segment ids written to the service's store
        self.labelled: dict[str, int] = {}  # pair key -> its index in pairs / prefs
        self.late = 0  # judgements that came after their round closed
        # a round chosen but not taken by the service (down): asked again as it is
        self.unasked: tuple[list[tuple[str, PoolSegment, PoolSegment]], list[float]] | None = None
        self._votes: dict[str, list[Judgement]] = {}
        # rater -> reliability on the service's gold pairs (rater_weights "gold"; None until
        # the first round closes, and always with "equal": the plain mean)
        self.weights: dict[str, float] | None = None
        self._last_poll = -np.inf
        self.service_error: str | None = None  # the last failure to reach the service
        self._heldout_seed = seeds["heldout"]
        self._heldout: dict[str, np.ndarray] | None = None

    # ----------------------------------------------------------------- reward protocol
    @property
    def ready(self) -> bool:
        """Whether minibatches can be drawn: always while exploring, then once fitted."""
        return self.phase == "explore" or self.fitted

    def destination(self, online_episode: int) -> Destination:
        """The buffer of an online episode's transitions now (module docstring: phases)."""
        if self.phase == "explore":
            return destination("entropy", online_episode, self.cfg.temporary_episodes)
        if self.cfg.algo == "fapl" and online_episode < self.cfg.exploration_episodes:
            return Destination("EB", Source.EXPLORATION)  # began exploring; B is gone
        return Destination("EB", Source.POLICY)

    def prepare(self, buffers: Sequence[ReplayBuffer]) -> None:
        """Nothing to label before the first fit."""

    def add_demonstrations(self, demos: Sequence[Any]) -> None:
        """Make the demonstrations' segments permanent query candidates (the paper has the
        raters judge demonstrations too); demonstration k is buffer episode k, its inputs
        the rows :func:`trainer.hybrid.store_demonstrations` stored."""
        from trainer.demos import to_transitions

        for k, demo in enumerate(demos):
            tr = to_transitions([demo], self.spec)
            rows = input_rows(
                self.inputs, tr.obs, tr.actions, tr.collision, tr.goal, tr.min_distance
            )
            features = np.concatenate([rows, tr.actions], axis=1)
            self.recorder.add_episode(k, demo.steps, features)

    def label(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, **events: np.ndarray
    ) -> np.ndarray | None:
        if self.phase == "explore" or not self.fitted:
            return None
        rows = input_rows(
            self.inputs, obs, actions, events["collision"], events["goal"], events["min_distance"]
        )
        return self.model.predict(rows, actions)

    def sample(
        self, buffers: Sequence[ReplayBuffer], batch_size: int, rng: np.random.Generator
    ) -> tuple[ReplayBatch, dict[str, float]]:
        if self.phase == "explore":
            assert self.entropy is not None
            return self.entropy.sample(buffers, batch_size, rng)
        return sample_union(buffers, batch_size, rng), {}

    # -------------------------------------------------------------------------- rounds
    def due(self, global_step: int, episodes_done: int) -> bool:
        """Whether a preference round runs at the end of this step."""
        if self.pending or self.labels_used >= self.cfg.labels:
            return False
        if self.phase == "explore":
            return episodes_done >= self.cfg.exploration_episodes
        return global_step >= self.next_round and len(self.recorder.candidates()) >= 2

    def _heldout_set(self) -> dict[str, np.ndarray] | None:
        cfg = self.cfg
        if cfg.heldout_segments == 0:
            return None
        if self._heldout is None:
            from trainer.preference.score import segment_scores
            from trainer.preference.segments import rollout_segments

            rng = np.random.default_rng(self._heldout_seed)
            s = rollout_segments(
                cfg.heldout_segments,
                rng,
                humans=cfg.humans,
                preset=cfg.preset,
                length=cfg.segment_length,
                num_envs=8,
                run="heldout",
            )
            scores = np.array([segment_scores(g, fov=self.fov).sum() for g in s.segments])
            tp = np.stack([rng.permutation(len(s))[:2] for _ in range(1000)])
            gt = scores[tp[:, 0]] - scores[tp[:, 1]]
            self._heldout = {
                "features": s.features(inputs=self.inputs),
                "scores": scores,
                "collided": s.collided,
                "pairs": tp[gt != 0],
                "prefs": (gt[gt != 0] > 0).astype(np.float64),
            }
        return self._heldout

    def _choose(self, want: int) -> tuple[list[tuple[PoolSegment, PoolSegment]], list[float]]:
        """``want`` new pairs of candidates, and each one's priority for the raters: the
        ensemble's disagreement on it (0 before the first fit)."""
        pool = self.recorder.candidates()
        method = self.cfg.selection if self.fitted else "uniform"
        returns = None
        if method != "uniform":
            feats = np.stack([p.features for p in pool])
            returns = segment_returns(self.model, feats, reduce="none")
        chosen: list[tuple[PoolSegment, PoolSegment]] = []
        index: list[tuple[int, int]] = []
        for _ in range(100):
            if len(chosen) == want:
                break
            cand = select_pairs(
                method,
                want - len(chosen),
                self.rng,
                n_segments=len(pool),
                member_returns=returns,
                oversample=self.cfg.oversample,
            )
            for a, b in cand.tolist():
                ka, kb = pool[a].segment_id, pool[b].segment_id
                if (ka, kb) in self.asked or (kb, ka) in self.asked or len(chosen) == want:
                    continue
                self.asked.add((ka, kb))
                chosen.append((pool[a], pool[b]))
                index.append((a, b))
        if returns is None or not index:
            return chosen, [0.0] * len(chosen)
        p = pair_probabilities(returns, np.asarray(index, dtype=np.int64))
        return chosen, [float(v) for v in p.std(axis=0)]

    def _labelled_index(self, seg: PoolSegment) -> int:
        try:
            return self.lab_ids.index(seg.segment_id)
        except ValueError:
            self.lab_ids.append(seg.segment_id)
            self.lab_feats.append(seg.features)
            return len(self.lab_ids) - 1

    @property
    def waiting(self) -> bool:
        """Whether a round was asked and is waiting for its judgements."""
        return bool(self.pending)

    def waiting_line(self, training: bool = True) -> str:
        """One line on the pending round (the progress output while people label);
        ``training``: whether the policy trains on meanwhile (not once the episodes are
        done)."""
        k = self.cfg.raters_per_pair
        done = sum(len(self._votes.get(key, ())) >= k for key in self.pending)
        some = sum(bool(self._votes.get(key)) for key in self.pending)
        waited = time.time() - self.asked_at
        return (
            f"preference round {self.rounds + 1}: waiting for judgements, {done}/"
            f"{len(self.pending)} pairs complete ({some} with one), {waited:.0f} s of "
            f"{self.cfg.round_timeout:g} s" + ("; training goes on" if training else "")
        )

    def run_round(
        self, buffers: Sequence[ReplayBuffer], global_step: int, wall_seconds: float
    ) -> dict[str, float] | None:
        """Ask one preference round (module docstring) and, when the source answers at once
        (the synthetic rater), close it: its metrics. None when the pool gave no new pair or
        the round waits for its judgements (:meth:`collect` closes it later)."""
        if self.unasked is not None:  # the round the service could not take: the same pairs
            queries, priorities = self.unasked
        else:
            want = min(self.cfg.labels_per_round, self.cfg.labels - self.labels_used)
            if len(self.recorder.candidates()) < 2:
                return None
            chosen, priorities = self._choose(want)
            if not chosen:
                return None
            queries = []
            for a, bb in chosen:
                key = f"q{self.labels_used + len(queries) + 1}"
                queries.append((key, a, bb))
        pairs = [Pair(k, a.segment_id, bb.segment_id) for k, a, bb in queries]
        if isinstance(self.source, SyntheticSource):
            self._scores.clear()
            for _, a, bb in queries:
                self._scores[a.segment_id] = a.scores
                self._scores[bb.segment_id] = bb.scores
            self.source.request(pairs)
        else:
            try:
                self._publish([seg for _, a, bb in queries for seg in (a, bb)])
                self.source.request(pairs, priorities)
            except Exception as exc:  # ask again at the next poll; nothing was counted
                if not _service_down(exc):
                    raise
                # The same pairs under the same keys: the service may have registered them
                # before the answer was lost, and a key names one pair for good.
                self.unasked = (queries, priorities)
                self._last_poll = time.monotonic()
                self.service_error = str(exc)
                return None
        self.unasked = None
        self.labels_used += len(queries)
        self.pending = {k: (a, bb) for k, a, bb in queries}
        self.asked_at = time.time()
        self._last_poll = -np.inf
        if self.cfg.wait_for_rounds and not isinstance(self.source, SyntheticSource):
            return None  # the training loop waits for it from its next step on
        return self.collect(buffers, global_step, wall_seconds)

    def _publish(self, segments: Sequence[PoolSegment]) -> None:
        """Write the segments the service does not have yet to its store, and register them."""
        from server.store.segment import Segment

        new: dict[str, PoolSegment] = {}
        for seg in segments:
            if seg.segment_id not in self.published:
                new.setdefault(seg.segment_id, seg)
        if not new:
            return
        batch = []
        for seg in new.values():
            if seg.records is None:
                raise RuntimeError(f"segment {seg.segment_id} kept no step records to publish")
            batch.append(
                Segment.build(
                    seg.records,
                    run=f"run{self.cfg.service_run}",
                    episode=seg.episode,
                    source=seg.source,
                    segment_id=seg.segment_id,
                )
            )
        self.source.publish(batch)
        self.published.update(new)

    def collect(
        self, buffers: Sequence[ReplayBuffer], global_step: int, wall_seconds: float
    ) -> dict[str, float] | None:
        """Poll the source for judgements (at most every ``poll_every`` s for the service)
        and close the pending round when it is complete -- every pair with
        ``raters_per_pair`` judgements -- or timed out with ``round_min_labels`` pairs
        answered: then refit and relabel, and return the round's metrics; else None."""
        cfg = self.cfg
        now = time.monotonic()
        if not isinstance(self.source, SyntheticSource) and now - self._last_poll < cfg.poll_every:
            return None
        self._last_poll = now
        try:
            new = self.source.poll()
        except Exception as exc:  # train on; poll again later
            if not _service_down(exc):
                raise
            self.service_error = str(exc)
            return None
        self.service_error = None
        for j in new:
            self.judgements.append(j)
            self._votes.setdefault(j.pair, []).append(j)
            if j.pair in self.pending:
                continue
            self.late += 1
            if j.pair in self.labelled:  # a late judgement of a labelled pair: a new mean
                pref = self._label(j.pair)
                if pref is not None:
                    self.prefs[self.labelled[j.pair]] = pref
        if not self.pending:
            return None
        k = cfg.raters_per_pair
        complete = all(len(self._votes.get(key, ())) >= k for key in self.pending)
        answered = sum(bool(self._votes.get(key)) for key in self.pending)
        timed_out = (
            time.time() - self.asked_at >= cfg.round_timeout and answered >= cfg.round_min_labels
        )
        if not (complete or timed_out):
            return None
        if cfg.rater_weights == "gold":  # the raters' reliability as of the cursor
            try:
                self.weights = self.source.reliability()
            except Exception as exc:  # close at the next poll
                if not _service_down(exc):
                    raise
                self.service_error = str(exc)
                return None
        return self._close(buffers, global_step, wall_seconds)

    def _label(self, key: str) -> float | None:
        """A pair's label from its judgements so far: their mean, weighted by the raters'
        gold reliability once there is one (a rater without a gold judgement: NO_GOLD)."""
        return aggregate(self._votes.get(key, ()), self.weights, default=NO_GOLD).get(key)

    def _close(
        self, buffers: Sequence[ReplayBuffer], global_step: int, wall_seconds: float
    ) -> dict[str, float]:
        t0 = time.perf_counter()
        eb, b = buffers
        k = self.cfg.raters_per_pair
        short = [key for key in self.pending if len(self._votes.get(key, ())) < k]
        if short and not isinstance(self.source, SyntheticSource):
            try:
                self.source.withdraw(short)
            except Exception as exc:  # they stay open; late judgements count where labelled
                if not _service_down(exc):
                    raise
        if self.weights is not None:  # every label so far with the reliability known now
            for key, index in self.labelled.items():
                self.prefs[index] = self._label(key)
        for key, (a, bb) in self.pending.items():
            pref = self._label(key)
            if pref is not None:
                self.labelled[key] = len(self.prefs)
                self.pairs.append((self._labelled_index(a), self._labelled_index(bb)))
                self.prefs.append(pref)
        self.pending = {}
        if self.phase == "explore":
            self.phase = "learn"
            self.recorder.phase = "policy"
            if len(b):
                b.move_into(eb)  # Algorithm 2: EB <- EB U B (B then stays empty)
        self.rounds += 1
        self.next_round = global_step + self.cfg.round_every
        metrics: dict[str, float] = {
            "charts/pref_labels": self.labels_used,
            "charts/pref_rounds": self.rounds,
            "charts/pref_judgements": len(self.judgements),
        }
        if not isinstance(self.source, SyntheticSource):  # how long the raters took
            metrics["charts/pref_wait_s"] = time.time() - self.asked_at
        if not self.prefs:  # every pair skipped: nothing to fit yet
            self.last_metrics = metrics
            return metrics
        report = self.learner.fit(
            np.stack(self.lab_feats),
            np.asarray(self.pairs, dtype=np.int64),
            np.asarray(self.prefs, dtype=np.float64),
            self.rng,
        )
        self.fitted = True
        t1 = time.perf_counter()
        fn = inputs_reward_fn(self.model, self.inputs)
        rows = sum(buf.relabel(fn) for buf in buffers if len(buf))
        relabel_s = time.perf_counter() - t1
        self.relabel_seconds += relabel_s
        metrics.update(
            {
                "charts/pref_val_accuracy": report.val_accuracy,
                "charts/pref_fit_epochs": report.best_epoch,
                "charts/pref_fit_s": report.seconds,
                "charts/pref_relabel_s": relabel_s,
                "charts/pref_relabel_rows": rows,
                "charts/pref_relabel_share": self.relabel_seconds
                / max(self.wall_before + wall_seconds + time.perf_counter() - t0, 1e-9),
            }
        )
        held = self._heldout_set()
        if held is not None:
            r = segment_returns(self.model, held["features"])
            metrics["charts/pref_spearman"] = spearman(r, held["scores"])
            metrics["charts/pref_collision_auc"] = collision_auc(r, held["collided"])
            metrics["charts/pref_accuracy"] = label_accuracy(r, held["pairs"], held["prefs"])
        self.last_metrics = metrics
        return metrics

    def finish(self) -> None:
        """The run is over: withdraw the pending round's queries (nobody should label for a
        run that will not read them) and forget the round."""
        if self.pending and not isinstance(self.source, SyntheticSource):
            try:
                self.source.withdraw(list(self.pending))
            except Exception as exc:
                if not _service_down(exc):
                    raise
        self.pending = {}

    # --------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        return {
            "phase": self.phase,
            "entropy": None if self.entropy is None else self.entropy.state_dict(),
            "learner": self.learner.state_dict(),
            "rng": self.rng.bit_generator.state,
            "source": self.source.state_dict(),
            "recorder": self.recorder.state_dict(),
            "fitted": self.fitted,
            "labels_used": self.labels_used,
            "rounds": self.rounds,
            "next_round": self.next_round,
            "asked": sorted(self.asked),
            "judgements": [asdict(j) for j in self.judgements],
            "lab_ids": list(self.lab_ids),
            "lab_feats": np.stack(self.lab_feats) if self.lab_feats else None,
            "pairs": list(self.pairs),
            "prefs": list(self.prefs),
            "relabel_seconds": self.relabel_seconds,
            "wall_seconds": self.wall_before + time.perf_counter() - self._started,
            "last_metrics": dict(self.last_metrics),
            "pending": dict(self.pending),
            "asked_at": self.asked_at,
            "published": sorted(self.published),
            "labelled": dict(self.labelled),
            "late": self.late,
            "unasked": self.unasked,
            "weights": None if self.weights is None else dict(self.weights),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.phase = state["phase"]
        if self.entropy is not None:
            self.entropy.load_state_dict(state["entropy"])
        self.learner.load_state_dict(state["learner"])
        self.rng.bit_generator.state = state["rng"]
        self.source.load_state_dict(state["source"])
        self.recorder.load_state_dict(state["recorder"])
        self.fitted = bool(state["fitted"])
        self.labels_used = int(state["labels_used"])
        self.rounds = int(state["rounds"])
        self.next_round = state["next_round"]
        self.asked = {tuple(p) for p in state["asked"]}
        self.judgements = [Judgement(**j) for j in state["judgements"]]
        self.lab_ids = list(state["lab_ids"])
        self.lab_feats = [] if state["lab_feats"] is None else list(state["lab_feats"])
        self.pairs = [tuple(p) for p in state["pairs"]]
        self.prefs = list(state["prefs"])
        self.relabel_seconds = float(state["relabel_seconds"])
        # checkpoints before it counted only the process's wall time (share overstated)
        self.wall_before = float(state.get("wall_seconds", 0.0))
        self._started = time.perf_counter()
        self.last_metrics = dict(state["last_metrics"])
        self.pending = dict(state.get("pending", {}))
        self.asked_at = float(state.get("asked_at", 0.0))
        self.published = set(state.get("published", ()))
        self.late = int(state.get("late", 0))
        self.unasked = state.get("unasked")
        weights = state.get("weights")
        self.weights = None if weights is None else {str(r): float(w) for r, w in weights.items()}
        self._votes = {}
        for j in self.judgements:
            self._votes.setdefault(j.pair, []).append(j)
        if "labelled" in state:
            self.labelled = dict(state["labelled"])
        else:  # an older checkpoint: the pairs with a label, in the order they were labelled
            agg = aggregate(self.judgements)
            self.labelled = {key: i for i, key in enumerate(agg)}
