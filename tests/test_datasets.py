import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import torchhsmm.datasets as datasets
from torchhsmm.datasets import (
    DRESSING_PHASES,
    PBDLIB_ENV_VAR,
    DressingTask,
    dressing_ground_truth,
    load_demos_npz,
    load_pbdlib_test_wait,
    load_pbdlib_tp_hmm_reg,
    pbdlib_data_dir,
    save_demos_npz,
    stack_demos,
    synthetic_dressing,
    validate_demos,
)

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


def small_demos(N=3, Tmax=6, d=2, ds=2, P=2, seed=0):
    g = gen(seed)
    lengths = torch.tensor([Tmax, Tmax - 2, 1][:N], dtype=torch.int64)
    x = [torch.randn(int(T), d, generator=g, dtype=F64) for T in lengths]
    s = [torch.randn(int(T), ds, generator=g, dtype=F64) for T in lengths]
    A = torch.linalg.qr(torch.randn(N, P, d, d, generator=g, dtype=F64)).Q * 2.0
    b = torch.randn(N, P, d, generator=g, dtype=F64)
    return stack_demos(x, s, A, b, labels=["a", "b", "c"][:N], dt=0.02)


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


# ---------------------------------------------------------------------------------------------
# container


def test_demo_accessor_returns_unpadded_tensors():
    demos = small_demos()
    last = demos.demo(-1)
    assert last.x.shape == (1, 2) and last.label == "c" and last.dt == 0.02
    second = demos.demo(1)
    assert torch.equal(second.x, demos.x[1, :4]) and torch.equal(second.s, demos.s[1, :4])
    assert torch.equal(second.A, demos.A[1]) and torch.equal(second.b, demos.b[1])
    assert (demos.n_demos, demos.dim, demos.n_frames) == (3, 2, 2)
    with pytest.raises(IndexError, match=r"n = 3 is out of range for 3 demos"):
        demos.demo(3)
    with pytest.raises(TypeError, match=r"n is float; expected an int"):
        demos.demo(1.0)


def test_stack_demos_pads_with_the_last_row():
    demos = small_demos()
    assert demos.lengths.tolist() == [6, 4, 1]
    assert (demos.x[1, 4:] == demos.x[1, 3]).all() and (demos.x[2] == demos.x[2, 0]).all()


def _bad(field, value):
    return lambda d: d._replace(**{field: value(d)})


@pytest.mark.parametrize(
    "change, error, match",
    [
        (_bad("x", lambda d: d.x[0]), ValueError, r"demos.x has shape \(6, 2\); expected \(N, Tmax, d\)"),
        (_bad("x", lambda d: d.x.tolist()), TypeError, r"demos.x is list; expected a torch.Tensor"),
        (_bad("x", lambda d: d.x.long()), TypeError, r"demos.x has dtype torch.int64; expected a floating"),
        (_bad("s", lambda d: d.s.float()), TypeError, r"demos.s has dtype torch.float32; expected torch.float64"),
        (_bad("s", lambda d: d.s[:, :5]), ValueError, r"demos.s has shape \(3, 5, 2\); expected \(N, Tmax, ds\) with N = 3, Tmax = 6"),
        (_bad("lengths", lambda d: d.lengths.double()), TypeError, r"demos.lengths has dtype torch.float64; expected torch.int64"),
        (_bad("lengths", lambda d: d.lengths[:2]), ValueError, r"demos.lengths has shape \(2,\); expected \(N,\) with N = 3"),
        (_bad("lengths", lambda d: torch.tensor([6, 0, 1])), ValueError, r"demos.lengths entry \[1\] = 0 is outside 1..Tmax = 6"),
        (_bad("lengths", lambda d: torch.tensor([6, 7, 1])), ValueError, r"demos.lengths entry \[1\] = 7 is outside 1..Tmax = 6"),
        (_bad("A", lambda d: d.A[..., 0]), ValueError, r"demos.A has shape \(3, 2, 2\); expected \(N, P, d, d\) with N = 3, d = 2"),
        (_bad("b", lambda d: d.b[:, :1]), ValueError, r"demos.b has shape \(3, 1, 2\); expected \(N, P, d\) with N = 3, P = 2, d = 2"),
        (_bad("x", lambda d: d.x.index_put((torch.tensor(1), torch.tensor(2), torch.tensor(0)), torch.tensor(math.nan, dtype=F64))),
         ValueError, r"demos.x contains NaN or inf \(first at index \(1, 2, 0\)\)"),
        (_bad("s", lambda d: d.s.index_put((torch.tensor(0),), torch.tensor(math.inf, dtype=F64))), ValueError, r"demos.s contains NaN or inf"),
        (_bad("b", lambda d: d.b.index_put((torch.tensor(2),), torch.tensor(-math.inf, dtype=F64))), ValueError, r"demos.b contains NaN or inf \(first at index \(2, 0, 0\)\)"),
        (_bad("A", lambda d: d.A.index_put((torch.tensor(1), torch.tensor(0)), torch.ones(2, 2, dtype=F64))),
         ValueError, r"demos.A entry \[1, 0\] is singular"),
        (_bad("A", lambda d: d.A.index_put((torch.tensor(0),), torch.tensor(math.nan, dtype=F64))), ValueError, r"demos.A contains NaN or inf"),
        (_bad("labels", lambda d: ["a", "b"]), ValueError, r"demos.labels has 2 entries; expected N = 3"),
        (_bad("labels", lambda d: ["a", 2, "c"]), TypeError, r"demos.labels entry \[1\] is int; expected str"),
        (_bad("labels", lambda d: "abc"), TypeError, r"demos.labels is str; expected a list"),
        (_bad("dt", lambda d: -0.1), ValueError, r"demos.dt = -0.1; expected a positive finite number"),
        (_bad("dt", lambda d: math.nan), ValueError, r"demos.dt = nan; expected a positive finite number"),
    ],
)
def test_validate_demos_errors_name_the_field(change, error, match):
    with pytest.raises(error, match=match):
        validate_demos(change(small_demos()))


def test_validate_accepts_good_demos_and_rejects_other_types():
    demos = small_demos()
    assert validate_demos(demos) is demos
    with pytest.raises(TypeError, match=r"demos is tuple; expected torchhsmm.datasets.Demos"):
        validate_demos(tuple(demos))


@pytest.mark.parametrize(
    "args, error, match",
    [
        (([], []), ValueError, r"x is empty"),
        (([torch.zeros(3, 2, dtype=F64)], []), ValueError, r"s has 0 demos; expected 1 like x"),
        ((torch.zeros(1, 3, 2, dtype=F64), [torch.zeros(3, 1, dtype=F64)]), TypeError, r"x and s must be sequences"),
        (([torch.zeros(3, 2, dtype=F64), torch.zeros(3, 3, dtype=F64)], [torch.zeros(3, 1, dtype=F64)] * 2),
         ValueError, r"x\[1\] has shape \(3, 3\); expected \(T, 2\)"),
        (([torch.zeros(3, 2, dtype=F64)], [torch.zeros(4, 1, dtype=F64)]), ValueError, r"s\[0\] has shape \(4, 1\); expected \(3, 1\)"),
        (([torch.zeros(3, 2, dtype=F64)], [[0.0]]), TypeError, r"x\[0\] and s\[0\] must be torch.Tensors"),
    ],
)
def test_stack_demos_errors(args, error, match):
    A, b = torch.eye(2, dtype=F64).expand(2, 1, 2, 2), torch.zeros(2, 1, 2, dtype=F64)
    with pytest.raises(error, match=match):
        stack_demos(*args, A[: max(len(args[0]), 1)], b[: max(len(args[0]), 1)])


# ---------------------------------------------------------------------------------------------
# .npz format


def test_npz_round_trip_is_exact(tmp_path):
    demos = synthetic_dressing(3, 2, generator=gen(11), task=DressingTask(rotate_hand_frame=True)).demos
    path = save_demos_npz(tmp_path / "demos.npz", demos)
    back = load_demos_npz(path)
    for field in ("x", "s", "lengths", "A", "b"):
        assert torch.equal(getattr(back, field), getattr(demos, field))
        assert getattr(back, field).dtype == getattr(demos, field).dtype
    assert back.labels == demos.labels and back.dt == demos.dt


def test_npz_round_trip_float32_without_labels_and_exact_path(tmp_path):
    demos = small_demos()._replace(labels=None)
    demos = demos._replace(**{f: getattr(demos, f).float() for f in ("x", "s", "A", "b")})
    path = save_demos_npz(tmp_path / "demos.data", demos)
    assert path == tmp_path / "demos.data" and path.is_file() and not (tmp_path / "demos.data.npz").exists()
    back = load_demos_npz(path)
    assert back.labels is None and back.dt == 0.02 and back.x.dtype == torch.float32
    assert torch.equal(back.x, demos.x) and torch.equal(back.A, demos.A)
    assert load_demos_npz(path, dtype=F64).x.dtype == F64


def test_npz_written_by_plain_numpy(tmp_path):
    """A user's file: integer lengths of another width, no labels, no dt."""
    g = np.random.default_rng(0)
    arrays = dict(
        x=g.normal(size=(2, 5, 2)), s=g.normal(size=(2, 5, 0)), lengths=np.array([5, 3], dtype=np.int32),
        A=np.tile(np.eye(2), (2, 1, 1, 1)), b=g.normal(size=(2, 1, 2)),
    )
    np.savez(tmp_path / "user.npz", **arrays)
    demos = load_demos_npz(tmp_path / "user.npz")
    assert demos.lengths.dtype == torch.int64 and demos.lengths.tolist() == [5, 3]
    assert demos.dt == 0.01 and demos.labels is None and demos.s.shape == (2, 5, 0)
    assert np.array_equal(demos.x.numpy(), arrays["x"])
    assert load_demos_npz(tmp_path / "user.npz", dt=0.05).dt == 0.05


def _write(tmp_path, **changes):
    demos = small_demos()
    arrays = {f: getattr(demos, f).numpy() for f in ("x", "s", "lengths", "A", "b")}
    arrays.update(labels=np.array(demos.labels), dt=np.float64(demos.dt))
    arrays.update(changes)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path = tmp_path / "FILE.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(A=np.ones((3, 2, 3))), r"FILE.npz: array 'A' has shape \(3, 2, 3\); expected \(N, P, d, d\) with N = 3, d = 2"),
        (dict(lengths=None), r"FILE.npz: missing array 'lengths'; expected arrays x, s, lengths, A, b"),
        (dict(lenghts=np.array([1, 2, 3])), r"FILE.npz: unexpected array 'lenghts'; allowed: x, s, lengths"),
        (dict(x=np.zeros((3, 6))), r"FILE.npz: array 'x' has shape \(3, 6\); expected \(N, Tmax, d\)"),
        (dict(x=np.full((3, 6, 2), "a")), r"FILE.npz: array 'x' has dtype <U1; expected real numbers"),
        (dict(b=np.zeros((3, 2, 3))), r"FILE.npz: array 'b' has shape \(3, 2, 3\); expected \(N, P, d\) with N = 3, P = 2, d = 2"),
        (dict(s=np.zeros((2, 6, 1))), r"FILE.npz: array 's' has shape \(2, 6, 1\); expected \(N, Tmax, ds\)"),
        (dict(lengths=np.array([6.0, 4.0, 1.0])), r"FILE.npz: array 'lengths' has dtype float64; expected integers"),
        (dict(lengths=np.array([6, 4, 9])), r"FILE.npz: array 'lengths' entry \[2\] = 9 is outside 1..Tmax = 6"),
        (dict(A=np.zeros((3, 2, 2, 2))), r"FILE.npz: array 'A' entry \[0, 0\] is singular"),
        (dict(x=np.full((3, 6, 2), np.nan)), r"FILE.npz: array 'x' contains NaN or inf"),
        (dict(labels=np.array([1, 2, 3])), r"FILE.npz: array 'labels' has dtype int64; expected strings"),
        (dict(labels=np.array(["a", "b"])), r"FILE.npz: array 'labels' has shape \(2,\); expected \(N,\) with N = 3"),
        (dict(labels=np.array(["a", None, "c"], dtype=object)), r"FILE.npz: array 'labels' is a pickled object array"),
        (dict(dt=np.array([0.1, 0.2])), r"FILE.npz: array 'dt' has shape \(2,\) and dtype float64; expected a real scalar"),
        (dict(dt=np.float64(-1.0)), r"FILE.npz: array 'dt' = -1.0; expected a positive finite number"),
    ],
)
def test_npz_errors_name_file_and_array(tmp_path, changes, match):
    path = _write(tmp_path, **changes)
    with pytest.raises(ValueError, match=re.escape(str(tmp_path)) + r".*" + match):
        load_demos_npz(path)


def test_npz_other_errors(tmp_path):
    path = _write(tmp_path)
    with pytest.raises(ValueError, match=r"FILE.npz: array 'dt' = 0.02 differs from the dt = 0.05 passed"):
        load_demos_npz(path, dt=0.05)
    with pytest.raises(ValueError, match=r"dt = -2; expected None or a positive finite number"):
        load_demos_npz(path, dt=-2)
    with pytest.raises(TypeError, match=r"dtype is torch.int32; expected a floating"):
        load_demos_npz(path, dtype=torch.int32)
    np.save(tmp_path / "plain.npy", np.zeros(3))
    with pytest.raises(ValueError, match=r"plain.npy: not a .npz archive"):
        load_demos_npz(tmp_path / "plain.npy")
    with pytest.raises(ValueError, match=r"demos.dt = 0; expected a positive"):
        save_demos_npz(tmp_path / "bad.npz", small_demos()._replace(dt=0))


# ---------------------------------------------------------------------------------------------
# pbdlib recordings: real data (skipped when absent) ...


def _pbdlib_or_skip() -> Path:
    root = pbdlib_data_dir()
    if root is None:
        pytest.skip(
            f"pbdlib demonstration data not found (set {PBDLIB_ENV_VAR} to the pbdlib data folder with HMR/ and TPGMM/)"
        )
    return root


def test_pbdlib_test_wait_real_data():
    _pbdlib_or_skip()
    demos = load_pbdlib_test_wait()
    # numbers observed in HMR/test_wait{0..7}.npy (README: 181-278 rows, 4 columns)
    assert demos.lengths.tolist() == [205, 278, 222, 236, 207, 181, 207, 224]
    assert demos.x.shape == (8, 278, 2) and demos.dt == 0.05
    assert demos.labels == ["dressing"] * 4 + ["waiting"] * 4
    assert torch.equal(demos.A, torch.eye(2, dtype=F64).expand(8, 2, 2, 2))
    starts = demos.x[:, 0]
    assert torch.allclose(demos.b[:, 0], starts.mean(0).expand(8, 2), atol=1e-15)
    assert torch.equal(demos.b[:, 1], demos.s[:, 0])
    # metres: the recorded positions span about 0.46-1.55 m (cm in the GUI)
    assert 0.4 < float(demos.x.min()) and float(demos.x.max()) < 1.6
    for n in range(8):
        x, s = demos.demo(n).x, demos.demo(n).s
        assert (s == s[0]).all()
        to_hand = (x - s[0]).norm(dim=-1)
        if n < 4:  # reaches to about 6-7 cm of the hand (where the mouse stopped)
            assert to_hand[-1] < 0.08 and (x - x[0]).norm(dim=-1).max() > 0.8
        else:  # waits: stays within 13 cm of its start, never comes within 39 cm of the hand
            assert (x - x[0]).norm(dim=-1).max() < 0.14 and to_hand.min() > 0.39
    assert load_pbdlib_test_wait(scale=1.0, dt=0.1).x[0, 0].tolist() == pytest.approx([54.24, 64.2933], abs=1e-4)


def test_pbdlib_tp_hmm_reg_frames_reconstruct_the_same_world_path():
    _pbdlib_or_skip()
    tp = load_pbdlib_tp_hmm_reg()
    demos, xi = tp.demos, tp.xi
    assert demos.lengths.tolist() == [204, 219, 219, 215, 211, 196, 189, 171]
    assert xi.shape == (8, 219, 2, 2) and tp.frame_names == ("target", "start")
    assert demos.labels == ["right"] * 4 + ["left"] * 4
    world = (demos.A[:, None] @ xi.unsqueeze(-1)).squeeze(-1) + demos.b[:, None]  # (N, T, P, d)
    for n in range(8):
        T = int(demos.lengths[n])
        for j in range(2):
            assert torch.allclose(world[n, :T, j], demos.x[n, :T], atol=1e-12, rtol=0)
        # README: the sensory column is the target (frame 0 origin), and ξ1 = ξ0 + s − b1
        assert torch.equal(demos.s[n, :T], demos.b[n, 0].expand(T, 2))
        assert torch.allclose(xi[n, :T, 1], xi[n, :T, 0] + demos.s[n, :T] - demos.b[n, 1], atol=1e-12, rtol=0)
    right = demos.b[:4, 0, 0] > demos.x[:4, 0, 0]
    left = demos.b[4:, 0, 0] < demos.x[4:, 0, 0]
    assert right.all() and left.all()


def test_default_location_is_next_to_the_repository(monkeypatch):
    monkeypatch.delenv(PBDLIB_ENV_VAR, raising=False)
    expected = Path(datasets.__file__).resolve().parents[1].parent / "shared" / "data" / "pbdlib"
    found = pbdlib_data_dir()
    assert found == (expected.resolve() if (expected / "HMR").is_dir() or (expected / "TPGMM").is_dir() else None)


# ... and fake copies, to test the lookup and the loaders' arithmetic everywhere


def _fake_test_wait(root: Path, hand_moves=False):
    (root / "HMR").mkdir(parents=True)
    for n in range(8):
        T = 10 + n
        data = np.zeros((T, 4))
        data[:, 0] = np.linspace(0, 10 * n, T)
        data[:, 1] = 5.0 + n
        data[:, 2:4] = (100.0 + n, 50.0)
        if hand_moves and n == 3:
            data[-1, 2] += 1.0
        np.save(root / "HMR" / f"test_wait{n}.npy", data)


def test_environment_variable_points_to_a_copy(tmp_path, monkeypatch):
    _fake_test_wait(tmp_path / "copy")
    monkeypatch.setenv(PBDLIB_ENV_VAR, str(tmp_path / "copy"))
    assert pbdlib_data_dir() == (tmp_path / "copy").resolve()
    demos = load_pbdlib_test_wait()
    assert demos.lengths.tolist() == list(range(10, 18))
    assert torch.allclose(demos.x[5, 16], torch.tensor([0.5, 0.1], dtype=F64), atol=1e-15)  # cm to m
    assert torch.allclose(demos.b[:, 0], torch.tensor([0.0, 0.085], dtype=F64).expand(8, 2), atol=1e-15)
    assert torch.allclose(demos.s[7, 0], torch.tensor([1.07, 0.5], dtype=F64), atol=1e-15)
    # an explicit root wins over the environment variable
    with pytest.raises(FileNotFoundError, match=r"elsewhere \(the root argument\)"):
        load_pbdlib_test_wait(tmp_path / "elsewhere")


def test_wrong_environment_variable_is_reported(tmp_path, monkeypatch):
    monkeypatch.setenv(PBDLIB_ENV_VAR, str(tmp_path / "missing"))
    assert pbdlib_data_dir() is None
    message = re.escape(str(tmp_path / "missing")) + r" \(\$TORCHHSMM_PBDLIB_DATA\).*set the environment variable TORCHHSMM_PBDLIB_DATA"
    with pytest.raises(FileNotFoundError, match=message):
        load_pbdlib_test_wait()
    with pytest.raises(FileNotFoundError, match=message):
        load_pbdlib_tp_hmm_reg()


def test_pbdlib_file_errors(tmp_path):
    _fake_test_wait(tmp_path / "moving", hand_moves=True)
    with pytest.raises(ValueError, match=r"test_wait3.npy: columns 2-3 \(hand\) vary over time"):
        load_pbdlib_test_wait(tmp_path / "moving")
    _fake_test_wait(tmp_path / "partial")
    (tmp_path / "partial" / "HMR" / "test_wait6.npy").unlink()
    with pytest.raises(FileNotFoundError, match=r"test_wait6.npy not found"):
        load_pbdlib_test_wait(tmp_path / "partial")
    np.save(tmp_path / "partial" / "HMR" / "test_wait6.npy", np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"test_wait6.npy has shape \(5, 3\); expected \(T, 4\)"):
        load_pbdlib_test_wait(tmp_path / "partial")
    with pytest.raises(ValueError, match=r"scale = 0; expected a positive"):
        load_pbdlib_test_wait(tmp_path / "partial", scale=0)
    with pytest.raises(ValueError, match=r"dt = -1; expected a positive"):
        load_pbdlib_tp_hmm_reg(tmp_path / "partial", dt=-1)


def _fake_tp_hmm_reg(root: Path, break_demo=None):
    """Fake tp_hmm_reg files with rotated frames: columns ξ0, ξ1, s as in the pbdlib layout."""
    (root / "TPGMM").mkdir(parents=True)
    g = np.random.default_rng(1)
    for n in range(8):
        T = 20 + n
        world = np.cumsum(g.normal(size=(T, 2)), axis=0) + 80.0
        target, start = g.normal(size=2) * 30 + 100, world[0] + g.normal(size=2)
        angles = g.uniform(0, 2 * np.pi, size=2)
        A = [np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) for a in angles]
        xi = [np.linalg.solve(A[j], (world - o).T).T for j, o in enumerate((target, start))]
        if n == break_demo:
            xi[1] = xi[1] + 0.5
        np.save(root / "TPGMM" / f"tp_hmm_reg{n}.npy", np.concatenate([xi[0], xi[1], np.tile(target, (T, 1))], axis=1))
        for j, o in enumerate((target, start)):
            np.save(root / "TPGMM" / f"tp_hmm_reg_tp_{j}_d_{n}_A.npy", A[j])
            np.save(root / "TPGMM" / f"tp_hmm_reg_tp_{j}_d_{n}_b.npy", o)
        np.save(root / "TPGMM" / f"world{n}.npy", world)


def test_tp_loader_applies_rotated_frames(tmp_path):
    _fake_tp_hmm_reg(tmp_path / "tp")
    tp = load_pbdlib_tp_hmm_reg(tmp_path / "tp", scale=0.5)
    for n in range(8):
        world = torch.as_tensor(np.load(tmp_path / "tp" / "TPGMM" / f"world{n}.npy"))
        T = int(tp.demos.lengths[n])
        assert T == 20 + n
        assert torch.allclose(tp.demos.x[n, :T], 0.5 * world, atol=1e-12, rtol=0)
        for j in range(2):
            rebuilt = (tp.demos.A[n, j] @ tp.xi[n, :T, j].unsqueeze(-1)).squeeze(-1) + tp.demos.b[n, j]
            assert torch.allclose(rebuilt, tp.demos.x[n, :T], atol=1e-12, rtol=0)
    _fake_tp_hmm_reg(tmp_path / "broken", break_demo=2)
    with pytest.raises(ValueError, match=r"tp_hmm_reg2.npy: frames 0 and 1 disagree on the world position by 0.5"):
        load_pbdlib_tp_hmm_reg(tmp_path / "broken")
