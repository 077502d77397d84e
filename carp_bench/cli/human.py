"""``carp-bench drive | study``: a human drives the advised vehicle (:mod:`carp_bench.human`).

``run`` raises ``ValueError`` for bad input (the CLI prints it and exits 2); quitting a
drive or a study returns 130.

    carp-bench drive --policy rp --hold-steps 100
    carp-bench study run --participant P07 --design study.toml --out runs/study
    carp-bench study analyze runs/study
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from carp_bench.cli.common import (Command, HelpFormatter, add_hold_steps, add_scenario,
                                   add_seed, finite_float, output_dir, output_file)

__all__ = ["COMMANDS"]

_DRIVE_EXAMPLE = """example:
  carp-bench drive --policy rp --hold-steps 100
  carp-bench drive --policy perp --hold-steps 50 --joystick 0 --out runs/drive/me.npz
  carp-bench drive --policy rp --headless --input scripted --speedup inf   # no window, no person
"""
_STUDY_EXAMPLE = """example:
  carp-bench study run --participant P07 --design study.toml --out runs/study
  carp-bench study analyze runs/study
"""
_RUN_EXAMPLE = """example:
  carp-bench study run --participant P07 --design study.toml --out runs/study
  carp-bench study run --participant P01 --design study.toml --headless --input scripted --speedup inf
Rerun the same command after a crash or a quit: finished trials are kept.
"""
_ANALYZE_EXAMPLE = """example:
  carp-bench study analyze runs/study            # writes runs/study/analysis/
  carp-bench study analyze runs/study --alpha 0.01 --no-figures
"""


def _speedup(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0:
        raise argparse.ArgumentTypeError(f"--speedup {text!r} is invalid; allowed: a number > 0, "
                                         "or inf (as fast as possible)")
    return value


def _add_input_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--input", choices=("keyboard", "joystick", "scripted"), default=None,
                   help="pedal input (default: joystick 0 plus the keyboard when a joystick or "
                   "wheel is connected, else the keyboard; scripted with --headless)")
    p.add_argument("--joystick", type=int, default=None, metavar="INDEX",
                   help="use pygame joystick/wheel INDEX (implies --input joystick)")
    p.add_argument("--headless", action="store_true",
                   help="no window (SDL dummy video driver); needs --input scripted")
    p.add_argument("--speedup", type=_speedup, default=1.0,
                   help="clock speed-up: 1 is real time, inf as fast as possible (tests, demos)")
    p.add_argument("--scripted-offset", type=finite_float, default=1.0,
                   help="scripted participant: habitual offset from the advice [m/s]")
    p.add_argument("--scripted-reaction-s", type=finite_float, default=1.0,
                   help="scripted participant: reaction time to new advice [s]")
    p.add_argument("--scripted-seed", type=int, default=None,
                   help="scripted participant: seed of its wandering and answers")


def _configure_drive(p: argparse.ArgumentParser) -> None:
    p.description = "Drive the advised vehicle yourself, with the advice on a speedometer."
    p.epilog = _DRIVE_EXAMPLE
    p.formatter_class = HelpFormatter
    p.add_argument("--policy", required=True, help="advisor (a registered policy, e.g. rp, perp)")
    add_hold_steps(p, 100)
    add_scenario(p)
    p.add_argument("--trial-s", type=float, default=300.0, help="advised driving [s]")
    p.add_argument("--warmup-s", type=float, default=30.0, help="driving without advice first [s]")
    add_seed(p, help="traffic seed")
    p.add_argument("--units", default="mph", help="speedometer units: mps, kmh, mph")
    p.add_argument("--band", type=float, feeds="band_halfwidth_mps", default=1.0, help="green band half-width [m/s]")
    p.add_argument("--questionnaire", action="store_true",
                   help="ask TLX, SUS and the likelihood item after the drive")
    p.add_argument("--out", type=output_file, default=None,
                   help="trial log (.npz; default runs/drive/<policy>-d<δ>-<time>.npz)")
    _add_input_args(p)


def _configure_study(p: argparse.ArgumentParser) -> None:
    p.description = "Run a within-subject user study, or analyse one."
    p.epilog = _STUDY_EXAMPLE
    p.formatter_class = HelpFormatter
    sub = p.add_subparsers(dest="study_command", required=True)
    r = sub.add_parser("run", help="run (or resume) one participant's session",
                       description="Run one participant's trials in counterbalanced order, "
                       "with questionnaires and breaks; resumes where it stopped.",
                       epilog=_RUN_EXAMPLE, formatter_class=HelpFormatter)
    r.add_argument("--participant", required=True, help="participant id ending in a number, e.g. P07")
    r.add_argument("--design", type=Path, required=True, help="study design (TOML)")
    r.add_argument("--out", type=output_dir, default=None, help="study folder (default runs/study/<name>)")
    r.add_argument("--no-wait", action="store_true", help="do not wait for Enter between trials")
    _add_input_args(r)
    a = sub.add_parser("analyze", help="result tables, rm-ANOVA and figures of a study",
                       description="The paper's result tables (policy x δ), a repeated-measures "
                       "ANOVA on CF, order effects and figures.",
                       epilog=_ANALYZE_EXAMPLE, formatter_class=HelpFormatter)
    a.add_argument("dir", type=Path, metavar="DIR", help="study folder (with results.csv)")
    a.add_argument("--out", type=output_dir, default=None, help="output folder (default DIR/analysis)")
    a.add_argument("--alpha", type=float, default=0.05, help="significance level")
    a.add_argument("--no-figures", action="store_true", help="tables and tests only")


def _input_kind(args) -> str:
    kind = "joystick" if args.joystick is not None else args.input
    if kind is None:
        kind = "scripted" if args.headless else "keyboard"
    if args.headless and kind != "scripted":
        raise ValueError(f"--input {kind} needs a window and a person; allowed with --headless: "
                         "--input scripted")
    if args.joystick is not None and args.input not in (None, "joystick"):
        raise ValueError(f"--joystick with --input {args.input}; allowed: --input joystick or no --input")
    return kind


def _devices(args, kind: str, seed: int):
    """``(pedal device, scripted participant or None)``."""
    from carp_bench.human.input import (CombinedInput, JoystickInput, KeyboardInput,
                                        ScriptedParticipant, joystick_count)

    if kind == "joystick":
        return JoystickInput(0 if args.joystick is None else args.joystick), None
    if kind == "keyboard" and args.input is None and joystick_count() > 0:
        return CombinedInput(JoystickInput(0), KeyboardInput()), None
    if kind == "scripted":
        return KeyboardInput(), ScriptedParticipant(reaction_s=args.scripted_reaction_s,
                                                    offset_mps=args.scripted_offset, seed=seed)
    return KeyboardInput(), None


def _run_drive(args) -> int:
    from carp_bench.extras import require_extras

    require_extras("human", for_what="carp-bench drive", modules=("pygame",))
    from carp_bench.human.policies import make_advisor
    from carp_bench.human.questionnaires import (QuestionnaireAborted, ScriptedAnswers, ask,
                                                 plausible_answers, score_answers)
    from carp_bench.human.trial import TrialAborted, TrialConfig, run_trial
    from carp_bench.human.view import DriveView, open_window

    config = TrialConfig(args.policy, args.hold_steps, args.scenario, args.trial_s, args.warmup_s,
                         args.seed, speedup=args.speedup, band_halfwidth_mps=args.band,
                         units=args.units)
    view_check = DriveView(config.env_scenario, args.units, args.band)  # validates units, band
    advisor = make_advisor(args.policy, args.scenario, args.hold_steps)
    kind = _input_kind(args)
    surface = open_window(args.headless)
    import pygame

    try:
        seed = args.scripted_seed if args.scripted_seed is not None else args.seed
        device, participant = _devices(args, kind, seed)
        try:
            log = run_trial(config, advisor, device, participant=participant, surface=surface,
                            view=view_check)
        except TrialAborted:
            print("stopped: the drive was quit; nothing saved")
            return 130
        out = args.out or Path("runs/drive") / f"{args.policy}-d{args.hold_steps}-{time.strftime('%Y%m%d-%H%M%S')}.npz"
        log.save(out)
        m, rt = log.metrics, log.meta["realtime"]
        print(f"{args.policy} δ={args.hold_steps}: CF {m['cf']:.2f}  μ {m['mu']:.2f} m/s  "
              f"σ {m['sigma']:.2f} m/s  advice jumps>4 {m['advice_jumps']}  "
              f"system μ {m['system_mean_speed_mps']:.2f} m/s")
        print(f"real time: {rt['steps']} steps in {rt['wall_s']:.1f} s, mean period "
              f"{rt['mean_period_s'] * 1000:.2f} ms, p99 lateness {rt['p99_lateness_s'] * 1000:.2f} ms, "
              f"late advice holds {rt['late_holds']}")
        print(f"wrote {out}")
        if args.questionnaire:
            answerer = ScriptedAnswers(plausible_answers(seed)) if kind == "scripted" else None
            try:
                answers = ask(surface, answerer=answerer, fps=0 if math.isinf(args.speedup) else 30)
            except QuestionnaireAborted:
                print("stopped: the questionnaire was quit; the drive's log is saved")
                return 130
            scores = score_answers(answers)
            q = out.with_suffix(".answers.json")
            q.write_text(json.dumps({"answers": answers, "scores": scores}, indent=1))
            print(f"Raw TLX {scores['tlx_raw']:.1f}  SUS {scores['sus']:.1f}  likelihood "
                  f"{scores['likelihood']}; wrote {q}")
    finally:
        pygame.quit()
    return 0


def _run_study(args) -> int:
    from carp_bench.extras import require_extras

    if args.study_command == "analyze":
        needed = ("statsmodels", "pandas") + (() if args.no_figures else ("matplotlib",))
        require_extras("human", for_what="carp-bench study analyze", modules=needed)
        return _run_analyze(args)
    require_extras("human", for_what="carp-bench study run", modules=("pygame",))
    from carp_bench.human.questionnaires import ScriptedAnswers, plausible_answers
    from carp_bench.human.study import load_design, participant_number, run_study
    from carp_bench.human.view import open_window

    design = load_design(args.design)
    number = participant_number(args.participant)
    kind = _input_kind(args)
    out = args.out or Path("runs/study") / design.name
    surface = open_window(args.headless, title=f"carp-bench study: {args.participant}")
    import pygame

    base_seed = args.scripted_seed if args.scripted_seed is not None else number
    from carp_bench.human.questionnaires import QuestionnaireAborted
    from carp_bench.human.trial import TrialAborted

    try:
        run_study(design, args.participant, out, surface=surface,
                  device_factory=lambda: _devices(args, kind, base_seed)[0],
                  participant_factory=(lambda t: _devices(args, kind, base_seed * 1000 + t.index)[1])
                  if kind == "scripted" else None,
                  answers_factory=(lambda t: ScriptedAnswers(plausible_answers(base_seed * 1000 + t.index)))
                  if kind == "scripted" else None,
                  speedup=args.speedup, interactive=not (args.no_wait or kind == "scripted"))
    except (TrialAborted, QuestionnaireAborted) as err:
        print(f"{args.participant}: stopped ({err}); finished trials are saved. Rerun the same "
              "command to resume.")
        return 130
    finally:
        pygame.quit()
    print(f"{args.participant}: all trials done; results in {out / 'results.csv'}")
    return 0


def _run_analyze(args) -> int:
    from carp_bench.human.analyze import analyze_study

    if not 0 < args.alpha < 1:
        raise ValueError(f"--alpha {args.alpha!r} is invalid; allowed: a number in (0, 1)")
    report = analyze_study(args.dir, args.out, alpha=args.alpha, figures=not args.no_figures)
    print(report["markdown"])
    return 0


COMMANDS = (
    Command("drive", "drive the advised vehicle yourself (pygame window, speedometer)",
            _DRIVE_EXAMPLE.split("\n", 1)[1].strip(), _configure_drive, _run_drive),
    Command("study", "run or analyse a within-subject user study (study run | study analyze)",
            _STUDY_EXAMPLE.split("\n", 1)[1].strip(), _configure_study, _run_study),
)
