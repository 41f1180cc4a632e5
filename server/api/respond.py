"""Answers of the write routes, serialised inside the transaction that writes.

A write route builds its answer with :func:`encode` *inside* the job it hands to
``Database.run_write`` / ``run_write_async``: the job returns the finished response, body
bytes and all. If building it fails (an unserialisable value, a bug), the job fails, its
savepoint is rolled back and nothing is committed, so no route can commit a write and then
fail to answer (which would leave the client unsure whether it happened and, for the job
queue, a claimed job its worker never heard of). ``tests/server/test_write_answers.py``
forces a failure here on every write route and checks that nothing was written.
"""

from __future__ import annotations

from pydantic import BaseModel
from starlette.responses import Response

JSON = "application/json"


def encode(model: BaseModel, status_code: int = 200) -> Response:
    """The model as a JSON response, serialised now (pydantic-core, one call).

    Returned instead of the model, FastAPI does not validate and encode it again after the
    handler; the route's documented ``response_model`` is the same, and so is the JSON.
    """
    return Response(model.model_dump_json(), status_code=status_code, media_type=JSON)
