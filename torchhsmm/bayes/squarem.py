"""SQUAREM extrapolation of MAP-EM (Varadhan & Roland 2008, scheme S3), batched over restarts.

Why MAP-EM needs it
-------------------
Under a proper prior a restart that starts in a poor configuration (on the ring task: two states
sharing one true segment in 2-step pieces while a third covers two) is not held there: eq. 19's
fit sticks at the hard floor ``min_duration_std`` (a local optimum of its update), whereas the
duration prior's soft floor lets the surplus state empty out and be reborn elsewhere. EM walks
that ridge at a linear rate (relative objective changes of 1e-4 to 1e-3 per iteration for tens
of iterations), which costs MAP-EM more iterations than eq. 19 for the restarts that lose.

The extrapolation
-----------------
From an accepted point θ₀ and two EM steps θ₁ = M(θ₀), θ₂ = M(θ₁), with r = θ₁ − θ₀ and
v = θ₂ − 2θ₁ + θ₀ (in the unconstrained coordinates below),

    α = −clamp(‖r‖ / ‖v‖, 1, step_max),   θ' = θ₀ − 2α r + α² v,

and α = −1 gives θ' = θ₂ (plain EM). θ' is evaluated by the next E-step; it is accepted only when
its objective (log-likelihood + log-prior) is at least that of θ₁, otherwise EM continues from θ₂
(one E-step lost). Every fixed point of M is a fixed point of the scheme, and the accepted
objectives never decrease. ``step_max`` starts at 1 and is multiplied by 4 after an accepted step
that used it, divided by 4 (not below 1) after a rejected one (the defaults of the SQUAREM
package).

Coordinates: log-probabilities centred per row (renormalised after the step; structural −inf
entries stay −inf), log duration means and stds, means, Cholesky factors with log diagonals (so
every extrapolated covariance is positive definite and keeps the block pattern of the factors).
The step length comes from one norm over all of them, so none may be in units that swamp the
rest: duration means in steps (tens) did, and made α follow the durations alone (on the ring
benchmark 114 E-steps over 20 restarts with them, 108 on the log scale, 92 for eq. 19). The end
probabilities are not extrapolated (θ' takes θ₂'s).
"""

from __future__ import annotations

from typing import List, Tuple

import torch
from torch import Tensor

from ..em import Params

__all__ = ["STEP_FACTOR", "to_coords", "from_coords", "extrapolate"]

#: factor by which step_max grows after an accepted step at the maximum, and shrinks after a rejection
STEP_FACTOR = 4.0


def _centred(logp: Tensor) -> Tensor:
    finite = torch.isfinite(logp)
    n = finite.sum(-1, keepdim=True).clamp_min(1)
    mean = torch.where(finite, logp, torch.zeros_like(logp)).sum(-1, keepdim=True) / n
    return torch.where(finite, logp - mean, torch.zeros_like(logp))


def _normalised(u: Tensor, finite: Tensor) -> Tensor:
    u = u.masked_fill(~finite, float("-inf"))
    norm = torch.logsumexp(u, -1, keepdim=True)
    return torch.where(torch.isfinite(norm), u - norm, u)


def to_coords(p: Params) -> List[Tensor]:
    """Unconstrained coordinates of (R, ...) parameters, one tensor per field (see the module docstring)."""
    L = p.scale_tril
    diag = torch.diagonal(L, dim1=-2, dim2=-1)
    Lc = L.tril(-1) + torch.diag_embed(diag.log())
    return [_centred(p.log_init), _centred(p.log_trans), p.dur_mean.log(), p.dur_std.log(), p.means, Lc]


def from_coords(c: List[Tensor], like: Params) -> Params:
    """Parameters from coordinates; ``like`` gives the structural zeros (−inf log-probabilities)
    and the end probabilities."""
    li = _normalised(c[0], torch.isfinite(like.log_init))
    lt = _normalised(c[1], torch.isfinite(like.log_trans))
    Lc = c[5]
    L = Lc.tril(-1) + torch.diag_embed(torch.diagonal(Lc, dim1=-2, dim2=-1).exp())
    return Params(li, lt, c[2].exp(), c[3].exp(), c[4], L, like.log_end)


def _flat(c: List[Tensor]) -> Tensor:
    R = c[0].shape[0]
    return torch.cat([x.reshape(R, -1) for x in c], -1)


def _unflat(f: Tensor, like: List[Tensor]) -> List[Tensor]:
    out, at = [], 0
    for x in like:
        n = x[0].numel()
        out.append(f[:, at:at + n].reshape(x.shape))
        at += n
    return out


def extrapolate(theta0: Params, theta1: Params, theta2: Params, step_max: Tensor) -> Tuple[Params, Tensor]:
    """The S3 step θ' from θ₀, θ₁ = M(θ₀), θ₂ = M(θ₁) for R restarts at once.

    ``step_max`` (R,) ≥ 1. Returns θ' (R, ...) and α (R,) (α = −1: θ' is θ₂ exactly, also where
    the step overflows to a non-finite parameter). A log-probability that is −inf in any of the
    three is not extrapolated (θ' takes θ₂'s entry and its −inf pattern).
    """
    R = theta0.log_init.shape[0]
    c2 = to_coords(theta2)
    f0, f1, f2 = _flat(to_coords(theta0)), _flat(to_coords(theta1)), _flat(c2)
    # entries finite in all three points are extrapolated (−inf log-probabilities have coordinate
    # 0 in each, so r = v = 0 there); the others follow θ₂
    keep = torch.ones_like(f0, dtype=torch.bool)
    n_init, n_trans = theta0.log_init[0].numel(), theta0.log_trans[0].numel()
    for t in (theta0, theta1, theta2):
        keep[:, :n_init] &= torch.isfinite(t.log_init).reshape(R, -1)
        keep[:, n_init:n_init + n_trans] &= torch.isfinite(t.log_trans).reshape(R, -1)
    zero = torch.zeros((), dtype=f0.dtype)
    r = torch.where(keep, f1 - f0, zero)
    v = torch.where(keep, f2 - 2 * f1 + f0, zero)
    rn, vn = torch.linalg.vector_norm(r, dim=-1), torch.linalg.vector_norm(v, dim=-1)
    tiny = torch.finfo(rn.dtype).tiny
    ratio = torch.where(vn > tiny, rn / vn.clamp_min(tiny), step_max)
    alpha = -torch.minimum(ratio.clamp_min(1.0), step_max)
    al = alpha.unsqueeze(-1)
    f = torch.where(keep, f0 - 2 * al * r + al * al * v, f2)
    theta = from_coords(_unflat(f, c2), theta2)
    # a step that overflows (exp of a huge log-std or log-diagonal) is no candidate: take θ2
    bad = torch.zeros(R, dtype=torch.bool)
    for t in theta[:6]:
        bad |= (torch.isnan(t) | (t == float("inf"))).reshape(R, -1).any(-1)
    for t in theta[2:6]:
        bad |= (t == float("-inf")).reshape(R, -1).any(-1)
    alpha = torch.where(bad, -torch.ones_like(alpha), alpha)
    # α = −1 is θ₂ to the last bit (the round trip through the coordinates is not)
    plain = alpha == -1.0
    theta = Params(*(None if t is None else torch.where(plain.reshape((R,) + (1,) * (t.ndim - 1)), t2, t)
                     for t, t2 in zip(theta, theta2)))
    return theta, alpha
