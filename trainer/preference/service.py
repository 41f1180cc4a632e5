"""The labelling service as a judgement source: people (or ``fapl rate``) in the loop.

:class:`ServiceSource` implements :class:`trainer.preference.source.JudgementSource` over the
service's HTTP API with an operator token -- the trainer is a client of the service like
the UI and never opens its database:

- :meth:`~ServiceSource.publish` writes segments to the MCAP segment store the service reads
  (one file per batch, written under a temporary name and renamed: the service never serves
  a half-written file) and registers them (``POST /segments``) under the run; segments
  already in the store (published by an attempt killed before it checkpointed) are
  registered where they are, not written again;
- :meth:`~ServiceSource.request` registers the pairs as queries of the run (``POST
  /queries``), each with a priority (the loop passes the ensemble's disagreement: the most
  informative pairs are offered to raters first) and the number of raters each needs;
  a pair's query key is ``run<id>:<pair key>``, so registering it again is a no-op;
- :meth:`~ServiceSource.poll` reads the run's judgements after its cursor (``GET
  /judgements?after=&run_id=``), in id order, as :class:`~trainer.preference.source.Judgement`;
- :meth:`~ServiceSource.withdraw` cancels queries that are no longer worth labelling;
- :meth:`~ServiceSource.reliability` reads each rater's agreement with the service's gold
  pairs (``GET /gold-agreement``, gold queries of any run, as of the cursor) as weights for
  :func:`trainer.preference.aggregate.aggregate`.

``state_dict`` is the cursor and the query-id -> pair-key map: a run that checkpoints it and
resumes neither misses nor repeats a judgement, whatever the raters did meanwhile. Several
judgements of a pair (K raters) come back as several :class:`Judgement` s; aggregate them
with :mod:`trainer.preference.aggregate`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from trainer.preference.source import Judgement, Pair

__all__ = ["ServiceSource"]


class ServiceSource:
    """Judgements from the labelling service (module docstring).

    Args:
        api: a :class:`server.client.ApiClient` with an operator (or admin) token.
        run_id: the run (job) the segments, queries and judgements belong to.
        store: the :class:`server.store.SegmentStore` the service serves replays from
            (needed by :meth:`publish` only).
        raters_per_pair: K, the judgements each pair needs (None: the service's default).
        page: judgements read per request while polling.
    """

    def __init__(
        self,
        api: Any,
        run_id: int,
        *,
        store: Any = None,
        raters_per_pair: int | None = None,
        page: int = 1000,
    ) -> None:
        if raters_per_pair is not None and not 1 <= raters_per_pair <= 1000:
            raise ValueError(f"raters_per_pair must be in 1..1000, got {raters_per_pair!r}")
        self.api, self.run_id, self.store = api, run_id, store
        self.raters_per_pair, self.page = raters_per_pair, page
        self._cursor = 0
        self._keys: dict[int, str] = {}  # query id -> pair key

    @property
    def cursor(self) -> int:
        """The id of the last judgement handed out (0 before the first)."""
        return self._cursor

    def publish(self, segments: Sequence[Any]) -> str | None:
        """Write ``segments`` (:class:`server.store.Segment`) to the store as one file and
        register them under the run; returns the file's name.

        Segments the store already holds -- an attempt of the run that was killed after
        publishing them, before its checkpoint said so, resumed and came to the same round
        -- are not written again: they are registered with the file that holds them (None
        is returned when that is every one). A stored segment of the same id whose
        metadata differs is an error: the id would name two different segments."""
        if self.store is None:
            raise ValueError("ServiceSource.publish needs the segment store (store=...)")
        if not segments:
            raise ValueError("publish: no segments")
        self.store.refresh()
        files: dict[str, str] = {}
        for s in segments:
            if s.segment_id in self.store:
                ref = self.store.locate(s.segment_id)
                if ref.meta != s.meta:
                    raise ValueError(
                        f"publish: segment {s.segment_id!r} is already in the store "
                        f"({ref.path.name}) with other metadata"
                    )
                files[s.segment_id] = ref.path.name
        new = [s for s in segments if s.segment_id not in files]
        name = self.store.write_segments(new).name if new else None
        rows = [
            {
                "id": s.segment_id,
                "run_id": self.run_id,
                "episode": s.meta.episode,
                "source": s.meta.source,
                "start_step": s.meta.start_step,
                "length": s.meta.length,
                "store_file": files.get(s.segment_id, name),
            }
            for s in segments
        ]
        self.api.register_segments(rows)
        return name

    def request(self, pairs: Sequence[Pair], priorities: Sequence[float] | None = None) -> None:
        """Register ``pairs`` as the run's queries (highest ``priorities`` offered first)."""
        if priorities is not None and len(priorities) != len(pairs):
            raise ValueError(f"{len(priorities)} priorities for {len(pairs)} pairs")
        if not pairs:
            return
        queries = []
        for i, pair in enumerate(pairs):
            query: dict[str, Any] = {
                "segment_a": pair.segment_a,
                "segment_b": pair.segment_b,
                "priority": 0.0 if priorities is None else float(priorities[i]),
                "is_gold": pair.is_gold,
                "gold_preference": pair.gold_preference,
                "run_id": self.run_id,
                "key": f"run{self.run_id}:{pair.key}",
            }
            if self.raters_per_pair is not None:
                query["required_judgements"] = self.raters_per_pair
            queries.append(query)
        ids = self.api.register_queries(queries)
        for qid, pair in zip(ids, pairs, strict=True):
            self._keys[int(qid)] = pair.key

    def poll(self) -> list[Judgement]:
        """The run's judgements after the cursor, in id order (every page there is now)."""
        out: list[Judgement] = []
        while True:
            rows, next_cursor = self.api.judgements(
                after=self._cursor, limit=self.page, run_id=self.run_id
            )
            for row in rows:
                key = self._keys.get(int(row["query_id"]))
                if key is not None:  # a query of this run registered elsewhere is not ours
                    out.append(
                        Judgement(
                            id=int(row["id"]),
                            pair=key,
                            rater=str(row["rater_id"]),
                            preference=float(row["preference"]),
                        )
                    )
            if next_cursor <= self._cursor:
                break
            self._cursor = next_cursor
            if len(rows) < self.page:
                break
        return out

    def withdraw(self, keys: Sequence[str]) -> int:
        """Cancel the open queries of ``keys`` (no longer useful); returns how many. A query
        that is closed meanwhile (fully judged, or cancelled before) is left as it is."""
        from server.client import Conflict

        wanted = set(keys)
        n = 0
        for qid, key in self._keys.items():
            if key in wanted:
                try:
                    self.api.cancel_query(qid)
                except Conflict:  # closed since: its judgements still come through poll()
                    continue
                n += 1
        return n

    def reliability(self, prior: float = 1.0) -> dict[str, float]:
        """rater -> :func:`~trainer.preference.aggregate.reliability` from their judgements of
        the service's gold pairs with id <= the cursor. As of the cursor the answer is fixed
        (ids are committed in increasing order), so a resumed run that asks at the same
        cursor gets the same weights. Raters without a gold judgement are not in it (weigh
        them :data:`~trainer.preference.aggregate.NO_GOLD`)."""
        from trainer.preference.aggregate import reliability

        scores, _ = self.api.gold_agreement(as_of=self._cursor)
        return {
            str(g.rater_id): reliability(g.n_gold, g.gold_mean_abs_diff, prior=prior)
            for g in scores
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "cursor": self._cursor,
            "run_id": self.run_id,
            "keys": {str(q): k for q, k in sorted(self._keys.items())},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if int(state["run_id"]) != self.run_id:
            raise ValueError(f"state is of run {state['run_id']}, this source reads {self.run_id}")
        self._cursor = int(state["cursor"])
        self._keys = {int(q): str(k) for q, k in state["keys"].items()}
