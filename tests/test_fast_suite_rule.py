"""The fast suite's rule (pyproject.toml's ``slow`` marker) is checked, not only written:
``tests/conftest.py`` notes every SUMO and fresh interpreter a test starts, and a test
not marked slow that started one fails."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

import conftest


@pytest.mark.parametrize("argv,noted", [
    (["/nonexistent/bin/python3", "-c", "pass"], "a fresh interpreter (python3)"),
    (["/nonexistent/bin/carp-bench", "list"], "a fresh interpreter (carp-bench)"),
    (["/nonexistent/sumo/bin/netconvert", "--help"], "a real SUMO (netconvert)"),
    ("/nonexistent/bin/sumo --version", "a real SUMO (sumo)"),
])
def test_a_started_interpreter_or_sumo_program_is_noted(argv, noted):
    """(Programs that do not exist: noted as the start is asked for, nothing runs.)"""
    with pytest.raises(FileNotFoundError):
        subprocess.Popen(argv)
    try:
        assert conftest._STARTED == [noted]
    finally:
        conftest._STARTED.clear()  # (this test started nothing)


def test_other_programs_are_not_noted():
    with pytest.raises(FileNotFoundError):
        subprocess.Popen(["/nonexistent/bin/git", "status"])
    assert conftest._STARTED == []


def test_every_sumo_simulation_is_started_through_the_watched_method():
    """libsumo and TraCI simulations are started in ``SumoRingWorld._open`` only (SUMO's
    programs, netconvert included, through ``subprocess``); the rule watches both."""
    import inspect

    from carp_bench.world import sumo_world

    watched = sumo_world.SumoRingWorld._open
    assert watched.__qualname__.startswith("_watch_sumo_world")
    opening = inspect.getsource(watched.__wrapped__)
    package = "".join(p.read_text() for p in Path(sumo_world.__file__).parents[1].rglob("*.py"))
    for call in ("libsumo.start(", "_start_traci(["):
        assert package.count(call) == opening.count(call) == 1, call
    assert "traci.start(" not in package.replace("_start_traci(", "")
