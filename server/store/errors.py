"""Errors of the segment store.

Each error names the offending value and what was expected. They also subclass the builtin
exception a caller would naturally catch (``ValueError`` for bad input or bad files,
``KeyError`` for an unknown id) and, where the condition is the caller's fault, the service's
domain errors in :mod:`server.errors`, so the HTTP layer maps them without knowing the store.
"""

from __future__ import annotations

from pathlib import Path

from server.errors import Conflict, InvalidInput, NotFound

__all__ = [
    "StoreError",
    "InvalidSegmentError",
    "DuplicateSegmentError",
    "SegmentNotFound",
    "CorruptStoreFile",
]


class StoreError(Exception):
    """Base class of every error the segment store raises on purpose."""


class InvalidSegmentError(StoreError, InvalidInput, ValueError):
    """A segment (or batch) handed to the writer is not acceptable: unknown source, empty,
    length or step mismatch, non-increasing time, bad id..."""

    def __init__(self, message: str) -> None:
        InvalidInput.__init__(self, message)


class DuplicateSegmentError(StoreError, Conflict, ValueError):
    """A segment id appears twice (in one batch, in the store already, or in two files)."""

    def __init__(self, message: str) -> None:
        Conflict.__init__(self, message)


class SegmentNotFound(StoreError, NotFound, KeyError):
    """No file of the store holds a segment with this id."""

    def __init__(self, segment_id: str, root: Path | str | None = None) -> None:
        where = f" in segment store {str(root)!r}" if root is not None else " in the segment store"
        NotFound.__init__(self, f"unknown segment id {segment_id!r}{where}")
        self.segment_id = segment_id

    def __str__(self) -> str:  # KeyError would print the repr of the message
        return self.message


class CorruptStoreFile(StoreError, ValueError):
    """An MCAP file of the store cannot be read back: truncated, bad CRC, unfinished (no
    summary), or its records contradict its own metadata. Not the caller's fault."""

    def __init__(self, path, problem: str) -> None:
        super().__init__(f"corrupt segment file {str(path)!r}: {problem}")
        # A local path, or a URL store's ObjectFile (its str() is the URL, its .name the name).
        self.path = path if hasattr(path, "open_exact") else Path(path)
        self.problem = problem
