"""Protocol episodes for a policy under the leaderboard's per-call time budget.

The episodes run through the one runner, :func:`carp_bench.runner.run_episodes`, which
clips advice, records failures (a failing call fails its episodes with the reason, never
the run) and writes the records; this module adds the time budget: a policy call
(``reset`` or ``advise``) that takes longer than ``budget_s`` fails like one that raises.

The budget is enforced with ``SIGALRM`` where the runner is on a process's main thread
(local worker processes, Ray workers, the CLI), so a policy that hangs is cut off at the
budget; elsewhere the call is timed and failed afterwards. The alarm repeats every
:data:`ALARM_REPEAT_S` until the call ends: an exception raised by the first can be lost
(raised inside a garbage-collection callback, Python prints it as "ignored" and goes on;
a policy's bare ``except:`` swallows it), and the next one cuts the call off.
"""

from __future__ import annotations

import signal
import threading
import time
from typing import Sequence

from carp_bench.leaderboard.protocol import ProtocolEpisode
from carp_bench.runner import EpisodeSpec, PolicyCallFailed
from carp_bench.runner import run_episodes as _run
from carp_bench.scenarios import Scenario
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["run_episodes", "simulate_episode", "budgeted_call", "PolicyCallFailed",
           "ALARM_REPEAT_S"]

#: Seconds between the alarms after the first, at the budget, while a call goes on.
ALARM_REPEAT_S = 0.1


class _BudgetExceeded(BaseException):
    """Raised inside a policy call by the alarm (BaseException: ``except Exception`` in a
    policy does not swallow it)."""


def budgeted_call(budget_s: float):
    """A :data:`carp_bench.runner.PolicyCaller` that fails a call taking over ``budget_s``."""
    usable = hasattr(signal, "setitimer")

    def call(fn, args, what: str, hold: int):
        over = PolicyCallFailed(f"{what} exceeded the time budget of {budget_s:g} s per call", hold)
        start = time.perf_counter()
        try:
            if usable and threading.current_thread() is threading.main_thread():
                out = _with_alarm(fn, args, budget_s)
            else:
                out = fn(*args)
        except _BudgetExceeded:
            raise over from None
        except Exception as err:  # the policy's own error, whatever it is
            raise PolicyCallFailed(f"{what} raised {type(err).__name__}: {err}", hold) from None
        if time.perf_counter() - start > budget_s:
            raise over
        return out

    return call


def _with_alarm(fn, args, budget_s: float):
    """``fn(*args)`` with ``SIGALRM`` raising :class:`_BudgetExceeded` at ``budget_s`` and
    every :data:`ALARM_REPEAT_S` after, until it ends. One frame, no context manager: the
    first thing the ``finally`` does is disarm the handler, so no alarm raises once the
    call has ended, whichever way."""
    armed = [True]

    def _handler(signum, frame):
        if armed[0]:
            raise _BudgetExceeded()

    previous = signal.signal(signal.SIGALRM, _handler)
    signal.setitimer(signal.ITIMER_REAL, budget_s, ALARM_REPEAT_S)
    try:
        return fn(*args)
    finally:
        armed[0] = False
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _specs(episodes: Sequence[ProtocolEpisode]) -> list[EpisodeSpec]:
    return [EpisodeSpec(ep.index, ep.seed, ep.traits) for ep in episodes]


def run_episodes(policy, scenario: Scenario, hold_steps: int, episodes: Sequence[ProtocolEpisode],
                 budget_s: float, backend: str = DEFAULT_BACKEND) -> list[dict]:
    """One record per protocol episode, in order (:mod:`carp_bench.runner`'s schema);
    failures recorded, never raised. The episodes run side by side (at most the backend's
    ``max_batch_size`` at once)."""
    return _run(policy, scenario, hold_steps, _specs(episodes), backend=backend,
                call=budgeted_call(budget_s))


def simulate_episode(policy, scenario: Scenario, hold_steps: int, episode: ProtocolEpisode,
                     backend: str = DEFAULT_BACKEND, budget_s: float = 60.0) -> tuple[dict, dict]:
    """Re-run one episode alone with the trajectory recorded: ``(record, trajectory)``;
    :class:`PolicyCallFailed` if the episode failed."""
    trajectories: list = []
    record = _run(policy, scenario, hold_steps, _specs([episode]), backend=backend,
                  call=budgeted_call(budget_s), trajectories=trajectories)[0]
    if record["status"] != "ok":
        raise PolicyCallFailed(record["reason"], record["failed_at_hold"])
    return record, trajectories[0]
