"""Task parameters: frames of reference, projection of demonstrations, product over frames.

A frame ``j`` maps local coordinates to world coordinates, ``x = A_j ξ + b_j`` (paper sec. 2.2,
3.1). ``A_j`` may be any invertible matrix (rotation, scaling, shear): projections use a solve,
never a transpose, so a non-orthogonal frame is handled exactly.

Position and derivative blocks. A frame acts on a position of dimension ``d``: ``A (..., P, d, d)``,
``b (..., P, d)``. Data and Gaussians may carry ``n_blocks`` stacked blocks of size ``d``,
``[position, velocity, ...]`` (last dimension ``D = n_blocks · d``); the block count is inferred
from ``D // d``. Every block is transformed by the same ``A_j``, only the position block is
translated by ``b_j`` (velocities are rotated, not translated). A frame already written for the
full state (``A (..., P, D, D)`` block-diagonal, ``b`` zero on the velocity block) is the
``n_blocks = 1`` case and gives the same result; :func:`lift_frames` builds it.

Time-varying frames. The frame batch dimensions broadcast against the data batch dimensions
``(..., T)``; the dimension just left of ``P`` is the time axis: ``A (T, P, d, d)`` varies per time
step, ``A (P, d, d)`` or ``A (..., 1, P, d, d)`` is constant over the demonstration.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ._checks import check_batch_broadcast
from .gaussian import GaussianProduct, affine_transform, product

__all__ = ["Frames", "frame_gaussians_to_world", "lift_frames", "project", "to_world", "validate_frames"]


class Frames(NamedTuple):
    """Frames ``x = A ξ + b``: A (..., P, d, d), b (..., P, d)."""

    A: torch.Tensor
    b: torch.Tensor


def validate_frames(A: torch.Tensor, b: torch.Tensor, *, max_cond: float | None = None) -> None:
    """Check frames ``{A_j, b_j}`` (sec. 3.1) and raise a ValueError/TypeError naming the argument.

    Checks: tensors of one floating dtype; ``A (..., P, d, d)`` square; ``b (..., P, d)`` with the same
    P and d; broadcastable batch shapes; finite values; every ``A_j`` invertible with a 2-norm
    condition number ≤ ``max_cond`` (default ``1/√eps`` of the dtype: 6.7e7 in float64, 2.9e3 in
    float32), so numerically singular frames are rejected too; ``max_cond=inf`` skips that check.

    Shapes:
        A: (..., P, d, d); b: (..., P, d). Returns None.
    """
    for name, value in (("A", A), ("b", b)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(value).__name__}")
        if not value.is_floating_point():
            raise TypeError(f"{name} must have a floating dtype; got {value.dtype}")
    if b.dtype != A.dtype:
        raise TypeError(f"b has dtype {b.dtype}; expected {A.dtype} like A")
    if A.dim() < 3 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"A has shape {tuple(A.shape)}; expected (..., P, d, d) with square d × d blocks")
    n_frames, d = A.shape[-3], A.shape[-1]
    if b.dim() < 2 or b.shape[-2:] != (n_frames, d):
        raise ValueError(
            f"b has shape {tuple(b.shape)}; expected (..., {n_frames}, {d}) to match A {tuple(A.shape)}"
        )
    check_batch_broadcast("A", A.shape[:-3], "b", b.shape[:-2])
    if not bool(torch.isfinite(A).all()):
        raise ValueError("A contains NaN or inf")
    if not bool(torch.isfinite(b).all()):
        raise ValueError("b contains NaN or inf")
    if max_cond is None:
        max_cond = torch.finfo(A.dtype).eps ** -0.5
    if max_cond == float("inf"):
        return
    cond = torch.linalg.cond(A)
    bad = ~(cond <= max_cond)  # also catches inf/NaN from exactly singular matrices
    if bool(bad.any()):
        index = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(
            f"A{list(index)} is singular or ill-conditioned (condition number {float(cond[index]):.3g}; "
            f"expected ≤ max_cond={max_cond:.3g})"
        )


def _block_count(D: int, d: int, name: str) -> int:
    if D % d != 0 or D == 0:
        raise ValueError(
            f"{name} has last dimension {D}; expected a multiple of the frame dimension d={d} "
            f"([position, velocity, ...] blocks of size {d})"
        )
    return D // d


def _lift_b(b: torch.Tensor, n_blocks: int) -> torch.Tensor:
    """[b, 0, ..., 0]: only the position block is translated."""
    if n_blocks == 1:
        return b
    return torch.cat([b, b.new_zeros(*b.shape[:-1], (n_blocks - 1) * b.shape[-1])], dim=-1)


def _lift_A(A: torch.Tensor, n_blocks: int) -> torch.Tensor:
    """blockdiag(A, ..., A): every block is transformed by the same A."""
    if n_blocks == 1:
        return A
    d = A.shape[-1]
    eye = torch.eye(n_blocks, dtype=A.dtype, device=A.device)
    # entry (..., i, a, j, c) = δ_ij A_ac
    return (eye[:, None, :, None] * A[..., None, :, None, :]).reshape(*A.shape[:-2], n_blocks * d, n_blocks * d)


def lift_frames(A: torch.Tensor, b: torch.Tensor, n_blocks: int) -> Frames:
    """Frames acting on ``[position, velocity, ...]`` (n_blocks blocks of size d): block-diagonal A, b = [b, 0, ...].

    Velocities (and higher blocks) are rotated by A and not translated (sec. 2.2).

    Shapes:
        A: (..., P, d, d); b: (..., P, d). Returns Frames(A (..., P, D, D), b (..., P, D)), D = n_blocks · d.
    """
    validate_frames(A, b, max_cond=float("inf"))
    if not isinstance(n_blocks, int) or isinstance(n_blocks, bool) or n_blocks < 1:
        raise ValueError(f"n_blocks is {n_blocks!r}; expected an int ≥ 1")
    return Frames(_lift_A(A, n_blocks), _lift_b(b, n_blocks))


def project(x: torch.Tensor, A: torch.Tensor, b: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """Express world data in every frame: ``ξ_j = A_j⁻¹ (x − b_j)`` (inverse of the map of eq. 5).

    The position block is translated and solved, velocity (and higher) blocks are only solved
    (module docstring). ``torch.linalg.solve`` is used, so any invertible A works.
    The concatenated observation ``[ξ_1 … ξ_P]`` of eq. 1 is ``project(x, A, b).flatten(-2)``.

    Shapes:
        x: (..., T, D) with D = n_blocks · d; A: (..., T or 1, P, d, d) or (P, d, d);
        b: (..., T or 1, P, d) or (P, d). Returns ξ (..., T, P, D).
    """
    if validate:
        validate_frames(A, b)
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"x must be a torch.Tensor; got {type(x).__name__}")
    if x.dtype != A.dtype:
        raise TypeError(f"x has dtype {x.dtype}; expected {A.dtype} like A")
    if x.dim() < 1:
        raise ValueError(f"x has shape {tuple(x.shape)}; expected (..., T, D)")
    d = A.shape[-1]
    n_blocks = _block_count(x.shape[-1], d, "x")
    _check_broadcast(x.shape[:-1], A, b, "x")
    diff = x.unsqueeze(-2) - _lift_b(b, n_blocks)  # (..., T, P, D)
    columns = diff.unflatten(-1, (n_blocks, d)).mT  # (..., T, P, d, n_blocks): one column per block
    return torch.linalg.solve(A, columns).mT.flatten(-2)


def to_world(xi: torch.Tensor, A: torch.Tensor, b: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """Map local data back to the world, frame by frame: ``x_j = A_j ξ_j + b_j`` (eq. 5 on points).

    Inverse of :func:`project`: ``to_world(project(x, A, b), A, b)[..., j, :] == x`` for every j.

    Shapes:
        xi: (..., T, P, D) with D = n_blocks · d; A: (..., T or 1, P, d, d) or (P, d, d);
        b: (..., T or 1, P, d) or (P, d). Returns x (..., T, P, D).
    """
    if validate:
        validate_frames(A, b, max_cond=float("inf"))
    if not isinstance(xi, torch.Tensor):
        raise TypeError(f"xi must be a torch.Tensor; got {type(xi).__name__}")
    if xi.dtype != A.dtype:
        raise TypeError(f"xi has dtype {xi.dtype}; expected {A.dtype} like A")
    n_frames, d = A.shape[-3], A.shape[-1]
    if xi.dim() < 2 or xi.shape[-2] != n_frames:
        raise ValueError(
            f"xi has shape {tuple(xi.shape)}; expected (..., T, {n_frames}, D) for {n_frames} frames"
        )
    n_blocks = _block_count(xi.shape[-1], d, "xi")
    _check_broadcast(xi.shape[:-2], A, b, "xi")
    columns = xi.unflatten(-1, (n_blocks, d)).mT  # (..., T, P, d, n_blocks)
    return (A @ columns).mT.flatten(-2) + _lift_b(b, n_blocks)


def _check_broadcast(data_batch: torch.Size, A: torch.Tensor, b: torch.Tensor, name: str) -> None:
    try:
        torch.broadcast_shapes((*data_batch, 1), A.shape[:-2], b.shape[:-1])
    except RuntimeError:
        raise ValueError(
            f"frames A {tuple(A.shape)} / b {tuple(b.shape)} do not broadcast against {name} batch shape "
            f"{tuple(data_batch)} = (..., T); expected A (..., T or 1, P, d, d)"
        ) from None


def frame_gaussians_to_world(
    loc: torch.Tensor, cov: torch.Tensor, A: torch.Tensor, b: torch.Tensor, *, validate: bool = True
) -> GaussianProduct:
    """Transform each frame's Gaussian to the world (eq. 5) and multiply over frames (eq. 6-8).

    ``μ̂_j = A_j μ_j + b_j``, ``Σ̂_j = A_j Σ_j A_jᵀ``, then the product in information form
    (:func:`torchhsmm.gaussian.product`). Exact for non-orthogonal A: the world precision of frame j
    is ``A_j⁻ᵀ Σ_j⁻¹ A_j⁻¹``. The returned ``precision`` is the tracking weight Q_t of eq. 15.
    Per-state Gaussians broadcast against per-time-step frames, e.g. loc (K, P, D) with
    A (T, 1, P, d, d) gives (T, K, D).

    Shapes:
        loc: (..., P, D) with D = n_blocks · d; cov: (..., P, D, D); A: (..., P, d, d); b: (..., P, d).
        Returns GaussianProduct(loc (..., D), cov (..., D, D), precision (..., D, D)).
    """
    if validate:
        validate_frames(A, b)
    for name, value in (("loc", loc), ("cov", cov)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(value).__name__}")
    n_frames, d = A.shape[-3], A.shape[-1]
    if loc.dim() < 2 or loc.shape[-2] != n_frames:
        raise ValueError(
            f"loc has shape {tuple(loc.shape)}; expected (..., {n_frames}, D) for {n_frames} frames"
        )
    n_blocks = _block_count(loc.shape[-1], d, "loc")
    D = loc.shape[-1]
    if cov.dim() < 3 or cov.shape[-3:] != (n_frames, D, D):
        raise ValueError(
            f"cov has shape {tuple(cov.shape)}; expected (..., {n_frames}, {D}, {D}) to match loc"
        )
    world = affine_transform(loc, cov, _lift_A(A, n_blocks), _lift_b(b, n_blocks))
    return product(world.loc, world.cov, dim=-2)
