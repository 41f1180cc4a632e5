"""envsim.orca against RVO2: stored RVO2 outputs bit for bit, pyrvo (the same C++
code) on random scenes, ORCA's properties, padding, batching and input checks."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np

# RVO2's C++ as a Python extension (a dev dependency): the differential tests compare
# against it, so a missing install is an import error, never a silent skip.
import pyrvo
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from orca_variants import (
    orca_step,
    orca_step_batch_info,
    orca_step_batch_ordered,
    orca_step_batch_parallel,
)

from envsim import orca

DATA = Path(__file__).resolve().parents[1] / "data" / "orca_rvo2_vectors.json.gz"
F32 = np.float32
PARAMS = {"time_step": 0.25, "neighbor_dist": 10.0, "max_neighbors": 10, "time_horizon": 5.0}
PROPERTY = settings(max_examples=60, deadline=None)


def run_info(pos, vel, pref, radius, max_speed, active=None, **params):
    """The info kernel on a batch; returns (new_velocity, n_lines, lp2_fail)."""
    pos = np.ascontiguousarray(pos, dtype=F32)
    b, n = pos.shape[:2]
    active = np.ones((b, n), dtype=bool) if active is None else np.ascontiguousarray(active)
    out = np.empty((b, n, 2), dtype=F32)
    n_lines = np.empty((b, n), dtype=np.int32)
    fail = np.empty((b, n), dtype=np.int32)
    orca_step_batch_info(
        pos,
        np.ascontiguousarray(vel, dtype=F32),
        np.ascontiguousarray(pref, dtype=F32),
        np.ascontiguousarray(radius, dtype=F32),
        np.ascontiguousarray(max_speed, dtype=F32),
        active,
        F32(params["time_step"]),
        F32(params["neighbor_dist"]),
        int(params["max_neighbors"]),
        F32(params["time_horizon"]),
        out,
        n_lines,
        fail,
    )
    return out, n_lines, fail


def speed64(v):
    v = v.astype(np.float64)
    return np.hypot(v[..., 0], v[..., 1])


# ----------------------------------------------------------------------------------
# Stored RVO2 results
# ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reference():
    with gzip.open(DATA, "rt") as f:
        data = json.load(f)
    scenes = []
    for s in data["scenes"]:
        steps = s["steps"]
        n_steps, n = len(steps), len(s["radius"])
        scenes.append(
            {
                "params": {k: s[k] for k in PARAMS},
                # float64 as stored; the API rounds to float32 as RVO2's setters do.
                "position": np.array([t["position"] for t in steps], dtype=np.float64),
                "velocity": np.array([t["velocity"] for t in steps], dtype=np.float64),
                "pref_velocity": np.array([t["pref_velocity"] for t in steps], dtype=np.float64),
                "radius": np.broadcast_to(np.array(s["radius"]), (n_steps, n)).copy(),
                "max_speed": np.broadcast_to(np.array(s["max_speed"]), (n_steps, n)).copy(),
                "expected": np.array([t["new_velocity"] for t in steps], dtype=F32),
            }
        )
    return scenes


def test_reference_has_the_expected_size(reference):
    assert len(reference) == 120
    assert all(s["position"].shape[0] == 30 for s in reference)
    # The stored results are float32 values printed as Python floats.
    for s in reference:
        assert np.array_equal(s["expected"].astype(np.float64), s["expected"])


def test_matches_rvo2_bit_for_bit(reference):
    """Every agent of every step of the 120 stored scenes: identical float32 bits."""
    mismatches, total = 0, 0
    first_bad = None
    for k, s in enumerate(reference):
        # The 30 steps of one scene are independent inputs: run them as one batch.
        got = orca.compute_velocities(
            s["position"],
            s["velocity"],
            s["pref_velocity"],
            s["radius"],
            s["max_speed"],
            **s["params"],
        )
        assert got.dtype == F32 and got.shape == s["expected"].shape
        bad = ~np.all(got == s["expected"], axis=-1)
        mismatches += int(bad.sum())
        total += bad.size
        if bad.any() and first_bad is None:
            step, agent = np.argwhere(bad)[0]
            first_bad = (k, int(step), int(agent), got[step, agent], s["expected"][step, agent])
    assert mismatches == 0, f"{mismatches} of {total} agents differ from RVO2; first: {first_bad}"
    assert total == 39180


def test_reference_exercises_every_path(reference):
    """The stored scenes cover the fallback LP, overlapping pairs and the neighbour cap,
    and the info kernel's velocities are the public API's."""
    fallback = overlapping_pairs = capped = agents = 0
    for s in reference:
        p = s["params"]
        pos = s["position"].astype(F32)
        out, n_lines, fail = run_info(
            pos, s["velocity"], s["pref_velocity"], s["radius"], s["max_speed"], **p
        )
        assert np.array_equal(out, s["expected"])
        # lp2_fail is the failing line, a valid index below the number of lines.
        assert np.all((fail == -1) | ((fail >= 0) & (fail < n_lines)))
        fallback += int((fail >= 0).sum())
        agents += fail.size
        d = pos[:, :, None, :] - pos[:, None, :, :]
        dist_sq = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
        r = s["radius"].astype(F32)
        comb = r[:, :, None] + r[:, None, :]
        n = pos.shape[1]
        off_diag = ~np.eye(n, dtype=bool)
        overlapping_pairs += int(((dist_sq <= comb * comb) & off_diag).sum()) // 2
        in_range = ((dist_sq < F32(p["neighbor_dist"]) ** 2) & off_diag).sum(axis=-1)
        assert np.array_equal(n_lines, np.minimum(in_range, p["max_neighbors"]))
        capped += int((in_range > p["max_neighbors"]).sum())
    assert fallback >= 1000, f"only {fallback} of {agents} agents took linearProgram3"
    assert overlapping_pairs >= 100
    assert capped >= 100


def test_rvo2_itself_can_exceed_max_speed_only_in_the_fallback(reference):
    """RVO2 has no float32 speed guarantee in linearProgram3 (projected lines of
    near-parallel constraints lie far from the origin and the discriminant loses
    precision), and its stored outputs show it. Every such agent took the fallback."""
    over = 0
    for s in reference:
        out, _, fail = run_info(
            s["position"],
            s["velocity"],
            s["pref_velocity"],
            s["radius"],
            s["max_speed"],
            **s["params"],
        )
        too_fast = speed64(out) > s["max_speed"].astype(F32) * (1 + 1e-6)
        assert np.all(fail[too_fast] >= 0)
        over += int(too_fast.sum())
    assert over > 0


# ----------------------------------------------------------------------------------
# Differential test against pyrvo (RVO2's C++ compiled as a Python extension)
# ----------------------------------------------------------------------------------


def rvo2_step(
    pos, vel, pref, radius, max_speed, *, time_step, neighbor_dist, max_neighbors, time_horizon
):
    th = float(time_horizon)
    sim = pyrvo.RVOSimulator(
        float(time_step), float(neighbor_dist), int(max_neighbors), th, th, 0.3, 1.0
    )
    for i in range(len(pos)):
        sim.add_agent(
            (float(pos[i, 0]), float(pos[i, 1])),
            float(neighbor_dist),
            int(max_neighbors),
            th,
            th,
            float(radius[i]),
            float(max_speed[i]),
            (float(vel[i, 0]), float(vel[i, 1])),
        )
        sim.set_agent_pref_velocity(i, (float(pref[i, 0]), float(pref[i, 1])))
    sim.do_step()
    return np.array(
        [sim.get_agent_velocity(i).to_tuple() for i in range(len(pos))], dtype=F32
    ).reshape(-1, 2)


def f32s(lo, hi):
    """float32 values in [lo, hi] (bounds rounded inwards to float32)."""
    lo32, hi32 = F32(lo), F32(hi)
    lo32 = lo32 if lo32 >= lo else np.nextafter(lo32, F32(np.inf))
    hi32 = hi32 if hi32 <= hi else np.nextafter(hi32, F32(-np.inf))
    return st.floats(float(lo32), float(hi32), width=32, allow_nan=False, allow_infinity=False)


@st.composite
def scenes(draw, n_max=10, extent=5.0, grid=False):
    """Arbitrary scenes (overlaps, coincident agents and ties included) and parameters.

    ``grid``: positions on a 0.25 m lattice, so many neighbours are at exactly equal
    distances and the order of equal-distance neighbours is exercised.
    """
    n = draw(st.integers(1, n_max))

    def col(lo, hi, shape):
        vals = draw(
            st.lists(f32s(lo, hi), min_size=int(np.prod(shape)), max_size=int(np.prod(shape)))
        )
        return np.array(vals, dtype=F32).reshape(shape)

    params = {
        "time_step": draw(f32s(0.01, 1.0)),
        "neighbor_dist": draw(f32s(0.0, 12.0)),
        "max_neighbors": draw(st.integers(0, 12)),
        "time_horizon": draw(f32s(0.05, 10.0)),
    }
    if grid:
        k = int(extent * 4)
        cells = draw(st.lists(st.integers(-k, k), min_size=2 * n, max_size=2 * n))
        pos = (np.array(cells, dtype=F32) * F32(0.25)).reshape(n, 2)
    else:
        pos = col(-extent, extent, (n, 2))
    return (
        pos,
        col(-2.0, 2.0, (n, 2)),
        col(-3.0, 3.0, (n, 2)),
        col(0.0, 0.6, (n,)),
        col(0.0, 2.0, (n,)),
        params,
    )


@PROPERTY
@given(scenes())
def test_matches_pyrvo_on_arbitrary_small_scenes(scene):
    """Up to 10 agents RVO2's k-d tree is one leaf in index order, so even exact
    distance ties and degenerate (NaN-producing) cases must agree."""
    pos, vel, pref, radius, max_speed, params = scene
    expected = rvo2_step(pos, vel, pref, radius, max_speed, **params)
    got = orca.compute_velocities(pos, vel, pref, radius, max_speed, **params)
    assert np.array_equal(got, expected, equal_nan=True), (got, expected)


@PROPERTY
@given(scenes(extent=1.5, grid=True))
def test_matches_pyrvo_with_equal_distance_neighbours(scene):
    """Lattice positions: exact distance ties, which RVO2 orders by visit (index) order."""
    pos, vel, pref, radius, max_speed, params = scene
    params = dict(params, neighbor_dist=params["neighbor_dist"] + F32(1.0))
    expected = rvo2_step(pos, vel, pref, radius, max_speed, **params)
    got = orca.compute_velocities(pos, vel, pref, radius, max_speed, **params)
    assert np.array_equal(got, expected, equal_nan=True), (got, expected)


def random_scene(rng, n, lattice):
    """A seeded scene; ``lattice`` puts positions on a 0.25 m grid (exact distance ties)."""
    if lattice:
        half = int(rng.integers(3, 9))
        pos = (rng.integers(-half, half + 1, (n, 2)) * 0.25).astype(F32)
    else:
        extent = rng.uniform(1.0, 6.0)
        pos = rng.uniform(-extent, extent, (n, 2)).astype(F32)
    vel = rng.uniform(-1.5, 1.5, (n, 2)).astype(F32)
    pref = rng.uniform(-2.0, 2.0, (n, 2)).astype(F32)
    radius = rng.uniform(0.1, 0.5, n).astype(F32)
    max_speed = rng.uniform(0.2, 2.0, n).astype(F32)
    return pos, vel, pref, radius, max_speed


def random_params(rng):
    return {
        "time_step": float(F32(rng.uniform(0.05, 0.5))),
        "neighbor_dist": float(F32(rng.uniform(1.0, 10.0))),
        "max_neighbors": int(rng.integers(1, 15)),
        "time_horizon": float(F32(rng.uniform(0.5, 6.0))),
    }


def same(a, b):
    """Per agent: identical float32 bits (NaN equal to NaN)."""
    return np.all((a == b) | (np.isnan(a) & np.isnan(b)), axis=-1)


@pytest.mark.parametrize(
    ("lattice", "n_min", "n_max", "count"),
    [(False, 3, 24, 150), (True, 3, 24, 150), (True, 21, 40, 400)],
    ids=["continuous", "lattice", "lattice-deep-tree"],
)
def test_matches_pyrvo_on_large_scenes(lattice, n_min, n_max, count):
    """From 11 agents on RVO2 splits its k-d tree, whose visiting order ranks
    neighbours at equal distances (frequent on the lattice); from 21 on it has
    subtrees whose children can be equally far from the agent (a few percent of
    the deep-tree scenes depend on which one RVO2 visits first)."""
    rng = np.random.default_rng(12345 + n_min + lattice)
    mismatches = total = 0
    for _ in range(count):
        n = int(rng.integers(n_min, n_max + 1))
        scene = random_scene(rng, n, lattice)
        params = random_params(rng)
        expected = rvo2_step(*scene, **params)
        got = orca.compute_velocities(*scene, **params)
        mismatches += int((~same(got, expected)).sum())
        total += n
    assert mismatches == 0, f"{mismatches} of {total} agents differ from pyrvo"


def test_ordered_kernel_matches_a_persistent_rvo2_simulator():
    """One pyrvo simulator stepped repeatedly keeps its k-d tree order; with states
    reset to lattice positions every step, equal distances keep occurring and the
    carried ``tree_order`` is needed to match it. Agents added to the simulator
    part way are slots that become active (RVO2 appends them to its tree)."""
    rng = np.random.default_rng(777)
    mismatches = fresh_mismatches = total = 0
    for _ in range(12):
        n = int(rng.integers(11, 22))
        n_first = int(rng.integers(1, n))
        _, _, _, radius, max_speed = random_scene(rng, n, True)
        params = dict(PARAMS, max_neighbors=int(rng.integers(3, 12)))
        th = params["time_horizon"]
        sim = pyrvo.RVOSimulator(
            params["time_step"], params["neighbor_dist"], params["max_neighbors"], th, th, 0.3, 1.0
        )
        tree_order = np.arange(n, dtype=np.int64)[None].copy()
        for step in range(10):
            # Agents 0..n_first-1 from the start, the others from step 3 on.
            n_active = n_first if step < 3 else n
            while sim.get_num_agents() < n_active:
                i = sim.get_num_agents()
                sim.add_agent(
                    (0.0, 0.0),
                    params["neighbor_dist"],
                    params["max_neighbors"],
                    th,
                    th,
                    float(radius[i]),
                    float(max_speed[i]),
                    (0.0, 0.0),
                )
            active = np.arange(n) < n_active
            pos, vel, pref, _, _ = random_scene(rng, n, True)
            for i in range(n_active):
                sim.set_agent_position(i, (float(pos[i, 0]), float(pos[i, 1])))
                sim.set_agent_velocity(i, (float(vel[i, 0]), float(vel[i, 1])))
                sim.set_agent_pref_velocity(i, (float(pref[i, 0]), float(pref[i, 1])))
            sim.do_step()
            expected = np.array(
                [sim.get_agent_velocity(i).to_tuple() for i in range(n_active)], F32
            ).reshape(-1, 2)
            out = np.empty((1, n, 2), F32)
            orca_step_batch_ordered(
                pos[None],
                vel[None],
                pref[None],
                radius[None],
                max_speed[None],
                active[None],
                F32(params["time_step"]),
                F32(params["neighbor_dist"]),
                params["max_neighbors"],
                F32(th),
                tree_order,
                out,
            )
            fresh = orca.compute_velocities(
                pos, vel, pref, radius, max_speed, active=active, **params
            )
            mismatches += int((~same(out[0, :n_active], expected)).sum())
            fresh_mismatches += int((~same(fresh[:n_active], expected)).sum())
            total += n_active
    assert mismatches == 0, f"{mismatches} of {total} agents differ from the persistent simulator"
    # The carried order mattered: a fresh tree each step ranks some ties differently.
    assert fresh_mismatches > 0


def test_ordered_kernel_from_index_order_is_the_plain_kernel():
    rng = np.random.default_rng(3)
    n_batch, n = 5, 17
    scenes_ = [random_scene(rng, n, True) for _ in range(n_batch)]
    arrays = [np.stack([sc[k] for sc in scenes_]) for k in range(5)]
    active = rng.random((n_batch, n)) < 0.9
    args = (*arrays, active, F32(0.25), F32(10.0), 10, F32(5.0))
    plain = np.empty((n_batch, n, 2), F32)
    orca.orca_step_batch(*args, plain)
    tree_order = np.tile(np.arange(n, dtype=np.int64), (n_batch, 1))
    ordered = np.empty_like(plain)
    orca_step_batch_ordered(*args, tree_order, ordered)
    assert np.array_equal(plain, ordered, equal_nan=True)
    # The order was updated in place to RVO2's k-d tree order: still a permutation,
    # active slots first.
    for b in range(n_batch):
        assert sorted(tree_order[b]) == list(range(n))
        assert np.all(active[b][tree_order[b][: active[b].sum()]])
    bad = tree_order.copy()
    bad[0, 0] = bad[0, 1]
    with pytest.raises(ValueError, match="permutation"):
        orca_step_batch_ordered(*args, bad, ordered)


# ----------------------------------------------------------------------------------
# ORCA properties
# ----------------------------------------------------------------------------------


@st.composite
def spread_scenes(draw, n_min=2, n_max=8, spacing=1.3):
    """Non-overlapping agents: distinct cells of a grid, jittered less than the gap."""
    n = draw(st.integers(n_min, n_max))
    cells = draw(st.lists(st.integers(0, 15), min_size=n, max_size=n, unique=True))
    jitter = np.array(draw(st.lists(f32s(-0.2, 0.2), min_size=2 * n, max_size=2 * n)), F32)
    grid = np.array([[c % 4, c // 4] for c in cells], dtype=F32) * F32(spacing)
    pos = (grid + jitter.reshape(n, 2)).astype(F32)
    radius = np.array(draw(st.lists(f32s(0.1, 0.4), min_size=n, max_size=n)), F32)
    max_speed = np.array(draw(st.lists(f32s(0.3, 2.0), min_size=n, max_size=n)), F32)
    return pos, radius, max_speed


@PROPERTY
@given(spread_scenes(), st.data())
def test_speed_within_max_speed_when_the_2d_lp_succeeds(scene, data):
    """|v| <= max_speed up to float32 rounding, for every agent solved by linearProgram2
    (the fallback has no such float32 guarantee, in RVO2 either; see above)."""
    pos, radius, max_speed = scene
    n = len(pos)
    angle = np.array(data.draw(st.lists(f32s(0, 6.283), min_size=n, max_size=n)), np.float64)
    frac = np.array(data.draw(st.lists(f32s(0, 1), min_size=n, max_size=n)), np.float64)
    vel = (np.stack([np.cos(angle), np.sin(angle)], -1) * (frac * max_speed)[:, None]).astype(F32)
    pref = np.array(data.draw(st.lists(f32s(-3, 3), min_size=2 * n, max_size=2 * n)), F32).reshape(
        n, 2
    )
    th = data.draw(f32s(0.25, 8.0))
    params = dict(PARAMS, time_horizon=th)
    out, _, fail = run_info(
        pos[None], vel[None], pref[None], radius[None], max_speed[None], **params
    )
    solved = fail[0] == -1
    assert np.all(speed64(out[0][solved]) <= max_speed[solved] * (1 + 1e-6))


@PROPERTY
@given(spread_scenes(n_max=5, spacing=1.5), st.data())
def test_agents_that_start_apart_stay_apart(scene, data):
    """ORCA's guarantee: while every agent's 2-D LP is feasible, agents stepped with
    p += v * dt never overlap (up to float32 rounding)."""
    pos, radius, max_speed = scene
    n = len(pos)
    goal_cells = data.draw(st.lists(st.integers(0, 15), min_size=n, max_size=n))
    goal = np.array([[c % 4, c // 4] for c in goal_cells], dtype=F32) * F32(1.5)
    th = data.draw(f32s(0.25, 5.0))
    params = dict(PARAMS, time_horizon=th)
    dt = F32(params["time_step"])
    vel = np.zeros_like(pos)
    comb = radius[:, None].astype(np.float64) + radius[None, :]
    np.fill_diagonal(comb, 0.0)
    for _ in range(30):
        # CrowdNav's preferred velocity: towards the goal at max speed, slower when close.
        to_goal = goal - pos
        dist = np.linalg.norm(to_goal.astype(np.float64), axis=1, keepdims=True)
        pref = np.where(
            dist > max_speed[:, None],
            to_goal / np.maximum(dist, 1e-12) * max_speed[:, None],
            to_goal,
        )
        out, _, fail = run_info(
            pos[None], vel[None], pref[None].astype(F32), radius[None], max_speed[None], **params
        )
        if np.any(fail >= 0):
            break  # infeasible LP: ORCA no longer guarantees anything
        vel = out[0]
        pos = (pos + vel * dt).astype(F32)
        p64 = pos.astype(np.float64)
        d = np.linalg.norm(p64[:, None] - p64[None], axis=-1)
        assert np.all(d >= comb * (1 - 1e-5)), (d, comb)


@given(scenes(n_max=6, extent=20.0))
@PROPERTY
def test_new_velocity_ignores_others_pref_and_max_speed(scene):
    """An agent's result depends on the others' positions, velocities and radii only."""
    pos, vel, pref, radius, max_speed, params = scene
    base = orca.compute_velocities(pos, vel, pref, radius, max_speed, **params)
    pref2, speed2 = pref.copy(), max_speed.copy()
    pref2[1:] = pref2[1:] * F32(-0.5) + F32(0.25)
    speed2[1:] = speed2[1:] + F32(1.0)
    other = orca.compute_velocities(pos, vel, pref2, radius, speed2, **params)
    assert np.array_equal(base[0], other[0], equal_nan=True)


def test_free_agent_takes_its_preferred_velocity_clipped_to_max_speed():
    pos = np.array([[0.0, 0.0], [20.0, 0.0]], F32)
    vel = np.zeros((2, 2), F32)
    pref = np.array([[0.3, -0.4], [3.0, 4.0]], F32)
    speed = np.array([1.0, 1.5], F32)
    out = orca.compute_velocities(pos, vel, pref, np.full(2, 0.3, F32), speed, **PARAMS)
    assert np.array_equal(out[0], pref[0])
    inv = F32(1.0) / np.sqrt(pref[1, 0] * pref[1, 0] + pref[1, 1] * pref[1, 1])
    assert np.array_equal(out[1], pref[1] * inv * speed[1])
    # No neighbours at all when max_neighbors == 0, whatever the distance.
    pos[1] = [0.5, 0.0]
    out0 = orca.compute_velocities(
        pos, vel, pref, np.full(2, 0.3, F32), speed, **dict(PARAMS, max_neighbors=0)
    )
    assert np.array_equal(out0, out)


def test_neighbours_are_strictly_closer_than_neighbor_dist():
    # distSq == 25 == neighbor_dist ** 2 exactly in float32: not a neighbour.
    pos = np.array([[0.0, 0.0], [3.0, 4.0]], F32)
    vel = np.array([[0.6, 0.8], [-0.6, -0.8]], F32)
    radius = np.full(2, 0.5, F32)
    speed = np.ones(2, F32)
    at = orca.compute_velocities(pos, vel, vel, radius, speed, **dict(PARAMS, neighbor_dist=5.0))
    assert np.array_equal(at, vel)
    beyond = orca.compute_velocities(
        pos, vel, vel, radius, speed, **dict(PARAMS, neighbor_dist=5.001)
    )
    assert not np.array_equal(beyond, vel)


def test_head_on_pair_is_point_symmetric():
    pos = np.array([[-2.0, 0.0], [2.0, 0.0]], F32)
    vel = np.array([[1.0, 0.0], [-1.0, 0.0]], F32)
    out = orca.compute_velocities(pos, vel, vel, np.full(2, 0.3, F32), np.ones(2, F32), **PARAMS)
    assert np.array_equal(out[1], -out[0])
    assert out[0, 1] != 0.0  # they swerve


def test_overlapping_pairs_use_time_step_not_time_horizon():
    vel = np.array([[0.5, 0.1], [-0.4, 0.2]], F32)
    radius = np.full(2, 0.3, F32)
    speed = np.ones(2, F32)

    def run(pos, **kw):
        return orca.compute_velocities(
            np.array(pos, F32), vel, vel, radius, speed, **dict(PARAMS, **kw)
        )

    overlap = [[0.0, 0.0], [0.5, 0.05]]
    apart = [[0.0, 0.0], [1.5, 0.05]]
    assert np.array_equal(run(overlap, time_horizon=5.0), run(overlap, time_horizon=2.0))
    assert not np.array_equal(run(overlap, time_step=0.25), run(overlap, time_step=0.1))
    assert np.array_equal(run(apart, time_step=0.25), run(apart, time_step=0.1))
    # Slow approach: the relative velocity projects on the horizon's cut-off circle.
    vel = np.array([[0.15, 0.0], [-0.15, 0.0]], F32)
    assert not np.array_equal(run(apart, time_horizon=5.0), run(apart, time_horizon=2.0))


@given(scenes(n_max=10), st.integers(1, 4))
@PROPERTY
def test_only_the_nearest_max_neighbors_matter(scene, k):
    """Agent 0's result with max_neighbors=k equals its result when only its k nearest
    others exist (distinct distances; ties are broken by index, as in RVO2 up to 10)."""
    pos, vel, pref, radius, max_speed, params = scene
    params = dict(params, max_neighbors=k, neighbor_dist=100.0)
    d = pos - pos[0]
    dist_sq = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
    order = np.argsort(dist_sq[1:], kind="stable") + 1
    active = np.zeros(len(pos), dtype=bool)
    active[0] = True
    active[order[:k]] = True
    full = orca.compute_velocities(pos, vel, pref, radius, max_speed, **params)
    only = orca.compute_velocities(pos, vel, pref, radius, max_speed, active=active, **params)
    assert np.array_equal(full[0], only[0], equal_nan=True)


# ----------------------------------------------------------------------------------
# Padding, batching, kernels
# ----------------------------------------------------------------------------------

anything = st.floats(width=32, allow_nan=True, allow_infinity=True)


@given(scenes(n_max=8), st.data())
@PROPERTY
def test_inactive_agents_are_neither_moved_nor_seen(scene, data):
    pos, vel, pref, radius, max_speed, params = scene
    n = len(pos)
    at = data.draw(st.integers(0, n))
    pad = [data.draw(st.lists(anything, min_size=k, max_size=k)) for k in (2, 2, 2, 1, 1)]
    arrays = [pos, vel, pref, radius, max_speed]
    padded = [
        np.insert(a, at, np.array(p, F32).reshape(a.shape[1:]), axis=0)
        for a, p in zip(arrays, pad, strict=True)
    ]
    active = np.insert(np.ones(n, bool), at, False)
    base = orca.compute_velocities(*arrays, **params)
    got = orca.compute_velocities(*padded, active=active, **params)
    assert np.array_equal(got[active], base, equal_nan=True)
    assert np.array_equal(got[at], np.zeros(2, F32))


@given(st.integers(1, 4), st.integers(0, 6), st.data())
@PROPERTY
def test_batched_equals_a_loop_of_single_scenes(n_batch, n, data):
    params = data.draw(scenes(n_max=1))[-1]
    shape = (n_batch, n)

    def draw(lo, hi, extra=()):
        k = int(np.prod(shape + extra))
        return np.array(data.draw(st.lists(f32s(lo, hi), min_size=k, max_size=k)), F32).reshape(
            shape + extra
        )

    pos, vel, pref = draw(-4, 4, (2,)), draw(-1.5, 1.5, (2,)), draw(-2, 2, (2,))
    radius, speed = draw(0, 0.5), draw(0, 2)
    active = np.array(
        data.draw(st.lists(st.booleans(), min_size=n_batch * n, max_size=n_batch * n)), bool
    ).reshape(shape)
    batched = orca.compute_velocities(pos, vel, pref, radius, speed, active=active, **params)
    for b in range(n_batch):
        single = orca.compute_velocities(
            pos[b], vel[b], pref[b], radius[b], speed[b], active=active[b], **params
        )
        assert np.array_equal(batched[b], single, equal_nan=True)
    # The low-level kernels give the same bits.
    args = (
        pos,
        vel,
        pref,
        radius,
        speed,
        active,
        F32(params["time_step"]),
        F32(params["neighbor_dist"]),
        int(params["max_neighbors"]),
        F32(params["time_horizon"]),
    )
    for kernel in (orca.orca_step_batch, orca_step_batch_parallel):
        out = np.full((n_batch, n, 2), np.nan, F32)
        kernel(*args, out)
        assert np.array_equal(out, batched, equal_nan=True)
    for b in range(n_batch):
        out = np.full((n, 2), np.nan, F32)
        orca_step(*(a[b] for a in args[:6]), *args[6:], out)
        assert np.array_equal(out, batched[b], equal_nan=True)


def test_other_dtypes_are_converted_to_float32_and_compiled_once(reference):
    s = reference[5]
    expected = s["expected"]
    args = [s[k] for k in ("position", "velocity", "pref_velocity", "radius", "max_speed")]
    orca.compute_velocities(*args, **s["params"])
    signatures = list(orca.orca_step_batch.signatures)
    # float64 (rounded to nearest float32, as RVO2's float setters do), float32,
    # lists, unbatched, numpy scalars for the parameters: one compiled kernel.
    params32 = {
        k: (np.float32(v) if k != "max_neighbors" else np.int16(v)) for k, v in s["params"].items()
    }
    as32 = [a.astype(F32) for a in args]
    for variant, params in (
        (args, s["params"]),
        (as32, s["params"]),
        (as32, params32),
        ([a.tolist() for a in args], s["params"]),
    ):
        assert np.array_equal(orca.compute_velocities(*variant, **params), expected)
    assert np.array_equal(
        orca.compute_velocities(*(a[3] for a in as32), **s["params"]), expected[3]
    )
    assert list(orca.orca_step_batch.signatures) == signatures
    # Integer inputs are accepted too.
    out = orca.compute_velocities(
        np.array([[0, 0], [5, 0]]),
        np.zeros((2, 2), int),
        [[1, 0], [-1, 0]],
        [0, 0],
        [1, 1],
        **PARAMS,
    )
    assert out.dtype == F32 and out.shape == (2, 2)


def test_empty_scenes():
    for shape in ((0, 2), (3, 0, 2)):
        z = np.zeros(shape, F32)
        out = orca.compute_velocities(z, z, z, z[..., 0], z[..., 0], **PARAMS)
        assert out.shape == shape and out.dtype == F32


# ----------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------


def _good():
    n = 3
    return {
        "position": np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
        "velocity": np.zeros((n, 2)),
        "pref_velocity": np.ones((n, 2)),
        "radius": np.full(n, 0.3),
        "max_speed": np.ones(n),
        **PARAMS,
    }


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"position": np.zeros((3, 3))}, "position must have shape"),
        ({"position": np.zeros(3)}, "position must have shape"),
        ({"velocity": np.zeros((2, 2))}, "velocity must have shape"),
        ({"pref_velocity": np.zeros((1, 3, 2))}, "pref_velocity must have shape"),
        ({"radius": np.ones(4)}, "radius must have shape"),
        ({"max_speed": np.ones((3, 1))}, "max_speed must have shape"),
        ({"position": [[0.0, np.nan], [1, 0], [0, 1]]}, "position must be finite"),
        ({"velocity": np.full((3, 2), np.inf)}, "velocity must be finite"),
        ({"pref_velocity": np.full((3, 2), 1e39)}, "pref_velocity must be finite"),
        ({"radius": [0.3, -0.1, 0.3]}, "radius must be finite and >= 0"),
        ({"max_speed": [1.0, 1.0, np.nan]}, "max_speed must be finite and >= 0"),
        ({"radius": np.array(["a", "b", "c"])}, "radius must be a real numeric array"),
        ({"position": np.ones((3, 2), bool)}, "position must be a real numeric array"),
        ({"time_step": 0.0}, "time_step must be > 0"),
        ({"time_step": -0.25}, "time_step must be > 0"),
        ({"time_horizon": 0.0}, "time_horizon must be > 0"),
        ({"neighbor_dist": -1.0}, "neighbor_dist must be >= 0"),
        ({"neighbor_dist": float("nan")}, "neighbor_dist must be finite"),
        ({"time_step": "0.25"}, "time_step must be a real number"),
        ({"max_neighbors": -1}, "max_neighbors must be >= 0"),
        ({"max_neighbors": 2.5}, "max_neighbors must be an integer"),
        ({"max_neighbors": True}, "max_neighbors must be an integer"),
        ({"active": np.ones(3, int)}, "active must be a boolean array"),
        ({"active": np.ones(2, bool)}, "active must have shape"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_argument(change, match):
    kwargs = _good()
    kwargs.update(change)
    args = [kwargs.pop(k) for k in ("position", "velocity", "pref_velocity", "radius", "max_speed")]
    with pytest.raises(ValueError, match=match):
        orca.compute_velocities(*args, **kwargs)


def test_values_in_inactive_slots_are_not_checked():
    kwargs = _good()
    args = [kwargs.pop(k) for k in ("position", "velocity", "pref_velocity", "radius", "max_speed")]
    args[0][1] = np.nan
    args[3][1] = -1.0
    active = np.array([True, False, True])
    out = orca.compute_velocities(*args, active=active, **kwargs)
    assert np.all(np.isfinite(out)) and np.array_equal(out[1], [0.0, 0.0])
