"""experiments.tasks.approach: the person absent, approaching, staying; whole-task demos with moving frames."""

import torch

from experiments.tasks.approach import random_scenarios, with_approaches
from experiments.tasks.dressing import DressingTask, synthetic_dressing

F64 = torch.float64


def test_whole_task_demos_wait_for_the_hand_then_dress():
    task = DressingTask.for_dim(3)
    g = torch.Generator().manual_seed(0)
    demos = with_approaches(synthetic_dressing(3, 1, task=task, generator=g), task, 2, generator=g)
    assert demos.labels == ["dressing"] * 3 + ["waiting"] + ["approach"] * 2
    assert demos.moving_frames and demos.A.shape[:3] == (6, demos.x.shape[1], 2)
    for n in range(demos.n_demos):
        d = demos.demo(n)
        torch.testing.assert_close(d.b[:, 1], d.s)  # the hand frame follows the hand
    d = demos.demo(4)
    far = torch.tensor(task.wait_center, dtype=F64)
    torch.testing.assert_close(d.s[0], far)
    rest = torch.nonzero((d.s - d.s[-1]).norm(dim=-1) > 1e-9).flatten()[-1] + 1  # the hand comes to rest
    # the demonstrator waits (≤ noise) until the hand has arrived, then reaches it and ends at the shoulder
    assert float((d.x[:rest] - d.x[0]).norm(dim=-1).max()) < 0.02
    assert float((d.x - d.s[-1]).norm(dim=-1).min()) < 0.02
    shoulder = d.s[-1] + torch.tensor(task.arm_vector, dtype=F64)
    assert float((d.x[-1] - shoulder).norm()) < 0.02


def test_scenarios_arrive_in_the_box_and_the_last_one_moves():
    task = DressingTask.for_dim(3)
    scenarios = random_scenarios(task, 3, generator=torch.Generator().manual_seed(1))
    centre = torch.tensor(task.hand_center, dtype=F64)
    for i, sc in enumerate(scenarios):
        assert 0.5 <= sc.t_arrive <= 1.5
        torch.testing.assert_close(sc.hand(0.0), torch.tensor(task.wait_center, dtype=F64))
        torch.testing.assert_close(sc.hand(sc.arrived()), sc.near)
        assert float((sc.near - centre).abs().max()) <= task.hand_range
        A, b = sc.frames(sc.arrived())
        torch.testing.assert_close(b[1], sc.near)
        assert (sc.shift is not None) == (i == 2)
    last = scenarios[-1]
    torch.testing.assert_close(last.hand(100.0), last.near + last.shift[1])


def test_approach_demos_carry_the_segmentation():
    """The same demos as with_approaches, with the robot's phase per step: "wait" until the hand has
    arrived, then the dressing phases; the sleeve and waiting demos keep theirs."""
    from experiments.tasks.approach import approach_demos
    from experiments.tasks.dressing import DRESSING_PHASES

    task = DressingTask.for_dim(3)
    data = synthetic_dressing(3, 1, task=task, generator=torch.Generator().manual_seed(0))
    plain = with_approaches(data, task, 2, generator=torch.Generator().manual_seed(5))
    full = approach_demos(data, task, 2, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(full.demos.x, plain.x, rtol=0, atol=0)
    assert full.phase.shape == full.demos.x.shape[:2] and full.hand.shape == (6, 3)
    for n in range(4):
        length = int(data.demos.lengths[n])
        assert full.phase[n, :length].tolist() == data.phase[n, :length].tolist()
    wait, rest, reach = (DRESSING_PHASES.index(p) for p in ("wait", "rest", "reach"))
    for n in (4, 5):
        d = full.demos.demo(n)
        phase = full.phase[n, : d.x.shape[0]]
        assert bool((full.phase[n, d.x.shape[0]:] == -1).all())
        arrived = torch.nonzero((d.s - d.s[-1]).norm(dim=-1) > 1e-9).flatten()[-1] + 1
        first_rest = int(torch.nonzero(phase == rest).flatten()[0])
        assert bool((phase[:first_rest] == wait).all()) and abs(first_rest - int(arrived)) <= 1
        torch.testing.assert_close(full.hand[n], d.s[-1])
        still = (phase == wait) | (phase == rest)  # the robot stays at its start until the reach
        assert float((d.x[still] - d.x[0]).norm(dim=-1).max()) < 0.02
        assert float((d.x[phase == reach][-1] - d.s[-1]).norm()) < 0.02  # the reach ends at the hand
