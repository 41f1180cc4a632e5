"""SAC over the crowd vector env: the one training loop (CleanRL style), with resume.

``train(cfg)`` reads top to bottom:

1. set torch to deterministic kernels and ``cfg.torch_threads`` threads; derive the seeds
   of the env, the agent, the loop's numpy Generator and the demonstrations from
   ``cfg.seed``;
2. build the vector env (``num_envs`` worlds), the SAC agent, EB and B, the reward
   (:func:`trainer.hybrid.make_reward`) and the logger;
3. put the demonstrations into EB without reward, let the reward label what it labels;
4. loop until ``episodes`` episodes have finished: act (uniformly random for the first
   ``random_steps`` transitions, then the SAC policy's sample), step all worlds, store
   each live world's transition in its episode's buffer (:func:`trainer.hybrid.destination`),
   log finished episodes, run ``updates_per_step`` SAC updates per transition once
   ``learning_starts`` transitions were collected, evaluate once ``first_eval_at`` episodes
   finished and every ``eval_every`` episodes, checkpoint every ``checkpoint_every``
   episodes and every ``checkpoint_minutes`` minutes, and (rater "service") after every
   step that asked or closed a preference round; with ``wait_for_rounds``, a step that
   finds a round out first waits for it to close;
5. write the final checkpoint, then the final evaluation and ``summary.json``.

Label milestones (FAPL / APL, ``cfg.snapshot_labels``): the policy of milestone M is the
agent at the last step the run had used at most M labels -- copied before the round that
asks past M and saved once that round has asked (``out/snapshots/labels-M.pt``,
:func:`snapshot_path`), or, for M = ``labels``, the agent at the end of the run (rewritten
when a resumed run extends it). The checkpoint lists the snapshots taken, so a resumed run
neither takes one again nor misses one.

Vector-env bookkeeping: the env autoresets in gymnasium's NEXT_STEP mode, so the step
after an episode ends only resets that world; its action is ignored and nothing is stored
for it (``live = ~autoreset_pending``). The loop stops after the vector step in which the
finished-episode count reaches ``episodes``; a step can finish several episodes, so the
count may exceed it by up to ``num_envs - 1``.

Resume (``train(cfg, resume=True)``, ``fapl train --resume DIR``): the final (or latest
periodic) checkpoint holds every piece of state the rest of the run depends on
(:mod:`trainer.checkpoint`); the run continues from it and produces the same parameters and
the same metrics.csv as an uninterrupted run with the same config -- bit for bit, only the
wall-clock keys (:data:`trainer.logging.WALL_CLOCK_KEYS`) differ. The end-of-run
evaluation is written after the final checkpoint, so a resumed run drops it from the CSV
and continues as if it had never happened. Only :data:`trainer.config.RESUMABLE_FIELDS`
(``episodes``, the checkpoint schedule and the display options) may change when resuming.

Every checkpoint is taken at the same point of the loop -- the end of a vector step, after
its updates, evaluation and logging -- and writing one changes no state, so a checkpoint
may come at any step: resuming from a time-based (wall-clock dependent) one gives the same
run as from any other. Evaluations, on the contrary, are scheduled in episodes only. With
the labelling service (rater "service") a step that asked a round or closed one also ends
with a checkpoint: what the service holds (segments, queries, judgements read) is then in
it, and a run killed with -9 before it resumes from the one before, with no round out
since, so it comes to the same round and asks it again as it was (docs/preference.md).

Stopping: while :func:`train` runs in the main thread, SIGINT (Ctrl-C) and SIGTERM only set
a flag; at the end of the current vector step (or before the first, when the signal came
while demonstrations were generated) the loop writes a checkpoint and raises
:class:`TrainingInterrupted` (a ``KeyboardInterrupt``); ``fapl train`` turns that into exit
code 130 / 143 and prints the ``--resume`` command. A second signal stops at once, without
a checkpoint (the latest periodic one stays). A signal that the parent process set to be
ignored stays ignored.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.buffers import ReplayBuffer
from trainer.checkpoint import Checkpoint, has_checkpoint, load_checkpoint, save_checkpoint
from trainer.config import RESUMABLE_FIELDS, TrainConfig
from trainer.hybrid import (
    Destination,
    demonstrations_for,
    destination,
    make_reward,
    store_demonstrations,
)
from trainer.logging import MetricLogger, ProgressBar
from trainer.obs import ObsSpec
from trainer.preference.loop import PREFERENCE_ALGOS, PreferenceReward
from trainer.reward import Reward
from trainer.sac import SAC

__all__ = [
    "TrainResult",
    "train",
    "evaluate_agent",
    "load_agent",
    "SACEvalPolicy",
    "RESUMABLE_FIELDS",
    "BEST_AGENT",
    "TrainingInterrupted",
    "snapshot_path",
]

log = logging.getLogger(__name__)

#: The clock of time-based checkpoints (seconds; tests replace it).
_clock = time.monotonic
#: Episodes in the rolling training success rate.
SUCCESS_WINDOW = 100
#: File (in the run directory) with the agent of the best evaluation so far.
BEST_AGENT = "best_agent.pt"


@dataclass
class TrainResult:
    """What a finished :func:`train` call reports."""

    out: Path
    episodes: int
    global_step: int
    num_updates: int
    final_eval: dict[str, Any] | None
    agent: SAC = field(repr=False)
    best_eval: dict[str, Any] | None = None

    def best_agent(self) -> SAC:
        """The agent of the best evaluation (``best_agent.pt``); the final one if none."""
        path = self.out / BEST_AGENT
        return load_agent(path) if path.is_file() else self.agent


class TrainingInterrupted(KeyboardInterrupt):
    """:func:`train` stopped on signal ``signum``; ``checkpoint`` is the checkpoint it wrote
    at the end of the step (None: a second signal stopped it at once, without one)."""

    def __init__(self, signum: int, checkpoint: Path | None) -> None:
        name = signal.Signals(signum).name
        where = f"checkpoint in {checkpoint}" if checkpoint else "no new checkpoint"
        super().__init__(f"{name}: training stopped, {where}")
        self.signum = signum
        self.checkpoint = checkpoint


class _StopRequest:
    """The signal handler: the first signal sets ``signum``, a second one raises at once."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.signum is not None:
            raise TrainingInterrupted(signum, None)
        self.signum = signum
        # os.write: print() could re-enter a stream the interrupted code is writing to.
        os.write(
            2,
            f"\nfapl train: {name}: writing a checkpoint at the end of this step, then "
            f"stopping ({name} again stops at once, without one)\n".encode(),
        )


@contextmanager
def _stop_on_signals() -> Iterator[_StopRequest]:
    """Route SIGINT and SIGTERM to a :class:`_StopRequest` while the block runs (main thread
    only; signals set to be ignored stay ignored); the previous handlers come back after."""
    stop = _StopRequest()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(sig) is not signal.SIG_IGN:
                previous[sig] = signal.signal(sig, stop)
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)


def _eval_due(cfg: TrainConfig, before: int, after: int) -> bool:
    """Whether the episodes finished in a step, ``before`` -> ``after``, reach an evaluation:
    ``first_eval_at`` or a multiple of ``eval_every`` (episodes only: reproducible)."""
    if not cfg.eval_every:
        return False
    if after // cfg.eval_every > before // cfg.eval_every:
        return True
    return cfg.first_eval_at > 0 and before < cfg.first_eval_at <= after


@dataclass
class LoopState:
    """Every counter and per-world accumulator of the loop (checkpointed as a whole)."""

    rng: np.random.Generator  # minibatches and random actions
    global_step: int = 0  # transitions collected (live worlds only)
    episodes_done: int = 0
    started_episodes: int = 0  # online episodes begun (schedule index of the next one)
    update_credit: float = 0.0  # fractional updates carried to the next step
    last_eval_episodes: int = -1
    episode_offset: int = 0  # buffer episode id of online episode 0 (= number of demos)
    ep_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    ep_return: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ep_length: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    ep_discomfort: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    recent_success: deque = field(default_factory=lambda: deque(maxlen=SUCCESS_WINDOW))

    def begin_episodes(self, worlds: np.ndarray) -> None:
        """Worlds ``worlds`` start new online episodes (numbered in world order)."""
        for i in worlds:
            self.ep_index[i] = self.started_episodes
            self.started_episodes += 1
            self.ep_return[i] = 0.0
            self.ep_length[i] = 0
            self.ep_discomfort[i] = 0


class SACEvalPolicy:
    """An :class:`envsim.evaluate.EvalPolicy` running the agent's deterministic action."""

    def __init__(self, agent: SAC) -> None:
        self.agent = agent

    def start(self, slot: int, case: int) -> None:
        pass

    def __call__(self, obs: dict[str, np.ndarray], state: Any) -> np.ndarray:
        return self.agent.act(self.agent.spec.flatten(obs), deterministic=True)


def evaluate_agent(agent: SAC, cfg: TrainConfig) -> dict[str, Any]:
    """Run the deterministic policy on test cases ``eval_first_case ..`` (envsim.evaluate)."""
    from envsim.evaluate import evaluate

    report = evaluate(
        cfg.preset,
        SACEvalPolicy(agent),
        cfg.humans,
        cfg.eval_episodes,
        first_case=cfg.eval_first_case,
        num_envs=min(64, cfg.eval_episodes),
    )
    return report.metrics


def _eval_charts(metrics: dict[str, Any]) -> dict[str, float]:
    t = metrics["mean_success_time"]
    return {
        "charts/eval_success_rate": metrics["success_rate"],
        "charts/eval_collision_rate": metrics["collision_rate"],
        "charts/eval_timeout_rate": metrics["timeout_rate"],
        "charts/eval_discomfort_frequency": metrics["discomfort_frequency"],
        "charts/eval_mean_success_time": math.nan if t is None else t,
        "charts/eval_mean_return": metrics["mean_return"],
    }


def load_agent(path: str | Path) -> SAC:
    """A SAC agent from ``best_agent.pt`` or a run directory's checkpoint (``agent.pt``)."""
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoint" / "agent.pt"
    saved = torch.load(p, map_location="cpu", weights_only=False)
    state = saved["agent"] if "agent" in saved and "config" not in saved else saved
    from trainer.sac import SACConfig

    agent = SAC(
        ObsSpec(int(state["num_humans"])),
        int(state["action_dim"]),
        SACConfig.from_dict(state["config"]),
    )
    agent.load_state_dict(state)
    return agent


def snapshot_path(out: str | Path, milestone: int) -> Path:
    """Where a run in ``out`` saves the policy of label milestone ``milestone``
    (:attr:`TrainConfig.snapshot_labels`; :func:`load_agent` reads it)."""
    return Path(out) / "snapshots" / f"labels-{milestone}.pt"


def _write_best(out: Path, best: dict[str, Any] | None) -> None:
    """Make ``out/best_agent.pt`` hold ``best`` ({"agent", "eval", "episodes"}), or not exist."""
    path = out / BEST_AGENT
    if best is None:
        path.unlink(missing_ok=True)
        return
    tmp = out / (BEST_AGENT + ".tmp")
    torch.save(best, tmp)
    tmp.replace(path)


def _seeds(seed: int) -> dict[str, int]:
    """Independent seeds for the parts of a run, all derived from ``seed``."""
    env, agent, loop, demos = np.random.SeedSequence(seed).generate_state(4)
    # The vector env seeds world i with env + i: keep that inside 32 bits.
    return {"env": int(env) >> 1, "agent": int(agent), "loop": int(loop), "demos": int(demos) >> 1}


def _setup_torch(threads: int) -> None:
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)


def _max_episode_steps(env_config: Any) -> int:
    return int(math.ceil(env_config.effective_time_limit / env_config.time_step)) + 1


def _eval_line(metrics: dict[str, Any]) -> str:
    return (
        f"success {metrics['success_rate']:.2f}  collision {metrics['collision_rate']:.2f}  "
        f"timeout {metrics['timeout_rate']:.2f}  discomfort {metrics['discomfort_frequency']:.4f}"
    )


def _check_resume(saved: TrainConfig, cfg: TrainConfig) -> None:
    for name in saved.__dataclass_fields__:
        if name not in RESUMABLE_FIELDS and getattr(saved, name) != getattr(cfg, name):
            raise ValueError(
                f"TrainConfig.{name} cannot change when resuming: the checkpoint has "
                f"{getattr(saved, name)!r}, got {getattr(cfg, name)!r}"
            )


def train(cfg: TrainConfig, *, resume: bool = False) -> TrainResult:
    """Train SAC as ``cfg`` says (module docstring); ``resume`` continues ``cfg.out``'s run.

    Raises :class:`TrainingInterrupted` after SIGINT / SIGTERM (module docstring).
    """
    with _stop_on_signals() as stop:
        return _train(cfg, resume, stop)


def _train(cfg: TrainConfig, resume: bool, stop: _StopRequest) -> TrainResult:
    from envsim.vector import CrowdVectorEnv

    _setup_torch(cfg.torch_threads)
    out = Path(cfg.out)
    seeds = _seeds(cfg.seed)
    spec = ObsSpec(cfg.humans)
    agent = SAC(spec, 2, cfg.sac, seed=seeds["agent"])
    preference = cfg.algo in PREFERENCE_ALGOS
    pref: PreferenceReward | None = None  # the learnt reward, with its preference rounds
    if preference:
        from envsim.scenarios import make_config

        pref = PreferenceReward(cfg, spec, make_config(cfg.preset).fov)
    reward: Reward = make_reward(cfg, spec) if pref is None else pref
    bar = ProgressBar(
        cfg.episodes, enabled=cfg.progress, interval=cfg.progress_every, window=SUCCESS_WINDOW
    )
    last_eval: dict[str, Any] | None = None
    snapshots: dict[int, dict[str, int]]  # milestone -> labels, episodes, step of its snapshot

    if resume:
        if not has_checkpoint(out):
            raise ValueError(f"--resume: no checkpoint in {str(out)!r}")
        ckpt = load_checkpoint(out)
        _check_resume(TrainConfig.from_saved(ckpt.config), cfg)
        envs: CrowdVectorEnv = ckpt.state["env"]
        obs = ckpt.state["obs"]
        loop: LoopState = ckpt.state["loop"]
        agent.load_state_dict(ckpt.agent)
        reward.load_state_dict(ckpt.state["reward"])
        best = ckpt.state["best"]
        last_eval = ckpt.state.get("last_eval")
        snapshots = dict(ckpt.state.get("snapshots", {}))
        _write_best(out, best)  # drops a best found by the end-of-run report
        eb, b = _make_buffers(cfg, spec, envs.config)
        eb.load_state_dict(ckpt.buffers["EB"])
        b.load_state_dict(ckpt.buffers["B"])
        logger = MetricLogger(out, tensorboard=cfg.tensorboard, resume_from=ckpt.logger)
        log.debug("resumed %s at episode %d, step %d", out, loop.episodes_done, loop.global_step)
        bar.announce(
            f"resumed {out} at episode {loop.episodes_done}/{cfg.episodes}, "
            f"transition {loop.global_step}"
        )
    else:
        out.mkdir(parents=True, exist_ok=True)
        if has_checkpoint(out):
            raise ValueError(
                f"TrainConfig.out: {str(out)!r} already holds a run; use --resume or another --out"
            )
        envs = CrowdVectorEnv(cfg.num_envs, cfg.preset, cfg.humans, seed=seeds["env"])
        eb, b = _make_buffers(cfg, spec, envs.config)
        if cfg.demos_from is not None:
            bar.announce(f"demonstrations: loading from {cfg.demos_from} ...")
        elif cfg.demos:
            bar.announce(
                f"demonstrations: generating {cfg.demos} episode{'s' * (cfg.demos != 1)} with "
                f"the scripted expert ..."
            )
        t_demos = time.perf_counter()
        demos = demonstrations_for(cfg, seeds["demos"])
        store_demonstrations(eb, demos, spec)
        if demos:
            bar.announce(
                f"demonstrations: {len(demos)} episode{'s' * (len(demos) != 1)}, {len(eb)} "
                f"transitions in EB "
                f"({time.perf_counter() - t_demos:.1f} s)"
            )
        reward.prepare([eb, b])
        if pref is not None:
            pref.add_demonstrations(demos)
        logger = MetricLogger(out, tensorboard=cfg.tensorboard)
        obs, _ = envs.reset()
        loop = LoopState(rng=np.random.default_rng(seeds["loop"]), episode_offset=len(demos))
        n = cfg.num_envs
        loop.ep_index = np.zeros(n, np.int64)
        loop.ep_return = np.zeros(n)
        loop.ep_length = np.zeros(n, np.int64)
        loop.ep_discomfort = np.zeros(n, np.int64)
        loop.begin_episodes(np.arange(n))
        best = None
        snapshots = {}
        logger.log_dict({"charts/buffer_eb": len(eb), "charts/demo_transitions": len(eb)}, 0)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")

    buffers = {"EB": eb, "B": b}
    v_max = envs.config.robot_v_max
    bar.start(loop.episodes_done)
    t0, step0, updates0, episodes0 = (
        time.perf_counter(),
        loop.global_step,
        agent.num_updates,
        loop.episodes_done,
    )
    last_checkpoint = _clock()
    last_checkpoint_step = [-1]  # loop.global_step of the last checkpoint written

    def consider_best(metrics: dict[str, Any]) -> None:
        # The evaluation cases double as a validation set: keep the best agent so far.
        nonlocal best
        if best is None or metrics["success_rate"] > best["eval"]["success_rate"]:
            best = {
                "agent": copy.deepcopy(agent.state_dict()),
                "eval": metrics,
                "episodes": loop.episodes_done,
            }
            _write_best(out, best)

    def checkpoint(quiet: bool = False) -> Path:
        nonlocal last_checkpoint
        state = {
            "env": envs,
            "obs": obs,
            "loop": loop,
            "reward": reward.state_dict(),
            "best": best,
            "last_eval": last_eval,
            "snapshots": dict(snapshots),
        }
        path = save_checkpoint(
            out,
            Checkpoint(
                config=cfg.to_dict(),
                agent=agent.state_dict(),
                buffers={name: buf.state_dict() for name, buf in buffers.items()},
                state=state,
                logger=logger.state(loop.global_step),
                counters={
                    "episodes": loop.episodes_done,
                    "global_step": loop.global_step,
                    "updates": agent.num_updates,
                },
            ),
        )
        last_checkpoint = _clock()
        last_checkpoint_step[0] = loop.global_step
        if not quiet:
            bar.announce(f"checkpoint: episode {loop.episodes_done} -> {path}")
        return path

    def evaluation() -> None:
        nonlocal last_eval
        bar.announce(
            f"evaluation at episode {loop.episodes_done}: {cfg.eval_episodes} test cases "
            f"from case {cfg.eval_first_case} ..."
        )
        t_eval = time.perf_counter()
        last_eval = evaluate_agent(agent, cfg)
        logger.log_dict(_eval_charts(last_eval), loop.global_step)
        previous = None if best is None else best["eval"]["success_rate"]
        consider_best(last_eval)
        note = (
            ""
            if best is None or best["eval"] is not last_eval
            else f", best so far -> {BEST_AGENT}"
        )
        if previous is not None and note:
            note += f" (was {previous:.2f})"
        bar.announce(
            f"evaluation at episode {loop.episodes_done}: {_eval_line(last_eval)} "
            f"({time.perf_counter() - t_eval:.1f} s{note})"
        )

    def snapshot(milestone: int, agent_state: dict[str, Any], labels: int) -> None:
        """Save the policy of ``milestone`` (:attr:`TrainConfig.snapshot_labels`): the agent
        state ``agent_state`` of a moment the run had used ``labels`` <= milestone labels."""
        info = {
            "milestone": milestone,
            "labels": labels,
            "episodes": loop.episodes_done,
            "global_step": loop.global_step,
        }
        path = snapshot_path(out, milestone)
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save({"agent": agent_state, **info}, tmp)
        tmp.replace(path)
        snapshots[milestone] = info
        bar.announce(
            f"snapshot: the policy of {labels} labels (milestone {milestone}, episode "
            f"{loop.episodes_done}) -> {path}"
        )

    waiting_said = [0.0]  # when the last "waiting for judgements" line was shown
    # A service round was asked or closed in this step: its end checkpoints (module doc).
    round_moved = [False]

    def preference_round() -> None:
        assert pref is not None
        explored = pref.phase == "explore"
        if pref.waiting:
            metrics = pref.collect([eb, b], loop.global_step, time.perf_counter() - t0)
            round_moved[0] |= metrics is not None
        else:
            # a milestone this round may pass: keep the policy as it is before the round
            before = pref.labels_used
            due = [m for m in cfg.snapshot_labels or () if m not in snapshots and m >= before]
            held = agent.state_dict() if due else None  # copies (SAC.state_dict)
            metrics = pref.run_round([eb, b], loop.global_step, time.perf_counter() - t0)
            for m in due:
                if pref.labels_used > m:
                    assert held is not None
                    snapshot(m, held, before)
            round_moved[0] |= cfg.rater == "service" and pref.labels_used > before
            if metrics is None and pref.waiting:
                waiting_said[0] = time.monotonic()
                then = (
                    "nothing moves until they are (wait_for_rounds)"
                    if cfg.wait_for_rounds
                    else "training goes on while they are judged"
                )
                bar.announce(
                    f"preference round {pref.rounds + 1}: asked {len(pref.pending)} pairs "
                    f"({pref.labels_used}/{cfg.labels} labels), each for "
                    f"{cfg.raters_per_pair} rater{'s' * (cfg.raters_per_pair != 1)}; {then}"
                )
        if explored and pref.phase != "explore":
            bar.announce(
                f"curious exploration done at episode {loop.episodes_done}: B moved into EB "
                f"({len(eb)} transitions); SAC continues on the learnt reward"
            )
        if metrics is None and pref.waiting and time.monotonic() - waiting_said[0] >= 60:
            waiting_said[0] = time.monotonic()
            problem = f" (the service: {pref.service_error})" if pref.service_error else ""
            bar.announce(pref.waiting_line(training=not cfg.wait_for_rounds) + problem)
        if metrics is None:
            return
        logger.log_dict(metrics, loop.global_step)
        line = (
            f"preference round {pref.rounds}: {pref.labels_used}/{cfg.labels} labels, "
            f"{len(pref.prefs)} pairs labelled"
        )
        if pref.weights is not None:
            shown = sorted(pref.weights.items(), key=lambda rw: (len(rw[0]), rw[0]))
            line += "; gold-pair weights " + ", ".join(
                [f"rater {r} {w:.2f}" for r, w in shown[:8]] + ["…"] * (len(shown) > 8)
            )
        if "charts/pref_fit_s" in metrics:
            line += (
                f"; fit {metrics['charts/pref_fit_s']:.1f} s (epoch "
                f"{metrics['charts/pref_fit_epochs']} kept, held-out judgements accuracy "
                f"{metrics['charts/pref_val_accuracy']:.2f}), relabel "
                f"{metrics['charts/pref_relabel_rows']} rows {metrics['charts/pref_relabel_s']:.2f} s"
                f" ({100 * metrics['charts/pref_relabel_share']:.1f} % of the wall time)"
            )
        if "charts/pref_spearman" in metrics:
            line += (
                f"; held-out segments: Spearman {metrics['charts/pref_spearman']:.3f}, "
                f"collision AUC {metrics['charts/pref_collision_auc']:.3f}, pair accuracy "
                f"{metrics['charts/pref_accuracy']:.3f}"
            )
        bar.announce(line)

    def stop_here() -> None:
        assert stop.signum is not None
        path = checkpoint(quiet=True)
        raise TrainingInterrupted(stop.signum, path)

    def wait_for_round() -> None:
        """``wait_for_rounds``: poll until the pending round closes; nothing else moves, so
        a signal checkpoints the state of the end of the last step."""
        assert pref is not None
        while pref.waiting:
            if stop.signum is not None:
                stop_here()
            time.sleep(cfg.poll_every)
            preference_round()

    announced_training = False
    try:
        if stop.signum is not None:  # a signal while the demonstrations were generated
            stop_here()
        if loop.global_step < cfg.initial_random_steps:
            bar.announce(
                f"warm-up: uniformly random actions for the first {cfg.initial_random_steps} "
                f"transitions{f' (now {loop.global_step})' if loop.global_step else ''}; "
                f"SAC updates from transition {cfg.learning_starts}"
            )
        while loop.episodes_done < cfg.episodes:
            if pref is not None and pref.waiting and cfg.wait_for_rounds:
                wait_for_round()  # closes at the start of the step after the one asking it
            if not announced_training and loop.global_step >= cfg.initial_random_steps:
                announced_training = True
                bar.announce(
                    f"training: SAC policy from transition {loop.global_step} (episode "
                    f"{loop.episodes_done}/{cfg.episodes}, {cfg.num_envs} worlds)"
                )
            # --- act: random at first, then the policy's sample
            if loop.global_step < cfg.initial_random_steps:
                actions = loop.rng.uniform(-v_max, v_max, (cfg.num_envs, 2)).astype(np.float32)
            else:
                actions = agent.act(spec.flatten(obs))
            pending = envs.autoreset_pending  # these worlds only reset in this step
            state_before = envs.full_state() if preference else None
            next_obs, rewards, terminated, truncated, info = envs.step(actions)
            live = ~pending

            # --- store each live world's transition in its episode's buffer
            flat, flat_next = spec.flatten(obs), spec.flatten(next_obs)
            for name, buf in buffers.items():
                rows = [
                    i
                    for i in np.flatnonzero(live)
                    if _destination(cfg, reward, int(loop.ep_index[i])).buffer == name
                ]
                if rows:
                    _store(
                        buf,
                        reward,
                        cfg,
                        loop,
                        rows,
                        flat,
                        actions,
                        flat_next,
                        terminated,
                        truncated,
                        info,
                    )
            if pref is not None:  # the rater view of the episodes being collected
                pref.recorder.observe(
                    state_before,
                    actions,
                    rewards,
                    info,
                    flat,
                    live,
                    terminated | truncated,
                    loop.episode_offset + loop.ep_index,
                )
            loop.global_step += int(live.sum())
            loop.ep_return[live] += rewards[live]
            loop.ep_length[live] += 1
            loop.ep_discomfort[live] += info["discomfort"][live]

            # --- finished episodes
            ended = np.flatnonzero(live & (terminated | truncated))
            finished = 0
            for i in ended:
                outcome = info["outcome"][i]
                loop.recent_success.append(outcome == "success")
                loop.episodes_done += 1
                finished += 1
                length = int(loop.ep_length[i])
                logger.log_dict(
                    {
                        "charts/episodic_return": float(loop.ep_return[i]),
                        "charts/episodic_length": length,
                        "charts/episodic_success": float(outcome == "success"),
                        "charts/episodic_collision": float(outcome == "collision"),
                        "charts/episodic_timeout": float(outcome == "timeout"),
                        "charts/episodic_discomfort": loop.ep_discomfort[i] / max(length, 1),
                        "charts/success_rate": float(np.mean(loop.recent_success)),
                        "charts/episodes": loop.episodes_done,
                    },
                    loop.global_step,
                )
            loop.begin_episodes(np.flatnonzero(pending))
            obs = next_obs

            # --- preference round (FAPL / APL): query, refit the reward, relabel EB and B
            if pref is not None and (
                pref.waiting or pref.due(loop.global_step, loop.episodes_done)
            ):
                preference_round()

            # --- SAC updates: updates_per_step per collected transition
            if (
                loop.global_step >= cfg.learning_starts
                and len(eb) + len(b) >= cfg.batch_size
                and (pref is None or pref.ready)
            ):
                loop.update_credit += int(live.sum()) * cfg.updates_per_step
                n_updates = int(loop.update_credit)
                loop.update_credit -= n_updates
                for _ in range(n_updates):
                    batch, extra = reward.sample([eb, b], cfg.batch_size, loop.rng)
                    report = (agent.num_updates + 1) % cfg.log_every == 0
                    metrics = agent.update(batch, return_metrics=report)
                    if report:
                        elapsed = max(time.perf_counter() - t0, 1e-9)
                        metrics.update(extra)
                        metrics["charts/SPS"] = (loop.global_step - step0) / elapsed
                        metrics["charts/updates_per_s"] = (agent.num_updates - updates0) / elapsed
                        metrics["charts/episodes_per_s"] = (
                            loop.episodes_done - episodes0
                        ) / elapsed
                        metrics["charts/buffer_eb"] = len(eb)
                        metrics["charts/buffer_b"] = len(b)
                        logger.log_dict(metrics, loop.global_step)

            # --- evaluation (episode-scheduled) and periodic checkpoints, at the end of the
            # step: the one point where a checkpoint is taken (module docstring)
            if finished:
                before = loop.episodes_done - finished
                if _eval_due(cfg, before, loop.episodes_done):
                    evaluation()
                    loop.last_eval_episodes = loop.episodes_done
                if (
                    cfg.checkpoint_every
                    and loop.episodes_done // cfg.checkpoint_every > before // cfg.checkpoint_every
                    and loop.episodes_done < cfg.episodes
                ):
                    checkpoint()
                bar.update(
                    finished,
                    success=float(np.mean(loop.recent_success)),
                    eval_success=None if last_eval is None else last_eval["success_rate"],
                )
            if round_moved[0]:
                # the service holds what this step asked (or the judgements it closed a
                # round with): a run resumed after a kill -9 goes on from here, so what it
                # publishes next is what the killed one would have (module docstring)
                round_moved[0] = False
                if last_checkpoint_step[0] != loop.global_step:
                    checkpoint()
            if stop.signum is not None:
                stop_here()
            if (
                cfg.checkpoint_minutes
                and _clock() - last_checkpoint >= 60 * cfg.checkpoint_minutes
                and loop.episodes_done < cfg.episodes
            ):
                checkpoint()

        if pref is not None and pref.waiting and cfg.wait_for_rounds:
            bar.announce(
                "episodes done; waiting for the round still out (wait_for_rounds): "
                + pref.waiting_line(training=False)
            )
            wait_for_round()
        elif pref is not None and pref.waiting and cfg.end_wait > 0:
            # the episodes are done but pairs are out: give their raters end_wait seconds
            bar.announce(
                f"episodes done; waiting up to {cfg.end_wait:g} s for the round still out: "
                + pref.waiting_line(training=False)
            )
            until = time.monotonic() + cfg.end_wait
            while pref.waiting and time.monotonic() < until:
                if stop.signum is not None:
                    stop_here()
                time.sleep(min(cfg.poll_every, max(until - time.monotonic(), 0.0)))
                preference_round()
        if pref is not None:
            pref.finish()  # withdraw a round still waiting: the run will not read it
            if pref.labels_used >= cfg.labels:  # no round comes any more: the last policy
                for m in cfg.snapshot_labels or ():
                    if m >= pref.labels_used:
                        snapshot(m, agent.state_dict(), pref.labels_used)
        final = checkpoint()
        if stop.signum is not None:  # came during the last step's checkpoint: stop here too
            raise TrainingInterrupted(stop.signum, final)
        # End-of-run report, after the checkpoint: a resumed run truncates it (module doc).
        if cfg.eval_every and loop.last_eval_episodes != loop.episodes_done:
            evaluation()
        best_eval = None if best is None else best["eval"]
        summary = {
            "episodes": loop.episodes_done,
            "global_step": loop.global_step,
            "updates": agent.num_updates,
            "final_eval": last_eval,
            "best_eval": best_eval,
        }
        if pref is not None:
            summary["preference"] = {
                "labels_used": pref.labels_used,
                "pairs_labelled": len(pref.prefs),
                "rounds": pref.rounds,
                "last_round": {k.removeprefix("charts/"): v for k, v in pref.last_metrics.items()},
            }
            if cfg.snapshot_labels is not None:
                summary["preference"]["snapshots"] = {
                    str(m): snapshots[m] for m in sorted(snapshots)
                }
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    finally:
        bar.close()
        logger.close()
        envs.close()
    return TrainResult(
        out, loop.episodes_done, loop.global_step, agent.num_updates, last_eval, agent, best_eval
    )


def _destination(cfg: TrainConfig, reward: Reward, online_episode: int) -> Destination:
    """The buffer of an online episode's transitions (the preference loop's phases decide
    for FAPL / APL, :meth:`trainer.preference.loop.PreferenceReward.destination`)."""
    if isinstance(reward, PreferenceReward):
        return reward.destination(online_episode)
    return destination(cfg.reward, online_episode, cfg.temporary_episodes)


def _make_buffers(
    cfg: TrainConfig, spec: ObsSpec, env_config: Any
) -> tuple[ReplayBuffer, ReplayBuffer]:
    """EB of ``buffer_capacity`` rows; B sized for ``temporary_episodes`` full episodes."""
    eb = ReplayBuffer(cfg.buffer_capacity, spec.dim, 2, name="EB")
    b_rows = (
        cfg.temporary_episodes * _max_episode_steps(env_config)
        if cfg.reward == "entropy" or cfg.algo == "fapl"
        else 1
    )
    b = ReplayBuffer(max(1, min(cfg.buffer_capacity, b_rows)), spec.dim, 2, name="B")
    return eb, b


def _store(
    buf: ReplayBuffer,
    reward: Reward,
    cfg: TrainConfig,
    loop: LoopState,
    rows: list[int],
    flat: np.ndarray,
    actions: np.ndarray,
    flat_next: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    info: dict[str, np.ndarray],
) -> None:
    """Add world ``rows``' transitions of this step to ``buf``, labelled if the reward labels."""
    idx = np.asarray(rows)
    events = {
        "collision": info["collision"][idx],
        "goal": info["goal"][idx],
        "min_distance": info["min_distance"][idx],
        "terminated": terminated[idx],
        "truncated": truncated[idx],
        "source": np.array(
            [_destination(cfg, reward, int(loop.ep_index[i])).source for i in idx], np.int8
        ),
        "episode": loop.episode_offset + loop.ep_index[idx],
        "step": loop.ep_length[idx],
    }
    labels = reward.label(flat[idx], actions[idx], flat_next[idx], **events)
    buf.add(flat[idx], actions[idx], flat_next[idx], rewards=labels, **events)
