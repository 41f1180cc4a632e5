"""Route for tele-op demonstrations: a person drove the robot (the web UI's tele-op mode);
the episode is stored as expert experience, the EB demonstrations the trainer loads.

``POST /api/v1/demonstrations`` takes one episode in the JSON form of
:meth:`envsim.demonstration.Demonstration.to_json` (steps as full ``StepRecord`` JSON, the
final state, the preset), writes it to the segment store as ``source="expert"`` segments
(:func:`server.store.demos.demonstration_segments`) and registers them. The server, not the
client, says who drove (the caller's account name) and names the run
``teleop-<rater id>-<content hash>`` (episode 0), so two uploads never collide and sending
the same episode again (a retried upload) stores nothing new.
"""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Any

from fastapi import APIRouter, Response
from pydantic import BaseModel, Field

from envsim.demonstration import Demonstration
from server import registry
from server.api import respond, schemas
from server.api.deps import Ctx, RaterUser, StrictRoute
from server.api.errors import ERROR_RESPONSES
from server.errors import InvalidInput
from server.store.demos import demonstration_segments
from server.store.errors import DuplicateSegmentError

router = APIRouter(tags=["rater"], responses=ERROR_RESPONSES, route_class=StrictRoute)

MAX_DEMO_STEPS = 4000  # 1000 s at the paper's 0.25 s step: far beyond any time limit


class DemonstrationIn(schemas.Request):
    steps: Annotated[list[dict[str, Any]], Field(min_length=1, max_length=MAX_DEMO_STEPS)] = Field(
        description="the episode's step records in order (StepRecord JSON)"
    )
    final: dict[str, Any] | None = Field(
        default=None, description="robot and humans after the last step (FinalState JSON)"
    )
    preset: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")] = (
        "fapl"
    )


class DemonstrationOut(BaseModel):
    run: str = Field(description="the run the episode is stored under (episode 0)")
    segments: list[str] = Field(description="ids of the expert segments that hold it")
    steps: int
    outcome: str | None = Field(description="success, collision, timeout or null (cut short)")
    created: bool = Field(description="false if this episode was stored before (a retry)")


@router.post(
    "/demonstrations",
    response_model=DemonstrationOut,
    status_code=201,
    responses={200: {"model": DemonstrationOut, "description": "stored before: nothing new"}},
)
def store_demonstration(body: DemonstrationIn, user: RaterUser, ctx: Ctx):
    """Store a tele-op episode you drove as an expert demonstration (segment store,
    source expert), for the trainer's EB buffer."""
    payload = body.model_dump()
    digest = hashlib.sha256(
        json.dumps([user.id, payload], sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()[:16]
    run = f"teleop-{user.id}-{digest}"
    try:
        demo = Demonstration.from_json(
            {**payload, "source": "expert", "run": run, "episode": 0, "who": user.name}
        )
        segments = demonstration_segments(demo)
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        # TypeError and friends: a field of the wrong JSON type (a list for an object...).
        raise InvalidInput(f"not a demonstration: {type(exc).__name__}: {exc}") from None
    store = ctx.segment_store()
    created = True
    try:
        path = store.write_segments(segments, name=f"{run}.mcap")
        store_file = path.name
    except DuplicateSegmentError:
        created = False  # the same episode again: it is in the store already
        store_file = store.locate(segments[0].segment_id).path.name
    specs = [
        registry.SegmentSpec(
            id=s.segment_id,
            episode=s.meta.episode,
            source="expert",
            start_step=s.meta.start_step,
            length=s.meta.length,
            store_file=store_file,
        )
        for s in segments
    ]
    now = ctx.clock()
    out = DemonstrationOut(
        run=run,
        segments=[s.segment_id for s in segments],
        steps=len(demo),
        outcome=demo.outcome,
        created=created,
    )

    def register(session) -> Response:  # the answer is built inside the write
        registry.register_segments(session, specs, actor_id=user.id, now=now)
        return respond.encode(out, 201 if created else 200)

    return ctx.db.run_write(register)
