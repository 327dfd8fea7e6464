import io
import math

import numpy as np
import pytest
import torch

from torchhsmm.gaussian import emission_log_prob
from torchhsmm.hsmm import HSMM
from torchhsmm.messages import filter_messages, hmm_forward_backward, hmm_viterbi

F64 = torch.float64


def left_to_right_model(K=3, n=2, D=60, seed=0):
    """A known model: states on a circle, left-to-right with a loop back, distinct durations."""
    m = HSMM(K, n, D)
    angles = torch.arange(K, dtype=F64) * 2 * math.pi / K
    means = torch.zeros(K, n, dtype=F64)
    means[:, 0], means[:, 1] = 3 * angles.cos(), 3 * angles.sin()
    m.means.copy_(means)
    m.scale_tril.copy_(0.4 * torch.eye(n, dtype=F64).expand(K, n, n))
    m.dur_mean.copy_(torch.linspace(10, 25, K, dtype=F64))
    m.dur_std.copy_(torch.linspace(1.5, 3.0, K, dtype=F64))
    trans = torch.full((K, K), float("-inf"), dtype=F64)
    for k in range(K):
        trans[k, (k + 1) % K] = 0.0
    m.log_trans.copy_(trans)
    init = torch.full((K,), float("-inf"), dtype=F64)
    init[0] = 0.0
    m.log_init.copy_(init)
    return m


def sample_demos(model, n=6, T=120, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [model.sample(T + 7 * i, generator=g).x for i in range(n)]


def match_states(true_means, means):
    """Index of the learned state nearest to each true state."""
    return torch.cdist(true_means, means).argmin(-1)


def test_em_recovers_a_sampled_hsmm():
    true = left_to_right_model()
    demos = sample_demos(true)
    model = HSMM(3, 2, 60)
    res = model.fit(demos, n_restarts=4, generator=torch.Generator().manual_seed(0), verbose=False)
    idx = match_states(true.means, model.means)
    assert len(set(idx.tolist())) == 3
    rel = (model.dur_mean[idx] - true.dur_mean).abs() / true.dur_mean
    assert rel.max() < 0.10, rel
    torch.testing.assert_close(model.means[idx], true.means, atol=0.1, rtol=0)
    learned = model.log_trans.exp()[idx][:, idx]
    torch.testing.assert_close(learned, true.log_trans.exp(), atol=0.05, rtol=0)
    assert res.converged[res.best]
    assert res.log_likelihood[res.best] == res.log_likelihood.max()


def reach_like_demos(n=4, seed=0):
    """Left-to-right demos: three phases of random lengths around three points."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.tensor([[0.0, 0.0], [2.0, 1.0], [4.0, 0.0]], dtype=F64)
    demos = []
    for _ in range(n):
        parts = [centres[k] + 0.3 * torch.randn(int(torch.randint(15, 30, (1,), generator=g)), 2, generator=g,
                                                 dtype=F64) for k in range(3)]
        demos.append(torch.cat(parts))
    return demos


def test_em_log_likelihood_never_decreases():
    for init, demos in (("kmeans", sample_demos(left_to_right_model(K=3), n=4)), ("bins", reach_like_demos())):
        res = HSMM(3, 2, 60).fit(demos, n_restarts=3, init=init, reg=0.0, max_iter=30, tol=1e-10,
                                 generator=torch.Generator().manual_seed(2), verbose=False)
        for hist in res.history:
            steps = np.diff(hist)
            assert (steps >= -1e-9 * np.abs(hist[:-1])).all(), (init, hist)
        assert not res.decreased.any()


def test_collapsed_state_is_reseeded_with_a_warning():
    # time bins cut across the loop of this model, and a state loses its weight (seen here,
    # without the end event, which takes EM elsewhere)
    demos = sample_demos(left_to_right_model(K=3), n=4)
    with pytest.warns(RuntimeWarning, match=r"lost their weight, as \(restart, state\): \[\(\d, \d\).*re-seeded"):
        res = HSMM(3, 2, 60).fit(demos, n_restarts=3, init="bins", reg=0.0, max_iter=30, tol=1e-10,
                                 generator=torch.Generator().manual_seed(2), verbose=False,
                                 end=False)  # the EM path seen without an end event
    assert torch.isfinite(res.log_likelihood).all()


def test_restarts_are_kept_and_best_is_selected():
    demos = sample_demos(left_to_right_model(), n=3)
    model = HSMM(3, 2, 60)
    res = model.fit(demos, n_restarts=5, init="random", generator=torch.Generator().manual_seed(3), verbose=False)
    assert res.params.means.shape == (5, 3, 2)
    assert len(res.history) == 5 and all(len(h) == int(n) for h, n in zip(res.history, res.n_iter))
    torch.testing.assert_close(model.means, res.params.means[res.best])
    # the kept final log-likelihood is that of the kept parameters
    best = res.params.index(res.best)
    other = HSMM(3, 2, 60)
    other.set_params(best)
    x = torch.nn.utils.rnn.pad_sequence(demos, batch_first=True)
    lengths = torch.tensor([d.shape[0] for d in demos])
    torch.testing.assert_close(other.log_prob(x, lengths).sum(), res.log_likelihood[res.best])


def test_hmm_then_count_baseline():
    true = left_to_right_model()
    demos = sample_demos(true)
    model = HSMM(3, 2, 60)
    res = model.fit(demos, n_restarts=2, procedure="hmm-then-count", generator=torch.Generator().manual_seed(0),
                    verbose=False)
    idx = match_states(true.means, model.means)
    rel = (model.dur_mean[idx] - true.dur_mean).abs() / true.dur_mean
    assert rel.max() < 0.15
    assert torch.isinf(torch.diagonal(model.log_trans)).all()
    assert res.params.dur_mean.shape == (2, 3)


def test_block_diagonal_covariances_and_group_regularisation():
    g = torch.Generator().manual_seed(0)
    demos = [torch.randn(50, 4, generator=g, dtype=F64) @ torch.randn(4, 4, generator=g, dtype=F64) for _ in range(3)]
    model = HSMM(2, 4, 30, groups={"a": [0, 1], "b": [2, 3]})
    model.fit(demos, n_restarts=2, reg={"a": 0.1, "b": 0.5}, generator=g, verbose=False)
    cov = model.covariances
    assert (cov[:, :2, 2:] == 0).all() and (cov[:, 2:, :2] == 0).all()
    # the Tikhonov term is a floor on every variance of its group (eq. 19)
    assert (torch.diagonal(cov, dim1=-2, dim2=-1)[:, 2:] >= 0.25 - 1e-12).all()
    full = HSMM(2, 4, 30, groups={"a": [0, 1], "b": [2, 3]}, covariance="full")
    full.fit(demos, n_restarts=1, generator=g, verbose=False)
    assert (full.covariances[:, :2, 2:] != 0).any()


def test_state_dict_round_trip_is_exact():
    model = left_to_right_model()
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    other = HSMM(3, 2, 60)
    other.load_state_dict(torch.load(buf))
    for name, value in model.state_dict().items():
        assert torch.equal(value, other.state_dict()[name]), name
    x = sample_demos(model, n=1)[0]
    assert torch.equal(model.log_prob(x), other.log_prob(x))


def test_inference_does_not_write_the_model():
    model = left_to_right_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    x = sample_demos(model, n=1)[0]
    model.log_prob(x), model.posterior(x), model.viterbi(x)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k])


def test_sample_is_reproducible():
    model = left_to_right_model()
    x1, z1 = model.sample(50, generator=torch.Generator().manual_seed(5))
    x2, z2 = model.sample(50, generator=torch.Generator().manual_seed(5))
    assert torch.equal(z1, z2) and torch.equal(x1, x2)
    assert z1.shape == (50,) and x1.shape == (50, 2)
    assert z1[0] == 0  # the known model starts in state 0


def test_viterbi_recovers_sampled_segmentation():
    model = left_to_right_model()
    x, z = model.sample(150, generator=torch.Generator().manual_seed(6))
    path = model.viterbi(x).path
    assert (path == z).double().mean() > 0.95


def test_float32_model_fits():
    demos = [d.float() for d in sample_demos(left_to_right_model(), n=3)]
    model = HSMM(3, 2, 60, dtype=torch.float32)
    res = model.fit(demos, n_restarts=2, generator=torch.Generator().manual_seed(0), verbose=False)
    assert model.means.dtype == torch.float32 and torch.isfinite(res.log_likelihood).all()


# ---------------------------------------------------------------- reduction to an HMM (hmmlearn)


def random_hmm(K=3, n=2, seed=0):
    rng = np.random.default_rng(seed)
    start = rng.dirichlet(np.ones(K))
    stay = rng.uniform(0.6, 0.9, K)
    off = rng.dirichlet(np.ones(K - 1), size=K)
    A = np.zeros((K, K))
    for k in range(K):
        A[k, [j for j in range(K) if j != k]] = (1 - stay[k]) * off[k]
        A[k, k] = stay[k]
    means = rng.normal(size=(K, n)) * 2
    covars = np.stack([np.eye(n) * rng.uniform(0.5, 1.5) for _ in range(K)])
    return start, A, means, covars


def test_geometric_durations_reduce_to_hmm_hmmlearn():
    hmmlearn = pytest.importorskip("hmmlearn.hmm")
    K, n, D = 3, 2, 400
    start, A, means, covars = random_hmm(K, n)
    ref = hmmlearn.GaussianHMM(K, covariance_type="full")
    ref.startprob_, ref.transmat_, ref.means_, ref.covars_ = start, A, means, covars
    X, _ = ref.sample(80, random_state=np.random.RandomState(0))
    stay = np.diag(A)
    d = np.arange(1, D + 1)
    log_dur = torch.tensor(np.log(1 - stay)[:, None] + (d - 1)[None] * np.log(stay)[:, None])
    log_dur = log_dur - torch.logsumexp(log_dur, -1, keepdim=True)
    trans = A / (1 - stay)[:, None]
    np.fill_diagonal(trans, 0)
    with np.errstate(divide="ignore"):
        log_trans = torch.tensor(np.log(trans))
    x = torch.tensor(X)
    log_emit = emission_log_prob(x, torch.tensor(means), torch.linalg.cholesky(torch.tensor(covars)))
    ll = filter_messages(torch.tensor(np.log(start)), log_trans, log_dur, log_emit).log_likelihood
    assert abs(ll.item() - ref.score(X)) < 1e-8
    # and the plain-HMM messages used by the baseline procedure
    post = hmm_forward_backward(torch.tensor(np.log(start)), torch.tensor(np.log(A)), log_emit)
    assert abs(post.log_likelihood.item() - ref.score(X)) < 1e-8
    np.testing.assert_allclose(post.state_marginals.numpy(), ref.predict_proba(X), atol=1e-10)
    path = hmm_viterbi(torch.tensor(np.log(start)), torch.tensor(np.log(A)), log_emit).path
    np.testing.assert_array_equal(path.numpy(), ref.predict(X))


# ---------------------------------------------------------------- bad input


def test_constructor_errors():
    with pytest.raises(ValueError, match=r"n_states must be >= 1; got 0"):
        HSMM(0, 2, 10)
    with pytest.raises(ValueError, match=r"max_duration must be >= 1; got 0"):
        HSMM(2, 2, 0)
    with pytest.raises(TypeError, match=r"n_dims must be an int; got float"):
        HSMM(2, 2.0, 10)
    with pytest.raises(ValueError, match=r"groups\['b'\] contains dimension 5; expected indices in 0..3"):
        HSMM(2, 4, 10, groups={"a": [0, 1], "b": [2, 5]})
    with pytest.raises(ValueError, match=r"groups\['b'\] and groups\['a'\] overlap in dimension 1"):
        HSMM(2, 4, 10, groups={"a": [0, 1], "b": [1, 2, 3]})
    with pytest.raises(ValueError, match=r"dimensions \[3\] are in no group"):
        HSMM(2, 4, 10, groups={"a": [0, 1], "b": [2]})
    with pytest.raises(ValueError, match=r"covariance must be 'block' or 'full'"):
        HSMM(2, 4, 10, covariance="diag")


def test_fit_errors():
    model = HSMM(2, 3, 10, groups={"pos": [0, 1], "sensory": [2]})
    ok = torch.zeros(20, 3, dtype=F64)
    with pytest.raises(ValueError, match=r"demos is empty"):
        model.fit([], generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"demos\[1\] has 4 columns; the model was built for 3"):
        model.fit([ok, torch.zeros(5, 4, dtype=F64)], generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"demos\[0\] is empty"):
        model.fit([torch.zeros(0, 3, dtype=F64)], generator=torch.Generator().manual_seed(0))
    bad = ok.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"demos\[1\] contains NaN or inf"):
        model.fit([ok, bad], generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"demos\[0\] has shape \(20,\); expected \(T_n, 3\)"):
        model.fit([torch.zeros(20, dtype=F64)], generator=torch.Generator().manual_seed(0))
    with pytest.raises(TypeError, match=r"demos\[0\] must be a torch.Tensor; got list"):
        model.fit([[0.0, 1.0, 2.0]], generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"init must be one of"):
        model.fit([ok], init="magic", generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"reg must be a finite standard deviation >= 0; got -0.1"):
        model.fit([ok], reg=-0.1, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"reg\['sensory'\] must be a finite standard deviation >= 0"):
        model.fit([ok], reg={"pos": 0.1, "sensory": -1.0}, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"unknown group 'vel'"):
        model.fit([ok], reg={"vel": 0.1}, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"n_restarts must be an int >= 1; got 0"):
        model.fit([ok], n_restarts=0, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"procedure must be one of"):
        model.fit([ok], procedure="em", generator=torch.Generator().manual_seed(0))


def test_inference_errors():
    model = left_to_right_model()
    with pytest.raises(ValueError, match=r"x has shape \(10, 3\); expected \(..., T, 2\)"):
        model.log_prob(torch.zeros(10, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"x contains NaN or inf"):
        model.viterbi(torch.full((4, 2), float("inf"), dtype=F64))
    with pytest.raises(ValueError, match=r"lengths has shape"):
        model.posterior(torch.zeros(2, 10, 2, dtype=F64), lengths=torch.tensor([3]))
    with pytest.raises(ValueError, match=r"T must be a positive int"):
        model.sample(0)


def test_sample_is_observations_first_as_named_fields():
    model = left_to_right_model()
    draw = model.sample(30, generator=torch.Generator().manual_seed(2))
    assert draw._fields == ("x", "states")
    assert draw.x.shape == (30, model.n_dims) and draw.states.shape == (30,) and draw.states.dtype == torch.int64
    batch = model.sample(30, generator=torch.Generator().manual_seed(2), n=2)
    # the first sequence's states come first from the generator (the noise is drawn after all states)
    assert batch.x.shape == (2, 30, model.n_dims) and torch.equal(batch.states[0], draw.states)


def test_fit_config_overrides_and_a_fresh_recorded_seed():
    from torchhsmm import EMConfig

    model = left_to_right_model()
    demos = sample_demos(model, 3, 60, seed=3)
    a = HSMM(3, 2, 60)
    res = a.fit(demos, n_restarts=2, max_iter=4, init="bins")
    assert isinstance(res.seed, int) and 0 <= res.seed < 2 ** 63 and f"seed={res.seed}" in repr(res)
    # the recorded seed repeats the fit; a config with the same settings is the same fit
    b = HSMM(3, 2, 60)
    again = b.fit(demos, EMConfig(n_restarts=2, max_iter=4, init="bins"), generator=torch.Generator().manual_seed(res.seed))
    assert again.seed is None and torch.equal(a.means, b.means) and torch.equal(a.dur_mean, b.dur_mean)
    # overrides replace config fields
    c = HSMM(3, 2, 60)
    c.fit(demos, EMConfig(n_restarts=2, max_iter=1, init="random"), max_iter=4, init="bins",
          generator=torch.Generator().manual_seed(res.seed))
    assert torch.equal(c.means, b.means)
    # two fits without a generator draw two seeds (2⁻⁶³ chance of a tie)
    assert HSMM(3, 2, 60).fit(demos, n_restarts=1, max_iter=1).seed != res.seed
    with pytest.raises(TypeError, match=r"fit got unknown setting\(s\) \['n_restart'\]; expected EMConfig fields"):
        a.fit(demos, n_restart=2)
    with pytest.raises(TypeError, match="config must be a torchhsmm.em.EMConfig or None; got dict"):
        a.fit(demos, {"n_restarts": 2})
