"""What a crash leaves behind is removed: the segment writer's hidden ``.tmp`` files (when a
store is opened, e.g. at the service's start) and the export's scratch directories (on the
service's start, and whenever an export fails or its answer ends)."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from server.export.scratch import GRACE_SECONDS, ExportScratch
from server.store import SegmentStore
from server.store.store import STALE_TEMP_SECONDS
from server.store.synthetic import random_segment

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
V = "/api/v1"

_WRITER_KILLED_BEFORE_PUBLISHING = """
import os, sys
import numpy as np
from server.store import write_segments
from server.store.synthetic import random_segment
os.link = lambda *a, **k: os._exit(17)   # the process dies just before publishing
write_segments(sys.argv[1], [random_segment(np.random.default_rng(0), 10, 3, segment_id="lost")])
"""

_EXPORT_KILLED_MID_WRITE = """
import os, sys
from server.export.scratch import ExportScratch
with ExportScratch(sys.argv[1]).directory() as d:
    (d / "table.parquet").write_bytes(b"PAR1 half a pseudonymised table")
    os._exit(9)   # like kill -9: no cleanup runs
"""


def _run(code: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code, *args], cwd=REPO, capture_output=True, text=True, timeout=120
    )


def _writer_left_a_stale_file(store_dir) -> object:
    """A real writer killed before publishing, its file older than the grace period."""
    assert _run(_WRITER_KILLED_BEFORE_PUBLISHING, str(store_dir / "lost.mcap")).returncode == 17
    (left,) = store_dir.glob(".lost.mcap.*.tmp")
    _age(left, STALE_TEMP_SECONDS + 1)
    return left


def _age(path, seconds: float) -> None:
    past = time.time() - seconds
    os.utime(path, (past, past))


def test_opening_a_store_removes_stale_writer_files_only(tmp_path):
    store = SegmentStore(tmp_path, create=True)
    store.write_segments([random_segment(np.random.default_rng(1), 5, 2, segment_id="kept")])
    proc = _run(_WRITER_KILLED_BEFORE_PUBLISHING, str(tmp_path / "lost.mcap"))
    assert proc.returncode == 17, proc.stderr
    (left,) = store.stale_temp_files()
    fresh = tmp_path / ".other.mcap.abc123.tmp"  # a writer still at work
    fresh.write_bytes(b"in progress")
    not_ours = tmp_path / ".notes.tmp.keep"
    not_ours.write_text("not a writer's file")
    _age(left, STALE_TEMP_SECONDS + 60)
    _age(not_ours, STALE_TEMP_SECONDS + 60)

    reopened = SegmentStore(tmp_path)
    assert not left.exists() and fresh.exists() and not_ours.exists()
    assert reopened.stale_temp_files() == [fresh]
    assert [r.segment_id for r in reopened.list_segments()] == ["kept"]
    # Without the sweep (e.g. a read-only tool) nothing is touched.
    _age(fresh, STALE_TEMP_SECONDS + 60)
    SegmentStore(tmp_path, sweep_temp=False)
    assert fresh.exists()


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_the_service_start_sweeps_the_store_and_the_export_scratch(make_api, tmp_path):
    store_dir, scratch = tmp_path / "store", tmp_path / "scratch"
    store_dir.mkdir()
    writer_left = _writer_left_a_stale_file(store_dir)
    assert _run(_EXPORT_KILLED_MID_WRITE, str(scratch)).returncode == 9
    (export_left,) = scratch.iterdir()
    assert (export_left / "table.parquet").exists()
    dead = scratch / f"{_dead_pid()}-0123456789abcdef"
    dead.mkdir()
    live = scratch / f"{os.getpid()}-feedfacefeedface"  # this process: exporting right now
    live.mkdir()
    old = scratch / f"{os.getpid()}-0000000000000000"
    old.mkdir()
    _age(old, GRACE_SECONDS + 60)
    stray = scratch / "not-an-export"
    stray.write_text("x")

    make_api(store_dir=store_dir, export_tmp_dir=scratch)  # starts the app (lifespan)
    assert not writer_left.exists()
    assert sorted(p.name for p in scratch.iterdir()) == [live.name]


def test_fapl_serve_sweeps_on_start(db_url, tmp_path, served):
    store_dir, scratch = tmp_path / "store", tmp_path / "scratch"
    store_dir.mkdir()
    writer_left = _writer_left_a_stale_file(store_dir)
    assert _run(_EXPORT_KILLED_MID_WRITE, str(scratch)).returncode == 9
    with served(db_url, tmp_path, "--export-tmp-dir", str(scratch)) as srv:
        assert httpx.get(f"{srv.base_url}/healthz").status_code == 200  # started up
        assert not writer_left.exists()
        assert list(scratch.iterdir()) == []


def _register_one_pair(api, store_dir, *, stored_b: bool) -> None:
    store = SegmentStore(store_dir, create=True)
    rng = np.random.default_rng(5)
    segs = [random_segment(rng, 6, 2, segment_id=f"ex-{i}") for i in range(2)]
    store.write_segments(segs if stored_b else segs[:1], name="ex.mcap")
    regs = [
        {
            "id": s.segment_id,
            "episode": 0,
            "source": s.meta.source,
            "start_step": 0,
            "length": s.meta.length,
            "store_file": "ex.mcap",
        }
        for s in segs
    ]
    assert api.client.post(f"{V}/segments", json={"segments": regs}, headers=api.admin).is_success
    api.add_queries([{"segment_a": "ex-0", "segment_b": "ex-1"}])
    h = api.add_rater("exporter")
    assert api.judge(h, api.next_pair(h)).status_code == 201


@pytest.mark.parametrize("stored_b", [True, False], ids=["sent", "failed"])
def test_an_export_leaves_nothing_in_its_scratch_directory(make_api, tmp_path, stored_b):
    scratch = tmp_path / "scratch"
    api = make_api(gold_rate=0.0, store_dir=tmp_path / "store", export_tmp_dir=scratch)
    _register_one_pair(api, tmp_path / "store", stored_b=stored_b)
    for table in ("judgements", "pairs"):
        r = api.client.get(f"{V}/admin/export?table={table}&format=parquet", headers=api.admin)
        if stored_b or table == "pairs":
            assert r.status_code == 200 and r.content.startswith(b"PAR1")
        else:  # a registered segment is missing from the store: the write fails
            assert r.status_code == 404 and "ex-1" in r.json()["detail"]
            assert str(tmp_path) not in r.text
        assert list(scratch.iterdir()) == [], table


def test_a_client_that_goes_away_mid_file_leaves_nothing(tmp_path):
    """The file answer removes its directory however it ends (here: the send fails)."""
    from server.api.admin_data import _ScratchFileResponse

    scratch = ExportScratch(tmp_path)
    with scratch.directory() as d:
        (d / "table.parquet").write_bytes(b"x" * 200_000)
    response = _ScratchFileResponse(d / "table.parquet", d, media_type="application/x")

    async def receive():
        await asyncio.sleep(3600)

    async def send(message):
        if message["type"] == "http.response.body":
            raise OSError("connection reset by peer")

    scope = {"type": "http", "method": "GET", "headers": [], "extensions": {}}
    with pytest.raises(OSError):
        asyncio.run(response(scope, receive, send))
    assert not d.exists() and list(tmp_path.iterdir()) == []
