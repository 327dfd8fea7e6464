"""Every experiment script runs in --quick mode and writes its outputs."""

import importlib
import json
from pathlib import Path

import pytest

EXPERIMENTS = ["hsmm_recovery", "dressing", "baxter_dressing", "shoe"]
DRIVERS = ["paper"]  # scripts that run the experiments, not experiments themselves


def test_every_script_is_listed():
    folder = Path(__file__).resolve().parents[1] / "experiments"
    scripts = sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))
    assert scripts == sorted(EXPERIMENTS + DRIVERS), "add new experiment scripts to EXPERIMENTS"


VALUE_TESTED = ["shoe", "baxter_dressing"]  # their own tests below run them once and check values


@pytest.mark.parametrize("name", [e for e in EXPERIMENTS if e not in VALUE_TESTED])
def test_quick_run(name, tmp_path):
    module = importlib.import_module(f"experiments.{name}")
    metrics = module.main(["--quick", "--out", str(tmp_path), "--seed", "0"])
    assert isinstance(metrics, dict)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 0 and "git_commit" in saved
    assert (tmp_path / "results.md").exists()
    assert list(tmp_path.glob("*.png")), "each experiment writes at least one figure"


def test_shoe_quick_values(tmp_path):
    """Table 2's keys with finite values, and variant (a): no collision, waiting means staying near the start."""
    import math

    from experiments import shoe

    m = shoe.main(["--quick", "--out", str(tmp_path), "--seed", "0"])
    for model in ("sensorimotor", "tp_a", "tp_b"):
        for split in ("train", "test"):
            value = m["relative_rmse"][model][split]
            assert math.isfinite(value["mean"]) and value["mean"] > 0 and value["std"] >= 0
    # the time-aligned RMSE includes timing, so a reproduction is a few demo spreads away, not tens
    assert m["relative_rmse"]["sensorimotor"]["train"]["mean"] < 10
    a = m["variant_a"]
    assert 0.0 <= a["side_correct"] <= 1.0
    assert a["train"]["side_correct"] == 1.0
    assert a["min_clearance_cm"] > 0 and a["train"]["min_clearance_cm"] > 0
    assert a["train"]["waiting_displacement_cm"] < 2.0      # trained on it: the robot stays put
    assert set(m["claims"]) >= {"sensorimotor_best_test", "tp_b_better_than_tp_a_test"}
    assert all(isinstance(v, bool) for v in m["claims"].values())
    names = {p.name for p in tmp_path.glob("*.png")}
    assert {"variant_a.png", "variant_b_sensorimotor.png", "variant_b_tp_b.png", "variant_b_demos.png"} <= names


def test_paper_driver_runs_reports_missing_and_writes_the_index(tmp_path, monkeypatch):
    """Quick mode on the cheapest experiment plus one that is not there: the index reports both."""
    from experiments import paper

    monkeypatch.setattr(paper, "EXPERIMENTS", [("hsmm_recovery", "recovery"), ("not_an_experiment", "absent")])
    outcomes = paper.main(["--quick", "--out", str(tmp_path)])
    status = {o.name: o.status for o in outcomes}
    assert status == {"hsmm_recovery": "ok", "not_an_experiment": "missing"}
    assert outcomes[0].seconds > 0
    index = (tmp_path / "index.md").read_text()
    assert "| not_an_experiment | absent | missing | – |" in index
    assert "[recovery.png](hsmm_recovery/recovery.png)" in index
    assert "true duration" in index  # hsmm_recovery's own table is included
    assert "torch" in index and "Total run time" in index
    saved = json.loads((tmp_path / "index.json").read_text())
    assert saved["experiments"]["hsmm_recovery"]["status"] == "ok"


def test_paper_index_puts_the_paper_beside_ours_and_checks_claims(tmp_path):
    from experiments import paper

    out = tmp_path / "shoe"
    out.mkdir()
    rel = {m: {"train": {"mean": 1.5, "std": 0.25}, "test": {"mean": 2.0, "std": 0.5}} for m in ("sensorimotor", "tp_a")}
    metrics = {"relative_rmse": rel, "claims": {"sensorimotor_best_test": True, "tp_b_better_than_tp_a_test": False}}
    (out / "metrics.json").write_text(json.dumps(metrics))
    (out / "results.md").write_text("# Shoe\n\n| a | b |\n|---|---|\n| 1 | 2 |\n")
    text = paper.write_index([paper.Outcome("shoe", "ok", 12.0, out)], tmp_path, quick=True, seconds=12.0)
    assert "| sensorimotor | 1.26 ± 0.45 | 1.48 ± 0.47 | 1.50 ± 0.25 | 2.00 ± 0.50 |" in text
    assert "| TP model (b) | 1.35 ± 0.49 | 2.23 ± 1.59 | – | – |" in text  # absent from metrics: not invented
    assert "| shoe | sensorimotor_best_test | **true** |" in text
    assert "| shoe | tp_b_better_than_tp_a_test | **false** |" in text
    assert "dressing not run" in text


def test_baxter_dressing_quick_values(tmp_path):
    """The push results stay; the three controllers of sec. 4.2 get the issue's keys with finite values,
    and in the moving-hand scenario the proposed controller dresses while GMR-only stops short."""
    import math

    from experiments import baxter_dressing

    m = baxter_dressing.main(["--quick", "--out", str(tmp_path), "--seed", "0"])
    assert m["push"]["varied"]["max_deviation_cm"] > m["push"]["agreed"]["max_deviation_cm"]
    for name in ("proposed", "gmr_only", "time_only"):
        c = m[name]
        assert 0.0 <= c["completed"] <= 1.0
        assert math.isfinite(c["start_delay_s"]) and c["start_delay_s"] >= 0
        assert math.isfinite(c["final_distance_to_shoulder_cm"])
        assert 0 < c["max_torque_ratio"] < 10
    assert m["proposed"]["completed"] == 1.0
    assert m["gmr_only"]["final_distance_to_shoulder_cm"] > m["comparison"]["completion_tolerance_cm"]
    assert all(isinstance(v, bool) for v in m["claims"].values())
    assert {"paths.png", "push.png", "comparison.png"} <= {p.name for p in tmp_path.glob("*.png")}


def test_paper_index_only_rebuilds_from_existing_results(tmp_path):
    from experiments import paper

    (tmp_path / "shoe").mkdir()
    (tmp_path / "shoe" / "metrics.json").write_text(json.dumps({"seconds": 42.0, "claims": {"x": True}}))
    outcomes = paper.main(["--index-only", "--only", "shoe,dressing", "--out", str(tmp_path)])
    assert [(o.name, o.status, o.seconds) for o in outcomes] == [("shoe", "ok", 42.0), ("dressing", "not run", None)]
    assert "| shoe | x | **true** |" in (tmp_path / "index.md").read_text()
