"""The playback clock: pure logic, property-tested."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from web.playback import SPEEDS, Playback


@given(
    st.floats(min_value=0.25, max_value=60),
    st.sampled_from(SPEEDS),
    st.lists(st.floats(min_value=0, max_value=5), max_size=40),
    st.booleans(),
)
def test_position_stays_in_the_replay_and_moves_at_the_chosen_speed(duration, speed, ticks, loop):
    p = Playback(duration=duration, speed=speed, loop=loop)
    elapsed = 0.0
    for dt in ticks:
        p.advance(dt)
        elapsed += dt * speed
        assert 0 <= p.position <= duration
        if not loop:
            assert p.position == pytest.approx(min(elapsed, duration))
            assert p.playing == (elapsed < duration)
        else:
            assert p.playing


def test_controls():
    p = Playback(duration=8.5, step=0.25)
    p.advance(1.0)
    assert p.position == 1.0
    p.scrub(+3)
    assert not p.playing and p.position == 1.75
    p.scrub(-100)
    assert p.position == 0.0
    p.seek(99)
    assert p.position == 8.5
    p.toggle()  # at the end: play again from the start
    assert p.playing and p.position == 0.0
    p.advance(2)
    p.restart()
    assert p.playing and p.position == 0.0
    with pytest.raises(ValueError, match="speed must be one of"):
        p.set_speed(3.0)
    with pytest.raises(ValueError, match="duration"):
        Playback(duration=-1)
