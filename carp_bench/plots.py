"""Figures: speed-time diagrams and curves (matplotlib, the ``viz`` extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["speed_time_diagram", "speed_time_comparison", "plot_osl_curve", "save_figure"]


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - depends on the install
        from carp_bench.extras import MissingExtraError, install_hint

        raise MissingExtraError(f"plots need matplotlib: {install_hint('viz')}") from err
    return plt


def save_figure(fig, path: str | Path, dpi: int, **savefig_kwargs) -> Path:
    """Write ``fig`` to ``path`` (its folder made if missing) and close it; the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, **savefig_kwargs)
    _pyplot().close(fig)
    return path


def _draw_speed_time(ax, trajectory: dict, title: str = "") -> None:
    """One speed-time diagram on ``ax`` (see :func:`speed_time_diagram`)."""
    dt = trajectory["step_s"]
    warm = trajectory["warmup_steps"]
    every = max(1, int(round(0.5 / dt)))  # one sample per 0.5 s keeps the file small
    speeds = np.asarray(trajectory["speeds_mps"])[::every]
    t = np.arange(len(speeds)) * dt * every
    advised = set(int(i) for i in trajectory.get("advised_vehicles", []))
    for i in range(speeds.shape[1]):
        if i not in advised:
            ax.plot(t, speeds[:, i], color="0.15", lw=0.4, alpha=0.5)
    label = "advised vehicle" if len(advised) == 1 else f"advised vehicles ({len(advised)})"
    for j, i in enumerate(sorted(advised)):
        ax.plot(t, speeds[:, i], color="red", lw=1.2 if len(advised) == 1 else 0.6,
                label=label if j == 0 else None)
    advice = np.asarray(trajectory.get("advice_mps", np.zeros((0, 1))))
    if advice.size and not np.isnan(advice).all():
        ta = (warm + 1 + np.arange(len(advice))) * dt
        ax.step(ta, advice[:, 0], where="post", color="blue", lw=1.2,
                label="advice" if advice.shape[1] == 1 else "advice (first advised vehicle)")
    ax.axvline(warm * dt, color="goldenrod", ls="--", lw=1.2, label="end of warm-up")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)


def speed_time_diagram(trajectory: dict, path: str | Path, title: str = "") -> Path:
    """The paper's speed-time diagram: every vehicle's speed over time (others in black,
    advised vehicles in red, advice in blue, the end of warm-up dashed)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4))
    _draw_speed_time(ax, trajectory, title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=90)


def speed_time_comparison(panels: Sequence[tuple[dict, str]], path: str | Path,
                          title: str = "") -> Path:
    """Speed-time diagrams of one episode under several policies, stacked on one time and
    speed axis: ``panels`` is ``(trajectory, panel title)`` per policy."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 3.2 * len(panels)), sharex=True,
                             sharey=True, squeeze=False)
    for ax, (trajectory, name) in zip(axes[:, 0], panels):
        _draw_speed_time(ax, trajectory, name)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=65)


def plot_osl_curve(curve: Sequence[dict], best: dict, path: str | Path, title: str = "") -> Path:
    """All-vehicle mean speed against the constant advice, with ±1 std across episodes."""
    plt = _pyplot()
    x = np.array([c["speed_mps"] for c in curve])
    y = np.array([c["system_mean_speed_mps"] for c in curve])
    s = np.array([c["system_mean_speed_std"] for c in curve])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(x, y, marker="o", ms=3)
    ax.fill_between(x, y - s, y + s, alpha=0.2)
    ax.axvline(best["speed_mps"], color="red", ls="--", label=f"best {best['speed_mps']:.2f} m/s")
    ax.set_xlabel("constant advice [m/s]")
    ax.set_ylabel("all-vehicle mean speed [m/s]")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)
