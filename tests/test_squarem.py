"""SQUAREM-accelerated MAP-EM (torchhsmm.bayes.squarem, ``fit(prior=..., accelerate=...)``)."""

import pytest
import torch

from experiments.tasks.ring import ring_model, sample_set
from torchhsmm.bayes import squarem, weak_prior
from torchhsmm.em import Params, pack_demos, params_from_labels, run_em
from torchhsmm.hsmm import HSMM
from torchhsmm.init import initial_labels

F64 = torch.float64


def ring_case():
    g = torch.Generator().manual_seed(0)
    true = ring_model(g)
    return sample_set(true, 4, 60, 40, g)


def fit(demos, accelerate, tol=1e-4, init="kmeans", max_iter=3000, restarts=4):
    model = HSMM(4, 3, 40)
    res = model.fit(demos, n_restarts=restarts, init=init, prior=weak_prior(model, demos), tol=tol, max_iter=max_iter,
                    accelerate=accelerate, verbose=False, generator=torch.Generator().manual_seed(1))
    return model, res


def random_params(R=3, K=4, n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    li = torch.randn(R, K, generator=g, dtype=F64).log_softmax(-1)
    lt = torch.randn(R, K, K, generator=g, dtype=F64)
    lt.diagonal(dim1=-2, dim2=-1).fill_(float("-inf"))
    lt[:, 0, 2] = float("-inf")  # a structural zero
    lt = lt.log_softmax(-1)
    A = torch.randn(R, K, n, n, generator=g, dtype=F64)
    L = torch.linalg.cholesky(A @ A.transpose(-1, -2) + torch.eye(n, dtype=F64))
    return Params(li, lt, 5 + torch.rand(R, K, generator=g, dtype=F64), 1 + torch.rand(R, K, generator=g, dtype=F64),
                  torch.randn(R, K, n, generator=g, dtype=F64), L, torch.rand(R, K, generator=g, dtype=F64).log())


def test_coordinates_round_trip_and_keep_structural_zeros():
    p = random_params()
    back = squarem.from_coords(squarem.to_coords(p), p)
    for a, b in zip(p, back):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert torch.isneginf(back.log_trans[:, 0, 2]).all()


def test_plain_step_is_theta2_bit_for_bit():
    t0, t1, t2 = random_params(seed=0), random_params(seed=1), random_params(seed=2)
    theta, alpha = squarem.extrapolate(t0, t1, t2, torch.ones(3, dtype=F64))
    assert (alpha == -1).all()
    for a, b in zip(theta, t2):
        assert torch.equal(a, b)


def test_s3_step_lands_on_the_limit_of_a_geometric_sequence():
    # θ_k = θ* + λ^k d in the coordinates (EM's linear convergence): the S3 step is exact
    star, d = squarem.to_coords(random_params(seed=3)), squarem.to_coords(random_params(seed=4))
    like = random_params(seed=3)
    lam = 0.9
    seq = [squarem.from_coords([s + lam ** k * x for s, x in zip(star, d)], like) for k in range(3)]
    theta, alpha = squarem.extrapolate(*seq, torch.full((3,), 1e6, dtype=F64))
    torch.testing.assert_close(alpha, torch.full((3,), -1 / (1 - lam), dtype=F64), rtol=1e-10, atol=0)
    target = squarem.from_coords(star, like)
    for i, (a, b) in enumerate(zip(theta[:6], target[:6])):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=f"field {i}")
    # a bounded step length stops short: α = −step_max
    _, alpha = squarem.extrapolate(*seq, torch.full((3,), 4.0, dtype=F64))
    assert (alpha == -4.0).all()


@pytest.mark.parametrize("init", ["kmeans", "random"])
def test_accelerated_map_em_converges_to_the_fixed_point_of_plain_em(kernel_backend, init):
    demos = ring_case()
    _, long_plain = fit(demos, False, tol=1e-11, init=init)
    _, long_acc = fit(demos, True, tol=1e-11, init=init)
    _, short_acc = fit(demos, True, init=init)
    _, short_plain = fit(demos, False, init=init)
    assert long_plain.converged.all() and long_acc.converged.all()
    for r in range(4):
        # the same objective at the end of long runs, restart by restart
        a, b = long_plain.history[r][-1], long_acc.history[r][-1]
        assert abs(a - b) <= 1e-9 * abs(a), (r, a, b)
        # at the default tolerance, within tol of the long run's objective (as plain EM is)
        for res in (short_acc, short_plain):
            assert abs(res.history[r][-1] - a) <= 1e-4 * abs(a), (r, res.history[r][-1], a)
    # the kept model: the optimum of the long plain run (restarts that reach it tie), with its parameters
    best = short_acc.best
    top = long_plain.history[long_plain.best][-1]
    assert abs(long_plain.history[best][-1] - top) <= 1e-9 * abs(top)
    # the kept parameters are as close to the fixed point (the long run) as plain EM's at the same tolerance
    def errors(res):
        return [float(((x.exp() - y.exp()) if i < 2 else (x - y)).abs().max())
                for i, (x, y) in enumerate(zip(res.params.index(best), long_plain.params.index(best))) if x is not None]
    e_acc, e_plain = errors(short_acc), errors(short_plain)
    print("max |θ - θ_long| per field, accelerated:", e_acc, "plain:", e_plain)
    assert all(a <= max(2 * p, 1e-9) for a, p in zip(e_acc, e_plain)), (e_acc, e_plain)
    if init == "kmeans":  # a restart that crawls (25 plain EM iterations) is where it pays
        assert short_acc.n_iter.sum() < short_plain.n_iter.sum(), (short_acc.n_iter, short_plain.n_iter)


@pytest.mark.parametrize("init,restarts", [("kmeans", 4), ("random", 4), ("bins", 6)])
def test_accelerated_log_posterior_never_decreases(init, restarts):
    # cases where plain MAP-EM is monotone (its duration update, a moment match of the discretised
    # Gaussian, is not an exact MAP step, so plain EM itself can dip by ~1e-5 elsewhere): the
    # accelerated run must be too, every accepted extrapolation included
    demos = ring_case()
    _, plain = fit(demos, False, init=init, restarts=restarts)
    assert not plain.decreased.any()
    model, res = fit(demos, True, init=init, restarts=restarts)
    assert not res.decreased.any()
    for h in res.history:
        steps = torch.diff(torch.tensor(h, dtype=F64))
        assert (steps >= -1e-12 * abs(h[0])).all(), h
    # extrapolations were taken (the path differs from plain EM's), and every history entry is the
    # objective of an evaluated point: the last one is that of the kept parameters
    assert res.history != plain.history
    M = sum(d.shape[0] for d in demos)
    total = res.log_likelihood[res.best] + res.log_prior[res.best]
    assert abs(res.history[res.best][-1] - float(total) / M) < 1e-12


@pytest.mark.parametrize("spoil", ["far", "impossible"])
def test_a_rejected_extrapolation_falls_back_to_plain_em(kernel_backend, monkeypatch, spoil):
    # every extrapolation is spoilt, "far" (means 1 km off: a finite, far lower objective) or
    # "impossible" (only the switch 0 → 1 allowed: 80 steps at most, the demos have up to 98, a
    # log-likelihood of −inf): each is rejected, not dropped, and the accepted points are exactly
    # plain EM's, one extra E-step per rejection
    demos = ring_case()
    real = squarem.extrapolate

    def broken(t0, t1, t2, step_max):
        theta, alpha = real(t0, t1, t2, step_max)
        bad = alpha != -1.0
        if spoil == "far":
            return theta._replace(means=torch.where(bad[:, None, None], theta.means + 1e3, theta.means)), alpha
        li = torch.full_like(theta.log_init, float("-inf"))
        li[:, 0] = 0.0
        lt = torch.full_like(theta.log_trans, float("-inf"))
        lt[:, 0, 1] = 0.0
        return theta._replace(log_init=torch.where(bad[:, None], li, theta.log_init),
                              log_trans=torch.where(bad[:, None, None], lt, theta.log_trans)), alpha

    monkeypatch.setattr(squarem, "extrapolate", broken)
    for max_iter in (9, 40):
        _, acc = fit(demos, True, init="random", max_iter=max_iter)
        assert not acc.dropped.any() and torch.isfinite(acc.log_likelihood).all()
        for r in range(4):
            n_acc = len(acc.history[r])
            _, plain = fit(demos, False, init="random", max_iter=n_acc)
            # to rounding: the end probability of a state never visited is a ratio of two ~0 counts,
            # which follows the rounding of the batch a restart ran in, and feeds back once visited
            torch.testing.assert_close(torch.tensor(acc.history[r]), torch.tensor(plain.history[r]), rtol=1e-6, atol=0)
            assert int(acc.n_iter[r]) > n_acc or int(acc.n_iter[r]) <= 3  # rejections cost E-steps
            # the kept parameters too (the end probabilities aside, for that 0/0)
            for x, y in zip(acc.params.index(r)[:6], plain.params.index(r)[:6]):
                torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)


def test_accelerate_errors_name_the_argument():
    demos = ring_case()
    model = HSMM(4, 3, 40)
    with pytest.raises(TypeError, match="accelerate must be None, True or False; got str 'yes'"):
        model.fit(demos, prior=weak_prior(model, demos), accelerate="yes", n_restarts=1)
    with pytest.raises(ValueError, match=r"accelerate=True needs MAP-EM \(prior=...\).*got reg without a prior"):
        model.fit(demos, reg=0.01, accelerate=True, n_restarts=1)
    with pytest.raises(ValueError, match="accelerate=True works with emission_weight=1 only.*got emission_weight=0.5"):
        model.fit(demos, prior=weak_prior(model, demos), accelerate=True, emission_weight=0.5, n_restarts=1)
    packed = pack_demos(demos)
    g = torch.Generator().manual_seed(0)
    labels = initial_labels("kmeans", packed.X, packed.lengths.tolist(), 4, 1, g)
    reg_var = torch.full((3,), 1e-4, dtype=F64)
    start = params_from_labels(packed, labels, 4, reg_var, model.block_mask(), 1.0)
    with pytest.raises(ValueError, match="accelerate=True needs MAP-EM .*got no prior"):
        run_em(packed, start, 40, reg_var, model.block_mask(), 5, 1e-4, g, accelerate=True)


def test_default_accelerates_map_em_only():
    demos = ring_case()
    _, default = fit(demos, None)
    _, on = fit(demos, True)
    assert default.history == on.history and torch.equal(default.n_iter, on.n_iter)
    # eq. 19 runs as before (no objective to safeguard a step): the default is plain EM there
    a, b = HSMM(4, 3, 40), HSMM(4, 3, 40)
    ra = a.fit(demos, reg=1e-3, n_restarts=3, verbose=False, generator=torch.Generator().manual_seed(1))
    rb = b.fit(demos, reg=1e-3, n_restarts=3, accelerate=False, verbose=False, generator=torch.Generator().manual_seed(1))
    assert ra.history == rb.history


def test_heldout_selection_refits_with_the_same_setting(monkeypatch):
    # select="heldout" refits every restart on each fold: with the fit's accelerate, resolved
    import torchhsmm.selection as selection

    seen = []
    real = selection.run_em

    def spy(*args, **kwargs):
        seen.append(kwargs["accelerate"])
        return real(*args, **kwargs)

    monkeypatch.setattr(selection, "run_em", spy)
    demos = ring_case()
    for accelerate, want in ((None, True), (False, False)):
        seen.clear()
        model = HSMM(4, 3, 40)
        model.fit(demos, n_restarts=2, prior=weak_prior(model, demos), select="heldout", folds=2, accelerate=accelerate,
                  verbose=False, generator=torch.Generator().manual_seed(0))
        assert seen == [want, want]
