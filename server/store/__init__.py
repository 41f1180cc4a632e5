"""The segment store: trajectory segments in MCAP files (``docs/segment-store.md``).

Write a batch of segments (any source: exploration, policy, temporary rollouts, expert
demonstrations) to one file atomically; list segments from the files' metadata alone;
read one segment by an indexed time-window seek; cache decoded segments for the UI.

    from server.store import Segment, SegmentStore

    store = SegmentStore("runs/store", create=True)
    seg = Segment.build(records, run="run-1", episode=3, source="exploration")
    store.write_segments([seg])
    for ref in store.list_segments(source="exploration"):
        print(ref.segment_id, ref.meta.length, ref.meta.stats.ret)
    again = store.get(seg.segment_id)          # == seg; .records, .arrays()

``SegmentStore("s3://bucket/prefix")`` (or ``file:///…``, ``memory://…``) is the same store
at an fsspec URL (:mod:`server.store.objects`).
"""

from server.store.cache import CacheInfo, LRUCache
from server.store.errors import (
    CorruptStoreFile,
    DuplicateSegmentError,
    InvalidSegmentError,
    SegmentNotFound,
    StoreError,
)
from server.store.reader import SegmentRef, read_file_index, read_segment
from server.store.schemas import (
    BLOCK_NS,
    FORMAT_VERSION,
    SCENE_TOPIC,
    SEGMENT_METADATA_NAME,
    STEP_TOPIC,
)
from server.store.segment import (
    MAX_SEGMENT_SECONDS,
    SOURCES,
    Segment,
    SegmentArrays,
    SegmentMeta,
    SegmentStats,
)
from server.store.store import SegmentStore
from server.store.writer import write_segments

__all__ = [
    "BLOCK_NS",
    "FORMAT_VERSION",
    "MAX_SEGMENT_SECONDS",
    "SCENE_TOPIC",
    "SEGMENT_METADATA_NAME",
    "SOURCES",
    "STEP_TOPIC",
    "CacheInfo",
    "CorruptStoreFile",
    "DuplicateSegmentError",
    "InvalidSegmentError",
    "LRUCache",
    "Segment",
    "SegmentArrays",
    "SegmentMeta",
    "SegmentNotFound",
    "SegmentRef",
    "SegmentStats",
    "SegmentStore",
    "StoreError",
    "read_file_index",
    "read_segment",
    "write_segments",
]
