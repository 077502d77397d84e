"""One trial: a human (or a scripted participant) drives the advised vehicle in real time.

The human is the driver agent ``driver_0`` of the PettingZoo env
(``carp_bench.parallel_env(scenario, hold_steps, advice_levels=None)``); an advisor from
the policy registry is ``advisor_0``. The loop runs one simulation step per tick of the
scenario's step (0.1 s on carp/Ring-v0):

1. at a hold boundary after the warm-up, the advisor's next advice is computed in a
   worker thread from the advisor's observation; the loop waits at most
   ``advice_budget_s`` for it and otherwise keeps the advice in force (logged as
   ``late``; a still-running advisor is ``busy``), so it never blocks on the advisor;
2. the participant sees the last frame and presses pedals (key events, joystick axes);
3. :class:`~carp_bench.human.input.PedalMap` turns the pedals into the driver action (a
   commanded speed) and the env steps, applying the safety rule to it;
4. the new state is logged and drawn; the loop sleeps until the next tick.

Timeline: the env's own warm-up (the released queue forming stop-and-go waves, ego on
IDM) runs inside ``reset``; then the participant drives ``warmup_s`` without advice
(rounded up to a hold boundary, as in the paper: "the warm-up is visible"), then
``trial_s`` with advice. The PettingZoo view has no "no advice" advisor action (the
Gymnasium view's NaN), so steps without any advice in force step the env's engine
(``env.core.step``) directly: the same simulation step and the same safety rule, with no
advice recorded.

The trial's metrics (CF, mu, sigma, advice smoothness, system speed) are over the advised
part; :func:`metrics_from_log` recomputes them from a saved log, and the env's own
figures over its whole horizon are kept as ``env_metrics`` for a cross-check.
"""

from __future__ import annotations

import json
import math
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor, TimeoutError as FutureTimeout
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from carp_bench.human.input import PedalMap, Pedals, SeenState
from carp_bench.human.policies import dti_latents
from carp_bench.scenarios import DEFAULT_SCENARIO, Scenario, get_scenario
from carp_bench.scoring import ego_metrics

__all__ = ["TrialConfig", "TrialLog", "TrialAborted", "StepClock", "AdviceWorker", "run_trial",
           "metrics_from_log", "realtime_stats", "HOLD_STATUSES"]

#: Per-hold advice status: new advice in time, none (warm-up, or a policy without advice),
#: late (not ready within the budget: previous advice kept), busy (still computing the
#: previous hold's: previous advice kept).
HOLD_STATUSES = ("ok", "none", "late", "busy")
_PHASE_WARMUP, _PHASE_ADVICE = 0, 1


class TrialAborted(RuntimeError):
    """The participant quit (Esc or the window's close button)."""


@dataclass(frozen=True)
class TrialConfig:
    """One trial's settings."""

    policy: str  # a registered policy name
    hold_steps: int  # delta [steps]
    scenario: str = DEFAULT_SCENARIO
    trial_s: float = 300.0  # advised driving [s] (the paper: at most 5 minutes)
    warmup_s: float = 30.0  # visible driving without advice before it [s]
    seed: int = 0  # episode seed of the env
    advice_budget_s: float = 0.03  # longest wait for advice at a hold boundary [s, wall]
    speedup: float = 1.0  # 1: real time; >1 faster; math.inf: as fast as possible (tests)
    band_halfwidth_mps: float = 1.0  # the speedometer's green band: advice +- this [m/s]
    units: str = "mph"
    label: str = "advice"  # what the window calls the advised phase ("advice", "practice")

    def __post_init__(self) -> None:
        for name in ("trial_s", "warmup_s", "advice_budget_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} is invalid; allowed: a number of seconds >= 0")
        if self.trial_s <= 0:
            raise ValueError(f"trial_s={self.trial_s!r} is invalid; allowed: seconds > 0")
        if (isinstance(self.hold_steps, bool) or not isinstance(self.hold_steps, int)
                or self.hold_steps < 1):
            raise ValueError(f"hold_steps={self.hold_steps!r} is invalid; allowed: an int >= 1 "
                             f"(the paper's: {list(self.base_scenario.hold_steps_allowed)})")
        if not (isinstance(self.speedup, (int, float)) and self.speedup > 0):
            raise ValueError(f"speedup={self.speedup!r} is invalid; allowed: a number > 0 or inf")
        steps = self.env_scenario.horizon_steps
        if self.hold_steps > steps:  # (the env would refuse it only once the trial starts)
            raise ValueError(f"hold_steps={self.hold_steps} does not fit the trial: warmup_s="
                             f"{self.warmup_s:g} and trial_s={self.trial_s:g} make "
                             f"{steps} steps of {self.base_scenario.step_s:g} s; allowed: "
                             f"a hold of at most {steps} steps, or a longer trial or warm-up")

    @property
    def base_scenario(self) -> Scenario:
        return get_scenario(self.scenario)

    @property
    def warmup_steps(self) -> int:
        """Visible warm-up [steps], rounded up to a hold boundary."""
        sc = self.base_scenario
        raw = int(math.ceil(self.warmup_s / sc.step_s - 1e-9))
        return int(math.ceil(raw / self.hold_steps)) * self.hold_steps

    @property
    def trial_steps(self) -> int:
        return int(math.ceil(self.trial_s / self.base_scenario.step_s - 1e-9))

    @property
    def env_scenario(self) -> Scenario:
        """The scenario the env runs: the base one with a horizon of warm-up + trial."""
        return self.base_scenario.replace(horizon_steps=self.warmup_steps + self.trial_steps)


class StepClock:
    """Ticks of ``step_s / speedup`` wall seconds; ``speedup=inf`` never sleeps."""

    def __init__(self, step_s: float, speedup: float = 1.0) -> None:
        self.period_s = 0.0 if math.isinf(speedup) else step_s / speedup
        self._t0 = 0.0

    def start(self) -> None:
        self._t0 = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self._t0

    def wait_for(self, tick: int) -> float:
        """Sleep until tick ``tick`` is due; its lateness [s] (0 when on time)."""
        if self.period_s == 0.0:
            return 0.0
        due = tick * self.period_s
        now = self.elapsed()
        if now < due:
            time.sleep(due - now)
            # sleep() may wake a little early; spin the rest (well under a millisecond)
            while self.elapsed() < due:
                pass
            return 0.0
        return now - due


class AdviceWorker:
    """Runs the advisor in one worker thread; :meth:`request` waits a bounded time."""

    def __init__(self, advisor, budget_s: float) -> None:
        self.advisor = advisor
        self.budget_s = float(budget_s)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="carp-advisor")
        self._pending = None

    def _compute(self, obs: np.ndarray):
        t0 = time.perf_counter()
        advice = float(np.asarray(self.advisor.advise(obs[None, :])).reshape(-1)[0])
        latents = dti_latents(self.advisor)
        return advice, latents, time.perf_counter() - t0

    def request(self, obs: np.ndarray):
        """``(advice or None, status, latents or None, compute_s)`` for this hold."""
        if self._pending is not None and not self._pending.done():
            return None, "busy", None, math.nan
        self._pending = self._pool.submit(self._compute, np.asarray(obs, dtype=np.float32))
        try:
            advice, latents, compute_s = self._pending.result(timeout=self.budget_s)
        except FutureTimeout:
            return None, "late", None, math.nan
        if math.isnan(advice):
            return None, "none", latents, compute_s
        return advice, "ok", latents, compute_s

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


@dataclass
class TrialLog:
    """A trial's full trajectory; every array is indexed by simulation step.

    ``positions_m`` / ``speeds_mps`` ``(S + 1, N)``: the state before step 0 and after every
    step; per step ``(S,)``: ``wall_s`` (start of the step since the trial started),
    ``lateness_s``, ``phase`` (0 warm-up, 1 advice), ``advice_mps`` (shown; NaN none),
    ``throttle``, ``brake``, ``command_mps`` (the driver action); per hold ``(H,)``:
    ``hold_advice_mps``, ``hold_status``, ``hold_compute_s``, ``latents`` ``(H, d)``.
    """

    meta: dict
    positions_m: np.ndarray
    speeds_mps: np.ndarray
    wall_s: np.ndarray
    lateness_s: np.ndarray
    phase: np.ndarray
    advice_mps: np.ndarray
    throttle: np.ndarray
    brake: np.ndarray
    command_mps: np.ndarray
    hold_advice_mps: np.ndarray
    hold_status: np.ndarray
    hold_compute_s: np.ndarray
    latents: np.ndarray
    metrics: dict = field(default_factory=dict)
    env_metrics: dict = field(default_factory=dict)

    ARRAYS = ("positions_m", "speeds_mps", "wall_s", "lateness_s", "phase", "advice_mps",
              "throttle", "brake", "command_mps", "hold_advice_mps", "hold_status",
              "hold_compute_s", "latents")

    @property
    def steps_done(self) -> int:
        return int(self.meta.get("steps_done", len(self.wall_s)))

    def save(self, path: str | Path) -> Path:
        """Write the log as one ``.npz`` (arrays plus the JSON of meta and metrics)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = json.dumps({"meta": self.meta, "metrics": self.metrics,
                             "env_metrics": self.env_metrics})
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, header=np.array(header),
                            **{k: getattr(self, k) for k in self.ARRAYS})
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TrialLog":
        """The log saved at ``path``; ``ValueError`` naming the file when it is not one
        (damaged, truncated, another file), never numpy's advice to unpickle it."""
        try:
            with np.load(path, allow_pickle=False) as f:
                header = json.loads(str(f["header"]))
                arrays = {k: f[k] for k in cls.ARRAYS}
            return cls(meta=header["meta"], metrics=header["metrics"],
                       env_metrics=header["env_metrics"], **arrays)
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as err:
            why = ("not a .npz archive" if "pickle" in str(err)  # numpy's guess for any
                   else f"{type(err).__name__}: {str(err)[:80]}")  # other bytes
            raise ValueError(f"{path} is not a readable trial log ({why}); allowed: a .npz "
                             "that carp-bench drive or study run wrote") from None


def metrics_from_log(log: TrialLog) -> dict:
    """The trial's metrics, from its log alone: ego CF / mu / sigma / advice smoothness and
    the all-vehicle mean speed over the advised steps."""
    ego = int(log.meta["ego_index"])
    done = log.steps_done
    advised = np.flatnonzero(log.phase[:done] == _PHASE_ADVICE)
    if advised.size == 0:
        raise ValueError("the log has no advised steps; allowed: a log of a trial that "
                         "reached its advice phase")
    after = log.speeds_mps[advised + 1]  # the state after each advised step
    first_hold = int(log.meta["warmup_steps"]) // int(log.meta["hold_steps"])
    m = ego_metrics(after[:, ego], log.hold_advice_mps[first_hold:])
    m["system_mean_speed_mps"] = float(after.mean())
    m["advised_steps"] = int(advised.size)
    m["late_holds"] = int(np.isin(log.hold_status, ("late", "busy")).sum())
    return m


def horizon_metrics_from_log(log: TrialLog) -> dict:
    """The env's episode figures (whole horizon, visible warm-up included), from the log."""
    ego = int(log.meta["ego_index"])
    done = log.steps_done
    after = log.speeds_mps[1:done + 1]
    m = ego_metrics(after[:, ego], log.hold_advice_mps)
    m["system_mean_speed_mps"] = float(after.mean())
    return m


def realtime_stats(log: TrialLog) -> dict:
    """How well the loop held its tick: period, lateness, late fraction."""
    done = log.steps_done
    wall = log.wall_s[:done]
    late = log.lateness_s[:done]
    period = np.diff(wall) if done > 1 else np.zeros(1)
    return {"steps": done, "wall_s": float(wall[-1] - wall[0]) if done else 0.0,
            "mean_period_s": float(period.mean()), "std_period_s": float(period.std()),
            "max_period_s": float(period.max()),
            "p99_lateness_s": float(np.quantile(late, 0.99)) if done else 0.0,
            "max_lateness_s": float(late.max()) if done else 0.0,
            "late_over_10ms": int((late > 0.010).sum()),
            "late_holds": int(np.isin(log.hold_status, ("late", "busy")).sum())}


def _pygame_events():
    import pygame

    if not pygame.display.get_init():
        return []
    return pygame.event.get()


def _check_quit(events) -> None:
    import pygame

    for e in events:
        if e.type == pygame.QUIT or (e.type == pygame.KEYDOWN and e.key == pygame.K_ESCAPE):
            raise TrialAborted("the participant quit the trial")


def run_trial(config: TrialConfig, advisor, device, *, participant=None, surface=None,
              view=None, pedal_map: PedalMap = PedalMap(), on_step=None) -> TrialLog:
    """Run one trial and return its log (metrics filled in).

    ``device`` gives pedals (``poll(events) -> Pedals``); ``participant`` (a
    :class:`~carp_bench.human.input.ScriptedParticipant`) posts key events the device
    reads; ``surface`` and ``view`` draw each frame (None: nothing drawn). On
    :class:`TrialAborted` the partial log is on the exception (``err.log``).
    """
    import carp_bench

    sc = config.env_scenario
    delta, W, S = config.hold_steps, config.warmup_steps, config.env_scenario.horizon_steps
    env = carp_bench.parallel_env(scenario=sc, hold_steps=delta, advice_levels=None)
    env.reset(seed=config.seed)
    advisor.reset(1)
    core = env.core
    ego = int(core.ego_idx[0, 0])
    N, H = sc.num_vehicles, int(math.ceil(S / delta))
    probe = dti_latents(advisor)  # None unless the advisor infers driver traits (PeRP)
    latent_dim = 0 if probe is None else len(probe)
    log = TrialLog(
        meta={"config": asdict(config), "scenario_horizon_steps": S, "warmup_steps": W,
              "hold_steps": delta, "trial_steps": config.trial_steps, "ego_index": ego,
              "step_s": sc.step_s, "num_vehicles": N, "ring_length_m": sc.ring_length_m,
              "advisor": advisor.describe(), "latent_names": _latent_names(latent_dim),
              "pedal_map": asdict(pedal_map), "steps_done": 0, "complete": False,
              "started_unix_s": time.time()},
        positions_m=np.zeros((S + 1, N), np.float32), speeds_mps=np.zeros((S + 1, N), np.float32),
        wall_s=np.zeros(S), lateness_s=np.zeros(S), phase=np.zeros(S, np.int8),
        advice_mps=np.full(S, np.nan), throttle=np.zeros(S), brake=np.zeros(S),
        command_mps=np.zeros(S), hold_advice_mps=np.full(H, np.nan),
        hold_status=np.full(H, "none", dtype="<U4"), hold_compute_s=np.full(H, np.nan),
        latents=np.full((H, latent_dim), np.nan))
    positions, speeds = env.state()
    log.positions_m[0], log.speeds_mps[0] = positions, speeds
    worker = AdviceWorker(advisor, config.advice_budget_s)
    clock = StepClock(sc.step_s, config.speedup)
    advice: float | None = None  # in force this step
    shown: float | None = None  # on the last frame drawn
    speed = float(speeds[ego])
    try:
        clock.start()
        for t in range(S):
            log.lateness_s[t] = clock.wait_for(t)
            log.wall_s[t] = clock.elapsed()
            if t >= W and t % delta == 0:
                hold = t // delta
                new, status, latents, compute_s = worker.request(core.advisor_obs()[0, 0])
                if status in ("ok", "none"):
                    # clipped to [0, A_max] as SPEC section 3 and `evaluate` do; float32 is
                    # what the env's Box action holds, so the log equals the env's advice
                    advice = None if new is None else float(np.float32(
                        min(max(new, 0.0), sc.max_advice_mps)))
                log.hold_status[hold] = status
                log.hold_compute_s[hold] = compute_s
                log.hold_advice_mps[hold] = math.nan if advice is None else advice
                if latents is not None and latent_dim:
                    log.latents[hold] = latents
            log.phase[t] = _PHASE_ADVICE if t >= W else _PHASE_WARMUP
            if advice is not None:
                log.advice_mps[t] = advice
            if participant is not None:  # it reacts to the last frame drawn
                _post(participant.act(SeenState(t * sc.step_s, speed, _gap(positions, ego, sc),
                                                shown)))
            events = _pygame_events()
            _check_quit(events)
            pedals: Pedals = device.poll(events)
            command = float(np.float32(pedal_map.command_mps(pedals, speed, sc)))
            log.throttle[t], log.brake[t], log.command_mps[t] = pedals.throttle, pedals.brake, command
            if advice is None:
                core.step(np.array([[command]]))
            else:
                env.step({"advisor_0": np.array([advice], np.float32),
                          "driver_0": np.array([command], np.float32)})
            positions, speeds = env.state()
            log.positions_m[t + 1], log.speeds_mps[t + 1] = positions, speeds
            log.meta["steps_done"] = t + 1
            speed = float(speeds[ego])
            if view is not None and surface is not None:
                import pygame

                view.draw(surface, _frame(config, log, t, positions, speeds, ego, advice, S))
                pygame.display.flip()
            shown = advice
            if on_step is not None:
                on_step(t, log)
    except TrialAborted as err:
        log.meta["aborted_unix_s"] = time.time()
        err.log = log
        raise
    finally:
        worker.close()
        env.close()
    log.meta["complete"] = True
    log.env_metrics = _jsonable(core.episode_metrics(0)[0])
    log.metrics = metrics_from_log(log)
    log.meta["realtime"] = realtime_stats(log)
    return log


def _latent_names(dim: int) -> list[str]:
    if dim == 4:  # PeRP: the reaction model's two latents, then the offset model's
        return ["reaction_z0", "reaction_z1", "offset_z0", "offset_z1"]
    return [f"z{i}" for i in range(dim)]


def _gap(positions: np.ndarray, ego: int, sc: Scenario) -> float:
    leader = (ego + 1) % len(positions)
    return float((positions[leader] - positions[ego]) % sc.ring_length_m - sc.vehicle_length_m)


def _post(events) -> None:
    import pygame

    for kind, key in events:
        pygame.event.post(pygame.event.Event(kind, key=key))


def _frame(config, log, t, positions, speeds, ego, advice, S):
    from carp_bench.human.view import DriveFrame

    step_s = config.base_scenario.step_s
    W = config.warmup_steps
    phase = config.label if t >= W else "warm-up"
    left = (S - t - 1) * step_s if t >= W else (W - t - 1) * step_s
    return DriveFrame(positions, speeds, ego, advice, phase, left)


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _jsonable(v)
        elif isinstance(v, (np.floating, np.integer, np.bool_)):
            out[k] = v.item()
        else:
            out[k] = v
    return out
