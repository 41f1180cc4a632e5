"""The ORCA kernel variants only the tests call, beside the tests that need them.

``envsim.orca`` keeps one production kernel, ``orca_step_batch``; these run the same
``_scene`` code with other wrappers, so the tests can check them equal to it (and to
RVO2) bit for bit:

``orca_step``
    One scene ``(N, 2)`` instead of a batch.
``orca_step_batch_ordered``
    Carries RVO2's k-d tree order between steps (in/out), as a persistent RVO2
    simulator does; the differential test against pyrvo's persistent simulator uses it.
``orca_step_batch_parallel``
    ``prange`` over the scenes; identical results. On 2 idle cores about 2x faster
    than the serial kernel for B=64, N=11, but several times slower when the cores are
    busy (other processes, torch's threads), which is why production does not use it.
``orca_step_batch_info``
    Also reports, per agent, the number of ORCA lines and the line on which the 2-D LP
    failed (``-1``: no fallback).
"""

from __future__ import annotations

import numba
import numpy as np

from envsim.orca import _JIT, _batch, _make_workspace, _scene

# orca_step_batch_parallel splits the batch into at most this many chunks, each with
# one workspace (a constant: numba.get_num_threads() would prevent caching).
_PARALLEL_CHUNKS = 16


@numba.njit(**_JIT)
def orca_step(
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
    """ORCA velocities for one scene, written into ``out``; no input checks.

    Args:
        pos, vel, pref: float32 ``(N, 2)`` positions (m), current and preferred
            velocities (m/s).
        radius, max_speed: float32 ``(N,)`` radii (m) and maximum speeds (m/s).
        active: bool ``(N,)``; inactive agents are ignored and get velocity 0.
        time_step, neighbor_dist, time_horizon: scalars (s, m, s), rounded to
            float32 here.
        max_neighbors: int >= 0.
        out: float32 ``(N, 2)``, written (may not alias the inputs).

    The result is that of a fresh RVO2 simulator holding the active agents in
    index order, stepped once.
    """
    n = pos.shape[0]
    dummy = np.empty((1, 0), dtype=np.int32)
    _batch(
        pos.reshape((1, n, 2)),
        vel.reshape((1, n, 2)),
        pref.reshape((1, n, 2)),
        radius.reshape((1, n)),
        max_speed.reshape((1, n)),
        active.reshape((1, n)),
        time_step,
        neighbor_dist,
        max_neighbors,
        time_horizon,
        np.empty((1, n), dtype=np.int64),
        True,
        out.reshape((1, n, 2)),
        dummy,
        dummy,
        False,
    )


@numba.njit(**_JIT)
def orca_step_batch_ordered(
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
    tree_order,
    out,
):
    """``orca_step_batch`` for persistent RVO2 simulators: carries the k-d tree order.

    RVO2 keeps its k-d tree's agent order from one ``doStep`` to the next, and the
    order decides how neighbours at exactly equal distances are ranked (only when
    more than 10 agents are active). ``tree_order`` int64 ``(B, N)`` holds that
    order per scene, a permutation of ``0..N-1``; start from ``np.arange(N)`` (a new
    simulator with the agents added in index order) and pass the same array every
    step: it is updated in place. Raises ``ValueError`` if a row is not a
    permutation.
    """
    n_scenes, n = tree_order.shape[0], tree_order.shape[1]
    if n_scenes != pos.shape[0] or n != pos.shape[1]:
        raise ValueError("tree_order must have shape (B, N)")
    seen = np.zeros(n, dtype=np.bool_)
    for b in range(n_scenes):
        seen[:] = False
        for i in range(n):
            j = tree_order[b, i]
            if j < 0 or j >= n or seen[j]:
                raise ValueError("tree_order rows must be permutations of 0..N-1")
            seen[j] = True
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
        tree_order,
        False,
        out,
        dummy,
        dummy,
        False,
    )


@numba.njit(parallel=True, **_JIT)
def orca_step_batch_parallel(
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
    """``orca_step_batch`` with the scenes spread over numba's threads (``prange``).

    Same arguments and bit-identical results (scenes are independent; each is
    computed by one thread in the same order). On 2 idle cores about 2x faster
    than the serial kernel for B=64, N=11, but several times slower when the cores
    are busy (other processes, torch's threads): numba's threads then wait for each
    other. Use it only where ORCA has the cores to itself.
    """
    n_scenes = pos.shape[0]
    n = pos.shape[1]
    ts = np.float32(time_step)
    nd = np.float32(neighbor_dist)
    th = np.float32(time_horizon)
    order = np.empty((n_scenes, n), dtype=np.int64)
    dummy = np.empty((n_scenes, 0), dtype=np.int32)
    # Contiguous chunks of scenes, each with its own workspace.
    n_chunks = min(_PARALLEL_CHUNKS, n_scenes)
    for c in numba.prange(n_chunks):
        ws = _make_workspace(n, max_neighbors)
        for b in range(c * n_scenes // n_chunks, (c + 1) * n_scenes // n_chunks):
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
                True,
                out[b],
                dummy[b],
                dummy[b],
                False,
                ws,
            )


@numba.njit(**_JIT)
def orca_step_batch_info(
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
    n_lines,
    lp2_fail,
):
    """``orca_step_batch`` that also records how each velocity was found.

    ``n_lines`` and ``lp2_fail`` are int32 ``(B, N)``, written: the number of ORCA
    lines (= neighbours used) and the index of the line on which the 2-D linear
    program failed, ``-1`` when it succeeded (otherwise linearProgram3 produced the
    velocity). Inactive agents get ``0`` and ``-1``.
    """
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
        np.empty((pos.shape[0], pos.shape[1]), dtype=np.int64),
        True,
        out,
        n_lines,
        lp2_fail,
        True,
    )
