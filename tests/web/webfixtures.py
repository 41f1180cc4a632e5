"""Fixtures for the web UI's tests: a real API server, a real viser UI, a real browser.

The test modules here take them with ``from webfixtures import *``: a ``conftest.py`` would
be imported under the module name ``conftest``, which tests/server's conftest (imported by
name there) already holds.

- ``service``: the labelling service (``server.api.create_app``) served by uvicorn on a free
  loopback port in a thread, over a migrated database (SQLite, or PostgreSQL with the
  ``postgresql`` parameter) and a real segment store, with an admin token;
- ``ui``: a :class:`web.app.WebApp` on a free port against that service;
- ``browser``: Debian's Chromium (``/usr/bin/chromium``) driven by playwright with its
  ``executable_path`` (never a browser download), launched once per module;
- ``page_for(token)``: a fresh browser context (its own storage) with a page open on the
  rater's invite link; every request any page makes is recorded, and a test fails if one
  left the machine.
"""

from __future__ import annotations

import importlib.util
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest


def _server_fixtures():
    """tests/server/conftest.py, loaded under its own name (both files are "conftest")."""
    path = Path(__file__).resolve().parents[1] / "server" / "conftest.py"
    # its own imports (private_postgres) live beside it: also when tests/web runs alone
    if str(path.parent) not in sys.path:
        sys.path.append(str(path.parent))
    spec = importlib.util.spec_from_file_location("fapl_server_test_fixtures", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


_fixtures = _server_fixtures()
fresh_postgres_schema, migrated = _fixtures.fresh_postgres_schema, _fixtures.migrated

#: How long a closed tab's pair stays held (a reload within it resumes the pair).
RELEASE_GRACE = 4.0
LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]"}


def launch_chromium(playwright):
    from web.browser import launch

    try:
        return launch(playwright)
    except FileNotFoundError as exc:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(str(exc))
        pytest.skip(str(exc))


@dataclass
class Service:
    url: str
    admin_token: str
    store_dir: Path
    db: object
    server: object
    thread: threading.Thread

    def client(self, token: str | None = None):
        from server.client import ApiClient

        return ApiClient(self.url, token or self.admin_token)


def _free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)
    return sock


@pytest.fixture(params=["sqlite"])
def service_db_url(request, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'fapl.sqlite3'}"
    else:
        with fresh_postgres_schema() as url:
            yield url


@pytest.fixture
def service(service_db_url: str, tmp_path: Path) -> Iterator[Service]:
    import uvicorn

    from server import auth
    from server.api import create_app
    from server.settings import Settings

    db = migrated(service_db_url)
    store = tmp_path / "store"
    store.mkdir()
    settings = Settings.from_env(
        {}, db_url=service_db_url, store_dir=store, gold_rate=0.0, lease_seconds=600
    )
    app = create_app(settings, db=db)
    with db.write() as session:
        _, token = auth.create_rater(session, "root", "admin", via="test")
    sock = _free_socket()
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise AssertionError("the API server did not start")
        time.sleep(0.02)
    svc = Service(
        url=f"http://127.0.0.1:{sock.getsockname()[1]}",
        admin_token=token,
        store_dir=store,
        db=db,
        server=server,
        thread=thread,
    )
    yield svc
    server.should_exit = True
    thread.join(timeout=10)
    db.dispose()


def _seed_pairs(
    svc: Service, n: int, *, k: int = 1, seed: int = 0, n_humans: int = 5, length: int = 12
) -> list[int]:
    """Write 2n synthetic segments to the store, register them and n pairs (K = ``k``)."""
    from server.store import SegmentStore
    from server.store.synthetic import random_segment

    rng = np.random.default_rng(seed)
    segs = [
        random_segment(rng, length=length, n_humans=n_humans, episode=i, run=f"web-{seed}")
        for i in range(2 * n)
    ]
    path = SegmentStore(svc.store_dir).write_segments(segs)
    api = svc.client()
    api.register_stored(segs, path.name)
    return api.register_queries(
        [
            {
                "segment_a": segs[2 * i].segment_id,
                "segment_b": segs[2 * i + 1].segment_id,
                "required_judgements": k,
                "key": f"web-{seed}-{i}",
            }
            for i in range(n)
        ]
    )


@pytest.fixture
def ui(service: Service) -> Iterator[object]:
    from web.app import WebApp

    app = WebApp(service.url, port=0, release_grace=RELEASE_GRACE)
    yield app
    app.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch_chromium(p)
        yield b
        b.close()


@dataclass
class Pages:
    """Opens pages in fresh contexts; remembers every URL any of them requested."""

    browser: object
    base_url: str
    requests: list[str] = field(default_factory=list)
    contexts: list = field(default_factory=list)

    def open(self, token: str | None, *, width: int = 1400, height: int = 800):
        ctx = self.browser.new_context(viewport={"width": width, "height": height})
        self.contexts.append(ctx)
        page = ctx.new_page()
        page.on("request", lambda r: self.requests.append(r.url))
        url = self.base_url + ("/" if token is None else f"/#token={token}")
        page.goto(url)
        return page

    def outside(self) -> list[str]:
        """Requests to anywhere but this machine (data: URLs are in-page; a blob: URL is
        judged by the origin it names)."""
        out = []
        for u in self.requests:
            if u.startswith("data:"):
                continue
            inner = u[len("blob:") :] if u.startswith("blob:") else u
            if urlparse(inner).hostname not in LOCAL_HOSTS:
                out.append(u)
        return out


def _check_local(p: Pages) -> None:
    for ctx in p.contexts:
        ctx.close()
    # The page must make no request outside the machine (viser's client ships in its wheel).
    assert p.requests, "no request was recorded"
    assert p.outside() == [], f"requests left the machine: {p.outside()[:5]}"


@pytest.fixture
def pages(browser, ui) -> Iterator[Pages]:
    p = Pages(browser=browser, base_url=ui.url)
    yield p
    _check_local(p)


@pytest.fixture
def pages_in(browser) -> Iterator[object]:
    """``pages_in(ui_url)``: :class:`Pages` for a UI the test started itself."""
    made: list[Pages] = []

    def make(url: str) -> Pages:
        made.append(Pages(browser=browser, base_url=url))
        return made[-1]

    yield make
    for p in made:
        _check_local(p)


@pytest.fixture
def seed_pairs(service):
    """``seed_pairs(n, k=1, seed=0, n_humans=5, length=12)``: n pairs to label; their ids."""
    return lambda n, **kw: _seed_pairs(service, n, **kw)


@pytest.fixture
def add_rater(service):
    """``add_rater(name, role="rater")``: a new account's token."""
    return lambda name, role="rater": service.client().create_rater(name, role).token
