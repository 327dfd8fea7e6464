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


def random_configurations(robot, n, seed, margin=0.1, max_gravity=0.7):
    """Configurations inside the limits, ``margin`` of each range away from the stops, where
    gravity needs at most ``max_gravity`` of every joint's effort limit (so that the arm can
    hold them and move; at about half of all poses Baxter's s1 cannot even hold itself);
    ``max_gravity=None``: the first n draws, unfiltered."""
    gen = torch.Generator().manual_seed(seed)
    frac = margin + (1 - 2 * margin) * torch.rand(n if max_gravity is None else 500 * n, 7,
                                                  generator=gen, dtype=F64)
    q = robot.lower + (robot.upper - robot.lower) * frac
    if max_gravity is None:
        return q
    holdable = (robot.gravity(q).abs() <= max_gravity * robot.effort_limit).all(-1)
    assert int(holdable.sum()) >= n
    return q[holdable][:n]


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
    q0 = random_configurations(robot, 4, seed=0, max_gravity=None)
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
    # decreases monotonically with it; a check of the integrator, so g is applied in full even
    # where it exceeds the effort limits (s1 needs up to 2x its 50 N·m at random poses)
    q0 = random_configurations(robot, 2, seed=2, margin=0.3)
    qd0 = torch.full_like(q0, 0.5)
    kinetic = {}
    for damping in (0.0, 2.0):
        sim = ArmSimulator(robot, q0, qd0=qd0, damping=damping, enforce_limits=False,
                           enforce_effort=False)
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


def test_effort_limits_clip_the_torque_and_are_counted(robot):
    q0 = random_configurations(robot, 2, seed=6, margin=0.3, max_gravity=0.5)
    limit = robot.effort_limit
    sim = ArmSimulator(robot, q0)
    reference = ArmSimulator(robot, q0, enforce_effort=False)  # driven by the clipped torque
    excess = torch.zeros(7, dtype=F64)
    excess[1], excess[4] = 30.0, -4.0                          # s1 (50 N·m), w0 (15 N·m)
    counted = torch.zeros(7, dtype=torch.int64)
    for tick in range(20):
        tau = robot.gravity(sim.q).clone()
        if tick % 4 == 0:  # 5 of the 20 ticks ask for more than the motors give
            tau[0, 1] = limit[1] + excess[1]
            tau[1, 4] = -limit[4] + excess[4]
            counted[1] += 1
            counted[4] += 1
        result = sim.step(tau)
        applied = torch.clamp(tau, -limit, limit)
        reference.step(applied)
        torch.testing.assert_close(result.tau, applied, rtol=0, atol=0)
        torch.testing.assert_close(sim.q, reference.q, rtol=0, atol=0)  # the arm felt the clip
        assert result.saturated.tolist() == (tau.abs() > limit).tolist()
    assert sim.ticks == 40 and sim.saturated_ticks == 10
    assert sim.saturation_ticks.tolist() == counted.tolist()
    torch.testing.assert_close(sim.saturation_max_excess,
                               torch.tensor([0.0, 30.0, 0.0, 0.0, 4.0, 0.0, 0.0], dtype=F64))
    # without enforcement nothing is clipped or counted
    assert reference.saturated_ticks == 0 and int(reference.saturation_ticks.sum()) == 0


def test_rollout_scales_the_task_part_and_keeps_gravity(robot):
    """A target 60 cm away with a stiff spring asks s1 and e1 for more than their 50 N·m: the
    torque law shortens the force (gravity and posture kept), so the simulator never clips."""
    q0 = random_configurations(robot, 2, seed=7, margin=0.15, max_gravity=0.4)
    x0 = robot.ee_state(q0, torch.zeros_like(q0)).position
    target = x0 + torch.tensor([0.4, -0.3, -0.3], dtype=F64)

    def controller(t, q, qd, x, xd):
        return 600.0 * (target - x) - 20.0 * xd

    sim = ArmSimulator(robot, q0)
    out = sim.rollout(controller, 0.2, k_null=5.0)
    limit = robot.effort_limit
    assert bool(((out.tau_requested.abs() / limit).amax((-1, -2)) > 1.5).all())  # really asked too much
    assert bool((out.tau.abs() <= limit).all())
    assert bool((out.task_scale < 1).any(-1).all()) and bool((out.task_scale > 0).all())
    assert not bool(out.saturated.any()) and sim.saturated_ticks == 0
    # every recorded tick: τ = g + posture + α Jᵀu (α = 1 where within the limits)
    k = int((out.task_scale[0] < 1).nonzero()[0])
    kept = robot.torque(out.q[:, k], out.qd[:, k], torch.zeros_like(out.u[:, k]), q0, 5.0)
    task = (robot.jacobian(out.q[:, k])[..., :3, :].mT @ out.u[:, k, :, None])[..., 0]
    torch.testing.assert_close(out.tau[:, k], kept + out.task_scale[:, k, None] * task,
                               rtol=0, atol=1e-10)
    # without the scaling, eq. (18) goes to the motors as written and the simulator clips it
    clipping = ArmSimulator(robot, q0)
    raw = clipping.rollout(controller, 0.2, k_null=5.0, saturate=False)
    assert bool((raw.task_scale == 1).all()) and bool(raw.saturated.any())
    assert clipping.saturated_ticks == int(raw.saturated.any(-1).sum()) > 0
    assert bool((raw.tau.abs() <= limit).all())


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
    with pytest.raises(ValueError, match="tau contains NaN or inf; expected finite joint torques"):
        sim.step(torch.full((7,), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match=r"f_ext has shape \(7,\); expected \(\.\.\., 3\)"):
        sim.step(torch.zeros(7, dtype=F64), f_ext=torch.zeros(7, dtype=F64))
    with pytest.raises(TypeError, match="controller must be callable"):
        sim.rollout(None, 0.1)
    with pytest.raises(ValueError, match="duration must be a positive finite number; got -1"):
        sim.rollout(lambda *state: torch.zeros(3, dtype=F64), -1)
    with pytest.raises(ValueError, match=r"controller returned torch.Size\(\[7\]\); expected a \(\.\.\., 3\)"):
        sim.rollout(lambda *state: torch.zeros(7, dtype=F64), 0.01)
