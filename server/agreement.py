"""Agreement statistics over preference judgements: Krippendorff's alpha and per-rater scores.

Vocabulary (Krippendorff's): a *unit* is one query (a pair of segments), a *coder* is a
rater, a *value* is the rater's judgement ``preference = P(A > B)`` in {0.0, 0.5, 1.0}
(1.0 = (1,0), 0.0 = (0,1), 0.5 = tie; see ``../shared/DESIGN.md``, "Label convention").

Krippendorff's alpha
--------------------
``alpha = 1 - D_o / D_e`` computed from the coincidence matrix ``o`` (Krippendorff 2011,
"Computing Krippendorff's Alpha-Reliability")::

    o[c][k] = sum over units u with m_u >= 2 values of  n_uc * (n_uk - [c == k]) / (m_u - 1)
    n_c     = sum_k o[c][k]              n = sum_c n_c   (the number of *pairable* values)
    alpha   = 1 - (n - 1) * sum_ck o[c][k] * d2(c, k) / sum_ck n_c * n_k * d2(c, k)

where ``n_uc`` is how many coders gave value c to unit u and ``d2`` the metric's squared
difference. Units judged by a single rater carry no information about agreement and are
left out (that is what "pairable" means). Everything is accumulated in integers and exact
fractions, so the result is the exact rational alpha (``AlphaResult.alpha_exact``); the
float is its nearest double.

Which metric for the three-valued label: **interval** is the default. The label is a
probability, and the reward model's loss (Bradley-Terry cross-entropy against P(A > B))
treats a tie as exactly halfway between the two strict answers, so the differences
0 -> 0.5 -> 1 are equal steps on the scale that matters downstream. ``ordinal`` (only the
order 0 < 0.5 < 1 is meaningful; distances from the marginal frequencies) and ``nominal``
(any two different labels disagree equally) are offered as well, and ``ratio`` for
completeness with the reference examples.

Undefined cases: alpha is ``None`` (with ``reason``) when there are no pairable values (no
unit has two judgements, e.g. only one rater) and when the pairable values show no variation
at all (every one is the same label: ``D_e = 0``, alpha is 0/0 -- Krippendorff leaves it
undefined, because data without variation cannot show whether raters can tell cases apart).

Per-rater agreement
-------------------
For each rater, over the units they judged that also have at least one judgement from
someone else, the *leave-one-out consensus* is formed from the other raters' values only (the
rater's own vote never counts toward the consensus it is compared with):

- ``consensus_agreement``: the fraction of those units where the rater's label equals the
  others' plurality label; a unit whose other raters have no unique plurality (e.g. one says
  1.0, one says 0.0) is left out of this fraction (``n_consensus`` counts the units used);
- ``consensus_mean_abs_diff``: the mean of ``|p_rater - mean(p_others)|`` over all those units.

With *gold pairs* (units whose answer is known in advance): ``gold_agreement`` is the
fraction of the rater's gold judgements equal to the gold answer and ``gold_mean_abs_diff``
the mean absolute difference from it. Each is ``None`` when there is nothing to compare.

Per-pair agreement (``pair_summary``): the fraction of the unit's rater *pairs* that gave
the same label, ``sum_c n_c (n_c - 1) / (m (m - 1))``; ``None`` with fewer than two values.

Everything here is a pure function over plain rows ``(unit, rater, value)``; the functions
that read the database are :func:`agreement_from_db` and :func:`gold_scores_from_db` (the
gold scores alone, one ``GROUP BY``: what a trainer weighting its raters by their
reliability asks for at every round).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, Literal

__all__ = [
    "LABELS",
    "METRICS",
    "DEFAULT_METRIC",
    "AlphaResult",
    "PairSummary",
    "RaterAgreement",
    "AgreementReport",
    "check_label",
    "coincidence_matrix",
    "alpha_from_unit_counts",
    "krippendorff_alpha",
    "pair_summary",
    "rater_agreement",
    "agreement_report",
    "agreement_from_db",
    "GoldScore",
    "gold_scores_from_db",
    "AgreementAccumulator",
    "CoincidenceAccumulator",
]

#: The three allowed judgement values, P(A > B): (0,1), (0.5,0.5), (1,0).
LABELS: tuple[float, float, float] = (0.0, 0.5, 1.0)
Metric = Literal["nominal", "ordinal", "interval", "ratio"]
METRICS: tuple[str, ...] = ("nominal", "ordinal", "interval", "ratio")
#: See the module docstring for why interval is the default for P(A > B).
DEFAULT_METRIC: Metric = "interval"

# A rating row: (unit id, rater id, value).
Rating = tuple[Hashable, Hashable, float]


def check_label(value: Any) -> float:
    """Return ``value`` as one of :data:`LABELS`, or raise ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(
            f"a preference label must be a number in {{0, 0.5, 1}}, got {value!r} "
            f"({type(value).__name__})"
        )
    v = float(value)
    if v not in LABELS:
        raise ValueError(f"a preference label must be one of 0.0, 0.5, 1.0 (P(A>B)), got {value!r}")
    return v


def _exact(value: Any) -> Fraction:
    if isinstance(value, bool):
        raise ValueError(f"a rating value must be a number, got the boolean {value!r}")
    try:
        out = Fraction(value)
    except (TypeError, ValueError):
        raise ValueError(f"a rating value must be a finite number, got {value!r}") from None
    return out


@dataclass(frozen=True)
class Coincidences:
    """The coincidence matrix of the pairable values.

    ``values``: the distinct pairable values, ascending (V,). ``matrix[i][j]``: o_ck for
    ``values[i]``, ``values[j]`` as exact fractions (V, V), symmetric. ``n_units``: units with at
    least two values; ``n``: pairable values (``sum`` of the matrix).
    """

    values: tuple[Fraction, ...]
    matrix: tuple[tuple[Fraction, ...], ...]
    n_units: int
    n: int

    @property
    def marginals(self) -> tuple[Fraction, ...]:
        """n_c for each value (V,); integers in exact arithmetic."""
        return tuple(sum(row, Fraction(0)) for row in self.matrix)


class CoincidenceAccumulator:
    """Builds a coincidence matrix one unit at a time (so a large table can be streamed).

    Integer sums are kept per unit size m and divided by (m - 1) once, in :meth:`result`:
    exact, and cheap even for millions of units.
    """

    def __init__(self) -> None:
        self._by_m: dict[int, dict[tuple[Fraction, Fraction], int]] = defaultdict(
            lambda: defaultdict(int)
        )
        self.n_units = 0

    def add(self, counts: Mapping[Any, int]) -> None:
        """Add one unit: ``counts`` maps value -> how many raters gave it."""
        clean: dict[Fraction, int] = {}
        for value, count in counts.items():
            if isinstance(count, bool) or not isinstance(count, int) or count < 0:
                raise ValueError(f"a value count must be a non-negative int, got {count!r}")
            if count:
                key = _exact(value)
                clean[key] = clean.get(key, 0) + count
        m = sum(clean.values())
        if m < 2:
            return  # not pairable: a lone value says nothing about agreement
        self.n_units += 1
        acc = self._by_m[m]
        for c, n_c in clean.items():
            for k, n_k in clean.items():
                acc[(c, k)] += n_c * (n_k - (1 if c == k else 0))

    def result(self) -> Coincidences:
        # Every pairable value has a (c, c) key (possibly with sum 0), so none is missed.
        values = sorted({c for acc in self._by_m.values() for (c, _k) in acc})
        index = {v: i for i, v in enumerate(values)}
        mat = [[Fraction(0)] * len(values) for _ in values]
        for m, acc in self._by_m.items():
            for (c, k), s in acc.items():
                if s:
                    mat[index[c]][index[k]] += Fraction(s, m - 1)
        n = sum((sum(row, Fraction(0)) for row in mat), Fraction(0))
        assert n.denominator == 1, "pairable-value total must be an integer"
        return Coincidences(
            values=tuple(values),
            matrix=tuple(tuple(row) for row in mat),
            n_units=self.n_units,
            n=int(n),
        )


def coincidence_matrix(unit_counts: Iterable[Mapping[Any, int]]) -> Coincidences:
    """Build the coincidence matrix from per-unit value counts.

    ``unit_counts``: for each unit, a mapping value -> how many raters gave it. Units with
    fewer than two values are skipped (not pairable).
    """
    acc = CoincidenceAccumulator()
    for counts in unit_counts:
        acc.add(counts)
    return acc.result()


def _delta2(
    metric: str, values: Sequence[Fraction], marg: Sequence[Fraction]
) -> list[list[Fraction]]:
    """Squared difference d2(c, k) for every pair of values (V, V), Krippendorff 2011 sec. E."""
    v = len(values)
    d = [[Fraction(0)] * v for _ in range(v)]
    for i in range(v):
        for j in range(v):
            if i == j:
                continue
            c, k = values[i], values[j]
            if metric == "nominal":
                d[i][j] = Fraction(1)
            elif metric == "interval":
                d[i][j] = (c - k) ** 2
            elif metric == "ratio":
                d[i][j] = ((c - k) / (c + k)) ** 2 if c + k != 0 else Fraction(0)
            elif metric == "ordinal":
                lo, hi = min(i, j), max(i, j)
                between = sum(marg[lo : hi + 1], Fraction(0))
                d[i][j] = (between - (marg[i] + marg[j]) / 2) ** 2
            else:  # pragma: no cover - validated by the caller
                raise AssertionError(metric)
    return d


@dataclass(frozen=True)
class AlphaResult:
    """Krippendorff's alpha and what it was computed from.

    ``alpha`` is ``None`` when undefined (``reason`` says why: "no pairable values" or
    "no variation"). ``observed``/``expected`` are D_o and D_e (None when n < 2).
    """

    alpha: float | None
    alpha_exact: Fraction | None
    metric: str
    n_units: int
    n_values: int
    observed: float | None
    expected: float | None
    reason: str | None = None
    coincidences: Coincidences | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict[str, Any]:
        return {
            "alpha": self.alpha,
            "metric": self.metric,
            "pairable_units": self.n_units,
            "pairable_values": self.n_values,
            "observed_disagreement": self.observed,
            "expected_disagreement": self.expected,
            "undefined_reason": self.reason,
        }


def _check_metric(metric: str) -> str:
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    return metric


def alpha_from_coincidences(co: Coincidences, metric: str = DEFAULT_METRIC) -> AlphaResult:
    """Krippendorff's alpha from a coincidence matrix (see the module docstring)."""
    _check_metric(metric)
    if co.n < 2:
        return AlphaResult(
            None,
            None,
            metric,
            co.n_units,
            co.n,
            None,
            None,
            "no pairable values: no unit has judgements from two raters",
            co,
        )
    marg = co.marginals
    d2 = _delta2(metric, co.values, marg)
    v = len(co.values)
    obs = sum((co.matrix[i][j] * d2[i][j] for i in range(v) for j in range(v)), Fraction(0))
    exp = sum((marg[i] * marg[j] * d2[i][j] for i in range(v) for j in range(v)), Fraction(0))
    n = co.n
    d_o = obs / n
    d_e = exp / (n * (n - 1))
    if exp == 0:
        return AlphaResult(
            None,
            None,
            metric,
            co.n_units,
            n,
            float(d_o),
            0.0,
            "no variation: every pairable value is the same",
            co,
        )
    a = 1 - (n - 1) * obs / exp
    return AlphaResult(float(a), a, metric, co.n_units, n, float(d_o), float(d_e), None, co)


def alpha_from_unit_counts(
    unit_counts: Iterable[Mapping[Any, int]], metric: str = DEFAULT_METRIC
) -> AlphaResult:
    """Krippendorff's alpha from per-unit value counts (value -> number of raters)."""
    _check_metric(metric)
    return alpha_from_coincidences(coincidence_matrix(unit_counts), metric)


def _group(ratings: Iterable[Rating]) -> dict[Hashable, dict[Hashable, Any]]:
    """unit -> {rater: value}; a rater giving two values to one unit is an error."""
    units: dict[Hashable, dict[Hashable, Any]] = {}
    for row in ratings:
        try:
            unit, rater, value = row
        except (TypeError, ValueError):
            raise ValueError(f"a rating must be (unit, rater, value), got {row!r}") from None
        per = units.setdefault(unit, {})
        if rater in per:
            raise ValueError(
                f"rater {rater!r} rated unit {unit!r} twice ({per[rater]!r} and {value!r}); "
                "each rater gives at most one value per unit"
            )
        per[rater] = value
    return units


def krippendorff_alpha(ratings: Iterable[Rating], metric: str = DEFAULT_METRIC) -> AlphaResult:
    """Krippendorff's alpha over rating rows ``(unit, rater, value)``.

    Values may be any finite numbers (the reference examples use 1..5); for preference
    judgements they are P(A > B) in {0, 0.5, 1}. Missing ratings are simply absent rows.
    """
    _check_metric(metric)
    units = _group(ratings)
    counts = []
    for per in units.values():
        c: dict[Fraction, int] = defaultdict(int)
        for value in per.values():
            c[_exact(value)] += 1
        counts.append(c)
    return alpha_from_unit_counts(counts, metric)


@dataclass(frozen=True)
class PairSummary:
    """The judgements of one pair: counts per label, mean P(A > B), within-pair agreement."""

    n: int
    mean_preference: float | None
    n_prefer_a: int  # label 1.0
    n_tie: int  # label 0.5
    n_prefer_b: int  # label 0.0
    agreement: float | None  # fraction of rater pairs giving the same label; None if n < 2


def pair_summary(n_prefer_a: int, n_tie: int, n_prefer_b: int) -> PairSummary:
    """Summarise one pair from its label counts (see the module docstring)."""
    for name, v in (("n_prefer_a", n_prefer_a), ("n_tie", n_tie), ("n_prefer_b", n_prefer_b)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"{name} must be a non-negative int, got {v!r}")
    m = n_prefer_a + n_tie + n_prefer_b
    mean = (n_prefer_a + 0.5 * n_tie) / m if m else None
    same = sum(c * (c - 1) for c in (n_prefer_a, n_tie, n_prefer_b))
    agreement = same / (m * (m - 1)) if m >= 2 else None
    return PairSummary(m, mean, n_prefer_a, n_tie, n_prefer_b, agreement)


@dataclass(frozen=True)
class RaterAgreement:
    """One rater's agreement with the leave-one-out consensus and with gold pairs.

    ``n_judgements``: all the rater's judgements. ``n_compared``: units that also have
    another rater's judgement. ``n_consensus``: of those, units where the other raters have a
    unique plurality label. ``n_gold``: the rater's judgements on gold units.
    """

    rater: Hashable
    n_judgements: int
    n_compared: int
    n_consensus: int
    consensus_agreement: float | None
    consensus_mean_abs_diff: float | None
    n_gold: int
    gold_agreement: float | None
    gold_mean_abs_diff: float | None

    def to_json(self) -> dict[str, Any]:
        return {
            "rater": self.rater,
            "n_judgements": self.n_judgements,
            "n_compared": self.n_compared,
            "n_consensus": self.n_consensus,
            "consensus_agreement": self.consensus_agreement,
            "consensus_mean_abs_diff": self.consensus_mean_abs_diff,
            "n_gold": self.n_gold,
            "gold_agreement": self.gold_agreement,
            "gold_mean_abs_diff": self.gold_mean_abs_diff,
        }


def _plurality(values: Iterable[float]) -> float | None:
    counts: dict[float, int] = defaultdict(int)
    for v in values:
        counts[v] += 1
    if not counts:
        return None
    best = max(counts.values())
    winners = [v for v, c in counts.items() if c == best]
    return winners[0] if len(winners) == 1 else None


def _ratio(num: float, den: int) -> float | None:
    return num / den if den else None


class AgreementAccumulator:
    """Alpha and per-rater agreement, fed one unit (query) at a time.

    :func:`agreement_report` groups plain rows and feeds this; :func:`agreement_from_db`
    streams the judgements table ordered by query, so memory holds one query at a time plus
    one small record per rater.
    """

    def __init__(self) -> None:
        self._co = CoincidenceAccumulator()
        self._raters: dict[Hashable, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.n_judgements = 0
        self.n_units = 0
        self.n_gold_units = 0

    def add_unit(self, per_rater: Mapping[Hashable, float], gold: float | None = None) -> None:
        """Add one unit: rater -> label in {0, 0.5, 1}; ``gold`` its known label, if any."""
        per = {r: check_label(v) for r, v in per_rater.items()}
        if not per:
            return
        g = None if gold is None else check_label(gold)
        self.n_units += 1
        self.n_judgements += len(per)
        self.n_gold_units += g is not None
        counts: dict[float, int] = defaultdict(int)
        for v in per.values():
            counts[v] += 1
        self._co.add(counts)
        total, m = sum(per.values()), len(per)
        for rater, value in per.items():
            a = self._raters[rater]
            a["n"] += 1
            if m >= 2:
                a["compared"] += 1
                # Leave-one-out: the others' mean and plurality exclude this rater's vote.
                a["abs_consensus"] += abs(value - (total - value) / (m - 1))
                plural = _plurality(v for r, v in per.items() if r != rater)
                if plural is not None:
                    a["consensus"] += 1
                    a["agree"] += value == plural
            if g is not None:
                a["gold"] += 1
                a["gold_agree"] += value == g
                a["abs_gold"] += abs(value - g)

    def raters(self) -> list[RaterAgreement]:
        """One entry per rater, ordered by ``str(rater)`` (independent of input order)."""
        out = []
        for rater in sorted(self._raters, key=str):
            a = self._raters[rater]
            out.append(
                RaterAgreement(
                    rater=rater,
                    n_judgements=int(a["n"]),
                    n_compared=int(a["compared"]),
                    n_consensus=int(a["consensus"]),
                    consensus_agreement=_ratio(a["agree"], int(a["consensus"])),
                    consensus_mean_abs_diff=_ratio(a["abs_consensus"], int(a["compared"])),
                    n_gold=int(a["gold"]),
                    gold_agreement=_ratio(a["gold_agree"], int(a["gold"])),
                    gold_mean_abs_diff=_ratio(a["abs_gold"], int(a["gold"])),
                )
            )
        return out

    def report(self, metric: str = DEFAULT_METRIC) -> AgreementReport:
        _check_metric(metric)
        co = self._co.result()
        alphas = {m: alpha_from_coincidences(co, m) for m in ("nominal", "ordinal", "interval")}
        if metric not in alphas:
            alphas[metric] = alpha_from_coincidences(co, metric)
        return AgreementReport(
            metric=metric,
            alpha=alphas[metric],
            alphas=alphas,
            raters=self.raters(),
            n_judgements=self.n_judgements,
            n_units=self.n_units,
            n_gold_units=self.n_gold_units,
        )


def _feed(ratings: Iterable[Rating], gold: Mapping[Hashable, float] | None) -> AgreementAccumulator:
    gold = dict(gold or {})
    acc = AgreementAccumulator()
    for unit, per in _group(ratings).items():
        acc.add_unit(per, gold.get(unit))
    return acc


def rater_agreement(
    ratings: Iterable[Rating], gold: Mapping[Hashable, float] | None = None
) -> list[RaterAgreement]:
    """Per-rater agreement with the leave-one-out consensus and with gold answers.

    ``ratings``: rows ``(unit, rater, label)`` with labels in {0, 0.5, 1}. ``gold``: unit ->
    known label for gold pairs. Returns one entry per rater, ordered by ``str(rater)`` (so
    the result does not depend on row order).
    """
    return _feed(ratings, gold).raters()


@dataclass(frozen=True)
class AgreementReport:
    """Everything the admin agreement view shows."""

    metric: str
    alpha: AlphaResult  # for ``metric``
    alphas: dict[str, AlphaResult]  # nominal, ordinal, interval (and ``metric``)
    raters: list[RaterAgreement]
    n_judgements: int
    n_units: int
    n_gold_units: int

    def to_json(self) -> dict[str, Any]:
        return {
            "label_convention": "preference = P(A>B): 1.0 = (1,0), 0.0 = (0,1), 0.5 = tie",
            "metric": self.metric,
            "alpha": self.alpha.alpha,
            "alphas": {k: v.to_json() for k, v in self.alphas.items()},
            "n_judgements": self.n_judgements,
            "n_units": self.n_units,
            "n_gold_units": self.n_gold_units,
            "raters": [r.to_json() for r in self.raters],
        }


def agreement_report(
    ratings: Iterable[Rating],
    gold: Mapping[Hashable, float] | None = None,
    metric: str = DEFAULT_METRIC,
) -> AgreementReport:
    """Alpha (nominal, ordinal, interval and ``metric``) plus per-rater agreement."""
    _check_metric(metric)
    return _feed(ratings, gold).report(metric)


def agreement_from_db(
    db: Any,
    *,
    metric: str = DEFAULT_METRIC,
    include_gold: bool = True,
    as_of_judgement_id: int | None = None,
    batch_size: int = 5000,
) -> AgreementReport:
    """The agreement report over the judgements stored in ``db`` (a :class:`server.db.Database`).

    Units are queries, raters are keyed by their database id (callers map ids to names or
    pseudonyms). ``include_gold=False`` leaves gold queries out of alpha and the consensus
    scores (gold scores are then empty); ``as_of_judgement_id`` restricts to judgements with
    id <= it (a consistent snapshot while raters keep submitting). Rows are streamed in query
    order, ``batch_size`` at a time, so memory holds one query's judgements plus one record
    per rater.
    """
    from sqlalchemy import select

    from server.db.models import Judgement, Query

    _check_metric(metric)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    stmt = (
        select(Judgement.query_id, Judgement.rater_id, Judgement.preference, Query.gold_preference)
        .join(Query, Query.id == Judgement.query_id)
        .order_by(Judgement.query_id, Judgement.rater_id)
    )
    if as_of_judgement_id is not None:
        stmt = stmt.where(Judgement.id <= as_of_judgement_id)
    if not include_gold:
        stmt = stmt.where(Query.is_gold.is_(False))
    acc = AgreementAccumulator()
    current: Hashable = None
    per: dict[Hashable, float] = {}
    gold: float | None = None
    with db.read() as session:
        for query_id, rater_id, preference, gold_preference in session.execute(
            stmt.execution_options(yield_per=batch_size)
        ):
            if query_id != current:
                if per:
                    acc.add_unit(per, gold)
                current, per, gold = query_id, {}, gold_preference
            per[rater_id] = preference
        if per:
            acc.add_unit(per, gold)
    return acc.report(metric)


@dataclass(frozen=True)
class GoldScore:
    """One rater's gold judgements: ``n_gold`` of them, ``gold_agreement`` the fraction equal
    to the gold answer, ``gold_mean_abs_diff`` the mean ``|preference - gold|`` (the gold
    fields of :class:`RaterAgreement`, read on their own)."""

    rater: int
    n_gold: int
    gold_agreement: float
    gold_mean_abs_diff: float


def gold_scores_from_db(session: Any, *, as_of_judgement_id: int | None = None) -> list[GoldScore]:
    """Every rater's :class:`GoldScore` over the judgements of gold queries (of any run) with
    id <= ``as_of_judgement_id`` (None: all), ordered by rater id; raters without a gold
    judgement are left out. ``session``: a SQLAlchemy session of the service's database.

    Ids are committed in increasing order, so the scores as of an id a reader has seen never
    change afterwards: a trainer asking as of its cursor gets the same answer when it asks
    again after a resume.
    """
    from sqlalchemy import case, func, select

    from server.db.models import Judgement, Query

    stmt = (
        select(
            Judgement.rater_id,
            func.count(),
            func.sum(case((Judgement.preference == Query.gold_preference, 1), else_=0)),
            func.sum(func.abs(Judgement.preference - Query.gold_preference)),
        )
        .join(Query, Query.id == Judgement.query_id)
        .where(Query.is_gold.is_(True))
        .group_by(Judgement.rater_id)
        .order_by(Judgement.rater_id)
    )
    if as_of_judgement_id is not None:
        stmt = stmt.where(Judgement.id <= as_of_judgement_id)
    return [
        GoldScore(int(rater), int(n), int(same) / int(n), float(diff) / int(n))
        for rater, n, same, diff in session.execute(stmt)
    ]
