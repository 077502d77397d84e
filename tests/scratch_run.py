"""What the tests of a tiny from-scratch run share (no tests here): the one run of a test
session, and the spy on the seeds it draws.

One tiny run from scratch on carp/Ring-v1 at δ = 100 (``TINY_BUDGET``: PCP and pcp-osl,
the two DTI models, RP, TA-RP and PeRP with two seeds each, the scoring) is what four
modules check: ``test_from_scratch.py`` (the order of its steps, its resume, that it
writes only into its folder), ``test_development.py`` (that it draws only development
seeds), ``test_recipes.py`` (every seed scored on the board's episodes) and
``test_training_ray.py`` (the serial weights that the same run on Ray must give). It is
trained once per test session, by :func:`tiny_scratch_run`: interrupted before its RP
step and resumed with the same call (the steps are separate seeded jobs, so the resumed
run is the uninterrupted one: ``test_training_ray.py`` compares an uninterrupted run on
Ray with it), in an empty working directory, with the seed of every episode it makes
recorded (:class:`SeedSpy`).

Under pytest-xdist the first worker that needs the run trains it, holding a lock file
(``flock``), into the session's temporary folder above the workers' own; a worker that asks
meanwhile waits on the lock, and then, as one that asks later, reads what it left.
The tests must not write into the run's folder (they copy it first).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "carp_bench"
#: The run's scenario and hold length.
SCENARIO, HOLD = "carp/Ring-v1", 100
#: The step before which the first call stops (the steps before it are then done).
INTERRUPTED_AT = "rp-d100"


class SeedSpy:
    """Records the seed of every episode whose streams are made (the one place every
    episode of every view, runner and training env gets its randomness), except those
    drawn inside ``skip`` (function names of ``module``: the scoring of a finished run)."""

    def __init__(self, monkeypatch, skip: tuple[str, str] | None = None) -> None:
        from carp_bench.envs import seeding

        self.seeds: list[int] = []
        self.original = seeding.episode_streams
        self.skip = skip
        for name, module in list(sys.modules.items()):
            if name.startswith("carp_bench") and \
                    getattr(module, "episode_streams", None) is self.original:
                monkeypatch.setattr(module, "episode_streams", self)

    def _skipped(self) -> bool:
        frame = sys._getframe(2)
        while frame is not None and self.skip is not None:
            if (frame.f_code.co_name == self.skip[1]
                    and frame.f_globals.get("__name__") == self.skip[0]):
                return True
            frame = frame.f_back
        return False

    def __call__(self, seed, num_advised):
        if not self._skipped():
            self.seeds.append(int(seed))
        return self.original(seed, num_advised)


def tree_digest(root: Path) -> str:
    """sha256 over the relative path and bytes of every file under ``root``."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(root)).encode() + p.read_bytes())
    return h.hexdigest()


class _Interrupt(Exception):
    pass


def _train(root: Path) -> dict:
    """The run into ``root / "scratch"`` (from the empty ``root / "cwd"``), and what each
    of its two calls saw and left, as :func:`tiny_scratch_run` returns it."""
    import pytest

    from carp_bench.experiments.from_scratch import TINY_BUDGET, run_from_scratch

    work, out = root / "cwd", root / "scratch"
    work.mkdir(parents=True)
    run = {"out": str(out), "shipped_before": tree_digest(PACKAGE / "_baselines"),
           "started": [], "interrupted": False}

    def stop_at_rp(key, i, n):
        if key == INTERRUPTED_AT:
            raise _Interrupt

    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(work)
        # the scoring of what the run trained reads the board's episodes: a score, not a choice
        spy = SeedSpy(mp, skip=("carp_bench.experiments.from_scratch", "_score"))
        try:
            run_from_scratch(out, (HOLD,), TINY_BUDGET, progress=False, on_step=stop_at_rp,
                             scenario=SCENARIO)
        except _Interrupt:
            run["interrupted"] = True
        run["state_after_interrupt"] = json.loads((out / "progress.json").read_text())
        # the weights the resume must leave as they are
        shutil.copy2(out / "pcp" / "d100" / "policy.safetensors", root / "pcp-after-interrupt")
        run["pcp_after_interrupt"] = str(root / "pcp-after-interrupt")
        state = run_from_scratch(out, (HOLD,), TINY_BUDGET, progress=False, scenario=SCENARIO,
                                 on_step=lambda key, i, n: run["started"].append(key))
        run["state"] = json.loads(json.dumps(state))  # as progress.json holds it
        run["cwd_after"] = os.listdir(work)
        run["seeds"] = spy.seeds
    run["shipped_after"] = tree_digest(PACKAGE / "_baselines")
    return run


_RUN: dict | None = None


def tiny_scratch_run(tmp_path_factory, config) -> dict:
    """The session's tiny run from scratch, trained on the first call (see the module's
    docstring). A dict: ``out`` (the run's folder: read it, do not write into it),
    ``interrupted`` (whether the interrupt before RP stopped the first call),
    ``state_after_interrupt`` (progress.json then), ``pcp_after_interrupt`` (a copy of
    PCP's weights then), ``started`` (the steps the resume ran), ``state`` (what the
    resume returned), ``cwd_after`` (the working directory's listing after both calls),
    ``shipped_before``/``shipped_after`` (:func:`tree_digest` of the package's shipped
    baselines), ``seeds`` (every episode seed the two calls drew but the scoring's)."""
    global _RUN
    if _RUN is not None:
        return _RUN
    try:
        import fcntl
    except ImportError:  # (not on Windows: there each worker trains its own)
        fcntl = None
    # the id xdist gives this session's workers (the same in each, another each session)
    session = getattr(config, "workerinput", {}).get("testrunuid")
    if session is None or fcntl is None:
        _RUN = json.loads(json.dumps(_train(tmp_path_factory.mktemp("tiny-scratch"))))
        return _RUN
    # the session's folder, above each worker's own (pytest-N/popen-gwK, or --basetemp's)
    root = tmp_path_factory.getbasetemp().parent / f"tiny-scratch-{session}"
    record = root / "run.json"
    with open(str(root) + ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not record.is_file():  # not trained yet (or its training failed)
            if root.exists():
                shutil.rmtree(root)
            run = _train(root)
            record.write_text(json.dumps(run))
    _RUN = json.loads(record.read_text())
    return _RUN
