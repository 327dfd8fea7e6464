"""experiments.relative_time (Fig. 13): its measures, the S-shape loader and a --quick run with values."""

import json
import math

import pytest
import torch

from experiments import relative_time as rt
from experiments._common import pbdlib_root


def test_integrated_squared_jerk_of_a_cubic_is_exact():
    # x = t³ has jerk 6 everywhere; third differences are exact on cubics: ∫ 36 dt over the T - 3 intervals
    dt, T = 0.01, 50
    t = torch.arange(T, dtype=torch.float64) * dt
    x = torch.stack([t**3, -2 * t**3], -1)
    assert rt.integrated_squared_jerk(x, dt) == pytest.approx(36 * 5 * (T - 3) * dt, rel=1e-6)
    assert rt.integrated_squared_jerk(3 * t[:, None] + 1, dt) == pytest.approx(0.0, abs=1e-12)


def test_switch_ticks_are_changes_of_the_tracked_state():
    states = torch.tensor([[0, 0], [0, 1], [1, 1], [1, 2], [2, 2], [2, 2]])
    assert rt.switch_ticks(states).tolist() == [2, 4]


@pytest.mark.skipif(pbdlib_root() is None, reason="pbdlib recordings not available")
def test_hmmr_plot_loader_reads_world_positions_in_metres():
    demos = rt.load_hmmr_plot(pbdlib_root())
    assert demos.n_demos == 4 and demos.dim == 2 and demos.n_frames == 1
    assert demos.lengths.tolist() == [207, 209, 226, 170]
    # the S-shapes start near (0.34, 0.96) m and end near (1.32, 1.62) m (frame 0 at b = (152.5, 152.5) cm)
    first = demos.demo(0).x
    assert torch.allclose(first[0], torch.tensor([0.3437, 0.9590], dtype=torch.float64), atol=1e-3)
    assert torch.allclose(first[-1], torch.tensor([1.3233, 1.6201], dtype=torch.float64), atol=1e-3)


def test_quick_run_measures_and_claims(tmp_path):
    metrics = rt.main(["--quick", "--out", str(tmp_path), "--seed", "0"])
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["seed"] == 0 and (tmp_path / "results.md").exists() and (tmp_path / "fig13_dressing.png").exists()
    for key in ("jerk", "velocity_peak", "rmse_cm", "velocity_rmse", "timing_oracle_rmse_cm"):
        for v in "abc":
            assert math.isfinite(saved[key][v]) and saved[key][v] >= 0, (key, v)
            assert math.isfinite(saved["leave_one_out"][key][v]), (key, v)
    jerk, peak, claims = saved["jerk"], saved["velocity_peak"], saved["claims"]
    # the claims are the comparisons of the reported numbers
    assert claims["a_smoother_than_c"] == (jerk["a"] < jerk["c"])
    assert claims["c_smoother_than_b"] == (jerk["c"] < jerk["b"])
    from test_experiments import assert_reasons_from_numbers

    assert_reasons_from_numbers(saved)
    assert f"{jerk['a']:.3g}" in saved["claim_reasons"]["a_smoother_than_c"]
    assert "leave_one_out.b_needs_large_R" in saved["claim_reasons"]
    # the stepwise motion of (b) shows even in quick mode: far jerkier, with speed peaks at state switches
    assert claims["c_smoother_than_b"] and jerk["b"] > 3 * jerk["a"]
    assert claims["a_smoother_than_c"]
    assert peak["b"] > 1.3 * peak["a"]
    # a time-only reproduction of a steady-paced dressing stays within a few cm of its demonstration
    assert saved["rmse_cm"]["a"] < 5 and saved["rmse_cm"]["c"] < 5
    # the discrete-state policy without velocity is much stiffer at the same R than (a)
    R0 = f"{saved['settings']['control_weight']:g}"
    stiff = saved["by_control_weight"]["train"][R0]
    assert stiff["b"]["stiffness"]["mean"] > stiff["a"]["stiffness"]["mean"]
    assert metrics["pbdlib_hmmr_plot"] == {"skipped": "--quick"}
