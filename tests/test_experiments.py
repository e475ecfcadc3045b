"""The experiments' runner on a shrunken protocol: one push per setting, runs resumed."""

import csv
import dataclasses
import os

import pytest

from mcts_gait import experiments

TINY = experiments.Protocol(pushes_per_phase=1, swing_phases=(0.0,), push_interval=1.2,
                            settle_time=0.3)


def test_periodic_writes_its_table_and_figure_and_resumes(tmp_path, capsys):
    out = str(tmp_path)
    summary = experiments.run("periodic", out, quick=True, jobs=2, protocol=TINY)
    assert summary["failed"] == []
    rows = {r["setting"]: r for r in summary["rows"]}
    assert set(rows) == {"mcts", "trot-1.4hz", "trot-2hz"}
    for row in rows.values():
        assert row["runs"] == 1 and row["pushes"] == 1
        assert row["mean_tracking_cost"] > 0 and row["mean_peak_lateral_velocity"] > 0.1
    assert rows["trot-2hz"]["falls"] == 0 and rows["trot-2hz"]["recovered"] == 1
    assert rows["mcts"]["mean_predicted_cost"] is not None
    assert rows["trot-2hz"]["mean_predicted_cost"] is None              # no planner
    with open(os.path.join(out, "periodic.csv")) as f:
        assert [r["setting"] for r in csv.DictReader(f)] == ["mcts", "trot-1.4hz", "trot-2hz"]
    assert os.path.getsize(os.path.join(out, "periodic.png")) > 10_000
    curves = experiments.lateral_responses(
        experiments.run_folder(out, "periodic", experiments.periodic(True, {})[1], 0.0),
        window=0.5)
    assert len(curves) == 1 and curves[0].shape == (500,)
    assert abs(curves[0]).max() > 0.1                                  # the push shows
    response = summary["responses"]["trot-1.4hz"]           # every 10 ms, ≥ 90 % of 0.9 s
    assert response["pushes"] == 1 and 81 <= len(response["mean"]) <= 90
    assert response["mean"][:50:10] == [float(v) for v in curves[0][:500:100]]
    assert max(response["std"]) == 0.0                                 # one push: no spread
    capsys.readouterr()
    again = experiments.run("periodic", out, quick=True, protocol=TINY)
    assert "3 of 3 runs already done" in capsys.readouterr().out
    assert again["rows"] == summary["rows"]


def test_every_experiment_has_quick_settings():
    for name, settings in experiments.EXPERIMENTS.items():
        quick, full = settings(True, {}), settings(False, {})
        assert 1 <= len(quick) <= len(full), name
        assert len({s.label for s in full}) == len(full), name


def test_learned_adds_out_of_distribution_settings_for_networks_trained_without_pushes():
    base = [s.label for s in experiments.learned(False, {})]
    assert base == ["vanilla", "hybrid", "vf"]
    settings = experiments.learned(False, {"ap": "ap_dir", "vf_ood": "vf_np", "ap_ood": "ap_np"})
    assert [s.label for s in settings] == ["vanilla", "hybrid", "vf", "ap", "hybrid-ood",
                                           "vf-ood", "ap-ood"]
    by_label = {s.label: s for s in settings}
    assert by_label["hybrid-ood"].checkpoint == by_label["vf-ood"].checkpoint == "vf_np"
    assert by_label["ap-ood"].checkpoint == "ap_np" and by_label["ap"].checkpoint == "ap_dir"
    assert by_label["hybrid"].checkpoint == experiments.VALUE_FUNCTION


def test_eod_walks_up_the_slope_without_pushes_in_one_run_per_setting():
    paper = experiments.protocol_for("eod", experiments.PAPER)
    assert paper.swing_phases == (0.0,) and "sim.push.force=0.0" in paper.overrides(0.0)
    assert paper.duration == experiments.PAPER.duration           # as long as a pushed run
    assert experiments.protocol_for("learned", experiments.PAPER) == experiments.PAPER
    slope = experiments.eod(False, {})[0].overrides
    assert "terrain.kind=slope" in slope and "sim.forward=0.6" in slope


def test_expected_minutes_scale_the_measured_runs_by_hand():
    paper = experiments.PAPER                                    # 33.5 s runs, as measured
    vanilla = experiments.discretisation(False, {})
    by_label = {s.label: s for s in vanilla}
    minutes = experiments.expected_minutes
    assert minutes(by_label["dt0.08-M120"], paper) == pytest.approx(36.2)
    assert minutes(by_label["dt0.08-M5"], paper) == pytest.approx(3.6)
    assert minutes(by_label["dt0.04-M120"], paper) == pytest.approx(72.4)   # 16-step tree
    trot = experiments.periodic(False, {})[1]
    assert minutes(trot, dataclasses.replace(paper, pushes_per_phase=4)) == pytest.approx(
        2.2 * 15.5 / 33.5)
    # GPU: 1 min compiling + (419 plans × 0.1 s + 8,375 MPC solves × 3 ms) / 60
    assert minutes(by_label["dt0.08-M120"], paper, "gpu") == pytest.approx(
        1 + (33.5 * 12.5 * 0.1 + 33.5 * 250 * 0.003) / 60)
