"""The export's files: Arrow schemas, the judgement and pair writers, JSON lines.

Each file is written under a temporary name beside its destination and renamed when it is
complete, so a reader never sees a half-written export file.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from server.export.segments import SegmentCache, segment_type

if TYPE_CHECKING:
    from server.judgements import JudgementRecord

FORMATS = ("jsonl", "parquet")
LABEL_CONVENTION = (
    "preference = P(A > B): 1.0 = (1,0) segment A better, 0.0 = (0,1) segment B better, "
    "0.5 = (0.5,0.5) tie; A and B are the query's segments in database order"
)

JUDGEMENT_SCALARS = (
    "judgement_id",
    "query_id",
    "segment_a_id",
    "segment_b_id",
    "preference",
    "rater",
    "time_to_decide_s",
    "display_order",
    "created_at",
    "is_gold",
)
PAIR_FIELDS = (
    "query_id",
    "segment_a_id",
    "segment_b_id",
    "is_gold",
    "gold_preference",
    "n_judgements",
    "mean_preference",
    "n_prefer_a",
    "n_tie",
    "n_prefer_b",
    "agreement",
)


def judgement_schema(metadata: Mapping[str, Any] | None = None):
    import pyarrow as pa

    seg = segment_type()
    fields = [
        pa.field("judgement_id", pa.int64(), nullable=False),
        pa.field("query_id", pa.int64(), nullable=False),
        pa.field("segment_a_id", pa.string(), nullable=False),
        pa.field("segment_b_id", pa.string(), nullable=False),
        pa.field("preference", pa.float64(), nullable=False),
        pa.field("rater", pa.string(), nullable=False),
        pa.field("time_to_decide_s", pa.float64()),
        pa.field("display_order", pa.string(), nullable=False),
        pa.field("created_at", pa.timestamp("us", tz="UTC"), nullable=False),
        pa.field("is_gold", pa.bool_(), nullable=False),
        pa.field("segment_a", seg),
        pa.field("segment_b", seg),
    ]
    return pa.schema(fields, metadata=_arrow_metadata(metadata))


def pair_schema(metadata: Mapping[str, Any] | None = None):
    import pyarrow as pa

    fields = [
        pa.field("query_id", pa.int64(), nullable=False),
        pa.field("segment_a_id", pa.string(), nullable=False),
        pa.field("segment_b_id", pa.string(), nullable=False),
        pa.field("is_gold", pa.bool_(), nullable=False),
        pa.field("gold_preference", pa.float64()),
        pa.field("n_judgements", pa.int64(), nullable=False),
        pa.field("mean_preference", pa.float64()),
        pa.field("n_prefer_a", pa.int64(), nullable=False),
        pa.field("n_tie", pa.int64(), nullable=False),
        pa.field("n_prefer_b", pa.int64(), nullable=False),
        pa.field("agreement", pa.float64()),
    ]
    return pa.schema(fields, metadata=_arrow_metadata(metadata))


def _arrow_metadata(metadata: Mapping[str, Any] | None) -> dict[bytes, bytes]:
    md = {b"fapl.label_convention": LABEL_CONVENTION.encode()}
    if metadata:
        md[b"fapl.metadata"] = json.dumps(metadata, allow_nan=False).encode()
    return md


def iso(t: dt.datetime) -> str:
    return t.astimezone(dt.UTC).isoformat().replace("+00:00", "Z")


def judgement_columns(record: JudgementRecord, rater: str) -> dict[str, Any]:
    """The scalar columns of one exported judgement (:data:`JUDGEMENT_SCALARS`), from the
    stored record and the rater's pseudonym (never their name or id)."""
    return {
        "judgement_id": record.id,
        "query_id": record.query_id,
        "segment_a_id": record.segment_a,
        "segment_b_id": record.segment_b,
        "preference": record.preference,
        "rater": rater,
        "time_to_decide_s": record.time_to_decide_ms / 1000.0,
        "display_order": record.display_order,
        "created_at": record.created_at.astimezone(dt.UTC),
        "is_gold": record.is_gold,
    }


def judgement_jsonl_lines(
    rows: Iterable[JudgementRecord], pseudonyms: Callable[[int], str], segments: SegmentCache
) -> Iterator[str]:
    """One JSON line (with its newline) per judgement, segments spliced in as cached JSON
    text (each segment is serialised once, however many judgements show it)."""
    for r in rows:
        scalars = judgement_columns(r, pseudonyms(r.rater_id))
        scalars["created_at"] = iso(scalars["created_at"])
        head = json.dumps(scalars, allow_nan=False, separators=(",", ":"))
        yield (
            f'{head[:-1]},"segment_a":{segments.json(r.segment_a)},'
            f'"segment_b":{segments.json(r.segment_b)}}}\n'
        )


def pair_jsonl_line(pair: Mapping[str, Any]) -> str:
    """One per-pair aggregate row as a JSON line (keys in :data:`PAIR_FIELDS` order)."""
    return json.dumps({k: pair[k] for k in PAIR_FIELDS}, allow_nan=False) + "\n"


# ---------------------------------------------------------------------------------------------
# Writers: one file each, written under a temporary name and renamed on close()


class AtomicFile:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.partial")

    def commit(self) -> None:
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        self.tmp.unlink(missing_ok=True)


class JudgementWriter:
    """Writes judgements in batches to ``judgements.<fmt>`` (JSONL or Parquet); raters are
    written as ``pseudonyms(rater_id)``."""

    def __init__(
        self,
        path: Path,
        fmt: str,
        segments: SegmentCache,
        pseudonyms: Callable[[int], str],
        metadata=None,
    ) -> None:
        if fmt not in FORMATS:
            raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
        self.fmt, self.segments, self.pseudonyms = fmt, segments, pseudonyms
        self._file = AtomicFile(path)
        self.rows = 0
        if fmt == "parquet":
            import pyarrow.parquet as pq

            self.schema = judgement_schema(metadata)
            self._pq = pq.ParquetWriter(self._file.tmp, self.schema, compression="zstd")
        else:
            self._fh = open(self._file.tmp, "w", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def write(self, rows: Sequence[JudgementRecord]) -> None:
        if not rows:
            return
        if self.fmt == "parquet":
            self._pq.write_table(self._batch_table(rows))
        else:
            self._fh.writelines(judgement_jsonl_lines(rows, self.pseudonyms, self.segments))
        self.rows += len(rows)

    def _batch_table(self, rows: Sequence[JudgementRecord]):
        import pyarrow as pa

        scalars = [judgement_columns(r, self.pseudonyms(r.rater_id)) for r in rows]
        cols: dict[str, Any] = {}
        for f in self.schema:
            if f.name in ("segment_a", "segment_b"):
                ids = [getattr(r, f.name) for r in rows]
                cols[f.name] = pa.concat_arrays([self.segments.arrow(i) for i in ids])
            else:
                cols[f.name] = pa.array([s[f.name] for s in scalars], f.type)
        return pa.Table.from_arrays(list(cols.values()), schema=self.schema)

    def close(self) -> None:
        if self.fmt == "parquet":
            self._pq.close()
        else:
            self._fh.close()
        self._file.commit()

    def abort(self) -> None:
        try:
            if self.fmt == "parquet":
                self._pq.close()
            else:
                self._fh.close()
        finally:
            self._file.abort()


def write_pairs(path: Path, fmt: str, pairs: Iterable[Mapping[str, Any]], metadata=None) -> int:
    """Write the per-pair aggregate rows (keys = :data:`PAIR_FIELDS`); returns the count."""
    f = AtomicFile(path)
    n = 0
    try:
        if fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            schema = pair_schema(metadata)
            with pq.ParquetWriter(f.tmp, schema, compression="zstd") as w:
                for chunk in _chunks(pairs, 10_000):
                    w.write_table(pa.Table.from_pylist(chunk, schema=schema))
                    n += len(chunk)
        elif fmt == "jsonl":
            with open(f.tmp, "w", encoding="utf-8") as fh:
                for p in pairs:
                    fh.write(pair_jsonl_line(p))
                    n += 1
        else:
            raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    except BaseException:
        f.abort()
        raise
    f.commit()
    return n


def _chunks(it: Iterable[Any], size: int) -> Iterator[list[Any]]:
    chunk: list[Any] = []
    for x in it:
        chunk.append(x)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


# ---------------------------------------------------------------------------------------------
