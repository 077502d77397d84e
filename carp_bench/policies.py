"""Advisor policies the harness can score, and the registry of built-in ones.

An advisor maps a batch of advisor observations ``(B, obs_dim)`` to advised speeds
``(B,)`` [m/s], once per hold. ``NaN`` means "no advice" (used by :class:`NoAdvice`, the
``idm`` reference). Policies may keep state across the holds of an episode; the harness
calls :meth:`Advisor.reset` at the start of each batch of episodes.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from carp_bench.scenarios import Scenario, get_scenario

__all__ = ["Advisor", "ConstantAdvice", "NoAdvice", "make_policy", "register_policy",
           "policy_names", "osl_speed", "register_reference_policies"]


class Advisor:
    """Base class: override :meth:`advise`."""

    name: str = "advisor"
    #: Whether the policy observes the true traits (TA-RP); the harness then appends them.
    observe_traits: bool = False
    #: Whether the policy observes the last hold's per-step states (SPEC section 10); the
    #: harness then appends them after the traits. Only a protocol that allows it scores
    #: such a policy.
    observe_history: bool = False
    #: Whether ``NaN`` advice means "no advice" (the ``idm`` reference); otherwise a
    #: non-finite speed fails the episode.
    nan_means_no_advice: bool = False

    def reset(self, num_envs: int) -> None:
        """Start ``num_envs`` new episodes (stateless policies ignore this)."""

    def advise(self, observations: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def describe(self) -> dict:
        """Parameters recorded with results."""
        return {"name": self.name}


class ConstantAdvice(Advisor):
    """OSL: the same speed at every hold (the paper's optimal speed limit baseline)."""

    name = "osl"

    def __init__(self, speed_mps: float) -> None:
        speed_mps = float(speed_mps)
        if not np.isfinite(speed_mps) or speed_mps < 0:
            raise ValueError(f"speed_mps={speed_mps!r} is invalid; allowed: a speed >= 0 m/s")
        self.speed_mps = speed_mps

    def advise(self, observations):
        return np.full(len(observations), self.speed_mps)

    def describe(self):
        return {"name": self.name, "speed_mps": self.speed_mps}


class NoAdvice(Advisor):
    """The ``idm`` reference: no advice at all, the ego drives as a human."""

    name = "idm"
    nan_means_no_advice = True

    def advise(self, observations):
        return np.full(len(observations), np.nan)


_Factory = Callable[..., Advisor]
_POLICIES: dict[str, _Factory] = {}


def register_policy(name: str, factory: _Factory) -> None:
    """Make ``factory(scenario=..., hold_steps=..., **options)`` scorable by ``name``."""
    _POLICIES[name] = factory


def policy_names() -> list[str]:
    return sorted(_POLICIES)


def make_policy(name: str, scenario: str | Scenario, hold_steps: int, **options) -> Advisor:
    """The policy registered as ``name`` for this scenario (an id or a :class:`Scenario`)
    and hold length."""
    if name not in _POLICIES:
        raise ValueError(f"policy={name!r} is unknown; allowed: {policy_names()} (the "
                         "built-in policies are registered by carp_bench.load_builtin_policies())")
    return _POLICIES[name](scenario=get_scenario(scenario), hold_steps=hold_steps, **options)


def osl_speed(scenario: Scenario, speed_mps: float | None = None) -> float:
    """``speed_mps`` if given, else the scenario's :attr:`~Scenario.osl_speed_mps` [m/s].

    Raises ``ValueError`` when neither is known.
    """
    if speed_mps is not None:
        return float(speed_mps)
    if scenario.osl_speed_mps is None:
        raise ValueError(f"no OSL speed is known for scenario {scenario.id!r} (its "
                         "osl_speed_mps is None); pass --speed, or find one with "
                         "`carp-bench osl-sweep`")
    return float(scenario.osl_speed_mps)


def _osl(scenario: Scenario, hold_steps: int, speed_mps: float | None = None, **_) -> Advisor:
    return ConstantAdvice(osl_speed(scenario, speed_mps))


def register_reference_policies() -> None:
    """Register ``osl`` (constant advice at the scenario's OSL speed) and ``idm`` (no
    advice). :func:`carp_bench.baselines.load_builtin_policies` calls this."""
    register_policy("osl", _osl)
    register_policy("idm", lambda scenario, hold_steps, **_: NoAdvice())
