"""server.db.engine.Prepared reads SQLAlchemy attributes that are not (all) public API. The
version is pinned to one minor release; these tests fail, naming the attribute, when the
installed SQLAlchemy no longer has one of them as Prepared expects."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import sqlalchemy
from sqlalchemy import create_engine
from sqlalchemy.exc import DBAPIError
from sqlalchemy.sql.compiler import SQLCompiler

from server.db.engine import SQLALCHEMY_INTERNALS, check_sqlalchemy_internals

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "url", ["sqlite:///x.sqlite3", "postgresql+psycopg://u@localhost/db"], ids=["sqlite", "pg"]
)
def test_the_attributes_prepared_reads_are_there(url):
    engine = create_engine(url)  # no connection is made
    try:
        check_sqlalchemy_internals(engine.dialect)  # raises RuntimeError naming the attribute
    finally:
        engine.dispose()


def test_the_installed_sqlalchemy_is_the_pinned_minor_version():
    pin = re.search(r'"sqlalchemy>=([\d.]+),<([\d.]+)"', (REPO / "pyproject.toml").read_text())
    assert pin, "pyproject.toml must pin sqlalchemy to one minor version (>=X.Y.Z,<X.Y+1)"
    low, high = (tuple(int(p) for p in v.split(".")) for v in pin.groups())
    installed = tuple(int(p) for p in sqlalchemy.__version__.split(".")[:3])
    assert low <= installed < high, (sqlalchemy.__version__, pin.groups())
    assert high[:2] == (low[0], low[1] + 1), "the pin spans more than one minor version"


def test_a_changed_attribute_is_named(monkeypatch):
    dialect = create_engine("sqlite:///x.sqlite3").dialect
    monkeypatch.setattr(SQLCompiler, "construct_params", lambda self, *a, **k: None)
    with pytest.raises(RuntimeError, match=r"SQLCompiler\.construct_params"):
        check_sqlalchemy_internals(dialect)
    monkeypatch.undo()
    monkeypatch.delattr(DBAPIError, "instance")
    with pytest.raises(RuntimeError, match=r"DBAPIError\.instance"):
        check_sqlalchemy_internals(dialect)
    assert any("DBAPIError.instance" in line for line in SQLALCHEMY_INTERNALS)
