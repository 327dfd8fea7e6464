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
