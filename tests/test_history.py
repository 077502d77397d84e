"""The history observation (SPEC section 10) and its protocol: the per-step states the
advisor sees are the recorded trajectory, off changes nothing, the spaces, the API
checkers, the manifest/protocol refusals and the protocols' hashes."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from carp_bench.envs.advisors import CarpRingAdvisorsParallelEnv
from carp_bench.envs.core import RingCore
from carp_bench.envs.gym_env import RingAdvisorEnv, RingAdvisorVectorEnv
from carp_bench.envs.observations import advisor_obs_dim
from carp_bench.envs.parallel import CarpRingParallelEnv
from carp_bench.envs.spaces import advisor_observation_space
from carp_bench.history_advisor import ReactionOffset
from carp_bench.leaderboard.protocol import get_protocol, scenario_protocols
from carp_bench.leaderboard.render import HISTORY_MARK, render_markdown
from carp_bench.leaderboard.scorer import check_protocol, plan, score
from carp_bench.leaderboard.submission import SubmissionError, load_submission, write_manifest
from carp_bench.policies import make_policy, policy_names
from carp_bench.runner import EpisodeSpec, run_episodes
from carp_bench.scenarios import get_scenario
from test_leaderboard_support import manifest_fields, tiny_protocol

REPO = Path(__file__).resolve().parents[1]
HISTORY_ID = "carp/Ring-v0/history-leaderboard"
#: The paper protocol's hash, as every committed carp/Ring-v0 result records it.
PAPER_HASH = "30728324087cc4aca2a1bc1f9e00c93d5f5b61af228d396f56163ad0de0ba1ec"


def _expected_history(traj, scenario, ego, first, last, advice_log):
    """The history of steps ``first..last-1`` (horizon steps, 0-based) from a recorded
    trajectory: the state after each step, the advice in force during it."""
    W, N = scenario.warmup_steps, scenario.num_vehicles
    rows = []
    for t in range(first, last):
        if t < 0:
            rows.append(np.zeros(4))
            continue
        x, v = traj["positions_m"][W + t + 1], traj["speeds_mps"][W + t + 1]
        lead = (ego + 1) % N
        gap = (x[lead] - x[ego]) % scenario.ring_length_m - scenario.vehicle_length_m
        a = advice_log[t]
        rows.append([v[ego] / scenario.v_max_mps, v[lead] / scenario.v_max_mps,
                     gap / scenario.h_max_m, 0.0 if np.isnan(a) else a / scenario.v_max_mps])
    return np.clip(np.array(rows), 0, 1)


@pytest.mark.parametrize("hold_steps", [50, 70, 100])
@pytest.mark.parametrize("num_advised", [1, 3])
def test_history_is_the_recorded_previous_hold(short_ring, hold_steps, num_advised):
    sc = short_ring(warmup=100, horizon=300)  # 300 steps: the last hold is short at 70, 100
    core = RingCore(sc, batch_size=2, num_advised=num_advised, hold_steps=hold_steps,
                    record=True, observe_history=True)
    core.reset([0, 1], [11, 12])
    obs = core.observation(observe_traits=True)
    dim = advisor_obs_dim(True, hold_steps)
    assert obs.shape == (2, num_advised, dim)
    assert advisor_observation_space(True, hold_steps).shape == (dim,)
    assert not obs[..., 5:].any()  # zeros before the first hold has run
    rng = np.random.default_rng(0)
    holds = 0
    while not core.done.all():
        advice = rng.uniform(0, 20, (2, num_advised))
        if holds == 0:
            advice[1] = np.nan  # no advice: the history's advice entry is 0
        core.run_hold(advice)
        holds += 1
        obs = core.observation(observe_traits=True)
        for b in range(2):
            t = int(core.t[b])
            traj = core.trajectory(b)
            for j in range(num_advised):
                ego = int(traj["advised_vehicles"][j])
                want = _expected_history(traj, sc, ego, t - hold_steps, t,
                                         traj["advice_mps"][:, j])
                got = obs[b, j, 5:].reshape(hold_steps, 4)
                np.testing.assert_allclose(got, want, atol=2e-6)
                # the history ends with the PC state the advisor sees now
                np.testing.assert_array_equal(got[-1, :3], obs[b, j, :3])
    assert holds == -(-300 // hold_steps)


def test_history_off_records_nothing_and_leaves_episodes_bit_identical(short_ring):
    sc = short_ring(warmup=100, horizon=300)
    assert RingCore(sc)._history is None
    off = RingAdvisorEnv(sc, hold_steps=50)
    on = RingAdvisorEnv(sc, hold_steps=50, observe_history=True)
    o_off, _ = off.reset(seed=5)
    o_on, _ = on.reset(seed=5)
    assert o_off.shape == (3,) and o_on.shape == (3 + 4 * 50,)
    np.testing.assert_array_equal(o_off, o_on[:3])
    done = False
    for action in [7, 9, 3, 12, 8, 8]:
        a = off.step(action)
        b = on.step(action)
        np.testing.assert_array_equal(a[0], b[0][:3])
        assert a[1:4] == b[1:4] and json.dumps(a[4], default=str) == json.dumps(b[4], default=str)
        done = a[2] or a[3]
    assert done
    # the runner: a policy that ignores the history gives the same records either way
    eps = [EpisodeSpec(i, 100 + i) for i in range(3)]
    plain = make_policy("adaptive-offset", sc, 50)
    seeing = make_policy("adaptive-offset", sc, 50)
    seeing.observe_history = True
    assert run_episodes(plain, sc, 50, eps) == run_episodes(seeing, sc, 50, eps)


@pytest.mark.parametrize("hold_steps", [50, 70, 100])
def test_spaces_of_every_view(short_ring, hold_steps):
    sc = short_ring(warmup=100, horizon=300)
    n = 3 + 4 * hold_steps
    assert RingAdvisorEnv(sc, hold_steps=hold_steps, observe_history=True
                          ).observation_space.shape == (n,)
    vec = RingAdvisorVectorEnv(3, sc, hold_steps=hold_steps, observe_history=True,
                               observe_traits=True)
    assert vec.single_observation_space.shape == (n + 2,)
    obs, _ = vec.reset(seed=1)
    assert obs.shape == (3, n + 2) and obs.dtype == np.float32
    obs, *_ = vec.step(np.full(3, 8))
    assert vec.observation_space.contains(obs) and obs[:, 5:].any()
    for k in (1, 3):
        par = CarpRingParallelEnv(sc, hold_steps=hold_steps, num_advised=k, observe_history=True)
        obs, _ = par.reset(seed=2)
        assert par.observation_space("advisor_0").shape == (n,)
        assert par.observation_space("driver_0").shape == (5,)
        assert all(obs[f"advisor_{j}"].shape == (n,) for j in range(k))
        adv = CarpRingAdvisorsParallelEnv(sc, hold_steps=hold_steps, num_advised=k,
                                          observe_history=True, observe_previous_advice=True)
        obs, _ = adv.reset(seed=2)
        assert adv.observation_space("advisor_0").shape == (n + 1,)
        obs, *_ = adv.step({a: 8 for a in adv.agents})
        # previous advice last, after the history; the history's last advice is it too
        assert obs["advisor_0"][-1] == pytest.approx(8 / 35) == obs["advisor_0"][-2]


#: Ring-v0 with a 20-step warm-up for the API checkers, which reset a dozen times each: the
#: history is of the scored steps, and the 900-step warm-up is not what they check
SHORT_WARMUP = get_scenario("carp/Ring-v0").replace(warmup_steps=20)


def test_gymnasium_check_env_with_history():
    check_env(RingAdvisorEnv(scenario=SHORT_WARMUP, hold_steps=100, observe_history=True),
              skip_render_check=True)
    check_env(RingAdvisorEnv(scenario=SHORT_WARMUP, hold_steps=50, observe_history=True,
                             observe_traits=True), skip_render_check=True)


@pytest.mark.parametrize("num_advised", [1, 3])
def test_pettingzoo_parallel_api_with_history(num_advised):
    parallel_api_test(CarpRingParallelEnv(SHORT_WARMUP, hold_steps=50, num_advised=num_advised,
                                          observe_history=True), num_cycles=120)


def test_builtin_rules_read_the_leading_entries_and_accept_the_longer_observation():
    """The layout is prefix-stable (PC, traits, history last), so every built-in that
    does not observe the history gives the same advice when the history is appended."""
    rng = np.random.default_rng(4)
    tried = []
    for name in policy_names():
        try:
            policy = make_policy(name, "carp/Ring-v0", 50)
        except Exception:  # a learned baseline without shipped weights
            continue
        if policy.observe_history:
            continue
        base = rng.uniform(0, 1, (7, 5 if policy.observe_traits else 3)).astype(np.float32)
        longer = np.concatenate([base, rng.uniform(0, 1, (7, 200)).astype(np.float32)], axis=1)
        outs = []
        for obs in (base, longer):
            policy.reset(7)
            outs.append([np.asarray(policy.advise(obs)) for _ in range(3)])
        np.testing.assert_array_equal(outs[0], outs[1], err_msg=name)
        tried.append(name)
    assert {"idm", "osl", "oracle-offset", "adaptive-offset"} <= set(tried)


def test_reaction_offset_finds_offset_and_reaction_time_in_closed_loop():
    """A driver that follows the advice of ``sigma`` s ago plus ``m`` on a free road: the
    rule's estimates converge to both (the advice changes once m is estimated, which makes
    the delay identifiable)."""
    d, m, sigma = 50, -2.5, 4.0
    policy = ReactionOffset("carp/Ring-v0", d, osl_speed_mps=7.5)
    lag = int(sigma / 0.1) + 1
    policy.reset(1)
    advice_per_step: list[float] = []
    obs = np.zeros((1, 3 + 4 * d), dtype=np.float32)
    for hold in range(12):
        a = float(policy.advise(obs)[0])
        advice_per_step += [a] * d
        hist = np.zeros((d, 4))
        for i in range(d):
            t = hold * d + i
            seen = advice_per_step[t - lag] if t >= lag else 5.0 - m  # human before advice
            hist[i] = [(seen + m) / 35, 20 / 35, 100 / 654, a / 35]  # free: big gap, fast leader
        obs = np.concatenate([[[0.2, 0.5, 0.1]], hist.reshape(1, -1)], axis=1).astype(np.float32)
    assert policy.offset_estimate_mps[0] == pytest.approx(m, abs=1e-4)
    assert policy.reaction_estimate_s[0] == sigma
    assert float(policy.advise(obs)[0]) == pytest.approx(7.5 - m, abs=1e-4)
    with pytest.raises(ValueError, match="observe_history=True"):
        ReactionOffset("carp/Ring-v0", d, 7.5).advise(np.zeros((2, 3), dtype=np.float32))


# ---------------------------------------------------------------------- the leaderboard
def _builtin_sub(root: Path, name: str, **extra) -> Path:
    spec = {"name": name, "options": {"speed_mps": 7.5}}  # the tiny ring has no OSL speed
    write_manifest(root, **manifest_fields(name + "-test", "builtin", spec, **extra))
    return root


def test_history_submission_is_refused_on_a_protocol_without_it(tmp_path):
    sub = load_submission(_builtin_sub(tmp_path / "r", "reaction-offset", observe_history=True))
    assert sub.observe_history and sub.obs_dim(50) == 3 + 4 * 50
    paper = tiny_protocol()
    for call in (check_protocol, plan):
        with pytest.raises(SubmissionError, match=r"observe_history=true.*allowed: no protocol of "
                                                 r".*history-leaderboard"):
            call(sub, paper)
    # on a road with a history protocol, the message names it
    ring = get_protocol("carp/Ring-v0")
    fields = {**manifest_fields("ring-test", "builtin", {"name": "reaction-offset"}),
              "scenario": "carp/Ring-v0", "observe_history": True}
    ring_sub = load_submission(write_manifest(tmp_path / "ring", **fields))
    with pytest.raises(SubmissionError, match=r"allowed: protocol in \['carp/Ring-v0/history-"):
        check_protocol(ring_sub, ring)
    # a history policy whose manifest does not declare it is refused at load
    with pytest.raises(SubmissionError, match='allowed: "observe_history": true'):
        load_submission(_builtin_sub(tmp_path / "u", "reaction-offset"))
    with pytest.raises(SubmissionError, match="observe_history='yes' is invalid; allowed: true or false"):
        load_submission(_builtin_sub(tmp_path / "y", "osl", observe_history="yes"))
    with pytest.raises(ValueError, match=r"not a protocol of 'carp/Ring-v0'; allowed: "
                                         r"\['carp/Ring-v0/leaderboard', "
                                         r"'carp/Ring-v0/history-leaderboard'\]"):
        get_protocol("carp/Ring-v0", "carp/Merge-v0/leaderboard")


def test_a_policy_that_observes_the_traits_undeclared_is_refused_at_load(tmp_path):
    """The board marks a policy privileged by its manifest's ``observe_traits``: a built-in
    oracle (or any policy whose ``observe_traits`` is true) under a manifest that does not
    declare it would rank unmarked beside the advisors it is a yardstick for."""
    with pytest.raises(SubmissionError, match='observes the driver.s true traits.*allowed: '
                                              '"observe_traits": true'):
        load_submission(_builtin_sub(tmp_path / "u", "oracle-offset"))
    declared = load_submission(_builtin_sub(tmp_path / "d", "oracle-offset", observe_traits=True))
    assert declared.observe_traits and declared.obs_dim(50) == 5


def test_history_submission_scores_on_a_history_protocol_and_renders_on_its_board(tmp_path):
    protocol = replace(tiny_protocol(), id="test/TinyRing-v0/history", variant="history",
                       observe_history=True)
    sub = load_submission(_builtin_sub(tmp_path / "r", "reaction-offset", observe_history=True))
    result = score(sub, protocol, executor="serial")
    assert result["complete"] and result["board"] == "test/TinyRing-v0/history"
    assert result["submission"]["observe_history"] and result["protocol"]["observe_history"]
    plain = score(load_submission(_builtin_sub(tmp_path / "o", "osl")), tiny_protocol(),
                  executor="serial")
    assert "board" not in plain and "observe_history" not in plain["submission"]
    text = render_markdown([result, plain])
    assert "## test/TinyRing-v0/history\n" in text and "## test/TinyRing-v0\n" in text
    assert f"reaction-offset-test.json){HISTORY_MARK}" not in text  # no paths given
    assert f"| reaction-offset-test{HISTORY_MARK} |" in text


def test_protocol_hashes_old_unchanged_new_distinct():
    paper = get_protocol("carp/Ring-v0")
    history = get_protocol("carp/Ring-v0", HISTORY_ID)
    assert scenario_protocols("carp/Ring-v0") == [paper.id, HISTORY_ID]
    assert paper.hash == PAPER_HASH and not paper.observe_history and paper.board == "carp/Ring-v0"
    assert history.hash != paper.hash and history.observe_history
    assert history.board == "carp/Ring-v0/history" and history.version == 1
    assert history.episodes == paper.episodes and history.hold_steps == paper.hold_steps
    for path in sorted((REPO / "leaderboards" / "carp").glob("*/*.json")):
        result = json.loads(path.read_text())
        board = path.parent.relative_to(REPO / "leaderboards").as_posix()
        assert result["protocol"]["hash"] == get_protocol(result["scenario"]).hash, path
        assert result.get("board", result["scenario"]) == board
    paired = []
    for path in sorted((REPO / "leaderboards" / "carp" / "Ring-v0" / "history").glob("*.json")):
        result = json.loads(path.read_text())
        assert result["protocol"]["hash"] == history.hash
        paper_file = path.parents[1] / path.name
        if not result["submission"].get("observe_history") and paper_file.exists():
            # the same episodes: a policy that ignores the history scores the same here
            assert json.loads(paper_file.read_text())["episodes"] == result["episodes"]
            paired.append(path.stem)
    assert {"idm", "osl", "oracle-offset", "adaptive-offset"} <= set(paired)
