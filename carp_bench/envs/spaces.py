"""Spaces of the advisor and the driver, and strict decoding of their actions.

Bad actions are errors, never silently clipped: a wrong shape, a NaN, a value outside
the space all raise ``ValueError`` naming the agent and the allowed values.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from carp_bench.envs.observations import DRIVER_OBS_DIM, TRAIT_OBS_DIM, advisor_obs_dim
from carp_bench.scenarios import Scenario
from carp_bench.validation import positive_int

__all__ = ["check_action_dict", "check_agent", "check_open", "refuse_step", "AdviceCodec",
           "advisor_observation_space", "driver_observation_space", "driver_action_space",
           "decode_driver_action", "TRAIT_OBS_DIM", "check_max_cycles"]


def advisor_observation_space(observe_traits: bool, history_steps: int = 0) -> spaces.Box:
    """PC state ``(v_ego/v_max, v_leader/v_max, h_leader/h_max)``, plus normalised
    ``(reaction_time/6 s, (offset+7.5)/15)`` with ``observe_traits``, plus
    ``history_steps`` steps of ``(v_ego/v_max, v_leader/v_max, h_leader/h_max,
    advice/v_max)``, oldest first (:mod:`carp_bench.envs.observations`); all in [0, 1]."""
    dim = advisor_obs_dim(observe_traits, history_steps)
    return spaces.Box(0.0, 1.0, shape=(dim,), dtype=np.float32)


def driver_observation_space() -> spaces.Box:
    """PC state, ``advice / v_max`` and ``advice_active`` (0/1), all in [0, 1]."""
    return spaces.Box(0.0, 1.0, shape=(DRIVER_OBS_DIM,), dtype=np.float32)


def driver_action_space(scenario: Scenario) -> spaces.Box:
    """The commanded speed ``[0, v_max]`` [m/s], shape ``(1,)``."""
    return spaces.Box(0.0, scenario.v_max_mps, shape=(1,), dtype=np.float32)


def refuse_step(closed: bool, reset_yet: bool) -> RuntimeError:
    """The error of a ``step()`` that cannot run, saying why: the env is closed, it was
    never reset, or its episode ended."""
    if closed:
        return RuntimeError("step() called after close(): the env is closed; make a new one")
    if not reset_yet:
        return RuntimeError("step() called before reset(); call reset() first")
    return RuntimeError("step() called after the episode ended; call reset()")


def check_open(closed: bool) -> None:
    """``RuntimeError`` for a ``reset()`` of a closed env: its simulation is gone."""
    if closed:
        raise RuntimeError("reset() called after close(): the env is closed; make a new one")


def check_agent(agent, possible_agents) -> None:
    """``ValueError`` unless ``agent`` is one of ``possible_agents``."""
    if agent not in possible_agents:
        raise ValueError(f"agent={agent!r} is unknown; allowed: {list(possible_agents)}")


def check_action_dict(actions, possible_agents, live_agents, agent_set: frozenset,
                      closed: bool = False, reset_yet: bool = True) -> None:
    """The checks every PettingZoo view makes of ``step(actions)`` before decoding
    (``agent_set``: ``frozenset(possible_agents)``, made once by the view; ``closed`` and
    ``reset_yet`` say why an env without live agents cannot step)."""
    if not live_agents or closed:
        raise refuse_step(closed, reset_yet)
    if not isinstance(actions, dict):
        raise TypeError(f"actions must be a dict agent -> action, got {type(actions).__name__}")
    if not actions.keys() <= agent_set:  # a subset test: no set is built
        unknown = actions.keys() - agent_set
        raise ValueError(f"actions for unknown agents {sorted(unknown)}; allowed: "
                         f"{list(possible_agents)}")


def _as_array(action, name: str) -> np.ndarray:
    try:
        return np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={action!r} is invalid; allowed: a number") from None


def _decode_speed(action, high_mps: float, name: str) -> float:
    """One speed of shape () or (1,), finite and within ``[0, high_mps]``, as a float."""
    if type(action) is np.ndarray and action.shape == (1,) and action.dtype.kind == "f":
        value = action.item()  # the usual case (a Box action): no conversion to make
    else:
        a = _as_array(action, name)
        if a.shape not in ((), (1,)):
            raise ValueError(f"{name} has shape {a.shape}; allowed: () or (1,)")
        value = float(a.reshape(()))
    if not 0.0 <= value <= high_mps:  # False for NaN and infinities too
        raise ValueError(f"{name}={value!r} is invalid; allowed: a speed in "
                         f"[0, {high_mps}] m/s")
    return value


def decode_driver_action(action, scenario: Scenario, name: str = "driver action") -> float:
    """The commanded speed [m/s] of one driver action, validated."""
    return _decode_speed(action, scenario.v_max_mps, name)


class AdviceCodec:
    """Maps advisor actions to advised speeds [m/s].

    ``advice_levels=n`` (default 36): ``Discrete(n)``, action ``i`` advises
    ``i * max_advice / (n - 1)`` m/s (36 levels: 0, 1, ..., 35 m/s, SPEC section 3).
    ``advice_levels=None``: ``Box(0, max_advice, (1,))``, the speed itself.
    """

    def __init__(self, scenario: Scenario, advice_levels: int | None = 36) -> None:
        self.max_advice = scenario.max_advice_mps
        if advice_levels is None:
            self.space = spaces.Box(0.0, self.max_advice, shape=(1,), dtype=np.float32)
            self.levels = None
        else:
            if (isinstance(advice_levels, bool) or not isinstance(advice_levels, (int, np.integer))
                    or advice_levels < 2):
                raise ValueError(f"advice_levels={advice_levels!r} is invalid; allowed: an int "
                                 ">= 2, or None for continuous advice")
            self.levels = int(advice_levels)
            self.space = spaces.Discrete(self.levels)
            self.speeds = np.linspace(0.0, self.max_advice, self.levels)
            self._speeds_list = [float(v) for v in self.speeds]

    def decode(self, action, name: str = "action") -> float:
        """One advisor action -> advised speed [m/s]."""
        if self.levels is None:
            return _decode_speed(action, self.max_advice, name)
        if type(action) is int or isinstance(action, np.integer):  # the usual case, fast
            if 0 <= action < self.levels:
                return self._speeds_list[action]
            raise ValueError(f"{name}={int(action)} is invalid; allowed: an int in "
                             f"{{0, ..., {self.levels - 1}}}")
        a = np.asarray(action)
        if a.shape not in ((), (1,)):
            raise ValueError(f"{name} has shape {a.shape}; allowed: a scalar in "
                             f"{{0, ..., {self.levels - 1}}}")
        value = a.reshape(())
        if not np.issubdtype(value.dtype, np.integer) and not (
                np.issubdtype(value.dtype, np.floating) and np.isfinite(value)
                and float(value).is_integer()):
            raise ValueError(f"{name}={action!r} is invalid; allowed: an int in "
                             f"{{0, ..., {self.levels - 1}}}")
        i = int(value)
        if not 0 <= i < self.levels:
            raise ValueError(f"{name}={i} is invalid; allowed: an int in "
                             f"{{0, ..., {self.levels - 1}}}")
        return self._speeds_list[i]

    def decode_batch(self, actions, batch_size: int, name: str = "actions") -> np.ndarray:
        """``batch_size`` advisor actions -> advised speeds ``(batch_size,)`` [m/s]."""
        a = np.asarray(actions)
        shape = (batch_size,) if self.levels is not None else (batch_size, 1)
        if a.shape not in (shape, (batch_size,)):
            raise ValueError(f"{name} has shape {a.shape}; allowed: {shape}")
        flat = a.reshape(batch_size, -1)
        if self.levels is not None and np.issubdtype(a.dtype, np.integer):
            # integer actions (the usual case): checked and looked up at once
            i = flat[:, 0]
            ok = (i >= 0) & (i < self.levels)
            if ok.all():
                return self.speeds[i]
            bad = int(np.flatnonzero(~ok)[0])
            self.decode(flat[bad], f"{name}[{bad}]")  # raises the one-action error
        return np.array([self.decode(flat[i], f"{name}[{i}]") for i in range(batch_size)])


def check_max_cycles(max_cycles) -> int | None:
    """``max_cycles`` (a PettingZoo view's episode cap, in its steps) as an int, or None (no
    cap but the horizon); ``ValueError`` unless None or an int >= 1."""
    return positive_int(max_cycles, "max_cycles", none_means="(no cap but the horizon)")
