"""Every experiment script runs in --quick mode, writes its outputs and gets its values checked."""

import importlib
import json
import os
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
    # the sensorimotor robot stays when the hand is out of reach; the only-motor one cannot tell the
    # situations apart, so it either dresses anyway or (its plan kept in the start state, where the
    # waiting demos end) does not dress at all
    wait = m["waiting_displacement_cm"]
    assert wait["sensorimotor"] < 5.0
    assert wait["sensorimotor"] < 0.25 * wait["only_motor"] or m["rmse_cm"]["only_motor"]["train"]["mean"] > 10.0
    # a broken model (wrong frames, no tracking) misses the demo by tens of cm; quick mode gets a few cm
    assert m["rmse_cm"]["sensorimotor"]["train"]["mean"] < 5.0
    assert m["rmse_cm"]["sensorimotor"]["test"]["mean"] < 12.0
    assert m["fit_warnings"] == []  # the run fails on an EM note; none is expected here
    # the timing oracle beside every RMSE; the rows of one model share it (it ignores the policy mode)
    oracle = m["timing_oracle_rmse_cm"]
    assert set(oracle) == set(m["rmse_cm"])
    for row, o in oracle.items():
        for split in ("train", "test"):
            assert math.isfinite(o[split]["mean"]) and o[split]["mean"] > 0, (row, split)
    assert oracle["sensorimotor"] == oracle["sensorimotor_robot_feedback"]
    assert "timing oracle: training" in (out / "results.md").read_text()
    assert set(m["structure"]) == {"mo", "sm"} and "state_sequences" in m["structure"]["sm"]


def _check_structure(metrics, out):
    props = metrics["proportions"]
    assert [(p["n_demos"], p["sigma_s"], p["n_inits"]) for p in props] == [(5, 0.225, 3), (5, 0.025, 3)]
    for p in props:
        assert abs(p["a"] + p["b"] + p["c"] - 1) < 1e-12
    assert props[0]["a"] > 0, "with the paper's largest sensory regularisation some restart finds the desired structure"
    assert metrics["a_exits_match_truth"] == 1.0  # the classifier's (a) exits are the generator's hand-over demos
    from experiments.structure import claims

    # the saved claims are the ones the saved proportions give (claims() itself: test_structure_claims)
    assert metrics["claims"] == json.loads(json.dumps(claims(props)[0]))
    assert metrics["claims_any_part_split"] == json.loads(json.dumps(claims(metrics["proportions_any_part_split"])[0]))
    assert set(metrics["claims"]) >= {"less_reg_more_b_then_c", "more_demos_more_a"}
    assert_reasons_from_numbers(metrics)
    assert set(metrics["claim_reasons"]) >= {"any_part_split.less_reg_more_b_then_c", "more_demos_more_a"}
    assert (out / "proportions.png").exists() and (out / "graph_a.png").exists() and (out / "demos_states.png").exists()
    assert metrics["sweep"]["computed"] == 2 and len(list((out / "cells").glob("*.json"))) == 2


def _check_hsmm_recovery(m, out):
    """The quick recovery run (4 states, 4 demos, 4 restarts): every true state found by exactly
    one learned state, durations and transitions close. Measured with --seed 0: duration means
    within 13.3 %, transition probabilities within 1e-25 (a deterministic cycle); the bounds
    leave room for another seed, not for a wrong model (a missed state gives errors ~1)."""
    assert m["states_matched_one_to_one"] is True
    assert 0 <= m["duration_mean_rel_error_max"] < 0.25
    assert 0 <= m["transition_abs_error_max"] < 0.05
    assert m["best_restart"] in range(m["n_restarts"]) and all(m["converged"])


def test_structure_claims():
    """The two claims of Figs. 14-17 on proportions with known answers, each way."""
    from experiments.structure import claims

    def row(n, sigma, a, b, c):
        return {"n_demos": n, "sigma_s": sigma, "n_inits": 10, "a": a, "b": b, "c": c}

    paper_like = [row(5, 0.225, 0.6, 0.3, 0.1), row(5, 0.1, 0.3, 0.5, 0.2), row(5, 0.025, 0.0, 0.3, 0.7),
                  row(10, 0.225, 0.9, 0.1, 0.0)]
    got = claims(paper_like)[0]
    assert got["less_reg_more_b_then_c"] is True and got["more_demos_more_a"] is True
    assert got["sigma_centroid_5_demos"]["a"] == pytest.approx((0.225 * 0.6 + 0.1 * 0.3) / 0.9)
    reversed_ = [row(5, 0.225, 0.0, 0.3, 0.7), row(5, 0.1, 0.3, 0.5, 0.2), row(5, 0.025, 0.6, 0.3, 0.1),
                 row(10, 0.225, 0.0, 0.2, 0.8)]
    got = claims(reversed_)[0]
    assert got["less_reg_more_b_then_c"] is False and got["more_demos_more_a"] is False
    no_a = [row(5, 0.225, 0.0, 0.5, 0.5), row(5, 0.025, 0.0, 0.2, 0.8)]  # no (a) at all: no centroid, no claim
    assert claims(no_a)[0]["less_reg_more_b_then_c"] is False and claims(no_a)[0]["more_demos_more_a"] is False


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


CHECKS = {"dressing": _check_dressing, "structure": _check_structure, "hsmm_recovery": _check_hsmm_recovery,
          "stream_weights": _check_stream_weights}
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
    # Table 2's TP baselines plan on durations and transitions alone; the robot-feedback variant is an extra row
    assert m["tp_policy_mode"] == {"tp_a": "time-only", "tp_b": "time-only", "tp_a_robot_feedback": "transitions",
                                   "tp_b_robot_feedback": "transitions"}
    for model in m["relative_rmse"]:
        for split in ("train", "test"):
            oracle = m["timing_oracle_relative_rmse"][model][split]["mean"]
            assert math.isfinite(oracle) and oracle > 0
    # same fitted model, same timing oracle: the extra rows differ from the baselines only in the policy
    assert m["timing_oracle_relative_rmse"]["tp_b"] == m["timing_oracle_relative_rmse"]["tp_b_robot_feedback"]
    a = m["variant_a"]
    assert 0.0 <= a["side_correct"] <= 1.0
    assert a["train"]["side_correct"] == 1.0
    assert a["min_clearance_cm"] > 0 and a["train"]["min_clearance_cm"] > 0
    assert a["train"]["waiting_displacement_cm"] < 2.0      # trained on it: the robot stays put
    assert set(m["claims"]) >= {"sensorimotor_best_test", "tp_b_better_than_tp_a_test"}
    # the saved claims are what the saved numbers give: each the comparison its name says
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["claims"] == shoe.claims(saved).holds
    test = {k: saved["relative_rmse"][k]["test"]["mean"] for k in ("sensorimotor", "tp_a", "tp_b")}
    assert saved["claims"]["tp_b_better_than_tp_a_test"] == (test["tp_b"] < test["tp_a"])
    assert saved["claims"]["sensorimotor_best_test"] == (test["sensorimotor"] < min(test["tp_a"], test["tp_b"]))
    assert_reasons_from_numbers(m)
    # the reason quotes the numbers the claim compares
    test = {k: m["relative_rmse"][k]["test"]["mean"] for k in ("sensorimotor", "tp_a", "tp_b")}
    assert f"{test['tp_b']:.2f}" in m["claim_reasons"]["tp_b_better_than_tp_a_test"]
    assert f"{test['tp_a']:.2f}" in m["claim_reasons"]["tp_b_better_than_tp_a_test"]
    names = {p.name for p in tmp_path.glob("*.png")}
    assert {"variant_a.png", "variant_b_sensorimotor.png", "variant_b_tp_b.png", "variant_b_demos.png"} <= names


def test_paper_driver_runs_reports_missing_and_writes_the_index(tmp_path, monkeypatch):
    """Quick mode on the cheapest experiment plus one that is not there: the index reports both."""
    from experiments import paper

    monkeypatch.setattr(paper, "EXPERIMENTS", [("hsmm_recovery", "recovery"), ("not_an_experiment", "absent")])
    outcomes = paper.main(["--quick", "--out", str(tmp_path), "--timing-out", str(tmp_path / "bench" / "paper.json")])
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
    # the run time of the whole run (paper_s) and of each experiment, in the index and the benchmark file
    timing = json.loads((tmp_path / "bench" / "paper.json").read_text())
    assert timing["paper_s"] == saved["paper_s"] >= outcomes[0].seconds > 0
    assert timing["experiments_s"] == {"hsmm_recovery": outcomes[0].seconds, "not_an_experiment": None}
    assert timing["quick"] is True and timing["machine"]["cpus"] == os.cpu_count()


def test_paper_index_puts_the_paper_beside_ours_and_checks_claims(tmp_path):
    from experiments import paper

    out = tmp_path / "shoe"
    out.mkdir()
    rel = {m: {"train": {"mean": 1.5, "std": 0.25}, "test": {"mean": 2.0, "std": 0.5}} for m in ("sensorimotor", "tp_a")}
    oracle = {"sensorimotor": {"train": {"mean": 1.25, "std": 0.5}, "test": {"mean": 1.75, "std": 0.5}}}
    metrics = {"relative_rmse": rel, "timing_oracle_relative_rmse": oracle,
               "claims": {"sensorimotor_best_test": True, "tp_b_better_than_tp_a_test": False, "other": False},
               "claim_names": {"tp_b_better_than_tp_a_test": "TP (b) tests better"},
               "claim_reasons": {"tp_b_better_than_tp_a_test": "TP (b)'s 3.1 is not below TP (a)'s 2.0."}}
    (out / "metrics.json").write_text(json.dumps(metrics))
    (out / "results.md").write_text("# Shoe\n\n| a | b |\n|---|---|\n| 1 | 2 |\n")
    text = paper.write_index([paper.Outcome("shoe", "ok", 12.0, out)], tmp_path, quick=True, seconds=12.0)
    assert "| sensorimotor | 1.26 ± 0.45 | 1.48 ± 0.47 | 1.50 ± 0.25 | 2.00 ± 0.50 | 1.25 ± 0.50 | 1.75 ± 0.50 |" in text
    assert "| TP model (b) | 1.35 ± 0.49 | 2.23 ± 1.59 | – | – | – | – |" in text  # absent from metrics: not invented
    assert "| shoe | sensorimotor_best_test |  | **true** |  |" in text
    assert ("| shoe | tp_b_better_than_tp_a_test | TP (b) tests better | **false** | TP (b)'s 3.1 is not below "
            "TP (a)'s 2.0. |") in text
    assert f"| shoe | other |  | **false** | {paper.NO_REASON} |" in text  # a false claim without a reason is flagged
    # the summary opens the index: counts, the headline tables, then why each false claim is false
    assert text.index("## Summary") < text.index("Table 2: relative RMSE") < text.index("## Experiments")
    assert "**1 of 3 claims hold, 2 are false**" in text
    assert "| shoe | 3 | 1 | 2 |" in text
    assert "- **shoe**, TP (b) tests better (`tp_b_better_than_tp_a_test`): TP (b)'s 3.1 is not below" in text
    assert "dressing not run" in text
    saved = json.loads((tmp_path / "index.json").read_text())
    assert saved["claims"]["total"] == 3 and saved["claims"]["true"] == 1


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
    # issue 15 §2: the proposed controller within the effort limits, gravity leaving torque to spare
    p = m["proposed"]
    assert p["max_torque_ratio"] <= 1.0 and p["saturation_share"] == 0.0 and p["gravity_share"] <= 0.6
    assert m["torque"]["free"]["max_torque_ratio"] <= 1.0 and m["gravity_share"]["arm_runs"] <= 0.6
    for name in ("proposed", "gmr_only", "time_only"):
        for row in m[name]["per_scenario"]:
            assert row["max_applied_torque_ratio"] <= 1.0 + 1e-12  # what reaches the motors never exceeds
            assert row["max_applied_torque_ratio"] <= row["max_torque_ratio"] + 1e-12
            assert 0.0 <= row["saturation_share"] <= 1.0
    # issue 14 §4: the time-only baseline, blind to the person and with the frames of before their arrival,
    # enters its reach state long before the hand comes to rest, and does not dress
    reach, movement = m["comparison"]["reach_states"], m["comparison"]["movement_states"]
    assert reach and set(reach) < set(movement) <= set(range(8))
    t = m["time_only"]["per_scenario"][0]
    assert t["reach_state_starts_s"] is not None and t["start_delay_signed_s"] < -0.3
    assert m["time_only"]["completed"] == 0.0
    assert p["start_delay_s"] < m["time_only"]["start_delay_s"]
    # the claims follow from the numbers
    c = m["claims"]
    assert c["torques_within_effort_limits"] == all(m[n]["max_torque_ratio"] <= 1.0 for n in ("proposed", "gmr_only",
                                                                                             "time_only"))
    assert c["proposed_synchronises_best"] == all(p["start_delay_s"] < m[n]["start_delay_s"]
                                                  for n in ("gmr_only", "time_only"))
    assert c["only_proposed_completes"] == (p["completed"] == 1.0 and m["gmr_only"]["completed"] < 1.0
                                            and m["time_only"]["completed"] < 1.0)
    assert c["proposed_within_effort_limits"] and c["gravity_leaves_torque_to_spare"]
    assert_reasons_from_numbers(m)
    assert f"{m['time_only']['max_torque_ratio']:.2f}" in m["claim_reasons"]["torques_within_effort_limits"]
    assert {"paths.png", "push.png", "comparison.png"} <= {p.name for p in tmp_path.glob("*.png")}


def test_paper_index_only_rebuilds_from_existing_results(tmp_path):
    from experiments import paper

    (tmp_path / "shoe").mkdir()
    (tmp_path / "shoe" / "metrics.json").write_text(json.dumps({"seconds": 42.0, "claims": {"x": True}}))
    outcomes = paper.main(["--index-only", "--only", "shoe,dressing", "--out", str(tmp_path)])
    assert [(o.name, o.status, o.seconds) for o in outcomes] == [("shoe", "ok", 42.0), ("dressing", "not run", None)]
    assert "| shoe | x |  | **true** |  |" in (tmp_path / "index.md").read_text()


def assert_reasons_from_numbers(metrics):
    """Every claim of a quick run has a readable name and a reason, and a false claim's reason quotes a number."""
    import re

    from experiments.paper import claims_of

    claims = claims_of("x", metrics)
    assert claims, "the experiment recorded no claims"
    for c in claims:
        assert c.name != c.key and c.reason, c.key
        if not c.holds:
            assert re.search(r"\d", c.reason), (c.key, c.reason)


def test_shoe_claim_reasons_are_computed_from_the_metrics():
    """The sentence changes with the numbers it is built from (not typed in), and agrees with the boolean."""
    from experiments import shoe

    def metrics(sm_test, tp_a_test, tp_b_test, pull_tp_b, clearance):
        rel = {k: {"test": {"mean": v, "std": 0.0}} for k, v in
               (("sensorimotor", sm_test), ("tp_a", tp_a_test), ("tp_b", tp_b_test))}
        pull = {"sensorimotor": {"test": {"mean": -1.0}}, "tp_b": {"test": {"mean": pull_tp_b}}}
        return {"relative_rmse": rel, "pull_far_obstacle_cm": pull, "variant_a": {"min_clearance_cm": clearance}}

    a = shoe.claims(metrics(3.86, 6.25, 3.0, -0.13, 5.0))
    assert not a.holds["sensorimotor_best_test"] and a.holds["tp_b_better_than_tp_a_test"]
    assert a.reasons["sensorimotor_best_test"] == ("the sensorimotor testing relative RMSE is 3.86, not below the "
                                                   "better TP baseline's, TP model (b), time bins (3.00).")
    assert a.reasons["tp_b_drawn_to_far_obstacle"] == ("TP (b)'s mean pull towards a far obstacle (testing) is "
                                                       "-0.13 cm, not above zero (0.00 cm).")
    b = shoe.claims(metrics(1.5, 2.5, 2.75, 0.5, -1.25))
    assert b.holds["sensorimotor_best_test"] and not b.holds["tp_b_better_than_tp_a_test"]
    assert "1.50" in b.reasons["sensorimotor_best_test"] and "TP model (a)" in b.reasons["sensorimotor_best_test"]
    assert b.reasons["variant_a_no_collision_test"].startswith("the smallest clearance to the obstacle by "
                                                               "leave-one-out is -1.2 cm, not above zero")
    recorded = {}
    b.record(recorded, "claims_leave_one_out", within="s_shape")
    assert recorded["claims_leave_one_out"]["s_shape"] == b.holds
    assert set(recorded["claim_reasons"]) == {f"leave_one_out.s_shape.{k}" for k in b.holds}


def test_baxter_claim_reasons_are_computed_from_the_numbers():
    """check_claims agrees with the numbers it is given and quotes them (hand-made summaries)."""
    from experiments.baxter_dressing import check_claims

    def row(completed, delay, ratio, share, gravity):
        return {"completed": completed, "start_delay_s": delay, "max_torque_ratio": ratio,
                "saturation_share": share, "gravity_share": gravity}

    a = check_claims({"proposed": row(1.0, 0.04, 0.59, 0.0, 0.48), "gmr_only": row(0.0, 0.31, 0.79, 0.0, 0.81),
                      "time_only": row(0.0, 0.52, 3.87, 0.265, 1.05)})
    assert a.holds == {"only_proposed_completes": True, "proposed_synchronises_best": True,
                       "torques_within_effort_limits": False, "proposed_within_effort_limits": True,
                       "gravity_leaves_torque_to_spare": True}
    assert a.reasons["torques_within_effort_limits"] == (
        "Largest torque / effort limit before saturation: proposed 0.59, GMR-only 0.79, time-only 3.87; time-only had "
        "its task part scaled in 26.5 % of the ticks, with gravity alone at 105 % of a limit along its path.")
    # saturating in 0.5 % of the ticks is within the target only when every scenario completes
    b = check_claims({"proposed": row(0.8, 0.6, 1.2, 0.005, 0.65), "gmr_only": row(1.0, 0.31, 0.79, 0.0, 0.81),
                      "time_only": row(0.0, 0.52, 0.9, 0.0, 0.5)})
    assert not any(b.holds.values()) and "0.50 %" in b.reasons["proposed_within_effort_limits"]
    assert b.reasons["proposed_synchronises_best"].endswith("GMR-only, time-only not later than the proposed.")
    assert "0.65, not at most the target (0.60)" in b.reasons["gravity_leaves_torque_to_spare"]
    c = check_claims({"proposed": row(1.0, 0.6, 1.2, 0.005, 0.5), "gmr_only": row(0.0, 0.31, 0.79, 0.0, 0.81),
                      "time_only": row(0.0, 0.52, 0.9, 0.0, 0.5)})
    assert c.holds["proposed_within_effort_limits"] and not c.holds["torques_within_effort_limits"]


def test_paper_claims_are_the_booleans_flattened():
    """Nested claim groups get dotted names; numbers kept beside the claims are not claims."""
    from experiments.paper import claim_list

    metrics = {"claims": {"a_smoother": True, "R_at_which": 0.03, "s_shape": {"option_correct": False, "n": 3}},
               "claims_leave_one_out": {"a_smoother": False}, "rmse_cm": {"x": True}}
    assert claim_list(metrics) == [("a_smoother", True), ("s_shape.option_correct", False),
                                   ("leave_one_out.a_smoother", False)]
