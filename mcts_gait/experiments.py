"""``mcts-gait experiment NAME``: the paper's experiments on its evaluation protocol.

The protocol (paper Sec. II-E / IV): walk at 0.3 m/s on flat ground (unless stated), pushed
sideways with 150 N for 100 ms every 3 s, 50 pushes: 10 at each of 0, 20, 40, 60 and 80 % of
the swing phase. One *run* is one ``mcts-gait run`` process (a setting, a swing phase, its
pushes), written to its own folder ``OUT/NAME/SETTING/phase-PP``; a run whose ``metrics.json``
exists is skipped, so an interrupted experiment continues where it stopped. Runs go ``--jobs``
at a time. Per setting the experiment reports falls, pushes survived, peak lateral velocity,
time back to zero lateral velocity (recovery), the mean MPC tracking cost P̃ and its spread over
the runs, the planner's predicted cost and plan times; it writes ``NAME.csv`` (one row per
setting), ``NAME.json`` (every run's metrics) and ``NAME.png``.

Vanilla planners run in the capped loop (the simulation waits for each plan: not real time);
learned planners under the 80 ms budget. ``--quick`` shrinks every experiment (one push at two
swing phases, fewer settings, small M) to minutes on a 2-core CPU. ``eod`` walks up a slope
without pushes, one run per setting (``PROTOCOL_CHANGES``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from collections.abc import Callable

import numpy as np

from mcts_gait import VALUE_FUNCTION
from mcts_gait.processes import run_all, run_command

VANILLA = ("planner.max_expansions=256", "planner.capacity=1024")


@dataclasses.dataclass(frozen=True)
class Protocol:
    """The evaluation protocol (see the module doc).

    Attributes:
      forward: commanded forward velocity [m/s].
      push_force, push_duration, push_interval: the lateral pushes [N], [s], [s].
      pushes_per_phase: pushes at each swing phase (paper: 10).
      swing_phases: where in the swing phase the pushes start (paper: 0 … 0.8).
      settle_time: standing before walking [s].
    """

    forward: float = 0.3
    push_force: float = 150.0
    push_duration: float = 0.1
    push_interval: float = 3.0
    pushes_per_phase: int = 10
    swing_phases: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8)
    settle_time: float = 0.5

    @property
    def duration(self) -> float:
        """Simulated seconds of one run: its pushes and the last one's recovery interval."""
        return self.settle_time + self.push_interval * (self.pushes_per_phase + 1)

    def overrides(self, phase: float) -> list[str]:
        return [f"sim.forward={self.forward}", f"sim.push.force={self.push_force}",
                f"sim.push.duration={self.push_duration}",
                f"sim.push.interval={self.push_interval}", f"sim.push.swing_phase={phase}",
                f"sim.settle_time={self.settle_time}"]


PAPER = Protocol()
QUICK = Protocol(pushes_per_phase=1, swing_phases=(0.0, 0.4))


@dataclasses.dataclass(frozen=True)
class Setting:
    """One planner configuration of an experiment.

    Attributes:
      label: its name (a folder name).
      planner: ``mcts-gait run --planner``.
      overrides: ``--set`` items.
      columns: what identifies it in the CSV (e.g. {"dt": 0.08, "M": 120}).
      checkpoint: ``--checkpoint`` of a learned planner.
    """

    label: str
    planner: str
    overrides: tuple[str, ...] = ()
    columns: dict = dataclasses.field(default_factory=dict)
    checkpoint: str | None = None


def _vanilla(label: str, rollouts: int, extra: tuple[str, ...] = (), **columns) -> Setting:
    return Setting(label, "mcts", (f"planner.rollouts={rollouts}", *VANILLA, *extra),
                   {"M": rollouts, **columns})


def discretisation(quick: bool, networks: dict) -> list[Setting]:
    """Figs. 3–4: tree step dt × rollouts M (tracking cost and plan time)."""
    steps, rollouts = ((0.08,), (5, 30)) if quick else ((0.04, 0.08, 0.16), (5, 15, 30, 60, 120))
    return [_vanilla(f"dt{dt:g}-M{m}", m, (f"planner.tree_dt={dt}",), dt=dt)
            for dt in steps for m in rollouts]


def horizon(quick: bool, networks: dict) -> list[Setting]:
    """Fig. 5: dt 0.08 s, M 120, planning horizons 0.32 … 0.96 s (the MPC's horizon with it)."""
    horizons, rollouts = ((0.32, 0.64), 5) if quick else ((0.32, 0.48, 0.64, 0.8, 0.96), 120)
    return [_vanilla(f"h{h:g}", rollouts, (f"planner.horizon={h}",
                                           f"mpc.horizon={round(h / 0.04)}"), horizon=h)
            for h in horizons]


def replanning(quick: bool, networks: dict) -> list[Setting]:
    """Fig. 6: replanning frequencies (tracking against predicted cost)."""
    every, rollouts = ((40, 80), 5) if quick else ((40, 80, 160), 120)
    return [_vanilla(f"every{n}", rollouts, (f"sim.plan_every={n}",), replan_hz=1000 / n)
            for n in every]


def learned(quick: bool, networks: dict) -> list[Setting]:
    """Fig. 7: vanilla against the value function alone, the action policy and the hybrid, in
    distribution (networks trained on data with pushes: ``vf``, default the shipped one, and
    ``ap``) and, where given, out of it (``vf_ood``, ``ap_ood``: trained without pushes; the
    settings ``hybrid-ood``, ``vf-ood``, ``ap-ood``), all tested on the pushed protocol."""
    settings = [_vanilla("vanilla", 5 if quick else 120)]
    for suffix, value, policy in (
            ("", networks.get("vf") or VALUE_FUNCTION, networks.get("ap")),
            ("-ood", networks.get("vf_ood"), networks.get("ap_ood"))):
        if value:
            settings += [Setting(f"hybrid{suffix}", "hybrid", columns={"M": 5},
                                 checkpoint=value),
                         Setting(f"vf{suffix}", "vf", columns={"M": 0}, checkpoint=value)]
        if policy:
            settings.append(Setting(f"ap{suffix}", "ap", columns={"M": 0}, checkpoint=policy))
    return settings


def eod(quick: bool, networks: dict) -> list[Setting]:
    """Fig. 8: out of the data's distribution — 0.6 m/s up a slope, no pushes
    (``PROTOCOL_CHANGES``) — vanilla, the value function alone and the hybrid with 5 … 40
    rollouts."""
    slope = ("terrain.kind=slope", "terrain.slope=0.1", "sim.forward=0.6")
    vf = networks.get("vf") or VALUE_FUNCTION
    hybrid = (5,) if quick else (5, 10, 20, 40)
    return ([_vanilla("vanilla", 5 if quick else 120, slope),
             Setting("vf", "vf", slope, {"M": 0}, vf)]
            + [Setting(f"hybrid-M{m}", "hybrid", (*slope, f"planner.rollouts={m}"), {"M": m}, vf)
               for m in hybrid])


def periodic(quick: bool, networks: dict) -> list[Setting]:
    """Fig. 9: the non-gaited planner against trots of 1.4 Hz and 2 Hz (duty 0.6)."""
    trot = [Setting(f"trot-{f:g}hz", "trot", (f"sim.trot_frequency={f}", "sim.trot_duty=0.6"),
                    {"frequency": f}) for f in (1.4, 2.0)]
    return [_vanilla("mcts", 5 if quick else 120)] + trot


EXPERIMENTS: dict[str, Callable[[bool, dict], list[Setting]]] = {
    "discretisation": discretisation, "horizon": horizon, "replanning": replanning,
    "learned": learned, "eod": eod, "periodic": periodic}

# Where an experiment's protocol is not the pushed walk: the paper's EOD scenario (Fig. 8) walks
# up the slope "without exerting external disturbance forces" — one run per setting (with no
# push the swing phases would give the same run), as long as the protocol's pushed runs.
PROTOCOL_CHANGES: dict[str, dict] = {"eod": {"push_force": 0.0, "swing_phases": (0.0,)}}


def protocol_for(name: str, protocol: Protocol) -> Protocol:
    """The protocol experiment ``name`` runs on, given the pushed walk's."""
    return dataclasses.replace(protocol, **PROTOCOL_CHANGES.get(name, {}))


# Wall minutes of one 33.5 s run (10 pushes) measured on the 2-core Intel Xeon, two runs at a
# time (2026-12-13): vanilla M = 5 and M = 120 (dt 0.08 s, horizon 0.64 s, 12.5 Hz), the trots,
# the learned planners (bounded by their 80 ms budget).
MEASURED_RUN_MINUTES = {"mcts-M5": 3.6, "mcts-M120": 36.2, "trot": 2.2, "learned": 1.8}
MEASURED_RUN_SECONDS = 33.5
# One GPU: a vanilla plan ≈ 0.1 s at any M ≤ 120 (latency-bound, `bench planner` on an H100 /
# H200) and the control loop's MPC solve ≈ 3 ms at 250 Hz, plus ≈ 1 min compiling per run.
GPU_PLAN_SECONDS, GPU_MPC_SECONDS, GPU_COMPILE_MINUTES = 0.1, 0.003, 1.0


def expected_minutes(setting: Setting, protocol: Protocol, device: str = "cpu") -> float:
    """Rough wall minutes of one run of ``setting`` on the protocol: scaled from the runs
    measured on the 2-core CPU (vanilla: linear in M between 5 and 120, × tree depth / 8,
    × replanning rate / 12.5 Hz), or on a GPU from the planner's and the MPC's latencies."""
    length = protocol.duration / MEASURED_RUN_SECONDS
    if setting.planner == "trot":
        return MEASURED_RUN_MINUTES["trot"] * length
    if setting.planner != "mcts":
        return MEASURED_RUN_MINUTES["learned"] * length
    columns = setting.columns
    replan = columns.get("replan_hz", 12.5) / 12.5
    if device == "gpu":
        plans = protocol.duration * 12.5 * replan
        return GPU_COMPILE_MINUTES + (plans * GPU_PLAN_SECONDS
                                      + protocol.duration * 250 * GPU_MPC_SECONDS) / 60
    low, high = MEASURED_RUN_MINUTES["mcts-M5"], MEASURED_RUN_MINUTES["mcts-M120"]
    per_rollout = (high - low) / 115
    depth = columns.get("horizon", 0.64) / columns.get("dt", 0.08) / 8
    return (low + per_rollout * (columns.get("M", 120) - 5)) * depth * replan * length


def run_folder(out: str, name: str, setting: Setting, phase: float) -> str:
    return os.path.join(out, name, setting.label, f"phase-{round(100 * phase):02d}")


def run(name: str, out: str, *, quick: bool = False, jobs: int = 1,
        networks: dict | None = None, protocol: Protocol | None = None,
        overrides: tuple[str, ...] = (), only: tuple[str, ...] | None = None,
        device: str | None = None, compile_cache: str | None = None) -> dict:
    """Runs (or continues) experiment ``name``; returns its summary (also written to disk).

    ``only``: run just the settings of these labels (ValueError names the labels if one is
    unknown); the summary still holds every setting's finished runs. ``device``: each run's
    JAX platform ('cpu', 'gpu'; default: JAX's choice); ``compile_cache``: each run's
    ``--compile-cache`` (default: its default, so the runs of a setting compile once).
    """
    protocol = protocol_for(name, protocol or (QUICK if quick else PAPER))
    settings = EXPERIMENTS[name](quick, networks or {})
    labels = [setting.label for setting in settings]
    unknown = sorted(set(only or ()) - set(labels))
    if unknown:
        raise ValueError(f"experiment {name} has no setting {', '.join(unknown)}; its settings: "
                         f"{', '.join(labels)}")
    commands = []
    cpu_minutes = gpu_minutes = 0.0          # expected, of the runs left
    for setting in settings:
        if only and setting.label not in only:
            continue
        for phase in protocol.swing_phases:
            folder = run_folder(out, name, setting, phase)
            if os.path.isfile(os.path.join(folder, "metrics.json")):
                continue
            items = [*protocol.overrides(phase), *setting.overrides, *overrides]
            commands.append((f"{setting.label} phase {phase:g}", run_command(
                folder, setting.planner, items, protocol.duration, setting.checkpoint,
                device=device, compile_cache=compile_cache), folder))
            cpu_minutes += expected_minutes(setting, protocol)
            if setting.planner == "mcts":
                gpu_minutes += expected_minutes(setting, protocol, "gpu")
    chosen = len(only) if only else len(settings)
    pushes = (f"{protocol.pushes_per_phase} push(es) each" if protocol.push_force else
              f"no pushes, {protocol.duration:g} s each")
    total = chosen * len(protocol.swing_phases)
    print(f"experiment {name}: {chosen} settings × {len(protocol.swing_phases)} swing "
          f"phases, {pushes}; {total - len(commands)} of "
          f"{total} runs already done; {jobs} at a time → {os.path.join(out, name)}",
          flush=True)
    if commands:
        print(f"expected (rough, from runs measured on a 2-core CPU): ≈ "
              f"{cpu_minutes / 60 / jobs:.1f} h with --jobs {jobs}"
              + (f"; its vanilla runs with --device gpu ≈ {gpu_minutes:.0f} GPU-min (estimated "
                 "from the planner's latency)" if gpu_minutes else ""), flush=True)
    failed = run_all(commands, jobs)
    rows, runs = [], {}
    for setting in settings:
        metrics = []
        for phase in protocol.swing_phases:
            path = os.path.join(run_folder(out, name, setting, phase), "metrics.json")
            if os.path.isfile(path):
                with open(path) as f:
                    metrics.append({"swing_phase": phase, **json.load(f)})
        runs[setting.label] = metrics
        rows.append(summarise(setting, metrics))
    summary = {"experiment": name, "quick": quick, "protocol": dataclasses.asdict(protocol),
               "rows": rows, "failed": failed}
    if name == "periodic":
        summary["responses"] = {
            setting.label: mean_response(out, name, setting, runs[setting.label],
                                         min(1.5, 0.75 * protocol.push_interval))
            for setting in settings}
    write(out, name, summary, runs)
    return summary


def summarise(setting: Setting, metrics: list[dict]) -> dict:
    """One CSV row: a setting's figures over its runs."""
    pushes = [p for m in metrics for p in m["pushes"]]
    recovered = [p["recovery_time"] for p in pushes if p["recovery_time"] is not None]
    costs = [m["mean_tracking_cost"] for m in metrics if m["mean_tracking_cost"] is not None]
    predicted = [m["mean_predicted_cost"] for m in metrics
                 if m.get("mean_predicted_cost") is not None]
    plan_ms = [m["plan_ms_median"] for m in metrics if m["plan_ms_median"] is not None]

    def mean(values):
        return float(np.mean(values)) if values else None

    return {"setting": setting.label, "planner": setting.planner, **setting.columns,
            "runs": len(metrics), "falls": sum(m["fell"] for m in metrics),
            "pushes": len(pushes), "recovered": len(recovered),
            "mean_recovery_s": mean(recovered),
            "mean_peak_lateral_velocity": mean([p["peak_lateral_velocity"] for p in pushes]),
            "mean_tracking_cost": mean(costs),
            "tracking_cost_std": float(np.std(costs)) if costs else None,
            "mean_predicted_cost": mean(predicted),
            "plan_ms_median": mean(plan_ms),
            "plan_ms_p95": mean([m["plan_ms_p95"] for m in metrics
                                 if m["plan_ms_p95"] is not None])}


def lateral_responses(folder: str, window: float = 1.5,
                      dt: float = 0.001) -> list[np.ndarray]:
    """Per push of the run in ``folder``: the lateral velocity [m/s] from the push's start for
    ``window`` seconds (a push less than 90 % of ``window`` before the run's end is left out;
    the last may be shorter)."""
    from sim.log import LogReader
    log = LogReader(os.path.join(folder, "log"))
    responses = []
    for start in log.read("pushes")["time"]:
        lateral = log.read("steps", start, start + window)["velocity"][:, 1]
        if len(lateral) >= 0.9 * window / dt:
            responses.append(lateral[:round(window / dt)])
    return responses


def mean_response(out: str, name: str, setting: Setting, metrics: list[dict], window: float,
                  every: int = 10) -> dict | None:
    """The lateral velocity after the push over all of a setting's pushes: time [s], mean and
    std [m/s], every ``every``-th physics step; None if no push was recorded."""
    curves = [c for m in metrics
              for c in lateral_responses(run_folder(out, name, setting, m["swing_phase"]),
                                         window)]
    if not curves:
        return None
    shortest = min(len(c) for c in curves)
    curves = np.stack([c[:shortest] for c in curves])[:, ::every]
    return {"pushes": len(curves), "time": (np.arange(curves.shape[1]) * every * 0.001).tolist(),
            "mean": curves.mean(0).tolist(), "std": curves.std(0).tolist()}


def write(out: str, name: str, summary: dict, runs: dict) -> None:
    """``NAME.csv``, ``NAME.json`` and ``NAME.png`` (``mcts_gait.paper.figure``: ours with the
    paper's numbers marked) under ``out``."""
    rows = summary["rows"]
    columns = list(dict.fromkeys(k for row in rows for k in row))
    with open(os.path.join(out, f"{name}.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows(rows)
    with open(os.path.join(out, f"{name}.json"), "w") as f:
        json.dump({**summary, "runs": runs}, f, indent=1)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mcts_gait import paper
    figure = paper.figure(name, summary)
    figure.savefig(os.path.join(out, f"{name}.png"), dpi=110)
    plt.close(figure)


def main(args) -> int:
    networks = {"vf": args.value_function, "ap": args.policy,
                "vf_ood": args.ood_value_function, "ap_ood": args.ood_policy}
    protocol = QUICK if args.quick else PAPER
    if args.pushes:
        protocol = dataclasses.replace(protocol, pushes_per_phase=args.pushes)
    summary = run(args.name, args.out, quick=args.quick, jobs=args.jobs, networks=networks,
                  protocol=protocol,
                  overrides=tuple(args.set or ()),
                  only=tuple(args.settings) if args.settings else None, device=args.device,
                  compile_cache=args.compile_cache)
    print(f"{'setting':<14} {'runs':>4} {'falls':>5} {'pushes':>6} {'recov':>5} "
          f"{'recovery s':>10} {'peak v_y':>8} {'P̃':>8} {'± std':>6} {'predicted':>9} "
          f"{'plan ms':>8}")
    def show(value, fmt):
        return format(value, fmt) if value is not None else "-"

    for r in summary["rows"]:
        print(f"{r['setting']:<14} {r['runs']:>4} {r['falls']:>5} {r['pushes']:>6} "
              f"{r['recovered']:>5} {show(r['mean_recovery_s'], '>10.3f')} "
              f"{show(r['mean_peak_lateral_velocity'], '>8.3f')} "
              f"{show(r['mean_tracking_cost'], '>8.3f')} {show(r['tracking_cost_std'], '>6.2f')} "
              f"{show(r['mean_predicted_cost'], '>9.3f')} {show(r['plan_ms_median'], '>8.1f')}")
    for suffix in ("csv", "json", "png"):
        print(f"wrote {os.path.join(args.out, f'{args.name}.{suffix}')}")
    return 1 if summary["failed"] else 0
