"""What a FAPL job labelled through the service must show when it is done, whoever ran it
(test_service_loop: one service, a worker killed and replaced; test_deployment: two
services and two workers on one PostgreSQL): its checkpoint's judgements are the service's,
each once, in id order, none skipped; each label is the raters' deterministic answer on the
published segments; nothing is left open for raters."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

V = "/api/v1"

#: A FAPL job through the service small enough for an end-to-end test: two rounds of four
#: pairs, each judged by two raters.
TINY_FAPL = {
    "humans": 2,
    "episodes": 9,
    "num_envs": 2,
    "demos": 2,
    "exploration_episodes": 3,
    "temporary_episodes": 1,
    "learning_starts": 64,
    "buffer_capacity": 5_000,
    "batch_size": 32,
    "updates_per_step": 0.25,
    "eval_every": 0,
    "tensorboard": False,
    "progress_every": 0,
    "sac": {"hidden_sizes": [32, 32]},
    "labels": 8,
    "labels_per_round": 4,
    "round_every": 60,
    "segment_length": 10,
    "reward_hidden": 16,
    "reward_epochs": 5,
    "heldout_segments": 0,
    "rater": "service",
    "raters_per_pair": 2,
    "poll_every": 0.2,
}


def run_judgements(c: Any, run_id: int) -> list[dict]:
    """Every judgement of the run's queries, in id order (``c``: an httpx client of the
    service with an operator or admin token)."""
    out, cursor = [], 0
    while True:
        page = c.get(f"{V}/judgements", params={"after": cursor, "run_id": run_id}).json()
        out += page["judgements"]
        if not page["judgements"]:
            return out
        cursor = page["next_cursor"]


def finished_state(c: Any, job_id: int, run_dir: Path) -> dict[str, Any]:
    """The finished job's preference state (its checkpoint's), checked: the judgements it
    used are the service's, once each, in id order, none skipped before its cursor; after
    it only its final round's pairs can have been judged; every round closed; nothing is
    left open for the raters. Returns the state with ``stored`` (the run's judgements) and
    ``query_of`` (pair key -> query id) added."""
    from trainer.checkpoint import load_checkpoint
    from trainer.config import TrainConfig

    ckpt = load_checkpoint(run_dir)
    cfg = TrainConfig.from_saved(ckpt.config)
    assert cfg.service_run == job_id and cfg.rater == "service"
    state = dict(ckpt.state["reward"])
    used = state["judgements"]
    stored = run_judgements(c, job_id)
    assert stored and state["rounds"] >= 1
    labelled = state["labelled"]
    assert labelled and state["pending"] == {}
    ids = [j["id"] for j in used]
    assert ids == sorted(set(ids)) and set(ids) <= {j["id"] for j in stored}
    cursor = state["source"]["cursor"]
    assert set(ids) == {j["id"] for j in stored if j["id"] <= cursor}  # none skipped
    final_round = {int(q) for q, key in state["source"]["keys"].items() if key not in labelled}
    assert {j["query_id"] for j in stored if j["id"] > cursor} <= final_round
    status = c.get(f"{V}/runs/{job_id}/status").json()
    assert status["queries"].get("open", 0) == 0, status
    state["stored"] = stored
    state["query_of"] = {k: int(q) for q, k in state["source"]["keys"].items()}
    state["config"] = cfg
    return state


def answer(query: dict, store_dir: Path, fov: float) -> float:
    """The deterministic rater's answer to a query (``GET /queries/{id}``) on its segments
    as published (read back from the store): 1 if A's social score is higher, 0 if lower,
    0.5 if equal."""
    from server.store import SegmentStore
    from trainer.preference.score import step_scores

    q = query
    segments = SegmentStore(store_dir)
    a, b = (
        step_scores([r.rater_view(fov) for r in segments.read(x).records]).sum()
        for x in (q["segment_a"], q["segment_b"])
    )
    return 1.0 if a > b else 0.0 if a < b else 0.5


def fov_of(cfg: Any) -> float:
    from envsim.scenarios import make_config

    return make_config(cfg.preset).fov


def check_labels_are_the_answers(c: Any, state: dict[str, Any], store_dir: Path) -> None:
    """Each label is the mean of two raters' answers, both the deterministic answer on the
    run's published segments."""
    by_query: dict[int, list[dict]] = {}
    for j in state["stored"]:
        by_query.setdefault(j["query_id"], []).append(j)
    fov = fov_of(state["config"])
    for key, index in state["labelled"].items():
        qid = state["query_of"][key]
        votes = by_query[qid]
        assert len(votes) == 2 and len({v["rater_id"] for v in votes}) == 2
        q = c.get(f"{V}/queries/{qid}").json()
        assert q["segment_a"].startswith(f"run{state['config'].service_run}.")
        truth = answer(q, store_dir, fov)
        assert state["prefs"][index] == truth == np.mean([v["preference"] for v in votes])
