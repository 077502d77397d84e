"""One model, two executions: the compiled kernel (``backend="numba"``, the default) against
the numpy reference (``backend="numpy"``), term by term, on every registered road.

The two executions are held together here, so a change to behaviour or to a metric made
in one and not the other fails this test. Every term is compared:

* the state: positions, speeds, lanes and each ring's lane changes, after the warm-up and
  after every hold — to the bit (both compute the same floats in the same order);
* the episode: steps, done, collided, the advised vehicles' speed log, the advice log,
  the per-step history (``observe_history``) and the recorded trajectories (``record``)
  — to the bit;
* the reward terms of every hold (``reward``, ``ego_speed``, ``speed_term``,
  ``headway_term``, ``action_term``) and every episode metric — to 1e-12 relative: the
  numpy execution sums over vehicles pairwise (``ndarray.sum``), the kernel in index
  order, so the last bits of a sum may differ (:data:`SUM_RTOL`).

``tests/conformance_mutations.py`` plants a change in one term of one execution at a time
and checks that this test catches each (run by hand; it prints the list).
"""

from __future__ import annotations

import numpy as np
import pytest

from carp_bench.envs.core import RingCore
from carp_bench.scenarios import get_scenario, scenario_ids

#: The relative tolerance of what is summed over vehicles (see the module docstring).
SUM_RTOL = 1e-12
ROADS = [s for s in scenario_ids() if s.startswith("carp/")]


def short(scenario_id: str):
    """The road with a shorter warm-up and horizon (the per-step model is the same)."""
    sc = get_scenario(scenario_id)
    name = scenario_id.split("/")[1].split("-")[0]
    return sc.replace(id=f"test/Conform{name}-v0", warmup_steps=300, horizon_steps=450)


def state(core: RingCore) -> dict:
    w = core.world
    out = {"positions": w.positions_m.copy(), "speeds": w.speeds_mps.copy(),
           "lanes": w.lanes.copy(), "t": core.t.copy(), "done": core.done.copy(),
           "collided": core.collided.copy()}
    if core.scenario.num_lanes > 1:
        out["lane_changes"] = w.lane_changes.copy()
    return out


def run(backend: str, scenario, *, per_step: bool = False, record: bool = False,
        history: bool = False):
    """An episode of 2 rings with 3 advised vehicles each: no advice in the first hold,
    then advice that changes each hold; ring 0 sits out every 4th hold. ``per_step``:
    the holds' steps one ``RingCore.step`` at a time with commands given (the PettingZoo
    view's path). Returns the states after reset and each hold, the terms of each hold,
    and the core."""
    B, k = 2, 3
    core = RingCore(scenario, batch_size=B, num_advised=k, hold_steps=50, reward="rp",
                    backend=backend, record=record, observe_history=history)
    core.reset(np.arange(B), [11, 12])
    states, terms, h = [state(core)], [], 0
    while not core.done.all():
        advice = np.full((B, k), np.nan) if h == 0 else 5.0 + (np.arange(B * k).reshape(B, k)
                                                              + 3 * h) % 11
        rings = np.array([h % 4 != 2, True])
        if per_step:
            due = core.advice_due() & rings
            core.set_advice(advice, due)
            step_terms = []
            for s in range(int(core.remaining_in_hold().max())):
                commands = core.simulated_commands() + 0.5 * np.sin(s + h)
                step_terms.append(core.step(commands, rings))
            terms.append({n: np.mean([t[n] for t in step_terms], axis=0) for n in step_terms[0]})
        else:
            terms.append(core.run_hold(advice, rings))
        states.append(state(core))
        if history:
            states[-1]["history"] = core.advisor_history().copy()
        h += 1
    return states, terms, core


def assert_conform(reference, compiled):
    (ref_states, ref_terms, ref), (states, terms, fast) = reference, compiled
    assert len(states) == len(ref_states)
    for i, (a, b) in enumerate(zip(ref_states, states)):
        assert a.keys() == b.keys()
        for name in a:
            when = "the warm-up" if i == 0 else f"hold {i - 1}"
            assert np.array_equal(a[name], b[name]), f"{name} differs after {when}"
    for i, (a, b) in enumerate(zip(ref_terms, terms)):
        for name in ("reward", "ego_speed", "speed_term", "headway_term", "action_term"):
            np.testing.assert_allclose(b[name], a[name], rtol=SUM_RTOL, atol=1e-12,
                                       err_msg=f"{name} of hold {i}")
    assert np.array_equal(ref.ego_speed_log, fast.ego_speed_log), "ego speed log"
    assert np.array_equal(ref.advice_log, fast.advice_log, equal_nan=True), "advice log"
    for ring in range(ref.batch_size):
        for m_ref, m in zip(ref.episode_metrics(ring), fast.episode_metrics(ring), strict=True):
            assert m.keys() == m_ref.keys()
            for key, value in m_ref.items():
                if isinstance(value, float):
                    assert m[key] == pytest.approx(value, rel=SUM_RTOL, abs=1e-12,
                                                   nan_ok=True), key
                else:
                    assert m[key] == value, key


@pytest.mark.parametrize("road", ROADS)
def test_the_compiled_execution_is_the_numpy_model_on_every_road(road):
    sc = short(road)
    reference, compiled = run("numpy", sc), run("numba", sc)
    assert_conform(reference, compiled)
    states = reference[0]
    # the check has teeth: vehicles move, advice is given, lanes change where there are lanes
    assert not np.array_equal(states[1]["positions"], states[-1]["positions"])
    assert np.isfinite(reference[2].advice_log).any()
    if sc.num_lanes > 1:
        assert (states[-1]["lane_changes"] > states[1]["lane_changes"]).any()


@pytest.mark.slow  # three more roads; the registered ones above run in the fast suite
@pytest.mark.parametrize("road", [r for r in ROADS if get_scenario(r).num_lanes > 1
                                  and get_scenario(r).advised_following == "track"])
def test_the_version_1_rule_conforms_on_the_roads_of_several_lanes(road):
    # no road of several lanes has a version 1 yet; its rule must already be one model there
    sc = short(road).replace(advised_following="idm")
    reference, compiled = run("numpy", sc), run("numba", sc)
    assert_conform(reference, compiled)
    assert (reference[0][-1]["lane_changes"] > reference[0][1]["lane_changes"]).any()


@pytest.mark.parametrize("road", ["carp/Ring-v0", "carp/Ring-v1", "carp/Merge-v0"])
def test_per_step_commands_records_and_history_conform(road):
    # the PettingZoo view's path (one step per call, commands given, some rings only),
    # with the trajectories recorded and the advisors' history kept
    sc = short(road)
    options = dict(per_step=True, record=True, history=True)
    reference, compiled = run("numpy", sc, **options), run("numba", sc, **options)
    assert_conform(reference, compiled)
    ref, fast = reference[2], compiled[2]
    for ring in range(ref.batch_size):
        a, b = ref.trajectory(ring), fast.trajectory(ring)
        for name in ("positions_m", "speeds_mps", "advice_mps"):
            assert np.array_equal(a[name], b[name], equal_nan=True), name


def test_everything_the_kernel_calls_lives_in_its_module():
    # numba caches _hold_kernel with the compiled code of every function it calls, and
    # invalidates that cache when kernel.py changes, not when another file does: a callee
    # defined elsewhere could be changed and the cached kernel run its old code
    import types

    from carp_bench.envs import kernel

    seen, todo = set(), ["_hold_kernel"]
    while todo:
        name = todo.pop()
        fn = getattr(kernel, name)
        fn = getattr(fn, "py_func", fn)
        assert isinstance(fn, types.FunctionType) and fn.__module__ == kernel.__name__, name
        seen.add(name)
        for used in fn.__code__.co_names:
            target = kernel.__dict__.get(used)
            target = getattr(target, "py_func", target)
            if isinstance(target, types.FunctionType) and used not in seen:
                todo.append(used)
    assert set(kernel._CALLEES) == seen - {"_hold_kernel"}
