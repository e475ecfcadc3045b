"""The figures of a closed-loop run: the gait diagram and the base velocities against the command.

The gait diagram follows the paper's Fig. 10 (bottom): one row per leg, a bar wherever the leg is
in stance, pushes shaded. Figures read the streamed log (``sim.log``) window by window: the gait
diagram shows at most the last ``GAIT_WINDOW`` seconds, the velocity plot at most
``MAX_POINTS`` samples of the whole run, so a long run costs no more memory than a short one.
Uses matplotlib's non-interactive Agg backend.
"""

from __future__ import annotations

import os

import numpy as np

from sim.log import LogReader

LEGS = ("FL", "FR", "RL", "RR")
GAIT_WINDOW = 60.0          # s
MAX_POINTS = 50_000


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


def _pushes(ax, pushing: np.ndarray, time: np.ndarray, dt: float) -> None:
    for start, duration in _intervals(pushing, time, dt):
        ax.axvspan(start, start + duration, color="tab:red", alpha=0.25, lw=0)


def _run_span(log: LogReader, dt: float) -> tuple[float, float]:
    first, last = log.first_and_last("steps")
    return float(first["time"]), float(last["time"]) + dt


def gait_diagram(log: LogReader, path: str, dt: float, window: tuple[float, float],
                 title: str) -> str:
    """Stance bars per leg over ``window`` [s] (executed contact plan; touching feet as thin
    bars), pushes shaded red; writes ``path`` (PNG) and returns it."""
    steps = log.read("steps", *window)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 2.6))
    for leg in range(4):
        row = 3 - leg
        ax.broken_barh(_intervals(steps["contact"][:, leg], steps["time"], dt),
                       (row - 0.35, 0.5), color="0.25", label="stance (plan)" if leg == 0 else None)
        ax.broken_barh(_intervals(steps["touching"][:, leg], steps["time"], dt),
                       (row + 0.2, 0.12), color="tab:blue", label="touching" if leg == 0 else None)
    _pushes(ax, steps["pushing"], steps["time"], dt)
    ax.set_yticks(range(4), LEGS[::-1])
    ax.set_xlabel("time [s]")
    ax.set_xlim(*window)
    ax.legend(loc="upper right", fontsize=7, ncols=2)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def velocities(log: LogReader, path: str, dt: float) -> str:
    """Base (CoM) forward and lateral velocity against the command; writes ``path``."""
    stride = max(1, -(-log.summary["records"]["steps"] // MAX_POINTS))
    steps = log.read("steps", stride=stride)
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(10, 4.8), sharex=True)
    for ax, i, name in zip(axes, (0, 1), ("forward $v_x$", "lateral $v_y$"), strict=True):
        ax.plot(steps["time"], steps["velocity"][:, i], lw=0.8, label="measured")
        ax.plot(steps["time"], steps["command"][:, i], "k--", lw=1.0, label="command")
        _pushes(ax, steps["pushing"], steps["time"], dt * stride)
        ax.set_ylabel(f"{name} [m/s]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("base velocity against the command (pushes shaded)")
    axes[1].set_xlabel("time [s]")
    fig.align_ylabels(axes)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(log: LogReader, out: str, dt: float) -> list[str]:
    """Both figures under ``out``; the gait diagram also zoomed on the first push if any."""
    os.makedirs(out, exist_ok=True)
    if log.first_and_last("steps") is None:
        return []
    begin, end = _run_span(log, dt)
    window = (max(begin, end - GAIT_WINDOW), end)
    which = "" if window[0] == begin else f", the last {GAIT_WINDOW:g} s"
    paths = [gait_diagram(log, os.path.join(out, "gait.png"), dt, window,
                          f"gait{which} (pushes shaded)"),
             velocities(log, os.path.join(out, "velocity.png"), dt)]
    pushes = log.read("pushes")["time"]
    if len(pushes):
        start = float(pushes[0])
        paths.append(gait_diagram(log, os.path.join(out, "gait_push.png"), dt,
                                  (max(start - 1.0, begin), min(start + 2.0, end)),
                                  f"gait around the first push (t = {start:.2f} s, "
                                  "shaded)"))
    return paths
