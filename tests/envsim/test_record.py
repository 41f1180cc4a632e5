"""The per-step record: validation and an exact JSON round trip."""

import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from envsim.record import HumansState, RobotState, StepEvents, StepRecord

finite = st.floats(min_value=-50, max_value=50, allow_nan=False, allow_infinity=False)
pair = st.tuples(finite, finite)
positive = st.floats(min_value=0.01, max_value=2.0)


@st.composite
def records(draw):
    n = draw(st.integers(min_value=0, max_value=6))
    humans = HumansState(
        position=draw(st.lists(pair, min_size=n, max_size=n)),
        velocity=draw(st.lists(pair, min_size=n, max_size=n)),
        radius=draw(st.lists(positive, min_size=n, max_size=n)),
        heading=draw(st.lists(finite, min_size=n, max_size=n)),
        visible=draw(st.lists(st.booleans(), min_size=n, max_size=n)),
    )
    v_max = draw(positive)
    robot = RobotState(
        position=draw(pair),
        velocity=draw(pair),
        radius=draw(positive),
        heading=draw(finite),
        goal=draw(pair),
        v_max=v_max,
        v_min=draw(st.floats(min_value=0, max_value=v_max)),
    )
    events = StepEvents(
        collision=draw(st.booleans()),
        goal=draw(st.booleans()),
        timeout=draw(st.booleans()),
        discomfort=draw(st.booleans()),
        min_distance=draw(st.one_of(st.just(math.inf), finite)),
    )
    return StepRecord(
        step=draw(st.integers(min_value=0, max_value=10_000)),
        t=draw(finite),
        robot=robot,
        humans=humans,
        action=draw(pair),
        reward=draw(finite),
        events=events,
    )


@given(records())
def test_json_round_trip_is_exact(record):
    text = json.dumps(record.to_json(), allow_nan=False)  # strict JSON: no inf/NaN leaks
    assert StepRecord.from_json(json.loads(text)) == record


def _robot(**kw):
    base = dict(position=(0, 0), velocity=(0, 0), radius=0.3, heading=0.0, goal=(1, 1), v_max=1.0)
    base.update(kw)
    return RobotState(**base)


def test_bad_values_are_named():
    with pytest.raises(ValueError, match="robot.position"):
        _robot(position=(float("nan"), 0))
    with pytest.raises(ValueError, match="robot.radius"):
        _robot(radius=-1)
    with pytest.raises(ValueError, match="v_min"):
        _robot(v_min=2.0)
    with pytest.raises(ValueError, match="humans.radius has 1 entries, expected 2"):
        HumansState(
            position=[(0, 0), (1, 1)],
            velocity=[(0, 0), (0, 0)],
            radius=[0.3],
            heading=[0, 0],
            visible=[True, False],
        )
    with pytest.raises(ValueError, match="action"):
        StepRecord(
            step=0, t=0.0, robot=_robot(), humans=HumansState((), (), (), (), ()), action=(1,)
        )
    with pytest.raises(ValueError, match="missing robot"):
        StepRecord.from_json({"step": 0, "t": 0.0, "humans": {}, "action": [0, 0]})
    with pytest.raises(ValueError, match="step must be a non-negative int"):
        StepRecord(
            step=-1, t=0.0, robot=_robot(), humans=HumansState((), (), (), (), ()), action=(0, 0)
        )


def test_records_are_frozen():
    rec = StepRecord(
        step=0, t=0.0, robot=_robot(), humans=HumansState((), (), (), (), ()), action=(0, 0)
    )
    with pytest.raises(AttributeError):
        rec.step = 3  # type: ignore[misc]


# -- the rater view ------------------------------------------------------------------------


def _keys(d: dict, prefix: str = "") -> set[str]:
    out = set()
    for k, v in d.items():
        out.add(prefix + k)
        if isinstance(v, dict):
            out |= _keys(v, prefix + k + ".")
    return out


@given(records(), st.floats(min_value=0.1, max_value=2 * math.pi))
def test_rater_view_carries_what_the_replay_shows_and_nothing_else(record, fov):
    from envsim.record import RATER_KEYS, RaterStep

    view = record.rater_view(fov=fov)
    d = json.loads(json.dumps(view.to_json(), allow_nan=False))
    allowed = {k for k in RATER_KEYS[""]} | {
        f"{level}.{k}" for level, keys in RATER_KEYS.items() if level for k in keys
    }
    assert _keys(d) == allowed
    for hidden in ("reward", "action", "events.min_distance", "events.timeout"):
        assert hidden not in _keys(d)
    assert "velocity" not in json.dumps(d)
    # What is there is the record's own geometry, exactly.
    assert d["robot"]["position"] == list(record.robot.position)
    assert d["robot"]["heading"] == record.robot.heading and d["robot"]["fov"] == fov
    assert d["robot"]["goal"] == list(record.robot.goal)
    assert d["humans"]["position"] == [list(p) for p in record.humans.position]
    assert d["humans"]["visible"] == list(record.humans.visible)
    assert d["events"] == {
        "collision": record.events.collision,
        "discomfort": record.events.discomfort,
        "goal": record.events.goal,
    }
    assert RaterStep.from_json(d) == view


def test_rater_view_refuses_a_full_record_and_names_the_extra_fields():
    from envsim.record import RaterStep

    rec = StepRecord(
        step=0,
        t=0.0,
        robot=RobotState((0, 0), (0, 0), 0.3, 0.0, (1, 1), 1.0),
        humans=HumansState([(1, 0)], [(0, 0)], [0.3], [0.0], [True]),
        action=(0, 0),
        reward=-0.25,
    )
    with pytest.raises(ValueError, match="unexpected field"):
        RaterStep.from_json(rec.to_json())
    bad = rec.rater_view().to_json()
    del bad["robot"]["fov"]
    with pytest.raises(ValueError, match="missing fov in 'robot'"):
        RaterStep.from_json(bad)
    with pytest.raises(ValueError, match="fov"):
        rec.rater_view(fov=0.0)
