"""The learnt reward R_mu(s, a): an ensemble of M reward MLPs (the network only).

Architecture (paper, Sec. IV-A "Implementation Details": "a 3-layer neural network with 265
hidden units in each layer and the activation function of Leaky ReLUs"; 265 is a typo for
256, the width of PEBBLE's reward model which the paper follows): each member is

    [s (D), a (A)] -> Linear(D + A, 256) -> LeakyReLU -> Linear(256, 256) -> LeakyReLU
                   -> Linear(256, 256) -> LeakyReLU -> Linear(256, 1) -> tanh

i.e. "3x256" means three *hidden* layers of 256 units (as PEBBLE's ``gen_net(n_layers=3,
H=256)``), with LeakyReLU slope 0.01 and PEBBLE's tanh on the output (reward in (-1, 1)).
s is the flat observation (:mod:`trainer.obs`), a = (vx, vy) in m/s. The ensemble (M = 3 by
default, as PEBBLE) gives the disagreement used for uncertainty-based query selection; the
relabelled reward is the members' mean.

Members are stored stacked ((M, in, out) weights, :class:`trainer.mlp.StackedMLP`) so each
layer of all members is one batched matmul. :meth:`RewardEnsemble.predict` is the fast
inference path used to relabel whole buffers: cache-sized chunks (4096 rows, whose
activations stay in L2/L3; larger chunks measured slower), ``torch.inference_mode``, the
each layer as one fused linear + LeakyReLU oneDNN kernel (or, as a fallback, all members'
layer as one batched matmul), and an explicit ``precision`` option:
"fp32" (default, exact) or "bf16" (weights and activations rounded to bfloat16, float32
accumulation inside oneDNN; on the 2-core AVX512-BF16 dev machine 1M transitions took 2.5 s
instead of 4.8 s, with rewards at most 1.7e-3 from float32's; bench/trainer.py measures
both). "bf16" needs a CPU with native bfloat16 (:mod:`trainer.capability`): elsewhere it is
refused with a ``ValueError`` naming the missing flag, and ``backend="auto"`` picks oneDNN
only where :mod:`trainer.capability` found that it runs.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from trainer import capability
from trainer.mlp import StackedMLP
from trainer.reward import Events, RewardFn

__all__ = ["RewardEnsemble", "choose_backend"]


_PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


def choose_backend(backend: str, precision: str) -> str:
    """The kernels :meth:`RewardEnsemble.predict` runs for ``backend`` / ``precision``.

    "auto" is "onednn" where oneDNN's fused kernel runs here (float32 always does where
    oneDNN exists; bfloat16 only with native bf16, :mod:`trainer.capability`), else "aten".
    An explicit choice this machine cannot run raises ``ValueError`` naming what is missing.
    """
    if backend not in ("auto", "onednn", "aten"):
        raise ValueError(f"backend must be 'auto', 'onednn' or 'aten', got {backend!r}")
    if precision not in _PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(_PRECISIONS)}, got {precision!r}")
    if precision == "bf16":
        capability.require_bf16("RewardEnsemble.predict(precision='bf16')")
    if backend == "auto":
        return "onednn" if capability.capabilities().onednn else "aten"
    if backend == "onednn":
        capability.require_onednn("RewardEnsemble.predict(backend='onednn')")
    return backend


class RewardEnsemble(nn.Module):
    """M reward MLPs r_m(s, a) (see the module docstring).

    Args:
        obs_dim: flat observation length D.
        action_dim: A (2).
        members: ensemble size M.
        hidden: hidden width (256).
        layers: number of hidden layers (3).
        negative_slope: LeakyReLU slope.
        output: "tanh" (PEBBLE, rewards in (-1, 1)) or "linear".
        seed: seeds the initialisation (torch's global RNG is left untouched).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int = 2,
        members: int = 3,
        hidden: int = 256,
        layers: int = 3,
        negative_slope: float = 0.01,
        output: str = "tanh",
        seed: int = 0,
    ) -> None:
        super().__init__()
        for name, value in (
            ("obs_dim", obs_dim),
            ("action_dim", action_dim),
            ("members", members),
            ("hidden", hidden),
            ("layers", layers),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if output not in ("tanh", "linear"):
            raise ValueError(f"output must be 'tanh' or 'linear', got {output!r}")
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.members = members
        self.output = output
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = StackedMLP(
                members,
                obs_dim + action_dim,
                (hidden,) * layers,
                1,
                activation="leaky_relu",
                negative_slope=negative_slope,
            )
        # input normalisation x -> (x - shift) / scale (identity until set_normalisation)
        self.register_buffer("input_shift", torch.zeros(obs_dim + action_dim))
        self.register_buffer("input_scale", torch.ones(obs_dim + action_dim))

    def set_normalisation(self, shift: np.ndarray | Tensor, scale: np.ndarray | Tensor) -> None:
        """Inputs are read as ``(x - shift) / scale`` from now on (each (D + A,); scale > 0)."""
        width = self.obs_dim + self.action_dim
        sh = torch.as_tensor(shift, dtype=torch.float32).reshape(-1)
        sc = torch.as_tensor(scale, dtype=torch.float32).reshape(-1)
        if sh.shape != (width,) or sc.shape != (width,):
            raise ValueError(
                f"shift and scale must be ({width},), got {tuple(sh.shape)}, {tuple(sc.shape)}"
            )
        if not bool((sc > 0).all()) or not bool(
            torch.isfinite(sh).all() & torch.isfinite(sc).all()
        ):
            raise ValueError("scale must be finite and > 0, shift finite")
        self.input_shift.copy_(sh)
        self.input_scale.copy_(sc)

    def normalise(self, x: Tensor) -> Tensor:
        """Rows x (..., D + A) as the network reads them."""
        return (x - self.input_shift) / self.input_scale

    def _out(self, r: Tensor) -> Tensor:
        return torch.tanh(r) if self.output == "tanh" else r

    def forward(self, obs: Tensor, actions: Tensor) -> Tensor:
        """Differentiable rewards of every member, (M, B), for obs (B, D), actions (B, A)."""
        return self._out(self.net(self.normalise(torch.cat([obs, actions], dim=-1))))

    @torch.inference_mode()
    def predict(
        self,
        obs: np.ndarray | Tensor,
        actions: np.ndarray | Tensor,
        *,
        chunk_size: int = 4096,
        precision: str = "fp32",
        reduce: str = "mean",
        backend: str = "auto",
    ) -> np.ndarray:
        """Rewards for n transitions as float32 numpy: (n,) with ``reduce="mean"``
        (the members' mean, what relabelling stores) or (M, n) with ``reduce="none"``.

        ``precision`` "fp32" is exact (equal to ``forward`` up to float summation order);
        "bf16" trades ~2e-3 absolute error for ~2x speed (module docstring). ``backend``:
        "onednn" runs each layer as oneDNN's fused linear + LeakyReLU kernel (the CPU op
        torch.compile emits; about 1.4x faster than "aten" in float32 here, where torch's
        float32 GEMM is MKL's AVX2 path), "aten" as batched matmuls of all members;
        "auto" picks what runs here (:func:`choose_backend`); "bf16" without native bfloat16
        on this CPU, or "onednn" where it cannot run, is a ``ValueError``.
        """
        backend = choose_backend(backend, precision)
        if reduce not in ("mean", "none"):
            raise ValueError(f"reduce must be 'mean' or 'none', got {reduce!r}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        act_t = torch.as_tensor(actions, dtype=torch.float32)
        n = obs_t.shape[0]
        if obs_t.shape != (n, self.obs_dim) or act_t.shape != (n, self.action_dim):
            raise ValueError(
                f"obs and actions must be (n, {self.obs_dim}) and (n, {self.action_dim}),"
                f" got {tuple(obs_t.shape)} and {tuple(act_t.shape)}"
            )
        dtype = _PRECISIONS[precision]
        if backend == "onednn":
            out = self._predict_onednn(obs_t, act_t, chunk_size, dtype)
            out = self._out(out)
            return (out.mean(dim=0) if reduce == "mean" else out).numpy()
        m = self.members
        ws = [w.detach().to(dtype) for w in self.net.weights]
        bs = [b.detach().to(dtype) for b in self.net.biases]
        in_dim, width = ws[0].shape[1], ws[0].shape[2]
        # First layer of all members as one (n, in) x (in, M * h) GEMM: the input is shared.
        w0 = ws[0].permute(1, 0, 2).reshape(in_dim, m * width).contiguous()
        b0 = bs[0].reshape(1, m * width)
        slope = self.net.negative_slope
        shift, scale = self.input_shift.to(dtype), self.input_scale.to(dtype)
        out = torch.empty(m, n)
        x = torch.empty(min(chunk_size, max(n, 1)), in_dim, dtype=dtype)
        for start in range(0, n, chunk_size):
            stop = min(start + chunk_size, n)
            xc = x[: stop - start]
            xc[:, : self.obs_dim] = obs_t[start:stop]
            xc[:, self.obs_dim :] = act_t[start:stop]
            xc.sub_(shift).div_(scale)
            h = torch.addmm(b0, xc, w0)
            F.leaky_relu_(h, slope)
            h = h.view(stop - start, m, width).transpose(0, 1).contiguous()  # (M, c, h)
            for i in range(1, len(ws)):
                h = torch.baddbmm(bs[i], h, ws[i])
                if i < len(ws) - 1:
                    F.leaky_relu_(h, slope)
            out[:, start:stop] = h.squeeze(-1).float()
        out = self._out(out)
        result = out.mean(dim=0) if reduce == "mean" else out
        return result.numpy()

    def _predict_onednn(
        self, obs: Tensor, actions: Tensor, chunk_size: int, dtype: torch.dtype
    ) -> Tensor:
        """Pre-activation outputs (M, n) float32, member by member, fused linear+activation."""
        op = torch.ops.mkldnn._linear_pointwise
        slope = [self.net.negative_slope]
        last = len(self.net.weights) - 1
        # oneDNN's linear takes (out, in) weights, like nn.Linear.
        ws = [
            [w[j].t().contiguous().to(dtype) for w in self.net.weights] for j in range(self.members)
        ]
        bs = [
            [b[j, 0].contiguous().to(dtype) for b in self.net.biases] for j in range(self.members)
        ]
        n = obs.shape[0]
        shift, scale = self.input_shift.to(dtype), self.input_scale.to(dtype)
        out = torch.empty(self.members, n)
        x = torch.empty(min(chunk_size, max(n, 1)), self.obs_dim + self.action_dim, dtype=dtype)
        for start in range(0, n, chunk_size):
            stop = min(start + chunk_size, n)
            xc = x[: stop - start]
            xc[:, : self.obs_dim] = obs[start:stop]
            xc[:, self.obs_dim :] = actions[start:stop]
            xc.sub_(shift).div_(scale)
            for j in range(self.members):
                h = xc
                for i in range(last):
                    h = op(h, ws[j][i], bs[j][i], "leaky_relu", slope, "")
                out[j, start:stop] = op(h, ws[j][last], bs[j][last], "none", [], "")[:, 0].float()
        return out

    def as_reward_fn(self, *, precision: str = "fp32", chunk_size: int = 4096) -> RewardFn:
        """A :class:`trainer.reward.RewardFn` for ``ReplayBuffer.relabel``: r = mean_m r_m(s, a)."""
        choose_backend("auto", precision)  # refuse what cannot run now, not mid-relabel

        def reward_fn(
            obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, events: Events
        ) -> np.ndarray:
            return self.predict(obs, actions, chunk_size=chunk_size, precision=precision)

        return reward_fn
