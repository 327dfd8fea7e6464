"""The held-out task of the priors experiment: a known HSMM with rare (p = 0.1) switches.

A ring of K states (main switch k → k+1 with probability 1 − 0.1 (K − 2), every other switch 0.1),
so a few short training demos miss some rare switches and plain EM gives them probability zero.
"""

from __future__ import annotations

import torch

from torchhsmm.hsmm import HSMM

F64 = torch.float64


def ring_model(generator: torch.Generator, n_states: int = 4, n_dims: int = 3, max_duration: int = 40,
               rare: float = 0.1) -> HSMM:
    K, n = n_states, n_dims
    m = HSMM(K, n, max_duration)
    m.means.copy_(3.0 * torch.randn(K, n, generator=generator, dtype=F64))
    m.scale_tril.copy_(0.5 * torch.eye(n, dtype=F64).expand(K, n, n))
    m.dur_mean.copy_(torch.linspace(8, 16, K, dtype=F64))
    m.dur_std.copy_(0.2 * m.dur_mean)
    P = torch.full((K, K), rare, dtype=F64)
    for k in range(K):
        P[k, k] = 0.0
        P[k, (k + 1) % K] = 1 - rare * (K - 2)
    m.log_trans.copy_(P.log())
    m.log_init.copy_(torch.full((K,), 1.0 / K, dtype=F64).log())
    return m


def sample_set(model: HSMM, n: int, T: int, spread: int, generator: torch.Generator):
    """n demos of T + U{0..spread-1} steps."""
    return [model.sample(T + int(torch.randint(0, spread, (1,), generator=generator)), generator=generator).x
            for _ in range(n)]


def heldout_per_point(model: HSMM, demos) -> float:
    """Held-out log-likelihood per point, nats."""
    return sum(float(model.log_prob(x)) for x in demos) / sum(x.shape[0] for x in demos)
