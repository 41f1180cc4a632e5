"""Fitting the reward ensemble to preferences: Bradley-Terry with soft labels (Eqs. 8-9).

The model is :class:`trainer.reward_model.RewardEnsemble` (M members r_m(s, a)), used
through its public parts only (``net``, ``output``, ``predict``). A segment's predicted
return under member m is ``R_m(sigma) = sum_t r_m(s_t, a_t)`` and the paper's preference
predictor (Eq. 8) is

    P_m[sigma_A > sigma_B] = exp R_m(A) / (exp R_m(A) + exp R_m(B)) = sigmoid(R_m(A) - R_m(B)).

:func:`bt_loss` is Eq. 9's cross-entropy with the label y = P(A > B) in [0, 1] as a soft
target, ``-(y log P + (1 - y) log(1 - P))`` averaged over pairs, so a tie (0.5) pulls the
two returns together (PEBBLE does the same), and an aggregate of several raters (any y in
[0, 1]) is a valid target too.

:class:`RewardLearner` fits the ensemble:

- **bootstrap**: every member trains on its own resample (with replacement) of the training
  labels, redrawn at each fit, which is what makes the members disagree where labels are few;
- **Adam**, learning rate 4e-4 (the paper, PEBBLE), minibatches of ``batch_size`` pairs per
  member, all members in one batched forward pass;
- **early stopping on held-out judgements**: each label is assigned once, when first seen,
  to the validation set with probability ``val_fraction`` (so a warm-started refit never
  trains on what it validated on before); after every epoch the ensemble's mean validation
  loss is measured and the weights of the best epoch are restored at the end. The guard:
  the first ``min_epochs`` epochs are never candidates (a handful of validation labels can
  make the barely trained weights look best; restoring them undid the fit in an outside
  experiment); with fewer than ``min_val`` validation labels there is no early stopping
  at all: the fit trains on every label for ``max_epochs`` epochs.
- **warm start**: :meth:`RewardLearner.fit` continues from the current weights and Adam
  state; call it after each round of new labels with all labels so far.

Everything random (bootstrap, shuffles, validation split) is drawn from the
``numpy.random.Generator`` passed in; torch's global generator is not used, so a fit is
bit-reproducible given the model's initial weights and the generator's state.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from trainer.preference.segments import input_rows, input_width
from trainer.reward import Events, RewardFn
from trainer.reward_model import RewardEnsemble

__all__ = [
    "bt_loss",
    "member_returns",
    "segment_returns",
    "FitConfig",
    "FitReport",
    "RewardLearner",
    "inputs_reward_fn",
]


def bt_loss(returns_a: Tensor, returns_b: Tensor, preference: Tensor) -> Tensor:
    """Eq. 9 with soft targets: mean over pairs of the cross-entropy between the label
    y = P(A > B) and ``sigmoid(R_A - R_B)``. Shapes broadcast (e.g. (M, P) returns, (P,)
    labels); the mean is over every element."""
    return F.binary_cross_entropy_with_logits(
        returns_a - returns_b, preference.expand_as(returns_a)
    )


def _rewards(model: RewardEnsemble, x: Tensor) -> Tensor:
    """Every member's reward of rows x, (M, ..., in) -> (M, ...); differentiable."""
    m = model.members
    lead = x.shape[1:-1]
    r = model.net(model.normalise(x.reshape(m, -1, x.shape[-1])))
    r = torch.tanh(r) if model.output == "tanh" else r
    return r.reshape(m, *lead)


def member_returns(model: RewardEnsemble, features: Tensor) -> Tensor:
    """Differentiable returns (M, B) of segments ``features`` (B, L, in) or per-member
    segments (M, B, L, in): the sum over the L steps of each member's reward."""
    if features.dim() == 3:
        features = features.expand(model.members, *features.shape)
    return _rewards(model, features).sum(dim=-1)


def segment_returns(
    model: RewardEnsemble, features: np.ndarray, *, reduce: str = "mean"
) -> np.ndarray:
    """Predicted returns of segments ``features`` (S, L, in) as float64: (S,) the members'
    mean (``reduce="mean"``, the return of the relabelled reward) or (M, S) (``"none"``).

    Computed with :meth:`RewardEnsemble.predict` over all S * L rows (the relabelling path),
    so these are the returns of exactly the rewards a relabelled buffer holds.
    """
    f = np.asarray(features, dtype=np.float32)
    if f.ndim != 3:
        raise ValueError(f"features must be (S, L, in), got shape {f.shape}")
    s, length, width = f.shape
    flat = f.reshape(s * length, width)
    d = model.obs_dim
    r = model.predict(flat[:, :d], flat[:, d:], reduce="none")  # (M, S * L)
    per = r.reshape(model.members, s, length).astype(np.float64).sum(axis=-1)
    if reduce == "none":
        return per
    if reduce != "mean":
        raise ValueError(f"reduce must be 'mean' or 'none', got {reduce!r}")
    return per.mean(axis=0)


@dataclass(frozen=True)
class FitConfig:
    """Settings of :class:`RewardLearner` (module docstring)."""

    lr: float = 4e-4
    batch_size: int = 64
    max_epochs: int = 200
    min_epochs: int = 20
    patience: int = 30
    val_fraction: float = 0.2
    min_val: int = 20
    weight_decay: float = 0.0
    normalise: bool = True

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        for name in ("batch_size", "max_epochs", "patience"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if not 0 <= self.min_epochs <= self.max_epochs:
            raise ValueError(f"min_epochs must be in 0..max_epochs, got {self.min_epochs!r}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")


@dataclass(frozen=True)
class FitReport:
    """What one :meth:`RewardLearner.fit` did. ``best_epoch`` is 1-based (the weights kept:
    after that many epochs); ``val_*`` are of the kept weights, NaN without validation."""

    labels: int
    train: int
    val: int
    epochs: int
    best_epoch: int
    train_loss: float
    val_loss: float
    val_accuracy: float
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class RewardLearner:
    """Fits a :class:`RewardEnsemble` to labelled pairs of segments (module docstring)."""

    def __init__(self, model: RewardEnsemble, config: FitConfig | None = None) -> None:
        self.model = model
        self.config = config if config is not None else FitConfig()
        c = self.config
        self.optimizer = torch.optim.Adam(model.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        self.is_val = np.zeros(0, dtype=bool)

    def state_dict(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "is_val": self.is_val.copy(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.is_val = np.asarray(state["is_val"], dtype=bool).copy()

    def _set_normalisation(self, features: np.ndarray) -> None:
        """Standardise the inputs by the rows of the first fit's labelled segments, the 0/1
        event columns too (a rare collision step becomes many standard deviations: measured
        better for every input set, docs/preference.md); columns that are (nearly) constant
        there are left as they are."""
        rows = features.reshape(-1, features.shape[-1]).astype(np.float64)
        shift, scale = rows.mean(axis=0), rows.std(axis=0)
        keep = scale < 1e-6
        shift[keep], scale[keep] = 0.0, 1.0
        self.model.set_normalisation(shift, scale)

    def _losses(self, feats: Tensor, pairs: np.ndarray, prefs: Tensor) -> tuple[float, float]:
        """Ensemble-mean BT loss and accuracy of the mean P on ``pairs`` (no gradient)."""
        with torch.no_grad():
            ra = member_returns(self.model, feats[pairs[:, 0]])
            rb = member_returns(self.model, feats[pairs[:, 1]])
            loss = float(bt_loss(ra, rb, prefs))
            p = torch.sigmoid(ra - rb).mean(dim=0)
            decided = prefs != 0.5
            if bool(decided.any()):
                acc = float(((p > 0.5) == (prefs > 0.5))[decided].float().mean())
            else:
                acc = math.nan
        return loss, acc

    def fit(
        self,
        features: np.ndarray,
        pairs: np.ndarray,
        preferences: np.ndarray,
        rng: np.random.Generator,
    ) -> FitReport:
        """Fit to all labels so far: ``pairs`` (P, 2) row indices into ``features``
        (S, L, in), ``preferences`` (P,) P(A > B) in [0, 1]. Labels must keep their order
        between calls (new ones appended): the validation split is per label, drawn once."""
        started = time.perf_counter()
        c = self.config
        pairs = np.asarray(pairs, dtype=np.int64)
        prefs_np = np.asarray(preferences, dtype=np.float32)
        n = len(pairs)
        if pairs.shape != (n, 2) or prefs_np.shape != (n,):
            raise ValueError(
                f"pairs must be (P, 2) and preferences (P,), got {pairs.shape}, {prefs_np.shape}"
            )
        if n == 0:
            raise ValueError("fit needs at least one labelled pair")
        if not ((prefs_np >= 0) & (prefs_np <= 1)).all():
            raise ValueError("preferences must be in [0, 1]")
        if len(self.is_val) > n:
            raise ValueError(f"fit got {n} labels, fewer than the {len(self.is_val)} seen before")
        new = n - len(self.is_val)
        if c.normalise and len(self.is_val) == 0:
            self._set_normalisation(np.asarray(features)[np.unique(pairs)])
        self.is_val = np.concatenate([self.is_val, rng.random(new) < c.val_fraction])
        validate = int(self.is_val.sum()) >= c.min_val
        train_idx = np.flatnonzero(~self.is_val) if validate else np.arange(n)
        val_idx = np.flatnonzero(self.is_val) if validate else np.zeros(0, dtype=np.int64)
        feats = torch.as_tensor(np.asarray(features, dtype=np.float32))
        prefs = torch.as_tensor(prefs_np)
        m = self.model.members
        n_train = len(train_idx)
        boot = train_idx[rng.integers(0, n_train, size=(m, n_train))]  # (M, n_train)
        bs = min(c.batch_size, n_train)
        best_loss, best_epoch, best_state = math.inf, 0, None
        since_best = 0
        train_loss = math.nan
        epoch = 0
        for epoch in range(1, c.max_epochs + 1):
            order = np.argsort(rng.random((m, n_train)), axis=1)
            shuffled = np.take_along_axis(boot, order, axis=1)
            total = 0.0
            for start in range(0, n_train, bs):
                idx = shuffled[:, start : start + bs]  # (M, b)
                pa, pb = pairs[idx, 0], pairs[idx, 1]
                ra = member_returns(self.model, feats[torch.as_tensor(pa)])
                rb = member_returns(self.model, feats[torch.as_tensor(pb)])
                loss = bt_loss(ra, rb, prefs[torch.as_tensor(idx)]) * m  # sum over members
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                total += loss.item() / m * idx.shape[1]
            train_loss = total / n_train
            if not validate:
                continue
            val_loss, _ = self._losses(feats, pairs[val_idx], prefs[torch.as_tensor(val_idx)])
            if epoch < c.min_epochs:
                continue
            if val_loss < best_loss:
                best_loss, best_epoch, since_best = val_loss, epoch, 0
                best_state = copy.deepcopy(self.model.state_dict())
            else:
                since_best += 1
                if since_best >= c.patience:
                    break
        if best_state is not None:
            self.model.load_state_dict(best_state)
        else:
            best_epoch = epoch
        if validate:
            val_loss, val_acc = self._losses(feats, pairs[val_idx], prefs[torch.as_tensor(val_idx)])
        else:
            val_loss, val_acc = math.nan, math.nan
        return FitReport(
            labels=n,
            train=n_train,
            val=len(val_idx),
            epochs=epoch,
            best_epoch=best_epoch,
            train_loss=train_loss,
            val_loss=val_loss,
            val_accuracy=val_acc,
            seconds=time.perf_counter() - started,
        )


def inputs_reward_fn(
    model: RewardEnsemble, inputs: str = "observation", *, precision: str = "fp32"
) -> RewardFn:
    """The relabelling reward of a model fitted on ``SegmentSet.features(inputs=inputs)``:
    each buffer row's model input is built from the row as the fit's were
    (:func:`trainer.preference.segments.input_rows`: its observation, action and events)
    before the ensemble's mean reward is predicted, so the buffers hold exactly the rewards
    the fit saw. With "observation" it is ``model.as_reward_fn()``."""
    if inputs == "observation":
        return model.as_reward_fn(precision=precision)
    input_width(inputs, 0)  # refuses unknown ones now, not mid-relabel

    def reward_fn(
        obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, events: Events
    ) -> np.ndarray:
        rows = input_rows(inputs, obs, actions, events.collision, events.goal, events.min_distance)
        return model.predict(rows, actions, precision=precision)

    return reward_fn
