"""Every experiment script runs in --quick mode and writes its outputs."""

import importlib
import json
from pathlib import Path

import pytest

EXPERIMENTS = ["hsmm_recovery", "dressing", "baxter_dressing", "priors", "structure"]


def test_every_script_is_listed():
    folder = Path(__file__).resolve().parents[1] / "experiments"
    scripts = sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))
    assert scripts == sorted(EXPERIMENTS), "add new experiment scripts to EXPERIMENTS"


VALUE_TESTED = {"priors"}  # its own quick test below checks the files and the values in one run


@pytest.mark.parametrize("name", [e for e in EXPERIMENTS if e not in VALUE_TESTED])
def test_quick_run(name, tmp_path):
    module = importlib.import_module(f"experiments.{name}")
    metrics = module.main(["--quick", "--out", str(tmp_path), "--seed", "0", *EXTRA_ARGS.get(name, [])])
    assert isinstance(metrics, dict)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 0 and "git_commit" in saved
    assert (tmp_path / "results.md").exists()
    assert list(tmp_path.glob("*.png")), "each experiment writes at least one figure"
    CHECKS.get(name, lambda m, p: None)(saved, tmp_path)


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


CHECKS = {"structure": _check_structure}
EXTRA_ARGS = {"structure": ["--backend", "serial"]}  # the process backend is tested in test_sweep.py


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
