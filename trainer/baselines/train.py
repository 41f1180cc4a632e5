"""Training CADRL, SARL and RGL as vita-epfl/CrowdNav's ``train.py`` trains them.

1. **Imitation learning**: ``il_episodes`` episodes of the ORCA robot (CrowdNav's
   ``il_policy = orca`` with ``safety_space = 0.15``, seeing every human) in the paper's
   setting; every step's *observed* state (the robot's partial observation, see
   :mod:`trainer.baselines.observe`) is stored with its discounted return
   ``sum_t' gamma_bar^(t'-t) r_t'`` (``gamma_bar = gamma ** (dt * v_pref)``, CrowdNav's
   per-step discount; r the env's reward, the paper's Eq. 1), for episodes ending in
   success or collision (CrowdNav leaves time-outs out of the memory); ``il_epochs``
   passes of MSE regression over the memory, SGD lr ``il_lr``, momentum 0.9, batches of
   ``batch_size``.
2. **Reinforcement learning**: ``rl_episodes`` episodes of the epsilon-greedy look-ahead
   policy (epsilon linear from ``epsilon_start`` to ``epsilon_end`` over
   ``epsilon_decay`` episodes, then constant). When an episode ends in success or
   collision its states are pushed with targets ``r_t + gamma_bar * V_target(s_{t+1})``
   (``r_t`` alone for the last step) computed then with the target network (CrowdNav's
   ``update_memory``); after each episode ``train_batches`` SGD batches (lr ``rl_lr``,
   momentum 0.9) from the memory of ``capacity`` (which keeps the IL samples, as
   CrowdNav's does); the target network is copied from the model every
   ``target_update_interval`` episodes.

RGL's model-predictive variant (``model = "rgl-mp"``, :mod:`trainer.baselines.planning`)
trains as RGL's ``MPRLTrainer`` does: beside the value network, its state predictor (own
graph, RGL's ``share_graph_model = False``) is fitted on every batch of the same memory
(IL and RL) with its own optimizer (the value network's SGD settings), MSE between the
predicted and the observed next velocity of each human observed at both t and t + 1 (the
tracker's estimate at t + 1, so the next position too); the RL episodes act by the tree
search of ``planning_depth`` / ``planning_width``.

Sampling runs ``num_envs`` worlds side by side (CrowdNav: one); episodes are counted as
they end, in world order, so the counts match CrowdNav's one-episode-at-a-time loop.
Everything is seeded by ``seed``: the same config gives the same network bit for bit.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envsim.policies import OrcaRobotPolicy
from envsim.vector import CrowdVectorEnv
from trainer.baselines.agent import ValuePolicy, save
from trainer.baselines.networks import MODELS, PLANNING, StatePredictor, make
from trainer.baselines.observe import human_state, robot_state
from trainer.baselines.planning import PlanningPolicy

__all__ = [
    "BaselineConfig",
    "Memory",
    "collect_il",
    "il_train",
    "value_error",
    "predictor_error",
    "train_baseline",
    "learning_curve",
]


@dataclass(frozen=True)
class BaselineConfig:
    """CrowdNav's ``train.config`` / ``policy.config`` values (their defaults here)."""

    model: str = "sarl"
    preset: str = "fapl"
    humans: int = 5
    seed: int = 0
    gamma: float = 0.9
    il_episodes: int = 3000
    il_epochs: int = 50
    il_lr: float = 0.01
    il_safety_space: float = 0.15
    rl_episodes: int = 10000
    rl_lr: float = 0.001
    train_batches: int = 100
    batch_size: int = 100
    capacity: int = 100000
    epsilon_start: float = 0.5
    epsilon_end: float = 0.1
    epsilon_decay: int = 4000
    target_update_interval: int = 50
    num_envs: int = 4
    planning_depth: int | None = None
    """rgl-mp's tree-search depth d (None: 2, the RGL paper's best); the others: 1 only."""
    planning_width: int | None = None
    """rgl-mp's tree-search width w (None: 2, the RGL paper's best); the others: 1 only."""
    query_env: bool | None = None
    """True: look ahead by querying the simulator for every human's true next state, those
    outside the field of view included (CrowdNav's query_env; privileged under partial
    observation). False: the robot's own constant-velocity prediction of the humans it
    tracks (the honest look-ahead). None: False for the ``fapl`` preset (90 deg field of
    view, the paper's setting), True for ``crowdnav`` (360 deg: what CrowdNav does)."""

    def __post_init__(self) -> None:
        planning = self.model in PLANNING
        if self.query_env is None:
            object.__setattr__(self, "query_env", self.preset == "crowdnav" and not planning)
        if planning and self.query_env is True:
            raise ValueError(f"{self.model} looks ahead by its own state predictor: no query_env")
        for name in ("planning_depth", "planning_width"):
            v = getattr(self, name)
            if v is None:
                object.__setattr__(self, name, 2 if planning else 1)
            elif isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"BaselineConfig.{name} must be an int >= 1, got {v!r}")
            elif not planning and v != 1:
                raise ValueError(f"BaselineConfig.{name}: only {sorted(PLANNING)} plan, {v}")
        if self.planning_width > 81:
            raise ValueError("BaselineConfig.planning_width must be <= 81 (the actions)")
        if not isinstance(self.query_env, bool):
            raise ValueError(f"BaselineConfig.query_env must be a bool, got {self.query_env!r}")
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {sorted(MODELS)}, got {self.model!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "bool" and not isinstance(v, bool):
                raise ValueError(f"BaselineConfig.{f.name} must be a bool, got {v!r}")
            if f.type in ("int", "float") and (
                isinstance(v, bool) or not isinstance(v, int | float)
            ):
                raise ValueError(f"BaselineConfig.{f.name} must be a number, got {v!r}")
        for name in ("il_episodes", "il_epochs", "rl_episodes", "train_batches", "epsilon_decay"):
            if getattr(self, name) < 0:
                raise ValueError(f"BaselineConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("batch_size", "capacity", "target_update_interval", "num_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"BaselineConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"BaselineConfig.gamma must be in (0, 1], got {self.gamma}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class Memory:
    """CrowdNav's ReplayMemory of (observed state, value target), a ring of ``capacity``;
    with each state the observed next velocity of its humans (``next_velocity`` (N, 2),
    ``next_mask`` (N,): observed at t and t + 1), the state predictor's target."""

    def __init__(self, capacity: int, humans: int) -> None:
        self.capacity = capacity
        self.robot = np.zeros((capacity, 9), dtype=np.float32)
        self.humans = np.zeros((capacity, humans, 5), dtype=np.float32)
        self.mask = np.zeros((capacity, humans), dtype=np.bool_)
        self.value = np.zeros(capacity, dtype=np.float32)
        self.next_velocity = np.zeros((capacity, humans, 2), dtype=np.float32)
        self.next_mask = np.zeros((capacity, humans), dtype=np.bool_)
        self.size = 0
        self._next = 0

    def push(self, robot, humans, mask, value, next_velocity=None, next_mask=None) -> None:
        for i in range(len(value)):
            j = self._next
            self.robot[j], self.humans[j], self.mask[j], self.value[j] = (
                robot[i],
                humans[i],
                mask[i],
                value[i],
            )
            if next_velocity is None:
                self.next_mask[j] = False
            else:
                self.next_velocity[j], self.next_mask[j] = next_velocity[i], next_mask[i]
            self._next = (j + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def batch(self, idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        return (
            torch.from_numpy(self.robot[idx]),
            torch.from_numpy(self.humans[idx]),
            torch.from_numpy(self.mask[idx]),
            torch.from_numpy(self.value[idx]),
        )

    def transitions(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The predictor's targets of rows ``idx``: next velocity (n, N, 2), mask (n, N)."""
        return torch.from_numpy(self.next_velocity[idx]), torch.from_numpy(self.next_mask[idx])


def transitions(humans: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One episode's observed states (T, N, 5), (T, N) -> each step's predictor targets:
    the next step's velocity estimate (T, N, 2) where the human is observed at both steps
    (the tracker's estimate is then the true displacement over dt), mask (T, N)."""
    nxt = np.zeros((*mask.shape, 2), dtype=np.float32)
    nmask = np.zeros(mask.shape, dtype=np.bool_)
    nxt[:-1] = humans[1:, :, 2:4]
    nmask[:-1] = mask[:-1] & mask[1:]
    return nxt, nmask


def _discount(cfg_env) -> float:
    return cfg_env.time_step * cfg_env.robot_v_max


def _returns(rewards: list[float], gbar: float) -> np.ndarray:
    out = np.zeros(len(rewards))
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gbar * acc
        out[t] = acc
    return out


def collect_il(
    episodes: int, cfg: BaselineConfig, *, seed: int | None = None, keep_timeouts: bool = False
) -> dict[str, np.ndarray]:
    """ORCA-robot demonstrations as observed states with their discounted returns.

    Returns ``{"robot", "humans", "mask", "value", "episode", "next_velocity",
    "next_mask"}`` arrays (one row per step; the last two: :func:`transitions`) of the
    episodes ending in success or collision (all, with ``keep_timeouts``).
    """
    seed = cfg.seed if seed is None else seed
    b = max(1, min(cfg.num_envs, episodes))
    venv = CrowdVectorEnv(b, preset=cfg.preset, humans=cfg.humans, seed=seed)
    env_cfg = venv.config
    dt = env_cfg.time_step
    gbar = cfg.gamma ** (dt * env_cfg.robot_v_max)
    orca = OrcaRobotPolicy(cfg.il_safety_space, visible_only=False)
    n = cfg.humans
    prev_h = np.zeros((b, n, 4), dtype=np.float32)
    prev_m = np.zeros((b, n), dtype=np.int8)
    traj: list[list] = [[] for _ in range(b)]
    rows: dict[str, list] = {k: [] for k in ("robot", "humans", "mask", "value", "episode")}
    done_eps = 0
    try:
        obs, _ = venv.reset()
        while done_eps < episodes:
            pending = venv.autoreset_pending
            rs = robot_state(obs["robot"])
            hs = human_state(obs["humans"], obs["mask"], prev_h, prev_m, dt)
            ms = obs["mask"] != 0
            state = venv.full_state()
            actions = orca(state)
            prev_h, prev_m = obs["humans"].copy(), obs["mask"].copy()
            prev_m[pending] = 0  # these worlds start a new episode in this step
            obs, rew, term, trunc, info = venv.step(actions)
            for i in np.flatnonzero(~pending):
                traj[i].append((rs[i], hs[i], ms[i], rew[i]))
                if term[i] or trunc[i]:
                    if done_eps < episodes and (keep_timeouts or not trunc[i]):
                        values = _returns([s[3] for s in traj[i]], gbar)
                        for (r, h, m, _), v in zip(traj[i], values, strict=True):
                            rows["robot"].append(r)
                            rows["humans"].append(h)
                            rows["mask"].append(m)
                            rows["value"].append(v)
                            rows["episode"].append(done_eps)
                    done_eps += 1
                    traj[i] = []
    finally:
        venv.close()
    if not rows["value"]:
        return {
            "robot": np.zeros((0, 9), np.float32),
            "humans": np.zeros((0, n, 5), np.float32),
            "mask": np.zeros((0, n), bool),
            "value": np.zeros(0, np.float32),
            "episode": np.zeros(0, np.int64),
            "next_velocity": np.zeros((0, n, 2), np.float32),
            "next_mask": np.zeros((0, n), bool),
        }
    data = {
        "robot": np.stack(rows["robot"]).astype(np.float32),
        "humans": np.stack(rows["humans"]).astype(np.float32),
        "mask": np.stack(rows["mask"]),
        "value": np.asarray(rows["value"], dtype=np.float32),
        "episode": np.asarray(rows["episode"], dtype=np.int64),
    }
    nxt, nmask = [], []
    for ep in np.unique(data["episode"]):  # rows of an episode are consecutive steps
        sel = data["episode"] == ep
        v, m = transitions(data["humans"][sel], data["mask"][sel])
        nxt.append(v)
        nmask.append(m)
    data["next_velocity"] = np.concatenate(nxt)
    data["next_mask"] = np.concatenate(nmask)
    return data


def value_error(net: torch.nn.Module, data: dict[str, np.ndarray]) -> float:
    """Mean squared error of ``net`` against the value targets of ``data``."""
    net.eval()
    with torch.no_grad():
        v = net(
            torch.from_numpy(data["robot"]),
            torch.from_numpy(data["humans"]),
            torch.from_numpy(data["mask"]),
        )
    return float(torch.mean((v - torch.from_numpy(data["value"])) ** 2))


def _predictor_loss(predictor, r, h, m, target, tmask) -> torch.Tensor | None:
    """MSE of the predicted next velocities over the humans observed at t and t + 1."""
    count = tmask.sum()
    if count == 0:
        return None
    err = ((predictor(r, h, m) - target) ** 2).sum(-1)
    return (err * tmask.to(err.dtype)).sum() / (2 * count)


def predictor_error(predictor: torch.nn.Module | None, data: dict[str, np.ndarray]) -> float:
    """Mean squared error of the next-velocity prediction on ``data`` (:func:`collect_il`'s
    arrays) over the humans observed at t and t + 1; ``None`` as the predictor: constant
    velocity (the one-step look-ahead's prediction)."""
    r, h, m = (torch.from_numpy(data[k]) for k in ("robot", "humans", "mask"))
    target, tmask = torch.from_numpy(data["next_velocity"]), torch.from_numpy(data["next_mask"])
    if predictor is None:
        err = ((h[..., 2:4] - target) ** 2).sum(-1)
        return float((err * tmask).sum() / (2 * tmask.sum()))
    predictor.eval()
    with torch.no_grad():
        return float(_predictor_loss(predictor, r, h, m, target, tmask))


def _step(net, predictor, memory: Memory, idx, opt, popt) -> tuple[float, float]:
    """One SGD step of the value network and (if any) of the state predictor on rows idx."""
    r, h, m, v = memory.batch(idx)
    loss = torch.mean((net(r, h, m) - v) ** 2)
    opt.zero_grad()
    loss.backward()
    opt.step()
    ploss = math.nan
    if predictor is not None:
        pl = _predictor_loss(predictor, r, h, m, *memory.transitions(idx))
        if pl is not None:
            popt.zero_grad()
            pl.backward()
            popt.step()
            ploss = pl.item()
    return loss.item(), ploss


def _mean(xs: list[float]) -> float:
    xs = [x for x in xs if not math.isnan(x)]
    return float(np.mean(xs)) if xs else math.nan


def _optimize(
    net, memory: Memory, optimizer, batches: int, batch_size: int, rng, predictor=None, popt=None
) -> float:
    net.train()
    if predictor is not None:
        predictor.train()
    losses = []
    for _ in range(batches):
        idx = rng.integers(0, memory.size, min(batch_size, memory.size))
        losses.append(_step(net, predictor, memory, idx, optimizer, popt)[0])
    return float(np.mean(losses)) if losses else math.nan


def _sgd(module: torch.nn.Module, lr: float) -> torch.optim.Optimizer:
    return torch.optim.SGD(module.parameters(), lr=lr, momentum=0.9)


def il_train(
    net, memory: Memory, cfg: BaselineConfig, rng, predictor=None, predictor_losses=None
) -> list[float]:
    """``il_epochs`` passes over the memory (shuffled batches), SGD with momentum 0.9; the
    state predictor (if any) on the same batches, its epoch losses appended to
    ``predictor_losses``."""
    opt = _sgd(net, cfg.il_lr)
    popt = None if predictor is None else _sgd(predictor, cfg.il_lr)
    losses = []
    for _ in range(cfg.il_epochs):
        perm = rng.permutation(memory.size)
        net.train()
        if predictor is not None:
            predictor.train()
        epoch, pepoch = [], []
        for s in range(0, memory.size, cfg.batch_size):
            loss, ploss = _step(net, predictor, memory, perm[s : s + cfg.batch_size], opt, popt)
            epoch.append(loss)
            pepoch.append(ploss)
        losses.append(float(np.mean(epoch)) if epoch else math.nan)
        if predictor_losses is not None:
            predictor_losses.append(_mean(pepoch))
    return losses


def train_baseline(
    cfg: BaselineConfig, out: str | Path | None = None, *, log=None
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """IL then RL (module docstring). Writes ``out/<model>.pt`` when ``out`` is given.

    Returns the network and a summary (IL losses, RL episode outcomes, wall time).
    """
    t0 = time.monotonic()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 1])
    net = make(cfg.model)
    predictor = StatePredictor() if cfg.model in PLANNING else None
    memory = Memory(cfg.capacity, cfg.humans)
    summary: dict[str, Any] = {"config": cfg.to_dict()}
    plosses: list[float] = []
    if cfg.il_episodes:
        data = collect_il(cfg.il_episodes, cfg)
        memory.push(
            data["robot"],
            data["humans"],
            data["mask"],
            data["value"],
            data["next_velocity"],
            data["next_mask"],
        )
        summary["il_samples"] = int(len(data["value"]))
        summary["il_losses"] = (
            il_train(net, memory, cfg, rng, predictor, plosses) if memory.size else []
        )
        if predictor is not None:
            summary["il_predictor_losses"] = plosses
    episodes = _rl(net, memory, cfg, rng, log, predictor) if cfg.rl_episodes else []
    summary["rl_outcomes"] = [e[0] for e in episodes]
    summary["rl_steps"] = [e[1] for e in episodes]
    summary["rl_discomfort_steps"] = [e[2] for e in episodes]
    summary["learning_curve"] = learning_curve(episodes)
    summary["wall_time_s"] = time.monotonic() - t0
    if out is not None:
        save(
            Path(out) / f"{cfg.model}.pt",
            cfg.model,
            net,
            cfg.gamma,
            {"config": cfg.to_dict()},
            query_env=cfg.query_env,
            predictor=predictor,
            planning=(cfg.planning_depth, cfg.planning_width),
        )
    return net, summary


def _rl(net, memory: Memory, cfg: BaselineConfig, rng, log, predictor=None) -> list[str]:
    b = cfg.num_envs
    venv = CrowdVectorEnv(b, preset=cfg.preset, humans=cfg.humans, seed=cfg.seed + 10_000)
    env_cfg = venv.config
    gbar = cfg.gamma ** (env_cfg.time_step * env_cfg.robot_v_max)
    target = copy.deepcopy(net)
    if predictor is None:
        policy = ValuePolicy(
            net, env_cfg, gamma=cfg.gamma, seed=cfg.seed + 1, query_env=cfg.query_env
        )
    else:
        policy = PlanningPolicy(
            net,
            predictor,
            env_cfg,
            depth=cfg.planning_depth,
            width=cfg.planning_width,
            gamma=cfg.gamma,
            seed=cfg.seed + 1,
        )
    opt = _sgd(net, cfg.rl_lr)
    popt = None if predictor is None else _sgd(predictor, cfg.rl_lr)
    traj: list[list] = [[] for _ in range(b)]
    outcomes: list[str] = []
    episodes: list[tuple[str, int, int]] = []
    discomfort = np.zeros(b, dtype=np.int64)

    def epsilon(ep: int) -> float:
        if ep < cfg.epsilon_decay:
            return (
                cfg.epsilon_start + (cfg.epsilon_end - cfg.epsilon_start) / cfg.epsilon_decay * ep
            )
        return cfg.epsilon_end

    try:
        obs, _ = venv.reset()
        while len(outcomes) < cfg.rl_episodes:
            pending = venv.autoreset_pending
            policy.epsilon = epsilon(len(outcomes))
            state = venv.full_state()
            actions = policy(obs, state)
            rs, hs, ms = policy.last_state
            obs, rew, term, trunc, info = venv.step(actions)
            policy.reset(pending)  # these worlds started a new episode in this step
            for i in np.flatnonzero(~pending):
                traj[i].append((rs[i], hs[i], ms[i], rew[i]))
                discomfort[i] += bool(info["discomfort"][i])
                if not (term[i] or trunc[i]):
                    continue
                steps, traj[i] = traj[i], []
                disc, discomfort[i] = int(discomfort[i]), 0
                if len(outcomes) >= cfg.rl_episodes:
                    continue
                outcomes.append(str(info["outcome"][i]))
                episodes.append((outcomes[-1], len(steps), disc))
                if not trunc[i]:
                    r = np.stack([s[0] for s in steps])
                    h = np.stack([s[1] for s in steps])
                    m = np.stack([s[2] for s in steps])
                    rewards = np.array([s[3] for s in steps])
                    with torch.no_grad():
                        target.eval()
                        nxt = target(
                            torch.from_numpy(r[1:]),
                            torch.from_numpy(h[1:]),
                            torch.from_numpy(m[1:]),
                        ).numpy()
                    values = rewards.copy()
                    values[:-1] += gbar * nxt
                    memory.push(r, h, m, values, *transitions(h, m))
                if memory.size:
                    _optimize(
                        net, memory, opt, cfg.train_batches, cfg.batch_size, rng, predictor, popt
                    )
                ep = len(outcomes)
                if ep % cfg.target_update_interval == 0:
                    target.load_state_dict(net.state_dict())
                if log is not None:
                    log(ep, outcomes[-1])
    finally:
        venv.close()
    return episodes


def learning_curve(
    episodes: list[tuple[str, int, int]], window: int = 500
) -> list[dict[str, float]]:
    """The paper's Fig. 4 quantities over consecutive windows of ``window`` RL episodes
    (the last window may be shorter): success rate and pooled discomfort frequency
    (discomfort steps / steps). ``episodes``: (outcome, steps, discomfort steps) each."""
    out = []
    for start in range(0, len(episodes), window):
        part = episodes[start : start + window]
        steps = sum(e[1] for e in part)
        out.append(
            {
                "episode": start + len(part),
                "episodes": len(part),
                "success_rate": sum(e[0] == "success" for e in part) / len(part),
                "discomfort_frequency": sum(e[2] for e in part) / steps if steps else 0.0,
            }
        )
    return out
