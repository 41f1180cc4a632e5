"""The labelling service's settings, declared once with their help text.

Each setting can come from a command-line flag, an environment variable or its default, in
that order of precedence. ``fapl serve --help`` lists them all (with their variables);
:meth:`Settings.from_env` builds them for programs and tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Defined here, not imported from server.db.engine: `fapl --help` builds every parser from
# these settings and must not import SQLAlchemy to do it (the engine imports this one).
SQLITE_SYNCHRONOUS = ("OFF", "NORMAL", "FULL", "EXTRA")


def _setting(default: Any, *, env: str, flag: str, help: str, parse: Callable[[str], Any]) -> Any:
    return field(default=default, metadata={"env": env, "flag": flag, "help": help, "parse": parse})


def _optional_str(value: str) -> str | None:
    return value or None


def _optional_path(value: str) -> Path | None:
    return Path(value) if value else None


def store_location(value: str | os.PathLike[str]) -> Path | str:
    """A segment store setting: an fsspec URL (``scheme://…``) stays a string, anything else
    is a directory. (:class:`server.store.SegmentStore` makes the same distinction.)"""
    if isinstance(value, str) and "://" in value:
        return value
    if not str(value):
        raise ValueError("the segment store must be a directory or a URL, got ''")
    return Path(value)


@dataclass(frozen=True)
class Settings:
    """Everything the service needs to run; validated on construction."""

    db_url: str = _setting(
        "sqlite:///fapl.sqlite3",
        env="FAPL_DB_URL",
        flag="--db",
        help="database URL: sqlite:///PATH (default, relative to the working directory) "
        "or postgresql+psycopg://USER[:PASSWORD]@HOST:PORT/DB",
        parse=str,
    )
    store_dir: Path | str = _setting(
        Path("store"),
        env="FAPL_STORE_DIR",
        flag="--store",
        help="the MCAP segment store: a directory, or an fsspec URL (file:///PATH, "
        "memory://NAME in one process, s3://BUCKET/PREFIX with s3fs installed; docs/deploy.md)",
        parse=store_location,
    )
    host: str = _setting(
        "127.0.0.1",
        env="FAPL_HOST",
        flag="--host",
        help="address to listen on (0.0.0.0 to accept other machines)",
        parse=str,
    )
    api_port: int = _setting(
        8000,
        env="FAPL_API_PORT",
        flag="--api-port",
        help="TCP port of the HTTP API (0: pick a free port and print it)",
        parse=int,
    )
    lease_seconds: float = _setting(
        600.0,
        env="FAPL_LEASE_SECONDS",
        flag="--lease-seconds",
        help="seconds a rater holds a pair before it returns to the pool",
        parse=float,
    )
    gold_rate: float = _setting(
        0.1,
        env="FAPL_GOLD_RATE",
        flag="--gold-rate",
        help="fraction of assignments that are gold pairs (known answer), in [0, 1]",
        parse=float,
    )
    default_required_judgements: int = _setting(
        1,
        env="FAPL_REQUIRED_JUDGEMENTS",
        flag="--required-judgements",
        help="judgements K a query needs when its registration does not say",
        parse=int,
    )
    max_body_bytes: int = _setting(
        16 * 1024 * 1024,
        env="FAPL_MAX_BODY_BYTES",
        flag="--max-body-bytes",
        help="largest request body accepted, in bytes (larger: 413)",
        parse=int,
    )
    sqlite_synchronous: str = _setting(
        "FULL",
        env="FAPL_SQLITE_SYNCHRONOUS",
        flag="--sqlite-synchronous",
        help="SQLite PRAGMA synchronous: FULL (each acknowledged write is on disk) or NORMAL "
        "(faster; survives a process crash, not a power cut)",
        parse=str,
    )
    export_tmp_dir: Path | None = _setting(
        None,
        env="FAPL_EXPORT_TMP_DIR",
        flag="--export-tmp-dir",
        help="directory where Parquet exports are written before they are sent; cleaned on "
        "start (default: fapl-export in the system's temporary directory)",
        parse=_optional_path,
    )
    public_url: str | None = _setting(
        None,
        env="FAPL_PUBLIC_URL",
        flag="--public-url",
        help="URL raters open (e.g. https://label.example.org); used for invite links",
        parse=_optional_str,
    )

    ui_url: str | None = _setting(
        None,
        env="FAPL_UI_URL",
        flag="--ui-url",
        help="URL of the web UI (fapl web) serving these raters; /healthz then reports it too",
        parse=_optional_str,
    )

    def __post_init__(self) -> None:
        if not 0.0 < self.lease_seconds <= 7 * 24 * 3600:
            raise ValueError(
                f"lease_seconds={self.lease_seconds!r}: expected a number of seconds in (0, 604800]"
            )
        if not 0.0 <= self.gold_rate <= 1.0:
            raise ValueError(f"gold_rate={self.gold_rate!r}: expected a fraction in [0, 1]")
        if not 0 <= self.api_port <= 65535:
            raise ValueError(f"api_port={self.api_port!r}: expected a TCP port in [0, 65535]")
        if self.default_required_judgements < 1:
            raise ValueError(
                f"default_required_judgements={self.default_required_judgements!r}: "
                "expected at least 1"
            )
        if self.max_body_bytes < 1024:
            raise ValueError(
                f"max_body_bytes={self.max_body_bytes!r}: expected at least 1024 bytes"
            )
        if self.sqlite_synchronous.upper() not in SQLITE_SYNCHRONOUS:
            raise ValueError(
                f"sqlite_synchronous={self.sqlite_synchronous!r}: expected one of "
                f"{', '.join(SQLITE_SYNCHRONOUS)}"
            )

    # -- construction ---------------------------------------------------------------------

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> Settings:
        """Defaults, overridden by environment variables, overridden by ``overrides``."""
        environ = os.environ if environ is None else environ
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            raw = environ.get(f.metadata["env"])
            if raw is not None:
                values[f.name] = _parse(f, raw)
        values.update(overrides)
        return cls(**values)

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser, names: tuple[str, ...] | None = None):
        """Add a flag per setting (or per setting in ``names``) to ``parser``.

        Flags default to None so that :meth:`from_args` can tell "not given" from a value.
        """
        for f in dataclasses.fields(cls):
            if names is not None and f.name not in names:
                continue
            default = f.default if f.default is not None else "unset"
            parser.add_argument(
                f.metadata["flag"],
                dest=f"setting_{f.name}",
                default=None,
                metavar=f.name.upper(),
                help=f"{f.metadata['help']} [env {f.metadata['env']}; default {default}]",
            )

    @classmethod
    def from_args(cls, args: argparse.Namespace, environ: Mapping[str, str] | None = None):
        """Settings from parsed flags (see :meth:`add_arguments`), then environment, defaults."""
        overrides = {}
        for f in dataclasses.fields(cls):
            raw = getattr(args, f"setting_{f.name}", None)
            if raw is not None:
                overrides[f.name] = _parse(f, raw, source=f.metadata["flag"])
        return cls.from_env(environ, **overrides)


def _parse(f: dataclasses.Field, raw: str, source: str | None = None) -> Any:
    try:
        return f.metadata["parse"](raw)
    except ValueError as exc:
        where = source or f.metadata["env"]
        raise ValueError(f"{where}={raw!r}: expected {f.type} ({f.metadata['help']})") from exc
