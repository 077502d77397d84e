"""Pedal input: the map to the driver action, the keyboard, joysticks, the scripted participant."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pytest

pygame = pytest.importorskip("pygame")

from carp_bench.human.input import (JoystickInput, KeyboardInput, PedalMap, Pedals,
                                    ScriptedParticipant, SeenState, joystick_count)
from carp_bench.scenarios import get_scenario

SC = get_scenario("carp/Ring-v0")


@pytest.fixture(autouse=True)
def _display():
    pygame.display.init()
    yield


def test_pedal_map_reaches_the_vehicle_limits():
    m = PedalMap()
    dt = SC.step_s
    assert m.command_mps(Pedals(1.0, 0.0), 10.0, SC) == pytest.approx(10.0 + SC.ego_max_accel_mps2 * dt)
    assert m.command_mps(Pedals(0.0, 1.0), 10.0, SC) == pytest.approx(10.0 - SC.ego_max_decel_mps2 * dt)
    assert m.command_mps(Pedals(0.0, 0.0), 10.0, SC) == pytest.approx(10.0 - 0.3 * dt)
    assert m.command_mps(Pedals(0.0, 1.0), 0.1, SC) == 0.0
    assert m.command_mps(Pedals(1.0, 0.0), 35.0, SC) == SC.v_max_mps
    with pytest.raises(ValueError, match=r"throttle=1.5 is invalid; allowed: a number in \[0, 1\]"):
        Pedals(1.5, 0.0)


def _key(kind, key):
    return pygame.event.Event(kind, key=key)


def test_keyboard_tracks_key_events():
    kb = KeyboardInput()
    assert kb.poll([]) == Pedals(0.0, 0.0)
    assert kb.poll([_key(pygame.KEYDOWN, pygame.K_UP)]) == Pedals(1.0, 0.0)
    assert kb.poll([]) == Pedals(1.0, 0.0)  # still held
    assert kb.poll([_key(pygame.KEYDOWN, pygame.K_s)]) == Pedals(0.0, 0.5)  # brake wins
    assert kb.poll([_key(pygame.KEYDOWN, pygame.K_SPACE)]) == Pedals(0.0, 1.0)
    assert kb.poll([_key(pygame.KEYUP, pygame.K_SPACE), _key(pygame.KEYUP, pygame.K_s)]) == Pedals(1.0, 0.0)
    assert kb.poll([_key(pygame.KEYUP, pygame.K_UP)]) == Pedals(0.0, 0.0)


def test_unknown_joystick_index_names_the_allowed_values():
    count = joystick_count()
    allowed = "no joystick or wheel is connected" if count == 0 else f"an index in 0..{count - 1}"
    with pytest.raises(ValueError, match=rf"--joystick 7 is invalid; allowed: .*{allowed}"):
        JoystickInput(7)
    with pytest.raises(ValueError, match="--joystick -1 is invalid"):
        JoystickInput(-1)


def _drive(participant, advice, steps, start_speed=5.0):
    """Simulate the participant's key presses on a free road (no leader nearby)."""
    kb, pm = KeyboardInput(), PedalMap()
    v, speeds = start_speed, []
    for t in range(steps):
        events = [_key(k, key) for k, key in participant.act(SeenState(t * 0.1, v, 200.0, advice(t)))]
        v = pm.command_mps(kb.poll(events), v, SC)
        speeds.append(v)
    return np.array(speeds)


def test_scripted_participant_holds_advice_plus_offset_imperfectly():
    p = ScriptedParticipant(offset_mps=1.5, reaction_s=1.0, wander_std_mps=0.0, seed=0)
    v = _drive(p, lambda t: 8.0, 600)[200:]
    assert abs(v.mean() - 9.5) < 0.5
    assert 0.1 < v.std() < 1.0  # imperfect: it wavers, but stays near its target


def test_scripted_participant_reacts_late():
    def advice(t):
        return 5.0 if t < 300 else 12.0

    late = ScriptedParticipant(reaction_s=3.0, wander_std_mps=0.0, offset_mps=0.0)
    quick = ScriptedParticipant(reaction_s=0.5, wander_std_mps=0.0, offset_mps=0.0)
    v_late, v_quick = _drive(late, advice, 400), _drive(quick, advice, 400)
    # 2 s after the change the quick one is accelerating, the late one has not started
    assert v_quick[320] > v_quick[299] + 2.0
    assert v_late[320] < v_late[299] + 0.5
    assert v_late[399] > 10.0


def test_scripted_participant_keeps_its_distance():
    p = ScriptedParticipant(wander_std_mps=0.0, headway_s=1.6)
    kb, pm = KeyboardInput(), PedalMap()
    v = 10.0
    for t in range(200):
        events = [_key(k, key) for k, key in p.act(SeenState(t * 0.1, v, 6.0, 12.0))]
        v = pm.command_mps(kb.poll(events), v, SC)
    assert v < 4.0  # (6 m - 2 m) / 1.6 s = 2.5 m/s, within its dead band


class _FakeStick:
    def __init__(self, axes):
        self.axes = axes

    def get_axis(self, i):
        return self.axes[i]


def _stick(axes, **kwargs):
    j = object.__new__(JoystickInput)
    j.joystick = _FakeStick(axes)
    j.combined_axis = kwargs.get("combined_axis", 1)
    j.throttle_axis, j.brake_axis = kwargs.get("throttle_axis"), kwargs.get("brake_axis")
    j.released, j.pressed = -1.0, 1.0
    return j


def test_joystick_axes_map_to_pedals():
    assert _stick([0.0, -1.0]).poll([]) == Pedals(1.0, 0.0)  # stick forward: full throttle
    assert _stick([0.0, 0.5]).poll([]) == Pedals(0.0, 0.5)
    assert _stick([0.0, 0.02]).poll([]) == Pedals(0.0, 0.0)  # dead zone
    wheel = _stick([0.3, 0.0, 0.0, -1.0], throttle_axis=2, brake_axis=3)  # pedals: -1 up, +1 floored
    assert wheel.poll([]) == Pedals(0.5, 0.0)
