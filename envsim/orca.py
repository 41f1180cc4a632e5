"""ORCA velocities exactly as RVO2 computes them, compiled with numba.

This is a float32 port of the agent part of RVO2's ``Agent::computeNewVelocity``
(snape/RVO2; Python-RVO2 and pyrvo wrap the same C++ code): ORCA half-planes for
the nearest neighbours, the 2-D linear program (``linearProgram1/2``) and, when it
is infeasible, the 3-D fallback (``linearProgram3``) that minimises the largest
constraint violation. There are no obstacles (RVO2's ``numObstLines`` is 0).

Exactness. Every operation is done in float32 in RVO2's order, so the results match
RVO2 bit for bit (checked against stored RVO2 outputs in the tests):

- a vector divided by a scalar is ``v * (1 / s)`` (RVO2's ``operator/``);
- ``RVO_EPSILON`` is ``1e-5f``; ``std::min``/``std::max`` are written out so that
  ties pick the same operand;
- neighbours are the other active agents with ``distSq < neighbor_dist**2``, at most
  ``max_neighbors``, nearest first, found with RVO2's insertion scheme (once the
  list is full the search radius shrinks to the farthest kept neighbour); the ORCA
  lines are built in that order, which matters for the LP;
- candidates are visited in the order of RVO2's k-d tree (built the same way,
  leaves of up to 10 agents), which decides the rank of neighbours at exactly equal
  squared distances. RVO2 keeps the tree's agent order from step to step; the
  kernel uses the order of a new simulator holding the active agents in
  index order (the same thing whenever at most 10 agents are active; the tests'
  ``orca_step_batch_ordered`` carries the order of a persistent simulator);
- pairs that already overlap (``distSq <= (r_i + r_j)**2``) use ``1 / time_step``
  instead of ``1 / time_horizon``.

Degenerate inputs behave as in RVO2: two agents at the same position with the same
velocity give NaN velocities (RVO2 normalises a zero vector there).

RVO2 does not bound the speed exactly: in the 3-D fallback, lines projected from
nearly parallel constraints can lie far from the origin and ``linearProgram1``'s
discriminant loses precision, so RVO2 itself (and this port, identically) can
return speeds above ``max_speed`` for agents in dense overlaps (0.14 % above in the
stored reference scenes, far more in contrived piles). When the 2-D LP succeeds the
speed is within float32 rounding of ``max_speed``.

Each agent's new velocity depends only on its own preferred velocity and maximum
speed and on every agent's position, velocity and radius (its own included), so
one call steps a whole crowd the way one RVO2 ``doStep`` would.

Units: positions in m, velocities in m/s, radii in m, times in s.

Entry points
------------
``compute_velocities``
    The checked Python API (any shape errors, NaN, negative parameters raise
    ``ValueError``); inputs of other dtypes are converted to float32 first.
``orca_step_batch``
    The unchecked numba kernel for a batch of scenes ``(B, N, 2)`` with a
    preallocated output; callable from other numba code (the envs and the ORCA robot
    policy call it).

Variants that only the tests need (one scene, a persistent simulator's k-d tree
order, ``prange`` over scenes, and per-agent LP diagnostics) live beside the tests in
``tests/envsim/orca_variants.py``; they run this module's same ``_scene`` code, so
they are equal to ``orca_step_batch`` bit for bit where they should be.
"""

from __future__ import annotations

import numbers

import numba
import numpy as np

__all__ = ["RVO_EPSILON", "compute_velocities", "orca_step_batch"]

# RVO2's constants, as float32 so numba keeps the arithmetic in float32 (a Python
# float literal would silently promote an expression to float64).
RVO_EPSILON = np.float32(1e-5)
_ZERO = np.float32(0.0)
_ONE = np.float32(1.0)
_HALF = np.float32(0.5)

# error_model="numpy": division by zero gives IEEE inf/NaN as in C++ instead of
# raising; no fastmath, so LLVM may neither reassociate nor fuse multiply-adds.
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@numba.njit(**_JIT)
def _linear_program1(lines, line_no, radius, opt_x, opt_y, direction_opt):
    """RVO2 ``linearProgram1``: optimise on line ``line_no`` subject to lines before it.

    ``lines`` is ``(L, 4)`` float32 rows ``(point_x, point_y, dir_x, dir_y)``.
    Returns ``(ok, x, y)``; on failure ``x, y`` are meaningless (RVO2 leaves the
    result untouched, the caller keeps its own copy).
    """
    px = lines[line_no, 0]
    py = lines[line_no, 1]
    dx = lines[line_no, 2]
    dy = lines[line_no, 3]
    dot_product = px * dx + py * dy
    discriminant = dot_product * dot_product + radius * radius - (px * px + py * py)
    if discriminant < _ZERO:
        # The max-speed circle fully invalidates this line.
        return False, _ZERO, _ZERO
    sqrt_discriminant = np.sqrt(discriminant)
    t_left = -dot_product - sqrt_discriminant
    t_right = -dot_product + sqrt_discriminant

    for i in range(line_no):
        ipx = lines[i, 0]
        ipy = lines[i, 1]
        idx = lines[i, 2]
        idy = lines[i, 3]
        denominator = dx * idy - dy * idx
        numerator = idx * (py - ipy) - idy * (px - ipx)
        if abs(denominator) <= RVO_EPSILON:
            # Lines line_no and i are (almost) parallel.
            if numerator < _ZERO:
                return False, _ZERO, _ZERO
            continue
        t = numerator / denominator
        if denominator >= _ZERO:
            # Line i bounds line line_no on the right: std::min(tRight, t).
            if t < t_right:
                t_right = t
        else:
            # Line i bounds line line_no on the left: std::max(tLeft, t).
            if t_left < t:
                t_left = t
        if t_left > t_right:
            return False, _ZERO, _ZERO

    if direction_opt:
        if opt_x * dx + opt_y * dy > _ZERO:
            return True, px + t_right * dx, py + t_right * dy
        return True, px + t_left * dx, py + t_left * dy
    t = dx * (opt_x - px) + dy * (opt_y - py)
    if t < t_left:
        return True, px + t_left * dx, py + t_left * dy
    if t > t_right:
        return True, px + t_right * dx, py + t_right * dy
    return True, px + t * dx, py + t * dy


@numba.njit(**_JIT)
def _linear_program2(lines, n_lines, radius, opt_x, opt_y, direction_opt):
    """RVO2 ``linearProgram2`` over ``lines[:n_lines]``.

    Returns ``(fail_line, x, y)``: ``fail_line == n_lines`` on success, else the
    index of the line it failed on, with ``x, y`` the result before that line.
    """
    if direction_opt:
        # The optimisation velocity is a unit vector here.
        res_x = opt_x * radius
        res_y = opt_y * radius
    elif opt_x * opt_x + opt_y * opt_y > radius * radius:
        # normalize(opt) * radius, normalize being opt * (1 / |opt|).
        inv_len = _ONE / np.sqrt(opt_x * opt_x + opt_y * opt_y)
        res_x = opt_x * inv_len * radius
        res_y = opt_y * inv_len * radius
    else:
        res_x = opt_x
        res_y = opt_y

    for i in range(n_lines):
        # det(direction, point - result) > 0: result violates constraint i.
        if lines[i, 2] * (lines[i, 1] - res_y) - lines[i, 3] * (lines[i, 0] - res_x) > _ZERO:
            ok, new_x, new_y = _linear_program1(lines, i, radius, opt_x, opt_y, direction_opt)
            if not ok:
                return i, res_x, res_y
            res_x = new_x
            res_y = new_y
    return n_lines, res_x, res_y


@numba.njit(**_JIT)
def _linear_program3(lines, n_lines, begin_line, radius, res_x, res_y, proj_lines):
    """RVO2 ``linearProgram3`` with no obstacle lines: minimise the largest violation.

    ``proj_lines`` is scratch of at least ``n_lines`` rows. Returns ``(x, y)``.
    """
    distance = _ZERO
    for i in range(begin_line, n_lines):
        ipx = lines[i, 0]
        ipy = lines[i, 1]
        idx = lines[i, 2]
        idy = lines[i, 3]
        if idx * (ipy - res_y) - idy * (ipx - res_x) > distance:
            # The result does not satisfy line i: project the earlier lines onto it.
            n_proj = 0
            for j in range(i):
                jpx = lines[j, 0]
                jpy = lines[j, 1]
                jdx = lines[j, 2]
                jdy = lines[j, 3]
                determinant = idx * jdy - idy * jdx
                if abs(determinant) <= RVO_EPSILON:
                    # Lines i and j are parallel.
                    if idx * jdx + idy * jdy > _ZERO:
                        # Same direction.
                        continue
                    # Opposite directions.
                    lpx = _HALF * (ipx + jpx)
                    lpy = _HALF * (ipy + jpy)
                else:
                    s = (jdx * (ipy - jpy) - jdy * (ipx - jpx)) / determinant
                    lpx = ipx + s * idx
                    lpy = ipy + s * idy
                ldx = jdx - idx
                ldy = jdy - idy
                inv_len = _ONE / np.sqrt(ldx * ldx + ldy * ldy)
                proj_lines[n_proj, 0] = lpx
                proj_lines[n_proj, 1] = lpy
                proj_lines[n_proj, 2] = ldx * inv_len
                proj_lines[n_proj, 3] = ldy * inv_len
                n_proj += 1

            fail, new_x, new_y = _linear_program2(proj_lines, n_proj, radius, -idy, idx, True)
            # A failure here is floating-point noise (the result is feasible by
            # construction); RVO2 then keeps the current result.
            if fail >= n_proj:
                res_x = new_x
                res_y = new_y
            distance = idx * (ipy - res_y) - idy * (ipx - res_x)
    return res_x, res_y


# RVO2's RVO_MAX_LEAF_SIZE: k-d tree nodes with more agents are split.
_MAX_LEAF_SIZE = 10


@numba.njit(**_JIT)
def _make_workspace(n_agents, max_neighbors):
    """Scratch for one scene of ``n_agents`` slots, reusable across calls.

    Returns a tuple ``(agents, tree_int, tree_box, stack, nbr_idx, nbr_dist, lines,
    proj_lines)``: the k-d tree's agent order and nodes, a traversal stack, the
    neighbour list and the ORCA lines.
    """
    n = max(n_agents, 1)
    size = min(max(n_agents - 1, 1), max(max_neighbors, 1))
    return (
        np.empty(n, dtype=np.int64),
        np.empty((2 * n, 4), dtype=np.int64),
        np.empty((2 * n, 4), dtype=np.float32),
        np.empty(2 * n, dtype=np.int64),
        np.empty(size, dtype=np.int64),
        np.empty(size, dtype=np.float32),
        np.empty((size, 4), dtype=np.float32),
        np.empty((size, 4), dtype=np.float32),
    )


@numba.njit(**_JIT)
def _build_tree(pos, agents, m, tree_int, tree_box, stack):
    """RVO2 ``buildAgentTree`` over ``agents[:m]``, permuting them in place as RVO2 does.

    ``tree_int[node] = (begin, end, left, right)``, ``tree_box[node] = (min_x, max_x,
    min_y, max_y)``. RVO2 recurses depth first; the children's ranges are disjoint,
    so an explicit stack gives the same tree.
    """
    tree_int[0, 0] = 0
    tree_int[0, 1] = m
    stack[0] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        node = stack[sp]
        begin = tree_int[node, 0]
        end = tree_int[node, 1]
        min_x = max_x = pos[agents[begin], 0]
        min_y = max_y = pos[agents[begin], 1]
        for i in range(begin + 1, end):
            x = pos[agents[i], 0]
            y = pos[agents[i], 1]
            # std::max(a, b) is (a < b) ? b : a; std::min(a, b) is (b < a) ? b : a.
            if max_x < x:
                max_x = x
            if x < min_x:
                min_x = x
            if max_y < y:
                max_y = y
            if y < min_y:
                min_y = y
        tree_box[node, 0] = min_x
        tree_box[node, 1] = max_x
        tree_box[node, 2] = min_y
        tree_box[node, 3] = max_y
        if end - begin > _MAX_LEAF_SIZE:
            is_vertical = max_x - min_x > max_y - min_y
            axis = 0 if is_vertical else 1
            split = _HALF * (max_x + min_x) if is_vertical else _HALF * (max_y + min_y)
            left = begin
            right = end
            while left < right:
                while left < right and pos[agents[left], axis] < split:
                    left += 1
                while right > left and pos[agents[right - 1], axis] >= split:
                    right -= 1
                if left < right:
                    tmp = agents[left]
                    agents[left] = agents[right - 1]
                    agents[right - 1] = tmp
                    left += 1
                    right -= 1
            if left == begin:
                left += 1
            left_node = node + 1
            right_node = node + 2 * (left - begin)
            tree_int[node, 2] = left_node
            tree_int[node, 3] = right_node
            tree_int[left_node, 0] = begin
            tree_int[left_node, 1] = left
            tree_int[right_node, 0] = left
            tree_int[right_node, 1] = end
            stack[sp] = right_node
            stack[sp + 1] = left_node
            sp += 2


@numba.njit(**_JIT)
def _box_dist_sq(tree_box, node, x, y):
    """RVO2's squared distance from (x, y) to a node's bounding box."""
    d0 = tree_box[node, 0] - x
    d1 = x - tree_box[node, 1]
    d2 = tree_box[node, 2] - y
    d3 = y - tree_box[node, 3]
    d0 = d0 if d0 > _ZERO else _ZERO
    d1 = d1 if d1 > _ZERO else _ZERO
    d2 = d2 if d2 > _ZERO else _ZERO
    d3 = d3 if d3 > _ZERO else _ZERO
    return d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3


@numba.njit(**_JIT)
def _find_neighbours(
    a, pos, agents, tree_int, tree_box, stack, range_sq, max_neighbors, nbr_idx, nbr_dist
):
    """RVO2 ``computeAgentNeighbors`` for agent ``a``; returns the neighbour count.

    Candidates are visited in RVO2's k-d tree order (leaves in agent order, the
    nearer child first, the right one on equal box distances) and inserted as
    ``insertAgentNeighbor`` does: strictly inside ``range_sq``, sorted by squared
    distance, equal distances in visiting order, and once ``max_neighbors`` are
    kept ``range_sq`` shrinks to the farthest kept. RVO2 also skips subtrees whose
    box is not inside ``range_sq``; those can hold no agent that would be inserted
    (a box is never farther than its agents, in float32 too), so visiting them
    changes nothing and is not done here.
    """
    ax = pos[a, 0]
    ay = pos[a, 1]
    n_nbr = 0
    stack[0] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        node = stack[sp]
        begin = tree_int[node, 0]
        end = tree_int[node, 1]
        if end - begin <= _MAX_LEAF_SIZE:
            for i in range(begin, end):
                j = agents[i]
                if j == a:
                    continue
                ddx = ax - pos[j, 0]
                ddy = ay - pos[j, 1]
                dist_sq = ddx * ddx + ddy * ddy
                if dist_sq < range_sq:
                    if n_nbr < max_neighbors:
                        n_nbr += 1
                    k = n_nbr - 1
                    while k != 0 and dist_sq < nbr_dist[k - 1]:
                        nbr_dist[k] = nbr_dist[k - 1]
                        nbr_idx[k] = nbr_idx[k - 1]
                        k -= 1
                    nbr_dist[k] = dist_sq
                    nbr_idx[k] = j
                    if n_nbr == max_neighbors:
                        range_sq = nbr_dist[n_nbr - 1]
        else:
            left = tree_int[node, 2]
            right = tree_int[node, 3]
            # Push the child to visit second first.
            if _box_dist_sq(tree_box, left, ax, ay) < _box_dist_sq(tree_box, right, ax, ay):
                stack[sp] = right
                stack[sp + 1] = left
            else:
                stack[sp] = left
                stack[sp + 1] = right
            sp += 2
    return n_nbr


@numba.njit(**_JIT)
def _agent_velocity(
    a, pos, vel, pref, radius, max_speed, time_step, time_horizon, nbr_idx, n_nbr, lines, proj_lines
):
    """RVO2 ``computeNewVelocity`` of agent ``a`` given its sorted neighbours.

    Parameters are float32. Returns ``(vx, vy, lp2_fail)`` with ``lp2_fail == -1``
    when the 2-D LP succeeded, else the line it failed on (linearProgram3 ran).
    """
    ax = pos[a, 0]
    ay = pos[a, 1]
    # --- ORCA lines, nearest neighbour first. ---
    vax = vel[a, 0]
    vay = vel[a, 1]
    ra = radius[a]
    inv_time_horizon = _ONE / time_horizon
    for k in range(n_nbr):
        o = nbr_idx[k]
        rpx = pos[o, 0] - ax
        rpy = pos[o, 1] - ay
        rvx = vax - vel[o, 0]
        rvy = vay - vel[o, 1]
        dist_sq = rpx * rpx + rpy * rpy
        combined_radius = ra + radius[o]
        combined_radius_sq = combined_radius * combined_radius

        if dist_sq > combined_radius_sq:
            # No collision. w: from the cut-off centre to the relative velocity.
            wx = rvx - inv_time_horizon * rpx
            wy = rvy - inv_time_horizon * rpy
            w_length_sq = wx * wx + wy * wy
            dot_product = wx * rpx + wy * rpy
            if dot_product < _ZERO and dot_product * dot_product > combined_radius_sq * w_length_sq:
                # Project on the cut-off circle.
                w_length = np.sqrt(w_length_sq)
                inv_w = _ONE / w_length
                unit_x = wx * inv_w
                unit_y = wy * inv_w
                dir_x = unit_y
                dir_y = -unit_x
                scale = combined_radius * inv_time_horizon - w_length
                ux = scale * unit_x
                uy = scale * unit_y
            else:
                # Project on the legs.
                leg = np.sqrt(dist_sq - combined_radius_sq)
                inv_d = _ONE / dist_sq
                if rpx * wy - rpy * wx > _ZERO:
                    # Left leg.
                    dir_x = (rpx * leg - rpy * combined_radius) * inv_d
                    dir_y = (rpx * combined_radius + rpy * leg) * inv_d
                else:
                    # Right leg: -Vector2(...) / distSq.
                    dir_x = -(rpx * leg + rpy * combined_radius) * inv_d
                    dir_y = -(-rpx * combined_radius + rpy * leg) * inv_d
                dot_rv = rvx * dir_x + rvy * dir_y
                ux = dot_rv * dir_x - rvx
                uy = dot_rv * dir_y - rvy
        else:
            # Collision: project on the cut-off circle of time time_step.
            inv_time_step = _ONE / time_step
            wx = rvx - inv_time_step * rpx
            wy = rvy - inv_time_step * rpy
            w_length = np.sqrt(wx * wx + wy * wy)
            inv_w = _ONE / w_length
            unit_x = wx * inv_w
            unit_y = wy * inv_w
            dir_x = unit_y
            dir_y = -unit_x
            scale = combined_radius * inv_time_step - w_length
            ux = scale * unit_x
            uy = scale * unit_y

        lines[k, 0] = vax + _HALF * ux
        lines[k, 1] = vay + _HALF * uy
        lines[k, 2] = dir_x
        lines[k, 3] = dir_y

    # --- Linear programs. ---
    speed = max_speed[a]
    fail, res_x, res_y = _linear_program2(lines, n_nbr, speed, pref[a, 0], pref[a, 1], False)
    if fail < n_nbr:
        res_x, res_y = _linear_program3(lines, n_nbr, fail, speed, res_x, res_y, proj_lines)
        return res_x, res_y, fail
    return res_x, res_y, -1


@numba.njit(**_JIT)
def _scene(
    pos,
    vel,
    pref,
    radius,
    max_speed,
    active,
    time_step,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    order,
    fresh,
    out,
    n_lines_out,
    fail_out,
    record,
    ws,
):
    """One RVO2 ``doStep`` of one scene: writes ``out`` (and the info arrays if ``record``).

    ``order`` (int64 ``(N,)``, in/out) is RVO2's k-d tree agent order, a permutation
    of the slots; with ``fresh`` it is first reset to index order (a simulator whose
    agents were just added in index order). The active slots are taken in this
    order, the tree build permutes them as RVO2's does, and the result is written
    back: active slots first, then the inactive ones in their previous order (so a
    slot that becomes active is appended, like an agent added to RVO2).
    """
    agents, tree_int, tree_box, stack, nbr_idx, nbr_dist, lines, proj_lines = ws
    n = pos.shape[0]
    if fresh:
        for i in range(n):
            order[i] = i
    m = 0
    for i in range(n):
        if active[order[i]]:
            agents[m] = order[i]
            m += 1
    k = m
    for i in range(n):
        if not active[order[i]]:
            agents[k] = order[i]
            k += 1
    if m > 0:
        _build_tree(pos, agents, m, tree_int, tree_box, stack)
    for i in range(n):
        order[i] = agents[i]

    range_sq = neighbor_dist * neighbor_dist
    for a in range(n):
        if not active[a]:
            out[a, 0] = _ZERO
            out[a, 1] = _ZERO
            if record:
                n_lines_out[a] = 0
                fail_out[a] = -1
            continue
        n_nbr = 0
        if max_neighbors > 0:
            n_nbr = _find_neighbours(
                a,
                pos,
                agents,
                tree_int,
                tree_box,
                stack,
                range_sq,
                max_neighbors,
                nbr_idx,
                nbr_dist,
            )
        vx, vy, fail = _agent_velocity(
            a,
            pos,
            vel,
            pref,
            radius,
            max_speed,
            time_step,
            time_horizon,
            nbr_idx,
            n_nbr,
            lines,
            proj_lines,
        )
        out[a, 0] = vx
        out[a, 1] = vy
        if record:
            n_lines_out[a] = n_nbr
            fail_out[a] = fail


@numba.njit(**_JIT)
def _batch(
    pos,
    vel,
    pref,
    radius,
    max_speed,
    active,
    time_step,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    order,
    fresh,
    out,
    n_lines_out,
    fail_out,
    record,
):
    """Scenes one after the other, sharing one workspace. ``order`` is ``(B, N)``."""
    ws = _make_workspace(pos.shape[1], max_neighbors)
    ts = np.float32(time_step)
    nd = np.float32(neighbor_dist)
    th = np.float32(time_horizon)
    for b in range(pos.shape[0]):
        _scene(
            pos[b],
            vel[b],
            pref[b],
            radius[b],
            max_speed[b],
            active[b],
            ts,
            nd,
            max_neighbors,
            th,
            order[b],
            fresh,
            out[b],
            n_lines_out[b],
            fail_out[b],
            record,
            ws,
        )


@numba.njit(**_JIT)
def orca_step_batch(
    pos,
    vel,
    pref,
    radius,
    max_speed,
    active,
    time_step,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    out,
):
    """ORCA velocities for ``B`` independent scenes, written into ``out``; no input checks.

    Args:
        pos, vel, pref: float32 ``(B, N, 2)`` positions (m), current and preferred
            velocities (m/s).
        radius, max_speed: float32 ``(B, N)`` radii (m) and maximum speeds (m/s).
        active: bool ``(B, N)``; inactive agents are ignored and get velocity 0.
        time_step, neighbor_dist, time_horizon: scalars (s, m, s), rounded to
            float32 here.
        max_neighbors: int >= 0.
        out: float32 ``(B, N, 2)``, written (may not alias the inputs).

    Each scene's result is that of a fresh RVO2 simulator holding its active agents
    in index order, stepped once. Scenes do not see each other. Allocates only one
    small workspace per call.
    """
    n_scenes = pos.shape[0]
    dummy = np.empty((n_scenes, 0), dtype=np.int32)
    _batch(
        pos,
        vel,
        pref,
        radius,
        max_speed,
        active,
        time_step,
        neighbor_dist,
        max_neighbors,
        time_horizon,
        np.empty((n_scenes, pos.shape[1]), dtype=np.int64),
        True,
        out,
        dummy,
        dummy,
        False,
    )


# ----------------------------------------------------------------------------------
# Checked Python API
# ----------------------------------------------------------------------------------


def _as_float32(name: str, value, shape: tuple[int, ...] | None) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise ValueError(f"{name} must be a numeric array, got {type(value).__name__}") from exc
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise ValueError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    # float64 -> float32 rounds to nearest, as RVO2's float parameters do.
    with np.errstate(over="ignore"):
        return np.ascontiguousarray(arr, dtype=np.float32)


def _scalar(name: str, value, *, positive: bool) -> np.float32:
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    with np.errstate(over="ignore"):
        v = np.float32(value)
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite in float32, got {value!r}")
    if positive and not v > 0:
        raise ValueError(f"{name} must be > 0 (it is divided by), got {value!r}")
    if v < 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return v


def compute_velocities(
    position,
    velocity,
    pref_velocity,
    radius,
    max_speed,
    *,
    time_step,
    neighbor_dist,
    max_neighbors,
    time_horizon,
    active=None,
) -> np.ndarray:
    """The velocities one RVO2 ``doStep`` would set (``newVelocity_``) for every agent.

    That is, a new RVO2 simulator holding the active agents in index order, every
    agent with these parameters, stepped once (a persistent simulator keeps its k-d
    tree order from step to step; the two differ only when more than 10 agents are
    active and some neighbours are at exactly equal distances).

    Args:
        position: ``(N, 2)`` or batched ``(B, N, 2)`` agent positions, m.
        velocity: current velocities, same shape, m/s.
        pref_velocity: preferred velocities, same shape, m/s.
        radius: ``(N,)`` or ``(B, N)`` radii, m, >= 0.
        max_speed: ``(N,)`` or ``(B, N)`` maximum speeds, m/s, >= 0.
        time_step: simulator time step, s, > 0 (used for already overlapping pairs).
        neighbor_dist: neighbours must be strictly closer than this, m, >= 0.
        max_neighbors: at most this many nearest neighbours are considered, int >= 0.
        time_horizon: ORCA time horizon for agents, s, > 0.
        active: optional bool ``(N,)`` or ``(B, N)``; ``False`` marks padding slots,
            which are neither moved nor seen by others and whose values are ignored
            (they may hold anything, NaN included). Default: all active.

    Every array is converted to float32 (RVO2 computes in float32, so float64
    inputs are rounded to nearest first); scalars likewise. Batched scenes are
    independent.

    Returns:
        float32 array shaped like ``velocity``: the new velocities, m/s; 0 for
        inactive agents.

    Raises:
        ValueError: on wrong shapes or dtypes, NaN/inf (in active slots), negative
            radius/max_speed/neighbor_dist, time_step or time_horizon <= 0,
            max_neighbors not a non-negative integer.
    """
    pos = _as_float32("position", position, None)
    if pos.ndim not in (2, 3) or pos.shape[-1] != 2:
        raise ValueError(f"position must have shape (N, 2) or (B, N, 2), got {pos.shape}")
    batched = pos.ndim == 3
    vel = _as_float32("velocity", velocity, pos.shape)
    pref = _as_float32("pref_velocity", pref_velocity, pos.shape)
    agent_shape = pos.shape[:-1]
    rad = _as_float32("radius", radius, agent_shape)
    speed = _as_float32("max_speed", max_speed, agent_shape)
    if active is None:
        act = np.ones(agent_shape, dtype=np.bool_)
    else:
        act = np.asarray(active)
        if act.dtype != np.bool_:
            raise ValueError(f"active must be a boolean array, got dtype {act.dtype}")
        if act.shape != agent_shape:
            raise ValueError(f"active must have shape {agent_shape}, got {act.shape}")
        act = np.ascontiguousarray(act)

    for name, arr in (("position", pos), ("velocity", vel), ("pref_velocity", pref)):
        bad = ~np.isfinite(arr).all(axis=-1) & act
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name} must be finite, got {arr[where].tolist()} at agent {where}")
    for name, arr in (("radius", rad), ("max_speed", speed)):
        bad = ~(np.isfinite(arr) & (arr >= 0)) & act
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name} must be finite and >= 0, got {arr[where]} at agent {where}")

    ts = _scalar("time_step", time_step, positive=True)
    nd = _scalar("neighbor_dist", neighbor_dist, positive=False)
    th = _scalar("time_horizon", time_horizon, positive=True)
    if isinstance(max_neighbors, bool | np.bool_) or not isinstance(
        max_neighbors, numbers.Integral
    ):
        raise ValueError(f"max_neighbors must be an integer, got {max_neighbors!r}")
    if max_neighbors < 0:
        raise ValueError(f"max_neighbors must be >= 0, got {max_neighbors}")
    # More neighbours than agents cannot be used; clipping keeps it in int64.
    max_nb = int(min(int(max_neighbors), max(agent_shape[-1] - 1, 0)))

    if not batched:
        pos, vel, pref, rad, speed, act = (x[None] for x in (pos, vel, pref, rad, speed, act))
    out = np.empty(pos.shape, dtype=np.float32)
    orca_step_batch(pos, vel, pref, rad, speed, act, ts, nd, max_nb, th, out)
    return out if batched else out[0]
