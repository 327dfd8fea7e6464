import math

import pytest
import torch

from test_messages import brute_force, random_params
from torchhsmm import kernels
from torchhsmm.messages import _end_weights, _prepare, filter_messages, forward_backward, viterbi

F64, F32 = torch.float64, torch.float32
NINF = float("-inf")


def test_exp_bound_comes_from_finfo():
    for dtype in (F64, F32):
        bound = kernels.exp_bound(dtype)
        assert bound == pytest.approx(-math.log(torch.finfo(dtype).tiny))
        assert math.isfinite(torch.tensor(bound, dtype=dtype).exp().item())
    assert kernels.work_dtype(F32) == F64 and kernels.work_dtype(F64) == F64


def test_set_backend_names_the_choices():
    with pytest.raises(ValueError, match=r"backend must be one of .*'auto', 'torch', 'cpp'.*got 'fortran'"):
        kernels.set_backend("fortran")
    with kernels.use_backend("torch"):
        assert kernels.get_backend() == "torch"


def cyclic_gap_case(gap, T, dtype, seed=0):
    """K = 3, Dmax = 4, a cycle 0 → 1 → 2 → 0 that starts in 0; at every step each state emits
    ``gap`` nats more with probability 1/2, so the best state is often unreachable at that step
    and hypotheses ``gap`` nats apart compete over the whole sequence."""
    g = torch.Generator().manual_seed(seed)
    log_init = torch.tensor([0.0, NINF, NINF], dtype=F64)
    log_trans = torch.tensor([[NINF, 0.0, NINF], [NINF, NINF, 0.0], [0.0, NINF, NINF]], dtype=F64)
    log_dur = torch.tensor([[0.0, 0.5, 0.3, 0.2], [0.2, 0.3, 0.5, 0.0], [0.1, 0.2, 0.3, 0.4]], dtype=F64).log()
    log_emit = torch.randn(T, 3, generator=g, dtype=F64) + gap * (torch.rand(T, 3, generator=g, dtype=F64) < 0.5)
    # the same numbers in both precisions: the difference is the arithmetic alone
    return [x.to(F32).to(dtype) for x in (log_init, log_trans, log_dur, log_emit)]


GAP_CASES = [(gap, T) for gap in (30, 89, 150, 300) for T in (3, 100)] + [(300, 2000), (89, 2000)]


@pytest.mark.parametrize("gap,T", GAP_CASES)
def test_float32_equals_float64_across_emission_gaps(kernel_backend, gap, T):
    """Issue 8 §1: float32 gave NaN (0 · inf) once a state unreachable at that step emitted
    more than 88 nats above the reachable one, and a float32 table drops hypotheses 88 nats
    behind that later emissions revive. Filter, forward-backward and Viterbi, float32 vs float64."""
    p64, p32 = cyclic_gap_case(gap, T, F64), cyclic_gap_case(gap, T, F32)
    f64, f32 = filter_messages(*p64), filter_messages(*p32)
    assert f32.log_likelihood.dtype == F32 and torch.isfinite(f32.filtered).all()
    torch.testing.assert_close(f32.log_likelihood.double(), f64.log_likelihood, rtol=1e-6, atol=0)
    torch.testing.assert_close(f32.filtered.double(), f64.filtered, rtol=0, atol=1e-6)
    b64, b32 = forward_backward(*p64), forward_backward(*p32)
    assert torch.isfinite(b32.state_marginals).all()
    torch.testing.assert_close(b32.log_likelihood.double(), b64.log_likelihood, rtol=1e-6, atol=0)
    torch.testing.assert_close(b32.state_marginals.double(), b64.state_marginals, rtol=0, atol=1e-6)
    torch.testing.assert_close(b32.expected_transitions.double(), b64.expected_transitions, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b32.expected_durations.double(), b64.expected_durations, rtol=1e-5, atol=1e-5)
    v64, v32 = viterbi(*p64), viterbi(*p32)
    assert torch.equal(v32.path, v64.path)
    torch.testing.assert_close(v32.log_prob.double(), v64.log_prob, rtol=1e-6, atol=0)


def test_online_float32_filter_stays_finite_when_an_unreachable_state_emits_far_above():
    """The online filter computes in the model's dtype: with the bound from finfo an unreachable
    state emitting 300 nats above the reachable one stays an exact zero (no 0 · inf)."""
    from torchhsmm.online import Filter
    from test_online import random_model

    m64 = random_model(K=3, D=4, seed=3)
    m64.log_init.copy_(torch.tensor([0.0, NINF, NINF], dtype=F64))
    m32 = random_model(K=3, D=4, seed=3)
    m32.log_init.copy_(torch.tensor([0.0, NINF, NINF], dtype=F64))
    m32 = m32.to(F32)
    f64, f32 = Filter(m64), Filter(m32)
    le = torch.tensor([0.0, 300.0, 300.0], dtype=F64)
    for backend in ("torch", "cpp") if kernels._library() is not None else ("torch",):
        with kernels.use_backend(backend):
            t64 = kernels.filter_step(None, f64._init, f64._trans, f64._dur, le)
            t32 = kernels.filter_step(None, f32._init, f32._trans, f32._dur, le.float())
            assert torch.isfinite(t32[0]).all() and t32[0].dtype == F32
            torch.testing.assert_close(t32[1].double(), t64[1], rtol=0, atol=1e-6)
            assert t32[2] == pytest.approx(t64[2], rel=1e-6)


def _masked_fallback_cases():
    """Structural zeros (init, transitions, a duration) with ±1000-nat emissions, so that the
    backward weight of an unreachable entry overflows in the fast pass."""
    log_init = torch.tensor([0.0, NINF, NINF], dtype=F64)
    log_trans = torch.tensor([[NINF, 0.0, NINF], [NINF, NINF, 0.0], [0.0, NINF, NINF]], dtype=F64)
    log_dur = torch.tensor([[0.0, 0.3, 0.7], [0.5, 0.5, 0.0], [0.2, 0.3, 0.5]], dtype=F64).log()
    g = torch.Generator().manual_seed(0)
    a = torch.randn(6, 3, generator=g, dtype=F64)
    a[0, 1] = a[0, 2] = a[1, 2] = 1000.0
    a[3, 0] = -1000.0
    b = torch.randn(7, 3, generator=g, dtype=F64)
    b[0, 1:] = 1000.0
    b[2, 0] = b[5, 1] = -1000.0
    b[4, 2] = 1000.0
    return [(log_init, log_trans, log_dur, a), (log_init, log_trans.roll(1, 0).roll(1, 1), log_dur.flip(0), b)]


@pytest.mark.parametrize("case", [0, 1])
@pytest.mark.parametrize("censored", [True, False])
def test_masked_backward_fallback_runs_and_matches_enumeration(kernel_backend, case, censored):
    params = _masked_fallback_cases()[case]
    before = kernels.counters["masked_backward"]
    post = forward_backward(*params, censored=censored)
    assert kernels.counters["masked_backward"] == before + 1, "the exact masked fallback did not run"
    logz, marg, trans, dur, _, _ = brute_force(*params, censored=censored)
    torch.testing.assert_close(post.log_likelihood, logz, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(post.state_marginals, marg, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.expected_transitions, trans, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.expected_durations, dur, rtol=0, atol=1e-10)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_compiled_loops_equal_the_torch_reference(dtype):
    """The fused C++ loops against the plain per-step functions, in the kernels' own dtype."""
    if kernels._library() is None:
        pytest.skip("no compiled kernels on this machine")
    tol = dict(rtol=1e-10, atol=1e-12) if dtype == F64 else dict(rtol=2e-4, atol=1e-5)
    params = random_params(4, 7, 30, batch=(2, 3), seed=5, dtype=dtype)
    lengths = torch.tensor([[30, 12, 1], [29, 30, 7]])
    batch, lengths, init, trans, dur, log_emit = _prepare(*params, lengths, False)
    init, trans, dur, log_emit = (x.to(dtype) for x in (init, trans, dur, log_emit))
    live = torch.arange(30) < lengths.unsqueeze(-1)
    out = {}
    for backend in ("torch", "cpp"):
        with kernels.use_backend(backend):
            fw = kernels.forward_pass(init, trans, dur, log_emit, lengths, tables=True)
            beta_end = _end_weights(fw.last, True) / fw.last.sum((-2, -1))[..., None, None]
            out[backend] = (fw, kernels.backward_pass(fw, log_emit, init, trans, dur, beta_end, lengths, False),
                            kernels.backward_pass(fw, log_emit, init, trans, dur, beta_end, lengths, True))
    (fr, fast_r, masked_r), (fc, fast_c, masked_c) = out["torch"], out["cpp"]
    m = live.unsqueeze(-1)
    torch.testing.assert_close(fc.alpha * m.unsqueeze(-1), fr.alpha * m.unsqueeze(-1), **tol)
    for name in ("alpha0", "probs", "entry"):
        torch.testing.assert_close(getattr(fc, name) * m, getattr(fr, name) * m, **tol)
    torch.testing.assert_close(fc.log_c, fr.log_c, **tol)
    torch.testing.assert_close(fc.last, fr.last, **tol)
    for c, r in ((fast_c, fast_r), (masked_c, masked_r)):
        torch.testing.assert_close(c[0] * m, r[0] * m, **tol)
        torch.testing.assert_close(c[1] * m, r[1] * m, **tol)
        torch.testing.assert_close(c[2], r[2], **tol)

    log_surv = params[2].flip(-1).logcumsumexp(-1).flip(-1).expand(*batch, 4, 7)
    log_exit = (params[2] - log_surv).expand(*batch, 4, 7)
    log_cont = (log_surv[..., 1:] - log_surv[..., :-1])
    start = (params[0] + log_surv[..., 0]).expand(*batch, 4)
    res = {}
    for backend in ("torch", "cpp"):
        with kernels.use_backend(backend):
            res[backend] = kernels.viterbi_pass(start, params[1].expand(*batch, 4, 4), log_exit, log_cont,
                                                params[3], lengths)
    torch.testing.assert_close(res["cpp"][0], res["torch"][0], **tol)
    for t in range(1, 30):  # back-pointers agree wherever the sequence is live
        on = (t < lengths).unsqueeze(-1)
        assert torch.equal(res["cpp"][1][..., t, :] * on, res["torch"][1][..., t, :] * on)
        assert torch.equal(res["cpp"][2][..., t, :] * on, res["torch"][2][..., t, :] * on)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_compiled_online_step_and_prediction_equal_the_reference(dtype):
    if kernels._library() is None:
        pytest.skip("no compiled kernels on this machine")
    tol = dict(rtol=1e-10, atol=1e-12) if dtype == F64 else dict(rtol=1e-4, atol=1e-6)
    log_init, log_trans, log_dur, log_emit = random_params(5, 40, 6, seed=9, dtype=dtype)
    init, trans, dur = log_init.exp(), log_trans.exp(), log_dur.exp()
    surv = dur.flip(-1).cumsum(-1).flip(-1)
    tables = {}
    for backend in ("torch", "cpp"):
        with kernels.use_backend(backend):
            table, probs = None, []
            for t in range(6):
                table, p, inc = kernels.filter_step(table, init, trans, dur, log_emit[t])
                probs.append(p)
            tables[backend] = (table, torch.stack(probs), inc)
    torch.testing.assert_close(tables["cpp"][0], tables["torch"][0], **tol)
    torch.testing.assert_close(tables["cpp"][1], tables["torch"][1], **tol)
    assert tables["cpp"][2] == pytest.approx(tables["torch"][2], rel=1e-6)
    table = tables["torch"][0]
    for H in (3, 39, 60):  # the cut tables (Dmax > H + 1) and the full ones
        with kernels.use_backend("torch"):
            ref = kernels.predict_steps(table, trans, dur, log_emit[0], H)  # the full table, H plain steps
        cut_table, cut_dur = kernels.prediction_tables(table, dur, surv, H)
        for backend in ("torch", "cpp"):
            with kernels.use_backend(backend):
                torch.testing.assert_close(kernels.predict_steps(cut_table, trans, cut_dur, log_emit[0], H), ref, **tol)


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("block", [1, 4, kernels.PREDICT_BLOCK])
def test_blocked_prediction_equals_its_plain_reference(dtype, block):
    """kernels.BlockedPredictor (the pure-torch fast path) against predict_steps on the torch
    backend (the plain reference: H steps of propagate + emit_step), on the same filtered table:
    horizons shorter and longer than Dmax and the block, ordinary and far (out-of-range) factors."""
    tol = dict(rtol=0, atol=1e-10) if dtype == F64 else dict(rtol=0, atol=2e-5)
    log_init, log_trans, log_dur, log_emit = random_params(5, 12, 8, seed=11, dtype=dtype)
    init, trans, dur = log_init.exp(), log_trans.exp(), log_dur.exp()
    with kernels.use_backend("torch"):
        table = None
        for t in range(8):
            table, _, _ = kernels.filter_step(table, init, trans, dur, log_emit[t])
    before = table.clone()
    blocked = kernels.BlockedPredictor(trans.contiguous(), dur.contiguous(), block_size=block)
    torch.testing.assert_close(blocked.surv, dur.flip(-1).cumsum(-1).flip(-1), rtol=0, atol=0)
    for factor in (log_emit[0], torch.zeros(5, dtype=dtype), 300.0 * log_emit[1]):
        for H in (1, 7, 30):
            with kernels.use_backend("torch"):
                ref = kernels.predict_steps(table, trans, dur, factor, H)
            got = blocked.predict(table, factor, H)
            assert got.shape == (H, 5)
            torch.testing.assert_close(got, ref, **tol)
    assert torch.equal(table, before)  # the table is not changed


@pytest.mark.parametrize("D, H", [(12, 30), (31, 30), (40, 30), (25, 1), (300, 100)])
def test_compiled_prediction_window_equals_the_plain_steps(D, H):
    """The compiled prediction carries only the residual times that can still end inside the horizon
    and applies each emission while shifting: the same marginals as H plain steps of propagate and
    emit_step, to rounding (1e-14 in float64), with the table longer than, equal to and shorter
    than the horizon, and with unreachable states (a left-to-right chain: zero mass rows)."""
    if kernels._library() is None:
        pytest.skip("no compiled kernels on this machine")
    K = 5
    log_init, log_trans, log_dur, log_emit = random_params(K, D, 4, seed=3)
    chain = torch.full((K, K), -math.inf, dtype=F64)
    chain[torch.arange(K - 1), torch.arange(1, K)] = 0.0
    chain[K - 1, K - 1] = 0.0
    for trans in (log_trans.exp(), chain.exp()):
        init, dur = log_init.exp(), log_dur.exp()
        table = None
        with kernels.use_backend("torch"):
            for t in range(3):
                table, _, _ = kernels.filter_step(table, init, trans, dur, log_emit[t])
            ref = kernels.predict_steps(table, trans, dur, log_emit[3], H)
        with kernels.use_backend("cpp"):
            got = kernels.predict_steps(table, trans, dur, log_emit[3], H)
        torch.testing.assert_close(got, ref, rtol=0, atol=1e-14)
        torch.testing.assert_close(got.sum(-1), torch.ones(H, dtype=F64), rtol=0, atol=1e-14)
