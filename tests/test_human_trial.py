"""A trial runs headless, logs a trajectory that reproduces its metrics, passes the human's
pedals through the env's safety rule, never waits on a slow advisor, and logs PeRP's
latents per hold."""

import math
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pytest

pygame = pytest.importorskip("pygame")

from carp_bench.behaviour.safety import advised_next_speed
from carp_bench.human.input import KeyboardInput, PedalMap, Pedals, ScriptedParticipant
from carp_bench.human.policies import make_advisor
from carp_bench.human.trial import (TrialConfig, TrialLog, horizon_metrics_from_log,
                                    metrics_from_log, realtime_stats, run_trial)
from carp_bench.human.view import DriveView, open_window
from carp_bench.policies import Advisor
from carp_bench.world.base import ring_gaps

#: As fast as possible, and advice never late: the default budget (0.03 s, a real trial's)
#: made PeRP's calls (its DTI models) late on a loaded machine, and the latents of late
#: holds are not logged; the tests of lateness set their own budgets.
FAST = dict(trial_s=30.0, warmup_s=5.0, speedup=math.inf, advice_budget_s=10.0)


@pytest.fixture(scope="module")
def surface():
    return open_window(headless=True)


#: The tests of :func:`rp_trial` go to one xdist worker, so that its trial runs once.
SHARES_RP_TRIAL = pytest.mark.xdist_group("human-rp-trial")


@pytest.fixture(scope="module")
def rp_trial(surface, tmp_path_factory):
    cfg = TrialConfig("rp", 50, seed=3, **FAST)
    log = run_trial(cfg, make_advisor("rp", cfg.scenario, 50), KeyboardInput(),
                    participant=ScriptedParticipant(offset_mps=-1.0, seed=1), surface=surface,
                    view=DriveView(cfg.env_scenario))
    path = log.save(tmp_path_factory.mktemp("trial") / "t.npz")
    return cfg, log, path


@SHARES_RP_TRIAL
def test_log_reproduces_the_trial_metrics(rp_trial):
    cfg, log, path = rp_trial
    loaded = TrialLog.load(path)
    assert loaded.meta["complete"] and loaded.steps_done == cfg.warmup_steps + cfg.trial_steps
    again = metrics_from_log(loaded)
    for key in ("cf", "mu", "sigma", "advice_mean_abs_change_mps", "advice_jumps",
                "system_mean_speed_mps"):
        assert again[key] == pytest.approx(log.metrics[key], rel=1e-12, abs=1e-12)
    assert again["advised_steps"] == cfg.trial_steps == 300


@SHARES_RP_TRIAL
def test_log_reproduces_the_envs_own_episode_figures(rp_trial):
    # The env computes these from its own state; the log is float32, hence the tolerance.
    _, log, path = rp_trial
    mine = horizon_metrics_from_log(TrialLog.load(path))
    env = log.env_metrics
    for key in ("cf", "mu", "sigma", "advice_mean_abs_change_mps", "advice_jumps"):
        assert mine[key] == pytest.approx(env[key], abs=1e-5)
    assert mine["system_mean_speed_mps"] == pytest.approx(env["system_mean_speed_mps"], abs=1e-5)
    assert env["steps"] == log.steps_done and not env["collided"]


@SHARES_RP_TRIAL
def test_pedals_go_through_the_envs_safety_rule(rp_trial):
    cfg, log, _ = rp_trial
    sc = cfg.env_scenario
    ego = log.meta["ego_index"]
    pm = PedalMap()
    x, v = log.positions_m.astype(float), log.speeds_mps.astype(float)
    gaps = ring_gaps(x, sc.ring_length_m, sc.vehicle_length_m)
    leader = (ego + 1) % sc.num_vehicles
    implied = []  # version 1: the acceleration noise the rule added, step by step
    for t in range(log.steps_done):
        command = pm.command_mps(Pedals(log.throttle[t], log.brake[t]), float(v[t, ego]), sc)
        assert command == pytest.approx(log.command_mps[t], abs=1e-5)  # float32, as the env takes it
        expected = advised_next_speed(log.command_mps[t], v[t, ego], v[t, leader], gaps[t, ego], sc)
        if sc.advised_following == "track":  # version 0's rule has no noise: exactly
            assert v[t + 1, ego] == pytest.approx(float(expected), abs=1e-4)  # float32 state
        elif v[t + 1, ego] > v[t, ego] - sc.ego_max_decel_mps2 * sc.step_s + 1e-3:
            # version 1: the humans' IDM with the command as desired speed, plus their
            # acceleration noise (drawn inside; here it is what the log implies)
            implied.append((v[t + 1, ego] - float(expected)) / sc.step_s)
    if sc.advised_following == "idm":
        implied = np.array(implied)
        assert len(implied) > 100
        assert abs(implied.mean()) < 0.05 and 0.15 < implied.std() < 0.25  # N(0, 0.2^2)
    # the participant really pressed the pedals, and the rule is not idle code here (on
    # version 0 its brake too; on version 1 the rule's IDM is what the noise check read)
    assert log.throttle.max() == 1.0
    assert log.brake.max() > 0 or sc.advised_following == "idm"


@SHARES_RP_TRIAL
def test_warmup_shows_no_advice_then_the_advisor_starts(rp_trial):
    cfg, log, _ = rp_trial
    W = cfg.warmup_steps
    assert W == 50  # 5 s rounded up to the 50-step hold
    assert (log.phase[:W] == 0).all() and (log.phase[W:] == 1).all()
    assert np.isnan(log.advice_mps[:W]).all() and not np.isnan(log.advice_mps[W:]).any()
    assert list(log.hold_status[: W // 50]) == ["none"]
    assert (log.hold_status[W // 50:] == "ok").all()
    # advice changes only at hold boundaries
    a = log.advice_mps[W:]
    changes = np.flatnonzero(np.diff(a)) + 1
    assert all(c % 50 == 0 for c in changes)


class SlowAdvisor(Advisor):
    """Takes 0.25 s per call (a stand-in for a heavy model)."""

    name = "slow"

    def __init__(self):
        self.calls = 0

    def advise(self, observations):
        self.calls += 1
        time.sleep(0.25)
        return np.full(len(observations), 6.0 + self.calls)


def test_a_slow_advisor_never_blocks_the_loop(surface):
    cfg = TrialConfig("osl", 10, trial_s=4.0, warmup_s=1.0, speedup=math.inf, advice_budget_s=0.02)
    slow = SlowAdvisor()
    log = run_trial(cfg, slow, KeyboardInput(), participant=ScriptedParticipant(seed=2))
    holds = cfg.trial_steps // cfg.hold_steps
    # the loop did not wait: while a call was in flight later holds found it busy and
    # asked nothing (waiting for every advice would call once per hold, every one "ok");
    # structural, not a wall-clock bound, so a loaded machine cannot fail it
    assert slow.calls < holds and "busy" in list(log.hold_status)
    statuses = list(log.hold_status[1:])
    assert statuses.count("ok") == 0 and set(statuses) <= {"late", "busy"}
    assert log.metrics["late_holds"] == holds
    assert np.isnan(log.advice_mps).all()  # no advice ever arrived in time: none shown


def test_late_advice_keeps_the_previous_advice(surface):
    class SometimesSlow(Advisor):
        def __init__(self):
            self.calls = 0

        def advise(self, observations):
            self.calls += 1
            if self.calls == 2:
                time.sleep(0.3)
            return np.full(len(observations), 5.0 + self.calls)

    # a budget that an instant call meets on a loaded machine too (0.03 s, a real trial's,
    # could be missed by the first call there), and a slow call well past it
    cfg = TrialConfig("osl", 10, trial_s=6.0, warmup_s=1.0, speedup=10.0, advice_budget_s=0.1)
    log = run_trial(cfg, SometimesSlow(), KeyboardInput(), participant=ScriptedParticipant())
    status = list(log.hold_status)
    assert status[:3] == ["none", "ok", "late"]
    assert log.hold_advice_mps[2] == log.hold_advice_mps[1] == 6.0  # previous advice kept
    assert "ok" in status[3:]


def test_perp_logs_the_humans_latents_per_hold(surface):
    cfg = TrialConfig("perp", 50, seed=1, **FAST)
    log = run_trial(cfg, make_advisor("perp", cfg.scenario, 50), KeyboardInput(),
                    participant=ScriptedParticipant(offset_mps=2.0, seed=4))
    first = cfg.warmup_steps // 50
    lat = log.latents
    assert lat.shape == (len(log.hold_status), 4)
    assert log.meta["latent_names"] == ["reaction_z0", "reaction_z1", "offset_z0", "offset_z1"]
    assert np.isnan(lat[:first]).all() and np.isfinite(lat[first:]).all()
    assert np.ptp(lat[first:], axis=0).max() > 1e-3  # they follow the human's trajectory


def test_the_loop_never_runs_ahead_of_its_clock(surface):
    """Pacing, not speed (the step rate is measured by benchmarks/human_realtime.py): no
    step starts before its tick is due, and the lateness logged is the time past it."""
    cfg = TrialConfig("rp", 50, trial_s=10.0, warmup_s=0.0, speedup=20.0)
    log = run_trial(cfg, make_advisor("rp", cfg.scenario, 50), KeyboardInput(),
                    participant=ScriptedParticipant(), surface=surface,
                    view=DriveView(cfg.env_scenario))
    n = log.steps_done
    due = np.arange(n) * cfg.env_scenario.step_s / 20.0
    assert n == 100
    assert (log.wall_s[:n] >= due - 1e-9).all()
    assert (log.lateness_s[:n] >= 0).all()
    assert realtime_stats(log)["wall_s"] >= due[-1] - due[0] - 1e-9


def test_advice_outside_the_range_is_clipped(surface):
    class Wild(Advisor):
        def advise(self, observations):
            return np.full(len(observations), 99.0)

    cfg = TrialConfig("osl", 10, trial_s=2.0, warmup_s=0.0, speedup=math.inf)
    log = run_trial(cfg, Wild(), KeyboardInput())
    assert (log.advice_mps == 35.0).all()


def test_policies_that_need_true_traits_are_refused():
    with pytest.raises(ValueError, match=r"policy='ta-rp' observes the driver's true traits.*allowed:"):
        make_advisor("ta-rp", "carp/Ring-v0", 50)
    with pytest.raises(ValueError, match=r"policy='nope' is unknown; allowed: \["):
        make_advisor("nope", "carp/Ring-v0", 50)
