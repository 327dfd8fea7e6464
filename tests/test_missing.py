"""Missing readings (issue 15 §1): marginal emissions, the masked filter step, batch inference with
``missing="marginalise"`` and the policy through a sensor dropout."""

import math
import warnings

import pytest
import torch
from test_messages import brute_force
from test_online import random_model

from torchhsmm.gaussian import emission_log_prob, marginal, masked_emission_log_prob
from torchhsmm.messages import filter_messages
from torchhsmm.online import Filter
from torchhsmm.policy import ReplanningPolicy, rollout

F64 = torch.float64
NAN = float("nan")


def written_out_log_density(x, mean, cov, observed):
    """log N(x_o | μ_o, Σ_oo) from the sub-covariance, with an explicit inverse and determinant
    (the oracle: the library never inverts)."""
    o = observed.nonzero().flatten()
    if o.numel() == 0:
        return torch.zeros((), dtype=x.dtype)
    r = x[o] - mean[o]
    S = cov[o][:, o]
    return -0.5 * (r @ torch.linalg.inv(S) @ r + o.numel() * math.log(2 * math.pi) + torch.logdet(S))


def oracle_log_emit(m, x):
    """(T, K) marginal emission log-densities, one written-out density per step and state."""
    cov = m.covariances
    T, K = x.shape[0], m.n_states
    out = torch.empty(T, K, dtype=F64)
    for t in range(T):
        seen = ~torch.isnan(x[t])
        for k in range(K):
            out[t, k] = written_out_log_density(x[t], m.means[k], cov[k], seen)
    return out


def gappy(x, seed=0):
    """x with a few entries dropped, one step fully missing and one pattern repeated."""
    x = x.clone()
    g = torch.Generator().manual_seed(seed)
    drop = torch.rand(x.shape, generator=g) < 0.3
    x[drop] = NAN
    x[1] = NAN
    x[-1, 0] = NAN
    return x


# ------------------------------------------------------------------------------ the marginal


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_marginal_factor_is_the_cholesky_of_the_sub_covariance(dtype):
    m = random_model(K=3, n=4, seed=1)
    L = m.scale_tril.to(dtype)
    cov = (m.scale_tril @ m.scale_tril.mT)  # float64 reference
    tol = dict(rtol=0, atol=1e-12) if dtype == F64 else dict(rtol=0, atol=2e-6)
    for pattern in ([True, False, True, True], [False, False, False, True], [False, True, True, False],
                    [True, True, False, False]):
        obs = torch.tensor(pattern)
        loc_o, L_o = marginal(m.means.to(dtype), L, obs)
        assert loc_o.dtype == dtype and L_o.dtype == dtype
        o = obs.nonzero().flatten()
        torch.testing.assert_close(L_o.to(F64), torch.linalg.cholesky(cov[:, o][:, :, o]), **tol)
        torch.testing.assert_close(loc_o, m.means.to(dtype)[:, o])
        assert bool((torch.diagonal(L_o, dim1=-2, dim2=-1) > 0).all())
        assert torch.equal(L_o, L_o.tril())
    # leading dimensions: L's own leading block
    loc_o, L_o = marginal(m.means, m.scale_tril, torch.tensor([True, True, False, False]))
    torch.testing.assert_close(L_o, m.scale_tril[:, :2, :2], rtol=0, atol=1e-14)


def test_masked_emission_against_the_written_out_marginal_density_and_its_gradient():
    m = random_model(K=3, n=4, seed=2)
    x, _ = m.sample(12, generator=torch.Generator().manual_seed(3))
    x = gappy(x)
    got = masked_emission_log_prob(torch.nan_to_num(x, nan=123.0), m.means, m.scale_tril, ~torch.isnan(x))
    torch.testing.assert_close(got, oracle_log_emit(m, x), rtol=0, atol=1e-11)
    assert bool((got[1] == 0).all())  # the fully missing step
    # with everything observed: the plain emission density
    full, _ = m.sample(5, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(masked_emission_log_prob(full, m.means, m.scale_tril, torch.ones(5, 4, dtype=torch.bool)),
                               emission_log_prob(full, m.means, m.scale_tril), rtol=0, atol=1e-13)
    # autograd through the QR marginal (the gradient of an inference objective with gaps)
    X, obs = torch.nan_to_num(x[:6]), ~torch.isnan(x[:6])
    means = m.means.clone().requires_grad_()
    L = m.scale_tril.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda mu, l: masked_emission_log_prob(X, mu, l.tril(), obs), (means, L))


def test_marginal_and_masked_emission_errors_name_the_argument():
    m = random_model(K=2, n=3)
    with pytest.raises(TypeError, match=r"observed must be a torch.bool tensor \(True = observed\); got dtype torch.int64"):
        marginal(m.means, m.scale_tril, torch.tensor([1, 0, 1]))
    with pytest.raises(ValueError, match=r"observed has shape \(2,\); expected \(\.\.\., 3\)"):
        marginal(m.means, m.scale_tril, torch.tensor([True, False]))
    with pytest.raises(ValueError, match=r"observed has no True entry"):
        marginal(m.means, m.scale_tril, torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"observed has shape \(4, 3\); expected \(5, 3\) like X"):
        masked_emission_log_prob(torch.zeros(5, 3, dtype=F64), m.means, m.scale_tril, torch.ones(4, 3, dtype=torch.bool))


# ------------------------------------------------------------------------------ batch inference


@pytest.mark.usefixtures("kernel_backend")
def test_batch_inference_with_gaps_matches_enumeration_with_the_marginal_density():
    """log_prob, posterior and viterbi with missing="marginalise" against enumeration over every
    state sequence (≡ segmentation) with the written-out marginal emission density."""
    m = random_model(K=3, n=3, D=3, seed=5)
    x, _ = m.sample(6, generator=torch.Generator().manual_seed(6))
    x = gappy(x, seed=1)
    log_emit = oracle_log_emit(m, x)
    logz, marg, trans, dur, path, score = brute_force(m.log_init, m.log_trans, m.log_duration(), log_emit, censored=True)
    torch.testing.assert_close(m.log_emissions(x, missing="marginalise"), log_emit, rtol=0, atol=1e-11)
    torch.testing.assert_close(m.log_prob(x, missing="marginalise"), logz, rtol=0, atol=1e-10)
    post = m.posterior(x, missing="marginalise")
    torch.testing.assert_close(post.state_marginals, marg, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.expected_durations, dur, rtol=0, atol=1e-10)
    vit = m.viterbi(x, missing="marginalise")
    assert torch.equal(vit.path, path)
    torch.testing.assert_close(vit.log_prob, score, rtol=0, atol=1e-10)
    # a padded batch: the gaps of each sequence, NaN padding beyond its length ignored
    batch = torch.stack([x, torch.cat([x[:4], torch.full((2, 3), NAN, dtype=F64)])])
    lp = m.log_prob(batch, lengths=torch.tensor([6, 4]), missing="marginalise")
    torch.testing.assert_close(lp[1], m.log_prob(x[:4], missing="marginalise"), rtol=0, atol=1e-12)
    # the sub-dimension path (eq. 13 emissions) with gaps
    sub = m.log_emissions(x[:, [0, 2]], dims=[0, 2], missing="marginalise")
    torch.testing.assert_close(sub, oracle_log_emit(m, torch.stack([x[:, 0], torch.full_like(x[:, 0], NAN), x[:, 2]], -1)),
                               rtol=0, atol=1e-11)


def test_batch_nan_is_an_error_by_default_and_fit_takes_complete_data_only():
    m = random_model(K=2, n=3)
    x = torch.zeros(4, 3, dtype=F64)
    x[1, 0] = NAN
    for call in (m.log_prob, m.posterior, m.viterbi, m.log_emissions):
        with pytest.raises(ValueError, match=r"x contains NaN or inf \(for data with gaps marked by NaN pass missing='marginalise'\)"):
            call(x)
    with pytest.raises(ValueError, match=r"missing must be one of \('error', 'marginalise'\); got 'drop'"):
        m.log_prob(x, missing="drop")
    x[2, 1] = float("inf")
    with pytest.raises(ValueError, match=r"x contains inf; with missing='marginalise' a missing entry is NaN"):
        m.log_prob(x, missing="marginalise")
    with pytest.raises(ValueError, match=r"fit takes missing='error' only; got missing='marginalise'"):
        m.fit([torch.zeros(5, 3, dtype=F64)], missing="marginalise", generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"demos\[0\] contains NaN or inf; fit needs complete demonstrations"):
        m.fit([x], generator=torch.Generator().manual_seed(0))


# ------------------------------------------------------------------------------ the online filter


@pytest.mark.usefixtures("kernel_backend")
def test_filter_step_with_gaps_matches_enumeration_of_prefixes():
    m = random_model(K=3, n=3, D=3, seed=7)
    x, _ = m.sample(5, generator=torch.Generator().manual_seed(8))
    x = gappy(x, seed=2)
    log_emit = oracle_log_emit(m, x)
    f = Filter(m)
    total = torch.zeros((), dtype=F64)
    for t in range(5):
        out = f.step(x[t])
        logz, marg, *_ = brute_force(m.log_init, m.log_trans, m.log_duration(), log_emit[: t + 1], censored=True)
        torch.testing.assert_close(out.probs, marg[t], rtol=0, atol=1e-10)
        total = total + out.log_increment
        torch.testing.assert_close(total, logz, rtol=0, atol=1e-10)
    # the offline messages on the marginalised emissions give the same filter at every t
    offline = filter_messages(m.log_init, m.log_trans, m.log_duration(), m.log_emissions(x, missing="marginalise"))
    torch.testing.assert_close(out.probs, offline.filtered[-1], rtol=0, atol=1e-12)


@pytest.mark.usefixtures("kernel_backend")
def test_observed_mask_equals_nan_entries_and_the_pattern_is_cached():
    m = random_model(K=4, n=3, seed=9)
    x, _ = m.sample(10, generator=torch.Generator().manual_seed(10))
    mask = torch.tensor([True, False, True])
    by_nan, by_mask = Filter(m), Filter(m)
    for t in range(10):
        y = x[t].clone()
        a = by_nan.step(torch.where(mask, y, torch.full_like(y, NAN)))
        b = by_mask.step(torch.where(mask, y, torch.full_like(y, 1e300)), observed=mask)  # unobserved: never read
        assert torch.equal(a.probs, b.probs) and torch.equal(a.log_increment, b.log_increment)
    assert set(by_nan._emission) == {(0, 1, 2), (0, 2)}  # the filter's dims and the one dropout pattern, kept
    # last_y holds the last valid value of each dimension
    assert torch.equal(by_mask.last_y[[0, 2]], x[9, [0, 2]]) and math.isnan(float(by_mask.last_y[1]))


@pytest.mark.usefixtures("kernel_backend")
def test_a_fully_missing_step_is_the_duration_only_step():
    m = random_model(K=4, n=3, seed=11)
    x, _ = m.sample(8, generator=torch.Generator().manual_seed(12))
    filters = [Filter(m) for _ in range(3)]
    for t in range(8):
        if t in (3, 4, 6):  # nothing observed: NaN everywhere, an all-False mask, or no observation at all
            outs = [filters[0].step(torch.full((3,), NAN, dtype=F64)),
                    filters[1].step(x[t], observed=torch.zeros(3, dtype=torch.bool)),
                    filters[2].step(None)]
            for out in outs:  # log p(nothing) = 0, up to the rounding of the renormalised mass
                assert abs(float(out.log_increment)) <= 4 * torch.finfo(F64).eps
        else:
            outs = [f.step(x[t]) for f in filters]
        for f, out in zip(filters[1:], outs[1:]):
            assert torch.equal(out.probs, outs[0].probs)
            assert torch.equal(f.table, filters[0].table)
    # and it is the offline step with a zero log-emission row
    log_emit = m.log_emissions(x)
    log_emit[[3, 4, 6]] = 0.0
    offline = filter_messages(m.log_init, m.log_trans, m.log_duration(), log_emit)
    torch.testing.assert_close(outs[0].probs, offline.filtered[-1], rtol=0, atol=1e-12)


@pytest.mark.usefixtures("kernel_backend")
def test_prediction_holds_the_last_valid_reading():
    m = random_model(groups={"motor": [0, 1], "sensory": [2]}, seed=13)
    x, _ = m.sample(10, generator=torch.Generator().manual_seed(14))
    f = Filter(m)
    for t in range(10):
        y = x[t].clone()
        if t >= 6:
            y[2] = NAN  # the sensory entry drops out after t = 5
        f.step(y)
    held = f.predict(20)
    torch.testing.assert_close(held, f.predict(20, y=x[5, 2:]), rtol=0, atol=0)
    # a missing explicit reading: durations alone
    torch.testing.assert_close(f.predict(20, y=torch.tensor([NAN], dtype=F64)), f.predict(20, mode="transitions"),
                               rtol=0, atol=0)


def test_filter_mask_errors_name_the_argument():
    m = random_model()
    f = Filter(m)
    y = torch.zeros(3, dtype=F64)
    with pytest.raises(TypeError, match=r"observed must be a torch.bool tensor \(True = observed\); got dtype torch.float64"):
        f.step(y, observed=torch.ones(3, dtype=F64))
    with pytest.raises(TypeError, match=r"observed must be a torch.bool tensor of shape \(\.\.\., 3\); got list"):
        f.step(y, observed=[True, True, False])
    with pytest.raises(ValueError, match=r"observed has shape \(2,\); expected \(\.\.\., 3\)"):
        f.step(y, observed=torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"observed has shape \(2, 3\); expected \(3,\) like y"):
        f.step(y, observed=torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"y contains NaN or inf at entries \[1\] that observed marks as observed"):
        f.step(torch.tensor([0.0, NAN, 0.0], dtype=F64), observed=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"y contains inf at entries \[2\]; a missing entry is NaN"):
        f.step(torch.tensor([0.0, 0.0, -float("inf")], dtype=F64))
    with pytest.raises(ValueError, match=r"observed was given without y"):
        f.step(None, observed=torch.ones(3, dtype=torch.bool))
    assert f.t == 0  # no error advanced the filter
    f.step(y)
    with pytest.raises(ValueError, match=r"y contains inf; a missing entry is NaN"):
        f.predict(5, y=torch.tensor([0.0, float("inf"), 0.0], dtype=F64))


@pytest.mark.usefixtures("kernel_backend")
def test_float32_filter_and_batch_path_with_gaps():
    m64 = random_model(K=3, n=3, D=12, seed=15)
    m32 = random_model(K=3, n=3, D=12, seed=15).to(torch.float32)
    x, _ = m64.sample(30, generator=torch.Generator().manual_seed(16))
    x = gappy(x, seed=3)
    f64, f32 = Filter(m64), Filter(m32)
    for t in range(30):
        a, b = f64.step(x[t]), f32.step(x[t].float())
        assert b.probs.dtype == torch.float32
        torch.testing.assert_close(b.probs.double(), a.probs, rtol=0, atol=1e-4)
    lp32 = m32.log_prob(x.float(), missing="marginalise")
    assert lp32.dtype == torch.float32
    torch.testing.assert_close(lp32.double(), m64.log_prob(x, missing="marginalise"), rtol=1e-5, atol=0)


# ------------------------------------------------------------------------------ the policy through a dropout


@pytest.fixture(scope="module")
def dressing():
    """The quick dressing experiment's model (3 dressing + 2 waiting demos, K = 10), as the harness fits it."""
    from experiments._harness import Settings, duration_bound, fit_skill
    from experiments.dressing import synthetic_task
    from experiments.tasks.dressing import synthetic_dressing

    demos = synthetic_dressing(3, 2, task=synthetic_task(True), generator=torch.Generator().manual_seed(0)).demos
    cfg = Settings(n_states=10, max_duration=duration_bound(demos), reg_motor=0.01, reg_sensory=0.3, restarts=3,
                   control_weight=1e-3, horizon=100)
    model, phase, _, _ = fit_skill(demos, list(range(demos.n_demos)), cfg, seed=0)
    return demos, cfg, model, phase


def _dropout(s0, start, length):
    nan = torch.full_like(s0, NAN)
    return lambda t: nan if start <= t < start + length - 1e-9 else s0


@pytest.mark.parametrize("observe", ["sensory", "sensorimotor"])
def test_dressing_rollout_with_a_half_second_dropout_stays_within_2_cm(dressing, observe):
    """The hand reading drops out for 0.5 s (50 ticks) during the reach, the dwell or the arm phase.

    Measured (quick model, demo 0, 239 ticks), max / final distance to the uninterrupted rollout:
    observe="sensory": start 0.5 s 0.28 / 0.00 cm, 0.9 s 0.60 / 0.12 cm, 1.5 s 1.16 / 0.23 cm;
    observe="sensorimotor": 0.44 / 0.00, 0.07 / 0.00, 0.03 / 0.00 cm. The issue's bound, 2 cm,
    holds with margin.
    """
    from experiments._harness import reproduce

    demos, cfg, model, phase = dressing
    s0 = demos.demo(0).s[0]
    ref, _ = reproduce(model, phase, demos, 0, mode="sensory-constant", observe=observe, cfg=cfg)
    assert ref.missing_ticks.max() == 0 and not bool(ref.hold.any())
    for start in (0.5, 0.9, 1.5):
        out, _ = reproduce(model, phase, demos, 0, mode="sensory-constant", observe=observe, cfg=cfg,
                           sensory=_dropout(s0, start, 0.5))
        dist = (out.x - ref.x).norm(dim=-1)
        assert float(dist.max()) < 0.02 and float(dist[-1]) < 0.02, (start, float(dist.max()), float(dist[-1]))
        assert int(out.missing_ticks.max()) == 50 and not bool(out.hold.any())  # 0.5 s < max_missing_s = 1 s
        assert int(out.missing_ticks[-1]) == 0  # the reading came back


def test_dressing_rollout_feeding_a_wrong_reading_instead_is_far_off(dressing):
    """The counterpart that shows the 2 cm test can fail: the same 0.5 s window filled with a reading
    out of reach (the waiting option's hand) moves the robot far from the uninterrupted path."""
    from experiments._harness import reproduce

    demos, cfg, model, phase = dressing
    s0, far = demos.demo(0).s[0], demos.demo(4).s[0]
    ref, _ = reproduce(model, phase, demos, 0, mode="sensory-constant", observe="sensory", cfg=cfg)
    out, _ = reproduce(model, phase, demos, 0, mode="sensory-constant", observe="sensory", cfg=cfg,
                       sensory=lambda t: far if 0.5 <= t < 1.0 else s0)
    assert float((out.x - ref.x).norm(dim=-1).max()) > 0.02


def test_a_dropout_longer_than_max_missing_s_ends_in_the_safe_hold(dressing):
    """The reading drops out at 0.6 s (mid-reach) for good; after max_missing_s = 0.3 s the plans
    are the safe hold: K^P = 0, damping only, so the speed never rises above its value when the
    hold starts and decays as e^(−c t).

    Measured: hold from tick 90 (0.90 s, the 31st missing tick), speed 0.448 m/s at the hold's
    start and at most that during it, 9.1e-7 m/s after 1.3 s of hold; the robot travels 4.39 cm
    while braking (bound v0 / c = 4.48 cm).
    """
    demos, cfg, model, phase = dressing
    demo = demos.demo(0)
    dt, c = demos.dt, 10.0
    policy = ReplanningPolicy(model, phase, dt=dt, horizon=cfg.horizon, control_weight=cfg.control_weight,
                              observe="sensory", max_missing_s=0.3, hold_damping=c)
    from torchhsmm.policy import PointMass

    plant = PointMass(demo.x[0], dt=dt / 5)
    out = rollout(policy, plant, 220, _dropout(demo.s[0], 0.6, 10.0), lambda t: (demo.A, demo.b), substeps=5)
    first = int(out.hold.nonzero()[0])
    assert first == 60 + 30  # ticks 60..89 (0.3 s) missing and planned as usual, the 31st missing tick holds
    assert bool(out.hold[first:].all()) and not bool(out.hold[:first].any())
    assert out.missing_ticks[first] == 31
    speed = out.v.norm(dim=-1)
    v0 = float(speed[5 * first])
    assert v0 > 0.05  # the hold starts while the robot moves (otherwise the test shows nothing)
    hold_speed = speed[5 * first:]
    assert float(hold_speed.max()) <= v0 * (1 + 1e-12)
    elapsed = torch.arange(hold_speed.shape[0], dtype=F64) * dt / 5
    assert bool((hold_speed <= v0 * torch.exp(-c * elapsed) * 1.02 + 1e-12).all())
    assert float(hold_speed[-1]) < 1e-5
    travel = float((out.x[-1] - out.x[5 * first]).norm())
    assert travel <= v0 / c * 1.001
    # the hold plans: target at the current position, no stiffness, damping c
    assert torch.equal(out.K_P[first:], torch.zeros_like(out.K_P[first:]))
    torch.testing.assert_close(out.K_V[-1], c * torch.eye(2, dtype=F64))
    torch.testing.assert_close(out.reference[-1, :2], out.x[-5], rtol=0, atol=0)


def test_policy_filters_on_what_it_has_and_predicts_with_the_held_reading(dressing):
    """One entry of the hand reading missing: the policy's filter step is Filter.step on the
    observation with that entry NaN, and its prediction holds the last valid reading (eq. 13)."""
    demos, cfg, model, phase = dressing
    demo = demos.demo(0)
    policy = ReplanningPolicy(model, phase, horizon=30, observe="sensorimotor")
    twin = Filter(model, predict_dims=model.sensory_dims)
    x, v = demo.x[0], torch.zeros(2, dtype=F64)
    for t in range(12):
        s = demo.s[t].clone()
        if t >= 8:
            s[1] = NAN
        plan = policy.replan(x, v, s, demo.A, demo.b)
        xi = torch.linalg.solve(demo.A, (x - demo.b).unsqueeze(-1)).reshape(-1)
        ref = twin.step(torch.cat([xi, s]))
        torch.testing.assert_close(plan.filtered, ref.probs, rtol=0, atol=1e-12)
        assert plan.missing_ticks == max(0, t - 7)
    held = demo.s[11].clone()  # entry 0 observed at t = 11, entry 1 last seen at t = 7
    held[1] = demo.s[7, 1]
    torch.testing.assert_close(plan.probs, twin.predict(30, y=held), rtol=0, atol=1e-12)


def test_policy_missing_arguments_are_checked(dressing):
    demos, cfg, model, phase = dressing
    for kwargs, pattern in ((dict(max_missing_s=-0.1), r"max_missing_s must be None or a float >= 0 \(seconds\); got -0.1"),
                            (dict(max_missing_s="1"), r"max_missing_s must be None or a float >= 0"),
                            (dict(hold_damping=0.0), r"hold_damping must be a positive finite float \(1/s\); got 0.0")):
        with pytest.raises(ValueError, match=pattern):
            ReplanningPolicy(model, phase, **kwargs)
    # max_missing_s=None never holds
    demo = demos.demo(0)
    policy = ReplanningPolicy(model, phase, horizon=20, observe="sensory", max_missing_s=None)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(150):
            plan = policy.replan(demo.x[0], torch.zeros(2, dtype=F64), torch.full((2,), NAN, dtype=F64), demo.A, demo.b)
    assert plan.missing_ticks == 150 and not plan.hold


def test_safe_hold_of_a_velocity_model_targets_the_position_at_rest():
    """With [position, velocity] blocks the hold's targets are full states [x, 0] and the control
    is still u = −c v; the plan resumes tracking (K^P > 0) once the reading is back."""
    from experiments.tasks.dressing import synthetic_dressing
    from torchhsmm.phase import fit_phase
    from torchhsmm.policy import PointMass
    from torchhsmm.sensorimotor import SensorimotorHSMM

    data = synthetic_dressing(3, 2, generator=torch.Generator().manual_seed(0))
    model = SensorimotorHSMM(5, 2, 2, 2, 300, velocity=True)
    ys = model.demo_observations(data.demos)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="durations of states", category=RuntimeWarning)
        model.fit(ys, reg=model.regularisation(0.01, 0.02, velocity=0.05), n_restarts=2, max_iter=20,
                  generator=torch.Generator().manual_seed(0), verbose=False)
    demo = data.demos.demo(0)
    policy = ReplanningPolicy(model, fit_phase(model, ys), horizon=30, observe="sensorimotor", max_missing_s=0.05,
                              hold_damping=4.0)
    plant = PointMass(demo.x[0], dt=0.002)
    out = rollout(policy, plant, 90, _dropout(demo.s[0], 0.3, 0.3), lambda t: (demo.A, demo.b), substeps=5)
    hold = out.hold
    assert hold.tolist() == [False] * 35 + [True] * 25 + [False] * 30  # ticks 30..34 missing and planned, 35..59 held
    first = 35
    x_hold = out.x[5 * first]
    torch.testing.assert_close(out.targets[first, :, :2], x_hold.expand(30, 2), rtol=0, atol=0)
    assert torch.equal(out.targets[first, :, 2:], torch.zeros(30, 2, dtype=F64))
    torch.testing.assert_close(out.u[5 * first], -4.0 * out.v[5 * first], rtol=0, atol=1e-15)
    assert float(torch.linalg.matrix_norm(out.K_P[60])) > 0  # tracking again after the dropout
