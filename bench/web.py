"""Benchmark: the web UI in a real browser — next-pair latency and server CPU per client.

Run with ``python bench/web.py`` (``make bench``); prints ONE JSON object on stdout
(progress goes to stderr). It

1. writes synthetic 35-step segments (the paper's length) to a fresh segment store, makes a
   fresh SQLite database, starts ``fapl serve`` and ``fapl web`` as subprocesses on free
   loopback ports, and registers the pairs and raters through the API;
2. **latency**: one rater in headless Chromium (Debian's ``/usr/bin/chromium``) labels
   ``--pairs`` pairs by keyboard. In the page, a capturing keydown listener notes the time
   of the key; the time the next pair is *fully drawn* is the second animation frame after
   the page's text names the new pair (the scene's update arrives in the same atomic
   message batch as that text, so the frame after it shows the new pair). Reported:
   ``next_pair_median_ms``, ``next_pair_p95_ms`` (targets: median <= 100 ms, p95 <= 250 ms);
3. **CPU**: ``--clients`` raters in separate browser contexts each replay a pair on loop at
   ``--tick-hz`` (20); the UI process's CPU time (``/proc/PID/stat``, user + system) over
   ``--seconds`` is divided by clients and seconds: ``ui_cpu_ms_per_client_s``. The
   baseline, measured in the same run with the same clients connected and their replays
   paused, is ``ui_idle_cpu_ms_per_client_s``; ``ui_playback_cpu_ms_per_client_s`` is the
   difference.

The browser, the API and the UI share this machine's cores: the latency includes software
WebGL drawing the frame, and a busy machine shows in the numbers (``cpu`` names the CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fapl.machine import cpu_info  # noqa: E402

# In the page: the time of the last keydown, and the time the page's text first named a
# pair other than the one shown at that keydown, plus two animation frames.
PROBE = """
() => {
  window.__fapl = {key: 0, drawn: 0, pair: null};
  const pairNow = () => { const m = /Pair (\\d+) —/.exec(document.body.innerText); return m ? m[1] : null; };
  document.addEventListener("keydown", () => {
    window.__fapl.key = performance.now(); window.__fapl.drawn = 0; window.__fapl.pair = pairNow();
  }, true);
  new MutationObserver(() => {
    const f = window.__fapl;
    if (f.key && !f.drawn && pairNow() !== null && pairNow() !== f.pair) {
      f.drawn = -1; f.text = performance.now();
      requestAnimationFrame(() => requestAnimationFrame(() => { f.drawn = performance.now(); }));
    }
  }).observe(document.body, {subtree: true, childList: true, characterData: true});
}
"""


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def proc_cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def start(cmd: list[str], marker: str, log_path: Path) -> tuple[subprocess.Popen, str]:
    """Start a fapl subprocess; return it and the URL it prints after ``marker``."""
    with open(log_path, "w") as err:  # the child keeps its own copy of the descriptor
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO)
    found: list[str] = []

    def pump() -> None:
        for line in proc.stdout:
            if marker in line and not found:
                found.append(line.split(marker, 1)[1].split()[0])

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + 60
    while not found:
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{cmd[:4]} did not start; log:\n{log_path.read_text()[-2000:]}")
        time.sleep(0.05)
    return proc, found[0].rstrip(")")


def seed(api_url: str, token: str, store: Path, pairs: int, length: int, humans: int) -> None:
    from server.client import ApiClient
    from server.store import SegmentStore
    from server.store.synthetic import random_segment

    rng = np.random.default_rng(0)
    segs = [
        random_segment(rng, length=length, n_humans=humans, episode=i) for i in range(2 * pairs)
    ]
    path = SegmentStore(store).write_segments(segs)
    api = ApiClient(api_url, token)
    api.register_stored(segs, path.name)
    api.register_queries(
        [
            {"segment_a": segs[2 * i].segment_id, "segment_b": segs[2 * i + 1].segment_id}
            for i in range(pairs)
        ]
    )


def measure_latency(browser, ui_url: str, token: str, pairs: int) -> list[float]:
    ctx = browser.new_context(viewport={"width": 1280, "height": 720})
    page = ctx.new_page()
    page.goto(f"{ui_url}/#token={token}")
    page.wait_for_function("() => /Pair \\d+ —/.test(document.body.innerText)", timeout=30_000)
    page.evaluate(PROBE)
    out = []
    for i in range(pairs):
        time.sleep(0.35)  # past the UI's "watch it first" guard (0.3 s)
        page.keyboard.press(str(1 + i % 3))
        page.wait_for_function("() => window.__fapl.drawn > 0", timeout=30_000)
        f = page.evaluate("() => window.__fapl")
        out.append((f["drawn"] - f["key"], f["text"] - f["key"]))
    ctx.close()
    return out


def measure_cpu(browser, ui_url: str, ui_pid: int, tokens: list[str], seconds: float):
    pages = []
    for tok in tokens:
        ctx = browser.new_context(viewport={"width": 1000, "height": 600})
        page = ctx.new_page()
        page.goto(f"{ui_url}/#token={tok}")
        pages.append(page)
    for page in pages:
        page.wait_for_function("() => /Pair \\d+ —/.test(document.body.innerText)", timeout=60_000)
        page.get_by_text("Loop", exact=True).click()  # replay on loop: steady playback
        page.get_by_role("button", name="Restart").click()  # playing, whatever it did so far
    time.sleep(1.0)

    def window() -> float:
        c0, t0 = proc_cpu_seconds(ui_pid), time.monotonic()
        time.sleep(seconds)
        return (proc_cpu_seconds(ui_pid) - c0) / (time.monotonic() - t0)

    playing = window()
    for page in pages:
        page.keyboard.press(" ")  # pause every replay: the idle baseline
    time.sleep(0.5)
    idle = window()
    for page in pages:
        page.context.close()
    n = len(tokens)
    return playing * 1000 / n, idle * 1000 / n


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", type=int, default=50, help="pairs labelled for the latency (50)")
    p.add_argument("--clients", type=int, default=10, help="clients replaying for the CPU (10)")
    p.add_argument("--seconds", type=float, default=8.0, help="each CPU window, s (8)")
    p.add_argument("--tick-hz", type=float, default=20.0, help="the UI's playback rate (20)")
    p.add_argument("--humans", type=int, default=10, help="humans per segment (10)")
    args = p.parse_args(argv)

    from playwright.sync_api import sync_playwright

    from server.client import ApiClient
    from web.browser import launch
    from web.page import SOFTWARE_DPR

    tmp = Path(tempfile.mkdtemp(prefix="fapl-bench-web-"))
    store = tmp / "store"
    store.mkdir()
    db_url = f"sqlite:///{tmp / 'fapl.sqlite3'}"
    py = [sys.executable, "-m", "fapl"]
    subprocess.run(
        [*py, "db", "upgrade", "--db", db_url], check=True, cwd=REPO, capture_output=True
    )
    admin = json.loads(
        subprocess.run(
            [*py, "raters", "add", "bench-admin", "--role", "admin", "--json", "--db", db_url],
            check=True,
            cwd=REPO,
            capture_output=True,
            text=True,
        ).stdout
    )["token"]
    procs = []
    try:
        api_proc, api_url = start(
            [
                *py,
                "serve",
                "--db",
                db_url,
                "--store",
                str(store),
                "--api-port",
                "0",
                "--gold-rate",
                "0",
            ],
            "listening on ",
            tmp / "serve.log",
        )
        procs.append(api_proc)
        ui_proc, ui_url = start(
            [*py, "web", "--api", api_url, "--port", "0", "--tick-hz", str(args.tick_hz)],
            "serving ",
            tmp / "web.log",
        )
        procs.append(ui_proc)
        log(f"API {api_url}, UI {ui_url}")
        seed(api_url, admin, store, args.pairs + args.clients + 5, 35, args.humans)
        api = ApiClient(api_url, admin)
        rater = api.create_rater("bench-latency").token
        others = [api.create_rater(f"bench-{i}").token for i in range(args.clients)]
        with sync_playwright() as pw:
            browser = launch(pw)
            log(f"latency over {args.pairs} pairs ...")
            both = measure_latency(browser, ui_url, rater, args.pairs)
            lat = [d for d, _ in both]
            text = [t for _, t in both]
            log(
                f"next pair: median {statistics.median(lat):.1f} ms, p95 "
                f"{np.percentile(lat, 95):.1f} ms (text {statistics.median(text):.1f} ms)"
            )
            log(f"CPU with {args.clients} clients at {args.tick_hz:g} Hz ...")
            playing, idle = measure_cpu(browser, ui_url, ui_proc.pid, others, args.seconds)
            browser.close()
        rows, _ = api.judgements()
    finally:
        for proc in procs:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    median = statistics.median(lat)
    p95 = float(np.percentile(lat, 95))
    out = {
        "bench": "web",
        **cpu_info(),
        "python": platform.python_version(),
        "browser": "Debian chromium, headless, software WebGL",
        # device px per CSS px the page draws the scene at without a GPU (web/page.py)
        "software_dpr": SOFTWARE_DPR,
        "pairs": args.pairs,
        "stored": len(rows),
        "next_pair_median_ms": round(median, 1),
        "next_pair_p95_ms": round(p95, 1),
        "next_pair_max_ms": round(max(lat), 1),
        # of which: keypress to the page's text naming the new pair (the rest is drawing)
        "next_pair_text_median_ms": round(statistics.median(text), 1),
        "clients": args.clients,
        "tick_hz": args.tick_hz,
        "humans": args.humans,
        "ui_cpu_ms_per_client_s": round(playing, 2),
        "ui_idle_cpu_ms_per_client_s": round(idle, 2),
        "ui_playback_cpu_ms_per_client_s": round(playing - idle, 2),
        "targets_met": {
            "next_pair_median_ms<=100": median <= 100,
            "next_pair_p95_ms<=250": p95 <= 250,
        },
    }
    print(json.dumps(out), flush=True)
    return 0 if len(rows) == args.pairs else 1


if __name__ == "__main__":
    sys.exit(main())
