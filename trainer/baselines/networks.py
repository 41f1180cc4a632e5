"""The value networks of CADRL, SARL and RGL, on masked, variable numbers of humans.

Every network maps an *observed state* to a value (B,):

- ``robot`` (B, 9): ``px, py, vx, vy, radius, gx, gy, v_pref, heading`` (world frame);
- ``humans`` (B, N, 5): ``px, py, vx, vy, radius`` (world frame; velocities estimated and
  radius fixed by :mod:`trainer.baselines.observe`);
- ``mask`` (B, N) bool: the human is observed (inside the field of view).

and first turns it into CrowdNav's rotated joint state (``rotate`` in its
``cadrl.py``): a frame centred on the robot with x towards its goal, the robot as
``dg, v_pref, theta, radius, vx, vy`` (6; theta = heading relative to the goal direction,
wrapped to (-pi, pi]) and each human as ``px, py, vx, vy, radius, da, radius_sum`` (7;
da = centre distance to the robot). Architectures as the original code builds them:

- :class:`CADRL` (vita-epfl/CrowdNav ``cadrl.py``): MLP 13 -> 150 -> 100 -> 100 -> 1 on
  one robot-human pair; with several humans the value is the minimum over the observed
  humans (CrowdNav's multi-human CADRL takes the min of the pairwise values). With no
  human observed the pair is formed with a phantom human 10 m behind the robot, at rest.
- :class:`SARL` (``sarl.py``): mlp1 13 -> 150 -> 100 (ReLU after the last layer), mlp2
  100 -> 100 -> 50, attention on [mlp1 output, masked mean of mlp1 outputs] 200 -> 100 ->
  100 -> 1, softmax over the observed humans, the weighted sum of mlp2 outputs
  concatenated with the robot's 6 features into mlp3 56 -> 150 -> 100 -> 100 -> 1. No
  human observed: the pooled feature is zero.
- :class:`RGL` (ChanganVR/RelationalGraphLearning ``graph_model.py`` + ``value_estimator``):
  robot node embedding MLP 6 -> 64 -> 32, human node embedding 5 -> 64 -> 32 (rotated
  ``px, py, vx, vy, radius``), embedded-Gaussian similarity ``A = softmax(X W_a X^T)``
  over the nodes (masked humans excluded as neighbours), two graph layers
  ``H_{l+1} = relu(A H_l W_l) + H_l`` (skip connections), value head on the robot node
  32 -> 100 -> 100 -> 1.
- :class:`StatePredictor` (RGL's ``state_predictor.py``, the model-predictive variant
  ``rgl-mp``): its own relational graph (RGL's ``share_graph_model = False``) and a
  motion head 32 -> 64 -> 2 on each human node predicting the human's next velocity
  estimate, in the rotated frame, as a residual on the current estimate; the next
  position follows as ``p + dt * v_next`` (the tracker's velocity is the displacement
  over dt, so a separate position output would only be able to disagree with it).
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = [
    "ROBOT_STATE",
    "HUMAN_STATE",
    "rotate",
    "CADRL",
    "SARL",
    "RGL",
    "StatePredictor",
    "NETWORKS",
    "MODELS",
    "PLANNING",
    "make",
]

ROBOT_STATE = 9
HUMAN_STATE = 5


def mlp(dims: list[int], last_relu: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_relu:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def rotate(robot: torch.Tensor, humans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """CrowdNav's rotated joint state: robot (B, 6), humans (B, N, 7)."""
    px, py, vx, vy, rr, gx, gy, vp, hd = robot.unbind(-1)
    dx, dy = gx - px, gy - py
    rot = torch.atan2(dy, dx)
    c, s = torch.cos(rot), torch.sin(rot)
    dg = torch.sqrt(dx * dx + dy * dy)
    theta = torch.atan2(torch.sin(hd - rot), torch.cos(hd - rot))
    self_state = torch.stack([dg, vp, theta, rr, vx * c + vy * s, -vx * s + vy * c], dim=-1)
    c1, s1 = c[:, None], s[:, None]
    hx = humans[..., 0] - px[:, None]
    hy = humans[..., 1] - py[:, None]
    hvx, hvy, hr = humans[..., 2], humans[..., 3], humans[..., 4]
    human_state = torch.stack(
        [
            hx * c1 + hy * s1,
            -hx * s1 + hy * c1,
            hvx * c1 + hvy * s1,
            -hvx * s1 + hvy * c1,
            hr,
            torch.sqrt(hx * hx + hy * hy),
            hr + rr[:, None],
        ],
        dim=-1,
    )
    return self_state, human_state


class CADRL(nn.Module):
    name = "cadrl"

    def __init__(self) -> None:
        super().__init__()
        self.value = mlp([13, 150, 100, 100, 1])

    def forward(
        self, robot: torch.Tensor, humans: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        self_state, human_state = rotate(robot, humans)
        b, n = mask.shape
        phantom = torch.zeros(b, 1, 7, dtype=human_state.dtype)
        phantom[..., 0] = -10.0
        phantom[..., 4] = 0.3
        phantom[..., 5] = 10.0
        phantom[..., 6] = 0.3 + self_state[:, None, 3]
        none = ~mask.any(dim=1)
        pairs = torch.cat(
            [self_state[:, None].expand(b, n + 1, 6), torch.cat([human_state, phantom], 1)], -1
        )
        v = self.value(pairs).squeeze(-1)  # (B, N + 1)
        valid = torch.cat([mask, none[:, None]], dim=1)
        return v.masked_fill(~valid, math.inf).min(dim=1).values


class SARL(nn.Module):
    name = "sarl"

    def __init__(self) -> None:
        super().__init__()
        self.mlp1 = mlp([13, 150, 100], last_relu=True)
        self.mlp2 = mlp([100, 100, 50])
        self.attention = mlp([200, 100, 100, 1])
        self.mlp3 = mlp([50 + 6, 150, 100, 100, 1])

    def forward(
        self, robot: torch.Tensor, humans: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        self_state, human_state = rotate(robot, humans)
        b, n = mask.shape
        x = torch.cat([self_state[:, None].expand(b, n, 6), human_state], -1)
        h1 = self.mlp1(x)  # (B, N, 100)
        m = mask.to(h1.dtype)[..., None]
        count = m.sum(1).clamp(min=1.0)
        global_state = (h1 * m).sum(1) / count  # masked mean
        scores = self.attention(torch.cat([h1, global_state[:, None].expand_as(h1)], -1)).squeeze(
            -1
        )
        scores = scores.masked_fill(~mask, -math.inf)
        any_h = mask.any(dim=1, keepdim=True)
        weights = torch.softmax(torch.where(any_h, scores, torch.zeros_like(scores)), dim=1)
        weights = weights * any_h.to(weights.dtype)
        self.last_weights = weights.detach()
        pooled = (weights[..., None] * self.mlp2(h1)).sum(1)  # (B, 50)
        return self.mlp3(torch.cat([self_state, pooled], -1)).squeeze(-1)


class RelationalGraph(nn.Module):
    """RGL's graph model: node embeddings, embedded-Gaussian similarity, two graph layers
    with skip connections; :meth:`embed` gives every node's final feature."""

    def __init__(self, x_dim: int = 32, num_layer: int = 2) -> None:
        super().__init__()
        self.w_r = mlp([6, 64, x_dim], last_relu=True)
        self.w_h = mlp([5, 64, x_dim], last_relu=True)
        self.w_a = nn.Parameter(torch.randn(x_dim, x_dim) / math.sqrt(x_dim))
        self.w = nn.ParameterList(
            [nn.Parameter(torch.randn(x_dim, x_dim) / math.sqrt(x_dim)) for _ in range(num_layer)]
        )

    def embed(
        self, self_state: torch.Tensor, human_state: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """(B, 1 + N, x_dim): the robot node first, then the humans (rotated states in)."""
        b = mask.shape[0]
        x = torch.cat([self.w_r(self_state)[:, None], self.w_h(human_state[..., :5])], 1)
        nodes = torch.cat([torch.ones(b, 1, dtype=torch.bool), mask], 1)  # robot always
        sim = x @ self.w_a @ x.transpose(1, 2)
        sim = sim.masked_fill(~nodes[:, None, :], -math.inf)
        a = torch.softmax(sim, dim=2)
        h = x
        for w in self.w:
            h = torch.relu(a @ h @ w) + h
        return h


class RGL(RelationalGraph):
    name = "rgl"

    def __init__(self, x_dim: int = 32, num_layer: int = 2) -> None:
        super().__init__(x_dim, num_layer)
        self.value = mlp([x_dim, 100, 100, 1])

    def forward(
        self, robot: torch.Tensor, humans: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        self_state, human_state = rotate(robot, humans)
        return self.value(self.embed(self_state, human_state, mask)[:, 0]).squeeze(-1)


class StatePredictor(RelationalGraph):
    """Each human's next velocity estimate (B, N, 2), world frame, from the observed state
    (module docstring); zero for the humans not in ``mask``."""

    name = "state-predictor"

    def __init__(self, x_dim: int = 32, num_layer: int = 2) -> None:
        super().__init__(x_dim, num_layer)
        self.motion = mlp([x_dim, 64, 2])

    def forward(
        self, robot: torch.Tensor, humans: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        self_state, human_state = rotate(robot, humans)
        h = self.embed(self_state, human_state, mask)[:, 1:]
        v = human_state[..., 2:4] + self.motion(h)  # rotated frame
        rot = torch.atan2(robot[:, 6] - robot[:, 1], robot[:, 5] - robot[:, 0])
        c, s = torch.cos(rot)[:, None], torch.sin(rot)[:, None]
        world = torch.stack([v[..., 0] * c - v[..., 1] * s, v[..., 0] * s + v[..., 1] * c], -1)
        return world * mask[..., None].to(world.dtype)


NETWORKS = {"cadrl": CADRL, "sarl": SARL, "rgl": RGL}
#: The model-predictive models: name -> their value network's name (and a StatePredictor).
PLANNING = {"rgl-mp": "rgl"}
#: Every baseline model ``fapl baseline`` trains.
MODELS = (*NETWORKS, *PLANNING)


def make(name: str) -> nn.Module:
    """The value network of baseline ``name`` (RGL's for ``rgl-mp``)."""
    name = PLANNING.get(name, name)
    if name not in NETWORKS:
        raise ValueError(f"unknown baseline {name!r}; known: {sorted(MODELS)}")
    return NETWORKS[name]()
