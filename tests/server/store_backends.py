"""The segment store's three kinds of root, for tests that must hold on each: a local
directory (a plain path, the default code path), ``file://`` and ``memory://`` (the fsspec
code path that object storage takes, over fsspec's local and in-memory filesystems).

The ``store_backend`` fixture (tests/server/conftest.py) yields a :class:`Backend`: its
``root`` is what ``SegmentStore`` is given; its helpers reach the store's files behind the
store's back (another writer, a damaged disk, an operator deleting a file).
"""

from __future__ import annotations

import posixpath
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fsspec.implementations.local import LocalFileSystem
from fsspec.implementations.memory import MemoryFileSystem

from server.store import Segment, write_segments

KINDS = ("dir", "file", "memory")


@dataclass
class Backend:
    kind: str
    root: Path | str  # what SegmentStore takes
    fs: Any  # the same files through fsspec, for the helpers
    base: str  # the root in the filesystem's own terms
    scratch: Path  # a local directory outside the store

    def loc(self, name: str) -> str:
        return posixpath.join(self.base, name)

    def child(self, name: str) -> Backend:
        """A store root one level down (not created)."""
        root = Path(self.root) / name if self.kind == "dir" else f"{self.root}/{name}"
        return Backend(self.kind, root, self.fs, self.loc(name), self.scratch)

    def write_file(self, name: str, segments: Sequence[Segment], **kwargs) -> str:
        """A segment file written behind the store's back (another process's writer)."""
        local = self.scratch / f"{uuid.uuid4().hex}-{name}"
        write_segments(local, segments, **kwargs)
        self.put_bytes(name, local.read_bytes())
        local.unlink()
        return self.loc(name)

    def put_bytes(self, name: str, data: bytes) -> None:
        self.fs.pipe_file(self.loc(name), data)

    def get_bytes(self, name: str) -> bytes:
        return self.fs.cat_file(self.loc(name))

    def remove(self, name: str) -> None:
        self.fs.rm_file(self.loc(name))

    def names(self) -> list[str]:
        """Every entry of the store, hidden ones included."""
        self.fs.invalidate_cache(self.base)
        return sorted(posixpath.basename(p.rstrip("/")) for p in self.fs.ls(self.base, False))


def make_backend(kind: str, tmp_path: Path) -> Iterator[Backend]:
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    if kind == "memory":
        fs = MemoryFileSystem()
        base = f"/fapl-test-{uuid.uuid4().hex}"
        fs.makedirs(base, exist_ok=True)
        try:
            yield Backend(kind, f"memory://{base}", fs, base, scratch)
        finally:
            if fs.exists(base):
                fs.rm(base, recursive=True)
        return
    directory = tmp_path / "store"
    directory.mkdir()
    root: Path | str = directory if kind == "dir" else f"file://{directory}"
    yield Backend(kind, root, LocalFileSystem(), str(directory), scratch)
