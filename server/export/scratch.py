"""Where the service writes an export table before sending it, and how that place is kept
clean.

Parquet's footer comes last, so a Parquet table cannot be streamed while it is written: the
service (``GET /api/v1/admin/export``) writes it into a directory of its own under the
scratch root (``--export-tmp-dir``; default ``<system temp>/fapl-export``), sends the
finished file and removes the directory. The directory is removed

- when the file has been sent, or when writing or sending it fails (the client went away,
  the store could not be read...): :meth:`ExportScratch.directory` and
  :class:`server.api.admin_data` see to that;
- on the service's start (:meth:`ExportScratch.sweep`), for what a process killed
  mid-export left: a directory whose process is no longer running, or that is older than
  :data:`GRACE_SECONDS` (whoever owns it), is removed. Directories of live processes (a
  second server on the same machine exporting right now) are left alone.

Each directory is named ``<pid>-<random>``: the pid says whose it is.
"""

from __future__ import annotations

import logging
import os
import secrets
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)

# No export runs this long; a directory this old is left over whatever its pid says (pids
# are reused).
GRACE_SECONDS = 24 * 3600.0


def default_root() -> Path:
    return Path(tempfile.gettempdir()) / "fapl-export"


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: running
        return True
    return True


class ExportScratch:
    """The scratch root of one service; ``root`` is created if missing (mode 0700)."""

    def __init__(self, root: str | os.PathLike[str] | None = None) -> None:
        self.root = Path(root) if root is not None else default_root()

    def _ensure_root(self) -> None:
        self.root.mkdir(mode=0o700, parents=True, exist_ok=True)

    def sweep(self, *, now: float | None = None) -> list[Path]:
        """Remove what dead processes left (and anything older than the grace period);
        returns the directories removed. A missing root is nothing to sweep."""
        now = time.time() if now is None else now
        removed: list[Path] = []
        try:
            entries = list(self.root.iterdir())
        except FileNotFoundError:
            return removed
        for entry in entries:
            pid_text, sep, _ = entry.name.partition("-")
            try:
                age = now - entry.lstat().st_mtime
            except FileNotFoundError:
                continue
            owner_gone = not (sep and pid_text.isdigit() and _alive(int(pid_text)))
            if owner_gone or age > GRACE_SECONDS:
                _remove(entry)
                removed.append(entry)
        if removed:
            log.info("removed %d left-over export file(s) from %s", len(removed), self.root)
        return removed

    @contextmanager
    def directory(self) -> Iterator[Path]:
        """A new private directory for one export; removed if the block raises. On
        success the caller owns it and must :func:`remove` it once the file is sent."""
        self._ensure_root()
        path = self.root / f"{os.getpid()}-{secrets.token_hex(8)}"
        path.mkdir(mode=0o700)
        try:
            yield path
        except BaseException:
            _remove(path)
            raise


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove(path: str | os.PathLike[str]) -> None:
    """Remove one export's directory (and the file in it)."""
    _remove(Path(path))
