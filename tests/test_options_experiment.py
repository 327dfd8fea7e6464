"""The options experiment (Figs 5-6): its task generators, path measures and a --quick run with values."""

import json
import math

import pytest
import torch

from experiments import options
from experiments.tasks.options import (ObstacleTask, SShapeTask, clearance, count_lobes, detour_option,
                                       lateral_deviation, load_hmr_series, obstacle_demos, s_shape_demos,
                                       side_option)


def test_s_shape_demos_show_one_or_two_s_read_from_the_path():
    task = SShapeTask()
    od = s_shape_demos(3, 2, task=task, generator=torch.Generator().manual_seed(1))
    assert od.demos.x.shape[0] == 5 and od.demos.x.dtype == torch.float64
    assert od.situation == ["close"] * 3 + ["far"] * 2 == od.demos.labels
    for n in range(5):
        d = od.demos.demo(n)
        lobes = count_lobes(d.x, od.start[n], od.goal[n], 0.5 * task.amplitude)
        assert lobes == (2 if od.situation[n] == "close" else 4)
        assert torch.allclose(d.s, od.goal[n].expand_as(d.s))       # sensory = target, constant
        assert torch.allclose(d.b[1], od.goal[n]) and torch.allclose(d.b[0], od.start[n])
        assert float((d.x[-1] - od.goal[n]).norm()) < 1e-9           # ends on the target (noise tapered)
        dist = float((od.goal[n] - od.start[n])[0])
        lo, hi = task.close_range if od.situation[n] == "close" else task.far_range
        assert lo <= dist <= hi


def test_obstacle_demos_go_straight_or_around_without_collision():
    task = ObstacleTask()
    od = obstacle_demos(2, 3, task=task, generator=torch.Generator().manual_seed(2))
    for n in range(5):
        d = od.demos.demo(n)
        option = detour_option(d.x, od.start[n], od.goal[n], 0.5 * task.detour)
        assert option == ("straight" if od.situation[n] == "free" else "avoid")
        assert clearance(d.x, od.obstacle[n], od.radius) > 0
        assert torch.allclose(d.s[0], od.obstacle[n]) and torch.allclose(d.b[1], od.obstacle[n])
    # a blocked obstacle sits on the straight line: a straight path would hit it
    line = torch.linspace(0, 1, 100, dtype=torch.float64)[:, None] * (od.goal[-1] - od.start[-1]) + od.start[-1]
    assert clearance(line, od.obstacle[-1], od.radius) < 0


def test_path_measures_on_hand_built_paths():
    u = torch.linspace(0, 1, 400, dtype=torch.float64)
    start, goal = torch.zeros(2, dtype=torch.float64), torch.tensor([1.0, 0.0], dtype=torch.float64)
    for lobes in (1, 2, 3, 4):
        path = torch.stack([u, 0.1 * torch.sin(math.pi * lobes * u)], -1)
        assert count_lobes(path, start, goal, 0.05) == lobes
    assert count_lobes(torch.stack([u, 0.01 * torch.sin(4 * math.pi * u)], -1), start, goal, 0.05) == 0
    assert torch.allclose(lateral_deviation(torch.tensor([[0.5, -0.2]], dtype=torch.float64), start, goal),
                          torch.tensor([-0.2], dtype=torch.float64))
    assert side_option(torch.tensor([[0.0, 0.0], [-1.0, 1.0]])) == "left"
    assert side_option(torch.tensor([[0.0, 0.0], [1.0, 1.0]])) == "right"
    assert clearance(torch.tensor([[0.0, 0.3]]), torch.zeros(2), 0.1) == pytest.approx(0.2)


def test_generators_reject_bad_counts():
    with pytest.raises(ValueError, match="n_close must be an int >= 0"):
        s_shape_demos(-1, 2)
    with pytest.raises(ValueError, match="n_blocked must be an int >= 0"):
        obstacle_demos(2, 1.5)
    with pytest.raises(ValueError, match="at least one demonstration"):
        obstacle_demos(0, 0)


def test_exclusive_states():
    usage = {"close": [0, 1], "far": [1, 2, 3]}
    assert options.exclusive_states(usage) == {"close": [0], "far": [2, 3]}


def test_quick_run_values_and_clean_pbdlib_skip(tmp_path, monkeypatch):
    # an empty data folder: the recorded part must be skipped with a message, the rest must run
    monkeypatch.setenv("TORCHHSMM_PBDLIB_DATA", str(tmp_path / "no_data"))
    assert load_hmr_series("test_HMR") is None
    metrics = options.main(["--quick", "--out", str(tmp_path), "--seed", "0"])
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 0 and "skipped" in saved["pbdlib"]
    assert "Skipped" in (tmp_path / "results.md").read_text()
    for name in ("s_shape", "obstacle"):
        m = metrics[name]
        assert (tmp_path / m["figure"]).exists()
        for row in m["train_per_demo"] + m["leave_one_out_per_demo"]:
            assert math.isfinite(row["final_distance_cm"]) and math.isfinite(row["rmse_cm"])
            assert math.isfinite(row["timing_oracle_rmse_cm"]) and row["timing_oracle_rmse_cm"] > 0
            assert 0 <= row["other_mass_filtered"] <= 1 and 0 <= row["other_mass_plan"] <= 1
        # the direction of the paper's claims on the training set, where quick mode is enough
        tr = m["claims_training"]
        assert tr["option_correct"] and all(v for k, v in tr.items() if k.startswith("fewer_primitives"))
        assert all(v for k, v in tr.items() if k.startswith("extra_primitives_activated"))
        assert m["train"]["option_correct"] == 1.0
        assert "timing_oracle_rmse_cm" in m["train"] and "timing-oracle RMSE [cm]" in (tmp_path / "results.md").read_text()
        # the robot ends near the target (start-target distances are 20-60 cm; quick mode plans at 50 Hz)
        assert m["train"]["final_distance_cm"]["mean"] < 5.0
    assert metrics["s_shape"]["claims_training"]["unused_primitives_low_when_close"]
    assert metrics["obstacle"]["claims_training"]["no_collision"]
    assert set(metrics["claims"]) == {"s_shape", "obstacle"}
    from test_experiments import assert_reasons_from_numbers

    assert_reasons_from_numbers(saved)
    assert "s_shape.option_correct" in saved["claim_reasons"]
