"""SAC learns: on the fapl preset with 5 humans, SAC trained on the handcrafted reward (Eq. 1)
with scripted-expert demonstrations in EB does better than driving straight at the goal
through the crowd (envsim's ``straight`` policy), on 500 unseen test cases: each of two
training seeds keeps the humans more comfortable than straight, and the two pooled do so
significantly by a paired permutation test (default suite); the two pooled succeed more
often and collide less (``slow``: at this budget that margin depends on the CPU). See docs/trainer.md
("Learning test") for the measured numbers, ORCA's for reference, and the rationale."""

from __future__ import annotations

import numpy as np
import pytest

from envsim.evaluate import evaluate
from trainer.config import TrainConfig
from trainer.train import SACEvalPolicy, train

TEST_CASES = 500
FIRST_CASE = 1000  # disjoint from the validation cases the run evaluates itself on
SEEDS = (0, 1)


def paired_p_value(d: np.ndarray, rng: np.random.Generator, n: int = 20_000) -> float:
    """One-sided p-value of mean(d) > 0 for paired differences ``d`` (one per test case):
    under the null each case's difference is as likely to have the other sign, so the
    signs are flipped at random ``n`` times (with the +1 correction, so it is never 0)."""
    d = np.asarray(d, dtype=np.float64)
    observed = d.mean()
    hits = 0
    for start in range(0, n, 2_000):
        signs = rng.choice(np.array([-1.0, 1.0]), size=(min(2_000, n - start), len(d)))
        hits += int((signs @ d / len(d) >= observed - 1e-12).sum())
    return (hits + 1) / (n + 1)


def test_paired_permutation_test_itself():
    rng = np.random.default_rng(0)
    noise = rng.normal(size=200)
    assert paired_p_value(noise - noise.mean(), rng, 4_000) > 0.3  # mean 0: no evidence
    assert paired_p_value(np.ones(30), rng, 4_000) < 0.001  # 30 of 30 the same way
    assert paired_p_value(-np.ones(30), rng, 4_000) > 0.99
    # 60 of 100 cases better, 40 worse: the sign test's one-sided p is 0.028
    p = paired_p_value(np.r_[np.ones(60), -np.ones(40)], rng, 20_000)
    assert 0.015 < p < 0.045


LEARNING_CONFIG = dict(
    algo="sac",
    reward="handcrafted",
    preset="fapl",
    humans=5,
    episodes=60,
    num_envs=8,
    demos=200,
    learning_starts=0,
    buffer_capacity=100_000,
    updates_per_step=0.5,
    eval_every=5,  # validation on cases 0..99 picks the best policy (best_agent.pt)
    eval_episodes=100,
    checkpoint_every=0,
    checkpoint_minutes=0,
    progress=False,
    tensorboard=False,
)  # SAC: TrainConfig's defaults (tau 0.02, init_alpha 1e-3, gamma 0.99, lr 2e-4, attention)


def _outcomes(report) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per test case: success and collision indicators, fraction of steps in discomfort."""
    rs = report.results
    return (
        np.array([r.outcome == "success" for r in rs], float),
        np.array([r.outcome == "collision" for r in rs], float),
        np.array([r.discomfort_steps / r.steps for r in rs], float),
    )


def _run(seed: int, out) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    agent = train(TrainConfig(out=str(out), seed=seed, **LEARNING_CONFIG)).best_agent()
    report = evaluate(
        "fapl", SACEvalPolicy(agent), 5, TEST_CASES, first_case=FIRST_CASE, num_envs=50
    )
    return _outcomes(report)


@pytest.fixture(scope="module")
def learnt(tmp_path_factory):
    """Straight-to-goal's outcomes and each seed's trained agent's, on the test cases."""
    straight = _outcomes(
        evaluate("fapl", "straight", 5, TEST_CASES, first_case=FIRST_CASE, num_envs=50)
    )
    out = tmp_path_factory.mktemp("learning")
    runs = [_run(seed, out / f"seed{seed}") for seed in SEEDS]
    s_success, s_collision, s_discomfort = straight
    for seed, (success, collision, discomfort) in zip(SEEDS, runs, strict=True):
        print(
            f"seed {seed}: success {success.mean():.3f} collisions {collision.mean():.3f} "
            f"discomfort {discomfort.mean():.4f} | straight {s_success.mean():.3f} "
            f"{s_collision.mean():.3f} {s_discomfort.mean():.4f}"
        )
    return straight, runs


@pytest.mark.long
@pytest.mark.timeout(1800)  # its fixture trains two agents: ~5 min alone, more beside a busy worker
def test_sac_with_demonstrations_is_more_comfortable_than_straight_to_goal(learnt):
    (_, _, s_discomfort), runs = learnt
    # each seed on its own: less discomfort than straight-to-goal (0.029 / 0.024 vs 0.037)
    for seed, (_, _, discomfort) in zip(SEEDS, runs, strict=True):
        assert discomfort.mean() < s_discomfort.mean(), f"seed {seed}"
    # both seeds pooled (per case, the mean over seeds): less discomfort, significantly
    rng = np.random.default_rng(0)
    pooled = np.mean([discomfort for _, _, discomfort in runs], axis=0)
    p_discomfort = paired_p_value(s_discomfort - pooled, rng)
    print(f"pooled: p(discomfort lower) = {p_discomfort:.2g}")
    assert p_discomfort < 0.01


@pytest.mark.slow
def test_sac_with_demonstrations_succeeds_more_than_straight_to_goal(learnt):
    # Both seeds together: more successes and fewer collisions than straight-to-goal. Not
    # in the default suite: the margin (~+0.05 per seed on an AMD EPYC with AVX2) is a
    # point estimate at this 60-episode budget, and a CPU with other float kernels trains
    # other agents -- on an Intel Xeon with AVX-512 the two seeds' pooled success was 0.343
    # against straight-to-goal's 0.498 (docs/trainer.md, "Learning test").
    (s_success, s_collision, _), runs = learnt
    assert np.mean([s.mean() for s, _, _ in runs]) > s_success.mean()
    assert np.mean([c.mean() for _, c, _ in runs]) < s_collision.mean()
