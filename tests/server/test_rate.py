"""``fapl rate --synthetic N`` against a real service: N rater processes label every pair
through the API, each judgement the deterministic rater's answer on the rater view of the
two segments (in database order, whatever order each rater was shown), never beyond K."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter

import pytest
from conftest import REPO, store_pairs

from fapl.process import default_sigint
from server.client import ApiClient
from trainer.preference.score import step_scores

PAIRS, K = 6, 2


def rate(base_url: str, token_file, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fapl", "rate", "--url", base_url, "--token-file",
         str(token_file), "--idle-exit", "2", "--poll", "0.2", *extra],
        capture_output=True, text=True, timeout=180, cwd=REPO,
    )  # fmt: skip


@pytest.fixture
def seeded(db_url, tmp_path, served):
    with served(db_url, tmp_path) as s, ApiClient(s.base_url, s.admin_token) as api:
        segments = store_pairs(api, tmp_path / "store", pairs=PAIRS, k=K, seed=3)
        token_file = tmp_path / "admin-token"
        token_file.write_text(s.admin_token)
        yield s, api, token_file, segments


def test_synthetic_raters_label_every_pair_as_the_score_says(seeded):
    s, api, token_file, segments = seeded
    done = rate(s.base_url, token_file, "--synthetic", "3", "--seed", "5")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "stored 12 judgements" in done.stdout, done.stdout
    rows, _ = api.judgements()
    assert len(rows) == PAIRS * K
    assert max(Counter(r["query_id"] for r in rows).values()) == K
    assert len({(r["query_id"], r["rater_id"]) for r in rows}) == len(rows)  # once per rater
    names = {r.id: r.name for r in api.list_raters()}
    assert {names[r["rater_id"]] for r in rows} <= {f"synthetic-5-{i}" for i in range(3)}
    for r in rows:
        a, b = (segments[r[k]] for k in ("segment_a", "segment_b"))
        ra, rb = (step_scores([x.rater_view() for x in seg.records]).sum() for seg in (a, b))
        assert r["preference"] == (1.0 if ra > rb else 0.0 if ra < rb else 0.5), r


def test_a_rater_that_skips_everything_stores_nothing_and_stops_when_idle(seeded):
    s, api, token_file, _ = seeded
    done = rate(s.base_url, token_file, "--synthetic", "1", "--skip", "1e9")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "stored 0 judgements" in done.stdout
    assert api.judgements()[0] == []
    bad = rate(s.base_url, token_file, "--synthetic", "1", "--mistake", "2")
    assert bad.returncode == 2 and "mistake" in bad.stderr


def test_ctrl_c_stops_every_rater_process(seeded, tmp_path):
    import signal
    import time

    s, api, token_file, _ = seeded
    proc = subprocess.Popen(
        [sys.executable, "-m", "fapl", "rate", "--url", s.base_url, "--token-file",
         str(token_file), "--synthetic", "2", "--poll", "0.2", "--skip", "1e9"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        preexec_fn=default_sigint,  # Ctrl-C as from a terminal, also in a background job
    )  # fmt: skip
    time.sleep(6)  # both raters are up, skipping every pair and waiting for new ones
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out
    left = subprocess.run(["pgrep", "-f", f"fapl rate .*{token_file}"], capture_output=True)
    assert left.returncode == 1, left  # no rater process left behind
