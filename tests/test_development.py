"""The development protocol (SPEC section 13): disjoint from every board by construction,
and the only source of the episodes that training, selection and sweeps read."""

from __future__ import annotations

import numpy as np
import pytest

from scratch_run import SeedSpy

from carp_bench.development import (
    DEV_SEED_OFFSET, STREAMS, development_episodes, development_seed_root, development_seeds,
    is_development_seed, training_seeder,
)


def _board_seeds() -> dict[str, set[int]]:
    from carp_bench.leaderboard.protocol import board_protocols

    return {board: {e.seed for e in p.episodes} for board, p in board_protocols().items()}


def test_every_board_seed_lies_below_every_development_seed():
    boards = _board_seeds()
    assert "carp/Ring-v0" in boards and all(boards.values())
    for board, seeds in boards.items():
        assert all(0 <= s < DEV_SEED_OFFSET for s in seeds), board
    # a board's construction, SeedSequence(root).generate_state(n), cannot leave [0, 2**32)
    from carp_bench.leaderboard.protocol import stratified_episodes

    for root in (0, 20260, 2**63 - 1):
        assert max(e.seed for e in stratified_episodes(root, 500)) < DEV_SEED_OFFSET
    for stream in STREAMS:
        seeds = development_seeds("carp/Ring-v0", 500, stream)
        assert all(is_development_seed(s) for s in seeds)
        assert min(seeds) >= DEV_SEED_OFFSET and max(seeds) < 2 * DEV_SEED_OFFSET


def test_scenarios_and_streams_have_their_own_episodes():
    from carp_bench.scenarios import scenario_ids

    ids = scenario_ids()
    roots = {development_seed_root(sid) for sid in ids}
    assert len(roots) == len(ids)
    assert development_seed_root("carp/Ring-v0") != development_seed_root("carp/Ring-v1")
    firsts = {stream: development_seeds("carp/Ring-v0", 10, stream) for stream in STREAMS}
    assert len({s for seeds in firsts.values() for s in seeds}) == 10 * len(STREAMS)
    assert development_seeds("carp/Ring-v0", 10, "dti", run=0) != \
        development_seeds("carp/Ring-v0", 10, "dti", run=1)
    seeds, traits = development_episodes("carp/Ring-v0", 35)
    assert seeds[:10] == firsts["validation"]  # the default stream; a longer list extends it
    assert len({(t.reaction_time_s, t.offset_mps) for t in traits}) == 35  # stratified
    with pytest.raises(ValueError, match=r"stream='test' is invalid; allowed: \["):
        development_seeds("carp/Ring-v0", 3, "test")
    with pytest.raises(ValueError, match="run=-1 is invalid; allowed: an int >= 0"):
        development_seeds("carp/Ring-v0", 3, "dti", run=-1)
    with pytest.raises(ValueError, match="ring=1.5 is invalid; allowed: an int >= 0"):
        training_seeder("carp/Ring-v0", 0, 1.5)


def test_a_training_ring_draws_the_same_development_seeds_again():
    a, b = training_seeder("carp/Ring-v0", 3, 1), training_seeder("carp/Ring-v0", 3, 1)
    first = [a() for _ in range(50)]
    assert first == [b() for _ in range(50)]
    assert all(is_development_seed(s) for s in first)
    assert first != [training_seeder("carp/Ring-v0", 3, 2)() for _ in range(50)]
    assert first != [training_seeder("carp/Ring-v1", 3, 1)() for _ in range(50)]
    state = a.state
    ahead = a.peek()
    assert a() == ahead
    a.state = state  # what a resumed run restores
    assert a() == ahead
    assert a(7) == 7  # an explicit seed is used as it is


def _assert_development(seeds: list[int], boards: dict[str, set[int]]) -> None:
    assert seeds
    outside = sorted({s for s in seeds if not is_development_seed(s)})
    assert not outside, f"{len(outside)} seeds outside the development range: {outside[:5]}"
    for board, board_seeds in boards.items():
        assert not board_seeds & set(seeds), board


def test_the_spy_sees_a_board_episode(monkeypatch):
    """The spy below would catch a board seed: scoring a board episode goes through it."""
    from carp_bench.leaderboard.protocol import get_protocol
    from carp_bench.evaluation import evaluate
    from carp_bench.policies import ConstantAdvice

    spy = SeedSpy(monkeypatch)
    seed = get_protocol("carp/Ring-v0").episodes[0].seed
    evaluate(ConstantAdvice(8.0), "carp/Ring-v0", 100, seeds=[seed], backend="numpy",
             progress=False)
    assert spy.seeds == [seed]


@pytest.mark.slow
@pytest.mark.xdist_group("tiny-scratch")  # the session's tiny run: with its other users
def test_no_training_or_selection_path_draws_a_board_seed(tiny_scratch, monkeypatch):
    """A tiny from-scratch run (PCP and pcp-osl with validation and select_best, the DTI
    data and models, RP, TA-RP and PeRP), the OSL sweep and the shared advisor's training
    draw only development seeds. Only the from-scratch run's last step, the scoring of
    what it trained on Table 1's episodes, reads other episodes: it is a score, not a
    choice. (The session's tiny run, tests/scratch_run.py, is trained with the spy on; the
    spy leaves out the seeds of that scoring.)"""
    from carp_bench.evaluation import osl_sweep
    from carp_bench.experiments.from_scratch import TINY_BUDGET
    from carp_bench.training.shared import SharedAdvisorConfig, train_shared_advisor

    boards = _board_seeds()
    state = tiny_scratch["state"]
    assert "score" in state["done"] and state["scenario"] == "carp/Ring-v1"
    validation = development_seeds("carp/Ring-v1", TINY_BUDGET.validation_episodes)
    assert set(validation) <= set(tiny_scratch["seeds"])  # validate() read the validation stream
    _assert_development(tiny_scratch["seeds"], boards)

    spy = SeedSpy(monkeypatch)
    osl_sweep("carp/Ring-v0", 100, [6.0, 9.0], episodes=2, backend="numpy", progress=False)
    assert spy.seeds == development_seeds("carp/Ring-v0", 2, "sweep") * 2
    _assert_development(spy.seeds, boards)

    spy.seeds.clear()
    cfg = SharedAdvisorConfig(hold_steps=100, n_copies=2, total_timesteps=64, n_steps=8,
                              batch_size=16, algo="ppo", n_epochs=1)
    train_shared_advisor(cfg, progress=False)
    _assert_development(spy.seeds, boards)
    assert np.unique(spy.seeds).size >= 2  # one episode per copy at least
