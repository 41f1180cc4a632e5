"""The per-step record: what one simulator step looked like, in a form that can be replayed.

A trajectory segment (what raters judge, what the MCAP store holds, what a demonstration is
made of) is a list of :class:`StepRecord`. The record is frozen and validated; its JSON form
is the contract between the simulator, the segment store and the labelling UI.

JSON form (``StepRecord.to_json()``; all lengths in metres, times in seconds, angles in
radians, velocities in m/s, arena frame)::

    {
      "step": 12,                       # index of the step within its episode (0-based)
      "t": 3.0,                         # simulated time at the start of the step
      "robot": {
        "position": [px, py], "velocity": [vx, vy], "radius": 0.3,
        "heading": 1.57,                # direction the robot faces (its FoV centre)
        "goal": [gx, gy], "v_max": 1.0, "v_min": 0.0
      },
      "humans": {                       # columns, one entry per human (same order every step)
        "position": [[x, y], ...], "velocity": [[vx, vy], ...],
        "radius": [r, ...], "heading": [b, ...],
        "visible": [true, ...]          # inside the robot's field of view at this step
      },
      "action": [vx, vy],               # the robot's action taken at this step
      "reward": -0.05,                  # the env's handcrafted reward (paper Eq. 1)
      "events": {
        "collision": false, "goal": false, "timeout": false,
        "discomfort": true,             # a human closer than the discomfort margin
        "min_distance": 0.12            # closest surface-to-surface distance to a human
      }
    }

States are those at the start of the step (before the action is applied); ``events`` and
``reward`` are what the step produced.

The rater view
--------------
A rater is shown what a person watching the replay sees, and nothing the trainer computes
(no reward, return, distance measure or outcome score that could bias a judgement).
:meth:`StepRecord.rater_view` gives a :class:`RaterStep`, whose JSON form
(``RaterStep.to_json()``; what ``GET /api/v1/segments/{id}/records`` sends a rater) is::

    {
      "step": 12, "t": 3.0,
      "robot": {"position": [px, py], "radius": 0.3, "heading": 1.57,
                "fov": 1.5708,          # full field-of-view angle, centred on the heading
                "goal": [gx, gy]},
      "humans": {"position": [[x, y], ...], "radius": [r, ...], "heading": [b, ...],
                 "visible": [true, ...]},
      "events": {"collision": false,    # the robot touches a human during this step
                 "discomfort": true,    # a human is inside the robot's comfort zone
                 "goal": false}         # the robot reaches its goal during this step
    }

Everything in it can be seen in the drawing: positions, headings, the field-of-view wedge,
the goal, and the moments the robot touches a human, gets too close to one, or arrives.
Left out: velocities and the action (the drawing shows motion, not the policy's output),
``reward``, ``min_distance`` and ``timeout``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "RobotState",
    "HumansState",
    "StepEvents",
    "StepRecord",
    "RaterStep",
    "DEFAULT_FOV",
    "RATER_KEYS",
]

#: The paper's field of view (90 deg), the rater view's default when the caller knows no other.
DEFAULT_FOV = math.pi / 2

#: The keys of a rater view's JSON form, per level: what a rater may be sent, and only that.
RATER_KEYS = {
    "": ("step", "t", "robot", "humans", "events"),
    "robot": ("position", "radius", "heading", "fov", "goal"),
    "humans": ("position", "radius", "heading", "visible"),
    "events": ("collision", "discomfort", "goal"),
}


def _pair(name: str, value: Any) -> tuple[float, float]:
    try:
        x, y = value
        out = (float(x), float(y))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair of numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be finite, got {out!r}")
    return out


def _finite(name: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out!r}")
    return out


@dataclass(frozen=True)
class RobotState:
    """The robot at the start of a step. Lengths in m, speeds in m/s, heading in rad."""

    position: tuple[float, float]
    velocity: tuple[float, float]
    radius: float
    heading: float
    goal: tuple[float, float]
    v_max: float
    v_min: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _pair("robot.position", self.position))
        object.__setattr__(self, "velocity", _pair("robot.velocity", self.velocity))
        object.__setattr__(self, "goal", _pair("robot.goal", self.goal))
        for name in ("radius", "heading", "v_max", "v_min"):
            object.__setattr__(self, name, _finite(f"robot.{name}", getattr(self, name)))
        if self.radius <= 0:
            raise ValueError(f"robot.radius must be > 0, got {self.radius}")
        if not 0 <= self.v_min <= self.v_max:
            raise ValueError(
                f"robot speeds must satisfy 0 <= v_min <= v_max, got {self.v_min}, {self.v_max}"
            )

    def to_json(self) -> dict[str, Any]:
        return {
            "position": list(self.position),
            "velocity": list(self.velocity),
            "radius": self.radius,
            "heading": self.heading,
            "goal": list(self.goal),
            "v_max": self.v_max,
            "v_min": self.v_min,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RobotState:
        return cls(
            position=d["position"],
            velocity=d["velocity"],
            radius=d["radius"],
            heading=d["heading"],
            goal=d["goal"],
            v_max=d["v_max"],
            v_min=d.get("v_min", 0.0),
        )


@dataclass(frozen=True)
class HumansState:
    """Every human at the start of a step, as columns of equal length (one per human)."""

    position: tuple[tuple[float, float], ...]
    velocity: tuple[tuple[float, float], ...]
    radius: tuple[float, ...]
    heading: tuple[float, ...]
    visible: tuple[bool, ...]

    def __post_init__(self) -> None:
        pos = tuple(_pair(f"humans.position[{i}]", p) for i, p in enumerate(self.position))
        vel = tuple(_pair(f"humans.velocity[{i}]", v) for i, v in enumerate(self.velocity))
        rad = tuple(_finite(f"humans.radius[{i}]", r) for i, r in enumerate(self.radius))
        hdg = tuple(_finite(f"humans.heading[{i}]", h) for i, h in enumerate(self.heading))
        vis = tuple(bool(v) for v in self.visible)
        n = len(pos)
        lengths = {
            "velocity": len(vel),
            "radius": len(rad),
            "heading": len(hdg),
            "visible": len(vis),
        }
        for name, length in lengths.items():
            if length != n:
                raise ValueError(
                    f"humans.{name} has {length} entries, expected {n} (one per human)"
                )
        if any(r <= 0 for r in rad):
            raise ValueError(f"humans.radius must all be > 0, got {rad}")
        for name, value in (("position", pos), ("velocity", vel), ("radius", rad)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "heading", hdg)
        object.__setattr__(self, "visible", vis)

    def __len__(self) -> int:
        return len(self.position)

    def to_json(self) -> dict[str, Any]:
        return {
            "position": [list(p) for p in self.position],
            "velocity": [list(v) for v in self.velocity],
            "radius": list(self.radius),
            "heading": list(self.heading),
            "visible": list(self.visible),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> HumansState:
        return cls(
            position=d["position"],
            velocity=d["velocity"],
            radius=d["radius"],
            heading=d["heading"],
            visible=d["visible"],
        )


@dataclass(frozen=True)
class StepEvents:
    """What a step produced. ``min_distance`` is surface to surface, in m (inf: no humans)."""

    collision: bool = False
    goal: bool = False
    timeout: bool = False
    discomfort: bool = False
    min_distance: float = math.inf

    def __post_init__(self) -> None:
        for name in ("collision", "goal", "timeout", "discomfort"):
            object.__setattr__(self, name, bool(getattr(self, name)))
        try:
            d = float(self.min_distance)
        except (TypeError, ValueError):
            raise ValueError(
                f"events.min_distance must be a number, got {self.min_distance!r}"
            ) from None
        if math.isnan(d):
            raise ValueError("events.min_distance must not be NaN")
        object.__setattr__(self, "min_distance", d)

    def to_json(self) -> dict[str, Any]:
        return {
            "collision": self.collision,
            "goal": self.goal,
            "timeout": self.timeout,
            "discomfort": self.discomfort,
            # JSON has no infinity: no human at all is written as null.
            "min_distance": None if math.isinf(self.min_distance) else self.min_distance,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> StepEvents:
        md = d.get("min_distance")
        return cls(
            collision=d.get("collision", False),
            goal=d.get("goal", False),
            timeout=d.get("timeout", False),
            discomfort=d.get("discomfort", False),
            min_distance=math.inf if md is None else md,
        )


@dataclass(frozen=True)
class StepRecord:
    """One simulator step: states at its start, the action taken, what it produced."""

    step: int
    t: float
    robot: RobotState
    humans: HumansState
    action: tuple[float, float]
    reward: float = 0.0
    events: StepEvents = field(default_factory=StepEvents)

    def __post_init__(self) -> None:
        if isinstance(self.step, bool) or not isinstance(self.step, int) or self.step < 0:
            raise ValueError(f"step must be a non-negative int, got {self.step!r}")
        object.__setattr__(self, "t", _finite("t", self.t))
        object.__setattr__(self, "action", _pair("action", self.action))
        object.__setattr__(self, "reward", _finite("reward", self.reward))
        if not isinstance(self.robot, RobotState):
            raise ValueError(f"robot must be a RobotState, got {type(self.robot).__name__}")
        if not isinstance(self.humans, HumansState):
            raise ValueError(f"humans must be a HumansState, got {type(self.humans).__name__}")
        if not isinstance(self.events, StepEvents):
            raise ValueError(f"events must be a StepEvents, got {type(self.events).__name__}")

    def to_json(self) -> dict[str, Any]:
        """The documented JSON form (see the module docstring); plain lists, floats, bools."""
        return {
            "step": self.step,
            "t": self.t,
            "robot": self.robot.to_json(),
            "humans": self.humans.to_json(),
            "action": list(self.action),
            "reward": self.reward,
            "events": self.events.to_json(),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> StepRecord:
        """Inverse of :meth:`to_json`; raises ValueError naming what is missing or malformed."""
        if not isinstance(d, dict):
            raise ValueError(f"a step record must be a JSON object, got {type(d).__name__}")
        missing = [k for k in ("step", "t", "robot", "humans", "action") if k not in d]
        if missing:
            raise ValueError(f"step record is missing {', '.join(missing)}")
        try:
            return cls(
                step=d["step"],
                t=d["t"],
                robot=RobotState.from_json(d["robot"]),
                humans=HumansState.from_json(d["humans"]),
                action=d["action"],
                reward=d.get("reward", 0.0),
                events=StepEvents.from_json(d.get("events", {})),
            )
        except KeyError as exc:
            raise ValueError(f"step record is missing field {exc.args[0]!r}") from None

    def rater_view(self, fov: float = DEFAULT_FOV) -> RaterStep:
        """What a person watching this step sees (module docstring, "The rater view").

        ``fov``: the robot's full field-of-view angle in rad (the record does not carry it;
        the paper's 90 deg by default).
        """
        return RaterStep(
            step=self.step,
            t=self.t,
            robot_position=self.robot.position,
            robot_radius=self.robot.radius,
            robot_heading=self.robot.heading,
            fov=fov,
            goal=self.robot.goal,
            human_position=self.humans.position,
            human_radius=self.humans.radius,
            human_heading=self.humans.heading,
            human_visible=self.humans.visible,
            collision=self.events.collision,
            discomfort=self.events.discomfort,
            reached_goal=self.events.goal,
        )


@dataclass(frozen=True)
class RaterStep:
    """One step as a rater sees it in the replay (module docstring, "The rater view").

    Lengths in m, angles in rad, arena frame; ``fov`` is the full field-of-view angle.
    """

    step: int
    t: float
    robot_position: tuple[float, float]
    robot_radius: float
    robot_heading: float
    fov: float
    goal: tuple[float, float]
    human_position: tuple[tuple[float, float], ...]
    human_radius: tuple[float, ...]
    human_heading: tuple[float, ...]
    human_visible: tuple[bool, ...]
    collision: bool = False
    discomfort: bool = False
    reached_goal: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.step, bool) or not isinstance(self.step, int) or self.step < 0:
            raise ValueError(f"step must be a non-negative int, got {self.step!r}")
        object.__setattr__(self, "t", _finite("t", self.t))
        object.__setattr__(self, "robot_position", _pair("robot.position", self.robot_position))
        object.__setattr__(self, "goal", _pair("robot.goal", self.goal))
        for name in ("robot_radius", "robot_heading", "fov"):
            object.__setattr__(self, name, _finite(name.replace("_", ".", 1), getattr(self, name)))
        if self.robot_radius <= 0:
            raise ValueError(f"robot.radius must be > 0, got {self.robot_radius}")
        if not 0 < self.fov <= 2 * math.pi + 1e-9:
            raise ValueError(f"robot.fov must be in (0, 2 pi] rad, got {self.fov}")
        # The humans' columns are validated exactly as a full record's are.
        humans = HumansState(
            position=self.human_position,
            velocity=[(0.0, 0.0)] * len(tuple(self.human_position)),
            radius=self.human_radius,
            heading=self.human_heading,
            visible=self.human_visible,
        )
        object.__setattr__(self, "human_position", humans.position)
        object.__setattr__(self, "human_radius", humans.radius)
        object.__setattr__(self, "human_heading", humans.heading)
        object.__setattr__(self, "human_visible", humans.visible)
        for name in ("collision", "discomfort", "reached_goal"):
            object.__setattr__(self, name, bool(getattr(self, name)))

    def __len__(self) -> int:
        """The number of humans."""
        return len(self.human_position)

    def to_json(self) -> dict[str, Any]:
        """The documented JSON form (module docstring): exactly the keys of ``RATER_KEYS``."""
        return {
            "step": self.step,
            "t": self.t,
            "robot": {
                "position": list(self.robot_position),
                "radius": self.robot_radius,
                "heading": self.robot_heading,
                "fov": self.fov,
                "goal": list(self.goal),
            },
            "humans": {
                "position": [list(p) for p in self.human_position],
                "radius": list(self.human_radius),
                "heading": list(self.human_heading),
                "visible": list(self.human_visible),
            },
            "events": {
                "collision": self.collision,
                "discomfort": self.discomfort,
                "goal": self.reached_goal,
            },
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RaterStep:
        """Inverse of :meth:`to_json`; raises ValueError naming what is missing or malformed.

        A full record's JSON (``StepRecord.to_json()``) is not accepted: its extra fields
        are named, so a client cannot mistake one for the other.
        """
        if not isinstance(d, dict):
            raise ValueError(f"a rater step must be a JSON object, got {type(d).__name__}")
        for level, keys in RATER_KEYS.items():
            part = d if not level else d.get(level)
            if not isinstance(part, dict):
                raise ValueError(f"rater step field {level!r} must be an object, got {part!r}")
            missing = [k for k in keys if k not in part]
            extra = sorted(set(part) - set(keys))
            where = f" in {level!r}" if level else ""
            if missing:
                raise ValueError(f"rater step is missing {', '.join(missing)}{where}")
            if extra:
                raise ValueError(f"rater step has unexpected field(s) {extra}{where}")
        r, h, e = d["robot"], d["humans"], d["events"]
        return cls(
            step=d["step"],
            t=d["t"],
            robot_position=r["position"],
            robot_radius=r["radius"],
            robot_heading=r["heading"],
            fov=r["fov"],
            goal=r["goal"],
            human_position=h["position"],
            human_radius=h["radius"],
            human_heading=h["heading"],
            human_visible=h["visible"],
            collision=e["collision"],
            discomfort=e["discomfort"],
            reached_goal=e["goal"],
        )
