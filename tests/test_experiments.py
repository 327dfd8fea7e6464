"""Every experiment script runs in --quick mode, writes its outputs and gets its values checked."""

import importlib
import json
from pathlib import Path

import pytest

QUICK_RUN = ["hsmm_recovery", "dressing", "structure", "stream_weights"]  # run by test_quick_run below
OWN_TEST = ["priors", "shoe", "baxter_dressing"]  # each has its own quick test below (one run, values checked)
DRIVERS = ["paper"]  # scripts that run the experiments, not experiments themselves


def test_every_script_is_listed():
    folder = Path(__file__).resolve().parents[1] / "experiments"
    scripts = sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))
    # an experiment with its own tests/test_<name>_experiment.py runs its --quick smoke test there
    own_file = {p.stem[len("test_"):-len("_experiment")] for p in Path(__file__).parent.glob("test_*_experiment.py")}
    assert scripts == sorted(set(QUICK_RUN + OWN_TEST + DRIVERS) | own_file), "add new experiment scripts here"


@pytest.mark.parametrize("name", QUICK_RUN)
def test_quick_run(name, tmp_path):
    module = importlib.import_module(f"experiments.{name}")
    metrics = module.main(["--quick", "--out", str(tmp_path), "--seed", "0", *EXTRA_ARGS.get(name, [])])
    assert isinstance(metrics, dict)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 0 and "git_commit" in saved
    assert (tmp_path / "results.md").exists()
    assert list(tmp_path.glob("*.png")), "each experiment writes at least one figure"
    CHECKS.get(name, lambda m, p: None)(saved, tmp_path)


def _check_dressing(m, out):
    """The quick dressing run's values: finite RMSEs, waiting much calmer with sensing, LOO within a bound."""
    import math

    assert m["protocol"] == "all_demos" and m["select"] in ("likelihood", "heldout")
    for row, r in m["rmse_cm"].items():
        for split in ("train", "test"):
            assert math.isfinite(r[split]["mean"]) and math.isfinite(r[split]["std"]), (row, split)
    # the sensorimotor robot stays when the hand is out of reach; the only-motor one dresses anyway
    wait = m["waiting_displacement_cm"]
    assert wait["sensorimotor"] < 5.0 and wait["sensorimotor"] < 0.25 * wait["only_motor"]
    # a broken model (wrong frames, no tracking) misses the demo by tens of cm; quick mode gets a few cm
    assert m["rmse_cm"]["sensorimotor"]["train"]["mean"] < 5.0
    assert m["rmse_cm"]["sensorimotor"]["test"]["mean"] < 12.0
    assert m["fit_warnings"] == []  # the run fails on an EM note; none is expected here
    assert set(m["structure"]) == {"mo", "sm"} and "state_sequences" in m["structure"]["sm"]


def _check_structure(metrics, out):
    props = metrics["proportions"]
    assert [(p["n_demos"], p["sigma_s"], p["n_inits"]) for p in props] == [(5, 0.225, 3), (5, 0.025, 3)]
    for p in props:
        assert abs(p["a"] + p["b"] + p["c"] - 1) < 1e-12
    assert props[0]["a"] > 0, "with the paper's largest sensory regularisation some restart finds the desired structure"
    assert metrics["a_exits_match_truth"] == 1.0  # the classifier's (a) exits are the generator's hand-over demos
    assert set(metrics["claims"]) >= {"less_reg_more_b_then_c", "more_demos_more_a"}
    assert all(isinstance(metrics["claims"][k], bool) for k in ("less_reg_more_b_then_c", "more_demos_more_a"))
    assert (out / "proportions.png").exists() and (out / "graph_a.png").exists() and (out / "demos_states.png").exists()
    assert metrics["sweep"]["computed"] == 2 and len(list((out / "cells").glob("*.json"))) == 2


def _check_stream_weights(m, out):
    """The quick stream-weight run: both candidates scored on both protocols, finite values, the weight reported."""
    import math

    rows = m["table"]["dressing"]
    for protocol, key in (("all_demos", "sm_loo"), ("dressing_only", "mo_loo")):
        for cand in ("w = 1", "auto"):
            row = rows[protocol][cand]["0"]
            assert math.isfinite(row[key]) and row[key] > 0, (protocol, cand, row)
    assert rows["all_demos"]["auto"]["0"]["weights_chosen"][0] < 1.0
    assert rows["all_demos"]["w = 1"]["0"]["weights_chosen"][0] == 1.0
    assert "oracle_loo" in rows["all_demos"]["auto"]["0"] and m["selection"]


CHECKS = {"dressing": _check_dressing, "structure": _check_structure, "stream_weights": _check_stream_weights}
EXTRA_ARGS = {"structure": ["--backend", "serial"], "stream_weights": ["--backend", "serial"]}  # the process backend is tested in test_sweep.py


def test_dressing_run_fails_on_an_unexpected_em_note():
    from experiments.dressing import fail_on_notes

    fail_on_notes([])
    with pytest.raises(RuntimeError, match="EM warned 1 time"):
        fail_on_notes(["2 state(s) lost their weight"])


def test_priors_quick_values(tmp_path):
    import math

    module = importlib.import_module("experiments.priors")
    m = module.main(["--quick", "--out", str(tmp_path), "--seed", "0"])
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 0 and "git_commit" in saved and (tmp_path / "results.md").exists()
    ring = m["ring"]
    values = [ring[k]["heldout_nats_per_point"] for k in ("true model", "eq. 19", "weak_prior", "Pyro posterior (SVI)")]
    assert all(math.isfinite(v) for v in values)
    # the claim's direction: the prior recovers held-out likelihood that eq. 19's zero switches lose
    assert ring["weak_prior"]["heldout_nats_per_point"] > ring["eq. 19"]["heldout_nats_per_point"]
    assert ring["weak_prior"]["zero_switches"] == 0  # a Dirichlet with α > 1 never learns an exact zero
    assert all(math.isfinite(m["dressing"][k]["loo_nats_per_point"]) for k in ("eq. 19", "weak_prior"))
    assert (tmp_path / "duration_spread.png").exists() and (tmp_path / "heldout.png").exists()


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


def test_paper_claims_are_the_booleans_flattened():
    """Nested claim groups get dotted names; numbers kept beside the claims are not claims."""
    from experiments.paper import claim_list

    metrics = {"claims": {"a_smoother": True, "R_at_which": 0.03, "s_shape": {"option_correct": False, "n": 3}},
               "claims_leave_one_out": {"a_smoother": False}, "rmse_cm": {"x": True}}
    assert claim_list(metrics) == [("a_smoother", True), ("s_shape.option_correct", False),
                                   ("leave_one_out.a_smoother", False)]
