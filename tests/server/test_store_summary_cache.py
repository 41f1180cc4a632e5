"""The segment store's cache of parsed file summaries: one parse per file, and never a
summary of another file (replaced or rewritten under the same name). Store-level tests run on
each kind of root (``store_backend``: a directory, ``file://``, ``memory://``)."""

from __future__ import annotations

import os

import numpy as np
import pytest

import server.store.reader as reader_mod
from server.store import CorruptStoreFile, SegmentStore, read_file_index, read_segment
from server.store.reader import read_summary
from server.store.synthetic import random_segment


def batch(seed: int, n: int, run: str = "r") -> list:
    rng = np.random.default_rng(seed)
    return [
        random_segment(rng, length=int(rng.integers(3, 12)), n_humans=2, run=run, episode=i)
        for i in range(n)
    ]


@pytest.fixture
def summary_parses(monkeypatch):
    """How many times a summary is parsed from a file (by any reader path)."""
    calls = [0]
    original = reader_mod._summary

    def counting(reader, path):
        calls[0] += 1
        return original(reader, path)

    monkeypatch.setattr(reader_mod, "_summary", counting)
    return calls


def test_reads_of_one_file_parse_its_summary_once(store_backend, summary_parses):
    segments = batch(1, 12)
    SegmentStore(store_backend.root, create=True).write_segments(segments, name="a.mcap")
    # No decoded-segment cache: every get reads.
    store = SegmentStore(store_backend.root, cache_size=0)
    summary_parses[0] = 0
    for _ in range(2):
        for seg in segments:
            assert store.read(seg.segment_id) == seg
            assert store.get(seg.segment_id) == seg
    assert summary_parses[0] == 1
    info = store.summary_cache_info()
    assert (info.loads, info.size) == (1, 1)
    assert info.hits == 4 * len(segments) - 1


def test_summary_cache_is_bounded_by_files(store_backend, summary_parses):
    a, b = batch(2, 3, "a"), batch(3, 3, "b")
    writer = SegmentStore(store_backend.root, create=True)
    writer.write_segments(a, name="a.mcap")
    writer.write_segments(b, name="b.mcap")
    store = SegmentStore(store_backend.root, cache_size=0, summary_cache_size=1)
    summary_parses[0] = 0
    for seg in (a[0], a[1], b[0], b[1], a[2]):
        assert store.read(seg.segment_id) == seg
    assert summary_parses[0] == 3  # a, then b evicts a, then a again
    assert store.summary_cache_info().size == 1


def test_a_replaced_file_is_read_with_its_own_summary(store_backend, tmp_path):
    """Same name, other content: the store re-indexes it and never seeks with the old
    summary (the offsets would point into other chunks)."""
    old, new = batch(4, 4, "old"), batch(5, 6, "new")
    SegmentStore(store_backend.root, create=True).write_segments(old, name="x.mcap")
    store = SegmentStore(store_backend.root, cache_size=0)
    assert store.read(old[1].segment_id) == old[1]
    # Replace x.mcap: a new file renamed over the old name (an object overwritten).
    staging = tmp_path / "staging"
    SegmentStore(staging, create=True).write_segments(new, name="x.mcap")
    if store_backend.kind == "dir":
        os.replace(staging / "x.mcap", store_backend.root / "x.mcap")
    else:
        store_backend.put_bytes("x.mcap", (staging / "x.mcap").read_bytes())
    assert [r.segment_id for r in store.list_segments()] == [s.segment_id for s in new]
    for seg in new:
        assert store.read(seg.segment_id) == seg
    assert store.summary_cache_info().size == 1  # the old file's summary was dropped


def test_a_stale_summary_is_ignored(tmp_path):
    """read_segment given the summary of another file (same path, replaced) reads the
    file's own summary instead of seeking with the stale one."""
    path = tmp_path / "x.mcap"
    old, new = batch(6, 3, "old"), batch(7, 5, "new")
    SegmentStore(tmp_path, create=True).write_segments(old, name="x.mcap")
    stale = read_summary(path)
    staging = tmp_path / "staging"
    SegmentStore(staging, create=True).write_segments(new, name="x.mcap")
    os.replace(staging / "x.mcap", path)
    refs = read_file_index(path)
    assert stale.identity != read_summary(path).identity
    assert [read_segment(ref, stale) for ref in refs] == new
    assert [read_segment(ref, read_summary(path)) for ref in refs] == new


def test_chunk_damage_is_still_caught_with_a_cached_summary(store_backend):
    segments = batch(8, 3)
    SegmentStore(store_backend.root, create=True).write_segments(segments, name="d.mcap")
    store = SegmentStore(store_backend.root, cache_size=0)
    ref = store.locate(segments[1].segment_id)
    index = read_summary(ref.path).summary.chunk_indexes
    chunk = next(c for c in index if ref.window[0] <= c.message_start_time < ref.window[1])
    # Flip one byte inside that chunk's compressed records (same size, same place).
    data = bytearray(store_backend.get_bytes("d.mcap"))
    data[chunk.chunk_start_offset + 60] ^= 0xFF
    store_backend.put_bytes("d.mcap", bytes(data))
    assert store.read(segments[0].segment_id) == segments[0]  # caches the summary
    assert store.summary_cache_info().size == 1
    # Reads with the cached summary still check every chunk's CRC.
    with pytest.raises(CorruptStoreFile, match=segments[1].segment_id):
        store.read(segments[1].segment_id)
    assert store.read(segments[2].segment_id) == segments[2]
    assert store.summary_cache_info().loads == 1
