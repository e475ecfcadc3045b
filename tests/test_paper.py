"""The paper-against-ours tables: cost increases worked by hand, the results' search order."""

import json

import pytest

from mcts_gait import paper


def _row(setting, cost, **extra):
    return {"setting": setting, "mean_tracking_cost": cost, "runs": 2, "falls": 0,
            "plan_ms_median": 40.0, "mean_recovery_s": None, "recovered": 0, "pushes": 0,
            "mean_peak_lateral_velocity": None, **extra}


def test_learned_rows_give_the_increase_over_vanilla_beside_the_papers():
    summary = {"rows": [_row("vanilla", 2.0), _row("hybrid", 2.5), _row("vf", 6.0),
                        _row("vf-ood", 3.0)]}
    rows = {r["quantity"].split(":")[0]: r for r in paper.comparison("learned", summary)}
    # in / out of distribution: (2.5 / 2 − 1) = +25 %; 6 / 2 → +200 %; 3 / 2 → +50 %
    assert rows["hybrid"]["ours"] == "+25 % / –" and rows["vf"]["ours"] == "+200 % / +50 %"
    assert rows["vf"]["paper"] == "+11 % / +195 % (ID / OD)"
    assert rows["vf"]["note"] == "ran: vf, vf-ood"
    assert rows["ap"]["ours"] == "– / –" and rows["ap"]["note"] == "not run"
    table = paper.markdown(paper.comparison("learned", summary))
    assert table.splitlines()[0] == "| quantity | paper | ours | note |"


def test_periodic_rows_hold_recovery_and_peak_of_each_gait():
    summary = {"rows": [_row("mcts", 2.3, mean_recovery_s=0.5, recovered=9, pushes=10,
                             mean_peak_lateral_velocity=0.66)]}
    rows = {r["quantity"]: r for r in paper.comparison("periodic", summary)}
    assert rows["mcts: recovery [s]"]["paper"] == 0.6
    assert rows["mcts: recovery [s]"]["ours"] == 0.5
    assert rows["mcts: recovery [s]"]["note"] == "9/10 pushes recovered, 0 falls"
    assert rows["trot-2hz: peak lateral velocity [m/s]"]["ours"] is None


def test_load_looks_in_the_folder_the_variable_the_default_then_the_shipped(tmp_path,
                                                                           monkeypatch):
    for place in ("given", "variable", "shipped", "runs/experiments"):
        (tmp_path / place).mkdir(parents=True)
        (tmp_path / place / "horizon.json").write_text(json.dumps({"rows": [], "from": place}))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(paper, "SHIPPED_RESULTS", str(tmp_path / "shipped"))
    monkeypatch.setenv(paper.RESULTS_VARIABLE, str(tmp_path / "variable"))
    assert paper.load("horizon", str(tmp_path / "given"))["from"] == "given"
    assert paper.load("horizon")["from"] == "variable"
    monkeypatch.delenv(paper.RESULTS_VARIABLE)
    assert paper.load("horizon")["from"] == "runs/experiments"
    (tmp_path / "runs/experiments/horizon.json").unlink()
    assert paper.load("horizon")["from"] == "shipped"
    (tmp_path / "shipped/horizon.json").unlink()
    with pytest.raises(FileNotFoundError, match="mcts-gait experiment horizon --quick"):
        paper.load("horizon")
    with pytest.raises(ValueError, match="no experiment"):
        paper.load("figure10")
