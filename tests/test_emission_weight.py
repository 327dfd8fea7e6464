"""E-step emission weights (stream weights) and deterministic annealing: ``HSMM.fit(emission_weight=...)``."""

import math

import pytest
import torch

from torchhsmm.em import (Anneal, EmissionWeights, Params, _posterior, emission_weight_schedule, pack_demos,
                          params_from_labels, run_em)
from torchhsmm.duration import gaussian_log_durations
from torchhsmm.hsmm import HSMM
from torchhsmm.init import initial_labels

from test_hsmm import left_to_right_model, sample_demos
from test_messages import brute_force

F64 = torch.float64


def _random_params(K, n, D, seed, block=None):
    """One restart of random HSMM parameters (R = 1); ``block`` (n, n) bool zeroes cross-group covariance."""
    g = torch.Generator().manual_seed(seed)
    log_init = torch.randn(1, K, generator=g, dtype=F64).log_softmax(-1)
    logits = torch.randn(1, K, K, generator=g, dtype=F64).masked_fill(torch.eye(K, dtype=torch.bool), float("-inf"))
    A = torch.randn(1, K, n, n, generator=g, dtype=F64)
    cov = A @ A.transpose(-1, -2) + 0.5 * torch.eye(n, dtype=F64)
    if block is not None:
        cov = cov * block
    return Params(log_init, logits.log_softmax(-1), 1.5 + 2 * torch.rand(1, K, generator=g, dtype=F64),
                  0.5 + torch.rand(1, K, generator=g, dtype=F64), torch.randn(1, K, n, generator=g, dtype=F64),
                  torch.linalg.cholesky(cov))


@pytest.mark.usefixtures("kernel_backend")
@pytest.mark.parametrize("censored", [True, False])
@pytest.mark.parametrize("w", [0.3, 0.05])
def test_tempered_posterior_equals_enumeration_with_emissions_raised_to_w(w, censored):
    K, n, D, T = 3, 2, 3, 6
    params = _random_params(K, n, D, seed=11)
    x = torch.randn(T, n, generator=torch.Generator().manual_seed(3), dtype=F64)
    packed = pack_demos([x])
    post = _posterior(packed, params, D, censored, torch.tensor([[w]], dtype=F64), None)
    # the oracle: every path scored with p(x_t | z_t)^w, emissions from torch.distributions
    dist = torch.distributions.MultivariateNormal(params.means[0], scale_tril=params.scale_tril[0])
    emit_w = w * dist.log_prob(x[:, None, :])  # (T, K)
    log_dur = gaussian_log_durations(params.dur_mean[0], params.dur_std[0], D)
    logz, marg, trans, dur, _, _ = brute_force(params.log_init[0], params.log_trans[0], log_dur, emit_w, censored)
    torch.testing.assert_close(post.log_likelihood[0, 0], logz, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.state_marginals[0, 0], marg, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.expected_transitions[0, 0], trans, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.expected_durations[0, 0], dur, rtol=0, atol=1e-10)


@pytest.mark.usefixtures("kernel_backend")
def test_per_group_weights_equal_enumeration_with_each_block_raised_to_its_weight():
    K, D, T = 2, 3, 5
    groups = {"a": [0, 2], "b": [1]}  # not contiguous: the split must not assume it
    block = torch.zeros(3, 3, dtype=torch.bool)
    for dims in groups.values():
        idx = torch.tensor(dims)
        block[idx[:, None], idx[None, :]] = True
    params = _random_params(K, 3, D, seed=5, block=block)
    x = torch.randn(T, 3, generator=torch.Generator().manual_seed(4), dtype=F64)
    weights = torch.tensor([[0.2, 0.7]], dtype=F64)
    post = _posterior(pack_demos([x]), params, D, True, weights, groups)
    cov = params.scale_tril[0] @ params.scale_tril[0].mT
    emit = torch.zeros(T, K, dtype=F64)
    for wg, dims in zip(weights[0], groups.values()):
        idx = torch.tensor(dims)
        d = torch.distributions.MultivariateNormal(params.means[0][:, idx], cov[:, idx[:, None], idx[None, :]])
        emit += wg * d.log_prob(x[:, None, idx])
    log_dur = gaussian_log_durations(params.dur_mean[0], params.dur_std[0], D)
    logz, marg, *_ = brute_force(params.log_init[0], params.log_trans[0], log_dur, emit, True)
    torch.testing.assert_close(post.log_likelihood[0, 0], logz, rtol=0, atol=1e-10)
    torch.testing.assert_close(post.state_marginals[0, 0], marg, rtol=0, atol=1e-10)
    # equal weights on every group: the whole log-density times w
    same = _posterior(pack_demos([x]), params, D, True, torch.tensor([[0.4, 0.4]], dtype=F64), groups)
    whole = _posterior(pack_demos([x]), params, D, True, torch.tensor([[0.4]], dtype=F64), None)
    torch.testing.assert_close(same.state_marginals, whole.state_marginals, rtol=0, atol=1e-12)


def _demos():
    return sample_demos(left_to_right_model(K=3), n=3, T=60)


@pytest.mark.usefixtures("kernel_backend")
@pytest.mark.parametrize("w", [0.3, "auto", {"a": 0.1}])
def test_em_is_monotone_in_the_tempered_objective(w):
    demos = _demos()
    model = HSMM(3, 2, 60, groups={"a": [0], "b": [1]})
    res = model.fit(demos, n_restarts=3, emission_weight=w, tol=1e-300, max_iter=15, reg=1e-3,
                    generator=torch.Generator().manual_seed(0), verbose=False)
    assert res.objective == "tempered log-likelihood"
    for h in res.history:
        assert all(b >= a - 1e-9 * abs(a) for a, b in zip(h, h[1:])), h
    assert not res.decreased.any()
    # objective_value is the tempered normaliser of the final parameters; log_likelihood the untempered one
    packed = pack_demos(demos)
    spec = res.emission_weight[0]
    groups = {"a": [0], "b": [1]} if isinstance(spec, dict) else None
    weights = torch.tensor([list(spec.values()) if isinstance(spec, dict) else [spec]], dtype=F64).expand(3, -1)
    post = _posterior(packed, res.params, 60, True, weights, groups)
    torch.testing.assert_close(res.objective_value, post.log_likelihood.sum(-1), rtol=1e-12, atol=0)
    untempered = _posterior(packed, res.params, 60, True)
    torch.testing.assert_close(res.log_likelihood, untempered.log_likelihood.sum(-1), rtol=1e-12, atol=0)
    assert res.best == int(res.objective_value.argmax())
    assert (res.objective_value > res.log_likelihood).all()  # w < 1 on densities < 1 per point


def test_weight_one_is_plain_em_exactly():
    demos = _demos()
    runs = []
    for kwargs in ({}, {"emission_weight": 1.0}, {"emission_weight": 1}, {"emission_weight": {"a": 1.0}}):
        model = HSMM(3, 2, 60, groups={"a": [0], "b": [1]})
        res = model.fit(demos, n_restarts=2, generator=torch.Generator().manual_seed(0), verbose=False, **kwargs)
        runs.append((res, model.state_dict()))
    ref, ref_state = runs[0]
    assert ref.objective == "log-likelihood" and ref.emission_weight is None
    for res, state in runs[1:]:
        assert res.history == ref.history and torch.equal(res.log_likelihood, ref.log_likelihood)
        assert all(torch.equal(state[k], ref_state[k]) for k in ref_state)
        torch.testing.assert_close(res.objective_value, res.log_likelihood, rtol=0, atol=0)


def test_auto_is_states_per_mean_length():
    demos = _demos()
    mean_length = sum(d.shape[0] for d in demos) / len(demos)
    res = HSMM(3, 2, 60).fit(demos, n_restarts=1, emission_weight="auto", max_iter=3, verbose=False, generator=torch.Generator().manual_seed(0))
    assert res.emission_weight == [pytest.approx(3 / mean_length, rel=1e-12)]
    sched, per_group, resolved = emission_weight_schedule("auto", {}, False, 200, 50.0)
    assert resolved == 1.0 and sched.tolist() == [[1.0]]  # clipped: never above 1


def test_annealing_rises_geometrically_and_ends_in_plain_em():
    sched, _, resolved = emission_weight_schedule(Anneal(0.01, 3), {}, False, 3, 60.0)
    torch.testing.assert_close(sched[:, 0], torch.tensor([0.01, 0.1, 1.0], dtype=F64), rtol=1e-12, atol=0)
    assert resolved == Anneal(0.01, 3)
    demos = _demos()
    model = HSMM(3, 2, 60)
    res = model.fit(demos, n_restarts=2, emission_weight=Anneal(0.05, 3), generator=torch.Generator().manual_seed(0),
                    verbose=False)
    assert res.objective == "log-likelihood" and res.history_level is not None
    for h, lv in zip(res.history, res.history_level):
        assert lv == sorted(lv) and lv[0] == 0 and lv[-1] == 2 and len(lv) == len(h)
        for level in range(3):  # monotone within each level
            vals = [v for v, l in zip(h, lv) if l == level]
            assert all(b >= a - 1e-9 * abs(a) for a, b in zip(vals, vals[1:]))
    # the last level is plain EM: its objective is the untempered log-likelihood
    torch.testing.assert_close(res.objective_value, res.log_likelihood, rtol=1e-12, atol=0)
    assert res.converged.all()


def test_a_level_that_does_not_converge_moves_on_after_max_iter():
    demos = _demos()
    res = HSMM(3, 2, 60).fit(demos, n_restarts=1, emission_weight=Anneal(0.05, 3), max_iter=2, tol=1e-300,
                             verbose=False, generator=torch.Generator().manual_seed(0))
    assert res.history_level == [[0, 0, 1, 1, 2, 2]] and not res.converged.any() and int(res.n_iter[0]) == 6


def test_map_em_accepts_weights_and_is_monotone():
    from torchhsmm.bayes import weak_prior

    demos = _demos()
    model = HSMM(3, 2, 60, groups={"a": [0], "b": [1]})
    prior = weak_prior(model, demos)
    res = model.fit(demos, n_restarts=2, prior=prior, emission_weight={"a": 0.2, "b": 0.5}, tol=1e-300, max_iter=12,
                    generator=torch.Generator().manual_seed(0), verbose=False)
    assert res.objective == "tempered log-likelihood + tempered log-prior"
    assert not res.decreased.any()
    for h in res.history:
        assert all(b >= a - 1e-9 * abs(a) for a, b in zip(h, h[1:])), h
    torch.testing.assert_close(res.log_prior, prior.log_prob(res.params), rtol=1e-12, atol=0)
    # the block weights scale each block's emission log-prior: weight 1 everywhere is the plain log-prior
    ones = {name: torch.ones(2, dtype=F64) for name in prior.blocks}
    torch.testing.assert_close(prior.log_prob(res.params, block_weights=ones), prior.log_prob(res.params))


def test_heldout_selection_over_a_grid_of_weights():
    demos = _demos()
    model = HSMM(3, 2, 60)
    res = model.fit(demos, n_restarts=2, emission_weight=[1.0, 0.1, "auto"], select="heldout", folds=3,
                    generator=torch.Generator().manual_seed(0), verbose=False, max_iter=20)
    assert len(res.emission_weight) == 6 and res.heldout.total.shape == (6,)
    assert res.emission_weight[:2] == [1.0, 1.0] and res.emission_weight[2:4] == [0.1, 0.1]
    assert res.best == int(res.heldout.total.argmax())
    # the scores are of the untempered fold models: the w = 1 rows equal a plain held-out fit
    plain = HSMM(3, 2, 60).fit(demos, n_restarts=2, select="heldout", folds=3,
                               generator=torch.Generator().manual_seed(0), verbose=False, max_iter=20)
    torch.testing.assert_close(res.heldout.total[:2], plain.heldout.total, rtol=1e-12, atol=0)
    torch.testing.assert_close(model.means, res.params.means[res.best])


def test_sensorimotor_fit_passes_the_weight_through():
    from torchhsmm.sensorimotor import SensorimotorHSMM

    demos = _demos()
    model = SensorimotorHSMM(3, 1, 1, 1, 60)
    res = model.fit([d.clone() for d in demos], emission_weight={"sensory": 0.1}, n_restarts=1, max_iter=3,
                    verbose=False, generator=torch.Generator().manual_seed(0))
    assert res.emission_weight == [{"frame1": 1.0, "sensory": 0.1}] and res.objective == "tempered log-likelihood"


def test_float32_tempered_fit_is_finite():
    demos = [d.float() for d in _demos()]
    model = HSMM(3, 2, 60, dtype=torch.float32)
    res = model.fit(demos, n_restarts=2, emission_weight="auto", verbose=False, max_iter=10, generator=torch.Generator().manual_seed(0))
    assert model.means.dtype == torch.float32 and torch.isfinite(res.log_likelihood).all()
    assert torch.isfinite(res.objective_value).all()


@pytest.mark.parametrize("bad,match,err", [
    (0.0, r"emission_weight must be a float in \(0, 1\]; got 0.0", ValueError),
    (1.5, r"emission_weight must be a float in \(0, 1\]; got 1.5", ValueError),
    (float("nan"), r"emission_weight must be a float in \(0, 1\]; got nan", ValueError),
    ("fast", r"emission_weight must be a float in \(0, 1\], 'auto' or an Anneal; got 'fast'", ValueError),
    (True, r"emission_weight must be a float .* got bool", TypeError),
    ({"zz": 0.1}, r"emission_weight names unknown group\(s\) \['zz'\]; the model has groups \['a', 'b'\]", ValueError),
    ({"a": -1.0}, r"emission_weight\['a'\] must be a float in \(0, 1\]; got -1.0", ValueError),
    (Anneal(0.1, 1), r"emission_weight=Anneal\(levels=...\) must be an int >= 2 .*got 1", ValueError),
    ([0.1, 1.0], r"emission_weight as a list \(a grid of settings\) needs select='heldout'.*got select='likelihood'",
     ValueError),
    ([], r"needs select='heldout'", ValueError),
])
def test_bad_emission_weight_is_refused_naming_the_argument(bad, match, err):
    model = HSMM(3, 2, 60, groups={"a": [0], "b": [1]})
    with pytest.raises(err, match=match):
        model.fit(_demos(), n_restarts=1, max_iter=2, emission_weight=bad, verbose=False, generator=torch.Generator().manual_seed(0))


def test_per_group_weight_needs_separate_covariance_blocks():
    model = HSMM(3, 2, 60, groups={"a": [0], "b": [1]}, covariance="full")
    with pytest.raises(ValueError, match=r"emission_weight as a dict group -> weight needs block-diagonal covariances"):
        model.fit(_demos(), n_restarts=1, max_iter=2, emission_weight={"a": 0.1}, verbose=False, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"emission_weight != 1 works with procedure='hsmm' only"):
        model.fit(_demos(), n_restarts=1, max_iter=2, emission_weight=0.5, procedure="hmm-then-count", verbose=False, generator=torch.Generator().manual_seed(0))


def test_run_em_checks_the_schedule_rows():
    demos = _demos()
    packed = pack_demos(demos)
    labels = initial_labels("bins", packed.X, packed.lengths.tolist(), 3, 2, torch.Generator().manual_seed(0))
    reg = torch.full((2,), 1e-6, dtype=F64)
    start = params_from_labels(packed, labels, 3, reg, None, 1.0)
    weights = EmissionWeights(torch.full((3, 1, 1), 0.5, dtype=F64), None, [0.5] * 3)
    with pytest.raises(ValueError, match=r"emission_weights.schedule has 3 rows; expected one per restart \(2\)"):
        run_em(packed, start, 60, reg, None, 2, 1e-4, torch.Generator(), verbose=False, emission_weights=weights)
