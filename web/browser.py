"""How the project drives a real browser (the browser tests and bench/web.py): Debian's
Chromium at ``/usr/bin/chromium`` (the ``chromium`` package; ``make test`` installs it)
through playwright's ``executable_path`` — never a browser download."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["CHROMIUM", "CHROMIUM_FLAGS", "launch"]

CHROMIUM = Path(os.environ.get("FAPL_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    # WebGL in software (SwiftShader): the viser canvas needs WebGL and there is no GPU.
    "--enable-unsafe-swiftshader",
]


def launch(playwright):
    """Launch headless Chromium (every context playwright opens in it is a fresh profile).

    Raises FileNotFoundError naming the path and the package when it is not installed.
    """
    if not CHROMIUM.exists():
        raise FileNotFoundError(
            f"{CHROMIUM} is missing: install Debian's chromium package "
            "(`apt-get install -y chromium`; `make test` does it)"
        )
    return playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_FLAGS)
