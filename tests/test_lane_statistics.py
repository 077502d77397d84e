"""``carp_bench.experiments.lanes``: the traffic statistics of any road, every advised
vehicle held at the advice, and the module's table per scenario (the backends'
agreement itself is tested in ``tests/test_highway_world.py`` and ``tests/test_sumo.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from carp_bench.experiments.lanes import STATISTICS, main, traffic_statistics


def test_every_advised_vehicle_is_held_and_the_compiled_backend_gives_numpys_numbers():
    # carp/RingTwoLane-v1: 18 advised vehicles that change lanes, so commands (rings, 18)
    stats = {b: traffic_statistics("carp/RingTwoLane-v1", b, [0, 1], horizon_steps=30)
             for b in ("numba", "numpy")}
    for key in STATISTICS:
        assert stats["numpy"][key].shape == (2,)
        np.testing.assert_array_equal(stats["numba"][key], stats["numpy"][key], err_msg=key)
    assert (stats["numpy"]["warm_advised_moved"] > 0).all()  # they change lanes here
    # on version 0 the one advised vehicle keeps its lane while the humans change
    v0 = traffic_statistics("carp/RingTwoLane-v0", "numpy", [0, 1], horizon_steps=30)
    assert (v0["warm_advised_moved"] == 0).all() and (v0["warm_lc_rate"] > 0).all()


@pytest.mark.slow  # a real SUMO (whole suite, CI)
def test_main_prints_a_table_per_scenario_with_the_backends_that_simulate_it(capsys):
    main(["carp/Merge-v1", "carp/Ring-v1", "--seeds", "2", "--horizon-steps", "20"])
    out = capsys.readouterr().out
    assert "carp/Merge-v1, seeds 0-1, 20 horizon steps with 6 advised vehicles at 9 m/s" in out
    assert "carp/Ring-v1, seeds 0-1, 20 horizon steps with 1 advised vehicle at 9 m/s" in out
    merge = out.split("carp/Merge-v1, seeds")[1].split("carp/Ring-v1")[0]
    header = next(line for line in merge.splitlines() if line.startswith("statistic"))
    assert header.split()[-2:] == ["numba", "numpy"]  # no merge lane on highway or SUMO
    assert all(what in merge for what in STATISTICS.values())


def test_main_leaves_out_a_backend_whose_extra_is_missing_and_says_how_to_add_it(
        capsys, monkeypatch):
    import sys

    for module in ("highway_env", "libsumo"):  # as if not installed (their find_spec fails)
        monkeypatch.setitem(sys.modules, module, None)
    main(["carp/Ring-v1", "--seeds", "1", "--horizon-steps", "10"])
    out = capsys.readouterr().out
    assert ("carp/Ring-v1 on highway: left out (backend='highway' needs highway_env (the "
            "'highway' extra), which is not installed: pip install ") in out
    assert "carp/Ring-v1 on sumo: left out (backend='sumo' needs libsumo" in out
    header = next(line for line in out.splitlines() if line.startswith("statistic"))
    assert header.split()[-2:] == ["numba", "numpy"]
