"""Initial state assignments for EM, batched over restarts (paper sec. 2.2).

Each method returns hard labels ``(R, M)`` for the M data points of all demos (flattened in demo
order); the model turns them into initial parameters. Distances are computed on standardised data
so that no dimension group dominates because of its units.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

__all__ = ["INIT_METHODS", "kmeans_labels", "random_labels", "time_bin_labels", "initial_labels"]

INIT_METHODS = ("kmeans", "bins", "random")


def _standardise(X: Tensor) -> Tensor:
    std = X.std(0, unbiased=False)
    return (X - X.mean(0)) / torch.where(std > 0, std, torch.ones_like(std))


def _nearest(Z: Tensor, centers: Tensor) -> Tensor:
    """Z (M, n), centers (R, K, n) → labels (R, M)."""
    d2 = (Z.pow(2).sum(-1)[None, :, None] - 2 * Z @ centers.transpose(-1, -2) + centers.pow(2).sum(-1)[:, None, :])
    return d2.argmin(-1)


def random_labels(X: Tensor, n_states: int, n_restarts: int, generator: torch.Generator) -> Tensor:
    """Random data points as centres, every point to its nearest centre.

    Shapes: X (M, n) → labels (R, M).
    """
    Z = _standardise(X)
    idx = torch.stack([torch.randperm(Z.shape[0], generator=generator)[:n_states] for _ in range(n_restarts)])
    return _nearest(Z, Z[idx])


def kmeans_labels(X: Tensor, n_states: int, n_restarts: int, generator: torch.Generator, n_iter: int = 30) -> Tensor:
    """k-means with k-means++ seeding, all restarts as one batch.

    Shapes: X (M, n) → labels (R, M).
    """
    Z = _standardise(X)
    M = Z.shape[0]
    R = n_restarts
    first = torch.randint(M, (R,), generator=generator)
    centers = [Z[first]]
    d2 = (Z[None] - centers[0][:, None]).pow(2).sum(-1)
    for _ in range(1, n_states):
        probs = d2 / d2.sum(-1, keepdim=True).clamp_min(torch.finfo(Z.dtype).tiny)
        pick = torch.multinomial(probs.clamp_min(0) + (probs.sum(-1, keepdim=True) == 0), 1, generator=generator).squeeze(-1)
        centers.append(Z[pick])
        d2 = torch.minimum(d2, (Z[None] - Z[pick][:, None]).pow(2).sum(-1))
    C = torch.stack(centers, 1)  # (R, K, n)
    labels = _nearest(Z, C)
    for _ in range(n_iter):
        onehot = torch.nn.functional.one_hot(labels, n_states).to(Z.dtype)  # (R, M, K)
        counts = onehot.sum(1)  # (R, K)
        new_c = (onehot.transpose(1, 2) @ Z) / counts.clamp_min(1).unsqueeze(-1)
        C = torch.where((counts > 0).unsqueeze(-1), new_c, C)  # an empty cluster keeps its centre
        new_labels = _nearest(Z, C)
        if torch.equal(new_labels, labels):
            break
        labels = new_labels
    return labels


def time_bin_labels(lengths: Sequence[int], n_states: int, n_restarts: int, generator: torch.Generator,
                    dtype=torch.float64) -> Tensor:
    """Left-to-right initialisation: each demo split into ``n_states`` bins of equal duration.

    Restart 0 uses exact equal bins; the other restarts move the bin boundaries at random by up
    to half a bin so that restarts differ. Shapes: returns labels (R, M), M = Σ lengths.
    """
    out = []
    for r in range(n_restarts):
        per_demo = []
        for L in lengths:
            edges = torch.linspace(0, 1, n_states + 1, dtype=dtype)
            if r > 0:
                jitter = (torch.rand(n_states - 1, generator=generator, dtype=dtype) - 0.5) / n_states
                edges[1:-1] = (edges[1:-1] + jitter).sort().values
            phase = (torch.arange(L, dtype=dtype) + 0.5) / L
            per_demo.append((torch.searchsorted(edges[1:-1].contiguous(), phase, right=True)).clamp(max=n_states - 1))
        out.append(torch.cat(per_demo))
    return torch.stack(out)


def initial_labels(method: str, X: Tensor, lengths: Sequence[int], n_states: int, n_restarts: int,
                   generator: torch.Generator) -> Tensor:
    """Dispatch on ``method`` ∈ {"kmeans", "bins", "random"}; returns labels (R, M)."""
    if method == "kmeans":
        return kmeans_labels(X, n_states, n_restarts, generator)
    if method == "bins":
        return time_bin_labels(lengths, n_states, n_restarts, generator, dtype=X.dtype)
    if method == "random":
        return random_labels(X, n_states, n_restarts, generator)
    raise ValueError(f"init must be one of {INIT_METHODS}; got {method!r}")
