"""Write a batch of segments to one MCAP file, atomically.

The file is written under a hidden temporary name in the destination directory
(``.<name>.<random>.tmp``), finished (summary, chunk and metadata indexes, footer), fsync'd,
read back through its index as a check, and only then linked to its final name (a hard link
fails if the name exists, so nothing is ever overwritten) and the directory fsync'd. A
reader therefore sees either no file or a complete one; a crash leaves at most a hidden
``.tmp`` file, which readers ignore.

Layout (names and numbers in :mod:`server.store.schemas`): segment ``i`` owns the log-time
block ``[i * BLOCK_NS, (i + 1) * BLOCK_NS)``; its step messages (and scene messages, unless
``scene=False``) fill zstd chunks of their own, so a time-window read of that block
decompresses only that segment; one Metadata record per segment follows the chunks.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from server.store.errors import DuplicateSegmentError, InvalidSegmentError
from server.store.scene import SCENE_SCHEMA_NAME, SCENE_TOPIC, scene_message, scene_schema_bytes
from server.store.schemas import (
    BLOCK_NS,
    FORMAT_VERSION,
    STEP_SCHEMA_NAME,
    STEP_TOPIC,
    log_time_ns,
    meta_to_metadata,
    metadata_record_name,
    step_message,
    step_schema_bytes,
)
from server.store.segment import Segment

__all__ = [
    "write_segments",
    "DEFAULT_CHUNK_SIZE",
    "LIBRARY",
    "is_segment_file_name",
    "is_temp_file_name",
]

#: Uncompressed chunk size limit, in bytes. Chunks also end at every segment boundary.
DEFAULT_CHUNK_SIZE = 1 << 20

#: The MCAP header's ``library`` field.
LIBRARY = f"fapl-segment-store/{FORMAT_VERSION}; {LIBRARY_IDENTIFIER}"


def is_segment_file_name(name: str) -> bool:
    """A published segment file of a store: ``*.mcap``, not hidden."""
    return name.endswith(".mcap") and not name.startswith(".")


def is_temp_file_name(name: str) -> bool:
    """A writer's temporary ``.<name>.<random>.tmp`` (here, or an object store's upload)."""
    return name.startswith(".") and name.endswith(".tmp")


def _check_batch(path: Path, segments: Sequence[Segment]) -> None:
    if path.suffix != ".mcap" or path.name.startswith("."):
        raise ValueError(
            f"segment file name must end in .mcap and not start with '.', got {path.name!r}"
        )
    if not path.parent.is_dir():
        raise FileNotFoundError(f"segment store directory {str(path.parent)!r} does not exist")
    if isinstance(segments, Segment) or len(segments) == 0:
        raise InvalidSegmentError("write_segments needs a non-empty sequence of Segment objects")
    seen: dict[str, int] = {}
    for i, seg in enumerate(segments):
        if not isinstance(seg, Segment):
            raise InvalidSegmentError(
                f"segments[{i}] must be a Segment (see Segment.build), got {type(seg).__name__}"
            )
        if seg.segment_id in seen:
            raise DuplicateSegmentError(
                f"segment id {seg.segment_id!r} appears twice in the batch "
                f"(positions {seen[seg.segment_id]} and {i})"
            )
        seen[seg.segment_id] = i


def _log_times(seg: Segment, block: int) -> list[int]:
    t0 = seg.records[0].t
    times = [log_time_ns(block, r.t, t0) for r in seg.records]
    for k in range(1, len(times)):
        if times[k] <= times[k - 1]:
            raise InvalidSegmentError(
                f"segment {seg.segment_id!r}: steps {k - 1} and {k} are less than 1 ns apart "
                f"(t={seg.records[k - 1].t!r}, {seg.records[k].t!r})"
            )
    return times


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_mcap(stream, segments: Sequence[Segment], *, scene: bool, chunk_size: int) -> None:
    writer = Writer(
        stream,
        chunk_size=chunk_size,
        compression=CompressionType.ZSTD,
        # No ATTACHMENT index: mcap-python would write a summary offset for an empty
        # attachment-index group, which validators flag as pointing at a missing group.
        index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
        repeat_channels=True,
        repeat_schemas=True,
        use_statistics=True,
        use_summary_offsets=True,
        enable_crcs=True,
        enable_data_crcs=True,
    )
    writer.start(profile="", library=LIBRARY)
    step_schema = writer.register_schema(STEP_SCHEMA_NAME, "jsonschema", step_schema_bytes())
    step_channel = writer.register_channel(STEP_TOPIC, "json", step_schema)
    scene_channel = None
    if scene:
        scene_schema = writer.register_schema(SCENE_SCHEMA_NAME, "jsonschema", scene_schema_bytes())
        scene_channel = writer.register_channel(SCENE_TOPIC, "json", scene_schema)
    for block, seg in enumerate(segments):
        times = _log_times(seg, block)
        for k, (record, log_time) in enumerate(zip(seg.records, times, strict=True)):
            data = step_message(seg.segment_id, k, log_time, record.to_json())
            writer.add_message(step_channel, log_time, data, log_time, sequence=k)
            if scene_channel is not None:
                data = scene_message(seg.segment_id, k, log_time, seg.records)
                writer.add_message(scene_channel, log_time, data, log_time, sequence=k)
        # End the chunk at the segment boundary: a block read then touches only its chunks.
        writer.flush()
    # Metadata after all chunks: listing reads only the file's tail (metadata + summary).
    for block, seg in enumerate(segments):
        writer.add_metadata(
            metadata_record_name(seg.segment_id), meta_to_metadata(seg.meta, block, BLOCK_NS)
        )
    writer.finish()


def write_segments(
    path: str | os.PathLike[str],
    segments: Sequence[Segment],
    *,
    scene: bool = True,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> Path:
    """Write ``segments`` (any sources, including human demonstrations) to the MCAP file
    ``path`` atomically and return its path.

    ``scene``: also write the Foxglove ``/fapl/scene`` channel. Raises
    :class:`InvalidSegmentError` / :class:`DuplicateSegmentError` for a bad batch,
    ``FileExistsError`` if ``path`` exists (files are immutable once written).
    """
    from server.store.reader import read_file_index  # the reader imports nothing from here

    path = Path(path)
    segments = list(segments) if not isinstance(segments, Segment) else segments
    _check_batch(path, segments)
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be > 0 bytes, got {chunk_size}")
    if path.exists():
        raise FileExistsError(f"segment file {str(path)!r} already exists; files are immutable")
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as stream:
            _write_mcap(stream, segments, scene=scene, chunk_size=chunk_size)
            stream.flush()
            os.fsync(stream.fileno())
        # Read our own index back before anyone else can: never publish a file we can't read.
        written = [ref.meta.segment_id for ref in read_file_index(tmp)]
        expected = [seg.segment_id for seg in segments]
        if written != expected:
            raise RuntimeError(f"segment file {tmp} lists {written}, expected {expected}")
        try:
            os.link(tmp, path)  # atomic and never overwrites: FileExistsError if taken
        except FileExistsError:
            raise FileExistsError(
                f"segment file {str(path)!r} appeared while writing; files are immutable"
            ) from None
        tmp.unlink()
        _fsync_dir(path.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return path
