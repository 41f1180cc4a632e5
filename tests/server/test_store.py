"""The segment store on real files: round trips, indexed reads, atomicity, cache, threads,
and every kind of bad input or damaged file.

Tests of a ``SegmentStore`` take ``store_backend`` and run on each kind of root: a local
directory, ``file://`` and ``memory://`` (tests/server/store_backends.py); tests of the file
format itself (``write_segments``, ``read_file_index`` on a path) run on local files."""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import threading
from pathlib import Path

import jsonschema_rs
import numpy as np
import pytest
import zstandard
from mcap.reader import SeekingReader

import server.store.objects as objects_mod
import server.store.reader as reader_mod
import server.store.writer as writer_mod
from envsim.record import StepEvents, StepRecord
from server.store import (
    BLOCK_NS,
    SCENE_TOPIC,
    STEP_TOPIC,
    CorruptStoreFile,
    DuplicateSegmentError,
    InvalidSegmentError,
    LRUCache,
    Segment,
    SegmentMeta,
    SegmentNotFound,
    SegmentStore,
    read_file_index,
    read_segment,
    write_segments,
)
from server.store.scene import scene_json_schema
from server.store.schemas import meta_to_metadata, metadata_to_meta, step_json_schema
from server.store.segment import SegmentStats
from server.store.synthetic import random_records, random_segment

REPO = Path(__file__).resolve().parents[2]


def make_batch(seed: int, n: int = 4, run: str = "run-a") -> list[Segment]:
    """n segments of varied length, humans (including none) and sources."""
    rng = np.random.default_rng(seed)
    sources = ["exploration", "policy", "temporary", "expert"]
    out = []
    for i in range(n):
        out.append(
            random_segment(
                rng,
                length=int(rng.integers(5, 30)),
                n_humans=[5, 0, 3, 10][i % 4],
                run=run,
                episode=i,
                source=sources[i % 4],
                start_step=int(rng.integers(0, 50)),
            )
        )
    return out


def chunk_ranges(path: Path) -> list[tuple[int, int, int, int]]:
    """(file start, file end, first log time, last log time) of every chunk and its message
    indexes, from the summary (read with the mcap library directly, not the store)."""
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    out = []
    for c in summary.chunk_indexes:
        end = c.chunk_start_offset + c.chunk_length + c.message_index_length
        out.append((c.chunk_start_offset, end, c.message_start_time, c.message_end_time))
    return out


@pytest.fixture
def recorded_reads(monkeypatch):
    """Every byte range the store reads from disk or from a URL store (through its
    exact-read file classes)."""
    log: list[tuple[int, int]] = []

    def opener(path):
        if not isinstance(path, Path):  # a URL store's file
            return path.open_exact(on_read=lambda a, b: log.append((a, b)))
        return reader_mod.ExactFile(path, on_read=lambda a, b: log.append((a, b)))

    monkeypatch.setattr(reader_mod, "_open_binary", opener)
    return log


def overlaps(a: tuple[int, int], b: tuple[int, int]) -> bool:
    return a[0] < b[1] and b[0] < a[1]


# --- round trips ------------------------------------------------------------------------


def test_round_trip_is_exact(store_backend):
    batch = make_batch(1, n=8)
    store = SegmentStore(store_backend.root)
    path = store.write_segments(batch)
    assert path.name.endswith(".mcap") and store_backend.names() == [path.name]
    again = SegmentStore(store_backend.root)  # a fresh process's view: index from the file
    assert [r.segment_id for r in again.list_segments()] == [s.segment_id for s in batch]
    for seg in batch:
        got = again.read(seg.segment_id)
        assert got == seg  # meta (incl. stats) and every record, field by field
        assert [r.to_json() for r in got.records] == [r.to_json() for r in seg.records]
    # Infinite min_distance (no humans) survives the JSON null round trip.
    no_humans = next(s for s in batch if s.meta.n_humans == 0)
    assert math.isinf(again.get(no_humans.segment_id).meta.stats.min_distance)


def test_listing_carries_metadata_and_stats(store_backend):
    batch = make_batch(2, n=4)
    store = SegmentStore(store_backend.root)
    store.write_segments(batch)
    refs = store.list_segments()
    for block, (ref, seg) in enumerate(zip(refs, batch, strict=True)):
        assert ref.meta == seg.meta
        assert ref.block == block and ref.window == (block * BLOCK_NS, (block + 1) * BLOCK_NS)
        stats = ref.meta.stats
        assert stats.ret == math.fsum(r.reward for r in seg.records)
        assert stats.collisions == sum(r.events.collision for r in seg.records)
        assert stats.discomfort_steps == sum(r.events.discomfort for r in seg.records)
        assert stats.success == any(r.events.goal for r in seg.records)
    assert [r.meta.source for r in store.list_segments(source="expert")] == ["expert"]
    assert len(store.list_segments(source=["policy", "temporary"])) == 2
    assert store.list_segments(run="nope") == []
    with pytest.raises(ValueError, match="unknown segment source.*'bogus'"):
        store.list_segments(source="bogus")


def test_metadata_values_are_strings_and_parse_back(tmp_path):
    seg = make_batch(3, n=2)[1]  # the one without humans
    md = meta_to_metadata(seg.meta, block=7)
    assert all(isinstance(v, str) for v in md.values())
    assert md["min_distance"] == "null" and md["block"] == "7"
    assert json.loads(md["return"]) == seg.meta.stats.ret
    meta, block, block_ns = metadata_to_meta(md)
    assert (meta, block, block_ns) == (seg.meta, 7, BLOCK_NS)


def test_demonstration_is_an_expert_segment_with_annotations(store_backend):
    rng = np.random.default_rng(4)
    records = random_records(rng, 40, 5)
    demo = Segment.build(
        records,
        run="demo-session-1",
        episode=0,
        source="expert",
        extra={"rater": "alice", "input": "keyboard"},
    )
    store = SegmentStore(store_backend.root)
    store.write_segments([demo])
    ref = store.locate(demo.segment_id)
    assert ref.meta.source == "expert" and dict(ref.meta.extra) == {
        "rater": "alice",
        "input": "keyboard",
    }
    assert store.get(demo.segment_id) == demo


def test_arrays_match_records_and_are_read_only(store_backend):
    seg = make_batch(5, n=1)[0]
    store = SegmentStore(store_backend.root)
    store.write_segments([seg])
    arr = store.get(seg.segment_id).arrays()
    T, N = seg.meta.length, seg.meta.n_humans
    assert arr.human_position.shape == (T, N, 2) and arr.human_visible.dtype == bool
    assert arr.robot_position.shape == (T, 2) and arr.step.dtype == np.int64
    for k, r in enumerate(seg.records):
        assert tuple(arr.robot_position[k]) == r.robot.position
        assert [tuple(p) for p in arr.human_position[k]] == list(r.humans.position)
        assert arr.reward[k] == r.reward and arr.min_distance[k] == r.events.min_distance
    assert arr.step.tolist() == list(range(seg.meta.start_step, seg.meta.start_step + T))
    with pytest.raises(ValueError, match="read-only"):
        arr.reward[0] = 1.0
    empty = make_batch(5, n=2)[1].arrays()
    assert empty.human_position.shape[1:] == (0, 2)


def test_default_ids_and_file_bytes_are_deterministic(tmp_path):
    a, b = make_batch(6, n=3), make_batch(6, n=3)
    assert [s.segment_id for s in a] == [s.segment_id for s in b]
    assert len({s.segment_id for s in a}) == 3
    other = make_batch(7, n=3)
    assert not {s.segment_id for s in a} & {s.segment_id for s in other}
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    pa = write_segments(tmp_path / "x" / "b.mcap", a)
    pb = write_segments(tmp_path / "y" / "b.mcap", b)
    assert pa.read_bytes() == pb.read_bytes()


# --- schemas ------------------------------------------------------------------------------


def _messages(path: Path, topic: str) -> list[dict]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in SeekingReader(f).iter_messages(topics=[topic])]


def test_messages_validate_against_their_json_schemas(tmp_path):
    path = write_segments(tmp_path / "s.mcap", make_batch(8, n=4))
    step_validator = jsonschema_rs.validator_for(step_json_schema())
    scene_validator = jsonschema_rs.validator_for(scene_json_schema())
    steps = _messages(path, STEP_TOPIC)
    scenes = _messages(path, SCENE_TOPIC)
    assert steps and len(steps) == len(scenes)
    for m in steps:
        step_validator.validate(m)
    for m in scenes:
        scene_validator.validate(m)
    # The schemas do constrain: a pair with three numbers, a null where a number belongs,
    # a missing primitive array are all rejected.
    bad = json.loads(json.dumps(steps[0]))
    bad["record"]["humans"]["position"] = [[0.0, 1.0, 2.0]] * len(bad["record"]["humans"]["radius"])
    assert not step_validator.is_valid(bad)
    bad = json.loads(json.dumps(steps[0]))
    bad["record"]["events"]["min_distance"] = "far"
    assert not step_validator.is_valid(bad)
    bad = json.loads(json.dumps(scenes[0]))
    del bad["entities"][0]["models"]
    assert not scene_validator.is_valid(bad)


_FOXGLOVE_SCALARS = {"boolean", "string", "number", "integer"}


def _foxglove_parseable(schema: dict, where: str) -> None:
    """What Foxglove's JSON-schema channel parser accepts: an object with "properties",
    each property one of its scalar types, an object, or an array of scalars or objects
    (no arrays of arrays, no "null" or multi-types)."""
    assert schema.get("type") == "object", where
    for name, prop in schema["properties"].items():
        t = prop.get("type")
        if t == "object":
            _foxglove_parseable(prop, f"{where}.{name}")
        elif t == "array":
            item_type = prop["items"].get("type")
            assert item_type in _FOXGLOVE_SCALARS | {"object"}, f"{where}.{name}[]: {item_type}"
            if item_type == "object":
                _foxglove_parseable(prop["items"], f"{where}.{name}[]")
        else:
            assert t in _FOXGLOVE_SCALARS, f"{where}.{name}: {t!r}"


def test_schemas_are_within_what_foxglove_parses():
    _foxglove_parseable(step_json_schema(), "fapl.Step")
    _foxglove_parseable(scene_json_schema(), "foxglove.SceneUpdate")


# --- indexed reads ----------------------------------------------------------------------


def test_listing_reads_no_chunk(store_backend, tmp_path, recorded_reads, monkeypatch):
    batch = make_batch(9, n=6)
    path = write_segments(tmp_path / "s.mcap", batch)
    chunks = chunk_ranges(path)
    store_backend.put_bytes("s.mcap", path.read_bytes())
    assert len(chunks) >= len(batch)

    def no_decompression(*args, **kwargs):
        raise AssertionError("listing decompressed a chunk")

    monkeypatch.setattr(zstandard, "decompress", no_decompression)
    # A URL store fetches the last TAIL_GUESS bytes at once (a file this small, whole:
    # test_store_objects): a small guess shows it too reads nothing but the tail.
    monkeypatch.setattr(objects_mod, "TAIL_GUESS", 64)
    recorded_reads.clear()
    store = SegmentStore(store_backend.root)
    refs = store.list_segments()
    assert [r.segment_id for r in refs] == [s.segment_id for s in batch]
    assert recorded_reads, "the recording wrapper saw no reads at all"
    touched = [r for r in recorded_reads if any(overlaps(r, c[:2]) for c in chunks)]
    assert touched == [], f"listing read chunk bytes: {touched}"
    # Besides the 8-byte leading magic, only the file's tail (metadata records, summary,
    # footer) was read.
    last_chunk_end = max(c[1] for c in chunks)
    assert all(r == (0, 8) or r[0] >= last_chunk_end for r in recorded_reads), recorded_reads


def test_time_window_seek_reads_exactly_one_segment(
    store_backend, tmp_path, recorded_reads, monkeypatch
):
    monkeypatch.setattr(objects_mod, "TAIL_GUESS", 64)  # see test_listing_reads_no_chunk
    batch = make_batch(10, n=5)
    path = write_segments(tmp_path / "s.mcap", batch)
    chunks = chunk_ranges(path)
    store_backend.put_bytes("s.mcap", path.read_bytes())
    refs = SegmentStore(store_backend.root).list_segments()
    for ref, seg in zip(refs, batch, strict=True):
        start, end = ref.window
        mine = [c for c in chunks if start <= c[2] and c[3] < end]
        others = [c for c in chunks if c not in mine]
        assert mine, f"no chunk in block {ref.block}"
        recorded_reads.clear()
        got = read_segment(ref)
        assert got == seg
        read_chunks = {c for c in chunks for r in recorded_reads if overlaps(r, c[:2])}
        assert read_chunks and read_chunks <= set(mine), (ref.block, read_chunks, mine)
        assert not any(overlaps(r, c[:2]) for r in recorded_reads for c in others)
        # The window itself, read with the mcap library, holds this segment and no other.
        with open(path, "rb") as f:
            msgs = list(SeekingReader(f).iter_messages(starting_at=start, ending_before=end))
        assert len(msgs) == 2 * seg.meta.length  # one step + one scene message per step
        ids = {json.loads(m.data)["segment_id"] for _, ch, m in msgs if ch.topic == STEP_TOPIC}
        assert ids == {seg.segment_id}


def test_scene_channel_is_optional(tmp_path):
    batch = make_batch(11, n=2)
    path = write_segments(tmp_path / "s.mcap", batch, scene=False)
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    assert [c.topic for c in summary.channels.values()] == [STEP_TOPIC]
    assert [read_segment(r) for r in read_file_index(path)] == batch


# --- atomic writes ------------------------------------------------------------------------


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    real = writer_mod._write_mcap

    def half_then_fail(stream, segments, **kwargs):
        real(stream, segments[:1], **kwargs)
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(writer_mod, "_write_mcap", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        write_segments(tmp_path / "s.mcap", make_batch(12, n=3))
    assert list(tmp_path.iterdir()) == []


_CRASH_BEFORE_RENAME = """
import os, sys
import numpy as np
from server.store import write_segments
from server.store.synthetic import random_segment
os.link = lambda *a, **k: os._exit(17)   # the process dies just before publishing
rng = np.random.default_rng(0)
write_segments(sys.argv[1], [random_segment(rng, 10, 3, segment_id=f"crash-{i}") for i in range(3)])
"""


def test_crash_before_rename_leaves_no_visible_file(tmp_path):
    store = SegmentStore(tmp_path)
    store.write_segments(make_batch(13, n=2))
    target = tmp_path / "crashed.mcap"
    proc = subprocess.run(
        [sys.executable, "-c", _CRASH_BEFORE_RENAME, str(target)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 17, proc.stderr
    assert not target.exists()
    leftovers = store.stale_temp_files()
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".crashed.mcap.")
    assert leftovers[0].stat().st_size > 0  # a complete-but-unpublished file was there
    store.refresh()
    assert len(store.list_segments()) == 2  # the temp file is not a segment file
    assert len(SegmentStore(tmp_path).list_segments()) == 2
    with pytest.raises(SegmentNotFound):
        store.get("crash-0")


def test_existing_file_is_never_overwritten(tmp_path):
    path = write_segments(tmp_path / "s.mcap", make_batch(14, n=2))
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="s.mcap"):
        write_segments(path, make_batch(15, n=2))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["s.mcap"]


# --- cache ------------------------------------------------------------------------------


def test_lru_evicts_least_recently_used():
    cache: LRUCache[str, int] = LRUCache(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1  # a is now most recent
    cache.put("c", 3)  # evicts b
    assert cache.ordered_keys() == ["a", "c"]
    assert cache.get("b") is None
    assert cache.get_or_load("b", lambda: 20) == 20  # evicts a
    assert cache.ordered_keys() == ["c", "b"]
    info = cache.info()
    assert (info.hits, info.evictions, info.loads, info.size) == (1, 2, 1, 2)
    with pytest.raises(ValueError, match="maxsize"):
        LRUCache(-1)


def test_lru_loads_once_for_concurrent_callers_and_does_not_cache_errors():
    cache: LRUCache[str, object] = LRUCache(4)
    release = threading.Event()
    calls = []

    def slow_load():
        calls.append(1)
        release.wait(10)
        return object()

    results: list[object] = []
    threads = [
        threading.Thread(target=lambda: results.append(cache.get_or_load("k", slow_load)))
        for _ in range(8)
    ]
    for t in threads:
        t.start()
    while cache.info().misses < 8:  # every thread is inside get_or_load
        threading.Event().wait(0.005)
    release.set()
    for t in threads:
        t.join(10)
    assert len(calls) == 1 and len(results) == 8 and len({id(r) for r in results}) == 1

    def failing():
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        cache.get_or_load("bad", failing)
    assert "bad" not in cache
    assert cache.get_or_load("bad", lambda: 5) == 5


def test_store_cache_is_bounded_and_evicts_in_lru_order(store_backend):
    batch = make_batch(16, n=4)
    store = SegmentStore(store_backend.root, cache_size=2)
    store.write_segments(batch)
    a, b, c, _ = (s.segment_id for s in batch)
    first = store.get(a)
    store.get(b)
    assert store.get(a) is first  # served from the cache
    store.get(c)  # evicts b
    info = store.cache_info()
    assert (info.size, info.loads, info.hits, info.evictions) == (2, 3, 1, 1)
    store.get(b)  # must be read again
    assert store.cache_info().loads == 4
    assert store.read(a) == first and store.read(a) is not first  # read() bypasses


# --- concurrency --------------------------------------------------------------------------


def test_concurrent_readers_and_a_writer(store_backend):
    store = SegmentStore(store_backend.root, cache_size=5)
    initial = make_batch(17, n=4, run="r0") + make_batch(18, n=4, run="r1")
    store.write_segments(initial[:4])
    store.write_segments(initial[4:])
    later = [make_batch(19 + i, n=3, run=f"late{i}") for i in range(3)]
    expected = {s.segment_id: s for s in initial + [s for b in later for s in b]}
    errors: list[BaseException] = []
    done = threading.Event()

    def reader(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            ids = [s.segment_id for s in initial]
            for _ in range(60):
                sid = ids[int(rng.integers(len(ids)))]
                assert store.get(sid) == expected[sid]
                if rng.random() < 0.2:
                    for ref in store.list_segments():
                        assert ref.meta == expected[ref.segment_id].meta
                if rng.random() < 0.1:
                    # a segment the writer may or may not have published yet
                    late = later[int(rng.integers(3))][0].segment_id
                    with contextlib.suppress(SegmentNotFound):
                        assert store.get(late) == expected[late]
        except BaseException as exc:  # handed back to the test thread below
            errors.append(exc)

    def writer() -> None:
        try:
            for b in later:
                SegmentStore(store_backend.root).write_segments(b)  # another writer, same store
        except BaseException as exc:
            errors.append(exc)
        finally:
            done.set()

    threads = [threading.Thread(target=reader, args=(s,)) for s in range(6)]
    threads.append(threading.Thread(target=writer))
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert done.is_set()
    assert store.cache_info().size <= 5
    assert {r.segment_id for r in store.list_segments()} == set(expected)
    for sid, seg in expected.items():
        assert store.get(sid) == seg


# --- the store's directory ----------------------------------------------------------------


def test_new_and_removed_files_are_noticed(store_backend):
    store = SegmentStore(store_backend.root)
    a, b = make_batch(20, n=2, run="a"), make_batch(21, n=2, run="b")
    store_backend.write_file("a.mcap", a)  # written behind the store's back
    assert store.get(a[0].segment_id) == a[0]  # an unknown id triggers a refresh
    store_backend.write_file("b.mcap", b)
    assert len(store.list_segments()) == 4
    store.get(b[1].segment_id)
    store_backend.remove("b.mcap")
    with pytest.raises(SegmentNotFound, match=b[0].segment_id):
        store.read(b[0].segment_id)  # the missing file is noticed and the index refreshed
    with pytest.raises(SegmentNotFound, match=b[1].segment_id):
        store.get(b[1].segment_id)  # the refresh also dropped its cached copy
    assert [r.meta.run for r in store.list_segments()] == ["a", "a"]
    store_backend.put_bytes("notes.txt", b"not a segment file")
    store_backend.put_bytes(".hidden.mcap", b"junk")
    assert len(store.list_segments()) == 2


def test_duplicate_ids_are_refused_or_reported(store_backend, tmp_path):
    store = SegmentStore(store_backend.root)
    batch = make_batch(22, n=2)
    store.write_segments(batch)
    with pytest.raises(DuplicateSegmentError, match=batch[0].segment_id):
        store.write_segments([batch[0]], name="again.mcap")
    with pytest.raises(DuplicateSegmentError, match="appears twice in the batch"):
        write_segments(tmp_path / "twice.mcap", [batch[1], batch[1]])
    store_backend.write_file("zz.mcap", [batch[1]])  # bypassing the store's check
    store.refresh()
    with pytest.raises(DuplicateSegmentError, match="several files.*zz.mcap"):
        store.get(batch[1].segment_id)
    assert store.get(batch[0].segment_id) == batch[0]


def test_unknown_id_and_missing_directory(store_backend):
    store = SegmentStore(store_backend.root)
    with pytest.raises(SegmentNotFound) as info:
        store.get("no-such-segment")
    assert isinstance(info.value, KeyError)
    assert (
        str(info.value)
        == f"unknown segment id 'no-such-segment' in segment store {str(store_backend.root)!r}"
    )
    with pytest.raises(FileNotFoundError, match="does not exist"):
        SegmentStore(store_backend.child("missing").root)
    assert SegmentStore(store_backend.child("made").root, create=True).list_segments() == []
    quiet = SegmentStore(store_backend.root, paths_in_errors=False)
    with pytest.raises(SegmentNotFound) as info:
        quiet.get("no-such-segment")
    assert str(info.value) == "unknown segment id 'no-such-segment' in the segment store"


# --- bad segments ---------------------------------------------------------------------------


def test_bad_segments_are_rejected_with_clear_errors():
    rng = np.random.default_rng(23)
    records = random_records(rng, 6, 2, start_step=10)
    with pytest.raises(InvalidSegmentError, match="unknown segment source 'human'"):
        Segment.build(records, run="r", episode=0, source="human")
    with pytest.raises(InvalidSegmentError, match="empty"):
        Segment.build([], run="r", episode=0, source="policy")
    with pytest.raises(InvalidSegmentError, match="step 13, expected 12"):
        Segment.build(records[:2] + records[3:], run="r", episode=0, source="policy")
    with pytest.raises(InvalidSegmentError, match="segment id"):
        Segment.build(records, run="r", episode=0, source="policy", segment_id="has space")
    with pytest.raises(InvalidSegmentError, match="run must be"):
        Segment.build(records, run="", episode=0, source="policy")
    with pytest.raises(InvalidSegmentError, match="episode must be a non-negative int"):
        Segment.build(records, run="r", episode=-1, source="policy")
    with pytest.raises(InvalidSegmentError, match="extra"):
        Segment.build(records, run="r", episode=0, source="policy", extra={"k": 3})
    other_n = random_records(rng, 1, 3, start_step=16)[0]
    with pytest.raises(InvalidSegmentError, match="3 humans, expected 2"):
        Segment.build(records + [other_n], run="r", episode=0, source="policy")
    late = records[-1]
    same_t = StepRecord(
        step=late.step + 1, t=late.t, robot=late.robot, humans=late.humans, action=late.action
    )
    with pytest.raises(InvalidSegmentError, match="time must increase"):
        Segment.build(records + [same_t], run="r", episode=0, source="policy")
    # A hand-made meta that disagrees with the records: the length, then the stats.
    good = Segment.build(records, run="r", episode=0, source="policy")
    fields = {f: getattr(good.meta, f) for f in good.meta.__dataclass_fields__}
    with pytest.raises(InvalidSegmentError, match="length is 7 but its records give 6"):
        Segment(meta=SegmentMeta(**{**fields, "length": 7}), records=records)
    wrong_stats = SegmentStats(**{**good.meta.stats.__dict__, "collisions": 99})
    with pytest.raises(InvalidSegmentError, match="stats"):
        Segment(meta=SegmentMeta(**{**fields, "stats": wrong_stats}), records=records)
    with pytest.raises(InvalidSegmentError, match="non-empty sequence"):
        write_segments("/tmp/never.mcap", [])
    with pytest.raises(ValueError, match="must end in .mcap"):
        write_segments("/tmp/never.txt", [good])


def test_bad_input_is_caught_as_value_error():
    # Callers that only know builtins still catch the store's errors.
    with pytest.raises(ValueError):
        Segment.build(
            random_records(np.random.default_rng(0), 2, 1),
            run="r",
            episode=0,
            source="unknown",
        )


# --- damaged files -------------------------------------------------------------------------


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_truncated_file_is_reported_by_name(store_backend, tmp_path):
    path = write_segments(tmp_path / "t.mcap", make_batch(24, n=3))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 100])
    with pytest.raises(CorruptStoreFile, match=r"t\.mcap.*no MCAP magic at the end"):
        read_file_index(path)
    store_backend.put_bytes("t.mcap", path.read_bytes())
    with pytest.raises(CorruptStoreFile, match=r"t\.mcap.*no MCAP magic at the end"):
        SegmentStore(store_backend.root)
    path.write_bytes(data[:20])
    with pytest.raises(CorruptStoreFile, match="too short"):
        read_file_index(path)
    path.write_bytes(b"not an mcap file at all, just some text that is long enough" * 3)
    with pytest.raises(CorruptStoreFile, match="magic"):
        read_file_index(path)


def test_summary_damage_fails_its_crc(tmp_path):
    path = write_segments(tmp_path / "s.mcap", make_batch(25, n=2))
    with open(path, "rb") as f:
        f.seek(-(29 + 8), os.SEEK_END)
        summary_start = int.from_bytes(f.read(29)[9:17], "little")
    _flip(path, summary_start + 40)
    with pytest.raises(CorruptStoreFile, match="summary section fails its CRC"):
        read_file_index(path)


def test_chunk_damage_fails_the_segment_read_not_the_listing(store_backend, tmp_path):
    batch = make_batch(26, n=3)
    path = write_segments(tmp_path / "s.mcap", batch)
    chunks = chunk_ranges(path)
    start = chunks[1][0]
    _flip(path, start + 60)  # inside the compressed data of segment 1's chunk
    store_backend.put_bytes("s.mcap", path.read_bytes())
    store = SegmentStore(store_backend.root)
    assert len(store.list_segments()) == 3  # the index is intact
    assert store.get(batch[0].segment_id) == batch[0]
    with pytest.raises(CorruptStoreFile, match=rf"s\.mcap.*{batch[1].segment_id}"):
        store.get(batch[1].segment_id)
    assert store.get(batch[2].segment_id) == batch[2]


def test_unfinished_file_has_no_index(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "u.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("fapl.segment:x", {"format_version": "1"})
        w.flush()  # a writer that died before finish(): no summary, no footer
    with pytest.raises(CorruptStoreFile, match=r"u\.mcap.*no MCAP magic at the end"):
        read_file_index(path)


def test_bad_metadata_in_a_file_is_named(tmp_path):
    from mcap.writer import Writer

    seg = make_batch(27, n=1)[0]
    md = meta_to_metadata(seg.meta, block=0)
    path = tmp_path / "m.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("fapl.Step", "jsonschema", b"{}")
        w.register_channel(STEP_TOPIC, "json", sid)
        w.add_metadata(f"fapl.segment:{seg.segment_id}", {**md, "source": "aliens"})
        w.finish()
    with pytest.raises(CorruptStoreFile, match="m.mcap.*unknown segment source 'aliens'"):
        read_file_index(path)


def test_skip_mode_keeps_the_good_files(store_backend, tmp_path):
    good = make_batch(28, n=2)
    store_backend.write_file("good.mcap", good)
    bad = write_segments(tmp_path / "bad.mcap", make_batch(29, n=2))
    store_backend.put_bytes("bad.mcap", bad.read_bytes()[:-50])
    store = SegmentStore(store_backend.root, on_corrupt="skip")
    assert [r.segment_id for r in store.list_segments()] == [s.segment_id for s in good]
    assert [p.name for p in store.corrupt_files()] == ["bad.mcap"]
    assert [p.name for p in store.files()] == ["good.mcap"]
    assert [str(p) for p in store.files()] == [f"{store_backend.root}/good.mcap"]
    with pytest.raises(ValueError, match="on_corrupt"):
        SegmentStore(store_backend.root, on_corrupt="ignore")


def test_events_survive_round_trip(tmp_path):
    # Every event flag set somewhere, including a collision and reaching the goal.
    rng = np.random.default_rng(30)
    records = random_records(rng, 4, 2)
    flagged = [
        StepRecord(
            step=r.step,
            t=r.t,
            robot=r.robot,
            humans=r.humans,
            action=r.action,
            reward=r.reward,
            events=StepEvents(
                collision=k == 0, goal=k == 3, timeout=k == 3, discomfort=k == 1, min_distance=-0.1
            ),
        )
        for k, r in enumerate(records)
    ]
    seg = Segment.build(flagged, run="r", episode=0, source="policy")
    assert seg.meta.stats.collisions == 1 and seg.meta.stats.success and seg.meta.stats.timeout
    path = write_segments(tmp_path / "e.mcap", [seg])
    assert read_segment(read_file_index(path)[0]) == seg


def test_docs_describe_every_metadata_key():
    from server.store.schemas import METADATA_KEYS

    text = (REPO / "docs" / "segment-store.md").read_text()
    missing = [key for key in METADATA_KEYS if f"| `{key}` |" not in text]
    assert missing == [], f"docs/segment-store.md does not describe {missing}"


def test_simulator_episodes_round_trip(store_backend):
    # Records from the real crowd simulator, not just synthetic ones: one whole episode
    # per segment, driving straight at the goal through the crowd.
    from envsim.env import CrowdEnv

    env = CrowdEnv(preset="fapl", humans=5)
    segments = []
    for episode in range(2):
        env.reset(seed=100 + episode)
        records = []
        for _ in range(60):
            robot = env.full_state().robot
            to_goal = np.subtract(robot.goal, robot.position)
            action = to_goal / max(float(np.hypot(*to_goal)), 1e-9)
            _, _, terminated, truncated, _ = env.step(action)
            records.append(env.step_record)
            if terminated or truncated:
                break
        segments.append(Segment.build(records, run="sim", episode=episode, source="policy"))
    store = SegmentStore(store_backend.root)
    store.write_segments(segments)
    for seg in segments:
        assert store.read(seg.segment_id) == seg
        assert seg.meta.n_humans == 5
