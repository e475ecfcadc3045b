"""The figures of a closed-loop run: the gait diagram and the base velocities against the command.

The gait diagram follows the paper's Fig. 10 (bottom): one row per leg, a bar wherever the leg is
in stance, pushes shaded. Uses matplotlib's non-interactive Agg backend.
"""

from __future__ import annotations

import os

import numpy as np

from sim.loop import Log

LEGS = ("FL", "FR", "RL", "RR")


def _pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _intervals(flags: np.ndarray, time: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """(start, duration) of each run of True in ``flags``."""
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(float(time[a]), float(time[b - 1] - time[a] + dt))
            for a, b in zip(starts, ends, strict=True)]


def _pushes(ax, log: Log, dt: float) -> None:
    for start, duration in _intervals(log.pushing, log.time, dt):
        ax.axvspan(start, start + duration, color="tab:red", alpha=0.25, lw=0)


def gait_diagram(log: Log, path: str, dt: float, window: tuple[float, float] | None = None) -> str:
    """Stance bars per leg over time (executed contact plan; touching feet as thin bars),
    pushes shaded red; writes ``path`` (PNG) and returns it."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 2.6))
    for leg in range(4):
        row = 3 - leg
        ax.broken_barh(_intervals(log.contact[:, leg], log.time, dt), (row - 0.35, 0.5),
                       color="0.25", label="stance (plan)" if leg == 0 else None)
        ax.broken_barh(_intervals(log.touching[:, leg], log.time, dt), (row + 0.2, 0.12),
                       color="tab:blue", label="touching" if leg == 0 else None)
    _pushes(ax, log, dt)
    ax.set_yticks(range(4), LEGS[::-1])
    ax.set_xlabel("time [s]")
    ax.set_xlim(*(window or (log.time[0], log.time[-1] + dt)))
    ax.legend(loc="upper right", fontsize=7, ncols=2)
    ax.set_title("gait (pushes shaded)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def velocities(log: Log, path: str, dt: float) -> str:
    """Base (CoM) forward and lateral velocity and yaw against the command; writes ``path``."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(10, 4.5), sharex=True)
    for ax, i, name in zip(axes, (0, 1), ("forward $v_x$", "lateral $v_y$"), strict=True):
        ax.plot(log.time, log.velocity[:, i], lw=0.8, label="measured")
        ax.plot(log.time, log.command[:, i], "k--", lw=1.0, label="command")
        _pushes(ax, log, dt)
        ax.set_ylabel(f"{name} [m/s]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(log: Log, out: str, dt: float) -> list[str]:
    """Both figures under ``out``; the gait diagram also zoomed on the first push if any."""
    os.makedirs(out, exist_ok=True)
    paths = [gait_diagram(log, os.path.join(out, "gait.png"), dt),
             velocities(log, os.path.join(out, "velocity.png"), dt)]
    if log.push_times:
        start = log.push_times[0]
        paths.append(gait_diagram(log, os.path.join(out, "gait_push.png"), dt,
                                  (max(start - 1.0, float(log.time[0])),
                                   min(start + 2.0, float(log.time[-1]) + dt))))
    return paths
