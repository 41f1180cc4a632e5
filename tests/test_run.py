"""`fapl run` (what `make run` starts), up to the point where it would serve."""

import os
import sqlite3
import subprocess
import sys
from pathlib import Path


def _run(tmp_path, **kw):
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "fapl",
            "run",
            "--dir",
            str(tmp_path),
            "--no-serve",
            "--episodes",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        **kw,
    )


def test_first_run_seeds_pairs_and_an_admin_then_reuses_them(tmp_path):
    # What the README's `fapl demo --out runs/demo` wrote: `fapl run` must leave it alone.
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "episode.gif").write_bytes(b"the user's own")
    first = _run(tmp_path)
    assert first.returncode == 0, first.stderr
    token = (tmp_path / "admin-token").read_text().strip()
    assert token.startswith("fapl_") and token in first.stdout
    assert (tmp_path / "admin-token").stat().st_mode & 0o077 == 0  # only the owner may read it
    gif = tmp_path / "run-demo" / "episode.gif"
    assert gif.stat().st_size > 0
    assert (tmp_path / "demo" / "episode.gif").read_bytes() == b"the user's own"
    # Each step is announced, each episode reported as it is simulated.
    for step in ("migrating the database", "simulating 4 demo episodes", "rendering"):
        assert step in first.stdout, first.stdout
    assert first.stdout.count("episode ") >= 4
    db = sqlite3.connect(tmp_path / "fapl.sqlite3")
    n_queries, n_segments = db.execute(
        "SELECT (SELECT COUNT(*) FROM queries), (SELECT COUNT(*) FROM segments)"
    ).fetchone()
    assert n_queries > 0 and n_segments > 0
    assert list(tmp_path.joinpath("store").glob("*.mcap"))
    db.close()

    rendered = gif.stat().st_mtime_ns
    # Started as `make run` starts it, from the checkout, without the venv on PATH.
    checkout = Path(sys.executable).parents[2]
    second = _run(tmp_path, env={**os.environ, "PATH": "/usr/bin:/bin"}, cwd=checkout)
    assert second.returncode == 0, second.stderr
    assert "already registered" in second.stdout
    assert "created the admin" not in second.stdout
    # Nothing done twice: no simulation, no new animation.
    assert "simulating" not in second.stdout and "rendering" not in second.stdout
    assert gif.stat().st_mtime_ns == rendered
    # The commands it prints can be pasted: the venv's fapl, and how to put it on PATH.
    venv = Path(sys.executable).parents[1].name
    assert f"source {venv}/bin/activate" in second.stdout
    assert f"add raters with: {venv}/bin/fapl raters add NAME" in second.stdout
    assert f"ready; serve with: {venv}/bin/fapl serve" in second.stdout
    db = sqlite3.connect(tmp_path / "fapl.sqlite3")
    assert db.execute("SELECT COUNT(*) FROM queries").fetchone()[0] == n_queries
    assert db.execute("SELECT COUNT(*) FROM raters WHERE role = 'admin'").fetchone()[0] == 1
    db.close()


def test_it_names_the_fapl_on_path_or_its_path(monkeypatch):
    """Without the venv on PATH it names `.venv/bin/fapl`, with it plain `fapl`."""
    from fapl.run import fapl_command

    bin_dir = Path(sys.executable).parent
    monkeypatch.chdir(bin_dir.parent.parent)
    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    assert fapl_command() == str((bin_dir / "fapl").relative_to(bin_dir.parent.parent))
    monkeypatch.setenv("PATH", f"{bin_dir}:/usr/bin:/bin")
    assert fapl_command() == "fapl"


def test_fapl_run_starts_its_children_again_when_they_exit_and_stops_them(tmp_path, capsys):
    """fapl run's worker and synthetic raters are Supervised: a child that exits is started
    again (1 s, then 2 s: the backoff doubles while it keeps exiting at once), and stop()
    ends the one running, SIGKILLing it if SIGTERM does not."""
    import time

    from fapl.run import Supervised

    exits = Supervised(
        "the quitter", [sys.executable, "-c", "print('up', flush=True)"], tmp_path / "q.log", 5
    )
    exits.start()
    deadline = time.monotonic() + 20
    while exits.starts < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    exits.stop()
    assert exits.starts >= 3
    assert (tmp_path / "q.log").read_text().count("up") >= 2  # the last may be stopped early
    said = capsys.readouterr().out
    assert "the quitter exited (0); starting again in 2 s" in said, said

    stubborn = Supervised(
        "the stubborn one",
        [sys.executable, "-c",
         "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
         " print('ready', flush=True); time.sleep(60)"],
        tmp_path / "s.log",
        0.5,
    )  # fmt: skip
    stubborn.start()
    deadline = time.monotonic() + 20
    log = tmp_path / "s.log"
    while not (log.exists() and "ready" in log.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    started = time.monotonic()
    stubborn.stop()
    assert time.monotonic() - started < 10 and stubborn.starts == 1
    assert stubborn._proc is not None and stubborn._proc.poll() is not None  # killed
