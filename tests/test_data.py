import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from experiments._common import REPO, pbdlib_root
from experiments.tasks.dressing import DressingTask, synthetic_dressing
from torchhsmm.data import (
    PBDLIB_ENV_VAR,
    Demos,
    load_demos_npz,
    load_pbdlib_test_wait,
    load_pbdlib_tp_hmm_reg,
    pbdlib_data_dir,
    save_demos_npz,
    stack_demos,
    validate_demos,
)

F64 = torch.float64


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def small_demos(N=3, Tmax=6, d=2, ds=2, P=2, seed=0):
    g = gen(seed)
    lengths = torch.tensor([Tmax, Tmax - 2, 1][:N], dtype=torch.int64)
    x = [torch.randn(int(T), d, generator=g, dtype=F64) for T in lengths]
    s = [torch.randn(int(T), ds, generator=g, dtype=F64) for T in lengths]
    A = torch.linalg.qr(torch.randn(N, P, d, d, generator=g, dtype=F64)).Q * 2.0
    b = torch.randn(N, P, d, generator=g, dtype=F64)
    return stack_demos(x, s, A, b, labels=["a", "b", "c"][:N], dt=0.02)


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
        (_bad("A", lambda d: d.A[..., 0]), ValueError, r"demos.A has shape \(3, 2, 2\); expected \(N, P, d, d\) or, for frames that move, \(N, Tmax, P, d, d\) with N = 3, Tmax = 6, d = 2"),
        (_bad("b", lambda d: d.b[:, :1]), ValueError, r"demos.b has shape \(3, 1, 2\); expected \(N, P, d\) like A with N = 3, P = 2, d = 2"),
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
    with pytest.raises(TypeError, match=r"demos is tuple; expected torchhsmm.data.Demos"):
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
        (dict(A=np.ones((3, 2, 3))), r"FILE.npz: array 'A' has shape \(3, 2, 3\); expected \(N, P, d, d\) or, for frames that move, \(N, Tmax, P, d, d\) with N = 3, Tmax = \d+, d = 2"),
        (dict(lengths=None), r"FILE.npz: missing array 'lengths'; expected arrays x, s, lengths, A, b"),
        (dict(lenghts=np.array([1, 2, 3])), r"FILE.npz: unexpected array 'lenghts'; allowed: x, s, lengths"),
        (dict(x=np.zeros((3, 6))), r"FILE.npz: array 'x' has shape \(3, 6\); expected \(N, Tmax, d\)"),
        (dict(x=np.full((3, 6, 2), "a")), r"FILE.npz: array 'x' has dtype <U1; expected real numbers"),
        (dict(b=np.zeros((3, 2, 3))), r"FILE.npz: array 'b' has shape \(3, 2, 3\); expected \(N, P, d\) like A with N = 3, P = 2, d = 2"),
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
    root = pbdlib_root()
    if root is None:
        pytest.skip(
            f"pbdlib demonstration data not found (set {PBDLIB_ENV_VAR} to the pbdlib data folder with HMR/ and TPGMM/)"
        )
    return root


def test_pbdlib_test_wait_real_data():
    root = _pbdlib_or_skip()
    demos = load_pbdlib_test_wait(root)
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
    assert load_pbdlib_test_wait(root, scale=1.0, dt=0.1).x[0, 0].tolist() == pytest.approx([54.24, 64.2933], abs=1e-4)


def test_pbdlib_tp_hmm_reg_frames_reconstruct_the_same_world_path():
    tp = load_pbdlib_tp_hmm_reg(_pbdlib_or_skip())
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


def test_library_looks_only_where_it_is_told(monkeypatch):
    """The library reads root or the environment variable, never the checkout layout."""
    monkeypatch.delenv(PBDLIB_ENV_VAR, raising=False)
    assert pbdlib_data_dir() is None
    with pytest.raises(FileNotFoundError, match=rf"neither root nor \${PBDLIB_ENV_VAR} was given.*pass root="):
        load_pbdlib_test_wait()


def test_experiments_default_is_next_to_the_checkout(monkeypatch):
    monkeypatch.delenv(PBDLIB_ENV_VAR, raising=False)
    expected = REPO.parent / "shared" / "data" / "pbdlib"
    found = pbdlib_root()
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



def test_moving_frames_are_validated_and_sliced_per_demo():
    demos = small_demos()
    Tmax = demos.x.shape[1]
    A = demos.A[:, None].expand(-1, Tmax, -1, -1, -1).clone()
    b = demos.b[:, None].expand(-1, Tmax, -1, -1).clone()
    b[:, :, 1] += torch.linspace(0, 1, Tmax, dtype=F64)[:, None]  # frame 2 moves
    moving = validate_demos(demos._replace(A=A, b=b))
    assert moving.moving_frames and not demos.moving_frames and moving.n_frames == 2
    one = moving.demo(1)
    T = int(demos.lengths[1])
    assert one.A.shape == (T, 2, 2, 2) and one.b.shape == (T, 2, 2)
    assert torch.equal(one.b, b[1, :T])
    with pytest.raises(ValueError, match=r"demos.b has shape \(3, 6, 2\); expected \(N, Tmax, P, d\) like A"):
        validate_demos(demos._replace(A=A, b=b[:, :, 0]))
    with pytest.raises(ValueError, match=r"demos.A has shape \(3, 5, 2, 2, 2\); expected .*\(N, Tmax, P, d, d\)"):
        validate_demos(demos._replace(A=A[:, :5], b=b))


# ---------------------------------------------------------------------------------------------
# length_unit


def test_npz_length_unit_gives_the_metre_demos_and_the_same_model(tmp_path):
    """The same demos stored in m and in cm load as the same metre demos and fit the same model."""
    from torchhsmm.sensorimotor import SensorimotorHSMM

    demos = synthetic_dressing(2, 1, generator=gen(3)).demos
    metre = load_demos_npz(save_demos_npz(tmp_path / "m.npz", demos))
    with np.load(save_demos_npz(tmp_path / "cm.npz", demos, length_unit="cm")) as raw:
        assert str(raw["length_unit"]) == "cm"
        np.testing.assert_allclose(raw["x"], 100 * demos.x.numpy())
    centi = load_demos_npz(tmp_path / "cm.npz")
    for field in ("x", "s", "A", "b"):
        torch.testing.assert_close(getattr(centi, field), getattr(metre, field), rtol=1e-12, atol=1e-14)
    fits = []
    for loaded in (metre, centi):
        model = SensorimotorHSMM(4, 2, 2, 2, 800)
        model.fit(loaded, reg=model.regularisation(0.01, 0.3), n_restarts=1, max_iter=5, init="bins", verbose=False, generator=torch.Generator().manual_seed(0))
        fits.append(model)
    torch.testing.assert_close(fits[1].means, fits[0].means, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(fits[1].dur_mean, fits[0].dur_mean, rtol=1e-8, atol=1e-8)


def test_npz_centimetres_read_as_metres_warn_and_bad_unit_errors(tmp_path):
    demos = synthetic_dressing(2, 0, generator=gen(4)).demos
    scaled = demos._replace(x=demos.x * 100, s=demos.s * 100, b=demos.b * 100)  # cm numbers, no unit declared
    path = save_demos_npz(tmp_path / "cm_as_m.npz", scaled)
    with pytest.warns(UserWarning, match="length_unit"):
        load_demos_npz(path)
    with pytest.raises(ValueError, match="length_unit must be one of"):
        save_demos_npz(tmp_path / "bad.npz", demos, length_unit="inch")
    arrays = dict(np.load(path))
    arrays["length_unit"] = np.array("km")
    np.savez(tmp_path / "km.npz", **arrays)
    with pytest.raises(ValueError, match="length_unit"):
        load_demos_npz(tmp_path / "km.npz")
