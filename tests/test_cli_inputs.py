"""Command-line options are checked as they are read, before the work: an output path
that cannot be written, an option the command would ignore, a budget of 0, a NaN
(found by trying to break the CLI; each case ran its work and then failed, or ran
another job than the one asked for)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from carp_bench.cli import main

R = Path(__file__).resolve().parents[1] / "carp_bench" / "_baselines"


def _error(capsys, argv) -> str:
    """The error a command exits with, status 2: argparse's (an option's type refused it,
    as the arguments are read) or the command's own."""
    try:
        status = main(argv)
    except SystemExit as exit_:
        status = exit_.code
    assert status == 2
    return capsys.readouterr().err


def test_an_output_that_cannot_be_written_is_refused_before_the_work(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert "argument --out: " + repr(str(a_file)) + " is a file; allowed: a folder" in _error(
        capsys, ["penetration", "--policy", "osl", "--rates", "0.1", "--out", str(a_file)])
    assert "is a file, not a folder" in _error(
        capsys, ["osl-sweep", "--json", str(a_file / "x.json")])
    assert "argument --out: " + repr(str(tmp_path)) + " is a folder; allowed: a file path" in \
        _error(capsys, ["drive", "--policy", "osl", "--headless", "--out", str(tmp_path)])
    assert "argument --markdown: " in _error(
        capsys, ["reproduce", "per-offset", "--markdown", str(tmp_path)])


def test_a_json_output_makes_its_folders(tmp_path, capsys):
    out = tmp_path / "new" / "deeper" / "curve.json"
    assert main(["osl-sweep", "--speeds", "7:7:1", "--episodes", "1", "--no-progress",
                 "--json", str(out)]) == 0
    assert json.loads(out.read_text())["best_speed_mps"] == 7.0
    assert f"wrote {out}" in capsys.readouterr().out


def test_reproduce_refuses_what_a_table_would_ignore_and_writes_every_tables_json(
        tmp_path, capsys, monkeypatch):
    err = _error(capsys, ["reproduce", "version1", "--markdown", str(tmp_path / "v1.md")])
    assert "--markdown is not read by `reproduce version1` (it would be ignored); allowed: " \
           "--markdown with ['table1', 'per-offset'" in err
    assert "--budget is not read by `reproduce table1`" in _error(
        capsys, ["reproduce", "table1", "--budget", "tiny"])
    assert "--seed is not read by `reproduce transfer`" in _error(
        capsys, ["reproduce", "transfer", "--seed", "3"])
    assert "--hold-steps [70, 100] is invalid for version1" in _error(
        capsys, ["reproduce", "version1", "--hold-steps", "70", "100"])
    monkeypatch.chdir(Path(__file__).resolve().parents[1])  # the committed boards
    out = tmp_path / "po" / "per-offset.json"
    assert main(["reproduce", "per-offset", "--json", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["table"] == "per-offset" and written["data"]
    assert f"wrote {out}" in capsys.readouterr().out


def test_training_budgets_of_zero_are_refused_not_read_as_the_default(capsys):
    from carp_bench.experiments.train import train_jobs
    from carp_bench.training.configs import DTIConfig, PCPConfig, ResidualConfig

    for flag in ("--updates", "--timesteps", "--num-envs"):
        assert f"argument {flag}: '0' is invalid; allowed: an int >= 1" in _error(
            capsys, ["train", "pcp", flag, "0"])
    assert "argument --epochs: '-1' is invalid" in _error(capsys, ["train", "dti", "--epochs", "-1"])
    assert "argument --log-std-init: 'nan' is invalid; allowed: a finite number" in _error(
        capsys, ["train", "rp", "--log-std-init", "nan"])
    with pytest.raises(ValueError, match=r"updates=0 is invalid; allowed: an int >= 1, or None"):
        train_jobs("pcp", updates=0)
    for make, match in ((lambda: PCPConfig(num_envs=0), "num_envs=0 is invalid"),
                        (lambda: PCPConfig(total_timesteps=-5), "total_timesteps=-5 is invalid"),
                        (lambda: ResidualConfig(log_std_init=math.nan), "log_std_init=nan is"),
                        (lambda: DTIConfig(epochs=0), "epochs=0 is invalid"),
                        (lambda: DTIConfig(episodes_per_value=0), "episodes_per_value=0 is")):
        with pytest.raises(ValueError, match=match):
            make()
    assert PCPConfig(eval_episodes=0).eval_episodes == 0  # no validation: allowed


def test_plot_names_a_bad_result_file_and_refuses_mismatched_dti_folders(tmp_path, capsys):
    pytest.importorskip("matplotlib", reason="the viz extra draws the figures")
    empty = tmp_path / "empty.json"
    empty.write_text("{}")
    for path, why in ((tmp_path / "nope.json", "not readable JSON (FileNotFoundError"),
                      (empty, "not a carp-bench result (its format field)")):
        assert f"result file {str(path)!r} is invalid: {why}" in _error(
            capsys, ["plot", "speed-time", str(path), "--episode", "1"])
    swapped = ["plot", "dti-latents", "--path", str(R / "dti-offset" / "d50"),
               str(R / "dti-reaction" / "d50"), "--out", str(tmp_path / "x.png")]
    assert "holds the DTI model of trait='offset' at δ = 50; allowed: the 'reaction' " \
           "model at δ = 50" in _error(capsys, swapped)
    assert "--hold-steps 37 has no shipped DTI models; allowed: --hold-steps in [50, 70, 100]" \
        in _error(capsys, ["plot", "dti-latents", "--hold-steps", "37"])
    assert "plot dti-latents takes no RESULT" in _error(
        capsys, ["plot", "dti-latents", str(empty)])
    assert not (tmp_path / "x.png").exists()


def test_a_scripted_participant_refuses_a_nan_offset(capsys):
    from carp_bench.human.input import ScriptedParticipant

    assert "argument --scripted-offset: 'nan' is invalid; allowed: a finite number" in _error(
        capsys, ["drive", "--policy", "osl", "--headless", "--scripted-offset", "nan"])
    with pytest.raises(ValueError, match=r"offset_mps=nan is invalid; allowed: a number of m/s "
                                         r"in \[-35, 35\]"):
        ScriptedParticipant(offset_mps=math.nan)


def test_the_penetration_table_heads_the_all_vehicle_std_as_such():
    """Its column is ``system_speed_std_mps``, the board's "all-vehicle σ"; headed "speed
    spread" it read as the board's other column of that name."""
    from carp_bench.experiments.penetration import format_sweep

    row = {"policy": "osl", "rate": 0.1, "num_advised": 4, "episodes": 2, "failed": 0,
           "collisions_mean": 0.0}
    for key in ("system_mean_speed_mps", "system_speed_std_mps", "ego_cf_mean"):
        row.update({f"{key}_mean": 1.0, f"{key}_ci_low": 0.5, f"{key}_ci_high": 1.5})
    table = format_sweep([row])
    assert "all-vehicle σ [m/s]" in table and "speed spread" not in table


def test_a_paired_interval_of_one_episode_is_refused_not_printed_as_nan(capsys):
    """Before: "+0.162 ± nan (95 % CI [+nan, +nan])" and numpy's degrees-of-freedom
    warning."""
    assert "--episodes 1 is invalid with several speeds: the paired difference" in _error(
        capsys, ["constant-sweep", "--speeds", "6:7:1", "--episodes", "1", "--hold-steps", "50"])
    assert "--episodes 1 is invalid: a paired difference needs two episodes" in _error(
        capsys, ["reproduce", "version1", "--episodes", "1"])


def test_executor_options_the_executor_does_not_read_are_refused(tmp_path, capsys):
    """Before: ``penetration --executor serial --workers 3 --address 1.2.3.4:6379`` ran
    serially, both options ignored."""
    sweep = ["penetration", "--policy", "osl", "--rates", "0.1", "--episodes", "1",
             "--out", str(tmp_path / "p")]
    assert "--address is for --executor ray (got --executor local)" in _error(
        capsys, sweep + ["--address", "1.2.3.4:6379"])
    assert "--workers is for --executor local or ray (got --executor serial" in _error(
        capsys, sweep + ["--executor", "serial", "--workers", "3"])
    assert not (tmp_path / "p").exists()


@pytest.mark.needs("train")
def test_an_export_folder_around_the_run_folder_is_refused_before_training(tmp_path):
    """``train rp --out runs/rp`` (the tutorial's line) exported ``runs/rp/d50/`` around
    the run's own ``runs/rp/d50/seed0/`` checkpoints, and ``submit runs/rp`` refused them
    as pickles, after the training."""
    from carp_bench.experiments.train import train

    runs = tmp_path / "runs"
    with pytest.raises(ValueError, match=r"would put the exported folder .*d50 around the run "
                                         r"folder .*seed0 .*allowed: an --out outside"):
        train("rp", (50,), (0,), updates=1, num_envs=2, run_dir=runs, out=runs / "rp",
              progress=False)
    assert not (runs / "rp").exists()


def test_an_output_this_user_cannot_write_is_refused_before_the_work(tmp_path, capsys,
                                                                    monkeypatch):
    """(Permissions are taken from ``os.access``, made to say no here: the tests may run as
    root, whom the file system lets write anywhere.)"""
    import os

    import carp_bench.cli.common as common

    locked, kept = tmp_path / "locked", tmp_path / "kept.json"
    locked.mkdir()
    kept.write_text("{}")
    real = os.access
    monkeypatch.setattr(common.os, "access", lambda p, mode: real(p, mode) and Path(p) not in
                        (locked, kept))
    sweep = ["penetration", "--policy", "osl", "--rates", "0.1"]
    assert f"argument --out: {str(locked)!r} is a folder this user cannot write to" in _error(
        capsys, sweep + ["--out", str(locked)])
    assert f"{str(locked)!r} is a folder this user cannot write to" in _error(
        capsys, sweep + ["--out", str(locked / "new" / "sweep")])
    assert f"argument --json: {str(kept)!r} is a file this user cannot write to" in _error(
        capsys, ["osl-sweep", "--json", str(kept)])
    assert f"{str(locked)!r} is a folder this user cannot write to; allowed: a file path" in \
        _error(capsys, ["osl-sweep", "--json", str(locked / "curve.json")])


@pytest.mark.parametrize("argv,flag,twice", [
    (["evaluate", "osl", "--hold-steps", "50", "70", "50"], "--hold-steps [50, 70, 50]", "50"),
    (["evaluate", "osl", "--scenario", "carp/Ring-v0", "carp/Ring-v0"],
     "--scenario ['carp/Ring-v0', 'carp/Ring-v0']", "'carp/Ring-v0'"),
    (["constant-sweep", "--hold-steps", "50", "50", "--episodes", "2"], "--hold-steps [50, 50]",
     "50"),
    (["submit", "--builtin", "osl", "--hold-steps", "70", "70"], "--hold-steps [70, 70]", "70"),
    (["reproduce", "table1", "--hold-steps", "100", "100"], "--hold-steps [100, 100]", "100"),
    (["train", "pcp", "--seeds", "3", "3"], "--seeds [3, 3]", "3"),
    (["train", "rp", "--hold-steps", "50", "50"], "--hold-steps [50, 50]", "50"),
    (["penetration", "--rates", "0.1,0.25,0.1", "--out", "unused"], "--rates [0.1, 0.25, 0.1]",
     "0.1"),
])
def test_a_value_given_twice_is_refused_before_the_work(argv, flag, twice, capsys, tmp_path,
                                                        monkeypatch):
    """A hold length, seed, rate or scenario given twice ran the same episodes (or the same
    training job, into the same folder) twice, and a summary counted the copies as new."""
    monkeypatch.chdir(tmp_path)
    said = _error(capsys, argv)
    assert f"error: {flag} has {twice} more than once; allowed: each " in said
    assert list(tmp_path.iterdir()) == []  # nothing trained, scored or written


def test_distinct_names_every_repeated_value_once_in_order():
    import numpy as np

    from carp_bench.validation import distinct

    assert distinct(np.array([70, 50]), "holds", "hold length") == [70, 50]
    with pytest.raises(ValueError, match=r"^holds=\[50, 70, 50, 70, 50\] has 50, 70 more than "
                                         r"once; allowed: each hold length once$"):
        distinct(np.array([50, 70, 50, 70, 50]), "holds", "hold length")


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, a folder "
                    "where no file can be made whoever runs the test")
def test_an_output_where_the_file_system_makes_no_file_is_refused_before_the_work(capsys):
    """``os.access`` says yes to root everywhere, /proc included, so a file is tried
    (another user is refused by ``os.access`` already)."""
    why = "(where no file can be made|this user cannot write to)"
    assert re.search(f"argument --json: '/proc/x.json' cannot be written: '/proc' is a folder "
                     f"{why}", _error(capsys, ["osl-sweep", "--json", "/proc/x.json"]))
    assert re.search(f"argument --out: '/proc' is a folder {why}", _error(
        capsys, ["penetration", "--policy", "osl", "--rates", "0.1", "--out", "/proc"]))


@pytest.mark.parametrize("argv,said", [
    (["evaluate", "osl", "--speed", "nan", "--episodes", "1"], "--speed nan is invalid"),
    (["evaluate", "oracle-offset", "--reaction-time", "-1", "--episodes", "1"],
     "--reaction-time -1.0 is invalid; allowed: a number >= 0"),
    (["submit", "--builtin", "osl", "--episodes", "0"], "--episodes 0 is invalid; allowed: 1..100"),
    (["submit", "--builtin", "osl", "--step-budget-s", "-1"],
     "--step-budget-s -1.0 is invalid; allowed: a number > 0"),
    (["train-shared", "--penetration", "2"], "--penetration 2.0 is invalid; allowed: a fraction"),
    (["penetration", "--policy", "osl", "--rates", "2"], "--rates 2.0 is invalid"),
    (["train", "rp", "--train-num-advised", "99"], "--train-num-advised 99 is invalid"),
    (["submit", "--builtin", "nosuch"], "--builtin 'nosuch' is unknown"),
    (["export-sb3", "/nonexistent/model.zip", "--name", "x", "--authors", "A", "--contact",
      "a@example.org"], "model '/nonexistent/model.zip' is not a file"),
    (["train", "rp", "--base-speed", "nan"], "--base-speed nan is invalid"),
    (["train", "rp", "--base", "/nonexistent/base"],
     "--base '/nonexistent/base' holds no base PCP"),
    (["train", "rp", "--start-from", "/nonexistent/checkpoint.zip"],
     "--start-from '/nonexistent/checkpoint.zip' is not a file"),
    (["drive", "--policy", "osl", "--headless", "--input", "scripted", "--band", "-1"],
     "--band -1.0 is invalid; allowed: a number > 0"),
    (["drive", "--policy", "osl", "--headless", "--input", "scripted", "--trial-s", "10",
      "--warmup-s", "0", "--hold-steps", "200"],
     "--hold-steps 200 does not fit the trial: --warmup-s 0 and --trial-s 10 make 100 steps"),
])
def test_a_refused_value_is_named_by_the_flag_that_set_it(argv, said, capsys, tmp_path):
    """The package's checks name their Python parameters (``speed_mps=nan``); the command
    line names the flag the user typed instead, the parameter's own or the one that feeds it
    (the parameters checked once, where they are used)."""
    if argv[0] in ("train", "train-shared", "submit", "penetration"):
        argv = argv + ["--out", str(tmp_path / "out")]
    elif argv[0] == "export-sb3":
        argv = argv[:2] + [str(tmp_path / "out")] + argv[2:]
    err = _error(capsys, argv)
    assert said in err
    assert "=" not in err.split(" is ")[0], err  # no parameter=value left


def test_only_a_flags_own_parameter_is_renamed():
    from carp_bench.cli.common import Flag, in_cli_words

    flags = {"trial_s": Flag("--trial-s", "trial_s"),
             "overwrite": Flag("--overwrite", "overwrite", switch=True),
             "holds": Flag("--hold-steps", "hold_steps")}
    assert in_cli_words("trial_s=-1.0 is invalid", flags) == "--trial-s -1.0 is invalid"
    assert in_cli_words("holds=[7] is invalid", flags) == "--hold-steps [7] is invalid"
    assert in_cli_words("or overwrite=True", flags) == "or --overwrite"
    for kept in ("design.trial_s=3 is invalid", "--trial-s=3 is invalid", "my_trial_s=3",
                 "trial_s is the trial's length"):
        assert in_cli_words(kept, flags) == kept


def test_every_argument_a_table_reads_has_its_flag():
    """``reproduce`` refuses an option that the table would ignore by the argument each
    option feeds; an argument without a flag would never be checked."""
    from carp_bench.cli import build_parser
    from carp_bench.experiments.reproduce import TABLE_ARGUMENTS

    args = build_parser().parse_args(["reproduce", "table1"])
    arguments = {name for names in TABLE_ARGUMENTS.values() for name in names}
    assert arguments <= set(args._parser.flag_of), arguments - set(args._parser.flag_of)
