"""Every experiment script runs in --quick mode and writes its outputs."""

import importlib
import json
from pathlib import Path

import pytest

EXPERIMENTS = ["hsmm_recovery", "dressing", "baxter_dressing"]


def test_every_script_is_listed():
    folder = Path(__file__).resolve().parents[1] / "experiments"
    scripts = sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))
    assert scripts == sorted(EXPERIMENTS), "add new experiment scripts to EXPERIMENTS"


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_quick_run(name, tmp_path):
    module = importlib.import_module(f"experiments.{name}")
    metrics = module.main(["--quick", "--out", str(tmp_path), "--seed", "0"])
    assert isinstance(metrics, dict)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 0 and "git_commit" in saved
    assert (tmp_path / "results.md").exists()
    assert list(tmp_path.glob("*.png")), "each experiment writes at least one figure"
    if name in VALUE_CHECKS:
        VALUE_CHECKS[name](saved)


def check_dressing(m):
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


VALUE_CHECKS = {"dressing": check_dressing}


def test_dressing_run_fails_on_an_unexpected_em_note():
    from experiments.dressing import fail_on_notes

    fail_on_notes([])
    with pytest.raises(RuntimeError, match="EM warned 1 time"):
        fail_on_notes(["2 state(s) lost their weight"])
