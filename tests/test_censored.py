"""A state seen only censored (cut by the end of every recording) is treated for what it is."""

import warnings

import pytest
import torch

from torchhsmm import HSMM
from torchhsmm.duration import censored_only

F64 = torch.float64


def demos_with(levels_and_steps, n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        x = torch.cat([torch.full((steps,), level, dtype=F64) for level, steps in levels_and_steps])
        out.append((x + 0.05 * torch.randn(x.shape[0], generator=g, dtype=F64))[:, None])
    return out


def test_waiting_state_seen_only_censored_is_not_warned_about():
    """The last state lasts until every recording stops: EM pushes its duration to Dmax, correctly."""
    demos = demos_with([(0.0, 20), (3.0, 100)])
    model = HSMM(2, 1, 104)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.fit(demos, n_restarts=1, init="bins", reg=0.01, verbose=False, generator=torch.Generator().manual_seed(0))
    wait = int(model.means[:, 0].argmax())
    assert model.censored_only_states == [wait]
    assert float(model.dur_mean[wait] + 4 * model.dur_std[wait]) > 104  # its table reaches Dmax: the old warning would fire


def test_state_with_complete_long_segments_is_still_warned_about():
    demos = demos_with([(0.0, 10), (3.0, 110), (6.0, 10)])
    model = HSMM(3, 1, 112)
    with pytest.warns(RuntimeWarning, match="Build the model with a larger max_duration"):
        model.fit(demos, n_restarts=1, init="bins", reg=0.01, verbose=False, generator=torch.Generator().manual_seed(0))
    assert model.censored_only_states == [int(model.means[:, 0].argmax())]  # the last state, not the long one


def test_censored_only_counts_complete_segments():
    durations = torch.zeros(3, 5, dtype=F64)
    durations[0, 2], durations[1, 4], durations[2, 1] = 2.0, 1.0, 0.1
    trans = torch.zeros(3, 3, dtype=F64)
    trans[0, 1] = 2.0  # state 0 ended twice; state 1 never ended; state 2 barely visited
    assert censored_only(durations, trans).tolist() == [False, True, False]
