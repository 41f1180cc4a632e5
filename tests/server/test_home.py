"""``GET /``: the page a person finds at the service's address (server/api/home.py)."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from server.api import create_app
from server.api.home import LABEL_CALLS, choose_media_type
from server.settings import Settings

BROWSER = "text/html,application/xhtml+xml,application/xml;q=0.9,image/avif,*/*;q=0.8"


@pytest.fixture
def client(tmp_path):
    settings = Settings.from_env(
        {}, db_url=f"sqlite:///{tmp_path / 'db.sqlite3'}", store_dir=tmp_path / "store"
    )
    with TestClient(create_app(settings, check=False)) as c:
        yield c


@pytest.mark.parametrize(
    ("accept", "expected"),
    [
        (None, "text/plain"),
        ("*/*", "text/plain"),  # curl, httpx, requests
        (BROWSER, "text/html"),
        ("application/json", "application/json"),
        ("application/json, text/plain;q=0.5", "application/json"),
        ("text/*", "text/plain"),
        ("text/html;q=0.2, text/plain;q=0.1", "text/html"),
        ("text/plain;q=0, */*", "text/html"),  # refused explicitly: the next best
        ("image/png", "text/plain"),  # nothing offered fits: say it in plain text anyway
        ("text/html;q=oops, application/json", "application/json"),
    ],
)
def test_the_media_type_follows_the_accept_header(accept, expected):
    assert choose_media_type(accept) == expected


def test_a_browser_gets_a_page_that_links_the_docs(client):
    r = client.get("/", headers={"Accept": BROWSER})
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert r.headers["vary"] == "Accept"
    assert '<a href="http://testserver/docs">' in r.text and "admin-token" in r.text
    assert "<code>fapl run</code>" in r.text
    assert client.get("/docs").status_code == 200  # the link leads somewhere


def test_curl_gets_plain_text_naming_the_docs_token_and_labelling_calls(client):
    r = client.get("/", headers={"Accept": "*/*"})
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    assert (
        "http://testserver/docs" in r.text
        and "runs/admin-token" in r.text
        and "fapl raters add" in r.text
    )
    for method, path, _ in LABEL_CALLS:
        assert f"{method} " in r.text and path in r.text


def test_a_json_client_gets_the_same_as_json(client):
    r = client.get("/", headers={"Accept": "application/json"})
    assert r.status_code == 200
    body = json.loads(r.text)
    assert body["docs"] == "http://testserver/docs"
    assert body["openapi"] == "http://testserver/openapi.json"
    assert [(c["method"], c["path"]) for c in body["label"]] == [(m, p) for m, p, _ in LABEL_CALLS]
    assert client.get(body["openapi"]).status_code == 200


def test_the_labelling_calls_it_names_are_routes_of_the_api(client):
    paths = client.get("/openapi.json").json()["paths"]
    for method, path, _ in LABEL_CALLS:
        template = path.replace("{id}", "{segment_id}")
        assert method.lower() in paths.get(template, {}), (method, path, sorted(paths))


def test_the_page_is_not_part_of_the_api_schema(client):
    assert "/" not in client.get("/openapi.json").json()["paths"]
