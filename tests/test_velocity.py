"""Velocity observations: [position, velocity] frame blocks (paper Fig. 13-17, eq. 19 σ_P / σ_v)."""

import math
import warnings

import pytest
import torch

from experiments.tasks.dressing import synthetic_dressing
from torchhsmm.frames import frame_gaussians_to_world
from torchhsmm.phase import fit_phase, gmr
from torchhsmm.policy import PointMass, ReplanningPolicy, rollout
from torchhsmm.sensorimotor import SensorimotorHSMM

F64 = torch.float64


def rotation(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=F64)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(7)


@pytest.fixture(scope="module")
def fitted():
    """A small velocity model (K = 5) fitted on 3 dressing + 2 waiting demos, with its PhaseModel."""
    data = synthetic_dressing(3, 2, generator=torch.Generator().manual_seed(0))
    model = SensorimotorHSMM(5, 2, 2, 2, 300, velocity=True)
    ys = model.demo_observations(data.demos)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="durations of states", category=RuntimeWarning)
        model.fit(ys, reg=model.regularisation(0.01, 0.02, velocity=0.05), n_restarts=2, max_iter=20,
                  generator=torch.Generator().manual_seed(0), verbose=False)
    return data, model, fit_phase(model, ys)


def test_velocities_are_rotated_and_not_translated(gen):
    model = SensorimotorHSMM(3, 2, 2, 0, 50, velocity=True)
    T, dt = 12, 0.01
    x = torch.randn(T, 2, generator=gen, dtype=F64).cumsum(0) * 0.01
    A = torch.stack([rotation(0.3) * 2.0, rotation(-1.1)])
    b = torch.randn(2, 2, generator=gen, dtype=F64)
    y = model.observations(x, None, A, b, dt=dt)
    assert y.shape == (T, 8)
    v = torch.gradient(x, spacing=dt, dim=0)[0]
    for j in range(2):
        pos, vel = y[:, 4 * j: 4 * j + 2], y[:, 4 * j + 2: 4 * j + 4]
        torch.testing.assert_close(pos, torch.linalg.solve(A[j], (x - b[j]).mT).mT)
        torch.testing.assert_close(vel, torch.linalg.solve(A[j], v.mT).mT)
    # translating the frames and the data together leaves every block unchanged; the velocity block
    # does not see a translation of the frames alone
    t = torch.tensor([0.4, -0.7], dtype=F64)
    torch.testing.assert_close(model.observations(x + t, None, A, b + t, dt=dt), y)
    moved = model.observations(x, None, A, b + t, dt=dt)
    torch.testing.assert_close(moved[:, 2:4], y[:, 2:4])
    assert not torch.allclose(moved[:, :2], y[:, :2])
    # given velocities are used as they are
    torch.testing.assert_close(model.observations(x, None, A, b, v=v), y)


def test_sigma_p_and_sigma_v_land_on_their_diagonal_entries(gen):
    """One state: its covariance is the data covariance (block per frame) + diag(σ²) of eq. 19."""
    model = SensorimotorHSMM(1, 1, 2, 1, 100, velocity=True)
    x = torch.randn(40, 2, generator=gen, dtype=F64).cumsum(0) * 0.02
    s = torch.randn(40, 1, generator=gen, dtype=F64)
    A, b = torch.eye(2, dtype=F64)[None], torch.zeros(1, 2, dtype=F64)
    y = model.observations(x, s, A, b, dt=0.01)
    reg = model.regularisation(0.01, 0.3, velocity=0.05)
    torch.testing.assert_close(reg, torch.tensor([0.01, 0.01, 0.05, 0.05, 0.3], dtype=F64))
    model.fit([y], reg=reg, n_restarts=1, max_iter=2, verbose=False, generator=torch.Generator().manual_seed(0))
    cov = model.covariances[0]
    empirical = torch.cov(y.mT, correction=0)
    block = torch.zeros(5, 5, dtype=torch.bool)
    block[:4, :4] = block[4, 4] = True  # position and velocity share the frame block
    torch.testing.assert_close(cov, empirical * block + torch.diag(reg ** 2))
    # the phase model: σ_P on the positions, σ_v on the velocities, reg_phase on φ
    phase = fit_phase(model, [y], reg=0.02, reg_phase=0.1, reg_velocity=0.07)
    phi = torch.linspace(-1, 1, 40, dtype=F64)
    data = torch.cat([phi[:, None], y[:, :4]], -1)
    expected = torch.cov(data.mT, correction=0) + torch.diag(torch.tensor([0.1, 0.02, 0.02, 0.07, 0.07], dtype=F64) ** 2)
    torch.testing.assert_close(phase.cov[0, 0], expected)


@pytest.mark.parametrize("observe", ["sensory", "sensorimotor"])
def test_common_rigid_transform_moves_the_velocity_reproduction_rigidly(fitted, observe):
    """x → R x + t for frames, robot and sensing (see tests/test_policy.py for why it is exact).

    With velocity blocks the frame observations [A_j⁻¹ (x − b_j), A_j⁻¹ v] are invariant too, the
    world targets become [R x̂^P + t, R x̂^V] and the full-state precision blockdiag(R, R) Λ (…)ᵀ.
    The sensory block is a world quantity, so the sensing is held fixed in the filter by using a
    model whose sensory Gaussians are moved with it.
    """
    data, model, phase = fitted
    demo = data.demos.demo(1)  # demo 1: this fit reproduces it with motion (demos 0 and 2 wait at the start)
    R, t = rotation(0.7), torch.tensor([0.3, -0.2], dtype=F64)
    moved = SensorimotorHSMM(model.n_states, 2, 2, 2, model.max_duration, velocity=True)
    moved.load_state_dict(model.state_dict())
    sens = torch.tensor(model.sensory_dims)
    cov = moved.covariances
    cov[:, sens[:, None], sens[None, :]] = R @ cov[:, sens[:, None], sens[None, :]] @ R.mT
    moved.means[:, sens] = moved.means[:, sens] @ R.mT + t
    moved.scale_tril.copy_(torch.linalg.cholesky(cov))
    v0 = torch.tensor([0.05, -0.02], dtype=F64)
    ticks = 300
    # the hand moves as in the demo (held at its start, the model learned to wait: an end state)
    hand = lambda time: demo.s[min(int(round(time / 0.01)), demo.s.shape[0] - 1)]  # noqa: E731
    ref = rollout(ReplanningPolicy(model, phase, observe=observe), PointMass(demo.x[0], v0), ticks,
                  hand, lambda _: (demo.A, demo.b))
    out = rollout(ReplanningPolicy(moved, phase, observe=observe), PointMass(R @ demo.x[0] + t, R @ v0), ticks,
                  lambda time: R @ hand(time) + t, lambda _: (R @ demo.A, demo.b @ R.mT + t))
    assert torch.equal(out.states, ref.states)
    torch.testing.assert_close(out.filtered, ref.filtered, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.x, ref.x @ R.mT + t, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.targets[..., :2], ref.targets[..., :2] @ R.mT + t, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.targets[..., 2:], ref.targets[..., 2:] @ R.mT, rtol=0, atol=1e-9)
    assert float((ref.x - ref.x[0]).norm(dim=-1).max()) > 0.02  # a non-trivial reproduction


def test_plan_tracks_full_state_targets_from_the_product_of_frames(fitted):
    """Step 3-4 with velocity: targets and Q are the full-state product of the frames' GMR outputs."""
    data, model, phase = fitted
    demo = data.demos.demo(1)
    policy = ReplanningPolicy(model, phase, observe="sensorimotor")
    x, v = demo.x[0], torch.zeros(2, dtype=F64)
    plan = policy.replan(x, v, demo.s[0], demo.A, demo.b)
    loc, cov = gmr(phase, plan.states, plan.phi)
    world = frame_gaussians_to_world(loc, cov, demo.A, demo.b)
    assert plan.target.shape == (policy.horizon, 4)
    torch.testing.assert_close(plan.target, world.loc, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(plan.target_cov, world.cov, rtol=1e-9, atol=1e-12)
    gains = policy.solver.solve(world.loc, world.precision)
    torch.testing.assert_close(plan.K_P, gains.K_P, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(plan.K_V, gains.K_V, rtol=1e-8, atol=1e-8)


def test_velocity_bad_input():
    model = SensorimotorHSMM(2, 1, 2, 0, 20, velocity=True)
    A, b = torch.eye(2, dtype=F64)[None], torch.zeros(1, 2, dtype=F64)
    with pytest.raises(ValueError, match="velocity=True needs at least 2"):
        model.observations(torch.zeros(1, 2, dtype=F64), None, A, b, dt=0.01)
    with pytest.raises(ValueError, match="dt must be a positive float"):
        model.observations(torch.zeros(5, 2, dtype=F64), None, A, b)
    with pytest.raises(ValueError, match="v has shape"):
        model.observations(torch.zeros(5, 2, dtype=F64), None, A, b, v=torch.zeros(4, 2, dtype=F64))
    with pytest.raises(ValueError, match="velocity .σ_v of eq. 19"):
        model.regularisation(0.01)
    with pytest.raises(ValueError, match="no velocity blocks"):
        SensorimotorHSMM(2, 1, 2, 0, 20).regularisation(0.01, velocity=0.05)
    with pytest.raises(TypeError, match="velocity must be a bool"):
        SensorimotorHSMM(2, 1, 2, 0, 20, velocity="yes")
    with pytest.raises(ValueError, match=r"reg as a tensor must hold one σ per dimension"):
        model.fit([torch.zeros(10, 4, dtype=F64)], reg=torch.ones(3, dtype=F64), verbose=False, generator=torch.Generator().manual_seed(0))
