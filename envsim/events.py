"""What a step produced: its outcome, its event flags and its reward, by the preset's rules.

The rules themselves are the env's spec (:class:`envsim.env.CrowdEnv`, "Reward, episode
end"); this module is where the code keeps them, once: the numba kernel of
:mod:`envsim.world` and the trainer's one-step look-ahead both call
:func:`outcome_and_reward`, and :func:`reward_of_events` recomputes the same reward from a
step's stored events (what the trainer's buffers keep) with a scenario config's constants.

Outcome codes (``World.outcome``, int8): :data:`OUTCOME_NONE` (the episode goes on),
:data:`OUTCOME_SUCCESS`, :data:`OUTCOME_COLLISION`, :data:`OUTCOME_TIMEOUT`;
``OUTCOME_NAMES[code]`` is the info's ``"outcome"`` value. Event flags (``World.flags``,
bool, one column each): :data:`F_COLLISION`, :data:`F_GOAL`, :data:`F_TIMEOUT`,
:data:`F_DISCOMFORT` (closest distance below the discomfort margin), :data:`F_DANGER`
(below the reward's discomfort distance); ``FLAG_NAMES[column]`` is the info key.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np

__all__ = [
    "OUTCOME_NONE",
    "OUTCOME_SUCCESS",
    "OUTCOME_COLLISION",
    "OUTCOME_TIMEOUT",
    "OUTCOME_NAMES",
    "F_COLLISION",
    "F_GOAL",
    "F_TIMEOUT",
    "F_DISCOMFORT",
    "F_DANGER",
    "FLAG_NAMES",
    "outcome_and_reward",
    "reward_of_events",
]

#: ``World.outcome`` codes (int8): none (the episode goes on), success, collision, time-out
OUTCOME_NONE, OUTCOME_SUCCESS, OUTCOME_COLLISION, OUTCOME_TIMEOUT = range(4)
#: ``OUTCOME_NAMES[code]`` is the info's "outcome" value
OUTCOME_NAMES = (None, "success", "collision", "timeout")
#: columns of ``World.flags`` (bool): the step's events
F_COLLISION, F_GOAL, F_TIMEOUT, F_DISCOMFORT, F_DANGER = range(5)
#: ``FLAG_NAMES[column]`` is the info key of that event
FLAG_NAMES = ("collision", "goal", "timeout", "discomfort", "danger")

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@numba.njit(**_JIT)
def outcome_and_reward(
    crowdnav, collision, reaching_goal, dmin, t, dt, time_limit, danger, success, penalty, factor
):
    """(reward, outcome code) of a step by the preset's rules (:class:`envsim.env.CrowdEnv`).

    ``collision``/``reaching_goal``: the step's events; ``dmin`` (m) the closest surface
    distance over it; ``t`` (s) the time at its start, ``dt`` (s) its length; the rest are
    the config's ``effective_time_limit``, ``discomfort_dist``, ``success_reward``,
    ``collision_penalty`` and ``discomfort_penalty_factor``. The one place both the env
    and the trainer's look-ahead take them from.
    """
    r = 0.0
    oc = OUTCOME_NONE
    if crowdnav:
        if t >= time_limit - 1:
            oc = OUTCOME_TIMEOUT
        elif collision:
            r = penalty
            oc = OUTCOME_COLLISION
        elif reaching_goal:
            r = success
            oc = OUTCOME_SUCCESS
        elif dmin < danger:
            r = (dmin - danger) * factor * dt
    else:
        # The paper's Eq. 1, in its order: collision, danger, goal.
        if collision:
            r = penalty
            oc = OUTCOME_COLLISION
        else:
            if dmin < danger:
                r = (dmin - danger) * factor
            elif reaching_goal:
                r = success
            if reaching_goal:
                oc = OUTCOME_SUCCESS
            elif t + dt >= time_limit:
                oc = OUTCOME_TIMEOUT
    return r, oc


def reward_of_events(
    cfg: Any,
    collision: Any,
    goal: Any,
    timeout: Any,
    min_distance: Any,
    *,
    rules: str | None = None,
) -> np.ndarray:
    """The step rewards (n,) float64 of stored events, by :func:`outcome_and_reward`'s rules.

    ``cfg``: the scenario config (:mod:`envsim.scenarios`) whose ``discomfort_dist``,
    ``discomfort_penalty_factor``, ``success_reward``, ``collision_penalty`` and
    ``time_step`` the reward uses; ``rules``: "fapl" (Eq. 1) or "crowdnav", default
    ``cfg.preset``. ``collision``, ``goal`` and ``timeout`` are the step's outcome flags
    (at most one set), ``min_distance`` (m) its closest surface distance. With the env's
    float64 distances this equals the env's reward exactly.
    """
    rules = cfg.preset if rules is None else rules
    d = np.asarray(min_distance).astype(np.float64)
    danger = cfg.discomfort_dist
    factor = cfg.discomfort_penalty_factor
    if rules == "fapl":
        r = np.where(goal, cfg.success_reward, 0.0)
        r = np.where(d < danger, (d - danger) * factor, r)
        return np.where(collision, cfg.collision_penalty, r)
    if rules == "crowdnav":
        r = np.where(d < danger, (d - danger) * factor * cfg.time_step, 0.0)
        r = np.where(goal, cfg.success_reward, r)
        r = np.where(collision, cfg.collision_penalty, r)
        return np.where(timeout, 0.0, r)
    raise ValueError(f"rules must be 'fapl' or 'crowdnav', got {rules!r}")
