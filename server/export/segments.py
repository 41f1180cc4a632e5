"""A segment as the export writes it: step records -> arrays -> an Arrow struct or JSON text.

The columns (and their order) are those of :func:`segment_type`, documented in
docs/export.md; :class:`SegmentCache` converts each segment once however many judgements
show it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

from server.store.cache import LRUCache

# One entry per array column of a segment: (name, shape after T, Arrow item type name).
# The names and shapes are those of :class:`server.store.segment.SegmentArrays`.
SEGMENT_ARRAYS: tuple[tuple[str, str, str], ...] = (
    ("step", "(T,)", "int64"),
    ("t", "(T,)", "float64"),
    ("robot_position", "(T, 2)", "float64"),
    ("robot_velocity", "(T, 2)", "float64"),
    ("robot_radius", "(T,)", "float64"),
    ("robot_heading", "(T,)", "float64"),
    ("robot_goal", "(T, 2)", "float64"),
    ("robot_v_max", "(T,)", "float64"),
    ("robot_v_min", "(T,)", "float64"),
    ("human_position", "(T, N, 2)", "float64"),
    ("human_velocity", "(T, N, 2)", "float64"),
    ("human_radius", "(T, N)", "float64"),
    ("human_heading", "(T, N)", "float64"),
    ("human_visible", "(T, N)", "bool"),
    ("action", "(T, 2)", "float64"),
    ("reward", "(T,)", "float64"),
    ("collision", "(T,)", "bool"),
    ("goal", "(T,)", "bool"),
    ("timeout", "(T,)", "bool"),
    ("discomfort", "(T,)", "bool"),
    ("min_distance", "(T,)", "float64"),
)
SEGMENT_META = ("id", "run", "episode", "source", "start_step", "length", "n_humans")
STATS_FIELDS = ("ret", "collisions", "discomfort_steps", "min_distance", "success", "timeout")


def _arrow_item(name: str):
    import pyarrow as pa

    return {"int64": pa.int64(), "float64": pa.float64(), "bool": pa.bool_()}[name]


def _arrow_array_type(shape: str, item: str):
    import pyarrow as pa

    t = _arrow_item(item)
    if shape == "(T,)":
        return pa.list_(t)
    if shape == "(T, 2)":
        return pa.list_(pa.list_(t, 2))
    if shape == "(T, N)":
        return pa.list_(pa.list_(t))
    if shape == "(T, N, 2)":
        return pa.list_(pa.list_(pa.list_(t, 2)))
    raise AssertionError(shape)


def segment_type():
    """The Arrow type of a ``segment_a`` / ``segment_b`` column (a struct, see docs/export.md)."""
    import pyarrow as pa

    fields = [
        ("id", pa.string()),
        ("run", pa.string()),
        ("episode", pa.int64()),
        ("source", pa.string()),
        ("start_step", pa.int64()),
        ("length", pa.int64()),
        ("n_humans", pa.int64()),
        (
            "stats",
            pa.struct(
                [
                    ("ret", pa.float64()),
                    ("collisions", pa.int64()),
                    ("discomfort_steps", pa.int64()),
                    ("min_distance", pa.float64()),
                    ("success", pa.bool_()),
                    ("timeout", pa.bool_()),
                ]
            ),
        ),
    ]
    fields += [(name, _arrow_array_type(shape, item)) for name, shape, item in SEGMENT_ARRAYS]
    return pa.struct(fields)


def _meta_values(segment) -> dict[str, Any]:
    m = segment.meta
    return {
        "id": m.segment_id,
        "run": m.run,
        "episode": m.episode,
        "source": m.source,
        "start_step": m.start_step,
        "length": m.length,
        "n_humans": m.n_humans,
    }


def segment_to_arrow(segment):
    """A store :class:`~server.store.segment.Segment` as a length-1 Arrow StructArray of
    :func:`segment_type`, built from the numpy buffers (no per-element Python objects)."""
    import numpy as np
    import pyarrow as pa

    arrays = segment.arrays().to_dict()
    t_len, n = segment.meta.length, segment.meta.n_humans
    step_offsets = pa.array([0, t_len], pa.int32())
    human_offsets = pa.array(np.arange(t_len + 1, dtype=np.int32) * n, pa.int32())

    def column(name: str, shape: str, item: str):
        flat = pa.array(np.ascontiguousarray(arrays[name]).reshape(-1), _arrow_item(item))
        if shape.endswith(", 2)"):
            flat = pa.FixedSizeListArray.from_arrays(flat, 2)
        if ", N" in shape:
            flat = pa.ListArray.from_arrays(human_offsets, flat)
        return pa.ListArray.from_arrays(step_offsets, flat)

    typ = segment_type()
    meta = _meta_values(segment)
    st = segment.meta.stats
    children = {k: pa.array([v], typ.field(k).type) for k, v in meta.items()}
    children["stats"] = pa.array(
        [{k: getattr(st, k) for k in STATS_FIELDS}], typ.field("stats").type
    )
    for name, shape, item in SEGMENT_ARRAYS:
        children[name] = column(name, shape, item)
    return pa.StructArray.from_arrays(
        [children[f.name].cast(f.type) for f in typ], fields=list(typ)
    )


def _no_inf(x: float) -> float | None:
    return None if math.isinf(x) else x


def segment_to_json(segment) -> str:
    """The segment as JSON text with the fields (and order) of :func:`segment_type`.

    JSON has no infinity: a ``min_distance`` of +inf (no human at that step) is written as
    null, as in the step record's own JSON form.
    """
    arrays = segment.arrays().to_dict()
    st = segment.meta.stats
    obj: dict[str, Any] = _meta_values(segment)
    obj["stats"] = {k: getattr(st, k) for k in STATS_FIELDS}
    obj["stats"]["min_distance"] = _no_inf(st.min_distance)
    for name, _shape, _item in SEGMENT_ARRAYS:
        obj[name] = arrays[name].tolist()
    obj["min_distance"] = [_no_inf(x) for x in obj["min_distance"]]
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


class SegmentCache:
    """The converted forms (Arrow, JSON text) of recently exported segments, in a bounded
    :class:`~server.store.cache.LRUCache` (the store's own), keyed by (segment id, form).

    ``load(id)`` returns a store :class:`~server.store.segment.Segment`; each form is built
    from one load, at most once while it is cached.
    """

    def __init__(self, load: Callable[[str], Any], capacity: int = 512) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"cache capacity must be an int >= 1, got {capacity!r}")
        self._load = load
        self._forms: LRUCache[tuple[str, str], Any] = LRUCache(capacity)

    def arrow(self, segment_id: str):
        return self._forms.get_or_load(
            (segment_id, "arrow"), lambda: segment_to_arrow(self._load(segment_id))
        )

    def json(self, segment_id: str) -> str:
        return self._forms.get_or_load(
            (segment_id, "json"), lambda: segment_to_json(self._load(segment_id))
        )
