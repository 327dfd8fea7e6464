"""The end event (HTK-style exit, torchhsmm.em): likelihood, posteriors, Viterbi, EM, filter,
prediction, sampling and structure, each against an enumeration of every segmentation."""

import itertools
import math

import pytest
import torch

from torchhsmm.em import Params, m_step, e_step, pack_demos, params_from_labels
from torchhsmm.hsmm import HSMM
from torchhsmm.messages import fold_end, filter_messages, forward_backward, log_likelihood, viterbi
from torchhsmm.online import Filter
from torchhsmm.structure import analyse

F64 = torch.float64

pytestmark = pytest.mark.usefixtures("kernel_backend")


def random_params(K, D, T, seed=0):
    g = torch.Generator().manual_seed(seed)
    log_init = torch.randn(K, generator=g, dtype=F64).log_softmax(-1)
    logits = torch.randn(K, K, generator=g, dtype=F64).masked_fill(torch.eye(K, dtype=torch.bool), float("-inf"))
    log_trans = logits.log_softmax(-1) if K > 1 else logits
    log_dur = torch.randn(K, D, generator=g, dtype=F64).log_softmax(-1)
    log_emit = 2 * torch.randn(T, K, generator=g, dtype=F64)
    log_end = torch.rand(K, generator=g, dtype=F64).clamp(0.05, 0.95).log()
    return log_init, log_trans, log_dur, log_emit, log_end


def runs(path):
    out, start = [], 0
    for t in range(1, len(path) + 1):
        if t == len(path) or path[t] != path[start]:
            out.append((path[start], t - start))
            start = t
    return out


def enumerate_end(log_init, log_trans, log_dur, log_emit, log_end, censored):
    """Every state sequence under the end-event likelihood: switches carry 1 − p_end, the last
    segment p_end (and its survival, censored, or its exact duration)."""
    T, K = log_emit.shape
    D = log_dur.shape[-1]
    p_dur, p_end = log_dur.exp(), log_end.exp()
    rows = []
    for path in itertools.product(range(K), repeat=T):
        segs = runs(path)
        if any(length > D for _, length in segs):
            continue
        score = float(log_init[path[0]]) + sum(float(log_emit[t, k]) for t, k in enumerate(path))
        trans = torch.zeros(K, K, dtype=F64)
        for (k, length), (j, _) in zip(segs, segs[1:]):
            score += float(log_dur[k, length - 1] + log_trans[k, j]) + math.log1p(-float(p_end[k]))
            trans[k, j] += 1
        k, length = segs[-1]
        last = float(p_dur[k, length - 1:].sum()) if censored else float(p_dur[k, length - 1])
        if last == 0:
            continue
        score += math.log(last) + float(log_end[k])
        rows.append((path, score, trans))
    scores = torch.tensor([s for _, s, _ in rows], dtype=F64)
    logz = torch.logsumexp(scores, 0)
    w = (scores - logz).exp()
    marg = torch.zeros(T, K, dtype=F64)
    trans = torch.zeros(K, K, dtype=F64)
    for wi, (path, _, tr) in zip(w, rows):
        marg[torch.arange(T), torch.tensor(path)] += wi
        trans += wi * tr
    best = int(scores.argmax())
    return logz, marg, trans, torch.tensor(rows[best][0]), scores[best]


CASES = [(1, 3, 3), (2, 2, 5), (2, 3, 6), (3, 2, 5), (3, 3, 6)]


@pytest.mark.parametrize("censored", [True, False])
@pytest.mark.parametrize("K,D,T", CASES)
def test_end_event_matches_enumeration(K, D, T, censored):
    params = random_params(K, D, T, seed=K * 100 + D * 10 + T)
    *base, log_end = params
    logz, marg, trans, best_path, best_score = enumerate_end(*params, censored=censored)
    post = forward_backward(*base, censored=censored, log_end=log_end)
    torch.testing.assert_close(post.log_likelihood, logz, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.state_marginals, marg, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.expected_transitions, trans, rtol=0, atol=1e-10)
    filt = filter_messages(*base, censored=censored, log_end=log_end)
    torch.testing.assert_close(filt.log_likelihood, logz, rtol=0, atol=1e-10)
    res = viterbi(*base, censored=censored, log_end=log_end)
    torch.testing.assert_close(res.log_prob, best_score, rtol=0, atol=1e-10)
    assert torch.equal(res.path, best_path)


def test_without_end_is_bit_for_bit_unchanged():
    params = random_params(3, 4, 9, seed=5)[:4]
    for censored in (True, False):
        a, b = forward_backward(*params, censored=censored), forward_backward(*params, censored=censored, log_end=None)
        assert all(torch.equal(x, y) for x, y in zip(a, b))
        assert torch.equal(filter_messages(*params, censored=censored).log_likelihood,
                           filter_messages(*params, censored=censored, log_end=None).log_likelihood)
        assert torch.equal(viterbi(*params, censored=censored).log_prob,
                           viterbi(*params, censored=censored, log_end=None).log_prob)


def test_padded_batch_with_end_equals_one_call_per_sequence():
    K, D, T = 3, 3, 7
    log_init, log_trans, log_dur, log_emit, log_end = random_params(K, D, T, seed=11)
    emit = torch.stack([log_emit, log_emit.flip(0)])
    lengths = torch.tensor([7, 4])
    post = forward_backward(log_init, log_trans, log_dur, emit, lengths=lengths, log_end=log_end)
    for n, L in enumerate(lengths.tolist()):
        one = forward_backward(log_init, log_trans, log_dur, emit[n, :L], log_end=log_end)
        torch.testing.assert_close(post.log_likelihood[n], one.log_likelihood, rtol=0, atol=1e-10)
        torch.testing.assert_close(post.state_marginals[n, :L], one.state_marginals, rtol=0, atol=1e-10)


def test_log_likelihood_gradient_of_the_end_term():
    """∂ log p / ∂ log p_end[k] = e_k − p_end/(1 − p_end) Σ_j n_kj (end counts, switches), and
    the gradient agrees with finite differences."""
    K, D, T = 3, 3, 6
    log_init, log_trans, log_dur, log_emit, log_end = random_params(K, D, T, seed=2)
    x = log_end.clone().requires_grad_(True)
    ll = log_likelihood(log_init, log_trans, log_dur, log_emit, log_end=x)
    ll.backward()
    post = forward_backward(log_init, log_trans, log_dur, log_emit, log_end=log_end)
    p = log_end.exp()
    expected = post.state_marginals[-1] - p / (1 - p) * post.expected_transitions.sum(-1)
    torch.testing.assert_close(x.grad, expected, rtol=0, atol=1e-10)
    torch.autograd.gradcheck(lambda e: log_likelihood(log_init, log_trans, log_dur, log_emit, log_end=e),
                             (log_end.clone().requires_grad_(True),))
    # and the unrolled filter (plain autograd) gives the same value
    torch.testing.assert_close(filter_messages(log_init, log_trans, log_dur, log_emit, log_end=log_end).log_likelihood,
                               ll.detach(), rtol=0, atol=1e-12)


def test_bad_end_input_names_the_argument():
    log_init, log_trans, log_dur, log_emit, log_end = random_params(3, 3, 4)
    with pytest.raises(ValueError, match=r"log_end has shape \(2,\); expected \(\.\.\., 3\)"):
        forward_backward(log_init, log_trans, log_dur, log_emit, log_end=log_end[:2])
    with pytest.raises(ValueError, match=r"log_end must hold log-probabilities"):
        viterbi(log_init, log_trans, log_dur, log_emit, log_end=log_end + 5)
    with pytest.raises(TypeError, match=r"log_end must be None or a floating-point"):
        filter_messages(log_init, log_trans, log_dur, log_emit, log_end=[0.0, 0.0, 0.0])
    with pytest.raises(TypeError, match=r"end must be a bool"):
        HSMM(2, 1, 5).fit([torch.zeros(6, 1)], end="yes", generator=torch.Generator().manual_seed(0))


def test_m_step_of_the_end_is_the_count_ratio():
    model = _chain_model()
    demos = [model.sample(50, generator=torch.Generator().manual_seed(i)).x for i in range(3)]
    packed = pack_demos(demos)
    labels = torch.cat([torch.arange(len(d)) * 4 // len(d) for d in demos])  # time bins
    start = params_from_labels(packed, labels[None], 4, torch.full((2,), 0.1, dtype=F64), None, 1.0, end=True)
    # initial ends: 3 demos end in state 3, one pseudo-count per state; no switch out of it but the
    # K − 1 = 3 pseudo-counts of its transition row: (3 + 1) / (3 + 1 + 3)
    torch.testing.assert_close(start.log_end[0, 3].exp(), torch.tensor(4 / 7, dtype=F64))
    stats = e_step(packed, start, 40)
    new = m_step(stats, start, torch.full((2,), 0.1, dtype=F64), None, 1.0)
    expected = stats.ends / (stats.ends + stats.trans.sum(-1))
    torch.testing.assert_close(new.log_end.exp(), expected)
    torch.testing.assert_close(stats.ends.sum(-1), torch.tensor([3.0], dtype=F64))


# ------------------------------------------------------------------ online: absorbing end


def _small_model(K=3, D=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = HSMM(K, 1, D)
    m.means.copy_(torch.randn(K, 1, generator=g, dtype=F64))
    m.scale_tril.copy_(torch.full((K, 1, 1), 0.8, dtype=F64))
    m.dur_mean.copy_(1.0 + torch.rand(K, generator=g, dtype=F64) * (D - 1))
    m.dur_std.copy_(torch.full((K,), 0.9, dtype=F64))
    logits = torch.randn(K, K, generator=g, dtype=F64).masked_fill(torch.eye(K, dtype=torch.bool), float("-inf"))
    m.log_trans.copy_(logits.log_softmax(-1))
    m.log_init.copy_(torch.randn(K, generator=g, dtype=F64).log_softmax(-1))
    end = torch.tensor([0.3, 0.0, 1.0], dtype=F64)[:K]
    m.set_params(m.params()._replace(log_end=end.log()))
    return m


def enumerate_absorbing(model, log_emit):
    """p(z_{L-1} | factors) over prefixes: a finished segment either switches (1 − p_end) or ends
    the skill, which then stays in its state (the last run: S(ℓ) + p_end (1 − S(ℓ)))."""
    L, K = log_emit.shape
    p_dur = model.log_duration().exp()
    D = p_dur.shape[-1]
    p_end, trans, init = model.log_end.exp(), model.log_trans.exp(), model.log_init.exp()
    out = torch.zeros(K, dtype=F64)
    for path in itertools.product(range(K), repeat=L):
        segs = runs(path)
        w = float(init[path[0]])
        for (k, length), (j, _) in zip(segs, segs[1:]):
            w *= (float(p_dur[k, length - 1]) if length <= D else 0.0) * float(1 - p_end[k]) * float(trans[k, j])
        k, length = segs[-1]
        surv = float(p_dur[k, length - 1:].sum()) if length <= D else 0.0
        w *= surv + float(p_end[k]) * (1 - surv)
        w *= math.exp(sum(float(log_emit[t, z]) for t, z in enumerate(path)))
        out[path[-1]] += w
    return out / out.sum()


def test_filter_and_prediction_match_the_absorbing_enumeration():
    model = _small_model()
    g = torch.Generator().manual_seed(4)
    ys = torch.randn(4, 1, generator=g, dtype=F64)
    f = Filter(model)
    log_emit = model.log_emissions(ys)
    factor = torch.tensor([0.4, -0.3, 0.1], dtype=F64)
    for t in range(ys.shape[0]):
        probs = f.step(ys[t]).probs
        torch.testing.assert_close(probs, enumerate_absorbing(model, log_emit[: t + 1]), rtol=0, atol=1e-10)
    H = 3
    pred = f._predict(factor, H)
    ref = f._predict_stepwise(factor.exp(), H)
    for h in range(1, H + 1):
        want = enumerate_absorbing(model, torch.cat([log_emit, factor.expand(h, 3)]))
        torch.testing.assert_close(pred[h - 1], want, rtol=0, atol=1e-10)
        torch.testing.assert_close(ref[h - 1], want, rtol=0, atol=1e-10)
    # horizons longer than Dmax and than a block: the ended mass of state 2 (p_end = 1) is kept
    long = f.predict(80, mode="transitions")
    torch.testing.assert_close(long, f._predict_stepwise(torch.ones(3, dtype=F64), 80), rtol=0, atol=1e-9)
    # state 1 never ends: far ahead all the mass has ended in state 0 (p_end 0.3) or 2 (p_end 1)
    assert long[-1, 1] < 1e-6 and long[-1, 0] > 0.05 and long[-1, 2] > 0.05


def test_small_end_probabilities_are_dropped_at_run_time():
    model = _small_model()
    model.set_params(model.params()._replace(log_end=torch.tensor([0.01, 0.0, 1.0], dtype=F64).log()))
    assert Filter(model)._ended.tolist() == [2]  # 0.01 < MIN_END: state 0 gets no absorbing copy
    assert Filter(model, min_end=0.0)._ended.tolist() == [0, 2]
    with pytest.raises(ValueError, match=r"min_end must be a probability in \[0, 1\]; got 2"):
        Filter(model, min_end=2)


def test_filter_without_end_is_unchanged():
    model = _small_model()
    model.set_params(model.params()._replace(log_end=None))
    f = Filter(model)
    assert f.table is None and f._rows == 3
    f.step(torch.zeros(1, dtype=F64))
    assert f.table.shape == (3, 3)


# ------------------------------------------------------------------ the held-out chain of issue 14


def _chain_model(K=4, D=40):
    m = HSMM(K, 2, D)
    m.means.copy_(torch.stack([torch.arange(K, dtype=F64) * 2.0, torch.zeros(K, dtype=F64)], -1))
    m.scale_tril.copy_(0.3 * torch.eye(2, dtype=F64).expand(K, 2, 2))
    m.dur_mean.copy_(torch.full((K,), 15.0, dtype=F64))
    m.dur_std.copy_(torch.full((K,), 2.0, dtype=F64))
    trans = torch.full((K, K), float("-inf"), dtype=F64)
    for k in range(K - 1):
        trans[k, k + 1] = 0.0
    m.log_trans.copy_(trans)  # the last state has no way out: sampled demos stop there
    init = torch.full((K,), float("-inf"), dtype=F64)
    init[0] = 0.0
    m.log_init.copy_(init)
    return m


def chain_demos(n=6):
    g = torch.Generator().manual_seed(0)
    true = _chain_model()
    return [true.sample(75 + 4 * i, generator=g).x for i in range(n)]


def heldout_chain_keeps_end(end: bool, n=6):
    """Leave each demo out, fit on the others, filter the held-out demo, predict 3x its length
    (durations and transitions, eq. 12): does every predicted step keep the demo's final state?"""
    demos = chain_demos(n)
    kept = 0
    for i in range(n):
        model = HSMM(4, 2, 100)  # Dmax ≥ every recording: a hold of any length fits
        model.fit([d for j, d in enumerate(demos) if j != i], n_restarts=3, reg=0.05, verbose=False,
                  end=end, generator=torch.Generator().manual_seed(i))
        f = Filter(model)
        for y in demos[i]:
            f.step(y)
        final = int(f._mass.argmax())
        plan = f.predict(3 * demos[i].shape[0], mode="transitions").argmax(-1)
        kept += bool((plan == final).all()) and final == int(model.viterbi(demos[i]).path[-1])
    return kept


def test_heldout_chain_keeps_its_end_state():
    assert heldout_chain_keeps_end(True) == 6


def test_sampling_stays_in_the_end_state():
    model = _chain_model()
    model.log_trans.copy_(torch.tensor([[float("-inf"), 0.0, float("-inf"), float("-inf")],
                                        [float("-inf"), float("-inf"), 0.0, float("-inf")],
                                        [float("-inf"), float("-inf"), float("-inf"), 0.0],
                                        [0.0, float("-inf"), float("-inf"), float("-inf")]], dtype=F64))
    _, looping = model.sample(200, generator=torch.Generator().manual_seed(0))
    assert (looping[100:] == 0).any()  # without an end the chain loops back to 0
    model.set_params(model.params()._replace(log_end=torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).log()))
    _, z = model.sample(200, generator=torch.Generator().manual_seed(0))
    first = int((z == 3).nonzero()[0])
    assert (z[first:] == 3).all() and first < 80


def test_loop_model_still_loops():
    """Periodic demos (a 3-state loop walked several times) that stop anywhere. With the end event
    the fitted loop keeps small end probabilities and the plan walks the loop for a cycle and more;
    each demo did stop, so far ahead the ended mass grows (the model says the skill ends after
    about as many cycles as the demos walked: a truly periodic skill is fitted with end=False,
    whose plan loops for ever)."""
    K = 3
    true = HSMM(K, 2, 30)
    angles = torch.arange(K, dtype=F64) * 2 * math.pi / K
    true.means.copy_(torch.stack([3 * angles.cos(), 3 * angles.sin()], -1))
    true.scale_tril.copy_(0.3 * torch.eye(2, dtype=F64).expand(K, 2, 2))
    true.dur_mean.copy_(torch.full((K,), 10.0, dtype=F64))
    true.dur_std.copy_(torch.full((K,), 1.5, dtype=F64))
    true.log_trans.copy_(torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=F64).log())
    true.log_init.copy_(torch.tensor([1.0, 0.0, 0.0], dtype=F64).log())
    g = torch.Generator().manual_seed(1)
    demos = [true.sample(95 + 7 * i, generator=g).x for i in range(4)]
    for end in (True, False):
        model = HSMM(K, 2, 30)
        model.fit(demos, n_restarts=3, reg=0.05, verbose=False, end=end, generator=torch.Generator().manual_seed(0))
        assert bool(model.has_end) == end
        if end:
            assert float(model.log_end.exp().max()) < 0.3  # demos leave every state many times
        f = Filter(model)
        for y in demos[0]:
            f.step(y)
        plan = f.predict(300, mode="transitions").argmax(-1)
        first = plan[:45]
        assert int((first[1:] != first[:-1]).sum()) >= 3 and len(set(first.tolist())) == K, plan.tolist()
        if not end:
            assert len(set(plan[-60:].tolist())) == K  # no end event: the loop never stops


def test_structure_reports_end_states():
    demos = chain_demos(4)
    model = _chain_model()
    model.set_params(model.params()._replace(log_end=torch.tensor([0.0, 0.0, 0.1, 1.0], dtype=F64).log()))
    s = analyse(model, demos)
    assert s.end_states == [3]
    assert "end states (p_end ≥ 0.5): 3 (1.00)" in s.describe()
    assert 3 in s.layout()
    model.set_params(model.params()._replace(log_end=None))
    s = analyse(model, demos)
    assert s.end_states == [] and s.end_prob is None and "end states" not in s.describe()


def test_float32_end_event_agrees_with_float64():
    params = random_params(3, 3, 6, seed=9)
    *base, log_end = params
    ref = forward_backward(*base, log_end=log_end)
    low = forward_backward(*(p.float() for p in base), log_end=log_end.float())
    assert low.log_likelihood.dtype == torch.float32
    torch.testing.assert_close(low.log_likelihood.double(), ref.log_likelihood, rtol=0, atol=1e-4)
    torch.testing.assert_close(low.state_marginals.double(), ref.state_marginals, rtol=0, atol=1e-5)
    assert torch.equal(viterbi(*(p.float() for p in base), log_end=log_end.float()).path,
                       viterbi(*base, log_end=log_end).path)


def test_fitted_end_survives_state_dict_and_end_false_opts_out():
    demos = chain_demos(3)
    model = HSMM(4, 2, 100)
    model.fit(demos, n_restarts=2, reg=0.05, verbose=False, generator=torch.Generator().manual_seed(0))
    assert bool(model.has_end) and "has_end" in model.state_dict() and "log_end" in model.state_dict()
    other = HSMM(4, 2, 100)
    assert not bool(other.has_end) and other.end_log_prob is None
    other.load_state_dict(model.state_dict())
    assert torch.equal(other.end_log_prob, model.end_log_prob)
    x = demos[0]
    assert torch.equal(other.log_prob(x), model.log_prob(x))
    # the end enters log_prob: the same parameters without it give another number
    plain = HSMM(4, 2, 100)
    plain.set_params(model.params()._replace(log_end=None))
    assert not torch.equal(plain.log_prob(x), model.log_prob(x))
    off = HSMM(4, 2, 100)
    off.fit(demos, n_restarts=2, reg=0.05, verbose=False, end=False, generator=torch.Generator().manual_seed(0))
    assert not bool(off.has_end) and off.params().log_end is None
    # the fold of log(1 − p_end) into the transitions keeps a -inf diagonal and -inf rows for p_end = 1
    folded = fold_end(model.log_trans, torch.tensor([0.0, -1.0, -2.0, -3.0], dtype=F64))
    assert (folded[0] == float("-inf")).all() and (folded.diagonal() == float("-inf")).all()
    assert isinstance(Params(*model.params()).index(slice(None)), Params)
