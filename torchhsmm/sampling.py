"""Draws from the generative process of the HSMM (paper sec. 2.1), as a function of :class:`Params`.

:meth:`HSMM.sample <torchhsmm.hsmm.HSMM.sample>` and the Pyro distribution of
:mod:`torchhsmm.bayes` both call :func:`sample`, so :mod:`torchhsmm.bayes` needs no model class
(it depends on :mod:`torchhsmm.em`'s ``Params`` only).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor

from .duration import gaussian_log_durations
from .em import Params

__all__ = ["Sample", "sample"]


class Sample(NamedTuple):
    """Draws of :func:`sample`, observations first (as hmmlearn's ``(X, Z)``).

    x (..., T, n_dims) observations; states (..., T) int64 state of each step.
    """

    x: Tensor
    states: Tensor


def sample(params: Params, max_duration: int, T: int, generator: Optional[torch.Generator] = None,
           n: int = 1) -> Sample:
    """Draw ``n`` sequences of ``T`` steps (states and observations) from single-model ``params``.

    Durations are the Gaussian tables on 1..``max_duration``
    (:func:`~torchhsmm.duration.gaussian_log_durations`). A state whose transition row is all
    zero (the last state of a left-to-right model) keeps the process until T. With an end event
    (``params.log_end`` not None), a segment of ``k`` ends the skill with probability
    ``p_end[k]``: the process then stays in ``k`` until T (the end state is absorbing).

    Shapes: params without leading dimensions (log_init (K,), means (K, n_dims), ...).
    Returns :class:`Sample` with x (n, T, n_dims) and states (n, T) int64.
    """
    if isinstance(T, bool) or not isinstance(T, int) or T < 1:
        raise ValueError(f"T must be a positive int; got {T!r}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"n must be an int >= 0; got {n!r}")
    dtype = params.means.dtype
    dur_p = gaussian_log_durations(params.dur_mean, params.dur_std, max_duration).exp()
    trans_p = params.log_trans.exp()
    end_p = None if params.log_end is None else params.log_end.exp()
    init_p = params.log_init.exp()
    states = torch.empty(n, T, dtype=torch.long)
    for i in range(n):
        t = 0
        k = int(torch.multinomial(init_p, 1, generator=generator))
        while t < T:
            d = int(torch.multinomial(dur_p[k], 1, generator=generator)) + 1
            if trans_p[k].sum() == 0:
                d = T - t  # a state without outgoing transitions (end of a left-to-right model) absorbs
            elif end_p is not None and t + d < T and float(end_p[k]) > 0 and (
                    float(end_p[k]) >= 1 or float(torch.rand((), generator=generator, dtype=dtype)) < float(end_p[k])):
                d = T - t  # the skill ends after this segment: its state absorbs
            states[i, t:t + d] = k
            t += d
            if t < T:
                k = int(torch.multinomial(trans_p[k], 1, generator=generator))
    noise = torch.randn(n, T, params.means.shape[-1], generator=generator, dtype=dtype)
    x = params.means[states] + (params.scale_tril[states] @ noise.unsqueeze(-1)).squeeze(-1)
    return Sample(x, states)
