"""The E-step / M-step split of EM: one iteration of fit is m_step(e_step(·))."""

import torch

from torchhsmm.em import e_step, m_step, pack_demos, params_from_labels, run_em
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
