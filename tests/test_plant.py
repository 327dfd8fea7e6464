"""robots.plant: the arm as a policy plant: torque law, holding, reaching through rollout, errors."""

import pytest
import torch

pytest.importorskip("pytorch_kinematics")

from robots.baxter import Baxter  # noqa: E402
from robots.plant import ArmPlant, ArmStep  # noqa: E402
from robots.sim import ArmSimulator  # noqa: E402
from torchhsmm.policy import Plan, ReplanningPolicy, rollout  # noqa: E402

F64 = torch.float64
# a pose in front of Baxter, gripper down, well inside the limits (the experiment's start)
Q0 = torch.tensor([0.6, -0.9, 0.0, 1.9, 0.0, 0.6, 0.0], dtype=F64)


@pytest.fixture(scope="module")
def robot():
    return Baxter("right")


def random_configurations(robot, n, seed, margin=0.3):
    gen = torch.Generator().manual_seed(seed)
    frac = margin + (1 - 2 * margin) * torch.rand(n, 7, generator=gen, dtype=F64)
    return robot.lower + (robot.upper - robot.lower) * frac


def make_plant(robot, q0=Q0, qd0=None, **kwargs):
    sim_kwargs = {k: kwargs.pop(k) for k in ("dt", "substeps", "damping") if k in kwargs}
    sim = ArmSimulator(robot, q0.clone(), None if qd0 is None else qd0.clone(), **sim_kwargs)
    return ArmPlant(robot, sim, kwargs.pop("q_rest", Q0), kwargs.pop("k_null", 10.0), **kwargs)


def test_state_is_the_end_effector_in_the_base_frame(robot):
    qd0 = torch.linspace(-0.3, 0.3, 7, dtype=F64)
    plant = make_plant(robot, qd0=qd0)
    pose = robot.fk(Q0)
    jv = robot.jacobian(Q0)[:3]
    assert plant.position.shape == (3,) and plant.position.dtype == F64
    assert plant.velocity.shape == (3,) and plant.velocity.dtype == F64
    torch.testing.assert_close(plant.position, pose.position, rtol=0, atol=1e-12)
    torch.testing.assert_close(plant.velocity, jv @ qd0, rtol=0, atol=1e-12)
    assert plant.dt == plant.sim.dt == 0.002
    assert plant.last is None


@pytest.mark.parametrize("mass", [1.0, 2.5])
def test_torque_is_the_torque_law_of_eq18_with_the_scaled_force(robot, mass):
    q0 = random_configurations(robot, 1, seed=0)[0]
    qd0 = torch.linspace(0.2, -0.4, 7, dtype=F64)
    q_rest = random_configurations(robot, 1, seed=1)[0]
    plant = make_plant(robot, q0, qd0, q_rest=q_rest, k_null=7.0, mass=mass)
    u = torch.tensor([1.5, -2.0, 0.7], dtype=F64)
    expected = robot.torque(q0, qd0, mass * u, q_rest, 7.0)
    torch.testing.assert_close(plant.force(u), mass * u, rtol=0, atol=0)
    torch.testing.assert_close(plant.torque(u), expected, rtol=0, atol=0)
    # step applies exactly that torque (and the push) to the simulator
    push = torch.tensor([0.0, 3.0, -4.0], dtype=F64)
    reference = ArmSimulator(robot, q0.clone(), qd0.clone())
    expected_state = reference.step(expected, push)
    result = plant.step(u, push)
    assert isinstance(result, ArmStep) and plant.last is result
    torch.testing.assert_close(result.tau, expected, rtol=0, atol=0)
    torch.testing.assert_close(result.force, mass * u, rtol=0, atol=0)
    torch.testing.assert_close(result.q, expected_state.q, rtol=0, atol=0)
    torch.testing.assert_close(result.qd, expected_state.qd, rtol=0, atol=0)
    state = robot.ee_state(expected_state.q, expected_state.qd)
    torch.testing.assert_close(plant.position, state.position, rtol=0, atol=0)
    torch.testing.assert_close(plant.velocity, state.velocity, rtol=0, atol=0)


def test_operational_mass_makes_the_end_effector_a_unit_point_mass(robot):
    q0 = random_configurations(robot, 1, seed=2)[0]
    u = torch.tensor([0.8, -0.5, 1.2], dtype=F64)
    plant = make_plant(robot, q0, mass="operational", k_null=0.0, q_rest=q0, dt=1e-5, substeps=1,
                       damping=0.0)
    force = plant.force(u)
    # F = Λ u with Λ⁻¹ = J M⁻¹ Jᵀ (explicit solve here as the oracle)
    jv = robot.jacobian(q0)[:3]
    inverse_inertia = jv @ torch.linalg.solve(robot.mass_matrix(q0), jv.T)
    torch.testing.assert_close(inverse_inertia @ force, u, rtol=1e-10, atol=1e-12)
    assert (force - u).norm() > 0.1  # the arm is not a unit mass: the mapping matters
    # from rest, without damping or posture torque, the end-effector accelerates by exactly u
    plant.step(u)
    torch.testing.assert_close(plant.velocity / plant.dt, u, rtol=1e-4, atol=0)


def test_zero_command_with_gravity_compensation_holds_the_pose(robot):
    plant = make_plant(robot)
    x0 = plant.position.clone()
    zero = torch.zeros(3, dtype=F64)
    for _ in range(500):  # 1 s at 500 Hz
        plant.step(zero)
    assert (plant.position - x0).norm() < 1e-4
    assert (plant.sim.q - Q0).abs().max() < 1e-3
    assert plant.sim.limit_hits == 0


class ConstantTarget:
    """A stand-in for ReplanningPolicy: one fixed target with constant gains (eq. 16), no HSMM."""

    def __init__(self, target, stiffness, damping, dt=0.01):
        self.target, self.dt, self.dtype = target, dt, target.dtype
        eye = torch.eye(3, dtype=F64)
        self.K_P, self.K_V = stiffness * eye, damping * eye
        self.replans = 0

    def reset(self):
        self.replans = 0

    def replan(self, x, v, s, A, b):
        self.replans += 1
        one = torch.zeros(1, dtype=F64)
        return Plan(filtered=torch.ones(1, dtype=F64), probs=torch.ones(1, 1, dtype=F64),
                    states=torch.zeros(1, dtype=torch.int64), phi=one, target=self.target[None],
                    target_cov=torch.eye(3, dtype=F64)[None], K_P=self.K_P[None], K_V=self.K_V[None],
                    feedforward=torch.zeros(1, 3, dtype=F64),
                    reference=torch.cat([self.target, torch.zeros(3, dtype=F64)]))

    control = staticmethod(ReplanningPolicy.control)


def test_policy_rollout_reaches_a_cartesian_target_and_records_joint_states(robot):
    plant = make_plant(robot, mass=3.0)
    x0 = plant.position.clone()
    target = x0 + torch.tensor([0.12, -0.08, -0.10], dtype=F64)
    policy = ConstantTarget(target, stiffness=300.0, damping=35.0)
    frames = (torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64))
    out = rollout(policy, plant, 150, sensory=lambda t: None, frames=lambda t: frames,
                  record=ArmPlant.record)
    steps = 150 * 5
    assert policy.replans == 150
    assert out.x.shape == (steps, 3)
    assert set(out.extra) == {"q", "qd", "tau", "force", "limit_hit", "tau_requested", "task_scale",
                              "saturated"}
    assert out.extra["q"].shape == (steps, 7) and out.extra["tau"].shape == (steps, 7)
    assert out.extra["limit_hit"].dtype == torch.bool and not out.extra["limit_hit"].any()
    # a reachable target 18 cm away is reached (the residual is the posture term's pull)
    assert (x0 - target).norm() > 0.17
    assert (plant.position - target).norm() < 0.005
    assert plant.velocity.norm() < 0.01
    # row k holds the state the controller saw (x = fk(q)) and the torque of the tick before
    k = 300
    torch.testing.assert_close(out.x[k], robot.fk(out.extra["q"][k]).position, rtol=0, atol=1e-12)
    expected = robot.torque(out.extra["q"][k], out.extra["qd"][k], 3.0 * out.u[k], Q0, 10.0)
    torch.testing.assert_close(out.extra["tau_requested"][k + 1], expected, rtol=0, atol=1e-12)
    assert out.extra["task_scale"][k + 1] == 1  # within the effort limits: sent as requested
    torch.testing.assert_close(out.extra["tau"][k + 1], expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.extra["force"][k + 1], 3.0 * out.u[k], rtol=0, atol=0)
    assert not out.extra["tau"][0].any()


def test_push_moves_the_arm_by_force_over_stiffness(robot):
    stiffness, push = 400.0, torch.tensor([0.0, 0.0, -12.0], dtype=F64)
    results = []
    for force in (None, push):
        plant = make_plant(robot, mass=1.0)
        x0 = plant.position.clone()
        for _ in range(750):  # 1.5 s: long enough to settle under the constant push
            plant.step(stiffness * (x0 - plant.position) - 40.0 * plant.velocity, force)
        results.append(plant.position)
    sag = results[0][2] - results[1][2]
    # with F = u the spring is 400 N/m: about 12 / 400 = 3 cm (the posture term adds a little)
    assert 0.025 < sag < 0.035


def test_bad_input_names_the_argument(robot):
    plant = make_plant(robot)
    with pytest.raises(ValueError, match=r"u has shape \(7,\); expected \(3,\)"):
        plant.step(torch.zeros(7, dtype=F64))
    with pytest.raises(ValueError, match=r"u has shape \(2, 3\); expected \(3,\)"):
        plant.torque(torch.zeros(2, 3, dtype=F64))
    with pytest.raises(TypeError, match="u has dtype torch.float32; this Baxter model uses torch.float64"):
        plant.step(torch.zeros(3))
    with pytest.raises(TypeError, match="u must be a torch.Tensor; got list"):
        plant.step([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="u contains NaN or inf"):
        plant.step(torch.tensor([0.0, float("nan"), 0.0], dtype=F64))
    with pytest.raises(ValueError, match=r"f_ext has shape \(7,\); expected \(3,\)"):
        plant.step(torch.zeros(3, dtype=F64), torch.zeros(7, dtype=F64))
    sim = ArmSimulator(robot, Q0.clone())
    with pytest.raises(TypeError, match="robot must be a robots.baxter.Baxter; got str"):
        ArmPlant("baxter", sim, Q0)
    with pytest.raises(TypeError, match="sim must be a robots.sim.ArmSimulator; got Baxter"):
        ArmPlant(robot, robot, Q0)
    with pytest.raises(ValueError, match="sim simulates a different Baxter object than robot"):
        ArmPlant(Baxter("right"), sim, Q0)
    with pytest.raises(ValueError, match=r"sim has q of shape \(2, 7\); expected \(7,\)"):
        ArmPlant(robot, ArmSimulator(robot, Q0.expand(2, 7).clone()), Q0)
    outside = Q0.clone()
    outside[1] = 1.5  # s1 is limited to [-2.147, 1.047]
    with pytest.raises(ValueError, match="q_rest is outside the joint limits at right_s1"):
        ArmPlant(robot, sim, outside)
    with pytest.raises(ValueError, match=r"q_rest has shape \(2, 7\); expected \(7,\)"):
        ArmPlant(robot, sim, Q0.expand(2, 7))
    with pytest.raises(ValueError, match=r"k_null must be a finite number >= 0; got -1.0"):
        ArmPlant(robot, sim, Q0, -1.0)
    with pytest.raises(ValueError, match=r"k_null has shape \(3,\); expected a number or a \(7,\) tensor"):
        ArmPlant(robot, sim, Q0, torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="mass must be a positive finite number; got 0"):
        ArmPlant(robot, sim, Q0, mass=0)
    with pytest.raises(ValueError, match=r"mass must be a positive number \(kg\) or one of "
                                         r"\('operational',\); got 'lambda'"):
        ArmPlant(robot, sim, Q0, mass="lambda")
    with pytest.raises(ValueError, match=r"rotation has shape \(1, 3\); expected \(3, 3\)"):
        ArmPlant(robot, sim, Q0, rotation=torch.eye(3, dtype=F64)[:1])
