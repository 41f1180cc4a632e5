"""Krippendorff's alpha and per-rater agreement against references and hand-worked examples."""

from __future__ import annotations

from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.agreement import (
    agreement_report,
    alpha_from_unit_counts,
    coincidence_matrix,
    krippendorff_alpha,
    pair_summary,
    rater_agreement,
)

_ = None  # a missing value in the reliability-data matrices below

# Wikipedia's "A computational example" (3 coders x 15 units, values 1..4).
WIKIPEDIA = [
    [_, _, _, _, _, 3, 4, 1, 2, 1, 1, 3, 3, _, 3],
    [1, _, 2, 1, 3, 3, 4, 3, _, _, _, _, _, _, _],
    [_, _, 2, 1, 3, 4, 4, _, 2, 1, 1, 3, 3, _, 4],
]
# Krippendorff (2011), "Computing Krippendorff's Alpha-Reliability", sec. C: 4 observers x 12
# units, values 1..5, with the published alphas below.
KRIPPENDORFF_2011 = [
    [1, 2, 3, 3, 2, 1, 4, 1, 2, _, _, _],
    [1, 2, 3, 3, 2, 2, 4, 1, 2, 5, _, 3],
    [_, 3, 3, 3, 2, 3, 4, 2, 2, 5, 1, _],
    [1, 2, 3, 3, 2, 4, 4, 1, 2, 5, 1, _],
]


def rows(matrix, coders=None):
    """Reliability-data matrix (coders x units) -> (unit, coder, value) rows."""
    coders = coders or list(range(len(matrix)))
    return [
        (u, coders[c], v) for c, r in enumerate(matrix) for u, v in enumerate(r) if v is not None
    ]


@pytest.mark.parametrize(
    ("metric", "expected", "places"),
    [("nominal", 0.743, 3), ("ordinal", 0.815, 3), ("interval", 0.849, 3), ("ratio", 0.797, 3)],
)
def test_krippendorff_2011_published_values(metric, expected, places):
    result = krippendorff_alpha(rows(KRIPPENDORFF_2011), metric)
    assert round(result.alpha, places) == expected
    assert result.n_values == 40  # the paper's n.. (unit 12 has one value only)
    assert result.n_units == 11


def test_wikipedia_example_exact():
    # Wikipedia: alpha_nominal = 1 - (n-1) * D_o / D_e = 0.691, alpha_interval = 0.811.
    nominal = krippendorff_alpha(rows(WIKIPEDIA), "nominal")
    interval = krippendorff_alpha(rows(WIKIPEDIA), "interval")
    assert nominal.alpha_exact == Fraction(56, 81)  # 0.691358...
    assert round(interval.alpha, 6) == 0.810845
    assert nominal.n_values == 26 and nominal.n_units == 12


def test_coincidence_matrix_of_wikipedia_example():
    co = coincidence_matrix(
        [
            {v: sum(1 for r in WIKIPEDIA if r[u] == v) for v in (1, 2, 3, 4)}
            for u in range(len(WIKIPEDIA[0]))
        ]
    )
    # Wikipedia's table: o11 = 6, o13 = 1, o22 = 4, o33 = 7, o34 = 2, o44 = 3; n = 26.
    m = [[float(x) for x in row] for row in co.matrix]
    assert m == [[6, 0, 1, 0], [0, 4, 0, 0], [1, 0, 7, 2], [0, 0, 2, 3]]
    assert [int(x) for x in co.marginals] == [7, 4, 10, 5]


def test_hand_worked_three_valued_labels():
    """Two raters, three pairs: (1, 1), (0, 0), (1, 0.5).

    Coincidences: o[1][1] = 2, o[0][0] = 2, o[1][.5] = o[.5][1] = 1; n_0 = 2, n_.5 = 1, n_1 = 3,
    n = 6.  interval: D_o sum = 2 * 1 * 0.25 = 0.5; D_e sum = 2 * (2*1*.25 + 2*3*1 + 1*3*.25)
    = 14.5; alpha = 1 - 5 * 0.5 / 14.5 = 24/29.  nominal: 1 - 5 * 2 / (36 - 14) = 6/11.
    ordinal: d2(0,.5) = (3 - 1.5)^2 = 2.25, d2(.5,1) = (4 - 2)^2 = 4, d2(0,1) = (6 - 2.5)^2 =
    12.25; D_o sum = 2 * 4 = 8, D_e sum = 2 * (4.5 + 73.5 + 12) = 180; alpha = 1 - 40/180 = 7/9.
    """
    data = [("p1", "x", 1.0), ("p1", "y", 1.0), ("p2", "x", 0.0), ("p2", "y", 0.0)]
    data += [("p3", "x", 1.0), ("p3", "y", 0.5)]
    assert krippendorff_alpha(data, "interval").alpha_exact == Fraction(24, 29)
    assert krippendorff_alpha(data, "nominal").alpha_exact == Fraction(6, 11)
    assert krippendorff_alpha(data, "ordinal").alpha_exact == Fraction(7, 9)
    report = agreement_report(data)
    assert report.metric == "interval" and report.alpha.alpha == pytest.approx(24 / 29)
    assert {k: v.alpha_exact for k, v in report.alphas.items()} == {
        "nominal": Fraction(6, 11),
        "ordinal": Fraction(7, 9),
        "interval": Fraction(24, 29),
    }


def test_systematic_disagreement_is_negative():
    # Two raters who always say opposite things: alpha below zero.
    data = [(u, "x", 1.0) for u in range(4)] + [(u, "y", 0.0) for u in range(4)]
    assert krippendorff_alpha(data).alpha < 0


def test_undefined_cases():
    one_rater = [(u, "x", v) for u, v in enumerate([0.0, 1.0, 0.5, 1.0])]
    r = krippendorff_alpha(one_rater)
    assert r.alpha is None and r.n_values == 0 and "no pairable" in r.reason
    assert krippendorff_alpha([]).alpha is None
    same = [(u, rater, 1.0) for u in range(3) for rater in "xyz"]
    r = krippendorff_alpha(same)
    assert r.alpha is None and r.n_values == 9 and "no variation" in r.reason
    assert r.to_json()["alpha"] is None


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="twice"):
        krippendorff_alpha([("u", "x", 1.0), ("u", "x", 0.0)])
    with pytest.raises(ValueError, match="metric must be one of"):
        krippendorff_alpha([], "cosine")
    with pytest.raises(ValueError, match="0.7"):
        agreement_report([("u", "x", 0.7)])
    with pytest.raises(ValueError, match="unit, rater, value"):
        krippendorff_alpha([("u", 1.0)])
    with pytest.raises(ValueError, match="non-negative int"):
        alpha_from_unit_counts([{1.0: -1}])


labels = st.sampled_from([0.0, 0.5, 1.0])
reliability = st.lists(
    st.lists(st.one_of(st.none(), labels), min_size=6, max_size=6), min_size=2, max_size=5
)


@settings(max_examples=60, deadline=None)
@given(
    reliability,
    st.randoms(use_true_random=False),
    st.sampled_from(["nominal", "ordinal", "interval"]),
)
def test_invariant_to_rater_ids_unit_ids_and_row_order(matrix, rnd, metric):
    data = rows(matrix)
    base = krippendorff_alpha(data, metric)
    coders = [f"rater-{i}" for i in range(len(matrix))]
    rnd.shuffle(coders)
    relabelled = rows(matrix, coders)
    units = list(range(6))
    rnd.shuffle(units)
    relabelled = [(f"u{units[u]}", c, v) for u, c, v in relabelled]
    rnd.shuffle(relabelled)
    other = krippendorff_alpha(relabelled, metric)
    assert other.alpha_exact == base.alpha_exact
    assert (other.n_units, other.n_values) == (base.n_units, base.n_values)
    # The counts-only path (what the DB query feeds) gives the same exact value.
    counts = [{v: sum(1 for r in matrix if r[u] == v) for v in (0.0, 0.5, 1.0)} for u in range(6)]
    assert alpha_from_unit_counts(counts, metric).alpha_exact == base.alpha_exact


@settings(max_examples=40, deadline=None)
@given(st.lists(labels, min_size=2, max_size=10), st.integers(2, 5))
def test_perfect_agreement_is_one(truth, n_raters):
    data = [(u, r, v) for u, v in enumerate(truth) for r in range(n_raters)]
    for metric in ("nominal", "ordinal", "interval", "ratio"):
        result = krippendorff_alpha(data, metric)
        if len(set(truth)) > 1:
            assert result.alpha == 1.0
        else:
            assert result.alpha is None  # no variation


def test_interval_equals_nominal_on_binary_labels():
    data = rows([[1.0, 0.0, 1.0, 1.0, _], [1.0, 1.0, 1.0, 0.0, 0.0], [0.0, 0.0, _, 1.0, 0.0]])
    assert (
        krippendorff_alpha(data, "interval").alpha_exact
        == krippendorff_alpha(data, "nominal").alpha_exact
    )


def test_pair_summary():
    s = pair_summary(3, 1, 0)
    assert (s.n, s.n_prefer_a, s.n_tie, s.n_prefer_b) == (4, 3, 1, 0)
    assert s.mean_preference == pytest.approx(3.5 / 4)
    assert s.agreement == pytest.approx(6 / 12)  # 3 of the 6 rater pairs agree
    assert pair_summary(1, 0, 0).agreement is None
    assert pair_summary(0, 0, 0).mean_preference is None
    assert pair_summary(0, 2, 0).agreement == 1.0
    with pytest.raises(ValueError, match="n_tie"):
        pair_summary(1, -1, 0)


def test_rater_agreement_leave_one_out_and_gold():
    # q1: x=1, y=1, z=0 -> x: others {1, 0} no plurality; z: others {1, 1} -> 1 (z disagrees).
    # q2: x=0.5, y=0.5   -> each agrees with the other.
    # q3 (gold 1.0): x=1, z=0.
    # q4: x=1 alone      -> x judged it but nothing to compare with.
    data = [
        ("q1", "x", 1.0),
        ("q1", "y", 1.0),
        ("q1", "z", 0.0),
        ("q2", "x", 0.5),
        ("q2", "y", 0.5),
        ("q3", "x", 1.0),
        ("q3", "z", 0.0),
        ("q4", "x", 1.0),
    ]
    by = {r.rater: r for r in rater_agreement(data, gold={"q3": 1.0})}
    x, y, z = by["x"], by["y"], by["z"]
    assert (x.n_judgements, x.n_compared, x.n_consensus) == (4, 3, 2)
    assert x.consensus_agreement == 0.5  # q2 agrees; q3: others' plurality 0 != 1
    # |1 - 0.5| (q1) + |0.5 - 0.5| (q2) + |1 - 0| (q3), over 3
    assert x.consensus_mean_abs_diff == pytest.approx(1.5 / 3)
    assert (x.n_gold, x.gold_agreement, x.gold_mean_abs_diff) == (1, 1.0, 0.0)
    assert (y.n_consensus, y.consensus_agreement) == (1, 1.0)  # q1 has no plurality for y
    assert y.consensus_mean_abs_diff == pytest.approx((0.5 + 0.0) / 2)
    assert (y.n_gold, y.gold_agreement) == (0, None)
    assert (z.n_consensus, z.consensus_agreement, z.gold_agreement) == (2, 0.0, 0.0)
    assert z.gold_mean_abs_diff == 1.0
    alone = rater_agreement([("q", "solo", 1.0)])[0]
    assert (alone.n_compared, alone.consensus_agreement, alone.consensus_mean_abs_diff) == (
        0,
        None,
        None,
    )


# -- from the database ----------------------------------------------------------------------


def test_agreement_from_db_matches_pure_report(database):
    """A constructed dataset stored in the real DB (SQLite and PostgreSQL): the streamed
    report equals the pure one over the same rows, with and without gold, and as of a cursor."""
    import numpy as np

    from server.agreement import GoldScore, agreement_from_db, gold_scores_from_db
    from server.auth import create_rater
    from server.db.models import Judgement, Query, Segment

    rng = np.random.default_rng(3)
    n_queries, names = 12, ["r0", "r1", "r2", "r3", "r4"]
    truth = rng.choice([0.0, 0.5, 1.0], size=n_queries)
    gold = {3: 1.0, 7: 0.0}
    rows = []
    with database.write() as s:
        ids = {n: create_rater(s, n, "rater")[0].id for n in names}
        for i in range(2 * n_queries):
            s.add(
                Segment(
                    id=f"s{i}",
                    episode=i,
                    source="exploration",
                    start_step=0,
                    length=5,
                    store_file="x.mcap",
                )
            )
        s.flush()
        qids = []
        for q in range(n_queries):
            row = Query(
                segment_a_id=f"s{2 * q}",
                segment_b_id=f"s{2 * q + 1}",
                required_judgements=5,
                is_gold=q in gold,
                gold_preference=gold.get(q),
            )
            s.add(row)
            s.flush()
            qids.append(row.id)
        for q in range(n_queries):
            # Rater r4 is a coin flip; the others mostly follow the truth; not everyone rates.
            for k, n in enumerate(names):
                if rng.random() < 0.25:
                    continue
                v = truth[q] if (n != "r4" and rng.random() < 0.85) else rng.choice([0.0, 0.5, 1.0])
                s.add(
                    Judgement(
                        query_id=qids[q],
                        rater_id=ids[n],
                        preference=float(v),
                        display_order="AB",
                        time_to_decide_ms=100 + k,
                    )
                )
                rows.append((qids[q], ids[n], float(v)))
    gold_by_id = {qids[q]: g for q, g in gold.items()}

    got = agreement_from_db(database, batch_size=3)
    want = agreement_report(rows, gold=gold_by_id)
    assert got.n_judgements == len(rows) and got.n_gold_units == 2
    for m in ("nominal", "ordinal", "interval"):
        assert got.alphas[m].alpha_exact == want.alphas[m].alpha_exact
    assert got.raters == want.raters
    noisy = {r.rater: r for r in got.raters}[ids["r4"]]
    steady = {r.rater: r for r in got.raters}[ids["r0"]]
    assert noisy.consensus_mean_abs_diff > steady.consensus_mean_abs_diff

    no_gold = agreement_from_db(database, metric="ordinal", include_gold=False)
    want = agreement_report([r for r in rows if r[0] not in gold_by_id], metric="ordinal")
    assert no_gold.alpha.alpha_exact == want.alpha.alpha_exact
    assert all(r.n_gold == 0 for r in no_gold.raters)

    with database.read() as s:
        from sqlalchemy import select

        cut = sorted(s.scalars(select(Judgement.id)))[9]
    early = agreement_from_db(database, as_of_judgement_id=cut)
    assert early.n_judgements == 10

    # the gold scores on their own (GET /gold-agreement): the report's gold fields
    with database.read() as s:
        from sqlalchemy import func, select

        first_gold = s.scalar(select(func.max(Judgement.id)).where(Judgement.query_id == qids[3]))
    n_gold = {}
    for as_of in (None, first_gold):
        report = agreement_from_db(database, as_of_judgement_id=as_of)
        with database.read() as s:
            scores = gold_scores_from_db(s, as_of_judgement_id=as_of)
        want = [
            GoldScore(r.rater, r.n_gold, r.gold_agreement, r.gold_mean_abs_diff)
            for r in sorted(report.raters, key=lambda r: r.rater)
            if r.n_gold
        ]
        assert scores == want and want
        n_gold[as_of] = sum(g.n_gold for g in scores)
    assert 0 < n_gold[first_gold] < n_gold[None]  # gold query 3's judgements, not 7's
    with pytest.raises(ValueError, match="batch_size"):
        agreement_from_db(database, batch_size=0)
