"""A value-network baseline acting by one-step look-ahead, as an evaluation policy.

:class:`ValuePolicy` implements :class:`envsim.evaluate.EvalPolicy` (``start(slot, case)``
and ``__call__(obs, state) -> (B, 2)``): for every world it evaluates the 81 actions with
:class:`trainer.baselines.lookahead.Lookahead` (the humans' next states once per step,
batched; or, with ``query_env=False``, its own constant-velocity prediction of the
humans it observes, with the fixed radius) and takes ``argmax_a r(s, a) + gamma_bar * V(s'_a)`` (no bootstrap where the step
ends the episode), with CrowdNav's per-step discount ``gamma_bar = gamma ** (dt * v_pref)``.
With ``epsilon > 0`` it explores like CrowdNav: a uniformly random action of the 81 with
probability epsilon (its own generator, seeded). It keeps, per world, the last observed
human positions to estimate velocities (:mod:`trainer.baselines.observe`); the estimate
for each look-ahead state uses the current observation as "previous", exactly as the
next step would.

Checkpoints (:func:`save` / :func:`load`): one ``torch.save`` dict with ``kind`` =
"fapl-baseline", the network name, ``gamma`` and the state dict; a model-predictive one
(``rgl-mp``) also its state predictor's state dict and its ``planning`` (depth, width),
loaded as a :class:`trainer.baselines.planning.PlanningPolicy`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from envsim.scenarios import CrowdNavConfig, FaplConfig
from envsim.state import FullState
from trainer.baselines.lookahead import Lookahead, Prediction
from trainer.baselines.networks import make
from trainer.baselines.observe import HUMAN_RADIUS, human_state, robot_state

__all__ = ["ValuePolicy", "save", "load", "CHECKPOINT_KIND"]

CHECKPOINT_KIND = "fapl-baseline"


class ValuePolicy:
    """Greedy (or epsilon-greedy) one-step look-ahead on a value network."""

    def __init__(
        self,
        net: torch.nn.Module,
        cfg: FaplConfig | CrowdNavConfig,
        *,
        gamma: float = 0.9,
        epsilon: float = 0.0,
        seed: int = 0,
        query_env: bool = True,
    ) -> None:
        self.net = net
        self.query_env = bool(query_env)
        self.cfg = cfg
        self.gamma = float(gamma)
        self.epsilon = float(epsilon)
        self.dt = float(cfg.time_step)
        self.lookahead = Lookahead(cfg)
        self._rng = np.random.default_rng(seed)
        self._prev_h: np.ndarray | None = None
        self._prev_m: np.ndarray | None = None
        self.last_state: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _ensure(self, b: int, n: int) -> None:
        if self._prev_h is None or self._prev_h.shape[:2] != (b, n):
            self._prev_h = np.zeros((b, n, 4), dtype=np.float32)
            self._prev_m = np.zeros((b, n), dtype=np.int8)

    def start(self, slot: int, case: int = -1) -> None:
        """World ``slot`` begins an episode: nobody is tracked yet."""
        if self._prev_m is not None and slot < len(self._prev_m):
            self._prev_m[slot] = 0

    def reset(self, mask: np.ndarray) -> None:
        """Forget the tracks of the worlds where ``mask`` (B,) is True."""
        if self._prev_m is not None:
            self._prev_m[np.asarray(mask, dtype=bool)] = 0

    def observed(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The current observed state (robot (B, 9), humans (B, N, 5), mask (B, N) bool)."""
        b, n = obs["mask"].shape
        self._ensure(b, n)
        h = human_state(obs["humans"], obs["mask"], self._prev_h, self._prev_m, self.dt)
        return robot_state(obs["robot"]), h, obs["mask"] != 0

    @torch.no_grad()
    def values(self, robot: np.ndarray, humans: np.ndarray, mask: np.ndarray) -> np.ndarray:
        self.net.eval()
        v = self.net(torch.from_numpy(robot), torch.from_numpy(humans), torch.from_numpy(mask))
        return v.numpy().astype(np.float64)

    def action_values(
        self, obs: dict[str, np.ndarray], state: FullState
    ) -> tuple[np.ndarray, np.ndarray]:
        """(actions (B, K, 2), their look-ahead values (B, K))."""
        prediction = None
        if not self.query_env:
            _, hs, seen = self.observed(obs)
            h = np.asarray(obs["humans"], dtype=np.float64)
            prediction = Prediction(
                position=h[..., :2],
                velocity=hs[..., 2:4].astype(np.float64),
                heading=np.arctan2(h[..., 3], h[..., 2]),
                radius=np.full(seen.shape, HUMAN_RADIUS),
                present=seen,
            )
        look = self.lookahead(state, humans=prediction)
        b, k = look.reward.shape
        n = look.mask.shape[-1]
        cur_h = np.asarray(obs["humans"], dtype=np.float32)[:, None]
        cur_m = np.asarray(obs["mask"])[:, None]
        hs = human_state(look.obs_humans, look.mask, cur_h, cur_m, self.dt)
        rs = robot_state(look.obs_robot)
        v = self.values(
            rs.reshape(b * k, -1), hs.reshape(b * k, n, 5), (look.mask != 0).reshape(b * k, n)
        ).reshape(b, k)
        discount = self.gamma ** (self.dt * state.robot.v_pref)
        q = look.reward + discount[:, None] * v * ~look.done
        return look.actions, q

    def __call__(self, obs: dict[str, np.ndarray], state: FullState) -> np.ndarray:
        self.last_state = self.observed(obs)
        actions, q = self.action_values(obs, state)
        b, k = q.shape
        best = np.argmax(q, axis=1)
        if self.epsilon > 0:
            explore = self._rng.random(b) < self.epsilon
            best = np.where(explore, self._rng.integers(0, k, b), best)
        self._prev_h = np.asarray(obs["humans"], dtype=np.float32).copy()
        self._prev_m = np.asarray(obs["mask"]).astype(np.int8).copy()
        return actions[np.arange(b), best].astype(np.float32)


def save(
    path: str | Path,
    name: str,
    net: torch.nn.Module,
    gamma: float,
    extra: dict | None = None,
    query_env: bool = True,
    predictor: torch.nn.Module | None = None,
    planning: tuple[int, int] = (1, 1),
) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "kind": CHECKPOINT_KIND,
        "model": name,
        "gamma": float(gamma),
        "query_env": bool(query_env),
        "state_dict": net.state_dict(),
        "extra": extra or {},
    }
    if predictor is not None:
        payload["predictor_state_dict"] = predictor.state_dict()
        payload["planning"] = [int(planning[0]), int(planning[1])]
    tmp = p.with_name(p.name + ".part")
    torch.save(payload, tmp)
    tmp.replace(p)


def load_network(path: str | Path) -> tuple[str, torch.nn.Module, dict[str, Any]]:
    saved = torch.load(Path(path), map_location="cpu", weights_only=False)
    if not isinstance(saved, dict) or saved.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path} is not a baseline checkpoint")
    net = make(saved["model"])
    net.load_state_dict(saved["state_dict"])
    net.eval()
    return saved["model"], net, saved


def load(
    path: str | Path,
    cfg: FaplConfig | CrowdNavConfig,
    seed: int = 0,
    query_env: bool | None = None,
) -> ValuePolicy:
    """The greedy :class:`ValuePolicy` of a saved baseline, for scenario config ``cfg``
    (``query_env``: None = as it was trained); a model-predictive one's
    :class:`~trainer.baselines.planning.PlanningPolicy` (its depth and width as trained)."""
    _, net, saved = load_network(path)
    if "predictor_state_dict" in saved:
        from trainer.baselines.networks import StatePredictor
        from trainer.baselines.planning import PlanningPolicy

        if query_env:
            raise ValueError(f"{path}: a model-predictive baseline has no query_env mode")
        predictor = StatePredictor()
        predictor.load_state_dict(saved["predictor_state_dict"])
        predictor.eval()
        depth, width = saved["planning"]
        return PlanningPolicy(
            net, predictor, cfg, depth=depth, width=width, gamma=saved["gamma"], seed=seed
        )
    q = saved.get("query_env", True) if query_env is None else query_env
    return ValuePolicy(net, cfg, gamma=saved["gamma"], seed=seed, query_env=q)
