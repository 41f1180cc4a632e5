"""Benchmark: the trainer's hot loops against their targets (issue 4).

Run with ``python bench/trainer.py`` (``make bench``); prints ONE JSON object on stdout
(progress goes to stderr). ``--threads`` (default 2, this machine's cores) is passed to
``torch.set_num_threads`` once, before anything is built, and so applies to SAC and SB3
alike. Each figure is the median of its timed windows after a warm-up (``--repeats``
windows of ``--window`` seconds each for SAC -- sized in time, so a slow path costs seconds --,
``--repeats`` calls for k-NN, 3 for relabelling); the SB3 and fapl SAC windows are interleaved
so a noisy neighbour on a shared machine hits both. The JSON names the CPU
(``cpu_model``, ``cpu_flags``: :func:`fapl.machine.cpu_info`) and what the probe found it can
run (``native_bf16``, ``onednn``: :mod:`trainer.capability`); bfloat16 variants are skipped
where bf16 is not native, and ``*_bf16_skipped`` says so. ``*_best`` / ``sac_best`` give the
fastest window of each (the figure when nothing else competes for the cores) and
``load_average_at_start/end`` say how busy the machine was.

1. SAC gradient updates per second, batch 256, on a filled replay buffer of random
   transitions with the flat observation size of the env with 10 humans (10 + 10*4 + 10 = 60)
   and a 2-D action:
   - ``sb3_updates_per_s``: Stable-Baselines3 ``SAC("MlpPolicy")`` (net_arch [256, 256] for
     actor and critics, auto entropy), ``model.train(gradient_steps=G, batch_size=256)``;
   - ``sb3_fused_updates_per_s``: the same with ``fused=True`` Adam (one kernel for every
     parameter, as trainer.sac steps): the second, fairer baseline;
   - ``sac_updates_per_s``: ``trainer.sac.SAC`` with ``encoder="flat"`` and hidden sizes
     (256, 256), i.e. the same networks on the same input; each update samples its batch
     from a ``trainer.buffers.ReplayBuffer`` and returns the metrics dict, as SB3's train
     samples and logs;
   - ``sac_attention_updates_per_s``: the default attention encoder (SARL-style) instead;
   - ``sac_bf16_*`` / ``sac_attention_bf16_*``: the same with ``matmul_precision="bfloat16"``
     (an explicit option; float32 is the default);
   - ``sac_vs_sb3`` = sac / sb3 (target >= 2), and ``<variant>_vs_sb3`` /
     ``<variant>_vs_sb3_fused`` likewise.
2. ``relabel_1m_s``: ``ReplayBuffer.relabel`` of 1,000,000 transitions with a 3-member
   RewardEnsemble (3 hidden layers of 256, LeakyReLU) in float32 (the exact default;
   ``relabel_backend`` says which kernels ran: oneDNN's fused linear+activation or aten);
   ``relabel_1m_bf16_s`` with ``precision="bf16"`` and ``relabel_bf16_max_abs_err``, the
   largest difference of the relabelled rewards from the float32 ones over all 1M rows
   (rewards are in (-1, 1)). ``relabel_gflop`` is the work: 2 * 1e6 * 3 * (62*256 +
   2*256*256 + 256) FLOP = 0.88 TFLOP; ``*_gflops`` the achieved rates. Target <= 2 s.
3. ``knn_entropy_s``: ``trainer.entropy.knn_state_entropy`` (k = 5) for 1,024 queries
   against 100,000 reference states of dimension 40. Target <= 0.5 s.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable

# This file is bench/trainer.py: run as a script its folder comes first on sys.path and
# `import trainer` would find this file instead of the package. Drop that entry.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

import numpy as np  # noqa: E402
import torch  # noqa: E402

OBS_HUMANS = 10
BATCH = 256
RELABEL_ROWS = 1_000_000
KNN_QUERIES, KNN_REFERENCE, KNN_DIM, KNN_K = 1024, 100_000, 40, 5


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def timed(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def random_transitions(n: int, obs_dim: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Observations shaped like the env's: v_max = 1, a 0/1 visibility mask."""
    from trainer.obs import ObsSpec

    spec = ObsSpec(OBS_HUMANS)
    assert spec.dim == obs_dim
    obs = rng.normal(0.0, 3.0, (n, obs_dim)).astype(np.float32)
    obs[:, 2] = 1.0
    obs[:, spec.mask_slice] = rng.integers(0, 2, (n, OBS_HUMANS))
    return {
        "obs": obs,
        "next_obs": np.roll(obs, 1, axis=0),
        "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminated": rng.random(n) < 0.02,
    }


def fill_buffer(buf, data: dict[str, np.ndarray], labelled: bool = True) -> None:
    from trainer.buffers import Source

    n = len(data["obs"])
    buf.add(
        data["obs"],
        data["actions"],
        data["next_obs"],
        terminated=data["terminated"],
        truncated=False,
        collision=data["terminated"],
        goal=False,
        min_distance=np.full(n, np.inf, np.float32),
        source=Source.EXPLORATION,
        episode=0,
        step=0,
        rewards=data["rewards"] if labelled else None,
    )


# ------------------------------------------------------------------------------ 1. SAC
def make_sb3(data: dict[str, np.ndarray], seed: int, *, fused_adam: bool = False):
    import gymnasium as gym
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.logger import Logger

    obs_dim = data["obs"].shape[1]

    class FlatCrowd(gym.Env):
        """Spaces only: SB3 trains from its replay buffer, never steps this env here."""

        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(obs_dim, np.float32), {}

        def step(self, action):
            return np.zeros(obs_dim, np.float32), 0.0, False, False, {}

    n = len(data["obs"])
    model = SB3SAC(
        "MlpPolicy",
        FlatCrowd(),
        buffer_size=n,
        batch_size=BATCH,
        learning_starts=0,
        device="cpu",
        seed=seed,
        verbose=0,
        # SB3's default Adam steps parameter by parameter; fused=True is one kernel for all,
        # as trainer.sac uses: the fairer second baseline.
        policy_kwargs={"optimizer_kwargs": {"fused": True}} if fused_adam else None,
    )
    rb = model.replay_buffer
    rb.observations[:, 0] = data["obs"]
    rb.next_observations[:, 0] = data["next_obs"]
    rb.actions[:, 0] = data["actions"]
    rb.rewards[:, 0] = data["rewards"]
    rb.dones[:, 0] = data["terminated"]
    rb.full, rb.pos = True, 0
    model.set_logger(Logger(None, []))
    return model


def rate_in_window(run: Callable[[int], None], window_s: float, chunk: int = 5) -> float:
    """Updates per second of ``run(chunk)`` repeated until ``window_s`` seconds have passed:
    a window is sized in time, so a slow path costs seconds, never minutes."""
    done, t0 = 0, time.perf_counter()
    while True:
        run(chunk)
        done += chunk
        elapsed = time.perf_counter() - t0
        if elapsed >= window_s:
            return done / elapsed


def bench_sac(repeats: int, seed: int, window_s: float) -> dict[str, object]:
    from trainer.buffers import ReplayBuffer
    from trainer.capability import capabilities
    from trainer.obs import ObsSpec
    from trainer.sac import SAC, SACConfig

    spec = ObsSpec(OBS_HUMANS)
    rng = np.random.default_rng(seed)
    data = random_transitions(50_000, spec.dim, rng)
    buf = ReplayBuffer(len(data["obs"]), spec.dim, 2)
    fill_buffer(buf, data)
    baselines = {"sb3": make_sb3(data, seed), "sb3_fused": make_sb3(data, seed, fused_adam=True)}
    configs = {
        "sac": SACConfig(encoder="flat"),
        "sac_attention": SACConfig(encoder="attention"),  # the trainer's default encoder
    }
    out: dict[str, object] = {}
    if capabilities().bf16:
        configs["sac_bf16"] = SACConfig(encoder="flat", matmul_precision="bfloat16")
        configs["sac_attention_bf16"] = SACConfig(encoder="attention", matmul_precision="bfloat16")
    else:
        out["sac_bf16_skipped"] = "no native bfloat16 on this CPU (avx512_bf16 / amx_bf16)"
    agents = {k: SAC(spec, 2, c, seed=seed) for k, c in configs.items()}
    assert all(c.hidden_sizes == (256, 256) for c in configs.values())  # SB3's net_arch

    def run_ours(agent: SAC, g: int) -> None:
        for _ in range(g):
            agent.update(buf.sample(BATCH, rng))

    runners: dict[str, Callable[[int], None]] = {}
    for key, model in baselines.items():
        runners[key] = lambda g, model=model: model.train(gradient_steps=g, batch_size=BATCH)
    for key, agent in agents.items():
        runners[key] = lambda g, agent=agent: run_ours(agent, g)
    for run in runners.values():  # warm-up: allocator, oneDNN/MKL kernels, Adam state
        rate_in_window(run, window_s / 3)
    rates: dict[str, list[float]] = {k: [] for k in runners}
    for r in range(repeats):  # interleaved: a noisy neighbour hits every variant alike
        for key, run in runners.items():
            rates[key].append(rate_in_window(run, window_s))
        log(
            f"  SAC repeat {r + 1}/{repeats}: "
            + ", ".join(f"{k} {v[-1]:.0f}/s" for k, v in rates.items())
        )
    for k, v in rates.items():
        out[f"{k}_updates_per_s"] = statistics.median(v)
    # Fastest window of each: what the code does when nothing else competes for the cores.
    best: dict[str, float] = {f"{k}_updates_per_s": max(v) for k, v in rates.items()}
    for figures in (out, best):
        for key in agents:
            for base in baselines:
                figures[f"{key}_vs_{base}"] = (
                    figures[f"{key}_updates_per_s"] / figures[f"{base}_updates_per_s"]
                )
    out["sac_best"] = {k: round(v, 3) for k, v in best.items()}
    return out


# -------------------------------------------------------------------------- 2. relabel
def bench_relabel(repeats: int, seed: int, window_s: float) -> dict[str, object]:
    from trainer.buffers import ReplayBuffer
    from trainer.capability import capabilities
    from trainer.obs import ObsSpec
    from trainer.reward_model import RewardEnsemble, choose_backend

    spec = ObsSpec(OBS_HUMANS)
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(RELABEL_ROWS, spec.dim, 2, name="EB")
    fill_buffer(buf, random_transitions(RELABEL_ROWS, spec.dim, rng), labelled=False)
    model = RewardEnsemble(spec.dim, 2, members=3, hidden=256, layers=3, seed=seed)
    in_dim = spec.dim + 2
    flop = 2.0 * RELABEL_ROWS * 3 * (in_dim * 256 + 2 * 256 * 256 + 256)
    out: dict[str, object] = {
        "relabel_gflop": flop / 1e9,
        "relabel_backend": choose_backend("auto", "fp32"),
    }
    variants = [("fp32", "relabel_1m_s")]
    if capabilities().bf16:
        variants.append(("bf16", "relabel_1m_bf16_s"))
        out["relabel_bf16_backend"] = choose_backend("auto", "bf16")
    else:
        out["relabel_bf16_skipped"] = "no native bfloat16 on this CPU (avx512_bf16 / amx_bf16)"
    rewards = {}
    for precision, key in variants:
        fn = model.as_reward_fn(precision=precision)
        buf.relabel(fn, batch_size=RELABEL_ROWS // 20)  # warm-up
        times = [
            timed(lambda fn=fn: buf.relabel(fn, batch_size=RELABEL_ROWS)) for _ in range(repeats)
        ]
        rewards[precision] = buf.rewards.copy()
        out[key] = statistics.median(times)
        out[key.replace("_s", "_gflops")] = flop / out[key] / 1e9
        out[key + "_best"] = min(times)
        log(f"  relabel {precision}: " + ", ".join(f"{t:.2f}s" for t in times))
    if "bf16" in rewards:
        out["relabel_bf16_max_abs_err"] = float(np.abs(rewards["bf16"] - rewards["fp32"]).max())
    return out


# ------------------------------------------------------------------------------ 3. kNN
def bench_knn(repeats: int, seed: int, window_s: float) -> dict[str, float]:
    from trainer.entropy import knn_state_entropy

    g = torch.Generator().manual_seed(seed)
    reference = torch.randn(KNN_REFERENCE, KNN_DIM, generator=g)
    query = reference[:KNN_QUERIES].clone()
    self_index = torch.arange(KNN_QUERIES)  # the queries are buffer rows: exclude themselves

    def run() -> None:
        knn_state_entropy(query, reference, KNN_K, self_index=self_index)

    run()
    times = [timed(run) for _ in range(repeats)]
    log("  knn: " + ", ".join(f"{t:.3f}s" for t in times))
    return {"knn_entropy_s": statistics.median(times), "knn_entropy_s_best": min(times)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threads", type=int, default=2, help="torch.set_num_threads for everything"
    )
    parser.add_argument("--repeats", type=int, default=5, help="SAC and k-NN windows (median)")
    parser.add_argument("--window", type=float, default=1.0, help="seconds per SAC window")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", choices=("sac", "relabel", "knn"), help="run one section")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    from fapl.machine import cpu_info
    from trainer.capability import capabilities

    caps = capabilities()
    result: dict[str, object] = {
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        **cpu_info(),
        "native_bf16": caps.bf16,
        "onednn": caps.onednn,
        "window_s": args.window,
        "load_average_at_start": round(os.getloadavg()[0], 2),
        "repeats": args.repeats,
    }
    sections = {"sac": bench_sac, "relabel": bench_relabel, "knn": bench_knn}
    for name, fn in sections.items():
        if args.only and name != args.only:
            continue
        log(f"{name} ...")
        # Relabelling takes seconds per window: 3 of them; the others use --repeats (>= 3).
        result.update(fn(3 if name == "relabel" else max(3, args.repeats), args.seed, args.window))
    result["load_average_at_end"] = round(os.getloadavg()[0], 2)
    result["targets"] = {
        "sac_vs_sb3": ">= 2",
        "sac_attention_vs_sb3": "reported (the default encoder does more work than SB3's MLP)",
        "relabel_1m_s": "<= 2",
        "knn_entropy_s": "<= 0.5",
    }
    result["bench_wall_s"] = time.perf_counter() - start
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in result.items()}))


if __name__ == "__main__":
    main()
