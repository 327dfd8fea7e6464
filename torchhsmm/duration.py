"""Duration tables of an explicit-duration HSMM: log p(d) on the fixed support d = 1..Dmax."""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

__all__ = ["gaussian_log_durations", "duration_moments", "warn_if_outside_support"]


def gaussian_log_durations(mean: Tensor, std: Tensor, max_duration: int) -> Tensor:
    """Gaussian durations discretised on ``d = 1..max_duration`` and renormalised there.

    Computed in log space, so a mean far beyond the bound still gives a proper, finite table
    (its mass piles up at the largest durations) instead of NaN.

    Shapes:
        mean (..., K), std (..., K) in steps; returns (..., K, max_duration), column d-1 = log p(d).
    """
    d = torch.arange(1, max_duration + 1, dtype=mean.dtype, device=mean.device)
    z = (d - mean.unsqueeze(-1)) / std.unsqueeze(-1)
    log_p = -0.5 * z * z
    return log_p - torch.logsumexp(log_p, -1, keepdim=True)


def duration_moments(expected_durations: Tensor, min_std: float = 1.0):
    """Mean and standard deviation of durations from expected segment counts.

    ``min_std`` (steps) floors the standard deviation: a state seen with one duration only
    would otherwise get a zero-width table.

    Shapes:
        expected_durations (..., K, Dmax) counts of segments lasting d (column d-1);
        returns mean (..., K), std (..., K), total (..., K) number of segments.
    """
    D = expected_durations.shape[-1]
    d = torch.arange(1, D + 1, dtype=expected_durations.dtype, device=expected_durations.device)
    total = expected_durations.sum(-1)
    safe = total.clamp_min(torch.finfo(total.dtype).tiny)
    mean = (expected_durations * d).sum(-1) / safe
    var = (expected_durations * (d - mean.unsqueeze(-1)) ** 2).sum(-1) / safe
    return mean, var.sqrt().clamp_min(min_std), total


def warn_if_outside_support(mean: Tensor, std: Tensor, max_duration: int) -> None:
    """Warn when a learned duration does not fit the fixed support (μ + 4σ > Dmax)."""
    over = (mean + 4 * std) > max_duration
    if over.any():
        idx = over.nonzero().flatten().tolist()[:5]
        warnings.warn(
            f"durations of states {idx} reach beyond max_duration = {max_duration} "
            f"(mean + 4 std up to {float((mean + 4 * std).max()):.1f} steps); their tables are truncated. "
            "Build the model with a larger max_duration.",
            RuntimeWarning,
            stacklevel=3,
        )
