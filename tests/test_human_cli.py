"""The CLI draft: help with examples, bad input errors, headless drive and study commands."""

import ast
import os
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest

pytest.importorskip("pygame")

from carp_bench.cli import main
from carp_bench.cli.human import COMMANDS
from carp_bench.human.trial import TrialLog

HUMAN = Path(__file__).resolve().parents[1] / "carp_bench" / "human"


def test_commands_shape():
    assert [c.name for c in COMMANDS] == ["drive", "study"]


@pytest.mark.parametrize("argv,example", [
    (["drive", "--help"], "carp-bench drive --policy rp --hold-steps 100"),
    (["study", "--help"], "carp-bench study run --participant P07 --design study.toml"),
    (["study", "run", "--help"], "carp-bench study run --participant P07 --design study.toml"),
    (["study", "analyze", "--help"], "carp-bench study analyze runs/study"),
])
def test_help_has_an_example(argv, example, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "example:" in out and example in out


def test_no_module_of_the_package_cli_is_imported():
    for path in HUMAN.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for n in names:
                assert not n.startswith("carp_bench.cli"), f"{path.name} imports {n}"


def test_no_display_and_no_headless_is_an_error(monkeypatch, capsys):
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["drive", "--policy", "rp", "--hold-steps", "50"]) == 2
    err = capsys.readouterr().err
    assert "no display" in err and "--headless" in err


def test_unknown_joystick_index(capsys):
    assert main(["drive", "--policy", "rp", "--joystick", "5"]) == 2
    assert "--joystick 5 is invalid; allowed:" in capsys.readouterr().err


@pytest.mark.parametrize("argv,message", [
    (["drive", "--policy", "warp"], "--policy 'warp' is unknown; allowed: ["),
    (["drive", "--policy", "ta-rp"], "observes the driver's true traits"),
    (["drive", "--policy", "rp", "--headless", "--input", "keyboard"],
     "--input keyboard needs a window and a person; allowed with --headless: --input scripted"),
    (["drive", "--policy", "rp", "--units", "knots", "--headless"], "--units 'knots' is invalid"),
    (["study", "analyze", "/nonexistent/study"], "DIR '/nonexistent/study' is invalid"),
])
def test_bad_input_names_the_parameter(argv, message, capsys):
    if argv[0] == "study":
        pytest.importorskip("pandas")
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("argv,message", [
    (["drive", "--policy", "rp", "--hold-steps", "0"], "--hold-steps: '0' is invalid; allowed: an int >= 1"),
    (["drive", "--policy", "rp", "--scenario", "nowhere/Ring-v9"], "scenario='nowhere/Ring-v9' is unknown"),
    (["drive", "--policy", "rp", "--seed", "-1"], "--seed: '-1' is invalid; allowed: an int >= 0"),
])
def test_the_shared_arguments_are_validated_by_the_parser(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_bad_speedup_is_a_usage_error(capsys):
    with pytest.raises(SystemExit):
        main(["drive", "--policy", "rp", "--speedup", "0"])
    assert "--speedup '0' is invalid" in capsys.readouterr().err


def test_unknown_policy_in_a_design(tmp_path, capsys):
    design = tmp_path / "d.toml"
    design.write_text('policies = ["rp", "magic"]\nhold_steps = [50]\n')
    assert main(["study", "run", "--participant", "P01", "--design", str(design), "--headless"]) == 2
    assert "design.policies[1]='magic' is unknown; allowed: [" in capsys.readouterr().err


def test_drive_headless_writes_a_log_and_answers(tmp_path, capsys):
    out = tmp_path / "drive.npz"
    code = main(["drive", "--policy", "perp", "--hold-steps", "50", "--trial-s", "10",
                 "--warmup-s", "5", "--headless", "--speedup", "inf", "--out", str(out),
                 "--questionnaire"])
    assert code == 0
    text = capsys.readouterr().out
    assert "CF" in text and "real time:" in text and "Raw TLX" in text
    log = TrialLog.load(out)
    assert log.meta["config"]["policy"] == "perp" and log.meta["complete"]
    assert out.with_suffix(".answers.json").exists()


def test_study_run_then_analyze(tmp_path, capsys):
    pytest.importorskip("statsmodels")
    design = tmp_path / "d.toml"
    design.write_text('name = "cli"\npolicies = ["osl", "rp"]\nhold_steps = [50]\ntrial_s = 8\n'
                      'warmup_s = 0\nbreak_every = 0\npractice = false\n')
    for p in ("P01", "P02", "P03"):
        assert main(["study", "run", "--participant", p, "--design", str(design), "--out",
                     str(tmp_path / "s"), "--headless", "--speedup", "inf"]) == 0
    assert main(["study", "analyze", str(tmp_path / "s"), "--no-figures"]) == 0
    out = capsys.readouterr().out
    assert "Repeated-measures ANOVA on CF" in out and "| osl |" in out and "| rp |" in out


def test_quitting_a_study_says_how_to_resume(tmp_path, capsys, monkeypatch):
    from carp_bench.human import study

    def quit_now(*args, **kwargs):
        from carp_bench.human.trial import TrialAborted

        raise TrialAborted("the participant quit the trial")

    monkeypatch.setattr(study, "run_study", quit_now)
    design = tmp_path / "d.toml"
    design.write_text('policies = ["rp"]\nhold_steps = [50]\n')
    code = main(["study", "run", "--participant", "P01", "--design", str(design), "--headless"])
    assert code == 130 and "Rerun the same command to resume" in capsys.readouterr().out
