"""Every experiment script runs in --quick mode and writes its outputs."""

import importlib
import json
from pathlib import Path

import pytest

EXPERIMENTS = ["hsmm_recovery", "dressing", "baxter_dressing"]


def test_every_script_is_listed():
    folder = Path(__file__).resolve().parents[1] / "experiments"
    scripts = sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))
    # an experiment with its own tests/test_<name>_experiment.py runs its --quick smoke test there
    own = {p.stem[len("test_"):-len("_experiment")] for p in Path(__file__).parent.glob("test_*_experiment.py")}
    assert scripts == sorted(set(EXPERIMENTS) | own), "add new experiment scripts to EXPERIMENTS"


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_quick_run(name, tmp_path):
    module = importlib.import_module(f"experiments.{name}")
    metrics = module.main(["--quick", "--out", str(tmp_path), "--seed", "0"])
    assert isinstance(metrics, dict)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 0 and "git_commit" in saved
    assert (tmp_path / "results.md").exists()
    assert list(tmp_path.glob("*.png")), "each experiment writes at least one figure"
