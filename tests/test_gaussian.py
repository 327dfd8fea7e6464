"""Tests of torchhsmm.gaussian: affine transform (eq. 5), product (eq. 6-8), conditioning (eq. 3-4)."""

import math

import numpy as np
import pytest
import torch

from torchhsmm.gaussian import affine_transform, condition, mvn_log_prob, product

DTYPE = torch.float64


def random_spd(generator, *shape, scale=1.0):
    d = shape[-1]
    M = torch.randn(*shape, generator=generator, dtype=DTYPE)
    return scale * (M @ M.mT / d + 0.3 * torch.eye(d, dtype=DTYPE))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


# ------------------------------------------------------------------------------ mvn_log_prob


def test_mvn_log_prob_matches_closed_form(gen):
    loc = torch.randn(4, 3, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, 4, 3, 3)
    x = torch.randn(4, 3, generator=gen, dtype=DTYPE)
    expected = []
    for i in range(4):
        c, diff = cov[i].numpy(), (x[i] - loc[i]).numpy()
        expected.append(
            -0.5 * (diff @ np.linalg.solve(c, diff) + np.linalg.slogdet(c)[1] + 3 * math.log(2 * math.pi))
        )
    got = mvn_log_prob(x, loc, torch.linalg.cholesky(cov))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


# ------------------------------------------------------------------------------ affine_transform


def test_affine_transform_matches_formula_batched_and_non_square(gen):
    loc = torch.randn(5, 3, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, 5, 3, 3)
    A = torch.randn(2, 1, 4, 3, generator=gen, dtype=DTYPE)  # non-square, broadcast over the 5 Gaussians
    b = torch.randn(4, generator=gen, dtype=DTYPE)
    out = affine_transform(loc, cov, A, b)
    assert out.loc.shape == (2, 5, 4) and out.cov.shape == (2, 5, 4, 4)
    for i in range(2):
        for j in range(5):
            a, c = A[i, 0].numpy(), cov[j].numpy()
            np.testing.assert_allclose(out.loc[i, j].numpy(), a @ loc[j].numpy() + b.numpy(), rtol=1e-13)
            np.testing.assert_allclose(out.cov[i, j].numpy(), a @ c @ a.T, rtol=1e-12, atol=1e-14)


def test_affine_transform_of_samples_has_transformed_density(gen):
    # log N(A x + b | A μ + b, A Σ Aᵀ) = log N(x | μ, Σ) − log|det A| for square invertible A
    loc = torch.randn(3, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, 3, 3)
    A = torch.randn(3, 3, generator=gen, dtype=DTYPE) + 2 * torch.eye(3, dtype=DTYPE)
    b = torch.randn(3, generator=gen, dtype=DTYPE)
    x = torch.randn(6, 3, generator=gen, dtype=DTYPE)
    out = affine_transform(loc, cov, A, b)
    lhs = mvn_log_prob(x @ A.mT + b, out.loc, torch.linalg.cholesky(out.cov))
    rhs = mvn_log_prob(x, loc, torch.linalg.cholesky(cov)) - torch.linalg.slogdet(A).logabsdet
    torch.testing.assert_close(lhs, rhs, rtol=1e-11, atol=1e-11)


def test_affine_transform_bad_input_names_argument(gen):
    loc = torch.zeros(3, dtype=DTYPE)
    cov = torch.eye(3, dtype=DTYPE)
    with pytest.raises(ValueError, match=r"A has shape \(3, 2\); expected \(\.\.\., e, 3\)"):
        affine_transform(loc, cov, torch.zeros(3, 2, dtype=DTYPE), torch.zeros(3, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"b has shape \(2,\); expected \(\.\.\., 3\)"):
        affine_transform(loc, cov, torch.eye(3, dtype=DTYPE), torch.zeros(2, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"cov has shape \(3, 2\); expected a square"):
        affine_transform(loc, torch.zeros(3, 2, dtype=DTYPE), torch.eye(3, dtype=DTYPE), loc)
    with pytest.raises(TypeError, match=r"A and b have dtypes torch.float32"):
        affine_transform(loc, cov, torch.eye(3), loc)


# ------------------------------------------------------------------------------ product


def test_product_of_two_matches_covariance_form(gen):
    loc = torch.randn(4, 2, 3, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, 4, 2, 3, 3)
    out = product(loc, cov, dim=-2)
    for i in range(4):
        s1, s2 = cov[i, 0].numpy(), cov[i, 1].numpy()
        m1, m2 = loc[i, 0].numpy(), loc[i, 1].numpy()
        total = s1 + s2
        expected_cov = s1 @ np.linalg.solve(total, s2)
        expected_loc = s2 @ np.linalg.solve(total, m1) + s1 @ np.linalg.solve(total, m2)
        np.testing.assert_allclose(out.cov[i].numpy(), expected_cov, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(out.loc[i].numpy(), expected_loc, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(out.precision[i].numpy(), np.linalg.inv(s1) + np.linalg.inv(s2), rtol=1e-11)


def test_product_of_one_gaussian_is_identity(gen):
    loc = torch.randn(5, 1, 4, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, 5, 1, 4, 4)
    out = product(loc, cov)
    torch.testing.assert_close(out.loc, loc[:, 0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out.cov, cov[:, 0], rtol=1e-11, atol=1e-12)


def test_product_density_is_proportional_to_product_of_densities(gen):
    # log N(x|μ,Σ) − Σ_j log N(x|μ_j,Σ_j) does not depend on x (eq. 6)
    P = 3
    loc = torch.randn(P, 2, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, P, 2, 2)
    out = product(loc, cov, dim=0)
    x = torch.randn(7, 2, generator=gen, dtype=DTYPE)
    joint = mvn_log_prob(x, out.loc, torch.linalg.cholesky(out.cov))
    parts = mvn_log_prob(x.unsqueeze(-2), loc, torch.linalg.cholesky(cov)).sum(-1)
    gap = joint - parts
    torch.testing.assert_close(gap, gap[:1].expand(7), rtol=0, atol=1e-10)


def test_product_dim_argument_and_broadcasting(gen):
    loc = torch.randn(4, 3, 2, generator=gen, dtype=DTYPE)  # (K, P, d)
    cov = random_spd(gen, 3, 2, 2)  # (P, d, d), shared by all K
    reference = product(loc, cov.expand(4, 3, 2, 2), dim=-2)
    out_neg = product(loc, cov, dim=-2)
    out_pos = product(loc.transpose(0, 1), cov.unsqueeze(1), dim=0)  # (P, K, d) multiplied over dim 0
    for out in (out_neg, out_pos):
        torch.testing.assert_close(out.loc, reference.loc, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(out.cov, reference.cov, rtol=1e-13, atol=1e-13)


def test_product_bad_input_names_argument(gen):
    loc = torch.zeros(2, 3, dtype=DTYPE)
    cov = torch.eye(3, dtype=DTYPE).expand(2, 3, 3)
    with pytest.raises(ValueError, match=r"cov has shape \(2, 2, 2\); expected \(\.\.\., 3, 3\)"):
        product(loc, torch.eye(2, dtype=DTYPE).expand(2, 2, 2))
    with pytest.raises(ValueError, match=r"dim=-1 is not a batch dimension"):
        product(loc, cov, dim=-1)
    with pytest.raises(ValueError, match=r"dim=1 is not a batch dimension"):
        product(loc, cov, dim=1)
    with pytest.raises(ValueError, match=r"loc batch shape \(2,\) does not broadcast with cov batch shape \(3,\)"):
        product(loc, torch.eye(3, dtype=DTYPE).expand(3, 3, 3))
    singular = torch.zeros(2, 3, 3, dtype=DTYPE)
    with pytest.raises(ValueError, match=r"cov is not positive definite"):
        product(loc, singular)


# ------------------------------------------------------------------------------ condition


def test_condition_matches_formula_and_keeps_order(gen):
    d = 5
    loc = torch.randn(d, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, d, d)
    given = [3, 0]
    value = torch.randn(2, generator=gen, dtype=DTYPE)
    out = condition(loc, cov, given, value)
    rest = [1, 2, 4]
    c, m = cov.numpy(), loc.numpy()
    gain = c[np.ix_(rest, given)] @ np.linalg.inv(c[np.ix_(given, given)])
    np.testing.assert_allclose(out.loc.numpy(), m[rest] + gain @ (value.numpy() - m[given]), rtol=1e-12)
    np.testing.assert_allclose(out.cov.numpy(), c[np.ix_(rest, rest)] - gain @ c[np.ix_(given, rest)], rtol=1e-11)
    # the order of `given` only pairs indices with values; negative indices are allowed
    same = condition(loc, cov, torch.tensor([0, -2]), value.flip(0))
    torch.testing.assert_close(same.loc, out.loc, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(same.cov, out.cov, rtol=1e-13, atol=1e-13)


def test_condition_equals_joint_density_ratio(gen):
    # log p(x_r | x_g) = log p(x_r, x_g) − log p(x_g) at random points
    d = 4
    loc = torch.randn(d, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, d, d)
    given = [1]
    x = torch.randn(6, d, generator=gen, dtype=DTYPE)
    out = condition(loc, cov, given, x[:, given])
    conditional = mvn_log_prob(x[:, [0, 2, 3]], out.loc, torch.linalg.cholesky(out.cov))
    joint = mvn_log_prob(x, loc, torch.linalg.cholesky(cov))
    marginal = mvn_log_prob(x[:, given], loc[given], torch.linalg.cholesky(cov[given][:, given]))
    torch.testing.assert_close(conditional, joint - marginal, rtol=1e-11, atol=1e-11)


def test_condition_batched_equals_loop(gen):
    K, d = 3, 4
    loc = torch.randn(K, d, generator=gen, dtype=DTYPE)
    cov = random_spd(gen, K, d, d)
    value = torch.randn(7, 1, 1, generator=gen, dtype=DTYPE)  # 7 phase values against K states
    out = condition(loc, cov, [0], value)
    assert out.loc.shape == (7, K, 3) and out.cov.shape == (7, K, 3, 3)
    for t in range(7):
        for i in range(K):
            single = condition(loc[i], cov[i], [0], value[t, 0])
            torch.testing.assert_close(out.loc[t, i], single.loc, rtol=1e-13, atol=1e-13)
            torch.testing.assert_close(out.cov[t, i], single.cov, rtol=1e-13, atol=1e-13)


def test_condition_bad_input_names_argument():
    loc = torch.zeros(3, dtype=DTYPE)
    cov = torch.eye(3, dtype=DTYPE)
    value = torch.zeros(1, dtype=DTYPE)
    with pytest.raises(ValueError, match=r"given holds index 3; expected indices in \[-3, 2\]"):
        condition(loc, cov, [3], value)
    with pytest.raises(ValueError, match=r"given has repeated dimensions: \[1, -2\]"):
        condition(loc, cov, [1, -2], torch.zeros(2, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"given is empty"):
        condition(loc, cov, [], torch.zeros(0, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"given covers all 3 dimensions"):
        condition(loc, cov, [0, 1, 2], torch.zeros(3, dtype=DTYPE))
    with pytest.raises(TypeError, match=r"given must hold ints"):
        condition(loc, cov, [0.5], value)
    with pytest.raises(ValueError, match=r"value has shape \(2,\); expected \(\.\.\., 1\)"):
        condition(loc, cov, [0], torch.zeros(2, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"cov has shape \(3, 3\); expected \(\.\.\., 2, 2\)"):
        condition(torch.zeros(2, dtype=DTYPE), cov, [0], value)
    with pytest.raises(ValueError, match=r"cov\[given, given\] is not positive definite"):
        condition(loc, torch.zeros(3, 3, dtype=DTYPE), [0], value)


def test_remaining_input_errors_name_the_argument():
    loc = torch.zeros(3, dtype=DTYPE)
    cov = torch.eye(3, dtype=DTYPE)
    with pytest.raises(TypeError, match=r"loc must be a torch.Tensor; got list"):
        product([0.0, 0.0], cov[:2, :2].unsqueeze(0))
    with pytest.raises(TypeError, match=r"cov must have a floating dtype; got torch.int64"):
        affine_transform(loc, torch.eye(3, dtype=torch.int64), cov, loc)
    with pytest.raises(TypeError, match=r"cov has dtype torch.float32; expected torch.float64 like loc"):
        condition(loc, cov.float(), [0], loc[:1])
    with pytest.raises(ValueError, match=r"loc has shape \(\); expected \(\.\.\., d\)"):
        product(torch.tensor(0.0, dtype=DTYPE), cov)
    with pytest.raises(ValueError, match=r"batch shapes do not broadcast: loc \(2,\), cov \(\), A \(3,\), b \(\)"):
        affine_transform(torch.zeros(2, 3, dtype=DTYPE), cov, torch.eye(3, dtype=DTYPE).expand(3, 3, 3), loc)
    with pytest.raises(TypeError, match=r"dim must be an int; got float"):
        product(torch.zeros(2, 3, dtype=DTYPE), cov, dim=0.0)
    with pytest.raises(TypeError, match=r"given must be a 1-D integer tensor .*; got a torch.float64 tensor"):
        condition(loc, cov, torch.tensor([0.0], dtype=DTYPE), loc[:1])
    with pytest.raises(TypeError, match=r"given must be a sequence of ints or a 1-D integer tensor; got int"):
        condition(loc, cov, 0, loc[:1])
    with pytest.raises(TypeError, match=r"value has dtype torch.float32; expected torch.float64 like loc"):
        condition(loc, cov, [0], torch.zeros(1))
    with pytest.raises(ValueError, match=r"batch shapes do not broadcast: loc \(2,\), cov \(\), value \(3,\)"):
        condition(torch.zeros(2, 3, dtype=DTYPE), cov, [0], torch.zeros(3, 1, dtype=DTYPE))


def test_one_log_density_behind_every_entry_point():
    # whitened_log_prob is the only copy; each entry point must agree with a direct evaluation
    g = torch.Generator().manual_seed(3)
    K, n, M = 3, 4, 7
    L = torch.randn(K, n, n, generator=g, dtype=torch.float64).tril() * 0.3
    L.diagonal(dim1=-2, dim2=-1).copy_(0.5 + torch.rand(K, n, generator=g, dtype=torch.float64))
    mu = torch.randn(K, n, generator=g, dtype=torch.float64)
    X = torch.randn(M, n, generator=g, dtype=torch.float64)
    cov = L @ L.mT
    direct = torch.stack([torch.distributions.MultivariateNormal(mu[k], cov[k]).log_prob(X) for k in range(K)], -1)
    from torchhsmm.gaussian import emission_log_prob, whitened_log_prob

    torch.testing.assert_close(emission_log_prob(X, mu, L), direct, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(mvn_log_prob(X[:, None], mu, L), direct, rtol=1e-12, atol=1e-12)
    cols = (X[None] - mu[:, None]).mT  # (K, n, M)
    half = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
    assert torch.equal(whitened_log_prob(cols, L, half), whitened_log_prob(cols, L))
    torch.testing.assert_close(whitened_log_prob(cols, L).mT, direct, rtol=1e-12, atol=1e-12)
