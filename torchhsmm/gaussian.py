"""Batched multivariate Gaussians through Cholesky factors.

Every function keeps the input dtype, broadcasts batch dimensions on the left and never
calls ``inv``/``pinv``: solves go through ``torch.linalg.solve_triangular`` /
``torch.cholesky_solve``, log-determinants through ``2 Σ log diag L``, and the precisions of a
product of Gaussians (information form, eq. 6-8) through ``cholesky_inverse`` of a Cholesky factor.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import torch

from ._checks import check_batch_broadcast

__all__ = [
    "Gaussian",
    "GaussianProduct",
    "affine_transform",
    "condition",
    "emission_log_prob",
    "marginal",
    "masked_emission_log_prob",
    "mvn_log_prob",
    "product",
    "whitened_log_prob",
]


def whitened_log_prob(diff: torch.Tensor, scale_tril: torch.Tensor,
                      half_logdet: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The Gaussian log-density, written once: ``−½ (‖L⁻¹ δ‖² + n log 2π) − log det L`` per column δ.

    :func:`mvn_log_prob`, :func:`emission_log_prob` (and through it
    :func:`masked_emission_log_prob`) and :class:`~torchhsmm.online.Filter`'s per-step emissions
    all call it. One triangular solve against all M columns at once; ``half_logdet`` (...,) =
    ``Σ log diag L`` may be passed when the factor is reused (the online filter caches it).

    Shapes: diff (..., n, M) columns x − μ; scale_tril (..., n, n) lower triangular with a
    positive diagonal (batch shapes equal). Returns (..., M).
    """
    white = torch.linalg.solve_triangular(scale_tril, diff, upper=False)
    if half_logdet is None:
        half_logdet = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(-1)
    n = diff.shape[-2]
    return -0.5 * (white.pow(2).sum(-2) + n * math.log(2 * math.pi)) - half_logdet.unsqueeze(-1)


def mvn_log_prob(x: torch.Tensor, loc: torch.Tensor, scale_tril: torch.Tensor) -> torch.Tensor:
    """Log-density of ``N(x | loc, L Lᵀ)``.

    Shapes:
        x: (..., d); loc: (..., d); scale_tril: (..., d, d), lower triangular with a positive
        diagonal. Batch dimensions broadcast. Returns (...,).
    """
    diff = (x - loc).unsqueeze(-1)
    batch = torch.broadcast_shapes(diff.shape[:-2], scale_tril.shape[:-2])
    # log det from the unexpanded factor: its gradient is then reduced over the broadcast dimensions once
    half_logdet = torch.diagonal(scale_tril, dim1=-2, dim2=-1).log().sum(-1)
    return whitened_log_prob(diff.expand(*batch, *diff.shape[-2:]), scale_tril.expand(*batch, *scale_tril.shape[-2:]),
                             half_logdet).squeeze(-1)


def emission_log_prob(X: torch.Tensor, means: torch.Tensor, scale_tril: torch.Tensor) -> torch.Tensor:
    """Log-densities of M points under each of K Gaussians (the HSMM emissions of eq. 1).

    One triangular solve per Gaussian against all points at once, instead of broadcasting the
    factors over the points as :func:`mvn_log_prob` would.

    Shapes: X (M, n); means (..., K, n); scale_tril (..., K, n, n) → (..., M, K).
    """
    diff = (X.unsqueeze(-3) - means.unsqueeze(-2)).transpose(-1, -2)  # (..., K, n, M)
    return whitened_log_prob(diff, scale_tril).transpose(-1, -2)


def _check_observed(observed, n: int, name: str = "observed") -> torch.Tensor:
    """A boolean mask (..., n) over the event dimensions, or a clear error naming it."""
    if not isinstance(observed, torch.Tensor):
        raise TypeError(f"{name} must be a torch.bool tensor of shape (..., {n}); got {type(observed).__name__}")
    if observed.dtype != torch.bool:
        raise TypeError(f"{name} must be a torch.bool tensor (True = observed); got dtype {observed.dtype}")
    if observed.dim() < 1 or observed.shape[-1] != n:
        raise ValueError(f"{name} has shape {tuple(observed.shape)}; expected (..., {n}), one flag per dimension")
    return observed


def marginal(loc: torch.Tensor, scale_tril: torch.Tensor, observed: torch.Tensor):
    """Marginal of ``N(loc, L Lᵀ)`` over the dimensions where ``observed`` is True.

    The marginal covariance is ``Σ_oo = L_o L_oᵀ`` with ``L_o`` the observed rows of L; its
    Cholesky factor is ``Rᵀ`` from the QR decomposition ``L_oᵀ = Q R`` (signs fixed so that the
    diagonal is positive). No inverse, and Σ_oo is never formed, so the factor is as accurate as
    L itself (forming Σ_oo and factorising it again would square its condition number). When the
    observed dimensions are the leading ones, the result is L's leading block (up to rounding).

    Shapes:
        loc (..., n); scale_tril (..., n, n); observed (n,) bool with m ≥ 1 True entries.
        Returns (loc_o (..., m), scale_tril_o (..., m, m)).
    """
    n = scale_tril.shape[-1]
    observed = _check_observed(observed, n)
    if observed.dim() != 1:
        raise ValueError(f"observed has shape {tuple(observed.shape)}; expected ({n},): one pattern per call")
    idx = observed.nonzero().flatten()
    if idx.numel() == 0:
        raise ValueError("observed has no True entry; the marginal of no dimension is not a Gaussian")
    if idx.numel() == n:
        return loc, scale_tril
    rows = scale_tril.index_select(-2, idx)  # (..., m, n): Σ_oo = rows rowsᵀ
    r = torch.linalg.qr(rows.mT, mode="reduced")[1]  # (..., m, m) upper; 'reduced' keeps autograd
    sign = torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    return loc.index_select(-1, idx), (r * sign.unsqueeze(-1)).mT


def masked_emission_log_prob(X: torch.Tensor, means: torch.Tensor, scale_tril: torch.Tensor,
                             observed: torch.Tensor) -> torch.Tensor:
    """:func:`emission_log_prob` of points with missing entries: per point, the marginal density
    of its observed dimensions (:func:`marginal`); a point with nothing observed contributes 0.

    The points are grouped by mask pattern (dropouts repeat the same few patterns), one marginal
    and one :func:`emission_log_prob` call per pattern. The entries of X where ``observed`` is
    False are never read (they may be NaN).

    Shapes: X (M, n); means (..., K, n); scale_tril (..., K, n, n); observed (M, n) bool
    → (..., M, K).
    """
    M, n = X.shape
    observed = _check_observed(observed, n)
    if observed.shape != X.shape:
        raise ValueError(f"observed has shape {tuple(observed.shape)}; expected {tuple(X.shape)} like X")
    batch = torch.broadcast_shapes(means.shape[:-1], scale_tril.shape[:-2])  # (..., K)
    out = X.new_zeros(*batch[:-1], M, batch[-1])
    patterns, inverse = torch.unique(observed, dim=0, return_inverse=True)
    for p, pattern in enumerate(patterns):
        if not bool(pattern.any()):
            continue  # nothing observed: log-density 0, the step carries durations only
        rows = (inverse == p).nonzero().flatten()
        loc_o, tril_o = marginal(means, scale_tril, pattern)
        values = emission_log_prob(X.index_select(0, rows)[:, pattern], loc_o, tril_o)
        out = out.index_copy(-2, rows, values)
    return out


class Gaussian(NamedTuple):
    """A batch of Gaussians ``N(loc, cov)``: loc (..., d), cov (..., d, d)."""

    loc: torch.Tensor
    cov: torch.Tensor


class GaussianProduct(NamedTuple):
    """Normalised product of Gaussians: loc (..., d), cov (..., d, d) and its precision (..., d, d)."""

    loc: torch.Tensor
    cov: torch.Tensor
    precision: torch.Tensor


def _check_tensor(value, name: str) -> None:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor; got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must have a floating dtype; got {value.dtype}")


def _check_loc_cov(loc: torch.Tensor, cov: torch.Tensor, loc_name: str = "loc", cov_name: str = "cov") -> int:
    """Check loc (..., d) and cov (..., d, d) with broadcastable batch shapes; return d."""
    _check_tensor(loc, loc_name)
    _check_tensor(cov, cov_name)
    if loc.dim() < 1:
        raise ValueError(f"{loc_name} has shape {tuple(loc.shape)}; expected (..., d)")
    d = loc.shape[-1]
    if cov.dim() < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"{cov_name} has shape {tuple(cov.shape)}; expected a square (..., d, d)")
    if cov.shape[-1] != d:
        raise ValueError(
            f"{cov_name} has shape {tuple(cov.shape)}; expected (..., {d}, {d}) to match {loc_name} "
            f"of shape {tuple(loc.shape)}"
        )
    if cov.dtype != loc.dtype:
        raise TypeError(f"{cov_name} has dtype {cov.dtype}; expected {loc.dtype} like {loc_name}")
    check_batch_broadcast(loc_name, loc.shape[:-1], cov_name, cov.shape[:-2])
    return d


def _cholesky(matrix: torch.Tensor, name: str) -> torch.Tensor:
    factor, info = torch.linalg.cholesky_ex(matrix)
    if bool((info > 0).any()):
        bad = tuple(int(i) for i in (info > 0).nonzero()[0]) if info.dim() else ()
        raise ValueError(f"{name} is not positive definite (first failing batch index {bad})")
    return factor


def affine_transform(loc: torch.Tensor, cov: torch.Tensor, A: torch.Tensor, b: torch.Tensor) -> Gaussian:
    """Distribution of ``A x + b`` for ``x ~ N(loc, cov)``: ``N(A loc + b, A cov Aᵀ)`` (paper eq. 5).

    A may be any matrix (square or not, orthogonal or not); the result is exact.

    Shapes:
        loc: (..., d); cov: (..., d, d); A: (..., e, d); b: (..., e). Batch dimensions broadcast.
        Returns Gaussian(loc (..., e), cov (..., e, e)).
    """
    d = _check_loc_cov(loc, cov)
    _check_tensor(A, "A")
    _check_tensor(b, "b")
    if A.dtype != loc.dtype or b.dtype != loc.dtype:
        raise TypeError(f"A and b have dtypes {A.dtype} and {b.dtype}; expected {loc.dtype} like loc")
    if A.dim() < 2 or A.shape[-1] != d:
        raise ValueError(
            f"A has shape {tuple(A.shape)}; expected (..., e, {d}) to act on loc of shape {tuple(loc.shape)}"
        )
    e = A.shape[-2]
    if b.dim() < 1 or b.shape[-1] != e:
        raise ValueError(f"b has shape {tuple(b.shape)}; expected (..., {e}) to match A of shape {tuple(A.shape)}")
    try:
        torch.broadcast_shapes(loc.shape[:-1], cov.shape[:-2], A.shape[:-2], b.shape[:-1])
    except RuntimeError:
        raise ValueError(
            f"batch shapes do not broadcast: loc {tuple(loc.shape[:-1])}, cov {tuple(cov.shape[:-2])}, "
            f"A {tuple(A.shape[:-2])}, b {tuple(b.shape[:-1])}"
        ) from None
    new_loc = (A @ loc.unsqueeze(-1)).squeeze(-1) + b
    new_cov = A @ cov @ A.mT
    return Gaussian(new_loc, 0.5 * (new_cov + new_cov.mT))


def product(loc: torch.Tensor, cov: torch.Tensor, dim: int = -2) -> GaussianProduct:
    """Normalised product of the Gaussians along one batch dimension, in information form (eq. 6-8).

    ``Λ = Σ_j Σ_j⁻¹`` (eq. 7) and ``μ = Λ⁻¹ Σ_j Σ_j⁻¹ μ_j`` (eq. 8). Each precision comes from the
    Cholesky factor of its covariance (``cholesky_inverse``), the product mean from a Cholesky solve.

    Args:
        dim: the dimension of ``loc`` to multiply over (torch convention on loc, so the default -2
            means loc (..., P, d)); it must not be the last (event) dimension.

    Shapes:
        loc: (..., P, ..., d); cov: (..., P, ..., d, d); batch dimensions broadcast first.
        Returns GaussianProduct(loc, cov, precision) with dimension ``dim`` removed:
        loc (..., d), cov (..., d, d), precision (..., d, d).
    """
    d = _check_loc_cov(loc, cov)
    batch = torch.broadcast_shapes(loc.shape[:-1], cov.shape[:-2])
    if not isinstance(dim, int) or isinstance(dim, bool):
        raise TypeError(f"dim must be an int; got {type(dim).__name__}")
    n_batch = len(batch)
    batch_dim = dim if dim >= 0 else n_batch + 1 + dim
    if not 0 <= batch_dim < n_batch:
        raise ValueError(
            f"dim={dim} is not a batch dimension of loc with broadcast shape {(*batch, d)}; expected one of "
            f"{list(range(-n_batch - 1, -1))} or {list(range(n_batch))}"
        )
    loc = loc.expand(*batch, d)
    cov = cov.expand(*batch, d, d)
    scale_tril = _cholesky(cov, "cov")
    precisions = torch.cholesky_inverse(scale_tril)
    info_vectors = precisions @ loc.unsqueeze(-1)
    precision = precisions.sum(batch_dim)
    info_vector = info_vectors.sum(batch_dim)
    precision = 0.5 * (precision + precision.mT)
    precision_tril = _cholesky(precision, "the summed precision")
    new_loc = torch.cholesky_solve(info_vector, precision_tril).squeeze(-1)
    new_cov = torch.cholesky_inverse(precision_tril)
    return GaussianProduct(new_loc, new_cov, precision)


def _index_list(given, d: int) -> list[int]:
    """Validate the conditioning indices and return them as non-negative ints."""
    if isinstance(given, torch.Tensor):
        if given.dim() != 1 or given.is_floating_point() or given.is_complex() or given.dtype == torch.bool:
            raise TypeError(
                f"given must be a 1-D integer tensor or a sequence of ints; got a {given.dtype} tensor "
                f"of shape {tuple(given.shape)}"
            )
        indices = given.tolist()
    elif isinstance(given, (list, tuple, range)):
        indices = list(given)
        if not all(isinstance(i, int) and not isinstance(i, bool) for i in indices):
            raise TypeError(f"given must hold ints; got {indices}")
    else:
        raise TypeError(
            f"given must be a sequence of ints or a 1-D integer tensor; got {type(given).__name__}"
        )
    if not indices:
        raise ValueError("given is empty; expected at least one dimension to condition on")
    for i in indices:
        if not -d <= i < d:
            raise ValueError(f"given holds index {i}; expected indices in [{-d}, {d - 1}] for d={d}")
    normalised = [i % d for i in indices]
    if len(set(normalised)) != len(normalised):
        raise ValueError(f"given has repeated dimensions: {indices}")
    if len(normalised) == d:
        raise ValueError(f"given covers all {d} dimensions; at least one must remain")
    return normalised


def condition(loc: torch.Tensor, cov: torch.Tensor, given, value: torch.Tensor) -> Gaussian:
    """Conditional Gaussian of the remaining dimensions given ``x[given] = value`` (eq. 3-4).

    With g = given and r = the other dimensions (kept in their original order):
    ``μ_r|g = μ_r + Σ_rg Σ_gg⁻¹ (value − μ_g)``, ``Σ_r|g = Σ_rr − Σ_rg Σ_gg⁻¹ Σ_gr``, through the
    Cholesky factor of Σ_gg (the GMR building block of sec. 2.3).

    Args:
        given: indices of the observed dimensions (sequence of ints or 1-D integer tensor,
            negative indices allowed, no repeats, not all dimensions).

    Shapes:
        loc: (..., d); cov: (..., d, d); value: (..., g) with g = len(given). Batch dimensions
        broadcast. Returns Gaussian(loc (..., d − g), cov (..., d − g, d − g)).
    """
    d = _check_loc_cov(loc, cov)
    g_idx = _index_list(given, d)
    _check_tensor(value, "value")
    g = len(g_idx)
    if value.dtype != loc.dtype:
        raise TypeError(f"value has dtype {value.dtype}; expected {loc.dtype} like loc")
    if value.dim() < 1 or value.shape[-1] != g:
        raise ValueError(f"value has shape {tuple(value.shape)}; expected (..., {g}) for given={g_idx}")
    try:
        batch = torch.broadcast_shapes(loc.shape[:-1], cov.shape[:-2], value.shape[:-1])
    except RuntimeError:
        raise ValueError(
            f"batch shapes do not broadcast: loc {tuple(loc.shape[:-1])}, cov {tuple(cov.shape[:-2])}, "
            f"value {tuple(value.shape[:-1])}"
        ) from None
    given_set = set(g_idx)
    r_idx = [i for i in range(d) if i not in given_set]
    gi = torch.tensor(g_idx, device=loc.device)
    ri = torch.tensor(r_idx, device=loc.device)
    cov_gg = cov.index_select(-2, gi).index_select(-1, gi)
    cov_gr = cov.index_select(-2, gi).index_select(-1, ri)
    cov_rr = cov.index_select(-2, ri).index_select(-1, ri)
    tril = _cholesky(cov_gg, "cov[given, given]")
    # W = L⁻¹ Σ_gr, so that Σ_rg Σ_gg⁻¹ Σ_gr = Wᵀ W and the mean shift is Wᵀ L⁻¹ (value − μ_g).
    white_cov = torch.linalg.solve_triangular(tril, cov_gr, upper=False)
    diff = (value - loc.index_select(-1, gi)).unsqueeze(-1)
    white_diff = torch.linalg.solve_triangular(tril, diff, upper=False)
    new_loc = loc.index_select(-1, ri) + (white_cov.mT @ white_diff).squeeze(-1)
    new_cov = cov_rr - white_cov.mT @ white_cov
    new_cov = 0.5 * (new_cov + new_cov.mT)
    return Gaussian(new_loc.expand(*batch, d - g), new_cov.expand(*batch, d - g, d - g))
