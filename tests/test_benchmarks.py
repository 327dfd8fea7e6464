"""The benchmark scripts still run against the library (a rename in the library broke one once).

Only the policy benchmark is run here, on a few ticks (about 5 s): it reaches the most private
seams (it clocks the filter step, the prediction, the φ schedule and ``plan_from`` one by one).
Its times are not checked: speed is measured by the benchmarks themselves, not by tests.
"""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_policy_benchmark_runs_and_writes_every_part(tmp_path):
    out = tmp_path / "policy.json"
    run = subprocess.run([sys.executable, str(REPO / "benchmarks" / "policy.py"), "--ticks", "15", "--out", str(out)],
                         cwd=REPO, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads(out.read_text())
    assert {"replan_median_ms", "replan_p99_ms", "replan_torch_riccati_median_ms", "lqt_solve_us",
            "control_tick_us"} <= set(result)
    parts = result["breakdown_us"]
    assert set(parts) == {"filter step", "prediction", "φ schedule", "targets", "LQT solve", "eq. 16 reference",
                          "rest"}
    # every clocked part was reached on every tick (a part that is never called would have no median)
    assert all(isinstance(v, float) for v in parts.values())


def _run(script, *args, timeout=600):
    run = subprocess.run([sys.executable, str(REPO / "benchmarks" / script), *args], cwd=REPO, capture_output=True,
                         text=True, timeout=timeout)
    assert run.returncode == 0, run.stderr[-2000:]


def test_folds_benchmark_runs_and_writes_every_part(tmp_path):
    out = tmp_path / "folds.json"
    _run("folds.py", "--repeats", "1", "--sizes", "1,2", "--folds", "2", "--backends", "torch", "--out", str(out))
    res = json.loads(out.read_text())["torch"]
    assert set(res["e_step_ms"]) == set(res["vs_linear"]) == {"1", "2"} and res["vs_linear"]["1"] == 1.0
    assert res["stacked_vs_separate"] > 0


def test_sweep_benchmark_runs_and_keeps_its_keys(tmp_path):
    out = tmp_path / "sweep.json"
    _run("sweep.py", "--inits", "1", "--repeats", "1", "--out", str(out))
    res = json.loads(out.read_text())
    # the keys of issue 10's benchmark, and the new ones
    assert {"n_cells", "n_inits", "cpu_count", "platform", "torch", "cells_per_s_ray", "cells_per_s_serial",
            "wall_s_serial", "mean_cell_s_serial", "cells_per_s_process", "wall_s_process", "mean_cell_s_process",
            "resume_overhead_s", "speedup_process_vs_serial", "speedup_pool_vs_serial", "loadavg_before",
            "loadavg_after", "decomposition"} <= set(res)
    assert {"worker_start_s", "teardown_s", "teardown_s_before", "first_cell_extra_s", "pickle_s",
            "lost_s_process", "lost_s_pool", "startup_idle_s_process", "tail_idle_s_process",
            "startup_idle_s_pool", "tail_idle_s_pool"} <= set(res["decomposition"])
    assert res["decomposition"]["startup_idle_s_pool"] > 0  # both old workers start from nothing
