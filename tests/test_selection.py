"""Restart selection by held-out predictive log-likelihood (torchhsmm.selection, HSMM.fit(select=...))."""

import warnings

import pytest
import torch

from torchhsmm import HSMM
from torchhsmm.selection import demo_folds, heldout_log_likelihood

F64 = torch.float64


def branching_case():
    """Four 1-D demos: rest at 0, a middle level that differs per demo, an end at 5 (20 steps each).

    Two initialisations of a K = 6 model: a shared chain (start, one middle state, end) and per-demo
    branches (a middle state of its own for each demo). The branches fit the training data better;
    only the shared chain predicts a demo it has not seen.
    """
    g = torch.Generator().manual_seed(0)
    middles = [1.6, 2.2, 2.8, 3.4]
    demos = []
    for m in middles:
        levels = torch.tensor([0.0] * 20 + [m] * 20 + [5.0] * 20, dtype=F64)
        demos.append((levels + 0.05 * torch.randn(60, generator=g, dtype=F64))[:, None])
    segment = torch.arange(60) // 20  # 0, 1, 2 per step
    shared = torch.cat([torch.where(segment == 1, 1, torch.where(segment == 0, 0, 2)) for _ in middles])
    branch = torch.cat([torch.where(segment == 1, [1, 3, 4, 5][n], torch.where(segment == 0, 0, 2))
                        for n in range(len(middles))])
    # the shared restart leaves states 3-5 without labels: they start from the whole data set
    return demos, torch.stack([shared, branch])


def test_heldout_prefers_the_shared_chain_over_per_demo_branches():
    demos, labels = branching_case()
    reg_var = torch.full((1,), 0.01 ** 2, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        scores = heldout_log_likelihood(demos, labels, 6, 80, reg_var, None, demo_folds(4), max_iter=30,
                                        tol=1e-6, generator=torch.Generator().manual_seed(0))
    assert scores.total.shape == (2,) and scores.per_demo.shape == (2, 4)
    assert torch.isfinite(scores.total).all()
    assert int(scores.total.argmax()) == 0  # the shared chain
    assert (scores.per_demo[0] > scores.per_demo[1]).all()  # on every held-out demo
    torch.testing.assert_close(scores.per_point, scores.total / 240)


def test_fit_select_heldout_keeps_the_restart_with_the_best_heldout_score():
    demos, _ = branching_case()
    model = HSMM(3, 1, 80)
    g = torch.Generator().manual_seed(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = model.fit(demos, n_restarts=4, init="random", reg=0.01, generator=g, verbose=False, select="heldout",
                        folds=2)
    assert res.heldout is not None and res.heldout.folds == [[0, 1], [2, 3]]
    assert res.best == int(res.heldout.total.argmax())
    best = res.params.index(res.best)
    torch.testing.assert_close(model.means, best.means)  # the all-demo fit of the winning initialisation
    plain = HSMM(3, 1, 80).fit(demos, n_restarts=4, init="random", reg=0.01, generator=torch.Generator().manual_seed(1),
                               verbose=False)
    assert plain.heldout is None and plain.best == int(plain.log_likelihood.argmax())
    torch.testing.assert_close(plain.log_likelihood, res.log_likelihood)  # same restarts, another choice


def test_folds_and_select_errors():
    assert demo_folds(3) == [[0], [1], [2]]
    assert demo_folds(4, 2) == [[0, 1], [2, 3]]
    assert sorted(n for fold in demo_folds(7, 3) for n in fold) == list(range(7))
    demos, _ = branching_case()
    model = HSMM(3, 1, 80)
    with pytest.raises(ValueError, match="select must be one of"):
        model.fit(demos, select="bic", verbose=False, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="folds must be None"):
        model.fit(demos, select="heldout", folds=7, verbose=False, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="at least 2 demos"):
        model.fit(demos[:1], select="heldout", verbose=False, generator=torch.Generator().manual_seed(0))
