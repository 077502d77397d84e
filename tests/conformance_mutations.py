"""Planted changes: does ``tests/test_conformance.py`` catch a change to any single term
of either execution? (Run by hand: ``python tests/conformance_mutations.py [-j 2] [-k TERM]``.)

Each mutation below changes one term in one execution (the compiled kernel or the
numpy reference) of a copy of the package in a temporary folder; the conformance test
is then run on that copy, with a numba cache of its own (the kernel is compiled
afresh). A mutation is *caught* when the test fails; the script prints, for each, the
first failing test and the term it names, and exits non-zero if any mutation survived.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (execution, term, file, old text, new text): each old text occurs once in its file.
MUTATIONS = [
    ("compiled", "IDM (humans, MOBIL)", "carp_bench/envs/kernel.py",
     "extra = v * p.T + (v * dv) / p.two_sqrt_ab", "extra = v * p.T * 1.0001 + (v * dv) / p.two_sqrt_ab"),
    ("compiled", "safety rule (hard bound)", "carp_bench/envs/kernel.py",
     "hard = (gap - p.hard_gap_m) / p.step_s", "hard = (gap - 30 * p.hard_gap_m) / p.step_s"),
    ("compiled", "version 1: the advised vehicle's IDM noise", "carp_bench/envs/kernel.py",
     "v0, quartic) + noise) * p.step_s", "v0, quartic) + 2.0 * noise) * p.step_s"),
    ("compiled", "version 1: the driver's command before advice", "carp_bench/envs/kernel.py",
     "        c = pi.v0\n", "        c = pi.v0 - 1.0\n"),
    ("compiled", "simulated driver (offset)", "carp_bench/envs/kernel.py",
     "c = delayed + drv.offset_mps[di] +", "c = delayed + 0.5 * drv.offset_mps[di] +"),
    ("compiled", "Euler update (one lane)", "carp_bench/envs/kernel.py",
     "xi = _wrap_position(x[b, i] + vi * dt, L)", "xi = _wrap_position(x[b, i] + vi * dt * 1.000001, L)"),
    ("compiled", "Euler update (lanes)", "carp_bench/envs/kernel.py",
     "x[b, i] = _wrap_position(x[b, i] + vi * dt, L)",
     "x[b, i] = _wrap_position(x[b, i] + vi * dt * 1.000001, L)"),
    ("compiled", "MOBIL incentive", "carp_bench/envs/kernel.py",
     "pays = gain > p.min_accel_gain", "pays = gain > 0.5 * p.min_accel_gain"),
    ("compiled", "MOBIL safety", "carp_bench/envs/kernel.py",
     "if not (n_after >= -p.max_braking_imposed or", "if not (n_after >= -3 * p.max_braking_imposed or"),
    ("compiled", "merge lane: yielding", "carp_bench/envs/kernel.py",
     "if a > 0.0 and a < best:", "if a > 4.0 and a < best:"),
    ("compiled", "merge lane: ramp", "carp_bench/envs/kernel.py",
     "if _npmod(x[i] - p.merge_start, L)", "if _npmod(x[i] - p.merge_start - 20.0, L)"),
    ("compiled", "running sum of speeds", "carp_bench/envs/kernel.py",
     "acc.sum_v[b] += s1", "acc.sum_v[b] += s1 * (1.0 + 1e-9)"),
    ("compiled", "running sum of the spread", "carp_bench/envs/kernel.py",
     "acc.sum_spread[b] += math.sqrt(", "acc.sum_spread[b] += 1.0001 * math.sqrt("),
    ("compiled", "reward: headway term", "carp_bench/envs/kernel.py",
     "headway_term = p.neg_w_headway_over_n * gsum", "headway_term = p.neg_w_headway_over_n * gsum * 0.999"),
    ("compiled", "reward: action term", "carp_bench/envs/kernel.py",
     "action_term = -p.w_action * change", "action_term = -0.4 * change"),
    ("compiled", "history (advice)", "carp_bench/envs/kernel.py",
     "slot[3] = _clip((0.0 if a != a else a) * p.inv_v_max",
     "slot[3] = _clip((0.0 if a != a else a) * 0.99 * p.inv_v_max"),
    ("compiled", "recorded speeds", "carp_bench/envs/kernel.py",
     "rec.speeds[row, b, i] = v[b, i]", "rec.speeds[row, b, i] = v[b, i] * 1.001"),
    ("numpy", "version 1: the advised vehicle's IDM noise", "carp_bench/behaviour/safety.py",
     "desired_speed_mps=v0) + accel_noise_mps2", "desired_speed_mps=v0) + 2.0 * accel_noise_mps2"),
    ("numpy", "version 1: the driver's command before advice", "carp_bench/behaviour/driver.py",
     "np.where(waiting, sc.idm.desired_speed_mps, following)",
     "np.where(waiting, sc.idm.desired_speed_mps - 1.0, following)"),
    ("numpy", "IDM interaction term", "carp_bench/behaviour/idm.py",
     "interaction = desired_gap / gap", "interaction = desired_gap / gap * 1.0001"),
    ("numpy", "safety rule (Krauss margin)", "carp_bench/behaviour/safety.py",
     "room = np.maximum(0.0, gap_m - scenario.ego_safety_margin_m)",
     "room = np.maximum(0.0, gap_m - 3 * scenario.ego_safety_margin_m)"),
    ("numpy", "simulated driver (offset)", "carp_bench/behaviour/driver.py",
     "following = delayed + self.offset_mps[pick]", "following = delayed + 0.9 * self.offset_mps[pick]"),
    ("numpy", "Euler update", "carp_bench/world/numpy_world.py",
     "self._x += self._v * dt", "self._x += self._v * dt * 1.000001"),
    ("numpy", "MOBIL incentive", "carp_bench/behaviour/lanes.py",
     "pays_rows = safe & (gain_rows > mobil.min_accel_gain_mps2)",
     "pays_rows = safe & (gain_rows > 0.5 * mobil.min_accel_gain_mps2)"),
    ("numpy", "merge lane: yielding", "carp_bench/behaviour/lanes.py",
     "valid = ahead > 0", "valid = ahead > 4.0"),
    ("numpy", "running sums (spread)", "carp_bench/scoring/accumulator.py",
     "spread = np.sqrt(np.maximum(", "spread = 1.0001 * np.sqrt(np.maximum("),
    ("numpy", "reward: headway term", "carp_bench/envs/core.py",
     "headway_term = (-self.weights.headway / N) * gaps.sum(axis=1)[:, None]",
     "headway_term = (-self.weights.headway / N) * 0.999 * gaps.sum(axis=1)[:, None]"),
    ("numpy", "history (advice)", "carp_bench/envs/observations.py",
     "out[..., 3] = np.clip(advice, 0.0, 1.0)", "out[..., 3] = np.clip(0.99 * advice, 0.0, 1.0)"),
]


def run_one(mutation) -> tuple[bool, str]:
    execution, term, rel, old, new = mutation
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "copy"
        for part in ("carp_bench", "tests", "pyproject.toml"):
            src = ROOT / part
            (shutil.copytree(src, copy / part, ignore=shutil.ignore_patterns("__pycache__"))
             if src.is_dir() else shutil.copy(src, copy / part))
        path = copy / rel
        text = path.read_text()
        if text.count(old) != 1:
            return False, f"NOT PLANTED: the text occurs {text.count(old)} times in {rel}"
        path.write_text(text.replace(old, new))
        env = dict(os.environ, PYTHONPATH=str(copy), NUMBA_CACHE_DIR=str(Path(tmp) / "nb"))
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-n", "0", "-p",
                               "no:cacheprovider", "tests/test_conformance.py"],
                              cwd=copy, env=env, capture_output=True, text=True)
        if proc.returncode == 0:
            return False, "SURVIVED: the conformance test passed"
        failed = re.findall(r"^FAILED (\S+)", proc.stdout, re.M)
        said = re.findall(r"AssertionError: (.+)$|err_msg|^E\s+(\S.*differs.*|.* of hold \d+)$",
                          proc.stdout, re.M)
        detail = next((a or b for a, b in said if a or b), "")
        return True, f"caught by {failed[0] if failed else '?'}" + (f" ({detail})" if detail else "")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-j", type=int, default=1, help="mutations run at once")
    parser.add_argument("-k", default="", help="only the mutations whose term contains this")
    args = parser.parse_args()
    chosen = [m for m in MUTATIONS if args.k in m[1]]
    with ThreadPoolExecutor(args.j) as pool:
        outcomes = list(pool.map(run_one, chosen))
    survived = 0
    for (execution, term, rel, _, _), (caught, what) in zip(chosen, outcomes):
        survived += not caught
        print(f"{'caught' if caught else 'MISSED':<7} {execution:<9} {term:<28} {rel}: {what}")
    print(f"{len(chosen) - survived} of {len(chosen)} planted changes caught")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
