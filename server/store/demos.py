"""Demonstrations in the segment store: written as ``source="expert"`` segments, read back
as :class:`envsim.demonstration.Demonstration` episodes (what the trainer's EB loads).

An episode is one segment, or several consecutive ones when it spans more than
:data:`~server.store.segment.MAX_SEGMENT_SECONDS`. String annotations in a segment's
``extra``: ``who`` (the driver), ``preset``, and ``final_state`` (the JSON of
:class:`~envsim.demonstration.FinalState`, on the episode's last segment).
"""

from __future__ import annotations

import json
import os
from typing import Any

from envsim.demonstration import Demonstration, FinalState
from envsim.record import StepRecord
from server.store.segment import MAX_SEGMENT_SECONDS, Segment

__all__ = ["demonstration_segments", "read_store"]


def demonstration_segments(demo: Demonstration) -> list[Segment]:
    """The segments that store ``demo`` (``source="expert"``, run and episode from it), split
    so that none spans more than MAX_SEGMENT_SECONDS; ids are content hashes."""
    chunks: list[list[StepRecord]] = [[]]
    for rec in demo.steps:
        chunk = chunks[-1]
        if chunk and rec.t - chunk[0].t > MAX_SEGMENT_SECONDS:
            chunks.append(chunk := [])
        chunk.append(rec)
    base = {"who": demo.who, "preset": demo.preset}
    out = []
    for k, chunk in enumerate(chunks):
        extra = dict(base)
        if k == len(chunks) - 1 and demo.final is not None:
            extra["final_state"] = json.dumps(demo.final.to_json(), separators=(",", ":"))
        out.append(
            Segment.build(chunk, run=demo.run, episode=demo.episode, source="expert", extra=extra)
        )
    return out


def read_store(
    root: str | os.PathLike[str], *, preset: str = "fapl", run: str | None = None
) -> list[Demonstration]:
    """The demonstrations of a segment store (``server.store``): its ``source="expert"``
    segments, grouped by (run, episode) and joined in step order into one episode each.

    A tele-op episode longer than a segment's limit is stored as consecutive segments; they
    must join without gaps (else ValueError naming the run and episode). Optional string
    annotations in a segment's ``extra``: ``who`` (the driver), ``preset``, and
    ``final_state`` (the JSON of :class:`FinalState`, on the episode's last segment).
    Demonstrations come sorted by (run, episode).
    """
    from server.store.store import SegmentStore

    store = SegmentStore(root)
    groups: dict[tuple[str, int], list[Any]] = {}
    for ref in store.list_segments(source="expert", run=run):
        groups.setdefault((ref.meta.run, ref.meta.episode), []).append(ref)
    out: list[Demonstration] = []
    for (run_name, episode), refs in sorted(groups.items()):
        refs.sort(key=lambda r: r.meta.start_step)
        records: list[StepRecord] = []
        for ref in refs:
            seg = store.read(ref.segment_id)
            if records and seg.records[0].step != records[-1].step + 1:
                raise ValueError(
                    f"segment store {str(root)!r}: expert segments of run {run_name!r} episode "
                    f"{episode} do not join: step {records[-1].step} is followed by "
                    f"{seg.records[0].step}"
                )
            records.extend(seg.records)
        extra = refs[-1].meta.extra
        final = None
        if "final_state" in extra:
            try:
                final = FinalState.from_json(json.loads(extra["final_state"]))
            except (json.JSONDecodeError, ValueError) as exc:
                raise ValueError(
                    f"segment {refs[-1].segment_id!r}: extra['final_state'] is not a final "
                    f"state: {exc}"
                ) from None
        out.append(
            Demonstration(
                steps=tuple(records),
                final=final,
                source="expert",
                run=run_name,
                episode=episode,
                who=extra.get("who", "unknown"),
                preset=extra.get("preset", preset),
            )
        )
    return out
