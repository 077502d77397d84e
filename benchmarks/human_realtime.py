"""Does the real-time loop hold its step rate? A 5-minute scripted trial in a real window.

    xvfb-run -a -s "-screen 0 1024x768x24" python benchmarks/human_realtime.py [--policy perp]

Drives 30 s of warm-up and 270 s of advice (3000 steps of 0.1 s) with the scripted
participant at real time (speed-up 1), drawing every frame, and writes the loop's timing
(period, lateness, late advice) to ``runs/human_realtime.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import pygame

from carp_bench.human.input import KeyboardInput, ScriptedParticipant
from carp_bench.human.policies import make_advisor
from carp_bench.human.trial import TrialConfig, realtime_stats, run_trial
from carp_bench.human.view import DriveView, open_window


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="perp")
    ap.add_argument("--hold-steps", type=int, default=50)
    ap.add_argument("--out", type=Path, default=Path("runs") / "human_realtime.json")
    args = ap.parse_args()
    surface = open_window(headless=False)
    cfg = TrialConfig(args.policy, args.hold_steps, trial_s=270.0, warmup_s=30.0, seed=0)
    start = time.perf_counter()
    log = run_trial(cfg, make_advisor(args.policy, cfg.scenario, args.hold_steps), KeyboardInput(),
                    participant=ScriptedParticipant(offset_mps=0.5, seed=0), surface=surface,
                    view=DriveView(cfg.env_scenario))
    wall = time.perf_counter() - start
    rt = realtime_stats(log)
    period = np.diff(log.wall_s)
    compute = log.hold_compute_s[np.isfinite(log.hold_compute_s)]
    report = {"policy": args.policy, "hold_steps": args.hold_steps,
              "video_driver": pygame.display.get_driver(), "machine": platform.platform(),
              "python": platform.python_version(), "wall_s_total": wall, **rt,
              "period_p01_s": float(np.quantile(period, 0.01)),
              "period_p99_s": float(np.quantile(period, 0.99)),
              "advisor_compute_mean_ms": float(compute.mean() * 1000),
              "advisor_compute_max_ms": float(compute.max() * 1000),
              "metrics": log.metrics}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    pygame.quit()
    return 0


if __name__ == "__main__":
    sys.exit(main())
