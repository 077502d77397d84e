"""Advisors for human trials, from the package's policy registry."""

from __future__ import annotations

import numpy as np

from carp_bench.baselines import load_builtin_policies
from carp_bench.policies import Advisor, make_policy, policy_names
from carp_bench.scenarios import get_scenario

__all__ = ["make_advisor", "check_policy_name", "dti_latents"]


def check_policy_name(name: str, parameter: str = "policy") -> str:
    """``name`` if it is a registered policy, else a ValueError naming the allowed ones."""
    load_builtin_policies()
    if name not in policy_names():
        raise ValueError(f"{parameter}={name!r} is unknown; allowed: {policy_names()}")
    return name


def make_advisor(name: str, scenario, hold_steps: int, parameter: str = "policy") -> Advisor:
    """The registered advisor ``name``; refuses advisors that need the driver's true traits."""
    check_policy_name(name, parameter)
    advisor = make_policy(name, get_scenario(scenario), hold_steps)
    if getattr(advisor, "observe_traits", False):
        allowed = [p for p in policy_names() if p != name]
        raise ValueError(f"{parameter}={name!r} observes the driver's true traits, which a human "
                         f"driver does not have; allowed: {allowed}")
    return advisor


def dti_latents(advisor: Advisor) -> np.ndarray | None:
    """The DTI latent means PeRP used for its last advice ``(latent dims,)``, else None.

    PeRP (:class:`carp_bench.baselines.ResidualAdvisor` with variant ``perp``) keeps a
    window of the last hold-boundary observations of *its* driver and the advice it gave
    (``observer.history``), and appends each DTI encoder's latent mean of that window to
    its observation; with a human driver these are the human's inferred traits. The
    encoders are re-applied to the same window (cheap: an 8-step LSTM).
    """
    observer = getattr(advisor, "observer", None)
    encoders = getattr(observer, "dti", None)
    if not encoders or observer.history is None:
        return None
    window = observer.history.buffer
    return np.concatenate([m.encode(window) for m in encoders], axis=1)[0]
