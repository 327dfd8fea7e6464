"""Tests of torchhsmm.lqt: double integrator (eq. 17), Riccati LQT (eq. 15-16) against batch least squares."""

import math

import pytest
import torch

from torchhsmm import kernels
from torchhsmm.lqt import (
    LQTGains,
    LQTSolver,
    double_integrator,
    feedback_control,
    stacked_feedback,
    lqt_batch,
    lqt_cost,
    lqt_riccati,
    lqt_rollout,
    tracking_reference,
)

DTYPE = torch.float64


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(2017)


def random_spd(generator, *shape, scale=1.0):
    d = shape[-1]
    M = torch.randn(*shape, generator=generator, dtype=DTYPE)
    return scale * (M @ M.mT / d + 0.2 * torch.eye(d, dtype=DTYPE))


def rotation(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=DTYPE)


# ------------------------------------------------------------------------------ double integrator


def test_double_integrator_is_exact_zero_order_hold(gen):
    dt, mass = 0.05, 2.0
    A, B = double_integrator(3, dt, mass=mass, dtype=DTYPE)
    assert A.shape == (6, 6) and B.shape == (6, 3) and A.dtype == DTYPE
    x = torch.randn(6, generator=gen, dtype=DTYPE)
    u = torch.randn(3, generator=gen, dtype=DTYPE)
    p, v, acc = x[:3], x[3:], u / mass
    expected = torch.cat([p + dt * v + 0.5 * dt**2 * acc, v + dt * acc])  # constant acceleration over dt
    torch.testing.assert_close(A @ x + B @ u, expected, rtol=1e-14, atol=1e-14)


def test_double_integrator_bad_input():
    with pytest.raises(ValueError, match=r"dim is 0; expected an int ≥ 1"):
        double_integrator(0, 0.01)
    with pytest.raises(ValueError, match=r"dt is -0.1; expected a finite float > 0"):
        double_integrator(2, -0.1)
    with pytest.raises(ValueError, match=r"mass is 0; expected a finite float > 0"):
        double_integrator(2, 0.1, mass=0)


# ------------------------------------------------------------------------------ Riccati == batch


def tracking_problem(gen, T=23, d=2, dt=0.1, position_only=True, batch=()):
    A, B = double_integrator(d, dt, dtype=DTYPE)
    x0 = torch.randn(*batch, 2 * d, generator=gen, dtype=DTYPE)
    if position_only:
        targets = torch.randn(*batch, T, d, generator=gen, dtype=DTYPE)
        Q = random_spd(gen, *batch, T, d, d, scale=50.0)
    else:
        targets = torch.randn(*batch, T, 2 * d, generator=gen, dtype=DTYPE)
        Q = random_spd(gen, *batch, T, 2 * d, 2 * d, scale=50.0)
    R = random_spd(gen, d, d, scale=0.1)
    return A, B, x0, targets, Q, R


@pytest.mark.parametrize("position_only", [True, False])
@pytest.mark.parametrize("block_size", [1, 2, 5, 23, None])
def test_riccati_rollout_equals_batch_least_squares(gen, position_only, block_size, kernel_backend):
    A, B, x0, targets, Q, R = tracking_problem(gen, T=23, position_only=position_only)
    gains = lqt_riccati(A, B, targets, Q, R, block_size=block_size)
    assert gains.K.shape == (23, 2, 4) and gains.k.shape == (23, 2)
    closed = lqt_rollout(A, B, gains, x0)
    oracle = lqt_batch(A, B, x0, targets, Q, R)
    torch.testing.assert_close(closed.u, oracle.u, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(closed.x, oracle.x, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(lqt_cost(closed.x, closed.u, targets, Q, R), lqt_cost(oracle.x, oracle.u, targets, Q, R))


def test_riccati_on_a_general_system_equals_batch(gen, kernel_backend):
    n, m, T = 4, 2, 17
    A = torch.randn(n, n, generator=gen, dtype=DTYPE) * 0.3 + torch.eye(n, dtype=DTYPE)
    B = torch.randn(n, m, generator=gen, dtype=DTYPE)
    targets = torch.randn(T, n, generator=gen, dtype=DTYPE)
    Q = random_spd(gen, T, n, n)
    x0 = torch.randn(n, generator=gen, dtype=DTYPE)
    for block_size in (1, 4, None):
        closed = lqt_rollout(A, B, lqt_riccati(A, B, targets, Q, 0.5, block_size=block_size), x0)
        oracle = lqt_batch(A, B, x0, targets, Q, 0.5)
        torch.testing.assert_close(closed.u, oracle.u, rtol=1e-9, atol=1e-9)


def test_riccati_with_semidefinite_and_zero_weights_equals_batch(gen, kernel_backend):
    # via-point style weights: most steps unweighted, one step weighted in a single direction
    A, B, x0, targets, Q, R = tracking_problem(gen, T=15)
    Q = torch.zeros_like(Q)
    Q[6] = torch.diag(torch.tensor([100.0, 0.0], dtype=DTYPE))
    Q[-1] = 10.0 * torch.eye(2, dtype=DTYPE)
    closed = lqt_rollout(A, B, lqt_riccati(A, B, targets, Q, R), x0)
    oracle = lqt_batch(A, B, x0, targets, Q, R)
    torch.testing.assert_close(closed.u, oracle.u, rtol=1e-9, atol=1e-9)


def test_single_step_horizon(gen, kernel_backend):
    A, B, x0, targets, Q, R = tracking_problem(gen, T=1)
    closed = lqt_rollout(A, B, lqt_riccati(A, B, targets, Q, R), x0)
    oracle = lqt_batch(A, B, x0, targets, Q, R)
    torch.testing.assert_close(closed.u, oracle.u, rtol=1e-10, atol=1e-10)


def test_batched_plans_equal_a_loop_and_broadcast(gen, kernel_backend):
    A, B, x0, targets, Q, R = tracking_problem(gen, T=12, batch=(3,))
    gains = lqt_riccati(A, B, targets, Q, R)
    for i in range(3):
        single = lqt_riccati(A, B, targets[i], Q[i], R)
        torch.testing.assert_close(gains.K[i], single.K, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(gains.k[i], single.k, rtol=1e-12, atol=1e-12)
    # one weight sequence shared by two target sequences
    shared = lqt_riccati(A, B, targets[:2].unsqueeze(1), Q[0], R)
    assert shared.K.shape == (2, 1, 12, 2, 4)
    torch.testing.assert_close(shared.K[1, 0], lqt_riccati(A, B, targets[1], Q[0], R).K, rtol=1e-12, atol=1e-12)
    closed = lqt_rollout(A, B, gains, x0)
    oracle = lqt_batch(A, B, x0, targets, Q, R)
    torch.testing.assert_close(closed.u, oracle.u, rtol=1e-9, atol=1e-9)


def test_solver_reuse_equals_functional_form(gen, kernel_backend):
    A, B, x0, targets, Q, R = tracking_problem(gen, T=20)
    solver = LQTSolver(A, B, R)
    first = solver.solve(targets, Q)
    again = solver.solve(targets + 1.0, Q, validate=False)
    reference = lqt_riccati(A, B, targets + 1.0, Q, R)
    torch.testing.assert_close(again.K, reference.K, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(again.k, reference.k, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(first.K, again.K, rtol=1e-13, atol=1e-13)  # K does not depend on the targets


@pytest.mark.parametrize("kernel", ["torch", "cpp"])
def test_long_horizon_gains_converge_to_the_scipy_dare(gen, kernel):
    """Far from the end of a long horizon with constant weights, the gains are the infinite-horizon
    LQR gain K = (R + BᵀPB)⁻¹ BᵀPA of SciPy's discrete algebraic Riccati equation (position-only Q:
    the velocity block weighted 0, detectable through the position)."""
    linalg = pytest.importorskip("scipy.linalg")
    if kernel == "cpp" and kernels.get_backend() != "cpp":
        pytest.skip("the compiled kernels could not be built on this machine")
    A, B = double_integrator(2, 0.1, dtype=DTYPE)
    Qp = random_spd(gen, 2, 2, scale=50.0)
    R = random_spd(gen, 2, 2, scale=0.1)
    T = 400
    with kernels.use_backend(kernel):
        gains = lqt_riccati(A, B, torch.zeros(T, 2, dtype=DTYPE), Qp.expand(T, 2, 2), R)
    Q_full = torch.zeros(4, 4, dtype=DTYPE)
    Q_full[:2, :2] = Qp
    P = torch.from_numpy(linalg.solve_discrete_are(A.numpy(), B.numpy(), Q_full.numpy(), R.numpy()))
    K_dare = torch.linalg.solve(R + B.mT @ P @ B, B.mT @ P @ A)
    torch.testing.assert_close(gains.K[:50], K_dare.expand(50, 2, 4), rtol=1e-9, atol=1e-9 * float(K_dare.abs().max()))
    torch.testing.assert_close(gains.k, torch.zeros(T, 2, dtype=DTYPE), rtol=0, atol=1e-9)  # zero targets


def _compiled_or_skip():
    if kernels.get_backend() != "cpp":
        pytest.skip("the compiled kernels could not be built on this machine")


@pytest.mark.parametrize("case", ["position", "full", "singular", "batch", "general"])
def test_compiled_riccati_equals_the_torch_recursion(gen, case):
    """kernels.riccati_sweep (the compiled one-step recursion) against LQTSolver's torch recursion,
    one-step and blocked, to 1e-12 of the largest gain in float64 (same weights, shift and order)."""
    _compiled_or_skip()
    if case == "general":
        n, m, T = 4, 2, 17
        A = torch.randn(n, n, generator=gen, dtype=DTYPE) * 0.3 + torch.eye(n, dtype=DTYPE)
        B = torch.randn(n, m, generator=gen, dtype=DTYPE)
        targets, Q, R = torch.randn(T, n, generator=gen, dtype=DTYPE), random_spd(gen, T, n, n), 0.5
    else:
        A, B, _, targets, Q, R = tracking_problem(gen, T=37, d=3, position_only=case != "full",
                                                  batch=(2, 3) if case == "batch" else ())
        if case == "singular":  # steps weighted in one direction only and unweighted ones: the eigh factor
            Q = Q.clone()
            Q[5] = torch.diag(torch.tensor([100.0, 0.0, 0.0], dtype=DTYPE))
            Q[10:20] = 0.0
    with kernels.use_backend("cpp"):
        compiled = LQTSolver(A, B, R).solve(targets, Q)
    with kernels.use_backend("torch"):
        for block_size in (1, None):
            reference = LQTSolver(A, B, R, block_size=block_size).solve(targets, Q)
            for got, want in ((compiled.K, reference.K), (compiled.k, reference.k)):
                torch.testing.assert_close(got, want, rtol=0, atol=1e-12 * float(want.abs().max()))


def test_compiled_riccati_float32_equals_the_torch_recursion(gen):
    _compiled_or_skip()
    A, B, _, targets, Q, R = tracking_problem(gen, T=30, d=3)
    A, B, targets, Q, R = (x.float() for x in (A, B, targets, Q, R))
    with kernels.use_backend("cpp"):
        compiled = LQTSolver(A, B, R).solve(targets, Q)
    with kernels.use_backend("torch"):
        reference = LQTSolver(A, B, R, block_size=1).solve(targets, Q)
    assert compiled.K.dtype == torch.float32
    tol = 100 * torch.finfo(torch.float32).eps
    for got, want in ((compiled.K, reference.K), (compiled.k, reference.k)):
        torch.testing.assert_close(got, want, rtol=0, atol=tol * float(want.abs().max()))


def test_lost_positive_definiteness_is_reported_on_both_backends(gen, kernel_backend):
    A, B, _, targets, Q, R = tracking_problem(gen, T=8)
    solver = LQTSolver(A, B, -R, validate=False)  # a negative control weight: no Hessian is positive definite
    with pytest.raises(ValueError, match=r"lost positive definiteness"):
        solver.solve(targets, Q)


def _scalar_lqr_by_hand(a, b, r, q, x_hat):
    """Backward Riccati recursion of eq. 15 for x_{t+1} = a x_t + b u_t written out in scalars.

    V_t(x) = s_t x² − 2 v_t x + const; minimising r u² + V_{t+1}(a x + b u) gives
    u_t = −K_t x + k_t with K_t = s a b / (r + s b²), k_t = b v / (r + s b²); then
    s_t = q_t + a² s r / (r + s b²), v_t = q_t x̂_t + a v r / (r + s b²) (q_t, x̂_t: weight and
    target of x_t; the plan's row i is x_{i+1})."""
    T = len(q)
    s, v = q[-1], q[-1] * x_hat[-1]
    K, k = [0.0] * T, [0.0] * T
    for i in range(T - 1, -1, -1):
        denominator = r + s * b * b
        K[i], k[i] = s * a * b / denominator, b * v / denominator
        if i > 0:
            s, v = q[i - 1] + a * a * s * r / denominator, q[i - 1] * x_hat[i - 1] + a * v * r / denominator
    return K, k


@pytest.mark.parametrize("r", [0.05, 1.0, 20.0])
def test_scalar_R_gains_match_a_hand_written_1d_riccati(r, kernel_backend):
    """Independent of lqt._control_weight: a 1-D LQR in plain floats, and the cost computed by hand."""
    a, b, T = 1.1, 0.4, 7
    q = [0.5, 2.0, 0.0, 1.0, 3.0, 0.7, 4.0]
    x_hat = [1.0, -0.5, 2.0, 0.3, 0.8, -1.2, 0.6]
    K_ref, k_ref = _scalar_lqr_by_hand(a, b, r, q, x_hat)
    A = torch.tensor([[a]], dtype=DTYPE)
    B = torch.tensor([[b]], dtype=DTYPE)
    targets = torch.tensor(x_hat, dtype=DTYPE)[:, None]
    Q = torch.tensor(q, dtype=DTYPE)[:, None, None]
    for block_size in (1, 3):
        gains = lqt_riccati(A, B, targets, Q, r, block_size=block_size)
        torch.testing.assert_close(gains.K[:, 0, 0], torch.tensor(K_ref, dtype=DTYPE), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(gains.k[:, 0], torch.tensor(k_ref, dtype=DTYPE), rtol=1e-10, atol=1e-12)
    # the same R on a decoupled 2-D system: R means r·I, not anything else
    gains2 = lqt_riccati(a * torch.eye(2, dtype=DTYPE), b * torch.eye(2, dtype=DTYPE),
                         targets.expand(T, 2), Q * torch.eye(2, dtype=DTYPE), r)
    torch.testing.assert_close(gains2.K, torch.tensor(K_ref, dtype=DTYPE)[:, None, None] * torch.eye(2, dtype=DTYPE),
                               rtol=1e-10, atol=1e-12)
    # the closed-loop cost, summed by hand, is the optimum: perturbing any control raises it
    x0 = 0.4

    def cost(us):
        x, total = x0, 0.0
        for i, u in enumerate(us):
            x = a * x + b * u
            total += q[i] * (x_hat[i] - x) ** 2 + r * u * u
        return total

    us, x = [], x0
    for i in range(T):
        u = k_ref[i] - K_ref[i] * x
        us.append(u)
        x = a * x + b * u
    rollout = lqt_rollout(A, B, gains, torch.tensor([x0], dtype=DTYPE))
    torch.testing.assert_close(rollout.u[:, 0], torch.tensor(us, dtype=DTYPE), rtol=1e-10, atol=1e-12)
    best = cost(us)
    for i in range(T):
        for step in (-1e-3, 1e-3):
            assert cost([u + step * (j == i) for j, u in enumerate(us)]) > best


# ------------------------------------------------------------------------------ weights and eq. 16


def test_velocity_block_is_weighted_zero_not_omitted(gen, kernel_backend):
    A, B, x0, targets, Q, R = tracking_problem(gen, T=18)
    position_only = lqt_riccati(A, B, targets, Q, R)
    Q_full = torch.zeros(18, 4, 4, dtype=DTYPE)
    Q_full[:, :2, :2] = Q
    velocity_targets = torch.randn(18, 2, generator=gen, dtype=DTYPE)
    full = lqt_riccati(A, B, torch.cat([targets, velocity_targets], -1), Q_full, R)
    torch.testing.assert_close(position_only.K, full.K, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(position_only.k, full.k, rtol=1e-12, atol=1e-12)  # velocity targets unused
    # the velocity stays in the state: position tracking still produces damping
    assert position_only.K_V.abs().amax() > 0.1 * position_only.K_P.abs().amax()


def test_minimal_intervention_lower_stiffness_in_the_uncertain_direction():
    d, T = 2, 60
    A, B = double_integrator(d, 0.02, dtype=DTYPE)
    rot = rotation(0.6)
    variances = torch.tensor([1e-4, 1e-1], dtype=DTYPE)  # precise along rot[:, 0], loose along rot[:, 1]
    Sigma = rot @ torch.diag(variances) @ rot.mT
    precision = torch.linalg.solve(Sigma, torch.eye(d, dtype=DTYPE)).expand(T, d, d)
    gains = lqt_riccati(A, B, torch.zeros(T, d, dtype=DTYPE), precision, 1e-3)
    for K in (gains.K_P, gains.K_V):
        local = rot.mT @ K @ rot  # gains in the eigenbasis of Σ̂
        torch.testing.assert_close(local[..., 0, 1], torch.zeros(T, dtype=DTYPE), rtol=0, atol=1e-8 * K.abs().max())
        torch.testing.assert_close(local[..., 1, 0], torch.zeros(T, dtype=DTYPE), rtol=0, atol=1e-8 * K.abs().max())
        assert bool((local[..., 0, 0] > 2.0 * local[..., 1, 1]).all())
        assert bool((local[..., 1, 1] > 0).all())


def test_static_target_is_reached_and_held():
    d, T = 3, 400
    A, B = double_integrator(d, 0.01, dtype=DTYPE)
    goal = torch.tensor([0.4, -0.2, 0.7], dtype=DTYPE)
    gains = lqt_riccati(A, B, goal.expand(T, d), 1e4 * torch.eye(d, dtype=DTYPE).expand(T, d, d), 1e-2)
    run = lqt_rollout(A, B, gains, torch.zeros(2 * d, dtype=DTYPE))
    settled = run.x[200:]
    assert (settled[:, :d] - goal).abs().max() < 1e-3
    assert settled[:, d:].abs().max() < 1e-2
    assert (run.x[0, :d] - goal).abs().max() > 0.5  # it did have to move


def test_eq16_reference_reproduces_the_affine_law(gen, kernel_backend):
    A, B, x0, targets, Q, R = tracking_problem(gen, T=10)
    gains = lqt_riccati(A, B, targets, Q, R)
    reference = tracking_reference(gains, targets)
    assert reference.shape == (10, 4)
    torch.testing.assert_close(reference[:, :2], targets, rtol=0, atol=0)
    x = torch.randn(10, 4, generator=gen, dtype=DTYPE)
    u16 = feedback_control(gains.K_P, gains.K_V, reference, x)
    u_affine = gains.k - (gains.K @ x.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(u16, u_affine, rtol=1e-10, atol=1e-10)
    assert torch.equal(tracking_reference(gains, targets, validate=False), reference)  # the checks only skipped


def test_feedback_control_is_eq16(gen):
    K_P = torch.randn(3, 3, generator=gen, dtype=DTYPE)
    K_V = torch.randn(3, 3, generator=gen, dtype=DTYPE)
    ref = torch.randn(6, generator=gen, dtype=DTYPE)
    x = torch.randn(6, generator=gen, dtype=DTYPE)
    expected = K_P @ (ref[:3] - x[:3]) + K_V @ (ref[3:] - x[3:])
    torch.testing.assert_close(feedback_control(K_P, K_V, ref, x), expected, rtol=1e-14, atol=1e-14)


# ------------------------------------------------------------------------------ bad input


def test_bad_input_errors_name_the_argument(gen):
    A, B, x0, targets, Q, R = tracking_problem(gen, T=5)
    with pytest.raises(ValueError, match=r"horizon T = 0; expected T ≥ 1"):
        lqt_riccati(A, B, targets[:0], Q[:0], R)
    with pytest.raises(ValueError, match=r"Q has 4 time steps \(shape \(4, 2, 2\)\); expected T = 5"):
        lqt_riccati(A, B, targets, Q[:4], R)
    with pytest.raises(ValueError, match=r"Q has shape \(5, 3, 3\); expected \(\.\.\., T, 4, 4\) or a position"):
        lqt_riccati(A, B, targets, torch.eye(3, dtype=DTYPE).expand(5, 3, 3), R)
    with pytest.raises(ValueError, match=r"targets has shape \(5, 3\); expected \(\.\.\., T, 4 or 2\)"):
        lqt_riccati(A, B, torch.zeros(5, 3, dtype=DTYPE), Q, R)
    with pytest.raises(ValueError, match=r"targets has shape \(5, 2\); expected \(\.\.\., T, 4\) with Q"):
        lqt_riccati(A, B, targets, torch.eye(4, dtype=DTYPE).expand(5, 4, 4), R)
    with pytest.raises(ValueError, match=r"R is not positive definite"):
        lqt_riccati(A, B, targets, Q, torch.diag(torch.tensor([1.0, -1.0], dtype=DTYPE)))
    with pytest.raises(ValueError, match=r"R is -1.0; expected a float > 0"):
        lqt_riccati(A, B, targets, Q, -1.0)
    with pytest.raises(ValueError, match=r"R has shape \(3, 3\); expected \(2, 2\)"):
        lqt_riccati(A, B, targets, Q, torch.eye(3, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"Q is not symmetric"):
        lqt_riccati(A, B, targets, Q + torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=DTYPE), R)
    with pytest.raises(ValueError, match=r"Q is not positive semi-definite"):
        lqt_riccati(A, B, targets, -Q, R)
    with pytest.raises(ValueError, match=r"A has shape \(4, 3\); expected a square"):
        lqt_riccati(A[:, :3], B, targets, Q, R)
    with pytest.raises(ValueError, match=r"B has shape \(3, 2\); expected \(4, m\)"):
        lqt_riccati(A, B[:3], targets, Q, R)
    with pytest.raises(TypeError, match=r"targets has dtype torch.float32; expected torch.float64"):
        lqt_riccati(A, B, targets.float(), Q, R)
    bad = targets.clone()
    bad[2, 1] = float("inf")
    with pytest.raises(ValueError, match=r"targets contains NaN or inf"):
        lqt_riccati(A, B, bad, Q, R)
    with pytest.raises(ValueError, match=r"block_size is 0; expected None or an int ≥ 1"):
        lqt_riccati(A, B, targets, Q, R, block_size=0)
    with pytest.raises(ValueError, match=r"x0 has shape \(2,\); expected \(\.\.\., 4\)"):
        lqt_batch(A, B, x0[:2], targets, Q, R)
    with pytest.raises(ValueError, match=r"gains have K \(5, 2, 3\)"):
        lqt_rollout(A, B, LQTGains(torch.zeros(5, 2, 3, dtype=DTYPE), torch.zeros(5, 2, dtype=DTYPE)), x0)
    with pytest.raises(ValueError, match=r"reference has shape \(3,\); expected \(\.\.\., 4\)"):
        feedback_control(torch.eye(2, dtype=DTYPE), torch.eye(2, dtype=DTYPE), torch.zeros(3, dtype=DTYPE), x0)


def test_remaining_input_errors_name_the_argument(gen):
    A, B, x0, targets, Q, R = tracking_problem(gen, T=5)
    with pytest.raises(TypeError, match=r"A must be a torch.Tensor; got list"):
        lqt_riccati([[1.0]], B, targets, Q, R)
    with pytest.raises(TypeError, match=r"Q must have a floating dtype; got torch.int64"):
        lqt_riccati(A, B, targets, torch.ones(5, 2, 2, dtype=torch.int64), R)
    with pytest.raises(ValueError, match=r"R is not symmetric"):
        lqt_riccati(A, B, targets, Q, torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=DTYPE))
    with pytest.raises(ValueError, match=r"targets has shape \(5,\); expected \(\.\.\., T, 4\) or \(\.\.\., T, 2\)"):
        lqt_riccati(A, B, targets[:, 0], Q, R)
    with pytest.raises(ValueError, match=r"targets batch shape \(2,\) does not broadcast with Q batch shape \(3,\)"):
        lqt_riccati(A, B, targets.expand(2, 5, 2), Q.expand(3, 5, 2, 2), R)
    run = lqt_rollout(A, B, lqt_riccati(A, B, targets, Q, R), x0)
    with pytest.raises(ValueError, match=r"x has shape \(6, 4\) and u \(4, 2\); expected \(\.\.\., T\+1, n\)"):
        lqt_cost(run.x, run.u[:4], targets, Q, R)
    with pytest.raises(ValueError, match=r"Q has 4 time steps \(shape \(4, 2, 2\)\); expected T = 5"):
        lqt_cost(run.x, run.u, targets, Q[:4], R)
    with pytest.raises(TypeError, match=r"u has dtype torch.float32; expected torch.float64 like x"):
        lqt_cost(run.x, run.u.float(), targets, Q, R)
    with pytest.raises(ValueError, match=r"targets has 4 time steps; expected T = 5 like u"):
        lqt_cost(run.x, run.u, targets[:4], Q[:4], R)
    gains = lqt_riccati(A, B, targets, Q, R)
    with pytest.raises(ValueError, match=r"target_position has shape \(4, 2\); expected \(\.\.\., 5, 2\)"):
        tracking_reference(gains, targets[:4])
    with pytest.raises(TypeError, match=r"target_position has dtype torch.float32; expected torch.float64 like gains"):
        tracking_reference(gains, targets.float())
    wide = LQTGains(torch.zeros(5, 1, 4, dtype=DTYPE), torch.zeros(5, 1, dtype=DTYPE))
    with pytest.raises(ValueError, match=r"gains have K of shape \(5, 1, 4\); expected \(\.\.\., T, d, 2d\)"):
        tracking_reference(wide, targets[..., :2])
    with pytest.raises(ValueError, match=r"gains.K_V is singular at some step"):
        tracking_reference(LQTGains(torch.zeros(5, 2, 4, dtype=DTYPE), torch.zeros(5, 2, dtype=DTYPE)), targets)
    with pytest.raises(ValueError, match=r"gains.K_V is singular at some step"):  # also unvalidated
        tracking_reference(LQTGains(torch.zeros(5, 2, 4, dtype=DTYPE), torch.zeros(5, 2, dtype=DTYPE)), targets,
                           validate=False)
    with pytest.raises(TypeError, match=r"x must be a torch.Tensor; got list"):
        feedback_control(gains.K_P[0], gains.K_V[0], x0, [0.0] * 4)
    with pytest.raises(ValueError, match=r"K_V has shape \(2, 1\); expected \(\.\.\., 2, 2\) like K_P"):
        feedback_control(gains.K_P[0], gains.K_V[0][:, :1], x0, x0)


def test_stacked_feedback_is_feedback_control_and_broadcasts(gen):
    K_P = torch.randn(4, 3, 3, generator=gen, dtype=DTYPE)
    K_V = torch.randn(3, 3, generator=gen, dtype=DTYPE)  # shared by the batch of four
    ref = torch.randn(4, 6, generator=gen, dtype=DTYPE)
    x = torch.randn(6, generator=gen, dtype=DTYPE)
    expected = (K_P @ (ref[:, :3] - x[:3]).unsqueeze(-1)).squeeze(-1) + (K_V @ (ref[:, 3:] - x[3:]).T).T
    torch.testing.assert_close(feedback_control(K_P, K_V, ref, x), expected, rtol=1e-13, atol=1e-13)
    gain = torch.cat([K_P[0], K_V], -1)
    torch.testing.assert_close(stacked_feedback(gain, ref[0], x), expected[0], rtol=1e-13, atol=1e-13)
