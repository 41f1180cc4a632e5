"""web/page.py: viser's own page with fapl's script, and the port it listens on."""

import socket

import pytest

from web.page import (
    SCRIPT,
    TOKEN_KEY,
    VISER_STORAGE_PREFIX,
    make_viser_server,
    patched_index,
    stock_index,
)


def test_the_page_is_visers_own_with_one_script_added():
    stock = stock_index().read_bytes()
    page = patched_index()
    assert page.replace(SCRIPT.encode(), b"", 1) == stock
    assert (VISER_STORAGE_PREFIX + TOKEN_KEY).encode() in page
    # That viser's client still reads client.local_storage keys under this prefix (its
    # bundle is compressed, so it cannot be read here) is what the browser tests check:
    # an invite link signs the rater in, and a reload finds the token again.


def test_a_page_without_a_head_is_refused(tmp_path):
    f = tmp_path / "index.html"
    f.write_bytes(b"<html><body>changed</body></html>")
    with pytest.raises(RuntimeError, match="no <head>"):
        patched_index(f)


def test_a_taken_port_is_an_error_not_another_port():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)
    port = sock.getsockname()[1]
    try:
        with pytest.raises(OSError, match=f"cannot listen on 127.0.0.1:{port}"):
            make_viser_server("127.0.0.1", port, label="x")
    finally:
        sock.close()
