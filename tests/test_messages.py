import itertools
import math

import pytest
import torch

from torchhsmm import kernels
from torchhsmm.messages import filter_messages, forward_backward, log_likelihood, viterbi

F64 = torch.float64


# every test of this file runs on both kernel backends (the fixture lives in conftest.py)
pytestmark = pytest.mark.usefixtures("kernel_backend")


def random_params(K, D, T, batch=(), seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    log_init = torch.randn(*batch, K, generator=g, dtype=dtype).log_softmax(-1)
    logits = torch.randn(*batch, K, K, generator=g, dtype=dtype)
    logits = logits.masked_fill(torch.eye(K, dtype=torch.bool), float("-inf"))
    log_trans = logits.log_softmax(-1) if K > 1 else logits
    log_dur = torch.randn(*batch, K, D, generator=g, dtype=dtype).log_softmax(-1)
    log_emit = 2 * torch.randn(*batch, T, K, generator=g, dtype=dtype)
    return log_init, log_trans, log_dur, log_emit


def runs(path):
    """Segments (state, start, length) of a state sequence."""
    out, start = [], 0
    for t in range(1, len(path) + 1):
        if t == len(path) or path[t] != path[start]:
            out.append((path[start], start, t - start))
            start = t
    return out


def brute_force(log_init, log_trans, log_dur, log_emit, censored):
    """Enumerate every state sequence (≡ segmentation, since there are no self-loops)."""
    T, K = log_emit.shape
    D = log_dur.shape[-1]
    p_dur = log_dur.exp()
    paths, scores, stats = [], [], []
    for path in itertools.product(range(K), repeat=T):
        segs = runs(path)
        if any(length > D for _, _, length in segs[:-1]):
            continue
        k_last, _, l_last = segs[-1]
        if l_last > D:
            continue
        score = log_init[path[0]].item()
        score += sum(log_emit[t, k].item() for t, k in enumerate(path))
        counts = torch.zeros(K, D, dtype=F64)
        trans = torch.zeros(K, K, dtype=F64)
        for (k, _, length), nxt in zip(segs, segs[1:] + [None]):
            if nxt is not None:
                score += log_dur[k, length - 1].item() + log_trans[k, nxt[0]].item()
                trans[k, nxt[0]] += 1
                counts[k, length - 1] += 1
        if censored:
            surv = p_dur[k_last, l_last - 1:].sum()
            if surv == 0:  # a structural zero: this path is impossible
                continue
            score += math.log(surv.item())
            counts[k_last, l_last - 1:] += p_dur[k_last, l_last - 1:] / surv
        else:
            score += log_dur[k_last, l_last - 1].item()
            counts[k_last, l_last - 1] += 1
        if score == float("-inf"):
            continue
        paths.append(path)
        scores.append(score)
        stats.append((counts, trans))
    scores_t = torch.tensor(scores, dtype=F64)
    logz = torch.logsumexp(scores_t, 0)
    w = (scores_t - logz).exp()
    marg = torch.zeros(T, K, dtype=F64)
    dur = torch.zeros(K, D, dtype=F64)
    trans = torch.zeros(K, K, dtype=F64)
    for wi, path, (c, tr) in zip(w, paths, stats):
        marg[torch.arange(T), torch.tensor(path)] += wi
        dur += wi * c
        trans += wi * tr
    best = int(scores_t.argmax())
    return logz, marg, trans, dur, torch.tensor(paths[best]), scores_t[best]


CASES = [(1, 3, 3), (2, 1, 4), (2, 3, 6), (3, 2, 5), (3, 3, 6)]


@pytest.mark.parametrize("censored", [True, False])
@pytest.mark.parametrize("K,D,T", CASES)
def test_forward_backward_matches_enumeration(K, D, T, censored):
    params = random_params(K, D, T, seed=K * 100 + D * 10 + T)
    logz, marg, trans, dur, _, _ = brute_force(*params, censored=censored)
    post = forward_backward(*params, censored=censored)
    torch.testing.assert_close(post.log_likelihood, logz, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.state_marginals, marg, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.expected_transitions, trans, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.expected_durations, dur, rtol=0, atol=1e-10)
    filt = filter_messages(*params, censored=censored)
    torch.testing.assert_close(filt.log_likelihood, logz, rtol=0, atol=1e-10)


@pytest.mark.parametrize("censored", [True, False])
@pytest.mark.parametrize("K,D,T", CASES)
def test_viterbi_matches_enumeration(K, D, T, censored):
    params = random_params(K, D, T, seed=K * 100 + D * 10 + T + 1)
    *_, best_path, best_score = brute_force(*params, censored=censored)
    res = viterbi(*params, censored=censored)
    torch.testing.assert_close(res.log_prob, best_score, rtol=0, atol=1e-10)
    assert torch.equal(res.path, best_path)


def test_filtered_matches_enumeration_of_prefixes():
    K, D, T = 3, 3, 5
    params = random_params(K, D, T, seed=7)
    filt = filter_messages(*params)
    for t in range(T):
        # p(z_t | y_0..t) = marginal at the last step of the censored prefix model
        _, marg, *_ = brute_force(params[0], params[1], params[2], params[3][: t + 1], censored=True)
        torch.testing.assert_close(filt.filtered[t], marg[t], rtol=0, atol=1e-10)
        logz_t = brute_force(params[0], params[1], params[2], params[3][: t + 1], censored=True)[0]
        torch.testing.assert_close(filt.log_increments[: t + 1].sum(), logz_t, rtol=0, atol=1e-10)


@pytest.mark.parametrize("censored", [True, False])
def test_autograd_identities(censored):
    """∂logZ/∂log_emit = marginals, ∂logZ/∂log_trans = transitions, ∂logZ/∂log_dur = durations."""
    K, D, T = 3, 4, 12
    log_init, log_trans, log_dur, log_emit = random_params(K, D, T, seed=3)
    log_emit.requires_grad_(True)
    log_dur.requires_grad_(True)
    trans_free = log_trans.clone().requires_grad_(True)
    post = forward_backward(log_init, log_trans, log_dur, log_emit, censored=censored)
    # the reference gradient comes from the filter alone (a different code path)
    ll = filter_messages(log_init, trans_free, log_dur, log_emit, censored=censored).log_likelihood
    g_emit, g_trans, g_dur = torch.autograd.grad(ll, [log_emit, trans_free, log_dur])
    torch.testing.assert_close(g_emit, post.state_marginals.detach(), rtol=0, atol=1e-10)
    off = ~torch.eye(K, dtype=torch.bool)
    torch.testing.assert_close(g_trans[off], post.expected_transitions.detach()[off], rtol=0, atol=1e-10)
    torch.testing.assert_close(g_dur, post.expected_durations.detach(), rtol=0, atol=1e-10)


def test_marginals_sum_to_one_and_counts_are_consistent():
    K, D, T = 4, 6, 40
    params = random_params(K, D, T, batch=(3,), seed=11)
    post = forward_backward(*params, censored=False)
    torch.testing.assert_close(post.state_marginals.sum(-1), torch.ones(3, T, dtype=F64))
    # every step lies in exactly one segment: Σ_{k,d} d · E[#segments(k, d)] = T
    d = torch.arange(1, D + 1, dtype=F64)
    torch.testing.assert_close((post.expected_durations * d).sum((-2, -1)), torch.full((3,), float(T), dtype=F64))
    # number of segments = number of switches + 1
    torch.testing.assert_close(post.expected_durations.sum((-2, -1)), post.expected_transitions.sum((-2, -1)) + 1)


@pytest.mark.parametrize("censored", [True, False])
def test_padded_batch_equals_loop(censored):
    K, D, T = 3, 5, 17
    lengths = torch.tensor([17, 9, 1, 12])
    params = random_params(K, D, T, batch=(4,), seed=5)
    post = forward_backward(*params, lengths=lengths, censored=censored)
    filt = filter_messages(*params, lengths=lengths, censored=censored)
    vit = viterbi(*params, lengths=lengths, censored=censored)
    for n, L in enumerate(lengths.tolist()):
        one = [p[n] for p in params]
        one[3] = one[3][:L]
        ref = forward_backward(*one, censored=censored)
        torch.testing.assert_close(post.log_likelihood[n], ref.log_likelihood)
        torch.testing.assert_close(post.state_marginals[n, :L], ref.state_marginals)
        assert (post.state_marginals[n, L:] == 0).all()
        torch.testing.assert_close(post.expected_transitions[n], ref.expected_transitions)
        torch.testing.assert_close(post.expected_durations[n], ref.expected_durations)
        torch.testing.assert_close(filt.filtered[n, :L], filter_messages(*one, censored=censored).filtered)
        ref_v = viterbi(*one, censored=censored)
        assert torch.equal(vit.path[n, :L], ref_v.path)
        assert (vit.path[n, L:] == -1).all()
        torch.testing.assert_close(vit.log_prob[n], ref_v.log_prob)


def test_broadcast_parameters_over_batch():
    """Restarts × demos: parameters (R, 1, ...) broadcast against emissions (R, N, T, K)."""
    K, D, T = 3, 4, 10
    log_init, log_trans, log_dur, _ = random_params(K, D, T, batch=(2, 1), seed=8)
    log_emit = torch.randn(2, 3, T, K, generator=torch.Generator().manual_seed(1), dtype=F64)
    post = forward_backward(log_init, log_trans, log_dur, log_emit)
    for r in range(2):
        for n in range(3):
            ref = forward_backward(log_init[r, 0], log_trans[r, 0], log_dur[r, 0], log_emit[r, n])
            torch.testing.assert_close(post.log_likelihood[r, n], ref.log_likelihood)
            torch.testing.assert_close(post.expected_durations[r, n], ref.expected_durations)


def test_long_sequence_with_extreme_emissions_stays_finite():
    K, D, T = 3, 20, 10_000
    g = torch.Generator().manual_seed(0)
    log_init, log_trans, log_dur, _ = random_params(K, D, 1, seed=2)
    # a left-to-right-like structure and emissions that are wildly off for most states
    log_emit = -500.0 * torch.rand(T, K, generator=g, dtype=F64)
    log_emit[torch.arange(T), torch.randint(K, (T,), generator=g)] = 0.0
    post = forward_backward(log_init, log_trans, log_dur, log_emit)
    assert torch.isfinite(post.log_likelihood)
    assert torch.isfinite(post.state_marginals).all()
    torch.testing.assert_close(post.state_marginals.sum(-1), torch.ones(T, dtype=F64))
    vit = viterbi(log_init, log_trans, log_dur, log_emit)
    assert torch.isfinite(vit.log_prob) and vit.log_prob <= post.log_likelihood
    # float32 too
    post32 = forward_backward(*(p.float() for p in (log_init, log_trans, log_dur, log_emit)))
    assert torch.isfinite(post32.log_likelihood)
    torch.testing.assert_close(post32.log_likelihood.double(), post.log_likelihood, rtol=1e-4, atol=0)


def test_reachable_state_with_terrible_emission_does_not_collapse():
    """Only state 0 is reachable, and it emits at -1e4: the pass must follow it, not NaN."""
    K, D, T = 2, 50, 30
    log_init = torch.tensor([0.0, float("-inf")], dtype=F64)
    log_trans = torch.tensor([[float("-inf"), 0.0], [0.0, float("-inf")]], dtype=F64)
    log_dur = torch.full((K, D), -math.log(D), dtype=F64)
    log_emit = torch.zeros(T, K, dtype=F64)
    log_emit[:, 0] = -1e4
    post = forward_backward(log_init, log_trans, log_dur, log_emit)
    filt = filter_messages(log_init, log_trans, log_dur, log_emit)
    assert torch.isfinite(post.log_likelihood)
    torch.testing.assert_close(filt.filtered[0], torch.tensor([1.0, 0.0], dtype=F64))
    # after t = 0 the state switches to 1 as early as it can
    assert post.state_marginals[1:, 1].min() > 0.99


# ---------------------------------------------------------------- bad input


def good():
    return list(random_params(2, 3, 4, seed=0))


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda p: p.__setitem__(0, p[0][:1]), r"log_trans has shape"),
        (lambda p: p.__setitem__(1, torch.zeros(2, 2, dtype=F64)), r"-inf diagonal"),
        (lambda p: p.__setitem__(2, torch.zeros(3, 3, dtype=F64)), r"log_dur has shape"),
        (lambda p: p.__setitem__(3, torch.zeros(4, 3, dtype=F64)), r"log_emit has shape"),
        (lambda p: p.__setitem__(3, torch.zeros(0, 2, dtype=F64)), r"T = 0"),
        (lambda p: p.__setitem__(3, torch.full((4, 2), float("nan"), dtype=F64)), r"log_emit contains NaN"),
        (lambda p: p.__setitem__(3, torch.zeros(4, dtype=F64)), r"log_emit must have at least 2"),
        (lambda p: p.__setitem__(0, torch.tensor([0, 1])), r"log_init must be a floating-point"),
        (lambda p: p.__setitem__(3, [[0.0, 0.0]]), r"log_emit must be a torch.Tensor"),
        (lambda p: p.__setitem__(3, torch.zeros(5, 4, 2, dtype=F64)), r"batch dimensions do not broadcast|log_init"),
    ],
)
def test_bad_input(mutate, match):
    params = good()
    params[0] = params[0].expand(5, 2) if "broadcast" in match else params[0]
    if "broadcast" in match:
        params[0] = params[0][:3]
    mutate(params)
    with pytest.raises((ValueError, TypeError), match=match):
        forward_backward(*params)
    with pytest.raises((ValueError, TypeError), match=match):
        viterbi(*params)


def test_bad_lengths():
    params = random_params(2, 3, 4, batch=(2,), seed=0)
    with pytest.raises(ValueError, match=r"lengths has shape \(3,\); expected the batch shape \(2,\)"):
        forward_backward(*params, lengths=torch.tensor([1, 2, 3]))
    with pytest.raises(ValueError, match=r"lengths must lie in 1..T = 4; got values from 0"):
        forward_backward(*params, lengths=torch.tensor([0, 2]))
    with pytest.raises(ValueError, match=r"lengths must lie in 1..T = 4; got values from 2 to 5"):
        viterbi(*params, lengths=torch.tensor([5, 2]))
    with pytest.raises(TypeError, match=r"lengths must be an integer tensor"):
        filter_messages(*params, lengths=torch.tensor([1.0, 2.0]))


def test_validate_rows():
    params = good()
    params[2] = params[2] + 0.1
    with pytest.raises(ValueError, match=r"log_dur rows must normalise"):
        forward_backward(*params, validate=True)
    params = good()
    params[1] = torch.tensor([[float("-inf"), -0.5], [-0.1, float("-inf")]], dtype=F64)
    with pytest.raises(ValueError, match=r"log_trans rows must normalise"):
        forward_backward(*params, validate=True)
    forward_backward(*good(), validate=True)


def test_hmm_fast_path_falls_back_when_the_reachable_state_emits_far_below_the_best():
    from torchhsmm.messages import _hmm_safe, hmm_forward_backward

    log_init = torch.tensor([0.0, float("-inf")], dtype=F64)
    log_trans = torch.tensor([[math.log(0.9), math.log(0.1)], [float("-inf"), 0.0]], dtype=F64)
    log_emit = torch.zeros(6, 2, dtype=F64)
    log_emit[:, 0] = -1e4  # the only reachable state at t = 0 is 1e4 nats below state 1
    post = hmm_forward_backward(log_init, log_trans, log_emit)
    ref = _hmm_safe(torch.Size([]), None, log_init, log_trans, log_emit)
    assert torch.isfinite(post.log_likelihood)
    # t = 0 must be state 0, then switch to state 1 at once: log p = -1e4 + log 0.1
    torch.testing.assert_close(post.log_likelihood, torch.tensor(-1e4 + math.log(0.1), dtype=F64))
    torch.testing.assert_close(post.state_marginals, ref.state_marginals)
    torch.testing.assert_close(post.state_marginals[0], torch.tensor([1.0, 0.0], dtype=F64))


@pytest.mark.parametrize("censored", [True, False])
def test_fast_and_masked_backward_agree(censored):
    """The start/end form of the marginals (fast pass) equals the table form (masked pass)."""
    from torchhsmm.messages import _end_weights, _prepare

    params = random_params(3, 6, 40, batch=(4,), seed=21)
    lengths = torch.tensor([40, 33, 7, 21])
    batch, lengths, init, trans, dur, log_emit = _prepare(*params, lengths, False)
    fw = kernels.forward_pass(init, trans, dur, log_emit, lengths, tables=True)
    end = _end_weights(fw.last, censored)
    beta_end = end / (fw.last * end).sum((-2, -1))[..., None, None]
    fast = kernels.backward_pass(fw, log_emit, init, trans, dur, beta_end, lengths, False)
    masked = kernels.backward_pass(fw, log_emit, init, trans, dur, beta_end, lengths, True)
    live = (torch.arange(40) < lengths[:, None]).unsqueeze(-1)
    torch.testing.assert_close(fast[0] * live, masked[0] * live, rtol=0, atol=1e-12)
    torch.testing.assert_close(fast[1], masked[1], rtol=0, atol=1e-12)
    torch.testing.assert_close(fast[2], masked[2], rtol=0, atol=1e-12)


def _with_offdiag(K, off):
    """A (..., K, K) log-transition matrix from free off-diagonal entries, -inf on the diagonal."""
    eye = torch.eye(K, dtype=torch.bool)
    full = off.new_full((*off.shape[:-1], K, K), float("-inf"))
    return full.masked_scatter(~eye, off)


@pytest.mark.parametrize("censored", [True, False])
@pytest.mark.parametrize("with_lengths", [False, True])
def test_log_likelihood_gradcheck(censored, with_lengths):
    K, D, T = 3, 4, 7
    log_init, log_trans, log_dur, log_emit = random_params(K, D, T, batch=(2,), seed=21)
    off = log_trans[..., ~torch.eye(K, dtype=torch.bool)].reshape(2, K * (K - 1))
    lengths = torch.tensor([7, 4]) if with_lengths else None

    def f(init, off, dur, emit):
        return log_likelihood(init, _with_offdiag(K, off), dur, emit, lengths=lengths, censored=censored)

    inputs = [t.clone().requires_grad_(True) for t in (log_init, off, log_dur, log_emit)]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("censored", [True, False])
def test_log_likelihood_equals_unrolled_filter_gradient(censored):
    """Value and gradient equal those of autograd through the unrolled filter, with broadcasting."""
    K, D, T = 3, 5, 15
    log_init, log_trans, log_dur, _ = random_params(K, D, T, batch=(2, 1), seed=4)
    log_emit = torch.randn(2, 3, T, K, generator=torch.Generator().manual_seed(2), dtype=F64)
    lengths = torch.tensor([[15, 9, 3], [1, 15, 11]])
    off = log_trans[..., ~torch.eye(K, dtype=torch.bool)].reshape(2, 1, K * (K - 1))
    grads = []
    for fn in (log_likelihood, lambda *a, **k: filter_messages(*a, **k).log_likelihood):
        inputs = [t.clone().requires_grad_(True) for t in (log_init, off, log_dur, log_emit)]
        ll = fn(inputs[0], _with_offdiag(K, inputs[1]), inputs[2], inputs[3], lengths=lengths, censored=censored)
        (ll * torch.arange(1.0, 7.0, dtype=F64).reshape(2, 3)).sum().backward()
        grads.append((ll.detach(), *[t.grad for t in inputs]))
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def test_log_likelihood_bad_input_names_the_argument():
    log_init, log_trans, log_dur, log_emit = random_params(3, 4, 5)
    with pytest.raises(ValueError, match="log_dur"):
        log_likelihood(log_init, log_trans, log_dur[:2], log_emit)
