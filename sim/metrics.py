"""The figures of a closed-loop run (``metrics.json``).

- ``fell`` and ``fall_time``: the CoM came closer to the ground than ``sim.fall_height`` or the
  base rolled or pitched beyond 1 rad.
- ``distance``: CoM displacement along x [m].
- ``mean_tracking_cost``: the mean, over the MPC solves once walking, of the tracking cost P̃
  (paper's Eq. 1) of each solve's optimal plan — the paper's "MPC tracking cost": how well the MPC
  expects to track the reference under the contact plan it was given. ``mean_tracking_error_cost``
  is the same weighted sum of squares on the measured state error (height against the standing
  height, velocities against the command, roll and pitch), averaged over the walking steps.
- per push: ``peak_lateral_velocity`` (max |v_y| from the push until the next one) and
  ``recovery_time``: from the push's start until the lateral velocity, averaged over 0.1 s, is
  back below 0.05 m/s after its peak (null if it never is before the next push).
- planner: plan wall times (median, p95), expansions, fallbacks and timeouts.
"""

from __future__ import annotations

import numpy as np

from sim.config import RunConfig
from sim.loop import Log

RECOVERY_SPEED = 0.05       # m/s
SMOOTHING = 0.1             # s


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(x) < window:
        return x
    kernel = np.ones(window) / window
    return np.convolve(x, kernel, mode="same")


def push_responses(log: Log, config: RunConfig) -> list[dict]:
    """Peak lateral velocity and recovery time of each push."""
    dt = config.sim.timestep
    lateral = log.velocity[:, 1] - log.command[:, 1]
    smooth = np.abs(_moving_average(lateral, int(round(SMOOTHING / dt))))
    responses = []
    for i, start in enumerate(log.push_times):
        end = log.push_times[i + 1] if i + 1 < len(log.push_times) else log.time[-1] + dt
        window = (log.time >= start) & (log.time < end)
        if not window.any():
            continue
        times, speeds = log.time[window], np.abs(lateral[window])
        peak_index = int(np.argmax(speeds))
        after = (times > times[peak_index]) & (smooth[window] < RECOVERY_SPEED)
        recovery = float(times[after][0] - start) if after.any() else None
        responses.append({"time": float(start), "peak_lateral_velocity": float(speeds.max()),
                          "recovery_time": recovery})
    return responses


def metrics(log: Log, config: RunConfig) -> dict:
    """The run's figures (see the module doc)."""
    cfg = config.sim
    walking = log.time >= cfg.settle_time
    ticks = np.arange(len(log.mpc_cost)) * cfg.mpc_every * cfg.timestep >= cfg.settle_time
    weights = np.asarray(config.mpc.weight_position + config.mpc.weight_velocity
                         + config.mpc.weight_orientation)
    reference_velocity = np.column_stack([log.command[:, :2], np.zeros(len(log.time))])
    error = np.column_stack([np.zeros((len(log.time), 2)),
                             log.com[:, 2:3] - _standing(config, log),
                             log.velocity - reference_velocity,
                             log.euler[:, :2], np.zeros((len(log.time), 1))])
    error_cost = error**2 @ weights
    responses = push_responses(log, config)
    recoveries = [r["recovery_time"] for r in responses if r["recovery_time"] is not None]
    plan_ms = 1e3 * np.asarray(log.plan_times) if log.plan_times else np.zeros(0)
    return {
        "gait": cfg.gait, "duration": float(log.time[-1] + cfg.timestep) if len(log.time) else 0.0,
        "fell": bool(log.fell), "fall_time": log.fall_time,
        "distance": float(log.com[-1, 0] - log.com[0, 0]) if len(log.time) else 0.0,
        "mean_forward_velocity": float(log.velocity[walking, 0].mean()) if walking.any() else 0.0,
        "mean_tracking_cost": float(np.mean(log.mpc_cost[ticks])) if ticks.any() else None,
        "mean_tracking_error_cost": float(np.mean(error_cost[walking])) if walking.any() else None,
        "mpc_solves": int(len(log.mpc_cost)),
        "mpc_solved_fraction": float(np.mean(log.mpc_status == 0)) if len(log.mpc_status)
        else None,
        "pushes": responses,
        "mean_peak_lateral_velocity": float(np.mean([r["peak_lateral_velocity"]
                                                     for r in responses])) if responses else None,
        "mean_recovery_time": float(np.mean(recoveries)) if recoveries else None,
        "recovered_pushes": len(recoveries),
        "plans": int(len(log.plan_times)),
        "plan_ms_median": float(np.median(plan_ms)) if plan_ms.size else None,
        "plan_ms_p95": float(np.percentile(plan_ms, 95)) if plan_ms.size else None,
        "plan_expansions_median": float(np.median(log.plan_expansions))
        if log.plan_expansions else None,
        "fallbacks": int(log.fallbacks), "timeouts": int(log.timeouts),
        "wall_seconds": float(log.seconds),
    }


def _standing(config: RunConfig, log: Log) -> float:
    """The commanded CoM height: the height the robot kept while standing still."""
    settle = log.time < config.sim.settle_time
    return float(log.com[settle, 2].mean()) if settle.any() else float(log.com[0, 2])
