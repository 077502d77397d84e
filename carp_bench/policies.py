"""Advisor policies the harness can score, and the registry of built-in ones.

An advisor maps a batch of advisor observations ``(B, obs_dim)`` to advised speeds
``(B,)`` [m/s], once per hold. ``NaN`` means "no advice" (used by :class:`NoAdvice`, the
``idm`` reference). Policies may keep state across the holds of an episode; the harness
calls :meth:`Advisor.reset` at the start of each batch of episodes.
"""

from __future__ import annotations

import inspect
from typing import Callable

import numpy as np

from carp_bench.scenarios import Scenario, get_scenario

__all__ = ["Advisor", "ConstantAdvice", "BestConstant", "NoAdvice", "NULL_POLICIES",
           "make_policy", "register_policy", "policy_names", "osl_speed",
           "best_constant_speed", "register_reference_policies", "policy_options"]

#: The nulls of every board (SPEC section 11): no advice, and the best constant advice for
#: the board's score. A board marks their rows; an advisor is worth something only where
#: it beats both.
NULL_POLICIES: tuple[str, ...] = ("idm", "best-constant")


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


class BestConstant(ConstantAdvice):
    """The ``best-constant`` null: the same speed at every hold, the one that scores best
    on the board's score (ego CF, mean over the hold lengths) among constant advice, found
    by ``carp-bench constant-sweep`` on the scenario's development protocol
    (:attr:`~carp_bench.scenarios.Scenario.best_constant_mps`)."""

    name = "best-constant"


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
    and hold length, with ``options`` (its factory's keyword arguments, e.g.
    ``speed_mps``). ``ValueError`` for an unknown name, and for an option the factory does
    not take (unless it takes ``**kwargs``): an option silently dropped would score
    another policy than the one asked for."""
    if name not in _POLICIES:
        raise ValueError(f"policy={name!r} is unknown; allowed: {policy_names()} (carp-bench "
                         "list prints them; in Python, carp_bench.load_builtin_policies() "
                         "registers the built-in ones)")
    factory = _POLICIES[name]
    allowed = policy_options(name)
    if allowed is not None and set(options) - set(allowed):
        unknown = sorted(set(options) - set(allowed))
        raise ValueError(f"options {unknown} are invalid for policy {name!r}; allowed: "
                         f"{list(allowed) or 'none'}")
    return factory(scenario=get_scenario(scenario), hold_steps=hold_steps, **options)


def policy_options(name: str) -> tuple[str, ...] | None:
    """The options the policy registered as ``name`` takes (its factory's keyword
    arguments besides ``scenario`` and ``hold_steps``), or None when its factory takes
    any (``**kwargs``)."""
    params = inspect.signature(_POLICIES[name]).parameters.values()
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    return tuple(p.name for p in params if p.name not in ("scenario", "hold_steps"))


def _scenario_speed(scenario: Scenario, speed_mps: float | None, field: str, what: str,
                    command: str) -> float:
    """``speed_mps`` if given, else the scenario's ``field`` [m/s]; ``ValueError`` naming
    the field and the command that finds it when neither is known."""
    if speed_mps is not None:
        speed = float(speed_mps)
        if not 0.0 <= speed <= scenario.max_advice_mps:  # (NaN too)
            raise ValueError(f"speed_mps={speed_mps!r} is invalid; allowed: a speed in [0, "
                             f"{scenario.max_advice_mps:g}] m/s ({scenario.id}'s advice range)")
        return speed
    value = getattr(scenario, field)
    if value is None:
        raise ValueError(f"no {what} is known for scenario {scenario.id!r} (its {field} is "
                         f"None); pass --speed (speed_mps=...), or find one with "
                         f"`carp-bench {command} --scenario {scenario.id}`")
    return float(value)


def osl_speed(scenario: Scenario, speed_mps: float | None = None) -> float:
    """``speed_mps`` if given, else the scenario's :attr:`~Scenario.osl_speed_mps` [m/s].

    Raises ``ValueError`` when neither is known.
    """
    return _scenario_speed(scenario, speed_mps, "osl_speed_mps", "OSL speed", "osl-sweep")


def best_constant_speed(scenario: Scenario, speed_mps: float | None = None) -> float:
    """``speed_mps`` if given, else the scenario's :attr:`~Scenario.best_constant_mps`
    [m/s] (the best constant advice for the board's score, from ``carp-bench
    constant-sweep``). Raises ``ValueError`` when neither is known."""
    return _scenario_speed(scenario, speed_mps, "best_constant_mps",
                           "best constant advice", "constant-sweep")


def _osl(scenario: Scenario, hold_steps: int, speed_mps: float | None = None) -> Advisor:
    return ConstantAdvice(osl_speed(scenario, speed_mps))


def _best_constant(scenario: Scenario, hold_steps: int,
                   speed_mps: float | None = None) -> Advisor:
    return BestConstant(best_constant_speed(scenario, speed_mps))


def register_reference_policies() -> None:
    """Register ``osl`` (constant advice at the scenario's OSL speed), ``best-constant``
    (constant advice at the scenario's best constant advice for the board's score) and
    ``idm`` (no advice). :func:`carp_bench.baselines.load_builtin_policies` calls this."""
    register_policy("osl", _osl)
    register_policy("best-constant", _best_constant)
    register_policy("idm", lambda scenario, hold_steps: NoAdvice())
