"""Training runs as independent jobs, on any executor of :mod:`carp_bench.executors`.

A :class:`TrainJob` is one training run (one RL seed of one hold length, or one DTI
model) and everything it needs, as plain data: it can run in this process, in a local
worker process or as a Ray task, with the same result, since a run depends only on its
config (every generator is seeded from it; torch runs one thread).

Each job writes into its own folder (:attr:`TrainJob.path`); when the trainer is done it
writes ``job.json`` there, atomically (a temporary file renamed), holding the config and
the trainer's summary. A job run again with ``resume`` whose ``job.json`` holds the same
config is not trained again (its stored summary is returned); one that was interrupted
continues from its last checkpoint (:func:`carp_bench.training.rl.train_rl`'s ``resume``).
So a set of jobs interrupted anywhere is finished by running the same set again, and a
job whose folder was deleted is the only one that runs.

On Ray, the workers read the inputs (a base PCP, DTI models) and write the outputs
where the paths say, so the run folder must be on a filesystem every node of the
cluster sees (a local cluster, or a shared mount); a worker that cannot see it fails the
job with a message saying so.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

from carp_bench.training.configs import DTIConfig, PCPConfig, ResidualConfig, config_to_json

__all__ = ["TrainJob", "run_job", "run_jobs", "JOB_FILE"]

#: The file a finished job leaves in its folder.
JOB_FILE = "job.json"
_FORMAT = "carp-bench-train-job/1"


@dataclass(frozen=True)
class TrainJob:
    """One training run.

    ``config`` is a :class:`PCPConfig` or :class:`ResidualConfig` (trained by
    :func:`~carp_bench.training.rl.train_rl` into ``root/<name>/d<δ>/seed<k>/``) or a
    :class:`DTIConfig` (trained by :func:`~carp_bench.training.dti.train_dti` into
    ``root/dti-<trait>/d<δ>/seed<k>/``). ``root`` must exist before the job runs.
    ``resume``: skip the job if it finished with this config, continue it from its
    checkpoint if it was interrupted (otherwise it trains afresh). ``cwd``: the working
    directory relative paths (``root``, the config's ``base_path`` ...) mean, the
    caller's (:func:`run_jobs` sets it), so a worker started elsewhere (Ray's) reads
    and writes the same files; None: the worker's own.
    """

    config: PCPConfig | ResidualConfig | DTIConfig
    root: str
    resume: bool = True
    tensorboard: bool = False
    cwd: str | None = None

    @property
    def name(self) -> str:
        """The baseline's name: ``pcp``, ``pcp-osl``, ``rp``, ``ta-rp``, ``perp`` or
        ``dti-<trait>``."""
        if isinstance(self.config, DTIConfig):
            return f"dti-{self.config.trait}"
        from carp_bench.training.rl import baseline_name

        return baseline_name(self.config)

    @property
    def key(self) -> str:
        """``<name>/d<δ>/seed<k>``: the job's folder under ``root``."""
        return f"{self.name}/d{self.config.hold_steps}/seed{self.config.seed}"

    @property
    def path(self) -> Path:
        return Path(self.root) / self.key

    def finished(self) -> dict | None:
        """The stored summary where this job finished with this config, else None."""
        try:
            done = json.loads((self.path / JOB_FILE).read_text())
        except (OSError, ValueError):
            return None
        if done.get("format") != _FORMAT or done.get("config") != json.loads(config_to_json(self.config)):
            return None
        return done["summary"]


def run_job(job: TrainJob, progress: bool = False) -> dict:
    """Run (or skip, see :class:`TrainJob`) one job: ``{"key", "ran", "summary"}``,
    ``ran`` false where a finished run was found. A module-level function of plain data,
    so every executor can run it."""
    here = os.getcwd()
    if job.cwd is not None and job.cwd != here:
        if not Path(job.cwd).is_dir():
            raise FileNotFoundError(_unseen(job.cwd))
        os.chdir(job.cwd)
    try:
        return _run_here(job, progress)
    finally:
        if os.getcwd() != here:
            os.chdir(here)


def _unseen(path) -> str:
    return (f"{path} does not exist on this machine ({os.uname().nodename}); training jobs "
            "read and write their folders in place: create the run folder first, and on a "
            "Ray cluster put it on a filesystem every node sees")


def _run_here(job: TrainJob, progress: bool) -> dict:
    if not Path(job.root).is_dir():
        raise FileNotFoundError(_unseen(Path(job.root).resolve()))
    if job.resume and (summary := job.finished()) is not None:
        return {"key": job.key, "path": str(job.path), "ran": False, "summary": summary}
    (job.path / JOB_FILE).unlink(missing_ok=True)  # from here on the folder is not finished
    cfg = job.config
    if isinstance(cfg, DTIConfig):
        from carp_bench.training.dti import train_dti

        summary = train_dti(cfg, job.path, progress=progress)
    else:
        from carp_bench.training.rl import train_rl

        summary = train_rl(cfg, Path(job.root), resume=job.resume, tensorboard=job.tensorboard,
                           progress=progress)
    record = {"format": _FORMAT, "key": job.key, "config": json.loads(config_to_json(cfg)),
              "summary": summary}
    tmp = job.path / (JOB_FILE + ".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(job.path / JOB_FILE)  # atomic: the job is finished or it is not
    return {"key": job.key, "path": str(job.path), "ran": True, "summary": summary}


def _run_quietly(job: TrainJob) -> dict:
    return run_job(job, progress=False)


def _run_with_progress(job: TrainJob) -> dict:
    return run_job(job, progress=True)


def run_jobs(jobs: Sequence[TrainJob], executor: str = "serial", workers: int | None = None,
             address: str | None = None, progress: bool = True) -> list[dict]:
    """Run every job (:func:`run_job`) on ``executor`` (``serial``, ``local`` or ``ray``,
    with ``workers`` and ``address`` as in :func:`carp_bench.executors.map_unordered`);
    return their results in the order of ``jobs``. Folders must be distinct. ``progress``
    shows the trainers' bars with the serial executor only (the others run many at
    once). An exception of any job propagates (the jobs that finished stay finished)."""
    from carp_bench.executors import map_unordered

    cwd = os.getcwd()
    jobs = [j if j.cwd is not None else replace(j, cwd=cwd) for j in jobs]
    paths = [str(j.path) for j in jobs]
    if len(set(paths)) != len(paths):
        raise ValueError(f"jobs share folders {sorted({p for p in paths if paths.count(p) > 1})}; "
                         "allowed: one job per folder")
    for job in jobs:
        (Path(job.cwd) / job.root).mkdir(parents=True, exist_ok=True)
    fn = _run_with_progress if progress and executor == "serial" else _run_quietly
    by_path = {r["path"]: r for r in map_unordered(fn, jobs, executor, workers, address)}
    return [by_path[p] for p in paths]
