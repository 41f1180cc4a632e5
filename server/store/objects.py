"""A segment store at an fsspec URL: object storage (``s3://``), or fsspec's local and
in-memory filesystems (``file://``, ``memory://``) on which this code path is tested.

:class:`ObjectDirectory` is what :class:`server.store.SegmentStore` uses instead of a local
directory when it is given a URL. Object stores have no rename and no hard link, so:

- *Writing* builds the file in a local temporary directory (the local writer checks it by
  reading its own index back), uploads it to a hidden temporary object
  ``.<name>.<random>.tmp``, reads that object's index back through the filesystem (what the
  store holds is readable), then publishes it under its final name without overwriting
  (see :meth:`ObjectDirectory._publish` for what each backend guarantees) and deletes the
  temporary object. Temporary objects of writers that died are swept on opening, after a
  grace period, like local ``.tmp`` files.
- *Reading* goes through :class:`RangeFile`: every read is one ranged ``cat_file`` of
  exactly the bytes the MCAP index points at; a file's tail (summary, metadata) and its
  leading magic come in one ``cat_ranges`` call. Files are immutable, so a file is keyed
  by its name and what the listing says of it (size, ETag, modification time).
- *Listing* the prefix (``ls``, its listings cache invalidated first) replaces ``scandir``.

fsspec is imported only when a URL store is opened; backends other than ``file`` and
``memory`` are separate packages (``s3fs`` for ``s3://``), installed by the deployment.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
import posixpath
import secrets
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from server.store.reader import ExactReads
from server.store.segment import Segment
from server.store.writer import is_segment_file_name, is_temp_file_name, write_segments

__all__ = ["ObjectDirectory", "ObjectFile", "RangeFile", "is_store_url", "redact_url"]

log = logging.getLogger(__name__)

#: Bytes fetched from a file's end when its index is read: the footer, the summary and the
#: segment metadata records of a batch of a few hundred segments, in one request.
TAIL_GUESS = 128 * 1024


def is_store_url(root: object) -> bool:
    """Whether ``root`` names an fsspec URL (``scheme://…``) rather than a directory."""
    return isinstance(root, str) and "://" in root


def redact_url(url: str) -> str:
    """``url`` without a user, password or query (which may hold credentials)."""
    scheme, _, rest = url.partition("://")
    host, slash, path = rest.split("?", 1)[0].partition("/")
    return f"{scheme}://{host.rpartition('@')[2]}{slash}{path}"


def _mtime(info: dict) -> float | None:
    """A listing entry's modification (or creation) time as a POSIX timestamp, if any."""
    for key in ("mtime", "LastModified", "last_modified", "updated", "created", "timeCreated"):
        value = info.get(key)
        if value is None:
            continue
        if isinstance(value, dt.datetime):
            return value.timestamp()
        if isinstance(value, int | float):
            return float(value)
        with contextlib.suppress(ValueError):
            return dt.datetime.fromisoformat(str(value).replace("Z", "+00:00")).timestamp()
    return None


def _info_key(info: dict) -> tuple:
    """What identifies one version of an object: a different file has a different key."""
    etag = info.get("ETag") or info.get("etag") or info.get("md5Hash") or info.get("generation")
    return (int(info.get("size") or 0), str(etag or ""), _mtime(info), info.get("ino"))


@dataclass(frozen=True)
class ObjectFile:
    """One file of a URL store: a :class:`~server.store.reader.SegmentRef`'s ``path``.

    ``path`` is the filesystem's own (``bucket/prefix/name``), ``str()`` the URL without
    credentials, ``name`` the file name; ``size`` and ``identity`` come from the listing.
    """

    fs: Any = field(repr=False, compare=False)
    path: str
    url: str = field(compare=False)
    size: int
    identity: tuple

    @property
    def name(self) -> str:
        return posixpath.basename(self.path)

    def __str__(self) -> str:
        return self.url

    def open_exact(self, on_read: Callable[[int, int], None] | None = None) -> RangeFile:
        return RangeFile(self, on_read=on_read)


class RangeFile(ExactReads):
    """:class:`~server.store.reader.ExactFile` over an fsspec filesystem: each read that
    misses the regions held in memory is one ranged ``cat_file`` of exactly those bytes.

    ``size`` and ``identity()`` are the listing's: objects are immutable, so the summary of
    a file read earlier fits as long as the listing still shows the same object.
    """

    def __init__(self, obj: ObjectFile, on_read: Callable[[int, int], None] | None = None):
        super().__init__(obj.size)
        self._obj = obj
        self._regions: list[tuple[int, bytes]] = []
        self._on_read = on_read

    def _fetched(self, start: int, data: bytes) -> bytes:
        if self._on_read is not None and data:
            self._on_read(start, start + len(data))
        return data

    def _fetch(self, start: int, end: int) -> bytes:
        if end <= start:
            return b""
        data = self._obj.fs.cat_file(self._obj.path, start=start, end=end)
        return self._fetched(start, data)

    def _held(self, start: int, end: int) -> bytes | None:
        for begin, data in self._regions:
            if begin <= start and end <= begin + len(data):
                return data[start - begin : end - begin]
        return None

    def will_read_tail(self) -> None:
        """Fetch the leading magic and the last :data:`TAIL_GUESS` bytes in one call (the
        whole file if it is that small): reading an index then costs one round trip."""
        if self._size <= TAIL_GUESS + 8:
            self._regions.append((0, self._fetch(0, self._size)))
            return
        tail = self._size - TAIL_GUESS
        path = self._obj.path
        head, end = self._obj.fs.cat_ranges([path, path], [0, tail], [8, self._size])
        for start, data in ((0, head), (tail, end)):
            if isinstance(data, BaseException):
                raise data
            self._regions.append((start, self._fetched(start, data)))

    def preload(self, start: int, end: int) -> bytes:
        """Hold ``[start, end)`` in memory (one request unless it is held already)."""
        start, end = max(0, start), min(end, self._size)
        held = self._held(start, end)
        if held is not None:
            return held
        data = self._fetch(start, end)
        self._regions.append((start, data))
        return data

    def identity(self) -> tuple:
        return self._obj.identity

    def _bytes(self, start: int, n: int) -> bytes:
        end = min(start + n, self._size)
        data = self._held(start, end)
        return data if data is not None else self._fetch(start, end)

    def close(self) -> None:
        self._regions = []
        super().close()


class ObjectDirectory:
    """The files of a segment store at an fsspec URL (see the module docstring).

    ``create``: make the prefix (a directory on ``file://``, a pseudo-directory on
    ``memory://``; nothing on object stores, where a prefix exists once it holds an object).
    ``storage_options``: passed to the fsspec filesystem (credentials, endpoint); fsspec
    also reads them from ``FSSPEC_<PROTOCOL>_<OPTION>`` environment variables.
    ``paths_in_errors=False``: errors name files by name only, never the URL.
    """

    def __init__(
        self,
        url: str,
        *,
        create: bool = False,
        storage_options: dict[str, Any] | None = None,
        paths_in_errors: bool = True,
    ) -> None:
        import fsspec
        from fsspec.implementations.local import LocalFileSystem
        from fsspec.implementations.memory import MemoryFileSystem

        self.root = redact_url(url).rstrip("/")
        where = f"segment store {self.root!r}" if paths_in_errors else "the segment store"
        self._paths_in_errors = paths_in_errors
        try:
            fs, path = fsspec.core.url_to_fs(url, **(storage_options or {}))
        except ImportError as exc:
            raise ImportError(
                f"{where}: its filesystem is an optional package that is not installed "
                f"({exc}); for s3:// install s3fs (docs/deploy.md)"
            ) from None
        except ValueError as exc:
            raise ValueError(f"{where}: not a usable fsspec URL ({exc})") from None
        self.fs = fs
        self.path = path.rstrip("/") or path
        self._local = isinstance(fs, LocalFileSystem)
        # Where directories are real, a missing one is an error; on object stores a prefix
        # with no object in it is simply empty.
        self._real_dirs = self._local or isinstance(fs, MemoryFileSystem)
        if create:
            fs.makedirs(self.path, exist_ok=True)
        elif not self._exists():
            raise FileNotFoundError(f"{where} does not exist")

    def _exists(self) -> bool:
        if self.fs.isdir(self.path):
            return True
        if self._real_dirs:
            return False
        bucket = self.path.strip("/").split("/", 1)[0]
        return bool(bucket) and self.fs.exists(bucket)

    def _join(self, name: str) -> str:
        return posixpath.join(self.path, name) if self.path else name

    def _shown(self, name: str) -> str:
        return f"{self.root}/{name}" if self._paths_in_errors else name

    def _file(self, name: str, info: dict) -> ObjectFile:
        return self.location(name, _info_key(info))

    def _listing(self) -> list[dict]:
        self.fs.invalidate_cache(self.path)
        try:
            entries = self.fs.ls(self.path, detail=True)
        except FileNotFoundError:
            if self._real_dirs:
                raise
            return []
        return [e for e in entries if e.get("type") == "file"]

    # --- what SegmentStore calls ------------------------------------------------------------

    def scan(self) -> dict[str, tuple]:
        """Every segment file's name and key (size, ETag, mtime, inode: what the listing
        gives), from one listing."""
        out = {}
        for info in self._listing():
            name = posixpath.basename(info["name"].rstrip("/"))
            if is_segment_file_name(name):
                out[name] = _info_key(info)
        return out

    def location(self, name: str, key: tuple) -> ObjectFile:
        return ObjectFile(self.fs, self._join(name), f"{self.root}/{name}", key[0], key)

    def _temps(self) -> list[tuple[ObjectFile, float | None]]:
        out = []
        for info in self._listing():
            name = posixpath.basename(info["name"].rstrip("/"))
            if is_temp_file_name(name):
                out.append((self._file(name, info), _mtime(info)))
        return sorted(out, key=lambda item: item[0].path)

    def temp_files(self) -> list[ObjectFile]:
        return [obj for obj, _ in self._temps()]

    def remove_stale_temp_files(self, older_than: float, now: float) -> list[ObjectFile]:
        removed = []
        for obj, mtime in self._temps():
            if mtime is None:
                log.warning("cannot tell the age of the temporary file %s; left in place", obj)
                continue
            if now - mtime <= older_than:
                continue
            try:
                self.fs.rm_file(obj.path)
            except FileNotFoundError:
                continue  # published or removed meanwhile
            except PermissionError as exc:
                log.warning("cannot remove the stale temporary file %s: %s", obj, exc)
                continue
            removed.append(obj)
        return removed

    def write(self, name: str, segments: Sequence[Segment], *, scene: bool) -> ObjectFile:
        """Publish ``segments`` as the new file ``name``, whole or not at all."""
        from server.store.reader import read_file_index

        final = self._join(name)
        if self.fs.exists(final):
            raise FileExistsError(
                f"segment file {self._shown(name)!r} already exists; files are immutable"
            )
        with tempfile.TemporaryDirectory(prefix="fapl-segments-") as scratch:
            # Built and checked (its own index read back) on local disk first.
            data = write_segments(Path(scratch) / name, segments, scene=scene).read_bytes()
        tmp = self._join(f".{name}.{secrets.token_hex(6)}.tmp")
        try:
            self.fs.pipe_file(tmp, data)
            info = self.fs.info(tmp)
            if int(info.get("size") or 0) != len(data):
                raise OSError(
                    f"uploading {self._shown(name)!r}: the store holds {info.get('size')} of "
                    f"its {len(data)} bytes"
                )
            # What the store now holds must read back as what was written.
            obj = self._file(posixpath.basename(tmp), info)
            written = [ref.segment_id for ref in read_file_index(obj)]
            expected = [seg.segment_id for seg in segments]
            if written != expected:
                raise RuntimeError(
                    f"uploaded {self._shown(name)!r} lists {written}, expected {expected}"
                )
            self._publish(tmp, final, data, name)
        except BaseException:
            with contextlib.suppress(Exception):
                self.fs.rm_file(tmp)
            raise
        try:
            self.fs.rm_file(tmp)
        except Exception as exc:  # published: the sweep removes the temporary object later
            log.warning("could not remove the temporary object %s: %s", tmp, exc)
        self.fs.invalidate_cache(self.path)
        return self._file(name, self.fs.info(final))

    def _publish(self, tmp: str, final: str, data: bytes, name: str) -> None:
        """Give the checked upload its final name; never overwrite, never half a file.

        - ``file://``: a hard link, as the directory store does (atomic, fails if the name
          exists), after an fsync; then the directory is fsync'd.
        - everything else: ``pipe_file(final, data, mode="create")``. On ``s3://`` (s3fs
          >= 2024.12) that is one PutObject with ``If-None-Match: *``: S3 makes the
          object visible whole and refuses it if the name exists (S3-compatible servers
          that ignore the header would overwrite). ``memory://`` checks and stores in one
          step of one process. Backends without their own ``mode="create"`` get fsspec's
          generic check-then-write, which is not atomic against a concurrent writer of the
          same name (names are hashes of the segment ids, so that is a writer of the same
          segments, which the preference DB refuses).
        """
        try:
            if self._local:
                fd = os.open(tmp, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
                os.link(tmp, final)
                fd = os.open(os.path.dirname(final) or ".", os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            else:
                self.fs.pipe_file(final, data, mode="create")
        except FileExistsError:
            raise FileExistsError(
                f"segment file {self._shown(name)!r} appeared while writing; files are immutable"
            ) from None
