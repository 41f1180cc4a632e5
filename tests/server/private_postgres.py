"""A PostgreSQL server of a test's own, for tests that stop and restart the database.

The shared cluster (``FAPL_TEST_POSTGRES_URL``) must never be stopped: other tests and
people use it. A test that takes the database away instead runs :class:`PrivatePostgres`:
``initdb`` into a temporary directory, a server on a free loopback port with its unix
socket in that directory, stopped with ``pg_ctl stop -m fast`` (what ``pg_ctlcluster …
stop`` does) and started again on the same port.

PostgreSQL refuses to run as root; as root the server runs as the ``postgres`` user (via
``runuser``), in a directory that user owns. Where neither is possible the test is skipped,
except under ``CI=true``, where that is a failure (as for ``FAPL_TEST_POSTGRES_URL``).
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import pytest

__all__ = ["PrivatePostgres", "private_postgres_or_skip"]

# Fast and still durable across a clean stop (`-m fast` writes a shutdown checkpoint); the
# tests never crash the machine under it.
_SERVER_OPTIONS = "-c fsync=off -c full_page_writes=off -c max_connections=100"


def _binaries() -> Path | None:
    """The newest installed PostgreSQL's bin directory (initdb and pg_ctl), if any."""
    found = sorted(
        glob.glob("/usr/lib/postgresql/*/bin/initdb"),
        key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0,
    )
    if found:
        return Path(found[-1]).parent
    initdb = shutil.which("initdb")
    return Path(initdb).parent if initdb else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PrivatePostgres:
    """A throw-away PostgreSQL server: ``start()``, ``stop()``, ``url``; ``close()`` removes it.

    ``bin_dir``: where initdb and pg_ctl are; ``run_as``: the user to run them as (None:
    the current one).
    """

    def __init__(self, bin_dir: Path, run_as: str | None = None) -> None:
        self.bin_dir, self.run_as = bin_dir, run_as
        self.root = Path(tempfile.mkdtemp(prefix="fapl-pg-"))
        if run_as is not None:  # the server's user must own its directories
            user = pwd.getpwnam(run_as)
            os.chown(self.root, user.pw_uid, user.pw_gid)
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.port = _free_port()
        self._run("initdb", "-D", str(self.data), "-U", "postgres", "-A", "trust", "-E", "UTF8")

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, tool: str, *args: str) -> None:
        command = [str(self.bin_dir / tool), *args]
        if self.run_as is not None:
            command = ["runuser", "-u", self.run_as, "--", *command]
        done = subprocess.run(
            command, capture_output=True, text=True, cwd=self.root, timeout=60, check=False
        )
        if done.returncode != 0:
            log = self.log.read_text() if self.log.exists() else ""
            raise RuntimeError(
                f"{' '.join(command)} failed ({done.returncode}):\n{done.stdout}{done.stderr}{log}"
            )

    def start(self) -> None:
        """Start the server (on the same port every time) and wait until it accepts."""
        options = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 {_SERVER_OPTIONS}"
        self._run("pg_ctl", "start", "-D", str(self.data), "-l", str(self.log), "-w", "-o", options)

    def stop(self, mode: str = "fast") -> None:
        """``pg_ctl stop -m fast``: disconnect every client, checkpoint, exit."""
        self._run("pg_ctl", "stop", "-D", str(self.data), "-m", mode, "-w")

    def running(self) -> bool:
        return (self.data / "postmaster.pid").exists()

    def close(self) -> None:
        try:
            if self.running():
                self.stop("immediate")
        finally:
            shutil.rmtree(self.root, ignore_errors=True)


def private_postgres_or_skip() -> PrivatePostgres:
    """A started :class:`PrivatePostgres`; skip (fail under ``CI=true``) when this machine
    cannot run one, saying why."""
    bin_dir = _binaries()
    run_as = None
    reason = None
    if bin_dir is None:
        reason = "no PostgreSQL server binaries (initdb, pg_ctl) are installed"
    elif os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            reason = "running as root (PostgreSQL refuses root) and there is no postgres user"
        else:
            if shutil.which("runuser") is None:
                reason = "running as root (PostgreSQL refuses root) and runuser is missing"
            run_as = "postgres"
    if reason is not None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but a private PostgreSQL cannot run here: {reason}")
        pytest.skip(f"a private PostgreSQL cannot run here: {reason}")
    assert bin_dir is not None
    server = PrivatePostgres(bin_dir, run_as)
    try:
        server.start()
    except BaseException:
        server.close()
        raise
    return server
