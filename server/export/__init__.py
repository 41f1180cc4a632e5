"""Dataset export: every judgement with both segments' arrays, plus a per-pair aggregate.

Layout (``fapl export --format jsonl|parquet --out DIR``; the schema is in docs/export.md)::

    DIR/judgements.jsonl | judgements.parquet   one row per judgement, ascending judgement id
    DIR/pairs.jsonl      | pairs.parquet        one row per judged query (pair)
    DIR/metadata.json                           label convention, snapshot cursor, counts,
                                                pseudonym scheme, agreement statistics

Label convention (written into the metadata and the Parquet schema metadata as well):
``preference = P(A > B)``: **1.0** = (1,0) A better, **0.0** = (0,1) B better, **0.5** =
(0.5,0.5) tie. A and B are the query's segments in DB order, whatever side the rater saw
them on; ``display_order`` says which one was shown on the left.

Rater pseudonyms: ``"r_" + hex(HMAC-SHA256(salt, str(rater_id)))[:16]``. With a deployment
salt (``--pseudonym-salt`` / ``FAPL_PSEUDONYM_SALT``) a rater has the same pseudonym in every
export of that deployment; without one a random salt is drawn per export and thrown away, so
pseudonyms are stable within one export only and cannot be linked across exports. The salt is
never written anywhere; without it, a pseudonym cannot be tied back to a rater id even though
ids are small integers.

Snapshot: an export covers the judgements with id <= the largest id at its start (recorded as
``as_of_judgement_id``); judgements that arrive meanwhile wait for the next export, so the
judgement and pair files always agree with each other.

Memory: judgements are read in keyset-paginated batches (``id > cursor ORDER BY id LIMIT
batch``, :func:`server.judgements.iter_batches`) and written batch by batch (one Parquet row
group per batch); a segment's arrays are converted once and kept in a bounded LRU cache, so
the footprint is one batch plus the cache whatever the size of the database. Files are
written under a temporary name and renamed at the end: a reader never sees a half-written
export.

The package, one job per module:

- :mod:`~server.export.pseudonyms`: rater pseudonyms and the salt;
- :mod:`~server.export.segments`: a segment as an Arrow struct / JSON text, and their cache;
- :mod:`~server.export.tables`: the files' schemas and writers;
- :mod:`~server.export.reading`: the snapshot cursor, the per-pair aggregate, counts;
- :mod:`~server.export.dataset`: the whole export (``fapl export``);
- :mod:`~server.export.scratch`: where the service writes a Parquet file before sending it.

Import what you need from those modules; this file imports nothing, so that building the
``fapl export`` parser (which reads :data:`~server.export.tables.FORMATS` and
:data:`~server.export.pseudonyms.PSEUDONYM_SALT_ENV`) loads neither SQLAlchemy nor pyarrow.
"""
