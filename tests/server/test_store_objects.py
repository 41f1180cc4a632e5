"""The segment store at an fsspec URL, the code path of object storage (S3 and the like),
on fsspec's local (``file://``) and in-memory (``memory://``) filesystems: a file is
published whole or not at all, never over another, a dead writer's temporary object is
swept after the grace period, replicas see each other's files, reads cost a request or
two, and ``fapl serve --store URL`` replays segments through the API. (Real S3 is not
exercised here: no bucket is reachable from these machines.)"""

from __future__ import annotations

import datetime as dt
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from store_backends import make_backend

from server.settings import Settings, store_location
from server.store import CorruptStoreFile, DuplicateSegmentError, SegmentNotFound, SegmentStore
from server.store.objects import TAIL_GUESS, redact_url
from server.store.store import STALE_TEMP_SECONDS
from server.store.synthetic import random_segment

REPO = Path(__file__).resolve().parents[2]
V = "/api/v1"


def segs(seed: int, n: int = 3, length: int = 12, humans: int = 3, run: str = "r") -> list:
    rng = np.random.default_rng(seed)
    return [
        random_segment(rng, length=length, n_humans=humans, run=run, episode=i) for i in range(n)
    ]


@pytest.fixture(params=["file", "memory"])
def url_store(request, tmp_path):
    """An empty store root at a ``file://`` or ``memory://`` URL."""
    yield from make_backend(request.param, tmp_path)


def _age(backend, name: str, seconds: float) -> None:
    """Make ``name`` look ``seconds`` old (its listing's modification time)."""
    if backend.kind == "memory":
        backend.fs.store[backend.loc(name)].created = dt.datetime.now(tz=dt.UTC) - dt.timedelta(
            seconds=seconds
        )
    else:
        then = time.time() - seconds
        os.utime(backend.loc(name), (then, then))


# --- publishing: all or nothing, never over another file ---------------------------------


def test_a_failing_upload_leaves_no_object(url_store, monkeypatch):
    store = SegmentStore(url_store.root)
    fs, real = url_store.fs, url_store.fs.pipe_file

    def half_then_fail(path, data, **kwargs):
        real(path, data[: len(data) // 2], **kwargs)  # the connection drops mid-upload
        raise OSError("connection reset (simulated)")

    monkeypatch.setattr(fs, "pipe_file", half_then_fail)
    with pytest.raises(OSError, match="connection reset"):
        store.write_segments(segs(1), name="a.mcap")
    assert url_store.names() == []  # no final object, and the temporary one was deleted
    monkeypatch.undo()
    assert store.list_segments() == []
    store.write_segments(segs(1), name="a.mcap")  # the retry publishes it
    assert url_store.names() == ["a.mcap"]


def test_an_upload_that_reads_back_wrong_is_not_published(url_store, monkeypatch):
    store = SegmentStore(url_store.root)
    real = url_store.fs.pipe_file

    def lossy(path, data, **kwargs):  # the store keeps fewer bytes than were sent
        real(path, data if kwargs.get("mode") == "create" else data[:-40], **kwargs)

    monkeypatch.setattr(url_store.fs, "pipe_file", lossy)
    with pytest.raises(OSError, match="holds .* of its"):
        store.write_segments(segs(2), name="b.mcap")
    assert url_store.names() == []


def test_a_failing_publish_leaves_no_final_object(url_store, monkeypatch):
    import server.store.objects as objects_mod

    store = SegmentStore(url_store.root)

    def refuse(self, tmp, final, data, name):
        raise OSError("the store refused the final write (simulated)")

    monkeypatch.setattr(objects_mod.ObjectDirectory, "_publish", refuse)
    with pytest.raises(OSError, match="refused"):
        store.write_segments(segs(3), name="c.mcap")
    assert url_store.names() == []


def test_a_dead_writers_temp_is_swept_after_the_grace_period(url_store, monkeypatch):
    """A writer that dies after uploading (its finally never runs) leaves only a hidden
    temporary object: never listed, kept while it may be an upload in progress, removed
    by the next store that opens once it is older than the grace period."""
    import server.store.objects as objects_mod

    store = SegmentStore(url_store.root)
    batch = segs(4)

    def die(self, tmp, final, data, name):
        monkeypatch.setattr(url_store.fs, "rm_file", lambda path: None)  # no clean-up
        raise KeyboardInterrupt  # stands for the process being killed

    monkeypatch.setattr(objects_mod.ObjectDirectory, "_publish", die)
    with pytest.raises(KeyboardInterrupt):
        store.write_segments(batch, name="d.mcap")
    monkeypatch.undo()
    (temp,) = url_store.names()
    assert temp.startswith(".d.mcap.") and temp.endswith(".tmp")
    assert len(url_store.get_bytes(temp)) > 0  # a complete, unpublished upload
    assert [t.name for t in store.stale_temp_files()] == [temp]
    with pytest.raises(SegmentNotFound):
        store.get(batch[0].segment_id)
    SegmentStore(url_store.root)  # opening sweeps, but it is fresh: kept
    assert url_store.names() == [temp]
    assert store.remove_stale_temp_files() == []
    later = time.time() + STALE_TEMP_SECONDS + 1
    removed = store.remove_stale_temp_files(now=later)
    assert [t.name for t in removed] == [temp] and url_store.names() == []
    # The same through opening: a temporary object past the grace period goes.
    url_store.put_bytes(".e.mcap.0123abcd.tmp", b"half an upload")
    _age(url_store, ".e.mcap.0123abcd.tmp", STALE_TEMP_SECONDS + 60)
    SegmentStore(url_store.root, sweep_temp=False)
    assert url_store.names() == [".e.mcap.0123abcd.tmp"]
    SegmentStore(url_store.root)
    assert url_store.names() == []


_KILLED_BEFORE_PUBLISHING = """
import os, sys
import numpy as np
import server.store.objects as objects
from server.store import SegmentStore
from server.store.synthetic import random_segment
objects.ObjectDirectory._publish = lambda *a: os._exit(17)   # dies with the upload done
rng = np.random.default_rng(0)
batch = [random_segment(rng, 10, 3, segment_id=f"crash-{i}") for i in range(3)]
SegmentStore(sys.argv[1]).write_segments(batch, name="crashed.mcap")
"""


def test_a_writer_killed_before_publishing_leaves_only_a_temp(tmp_path):
    store_dir = tmp_path / "store"
    store_dir.mkdir()
    url = f"file://{store_dir}"
    store = SegmentStore(url)
    store.write_segments(segs(5, n=2))
    proc = subprocess.run(
        [sys.executable, "-c", _KILLED_BEFORE_PUBLISHING, url],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 17, proc.stderr
    assert not (store_dir / "crashed.mcap").exists()
    (left,) = store.stale_temp_files()
    assert left.name.startswith(".crashed.mcap.") and left.size > 0
    assert len(SegmentStore(url).list_segments()) == 2
    with pytest.raises(SegmentNotFound):
        store.get("crash-0")
    assert [t.name for t in store.remove_stale_temp_files(now=time.time() + 7200)] == [left.name]


def test_an_existing_name_is_never_overwritten(url_store, monkeypatch):
    store = SegmentStore(url_store.root)
    url_store.write_file("x.mcap", segs(6, run="first"))
    before = url_store.get_bytes("x.mcap")
    with pytest.raises(FileExistsError, match="x.mcap.*already exists"):
        store.write_segments(segs(7, run="second"), name="x.mcap")
    assert url_store.names() == ["x.mcap"] and url_store.get_bytes("x.mcap") == before
    # Another replica publishes the same name while our upload runs (after our check):
    # the exclusive publish (a hard link on file://, pipe_file(mode="create") elsewhere)
    # refuses instead of overwriting it.
    real = url_store.fs.pipe_file

    def racing(path, data, **kwargs):
        if path.endswith(".tmp"):
            url_store.write_file("w.mcap", segs(17, run="other replica"))
            racing.theirs = url_store.get_bytes("w.mcap")
        return real(path, data, **kwargs)

    monkeypatch.setattr(url_store.fs, "pipe_file", racing)
    with pytest.raises(FileExistsError, match="w.mcap.*appeared while writing"):
        store.write_segments(segs(7, run="second"), name="w.mcap")
    monkeypatch.undo()
    assert url_store.get_bytes("w.mcap") == racing.theirs
    assert url_store.names() == ["w.mcap", "x.mcap"]  # and no temporary object is left


def test_errors_of_a_service_store_name_no_url(url_store):
    store = SegmentStore(url_store.root, paths_in_errors=False)
    batch = segs(8)
    store.write_segments(batch, name="y.mcap")
    root = str(url_store.root)
    for call, error in (
        (lambda: store.get("nope"), SegmentNotFound),
        (lambda: store.write_segments(batch[:1], name="z.mcap"), DuplicateSegmentError),
        (lambda: store.write_segments(segs(9), name="y.mcap"), FileExistsError),
    ):
        with pytest.raises(error) as info:
            call()
        assert root not in str(info.value) and url_store.base not in str(info.value)
    with pytest.raises(FileNotFoundError) as info:
        SegmentStore(url_store.child("missing").root, paths_in_errors=False)
    assert root not in str(info.value)


def test_urls_are_shown_without_credentials():
    assert redact_url("s3://KEY:SECRET@bucket/prefix?token=x") == "s3://bucket/prefix"
    assert redact_url("memory:///a/b") == "memory:///a/b"
    assert redact_url("file:///srv/store") == "file:///srv/store"


# --- replicas ---------------------------------------------------------------------------


def test_a_second_replica_sees_what_the_first_wrote(store_backend):
    first = SegmentStore(store_backend.root)
    second = SegmentStore(store_backend.root, paths_in_errors=False)
    a, b = segs(10, run="a"), segs(11, run="b")
    first.write_segments(a)
    assert second.get(a[1].segment_id) == a[1]  # an unknown id: one listing, then read
    second.write_segments(b)
    assert first.get(b[0].segment_id) == b[0]
    assert (
        {r.segment_id for r in first.list_segments()}
        == {s.segment_id for s in a + b}
        == {r.segment_id for r in second.list_segments()}
    )
    with pytest.raises(DuplicateSegmentError, match=r"in segments-[0-9a-f]{16}\.mcap\)$"):
        second.write_segments(a[:1], name="again.mcap")


# --- reads: the index once per file, chunks on demand -------------------------------------


def _count_requests(monkeypatch, fs) -> list[str]:
    """The store's read calls on ``fs`` (a cat_ranges is one call: on S3 its ranges go out
    at once; fsspec's generic one calls cat_file per range, not counted again)."""
    calls: list[str] = []
    inside = [False]
    for method in ("cat_file", "cat_ranges"):
        real = getattr(fs, method)

        def counting(*args, _real=real, _name=method, **kwargs):
            if inside[0]:
                return _real(*args, **kwargs)
            calls.append(_name)
            inside[0] = True
            try:
                return _real(*args, **kwargs)
            finally:
                inside[0] = False

        monkeypatch.setattr(fs, method, counting)
    return calls


def test_a_file_is_indexed_in_one_request_and_a_segment_read_in_one(url_store, monkeypatch):
    small = segs(12, n=2, length=5)
    big = segs(13, n=24, length=80, humans=10, run="big")
    writer = SegmentStore(url_store.root)
    writer.write_segments(small, name="small.mcap")
    writer.write_segments(big, name="big.mcap")
    sizes = {f.name: f.size for f in writer.files()}
    assert sizes["small.mcap"] <= TAIL_GUESS < sizes["big.mcap"]
    calls = _count_requests(monkeypatch, url_store.fs)
    store = SegmentStore(url_store.root, cache_size=0)
    # small.mcap: the whole file in one cat_file; big.mcap: its head and tail in one
    # cat_ranges (which holds the footer, the summary and the metadata records).
    assert sorted(calls) == ["cat_file", "cat_ranges"]
    calls.clear()
    assert store.read(big[5].segment_id) == big[5]  # the summary once, then the chunk
    assert len(calls) == 2
    for seg in big[6:9]:
        calls.clear()
        assert store.read(seg.segment_id) == seg
        assert calls == ["cat_file"]  # only that segment's chunk: the summary is cached
    assert store.summary_cache_info().loads == 1


def test_a_damaged_object_is_reported_by_its_url(url_store, tmp_path):
    url_store.put_bytes("bad.mcap", b"\x89MCAP0\r\n" + b"x" * 100)
    with pytest.raises(CorruptStoreFile, match=r"bad\.mcap") as info:
        SegmentStore(url_store.root)
    assert str(info.value).startswith(f"corrupt segment file '{url_store.root}/bad.mcap'")
    assert info.value.path.name == "bad.mcap"


# --- configuration -------------------------------------------------------------------------


def test_the_store_setting_takes_a_url_or_a_directory():
    assert Settings.from_env({"FAPL_STORE_DIR": "s3://bucket/fapl"}).store_dir == "s3://bucket/fapl"
    assert Settings.from_env({"FAPL_STORE_DIR": "runs/store"}).store_dir == Path("runs/store")
    assert store_location("memory://x") == "memory://x"
    from fapl.cli import build_parser

    args = build_parser().parse_args(["worker", "--store", "s3://bucket/fapl"])
    assert args.store == "s3://bucket/fapl"
    assert build_parser().parse_args(["worker", "--store", "st"]).store == Path("st")


@pytest.mark.skipif(importlib.util.find_spec("s3fs") is not None, reason="s3fs is installed")
def test_s3_without_s3fs_says_what_to_install(make_api):
    with pytest.raises(ImportError, match="install s3fs"):
        SegmentStore("s3://some-bucket/fapl")
    api = make_api(store_dir="s3://some-bucket/fapl")
    api.add_segments(1)
    r = api.client.get(f"{V}/segments/seg-0/records", headers=api.admin)
    assert r.status_code == 503 and "segment store is not available" in r.json()["detail"]
    assert "some-bucket" not in r.text


# --- the service over a URL store ------------------------------------------------------------


def _register(post, seg, store_file: str) -> None:
    meta = seg.meta
    row = {
        "id": meta.segment_id,
        "episode": meta.episode,
        "source": meta.source,
        "start_step": meta.start_step,
        "length": meta.length,
        "store_file": store_file,
    }
    r = post(f"{V}/segments", json={"segments": [row]})
    assert r.status_code == 200, r.text


@pytest.fixture
def memory_store(tmp_path):
    yield from make_backend("memory", tmp_path)


def test_the_api_replays_from_a_memory_store(make_api, memory_store):
    backend = memory_store
    seg = segs(14, n=1)[0]
    path = SegmentStore(backend.root).write_segments([seg])
    api = make_api(gold_rate=0.0, store_dir=backend.root)
    _register(lambda url, **kw: api.client.post(url, headers=api.admin, **kw), seg, path.name)
    r = api.client.get(f"{V}/segments/{seg.segment_id}/records", headers=api.admin)
    assert r.status_code == 200, r.text
    assert [json.loads(x) for x in r.text.splitlines()] == [x.to_json() for x in seg.records]


def test_fapl_serve_replays_from_a_file_url_store(served, tmp_path):
    """``fapl serve --store file://…`` (a subprocess: memory:// is per process) serves the
    records of a segment a trainer published to the same URL."""
    store_dir = tmp_path / "url-store"
    store_dir.mkdir()
    url = f"file://{store_dir}"
    seg = segs(15, n=1, length=20)[0]
    path = SegmentStore(url).write_segments([seg])
    db_url = f"sqlite:///{tmp_path / 'fapl.sqlite3'}"
    with served(db_url, tmp_path, "--store", url, "--gold-rate", "0") as s:
        headers = {"Authorization": f"Bearer {s.admin_token}"}
        with httpx.Client(base_url=s.base_url, headers=headers, timeout=30) as c:
            _register(c.post, seg, path.name)
            r = c.get(f"{V}/segments/{seg.segment_id}/records")
            assert r.status_code == 200, r.text
            lines = [json.loads(x) for x in r.text.splitlines()]
            assert lines == [x.to_json() for x in seg.records]
            # A second segment published while the service runs is served too.
            later = segs(16, n=1, run="later")[0]
            _register(c.post, later, SegmentStore(url).write_segments([later]).name)
            r = c.get(f"{V}/segments/{later.segment_id}/records?view=rater")
            assert r.status_code == 200 and len(r.text.splitlines()) == later.meta.length


def test_the_trainer_publishes_to_a_url_store(memory_store, monkeypatch):
    """A FAPL job labelled by the service opens the store its worker was given, URL or
    directory (TrainConfig.service_store), and its pairs' files land there."""
    from trainer.config import TrainConfig
    from trainer.preference.loop import _service_source

    monkeypatch.setenv("FAPL_TOKEN", "t" * 32)
    cfg = TrainConfig.from_dict(
        {
            "algo": "fapl",
            "rater": "service",
            "service_url": "http://127.0.0.1:9",
            "service_run": 1,
            "service_store": memory_store.root,
        }
    )
    source = _service_source(cfg)
    assert source.store.root == memory_store.root
    batch = segs(18)
    assert source.store.write_segments(batch).name in memory_store.names()
    assert SegmentStore(memory_store.root).get(batch[0].segment_id) == batch[0]
