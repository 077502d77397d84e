"""Run one batch of protocol episodes for a policy, failing episodes, not the run.

A policy call (``reset`` or ``advise``) that raises, returns the wrong shape or exceeds
the per-call time budget fails the whole batch call; the batch is then run again one
episode at a time, so only the episodes whose calls fail are failed (with the reason),
and the others are scored. A row of NaN or infinity fails that episode alone (unless the
policy declares ``nan_means_no_advice``, as the ``idm`` reference does). Finite advice
outside ``[0, max_advice]`` is clipped, as the environment specifies.

The time budget is enforced with ``SIGALRM`` where the runner is on a process's main
thread (local worker processes, Ray workers, the CLI), so a policy that hangs is cut off
at the budget; elsewhere the call is timed and failed afterwards.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from typing import Sequence

import numpy as np

from carp_bench.envs.gym_env import RingAdvisorVectorEnv
from carp_bench.leaderboard.protocol import ProtocolEpisode
from carp_bench.runner import allows_no_advice
from carp_bench.scenarios import Scenario
from carp_bench.world import SimulationError, backend_class

__all__ = ["run_episodes", "PolicyCallFailed"]

_REASON_CHARS = 300


class PolicyCallFailed(Exception):
    """A policy call failed; ``reason`` says how, ``hold`` at which hold (0-based)."""

    def __init__(self, reason: str, hold: int) -> None:
        super().__init__(reason)
        self.reason = reason[:_REASON_CHARS]
        self.hold = hold


class _BudgetExceeded(BaseException):
    """Raised inside a policy call by the alarm (BaseException: ``except Exception`` in a
    policy does not swallow it)."""


@contextlib.contextmanager
def _alarm(budget_s: float):
    usable = (hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread())
    if not usable:
        yield
        return

    def _handler(signum, frame):
        raise _BudgetExceeded()

    previous = signal.signal(signal.SIGALRM, _handler)
    signal.setitimer(signal.ITIMER_REAL, budget_s)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _call(fn, args, budget_s: float, what: str, hold: int):
    start = time.perf_counter()
    try:
        with _alarm(budget_s):
            out = fn(*args)
    except _BudgetExceeded:
        raise PolicyCallFailed(f"{what} exceeded the time budget of {budget_s:g} s per call",
                               hold) from None
    except Exception as err:  # the policy's own error, whatever it is
        raise PolicyCallFailed(f"{what} raised {type(err).__name__}: {err}", hold) from None
    if time.perf_counter() - start > budget_s:
        raise PolicyCallFailed(f"{what} exceeded the time budget of {budget_s:g} s per call", hold)
    return out


def _record_base(ep: ProtocolEpisode, hold_steps: int) -> dict:
    return {"hold_steps": hold_steps, "episode": ep.index, "seed": ep.seed,
            "traits": {"reaction_time_s": ep.reaction_time_s, "offset_mps": ep.offset_mps}}


def _ok_record(ep: ProtocolEpisode, hold_steps: int, metrics: dict) -> dict:
    rec = _record_base(ep, hold_steps)
    for key, value in metrics.items():
        if key not in ("traits", "seed"):
            rec[key] = value
    rec["status"] = "ok"
    return rec


def _failed_record(ep: ProtocolEpisode, hold_steps: int, reason: str, hold: int) -> dict:
    rec = _record_base(ep, hold_steps)
    rec.update(status="failed", reason=reason[:_REASON_CHARS], failed_at_hold=int(hold))
    return rec


def _run_batch(policy, scenario: Scenario, hold_steps: int, episodes: Sequence[ProtocolEpisode],
               budget_s: float, backend: str, record: bool = False):
    """All episodes of the batch; raises PolicyCallFailed if a whole call fails."""
    n = len(episodes)
    env = RingAdvisorVectorEnv(num_envs=n, scenario=scenario, hold_steps=hold_steps,
                               backend=backend, observe_traits=bool(getattr(policy, "observe_traits", False)),
                               advice_levels=None, record=record)
    try:
        obs, _ = env.reset(seed=[e.seed for e in episodes],
                           options={"ring_traits": [e.traits for e in episodes]})
        if callable(getattr(policy, "reset", None)):
            _call(policy.reset, (n,), budget_s, "reset()", 0)
        nan_ok = allows_no_advice(policy)
        failed: dict[int, tuple[str, int]] = {}
        done = np.zeros(n, dtype=bool)
        metrics: list[dict | None] = [None] * n
        trajectory = None
        hold = 0
        while not done.all():
            out = _call(policy.advise, (obs,), budget_s, "advise()", hold)
            try:
                advice = np.asarray(out, dtype=float)
            except (TypeError, ValueError):
                raise PolicyCallFailed(f"advise() returned {type(out).__name__}, not numbers; "
                                       f"allowed: an array of {n} speeds [m/s]", hold) from None
            if advice.shape not in ((n,), (n, 1)):
                raise PolicyCallFailed(f"advise() returned shape {np.shape(out)} for {n} "
                                       f"observations; allowed: ({n},) or ({n}, 1)", hold)
            advice = advice.reshape(n).copy()
            bad = ~np.isfinite(advice)
            if nan_ok:
                bad &= ~np.isnan(advice)
            for b in np.flatnonzero(bad & ~done):
                if b not in failed:
                    failed[int(b)] = (f"advise() returned {float(advice[b])!r}; allowed: a finite "
                                      f"speed [m/s]", hold)
            for b in failed:
                advice[b] = np.nan  # the failed episode runs on without advice, unscored
            finite = np.isfinite(advice)
            advice[finite] = np.clip(advice[finite], 0.0, scenario.max_advice_mps)
            obs, _, terminated, truncated, _ = env.advise(advice)
            ended = (terminated | truncated) & ~done
            for b in np.flatnonzero(ended):
                metrics[b] = env.core.episode_metrics(int(b))[0]
                if record and trajectory is None:
                    trajectory = env.core.trajectory(int(b))
            done |= ended
            hold += 1
        records = [(_failed_record(ep, hold_steps, *failed[b]) if b in failed
                    else _ok_record(ep, hold_steps, metrics[b])) for b, ep in enumerate(episodes)]
        return (records, trajectory) if record else records
    finally:
        env.close()


def run_episodes(policy, scenario: Scenario, hold_steps: int, episodes: Sequence[ProtocolEpisode],
                 budget_s: float, backend: str = "numpy") -> list[dict]:
    """One record per episode, in order; failures recorded, never raised.

    A failing policy call, or the simulator failing (:class:`SimulationError`, e.g. SUMO
    teleporting a vehicle), fails the batch; its episodes are then run one by one so that
    only those that fail are recorded as failed, with the reason. A backend with a
    ``max_batch_size`` (libsumo: one simulation per process) gets the episodes in chunks
    of at most that many.
    """
    limit = backend_class(backend).max_batch_size
    if limit is not None and len(episodes) > limit:
        return [r for i in range(0, len(episodes), limit)
                for r in run_episodes(policy, scenario, hold_steps, episodes[i:i + limit],
                                      budget_s, backend)]
    try:
        return _run_batch(policy, scenario, hold_steps, episodes, budget_s, backend)
    except (PolicyCallFailed, SimulationError) as whole:
        if len(episodes) == 1:
            return [_failed_record(episodes[0], hold_steps, *_reason(whole))]
    records = []
    for ep in episodes:  # isolate the episodes whose calls fail
        try:
            records += _run_batch(policy, scenario, hold_steps, [ep], budget_s, backend)
        except (PolicyCallFailed, SimulationError) as err:
            records.append(_failed_record(ep, hold_steps, *_reason(err)))
    return records


def _reason(err: Exception) -> tuple[str, int]:
    if isinstance(err, PolicyCallFailed):
        return err.reason, err.hold
    return f"simulator failed: {err}", -1


def simulate_episode(policy, scenario: Scenario, hold_steps: int, episode: ProtocolEpisode,
                     backend: str = "numpy", budget_s: float = 60.0) -> tuple[dict, dict]:
    """Re-run one episode alone with the trajectory recorded: ``(record, trajectory)``."""
    records, trajectory = _run_batch(policy, scenario, hold_steps, [episode], budget_s, backend,
                                     record=True)
    return records[0], trajectory
