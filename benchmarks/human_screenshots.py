"""Screenshots of the drive window and a questionnaire, for the README.

Needs a display (a desktop, or Xvfb): ``xvfb-run -s "-screen 0 1024x768x24" python
benchmarks/human_screenshots.py``. A scripted participant drives (as fast as the machine
allows); the drive view is saved at the first frame, 20 s into the advice, where the
speed is inside the green band, and once outside it.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pygame

from carp_bench.human.input import KeyboardInput, ScriptedParticipant
from carp_bench.human.policies import make_advisor
from carp_bench.human.questionnaires import ALL_ITEMS, QuestionnaireForm
from carp_bench.human.speedometer import in_band
from carp_bench.human.trial import TrialConfig, run_trial
from carp_bench.human.view import DriveView, open_window

OUT = Path(__file__).resolve().parent / "figures"


def main() -> int:
    surface = open_window(headless=False)
    print("video driver:", pygame.display.get_driver())
    cfg = TrialConfig("rp", 100, trial_s=60.0, warmup_s=10.0, seed=2, speedup=math.inf)
    saved = {}

    def grab(t, log):
        if t < cfg.warmup_steps + 200:
            return
        v = float(log.speeds_mps[t + 1, log.meta["ego_index"]])
        inside = in_band(v, float(log.advice_mps[t]), cfg.band_halfwidth_mps)
        key = "human_drive.png" if inside else "human_drive_outside_band.png"
        if key not in saved:
            saved[key] = OUT / key
            pygame.image.save(surface, str(saved[key]))

    run_trial(cfg, make_advisor("rp", cfg.scenario, 100), KeyboardInput(),
              participant=ScriptedParticipant(offset_mps=0.5, seed=3), surface=surface,
              view=DriveView(cfg.env_scenario), on_step=grab)
    form = QuestionnaireForm(ALL_ITEMS, title="Drive 4 of 9.")
    form.selection = 7
    form.draw(surface)
    pygame.display.flip()
    pygame.image.save(surface, str(OUT / "human_questionnaire_tlx.png"))
    form.index, form.selection = 8, 4  # SUS item 3
    form.draw(surface)
    pygame.display.flip()
    pygame.image.save(surface, str(OUT / "human_questionnaire_sus.png"))
    for p in sorted(OUT.glob("human_*.png")):
        print(p, p.stat().st_size // 1024, "KB")
    pygame.quit()
    return 0


if __name__ == "__main__":
    sys.exit(main())
