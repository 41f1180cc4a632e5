"""Demonstrations: the episode format and its JSONL form, shared by the web tele-op (which
records them) and the trainer (which loads them into EB; ``trainer.demos``).

A **demonstration** is one episode driven by an expert (a person at the keyboard in the web
tele-op, or :mod:`trainer.expert`'s scripted expert): the list of its per-step records
(:class:`envsim.record.StepRecord`: the states at the start of the step, the action taken,
the env's reward and events) plus the **final state** (robot and humans after the last
step) and metadata:

    field     meaning
    source    "expert" (the segment store's source for demonstrations)
    run       the run / recording session it belongs to (free text)
    episode   its index within the run (int >= 0)
    who       who drove: "scripted-expert" or the rater's / operator's name
    preset    the scenario preset it was recorded in ("fapl", "crowdnav")
    humans    the number of humans N (every record has N humans)

Steps are numbered 0, 1, ..., T-1 without gaps. The final state is what the step after the
last one would start from; it gives the last transition its s'. Without it (a recording cut
short) the last step is dropped unless it terminated the episode (collision or goal: no
bootstrap, so s' is never used; it is then set to s).

JSONL form (one file may hold many demonstrations, one JSON object per line)::

    {"type": "demonstration", "source": "expert", "run": "r1", "episode": 0,
     "who": "alice", "preset": "fapl", "humans": 5}
    {"step": 0, "t": 0.0, "robot": {...}, "humans": {...}, "action": [vx, vy], ...}
    {"step": 1, ...}                                   # StepRecord.to_json(), in order
    ...
    {"type": "final", "robot": {...}, "humans": {...}} # RobotState / HumansState JSON

A header line starts a demonstration and its step lines follow; the ``final`` line is
optional and closes it. A file of bare step records (no header) is read as consecutive
episodes split where ``step`` restarts at 0, with metadata ``source="expert"``,
``run=<file stem>``, ``episode=0, 1, ...``, ``who="unknown"``, ``preset`` from the caller.

The segment store holds them too (``server.store.demos``): one ``source="expert"`` segment per
episode (or consecutive ones), with ``who``, ``preset`` and ``final_state`` annotations.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from envsim.record import HumansState, RobotState, StepEvents, StepRecord

__all__ = [
    "FinalState",
    "Demonstration",
    "META_KEYS",
    "records_of_step",
    "final_state_of",
    "write_jsonl",
    "read_jsonl",
]

#: The metadata fields of a demonstration, in the order its JSONL header lists them.
META_KEYS = ("source", "run", "episode", "who", "preset", "humans")


@dataclass(frozen=True)
class FinalState:
    """The robot and humans after an episode's last step (what s_T is computed from)."""

    robot: RobotState
    humans: HumansState

    def to_json(self) -> dict[str, Any]:
        return {"type": "final", "robot": self.robot.to_json(), "humans": self.humans.to_json()}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> FinalState:
        try:
            return cls(RobotState.from_json(d["robot"]), HumansState.from_json(d["humans"]))
        except KeyError as exc:
            raise ValueError(f"final state is missing field {exc.args[0]!r}") from None


@dataclass(frozen=True)
class Demonstration:
    """One demonstrated episode: its step records, final state and metadata (module doc)."""

    steps: tuple[StepRecord, ...]
    final: FinalState | None = None
    source: str = "expert"
    run: str = ""
    episode: int = 0
    who: str = "unknown"
    preset: str = "fapl"
    humans: int | None = None

    def __post_init__(self) -> None:
        steps = tuple(self.steps)
        if not steps:
            raise ValueError("a demonstration needs at least one step record")
        for i, rec in enumerate(steps):
            if not isinstance(rec, StepRecord):
                raise ValueError(
                    f"steps[{i}] must be an envsim StepRecord, got {type(rec).__name__}"
                )
            if rec.step != steps[0].step + i:
                raise ValueError(
                    f"steps must be consecutive: steps[{i}].step is {rec.step}, expected "
                    f"{steps[0].step + i}"
                )
        n = len(steps[0].humans)
        if self.humans is None:
            object.__setattr__(self, "humans", n)
        elif self.humans != n:
            raise ValueError(f"humans is {self.humans} but the records have {n} humans")
        for i, rec in enumerate(steps):
            if len(rec.humans) != n:
                raise ValueError(f"steps[{i}] has {len(rec.humans)} humans, steps[0] has {n}")
        if self.final is not None:
            if not isinstance(self.final, FinalState):
                raise ValueError(
                    f"final must be a FinalState or None, got {type(self.final).__name__}"
                )
            if len(self.final.humans) != n:
                raise ValueError(f"final state has {len(self.final.humans)} humans, the steps {n}")
        if not isinstance(self.source, str) or not self.source:
            raise ValueError(f"source must be a non-empty string, got {self.source!r}")
        ep = self.episode
        if isinstance(ep, bool) or not isinstance(ep, int) or ep < 0:
            raise ValueError(f"episode must be an int >= 0, got {ep!r}")
        object.__setattr__(self, "steps", steps)

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def outcome(self) -> str | None:
        """ "success" | "collision" | "timeout" from the last step's events, or None."""
        ev = self.steps[-1].events
        if ev.collision:
            return "collision"
        if ev.goal:
            return "success"
        if ev.timeout:
            return "timeout"
        return None

    def metadata(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in META_KEYS}

    def to_json(self) -> dict[str, Any]:
        """One JSON object: the metadata, ``steps`` (``StepRecord.to_json()`` each) and
        ``final`` (``FinalState.to_json()`` or null). What the web tele-op uploads."""
        return {
            **self.metadata(),
            "steps": [rec.to_json() for rec in self.steps],
            "final": None if self.final is None else self.final.to_json(),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Demonstration:
        """Inverse of :meth:`to_json`; raises ValueError naming what is wrong."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a demonstration must be a JSON object, got {type(d).__name__}")
        unknown = sorted(set(d) - {*META_KEYS, "steps", "final"})
        if unknown:
            raise ValueError(f"unknown demonstration field(s) {unknown}")
        steps = d.get("steps")
        if not isinstance(steps, list) or not steps:
            raise ValueError("a demonstration needs 'steps': a non-empty list of step records")
        records = []
        for i, s in enumerate(steps):
            try:
                records.append(StepRecord.from_json(s))
            except ValueError as exc:
                raise ValueError(f"steps[{i}]: {exc}") from None
        final = d.get("final")
        meta = {k: d[k] for k in META_KEYS if k in d}
        return cls(
            steps=tuple(records),
            final=None if final is None else FinalState.from_json(final),
            **meta,
        )

    def to_jsonl_lines(self) -> Iterator[str]:
        """The JSONL lines of this demonstration (header, steps, final)."""
        yield json.dumps({"type": "demonstration", **self.metadata()})
        for rec in self.steps:
            yield json.dumps(rec.to_json())
        if self.final is not None:
            yield json.dumps(self.final.to_json())


def _robot_state(state: Any, i: int) -> RobotState:
    r = state.robot
    return RobotState(
        position=(float(r.position[i, 0]), float(r.position[i, 1])),
        velocity=(float(r.velocity[i, 0]), float(r.velocity[i, 1])),
        radius=float(r.radius[i]),
        heading=float(r.heading[i]),
        goal=(float(r.goal[i, 0]), float(r.goal[i, 1])),
        v_max=float(r.v_pref[i]),
        v_min=float(r.v_min[i]),
    )


def _humans_state(state: Any, i: int) -> HumansState:
    h = state.humans
    return HumansState(
        position=[tuple(p) for p in h.position[i].tolist()],
        velocity=[tuple(v) for v in h.velocity[i].tolist()],
        radius=h.radius[i].tolist(),
        heading=h.heading[i].tolist(),
        visible=h.visible[i].tolist(),
    )


def records_of_step(
    state: Any, i: int, action: Any, reward: float, info: Mapping[str, Any]
) -> StepRecord:
    """World ``i``'s :class:`StepRecord` of a vector-env step.

    ``state``: the batched :class:`envsim.state.FullState` *before* the step; ``action`` the
    action taken (m/s); ``reward`` and ``info`` (the vector env's info dict of arrays) what
    the step returned.
    """
    return StepRecord(
        step=int(state.steps[i]),
        t=float(state.time[i]),
        robot=_robot_state(state, i),
        humans=_humans_state(state, i),
        action=(float(action[0]), float(action[1])),
        reward=float(reward),
        events=StepEvents(
            collision=bool(info["collision"][i]),
            goal=bool(info["goal"][i]),
            timeout=bool(info["timeout"][i]),
            discomfort=bool(info["discomfort"][i]),
            min_distance=float(info["min_distance"][i]),
        ),
    )


def final_state_of(state: Any, i: int) -> FinalState:
    """World ``i``'s :class:`FinalState` from a batched FullState taken after its last step."""
    return FinalState(_robot_state(state, i), _humans_state(state, i))


# ----------------------------------------------------------------------------- JSONL
def write_jsonl(path: str | os.PathLike[str], demos: Iterable[Demonstration]) -> int:
    """Write ``demos`` to ``path`` (JSONL, module docstring), atomically; returns the count."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    count = 0
    with open(tmp, "w", encoding="utf-8") as f:
        for demo in demos:
            for line in demo.to_jsonl_lines():
                f.write(line + "\n")
            count += 1
    os.replace(tmp, p)
    return count


def read_jsonl(path: str | os.PathLike[str], *, preset: str = "fapl") -> list[Demonstration]:
    """Read the demonstrations of a JSONL file (either form of the module docstring).

    Errors name the file and line. ``preset`` is the metadata of header-less files.
    """
    p = Path(path)
    demos: list[Demonstration] = []
    meta: dict[str, Any] | None = None
    steps: list[StepRecord] = []
    final: FinalState | None = None
    implicit = 0

    def close(lineno: int) -> None:
        nonlocal meta, steps, final, implicit
        if meta is None and not steps:
            return
        if meta is None:
            meta = {
                "source": "expert",
                "run": p.stem,
                "episode": implicit,
                "who": "unknown",
                "preset": preset,
            }
            implicit += 1
        try:
            demos.append(Demonstration(steps=tuple(steps), final=final, **meta))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{p}: demonstration ending before line {lineno}: {exc}") from None
        meta, steps, final = None, [], None

    with open(p, encoding="utf-8") as f:
        lineno = 0
        for lineno, line in enumerate(f, start=1):
            line = line.strip()
            if not line:
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{p}:{lineno}: not JSON ({exc.msg})") from None
            if not isinstance(obj, dict):
                raise ValueError(f"{p}:{lineno}: expected a JSON object, got {type(obj).__name__}")
            kind = obj.get("type")
            try:
                if kind == "demonstration":
                    close(lineno)
                    unknown = sorted(set(obj) - {"type", *META_KEYS})
                    if unknown:
                        raise ValueError(f"unknown header field(s) {unknown}")
                    meta = {k: obj[k] for k in META_KEYS if k in obj}
                    meta.setdefault("preset", preset)
                elif kind == "final":
                    if not steps:
                        raise ValueError("a final state must follow step records")
                    final = FinalState.from_json(obj)
                    close(lineno + 1)
                elif kind is None:
                    rec = StepRecord.from_json(obj)
                    if meta is None and steps and rec.step == 0:
                        close(lineno)  # header-less file: a new episode starts at step 0
                    if final is not None:
                        raise ValueError("step record after the final state")
                    steps.append(rec)
                else:
                    raise ValueError(f"unknown line type {kind!r}")
            except ValueError as exc:
                raise ValueError(f"{p}:{lineno}: {exc}") from None
        close(lineno + 1)
    return demos
