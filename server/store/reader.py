"""Read segment files: list segments from the index alone, read one by a time-window seek.

:func:`read_file_index` reads only the tail of a file: the footer, the summary section
(checked against its CRC) and the segment Metadata records the summary's metadata index
points at. It never touches a chunk, so listing a store costs a few kB per file whatever
the files hold.

:func:`read_segment` seeks to the chunks whose time range overlaps the segment's block of
log times (from the summary's chunk index), decompresses only those (the writer ends a chunk
at every segment boundary), checks their CRCs and decodes the step messages back into
:class:`~envsim.record.StepRecord` objects, then checks them against the metadata.

Parsing a file's summary costs most of a segment read (its chunk index has an entry per
segment), and files are immutable once published, so :func:`read_summary` returns it as a
:class:`FileSummary` that callers keep (``SegmentStore`` holds a small LRU of them) and pass
to :func:`read_segment`; the summary is used only if the opened file is still the one it
was read from (same size, mtime and inode), otherwise the file's own summary is read.

A file is a local path, or an :class:`~server.store.objects.ObjectFile` of a store at an
fsspec URL, read through :class:`~server.store.objects.RangeFile` with the same exact-range
reads.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary

from envsim.record import StepRecord
from server.store.errors import CorruptStoreFile, StoreError
from server.store.schemas import (
    STEP_SCHEMA_NAME,
    STEP_TOPIC,
    block_window,
    is_segment_metadata_name,
    metadata_record_name,
    metadata_to_meta,
)
from server.store.segment import Segment, SegmentMeta

if TYPE_CHECKING:
    from server.store.objects import ObjectFile, RangeFile

__all__ = ["FileSummary", "SegmentRef", "read_file_index", "read_segment", "read_summary"]

_MAGIC = b"\x89MCAP0\r\n"
_FOOTER = struct.Struct("<BQQQI")  # opcode, record length, summary_start, offset_start, crc
_FOOTER_OPCODE = 0x02

# What a damaged file can make the mcap library, zstandard, json or StepRecord raise.
_DAMAGE = (McapError, struct.error, zstandard.ZstdError, ValueError, KeyError, IndexError, EOFError)


@dataclass(frozen=True)
class SegmentRef:
    """Where a segment lives: its metadata, its file and its block of log times."""

    meta: SegmentMeta
    path: Path | ObjectFile
    block: int
    block_ns: int

    @property
    def segment_id(self) -> str:
        return self.meta.segment_id

    @property
    def window(self) -> tuple[int, int]:
        """Half-open log-time window ``[start, end)`` in ns holding exactly this segment."""
        return block_window(self.block, self.block_ns)


class ExactReads(io.BufferedIOBase):
    """The file interface of :class:`ExactFile` and its remote twin
    (:class:`server.store.objects.RangeFile`): position, seeking and ``read`` on top of the
    subclass's ``_bytes(start, n)``, which returns (up to) n bytes at ``start`` exactly."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self._size = size
        self._pos = 0

    def _bytes(self, start: int, n: int) -> bytes:
        raise NotImplementedError

    @property
    def size(self) -> int:
        return self._size

    def will_read_tail(self) -> None:
        """Nothing to do here (a remote file fetches its tail in one request)."""

    def read(self, n: int | None = -1) -> bytes:
        if self.closed:
            raise ValueError("I/O operation on closed file")
        if n is None or n < 0:
            n = max(0, self._size - self._pos)
        data = self._bytes(self._pos, n)
        self._pos += len(data)
        return data

    read1 = read

    def readinto(self, b) -> int:
        data = self.read(len(b))
        b[: len(data)] = data
        return len(data)

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        if base + offset < 0:
            raise ValueError(f"negative seek position {base + offset}")
        self._pos = base + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True


class ExactFile(ExactReads):
    """A read-only file whose every ``read(n)`` is one ``pread`` of exactly n bytes.

    Python's buffered files read ahead (8 KiB at a time), so "seek to a chunk and read it"
    would also pull in bytes of the neighbouring segment, and "read the summary" would
    touch the end of the last chunk. Reading exactly what the MCAP index points at keeps
    listing and segment reads to the bytes they need. :meth:`preload` holds one region in
    memory (the file's tail: metadata records, summary, footer), so parsing the summary's
    many small records costs one system call. ``on_read(start, end)`` is told of every
    byte range read from disk (tests use it to prove which bytes a read touched).

    Not a ``RawIOBase`` on purpose: the mcap library wraps raw files in a BufferedReader.
    """

    def __init__(self, path: str | os.PathLike[str], on_read=None) -> None:
        fd = os.open(path, os.O_RDONLY)
        super().__init__(os.fstat(fd).st_size)
        self._fd = fd
        self._cache_start = 0
        self._cache = b""
        self._on_read = on_read

    def _pread(self, n: int, offset: int) -> bytes:
        parts = []
        while n > 0:
            part = os.pread(self._fd, n, offset)
            if not part:
                break
            if self._on_read is not None:
                self._on_read(offset, offset + len(part))
            parts.append(part)
            n -= len(part)
            offset += len(part)
        return b"".join(parts)

    def preload(self, start: int, end: int) -> bytes:
        """Read ``[start, end)`` in one go; later reads inside it are served from memory."""
        start, end = max(0, start), min(end, self._size)
        self._cache_start, self._cache = start, self._pread(end - start, start)
        return self._cache

    def identity(self) -> tuple[int, int, int]:
        """(size, mtime_ns, inode) of the open file: a different file has different ones."""
        st = os.fstat(self._fd)
        return (st.st_size, st.st_mtime_ns, st.st_ino)

    def _bytes(self, start: int, n: int) -> bytes:
        lo = start - self._cache_start
        if lo >= 0 and lo + n <= len(self._cache):
            return self._cache[lo : lo + n]
        return self._pread(n, start)

    def close(self) -> None:
        if not self.closed:
            os.close(self._fd)
        super().close()


def _as_file(path) -> Path | ObjectFile:
    """A store's file as given (an ObjectFile), or a local path."""
    return path if hasattr(path, "open_exact") else Path(path)


def _open_binary(path: Path | ObjectFile) -> ExactFile | RangeFile:
    """Open a segment file for reading (one handle per read: no shared seek position)."""
    if isinstance(path, Path):
        return ExactFile(path)
    return path.open_exact()


def _open_tail(stream: ExactFile | RangeFile, path: Path | ObjectFile) -> int:
    """Check the trailing magic, the footer and the summary CRC before trusting the summary
    (a truncated or overwritten tail must not be read as an index); preload the summary.
    Returns the summary's offset."""
    size = stream.size
    stream.will_read_tail()
    tail_len = _FOOTER.size + len(_MAGIC)
    if size < len(_MAGIC) + tail_len:
        raise CorruptStoreFile(path, f"only {size} bytes long, too short for an MCAP file")
    stream.seek(size - tail_len)
    tail = stream.read(tail_len)
    if tail[-len(_MAGIC) :] != _MAGIC:
        raise CorruptStoreFile(path, "no MCAP magic at the end (truncated or unfinished)")
    opcode, length, summary_start, _offset_start, crc = _FOOTER.unpack(tail[: _FOOTER.size])
    if opcode != _FOOTER_OPCODE or length != 20:
        raise CorruptStoreFile(path, "the footer record is malformed")
    if summary_start == 0:
        raise CorruptStoreFile(path, "it has no summary section, so it cannot be read by index")
    if not len(_MAGIC) < summary_start < size - tail_len:
        raise CorruptStoreFile(
            path, f"footer points at summary offset {summary_start} out of range"
        )
    data = stream.preload(summary_start, size)
    # The CRC covers the summary section and the footer up to (not including) the CRC.
    if crc != 0 and zlib.crc32(data[: -(len(_MAGIC) + 4)]) != crc:
        raise CorruptStoreFile(path, "the summary section fails its CRC check")
    stream.seek(0)
    return summary_start


def _summary(reader: SeekingReader, path: Path | ObjectFile) -> Summary:
    summary = reader.get_summary()
    if summary is None:
        raise CorruptStoreFile(path, "it has no summary section")
    topics = {ch.topic: ch for ch in summary.channels.values()}
    step = topics.get(STEP_TOPIC)
    if step is None:
        raise CorruptStoreFile(path, f"it has no {STEP_TOPIC} channel: not a segment file")
    schema = summary.schemas.get(step.schema_id)
    if schema is None or schema.name != STEP_SCHEMA_NAME or step.message_encoding != "json":
        raise CorruptStoreFile(
            path, f"channel {STEP_TOPIC} is not JSON with schema {STEP_SCHEMA_NAME!r}"
        )
    return summary


@dataclass(frozen=True)
class FileSummary:
    """A file's parsed and validated summary, and the identity of the file it came from
    (``(size, mtime_ns, inode)``, as :meth:`ExactFile.identity` gives it; a URL store's
    file: what its listing said)."""

    summary: Summary
    identity: tuple


def read_summary(path: str | os.PathLike[str] | ObjectFile) -> FileSummary:
    """The summary of one file, checked as :func:`read_segment` checks it (magic, footer,
    CRC, a JSON step channel). Raises :class:`CorruptStoreFile` naming the problem."""
    path = _as_file(path)
    with _open_binary(path) as stream:
        try:
            _open_tail(stream, path)
            summary = _summary(SeekingReader(stream, validate_crcs=True), path)
            return FileSummary(summary, stream.identity())
        except CorruptStoreFile:
            raise
        except _DAMAGE as exc:
            raise CorruptStoreFile(path, f"{type(exc).__name__}: {exc}") from exc


def read_file_index(path: str | os.PathLike[str] | ObjectFile) -> list[SegmentRef]:
    """The segments of one file, in block order, from its summary and metadata only.

    Raises :class:`CorruptStoreFile` naming the file and the problem if the file is
    truncated, unfinished, fails its summary CRC, or its metadata is malformed or
    contradicts the summary's statistics.
    """
    path = _as_file(path)
    with _open_binary(path) as stream:
        try:
            summary_start = _open_tail(stream, path)
            reader = SeekingReader(stream, validate_crcs=True)
            summary = _summary(reader, path)
            indexes = [i for i in summary.metadata_indexes if is_segment_metadata_name(i.name)]
            if indexes:
                # The writer puts the metadata records together just before the summary.
                stream.preload(min(i.offset for i in indexes), summary_start)
            refs: list[SegmentRef] = []
            for index in indexes:
                stream.seek(index.offset)
                record = next(StreamReader(stream, skip_magic=True).records)
                if not isinstance(record, Metadata) or record.name != index.name:
                    raise CorruptStoreFile(
                        path, f"metadata index entry {index.name!r} points at another record"
                    )
                try:
                    meta, block, block_ns = metadata_to_meta(record.metadata)
                    if metadata_record_name(meta.segment_id) != record.name:
                        raise ValueError(f"it holds segment {meta.segment_id!r}")
                except (ValueError, StoreError) as exc:
                    raise CorruptStoreFile(
                        path, f"metadata record {record.name!r}: {exc}"
                    ) from None
                refs.append(SegmentRef(meta=meta, path=path, block=block, block_ns=block_ns))
        except CorruptStoreFile:
            raise
        except _DAMAGE as exc:
            raise CorruptStoreFile(path, f"{type(exc).__name__}: {exc}") from exc
    refs.sort(key=lambda r: r.block)
    blocks = [r.block for r in refs]
    if len(set(blocks)) != len(blocks):
        raise CorruptStoreFile(path, f"two segments claim the same block ({blocks})")
    ids = [r.segment_id for r in refs]
    if len(set(ids)) != len(ids):
        raise CorruptStoreFile(path, "a segment id appears twice in its metadata")
    stats = summary.statistics
    step_channel = next(ch.id for ch in summary.channels.values() if ch.topic == STEP_TOPIC)
    if stats is not None:
        counted = stats.channel_message_counts.get(step_channel, 0)
        declared = sum(r.meta.length for r in refs)
        if counted != declared:
            raise CorruptStoreFile(
                path,
                f"its statistics count {counted} step messages but its segment metadata "
                f"declares {declared}",
            )
    return refs


def _step_messages(
    stream: ExactFile | RangeFile, summary: Summary, start: int, end: int
) -> list[Message]:
    """The step messages with log time in ``[start, end)``, in log-time order (ties by
    position in the file), from the chunks the summary's index says overlap the window.

    What ``SeekingReader.iter_messages(topics=[STEP_TOPIC], starting_at=start,
    ending_before=end)`` returns, but with a summary parsed earlier.
    """
    step = {ch.id for ch in summary.channels.values() if ch.topic == STEP_TOPIC}
    found: list[tuple[int, int, int, Message]] = []
    for index in summary.chunk_indexes:
        if index.message_end_time < start or index.message_start_time >= end:
            continue
        if index.message_index_offsets and not step & index.message_index_offsets.keys():
            continue  # the chunk has no step message at all
        # The whole chunk record in one read (one request on a URL store), then parsed.
        stream.preload(index.chunk_start_offset, index.chunk_start_offset + index.chunk_length)
        stream.seek(index.chunk_start_offset + 1 + 8)  # past the opcode and record length
        chunk = Chunk.read(ReadDataStream(stream))
        for k, record in enumerate(breakup_chunk(chunk, validate_crc=True)):
            if (
                isinstance(record, Message)
                and record.channel_id in step
                and start <= record.log_time < end
            ):
                found.append((record.log_time, index.chunk_start_offset, k, record))
    found.sort(key=lambda item: item[:3])
    return [item[3] for item in found]


def read_segment(ref: SegmentRef, summary: FileSummary | None = None) -> Segment:
    """Read one segment by an indexed seek to its block of log times.

    Only the chunks overlapping ``ref.window`` are read and decompressed (CRC-checked).
    ``summary``: the file's :func:`read_summary`, to skip parsing it again; ignored if the
    file is no longer the one it was read from. Raises :class:`CorruptStoreFile` if the
    messages found disagree with the metadata (wrong id, missing or extra steps, records
    that do not give the stored stats).
    """
    path = ref.path
    start, end = ref.window
    records: list[StepRecord] = []
    with _open_binary(path) as stream:
        try:
            if summary is not None and summary.identity == stream.identity():
                messages = _step_messages(stream, summary.summary, start, end)
            else:
                _open_tail(stream, path)
                reader = SeekingReader(stream, validate_crcs=True)
                messages = _step_messages(stream, _summary(reader, path), start, end)
            for message in messages:
                body = json.loads(message.data)
                k = len(records)
                if body.get("segment_id") != ref.segment_id or body.get("index") != k:
                    raise CorruptStoreFile(
                        path,
                        f"block {ref.block} holds step {body.get('index')!r} of segment "
                        f"{body.get('segment_id')!r} where step {k} of {ref.segment_id!r} "
                        f"was expected",
                    )
                records.append(StepRecord.from_json(body["record"]))
        except CorruptStoreFile:
            raise
        except _DAMAGE as exc:
            raise CorruptStoreFile(
                path, f"reading segment {ref.segment_id!r}: {type(exc).__name__}: {exc}"
            ) from exc
    if len(records) != ref.meta.length:
        raise CorruptStoreFile(
            path,
            f"segment {ref.segment_id!r} has {len(records)} step messages in block "
            f"{ref.block}, its metadata says {ref.meta.length}",
        )
    try:
        return Segment(meta=ref.meta, records=tuple(records))
    except StoreError as exc:
        raise CorruptStoreFile(path, f"records contradict their metadata: {exc}") from None
