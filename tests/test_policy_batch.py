"""Tests of the batched policy: B situations (and B stacked models) per tick equal B single rollouts."""

import math
import warnings
from pathlib import Path

import pytest
import torch

from experiments.tasks.dressing import synthetic_dressing
from torchhsmm import kernels
from torchhsmm.online import Filter, FilterBatch
from torchhsmm.phase import PhaseModel, fit_phase
from torchhsmm.policy import PointMass, ReplanningPolicy, rollout
from torchhsmm.sensorimotor import SensorimotorHSMM

F64 = torch.float64
RECORDED = Path(__file__).parent / "data" / "policy_single_rollout.pt"
COMPARED = ("x", "v", "u", "filtered", "phi", "K_P", "K_V", "reference", "targets", "target_cov")


@pytest.fixture(scope="module")
def data():
    return synthetic_dressing(3, 2, generator=torch.Generator().manual_seed(0))


def _fit(data, train, max_duration, n_states=4):
    model = SensorimotorHSMM(n_states, 2, 2, 2, max_duration)
    ys = model.demo_observations(data.demos)
    ys = [ys[n] for n in train]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # short EM on few demos: convergence notes
        model.fit(ys, reg=model.regularisation(0.01, 0.02), n_restarts=1, max_iter=10,
                  generator=torch.Generator().manual_seed(0), verbose=False)
    return model, fit_phase(model, ys)


@pytest.fixture(scope="module")
def folds(data):
    """Two models of different folds with different Dmax (120, 90) and different end states."""
    a = _fit(data, [0, 1, 2, 3, 4], 120)
    b = _fit(data, [0, 1, 3], 90)
    ends = [set((m.log_end.exp() >= 0.05).nonzero().flatten().tolist()) for m, _ in (a, b)]
    assert bool(a[0].has_end) and bool(b[0].has_end) and ends[0] != ends[1], ends  # padding is exercised
    return a, b


def _situation(data, n, dropout=None):
    """Demo n's start, frames and held first reading; dropout (t0, t1): s is NaN in [t0, t1)."""
    demo = data.demos.demo(n)
    s0 = demo.s[0].clone()
    missing = torch.full_like(s0, math.nan)

    def sensory(t):
        return missing if dropout is not None and dropout[0] <= t < dropout[1] else s0
    return demo, sensory


def _single(model, phase, data, n, ticks, dropout=None, **kwargs):
    demo, sensory = _situation(data, n, dropout)
    policy = ReplanningPolicy(model, phase, **kwargs)
    return rollout(policy, PointMass(demo.x[0], dt=policy.dt / 5), ticks, sensory, lambda t: (demo.A, demo.b))


def _batched(policy, data, ns, ticks, dropouts=None):
    dropouts = dropouts or [None] * len(ns)
    parts = [_situation(data, n, dr) for n, dr in zip(ns, dropouts)]
    A = torch.stack([demo.A for demo, _ in parts])
    b = torch.stack([demo.b for demo, _ in parts])
    x0 = torch.stack([demo.x[0] for demo, _ in parts])
    plant = PointMass(x0, dt=policy.dt / 5)
    return rollout(policy, plant, ticks, lambda t: torch.stack([f(t) for _, f in parts]), lambda t: (A, b))


def assert_same_rollout(got, want, tol=1e-12):
    """The same discrete decisions, every record within tol of its largest entry (float64)."""
    assert torch.equal(got.states, want.states)
    assert torch.equal(got.missing_ticks, want.missing_ticks) and torch.equal(got.hold, want.hold)
    torch.testing.assert_close(got.t, want.t, rtol=0, atol=0)
    for name in COMPARED:
        a, b = getattr(got, name), getattr(want, name)
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, rtol=0, atol=tol * max(float(b.abs().max()), 1e-300), msg=name)


# ------------------------------------------------------------------------------ the single path


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_single_rollout_is_bit_for_bit_the_one_recorded_before_batching(backend):
    """The unbatched call (1-D x) keeps its code path: torch.equal against a rollout recorded with
    the policy as it was before the batched path (model, phase and situation stored with it;
    tools/record_policy_rollout.py wrote it)."""
    if backend == "cpp" and kernels.get_backend() != "cpp":
        pytest.skip("the compiled kernels could not be built on this machine")
    rec = torch.load(RECORDED)
    model = SensorimotorHSMM(*rec["args"])
    model.load_state_dict(rec["model"])
    phase = PhaseModel(**rec["phase"])
    s = rec["s"]

    def sensory(t):  # the recorded dropout of 3 ticks
        return torch.full_like(s, math.nan) if 0.1 <= t < 0.13 else s
    with kernels.use_backend(backend):
        policy = ReplanningPolicy(model, phase, horizon=40)
        got = rollout(policy, PointMass(rec["x0"], dt=policy.dt / 5), 30, sensory, lambda t: (rec["A"], rec["b"]))
    for name, want in rec[backend].items():
        assert torch.equal(getattr(got, name), want), name


# ------------------------------------------------------------------------------ batch == singles


@pytest.mark.parametrize("mode, observe", [("sensory-constant", "sensorimotor"), ("transitions", "sensory"),
                                           ("time-only", "sensorimotor")])
def test_a_batch_of_situations_equals_single_rollouts(data, folds, mode, observe, kernel_backend):
    """One model, B = 3 situations (starts, frames, readings): each element equals its single
    rollout to 1e-12; element 1 loses its reading for 0.06 s (NaN in s, marginalised: no hold)."""
    model, phase = folds[0]
    ns, ticks, dropouts = [0, 2, 1], 30, [None, (0.05, 0.11), None]
    kwargs = dict(horizon=40, mode=mode, observe=observe)
    got = _batched(ReplanningPolicy(model, phase, **kwargs), data, ns, ticks, dropouts)
    assert len(got) == 3
    for g, n, dr in zip(got, ns, dropouts):
        assert_same_rollout(g, _single(model, phase, data, n, ticks, dr, **kwargs))
    assert int(got[1].missing_ticks.max()) == 6 and not bool(got[0].missing_ticks.any())


def test_the_safe_hold_in_one_element_only(data, folds, kernel_backend):
    """A dropout longer than max_missing_s in element 0 alone: it holds (and brakes), the others
    plan as usual, and every element equals its single rollout."""
    model, phase = folds[0]
    kwargs = dict(horizon=30, max_missing_s=0.03)
    ns, dropouts = [0, 1], [(0.04, 0.16), None]
    got = _batched(ReplanningPolicy(model, phase, **kwargs), data, ns, 25, dropouts)
    for g, n, dr in zip(got, ns, dropouts):
        assert_same_rollout(g, _single(model, phase, data, n, 25, dr, **kwargs))
    assert bool(got[0].hold.any()) and not bool(got[1].hold.any())
    held = got[0].hold.nonzero().flatten()
    assert torch.equal(got[0].K_P[held], torch.zeros_like(got[0].K_P[held]))


def test_stacked_fold_models_with_mixed_lengths_equal_single_rollouts(data, folds, kernel_backend):
    """Stacked models of two folds (Dmax 120 and 90, different end states: padded tables) and
    per-element lengths: element i is model i's single rollout of its own length."""
    pairs = [folds[0], folds[1], folds[1], folds[0]]
    ns, lengths = [0, 1, 2, 4], [30, 18, 25, 7]
    policy = ReplanningPolicy.stack([ReplanningPolicy(m, p, horizon=40) for m, p in pairs])
    got = _batched(policy, data, ns, lengths)
    for g, (m, p), n, L in zip(got, pairs, ns, lengths):
        assert g.plan_t.shape == (L,) and g.x.shape == (5 * L, 2)
        assert_same_rollout(g, _single(m, p, data, n, L, horizon=40))


def test_a_shorter_element_is_masked_not_padded(data, folds):
    """An element that ends earlier keeps exactly its own ticks: the same record as in a batch
    where it runs as long as the others, cut at its length (nothing padded in)."""
    model, phase = folds[0]
    short = _batched(ReplanningPolicy(model, phase, horizon=30), data, [0, 1], [12, 20])
    full = _batched(ReplanningPolicy(model, phase, horizon=30), data, [0, 1], 20)
    assert short[0].x.shape[0] == 60 and full[0].x.shape[0] == 100
    for name in COMPARED + ("states", "t", "plan_t"):
        assert torch.equal(getattr(short[0], name), getattr(full[0], name)[:getattr(short[0], name).shape[0]]), name
        assert torch.equal(getattr(short[1], name), getattr(full[1], name)), name


def test_a_velocity_model_in_a_batch_with_a_hold_equals_single_rollouts(data, kernel_backend):
    """A velocity model (full-state targets [x̂^P, x̂^V], D = 2d): batch against singles, one
    element in the safe hold (its target is [x, 0])."""
    model = SensorimotorHSMM(3, 2, 2, 2, 80, velocity=True)
    ys = model.demo_observations(data.demos)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        model.fit(ys, reg=model.regularisation(0.01, 0.02, velocity=0.05), n_restarts=1, max_iter=8,
                  generator=torch.Generator().manual_seed(0), verbose=False)
    phase = fit_phase(model, ys, reg_velocity=0.05)
    kwargs = dict(horizon=25, max_missing_s=0.02)
    ns, dropouts = [1, 0], [None, (0.03, 0.12)]
    got = _batched(ReplanningPolicy(model, phase, **kwargs), data, ns, 18, dropouts)
    for g, n, dr in zip(got, ns, dropouts):
        assert g.targets.shape[-1] == 4
        assert_same_rollout(g, _single(model, phase, data, n, 18, dr, **kwargs))
    assert bool(got[1].hold.any()) and not bool(got[0].hold.any())


def test_a_batch_of_one_equals_the_single_rollout(data, folds, kernel_backend):
    model, phase = folds[1]
    (got,) = _batched(ReplanningPolicy(model, phase, horizon=40), data, [2], 20)
    assert_same_rollout(got, _single(model, phase, data, 2, 20, horizon=40))


# ------------------------------------------------------------------------------ the batched filter


def test_filter_batch_steps_and_predictions_equal_single_filters(folds, kernel_backend):
    """FilterBatch over two different models (padded rows and Dmax) against their own Filters:
    probabilities, log-increments and predictions to 1e-12, with a missing entry in one stream."""
    models = [m for m, _ in folds]
    filters = [Filter(m) for m in models]
    batch = FilterBatch([Filter(m) for m in models], 2)
    gen = torch.Generator().manual_seed(3)
    n = models[0].n_dims
    for t in range(12):
        y = torch.stack([m.means[t % m.n_states] for m in models]) + 0.02 * torch.randn(2, n, generator=gen, dtype=F64)
        if t in (4, 5):
            y[1, -1] = math.nan
        step = batch.step(y)
        for i, f in enumerate(filters):
            one = f.step(y[i])
            torch.testing.assert_close(step.probs[i], one.probs, rtol=0, atol=1e-12)
            torch.testing.assert_close(step.log_increment[i], one.log_increment, rtol=1e-12, atol=1e-12)
    factor = torch.stack([f.emission_factor(f.last_y[list(f.predict_dims)]) for f in filters])
    predicted = batch.predict_from(factor, 50)
    for i, f in enumerate(filters):
        torch.testing.assert_close(predicted[i], f.predict_from(factor[i], 50), rtol=0, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_batched_kernels_equal_per_stream_calls(kernel_backend, dtype):
    """kernels.filter_step and predict_steps with a leading batch against one call per stream
    (float32 too: the compiled path's per-stream offsets depend on the element size)."""
    gen = torch.Generator().manual_seed(1)
    B, K, D, H = 3, 4, 9, 6
    trans = torch.rand(B, K, K, generator=gen, dtype=F64).to(dtype)
    trans /= trans.sum(-1, keepdim=True)
    dur = torch.rand(B, K, D, generator=gen, dtype=F64).to(dtype)
    dur /= dur.sum(-1, keepdim=True)
    init = torch.rand(B, K, generator=gen, dtype=F64).to(dtype)
    init /= init.sum(-1, keepdim=True)
    table = None
    tol = 1e-14 if dtype == torch.float64 else 1e-6
    for t in range(5):
        le = torch.randn(B, K, generator=gen, dtype=F64).to(dtype)
        singles = [kernels.filter_step(None if table is None else table[i], init[i], trans[i], dur[i], le[i])
                   for i in range(B)]
        table, probs, inc = kernels.filter_step(table, init, trans, dur, le)
        for i, (tab, p, c) in enumerate(singles):
            torch.testing.assert_close(table[i], tab, rtol=0, atol=tol)
            torch.testing.assert_close(probs[i], p, rtol=0, atol=tol)
            assert abs(float(inc[i]) - c) <= 100 * tol
    assert table.dtype == probs.dtype == inc.dtype == dtype
    got = kernels.predict_steps(table, trans, dur, le, H)
    assert got.shape == (B, H, K) and got.dtype == dtype
    for i in range(B):
        torch.testing.assert_close(got[i], kernels.predict_steps(table[i], trans[i], dur[i], le[i], H), rtol=0, atol=tol)
    with pytest.raises(ValueError, match=r"init has shape \(4,\); expected \(3, 4\)"):
        kernels.filter_step(table, init[0], trans, dur, le)


# ------------------------------------------------------------------------------ bad input


def test_bad_batched_inputs_name_the_argument(data, folds):
    model, phase = folds[0]
    demo = data.demos.demo(0)
    policy = ReplanningPolicy(model, phase, horizon=10)
    x, s = demo.x[:2].clone(), demo.s[:2].clone()
    A, b = demo.A.expand(2, -1, -1, -1), demo.b.expand(2, -1, -1)
    with pytest.raises(ValueError, match=r"v has shape \(3, 2\); expected \(2, 2\) velocity for a batch of 2"):
        policy.replan(x, torch.zeros(3, 2, dtype=F64), s, A, b)
    with pytest.raises(ValueError, match=r"s has shape \(2,\); expected \(2, 2\) sensory values"):
        policy.replan(x, torch.zeros_like(x), s[0], A, b)
    with pytest.raises(ValueError, match=r"A has shape \(2, 2, 2\); expected \(2, 2, 2, 2\) frames"):
        policy.replan(x, torch.zeros_like(x), s, demo.A, b)
    with pytest.raises(ValueError, match=r"b has shape \(3, 2, 2\); expected \(2, 2, 2\)"):
        policy.replan(x, torch.zeros_like(x), s, A, demo.b.expand(3, -1, -1))
    with pytest.raises(ValueError, match="x contains NaN"):
        policy.replan(torch.full_like(x, math.nan), torch.zeros_like(x), s, A, b)
    policy.replan(x, torch.zeros_like(x), s, A, b)
    with pytest.raises(ValueError, match=r"x has a batch of 3 situations; expected 2 like the previous ticks"):
        policy.replan(demo.x[:3], torch.zeros(3, 2, dtype=F64), demo.s[:3], demo.A.expand(3, -1, -1, -1),
                      demo.b.expand(3, -1, -1))
    stacked = ReplanningPolicy.stack([ReplanningPolicy(m, p, horizon=10) for m, p in folds])
    with pytest.raises(ValueError, match=r"x has a batch of 3 situations; expected 2, one per stacked model"):
        stacked.replan(demo.x[:3], torch.zeros(3, 2, dtype=F64), demo.s[:3], demo.A.expand(3, -1, -1, -1),
                       demo.b.expand(3, -1, -1))
    with pytest.raises(ValueError, match=r"x has shape \(2,\); a stacked policy plans a batch of 2 situations"):
        stacked.replan(x[0], torch.zeros(2, dtype=F64), s[0], demo.A, demo.b)
    with pytest.raises(ValueError, match=r"policies\[1\] has horizon 11; expected 10 like policies\[0\]"):
        ReplanningPolicy.stack([ReplanningPolicy(model, phase, horizon=10), ReplanningPolicy(model, phase, horizon=11)])
    with pytest.raises(TypeError, match="policies must be a non-empty sequence of ReplanningPolicy"):
        ReplanningPolicy.stack([])
    plant = PointMass(x, dt=0.002)
    with pytest.raises(ValueError, match=r"n_ticks has 3 lengths; expected one per situation: B = 2"):
        rollout(policy, plant, [3, 4, 5], lambda t: s, lambda t: (A, b))
    with pytest.raises(ValueError, match=r"n_ticks must be an int >= 1 or B such ints"):
        rollout(policy, plant, [3, 0], lambda t: s, lambda t: (A, b))
    with pytest.raises(TypeError, match=r"position must be a floating \(d,\) or \(B, d\) torch.Tensor"):
        PointMass(torch.zeros(2, 2, 2, dtype=F64))


def test_batched_phase_schedule_is_the_single_one_row_by_row():
    """phase_schedule_batch_numpy against phase_schedule_numpy per row, bit for bit: runs cut by
    the horizon, continued first runs (elapsed), one-step runs and single-run plans."""
    import numpy as np

    from torchhsmm.phase import phase_schedule_batch_numpy, phase_schedule_numpy

    rng = np.random.default_rng(0)
    B, H, K = 40, 30, 5
    states = np.repeat(rng.integers(0, K, size=(B, H // 3)), 3, axis=1)
    states[::4] = rng.integers(0, K, size=(B // 4 + (B % 4 > 0), 1))  # single-run plans
    states[1::5, 7] = (states[1::5, 7] + 1) % K  # one-step runs
    expected = rng.uniform(0.5, 40.0, size=(B, K))
    elapsed = np.where(rng.random(B) < 0.5, rng.integers(0, 50, size=B), -1)
    got = phase_schedule_batch_numpy(states, expected, elapsed)
    for i in range(B):
        want = phase_schedule_numpy(states[i], expected[i], None if elapsed[i] < 0 else int(elapsed[i]))
        assert np.array_equal(got[i], want), i


# ------------------------------------------------------------------------------ the experiments' harness


@pytest.mark.parametrize("oracle", [False, True])
def test_harness_batched_reproductions_equal_the_single_ones(data, folds, oracle, kernel_backend):
    """experiments._harness: reproduce_batch / reproduce_oracle_batch of several demos (one model
    for all, and one fold model per demo) against reproduce / reproduce_oracle one demo at a time."""
    from experiments._harness import reproduce, reproduce_batch, reproduce_oracle, reproduce_oracle_batch

    demos, ns = data.demos, [0, 3, 1]
    kwargs = dict(horizon=30, control_weight=1e-3)
    for fits, ticks in ((folds[1], None if not oracle else 40), ([folds[0], folds[1], folds[0]], 40)):
        pairs = [fits] * len(ns) if isinstance(fits, tuple) else fits
        kwargs["n_ticks"] = ticks  # None: each demo its own length (slow: the whole demos)
        if oracle:
            got = reproduce_oracle_batch(fits, demos, ns, **kwargs)
            want = [reproduce_oracle(m, p, demos, n, **kwargs) for (m, p), n in zip(pairs, ns)]
        else:
            got = reproduce_batch(fits, demos, ns, mode="sensory-constant", observe="sensory", **kwargs)
            want = [reproduce(m, p, demos, n, mode="sensory-constant", observe="sensory", **kwargs)
                    for (m, p), n in zip(pairs, ns)]
        for (g_out, g_x), (w_out, w_x), n in zip(got, want, ns):
            assert g_x.shape == (demos.demo(n).x.shape[0] if ticks is None else ticks, 2)
            assert_same_rollout(g_out, w_out)
            torch.testing.assert_close(g_x, w_x, rtol=0, atol=1e-12 * float(w_x.abs().max()))
    with pytest.raises(ValueError, match=r"fits has 2 \(model, phase\) pairs; expected one, or one per demo of ns \(3\)"):
        reproduce_batch([folds[0], folds[1]], demos, ns, mode="time-only", observe="sensorimotor", horizon=30,
                        control_weight=1e-3)
