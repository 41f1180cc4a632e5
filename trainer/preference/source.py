"""Where judgements come from: the interface the preference loop reads them through.

A :class:`JudgementSource` is asked to have pairs judged (:meth:`~JudgementSource.request`)
and is polled for the judgements given since the last poll (:meth:`~JudgementSource.poll`).
Its position in the stream of judgements -- the cursor, and whatever else it needs to go on
where it stopped -- is :meth:`~JudgementSource.state_dict`; a fresh source that loads it
(:meth:`~JudgementSource.load_state_dict`) continues exactly there, so a training run that
checkpoints the state and resumes neither misses nor repeats a judgement. The in-process
synthetic source (:class:`trainer.preference.synthetic.SyntheticSource`) implements it now;
the labelling service's database source implements the same interface, so the loop does not
change when people label.

Label convention: ``Judgement.preference = P(A > B)`` with A = ``Pair.segment_a``: 1.0 for
(1, 0), 0.0 for (0, 1), 0.5 for (0.5, 0.5); ``None`` is a skip ("cannot tell"), which
carries no label but does answer the request.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

__all__ = ["Pair", "Judgement", "JudgementSource"]


@dataclass(frozen=True)
class Pair:
    """A query: two segments by id, in the order the preference refers to.

    ``key`` names the pair (unique within a run); a gold pair has a known answer
    ``gold_preference`` (P(A > B)) used to measure raters' reliability.
    """

    key: str
    segment_a: str
    segment_b: str
    is_gold: bool = False
    gold_preference: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.key, str) or not self.key:
            raise ValueError(f"pair key must be a non-empty string, got {self.key!r}")
        if self.segment_a == self.segment_b:
            raise ValueError(f"pair {self.key!r} compares segment {self.segment_a!r} with itself")
        if self.is_gold != (self.gold_preference is not None):
            raise ValueError(f"pair {self.key!r}: a gold pair needs a gold_preference, others none")
        if self.gold_preference is not None and self.gold_preference not in (0.0, 0.5, 1.0):
            raise ValueError(f"gold_preference must be 0, 0.5 or 1, got {self.gold_preference!r}")


@dataclass(frozen=True)
class Judgement:
    """One rater's answer to one pair. ``id`` increases along the source's stream (the
    cursor is the last id seen); ``preference`` P(A > B) in {1, 0.5, 0}, or None (skip)."""

    id: int
    pair: str
    rater: str
    preference: float | None

    def __post_init__(self) -> None:
        if self.preference is not None and self.preference not in (0.0, 0.5, 1.0):
            raise ValueError(f"preference must be 0, 0.5, 1 or None, got {self.preference!r}")


@runtime_checkable
class JudgementSource(Protocol):
    """Judgements of requested pairs, read incrementally and resumably (module docstring)."""

    def request(self, pairs: Sequence[Pair]) -> None:
        """Ask for ``pairs`` to be judged (each by as many raters as the source uses)."""
        ...

    def poll(self) -> list[Judgement]:
        """The judgements given since the last poll (or since the loaded cursor), id order."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue the stream where it is now (JSON-able)."""
        ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue from ``state`` (from :meth:`state_dict` of a source set up alike)."""
        ...
