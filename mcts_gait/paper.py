"""The paper's reported results, and ours beside them (the notebooks' figures and tables).

``load(name)`` finds the results an experiment wrote (``mcts-gait experiment NAME``:
``NAME.json``); ``comparison(name, summary)`` gives the rows "quantity, paper, ours" of its
headline numbers; ``figure(name, summary)`` draws our figure with the paper's numbers marked.
Figures 3–6 of the paper give no numbers in its text, only trends: for them the rows carry the
paper's claim and our figure per setting.
"""

from __future__ import annotations

import json
import os
import textwrap

import numpy as np

from mcts_gait.experiments import EXPERIMENTS

RESULTS_VARIABLE = "MCTS_GAIT_RESULTS"
SHIPPED_RESULTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                               "notebooks", "results")

# Numbers the paper states (Sec. IV; recovery and peak lateral velocity read off Fig. 9).
PAPER = {
    "periodic": {"recovery_s": {"mcts": 0.60, "trot-2hz": 0.72, "trot-1.4hz": 0.96},
                 "peak_lateral_velocity": {"mcts": 0.72, "trot-2hz": 0.63, "trot-1.4hz": 0.80}},
    # Fig. 7: mean tracking cost against vanilla MCTS, in / out of the training distribution.
    "learned": {"increase_percent": {"vf": (11, 195), "ap": (12, 484), "hybrid": (None, 7)}},
    # Fig. 8: 0.6 m/s up a slope, the VF trained ≤ 0.5 m/s on flat ground.
    "eod": {"increase_percent": {"vf": 123, "hybrid-M5": 73, "hybrid-M10": 7, "hybrid-M20": 5,
                                 "hybrid-M40": 44},
            "rollout_nodes_percent": {"hybrid-M5": 39, "hybrid-M40": 27}},
}
CLAIMS = {
    "discretisation": "Figs. 3-4: more rollouts M lower the tracking cost; plan time grows with M "
                      "and with a finer tree step; dt 0.08 s, M = 120 chosen",
    "horizon": "Fig. 5: horizons 0.32-1.0 s change the tracking cost only marginally",
    "replanning": "Fig. 6: faster replanning lowers the tracking cost up to 12.5 Hz, then a "
                  "plateau",
}


def load(name: str, folder: str | None = None) -> dict:
    """The summary ``NAME.json`` of experiment ``name``, from ``folder``, else
    ``$MCTS_GAIT_RESULTS``, else ``runs/experiments`` (the command's default), else the results
    shipped with the notebooks. Raises FileNotFoundError naming the places looked in."""
    if name not in EXPERIMENTS:
        raise ValueError(f"no experiment {name!r}; experiments: {', '.join(EXPERIMENTS)}")
    places = [folder] if folder else [os.environ.get(RESULTS_VARIABLE),
                                      os.path.join("runs", "experiments"), SHIPPED_RESULTS]
    for place in filter(None, places):
        path = os.path.join(place, f"{name}.json")
        if os.path.isfile(path):
            with open(path) as f:
                summary = json.load(f)
            summary["source"] = path
            return summary
    raise FileNotFoundError(f"no {name}.json in {', '.join(filter(None, places))}: run "
                            f"`mcts-gait experiment {name} --quick` first")


def _rows(summary: dict) -> dict[str, dict]:
    return {row["setting"]: row for row in summary["rows"]}


def _increase(row: dict | None, baseline: dict | None) -> float | None:
    if not row or not baseline or row["mean_tracking_cost"] is None \
            or not baseline["mean_tracking_cost"]:
        return None
    return 100.0 * (row["mean_tracking_cost"] / baseline["mean_tracking_cost"] - 1.0)


def comparison(name: str, summary: dict) -> list[dict]:
    """Rows {quantity, paper, ours, note} of experiment ``name``'s headline numbers."""
    rows = _rows(summary)
    out = []
    if name == "periodic":
        for label in ("mcts", "trot-2hz", "trot-1.4hz"):
            row = rows.get(label, {})
            for key, column, unit in (("recovery_s", "mean_recovery_s", "s"),
                                      ("peak_lateral_velocity", "mean_peak_lateral_velocity",
                                       "m/s")):
                out.append({"quantity": f"{label}: {key.replace('_s', '').replace('_', ' ')} "
                                        f"[{unit}]",
                            "paper": PAPER[name][key][label], "ours": row.get(column),
                            "note": f"{row.get('recovered', 0)}/{row.get('pushes', 0)} pushes "
                                    f"recovered, {row.get('falls', 0)} falls"})
            out.append({"quantity": f"{label}: mean tracking cost P̃", "paper": None,
                        "ours": row.get("mean_tracking_cost"), "note": ""})
    elif name in ("learned", "eod"):
        baseline = rows.get("vanilla")
        for label, paper in PAPER[name]["increase_percent"].items():
            if name == "learned":     # in / out of distribution: label and label-ood
                paper_text = " / ".join(f"{v:+d} %" if v is not None else "–"
                                        for v in paper) + " (ID / OD)"
                ours = [_increase(rows.get(key), baseline) for key in (label, f"{label}-ood")]
                ours_text = " / ".join("–" if v is None else f"{v:+.0f} %" for v in ours)
                ran = [key for key in (label, f"{label}-ood") if key in rows]
                note = "not run" if not ran else f"ran: {', '.join(ran)}"
            else:
                paper_text = f"{paper:+d} %"
                ours = _increase(rows.get(label), baseline)
                ours_text = None if ours is None else f"{ours:+.0f} %"
                note = "" if label in rows else "not run"
            out.append({"quantity": f"{label}: tracking cost vs vanilla", "paper": paper_text,
                        "ours": ours_text, "note": note})
    else:
        for label, row in rows.items():
            out.append({"quantity": f"{label}: mean tracking cost P̃ / plan ms",
                        "paper": CLAIMS[name] if not out else "",
                        "ours": None if row["mean_tracking_cost"] is None else
                        f"{row['mean_tracking_cost']:.2f} / "
                        f"{row['plan_ms_median'] or float('nan'):.0f}",
                        "note": f"{row['runs']} runs, {row['falls']} falls"})
    return out


def markdown(rows: list[dict]) -> str:
    """The rows of ``comparison`` as a Markdown table."""
    def cell(value):
        if value is None:
            return "–"
        return f"{value:.2f}" if isinstance(value, float) else str(value)
    lines = ["| quantity | paper | ours | note |", "| --- | --- | --- | --- |"]
    lines += [f"| {r['quantity']} | {cell(r['paper'])} | {cell(r['ours'])} | {r['note']} |"
              for r in rows]
    return "\n".join(lines)


def figure(name: str, summary: dict):
    """Our figure of experiment ``name`` with the paper's numbers marked (a matplotlib Figure)."""
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    if name == "periodic":
        figure, (axis, bars) = plt.subplots(1, 2, figsize=(11, 3.6))
        for label, response in summary.get("responses", {}).items():
            if response is None:
                continue
            t, mean, spread = (np.asarray(response[k]) for k in ("time", "mean", "std"))
            line, = axis.plot(t, mean, label=f"{label} ({response['pushes']} pushes)")
            axis.fill_between(t, mean - spread, mean + spread, alpha=0.15,
                              color=line.get_color())
            paper = PAPER["periodic"]["recovery_s"].get(label)
            if paper is not None:
                axis.axvline(paper, color=line.get_color(), linestyle=":", linewidth=1)
        axis.axhline(0.0, color="black", linewidth=0.5)
        axis.set_xlabel("time after the push [s] (dotted: the paper's recovery times)")
        axis.set_ylabel("lateral velocity [m/s]")
        axis.legend(fontsize=8)
        labels = [r["setting"] for r in rows]
        ours = [r["mean_recovery_s"] or 0.0 for r in rows]
        paper = [PAPER["periodic"]["recovery_s"].get(label, 0.0) for label in labels]
        x = np.arange(len(labels))
        bars.bar(x - 0.2, ours, 0.4, label="ours")
        bars.bar(x + 0.2, paper, 0.4, label="paper")
        bars.set_xticks(x, labels)
        bars.set_ylabel("time back to zero lateral velocity [s]")
        bars.legend(fontsize=8)
    else:
        figure, bars = plt.subplots(figsize=(7, 3.6))
        labels = [r["setting"] for r in rows]
        values = [r["mean_tracking_cost"] or 0.0 for r in rows]
        bars.bar(labels, values, yerr=[r["tracking_cost_std"] or 0.0 for r in rows])
        bars.set_ylabel("mean MPC tracking cost P̃")
        bars.tick_params(axis="x", rotation=45)
        marks = PAPER.get(name, {}).get("increase_percent", {})
        for i, label in enumerate(labels):
            outside = label.endswith("-ood")
            paper = marks.get(label.removesuffix("-ood"))
            if isinstance(paper, tuple):        # (in, out of distribution)
                paper = paper[1] if outside else paper[0]
            if paper is not None:
                bars.annotate(f"paper {paper:+d} %", (i, values[i]), ha="center",
                              va="bottom", fontsize=7)
        claim = CLAIMS.get(name, f"{name}: tracking cost (paper's increase on top)")
        bars.set_title(textwrap.fill(claim, 90), fontsize=8)
    source = summary.get("source", "")
    source = os.path.relpath(source) if source else ""
    figure.suptitle(f"{name} — {source}", fontsize=8)
    figure.tight_layout()
    return figure
