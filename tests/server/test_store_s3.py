"""The URL store on ``s3://`` through the real s3fs, against moto's S3 server on loopback.

Optional: skipped unless s3fs (>= 2024.12) and moto[server] are installed, which the
project does not require (``pip install 's3fs>=2024.12' 'moto[server]'`` to run it). moto is
an emulator: it honours ``If-None-Match: *`` as AWS does, but says nothing of a given
S3-compatible server (docs/deploy.md)."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

from server.store import DuplicateSegmentError, SegmentStore  # noqa: E402
from server.store.synthetic import random_segment  # noqa: E402


@pytest.fixture(scope="module")
def endpoint():
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


@pytest.fixture
def s3(endpoint, monkeypatch, request):
    """A fresh bucket; returns (url of a prefix in it, storage options, the s3fs fs)."""
    import s3fs

    for name, value in (("AWS_ACCESS_KEY_ID", "test"), ("AWS_SECRET_ACCESS_KEY", "test")):
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    options = {"endpoint_url": endpoint}
    fs = s3fs.S3FileSystem(**options)
    bucket = f"fapl-{request.node.name.replace('_', '-')[:40].lower()}-{time.time_ns() % 10**6}"
    fs.mkdir(bucket)
    return f"s3://{bucket}/store", options, fs, f"{bucket}/store"


def segs(seed: int, n: int = 3, run: str = "r") -> list:
    rng = np.random.default_rng(seed)
    return [random_segment(rng, length=15, n_humans=3, run=run, episode=i) for i in range(n)]


def names(fs, prefix: str) -> list[str]:
    fs.invalidate_cache(prefix)
    try:
        return sorted(p.rsplit("/", 1)[1] for p in fs.ls(prefix, detail=False))
    except FileNotFoundError:
        return []


def test_write_read_and_a_second_replica(s3):
    url, options, fs, prefix = s3
    first = SegmentStore(url, storage_options=options)  # an empty prefix of a bucket
    assert first.list_segments() == []
    batch = segs(1)
    path = first.write_segments(batch)
    assert names(fs, prefix) == [path.name] and path.identity[1]  # its ETag
    second = SegmentStore(url, storage_options=options, paths_in_errors=False)
    assert [second.read(s.segment_id) for s in batch] == batch
    assert second.summary_cache_info().loads == 1
    more = segs(2, run="more")
    second.write_segments(more)
    assert first.get(more[0].segment_id) == more[0]
    with pytest.raises(DuplicateSegmentError):
        second.write_segments(batch[:1], name="again.mcap")


def test_the_conditional_put_refuses_a_taken_name(s3, monkeypatch):
    url, options, fs, prefix = s3
    store = SegmentStore(url, storage_options=options)
    store.write_segments(segs(3), name="x.mcap")
    before = fs.cat_file(f"{prefix}/x.mcap")
    directory = store._files_of
    real = directory.fs.exists
    # Skip the early check, as if another replica published between it and our PUT.
    monkeypatch.setattr(
        directory.fs, "exists", lambda p, **kw: False if p.endswith("x.mcap") else real(p, **kw)
    )
    with pytest.raises(FileExistsError, match="appeared while writing"):
        store.write_segments(segs(4, run="other"), name="x.mcap")
    monkeypatch.undo()
    assert fs.cat_file(f"{prefix}/x.mcap") == before
    assert names(fs, prefix) == ["x.mcap"]  # the temporary object was deleted


def test_a_stale_temporary_object_is_swept(s3):
    url, options, fs, prefix = s3
    fs.pipe_file(f"{prefix}/.y.mcap.0123abcd.tmp", b"an upload whose writer died")
    store = SegmentStore(url, storage_options=options)  # fresh: kept
    assert [t.name for t in store.stale_temp_files()] == [".y.mcap.0123abcd.tmp"]
    removed = store.remove_stale_temp_files(now=time.time() + 7200)
    assert [t.name for t in removed] == [".y.mcap.0123abcd.tmp"]
    assert names(fs, prefix) == []


def test_a_missing_bucket_is_reported(s3):
    _, options, _, _ = s3
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SegmentStore("s3://fapl-no-such-bucket/store", storage_options=options)
