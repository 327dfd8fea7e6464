"""The E-step / M-step split of EM: one iteration of fit is m_step(e_step(·))."""

import torch

from torchhsmm.em import Params, e_step, m_step, pack_demos, params_from_labels, run_em
from torchhsmm.hsmm import HSMM
from torchhsmm.init import initial_labels

from test_hsmm import left_to_right_model, sample_demos

F64 = torch.float64


def test_one_em_iteration_is_m_step_of_e_step():
    demos = sample_demos(left_to_right_model(K=3), n=3, T=60)
    model = HSMM(3, 2, 60)
    packed = pack_demos(demos)
    g = torch.Generator().manual_seed(0)
    labels = initial_labels("kmeans", packed.X, packed.lengths.tolist(), 3, 2, g)
    reg_var = torch.full((2,), 0.01, dtype=F64)
    start = params_from_labels(packed, labels, 3, reg_var, None, 1.0)
    stats = e_step(packed, start, model.max_duration)
    assert stats.weight.shape == (2, 3) and stats.durations.shape == (2, 3, 60)
    torch.testing.assert_close(stats.weight.sum(-1), torch.full((2,), float(packed.X.shape[0]), dtype=F64))
    manual = m_step(stats, start, reg_var, None, 1.0)
    res = run_em(packed, start, model.max_duration, reg_var, None, 2, 1e-300, g, verbose=False)
    for a, b in zip(manual, res.params):
        assert (a is None and b is None) or torch.equal(a, b)
    # the history's second value is the log-likelihood of the M-step's parameters
    again = e_step(packed, manual, model.max_duration)
    for r in range(2):
        assert abs(res.history[r][1] - float(again.log_likelihood[r]) / packed.X.shape[0]) < 1e-12


def test_m_step_refuses_reg_and_prior_together():
    import pytest

    from torchhsmm.bayes import weak_prior

    demos = sample_demos(left_to_right_model(K=3), n=2, T=40)
    model = HSMM(3, 2, 60)
    packed = pack_demos(demos)
    labels = initial_labels("kmeans", packed.X, packed.lengths.tolist(), 3, 1, torch.Generator().manual_seed(0))
    start = params_from_labels(packed, labels, 3, torch.full((2,), 0.01, dtype=F64), None, 1.0)
    stats = e_step(packed, start, 60)
    with pytest.raises(ValueError, match=r"either reg_var \(eq. 19\) or prior, not both"):
        m_step(stats, start, torch.zeros(2, dtype=F64), prior=weak_prior(model, demos))


def _poisoned(start, restarts):
    """``start`` with the given restarts unable to leave any state: a demo longer than Dmax is impossible."""
    log_trans = start.log_trans.clone()
    log_trans[restarts] = float("-inf")
    return start._replace(log_trans=log_trans)


def test_run_em_drops_a_restart_with_zero_likelihood(kernel_backend):
    import pytest

    demos = sample_demos(left_to_right_model(K=3), n=3, T=40)
    packed = pack_demos(demos)
    g = torch.Generator().manual_seed(0)
    labels = initial_labels("bins", packed.X, packed.lengths.tolist(), 3, 3, g)
    reg_var = torch.full((2,), 0.01, dtype=F64)
    start = params_from_labels(packed, labels, 3, reg_var, None, 1.0)
    fresh = lambda: Params(*(None if p is None else p.clone() for p in start))  # noqa: E731 (run_em updates its start in place)
    clean = run_em(packed, fresh(), 30, reg_var, None, 5, 1e-300, torch.Generator().manual_seed(1), verbose=False)
    assert not clean.dropped.any()
    with pytest.warns(RuntimeWarning, match=r"1 of 3 restart\(s\) dropped, \[1\]: their log-likelihood was -inf"):
        res = run_em(packed, _poisoned(fresh(), [1]), 30, reg_var, None, 5, 1e-300, torch.Generator().manual_seed(1),
                     verbose=False)
    assert res.dropped.tolist() == [False, True, False]
    assert res.log_likelihood[1] == float("-inf") and res.best != 1
    # the other restarts ran as without the dropped one (up to rounding: a smaller batch)
    for r in (0, 2):
        torch.testing.assert_close(torch.tensor(res.history[r]), torch.tensor(clean.history[r]), rtol=1e-12, atol=0)
        torch.testing.assert_close(res.log_likelihood[r], clean.log_likelihood[r], rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="zero likelihood under the current parameters of every restart"):
        run_em(packed, _poisoned(fresh(), [0, 1, 2]), 30, reg_var, None, 5, 1e-300, g, verbose=False)


def test_fit_keeps_the_restarts_that_explain_the_data(monkeypatch):
    import pytest

    import torchhsmm.hsmm as hsmm_module
    import torchhsmm.selection as selection_module

    real = params_from_labels

    def poison_second(*args, **kwargs):
        return _poisoned(real(*args, **kwargs), [1])

    monkeypatch.setattr(hsmm_module, "params_from_labels", poison_second)
    monkeypatch.setattr(selection_module, "params_from_labels", poison_second)
    demos = sample_demos(left_to_right_model(K=3), n=3, T=40)
    for select in ("likelihood", "heldout"):
        model = HSMM(3, 2, 45)  # the longest demo (54 steps) cannot be one segment
        with pytest.warns(RuntimeWarning, match=r"1 of 3 restart\(s\) dropped"):
            res = model.fit(demos, n_restarts=3, init="random", censored=False, select=select, verbose=False,
                            generator=torch.Generator().manual_seed(0))
        assert res.dropped.tolist() == [False, True, False] and res.best != 1
        torch.testing.assert_close(model.log_trans, res.params.log_trans[res.best], rtol=0, atol=0)
        if select == "heldout":
            assert res.heldout.total[1] == float("-inf") and torch.isfinite(res.heldout.total[[0, 2]]).all()
