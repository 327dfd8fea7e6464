"""Tests of torchhsmm.policy: the receding-horizon reproduction loop (sec. 3, eq. 9-17)."""

import copy
import math
import warnings

import pytest
import torch

from experiments.tasks.dressing import synthetic_dressing
from torchhsmm.frames import frame_gaussians_to_world
from torchhsmm.lqt import LQTSolver, tracking_reference
from torchhsmm.online import Filter
from torchhsmm.phase import fit_phase, gmr, phase_schedule, static_targets
from torchhsmm.policy import PointMass, ReplanningPolicy, rollout
from torchhsmm.sensorimotor import SensorimotorHSMM

F64 = torch.float64


def rotation(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=F64)


@pytest.fixture(scope="module")
def fitted():
    """A small sensorimotor model (K = 5, Dmax = 300) and its PhaseModel on 3 dressing + 2 waiting demos."""
    data = synthetic_dressing(3, 2, generator=torch.Generator().manual_seed(0))
    model = SensorimotorHSMM(5, 2, 2, 2, 300)
    ys = model.demo_observations(data.demos)
    with warnings.catch_warnings():
        # the waiting demos are one long censored segment: its duration table is cut at Dmax, harmlessly here
        warnings.filterwarnings("ignore", message="durations of states", category=RuntimeWarning)
        model.fit(ys, reg=model.regularisation(0.01, 0.02), n_restarts=2, max_iter=20,
                  generator=torch.Generator().manual_seed(0), verbose=False)
    return data, model, fit_phase(model, ys)


def motor_only(model):
    """The motor block of a sensorimotor model as a sensory_dim = 0 model (its marginal)."""
    out = SensorimotorHSMM(model.n_states, model.n_frames, model.motor_dim, 0, model.max_duration)
    motor = model.motor_dims
    means, L = model.marginal(motor)
    for name in ("log_init", "log_trans", "dur_mean", "dur_std"):
        getattr(out, name).copy_(getattr(model, name))
    out.means.copy_(means)
    out.scale_tril.copy_(L)
    return out


def moved_sensory(model, R, t):
    """The model with its world-frame sensory Gaussians moved by x → R x + t (frame blocks untouched)."""
    out = copy.deepcopy(model)
    h = out
    sens = torch.tensor(model.sensory_dims)
    cov = h.covariances
    cov[:, sens[:, None], sens[None, :]] = R @ cov[:, sens[:, None], sens[None, :]] @ R.mT
    h.means[:, sens] = h.means[:, sens] @ R.mT + t
    h.scale_tril.copy_(torch.linalg.cholesky(cov))
    return out


# ------------------------------------------------------------------------------ rigid transform


@pytest.mark.parametrize("variant", ["motor-only/transitions", "sensorimotor/sensory-constant", "time-only"])
def test_common_rigid_transform_moves_the_reproduction_rigidly(fitted, variant):
    """x → R x + t for all frames (A → R A, b → R b + t), the robot state and the sensing.

    Why this is exact: the frame observations ξ_j = (R A_j)⁻¹ (R x + t − R b_j − t) = A_j⁻¹ (x − b_j)
    do not change, so neither do the filter, the plan and φ; the world targets (eq. 5-8) become
    R x̂ + t with precision R Λ Rᵀ; the double integrator and R = r I commute with rotations and
    translations, so the optimal control becomes R u. The sensory block, however, is a world-frame
    quantity: a moved reading R s + t has another likelihood under the unmoved sensory Gaussians.
    The property is therefore checked (a) with a motor-only model (its marginal; "transitions"
    prediction), (b) with the sensory Gaussians moved consistently (μ_s → R μ_s + t,
    Σ_s → R Σ_s Rᵀ, which leaves every sensory log-density unchanged: det R = 1), and (c) in
    "time-only" mode, which ignores sensing.
    """
    data, model, phase = fitted
    demo = data.demos.demo(0)  # a dressing situation
    R, t = rotation(0.7), torch.tensor([0.3, -0.2], dtype=F64)
    v0 = torch.tensor([0.05, -0.02], dtype=F64)
    if variant == "motor-only/transitions":
        base = moved = motor_only(model)
        mode, s0, s1 = "transitions", None, None
    elif variant == "sensorimotor/sensory-constant":
        base, moved, mode = model, moved_sensory(model, R, t), "sensory-constant"
        s0, s1 = demo.s[0], R @ demo.s[0] + t
    else:
        base, moved, mode, s0, s1 = model, model, "time-only", demo.s[0], demo.s[0]
    A1, b1 = R @ demo.A, demo.b @ R.mT + t

    ticks = 40
    ref = rollout(ReplanningPolicy(base, phase, mode=mode), PointMass(demo.x[0], v0), ticks,
                  lambda _: s0, lambda _: (demo.A, demo.b))
    out = rollout(ReplanningPolicy(moved, phase, mode=mode), PointMass(R @ demo.x[0] + t, R @ v0), ticks,
                  lambda _: s1, lambda _: (A1, b1))
    assert torch.equal(out.states, ref.states)
    torch.testing.assert_close(out.phi, ref.phi, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.filtered, ref.filtered, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.x, ref.x @ R.mT + t, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.v, ref.v @ R.mT, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.u, ref.u @ R.mT, rtol=0, atol=1e-7)
    torch.testing.assert_close(out.targets, ref.targets @ R.mT + t, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.K_P, R @ ref.K_P @ R.mT, rtol=1e-9, atol=1e-7)
    # a non-trivial reproduction: the robot moved and the plan went through several states
    assert float((ref.x[-1] - ref.x[0]).norm()) > 0.02
    assert ref.states.unique().numel() >= 2


# ------------------------------------------------------------------------------ one replanning tick


def test_replan_is_the_composition_of_its_documented_steps(fitted):
    """Filter (eq. 14) → predict (eq. 13) → argmax → φ → GMR (eq. 3-4) → frames (eq. 5-8) → LQT (eq. 15-17)."""
    data, model, phase = fitted
    demo = data.demos.demo(1)
    policy = ReplanningPolicy(model, phase, horizon=100)  # long enough to see the next state
    reference_filter = Filter(model, predict_dims=model.sensory_dims)
    solver = LQTSolver(policy.system.A, policy.system.B, 1e-3, block_size=1)
    x, v = demo.x[0].clone(), torch.zeros(2, dtype=F64)
    current, elapsed, seen = None, 0, set()
    for tick in range(30):
        x = x + 0.004 * torch.tensor([1.0, 0.5], dtype=F64)  # any robot motion
        # the hand (sensory reading and frame 2) moves from tick 10 on, frame 2 turns from tick 20 on:
        # nothing cached for earlier readings or frames may leak into later plans
        hand = demo.s[0] + 0.003 * max(0, tick - 10) * torch.tensor([1.0, -1.0], dtype=F64)
        A, b = demo.A.clone(), demo.b.clone()
        b[1] = hand
        A[1] = rotation(0.05 * max(0, tick - 20))
        plan = policy.replan(x, v, hand, A, b, validate=tick % 2 == 0)
        y = model.observations(x[None], hand[None], A, b)[0]
        filtered = reference_filter.step(y).probs
        probs = reference_filter.predict(100)
        states = probs.argmax(-1)
        now = int(filtered.argmax())
        elapsed = elapsed + 1 if now == current else 0
        current = now
        phi = phase_schedule(states, phase.durations, elapsed + 1 if int(states[0]) == now else None)
        world = frame_gaussians_to_world(*gmr(phase, states, phi), A, b)
        gains = solver.solve(world.loc, world.precision)
        torch.testing.assert_close(plan.filtered, filtered, rtol=0, atol=1e-12)
        torch.testing.assert_close(plan.probs, probs, rtol=0, atol=1e-10)
        assert torch.equal(plan.states, states)
        torch.testing.assert_close(plan.phi, phi, rtol=0, atol=1e-12)
        torch.testing.assert_close(plan.target, world.loc, rtol=0, atol=1e-12)
        torch.testing.assert_close(plan.target_cov, world.cov, rtol=1e-10, atol=1e-14)
        scale = gains.K.abs().max()
        torch.testing.assert_close(plan.K_P, gains.K_P, rtol=0, atol=1e-9 * scale)
        torch.testing.assert_close(plan.K_V, gains.K_V, rtol=0, atol=1e-9 * scale)
        torch.testing.assert_close(plan.feedforward, gains.k, rtol=0, atol=1e-9 * gains.k.abs().max())
        torch.testing.assert_close(plan.reference, tracking_reference(gains, world.loc)[0], rtol=0, atol=1e-9)
        # eq. 16 with the first step's gains is the optimal affine law u = k − K [x; v], with or
        # without the plan's precomputed first-step gain
        u = policy.control(plan, x + 0.01, v - 0.02)
        ref_u = gains.k[0] - gains.K[0] @ torch.cat([x + 0.01, v - 0.02])
        torch.testing.assert_close(u, ref_u, rtol=0, atol=1e-8 * ref_u.abs().max())
        torch.testing.assert_close(policy.control(plan._replace(gain=None), x + 0.01, v - 0.02), u,
                                   rtol=0, atol=1e-12 * ref_u.abs().max())
        seen.update(plan.states.tolist())
    assert len(seen) >= 2  # the plans went through a change of state


def test_static_targets_without_a_phase_model(fitted):
    data, model, _ = fitted
    demo = data.demos.demo(0)
    policy = ReplanningPolicy(model, None, horizon=30)
    plan = policy.replan(demo.x[0], torch.zeros(2, dtype=F64), demo.s[0], demo.A, demo.b)
    world = frame_gaussians_to_world(*static_targets(model, plan.states), demo.A, demo.b)
    torch.testing.assert_close(plan.target, world.loc, rtol=0, atol=1e-12)
    torch.testing.assert_close(plan.target_cov, world.cov, rtol=1e-10, atol=1e-14)


# ------------------------------------------------------------------------------ minimal intervention


def one_state_model(mean, cov, A=None, b=None):
    """K = 1, one frame, motor only: the policy's target is the frame Gaussian moved to the world."""
    model = SensorimotorHSMM(1, 1, 2, 0, 1000)
    model.dur_mean.fill_(900.0)  # the single segment outlasts every rollout here
    model.dur_std.fill_(20.0)
    model.means.copy_(mean[None])
    model.scale_tril.copy_(torch.linalg.cholesky(cov)[None])
    return model


def test_static_reachable_target_is_reached_and_held():
    A, b = rotation(0.4)[None] * 1.2, torch.tensor([[0.1, 0.05]], dtype=F64)
    mean = torch.tensor([0.2, -0.1], dtype=F64)
    model = one_state_model(mean, 1e-4 * torch.eye(2, dtype=F64))
    goal = A[0] @ mean + b[0]
    policy = ReplanningPolicy(model, None, horizon=50, mode="time-only")
    run = rollout(policy, PointMass(torch.zeros(2, dtype=F64)), 250, lambda _: None, lambda _: (A, b))
    assert float((run.x[0] - goal).norm()) > 0.2  # it had to move
    settled = run.t >= 2.0
    assert float((run.x[settled] - goal).norm(dim=-1).max()) < 1e-3
    assert float(run.v[settled].norm(dim=-1).max()) < 1e-3
    torch.testing.assert_close(run.targets[-1], goal.expand(50, 2), rtol=0, atol=1e-12)


def test_stiffness_decreases_as_the_target_variance_grows():
    x, v = torch.zeros(2, dtype=F64), torch.zeros(2, dtype=F64)
    eye, zero = torch.eye(2, dtype=F64)[None], torch.zeros(1, 2, dtype=F64)
    mean = torch.tensor([0.3, 0.1], dtype=F64)
    # anisotropic: precise along rot[:, 0], loose along rot[:, 1]
    rot = rotation(0.6)
    cov = rot @ torch.diag(torch.tensor([1e-4, 1e-1], dtype=F64)) @ rot.mT
    plan = ReplanningPolicy(one_state_model(mean, cov), None, mode="time-only").replan(x, v, None, eye, zero)
    local = rot.mT @ plan.K_P[0] @ rot
    assert float(local[0, 0]) > 2.0 * float(local[1, 1]) > 0
    assert abs(float(local[0, 1])) < 1e-6 * float(local[0, 0])
    # isotropic: stiffness falls monotonically with the variance
    stiffness = []
    for var in (1e-5, 1e-4, 1e-3, 1e-2, 1e-1):
        policy = ReplanningPolicy(one_state_model(mean, var * torch.eye(2, dtype=F64)), None, mode="time-only")
        stiffness.append(float(torch.linalg.eigvalsh(policy.replan(x, v, None, eye, zero).K_P[0]).min()))
    assert all(a > b for a, b in zip(stiffness, stiffness[1:]))
    assert stiffness[0] > 10 * stiffness[-1]


# ------------------------------------------------------------------------------ bad input


def test_bad_input_errors_name_the_argument(fitted):
    data, model, phase = fitted
    demo = data.demos.demo(0)
    policy = ReplanningPolicy(model, phase, horizon=20)
    x, v, s, A, b = demo.x[0], torch.zeros(2, dtype=F64), demo.s[0], demo.A, demo.b
    # a (1, 2) x is a batch of one situation (tests/test_policy_batch.py): v must then be (1, 2)
    with pytest.raises(ValueError, match=r"v has shape \(2,\); expected \(1, 2\) velocity for a batch of 1"):
        policy.replan(x[None], v, s, A, b)
    with pytest.raises(ValueError, match=r"x has shape \(1, 1, 2\); expected \(2,\)"):
        policy.replan(x[None, None], v, s, A, b)
    with pytest.raises(ValueError, match=r"v has shape \(3,\); expected \(2,\)"):
        policy.replan(x, torch.zeros(3, dtype=F64), s, A, b)
    with pytest.raises(ValueError, match=r"s has shape \(3,\); expected \(2,\) sensory values"):
        policy.replan(x, v, torch.zeros(3, dtype=F64), A, b)
    with pytest.raises(ValueError, match=r"s has shape \(\); expected \(2,\) sensory values"):
        policy.replan(x, v, None, A, b)
    with pytest.raises(ValueError, match=r"A has shape \(1, 2, 2\); expected \(2, 2, 2\)"):
        policy.replan(x, v, s, A[:1], b[:1])
    with pytest.raises(ValueError, match=r"b has shape \(2, 3\); expected \(\.\.\., 2, 2\)"):
        policy.replan(x, v, s, A, torch.zeros(2, 3, dtype=F64))
    singular = A.clone()
    singular[0] = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=F64)
    with pytest.raises(ValueError, match=r"A\[0\] is singular or ill-conditioned"):
        policy.replan(x, v, s, singular, b)
    for name, args in (("x", (x + float("nan"), v, s)), ("v", (x, v + float("inf"), s))):
        with pytest.raises(ValueError, match=rf"{name} contains NaN or inf"):
            policy.replan(*args, A, b)
    # a NaN sensory entry is a missing reading (tests/test_missing.py); inf is an error
    with pytest.raises(ValueError, match=r"s contains inf; a missing sensory entry is NaN"):
        policy.replan(x, v, s * float("inf"), A, b)
    # frames validated once are checked again after an in-place change
    frames_a, frames_b = A.clone(), b.clone()
    policy.replan(x, v, s, frames_a, frames_b)
    frames_a[1, 0] = frames_a[1, 1]
    with pytest.raises(ValueError, match=r"A\[1\] is singular or ill-conditioned"):
        policy.replan(x, v, s, frames_a, frames_b)
    frames_b[0, 0] = float("nan")
    frames_a[1] = torch.eye(2, dtype=F64)
    with pytest.raises(ValueError, match=r"b contains NaN or inf"):
        policy.replan(x, v, s, frames_a, frames_b)
    with pytest.raises(ValueError, match=r"phase has loc \(5, 2, 3\) and cov \(5, 2, 3, 3\); expected \(5, 1, 3\)"):
        ReplanningPolicy(SensorimotorHSMM(5, 1, 2, 2, 300), phase)
    for kwargs, pattern in ((dict(horizon=0), r"horizon must be an int >= 1; got 0"),
                            (dict(horizon=2.5), r"horizon must be an int >= 1; got 2.5"),
                            (dict(mode="psychic"), r"mode must be one of .*; got 'psychic'"),
                            (dict(dt=0.0), r"dt must be a positive float \(seconds\); got 0.0"),
                            (dict(observe="everything"), r"observe must be 'sensorimotor' or 'sensory'")):
        with pytest.raises(ValueError, match=pattern):
            ReplanningPolicy(model, phase, **kwargs)
    with pytest.raises(ValueError, match=r"mode 'sensory-constant' needs a model with sensory dimensions"):
        ReplanningPolicy(motor_only(model), phase, mode="sensory-constant")
    with pytest.raises(ValueError, match=r"observe='sensory' needs a model with sensory dimensions"):
        ReplanningPolicy(motor_only(model), phase, mode="transitions", observe="sensory")
    with pytest.raises(ValueError, match=r"n_ticks must be an int >= 1; got 0"):
        rollout(policy, PointMass(x), 0, lambda _: s, lambda _: (A, b))
    # the filter behind the policy: readings of the wrong size
    filt = Filter(model, predict_dims=model.sensory_dims)
    with pytest.raises(ValueError, match=r"y has shape \(2,\); expected \(6,\) for dims"):
        filt.step(torch.zeros(2, dtype=F64))
    filt.step(model.observations(x[None], s[None], A, b)[0])
    with pytest.raises(ValueError, match=r"y has shape \(3,\); expected \(2,\) for dims \[4, 5\]"):
        filt.predict(10, y=torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"horizon must be an int >= 1; got 0"):
        filt.predict(0)
    with pytest.raises(ValueError, match=r"mode must be one of .*; got 'sensory'"):
        filt.predict(10, mode="sensory")


def _clock_case():
    """A 3-state chain whose sensory reading names the state (the filter follows the Viterbi runs
    exactly), with HSMM duration means twice the demonstrated runs (what censored EM does to
    states the demos end in), and state 2 an end state; four demos with runs 40 / 50 / hold 60 ± 2."""
    m = SensorimotorHSMM(3, 2, 2, 1, 300)
    h = m
    inf = float("-inf")
    h.log_init.copy_(torch.tensor([0.0, inf, inf], dtype=F64))
    h.log_trans.copy_(torch.tensor([[inf, 0.0, inf], [inf, inf, 0.0], [0.0, inf, inf]], dtype=F64))
    h.dur_mean.copy_(torch.tensor([80.0, 100.0, 120.0], dtype=F64))
    h.dur_std.copy_(torch.tensor([8.0, 10.0, 12.0], dtype=F64))
    means = torch.zeros(3, 5, dtype=F64)
    means[:, 4] = torch.tensor([0.0, 10.0, 20.0], dtype=F64)
    h.means.copy_(means)
    h.scale_tril.copy_(torch.diag(torch.tensor([1.0] * 4 + [0.5], dtype=F64)).expand(3, 5, 5))
    h.set_params(h.params()._replace(log_end=torch.tensor([0.0, 0.0, 1.0], dtype=F64).log()))
    A = torch.eye(2, dtype=F64).expand(2, 2, 2).clone()
    b = torch.tensor([[0.0, 0.0], [0.5, 0.2]], dtype=F64)
    demos, ys, runs = [], [], []
    for n, (l0, l1, l2) in enumerate([(40, 50, 60), (42, 48, 62), (38, 52, 58), (41, 51, 61)]):
        z = torch.cat([torch.full((l,), k) for k, l in enumerate((l0, l1, l2))])
        T = z.shape[0]
        x = torch.stack([torch.linspace(0, 0.4, T, dtype=F64), torch.linspace(0, 0.1, T, dtype=F64)], -1)
        s = (10.0 * z).to(F64).unsqueeze(-1)
        demos.append((x, s))
        ys.append(m.observations(x, s, A, b))
        runs.append((l0, l1, l2))
    return m, A, b, demos, ys, runs


def _crossings(policy, demos, A, b):
    """Per demo and run: the tick at which φ of the current state reaches 1, minus the run's last
    tick (extrapolated along φ's line when the run ends first; None when φ does not move)."""
    out = []
    for x, s in demos:
        policy.reset()
        phis, current = [], []
        for t in range(x.shape[0]):
            plan = policy.replan(x[t], torch.zeros(2, dtype=F64), s[t], A, b)
            phis.append(float(plan.phi[0]))
            current.append(policy.current)
        path = torch.tensor(current)
        start, rows = 0, []
        for k in range(3):
            length = int((path == k).sum())
            end = start + length - 1
            hit = [t for t in range(start, end + 1) if current[t] == k and phis[t] >= 1 - 1e-12]
            if hit:
                rows.append((length, hit[0] - end))
            else:  # the run ends first: where φ's line (its last step) would reach 1
                rate = phis[end] - phis[end - 1]
                rows.append((length, (1 - phis[end]) / rate if rate > 0 else None))
            start += length
        out.append(rows)
    return out


def test_phi_crosses_one_where_the_demos_runs_end():
    model, A, b, demos, ys, runs = _clock_case()
    for y, r in zip(ys, runs):  # the sensory reading fixes the segmentation
        assert torch.equal(model.viterbi(y).path, torch.cat([torch.full((l,), k) for k, l in enumerate(r)]))
    phase = fit_phase(model, ys)
    # complete runs: their means; the end state's runs: their motion without the last few steps
    # within HOLD_FRACTION of the final position (the ramp has no hold; 5 % of it reads as one)
    torch.testing.assert_close(phase.durations[:2], torch.tensor([40.25, 50.25], dtype=F64))
    assert 0.9 * 60.25 <= float(phase.durations[2]) <= 60.25
    policy = ReplanningPolicy(model, phase, horizon=40, mode="transitions", observe="sensory")
    for rows in _crossings(policy, demos, A, b):
        for length, offset in rows:
            assert offset is not None and abs(offset) <= 0.1 * length, rows
    # the HSMM's duration means (twice the runs) would leave φ near 0 where the runs end
    old = ReplanningPolicy(model, phase._replace(durations=None), horizon=40, mode="transitions", observe="sensory")
    assert all(offset > 0.5 * length for rows in _crossings(old, demos, A, b) for length, offset in rows)
    # in the end state φ stays at 1 after its run length: the target is held, not extrapolated
    policy.reset()
    x, s = demos[0]
    for t in range(x.shape[0]):
        plan = policy.replan(x[t], torch.zeros(2, dtype=F64), s[t], A, b)
    assert policy.current == 2 and (plan.states == 2).all() and (plan.phi == 1).all()
    assert float(plan.phi.max()) <= 1.0


def test_policy_uses_only_public_names_of_the_filter_lqt_phase_and_model():
    # the seams of issue 16: the policy drives Filter, lqt, phase and the model through public names
    import ast
    import inspect

    import torchhsmm.policy as policy_module

    tree = ast.parse(inspect.getsource(policy_module))
    private = [(node.module, a.name) for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
               and node.module in ("online", "sensorimotor", "lqt", "phase") for a in node.names
               if a.name.startswith("_")]
    assert private == []
    reached = [ast.unparse(node) for node in ast.walk(tree) if isinstance(node, ast.Attribute)
               and node.attr.startswith("_") and not node.attr.startswith("__")
               and ast.unparse(node.value) in ("self.filter", "self.model", "model", "self.solver")]
    assert reached == []


def test_plan_repr_is_a_summary():
    from torchhsmm.policy import Plan

    H, d = 6, 2
    states = torch.tensor([0, 0, 1, 1, 1, 2])
    plan = Plan(torch.tensor([0.9, 0.1, 0.0], dtype=F64), torch.zeros(H, 3, dtype=F64), states,
                torch.linspace(-1, 1, H, dtype=F64), torch.full((H, d), 0.25, dtype=F64), torch.zeros(H, d, d, dtype=F64),
                torch.zeros(H, d, d, dtype=F64), torch.zeros(H, d, d, dtype=F64), torch.zeros(H, d, dtype=F64),
                torch.zeros(2 * d, dtype=F64), missing_ticks=3, hold=True)
    assert repr(plan) == ("Plan(H=6, now=0 (p=0.900), planned states [0, 1, 2], phi -1.00..1.00, "
                          "target[0]=[0.25, 0.25], missing_ticks=3, hold)")


def test_rollout_on_the_compiled_kernels_equals_the_torch_reference(fitted):
    """The whole loop (filter step, prediction, Riccati sweep) compiled against the pure-torch
    kernels (blocked prediction, blocked Riccati): the same states and φ, gains and trajectory
    to 1e-12 (relative to their largest entries) in float64."""
    from torchhsmm import kernels

    if kernels.get_backend() != "cpp":
        pytest.skip("the compiled kernels could not be built on this machine")
    data, model, phase = fitted
    demo = data.demos.demo(0)
    runs = {}
    for backend in ("torch", "cpp"):
        with kernels.use_backend(backend):
            policy = ReplanningPolicy(model, phase, horizon=60)
            runs[backend] = rollout(policy, PointMass(demo.x[0], dt=policy.dt / 5), 40, lambda t: demo.s[0],
                                    lambda t: (demo.A, demo.b))
    ref, got = runs["torch"], runs["cpp"]
    assert torch.equal(got.states, ref.states)
    torch.testing.assert_close(got.phi, ref.phi, rtol=0, atol=1e-12)
    for name in ("K_P", "K_V", "reference", "x", "u"):
        want = getattr(ref, name)
        torch.testing.assert_close(getattr(got, name), want, rtol=0, atol=1e-12 * float(want.abs().max()))
