"""One page per registered scenario, from its :class:`~carp_bench.scenarios.Scenario` data.

Each page has a top-down picture of the road at the end of the warm-up (the env's own
``rgb_array`` render of episode seed 0), and tables of the road, the humans, the
observation, the action, the reward and the episode's end, every number read from the
scenario's fields; the version history lists the scenario's registered versions and the
fields each one changed.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

from carp_docs.util import md_cell, slug, write_if_changed

__all__ = ["generate", "scenario_page", "version_history"]


def _png(frame) -> bytes:
    from matplotlib.image import imsave

    buf = io.BytesIO()
    imsave(buf, frame, format="png", metadata={"Software": None})
    return buf.getvalue()


def picture(scenario_id: str) -> bytes:
    """The ``rgb_array`` frame right after ``reset(seed=0)`` (the warm-up just ended), PNG:
    of the Gymnasium view, or of the advisors' PettingZoo view on a road of several
    advised vehicles (so that every one of them is drawn)."""
    from carp_bench.scenarios import get_scenario

    if get_scenario(scenario_id).num_advised > 1:
        from carp_bench.envs.carp_ring_v0 import advisors_parallel_env as make
    else:
        from carp_bench.envs.gym_env import RingAdvisorEnv as make
    env = make(scenario=scenario_id, render_mode="rgb_array")
    try:
        env.reset(seed=0)
        return _png(env.render())
    finally:
        env.close()


def _family(scenario_id: str) -> tuple[str, int]:
    m = re.fullmatch(r"(.+)-v(\d+)", scenario_id)
    return m.group(1), int(m.group(2))


def _flat(data: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def version_history(scenario_id: str, ids) -> list[tuple[str, str]]:
    """``(id, what changed)`` for every registered version of ``scenario_id``'s road,
    oldest first; what changed is the fields that differ from the previous version's
    :meth:`~carp_bench.scenarios.Scenario.simulation_dict`."""
    from carp_bench.scenarios import get_scenario

    family, _ = _family(scenario_id)
    versions = sorted((_family(i)[1], i) for i in ids if _family(i)[0] == family)
    rows, previous = [], None
    for _, sid in versions:
        now = _flat(get_scenario(sid).simulation_dict())
        if previous is None:
            rows.append((sid, "first version"))
        else:
            changed = [f"`{k}`: {previous.get(k)!r} → {now.get(k)!r}"
                       for k in sorted(set(now) | set(previous))
                       if k not in ("id", "description") and now.get(k) != previous.get(k)]
            rows.append((sid, "; ".join(changed) or "no simulated field changed"))
        previous = now
    return rows


def _table(header: tuple[str, ...], rows) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(md_cell(c) for c in row) + " |" for row in rows]
    return lines + [""]


def scenario_page(scenario_id: str, ids, board_pages: dict[str, str]) -> str:
    """The page of one scenario as MyST Markdown (the picture is ``<slug>.png`` beside it)."""
    from carp_bench.behaviour.driver import OFFSETS_MPS, REACTION_TIMES_S
    from carp_bench.behaviour.safety import HARD_MIN_GAP_M
    from carp_bench.scenarios import get_scenario

    sc = get_scenario(scenario_id)
    lanes = sc.num_lanes
    idm = sc.idm
    k = sc.num_advised
    advised = ("the advised vehicle black with a yellow ring" if k == 1 else
               f"the {k} advised vehicles black with a yellow ring")
    out = [f"# {scenario_id}", "", sc.description or "", ""]
    out += [f"```{{image}} {slug(scenario_id)}.png", f":alt: {scenario_id} from above at the end "
            "of the warm-up", ":width: 320px", "```", "",
            "*From above at the end of the warm-up (episode seed 0; the env's "
            f"`render_mode=\"rgb_array\"`): vehicles coloured by speed, {advised}.*", ""]
    if k == 1:
        out += ["```python", "import gymnasium as gym",
                "import carp_bench  # registers the ids", "",
                f'env = gym.make("{scenario_id}", hold_steps={sc.hold_steps_allowed[0]})',
                "obs, info = env.reset(seed=0)", "```", ""]
    else:  # a penetration task: an agent per advisor (the Gymnasium view advises one)
        out += [f"A task of {k} advised vehicles, so its view is the advisors' PettingZoo env, "
                "an agent per advisor (`gym.make` refuses it: the Gymnasium view advises one "
                "vehicle, and `num_advised=1` asks for that on this road):", "",
                "```python", "import carp_bench", "",
                f'env = carp_bench.advisors_parallel_env(scenario="{scenario_id}", '
                f"hold_steps={sc.hold_steps_allowed[0]})",
                "observations, infos = env.reset(seed=0)  # advisor_0 ... "
                f"advisor_{k - 1}", "```", ""]
    merge = ("none" if sc.merge_lane_m is None else
             f"the last lane from {sc.merge_lane_m[0]:g} m to {sc.merge_lane_m[1]:g} m "
             f"({sc.ramp_share:.0%} of the humans take it every lap)")
    out += ["## The road", ""] + _table(("quantity", "value"), [
        ("lanes", f"{lanes}" + (" (closed ring, no lane changes)" if lanes == 1 else
                                " (periodic: every lane is the ring's length; humans change "
                                "lanes by MOBIL, " + (
                                    "and so do the advised vehicles)" if sc.advised_change_lanes
                                    else "advised vehicles keep theirs)"))),
        ("ring length", f"{sc.ring_length_m:g} m"),
        ("merge lane", merge),
        ("vehicles", f"{sc.num_vehicles} ({sc.vehicle_length_m:g} m long)"),
        ("simulation step", f"{sc.step_s:g} s"),
        ("warm-up", f"{sc.warmup_steps} steps ({sc.warmup_steps * sc.step_s:g} s), every vehicle "
                    "on IDM, inside `reset`, not scored"),
        ("horizon", f"{sc.horizon_steps} steps ({sc.horizon_steps * sc.step_s:g} s), scored"),
        ("initial state", f"a queue at rest, bumper gaps uniform in "
                          f"[{sc.initial_gap_range_m[0]:g}, {sc.initial_gap_range_m[1]:g}] m"),
        ("hold lengths δ", ", ".join(f"{h} steps ({h * sc.step_s:g} s)"
                                     for h in sc.hold_steps_allowed)),
        ("OSL speed", "not known" if sc.osl_speed_mps is None else f"{sc.osl_speed_mps:g} m/s"),
        ("best constant advice (the best-constant null)", "not known" if sc.best_constant_mps
         is None else f"{sc.best_constant_mps:g} m/s"),
    ])
    human_rows = [("desired speed v0", f"{idm.desired_speed_mps:g} m/s"),
                  ("time headway T", f"{idm.time_headway_s:g} s"),
                  ("max acceleration a", f"{idm.max_accel_mps2:g} m/s²"),
                  ("comfortable deceleration b", f"{idm.comfort_decel_mps2:g} m/s²"),
                  ("exponent δ", f"{idm.exponent:g}"),
                  ("minimum gap s0", f"{idm.min_gap_m:g} m"),
                  ("acceleration noise", f"N(0, {sc.accel_noise_std_mps2:g}²) m/s² per step")]
    if lanes > 1:
        lc = sc.lane_change
        human_rows += [("MOBIL politeness", f"{lc.politeness:g}"),
                       ("MOBIL gain threshold", f"{lc.min_accel_gain_mps2:g} m/s²"),
                       ("MOBIL imposed braking", f"≤ {lc.max_braking_imposed_mps2:g} m/s²"),
                       ("lane-change decisions", f"one every {lc.decision_interval_s:g} s, none "
                                                 f"below {lc.min_speed_mps:g} m/s")]
    out += ["## Human drivers (IDM)", ""] + _table(("parameter", "value"), human_rows)
    track = sc.advised_following == "track"
    carried = ("the vehicle moves toward the command within its limits, and never faster "
               "than a safe speed behind its leader" if track else
               "the vehicle drives as an IDM vehicle with the humans' parameters and noise "
               "whose desired speed is the command (so it keeps a human's headway), brakes at "
               "most at its limit, and never goes faster than the speed that cannot close its "
               "gap in one step")
    out += ["## The advised vehicle and its driver" if k == 1 else
            "## The advised vehicles and their drivers", "",
            ("The advisor's advice reaches the simulated driver" if k == 1 else
             "Each advised vehicle has its own advisor and simulated driver, with its own "
             "traits. The advice reaches the driver") + " after its reaction time; the "
            f"driver commands `advice(t − reaction) + offset + noise`; {carried} (see "
            "[the task](../../task.md)).",
            ""] + _table(("quantity", "value"), [
        ("advised vehicles", f"{k} of {sc.num_vehicles}" + (
            "" if k == 1 else ", spread evenly round the road" + (
                " and over its lanes" if lanes > 1 and sc.merge_lane_m is None else ""))),
        ("reaction time", ", ".join(f"{r:g}" for r in REACTION_TIMES_S) + " s (one per episode)"),
        ("intentional offset", ", ".join(f"{o:+g}" for o in OFFSETS_MPS) + " m/s (one per episode)"),
        ("instruction noise", "N(0, 1) m/s, every step"),
    ] + ([
        ("acceleration / deceleration limits", f"{sc.ego_max_accel_mps2:g} / "
                                               f"{sc.ego_max_decel_mps2:g} m/s²"),
        ("safe-speed rule", f"Krauss, τ = {sc.ego_safety_tau_s:g} s, "
                            f"{sc.ego_safety_margin_m:g} m standstill margin"),
    ] if track else [
        ("acceleration / braking", f"IDM's (a = {idm.max_accel_mps2:g} m/s², with the humans' "
                                   f"noise) / at most {sc.ego_max_decel_mps2:g} m/s²"),
        ("safe-speed rule", f"none but the hard bound (gap − {HARD_MIN_GAP_M:g} m) / dt"),
    ]))
    out += ["## Observation", "",
            "`Box(0, 1, (3,), float32)` by default; each entry is clipped to [0, 1].", ""]
    out += _table(("index", "quantity", "normalised by", "unit"), [
        ("0", "ego speed v_ego", f"v_max = {sc.v_max_mps:g}", "m/s"),
        ("1", "leader's speed v_leader", f"v_max = {sc.v_max_mps:g}", "m/s"),
        ("2", "bumper-to-bumper gap to the leader" + (" (in the ego's lane)" if lanes > 1 else ""),
         f"h_max = {sc.h_max_m:g}", "m"),
        ("3", "reaction time (only with `observe_traits=True`)", f"{max(REACTION_TIMES_S):g}", "s"),
        ("4", "(offset + 7.5) (only with `observe_traits=True`)",
         f"{max(OFFSETS_MPS) - min(OFFSETS_MPS):g}", "m/s"),
    ])
    out += ["With `observe_history=True`, the ego's last δ steps follow, oldest first, four "
            "entries a step: `(v_ego, v_leader, h_leader, advice in force)`, normalised as "
            "above (the advice by v_max).", ""]
    out += ["## Action", ""] + _table(("`advice_levels`", "space", "advice"), [
        ("36 (default)", "`Discrete(36)`", "action i advises i m/s (0 … 35)"),
        ("n", "`Discrete(n)`", f"`linspace(0, {sc.max_advice_mps:g}, n)[i]` m/s"),
        ("`None`", f"`Box(0, {sc.max_advice_mps:g}, (1,))`", "the speed itself, m/s"),
    ])
    out += [f"Advice is held for δ steps; a value outside [0, {sc.max_advice_mps:g}] m/s is "
            "an error, never clipped silently.", ""]
    gap = (f"the constant {sc.mean_gap_m:.3f} m on this single-lane ring" if lanes == 1 else
           "the mean gap to the leader in each vehicle's lane")
    out += ["## Reward", ""] + _table(("`reward=`", "per step", "unit"), [
        ("`\"pc\"` (default)", "R_PC = v_ego", "m/s"),
        ("`\"rp\"`", "R_RP = mean_i(v_i) − mean_i(h_i) − 0.5·|a_t − a_{t−δ}|", "m/s, m"),
        ("`\"system\"`", "the hold's system score μ_all − log10(max(σ_all, 0.01)), over "
                        "every vehicle's speeds", "m/s"),
    ])
    out += [f"The headway term `mean_i(h_i)` is {gap}. The Gymnasium view averages the "
            "reward over the hold; each term is in `info[\"reward_terms\"]`.", ""]
    out += ["## Episode end", ""] + _table(("event", "flag", "when"), [
        ("horizon reached", "`truncated=True`",
         "; ".join(f"δ = {h}: after {sc.holds(h)} holds" for h in sc.hold_steps_allowed)),
        ("collision", "`terminated=True`", "a gap below zero (never with the safe-speed rule)"),
    ])
    out += ["At the end, `info[\"metrics\"]` holds the episode's CF, μ, σ, advice smoothness "
            "and the system figures.", ""]
    board = board_pages.get(scenario_id)
    out += ["## Leaderboard", ""]
    if board:
        out += [f"Scored under protocol `{sc.protocol_id}`: [the board]({board}).", ""]
    else:
        out += ["This scenario has no board.", ""]
    out += ["## Version history", ""] + _table(("id", "what changed"),
                                               version_history(scenario_id, ids))
    return "\n".join(out)


def generate(out: Path, board_pages: dict[str, str] | None = None) -> list[Path]:
    """Write ``out/<slug>.md`` and ``out/<slug>.png`` for every registered scenario and
    ``out/index.md`` listing them."""
    import carp_bench
    from carp_bench.leaderboard.protocol import board_protocols
    from carp_bench.scenarios import get_scenario

    ids = carp_bench.scenario_ids()
    if board_pages is None:
        board_pages = {sc: f"../boards/{slug(sc)}.md" for sc in board_protocols()}
    written = []
    index = ["# Scenarios", "",
             "Every registered scenario (`carp_bench.scenario_ids()`), each a frozen "
             "`Scenario` and a Gymnasium id. These pages are generated from the scenarios' "
             "data when the site is built.", "",
             "| id | lanes | vehicles | ring | board |", "|---|---|---|---|---|"]
    for sid in ids:
        sc = get_scenario(sid)
        written.append(write_if_changed(out / f"{slug(sid)}.md", scenario_page(sid, ids, board_pages)))
        written.append(write_if_changed(out / f"{slug(sid)}.png", picture(sid)))
        board = f"[board]({board_pages[sid]})" if sid in board_pages else "—"
        index.append(f"| [{sid}]({slug(sid)}.md) | {sc.num_lanes} | {sc.num_vehicles} | "
                     f"{sc.ring_length_m:g} m | {board} |")
    index += ["", "```{toctree}", ":hidden:", ""] + [slug(s) for s in ids] + ["```", ""]
    written.append(write_if_changed(out / "index.md", "\n".join(index)))
    return written
