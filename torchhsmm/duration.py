"""Duration tables of an explicit-duration HSMM: log p(d) on the fixed support d = 1..Dmax."""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

__all__ = ["gaussian_log_durations", "duration_moments", "censored_only", "warn_if_outside_support"]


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


def censored_only(expected_durations: Tensor, expected_transitions: Tensor) -> Tensor:
    """States seen only censored: visited, but expected to end fewer than once inside the data.

    A complete segment ends with a transition; a segment cut by the end of a recording does not.
    A state whose segments are (almost) all cut, such as a waiting state that lasts until the
    recording stops, has a duration bounded from below by the data and unidentified from above:
    EM pushes its table to the long end of the support, which is what "at least this long" means
    on 1..Dmax, not a sign that Dmax is too small.

    Shapes: expected_durations (..., K, Dmax) and expected_transitions (..., K, K) summed over the
    demos (:class:`~torchhsmm.messages.Posterior`); returns (..., K) bool.
    """
    total = expected_durations.sum(-1)
    complete = expected_transitions.sum(-1)
    return (total >= 0.5) & (complete < 0.5)


def warn_if_outside_support(mean: Tensor, std: Tensor, max_duration: int, censored: Tensor | None = None,
                            longest: int | None = None) -> None:
    """Warn when a learned duration does not fit the fixed support (μ + 4σ > Dmax) and that matters.

    It matters when the data may hold segments longer than Dmax: ``longest`` (the longest
    recording, in steps) above Dmax, or unknown. When every recording fits in 1..Dmax, every
    segment the data can show fits too; the truncation only removes durations never observed
    (e.g. the far tail of a bimodal duration), and a larger Dmax would not change what the data
    say. States flagged in ``censored`` (K,) bool (:func:`censored_only`) are exempt: their data
    bound the duration from below only, so a table reaching Dmax is their correct estimate.
    """
    if longest is not None and longest <= max_duration:
        return
    over = (mean + 4 * std) > max_duration
    if censored is not None:
        over = over & ~censored
    if over.any():
        idx = over.nonzero().flatten().tolist()[:5]
        seen = "" if longest is None else f"; the longest recording has {longest} steps"
        warnings.warn(
            f"durations of states {idx} reach beyond max_duration = {max_duration} "
            f"(mean + 4 std up to {float((mean + 4 * std)[over].max()):.1f} steps{seen}); their tables are truncated "
            "and segments longer than max_duration cannot be represented. Build the model with a larger "
            "max_duration.",
            RuntimeWarning,
            stacklevel=3,
        )
