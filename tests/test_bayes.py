"""The Bayesian variant: eq. 19 as a prior, MAP-EM with conjugate priors, the Pyro model."""

import math

import pytest
import torch

from experiments.tasks.ring import heldout_per_point, ring_model, sample_set
from torchhsmm.bayes import NIW, HSMMPrior, prior_from_sigmas, tikhonov_prior, weak_prior
from torchhsmm.em import Params, e_step, m_step, pack_demos, params_from_labels
from torchhsmm.hsmm import HSMM
from torchhsmm.init import initial_labels

from test_hsmm import left_to_right_model, sample_demos

F64 = torch.float64


def start_params(model, demos, n_restarts=1, seed=0, reg=0.1):
    packed = pack_demos(demos)
    g = torch.Generator().manual_seed(seed)
    labels = initial_labels("kmeans", packed.X, packed.lengths.tolist(), model.n_states, n_restarts, g)
    reg_var = torch.full((model.n_dims,), reg ** 2, dtype=F64)
    return packed, params_from_labels(packed, labels, model.n_states, reg_var, model.block_mask(), 1.0)


def grouped_case():
    g = torch.Generator().manual_seed(0)
    demos = [torch.randn(40, 4, generator=g, dtype=F64) @ torch.randn(4, 4, generator=g, dtype=F64) for _ in range(3)]
    return demos


# ---------------------------------------------------------------------- §1 eq. 19 as a prior


@pytest.mark.parametrize("covariance", ["block", "full"])
def test_tikhonov_is_the_map_update_of_an_nk_dependent_improper_niw(covariance):
    demos = grouped_case()
    model = HSMM(3, 4, 30, groups={"a": [0, 1], "b": [2, 3]}, covariance=covariance)
    packed, params = start_params(model, demos)
    stats = e_step(packed, params, model.max_duration)
    reg_var = torch.tensor([0.1, 0.1, 0.5, 0.5], dtype=F64) ** 2
    tik = m_step(stats, params, reg_var, model.block_mask())
    prior = tikhonov_prior(model, reg_var, stats.weight[0])
    means, cov = prior.emission_map(stats.weight, stats.mean, stats.cov)
    torch.testing.assert_close(means, tik.means, atol=1e-12, rtol=0)
    torch.testing.assert_close(cov, tik.scale_tril @ tik.scale_tril.transpose(-1, -2), atol=1e-12, rtol=0)
    assert not prior.proper


# ---------------------------------------------------------------------- §2 MAP-EM


def small_case(K=2):
    true = left_to_right_model(K=K)
    demos = sample_demos(true, n=3, T=60)
    model = HSMM(K, 2, 60)
    packed, params = start_params(model, demos)
    return model, demos, packed, params


def test_map_m_step_equals_a_brute_force_maximiser():
    model, demos, packed, params = small_case(K=3)
    prior = weak_prior(model, demos)
    stats = e_step(packed, params, model.max_duration).index(0)
    K, n = 3, 2
    d = torch.arange(1, model.max_duration + 1, dtype=F64)

    def objective(mu, raw_L, init_logits, trans_logits, dmean, log_dstd):
        L = torch.tril(raw_L, -1) + torch.diag_embed(raw_L.diagonal(dim1=-2, dim2=-1).exp())
        cov = L @ L.transpose(-1, -2)
        N = stats.weight
        dev = stats.mean - mu
        scatter = N[:, None, None] * (stats.cov + dev.unsqueeze(-1) * dev.unsqueeze(-2))
        logdet = 2 * L.diagonal(dim1=-2, dim2=-1).log().sum(-1)
        q_emit = (-0.5 * N * logdet - 0.5 * torch.linalg.solve(cov, scatter).diagonal(dim1=-2, dim2=-1).sum(-1)).sum()
        log_init = init_logits.log_softmax(-1)
        eye = torch.eye(K, dtype=torch.bool)
        log_trans = trans_logits.masked_fill(eye, float("-inf")).log_softmax(-1)
        q_init = (stats.init * log_init).sum()
        q_trans = (stats.trans * torch.where(eye, torch.zeros_like(log_trans), log_trans)).sum()
        dstd = log_dstd.exp()
        log_nd = -0.5 * ((d - dmean[:, None]) / dstd[:, None]) ** 2 - log_dstd[:, None]
        q_dur = (stats.durations * log_nd).sum()
        p = Params(log_init, log_trans, dmean, dstd, mu, L)
        return q_emit + q_init + q_trans + q_dur + prior.log_prob(p)

    x = [params.means[0].clone(), torch.linalg.cholesky(torch.eye(n, dtype=F64)).expand(K, n, n).clone(),
         torch.zeros(K, dtype=F64), torch.zeros(K, K, dtype=F64), params.dur_mean[0].clone(),
         params.dur_std[0].log()]
    x = [v.contiguous().clone().requires_grad_() for v in x]
    opt = torch.optim.LBFGS(x, lr=1, max_iter=500, tolerance_grad=1e-12, tolerance_change=1e-14,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = -objective(*x)
        loss.backward()
        return loss

    for _ in range(2):
        opt.step(closure)
    mapped = prior.map_update(stats, params.index(0))
    torch.testing.assert_close(x[0].detach(), mapped.means, atol=1e-6, rtol=0)
    L = torch.tril(x[1], -1) + torch.diag_embed(x[1].diagonal(dim1=-2, dim2=-1).exp())
    torch.testing.assert_close((L @ L.mT).detach(), mapped.scale_tril @ mapped.scale_tril.mT, atol=1e-6, rtol=0)
    torch.testing.assert_close(x[2].detach().softmax(-1), mapped.log_init.exp(), atol=1e-6, rtol=0)
    trans = x[3].detach().masked_fill(torch.eye(K, dtype=torch.bool), float("-inf")).softmax(-1)
    torch.testing.assert_close(trans, mapped.log_trans.exp(), atol=1e-6, rtol=0)
    torch.testing.assert_close(x[4].detach(), mapped.dur_mean, atol=1e-5, rtol=0)
    torch.testing.assert_close(x[5].detach().exp(), mapped.dur_std, atol=1e-5, rtol=0)
    # the brute force reaches the same objective, not a better one
    assert objective(*mapped_args(mapped)) >= objective(*[v.detach() for v in x]) - 1e-8


def mapped_args(p):
    L = p.scale_tril
    raw = torch.tril(L, -1) + torch.diag_embed(L.diagonal(dim1=-2, dim2=-1).log())
    return p.means, raw, p.log_init, p.log_trans.masked_fill(torch.isinf(p.log_trans), 0.0), p.dur_mean, p.dur_std.log()


def weakened(model, eps):
    """A prior whose every pseudo-count is eps above the flat/ML limit."""
    K = model.n_states
    blocks = {"all": list(range(model.n_dims))}
    d = model.n_dims
    niw = {"all": NIW(torch.zeros(d, dtype=F64), torch.tensor(eps, dtype=F64), torch.tensor(-(d + 2) + eps, dtype=F64),
                      eps * torch.eye(d, dtype=F64))}
    one = torch.ones(K, dtype=F64)
    return HSMMPrior(K, d, blocks, niw, one + eps, torch.ones(K, K, dtype=F64) + eps, one, eps * one,
                     (-1.5 + eps) * one, eps * one)


def test_weakened_prior_tends_to_the_ml_m_step():
    model, demos, packed, params = small_case(K=3)
    stats = e_step(packed, params, model.max_duration)
    ml = m_step(stats, params, torch.zeros(2, dtype=F64), None, min_dur_std=1e-12)
    errors = []
    for eps in (1e-2, 1e-4, 1e-6):
        mp = m_step(stats, params, prior=weakened(model, eps))
        errors.append(max(float((a.exp() - b.exp()).abs().max()) if i < 2 else float((a - b).abs().max())
                          for i, (a, b) in enumerate(zip(mp, ml)) if a is not None))
    # first order in eps: every 100-fold weakening brings the MAP step 100-fold closer to ML
    assert errors[1] < errors[0] / 50 and errors[2] < errors[1] / 50 and errors[2] < 1e-3, errors


def test_map_objective_never_decreases_with_durations_fixed():
    model, demos, packed, params = small_case(K=3)
    prior = weak_prior(model, demos)
    params = prior.apply_masks(params)
    values = []
    for _ in range(15):
        stats = e_step(packed, params, model.max_duration)
        values.append(float(stats.log_likelihood + prior.log_prob(params)))
        new = m_step(stats, params, prior=prior)
        params = new._replace(dur_mean=params.dur_mean, dur_std=params.dur_std)
    steps = torch.diff(torch.tensor(values))
    assert (steps >= -1e-9 * abs(values[0])).all(), values
    assert values[-1] > values[0]


def test_fit_with_prior_reports_the_map_objective():
    model, demos, packed, _ = small_case(K=3)
    prior = weak_prior(model, demos)
    res = model.fit(demos, n_restarts=2, prior=prior, max_iter=20, verbose=False, generator=torch.Generator().manual_seed(0))
    best = res.params.index(res.best)
    total = res.log_likelihood[res.best] + res.log_prior[res.best]
    torch.testing.assert_close(prior.log_prob(model.params()), res.log_prior[res.best])
    M = sum(d.shape[0] for d in demos)
    # the history's last value is the objective of the kept (final E-step) parameters
    assert abs(res.history[res.best][-1] - float(total) / M) < 1e-12
    assert torch.equal(best.means, model.means)


def test_empty_state_gets_the_prior_mode_without_cholesky_error():
    model, demos, packed, params = small_case(K=3)
    prior = weak_prior(model, demos)
    stats = e_step(packed, params, model.max_duration)
    k = 1
    empty = stats._replace(weight=stats.weight.index_fill(-1, torch.tensor([k]), 0.0),
                           init=stats.init.index_fill(-1, torch.tensor([k]), 0.0),
                           durations=stats.durations.index_fill(-2, torch.tensor([k]), 0.0))
    new = prior.map_update(empty, params)
    m0, kappa, df, psi = prior.niw["all"]
    torch.testing.assert_close(new.means[0, k], m0)
    torch.testing.assert_close(new.scale_tril[0, k] @ new.scale_tril[0, k].T, psi / (df + 2 + 2))
    torch.testing.assert_close(new.dur_mean[0, k], prior.dur_loc[k])
    torch.testing.assert_close(new.dur_std[0, k], (2 * prior.dur_rate[k] / (2 * prior.dur_shape[k] + 3)).sqrt())
    # the plain fit re-seeds this case with a warning (test_hsmm); under the prior nothing warns
    case = sample_demos(left_to_right_model(K=3), n=4)
    m = HSMM(3, 2, 60)
    res = m.fit(case, n_restarts=3, init="bins", prior=weak_prior(m, case), max_iter=30, verbose=False,
                generator=torch.Generator().manual_seed(2))
    assert torch.isfinite(res.log_likelihood).all() and not res.decreased.any()


def test_structural_zeros_stay_exact_zeros():
    model, demos, packed, params = small_case(K=3)
    mask = torch.zeros(3, 3, dtype=torch.bool)
    mask[0, 1] = mask[1, 2] = True  # left to right; the last state absorbs
    init_mask = torch.tensor([True, False, False])
    prior = weak_prior(model, demos, init_mask=init_mask, trans_mask=mask)
    model.fit(demos, n_restarts=2, prior=prior, max_iter=10, verbose=False, generator=torch.Generator().manual_seed(0))
    P = model.log_trans.exp()
    assert (P[~mask] == 0).all() and (P[mask] == 1).all()
    assert (model.log_init.exp()[1:] == 0).all()


def test_weak_prior_closes_most_of_the_heldout_gap():
    g = torch.Generator().manual_seed(0)
    true = ring_model(g)
    train = sample_set(true, 4, 60, 40, g)
    test = sample_set(true, 10, 60, 40, g)
    plain = HSMM(4, 3, 40)
    plain.fit(train, n_restarts=4, reg=1e-3, verbose=False, generator=torch.Generator().manual_seed(1))
    assert (plain.log_trans.exp() < 1e-30).sum() > 4  # unseen switches (beyond the diagonal) get probability ~0
    bayes = HSMM(4, 3, 40)
    bayes.fit(train, n_restarts=4, prior=weak_prior(bayes, train), verbose=False,
              generator=torch.Generator().manual_seed(1))
    a, b, c = heldout_per_point(true, test), heldout_per_point(plain, test), heldout_per_point(bayes, test)
    closed = (c - b) / (a - b)
    print(f"held-out nats/point: true {a:.4f}, eq. 19 {b:.4f}, weak_prior {c:.4f}; gap closed {closed:.1%}")
    assert closed > 0.6, (a, b, c)


def test_float32_map_em_fits():
    demos = [d.float() for d in sample_demos(left_to_right_model(K=3), n=3, T=60)]
    model = HSMM(3, 2, 60, dtype=torch.float32)
    prior = weak_prior(model, demos)
    assert prior.dtype == torch.float32
    res = model.fit(demos, n_restarts=2, prior=prior, max_iter=15, verbose=False, generator=torch.Generator().manual_seed(0))
    assert model.means.dtype == torch.float32 and torch.isfinite(res.log_likelihood + res.log_prior).all()
    ref = HSMM(3, 2, 60)
    ref.fit([d.double() for d in demos], n_restarts=2, prior=weak_prior(ref, [d.double() for d in demos]), max_iter=15,
            verbose=False, generator=torch.Generator().manual_seed(0))
    # restarts that reach one optimum under two labellings tie: compare the states up to relabelling
    order = lambda m: m[torch.argsort(m[:, 0])]  # noqa: E731
    torch.testing.assert_close(order(model.means.double()), order(ref.means), atol=1e-3, rtol=0)


def test_prior_from_sigmas_is_close_to_eq19_and_proper():
    demos = grouped_case()
    model = HSMM(3, 4, 30, groups={"a": [0, 1], "b": [2, 3]})
    sig = {"a": 0.1, "b": 0.5}
    prior = prior_from_sigmas(model, demos, sig)
    assert prior.proper
    packed, params = start_params(model, demos)
    stats = e_step(packed, params, model.max_duration)
    reg_var = model._reg_variance(sig)
    cov = prior.emission_map(stats.weight, stats.mean, stats.cov)[1]
    # the diagonal floor of eq. 19 holds up to the N/(N + 2d + 4) factor on the data term
    n_bar = packed.X.shape[0] / 3
    diag = cov.diagonal(dim1=-2, dim2=-1)
    assert (diag >= reg_var * (n_bar + 8) / (stats.weight[..., None] + 8) * 0.999).all()


def test_priors_of_a_sensorimotor_model_from_its_demos():
    from experiments.tasks.dressing import synthetic_dressing
    from torchhsmm.sensorimotor import SensorimotorHSMM

    data = synthetic_dressing(2, 1, generator=torch.Generator().manual_seed(0))
    sm = SensorimotorHSMM(3, 2, 2, 2, 80)
    ys = sm.demo_observations(data.demos)
    a, b = weak_prior(sm, data.demos), weak_prior(sm, ys)
    assert list(a.blocks) == ["frame1", "frame2", "sensory"]
    torch.testing.assert_close(a.niw["sensory"].scale, b.niw["sensory"].scale)
    p = prior_from_sigmas(sm, ys, sm.regularisation(motor=0.01, sensory=0.3))
    n_bar = sum(y.shape[0] for y in ys) / 3
    torch.testing.assert_close(p.niw["sensory"].scale, 0.09 * (n_bar + 8) * torch.eye(2, dtype=F64))
    with pytest.raises(TypeError, match=r"demos is a Demos; pass a SensorimotorHSMM"):
        weak_prior(HSMM(sm.n_states, sm.n_dims, sm.max_duration, groups=sm.groups), data.demos)


def test_prior_errors_name_the_field():
    demos = grouped_case()
    model = HSMM(3, 4, 30, groups={"a": [0, 1], "b": [2, 3]})
    prior = weak_prior(model, demos)
    with pytest.raises(ValueError, match=r"give either reg \(eq. 19\) or prior, not both"):
        model.fit(demos, reg=0.1, prior=prior, generator=torch.Generator().manual_seed(0))
    with pytest.raises(TypeError, match=r"prior must be a torchhsmm.bayes.HSMMPrior; got dict"):
        model.fit(demos, prior={}, generator=torch.Generator().manual_seed(0))
    other = HSMM(3, 4, 30, groups={"a": [0, 1, 2], "b": [3]})
    with pytest.raises(ValueError, match=r"prior.blocks are .*the model's covariance blocks are"):
        other.fit(demos, prior=prior, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"prior.n_states is 3; the model has n_states = 2"):
        HSMM(2, 4, 30, groups={"a": [0, 1], "b": [2, 3]}).fit(demos, prior=prior, generator=torch.Generator().manual_seed(0))
    niw = dict(prior.niw)
    niw["a"] = niw["a"]._replace(loc=torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"niw\['a'\].loc has shape \(3,\); expected a shape broadcastable to \(3, 2\)"):
        HSMMPrior(3, 4, prior.blocks, niw, prior.init_concentration, prior.trans_concentration, prior.dur_loc,
                  prior.dur_kappa, prior.dur_shape, prior.dur_rate)
    with pytest.raises(ValueError, match=r"niw must have one entry per block \['a', 'b'\]"):
        HSMMPrior(3, 4, prior.blocks, {"a": niw["b"]}, prior.init_concentration, prior.trans_concentration,
                  prior.dur_loc, prior.dur_kappa, prior.dur_shape, prior.dur_rate)
    with pytest.raises(ValueError, match=r"trans_concentration must be >= 1.0"):
        HSMMPrior(3, 4, prior.blocks, prior.niw, prior.init_concentration, 0.5 * prior.trans_concentration,
                  prior.dur_loc, prior.dur_kappa, prior.dur_shape, prior.dur_rate)
    with pytest.raises(ValueError, match=r"trans_mask has shape \(2, 2\); expected \(3, 3\)"):
        weak_prior(model, demos, trans_mask=torch.ones(2, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"unknown group 'c'"):
        prior_from_sigmas(model, demos, {"c": 0.1})
    with pytest.raises(ValueError, match=r"prior works with procedure='hsmm' only"):
        model.fit(demos, prior=prior, procedure="hmm-then-count", generator=torch.Generator().manual_seed(0))


# ---------------------------------------------------------------------- §3 the Pyro model

pyro = pytest.importorskip("pyro")
import pyro.distributions as pdist  # noqa: E402

from torchhsmm.bayes import (BayesianHSMM, HSMMDistribution, as_models, posterior_predictive,  # noqa: E402
                             posterior_state_marginals, relabel)
from torchhsmm.online import Filter  # noqa: E402
from torchhsmm.duration import gaussian_log_durations  # noqa: E402


def tiny_fit(K=3, n=2, D=20, n_demos=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    true = ring_model(g, n_states=K, n_dims=n, max_duration=D)
    demos = sample_set(true, n_demos, 30, 10, g)
    model = HSMM(K, n, D)
    prior = weak_prior(model, demos)
    model.fit(demos, n_restarts=2, prior=prior, verbose=False, generator=torch.Generator().manual_seed(0))
    return true, demos, model, prior


def test_distribution_log_prob_equals_hsmm_log_prob_and_is_differentiable():
    true, demos, model, prior = tiny_fit()
    x = torch.nn.utils.rnn.pad_sequence(demos, batch_first=True)
    lengths = torch.tensor([d.shape[0] for d in demos])
    d = HSMMDistribution(model, lengths=lengths)
    assert d.batch_shape == (3,)
    torch.testing.assert_close(d.log_prob(x), model.log_prob(x, lengths), atol=1e-10, rtol=0)
    means = model.means.clone().requires_grad_()
    p = model.params()._replace(means=means)
    HSMMDistribution(p, model.max_duration).log_prob(demos[0]).backward()
    assert torch.isfinite(means.grad).all() and means.grad.abs().sum() > 0
    with pytest.raises(TypeError, match=r"HSMMDistribution takes an HSMM or Params; got str"):
        HSMMDistribution("model")
    with pytest.raises(ValueError, match=r"max_duration is required"):
        HSMMDistribution(model.params())
    with pytest.raises(ValueError, match=r"value has shape \(5, 3\); expected \(\.\.\., T, 2\)"):
        HSMMDistribution(model, validate_args=True).log_prob(torch.zeros(5, 3, dtype=F64))


def test_distribution_equals_an_expanded_state_discrete_hmm():
    # (state, residual time) expansion plus a start state: a plain HMM with the same marginal
    g = torch.Generator().manual_seed(3)
    K, D, T = 2, 4, 7
    model = HSMM(K, 1, D)
    model.means.copy_(torch.tensor([[0.0], [1.5]], dtype=F64))
    model.scale_tril.copy_(torch.tensor([0.7, 0.9], dtype=F64).view(2, 1, 1))
    model.dur_mean.copy_(torch.tensor([2.0, 3.0], dtype=F64))
    model.dur_std.copy_(torch.tensor([1.0, 1.5], dtype=F64))
    model.log_init.copy_(torch.tensor([0.3, 0.7], dtype=F64).log())
    log_dur = model.log_duration()
    S = 1 + K * D
    ninf = float("-inf")
    A = torch.full((S, S), ninf, dtype=F64)
    state = lambda k, r: 1 + k * D + (r - 1)  # noqa: E731
    for k in range(K):
        for r in range(1, D + 1):
            A[0, state(k, r)] = model.log_init[k] + log_dur[k, r - 1]
            if r > 1:
                A[state(k, r), state(k, r - 1)] = 0.0
            else:
                for j in range(K):
                    if j != k:
                        for r2 in range(1, D + 1):
                            A[state(k, 1), state(j, r2)] = model.log_trans[k, j] + log_dur[j, r2 - 1]
    A[0, 0] = ninf
    init = torch.full((S,), ninf, dtype=F64)
    init[0] = 0.0
    loc = torch.cat([torch.zeros(1, 1, dtype=F64), model.means.repeat_interleave(D, 0)])
    scale = torch.cat([torch.ones(1, 1, 1, dtype=F64), model.scale_tril.repeat_interleave(D, 0)])
    hmm = pdist.DiscreteHMM(init, A, pdist.MultivariateNormal(loc, scale_tril=scale))
    x = model.sample(T, generator=g).x
    torch.testing.assert_close(HSMMDistribution(model).log_prob(x), hmm.log_prob(x), atol=1e-10, rtol=0)


def test_relabel_undoes_a_known_permutation():
    _, _, model, _ = tiny_fit()
    ref = model.params()
    S = 4
    g = torch.Generator().manual_seed(0)
    samples = Params(*(None if t is None else t.expand(S, *t.shape).clone() for t in ref))
    samples = samples._replace(means=samples.means + 0.05 * torch.randn(samples.means.shape, generator=g, dtype=F64))
    perm = torch.tensor([2, 0, 1])
    shuffled = Params(samples.log_init[:, perm], samples.log_trans[:, perm][:, :, perm], samples.dur_mean[:, perm],
                      samples.dur_std[:, perm], samples.means[:, perm], samples.scale_tril[:, perm],
                      None if samples.log_end is None else samples.log_end[:, perm])
    back = relabel(shuffled, ref)
    for a, b in zip(back, samples):
        assert (a is None and b is None) or torch.equal(a, b)


def test_sites_round_trip_the_parameters():
    _, demos, model, prior = tiny_fit()
    bh = BayesianHSMM(model, prior)
    again = bh.params_from_sites(bh.sites_from_params(model.params()))
    for a, b in zip(again, model.params()):
        torch.testing.assert_close(a, b)  # the end event (fixed, not a site) comes back as it was
    with pytest.raises(ValueError, match=r"latent must be a subset of"):
        BayesianHSMM(model, prior, latent=("weights",))


def test_svi_posterior_median_is_near_the_map():
    # means and switches latent: there the Pyro priors are the NIW conditional and the Dirichlets of
    # MAP-EM, so the MAP-EM fit is the Pyro model's conditional mode (the LKJ-based covariance prior
    # and the moment-matched duration update are not exactly MAP-EM's; see the module docstring)
    pyro.set_rng_seed(0)
    _, demos, model, prior = tiny_fit()
    bh = BayesianHSMM(model, prior, latent=("init", "trans", "means"))
    guide, losses = bh.svi(demos, num_steps=200, lr=0.03)
    assert sum(losses[-20:]) < sum(losses[:20])
    samples = bh.guide_samples(guide, 200, demos)
    median = bh.params_from_sites(guide.median(*bh._pad(demos)))
    sd = samples.means.std(0)
    gap = (median.means - model.means).abs() / sd
    assert (gap < 0.5).all(), gap
    # posterior samples run through the message passing in the batch layout (leading S)
    dist = HSMMDistribution(samples, model.max_duration)
    assert dist.batch_shape == (200,)
    assert torch.isfinite(dist.log_prob(demos[0])).all()
    few = samples.index(slice(0, 5))
    gamma = posterior_state_marginals(few, model.max_duration, demos[0])
    torch.testing.assert_close(gamma.sum(-1), torch.ones(demos[0].shape[0], dtype=F64))
    models = as_models(model, few)
    mean = torch.stack([m.posterior(demos[0]).state_marginals for m in models]).mean(0)
    torch.testing.assert_close(gamma, mean)
    f = Filter(models[0])
    probs, _ = f.step(demos[0][0])
    assert torch.isfinite(probs).all()
    assert posterior_predictive(few, model.max_duration, 12).shape == (5, 12, 2)


def test_nuts_matches_an_exact_grid_posterior():
    # K = 2, 1-D, only the means latent: the exact posterior on a grid is cheap
    pyro.set_rng_seed(1)
    g = torch.Generator().manual_seed(5)
    K, D = 2, 10
    true = HSMM(K, 1, D)
    true.means.copy_(torch.tensor([[-1.5], [1.5]], dtype=F64))
    true.scale_tril.copy_(torch.full((2, 1, 1), 0.6, dtype=F64))
    true.dur_mean.copy_(torch.tensor([4.0, 6.0], dtype=F64))
    true.dur_std.copy_(torch.tensor([1.0, 1.5], dtype=F64))
    demos = [true.sample(20, generator=g).x for _ in range(2)]
    model = HSMM(K, 1, D)
    model.load_state_dict(true.state_dict())
    prior = weak_prior(model, demos)
    bh = BayesianHSMM(model, prior, latent=("means",))
    samples, mcmc = bh.nuts(demos, num_samples=120, warmup_steps=60, max_tree_depth=3)
    mu = samples.means[:, :, 0]  # (S, 2)
    # exact: grid over (μ0, μ1) of likelihood × prior (Normal(m₀, Σ/κ₀) with Σ fixed)
    # the posterior is unimodal here (the states differ in their fixed durations); a grid of ±1 around
    # the truth holds all of its mass
    grid = torch.linspace(-1.0, 1.0, 101, dtype=F64)
    m0, m1 = torch.meshgrid(grid - 1.5, grid + 1.5, indexing="ij")
    means = torch.stack([m0, m1], -1).reshape(-1, 2, 1)
    p = Params(*(None if t is None else t.expand(means.shape[0], *t.shape) for t in model.params()))._replace(means=means)
    loglik = sum(HSMMDistribution(p, D).log_prob(x) for x in demos)
    loc, kappa = prior.niw["all"].loc, prior.niw["all"].kappa
    sd = model.scale_tril[:, 0, 0] / kappa.sqrt()
    logprior = pdist.Normal(loc[0], sd).log_prob(means[..., 0]).sum(-1)
    w = torch.softmax(loglik + logprior, 0)
    exact = (w[:, None] * means[..., 0]).sum(0)
    edge = (m0.reshape(-1) == m0.min()) | (m0.reshape(-1) == m0.max()) | (m1.reshape(-1) == m1.min()) | \
        (m1.reshape(-1) == m1.max())
    assert w[edge].sum() < 1e-6
    ess = pyro.ops.stats.effective_sample_size(mu.unsqueeze(0))
    mcse = mu.std(0) / ess.sqrt()
    assert ((mu.mean(0) - exact).abs() < 3 * mcse).all(), (mu.mean(0), exact, mcse)


def test_bayes_imports_no_model_class():
    # the one arrow back up is gone: bayes depends on Params and sampling.sample, never on hsmm
    import ast
    import inspect

    import torchhsmm.bayes.prior as prior_module
    import torchhsmm.bayes.pyro_model as pyro_module

    for module in (prior_module, pyro_module):
        tree = ast.parse(inspect.getsource(module))
        imported = [node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
        assert not [m for m in imported if m and m.split(".")[-1] in ("hsmm", "sensorimotor", "skill")], module


def test_sampling_function_is_what_the_model_and_the_distribution_draw():
    from torchhsmm.sampling import sample

    model = HSMM(3, 2, 15)
    model.dur_mean.copy_(torch.tensor([3.0, 5.0, 7.0], dtype=F64))
    model.means.copy_(torch.tensor([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]], dtype=F64))
    model.has_end.fill_(True)
    model.log_end.copy_(torch.tensor([0.2, 0.5, 1.0], dtype=F64).log())
    x, z = model.sample(50, generator=torch.Generator().manual_seed(1), n=3)
    x2, z2 = sample(model.params(), 15, 50, generator=torch.Generator().manual_seed(1), n=3)
    assert torch.equal(z, z2) and torch.equal(x, x2) and z.shape == (3, 50) and x.shape == (3, 50, 2)
    # state 2 has p_end = 1: once entered, it absorbs until T
    for row in z:
        entered = (row == 2).nonzero()
        if entered.numel():
            assert bool((row[int(entered[0]):] == 2).all())
    torch.manual_seed(4)
    draws = HSMMDistribution(model, duration=20).sample((2,))
    torch.manual_seed(4)
    assert torch.equal(draws, sample(model.params(), 15, 20, n=2).x)
    with pytest.raises(ValueError, match="T must be a positive int; got 0"):
        sample(model.params(), 15, 0)
