"""Training runs as jobs: a finished job is not trained again, a changed or missing one is,
every executor gives the serial weights, and from scratch runs independent steps together.
(On a Ray cluster: tests/test_training_ray.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("sb3_contrib")

from carp_bench.experiments.from_scratch import (  # noqa: E402
    SHIPPED_BUDGET, plan_rounds, plan_steps, step_dependencies,
)
from carp_bench.scenarios import Scenario  # noqa: E402
from carp_bench.training.configs import PCPConfig  # noqa: E402
from carp_bench.training.jobs import JOB_FILE, TrainJob, run_job, run_jobs  # noqa: E402

#: 22 vehicles, 30 s warm-up, 60 s scored: 6 holds of 10 s an episode.
TINY = Scenario(id="test/TinyJobs-v0", ring_length_m=230.0, num_vehicles=22, h_max_m=230.0,
                warmup_steps=300, horizon_steps=600)


def _pcp(seed: int = 0, updates: int = 1) -> PCPConfig:
    return PCPConfig(hold_steps=100, scenario=TINY, seed=seed, num_envs=2,
                     total_timesteps=2 * 6 * updates, eval_episodes=2, batch_size=12)


def _weights(run: Path) -> bytes:
    return (run / "policy.safetensors").read_bytes()


@pytest.mark.slow
def test_a_finished_job_is_skipped_and_a_changed_one_continues(tmp_path):
    job = TrainJob(_pcp(), str(tmp_path))
    (first,) = run_jobs([job], progress=False)
    assert first["ran"] and first["key"] == "pcp/d100/seed0"
    assert job.path == tmp_path / "pcp" / "d100" / "seed0"
    assert job.finished() == first["summary"]
    stamp = (job.path / JOB_FILE).stat().st_mtime_ns
    (again,) = run_jobs([job], progress=False)
    assert not again["ran"] and again["summary"] == first["summary"]
    assert (job.path / JOB_FILE).stat().st_mtime_ns == stamp
    # a longer budget is another config: the run continues from its checkpoint
    longer = TrainJob(_pcp(updates=2), str(tmp_path))
    assert longer.finished() is None
    (more,) = run_jobs([longer], progress=False)
    assert more["ran"] and more["summary"]["timesteps"] == 2 * 6 * 2
    assert len(more["summary"]["history"]) == 2  # one update more, not two afresh
    # without resume a finished job trains afresh
    (fresh,) = run_jobs([TrainJob(_pcp(), str(tmp_path), resume=False)], progress=False)
    assert fresh["ran"] and fresh["summary"]["timesteps"] == 2 * 6
    assert _weights(job.path) == _weights_of_a_new_run(tmp_path / "other")


def _weights_of_a_new_run(root: Path) -> bytes:
    (run,) = run_jobs([TrainJob(_pcp(), str(root))], progress=False)
    return _weights(Path(run["path"]))


@pytest.mark.slow
def test_local_workers_give_the_serial_weights(tmp_path):
    jobs = {where: [TrainJob(_pcp(seed), str(tmp_path / where)) for seed in (0, 1)]
            for where in ("serial", "local")}
    serial = run_jobs(jobs["serial"], "serial", progress=False)
    local = run_jobs(jobs["local"], "local", workers=2, progress=False)
    assert [r["key"] for r in local] == ["pcp/d100/seed0", "pcp/d100/seed1"]  # the jobs' order
    for a, b in zip(serial, local):
        assert _weights(Path(a["path"])) == _weights(Path(b["path"]))
        assert a["summary"]["validation"] == b["summary"]["validation"]
    assert _weights(Path(serial[0]["path"])) != _weights(Path(serial[1]["path"]))  # two seeds


def test_a_worker_that_cannot_see_the_run_folder_says_so(tmp_path):
    gone = tmp_path / "not-on-this-node"
    with pytest.raises(FileNotFoundError, match="a filesystem every node sees"):
        run_job(TrainJob(_pcp(), "runs", cwd=str(gone)))
    with pytest.raises(FileNotFoundError, match="create the run folder first"):
        run_job(TrainJob(_pcp(), str(tmp_path / "missing")))
    with pytest.raises(ValueError, match="allowed: one job per folder"):
        run_jobs([TrainJob(_pcp(), str(tmp_path))] * 2)


def test_a_job_record_of_another_config_is_not_taken(tmp_path):
    job = TrainJob(_pcp(), str(tmp_path))
    job.path.mkdir(parents=True)
    (job.path / JOB_FILE).write_text(json.dumps({"format": "carp-bench-train-job/1",
                                                 "config": {"seed": 5}, "summary": {}}))
    assert job.finished() is None
    (job.path / JOB_FILE).write_text("{cut short")
    assert job.finished() is None


def test_from_scratch_rounds_run_every_step_after_what_it_needs():
    holds = (50, 70, 100)
    rounds = plan_rounds(holds, SHIPPED_BUDGET)
    assert sorted(k for r in rounds for k, _, _ in r) == sorted(k for k, _, _ in plan_steps(holds))
    position = {key: i for i, r in enumerate(rounds) for key, _, _ in r}
    for key in position:
        assert all(position[dep] < position[key]
                   for dep in step_dependencies(key, holds, SHIPPED_BUDGET)), key
    keys = [[k for k, _, _ in r] for r in rounds]
    # every hold length's PCPs at once; then what needs only pcp-osl (TA-RP at the first
    # hold length only: the later ones start from it); then PeRP and TA-RP's curriculum
    assert keys[0] == [f"{p}-d{d}" for d in holds for p in ("pcp", "pcp-osl")]
    assert set(keys[1]) == {f"{s}-d{d}" for d in holds for s in ("dti-reaction", "dti-offset",
                                                                  "rp")} | {"ta-rp-d50"}
    assert set(keys[2]) == {"perp-d50", "perp-d70", "perp-d100", "ta-rp-d70", "ta-rp-d100"}
    assert keys[3] == ["score"] and len(keys) == 4
    # serially: one step a round, in plan order; finished steps are left out
    serial = plan_rounds(holds, SHIPPED_BUDGET, together=False)
    assert [r[0] for r in serial] == plan_steps(holds) and {len(r) for r in serial} == {1}
    later = plan_rounds(holds, SHIPPED_BUDGET, done={k for k in position if k != "score"})
    assert [[k for k, _, _ in r] for r in later] == [["score"]]


def test_train_makes_one_job_per_road_hold_length_and_seed(tmp_path):
    from carp_bench.experiments.train import train, train_jobs

    roads = ["carp/Ring-v0", "carp/Ring22-v0"]
    jobs = train_jobs("pcp", [50, 100], [0, 1], scenario=roads, updates=1, run_dir=tmp_path)
    assert [(j.config.scenario, j.config.hold_steps, j.config.seed) for j in jobs] == [
        (r, h, s) for r in roads for h in (50, 100) for s in (0, 1)]
    # several roads: each road's runs in a folder of its own, so they cannot collide
    assert {j.path.parent.parent.parent for j in jobs} == {tmp_path / r for r in roads}
    (one,) = train_jobs("rp", [70], [3], updates=2, num_envs=4, run_dir=tmp_path)
    assert one.path == tmp_path / "rp" / "d70" / "seed3"
    assert one.config.total_timesteps == 2 * 4 * 43  # updates x rings x holds an episode
    dti = train_jobs("dti", [50], [0], trait="both", epochs=3, run_dir=tmp_path)
    assert [j.key for j in dti] == ["dti-reaction/d50/seed0", "dti-offset/d50/seed0"]
    assert {j.config.epochs for j in dti} == {3}
    assert {j.config.scenario for j in dti} == {"carp/Ring-v1"}  # the default road's data
    on_v0 = train_jobs("dti", [50], [0], trait="offset", scenario="carp/Ring-v0", run_dir=tmp_path)
    assert [j.config.scenario for j in on_v0] == ["carp/Ring-v0"]  # --scenario is its data
    with pytest.raises(ValueError, match="--ship is for carp/Ring-v0 only"):
        train("dti", ship=True)  # (the default road's models would go to Ring-v0's folder)
    with pytest.raises(ValueError, match="what='sac' is invalid; allowed:"):
        train_jobs("sac")
    with pytest.raises(ValueError, match="--ship is for carp/Ring-v0 only"):
        train("pcp", scenario=roads, ship=True)
    with pytest.raises(ValueError, match="scenario=\\['carp/Ring-v0', 'carp/Ring-v0'\\] has "
                                         "'carp/Ring-v0' more than once; allowed: each "
                                         "scenario once"):
        train_jobs("pcp", scenario=["carp/Ring-v0", "carp/Ring-v0"])
    with pytest.raises(ValueError, match="seeds=\\[0, 1, 0\\] has 0 more than once"):
        train_jobs("pcp", [50], [0, 1, 0], run_dir=tmp_path)  # two jobs, one folder
    with pytest.raises(ValueError, match="scenario=\\[\\] is invalid; allowed: one or more"):
        train_jobs("pcp", scenario=[])
