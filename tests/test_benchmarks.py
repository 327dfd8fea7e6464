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


FAKE_DRESSING = """
import argparse, json, pathlib, sys
p = argparse.ArgumentParser(); p.add_argument("--out", type=pathlib.Path); args = p.parse_args()
args.out.mkdir(parents=True, exist_ok=True)
(args.out / "metrics.json").write_text(json.dumps({{"seconds": {seconds}, {extra}}}))
"""


def _fake_checkout(root: Path, seconds: float, main_job_s=None) -> Path:
    """A checkout whose experiments.dressing only writes its metrics.json (the clock's keys)."""
    (root / "experiments").mkdir(parents=True)
    (root / "experiments" / "__init__.py").write_text("")
    extra = f'"main_job_s": {main_job_s}' if main_job_s is not None else '"x": 0'
    (root / "experiments" / "dressing.py").write_text(FAKE_DRESSING.format(seconds=seconds, extra=extra))
    return root


def test_main_job_benchmark_times_ours_and_the_peer_from_their_metrics(tmp_path, monkeypatch, capsys):
    """The main job's own time is its metrics.json main_job_s, the peer's (code without that key) its
    seconds; the peer is today's tree exported by git archive; the ratio and target are printed."""
    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    import main_job

    peer = main_job.export("HEAD", tmp_path / "exported")
    shown = subprocess.run(["git", "show", "HEAD:benchmarks/main_job.py"], cwd=REPO, capture_output=True, text=True)
    assert (peer / "benchmarks" / "main_job.py").read_text() == shown.stdout
    ours = _fake_checkout(tmp_path / "ours", seconds=9.0, main_job_s=3.0)
    today = _fake_checkout(tmp_path / "today", seconds=12.0)
    monkeypatch.setattr(main_job, "REPO", ours)
    monkeypatch.setattr(main_job, "export", lambda commit, into: today)
    out = main_job.main(["--backends", "torch", "--peer", "abc1234", "--out", str(tmp_path / "main_job.json"),
                         "--keep", str(tmp_path / "kept")])
    assert json.loads((tmp_path / "kept" / "peer" / "metrics.json").read_text()) == {"seconds": 12.0, "x": 0}
    assert json.loads((tmp_path / "kept" / "torch" / "metrics.json").read_text())["main_job_s"] == 3.0
    assert out["main_job_s"] == 3.0 and out["main_job_peer_s"] == 12.0 and out["main_job_over_peer"] == 0.25
    assert out["peer"]["commit"] == "abc1234" and out["runs"]["torch"]["wall_s"] > 0
    assert json.loads((tmp_path / "main_job.json").read_text()) == out
    printed = capsys.readouterr().out
    assert "| main job / peer | 0.25x | target ≤ 0.3x: met |" in printed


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
