"""Benchmark: envsim's env steps per second against the CrowdNav pattern on RVO2.

Run with ``python bench/envsim.py`` (``make bench``); prints ONE JSON object on stdout.

What is measured, for 5/10/15 humans (env steps per second; one vector step of B envs
counts B env steps; each figure is the median of ``--repeats`` timed windows after a
warm-up that also triggers numba's compilation or cache load):

- ``single_steps_per_s_N``: ``envsim.env.CrowdEnv`` (preset "crowdnav"), one env in a
  Python loop, the robot's action = its preferred velocity straight to the goal, reset on
  episode end.
- ``vector_steps_per_s_N``: ``envsim.vector.CrowdVectorEnv`` with B = 64 (same preset and
  action rule, batched; gymnasium's next-step autoreset).
- ``crowdnav_pattern_steps_per_s_N``: the baseline, CrowdNav's env as vita-epfl/CrowdNav
  runs it (crowd_sim.py + ORCA policy, rewritten here against the PyPI ``pyrvo`` binding of
  the same RVO2 C++ code): every human owns an RVO2 simulator holding all the humans
  (itself first; the robot is invisible), which it re-fills with positions/velocities each
  step, preferred velocity towards its goal for itself and zero for the others, ``doStep``,
  agent 0's velocity is its action; plus CrowdNav's Python bookkeeping per step (state
  objects for every observation, the robot-human collision loop with the segment distance,
  the human-human collision loop, the goal check, the reward chain, the agents' updates) and
  at reset its rejection sampling with fresh policies (fresh simulators). Same scenario
  (circle crossing, radius 4 m, dt 0.25 s, 25 s limit), same action rule.
- ``vector_vs_crowdnav_N`` / ``single_vs_crowdnav_N``: the ratios.
- ``fapl_single_steps_per_s_N`` / ``fapl_vector_steps_per_s_N``: the same for the paper's
  preset "fapl" (22 m x 20 m, FoV 90 deg, regoaling humans), no baseline counterpart.

Also ``render_ms_per_frame``: CPU ms of one ``env.render()`` (fapl, 15 humans, trails).

Targets (issue 2): vector >= 30x and single >= 3x the baseline at 10 humans.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np

# This file is bench/envsim.py: run as a script, its folder comes first on sys.path and
# `import envsim` would find this file instead of the package. Drop that entry.
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]

from fapl.machine import cpu_info  # noqa: E402

HUMANS = (5, 10, 15)
TIME_STEP = 0.25
CIRCLE_RADIUS = 4.0
TIME_LIMIT = 25.0
DISCOMFORT_DIST = 0.2


# ------------------------------------------------------------------------------------------
# The baseline: CrowdNav's env and ORCA policy (vita-epfl/CrowdNav, crowd_sim/envs/) on pyrvo
# ------------------------------------------------------------------------------------------
class _FullState:
    __slots__ = (
        "px",
        "py",
        "vx",
        "vy",
        "radius",
        "gx",
        "gy",
        "v_pref",
        "theta",
        "position",
        "goal_position",
        "velocity",
    )

    def __init__(self, px, py, vx, vy, radius, gx, gy, v_pref, theta):
        self.px, self.py, self.vx, self.vy, self.radius = px, py, vx, vy, radius
        self.gx, self.gy, self.v_pref, self.theta = gx, gy, v_pref, theta
        self.position, self.goal_position, self.velocity = (px, py), (gx, gy), (vx, vy)


class _ObservableState:
    __slots__ = ("px", "py", "vx", "vy", "radius", "position", "velocity")

    def __init__(self, px, py, vx, vy, radius):
        self.px, self.py, self.vx, self.vy, self.radius = px, py, vx, vy, radius
        self.position, self.velocity = (px, py), (vx, vy)


class _JointState:
    __slots__ = ("self_state", "human_states")

    def __init__(self, self_state, human_states):
        self.self_state, self.human_states = self_state, human_states


class _OrcaPolicy:
    """CrowdNav's ``ORCA.predict``: one RVO2 simulator per agent, refilled every call."""

    def __init__(self, time_step: float) -> None:
        self.time_step = time_step
        self.neighbor_dist, self.max_neighbors = 10.0, 10
        self.time_horizon = self.time_horizon_obst = 5.0
        self.radius, self.max_speed, self.safety_space = 0.3, 1.0, 0.0
        self.sim = None

    def predict(self, state: _JointState) -> tuple[float, float]:
        import pyrvo

        s = state.self_state
        params = (self.neighbor_dist, self.max_neighbors, self.time_horizon, self.time_horizon_obst)
        if self.sim is not None and self.sim.get_num_agents() != len(state.human_states) + 1:
            self.sim = None
        if self.sim is None:
            self.sim = pyrvo.RVOSimulator(self.time_step, *params, self.radius, self.max_speed)
            self.sim.add_agent(
                s.position, *params, s.radius + 0.01 + self.safety_space, s.v_pref, s.velocity
            )
            for h in state.human_states:
                self.sim.add_agent(
                    h.position,
                    *params,
                    h.radius + 0.01 + self.safety_space,
                    self.max_speed,
                    h.velocity,
                )
        else:
            self.sim.set_agent_position(0, s.position)
            self.sim.set_agent_velocity(0, s.velocity)
            for i, h in enumerate(state.human_states):
                self.sim.set_agent_position(i + 1, h.position)
                self.sim.set_agent_velocity(i + 1, h.velocity)
        velocity = np.array((s.gx - s.px, s.gy - s.py))
        speed = np.linalg.norm(velocity)
        pref_vel = velocity / speed if speed > 1 else velocity
        self.sim.set_agent_pref_velocity(0, tuple(pref_vel))
        for i in range(len(state.human_states)):
            self.sim.set_agent_pref_velocity(i + 1, (0.0, 0.0))
        self.sim.do_step()
        return self.sim.get_agent_velocity(0).to_tuple()


class _Agent:
    def __init__(self, time_step: float, policy: _OrcaPolicy | None) -> None:
        self.radius, self.v_pref, self.time_step, self.policy = 0.3, 1.0, time_step, policy
        self.px = self.py = self.gx = self.gy = self.vx = self.vy = self.theta = 0.0

    def set(self, px, py, gx, gy, vx, vy, theta):
        self.px, self.py, self.gx, self.gy = px, py, gx, gy
        self.vx, self.vy, self.theta = vx, vy, theta

    def get_observable_state(self):
        return _ObservableState(self.px, self.py, self.vx, self.vy, self.radius)

    def get_full_state(self):
        return _FullState(
            self.px,
            self.py,
            self.vx,
            self.vy,
            self.radius,
            self.gx,
            self.gy,
            self.v_pref,
            self.theta,
        )

    def act(self, ob):
        return self.policy.predict(_JointState(self.get_full_state(), ob))

    def compute_position(self, action):
        return self.px + action[0] * self.time_step, self.py + action[1] * self.time_step

    def step(self, action):
        self.px, self.py = self.compute_position(action)
        self.vx, self.vy = action

    def reached_destination(self):
        return norm(np.array((self.px, self.py)) - np.array((self.gx, self.gy))) < self.radius


def norm(v):
    return np.linalg.norm(v)


def _point_to_segment_dist(x1, y1, x2, y2, x3, y3):
    px, py = x2 - x1, y2 - y1
    if px == 0 and py == 0:
        return np.linalg.norm((x3 - x1, y3 - y1))
    u = ((x3 - x1) * px + (y3 - y1) * py) / (px * px + py * py)
    u = 1 if u > 1 else 0 if u < 0 else u
    return np.linalg.norm((x1 + u * px - x3, y1 + u * py - y3))


class CrowdNavPatternEnv:
    """CrowdNav's ``CrowdSim`` (test phase, circle crossing, invisible robot), as it steps."""

    def __init__(self, humans: int) -> None:
        self.human_num = humans
        self.case = 0

    def reset(self):
        self.global_time = 0.0
        self.human_times = [0] * self.human_num
        self.robot = _Agent(TIME_STEP, None)
        self.robot.set(0, -CIRCLE_RADIUS, 0, CIRCLE_RADIUS, 0, 0, np.pi / 2)
        np.random.seed(1000 + self.case)
        self.case = (self.case + 1) % 500
        self.humans = []
        for _ in range(self.human_num):
            human = _Agent(TIME_STEP, _OrcaPolicy(TIME_STEP))  # a fresh policy, a fresh sim
            while True:
                angle = np.random.random() * np.pi * 2
                px_noise = (np.random.random() - 0.5) * human.v_pref
                py_noise = (np.random.random() - 0.5) * human.v_pref
                px = CIRCLE_RADIUS * np.cos(angle) + px_noise
                py = CIRCLE_RADIUS * np.sin(angle) + py_noise
                collide = False
                for agent in [self.robot, *self.humans]:
                    min_dist = human.radius + agent.radius + DISCOMFORT_DIST
                    if (
                        norm((px - agent.px, py - agent.py)) < min_dist
                        or norm((px - agent.gx, py - agent.gy)) < min_dist
                    ):
                        collide = True
                        break
                if not collide:
                    break
            human.set(px, py, -px, -py, 0, 0, 0)
            self.humans.append(human)
        self.states = []
        return [h.get_observable_state() for h in self.humans]

    def step(self, action):
        human_actions = []
        for human in self.humans:
            ob = [other.get_observable_state() for other in self.humans if other is not human]
            human_actions.append(human.act(ob))
        dmin = float("inf")
        collision = False
        for human in self.humans:
            px, py = human.px - self.robot.px, human.py - self.robot.py
            vx, vy = human.vx - action[0], human.vy - action[1]
            ex, ey = px + vx * TIME_STEP, py + vy * TIME_STEP
            closest = (
                _point_to_segment_dist(px, py, ex, ey, 0, 0) - human.radius - self.robot.radius
            )
            if closest < 0:
                collision = True
                break
            if closest < dmin:
                dmin = closest
        n = len(self.humans)
        for i in range(n):
            for j in range(i + 1, n):
                dx = self.humans[i].px - self.humans[j].px
                dy = self.humans[i].py - self.humans[j].py
                _ = (dx**2 + dy**2) ** 0.5 - self.humans[i].radius - self.humans[j].radius
        end = np.array(self.robot.compute_position(action))
        reaching_goal = norm(end - np.array((self.robot.gx, self.robot.gy))) < self.robot.radius
        if self.global_time >= TIME_LIMIT - 1:
            reward, done = 0.0, True
        elif collision:
            reward, done = -0.25, True
        elif reaching_goal:
            reward, done = 1.0, True
        elif dmin < DISCOMFORT_DIST:
            reward, done = (dmin - DISCOMFORT_DIST) * 0.5 * TIME_STEP, False
        else:
            reward, done = 0.0, False
        self.states.append([self.robot.get_full_state(), [h.get_full_state() for h in self.humans]])
        self.robot.step(action)
        for human, a in zip(self.humans, human_actions, strict=True):
            human.step(a)
        self.global_time += TIME_STEP
        for i, human in enumerate(self.humans):
            if self.human_times[i] == 0 and human.reached_destination():
                self.human_times[i] = self.global_time
        ob = [h.get_observable_state() for h in self.humans]
        return ob, reward, done, {}


def _goal_action(px, py, gx, gy):
    """CrowdNav's preferred-velocity rule: towards the goal, unit speed beyond 1 m."""
    dx, dy = gx - px, gy - py
    d = math.hypot(dx, dy)
    return (dx / d, dy / d) if d > 1 else (dx, dy)


def _goal_actions(robot: np.ndarray) -> np.ndarray:
    """Batched :func:`_goal_action` from observation rows [vx vy vmax vmin px py r h gx gy]."""
    delta = robot[:, 8:10].astype(np.float64) - robot[:, 4:6]
    d = np.hypot(delta[:, 0], delta[:, 1])[:, None]
    return np.where(d > 1, delta / np.maximum(d, 1e-12), delta).astype(np.float32)


# ------------------------------------------------------------------------------------------
# Timing
# ------------------------------------------------------------------------------------------
# The box is shared (other jobs compete for its 2 cores), so wall-clock rates vary with the
# load; the process's CPU time does not. Everything measured here is single-threaded, so
# steps per CPU-second is steps per second on an idle core. Wall-clock rates go beside them.
_WALL: dict[str, float] = {"wall": 0.0, "cpu": 0.0}


def _rate(run: Callable[[int], int], window: float, repeats: int, chunk: int) -> float:
    """Median env steps per CPU-second of ``repeats`` windows of >= ``window`` CPU-s each."""
    run(chunk)  # warm-up (numba compilation or cache load, first episodes)
    rates = []
    for _ in range(repeats):
        steps, c0, w0 = 0, time.process_time(), time.perf_counter()
        while (elapsed := time.process_time() - c0) < window:
            steps += run(chunk)
        _WALL["wall"] += time.perf_counter() - w0
        _WALL["cpu"] += elapsed
        rates.append(steps / elapsed)
    return statistics.median(rates)


def crowdnav_runner(humans: int, reset_time: list[float] | None = None) -> Callable[[int], int]:
    """Steps of the baseline; adds the CPU seconds spent in reset() to ``reset_time[0]``."""
    env = CrowdNavPatternEnv(humans)
    env.reset()

    def run(n: int) -> int:
        for _ in range(n):
            r = env.robot
            _, _, done, _ = env.step(_goal_action(r.px, r.py, r.gx, r.gy))
            if done:
                t0 = time.process_time()
                env.reset()
                if reset_time is not None:
                    reset_time[0] += time.process_time() - t0
        return n

    return run


def single_runner(preset: str, humans: int) -> Callable[[int], int]:
    from envsim.env import CrowdEnv

    env = CrowdEnv(preset=preset, humans=humans)
    obs, _ = env.reset(seed=0)
    state = {"obs": obs}

    def run(n: int) -> int:
        obs = state["obs"]
        for _ in range(n):
            px, py, gx, gy = obs["robot"][[4, 5, 8, 9]].tolist()
            action = _goal_action(px, py, gx, gy)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset()
        state["obs"] = obs
        return n

    return run


def vector_runner(preset: str, humans: int, num_envs: int) -> Callable[[int], int]:
    from envsim.vector import CrowdVectorEnv

    venv = CrowdVectorEnv(num_envs=num_envs, preset=preset, humans=humans, seed=0)
    obs, _ = venv.reset(seed=0)
    state = {"obs": obs}

    def run(n: int) -> int:
        obs = state["obs"]
        for _ in range(n):
            obs, *_ = venv.step(_goal_actions(obs["robot"]))
        state["obs"] = obs
        return n * num_envs

    return run


def render_ms_per_frame(frames: int = 40) -> float:
    """CPU ms per ``env.render()`` frame (fapl, 15 humans, trails of the whole episode)."""
    from envsim.env import CrowdEnv

    env = CrowdEnv(preset="fapl", humans=15, render_mode="rgb_array", time_limit=60.0)
    env.reset(seed=0)
    for _ in range(40):  # a trail of 40 steps behind every agent
        env.step((0.0, 0.2))
    env.render()
    c0 = time.process_time()
    for _ in range(frames):
        env.render()
    return (time.process_time() - c0) / frames * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--window", type=float, default=0.6, help="seconds per timed window")
    parser.add_argument("--repeats", type=int, default=3, help="timed windows per figure")
    parser.add_argument("--num-envs", type=int, default=64, help="B of the vector env")
    parser.add_argument("--humans", type=int, nargs="+", default=list(HUMANS))
    args = parser.parse_args(argv)
    if args.window <= 0 or args.repeats < 1 or args.num_envs < 1:
        parser.error("--window must be > 0, --repeats and --num-envs >= 1")

    t_start = time.perf_counter()
    out: dict[str, object] = {
        "benchmark": "envsim env steps per second",
        "scenario": "crowdnav circle crossing (ratios); fapl preset extra",
        "num_envs": args.num_envs,
        "window_s": args.window,
        "repeats": args.repeats,
        "clock": "process CPU time (steps per CPU-second, single-threaded)",
        "python": platform.python_version(),
        **cpu_info(),
    }
    for n in args.humans:
        reset_time = [0.0]
        c0 = time.process_time()
        base = _rate(crowdnav_runner(n, reset_time), args.window, args.repeats, 50)
        base_cpu = time.process_time() - c0
        single = _rate(single_runner("crowdnav", n), args.window, args.repeats, 200)
        vector = _rate(vector_runner("crowdnav", n, args.num_envs), args.window, args.repeats, 10)
        out[f"crowdnav_pattern_steps_per_s_{n}"] = round(base, 1)
        # how much of the baseline's time its resets (rejection sampling, new simulators) take
        out[f"crowdnav_pattern_reset_share_{n}"] = round(reset_time[0] / base_cpu, 3)
        out[f"single_steps_per_s_{n}"] = round(single, 1)
        out[f"vector_steps_per_s_{n}"] = round(vector, 1)
        out[f"single_vs_crowdnav_{n}"] = round(single / base, 2)
        out[f"vector_vs_crowdnav_{n}"] = round(vector / base, 2)
        out[f"fapl_single_steps_per_s_{n}"] = round(
            _rate(single_runner("fapl", n), args.window, args.repeats, 200), 1
        )
        out[f"fapl_vector_steps_per_s_{n}"] = round(
            _rate(vector_runner("fapl", n, args.num_envs), args.window, args.repeats, 10), 1
        )
        print(f"humans={n}: done", file=sys.stderr)
    out["render_ms_per_frame"] = round(render_ms_per_frame(), 2)
    out["targets_met_10"] = bool(
        out.get("vector_vs_crowdnav_10", 0) >= 30 and out.get("single_vs_crowdnav_10", 0) >= 3
    )
    out["bench_seconds"] = round(time.perf_counter() - t_start, 1)
    # > 1: the process waited for a core (shared box); the rates above are per CPU-second
    out["wall_over_cpu"] = round(_WALL["wall"] / max(_WALL["cpu"], 1e-9), 2)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
