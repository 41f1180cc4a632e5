"""A directory of segment files: an id index over all of them, cached reads, atomic writes.

``SegmentStore(root)`` indexes every ``*.mcap`` file directly in ``root`` (hidden files and
the writer's ``.tmp`` files are ignored) from their metadata alone, maps each segment id to
its file and block, and notices new, replaced or removed files whenever it is refreshed
(listing refreshes; an unknown id triggers one refresh before giving up). Files are
immutable once written, so the index of a file is read once.

Thread-safe: the index is guarded by a lock, every read opens its own file handle, and
decoded segments sit in a bounded :class:`~server.store.cache.LRUCache` shared by all
threads (concurrent requests for one segment decode it once). A second, smaller LRU keeps
the parsed summaries of recently read files: parsing a file's summary (an index entry per
segment) cost most of a read, and a published file never changes. Both are keyed by the
file's identity (size, mtime, inode), and a file that changes or goes away is dropped from
both.

``root`` may also be an fsspec URL (``s3://bucket/prefix``, ``file:///…``, ``memory://…``):
the same store over :class:`server.store.objects.ObjectDirectory` (listing instead of
``scandir``, ranged reads, uploads published without overwriting), its files keyed by name
and what the listing says (size, ETag, mtime). A plain path is the local directory, read
with plain file operations as before.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from server.store.cache import CacheInfo, LRUCache
from server.store.errors import CorruptStoreFile, DuplicateSegmentError, SegmentNotFound
from server.store.objects import ObjectDirectory, ObjectFile, is_store_url
from server.store.reader import (
    FileSummary,
    SegmentRef,
    read_file_index,
    read_segment,
    read_summary,
)
from server.store.segment import SOURCES, Segment
from server.store.writer import is_segment_file_name, is_temp_file_name, write_segments

__all__ = ["SegmentStore"]

log = logging.getLogger(__name__)

_ON_CORRUPT = ("raise", "skip")
# A writer's temporary file untouched this long belongs to a writer that died: a batch is
# written in seconds.
STALE_TEMP_SECONDS = 3600.0


@dataclass(frozen=True)
class _FileEntry:
    # (size, mtime_ns, inode) of a local file, (size, ETag, mtime, inode) of a URL store's:
    # a change means a different file.
    key: tuple
    refs: tuple[SegmentRef, ...]
    error: CorruptStoreFile | None = None


class _Directory:
    """The files of a local directory, with plain file operations (the default store)."""

    def __init__(self, root: str | os.PathLike[str], *, create: bool) -> None:
        self.root = Path(root)
        if create:
            self.root.mkdir(parents=True, exist_ok=True)
        if not self.root.is_dir():
            raise FileNotFoundError(f"segment store directory {str(self.root)!r} does not exist")

    def scan(self) -> dict[str, tuple[int, int, int]]:
        seen: dict[str, tuple[int, int, int]] = {}
        with os.scandir(self.root) as it:
            for entry in it:
                if is_segment_file_name(entry.name) and entry.is_file():
                    st = entry.stat()
                    seen[entry.name] = (st.st_size, st.st_mtime_ns, st.st_ino)
        return seen

    def location(self, name: str, key: tuple) -> Path:
        return self.root / name

    def temp_files(self) -> list[Path]:
        return sorted(p for p in self.root.iterdir() if is_temp_file_name(p.name))

    def remove_stale_temp_files(self, older_than: float, now: float) -> list[Path]:
        removed = []
        for path in self.temp_files():
            try:
                if now - path.stat().st_mtime > older_than:
                    path.unlink()
                    removed.append(path)
            except FileNotFoundError:
                continue  # published or removed meanwhile
            except PermissionError as exc:
                log.warning("cannot remove the stale temporary file %s: %s", path, exc)
        return removed

    def write(self, name: str, segments: Sequence[Segment], *, scene: bool) -> Path:
        return write_segments(self.root / name, segments, scene=scene)


class SegmentStore:
    """The segment files of one directory, or of one prefix of an fsspec URL.

    ``cache_size``: decoded segments kept in memory (LRU, by count). ``summary_cache_size``:
    parsed file summaries kept (LRU, by file), used by reads that miss the segment cache
    and by :meth:`read`. ``on_corrupt``:
    ``"raise"`` (default) makes a refresh fail with :class:`CorruptStoreFile` while a
    damaged file is present; ``"skip"`` logs it, leaves its segments out and lists it in
    :meth:`corrupt_files`. ``create``: make ``root`` if it does not exist. ``sweep_temp``:
    delete writers' temporary files older than :data:`STALE_TEMP_SECONDS` on opening.
    ``paths_in_errors=False``: errors name the store's files by name only and never its
    directory (the service's store: its errors reach clients).

    A ``root`` with a scheme (``s3://bucket/prefix``, ``file:///srv/store``,
    ``memory://store``) opens the store through fsspec (docs/deploy.md);
    ``storage_options`` then go to its filesystem (credentials, endpoint...). Anything
    else is a local directory.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        cache_size: int = 128,
        summary_cache_size: int = 16,
        on_corrupt: str = "raise",
        create: bool = False,
        sweep_temp: bool = True,
        paths_in_errors: bool = True,
        storage_options: dict | None = None,
    ) -> None:
        if on_corrupt not in _ON_CORRUPT:
            raise ValueError(f"on_corrupt must be one of {_ON_CORRUPT}, got {on_corrupt!r}")
        self._files_of: _Directory | ObjectDirectory
        if is_store_url(root):
            self._files_of = ObjectDirectory(
                str(root),
                create=create,
                storage_options=storage_options,
                paths_in_errors=paths_in_errors,
            )
        else:
            if storage_options:
                raise ValueError("storage_options are for a store URL, not a directory")
            self._files_of = _Directory(root, create=create)
        self._root = self._files_of.root
        self._on_corrupt = on_corrupt
        self._cache: LRUCache[tuple, Segment] = LRUCache(cache_size)
        self._summaries: LRUCache[tuple, FileSummary] = LRUCache(summary_cache_size)
        self._lock = threading.RLock()
        self._write_lock = threading.Lock()
        self._files: dict[str, _FileEntry] = {}
        self._by_id: dict[str, SegmentRef] = {}
        self._dupes: dict[str, list[Path | ObjectFile]] = {}
        self._paths_in_errors = paths_in_errors
        if sweep_temp:
            self.remove_stale_temp_files()
        self.refresh()

    @property
    def root(self) -> Path | str:
        """The directory, or the URL (without credentials) of a URL store."""
        return self._root

    def _location(self, name: str) -> Path | ObjectFile:
        return self._files_of.location(name, self._files[name].key)

    # --- index ----------------------------------------------------------------------------

    def refresh(self) -> list[Path | ObjectFile]:
        """Index new or changed files, forget removed ones; return the files (re)indexed."""
        with self._lock:
            seen = self._files_of.scan()
            files = {n: e for n, e in self._files.items() if seen.get(n) == e.key}
            fresh: list[Path | ObjectFile] = []
            for name in sorted(seen.keys() - files.keys()):
                path = self._files_of.location(name, seen[name])
                try:
                    refs = tuple(read_file_index(path))
                except FileNotFoundError:
                    continue  # removed between scandir and open
                except CorruptStoreFile as exc:
                    if self._on_corrupt == "raise":
                        raise
                    log.warning("skipping %s", exc)
                    files[name] = _FileEntry(seen[name], (), exc)
                    continue
                files[name] = _FileEntry(seen[name], refs)
                fresh.append(path)
            dropped = [r for n, e in self._files.items() if files.get(n) is not e for r in e.refs]
            for ref in dropped:
                self._cache_evict(ref)
            if fresh or dropped or files.keys() != self._files.keys():
                self._files = files
                self._rebuild_ids()
            return fresh

    def _rebuild_ids(self) -> None:
        by_id: dict[str, SegmentRef] = {}
        dupes: dict[str, list[Path | ObjectFile]] = {}
        for name in sorted(self._files):
            for ref in self._files[name].refs:
                if ref.segment_id in by_id:
                    dupes.setdefault(ref.segment_id, [by_id[ref.segment_id].path]).append(ref.path)
                else:
                    by_id[ref.segment_id] = ref
        if dupes:
            log.warning("segment ids in more than one file: %s", dupes)
        self._by_id, self._dupes = by_id, dupes

    def _file_key(self, ref: SegmentRef) -> tuple:
        entry = self._files.get(ref.path.name)
        return (ref.segment_id, ref.path.name, ref.block, entry.key if entry else None)

    def _cache_evict(self, ref: SegmentRef) -> None:
        for key in self._cache.ordered_keys():
            if key[0] == ref.segment_id and key[1] == ref.path.name:
                self._cache.discard(key)
        for key in self._summaries.ordered_keys():
            if key[0] == ref.path.name:
                self._summaries.discard(key)

    def files(self) -> list[Path | ObjectFile]:
        """The readable segment files currently indexed, by name."""
        with self._lock:
            return [self._location(n) for n in sorted(self._files) if self._files[n].error is None]

    def corrupt_files(self) -> dict[Path | ObjectFile, CorruptStoreFile]:
        """Files skipped as damaged (only with ``on_corrupt="skip"``) and why."""
        with self._lock:
            return {self._location(n): e.error for n, e in self._files.items() if e.error}

    def stale_temp_files(self) -> list[Path | ObjectFile]:
        """Temporary files left by writers that died before publishing (or, while a writer
        runs, its file in progress)."""
        return self._files_of.temp_files()

    def remove_stale_temp_files(
        self, older_than: float = STALE_TEMP_SECONDS, *, now: float | None = None
    ) -> list[Path | ObjectFile]:
        """Delete the writers' temporary files last modified more than ``older_than``
        seconds ago: a writer in progress keeps its file fresh, one that died left it
        (an upload to an object store is one request: its temporary object is as old as
        its upload). Returns the files removed. Runs when a store is opened
        (``sweep_temp``); a store this process may not write to is left as it is (logged)."""
        now = time.time() if now is None else now
        removed = self._files_of.remove_stale_temp_files(older_than, now)
        if removed:
            log.info("removed %d stale temporary file(s) from %s", len(removed), self._root)
        return removed

    def list_segments(
        self,
        *,
        source: str | Iterable[str] | None = None,
        run: str | None = None,
        refresh: bool = True,
    ) -> list[SegmentRef]:
        """Every segment's reference (metadata, file, block), by file name then block.

        Built from the files' metadata only; no step is read. ``source`` / ``run`` filter.
        """
        sources = None
        if source is not None:
            sources = {source} if isinstance(source, str) else set(source)
            unknown = sources - set(SOURCES)
            if unknown:
                raise ValueError(
                    f"unknown segment source {sorted(unknown)}; expected one of {', '.join(SOURCES)}"
                )
        if refresh:
            self.refresh()
        with self._lock:
            refs = [r for n in sorted(self._files) for r in self._files[n].refs]
        return [
            r
            for r in refs
            if (sources is None or r.meta.source in sources) and (run is None or r.meta.run == run)
        ]

    def locate(self, segment_id: str) -> SegmentRef:
        """Where a segment lives; refreshes once if the id is unknown.

        Raises :class:`SegmentNotFound` (a KeyError) or, if two files hold the id,
        :class:`DuplicateSegmentError` naming them.
        """
        with self._lock:
            if segment_id not in self._by_id:
                self.refresh()
            if segment_id in self._dupes:
                files = ", ".join(
                    str(p) if self._paths_in_errors else p.name for p in self._dupes[segment_id]
                )
                raise DuplicateSegmentError(
                    f"segment id {segment_id!r} is in several files: {files}"
                )
            ref = self._by_id.get(segment_id)
        if ref is None:
            raise SegmentNotFound(segment_id, self._root if self._paths_in_errors else None)
        return ref

    def __contains__(self, segment_id: object) -> bool:
        with self._lock:
            return segment_id in self._by_id

    def __len__(self) -> int:
        with self._lock:
            return len(self._by_id)

    # --- reads ----------------------------------------------------------------------------

    def _read_segment(self, ref: SegmentRef, file_key: tuple | None) -> Segment:
        """Read from the file, with its summary from the summary cache."""
        if file_key is None:
            return read_segment(ref)
        summary = self._summaries.get_or_load(
            (ref.path.name, file_key), lambda: read_summary(ref.path)
        )
        return read_segment(ref, summary)

    def _read(self, segment_id: str, cached: bool) -> Segment:
        for attempt in (0, 1):
            ref = self.locate(segment_id)
            try:
                with self._lock:
                    key = self._file_key(ref)
                if not cached:
                    return self._read_segment(ref, key[3])
                return self._cache.get_or_load(
                    key, lambda ref=ref, key=key: self._read_segment(ref, key[3])
                )
            except FileNotFoundError:
                # The file went away after it was indexed: forget it and look again once.
                self.refresh()
                if attempt:
                    raise
        raise AssertionError("unreachable")

    def get(self, segment_id: str) -> Segment:
        """The segment (from the LRU cache when it is there). Raises SegmentNotFound."""
        return self._read(segment_id, cached=True)

    def read(self, segment_id: str) -> Segment:
        """The segment read from its file, bypassing (and not filling) the cache."""
        return self._read(segment_id, cached=False)

    def get_many(self, segment_ids: Sequence[str]) -> list[Segment]:
        return [self.get(s) for s in segment_ids]

    def cache_info(self) -> CacheInfo:
        """Counters of the decoded-segment LRU."""
        return self._cache.info()

    def summary_cache_info(self) -> CacheInfo:
        """Counters of the file-summary LRU."""
        return self._summaries.info()

    # --- writes ---------------------------------------------------------------------------

    def write_segments(
        self,
        segments: Sequence[Segment],
        *,
        name: str | None = None,
        scene: bool = True,
    ) -> Path | ObjectFile:
        """Write a batch (any sources: expert demonstrations too) as one new file of the
        store and index it (on a URL store: built locally, uploaded, published whole). ``name`` defaults to ``segments-<hash of the ids>.mcap``.

        Raises :class:`DuplicateSegmentError` if a segment id is already in the store.
        (Writers in other processes are not seen until their file is published; ids in the
        preference DB are the global guard.)
        """
        segments = list(segments)
        with self._write_lock:
            self.refresh()
            with self._lock:
                taken = {
                    s.segment_id: self._by_id[s.segment_id].path
                    for s in segments
                    if s.segment_id in self._by_id
                }
            if taken:
                listed = ", ".join(f"{i!r} (in {p.name})" for i, p in sorted(taken.items()))
                raise DuplicateSegmentError(f"segment ids already in the store: {listed}")
            if name is None:
                digest = hashlib.sha256("\n".join(s.segment_id for s in segments).encode())
                name = f"segments-{digest.hexdigest()[:16]}.mcap"
            if Path(name).name != name:
                raise ValueError(f"file name must not contain a directory, got {name!r}")
            path = self._files_of.write(name, segments, scene=scene)
            self.refresh()
        return path
