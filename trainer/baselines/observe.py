"""From the env's partial observation to the baselines' observed state.

The paper's robot sees only the humans inside its 90 deg field of view, and only their
positions and headings: no speed, no radius (``obs["humans"]`` = ``px, py, cos b, sin b``).
CADRL, SARL and RGL were built for CrowdNav's full observation (position, velocity, radius
of every human), so they get:

- **velocity from consecutive positions of tracked humans**: a human observed at both the
  previous and the current step (the env keeps each human's index, so it is tracked by
  index) gets ``v = (p_t - p_{t-1}) / dt``; a human seen for the first time gets v = 0;
- **a fixed radius** ``HUMAN_RADIUS`` = 0.3 m (the mean of the paper's N(0.3, 0.03));
- the mask: unobserved humans are left out by each network (see
  :mod:`trainer.baselines.networks`).

The robot's own state is fully observed: ``px, py, vx, vy, radius, gx, gy, v_pref,
heading`` (``ROBOT_STATE``).
"""

from __future__ import annotations

import numpy as np

from trainer.obs import GX, GY, HEADING, PX, PY, RADIUS, V_MAX, VX, VY

__all__ = ["HUMAN_RADIUS", "robot_state", "human_state"]

HUMAN_RADIUS = 0.3
_ROBOT_COLS = [PX, PY, VX, VY, RADIUS, GX, GY, V_MAX, HEADING]


def robot_state(obs_robot: np.ndarray) -> np.ndarray:
    """(..., 10) env robot observation -> (..., 9) float32 observed robot state."""
    return np.asarray(obs_robot, dtype=np.float32)[..., _ROBOT_COLS]


def human_state(
    humans: np.ndarray,
    mask: np.ndarray,
    prev_humans: np.ndarray,
    prev_mask: np.ndarray,
    dt: float,
) -> np.ndarray:
    """(..., N, 4) observed humans (and the previous step's, broadcastable) -> (..., N, 5)
    float32 ``px, py, vx, vy, radius``; zeros for unobserved humans."""
    humans = np.asarray(humans, dtype=np.float32)
    seen = np.asarray(mask) != 0
    tracked = seen & (np.asarray(prev_mask) != 0)
    out = np.zeros((*humans.shape[:-1], 5), dtype=np.float32)
    out[..., :2] = humans[..., :2]
    vel = (humans[..., :2].astype(np.float64) - np.asarray(prev_humans)[..., :2]) / dt
    out[..., 2:4] = np.where(tracked[..., None], vel, 0.0)
    out[..., 4] = HUMAN_RADIUS
    out[~seen] = 0.0
    return out
