"""The Ray executor on a local Ray instance gives the local executor's results."""

from __future__ import annotations

import json

import pytest

from carp_bench.leaderboard.scorer import dumps_result, score, verify_many
from test_leaderboard_support import entry_point_submission, safetensors_submission, tiny_protocol


# one local Ray instance at a time on this machine (under xdist, both Ray tests run in one worker)
@pytest.mark.xdist_group("ray")
@pytest.mark.slow
def test_ray_executor_equals_local_and_serial(tmp_path):
    # imported here, not at collection: `pytest -m "not slow"` need not pay for it
    ray = pytest.importorskip("ray")
    protocol = tiny_protocol(episodes=4, batch_size=2)
    mlp = safetensors_submission(tmp_path / "mlp")
    # An entry point travels to the Ray workers as files, and its failures too.
    raiser = entry_point_submission(tmp_path / "ep", "ep", "ep_ray_raiser", """
        raise ValueError("no advice today")
        """)
    sleeper = entry_point_submission(tmp_path / "sl", "sl", "ep_ray_sleeper", """
        time.sleep(5.0)
        return np.full(len(obs), 8.0)
        """)
    # Two results of two submissions, re-scored in one set of Ray tasks: each task
    # carries its own submission's files.
    other = safetensors_submission(tmp_path / "mlp2", name="mlp2", seed=1)
    results = [tmp_path / "board" / "mlp.json", tmp_path / "board" / "mlp2.json"]
    for sub, out in zip((mlp, other), results):
        score(sub, protocol, executor="serial", out=out)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        reports = verify_many(results, protocol=protocol, executor="ray")
        on_ray = score(mlp, protocol, executor="ray")
        failing = score(raiser, tiny_protocol(episodes=2, batch_size=2), executor="ray",
                        trust_code=True)
        slow = score(sleeper, tiny_protocol(episodes=2, batch_size=1, budget_s=0.1),
                     executor="ray", trust_code=True)
    finally:
        ray.shutdown()
    assert all(r.ok and "re-scored records match: bit-identical" in str(r) for r in reports), \
        [str(r) for r in reports]
    assert json.loads(results[0].read_text())["episodes"] != \
        json.loads(results[1].read_text())["episodes"]  # two policies, two sets of records
    assert [r["reason"] for r in slow["episodes"]] == \
        ["advise() exceeded the time budget of 0.1 s per call"] * 2
    local = score(mlp, protocol, executor="local", workers=2)
    serial = score(mlp, protocol, executor="serial")
    assert dumps_result(on_ray) == dumps_result(local) == dumps_result(serial)
    assert [r["reason"] for r in failing["episodes"]] == \
        ["advise() raised ValueError: no advice today"] * 2
