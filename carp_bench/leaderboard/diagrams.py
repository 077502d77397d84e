"""The paper's diagrams of one scored episode, re-simulated from its seed.

Result files keep no trajectories (they would be ~100 MB); an episode is fully determined
by the protocol's seed and traits and the submission, so :func:`resimulate` runs it again
with recording on and checks its metrics against the record.

* speed-time: every vehicle's speed over time (others black/grey, the advised vehicle
  red, the advice blue, the end of warm-up dashed): :func:`carp_bench.plots.speed_time_diagram`;
* position-time: every vehicle's position on the ring over time, same colours, the advice
  on a second axis: :func:`position_time_diagram`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["resimulate", "position_time_diagram", "episode_diagram", "DIAGRAMS"]

DIAGRAMS = ("speed-time", "position-time")


def resimulate(result_file: str | Path, episode: int, hold_steps: int | None = None,
               submission: str | Path | None = None, trust_code: bool = False):
    """``(record, fresh_record, trajectory, ring_length_m)`` of one episode of a result."""
    from carp_bench.leaderboard.render import read_result
    from carp_bench.leaderboard.runner import PolicyCallFailed, simulate_episode
    from carp_bench.leaderboard.scorer import _find_submission, protocol_of_result
    from carp_bench.leaderboard.submission import load_submission

    path = Path(result_file)
    result = read_result(path)
    hold = int(hold_steps) if hold_steps is not None else result["hold_steps"][0]
    if hold not in result["hold_steps"]:
        raise ValueError(f"hold_steps={hold} is invalid; allowed: {result['hold_steps']}")
    protocol = protocol_of_result(result)
    if not 0 <= episode < len(protocol.episodes):
        raise ValueError(f"episode={episode} is invalid; allowed: 0..{len(protocol.episodes) - 1}")
    record = next(r for r in result["episodes"] if r["hold_steps"] == hold and r["episode"] == episode)
    sub = load_submission(submission or _find_submission(result, path), trust_code=trust_code)
    policy = sub.make_policy(protocol.scenario, hold)
    try:
        fresh, trajectory = simulate_episode(policy, protocol.scenario, hold,
                                             protocol.episodes[episode], protocol.backend,
                                             protocol.step_time_budget_s)
    except PolicyCallFailed as err:
        raise ValueError(f"episode {episode} (δ={hold}) cannot be drawn: the policy failed at "
                         f"hold {err.hold}: {err.reason}") from None
    return record, fresh, trajectory, protocol.scenario.ring_length_m


def position_time_diagram(trajectory: dict, ring_length_m: float, path: str | Path,
                          title: str = "") -> Path:
    """Position on the ring [m] against time [s]; advised vehicle red, advice blue."""
    from carp_bench.plots import _pyplot, save_figure

    plt = _pyplot()
    pos = np.mod(np.asarray(trajectory["positions_m"], dtype=float), ring_length_m)
    dt, warm = trajectory["step_s"], trajectory["warmup_steps"]
    t = np.arange(len(pos)) * dt
    advised = {int(i) for i in trajectory.get("advised_vehicles", [])}
    fig, ax = plt.subplots(figsize=(10, 4.5))

    def wrapped(y):  # break the line where a vehicle passes the ring's origin
        y = y.copy()
        y[1:][np.diff(y) < -ring_length_m / 2] = np.nan
        return y

    step = max(1, len(t) // 2000)
    for i in range(pos.shape[1]):
        if i not in advised:
            ax.plot(t[::step], wrapped(pos[::step, i]), color="0.35", lw=0.35)
    for j, i in enumerate(sorted(advised)):
        ax.plot(t[::step], wrapped(pos[::step, i]), color="red", lw=1.3,
                label="advised vehicle" if j == 0 else None)
    ax.axvline(warm * dt, color="goldenrod", ls="--", lw=1.2, label="end of warm-up")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position on the ring [m]")
    ax.set_ylim(0, ring_length_m)
    advice = np.asarray(trajectory.get("advice_mps", np.zeros((0, 1))), dtype=float)
    handles, labels = ax.get_legend_handles_labels()
    if advice.size and np.isfinite(advice).any():
        ax2 = ax.twinx()
        ta = (warm + 1 + np.arange(len(advice))) * dt
        line, = ax2.step(ta, advice[:, 0], where="post", color="blue", lw=1.2, label="advice")
        ax2.set_ylabel("advice [m/s]", color="blue")
        ax2.set_ylim(0, max(1.0, float(np.nanmax(advice)) * 1.3))
        handles.append(line)
        labels.append("advice")
    ax.legend(handles, labels, loc="upper left", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def episode_diagram(kind: str, result_file: str | Path, episode: int, out: str | Path,
                    hold_steps: int | None = None, submission: str | Path | None = None,
                    trust_code: bool = False) -> tuple[Path, dict, dict]:
    """Re-simulate and draw; ``(png, record, fresh_record)``."""
    from carp_bench.plots import speed_time_diagram

    if kind not in DIAGRAMS:
        raise ValueError(f"diagram={kind!r} is invalid; allowed: {list(DIAGRAMS)}")
    record, fresh, traj, length = resimulate(result_file, episode, hold_steps, submission, trust_code)
    traits = record["traits"]
    title = (f"episode {episode}, δ = {record['hold_steps']}, reaction {traits['reaction_time_s']:g} s, "
             f"offset {traits['offset_mps']:+g} m/s"
             + (f", CF {fresh['cf']:.2f}" if fresh.get("status") == "ok" else ", failed"))
    if kind == "speed-time":
        png = speed_time_diagram(traj, out, title=title)
    else:
        png = position_time_diagram(traj, length, out, title=title)
    return Path(png), record, fresh


def records_agree(a: dict, b: dict, tol: float = 1e-9) -> bool:
    """Whether a re-simulated record has the recorded figures."""
    if a.get("status") != b.get("status"):
        return False
    for key in ("cf", "mu", "sigma"):
        if key in a and not math.isclose(a[key], b[key], rel_tol=tol, abs_tol=tol):
            return False
    return True
