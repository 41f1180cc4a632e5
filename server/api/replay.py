"""Stream a registered segment's steps from the MCAP segment store as JSON lines.

Two views of a step, one JSON object per line, in step order:

- ``rater`` — :class:`envsim.record.RaterStep` (``StepRecord.rater_view().to_json()``):
  what a person watching the replay sees (positions, headings, field of view, goal, the
  moments of a collision, a comfort-zone intrusion or arrival), never a reward, distance
  or outcome score. Raters only ever get this view.
- ``full`` — :class:`envsim.record.StepRecord` (``to_json()``): the trainer's whole record
  (velocities, action, reward, every event). Operators and admins get it by default.

The field of view comes from the segment's ``extra["fov"]`` annotation (radians) when it has
one, else the paper's 90 deg. The store (``server.store.SegmentStore`` over
``settings.store_dir``) is opened on first use and shared by the app's requests; its LRU
cache keeps the pairs being replayed in memory.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from typing import Literal

from fastapi.responses import StreamingResponse
from sqlalchemy import select

from envsim.record import DEFAULT_FOV
from server.api.deps import AppContext
from server.auth import Principal
from server.db.models import Segment
from server.errors import Forbidden, NotFound

View = Literal["rater", "full"]


def view_for(user: Principal, requested: View | None) -> View:
    """The view ``user`` gets: raters the rater view only, operators and admins either
    (``full`` unless they ask for ``rater``)."""
    privileged = user.has_role("operator")
    if requested == "full" and not privileged:
        raise Forbidden(
            "view=full holds the trainer's record (rewards, events it scores) and needs the "
            f"operator role; {user.name!r} is a {user.role}: use view=rater"
        )
    if requested is not None:
        return requested
    return "full" if privileged else "rater"


def _fov(extra) -> float:
    try:
        fov = float(extra.get("fov", DEFAULT_FOV))
    except ValueError:
        return DEFAULT_FOV
    return fov if 0 < fov <= 2 * math.pi and math.isfinite(fov) else DEFAULT_FOV


def stream_segment(ctx: AppContext, segment_id: str, view: View) -> StreamingResponse:
    """A JSON-lines response with the segment's steps in ``view``; 404 if not registered."""
    with ctx.db.read() as session:
        registered = session.scalar(select(Segment.id).where(Segment.id == segment_id))
    if registered is None:
        raise NotFound(f"segment {segment_id!r} is not registered")
    segment = ctx.segment_store().get(segment_id)  # SegmentNotFound is a NotFound: 404
    records = segment.records
    fov = _fov(segment.meta.extra)

    def lines() -> Iterator[bytes]:
        for record in records:
            obj = record.to_json() if view == "full" else record.rater_view(fov).to_json()
            yield json.dumps(obj, separators=(",", ":")).encode() + b"\n"

    return StreamingResponse(
        lines(),
        media_type="application/x-ndjson",
        headers={"X-Segment-Length": str(len(records)), "X-Segment-View": view},
    )
