"""Dataset export on a real database (SQLite and PostgreSQL) and a real segment store:
round trips in both formats, datasets.load_dataset, snapshot, pseudonyms, the CLI and the
admin routes."""

from __future__ import annotations

import datetime as dt
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from server.agreement import agreement_report
from server.auth import create_rater
from server.db import Database, upgrade
from server.db.models import Judgement, Query, Segment
from server.export.dataset import export_dataset
from server.export.pseudonyms import pseudonym
from server.export.tables import LABEL_CONVENTION
from server.store import SegmentStore
from server.store.synthetic import random_segment

SALT = b"a-deployment-secret-of-some-length"
T0 = dt.datetime(2024, 5, 1, 12, 0, 0, 123456, tzinfo=dt.UTC)


@dataclass
class Dataset:
    db: Database
    store: SegmentStore
    store_dir: Path
    raters: dict[str, tuple[int, str]]  # name -> (id, token)
    queries: dict[int, tuple[str, str, float | None]]  # id -> (a, b, gold)
    judgements: list[dict]  # what was inserted, in id order


# (query index, rater name, preference, display order, time to decide in ms)
JUDGEMENTS = [
    (0, "ann", 1.0, "AB", 1200),
    (0, "bob", 1.0, "BA", 3400),
    (0, "cat", 0.5, "AB", 800),
    (1, "ann", 0.0, "BA", 15000),
    (1, "bob", 0.0, "AB", 0),
    (2, "ann", 1.0, "AB", 2100),  # gold, answer 1.0
    (2, "cat", 0.0, "BA", 999),
    (3, "bob", 0.5, "BA", 4321),  # judged once: not pairable
    (4, "ann", 0.0, "AB", 10),
    (4, "bob", 0.5, "AB", 20),
    (4, "cat", 0.0, "BA", 30),
]


def build_dataset(db_url: str, tmp_path: Path) -> Dataset:
    """Six stored segments (0, 1, 3 and 5 humans, 3-12 steps), five queries (one gold),
    three raters, the judgements above, inserted through the ORM with chosen display orders."""
    rng = np.random.default_rng(7)
    segments = [
        random_segment(rng, length=int(rng.integers(3, 13)), n_humans=n, run="run-x", episode=i)
        for i, n in enumerate([0, 1, 3, 5, 3, 1])
    ]
    store_dir = tmp_path / "store"
    store = SegmentStore(store_dir, create=True)
    store.write_segments(segments[:4], name="a.mcap")
    store.write_segments(segments[4:], name="b.mcap")
    db = Database(db_url)
    upgrade(db)
    raters = {}
    pairs = [(0, 1, None), (2, 3, None), (4, 5, 1.0), (1, 2, None), (3, 0, None)]
    with db.write() as s:
        for name in ("ann", "bob", "cat"):
            r, token = create_rater(s, name, "rater")
            raters[name] = (r.id, token)
        for seg in segments:
            m = seg.meta
            s.add(
                Segment(
                    id=m.segment_id,
                    episode=m.episode,
                    source=m.source,
                    start_step=m.start_step,
                    length=m.length,
                    store_file="a.mcap",
                )
            )
        s.flush()
        qids = []
        for a, b, gold in pairs:
            q = Query(
                segment_a_id=segments[a].segment_id,
                segment_b_id=segments[b].segment_id,
                required_judgements=3,
                is_gold=gold is not None,
                gold_preference=gold,
            )
            s.add(q)
            s.flush()
            qids.append(q.id)
    inserted = []
    for k, (qi, name, pref, order, ms) in enumerate(JUDGEMENTS):
        with db.write() as s:
            j = Judgement(
                query_id=qids[qi],
                rater_id=raters[name][0],
                preference=pref,
                display_order=order,
                time_to_decide_ms=ms,
                created_at=T0 + dt.timedelta(seconds=k),
            )
            s.add(j)
            s.flush()
            a, b, _ = pairs[qi]
            inserted.append(
                dict(
                    id=j.id,
                    query_id=qids[qi],
                    rater=name,
                    preference=pref,
                    display_order=order,
                    time_to_decide_s=ms / 1000,
                    created_at=T0 + dt.timedelta(seconds=k),
                    segment_a_id=segments[a].segment_id,
                    segment_b_id=segments[b].segment_id,
                    is_gold=pairs[qi][2] is not None,
                )
            )
    queries = {
        qids[i]: (segments[a].segment_id, segments[b].segment_id, g)
        for i, (a, b, g) in enumerate(pairs)
    }
    return Dataset(db, store, store_dir, raters, queries, inserted)


@pytest.fixture
def ds(db_url, tmp_path):
    d = build_dataset(db_url, tmp_path)
    yield d
    d.db.dispose()


def read_rows(path: Path, fmt: str) -> list[dict]:
    if fmt == "parquet":
        return pq.read_table(path).to_pylist()
    return [json.loads(line) for line in path.read_text().splitlines()]


def assert_segment_equal(got: dict, store: SegmentStore, fmt: str) -> None:
    """Every array of an exported segment equals the store's, shape and value."""
    seg = store.read(got["id"])
    m = seg.meta
    assert (got["run"], got["episode"], got["source"]) == (m.run, m.episode, m.source)
    assert (got["start_step"], got["length"], got["n_humans"]) == (
        m.start_step,
        m.length,
        m.n_humans,
    )
    assert got["stats"]["ret"] == m.stats.ret
    assert got["stats"]["collisions"] == m.stats.collisions
    for name, want in seg.arrays().to_dict().items():
        values = got[name]
        if fmt == "jsonl" and name == "min_distance":
            values = [math.inf if v is None else v for v in values]
        arr = np.asarray(values, dtype=want.dtype).reshape(want.shape)
        assert np.array_equal(arr, want), name
    # Shapes survive even with N = 0: (T, 0, 2) has T empty lists.
    assert len(got["human_position"]) == m.length


@pytest.mark.parametrize("fmt", ["parquet", "jsonl"])
def test_round_trip(ds, tmp_path, fmt):
    summary = export_dataset(ds.db, ds.store.read, tmp_path / "out", fmt, salt=SALT)
    assert summary.n_judgements == len(JUDGEMENTS) and summary.n_pairs == 5
    assert summary.as_of_judgement_id == ds.judgements[-1]["id"]
    rows = read_rows(tmp_path / "out" / f"judgements.{fmt}", fmt)

    # Every judgement exactly once, in id order, with its values.
    assert [r["judgement_id"] for r in rows] == [j["id"] for j in ds.judgements]
    pseudonyms = {}
    for got, want in zip(rows, ds.judgements, strict=True):
        for key in ("query_id", "preference", "display_order", "segment_a_id", "segment_b_id"):
            assert got[key] == want[key], key
        assert got["time_to_decide_s"] == pytest.approx(want["time_to_decide_s"])
        assert got["is_gold"] is want["is_gold"]
        created = got["created_at"]
        if fmt == "jsonl":
            created = dt.datetime.fromisoformat(created.replace("Z", "+00:00"))
        assert created == want["created_at"]
        assert got["segment_a"]["id"] == want["segment_a_id"]
        assert got["segment_b"]["id"] == want["segment_b_id"]
        assert_segment_equal(got["segment_a"], ds.store, fmt)
        assert_segment_equal(got["segment_b"], ds.store, fmt)
        pseudonyms.setdefault(want["rater"], set()).add(got["rater"])
    # One stable pseudonym per rater, distinct between raters, never the name or the id.
    assert all(len(p) == 1 for p in pseudonyms.values())
    flat = {next(iter(p)) for p in pseudonyms.values()}
    assert len(flat) == 3
    rater_id = ds.raters["ann"][0]
    assert next(iter(pseudonyms["ann"])) == pseudonym(rater_id, SALT)
    for name, (rid, _) in ds.raters.items():
        assert all(name not in p and p != str(rid) for p in flat)

    # The per-pair aggregate, recomputed here from what was inserted.
    pairs = read_rows(tmp_path / "out" / f"pairs.{fmt}", fmt)
    assert [p["query_id"] for p in pairs] == sorted(ds.queries)
    for p in pairs:
        prefs = [j["preference"] for j in ds.judgements if j["query_id"] == p["query_id"]]
        a, b, gold = ds.queries[p["query_id"]]
        assert (p["segment_a_id"], p["segment_b_id"], p["gold_preference"]) == (a, b, gold)
        assert p["is_gold"] is (gold is not None)
        assert p["n_judgements"] == len(prefs)
        assert (p["n_prefer_a"], p["n_tie"], p["n_prefer_b"]) == tuple(
            prefs.count(v) for v in (1.0, 0.5, 0.0)
        )
        assert p["mean_preference"] == pytest.approx(sum(prefs) / len(prefs))
        m = len(prefs)
        same = sum(prefs.count(v) * (prefs.count(v) - 1) for v in (1.0, 0.5, 0.0))
        assert p["agreement"] == (None if m < 2 else pytest.approx(same / (m * (m - 1))))

    # The metadata: convention, counts, the agreement report over the same judgements.
    meta_text = (tmp_path / "out" / "metadata.json").read_text()
    assert SALT.decode() not in meta_text  # the salt never leaves the deployment
    meta = json.loads(meta_text)
    assert meta["label_convention"] == LABEL_CONVENTION
    assert "1.0 = (1,0)" in meta["label_convention"] and "0.5" in meta["label_convention"]
    assert meta["n_judgements"] == len(JUDGEMENTS) and meta["n_pairs"] == 5
    assert meta["pseudonym"]["scope"] == "deployment"
    expected = agreement_report(
        [(j["query_id"], j["rater"], j["preference"]) for j in ds.judgements],
        gold={q: g for q, (_a, _b, g) in ds.queries.items() if g is not None},
    )
    assert meta["agreement"]["alpha"] == pytest.approx(expected.alpha.alpha)
    assert sorted(r["rater"] for r in meta["agreement"]["raters"]) == sorted(flat)
    if fmt == "parquet":
        schema_meta = pq.read_schema(tmp_path / "out" / "judgements.parquet").metadata
        assert schema_meta[b"fapl.label_convention"].decode() == LABEL_CONVENTION
        embedded = json.loads(schema_meta[b"fapl.metadata"])
        assert embedded["as_of_judgement_id"] == summary.as_of_judgement_id


def test_load_dataset_offline(ds, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    import datasets

    # The variable is read when datasets is first imported; pin the parsed flag as well in
    # case another test imported it before (no network either way).
    monkeypatch.setattr(datasets.config, "HF_DATASETS_OFFLINE", True)
    monkeypatch.setattr(datasets.config, "HF_HUB_OFFLINE", True)
    export_dataset(ds.db, ds.store.read, tmp_path / "out", "parquet", salt=SALT)
    # One load per table: a multi-split load would force one schema on both files.
    j, p = (
        datasets.load_dataset(
            "parquet",
            data_files=str(tmp_path / "out" / f"{name}.parquet"),
            split="train",
            cache_dir=str(tmp_path / "hf-cache"),
        )
        for name in ("judgements", "pairs")
    )
    assert j.num_rows == len(JUDGEMENTS) and p.num_rows == 5
    assert j["preference"] == [x["preference"] for x in ds.judgements]
    assert j["judgement_id"] == [x["id"] for x in ds.judgements]
    # Nested arrays keep their shapes: (T, N, 2) for the humans.
    first = j[0]["segment_b"]
    seg = ds.store.read(ds.judgements[0]["segment_b_id"])
    hp = np.asarray(first["human_position"], dtype=np.float64)
    assert hp.shape == seg.arrays().human_position.shape
    assert np.array_equal(hp, seg.arrays().human_position)


def test_batches_and_snapshot(ds, tmp_path):
    # Small batches: the same rows, one Parquet row group per batch.
    export_dataset(ds.db, ds.store.read, tmp_path / "big", "parquet", salt=SALT)
    export_dataset(
        ds.db,
        ds.store.read,
        tmp_path / "small",
        "parquet",
        salt=SALT,
        batch_size=2,
        segment_cache=1,
    )
    big = pq.read_table(tmp_path / "big" / "judgements.parquet")
    small = pq.ParquetFile(tmp_path / "small" / "judgements.parquet")
    assert small.metadata.num_row_groups == math.ceil(len(JUDGEMENTS) / 2)
    assert small.read().to_pylist() == big.to_pylist()

    # A snapshot cursor: judgements after it are left for the next export.
    cut = ds.judgements[4]["id"]
    summary = export_dataset(ds.db, ds.store.read, tmp_path / "cut", "jsonl", salt=SALT, as_of=cut)
    rows = read_rows(tmp_path / "cut" / "judgements.jsonl", "jsonl")
    assert [r["judgement_id"] for r in rows] == [j["id"] for j in ds.judgements[:5]]
    pairs = read_rows(tmp_path / "cut" / "pairs.jsonl", "jsonl")
    assert sum(p["n_judgements"] for p in pairs) == 5 == summary.n_judgements
    assert (
        json.loads((tmp_path / "cut" / "metadata.json").read_text())["agreement"]["n_judgements"]
        == 5
    )


def test_pseudonym_salts(ds, tmp_path):
    def raters(out):
        return [r["rater"] for r in read_rows(out / "judgements.jsonl", "jsonl")]

    for name in ("s1", "s2"):
        export_dataset(ds.db, ds.store.read, tmp_path / name, "jsonl", salt=SALT)
    assert raters(tmp_path / "s1") == raters(tmp_path / "s2")
    for name in ("r1", "r2"):
        export_dataset(ds.db, ds.store.read, tmp_path / name, "jsonl")
    r1, r2 = raters(tmp_path / "r1"), raters(tmp_path / "r2")
    assert set(r1).isdisjoint(r2)  # a fresh salt per export: not linkable
    assert len(set(r1)) == 3  # but stable within one export
    assert (
        json.loads((tmp_path / "r1" / "metadata.json").read_text())["pseudonym"]["scope"]
        == "export"
    )
    with pytest.raises(ValueError, match="at least 16 bytes, got 10") as err:
        pseudonym(1, b"too-short!")
    assert "too-short" not in str(err.value)  # a secret is never echoed


def test_bad_destination_and_format(ds, tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        export_dataset(ds.db, ds.store.read, tmp_path / "full", "jsonl")
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == ["keep.txt"]
    with pytest.raises(ValueError, match="format must be one of jsonl, parquet"):
        export_dataset(ds.db, ds.store.read, tmp_path / "x", "csv")
    with pytest.raises(ValueError, match="batch_size"):
        export_dataset(ds.db, ds.store.read, tmp_path / "y", "jsonl", batch_size=0)


def test_empty_database_exports_empty_files(db_url, tmp_path):
    db = Database(db_url)
    upgrade(db)
    try:
        (tmp_path / "store").mkdir()
        store = SegmentStore(tmp_path / "store")
        for fmt in ("jsonl", "parquet"):
            s = export_dataset(db, store.read, tmp_path / fmt, fmt)
            assert (s.n_judgements, s.n_pairs, s.as_of_judgement_id) == (0, 0, 0)
            assert read_rows(tmp_path / fmt / f"judgements.{fmt}", fmt) == []
            meta = json.loads((tmp_path / fmt / "metadata.json").read_text())
            assert meta["agreement"]["alpha"] is None
    finally:
        db.dispose()


def test_cli(ds, tmp_path, monkeypatch, capsys):
    from fapl.cli import main

    monkeypatch.setenv("FAPL_PSEUDONYM_SALT", SALT.decode())
    url = ds.db.url.render_as_string(hide_password=False)
    argv = ["export", "--format", "jsonl", "--out", str(tmp_path / "cli")]
    argv += ["--db", url, "--store", str(ds.store_dir)]
    assert main(argv) == 0
    assert f"exported {len(JUDGEMENTS)} judgements of 5 pairs" in capsys.readouterr().out
    rows = read_rows(tmp_path / "cli" / "judgements.jsonl", "jsonl")
    assert rows[0]["rater"] == pseudonym(ds.raters["ann"][0], SALT)
    # The same destination again: refused with a message, exit code 1.
    assert main(argv) == 1
    assert "not empty" in capsys.readouterr().err
    assert main([*argv, "--force", "--format", "parquet"]) == 0


# -- admin routes ---------------------------------------------------------------------------


@pytest.fixture
def admin_api(ds):
    from server.api import create_app
    from server.settings import Settings

    url = ds.db.url.render_as_string(hide_password=False)
    settings = Settings.from_env({}, db_url=url, store_dir=ds.store_dir)
    with ds.db.write() as s:
        _, admin = create_rater(s, "root", "admin")
        _, operator = create_rater(s, "op", "operator")
    with TestClient(create_app(settings, db=ds.db)) as client:
        yield client, admin, operator


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_admin_routes_need_admin(ds, admin_api):
    client, _admin, operator = admin_api
    rater = ds.raters["ann"][1]
    for path in ("/api/v1/admin/agreement", "/api/v1/admin/export?format=jsonl"):
        for token in (rater, operator):
            r = client.get(path, headers=auth(token))
            assert r.status_code == 403, (path, r.text)
            assert r.json()["code"] == "forbidden"
        assert client.get(path).status_code == 401


def test_admin_export_route(ds, admin_api, monkeypatch):
    client, admin, _ = admin_api
    monkeypatch.setenv("FAPL_PSEUDONYM_SALT", SALT.decode())
    r = client.get("/api/v1/admin/export?format=jsonl", headers=auth(admin))
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    as_of = int(r.headers["x-fapl-as-of-judgement-id"])
    lines = [json.loads(x) for x in r.text.splitlines()]
    assert [x["judgement_id"] for x in lines] == [j["id"] for j in ds.judgements]
    assert lines[0]["rater"] == pseudonym(ds.raters["ann"][0], SALT)
    assert_segment_equal(lines[3]["segment_a"], ds.store, "jsonl")

    r = client.get(f"/api/v1/admin/export?format=parquet&as_of={as_of - 2}", headers=auth(admin))
    assert r.status_code == 200
    table = pq.read_table(io.BytesIO(r.content))
    assert table.column("judgement_id").to_pylist() == [j["id"] for j in ds.judgements[:-2]]

    r = client.get("/api/v1/admin/export?format=parquet&table=pairs", headers=auth(admin))
    assert pq.read_table(io.BytesIO(r.content)).num_rows == 5
    r = client.get("/api/v1/admin/export?format=jsonl&table=pairs", headers=auth(admin))
    assert len(r.text.splitlines()) == 5
    r = client.get(f"/api/v1/admin/export?table=metadata&as_of={as_of}", headers=auth(admin))
    meta = r.json()
    assert meta["n_judgements"] == len(JUDGEMENTS) and meta["as_of_judgement_id"] == as_of
    assert meta["label_convention"] == LABEL_CONVENTION

    r = client.get("/api/v1/admin/export?format=csv", headers=auth(admin))
    assert r.status_code == 422


def test_admin_agreement_route(ds, admin_api):
    client, admin, _ = admin_api
    r = client.get("/api/v1/admin/agreement", headers=auth(admin))
    assert r.status_code == 200, r.text
    body = r.json()
    rows = [(j["query_id"], j["rater"], j["preference"]) for j in ds.judgements]
    gold = {q: g for q, (_a, _b, g) in ds.queries.items() if g is not None}
    want = agreement_report(rows, gold=gold)
    assert body["metric"] == "interval"
    assert body["alpha"] == pytest.approx(want.alpha.alpha)
    for metric in ("nominal", "ordinal", "interval"):
        assert body["alphas"][metric]["alpha"] == pytest.approx(want.alphas[metric].alpha)
    by_name = {x["name"]: x for x in body["raters"]}
    for w in want.raters:
        got = by_name[w.rater]
        assert got["rater_id"] == ds.raters[w.rater][0]
        assert got["consensus_agreement"] == w.consensus_agreement
        assert got["gold_agreement"] == w.gold_agreement
        assert got["n_judgements"] == w.n_judgements
    no_gold = client.get(
        "/api/v1/admin/agreement?metric=nominal&include_gold=false", headers=auth(admin)
    ).json()
    want = agreement_report([x for x in rows if x[0] not in gold], metric="nominal")
    assert no_gold["alpha"] == pytest.approx(want.alpha.alpha) and no_gold["n_gold_units"] == 0


def test_operators_read_each_raters_gold_agreement(ds, admin_api):
    """``GET /gold-agreement`` (operators: a trainer weighting raters by reliability) is the
    admin report's gold fields by rater id, as of a judgement id."""
    client, admin, operator = admin_api
    report = client.get("/api/v1/admin/agreement", headers=auth(admin)).json()
    r = client.get("/api/v1/gold-agreement", headers=auth(operator))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["as_of_judgement_id"] == report["as_of_judgement_id"] == ds.judgements[-1]["id"]
    fields = ("rater_id", "n_gold", "gold_agreement", "gold_mean_abs_diff")
    want = [{k: x[k] for k in fields} for x in report["raters"] if x["n_gold"]]
    assert body["raters"] == sorted(want, key=lambda x: x["rater_id"]) and want
    gold_ids = [j["id"] for j in ds.judgements if j["is_gold"]]
    before = client.get(
        f"/api/v1/gold-agreement?as_of={gold_ids[0] - 1}", headers=auth(operator)
    ).json()
    assert before == {"as_of_judgement_id": gold_ids[0] - 1, "raters": []}
    rater = ds.raters["ann"][1]
    assert client.get("/api/v1/gold-agreement", headers=auth(rater)).status_code == 403
