"""Minimal-intervention linear quadratic tracking (paper sec. 3.3, eq. 15-17).

System (eq. 17): ``x_{t+1} = A x_t + B u_t``, state ``x`` (n), control ``u`` (m); for the double
integrator the state is ``[position; velocity]`` with n = 2d and m = d.

Time indexing. ``x_0`` is the measured current state; the plan has controls ``u_0 … u_{T-1}`` and
states ``x_1 … x_T``. ``targets[..., i, :]`` is ``x̂_{i+1}`` and ``Q[..., i, :, :]`` is ``Q_{i+1}``,
i = 0 … T-1, i.e. the T targets ``{x̂_t, Σ̂_t}_{t=1}^T`` of the planner. The cost (eq. 15) is::

    c = Σ_{t=1}^{T} (x̂_t − x_t)ᵀ Q_t (x̂_t − x_t) + Σ_{t=0}^{T-1} u_tᵀ R u_t

(the paper's sum with each control paired with the state it produces, u_{t-1} → x_t).
Its minimiser is the time-varying affine feedback ``u_t = −K_t x_t + k_t``, t = 0 … T-1: row i of
the gains is the control applied at step i (``K_i`` uses ``Q_{i+1} … Q_T``).

Weights. ``Q`` is either a full-state weight (..., T, n, n), symmetric positive semi-definite, or a
position precision (..., T, d, d) with n = 2d, e.g. ``Σ̂_t⁻¹`` of the target (the ``precision`` of
:func:`torchhsmm.frames.frame_gaussians_to_world`): it is placed in the position block and the
velocity block is weighted 0 (kept in the state, not omitted). With a position precision the
targets may be positions (..., T, d) or full states (..., T, n) (velocity targets then unused).
``R`` is a positive float (R = r·I) or an (m, m) positive-definite matrix, constant over the horizon.

Eq. 16 form. ``K_t = [K^P_t K^V_t]`` splits the feedback into stiffness and damping. The affine law
equals ``u_t = K^P_t (x̂^P_t − x^P) + K^V_t (x̂^V_t − x^V)`` exactly when the reference ``x̂`` solves
``K_t x̂_t = k_t``; :func:`tracking_reference` keeps the target position as ``x̂^P`` and derives the
velocity reference ``x̂^V = (K^V)⁻¹ (k − K^P x̂^P)``. A zero (or GMR) velocity reference instead
drops part of the feedforward term and is no longer the optimum of eq. 15.

Solver. A backward Riccati recursion on the homogeneous state ``z = [x; 1]`` (the affine tracking
term lives in the last row/column of the value matrix), run in Cholesky form on the stacked
Hessian of ``[u_t; z_t]``: the value matrix ``S`` (positive semi-definite, singular for
position-only weights) is carried as the Cholesky factor of ``S + λI`` (λ = eps^¼ times the largest
weight; the shift is added to one step's Hessian and removed from the next, exactly), so each step
is one matmul, one rank update and one Cholesky, and the gains come out of the factors
(``K̃ = L_uu⁻ᵀ L_zuᵀ``) in one batched triangular solve. Because the dispatch cost of small
operations dominates at n = 6, steps are grouped in blocks of ``block_size`` (default ≈ 0.6 √T): a
coarse recursion over lifted k-step blocks gives the value matrices at block boundaries, then all
blocks run their k steps at once, batched. ``block_size=1`` is the plain one-step recursion; all
block sizes give the same gains up to rounding. :func:`lqt_batch` (lifted least squares) is the
oracle in the tests.

Compiled path. On the "cpp" kernel backend (float32/float64 CPU tensors, no autograd graph
wanted: :func:`torchhsmm.kernels.uses_cpp`) the solve runs the one-step recursion above fused in
C++ (:func:`torchhsmm.kernels.riccati_sweep`): the same weights, shift λ, factor fallback and
operations in the same order as ``block_size=1`` here, which stays the reference; the gains agree
with every torch block size to rounding (≈ 1e-14 of the largest gain in float64, tested). The
benchmark's 3-D plan (T = 100) takes ≈ 40 µs in the sweep against ≈ 600-750 µs blocked in torch.
``block_size`` only shapes the torch recursion.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from . import kernels
from ._checks import check_batch_broadcast

__all__ = [
    "LQTGains",
    "LQTSolution",
    "LQTSolver",
    "LinearSystem",
    "double_integrator",
    "feedback_control",
    "stacked_feedback",
    "lqt_batch",
    "lqt_cost",
    "lqt_riccati",
    "lqt_rollout",
    "tracking_reference",
]


class LinearSystem(NamedTuple):
    """Discrete linear system ``x_{t+1} = A x_t + B u_t``: A (n, n), B (n, m)."""

    A: torch.Tensor
    B: torch.Tensor


class LQTGains(NamedTuple):
    """Time-varying affine feedback ``u_t = −K_t x_t + k_t`` for t = 0 … T-1.

    K (..., T, m, n); k (..., T, m). The properties K_P = K[..., :n/2] and K_V = K[..., n/2:] are
    the position (stiffness) and velocity (damping) gains of eq. 16 for a state [pos; vel]
    (n even; for odd n, K_P is K and K_V is empty).
    """

    K: torch.Tensor
    k: torch.Tensor

    @property
    def K_P(self) -> torch.Tensor:
        n = self.K.shape[-1]
        return self.K[..., : n // 2] if n % 2 == 0 else self.K

    @property
    def K_V(self) -> torch.Tensor:
        n = self.K.shape[-1]
        return self.K[..., n // 2 :] if n % 2 == 0 else self.K[..., n:]


class LQTSolution(NamedTuple):
    """Control sequence u (..., T, m) and states x (..., T+1, n), x[..., 0, :] = x_0."""

    u: torch.Tensor
    x: torch.Tensor


def double_integrator(
    dim: int, dt: float, *, mass: float = 1.0, dtype: torch.dtype | None = None, device=None
) -> LinearSystem:
    """Discrete double integrator in ``dim`` dimensions (eq. 17), state ``[position; velocity]``.

    Exact zero-order-hold discretisation of ``m p̈ = u`` with u constant over each step of length dt::

        A = [[I, dt I], [0, I]],   B = [[dt²/(2m) I], [dt/m I]]

    Shapes:
        Returns LinearSystem(A (2·dim, 2·dim), B (2·dim, dim)).
    """
    if not isinstance(dim, int) or isinstance(dim, bool) or dim < 1:
        raise ValueError(f"dim is {dim!r}; expected an int ≥ 1")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt is {dt!r}; expected a finite float > 0")
    if not (isinstance(mass, (int, float)) and math.isfinite(mass) and mass > 0):
        raise ValueError(f"mass is {mass!r}; expected a finite float > 0")
    dtype = torch.get_default_dtype() if dtype is None else dtype
    eye = torch.eye(dim, dtype=dtype, device=device)
    zero = torch.zeros(dim, dim, dtype=dtype, device=device)
    A = torch.cat([torch.cat([eye, dt * eye], 1), torch.cat([zero, eye], 1)], 0)
    B = torch.cat([(0.5 * dt * dt / mass) * eye, (dt / mass) * eye], 0)
    return LinearSystem(A, B)


# ----------------------------------------------------------------------------------------- checks


def _check_tensor(value, name: str, dtype: torch.dtype | None = None, like: str = "A") -> None:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor; got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must have a floating dtype; got {value.dtype}")
    if dtype is not None and value.dtype != dtype:
        raise TypeError(f"{name} has dtype {value.dtype}; expected {dtype} like {like}")
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} contains NaN or inf")


def _check_system(A, B) -> tuple[int, int]:
    _check_tensor(A, "A")
    _check_tensor(B, "B", A.dtype)
    if A.dim() != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A has shape {tuple(A.shape)}; expected a square (n, n) matrix")
    n = A.shape[0]
    if B.dim() != 2 or B.shape[0] != n or B.shape[1] < 1:
        raise ValueError(f"B has shape {tuple(B.shape)}; expected ({n}, m) to match A {tuple(A.shape)}")
    return n, B.shape[1]


def _control_weight(R, m: int, like: torch.Tensor, validate: bool) -> torch.Tensor:
    if isinstance(R, (int, float)) and not isinstance(R, bool):
        if validate and not (math.isfinite(R) and R > 0):
            raise ValueError(f"R is {R!r}; expected a float > 0 or an ({m}, {m}) positive-definite matrix")
        return R * torch.eye(m, dtype=like.dtype, device=like.device)
    if validate:
        _check_tensor(R, "R", like.dtype)
        if R.shape != (m, m):
            raise ValueError(f"R has shape {tuple(R.shape)}; expected ({m}, {m}) (constant over the horizon)")
        if not bool(torch.allclose(R, R.mT, rtol=1e-10, atol=0.0)):
            raise ValueError("R is not symmetric")
        if int(torch.linalg.cholesky_ex(R).info) != 0:
            raise ValueError("R is not positive definite")
    return R


def _tracking_weights(
    targets, Q, n: int, dtype: torch.dtype, validate: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Size]:
    """Targets (..., T, n) and weights as given ((..., T, n, n) or (..., T, n/2, n/2)), one batch shape."""
    if validate:
        _check_tensor(targets, "targets", dtype)
        _check_tensor(Q, "Q", dtype)
        if targets.dim() < 2:
            raise ValueError(f"targets has shape {tuple(targets.shape)}; expected (..., T, {n}) or (..., T, {n // 2})")
        if targets.shape[-2] < 1:
            raise ValueError(f"targets has shape {tuple(targets.shape)}: horizon T = 0; expected T ≥ 1")
        position_only = n % 2 == 0 and Q.dim() >= 3 and Q.shape[-2:] == (n // 2, n // 2)
        if Q.dim() < 3 or (Q.shape[-2:] != (n, n) and not position_only):
            expected = f"(..., T, {n}, {n})"
            if n % 2 == 0:
                expected += f" or a position precision (..., T, {n // 2}, {n // 2})"
            raise ValueError(f"Q has shape {tuple(Q.shape)}; expected {expected}")
        if Q.shape[-3] != targets.shape[-2]:
            raise ValueError(
                f"Q has {Q.shape[-3]} time steps (shape {tuple(Q.shape)}); expected T = {targets.shape[-2]} "
                f"like targets {tuple(targets.shape)}"
            )
        allowed = (n, n // 2) if position_only else (n,)
        if targets.shape[-1] not in allowed:
            raise ValueError(
                f"targets has shape {tuple(targets.shape)}; expected (..., T, {' or '.join(map(str, allowed))}) "
                f"with Q of shape {tuple(Q.shape)}"
            )
        check_batch_broadcast("targets", targets.shape[:-2], "Q", Q.shape[:-3])
        scale = Q.abs().amax()
        if not bool(((Q - Q.mT).abs() <= 1e-10 * scale).all()):
            raise ValueError("Q is not symmetric")
        eigenvalues = torch.linalg.eigvalsh(Q)
        if bool((eigenvalues < -1e-10 * scale).any()):
            raise ValueError(f"Q is not positive semi-definite (smallest eigenvalue {float(eigenvalues.min()):.3g})")
    if targets.shape[-1] != n:
        targets = F.pad(targets, (0, n - targets.shape[-1]))
    batch = torch.broadcast_shapes(targets.shape[:-2], Q.shape[:-3])
    T, r = targets.shape[-2], Q.shape[-1]
    return targets.expand(*batch, T, n), Q.expand(*batch, T, r, r), batch


def _full_state(Q: torch.Tensor, n: int) -> torch.Tensor:
    """A position precision (..., d, d) placed in the position block of an (n, n) weight; velocity weight 0."""
    d = Q.shape[-1]
    return Q if d == n else F.pad(Q, (0, n - d, 0, n - d))


# ----------------------------------------------------------------------------------------- Riccati


class _Blocks(NamedTuple):
    """Constants of the blocked recursion for one block size k (depend on A, B, R only)."""

    k: int
    Ft: torch.Tensor  # (N, n1): Fᵀ, F = [B̃ Ã] maps [u; z] to the next z
    step_R: torch.Tensor  # (N, N): blkdiag(R, 0)
    step_shift: torch.Tensor  # (N, N): blkdiag(0, I) − FᵀF (λ enters and leaves every step)
    eye: torch.Tensor  # (n1, n1)
    phi: torch.Tensor  # (k, n1, Nb): z_{t0+j} = φ_j [u_{t0} … u_{t0+k-1}; z_{t0}], j < k
    end_t: torch.Tensor  # (Nb, n1): φ_kᵀ
    block_R: torch.Tensor  # (Nb, Nb): blkdiag(I_k ⊗ R, 0)
    block_shift: torch.Tensor  # (Nb, Nb): blkdiag(0, I) − φ_kᵀ φ_k


def _default_block_size(T: int) -> int:
    # coarse steps T/k (single matrices) against k batched steps; measured optimum ≈ 0.6 √T at n = 6
    return max(1, min(T, round(0.6 * math.sqrt(T))))


class LQTSolver:
    """Finite-horizon LQT for a fixed system and control weight (eq. 15-17), reusable across plans.

    Everything that depends only on (A, B, R) is computed once and cached per block size, so
    a receding-horizon loop pays only for the time-varying part. :func:`lqt_riccati` is the
    one-shot functional form.

    Shapes:
        A: (n, n); B: (n, m); R: float or (m, m).
    """

    def __init__(self, A: torch.Tensor, B: torch.Tensor, R, *, block_size: int | None = None, validate: bool = True):
        if validate:
            n, m = _check_system(A, B)
        else:
            n, m = A.shape[0], B.shape[1]
        valid_block = isinstance(block_size, int) and not isinstance(block_size, bool) and block_size >= 1
        if block_size is not None and not valid_block:
            raise ValueError(f"block_size is {block_size!r}; expected None or an int ≥ 1")
        self.A, self.B = A, B
        self.R = _control_weight(R, m, A, validate)
        self.n, self.m = n, m
        self.block_size = block_size
        self._blocks: dict[int, _Blocks] = {}
        n1 = n + 1
        A_h = torch.zeros(n1, n1, dtype=A.dtype, device=A.device)
        A_h[:n, :n] = A
        A_h[n, n] = 1.0
        B_h = torch.zeros(n1, m, dtype=A.dtype, device=A.device)
        B_h[:n] = B
        self._A_h, self._B_h = A_h, B_h

    def _structure(self, k: int) -> _Blocks:
        if k in self._blocks:
            return self._blocks[k]
        m, n1 = self.m, self.n + 1
        A_h, B_h, R = self._A_h, self._B_h, self.R
        dtype, device = A_h.dtype, A_h.device
        F_ = torch.cat([B_h, A_h], 1)
        powers = [torch.eye(n1, dtype=dtype, device=device)]
        for _ in range(k):
            powers.append(A_h @ powers[-1])
        powers = torch.stack(powers)  # (k+1, n1, n1): Ã^j
        # input blocks: z_{t0+j} gets Ã^{j-1-i} B̃ u_{t0+i} for i < j (index 0 is the zero matrix)
        AB = torch.cat([B_h.new_zeros(1, n1, m), powers[:k] @ B_h])
        j = torch.arange(k + 1, device=device).unsqueeze(1)
        i = torch.arange(k, device=device).unsqueeze(0)
        inputs = AB[torch.where(i < j, j - i, 0)]  # (k+1, k, n1, m)
        phi = torch.cat([inputs.permute(0, 2, 1, 3).reshape(k + 1, n1, k * m), powers], -1)
        eye = torch.eye(n1, dtype=dtype, device=device)
        end = phi[k]
        blocks = _Blocks(
            k=k,
            Ft=F_.mT.contiguous(),
            step_R=F.pad(R, (0, n1, 0, n1)),
            step_shift=F.pad(eye, (m, 0, m, 0)) - F_.mT @ F_,
            eye=eye,
            phi=phi[:k].contiguous(),
            end_t=end.mT.contiguous(),
            block_R=F.pad(torch.kron(torch.eye(k, dtype=dtype, device=device), R), (0, n1, 0, n1)),
            block_shift=F.pad(eye, (k * m, 0, k * m, 0)) - end.mT @ end,
        )
        self._blocks[k] = blocks
        return blocks

    def solve(self, targets: torch.Tensor, Q: torch.Tensor, *, validate: bool = True) -> LQTGains:
        """Time-varying gains minimising eq. 15 (time indexing and Q conventions: module docstring).

        Shapes:
            targets: (..., T, n) or (..., T, n/2); Q: (..., T, n, n) or (..., T, n/2, n/2).
            Returns LQTGains(K (..., T, m, n), k (..., T, m)); its properties K_P, K_V are (..., T, m, n/2).
        """
        n, m = self.n, self.m
        targets, Q, batch = _tracking_weights(targets, Q, n, self.A.dtype, validate)
        T = targets.shape[-2]
        n_batch = math.prod(batch)
        r = Q.shape[-1]
        gains = self._solve_flat(targets.reshape(n_batch, T, n), Q.reshape(n_batch, T, r, r), validate)
        gains = gains.reshape(*batch, T, m, n + 1)
        return LQTGains(gains[..., :n], -gains[..., n])

    def _solve_flat(self, targets: torch.Tensor, Q: torch.Tensor, validate: bool) -> torch.Tensor:
        """targets (Bt, T, n), Q (Bt, T, r, r), r ∈ {n, n/2} → gains K̃ (Bt, T, m, n+1) with u = −K̃ [x; 1]."""
        n, m, n1 = self.n, self.m, self.n + 1
        if kernels.uses_cpp(targets, Q, self.A):
            return self._solve_compiled(targets, Q, validate)
        N = m + n1
        Bt, T, r = targets.shape[0], targets.shape[1], Q.shape[-1]
        k = min(self.block_size or _default_block_size(T), T)
        blk = self._structure(k)
        n_blocks = -(-T // k)
        Tp = n_blocks * k
        pad = Tp - T  # unused steps are prepended: they have no cost and cannot influence later steps
        first = pad + 1  # padded index of the first weighted step (x_1); index Tp is the terminal x_T
        km = k * m

        # Weight of x_t on the homogeneous state z = [x; 1]: (x − x̂)ᵀQ(x − x̂) = zᵀ W z = |V z|² with
        # V = Lᵀ [I_r 0 −x̂_r] for Q = L Lᵀ (Cholesky, or a square root from eigh if Q is singular;
        # only the first r coordinates of x are weighted). One factor serves the steps and the blocks.
        x_r = targets[..., :r]
        factor_q, info_q = torch.linalg.cholesky_ex(Q)
        if bool((info_q != 0).any()):
            eigenvalues, vectors = torch.linalg.eigh(Q)
            factor_q = vectors * eigenvalues.clamp(min=0).sqrt().unsqueeze(-2)
        LT = factor_q.mT
        V = torch.cat([LT, LT.new_zeros(Bt, T, r, n - r), -(LT @ x_r.unsqueeze(-1))], -1)  # (Bt, T, r, n1)
        W = V.mT @ V  # (Bt, T, n1, n1)
        # Shift λ: S + λI is carried instead of the singular S. λ = eps^¼ · (largest weight) keeps S + λI
        # safely positive definite while removing it again costs only ~eps^¼ of the rounding error.
        lam = Q.diagonal(dim1=-2, dim2=-1).amax((-2, -1))
        lam = (torch.where(lam > 0, lam, 1.0) * torch.finfo(Q.dtype).eps ** 0.25)[:, None, None]  # (Bt, 1, 1)

        # Step Hessians over [u_s; z_s] (shifted); row s carries the weight of x_{s-pad}, the terminal
        # weight of x_T is factored apart; x_0 and the padding steps carry none.
        terminal, info = torch.linalg.cholesky_ex(W[:, T - 1] + lam * blk.eye)
        D_steps = F.pad(W[:, : T - 1], (m, 0, m, 0, first, 0)) + (blk.step_R + lam * blk.step_shift).unsqueeze(1)

        # Lifted k-step blocks: Σ_j φ_jᵀ W_j φ_j = Yᵀ Y with Y_j = V_j φ_j.
        V = F.pad(V[:, : T - 1], (0, 0, 0, 0, first, 0))  # (Bt, Tp, r, n1)
        Y = (V.reshape(Bt, n_blocks, k, r, n1) @ blk.phi).reshape(Bt * n_blocks, k * r, km + n1)
        D_blocks = (Y.mT @ Y).reshape(Bt, n_blocks, km + n1, km + n1) + (
            blk.block_R + lam * blk.block_shift
        ).unsqueeze(1)

        infos = [info]
        # Coarse pass over blocks: factor of S + λI at every block boundary, ends[b] at the end of block b.
        single = Bt == 1  # plain matrices dispatch faster than batches of one
        rank_update = torch.addmm if single else torch.baddbmm
        factor = terminal[0] if single else terminal
        D_list = (D_blocks[0] if single else D_blocks.transpose(0, 1)).unbind(0)
        ends = [factor] * n_blocks
        for b in range(n_blocks - 1, 0, -1):
            E = blk.end_t @ factor
            L, info = torch.linalg.cholesky_ex(rank_update(D_list[b], E, E.mT))
            factor = L[..., km:, km:]
            ends[b - 1] = factor
            if validate:
                infos.append(info)
        factor = torch.stack(ends, 0 if single else 1).reshape(Bt * n_blocks, n1, n1)
        # Fine pass: the k steps of every block at once.
        D_list = D_steps.reshape(Bt * n_blocks, k, N, N).unbind(1)
        Ft = blk.Ft.expand(Bt * n_blocks, N, n1)
        factors = [terminal] * k
        for j in range(k - 1, -1, -1):
            E = torch.bmm(Ft, factor)
            L, info = torch.linalg.cholesky_ex(torch.baddbmm(D_list[j], E, E.mT))
            factors[j] = L
            factor = L[:, m:, m:]
            if validate:
                infos.append(info)
        if validate and bool(torch.cat([i.reshape(-1) for i in infos]).any()):
            raise ValueError("the Riccati recursion lost positive definiteness; Q or R is too ill-conditioned")
        L = torch.stack(factors, 1).reshape(Bt, Tp, N, N)[:, pad:]
        # u minimises the [u; z] quadratic: K̃ = G_uu⁻¹ G_uz = L_uu⁻ᵀ L_zuᵀ.
        return _solve_upper(L[..., :m, :m].mT, L[..., m:, :m].mT)

    def _solve_compiled(self, targets: torch.Tensor, Q: torch.Tensor, validate: bool) -> torch.Tensor:
        """:meth:`_solve_flat` by the compiled one-step recursion (:func:`torchhsmm.kernels.riccati_sweep`:
        the k = 1 recursion above, fused; the same weights, shift λ and factor fallback)."""
        blk = self._structure(1)
        gains, status = kernels.riccati_sweep(targets, Q, blk.Ft, blk.step_R, blk.step_shift, self.m)
        if status == 1:  # a singular weight: the square root from eigh, for every step as above
            eigenvalues, vectors = torch.linalg.eigh(Q)
            factor_q = vectors * eigenvalues.clamp(min=0).sqrt().unsqueeze(-2)
            gains, status = kernels.riccati_sweep(targets, Q, blk.Ft, blk.step_R, blk.step_shift, self.m, factor_q)
        if validate and status != 0:
            raise ValueError("the Riccati recursion lost positive definiteness; Q or R is too ill-conditioned")
        return gains


def _solve_upper(U: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """U⁻¹ rhs for upper-triangular U (..., m, m), rhs (..., m, c): back substitution row by row for
    small m (a few batched elementwise ops beat one batched LAPACK call per matrix), else trsm."""
    m = U.shape[-1]
    if m > 4:
        return torch.linalg.solve_triangular(U, rhs, upper=True)
    rows = [None] * m
    for i in range(m - 1, -1, -1):
        acc = rhs[..., i, :]
        for j in range(i + 1, m):
            acc = torch.addcmul(acc, U[..., i, j : j + 1], rows[j], value=-1.0)
        rows[i] = acc / U[..., i, i : i + 1]
    return torch.stack(rows, -2)


def lqt_riccati(
    A: torch.Tensor,
    B: torch.Tensor,
    targets: torch.Tensor,
    Q: torch.Tensor,
    R,
    *,
    validate: bool = True,
    block_size: int | None = None,
) -> LQTGains:
    """Finite-horizon LQT by a backward Riccati recursion with an affine tracking term (eq. 15-17).

    Returns the time-varying feedback ``u_t = −K_t x_t + k_t``, t = 0 … T-1 (time indexing, weights
    and the eq. 16 split: module docstring). ``validate=False`` skips all input checks (fast path
    for a trusted loop). For repeated plans with the same (A, B, R) use :class:`LQTSolver`.

    Shapes:
        A: (n, n); B: (n, m); targets: (..., T, n) or (..., T, n/2);
        Q: (..., T, n, n) or position precision (..., T, n/2, n/2); R: float or (m, m).
        Returns LQTGains(K (..., T, m, n), k (..., T, m)); its properties K_P, K_V are (..., T, m, n/2).
    """
    solver = LQTSolver(A, B, R, block_size=block_size, validate=validate)
    return solver.solve(targets, Q, validate=validate)


def lqt_rollout(A: torch.Tensor, B: torch.Tensor, gains: LQTGains, x0: torch.Tensor) -> LQTSolution:
    """Simulate the closed loop ``u_t = −K_t x_t + k_t``, ``x_{t+1} = A x_t + B u_t`` (eq. 16-17).

    Shapes:
        A: (n, n); B: (n, m); gains.K: (..., T, m, n); gains.k: (..., T, m); x0: (..., n).
        Returns LQTSolution(u (..., T, m), x (..., T+1, n)).
    """
    n, m = _check_system(A, B)
    _check_tensor(x0, "x0", A.dtype)
    K, k = gains.K, gains.k
    if K.dim() < 3 or K.shape[-2:] != (m, n) or k.shape != K.shape[:-1]:
        raise ValueError(
            f"gains have K {tuple(K.shape)}, k {tuple(k.shape)}; expected (..., T, {m}, {n}) and (..., T, {m})"
        )
    if x0.dim() < 1 or x0.shape[-1] != n:
        raise ValueError(f"x0 has shape {tuple(x0.shape)}; expected (..., {n})")
    x = x0
    states, controls = [x0], []
    for t in range(K.shape[-3]):
        u = k[..., t, :] - (K[..., t, :, :] @ x.unsqueeze(-1)).squeeze(-1)
        x = x @ A.mT + u @ B.mT
        controls.append(u)
        states.append(x)
    batch = torch.broadcast_shapes(K.shape[:-3], x0.shape[:-1])
    states = [s.expand(*batch, n) for s in states]
    return LQTSolution(torch.stack(controls, -2), torch.stack(states, -2))


def lqt_batch(
    A: torch.Tensor, B: torch.Tensor, x0: torch.Tensor, targets: torch.Tensor, Q: torch.Tensor, R
) -> LQTSolution:
    """Optimal open-loop solution of eq. 15 by lifted (batch) least squares — the test oracle.

    Stacks ``x_{1…T} = S_x x_0 + S_u u`` (eq. 17 unrolled) and solves the normal equations
    ``(S_uᵀ Q S_u + I ⊗ R) u = S_uᵀ Q (x̂ − S_x x_0)`` with a Cholesky factorisation. Same time
    indexing and weight conventions as :func:`lqt_riccati`. O((T m)³): for checks, not for control.

    Shapes:
        A: (n, n); B: (n, m); x0: (..., n); targets: (..., T, n) or (..., T, n/2);
        Q: (..., T, n, n) or (..., T, n/2, n/2); R: float or (m, m).
        Returns LQTSolution(u (..., T, m), x (..., T+1, n)).
    """
    n, m = _check_system(A, B)
    R = _control_weight(R, m, A, True)
    targets, Q, batch = _tracking_weights(targets, Q, n, A.dtype, True)
    Q = _full_state(Q, n)
    _check_tensor(x0, "x0", A.dtype)
    if x0.dim() < 1 or x0.shape[-1] != n:
        raise ValueError(f"x0 has shape {tuple(x0.shape)}; expected (..., {n})")
    T = targets.shape[-2]
    powers = [torch.eye(n, dtype=A.dtype, device=A.device)]
    for _ in range(T):
        powers.append(A @ powers[-1])
    powers = torch.stack(powers)  # (T+1, n, n): A^t
    # block (t, s) of S_u is the effect of u_s on x_{t+1}: A^{t-s} B for s ≤ t, else 0
    t = torch.arange(T, device=A.device)
    lag = t[:, None] - t[None, :]
    S_u = torch.where((lag >= 0)[:, :, None, None], (powers[:T] @ B)[lag.clamp(min=0)], 0.0)  # (T, T, n, m)
    S_u = S_u.permute(0, 2, 1, 3).reshape(T, n, T * m)
    free = (powers[1:] @ x0.unsqueeze(-1).unsqueeze(-3)).squeeze(-1)  # (..., T, n): A^t x0
    hessian = torch.einsum("tia,...tij,tjb->...ab", S_u, Q, S_u) + torch.kron(
        torch.eye(T, dtype=A.dtype, device=A.device), R
    )
    gradient = torch.einsum("tia,...tij,...tj->...a", S_u, Q, targets - free)
    factor = torch.linalg.cholesky(hessian)
    u = torch.cholesky_solve(gradient.unsqueeze(-1), factor).squeeze(-1)
    x = free + torch.einsum("tia,...a->...ti", S_u, u)
    full_batch = torch.broadcast_shapes(batch, x0.shape[:-1])
    x = torch.cat([x0.expand(*full_batch, n).unsqueeze(-2), x.expand(*full_batch, T, n)], -2)
    return LQTSolution(u.expand(*full_batch, T * m).reshape(*full_batch, T, m), x)


def lqt_cost(x: torch.Tensor, u: torch.Tensor, targets: torch.Tensor, Q: torch.Tensor, R) -> torch.Tensor:
    """Cost of eq. 15 for a trajectory (same time indexing and weight conventions as lqt_riccati).

    Shapes:
        x: (..., T+1, n) (x_0 … x_T); u: (..., T, m); targets, Q as in lqt_riccati; R: float or (m, m).
        Returns (...,).
    """
    _check_tensor(x, "x")
    _check_tensor(u, "u", x.dtype, like="x")
    n, m = x.shape[-1], u.shape[-1]
    if x.dim() < 2 or u.dim() < 2 or x.shape[-2] != u.shape[-2] + 1:
        raise ValueError(f"x has shape {tuple(x.shape)} and u {tuple(u.shape)}; expected (..., T+1, n) and (..., T, m)")
    R = _control_weight(R, m, x, True)
    targets, Q, _ = _tracking_weights(targets, Q, n, x.dtype, True)
    Q = _full_state(Q, n)
    if targets.shape[-2] != u.shape[-2]:
        raise ValueError(f"targets has {targets.shape[-2]} time steps; expected T = {u.shape[-2]} like u")
    error = (targets - x[..., 1:, :]).unsqueeze(-1)
    state_cost = (error.mT @ Q @ error).squeeze(-1).squeeze(-1).sum(-1)
    control_cost = ((u @ R) * u).sum((-1, -2))
    return state_cost + control_cost


def tracking_reference(gains: LQTGains, target_position: torch.Tensor, *, validate: bool = True) -> torch.Tensor:
    """Reference state ``x̂_t = [x̂^P_t; x̂^V_t]`` that makes eq. 16 equal the optimal affine law.

    Keeps ``x̂^P_t`` = target_position and solves ``K^V_t x̂^V_t = k_t − K^P_t x̂^P_t``, so that
    ``K^P (x̂^P − x^P) + K^V (x̂^V − x^V) = −K_t x + k_t`` for every state x. Needs m = n/2 and an
    invertible K^V (true for a double integrator with a positive-definite position weight).

    ``validate=False`` skips the input checks (a trusted loop); a singular K^V is always an error.

    Shapes:
        gains: LQTGains with K (..., T, m, n), m = n/2; target_position: (..., T, n/2).
        Returns (..., T, n).
    """
    K_P, K_V, k = gains.K_P, gains.K_V, gains.k
    d = K_P.shape[-1]
    if validate:
        _check_tensor(target_position, "target_position", k.dtype, like="gains")
        if K_V.shape[-1] != d or K_V.shape[-2] != d:
            raise ValueError(f"gains have K of shape {tuple(gains.K.shape)}; expected (..., T, d, 2d) with square K^V")
        if target_position.dim() < 2 or target_position.shape[-2:] != (K_P.shape[-3], d):
            raise ValueError(
                f"target_position has shape {tuple(target_position.shape)}; expected (..., {K_P.shape[-3]}, {d})"
            )
    rhs = k - (K_P @ target_position.unsqueeze(-1)).squeeze(-1)
    velocity, info = torch.linalg.solve_ex(K_V, rhs)
    if bool((info != 0).any()):
        raise ValueError("gains.K_V is singular at some step; use u = −K x + k (lqt_rollout) instead of eq. 16")
    batch = velocity.shape[:-1]
    return torch.cat([target_position.expand(*batch, d), velocity], -1)


def feedback_control(K_P: torch.Tensor, K_V: torch.Tensor, reference: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Eq. 16: ``u = K^P (x̂^P − x^P) + K^V (x̂^V − x^V)`` for a state x = [x^P; x^V].

    Shapes:
        K_P: (..., m, d); K_V: (..., m, d); reference: (..., 2d) = [x̂^P; x̂^V]; x: (..., 2d).
        Batch dimensions broadcast. Returns u (..., m).
    """
    d = K_P.shape[-1]
    for name, value in (("K_V", K_V), ("reference", reference), ("x", x)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(value).__name__}")
    if K_V.shape[-2:] != K_P.shape[-2:]:
        raise ValueError(f"K_V has shape {tuple(K_V.shape)}; expected (..., {K_P.shape[-2]}, {d}) like K_P")
    for name, value in (("reference", reference), ("x", x)):
        if value.shape[-1] != 2 * d:
            raise ValueError(f"{name} has shape {tuple(value.shape)}; expected (..., {2 * d}) = [position; velocity]")
    return stacked_feedback(torch.cat(torch.broadcast_tensors(K_P, K_V), -1), reference, x)


def stacked_feedback(gain: torch.Tensor, reference: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Eq. 16 with the gains side by side, ``u = [K^P K^V] ([x̂^P; x̂^V] − [x^P; x^V])``, unchecked.

    The one copy of eq. 16: :func:`feedback_control` (checked, gains apart) and the policy's
    controller tick (:meth:`~torchhsmm.policy.ReplanningPolicy.control`, with the plan's
    contiguous first-step gain) call it. Shapes: gain (..., m, 2d); reference, x (..., 2d)
    (batch dimensions broadcast). Returns u (..., m).
    """
    error = reference - x
    if error.ndim == 1:  # one state: a matrix-vector product (the 500 Hz controller tick)
        return gain @ error
    return (gain @ error.unsqueeze(-1)).squeeze(-1)
