"""One episode runner for every harness, and one record per episode.

:func:`run_episodes` runs episodes of one scenario and hold length in batches of rings on
one :class:`~carp_bench.envs.core.RingCore`, an advisor policy advising every advised
vehicle at every hold. ``carp-bench evaluate``, the leaderboard, the penetration sweep
and the DTI data generation all call it, so advice reaches the drivers, failures are
handled and episodes are recorded in one way.

The policy contract. At each hold the policy gets the observations of all ``B x k``
advised vehicles of the batch as one ``float32`` array ``(B k, obs_dim)`` (the true
traits appended when ``policy.observe_traits``, then the last hold's per-step history
when ``policy.observe_history``: :meth:`~carp_bench.envs.core.RingCore.observation`) and
returns one advised speed each [m/s],
shape ``(B k,)`` or ``(B k, 1)``. Finite advice is clipped to ``[0, max_advice]`` (SPEC
section 3). ``NaN`` means "no advice" for a policy that declares
``nan_means_no_advice`` (the ``idm`` reference); otherwise a non-finite speed fails that
episode alone (it runs on without advice, unscored).

Failures. A policy call that raises, returns something that is not numbers or has the
wrong shape (:class:`PolicyCallFailed`), or the simulator failing
(:class:`~carp_bench.world.SimulationError`, e.g. SUMO teleporting a vehicle), fails every
episode the call covered: all the episodes of the batch, each recorded as ``"failed"``
with the reason and the hold. The batch is not run again: a failure that would not recur
(a transient error, a policy that fails one call in many) is recorded, never hidden, and
a failing batch costs no more time than a clean one. Nothing is raised to the caller.

The record of an episode (a dict; JSON-ready):

* ``episode`` (its index in the run), ``seed``, ``hold_steps``, ``traits`` (the first
  advised vehicle's ``{"reaction_time_s", "offset_mps"}``, the two traits that vary
  between drivers), ``status`` (``"ok"`` or ``"failed"``);
* ``"ok"``: the metrics of :mod:`carp_bench.scoring` for the first advised vehicle
  (``cf``, ``mu``, ``sigma``, ..., ``collided``, ``steps``, ``vehicle_index``) and the
  all-vehicle ones (``system_*``); with ``k > 1`` advised vehicles also ``advised``: one
  dict of ego metrics and traits per advised vehicle;
* ``"failed"``: ``reason`` (at most 300 characters) and ``failed_at_hold`` (0-based; -1
  when the simulator failed).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from carp_bench.behaviour.driver import DriverTraits
from carp_bench.envs.core import RingCore
from carp_bench.scenarios import Scenario, get_scenario
from carp_bench.world import DEFAULT_BACKEND, SimulationError

__all__ = ["EpisodeSpec", "run_episodes", "PolicyCallFailed", "direct_call",
           "allows_no_advice", "REASON_CHARS"]

#: Failure reasons are cut to this many characters.
REASON_CHARS = 300


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run: its index in the run, its seed, and its drivers' traits
    (``None``: sampled from the seed; one :class:`DriverTraits` for every advised vehicle;
    or one per advised vehicle)."""

    index: int
    seed: int
    traits: DriverTraits | Sequence[DriverTraits] | None = None


class PolicyCallFailed(Exception):
    """A policy call failed; ``reason`` says how, ``hold`` at which hold (0-based)."""

    def __init__(self, reason: str, hold: int) -> None:
        super().__init__(reason)
        self.reason = reason[:REASON_CHARS]
        self.hold = hold


#: How the runner calls the policy: ``call(fn, args, what, hold)`` returns ``fn(*args)`` or
#: raises :class:`PolicyCallFailed`. The leaderboard passes one that enforces its budget.
PolicyCaller = Callable[[Callable, tuple, str, int], object]


def direct_call(fn: Callable, args: tuple, what: str, hold: int):
    """Call the policy; any exception it raises becomes :class:`PolicyCallFailed`."""
    try:
        return fn(*args)
    except Exception as err:  # the policy's own error, whatever it is
        raise PolicyCallFailed(f"{what} raised {type(err).__name__}: {err}", hold) from None


def allows_no_advice(policy) -> bool:
    """Whether NaN from ``policy`` means "no advice" (the ``idm`` reference), not a failure."""
    return bool(getattr(policy, "nan_means_no_advice", False))


def run_episodes(policy, scenario: str | Scenario, hold_steps: int,
                 episodes: Sequence[EpisodeSpec], *, num_advised: int | None = None,
                 placement: str = "even", backend: str = DEFAULT_BACKEND,
                 batch_size: int | None = None, call: PolicyCaller = direct_call,
                 on_hold: Callable[[int], None] | None = None,
                 trajectories: list | None = None) -> list[dict]:
    """One record per episode, in the order of ``episodes``; failures are recorded, never
    raised (see the module docstring).

    ``batch_size`` caps the rings simulated side by side (default: all the episodes, at
    most the backend's ``max_batch_size``); ``on_hold(n)`` is called after every hold with
    the number of rings that advanced; given a list, ``trajectories`` gets each episode's
    recorded trajectory (:meth:`RingCore.trajectory`; ``None`` for a failed one).
    ``num_advised``: advised vehicles per episode (default: the scenario's
    :attr:`~carp_bench.scenarios.Scenario.num_advised`).
    """
    scenario = get_scenario(scenario)
    if num_advised is None:
        num_advised = scenario.num_advised
    limit = _max_batch_size(backend)
    size = len(episodes) if batch_size is None else batch_size
    size = max(1, min(size, limit) if limit is not None else size)
    records: list[dict] = []
    for start in range(0, len(episodes), size):
        batch = list(episodes[start:start + size])
        records += _run_batch_or_fail(policy, scenario, hold_steps, batch, num_advised, placement,
                                 backend, call, on_hold, trajectories)
    return records


def _max_batch_size(backend: str) -> int | None:
    from carp_bench.world import backend_class

    return backend_class(backend).max_batch_size


def _run_batch_or_fail(policy, scenario, hold_steps, batch, num_advised, placement, backend,
                  call, on_hold, trajectories) -> list[dict]:
    """The batch; when a whole call fails, every episode of the batch as failed (the call
    covered them all), with the reason."""
    try:
        return _run_batch(policy, scenario, hold_steps, batch, num_advised, placement, backend,
                          call, on_hold, trajectories)
    except (PolicyCallFailed, SimulationError) as err:
        _no_trajectories(trajectories, len(batch))
        return [_failed_record(ep, hold_steps, *_reason(err), _sampled(err, b))
                for b, ep in enumerate(batch)]


def _no_trajectories(trajectories: list | None, n: int) -> None:
    if trajectories is not None:
        trajectories += [None] * n


def _sampled(err: Exception, b: int):
    """The traits the failed batch's ring ``b`` had (sampled from its seed), if known."""
    traits = getattr(err, "ring_traits", None)
    return traits[b] if traits and b < len(traits) else None


def _run_batch(policy, scenario: Scenario, hold_steps: int, episodes: list[EpisodeSpec],
               num_advised: int, placement: str, backend: str, call: PolicyCaller,
               on_hold, trajectories) -> list[dict]:
    """Every episode of the batch; raises PolicyCallFailed / SimulationError if a whole
    call fails."""
    B, k = len(episodes), num_advised
    n = B * k
    core = RingCore(scenario, batch_size=B, num_advised=k, hold_steps=hold_steps,
                    placement=placement, backend=backend, record=trajectories is not None,
                    observe_history=bool(getattr(policy, "observe_history", False)))
    try:
        core.reset(np.arange(B), [ep.seed for ep in episodes],
                   ring_traits=[ep.traits for ep in episodes])
        observe_traits = bool(getattr(policy, "observe_traits", False))
        if callable(getattr(policy, "reset", None)):
            call(policy.reset, (n,), "reset()", 0)
        nan_ok = allows_no_advice(policy)
        failed: dict[int, tuple[str, int]] = {}
        high = scenario.max_advice_mps
        hold = 0
        while not core.done.all():
            obs = core.observation(observe_traits)
            out = call(policy.advise, (obs.reshape(n, -1).astype(np.float32),), "advise()", hold)
            advice = _as_advice(out, n, hold)
            bad = ~np.isfinite(advice)
            if nan_ok:
                bad &= ~np.isnan(advice)
            per_ring = bad.reshape(B, k).any(axis=1) & ~core.done
            for b in np.flatnonzero(per_ring):
                if b not in failed:
                    value = float(advice.reshape(B, k)[b][bad.reshape(B, k)[b]][0])
                    failed[int(b)] = (f"advise() returned {value!r}; allowed: a finite "
                                      "speed [m/s]", hold)
            advice = advice.reshape(B, k)
            for b in failed:
                advice[b] = np.nan  # a failed episode runs on without advice, unscored
            finite = np.isfinite(advice)
            advice[finite] = np.clip(advice[finite], 0.0, high)
            active = ~core.done
            core.run_hold(advice, active)
            if on_hold is not None:
                on_hold(int(active.sum()))
            hold += 1
        if trajectories is not None:
            trajectories += [None if b in failed else core.trajectory(b) for b in range(B)]
        return [_failed_record(ep, hold_steps, *failed[b], core.traits[b][0]) if b in failed
                else _ok_record(ep, hold_steps, core.episode_metrics(b))
                for b, ep in enumerate(episodes)]
    except (PolicyCallFailed, SimulationError) as err:
        # the traits sampled for each ring, for the failed records
        err.ring_traits = [ring[0] for ring in getattr(core, "traits", None) or []]
        raise
    finally:
        core.close()


def _as_advice(out, n: int, hold: int) -> np.ndarray:
    try:
        advice = np.asarray(out, dtype=float)
    except (TypeError, ValueError):
        raise PolicyCallFailed(f"advise() returned {type(out).__name__}, not numbers; "
                               f"allowed: an array of {n} speeds [m/s]", hold) from None
    if advice.shape not in ((n,), (n, 1)):
        raise PolicyCallFailed(f"advise() returned shape {np.shape(out)} for {n} "
                               f"observations; allowed: ({n},) or ({n}, 1)", hold)
    return advice.reshape(n).copy()


_RECORDED_TRAITS = ("reaction_time_s", "offset_mps")
_PER_EPISODE = ("seed", "steps", "collided")


def _traits(traits) -> dict | None:
    """The recorded traits of the first advised vehicle: ``{"reaction_time_s", "offset_mps"}``."""
    if traits is None:
        return None
    if not isinstance(traits, (DriverTraits, dict)):
        traits = traits[0]
    if isinstance(traits, DriverTraits):
        traits = traits.as_dict()
    return {key: traits[key] for key in _RECORDED_TRAITS}


def _record_base(ep: EpisodeSpec, hold_steps: int, traits) -> dict:
    return {"hold_steps": hold_steps, "episode": ep.index, "seed": int(ep.seed),
            "traits": _traits(traits)}


def _ok_record(ep: EpisodeSpec, hold_steps: int, egos: list[dict]) -> dict:
    first = egos[0]
    rec = _record_base(ep, hold_steps, first["traits"])
    rec.update((key, value) for key, value in first.items() if key not in ("traits", "seed"))
    if len(egos) > 1:
        rec["advised"] = [{**{key: value for key, value in e.items()
                              if not key.startswith("system_") and key not in _PER_EPISODE},
                           "traits": _traits(e["traits"])} for e in egos]
    rec["status"] = "ok"
    return rec


def _failed_record(ep: EpisodeSpec, hold_steps: int, reason: str, hold: int,
                   traits=None) -> dict:
    rec = _record_base(ep, hold_steps, ep.traits if ep.traits is not None else traits)
    rec.update(status="failed", reason=reason[:REASON_CHARS], failed_at_hold=int(hold))
    return rec


def _reason(err: Exception) -> tuple[str, int]:
    if isinstance(err, PolicyCallFailed):
        return err.reason, err.hold
    return f"simulator failed: {err}", -1
