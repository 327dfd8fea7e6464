"""robots.sim: holding a pose, energy conservation, joint limits, external forces, rollouts."""

import pytest
import torch

pytest.importorskip("pytorch_kinematics")

from robots.baxter import Baxter  # noqa: E402
from robots.sim import ArmSimulator, Rollout, StepResult  # noqa: E402

F64 = torch.float64


@pytest.fixture(scope="module")
def robot():
    return Baxter("right")


def random_configurations(robot, n, seed, margin=0.1):
    """Configurations inside the limits, ``margin`` of each range away from the stops."""
    gen = torch.Generator().manual_seed(seed)
    frac = margin + (1 - 2 * margin) * torch.rand(n, 7, generator=gen, dtype=F64)
    return robot.lower + (robot.upper - robot.lower) * frac


def test_gravity_compensation_holds_the_pose(robot):
    q0 = random_configurations(robot, 4, seed=0)
    sim = ArmSimulator(robot, q0)
    x0 = robot.ee_state(q0, torch.zeros_like(q0)).position
    zero_force = torch.zeros(4, 3, dtype=F64)
    for _ in range(1000):  # 2 s at 500 Hz
        sim.step(robot.torque(sim.q, sim.qd, zero_force, q0, 10.0))
    assert sim.t == pytest.approx(2.0)
    drift = (robot.ee_state(sim.q, sim.qd).position - x0).norm(dim=-1)
    assert drift.max() < 1e-3
    assert sim.limit_hits == 0


def test_without_gravity_compensation_the_arm_falls(robot):
    q0 = random_configurations(robot, 4, seed=0)
    sim = ArmSimulator(robot, q0)
    x0 = robot.ee_state(q0, torch.zeros_like(q0)).position
    for _ in range(250):  # 0.5 s
        sim.step(torch.zeros_like(q0))
    fall = x0[:, 2] - robot.ee_state(sim.q, sim.qd).position[:, 2]
    assert fall.min() > 0.02


def test_energy_is_conserved_without_damping_and_actuation(robot):
    # An unactuated Baxter arm has no equilibrium inside its limits (s1 always ends on its
    # 1.047 rad stop) and the stops are inelastic, so this check lets joints pass the stops
    # and swings the arm about its hanging pose (s1 ≈ 1.46 rad, e1 ≈ 0.11 rad, found by a
    # damped simulation) from seeded perturbations of 0.3 rad.
    hanging = torch.tensor([0.0, 1.46, 0.0, 0.11, 0.0, -0.03, 0.0], dtype=F64)
    gen = torch.Generator().manual_seed(1)
    q0 = hanging + 0.3 * torch.randn(3, 7, generator=gen, dtype=F64)
    sim = ArmSimulator(robot, q0, damping=0.0, enforce_limits=False)  # 500 Hz ticks, 2 kHz steps
    energy0 = sim.energy()
    deviation = torch.zeros(3, dtype=F64)
    kinetic_max = torch.zeros(3, dtype=F64)
    tau = torch.zeros(3, 7, dtype=F64)
    for _ in range(1000):  # 2 s
        sim.step(tau)
        energy = sim.energy()
        deviation = torch.maximum(deviation, (energy - energy0).abs())
        kinetic_max = torch.maximum(kinetic_max, energy - robot.potential_energy(sim.q))
    assert kinetic_max.min() > 0.5  # the arm really swings (J)
    # relative to the energy exchanged: independent of where the potential is zero
    assert (deviation / kinetic_max).max() < 0.01
    assert (deviation / energy0.abs()).max() < 0.01


def test_damping_dissipates_the_kinetic_energy(robot):
    # with gravity compensated (τ = g), the kinetic energy is conserved without damping and
    # decreases monotonically with it
    q0 = random_configurations(robot, 2, seed=2, margin=0.3)
    qd0 = torch.full_like(q0, 0.5)
    kinetic = {}
    for damping in (0.0, 2.0):
        sim = ArmSimulator(robot, q0, qd0=qd0, damping=damping, enforce_limits=False)
        values = []
        for _ in range(50):
            sim.step(robot.gravity(sim.q))
            values.append(sim.energy() - robot.potential_energy(sim.q))
        kinetic[damping] = torch.stack(values)
    free, damped = kinetic[0.0], kinetic[2.0]
    assert ((free - free[0]).abs() / free[0]).max() < 0.01
    assert bool((damped[1:] < damped[:-1]).all())
    assert bool((damped[-1] < 0.9 * free[-1]).all())


def test_joint_limits_are_enforced_and_reported(robot):
    q0 = robot.lower + 0.5 * (robot.upper - robot.lower)
    q0 = q0.clone()
    q0[3] = robot.upper[3] - 0.02  # e1 close to its upper stop
    sim = ArmSimulator(robot, q0)
    hits = []
    for _ in range(100):
        tau = robot.gravity(sim.q).clone()
        tau[3] += 20.0  # drive e1 into its stop
        result = sim.step(tau)
        assert isinstance(result, StepResult)
        hits.append(result.limit_hit)
        assert bool(((sim.q >= robot.lower) & (sim.q <= robot.upper)).all())
    hits = torch.stack(hits)
    assert bool(hits[-1, 3]) and sim.q[3] == robot.upper[3] and sim.qd[3] == 0
    assert not bool(hits[:, [0, 1, 2, 4, 5, 6]].any())
    assert sim.limit_hits == int(hits.sum()) > 0


def test_external_force_enters_through_the_jacobian_transpose(robot):
    q0 = random_configurations(robot, 3, seed=3)
    force = torch.tensor([[15.0, 0.0, 0.0], [0.0, -10.0, 5.0], [0.0, 0.0, 20.0]], dtype=F64)
    sim = ArmSimulator(robot, q0, dt=0.001, substeps=1, damping=0.0)
    result = sim.step(robot.gravity(q0), f_ext=force)
    # from rest with gravity compensated, one step gives q̈ = M⁻¹ J_vᵀ f exactly
    jv = robot.jacobian(q0)[..., :3, :]
    expected = torch.linalg.solve(robot.mass_matrix(q0), (jv.mT @ force[..., None])[..., 0])
    torch.testing.assert_close(result.qdd, expected, rtol=1e-10, atol=1e-10)
    # the end-effector starts to move along the push
    assert bool(((jv @ result.qdd[..., None])[..., 0] * force).sum(-1).gt(0).all())


def test_rollout_tracks_a_target_and_records_every_tick(robot):
    q0 = random_configurations(robot, 2, seed=4, margin=0.3)
    sim = ArmSimulator(robot, q0)
    x0 = robot.ee_state(q0, torch.zeros_like(q0)).position
    target = x0 + torch.tensor([0.05, -0.05, 0.05], dtype=F64)
    seen = []

    def controller(t, q, qd, x, xd):  # eq. (16) with constant gains
        seen.append(t)
        return 300.0 * (target - x) - 40.0 * xd

    out = sim.rollout(controller, 1.5, k_null=5.0)
    assert isinstance(out, Rollout)
    steps = 750
    assert out.q.shape == (2, steps, 7) and out.tau.shape == (2, steps, 7)
    assert out.x.shape == (2, steps, 3) and out.u.shape == (2, steps, 3)
    assert out.limit_hit.shape == (2, steps, 7)
    torch.testing.assert_close(out.t, torch.arange(steps, dtype=F64) * 0.002, rtol=0, atol=1e-12)
    assert seen == pytest.approx(out.t.tolist())
    # the record is consistent with the model: x = fk(q), τ = eq. (18) at the recorded state
    k = 100
    torch.testing.assert_close(out.x[:, k], robot.fk(out.q[:, k]).position, rtol=0, atol=1e-12)
    tau = robot.torque(out.q[:, k], out.qd[:, k], out.u[:, k], q0, 5.0)
    torch.testing.assert_close(out.tau[:, k], tau, rtol=0, atol=1e-12)
    # a stiff operational-space spring reaches the target (the residual is the posture term)
    x_end = robot.ee_state(sim.q, sim.qd).position
    assert (x_end - target).norm(dim=-1).max() < 0.01
    assert (x0 - target).norm(dim=-1).min() > 0.08


def test_rollout_applies_a_pushing_force(robot):
    q0 = random_configurations(robot, 1, seed=5, margin=0.3)[0]
    push = torch.tensor([0.0, 0.0, -10.0], dtype=F64)
    x0 = robot.ee_state(q0, torch.zeros_like(q0)).position

    def hold(t, q, qd, x, xd):
        return 200.0 * (x0 - x) - 30.0 * xd

    free = ArmSimulator(robot, q0).rollout(hold, 1.0, k_null=5.0)
    pushed = ArmSimulator(robot, q0).rollout(hold, 1.0, k_null=5.0, f_ext=lambda *state: push)
    # the spring of stiffness 200 N/m yields about 10 / 200 = 5 cm downwards
    sag = free.x[-1, 2] - pushed.x[-1, 2]
    assert 0.03 < sag < 0.07


def test_bad_input_names_the_argument(robot):
    q0 = robot.lower + 0.5 * (robot.upper - robot.lower)
    sim = ArmSimulator(robot, q0)
    outside = q0.clone()
    outside[1] = 1.5  # s1 is limited to [-2.147, 1.047]
    with pytest.raises(ValueError, match="q0 is outside the joint limits at right_s1"):
        ArmSimulator(robot, outside)
    with pytest.raises(ValueError, match=r"q0 has shape \(6,\); expected \(\.\.\., 7\)"):
        ArmSimulator(robot, q0[:6])
    with pytest.raises(TypeError, match="robot must be a robots.baxter.Baxter; got str"):
        ArmSimulator("baxter", q0)
    with pytest.raises(ValueError, match="dt must be a positive finite number; got 0"):
        ArmSimulator(robot, q0, dt=0)
    with pytest.raises(ValueError, match="substeps must be a positive int; got 0"):
        ArmSimulator(robot, q0, substeps=0)
    with pytest.raises(ValueError, match=r"damping has shape \(3,\); expected \(7,\)"):
        ArmSimulator(robot, q0, damping=torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="damping must be >= 0; got -1.0"):
        ArmSimulator(robot, q0, damping=-1.0)
    with pytest.raises(ValueError, match=r"tau has shape \(3,\); expected \(\.\.\., 7\)"):
        sim.step(torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"f_ext has shape \(7,\); expected \(\.\.\., 3\)"):
        sim.step(torch.zeros(7, dtype=F64), f_ext=torch.zeros(7, dtype=F64))
    with pytest.raises(TypeError, match="controller must be callable"):
        sim.rollout(None, 0.1)
    with pytest.raises(ValueError, match="duration must be a positive finite number; got -1"):
        sim.rollout(lambda *state: torch.zeros(3, dtype=F64), -1)
    with pytest.raises(ValueError, match=r"controller returned torch.Size\(\[7\]\); expected a \(\.\.\., 3\)"):
        sim.rollout(lambda *state: torch.zeros(7, dtype=F64), 0.01)
