"""The whole export: ``fapl export`` writes every judgement with both segments' arrays, the
per-pair aggregate and ``metadata.json`` to a directory (docs/export.md)."""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.agreement import agreement_from_db
from server.export.pseudonyms import Pseudonyms, new_salt, pseudonym_info
from server.export.reading import check_batch, iter_pair_rows, max_judgement_id
from server.export.segments import SegmentCache
from server.export.tables import (
    FORMATS,
    LABEL_CONVENTION,
    AtomicFile,
    JudgementWriter,
    iso,
    write_pairs,
)
from server.judgements import iter_batches

SCHEMA_VERSION = 1
FILES = {"judgements": "judgements.{fmt}", "pairs": "pairs.{fmt}", "metadata": "metadata.json"}


def base_metadata(
    fmt: str, as_of: int, *, deployment_salt: bool, created_at: dt.datetime | None = None
) -> dict[str, Any]:
    """The metadata known before any row is written (also stored in the Parquet schema)."""
    return {
        "dataset": "fapl-preferences",
        "schema_version": SCHEMA_VERSION,
        "file_format": fmt,
        "created_at": iso(created_at or dt.datetime.now(dt.UTC)),
        "as_of_judgement_id": as_of,
        "label_convention": LABEL_CONVENTION,
        "preference_values": {
            "1.0": "(1,0): segment A better",
            "0.5": "(0.5,0.5): tie",
            "0.0": "(0,1): segment B better",
        },
        "display_order": {
            "AB": "segment A was shown on the left, B on the right",
            "BA": "segment B was shown on the left, A on the right",
        },
        "units": "lengths m, times s, velocities m/s, angles rad (arena frame); "
        "time_to_decide_s in s",
        "pseudonym": pseudonym_info(deployment_salt),
        "files": {k: v.format(fmt=fmt) for k, v in FILES.items()},
    }


def pseudonymous_agreement(db: Any, salt: bytes, *, as_of: int) -> dict[str, Any]:
    """The agreement report (JSON form) over judgements id <= ``as_of``, raters by pseudonym."""
    report = agreement_from_db(db, as_of_judgement_id=as_of).to_json()
    names = Pseudonyms(salt)
    for r in report["raters"]:
        r["rater"] = names(r["rater"])
    # Sorted by pseudonym: the id order (sign-up order) must not show through.
    report["raters"].sort(key=lambda r: r["rater"])
    return report


@dataclass(frozen=True)
class ExportSummary:
    out_dir: Path
    format: str
    as_of_judgement_id: int
    n_judgements: int
    n_pairs: int
    files: tuple[Path, ...]


def export_dataset(
    db: Any,
    load_segment: Callable[[str], Any],
    out_dir: str | os.PathLike[str],
    fmt: str = "parquet",
    *,
    salt: bytes | None = None,
    overwrite: bool = False,
    batch_size: int = 500,
    segment_cache: int = 512,
    as_of: int | None = None,
) -> ExportSummary:
    """Export every judgement (id <= the snapshot cursor) and the per-pair aggregate.

    ``db``: a :class:`server.db.Database`; ``load_segment``: segment id -> store
    :class:`~server.store.segment.Segment`; ``salt``: the deployment pseudonym salt (None: a
    random one for this export). ``out_dir`` is created; if it exists and is not empty the
    export refuses unless ``overwrite``. ``metadata.json`` is written last, so its presence
    marks a complete export. Returns counts and the files written.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    check_batch(batch_size)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"export destination {str(out)!r} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ValueError(
            f"export destination {str(out)!r} is not empty; choose a new directory or overwrite"
        )
    out.mkdir(parents=True, exist_ok=True)
    deployment_salt = salt is not None
    salt = salt if salt is not None else new_salt()
    snapshot = max_judgement_id(db) if as_of is None else as_of
    meta = base_metadata(fmt, snapshot, deployment_salt=deployment_salt)
    paths = {k: out / v for k, v in meta["files"].items()}

    cache = SegmentCache(load_segment, capacity=segment_cache)
    writer = JudgementWriter(paths["judgements"], fmt, cache, Pseudonyms(salt), metadata=meta)
    try:
        for rows in iter_batches(db, as_of=snapshot, batch_size=batch_size):
            writer.write(rows)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    n_pairs = write_pairs(paths["pairs"], fmt, iter_pair_rows(db, as_of=snapshot), metadata=meta)

    meta.update(
        n_judgements=writer.rows,
        n_pairs=n_pairs,
        agreement=pseudonymous_agreement(db, salt, as_of=snapshot),
    )
    tmp = AtomicFile(paths["metadata"])
    tmp.tmp.write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    tmp.commit()
    return ExportSummary(
        out_dir=out,
        format=fmt,
        as_of_judgement_id=snapshot,
        n_judgements=writer.rows,
        n_pairs=n_pairs,
        files=(paths["judgements"], paths["pairs"], paths["metadata"]),
    )
