"""experiments.tasks.shoe: the demonstrations show what the task says (sides, clearance, waiting, frames)."""

import pytest
import torch

from experiments.tasks.shoe import ShoeTask, shoe_path, variant_a, variant_b

TASK = ShoeTask()


def _gen():
    return torch.Generator().manual_seed(3)


def test_variant_b_goes_round_an_obstacle_in_the_way_and_straight_otherwise():
    data = variant_b(3, generator=_gen())
    demos = data.demos
    assert demos.n_demos == 18 and demos.n_frames == 2
    for n in range(demos.n_demos):
        d = demos.demo(n)
        torch.testing.assert_close(d.b[1], data.obstacle[n])           # frame 2: the obstacle
        torch.testing.assert_close(d.s, data.obstacle[n].expand_as(d.s))  # sensory: the obstacle
        torch.testing.assert_close(d.x[0], torch.tensor(TASK.start, dtype=torch.float64))
        assert float((d.x[-1] - torch.tensor(TASK.foot, dtype=torch.float64)).norm()) < 1e-12
        gap = float((d.x - data.obstacle[n]).norm(dim=-1).min()) - TASK.radius
        if int(data.side[n]) == 0:        # straight: the path stays on the start-foot line (± via noise)
            assert float(d.x[:, 1].abs().max()) < 0.05 and gap > 0.1
        else:                             # round it, below, without touching
            assert gap > 0.03 and float(d.x[:, 1].min()) < -0.08
    assert int((data.side != 0).sum()) == 9
    # demos of one situation differ (eq. 20 needs a spread) but only by about a centimetre
    a, b = demos.demo(0).x, demos.demo(1).x
    T = min(len(a), len(b))
    assert 0.001 < float((a[:T] - b[:T]).norm(dim=-1).max()) < 0.1
    with pytest.raises(ValueError, match="demos_per_situation"):
        variant_b(1)


def test_variant_a_sides_and_waiting():
    data = variant_a(generator=_gen())
    assert data.demos.labels.count("above") == 5 and data.demos.labels.count("below") == 4
    assert data.demos.labels.count("waiting") == 2
    for n in range(data.demos.n_demos):
        d = data.demos.demo(n)
        torch.testing.assert_close(d.b[1], data.foot[n])
        if int(data.side[n]) == 0:
            assert float((d.x - d.x[0]).norm(dim=-1).max()) == 0.0          # waits at the start
        else:
            closest = d.x[(d.x - data.obstacle[n]).norm(dim=-1).argmin()]
            assert int(torch.sign(closest[1] - data.obstacle[n][1])) == int(data.side[n])
            assert float((d.x - data.obstacle[n]).norm(dim=-1).min()) > TASK.radius + 0.03


def test_nominal_path_passes_through_the_via_point_at_half_way():
    foot = torch.tensor([0.6, 0.0], dtype=torch.float64)
    via = torch.tensor([0.3, -0.13], dtype=torch.float64)
    path = shoe_path(TASK, foot, via)
    assert float((path - via).norm(dim=-1).min()) < 2e-3
