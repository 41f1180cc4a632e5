"""The in-process judgement source: synthetic raters answering at once.

:class:`SyntheticSource` implements :class:`trainer.preference.source.JudgementSource` with
:class:`trainer.preference.raters.SyntheticRater`\\ s. It knows every segment's per-step
ground-truth score (``scores``: segment id -> (T,) array, from
:func:`trainer.preference.score.segment_scores`, i.e. from the rater view only). A requested
pair is judged by ``raters_per_pair`` of the raters (all by default; otherwise a uniform draw
without replacement per pair) at the next :meth:`~SyntheticSource.poll`, in request order and
rater order. Judgement ids count up from 1; the cursor is the last id handed out.

All randomness (which raters, each label's draws) comes from the generator passed in; its
state is part of :meth:`~SyntheticSource.state_dict`, so a source rebuilt with the same
scores and raters that loads the state continues the same stream bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from trainer.preference.raters import SyntheticRater
from trainer.preference.source import Judgement, Pair

__all__ = ["SyntheticSource"]


class SyntheticSource:
    """Synthetic raters as a judgement source (module docstring)."""

    def __init__(
        self,
        scores: Mapping[str, np.ndarray],
        raters: Sequence[SyntheticRater],
        rng: np.random.Generator,
        *,
        raters_per_pair: int | None = None,
    ) -> None:
        if not raters:
            raise ValueError("a synthetic source needs at least one rater")
        names = [r.name for r in raters]
        if len(set(names)) != len(names):
            raise ValueError(f"rater names must be unique, got {names}")
        k = len(raters) if raters_per_pair is None else raters_per_pair
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= len(raters):
            raise ValueError(
                f"raters_per_pair must be in 1..{len(raters)}, got {raters_per_pair!r}"
            )
        self._scores = scores
        self._raters = tuple(raters)
        self._per_pair = k
        self._rng = rng
        self._pending: list[Pair] = []
        self._cursor = 0

    @property
    def cursor(self) -> int:
        """The id of the last judgement handed out (0 before the first)."""
        return self._cursor

    def request(self, pairs: Sequence[Pair]) -> None:
        for p in pairs:
            if not isinstance(p, Pair):
                raise ValueError(f"request takes Pairs, got {type(p).__name__}")
            for seg in (p.segment_a, p.segment_b):
                if seg not in self._scores:
                    raise ValueError(f"pair {p.key!r}: no score known for segment {seg!r}")
        self._pending.extend(pairs)

    def poll(self) -> list[Judgement]:
        out: list[Judgement] = []
        n = len(self._raters)
        for p in self._pending:
            if self._per_pair == n:
                who = range(n)
            else:
                who = sorted(self._rng.choice(n, size=self._per_pair, replace=False).tolist())
            for i in who:
                rater = self._raters[i]
                pref = rater.label(self._scores[p.segment_a], self._scores[p.segment_b], self._rng)
                self._cursor += 1
                out.append(Judgement(self._cursor, p.key, rater.name, pref))
        self._pending = []
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "cursor": self._cursor,
            "pending": [asdict(p) for p in self._pending],
            "rng": self._rng.bit_generator.state,
            "raters": [r.name for r in self._raters],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        names = [r.name for r in self._raters]
        if list(state["raters"]) != names:
            raise ValueError(f"state is of raters {list(state['raters'])}, this source has {names}")
        self._rng.bit_generator.state = state["rng"]
        self._pending = [Pair(**p) for p in state["pending"]]
        self._cursor = int(state["cursor"])
