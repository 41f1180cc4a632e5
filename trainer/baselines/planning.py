"""RGL's model-predictive variant (``rgl-mp``): a learned state predictor and a d-step tree
search of width w over the 81 actions, batched over worlds, nodes and actions.

As ChanganVR/RelationalGraphLearning's ``model_predictive_rl`` policy plans (read, not
copied; its ``planning_depth`` d and ``planning_width`` w, the RGL paper's best d = 2,
w = 2, with ``do_action_clip``):

- the **state predictor** (:class:`trainer.baselines.networks.StatePredictor`) gives each
  known human's next velocity; its next position is ``p + dt * v``; the robot's next state
  follows from the action (holonomic). The reward of a step and the next observation come
  from the look-ahead kernel (:meth:`Lookahead.predicted`) on those predicted humans: the
  closest distance over the step, Eq. 1, the next field of view;
- ``score(s, a) = r(s, a) + g * V(s'_a)`` (no bootstrap where the step ends the episode),
  ``g = gamma ** (dt * v_pref)``: at every node all 81 actions are scored so, and the
  best w are expanded (RGL's ``action_clip``, ties to the lower action index);
- ``V_plan(s, 1) = V(s)`` and ``V_plan(s, d) = V(s) / d + (d - 1) / d * max over the w
  expanded a of [r(s, a) + g * V_plan(s'_a, d - 1)]`` (RGL's ``V_planning``);
- at the root the w best actions get ``r(s, a) + g * V_plan(s'_a, d)`` (RGL passes the
  full depth to the root's children, so d = 2 predicts two steps) and the rest -inf; at
  d = 1 every action keeps its one-step score: the one-step look-ahead of
  :class:`trainer.baselines.agent.ValuePolicy` with the predictor in place of constant
  velocity (``predictor=None`` is constant velocity: then d = 1 is that look-ahead exactly).

The partial observation: the humans the robot observes now are the ones it knows of
(those outside its field of view do not exist for it, as in the one-step look-ahead); the
tree carries their predicted states, those that leave the field of view along a branch
included (they still count in the reward); the value network at a node sees what the robot
would observe there (its field of view, velocities by the tracker of
:mod:`trainer.baselines.observe`, the parent node as the previous step).

Cost per step and world: ``81 * (1 + w + ... + w^(d-1))`` value evaluations and
``1 + w + ... + w^(d-1)`` predictor evaluations, each level one batched call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from envsim.scenarios import CrowdNavConfig, FaplConfig
from envsim.state import FullState
from trainer.baselines.agent import ValuePolicy
from trainer.baselines.lookahead import LookaheadResult, Prediction, action_space
from trainer.baselines.observe import HUMAN_RADIUS, human_state, robot_state

__all__ = ["Node", "PlanningPolicy"]


@dataclass(frozen=True)
class Node:
    """A batch of M search nodes (one robot state and the robot's belief of the humans).

    Robot (world frame, float64): ``position``, ``goal`` (M, 2), ``radius``, ``v_pref``,
    ``v_min``, ``time``, ``discount`` (M,); ``obs_robot`` (M, 10) the env's robot
    observation there. Humans: ``position``, ``velocity`` (M, N, 2) float64 as the robot
    believes them (observed, then predicted), ``heading`` (M, N), ``known`` (M, N) bool;
    ``obs_humans`` (M, N, 4) float32 and ``seen`` (M, N) bool: what the robot observes
    there (for the next node's velocity estimate).
    """

    position: np.ndarray
    goal: np.ndarray
    radius: np.ndarray
    v_pref: np.ndarray
    v_min: np.ndarray
    time: np.ndarray
    discount: np.ndarray
    obs_robot: np.ndarray
    h_position: np.ndarray
    h_velocity: np.ndarray
    h_heading: np.ndarray
    known: np.ndarray
    obs_humans: np.ndarray
    seen: np.ndarray

    def take(self, idx: np.ndarray) -> Node:
        return Node(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


class PlanningPolicy(ValuePolicy):
    """:class:`ValuePolicy` whose action values come from the d-step, w-wide tree search
    (module docstring) on the value network ``net`` and the state predictor ``predictor``
    (None: constant velocity)."""

    def __init__(
        self,
        net: torch.nn.Module,
        predictor: torch.nn.Module | None,
        cfg: FaplConfig | CrowdNavConfig,
        *,
        depth: int = 2,
        width: int = 2,
        gamma: float = 0.9,
        epsilon: float = 0.0,
        seed: int = 0,
    ) -> None:
        super().__init__(net, cfg, gamma=gamma, epsilon=epsilon, seed=seed, query_env=False)
        if depth < 1:
            raise ValueError(f"planning depth must be >= 1, got {depth}")
        if not 1 <= width <= len(action_space(1.0)):
            raise ValueError(f"planning width must be in 1..81, got {width}")
        self.predictor = predictor
        self.depth = int(depth)
        self.width = int(width)

    # --- the pieces ---------------------------------------------------------------------
    def root(self, obs: dict[str, np.ndarray], state: FullState) -> Node:
        """The root nodes (B): the robot as the state says, the humans it observes now."""
        _, hs, seen = self.observed(obs)
        h = np.asarray(obs["humans"], dtype=np.float64)
        r = state.robot
        return Node(
            position=np.asarray(r.position, dtype=np.float64),
            goal=np.asarray(r.goal, dtype=np.float64),
            radius=np.asarray(r.radius, dtype=np.float64),
            v_pref=np.asarray(r.v_pref, dtype=np.float64),
            v_min=np.asarray(r.v_min, dtype=np.float64),
            time=np.asarray(state.time, dtype=np.float64),
            discount=self.gamma ** (self.dt * np.asarray(r.v_pref, dtype=np.float64)),
            obs_robot=np.asarray(obs["robot"], dtype=np.float32),
            h_position=h[..., :2],
            h_velocity=hs[..., 2:4].astype(np.float64),
            h_heading=np.arctan2(h[..., 3], h[..., 2]),
            known=seen,
            obs_humans=np.asarray(obs["humans"], dtype=np.float32),
            seen=seen,
        )

    @torch.no_grad()
    def predict_velocity(self, node: Node) -> np.ndarray:
        """The predictor's next velocity (M, N, 2) of each known human (the current one
        where there is no predictor; zero for the unknown)."""
        if self.predictor is None:
            return node.h_velocity * node.known[..., None]
        self.predictor.eval()
        humans = np.zeros((*node.known.shape, 5), dtype=np.float32)
        humans[..., :2] = node.h_position
        humans[..., 2:4] = node.h_velocity
        humans[..., 4] = HUMAN_RADIUS
        humans[~node.known] = 0.0
        v = self.predictor(
            torch.from_numpy(robot_state(node.obs_robot)),
            torch.from_numpy(humans),
            torch.from_numpy(node.known),
        )
        return v.numpy().astype(np.float64)

    def expand(self, node: Node) -> tuple[LookaheadResult, np.ndarray, np.ndarray, Node]:
        """Every action from every node: (the look-ahead (M, K), the child values V (M, K),
        the scores r + g V (M, K), the children as a node batch of M * K)."""
        velocity = self.predict_velocity(node)
        actions = action_space(node.v_pref)
        look = self.lookahead.predicted(
            actions,
            (node.position, node.goal, node.radius, node.v_pref, node.v_min, node.time),
            Prediction(
                node.h_position,
                velocity,
                node.h_heading,
                np.full(node.known.shape, HUMAN_RADIUS),
                node.known,
            ),
        )
        m, k = look.reward.shape
        n = look.mask.shape[-1]
        seen = look.mask != 0
        hs = human_state(
            look.obs_humans, look.mask, node.obs_humans[:, None], node.seen[:, None], self.dt
        )
        rs = robot_state(look.obs_robot)
        v = self.values(rs.reshape(m * k, -1), hs.reshape(m * k, n, 5), seen.reshape(m * k, n))
        v = v.reshape(m, k)
        score = look.reward + node.discount[:, None] * v * ~look.done
        step = actions  # the velocity taken (clipped to v_pref as the env clips it)
        if self.cfg.clip_action:
            speed = np.linalg.norm(actions, axis=-1, keepdims=True)
            vmax = node.v_pref[:, None, None]
            step = np.where(speed > vmax, actions * (vmax / np.maximum(speed, 1e-300)), actions)

        def rep(a: np.ndarray) -> np.ndarray:
            return np.repeat(a, k, axis=0)

        child = Node(
            position=(node.position[:, None] + step * self.dt).reshape(m * k, 2),
            goal=rep(node.goal),
            radius=rep(node.radius),
            v_pref=rep(node.v_pref),
            v_min=rep(node.v_min),
            time=rep(node.time + self.dt),
            discount=rep(node.discount),
            obs_robot=look.obs_robot.reshape(m * k, -1),
            h_position=rep(node.h_position + velocity * self.dt),
            h_velocity=rep(velocity),
            h_heading=rep(node.h_heading),
            known=rep(node.known),
            obs_humans=look.obs_humans.reshape(m * k, n, 4),
            seen=seen.reshape(m * k, n),
        )
        return look, v, score, child

    def _best(self, score: np.ndarray) -> np.ndarray:
        """The w best actions per node (M, w), ties to the lower index."""
        return np.argsort(-score, axis=1, kind="stable")[:, : self.width]

    def _search(self, node: Node, depth: int) -> tuple[LookaheadResult, np.ndarray, np.ndarray]:
        """Expand ``node`` (M), keep its w best actions (M, w) and give each
        ``r + g * V_plan(child, depth)`` (M, w)."""
        look, v, score, child = self.expand(node)
        m, k = score.shape
        best = self._best(score)
        rows = np.arange(m)[:, None]
        sub = self.plan_value(child.take((rows * k + best).ravel()), v[rows, best].ravel(), depth)
        done = look.done[rows, best]
        ret = look.reward[rows, best] + node.discount[:, None] * sub.reshape(best.shape) * ~done
        return look, best, ret

    def plan_value(self, node: Node, value: np.ndarray, depth: int) -> np.ndarray:
        """RGL's V_planning(s, depth) for a batch of nodes whose V(s) is ``value`` (M,)."""
        if depth == 1:
            return value
        _, _, ret = self._search(node, depth - 1)
        return value / depth + (depth - 1) / depth * ret.max(axis=1)

    # --- acting ---------------------------------------------------------------------------
    def action_values(
        self, obs: dict[str, np.ndarray], state: FullState
    ) -> tuple[np.ndarray, np.ndarray]:
        """(actions (B, K, 2), their planned values (B, K); -inf for the actions not
        expanded at the root when depth > 1)."""
        node = self.root(obs, state)
        if self.depth == 1:
            look, _, score, _ = self.expand(node)
            return look.actions, score
        look, best, ret = self._search(node, self.depth)
        q = np.full(look.reward.shape, -np.inf)
        q[np.arange(len(best))[:, None], best] = ret
        return look.actions, q
