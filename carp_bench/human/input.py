"""Pedal input of the human driver: keyboard, joystick or wheel, or a scripted participant.

Every device gives :class:`Pedals` (throttle and brake in [0, 1]) once per simulation step.
:class:`PedalMap` turns them into the driver agent's action of the PettingZoo env, a
commanded speed [m/s] (``driver_action_space``: ``Box(0, v_max, (1,))``): the speed the
pedals would reach by the end of the step,
``v + (throttle * a_max - brake * b_max - coast) * dt``. The env then applies the safety
rule to it exactly as to every simulated driver (``behaviour.safety.advised_next_speed``:
within +a_max / -b_max, never above the safe speed behind the leader), so a human can
neither out-accelerate the vehicle model nor collide.

Keyboard: Up or W is the throttle (full), Down or S the brake (half: 2.25 m/s^2 on
carp/Ring-v0), Space a full brake; no key lets the vehicle coast (0.3 m/s^2 drag).
The keyboard state is tracked from KEYDOWN / KEYUP events, so scripted key events drive
it exactly as a person's key presses do.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from carp_bench.scenarios import Scenario

__all__ = ["Pedals", "PedalMap", "KeyboardInput", "JoystickInput", "CombinedInput",
           "ScriptedParticipant", "SeenState", "INPUT_KINDS", "joystick_count"]

INPUT_KINDS = ("keyboard", "joystick", "scripted")


@dataclass(frozen=True)
class Pedals:
    """Throttle and brake, each in [0, 1]."""

    throttle: float = 0.0
    brake: float = 0.0

    def __post_init__(self) -> None:
        for name in ("throttle", "brake"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0 <= value <= 1):
                raise ValueError(f"{name}={value!r} is invalid; allowed: a number in [0, 1]")


@dataclass(frozen=True)
class PedalMap:
    """Pedals -> the commanded speed the env's driver agent takes [m/s]."""

    coast_decel_mps2: float = 0.3  # drag with neither pedal pressed [m/s^2]

    def accel_mps2(self, pedals: Pedals, scenario: Scenario) -> float:
        """The acceleration the pedals ask for [m/s^2]."""
        a = pedals.throttle * scenario.ego_max_accel_mps2 - pedals.brake * scenario.ego_max_decel_mps2
        if pedals.throttle == 0 and pedals.brake == 0:
            a -= self.coast_decel_mps2
        return a

    def command_mps(self, pedals: Pedals, speed_mps: float, scenario: Scenario) -> float:
        """The driver action: the speed the pedals reach by the end of the step, in [0, v_max]."""
        v = speed_mps + self.accel_mps2(pedals, scenario) * scenario.step_s
        return float(min(max(v, 0.0), scenario.v_max_mps))


class KeyboardInput:
    """Pedals from key events (Up/W throttle, Down/S half brake, Space full brake)."""

    HALF_BRAKE = 0.5

    def __init__(self) -> None:
        import pygame

        self._throttle_keys = {pygame.K_UP, pygame.K_w}
        self._brake_keys = {pygame.K_DOWN, pygame.K_s}
        self._full_brake_keys = {pygame.K_SPACE}
        self._down: set[int] = set()

    def poll(self, events) -> Pedals:
        import pygame

        for e in events:
            if e.type == pygame.KEYDOWN:
                self._down.add(e.key)
            elif e.type == pygame.KEYUP:
                self._down.discard(e.key)
        throttle = 1.0 if self._down & self._throttle_keys else 0.0
        brake = (1.0 if self._down & self._full_brake_keys
                 else self.HALF_BRAKE if self._down & self._brake_keys else 0.0)
        if brake:
            throttle = 0.0  # braking wins, as in a car with brake override
        return Pedals(throttle, brake)

    def release_all(self) -> None:
        self._down.clear()


def joystick_count() -> int:
    import pygame

    if not pygame.joystick.get_init():
        pygame.joystick.init()
    return pygame.joystick.get_count()


class JoystickInput:
    """Pedals from a joystick, gamepad or wheel through pygame's joystick API.

    Default (gamepad): one axis ``combined_axis`` (1, the left stick's vertical), pushed
    forward (-1) is throttle and back (+1) brake. A wheel with separate pedals: give
    ``throttle_axis`` and ``brake_axis``; a pedal reads ``released`` (default -1) when up
    and ``pressed`` (default +1) when floored.
    """

    DEADZONE = 0.05

    def __init__(self, index: int = 0, combined_axis: int = 1, throttle_axis: int | None = None,
                 brake_axis: int | None = None, released: float = -1.0,
                 pressed: float = 1.0) -> None:
        import pygame

        count = joystick_count()
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < count:
            allowed = (f"an index in 0..{count - 1}" if count else
                       "none: no joystick or wheel is connected (use --input keyboard)")
            raise ValueError(f"--joystick {index!r} is invalid; allowed: {allowed}")
        self.joystick = pygame.joystick.Joystick(index)
        self.joystick.init()
        axes = self.joystick.get_numaxes()
        if (throttle_axis is None) != (brake_axis is None):
            raise ValueError("give both throttle_axis and brake_axis, or neither")
        for name, axis in (("combined_axis", combined_axis), ("throttle_axis", throttle_axis),
                           ("brake_axis", brake_axis)):
            if axis is not None and not 0 <= axis < axes:
                raise ValueError(f"{name}={axis!r} is invalid; allowed: an axis in 0..{axes - 1} "
                                 f"of {self.joystick.get_name()!r}")
        self.combined_axis, self.throttle_axis, self.brake_axis = combined_axis, throttle_axis, brake_axis
        self.released, self.pressed = released, pressed

    def _pedal(self, axis: int) -> float:
        raw = self.joystick.get_axis(axis)
        value = (raw - self.released) / (self.pressed - self.released)
        return float(min(max(value, 0.0), 1.0)) if value > self.DEADZONE else 0.0

    def poll(self, events) -> Pedals:
        if self.throttle_axis is not None:
            return Pedals(self._pedal(self.throttle_axis), self._pedal(self.brake_axis))
        v = float(self.joystick.get_axis(self.combined_axis))
        if abs(v) < self.DEADZONE:
            return Pedals()
        return Pedals(min(max(-v, 0.0), 1.0), min(max(v, 0.0), 1.0))


class CombinedInput:
    """Several devices at once (a wheel and the keyboard): the strongest press wins."""

    def __init__(self, *devices) -> None:
        self.devices = devices

    def poll(self, events) -> Pedals:
        pedals = [d.poll(events) for d in self.devices]
        throttle = max(p.throttle for p in pedals)
        brake = max(p.brake for p in pedals)
        return Pedals(0.0 if brake else throttle, brake)


@dataclass(frozen=True)
class SeenState:
    """What the driver sees on the screen at one step."""

    time_s: float
    speed_mps: float
    gap_m: float
    advice_mps: float | None


@dataclass
class ScriptedParticipant:
    """A driver that presses keys the way a person would, for tests and demos.

    It reacts to the advice ``reaction_s`` late, aims at ``advice + offset_mps`` plus a slow
    wander of its intended speed (Ornstein-Uhlenbeck, ``wander_std_mps``, 20 s time
    constant), never closer to the leader than ``headway_s`` allows, and holds speed
    imperfectly: it presses the throttle (or the brake) only once it is ``deadband_mps``
    below (or above) its target and keeps pressing until it has crossed the target.
    Without advice it drives at ``free_speed_mps`` within the headway. :meth:`act` returns
    the key events to post: ``[(pygame.KEYDOWN or pygame.KEYUP, key), ...]``.
    """

    reaction_s: float = 1.0
    offset_mps: float = 0.0
    deadband_mps: float = 0.6
    wander_std_mps: float = 0.4
    free_speed_mps: float = 10.0
    headway_s: float = 1.6
    seed: int = 0
    _advice: deque = field(default_factory=deque, init=False, repr=False)
    _pressing: str = field(default="", init=False, repr=False)
    _wander: float = field(default=0.0, init=False, repr=False)
    _last_s: float | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("reaction_s", "deadband_mps", "wander_std_mps", "headway_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} is invalid; allowed: a number >= 0")
        if not (math.isfinite(self.offset_mps) and abs(self.offset_mps) <= 35.0):
            raise ValueError(f"offset_mps={self.offset_mps!r} is invalid; allowed: a number of "
                             "m/s in [-35, 35]")
        self._rng = np.random.default_rng(self.seed)

    def target_mps(self, seen: SeenState) -> float:
        self._advice.append((seen.time_s, seen.advice_mps))
        while len(self._advice) > 1 and self._advice[1][0] <= seen.time_s - self.reaction_s:
            self._advice.popleft()
        t0, advice = self._advice[0]
        if t0 > seen.time_s - self.reaction_s:
            advice = None  # nothing seen long enough ago yet
        dt = 0.0 if self._last_s is None else max(seen.time_s - self._last_s, 0.0)
        self._last_s = seen.time_s
        tau = 20.0
        self._wander += (-self._wander * dt / tau
                         + self.wander_std_mps * math.sqrt(2 * dt / tau) * self._rng.standard_normal())
        wanted = self.free_speed_mps if advice is None else advice + self.offset_mps
        safe = max(0.0, (seen.gap_m - 2.0) / max(self.headway_s, 1e-6))
        return max(0.0, min(wanted + self._wander, safe))

    def act(self, seen: SeenState) -> list[tuple[int, int]]:
        import pygame

        err = self.target_mps(seen) - seen.speed_mps
        want = self._pressing
        if self._pressing == "throttle" and err <= 0:
            want = ""
        elif self._pressing == "brake" and err >= 0:
            want = ""
        if not want or want == self._pressing:
            if err > self.deadband_mps:
                want = "throttle"
            elif err < -self.deadband_mps:
                want = "brake"
        keys = {"throttle": pygame.K_UP, "brake": pygame.K_DOWN}
        events = []
        if want != self._pressing:
            if self._pressing:
                events.append((pygame.KEYUP, keys[self._pressing]))
            if want:
                events.append((pygame.KEYDOWN, keys[want]))
            self._pressing = want
        return events
