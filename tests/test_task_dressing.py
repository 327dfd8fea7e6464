import math

import pytest
import torch

from experiments.tasks.dressing import DRESSING_PHASES, DressingTask, dressing_ground_truth, synthetic_dressing
from torchhsmm.data import validate_demos

F64 = torch.float64
REACH, ARM, WAIT = (DRESSING_PHASES.index(p) for p in ("reach", "arm", "wait"))


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def quiet_task(dim=2, **overrides):
    """A task without any randomness except the hand position: every demo is its ground truth."""
    fixed = dict(
        start_std=0.0, via_std=0.0, noise_std=0.0, wait_amplitude=0.0,
        rest_s=(0.2, 0.2), reach_s=(1.0, 1.0), dwell_s=(0.2, 0.2), arm_s=(0.9, 0.9), hold_s=(0.1, 0.1),
        wait_s=(2.0, 2.0),
    )
    return DressingTask.for_dim(dim, **{**fixed, **overrides})


# ---------------------------------------------------------------------------------------------
# synthetic generator


@pytest.mark.parametrize("dim", [2, 3])
def test_synthetic_is_deterministic_given_the_generator(dim):
    one = synthetic_dressing(4, 2, dim=dim, generator=gen(7))
    two = synthetic_dressing(4, 2, dim=dim, generator=gen(7))
    other = synthetic_dressing(4, 2, dim=dim, generator=gen(8))
    for a, b in zip(one.demos[:5] + (one.hand, one.phase), two.demos[:5] + (two.hand, two.phase)):
        assert torch.equal(a, b)
    assert one.demos.labels == two.demos.labels
    assert not torch.equal(one.hand, other.hand)


@pytest.mark.parametrize("dim", [2, 3])
def test_synthetic_shapes_lengths_and_padding(dim):
    out = synthetic_dressing(5, 3, dim=dim, generator=gen(1))
    demos = out.demos
    N, Tmax = 8, int(demos.lengths.max())
    assert demos.x.shape == (N, Tmax, dim) and demos.s.shape == (N, Tmax, dim)
    assert demos.A.shape == (N, 2, dim, dim) and demos.b.shape == (N, 2, dim)
    assert demos.lengths.dtype == torch.int64 and out.phase.shape == (N, Tmax) and out.hand.shape == (N, dim)
    assert demos.labels == ["dressing"] * 5 + ["waiting"] * 3 and demos.dt == 0.01
    assert demos.x.dtype == F64
    # default timing: dressing 185-295 steps, waiting 150-300 steps (DressingTask docstring)
    assert ((demos.lengths[:5] >= 185) & (demos.lengths[:5] <= 295)).all()
    assert ((demos.lengths[5:] >= 150) & (demos.lengths[5:] <= 300)).all()
    assert len(set(demos.lengths.tolist())) > 1
    for n in range(N):
        T = int(demos.lengths[n])
        assert (demos.x[n, T:] == demos.x[n, T - 1]).all() and (demos.s[n, T:] == demos.s[n, T - 1]).all()
        assert (out.phase[n, T:] == -1).all() and (out.phase[n, :T] >= 0).all()
        # phases appear in order: rest, reach, dwell, arm, hold -- or wait only
        assert (out.phase[n, 1:T] >= out.phase[n, : T - 1]).all()
    assert (out.phase[5:, 0] == WAIT).all()
    validate_demos(demos)


def test_synthetic_geometry_reach_then_arm_and_waiting_stays():
    task = DressingTask()
    out = synthetic_dressing(6, 4, task=task, generator=gen(2))
    demos, base = out.demos, torch.tensor(task.base, dtype=F64)
    arm = torch.tensor(task.arm_vector, dtype=F64)
    for n in range(10):
        T, x, hand = int(demos.lengths[n]), demos.x[n], out.hand[n]
        assert torch.equal(demos.s[n, :T], hand.expand(T, -1))  # sensory: the hand, constant
        assert torch.equal(demos.b[n, 1], hand) and torch.equal(demos.b[n, 0], base)
        assert (x[0] - base).norm() < 0.04
        if demos.labels[n] == "dressing":
            assert 0.3 - 1e-12 <= (hand - base).norm() <= 0.55
            end_of_reach = int((out.phase[n] == REACH).nonzero().max())
            assert (x[end_of_reach] - hand).norm() < 0.005  # the sleeve reaches the hand within a few mm
            assert (x[T - 1] - (hand + arm)).norm() < 0.005  # and ends at the shoulder
            assert (x[:T] - x[0]).norm(dim=-1).max() > 0.3
        else:
            assert (hand - base).norm() > task.reach_threshold
            assert (x[:T] - x[0]).norm(dim=-1).max() < 0.04  # waits within a few cm of its start


def test_synthetic_paths_are_smooth_without_measurement_noise():
    task = DressingTask(noise_std=0.0)
    out = synthetic_dressing(4, 2, task=task, generator=gen(3))
    for n in range(6):
        x = out.demos.demo(n).x
        velocity = x.diff(dim=0) / task.dt
        acceleration = velocity.diff(dim=0) / task.dt
        assert velocity.norm(dim=-1).max() < 1.5  # m/s
        assert acceleration.norm(dim=-1).max() < 8.0  # m/s²: no velocity jumps (white noise alone exceeds this)
        assert velocity[0].norm() < 1e-12 or out.demos.labels[n] == "waiting"
    # minimum-jerk segments come to rest at the hand (end of the reach)
    phase = out.phase[0]
    end_of_reach = int((phase == REACH).nonzero().max())
    x = out.demos.x[0]
    assert (x[end_of_reach] - x[end_of_reach - 1]).norm() < 1e-4


def test_ground_truth_equals_generator_without_noise():
    task = quiet_task()
    out = synthetic_dressing(3, 2, task=task, generator=gen(4))
    truth = dressing_ground_truth(out.hand, task=task)
    assert truth.demos.labels == out.demos.labels
    for a, b in zip(out.demos[:5] + (out.hand, out.phase), truth.demos[:5] + (truth.hand, truth.phase)):
        assert torch.equal(a, b)


def test_ground_truth_options_and_frames():
    task = DressingTask()
    hands = torch.tensor([[0.45, 0.05], [0.95, 0.35]], dtype=F64)
    truth = dressing_ground_truth(hands)
    assert truth.demos.labels == ["dressing", "waiting"]
    # midpoints of the default ranges: 20 + 100 + 20 + 90 + 10 steps; waiting 225 steps
    assert truth.demos.lengths.tolist() == [240, 225]
    x0 = truth.demos.demo(0).x
    assert torch.allclose(x0[-1], hands[0] + torch.tensor(task.arm_vector, dtype=F64), atol=1e-15)
    assert torch.equal(truth.demos.demo(1).x, torch.zeros(225, 2, dtype=F64))
    forced = dressing_ground_truth(hands[1], option="dressing", phase_steps=(0, 5, 0, 5, 0))
    assert forced.demos.labels == ["dressing"] and forced.demos.lengths.tolist() == [10]
    assert dressing_ground_truth(hands[0], option="waiting", wait_steps=7).demos.lengths.tolist() == [7]
    assert dressing_ground_truth(hands.float()).demos.x.dtype == torch.float32


def test_hand_frame_rotation_and_time_dependent_arm_movement_in_hand_frame():
    task = quiet_task(dim=3, rotate_hand_frame=True)
    out = synthetic_dressing(4, 0, task=task, generator=gen(5))
    A, b = out.demos.A, out.demos.b
    eye = torch.eye(3, dtype=F64)
    assert torch.allclose(A[:, 1].mT @ A[:, 1], eye.expand(4, 3, 3), atol=1e-14)
    assert torch.allclose(torch.linalg.det(A[:, 1]), torch.ones(4, dtype=F64), atol=1e-14)
    arm = torch.tensor(task.arm_vector, dtype=F64)
    assert torch.allclose(A[0, 1, :, 0], arm / arm.norm(), atol=1e-15)
    assert torch.equal(A[:, 0], eye.expand(4, 3, 3))
    # seen from the hand frame, the arm phase is the same movement in every demo
    xi = torch.linalg.solve(A[:, 1:2], (out.demos.x - b[:, 1:2]).unsqueeze(-1)).squeeze(-1)
    arm_steps = out.phase == ARM
    paths = xi[arm_steps].reshape(4, -1, 3)
    assert torch.allclose(paths, paths[:1].expand_as(paths), atol=1e-12)
    assert torch.allclose(paths[0, -1], torch.tensor([arm.norm(), 0.0, 0.0], dtype=F64), atol=1e-12)


def test_rotation_2d_is_proper_and_aligned():
    R = DressingTask(rotate_hand_frame=True).hand_rotation()
    u = torch.tensor([0.25, 0.15], dtype=F64)
    assert torch.allclose(R.T @ R, torch.eye(2, dtype=F64), atol=1e-15)
    assert torch.allclose(torch.linalg.det(R), torch.tensor(1.0, dtype=F64))
    assert torch.allclose(R[:, 0], u / u.norm())


def test_common_translation_moves_every_demo():
    shift = (0.3, -0.2, 0.5)
    plain = synthetic_dressing(3, 2, dim=3, generator=gen(6))
    moved = synthetic_dressing(3, 2, task=DressingTask.for_dim(3, base=shift), generator=gen(6))
    c = torch.tensor(shift, dtype=F64)
    assert torch.allclose(moved.demos.x, plain.demos.x + c, atol=1e-14)
    assert torch.allclose(moved.demos.b, plain.demos.b + c, atol=1e-14)
    assert torch.allclose(moved.demos.s, plain.demos.s + c, atol=1e-14)
    assert torch.equal(moved.demos.A, plain.demos.A)


def test_float32_is_float64_rounded():
    a = synthetic_dressing(2, 1, generator=gen(9), dtype=torch.float32)
    b = synthetic_dressing(2, 1, generator=gen(9))
    assert a.demos.x.dtype == torch.float32 and a.demos.A.dtype == torch.float32
    assert torch.equal(a.demos.x, b.demos.x.float())


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(n_dressing=-1), ValueError, r"n_dressing = -1; expected >= 0"),
        (dict(n_waiting=1.5), TypeError, r"n_waiting is float; expected an int"),
        (dict(n_dressing=0, n_waiting=0), ValueError, r"n_dressing \+ n_waiting = 0"),
        (dict(generator=3), TypeError, r"generator is int; expected torch.Generator"),
        (dict(dtype=torch.int64), TypeError, r"dtype is torch.int64; expected a floating"),
        (dict(dim=4), ValueError, r"dim = 4; expected 2 or 3"),
        (dict(dim=3, task=DressingTask()), ValueError, r"dim = 3 but task has 2 dimensions"),
        (dict(task="big"), TypeError, r"task is str; expected DressingTask"),
    ],
)
def test_synthetic_argument_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        synthetic_dressing(**kwargs)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(base=(0.0, 0.0, 0.0, 0.0), hand_center=(0,) * 4, wait_center=(1,) * 4, arm_vector=(1,) * 4),
         r"DressingTask.base has 4 coordinates; expected 2 or 3"),
        (dict(hand_center=(0.4, 0.1, 0.0)), r"DressingTask.hand_center has 3 coordinates; expected 2"),
        (dict(arm_vector=(0.0, 0.0)), r"DressingTask.arm_vector is zero"),
        (dict(dt=0.0), r"DressingTask.dt = 0.0; expected > 0"),
        (dict(noise_std=-1.0), r"DressingTask.noise_std = -1.0; expected >= 0"),
        (dict(reach_s=(1.0, 0.5)), r"DressingTask.reach_s = \(1.0, 0.5\); expected 0 <= low <= high"),
        (dict(arm_s=(0.0, 0.5)), r"DressingTask.arm_s = \(0.0, 0.5\); expected .*at least one step"),
        (dict(hand_center=(0.7, 0.1)), r"DressingTask.hand_center ± hand_range reaches 0.8\d* m"),
        (dict(wait_center=(0.6, 0.1)), r"DressingTask.wait_center ± hand_range comes within 0.5\d* m"),
    ],
)
def test_task_errors(overrides, match):
    with pytest.raises(ValueError, match=match):
        DressingTask(**overrides)


def test_task_vector_type_error():
    with pytest.raises(TypeError, match=r"DressingTask.base is float; expected a sequence"):
        DressingTask(base=0.0)


@pytest.mark.parametrize(
    "hand, kwargs, error, match",
    [
        ([0.4, 0.1], {}, TypeError, r"hand is list; expected a torch.Tensor"),
        (torch.zeros(2, 2, 2, dtype=F64), {}, ValueError, r"hand has shape \(2, 2, 2\); expected \(d,\) or \(M, d\)"),
        (torch.tensor([math.nan, 0.0], dtype=F64), {}, ValueError, r"hand contains NaN or inf"),
        (torch.zeros(3, dtype=F64), dict(task=DressingTask()), ValueError, r"hand has shape \(3,\); expected \(..., 2\) like task"),
        (torch.zeros(2, dtype=F64), dict(task="big"), TypeError, r"task is str; expected DressingTask"),
        (torch.zeros(2, dtype=F64), dict(option="dance"), ValueError, r"option = 'dance'; expected None"),
        (torch.zeros(2, dtype=F64), dict(phase_steps=(1, 0, 1, 1, 1)), ValueError, r"phase_steps = .*reach and arm >= 1"),
        (torch.zeros(2, dtype=F64), dict(wait_steps=0), ValueError, r"wait_steps = 0; expected >= 1"),
    ],
)
def test_ground_truth_errors(hand, kwargs, error, match):
    with pytest.raises(error, match=match):
        dressing_ground_truth(hand, **kwargs)


