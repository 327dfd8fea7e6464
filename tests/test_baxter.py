"""robots.baxter against Pinocchio (the oracle), plus identities of rigid-body dynamics."""

import math

import numpy as np
import pytest
import torch

pytest.importorskip("pytorch_kinematics")
pin = pytest.importorskip("pinocchio")

from robots.baxter import Baxter, Dynamics, EEState, Pose, SaturatedTorque, saturate  # noqa: E402

F64 = torch.float64
TOL = 1e-9
N_CONFIGS = 100


def random_configurations(robot, n, seed):
    gen = torch.Generator().manual_seed(seed)
    return robot.lower + (robot.upper - robot.lower) * torch.rand(n, 7, generator=gen, dtype=F64)


@pytest.fixture(scope="module", params=["right", "left"])
def robot(request):
    return Baxter(request.param)


@pytest.fixture(scope="module")
def oracle(robot):
    """Pinocchio on the full URDF, reduced to the arm's 7 joints (the rest locked at the
    neutral configuration, gripper fingers at zero), at 100 random configurations."""
    full = pin.buildModelFromUrdf(str(robot.urdf_path))
    locked = [full.getJointId(name) for name in full.names[1:] if name not in robot.joint_names]
    model = pin.buildReducedModel(full, locked, pin.neutral(full))
    data = model.createData()
    frame = model.getFrameId(robot.ee_link)
    q = random_configurations(robot, N_CONFIGS, seed=0)
    qd = torch.randn(N_CONFIGS, 7, generator=torch.Generator().manual_seed(1), dtype=F64)
    out = {k: [] for k in ("position", "rotation", "jacobian", "gravity", "mass", "coriolis")}
    for qi, qdi in zip(q.numpy(), qd.numpy()):
        pin.forwardKinematics(model, data, qi)
        pin.updateFramePlacements(model, data)
        out["position"].append(data.oMf[frame].translation.copy())
        out["rotation"].append(data.oMf[frame].rotation.copy())
        out["jacobian"].append(
            pin.computeFrameJacobian(model, data, qi, frame, pin.LOCAL_WORLD_ALIGNED).copy())
        gravity = pin.computeGeneralizedGravity(model, data, qi).copy()
        out["gravity"].append(gravity)
        mass = pin.crba(model, data, qi).copy()
        out["mass"].append(np.triu(mass) + np.triu(mass, 1).T)  # crba fills the upper triangle
        out["coriolis"].append(pin.nonLinearEffects(model, data, qi, qdi) - gravity)
    ref = {k: torch.tensor(np.array(v)) for k, v in out.items()}
    return {"model": model, "q": q, "qd": qd, **ref}


# ------------------------------------------------------------------ URDF data


def test_joint_names_and_limits_come_from_the_urdf(robot, oracle):
    model = oracle["model"]
    assert robot.joint_names == tuple(model.names[1:])
    torch.testing.assert_close(robot.lower, torch.tensor(model.lowerPositionLimit), rtol=0, atol=0)
    torch.testing.assert_close(robot.upper, torch.tensor(model.upperPositionLimit), rtol=0, atol=0)
    assert robot.ee_link == f"{robot.arm}_gripper"


def test_effort_limits_come_from_the_urdf(robot, oracle):
    # Pinocchio reads <limit effort=...> itself; the arm's limits, not numbers typed in here
    torch.testing.assert_close(robot.effort_limit, torch.tensor(oracle["model"].effortLimit),
                               rtol=0, atol=0)
    torch.testing.assert_close(robot.velocity_limit, torch.tensor(oracle["model"].velocityLimit),
                               rtol=0, atol=0)
    assert robot.effort_limit.dtype == robot.dtype and bool((robot.effort_limit > 0).all())


def test_masses_include_every_link_of_the_arm_subtree(robot, oracle):
    model = oracle["model"]
    pin_masses = torch.tensor([model.inertias[i].mass for i in range(1, 8)], dtype=F64)
    torch.testing.assert_close(robot.masses, pin_masses, rtol=0, atol=1e-12)
    # the wrist body carries the hand, the gripper base and its fingers besides the wrist
    links = robot.body_links[-1]
    prefix = robot.arm[0]
    for name in (f"{robot.arm}_wrist", f"{robot.arm}_hand_link", f"{robot.arm}_gripper_base_link",
                 f"{prefix}_gripper_l_finger", f"{prefix}_gripper_r_finger_tip", robot.ee_link):
        assert name in links
    assert robot.masses[-1] > 0.35093 + 0.19125 + 0.3  # wrist + hand + gripper base (URDF)
    assert set(robot.locked_joints) == {f"{prefix}_gripper_l_finger_joint",
                                        f"{prefix}_gripper_r_finger_joint"}


# ------------------------------------------------------------------ against Pinocchio


def test_fk_matches_pinocchio(robot, oracle):
    pose = robot.fk(oracle["q"])
    assert isinstance(pose, Pose)
    torch.testing.assert_close(pose.position, oracle["position"], rtol=0, atol=TOL)
    torch.testing.assert_close(pose.rotation, oracle["rotation"], rtol=0, atol=TOL)
    # the fast path (own chain) gives the same position
    state = robot.ee_state(oracle["q"], oracle["qd"])
    assert isinstance(state, EEState)
    torch.testing.assert_close(state.position, oracle["position"], rtol=0, atol=TOL)


def test_jacobian_matches_pinocchio(robot, oracle):
    jac = robot.jacobian(oracle["q"])
    assert jac.shape == (N_CONFIGS, 6, 7)
    torch.testing.assert_close(jac, oracle["jacobian"], rtol=0, atol=TOL)
    state = robot.ee_state(oracle["q"], oracle["qd"])
    expected = (oracle["jacobian"][:, :3] @ oracle["qd"][..., None])[..., 0]
    torch.testing.assert_close(state.velocity, expected, rtol=0, atol=TOL)


def test_gravity_matches_pinocchio(robot, oracle):
    torch.testing.assert_close(robot.gravity(oracle["q"]), oracle["gravity"], rtol=0, atol=TOL)


def test_mass_matrix_matches_pinocchio(robot, oracle):
    mass = robot.mass_matrix(oracle["q"])
    torch.testing.assert_close(mass, oracle["mass"], rtol=0, atol=TOL)
    assert bool((torch.linalg.eigvalsh(mass) > 0).all())


def test_coriolis_matches_pinocchio(robot, oracle):
    torch.testing.assert_close(robot.coriolis(oracle["q"], oracle["qd"]), oracle["coriolis"],
                               rtol=0, atol=TOL)


def test_dynamics_bundles_the_same_terms(robot, oracle):
    q, qd = oracle["q"][:10], oracle["qd"][:10]
    dyn = robot.dynamics(q, qd)
    assert isinstance(dyn, Dynamics)
    torch.testing.assert_close(dyn.mass_matrix, oracle["mass"][:10], rtol=0, atol=TOL)
    torch.testing.assert_close(dyn.coriolis, oracle["coriolis"][:10], rtol=0, atol=TOL)
    torch.testing.assert_close(dyn.gravity, oracle["gravity"][:10], rtol=0, atol=TOL)
    torch.testing.assert_close(dyn.position_jacobian, oracle["jacobian"][:10, :3], rtol=0, atol=TOL)


# ------------------------------------------------------------------ identities


def test_batch_dims_broadcast_like_a_loop(robot):
    q = random_configurations(robot, 6, seed=3).reshape(2, 3, 7)
    mass = robot.mass_matrix(q)
    assert mass.shape == (2, 3, 7, 7)
    assert robot.fk(q).rotation.shape == (2, 3, 3, 3)
    assert robot.jacobian(q).shape == (2, 3, 6, 7)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(mass[i, j], robot.mass_matrix(q[i, j]), rtol=0, atol=1e-13)
            torch.testing.assert_close(robot.gravity(q)[i, j], robot.gravity(q[i, j]),
                                       rtol=0, atol=1e-13)
    # one velocity broadcast against a batch of configurations
    qd = torch.linspace(-1, 1, 7, dtype=F64)
    torch.testing.assert_close(robot.coriolis(q, qd)[1, 2], robot.coriolis(q[1, 2], qd),
                               rtol=0, atol=1e-13)


def test_gravity_is_the_gradient_of_the_potential_energy(robot):
    q = random_configurations(robot, 5, seed=4).requires_grad_(True)
    (grad,) = torch.autograd.grad(robot.potential_energy(q).sum(), q)
    torch.testing.assert_close(robot.gravity(q.detach()), grad, rtol=0, atol=1e-12)


def test_coriolis_is_quadratic_and_passive(robot):
    q = random_configurations(robot, 5, seed=5)
    qd = torch.randn(5, 7, generator=torch.Generator().manual_seed(6), dtype=F64)
    assert robot.coriolis(q, torch.zeros_like(qd)).abs().max() == 0
    torch.testing.assert_close(robot.coriolis(q, 3 * qd), 9 * robot.coriolis(q, qd),
                               rtol=1e-12, atol=1e-12)
    # passivity: qdᵀ (Ṁ qd − 2 C(q, qd) qd) = 0, Ṁ by central differences along qd
    eps = 1e-6
    mass_dot = (robot.mass_matrix(q + eps * qd) - robot.mass_matrix(q - eps * qd)) / (2 * eps)
    lhs = (qd[..., None, :] @ mass_dot @ qd[..., :, None])[..., 0, 0]
    rhs = 2 * (qd * robot.coriolis(q, qd)).sum(-1)
    torch.testing.assert_close(lhs, rhs, rtol=1e-7, atol=1e-7)


# ------------------------------------------------------------------ torque law (eq. 18)


def _task_force(jac, tau_minus_gravity):
    """J^{T†} τ = (J Jᵀ)⁻¹ J τ: the end-effector force (wrench) that a torque exerts."""
    return torch.linalg.solve(jac @ jac.mT, jac @ tau_minus_gravity[..., None])[..., 0]


def test_null_space_term_does_not_change_the_end_effector_force(robot):
    gen = torch.Generator().manual_seed(7)
    q = random_configurations(robot, 20, seed=8)
    q_rest = random_configurations(robot, 20, seed=9)
    qd = torch.randn(20, 7, generator=gen, dtype=F64)
    u = 20 * torch.randn(20, 3, generator=gen, dtype=F64)
    plain = robot.torque(q, qd, u, q_rest, 0.0)
    jv = robot.jacobian(q)[..., :3, :]
    torch.testing.assert_close(plain, (jv.mT @ u[..., None])[..., 0] + robot.gravity(q),
                               rtol=0, atol=1e-12)
    with_posture = robot.torque(q, qd, u, q_rest, 15.0)
    assert (with_posture - plain).abs().max() > 1.0  # the posture term is really there
    torch.testing.assert_close(_task_force(jv, with_posture - robot.gravity(q)), u,
                               rtol=0, atol=1e-9)
    # per-joint gains broadcast the same way
    gains = torch.linspace(1, 30, 7, dtype=F64)
    per_joint = robot.torque(q, qd, u, q_rest, gains)
    torch.testing.assert_close(_task_force(jv, per_joint - robot.gravity(q)), u, rtol=0, atol=1e-9)


def test_posture_torque_pulls_towards_the_rest_posture(robot):
    """Sign of eq. 18's posture term, independent of the projector's code path: with a scalar gain
    (q_rest − q)ᵀ(τ − Jᵀu − g) = k ‖N (q_rest − q)‖² ≥ 0 (N the orthogonal projector onto the null
    space of J, built here from an SVD), > 0 with a null-space component, 0 without one."""
    gen = torch.Generator().manual_seed(21)
    mid = 0.5 * (robot.lower + robot.upper)
    q = mid + 0.3 * (robot.upper - robot.lower) * (torch.rand(10, 7, generator=gen, dtype=F64) - 0.5)
    qd = torch.randn(10, 7, generator=gen, dtype=F64)
    u = 10 * torch.randn(10, 3, generator=gen, dtype=F64)
    jv = robot.jacobian(q)[..., :3, :]
    _, _, vh = torch.linalg.svd(jv)                        # rows 3..6 of vh span the null space
    null_basis = vh[..., 3:, :].mT                         # (10, 7, 4)
    row_basis = vh[..., :3, :].mT                          # (10, 7, 3)
    k = 12.0

    def posture_torque(q_rest):
        return robot.torque(q, qd, u, q_rest, k) - (jv.mT @ u[..., None])[..., 0] - robot.gravity(q)

    # a null-space offset: the posture torque does positive work towards q_rest
    coeffs = torch.randn(10, 4, 1, generator=gen, dtype=F64)
    e_null = 0.05 * (null_basis @ coeffs)[..., 0]
    e_row = 0.05 * (row_basis @ torch.randn(10, 3, 1, generator=gen, dtype=F64))[..., 0]
    for e in (e_null, e_null + e_row):
        work = (e * posture_torque(q + e)).sum(-1)
        expected = k * ((null_basis.mT @ e[..., None])[..., 0] ** 2).sum(-1)
        assert bool((expected > 1e-4).all())
        torch.testing.assert_close(work, expected, rtol=1e-9, atol=1e-12)
    # a random offset: ≥ 0 always
    e = 0.05 * torch.randn(10, 7, generator=gen, dtype=F64)
    assert bool(((e * posture_torque(q + e)).sum(-1) >= 0).all())
    # an offset in the row space of J only: no posture torque at all
    torch.testing.assert_close(posture_torque(q + e_row), torch.zeros_like(q), rtol=0, atol=1e-10)


def test_orientation_hold_applies_the_rotational_spring_and_keeps_the_wrench(robot):
    gen = torch.Generator().manual_seed(10)
    q = random_configurations(robot, 20, seed=11)
    # away from wrist singularities, where the 6-D pseudo-inverse is ill-conditioned
    q = q[torch.linalg.svdvals(robot.jacobian(q))[:, -1] > 0.05][:10]
    n = len(q)
    assert n >= 5
    q_rest = random_configurations(robot, n, seed=12)
    qd = torch.randn(n, 7, generator=gen, dtype=F64)
    u = torch.randn(n, 3, generator=gen, dtype=F64)
    rotation = robot.fk(q).rotation
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=F64), dim=-1)
    angle = 0.3
    skew = torch.zeros(n, 3, 3, dtype=F64)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    skew = skew - skew.mT
    target = torch.linalg.matrix_exp(angle * skew) @ rotation  # rotate by 0.3 rad about axis
    k_rot, d_rot = 8.0, 0.5
    tau = robot.torque(q, qd, u, q_rest, 12.0, rotation=target, k_rot=k_rot, d_rot=d_rot)
    jac = robot.jacobian(q)
    wrench = _task_force(jac, tau - robot.gravity(q))
    omega = (jac[..., 3:, :] @ qd[..., None])[..., 0]
    torch.testing.assert_close(wrench[..., :3], u, rtol=0, atol=1e-9)
    torch.testing.assert_close(wrench[..., 3:], k_rot * math.sin(angle) * axis - d_rot * omega,
                               rtol=0, atol=1e-9)


def test_torque_with_zero_force_is_gravity_compensation(robot):
    q = random_configurations(robot, 4, seed=13)
    zero = torch.zeros(4, 3, dtype=F64)
    tau = robot.torque(q, torch.ones_like(q), zero, q, 50.0)
    torch.testing.assert_close(tau, robot.gravity(q), rtol=0, atol=1e-12)


# ------------------------------------------------------------------ effort limits


def test_saturate_hand_made_cases():
    limit = torch.tensor([20.0, 20.0], dtype=F64)

    def check(base, task, scale, tau, clipped=(False, False)):
        out = saturate(torch.tensor(base, dtype=F64), torch.tensor(task, dtype=F64), limit)
        assert float(out.scale) == pytest.approx(scale, rel=1e-15)
        torch.testing.assert_close(out.tau, torch.tensor(tau, dtype=F64), rtol=1e-15, atol=1e-14)
        assert out.clipped.tolist() == list(clipped)

    # joint 0 binds: (20 − 10) / 30; joint 1 would allow (20 + 5) / 10 = 2.5
    check([10.0, -5.0], [30.0, 10.0], 1 / 3, [20.0, -5.0 + 10.0 / 3])
    # a negative task torque binds at the lower limit: (−20 − 0) / −40
    check([0.0, 0.0], [-40.0, 5.0], 0.5, [-20.0, 2.5])
    # within the limits: unscaled, τ = base + task
    check([10.0, -5.0], [9.0, -14.0], 1.0, [19.0, -19.0])
    # no task torque: nothing to scale
    check([19.0, -19.0], [0.0, 0.0], 1.0, [19.0, -19.0])
    # gravity alone beyond joint 0's limit: joint 0 is clipped and left out of the scale,
    # which joint 1 sets to 20 / 50
    check([30.0, 0.0], [5.0, 50.0], 0.4, [20.0, 20.0], clipped=(True, False))
    # base exactly at the limit with the task pushing outwards: scale 0, base kept
    check([20.0, 3.0], [1.0, 1.0], 0.0, [20.0, 3.0])


def test_saturate_scale_is_the_largest_feasible_one():
    """Brute force: over a grid of α in [0, 1], the largest α with |base + α task| ≤ limit on
    every joint not clipped; saturate's α lies between it and the next grid point."""
    gen = torch.Generator().manual_seed(30)
    limit = torch.tensor([50.0, 50.0, 50.0, 50.0, 15.0, 15.0, 15.0], dtype=F64)
    base = limit * (2.2 * torch.rand(200, 7, generator=gen, dtype=F64) - 1.1)  # a few beyond
    size = 10 ** (2 * torch.rand(200, 1, generator=gen, dtype=F64) - 2)          # 0.01 to 1
    task = limit * size * torch.randn(200, 7, generator=gen, dtype=F64)
    out = saturate(base, task, limit)
    alphas = torch.linspace(0, 1, 20001, dtype=F64)
    trial = (base[:, None] + alphas[:, None] * task[:, None]).abs() <= limit   # (200, A, 7)
    clipped = base.abs() > limit
    feasible = (trial | clipped[:, None]).all(-1)                               # (200, A)
    best = torch.where(feasible, alphas, torch.full_like(alphas, -1.0)).max(-1).values
    assert bool((out.scale >= best - 1e-12).all())
    assert bool((out.scale < best + 1 / 20000 + 1e-12).all())
    assert 0 < int((out.scale < 1).sum()) < 200 and bool(clipped.any())
    assert bool((out.tau.abs() <= limit).all())
    free = ~clipped
    expected = base + out.scale[:, None] * task
    torch.testing.assert_close(out.tau[free], expected[free], rtol=0, atol=1e-12)
    torch.testing.assert_close(out.clipped, clipped)


def test_saturate_float32_never_exceeds_the_limits():
    gen = torch.Generator().manual_seed(31)
    limit = torch.tensor([50.0, 50.0, 15.0])
    base = limit * (2 * torch.rand(5000, 3, generator=gen) - 1)
    task = 1000 * torch.randn(5000, 3, generator=gen)
    out = saturate(base, task, limit)
    assert out.tau.dtype == torch.float32 and bool((out.tau.abs() <= limit).all())
    # an active limit is reached to float32 rounding: the scale is not needlessly small
    reference = saturate(base.double(), task.double(), limit.double())
    torch.testing.assert_close(out.scale.double(), reference.scale, rtol=1e-4, atol=1e-6)


def test_saturated_torque_keeps_gravity_and_posture(robot):
    gen = torch.Generator().manual_seed(32)
    q = random_configurations(robot, 50, seed=33)
    q = q[(robot.gravity(q).abs() < 0.6 * robot.effort_limit).all(-1)][:8]
    n = len(q)
    assert n >= 4
    q_rest = (q + 0.2 * torch.randn(n, 7, generator=gen, dtype=F64)).clamp(robot.lower, robot.upper)
    qd = torch.zeros_like(q)
    u = 400 * torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=F64), dim=-1)
    k = 10.0
    out = robot.saturated_torque(q, qd, u, q_rest, k)
    assert isinstance(out, SaturatedTorque)
    jv = robot.jacobian(q)[..., :3, :]
    task = (jv.mT @ u[..., None])[..., 0]
    gravity_and_posture = robot.torque(q, qd, torch.zeros_like(u), q_rest, k)
    assert bool(((gravity_and_posture + task).abs() > robot.effort_limit).any(-1).all())  # all saturate
    torch.testing.assert_close(out.requested, robot.torque(q, qd, u, q_rest, k), rtol=0, atol=0)
    assert bool((out.tau.abs() <= robot.effort_limit).all()) and not bool(out.clipped.any())
    assert bool((out.scale > 0).all()) and bool((out.scale < 1).all())
    # τ = g + posture + α Jᵀu: gravity and posture are kept whole, the force keeps its direction
    torch.testing.assert_close(out.tau, gravity_and_posture + out.scale[:, None] * task,
                               rtol=0, atol=1e-10)
    torch.testing.assert_close(_task_force(jv, out.tau - robot.gravity(q)), out.scale[:, None] * u,
                               rtol=0, atol=1e-8)
    # one joint sits exactly on its limit (the scale is the largest possible)
    ratio = (out.tau.abs() / robot.effort_limit).max(-1).values
    torch.testing.assert_close(ratio, torch.ones(n, dtype=F64), rtol=0, atol=1e-12)
    # within the limits the command is eq. (18) exactly
    small = robot.saturated_torque(q, qd, 1e-3 * u, q_rest, k)
    assert bool((small.scale == 1).all())
    torch.testing.assert_close(small.tau, robot.torque(q, qd, 1e-3 * u, q_rest, k), rtol=0, atol=0)
    # a tighter limit given explicitly
    tight = robot.saturated_torque(q, qd, u, q_rest, k, limit=2 * robot.effort_limit)
    assert bool((tight.scale > out.scale).all())


def test_saturate_bad_input_names_the_argument():
    x = torch.zeros(7, dtype=F64)
    limit = torch.ones(7, dtype=F64)
    with pytest.raises(TypeError, match="base must be a torch.Tensor; got list"):
        saturate([0.0] * 7, x, limit)
    with pytest.raises(ValueError, match=r"task has shape \(\); expected \(\.\.\., n\)"):
        saturate(x, torch.tensor(0.0, dtype=F64), limit)
    with pytest.raises(TypeError, match="limit has dtype torch.int64; expected a floating dtype"):
        saturate(x, x, torch.ones(7, dtype=torch.int64))
    with pytest.raises(TypeError, match="base, task and limit have dtypes torch.float64, torch.float32"):
        saturate(x, x.float(), limit)
    with pytest.raises(ValueError, match=r"base \(7,\), task \(6,\), limit \(7,\); expected"):
        saturate(x, x[:6], limit)
    with pytest.raises(ValueError, match="limit must be positive and finite"):
        saturate(x, x, torch.zeros(7, dtype=F64))
    with pytest.raises(ValueError, match="limit must be positive and finite"):
        saturate(x, x, torch.full((7,), math.inf, dtype=F64))
    robot = Baxter("right")
    with pytest.raises(ValueError, match=r"limit has shape \(3,\); expected \(\.\.\., 7\)"):
        robot.saturated_torque(x, x, torch.zeros(3, dtype=F64), x, 1.0, limit=torch.ones(3, dtype=F64))


# ------------------------------------------------------------------ bad input


def test_bad_input_names_the_argument():
    robot = Baxter("right")
    q = torch.zeros(7, dtype=F64)
    with pytest.raises(ValueError, match="arm must be 'right' or 'left'; got 'middle'"):
        Baxter("middle")
    with pytest.raises(TypeError, match="dtype must be a floating torch.dtype"):
        Baxter("left", dtype=torch.int64)
    with pytest.raises(ValueError, match=r"q has shape \(5,\); expected \(\.\.\., 7\)"):
        robot.gravity(torch.zeros(5, dtype=F64))
    with pytest.raises(ValueError, match=r"q has shape \(\); expected"):
        robot.fk(torch.tensor(0.0, dtype=F64))
    with pytest.raises(TypeError, match="q has dtype torch.float32; this Baxter model uses torch.float64"):
        robot.mass_matrix(torch.zeros(7))
    with pytest.raises(TypeError, match="q must be a torch.Tensor; got list"):
        robot.jacobian([0.0] * 7)
    with pytest.raises(ValueError, match=r"qd has shape \(3, 6\); expected \(\.\.\., 7\)"):
        robot.coriolis(q, torch.zeros(3, 6, dtype=F64))
    with pytest.raises(ValueError, match=r"u has shape \(7,\); expected \(\.\.\., 3\)"):
        robot.torque(q, q, q, q, 1.0)
    far = q.clone()
    far[3] = 3.0  # e1 is limited to [-0.05, 2.618]
    with pytest.raises(ValueError, match="q_rest is outside the joint limits at right_e1"):
        robot.torque(q, q, torch.zeros(3, dtype=F64), far, 1.0)
    with pytest.raises(TypeError, match="k_null must be a number or a tensor; got str"):
        robot.torque(q, q, torch.zeros(3, dtype=F64), q, "stiff")
    with pytest.raises(ValueError, match=r"J\(q\) J\(q\)ᵀ is not positive definite \(q is at a kinematic"):
        robot.torque(torch.full((7,), float("nan"), dtype=F64), q, torch.zeros(3, dtype=F64), q, 1.0)
    with pytest.raises(ValueError, match=r"rotation has shape \(3,\); expected \(\.\.\., 3, 3\)"):
        robot.torque(q, q, torch.zeros(3, dtype=F64), q, 1.0, rotation=torch.zeros(3, dtype=F64))


def test_float32_model_keeps_its_dtype():
    robot = Baxter("right", dtype=torch.float32)
    q = torch.zeros(3, 7)
    assert robot.gravity(q).dtype == torch.float32
    assert robot.fk(q).position.dtype == torch.float32
    reference = Baxter("right").gravity(q.double())
    torch.testing.assert_close(robot.gravity(q).double(), reference, rtol=1e-5, atol=1e-4)
