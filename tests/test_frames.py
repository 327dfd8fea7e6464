"""Tests of torchhsmm.frames: projection into frames and the product over frames (sec. 2.2, 3.1)."""

import math

import numpy as np
import pytest
import torch

from torchhsmm.frames import frame_gaussians_to_world, lift_frames, project, to_world, validate_frames

DTYPE = torch.float64


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(99)


def random_spd(generator, *shape):
    d = shape[-1]
    M = torch.randn(*shape, generator=generator, dtype=DTYPE)
    return M @ M.mT / d + 0.3 * torch.eye(d, dtype=DTYPE)


def random_frames(generator, *batch, d=2):
    """Non-orthogonal, well-conditioned A (shear and scale) and offsets b."""
    A = torch.randn(*batch, d, d, generator=generator, dtype=DTYPE) * 0.4 + 1.5 * torch.eye(d, dtype=DTYPE)
    b = torch.randn(*batch, d, generator=generator, dtype=DTYPE)
    return A, b


def rotation(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=DTYPE)


# ------------------------------------------------------------------------------ project / to_world


def test_project_matches_solve_and_does_not_translate_velocities(gen):
    T, P, d = 5, 3, 2
    A, b = random_frames(gen, T, P, d=d)  # time-varying frames
    x = torch.randn(T, 2 * d, generator=gen, dtype=DTYPE)  # [pos, vel]
    xi = project(x, A, b)
    assert xi.shape == (T, P, 2 * d)
    for t in range(T):
        for j in range(P):
            a, off = A[t, j].numpy(), b[t, j].numpy()
            np.testing.assert_allclose(xi[t, j, :d].numpy(), np.linalg.solve(a, x[t, :d].numpy() - off), rtol=1e-12)
            np.testing.assert_allclose(xi[t, j, d:].numpy(), np.linalg.solve(a, x[t, d:].numpy()), rtol=1e-12)
    # moving the origins changes local positions only
    moved = project(x, A, b + 1.0)
    torch.testing.assert_close(moved[..., d:], xi[..., d:], rtol=0, atol=1e-14)
    assert (moved[..., :d] - xi[..., :d]).abs().min() > 1e-3


def test_project_then_to_world_reproduces_data(gen):
    N, T, P, d = 2, 6, 2, 3
    A, b = random_frames(gen, N, 1, P, d=d)  # constant per demonstration
    x = torch.randn(N, T, 2 * d, generator=gen, dtype=DTYPE)
    back = to_world(project(x, A, b), A, b)
    torch.testing.assert_close(back, x.unsqueeze(-2).expand(N, T, P, 2 * d), rtol=1e-12, atol=1e-12)


def test_identity_frame_projection_is_the_data(gen):
    x = torch.randn(4, 6, generator=gen, dtype=DTYPE)
    xi = project(x, torch.eye(3, dtype=DTYPE).unsqueeze(0), torch.zeros(1, 3, dtype=DTYPE))
    torch.testing.assert_close(xi[:, 0], x, rtol=0, atol=0)


def test_lifted_frames_give_the_same_projection(gen):
    A, b = random_frames(gen, 3, d=2)
    x = torch.randn(5, 4, generator=gen, dtype=DTYPE)
    big = lift_frames(A, b, 2)
    assert big.A.shape == (3, 4, 4) and big.b.shape == (3, 4)
    torch.testing.assert_close(big.b[:, 2:], torch.zeros(3, 2, dtype=DTYPE), rtol=0, atol=0)
    torch.testing.assert_close(project(x, big.A, big.b), project(x, A, b), rtol=1e-13, atol=1e-13)


# ------------------------------------------------------------------------------ frame_gaussians_to_world


def test_one_identity_frame_is_the_plain_gaussian(gen):
    loc = torch.randn(4, 1, 3, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, 4, 1, 3, 3)
    out = frame_gaussians_to_world(loc, cov, torch.eye(3, dtype=DTYPE).unsqueeze(0), torch.zeros(1, 3, dtype=DTYPE))
    torch.testing.assert_close(out.loc, loc[:, 0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.cov, cov[:, 0], rtol=1e-11, atol=1e-12)


def test_non_orthogonal_frames_give_exact_world_precision_and_mean(gen):
    P, d = 3, 2
    loc = torch.randn(P, d, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, P, d, d)
    A, b = random_frames(gen, P, d=d)
    out = frame_gaussians_to_world(loc, cov, A, b)
    precision = np.zeros((d, d))
    info = np.zeros(d)
    for j in range(P):
        a_inv = np.linalg.inv(A[j].numpy())
        lam = a_inv.T @ np.linalg.inv(cov[j].numpy()) @ a_inv  # precision of A_j ξ + b_j
        precision += lam
        info += lam @ (A[j].numpy() @ loc[j].numpy() + b[j].numpy())
    np.testing.assert_allclose(out.precision.numpy(), precision, rtol=1e-11)
    np.testing.assert_allclose(out.cov.numpy(), np.linalg.inv(precision), rtol=1e-11)
    np.testing.assert_allclose(out.loc.numpy(), np.linalg.solve(precision, info), rtol=1e-11)


def test_common_rigid_transform_moves_the_product_rigidly(gen):
    P, d = 2, 2
    loc = torch.randn(P, 2 * d, generator=gen, dtype=DTYPE)  # [pos, vel] per frame
    cov = random_spd(gen, P, 2 * d, 2 * d)
    A, b = random_frames(gen, P, d=d)
    R, t = rotation(0.7), torch.tensor([0.3, -2.0], dtype=DTYPE)
    base = frame_gaussians_to_world(loc, cov, A, b)
    moved = frame_gaussians_to_world(loc, cov, R @ A, b @ R.mT + t)
    R_big = torch.block_diag(R, R)
    expected_loc = base.loc @ R_big.mT + torch.cat([t, torch.zeros(d, dtype=DTYPE)])  # velocities not translated
    torch.testing.assert_close(moved.loc, expected_loc, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(moved.cov, R_big @ base.cov @ R_big.mT, rtol=1e-11, atol=1e-12)


def test_states_broadcast_against_time_varying_frames(gen):
    K, T, P, d = 3, 4, 2, 2
    loc = torch.randn(K, P, d, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, K, P, d, d)
    A, b = random_frames(gen, T, 1, P, d=d)
    out = frame_gaussians_to_world(loc, cov, A, b)
    assert out.loc.shape == (T, K, d) and out.cov.shape == (T, K, d, d)
    for t in range(T):
        for i in range(K):
            single = frame_gaussians_to_world(loc[i], cov[i], A[t, 0], b[t, 0])
            torch.testing.assert_close(out.loc[t, i], single.loc, rtol=1e-13, atol=1e-13)
            torch.testing.assert_close(out.cov[t, i], single.cov, rtol=1e-13, atol=1e-13)


def test_position_frames_equal_lifted_full_state_frames(gen):
    P, d = 2, 3
    loc = torch.randn(P, 2 * d, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, P, 2 * d, 2 * d)
    A, b = random_frames(gen, P, d=d)
    big = lift_frames(A, b, 2)
    a = frame_gaussians_to_world(loc, cov, A, b)
    c = frame_gaussians_to_world(loc, cov, big.A, big.b)
    torch.testing.assert_close(a.loc, c.loc, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(a.cov, c.cov, rtol=1e-13, atol=1e-13)


# ------------------------------------------------------------------------------ validation


def test_validate_frames_errors_name_the_argument():
    eye = torch.eye(2, dtype=DTYPE).expand(3, 2, 2)
    b = torch.zeros(3, 2, dtype=DTYPE)
    with pytest.raises(ValueError, match=r"A has shape \(3, 2, 3\); expected \(\.\.\., P, d, d\)"):
        validate_frames(torch.zeros(3, 2, 3, dtype=DTYPE), b)
    with pytest.raises(ValueError, match=r"A has shape \(2, 2\); expected \(\.\.\., P, d, d\)"):
        validate_frames(torch.eye(2, dtype=DTYPE), b)
    with pytest.raises(ValueError, match=r"b has shape \(2, 2\); expected \(\.\.\., 3, 2\)"):
        validate_frames(eye, torch.zeros(2, 2, dtype=DTYPE))
    singular = eye.clone()
    singular[1] = torch.tensor([[1.0, 2.0], [2.0, 4.0]], dtype=DTYPE)
    with pytest.raises(ValueError, match=r"A\[1\] is singular or ill-conditioned"):
        validate_frames(singular, b)
    nearly = eye.clone()
    nearly[2] = torch.tensor([[1.0, 1.0], [1.0, 1.0 + 1e-10]], dtype=DTYPE)
    with pytest.raises(ValueError, match=r"A\[2\] is singular or ill-conditioned \(condition number 4e\+10"):
        validate_frames(nearly, b)
    bad = b.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"b contains NaN or inf"):
        validate_frames(eye, bad)
    with pytest.raises(TypeError, match=r"b has dtype torch.float32; expected torch.float64 like A"):
        validate_frames(eye, b.float())


def test_project_and_product_errors_name_the_argument(gen):
    A, b = random_frames(gen, 2, d=2)
    with pytest.raises(ValueError, match=r"x has last dimension 3; expected a multiple of the frame dimension d=2"):
        project(torch.zeros(4, 3, dtype=DTYPE), A, b)
    with pytest.raises(ValueError, match=r"do not broadcast against x batch shape \(3, 4\)"):
        project(torch.zeros(3, 4, 2, dtype=DTYPE), A.expand(2, 2, 2, 2), b.expand(2, 2, 2))
    with pytest.raises(ValueError, match=r"singular or ill-conditioned"):
        project(torch.zeros(4, 2, dtype=DTYPE), torch.zeros(2, 2, 2, dtype=DTYPE), b)
    with pytest.raises(ValueError, match=r"loc has shape \(3, 2\); expected \(\.\.\., 2, D\) for 2 frames"):
        frame_gaussians_to_world(torch.zeros(3, 2, dtype=DTYPE), torch.eye(2, dtype=DTYPE).expand(3, 2, 2), A, b)
    with pytest.raises(ValueError, match=r"cov has shape \(2, 2, 2\); expected \(\.\.\., 2, 4, 4\)"):
        frame_gaussians_to_world(torch.zeros(2, 4, dtype=DTYPE), torch.eye(2, dtype=DTYPE).expand(2, 2, 2), A, b)
    with pytest.raises(ValueError, match=r"n_blocks is 0; expected an int ≥ 1"):
        lift_frames(A, b, 0)


def test_remaining_input_errors_name_the_argument(gen):
    A, b = random_frames(gen, 2, d=2)
    with pytest.raises(TypeError, match=r"A must be a torch.Tensor; got list"):
        validate_frames([[1.0]], b)
    with pytest.raises(TypeError, match=r"b must have a floating dtype; got torch.int64"):
        validate_frames(A, torch.zeros(2, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"A batch shape \(3,\) does not broadcast with b batch shape \(4,\)"):
        validate_frames(A.expand(3, 2, 2, 2), b.expand(4, 2, 2))
    bad = A.clone()
    bad[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"A contains NaN or inf"):
        validate_frames(bad, b)
    with pytest.raises(TypeError, match=r"x must be a torch.Tensor; got list"):
        project([[0.0, 0.0]], A, b)
    with pytest.raises(TypeError, match=r"x has dtype torch.float32; expected torch.float64 like A"):
        project(torch.zeros(3, 2), A, b)
    with pytest.raises(ValueError, match=r"x has shape \(\); expected \(\.\.\., T, D\)"):
        project(torch.tensor(0.0, dtype=DTYPE), A, b)
    with pytest.raises(TypeError, match=r"xi must be a torch.Tensor; got list"):
        to_world([0.0], A, b)
    with pytest.raises(TypeError, match=r"xi has dtype torch.float32; expected torch.float64 like A"):
        to_world(torch.zeros(3, 2, 2), A, b)
    with pytest.raises(ValueError, match=r"xi has shape \(3, 1, 2\); expected \(\.\.\., T, 2, D\) for 2 frames"):
        to_world(torch.zeros(3, 1, 2, dtype=DTYPE), A, b)
    with pytest.raises(ValueError, match=r"xi has last dimension 5; expected a multiple of the frame dimension d=2"):
        to_world(torch.zeros(3, 2, 5, dtype=DTYPE), A, b)
    with pytest.raises(ValueError, match=r"do not broadcast against xi batch shape \(3,\)"):
        to_world(torch.zeros(3, 2, 2, dtype=DTYPE), A.expand(2, 2, 2, 2), b.expand(2, 2, 2))
    with pytest.raises(TypeError, match=r"loc must be a torch.Tensor; got list"):
        frame_gaussians_to_world([0.0], torch.eye(2, dtype=DTYPE), A, b)
    with pytest.raises(ValueError, match=r"loc has last dimension 3; expected a multiple of the frame dimension d=2"):
        frame_gaussians_to_world(torch.zeros(2, 3, dtype=DTYPE), torch.eye(3, dtype=DTYPE).expand(2, 3, 3), A, b)
