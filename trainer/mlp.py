"""The MLP the trainer's networks share: ``n`` same-shaped MLPs stacked into one module.

SAC's twin critics (:mod:`trainer.sac`, n = 2) and the reward ensemble
(:mod:`trainer.reward_model`, n = M) are both several independent MLPs of one shape
evaluated on the same input; stacking their weights makes each layer of all of them one
``torch.baddbmm``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["StackedMLP"]


class StackedMLP(nn.Module):
    """``n`` independent MLPs of identical shape, evaluated together layer by layer.

    Weights are stored stacked, (n, in, out) and biases (n, 1, out), so each layer of all
    members is one ``baddbmm``: one kernel and one autograd node instead of n. Init as
    ``nn.Linear`` (uniform in +-1/sqrt(fan_in)).

    Input (B, in) shared by every member, or (n, B, in) one slice per member; output
    (n, B, out) (or (n, B) if ``out_dim == 1`` and ``squeeze``).
    """

    def __init__(
        self,
        n: int,
        in_dim: int,
        hidden_sizes: tuple[int, ...],
        out_dim: int,
        activation: str = "relu",
        negative_slope: float = 0.01,
    ) -> None:
        super().__init__()
        if n < 1 or in_dim < 1 or out_dim < 1:
            raise ValueError(
                f"StackedMLP needs n, in_dim, out_dim >= 1, got {n}, {in_dim}, {out_dim}"
            )
        if activation not in ("relu", "leaky_relu"):
            raise ValueError(f"activation must be 'relu' or 'leaky_relu', got {activation!r}")
        self.n = n
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.activation = activation
        self.negative_slope = float(negative_slope)
        sizes = (in_dim, *hidden_sizes, out_dim)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(torch.empty(n, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(nn.Parameter(torch.empty(n, 1, fan_out).uniform_(-bound, bound)))

    def _act(self, h: Tensor) -> Tensor:
        # In place: the matmul before needs its inputs, not its output, for backward.
        if self.activation == "relu":
            return torch.relu_(h)
        return F.leaky_relu_(h, self.negative_slope)

    def forward(self, x: Tensor, detach_params: bool = False, squeeze: bool = True) -> Tensor:
        """Evaluate all members; ``detach_params`` stops gradients into the weights only."""
        ws = list(self.weights)
        bs = list(self.biases)
        if detach_params:
            ws = [w.detach() for w in ws]
            bs = [b.detach() for b in bs]
        if x.dim() == 2:
            x = x.expand(self.n, *x.shape)
        elif x.dim() != 3 or x.shape[0] != self.n:
            raise ValueError(
                f"input must be (B, {self.in_dim}) or ({self.n}, B, {self.in_dim}), got {tuple(x.shape)}"
            )
        h = x
        last = len(ws) - 1
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = self._act(h)
        return h.squeeze(-1) if squeeze and self.out_dim == 1 else h
