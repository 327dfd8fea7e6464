"""Conjugate priors of the HSMM and their MAP-EM M-step (torch only; no Pyro here).

Eq. (19) as a prior
-------------------
The paper's Tikhonov term ``Σ_k ← S_k/N_k + σ_g² I`` (per dimension group g, at every M-step) is
exactly the MAP update of a Normal-inverse-Wishart prior on each block (μ_g, Σ_g) with

    κ₀ = 0,   ν₀ = −(d_g + 2),   Ψ₀ = N_k σ_g² I,

because the NIW-MAP covariance is ``Ψ_n / (ν₀ + N_k + d_g + 2)`` with ``Ψ_n = Ψ₀ + S_k`` when κ₀ = 0,
which is ``(N_k σ_g² I + S_k) / N_k``. That prior is improper (ν₀ < d_g − 1, κ₀ = 0) and, worse,
depends on the current E-step's N_k: eq. (19) is data-dependent noise injection, not MAP under any
fixed prior. This is why EM with eq. (19) can decrease the log-likelihood and has no objective of
its own. :class:`HSMMPrior` with fixed, proper hyperparameters gives MAP-EM instead: every iteration
increases log p(demos) + log p(θ) (with durations held fixed; the duration update is the usual
moment match of a discretised Gaussian), and a state without data falls back to the prior's mode
instead of being re-seeded.

The priors (K states, per state k)
----------------------------------
* emissions: Normal-inverse-Wishart on each covariance block g (the model's groups for
  ``covariance="block"``, one block ``"all"`` for ``"full"``):
  ``Σ_g ~ IW(Ψ₀, ν₀)``, ``μ_g | Σ_g ~ N(m₀, Σ_g / κ₀)``. MAP (joint mode):
  ``μ = (κ₀ m₀ + N x̄)/(κ₀ + N)``, ``Σ = (Ψ₀ + S + κ₀N/(κ₀+N) (x̄−m₀)(x̄−m₀)ᵀ)/(ν₀ + N + d_g + 2)``.
  (The κ₀ → 0 limit keeps the Normal's ``|Σ|^{-1/2}``, hence the ``+2``.)
* initial distribution: Dirichlet(α) over the allowed states ``init_mask``;
  MAP ``π_k ∝ n_k + α_k − 1``.
* transition rows: Dirichlet over the allowed off-diagonal entries ``trans_mask`` (structural
  zeros, e.g. a left-to-right mask, stay exact zeros); MAP ``a_kj ∝ n_kj + α_kj − 1``.
* durations: Normal-inverse-gamma on the mean μ_d and variance σ_d² of each state's (Gaussian)
  duration: ``σ_d² ~ IG(a₀, b₀)``, ``μ_d | σ_d² ~ N(m₀, σ_d²/κ₀)``, in steps. MAP from the expected
  segment counts (n segments, mean d̄, scatter S): ``μ_d = (κ₀m₀ + n d̄)/(κ₀ + n)``,
  ``σ_d² = (2b₀ + S + κ₀n/(κ₀+n)(d̄−m₀)²)/(n + 2a₀ + 3)``: a soft floor in place of
  ``min_duration_std``.

Concentrations must be ≥ 1 (the MAP is then the formula above). Every hyperparameter broadcasts
against its per-state shape, so a Ψ₀ may differ per state (as the eq. 19 equivalent does).
"""

from __future__ import annotations

import math
from typing import Dict, List, Mapping, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from ..duration import duration_moments
from ..em import Params, Stats, end_m_step

__all__ = ["NIW", "HSMMPrior", "model_blocks", "weak_prior", "prior_from_sigmas", "tikhonov_prior",
           "inverse_wishart_log_prob"]


class NIW(NamedTuple):
    """Normal-inverse-Wishart hyperparameters of one emission block of dimension d.

    loc m₀ (..., K, d) or (d,); kappa κ₀ (..., K) or scalar; df ν₀ (..., K) or scalar;
    scale Ψ₀ (..., K, d, d) or (d, d).
    """

    loc: Tensor
    kappa: Tensor
    df: Tensor
    scale: Tensor


def model_blocks(model) -> Dict[str, List[int]]:
    """The covariance blocks of an HSMM (or SensorimotorHSMM): its groups, or ``{"all": 0..n-1}``."""
    hsmm = model
    if hsmm.covariance == "block":
        return {k: list(v) for k, v in hsmm.groups.items()}
    return {"all": list(range(hsmm.n_dims))}


def _as_tensor(value, name: str, dtype) -> Tensor:
    if isinstance(value, Tensor):
        if not value.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor; got dtype {value.dtype}")
        t = value.to(dtype)
    else:
        try:
            t = torch.as_tensor(value, dtype=dtype)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(f"{name} must be a tensor or a number; got {type(value).__name__}") from None
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf")
    return t


def _broadcastable(t: Tensor, shape, name: str) -> Tensor:
    try:
        torch.broadcast_shapes(t.shape, tuple(shape))
    except RuntimeError:
        raise ValueError(f"{name} has shape {tuple(t.shape)}; expected a shape broadcastable to {tuple(shape)}") from None
    return t


def _mvn_quad(L: Tensor, v: Tensor) -> Tensor:
    z = torch.linalg.solve_triangular(L, v.unsqueeze(-1), upper=False).squeeze(-1)
    return (z * z).sum(-1)


def _logdet(L: Tensor) -> Tensor:
    return 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)


def inverse_wishart_log_prob(scale_tril: Tensor, psi: Tensor, df: Tensor) -> Tensor:
    """log IW(Σ | Ψ, ν) for Σ = L Lᵀ given by its Cholesky factor L (..., d, d)."""
    d = scale_tril.shape[-1]
    Lpsi = torch.linalg.cholesky(psi)
    tr = torch.linalg.solve_triangular(scale_tril, Lpsi, upper=False).square().sum((-1, -2))
    return (0.5 * df * _logdet(Lpsi) - 0.5 * df * d * math.log(2.0) - torch.mvlgamma(0.5 * df, d)
            - 0.5 * (df + d + 1) * _logdet(scale_tril) - 0.5 * tr)


def _dirichlet_log_prob(p: Tensor, alpha: Tensor, mask: Tensor) -> Tensor:
    """Dirichlet(α) log-density of p over the entries in mask (last dim); 0 for < 2 free entries."""
    a = torch.where(mask, alpha, torch.zeros_like(alpha))
    norm = torch.lgamma(a.sum(-1)) - torch.where(mask, torch.lgamma(alpha), torch.zeros_like(alpha)).sum(-1)
    # entries outside the mask are 0 by construction; keep them out of xlogy (and of its gradient)
    value = norm + torch.where(mask, torch.xlogy(alpha - 1, torch.where(mask, p, torch.ones_like(p))),
                               torch.zeros_like(p)).sum(-1)
    return torch.where(mask.sum(-1) >= 2, value, torch.zeros_like(value))


def _dirichlet_map(counts: Tensor, alpha: Tensor, mask: Tensor) -> Tensor:
    """log of the Dirichlet-MAP probabilities (last dim); uniform over the mask when nothing is counted."""
    w = torch.where(mask, counts + alpha - 1, torch.zeros_like(counts)).clamp_min(0)
    total = w.sum(-1, keepdim=True)
    uniform = mask.to(counts.dtype) / mask.sum(-1, keepdim=True).clamp_min(1)
    p = torch.where(total > 0, w / total.clamp_min(torch.finfo(counts.dtype).tiny), uniform)
    return torch.where(mask & (p > 0), p.log(), torch.full_like(p, float("-inf")))


class HSMMPrior:
    """Conjugate priors on every parameter of an HSMM (see the module docstring for the formulas).

    Args:
        n_states, n_dims: K and n of the model it belongs to.
        blocks: dict name → dimension indices, the model's covariance blocks (:func:`model_blocks`).
        niw: dict name → :class:`NIW` for each block.
        init_concentration: (K,) Dirichlet α of the initial distribution (≥ 1).
        trans_concentration: (K, K) Dirichlet α of each transition row (from, to; ≥ 1; the
            diagonal is ignored).
        dur_loc, dur_kappa, dur_shape, dur_rate: (K,) Normal-inverse-gamma m₀ (steps), κ₀, a₀,
            b₀ (steps²) of the duration mean and variance.
        init_mask: (K,) bool, states a demo may start in (default all).
        trans_mask: (K, K) bool, allowed switches (default every off-diagonal entry); the diagonal
            is always excluded. Entries outside the masks are structural zeros.
    """

    def __init__(self, n_states: int, n_dims: int, blocks: Mapping[str, Sequence[int]], niw: Mapping[str, NIW],
                 init_concentration, trans_concentration, dur_loc, dur_kappa, dur_shape, dur_rate,
                 init_mask: Optional[Tensor] = None, trans_mask: Optional[Tensor] = None, dtype=torch.float64):
        K, n = int(n_states), int(n_dims)
        self.n_states, self.n_dims, self.dtype = K, n, dtype
        self.blocks = {str(k): [int(d) for d in v] for k, v in blocks.items()}
        covered = sorted(d for v in self.blocks.values() for d in v)
        if covered != list(range(n)):
            raise ValueError(f"blocks must partition the dimensions 0..{n - 1}; got {self.blocks}")
        if not isinstance(niw, Mapping) or set(niw) != set(self.blocks):
            raise ValueError(f"niw must have one entry per block {sorted(self.blocks)}; got "
                             f"{sorted(niw) if isinstance(niw, Mapping) else type(niw).__name__}")
        self.niw: Dict[str, NIW] = {}
        for name, dims in self.blocks.items():
            d = len(dims)
            h = niw[name]
            loc = _broadcastable(_as_tensor(h.loc, f"niw[{name!r}].loc", dtype), (K, d), f"niw[{name!r}].loc")
            kappa = _broadcastable(_as_tensor(h.kappa, f"niw[{name!r}].kappa", dtype), (K,), f"niw[{name!r}].kappa")
            df = _broadcastable(_as_tensor(h.df, f"niw[{name!r}].df", dtype), (K,), f"niw[{name!r}].df")
            scale = _broadcastable(_as_tensor(h.scale, f"niw[{name!r}].scale", dtype), (K, d, d),
                                   f"niw[{name!r}].scale")
            if (kappa < 0).any():
                raise ValueError(f"niw[{name!r}].kappa must be >= 0; got {kappa.min().item()}")
            if (df < -(d + 2)).any():
                raise ValueError(f"niw[{name!r}].df must be >= -(d + 2) = {-(d + 2)}; got {df.min().item()}")
            if not torch.allclose(scale, scale.transpose(-1, -2)):
                raise ValueError(f"niw[{name!r}].scale must be symmetric")
            self.niw[name] = NIW(loc, kappa, df, scale)
        self.init_concentration = self._vector(init_concentration, "init_concentration", (K,), low=1.0)
        self.trans_concentration = self._vector(trans_concentration, "trans_concentration", (K, K), low=1.0,
                                                skip_diagonal=True)
        self.dur_loc = self._vector(dur_loc, "dur_loc", (K,))
        self.dur_kappa = self._vector(dur_kappa, "dur_kappa", (K,), low=0.0)
        self.dur_shape = self._vector(dur_shape, "dur_shape", (K,), low=-1.5)
        self.dur_rate = self._vector(dur_rate, "dur_rate", (K,), low=0.0)
        self.init_mask = self._mask(init_mask, "init_mask", (K,))
        off = ~torch.eye(K, dtype=torch.bool)
        self.trans_mask = self._mask(trans_mask, "trans_mask", (K, K)) & off
        if not self.init_mask.any():
            raise ValueError("init_mask allows no initial state; expected at least one True")

    def _vector(self, value, name, shape, low=None, skip_diagonal=False) -> Tensor:
        t = _as_tensor(value, name, self.dtype)
        _broadcastable(t, shape, name)
        t = t.expand(shape).clone()
        if low is not None:
            check = t if not skip_diagonal else t[~torch.eye(shape[0], dtype=torch.bool)]
            if (check < low).any():
                raise ValueError(f"{name} must be >= {low}; got {check.min().item()}")
        return t

    def _mask(self, value, name, shape) -> Tensor:
        if value is None:
            return torch.ones(shape, dtype=torch.bool)
        if not isinstance(value, Tensor) or value.dtype != torch.bool:
            raise TypeError(f"{name} must be a bool tensor of shape {shape}; got "
                            f"{getattr(value, 'dtype', type(value).__name__)}")
        if tuple(value.shape) != tuple(shape):
            raise ValueError(f"{name} has shape {tuple(value.shape)}; expected {tuple(shape)}")
        return value.clone()

    # ------------------------------------------------------------------ checks

    @property
    def proper(self) -> bool:
        """True when every factor is a proper density (then :meth:`log_prob` is defined)."""
        ok = bool((self.dur_kappa > 0).all() and (self.dur_shape > 0).all() and (self.dur_rate > 0).all())
        for name, h in self.niw.items():
            d = len(self.blocks[name])
            ok = ok and bool((h.kappa > 0).all() and (h.df > d - 1).all())
            ok = ok and bool((torch.linalg.eigvalsh(h.scale) > 0).all())
        return ok

    def check(self, model) -> None:
        """Raise a ValueError naming the field when this prior does not fit ``model``."""
        hsmm = model
        if hsmm.n_states != self.n_states:
            raise ValueError(f"prior.n_states is {self.n_states}; the model has n_states = {hsmm.n_states}")
        if hsmm.n_dims != self.n_dims:
            raise ValueError(f"prior.n_dims is {self.n_dims}; the model has n_dims = {hsmm.n_dims}")
        want = model_blocks(hsmm)
        if want != self.blocks:
            raise ValueError(f"prior.blocks are {self.blocks}; the model's covariance blocks are {want}")
        if self.dtype != hsmm.means.dtype:
            raise ValueError(f"prior.dtype is {self.dtype}; the model's dtype is {hsmm.means.dtype}")

    def apply_masks(self, params: Params) -> Params:
        """Params with the structural zeros of the masks imposed (rows renormalised)."""
        li = params.log_init.masked_fill(~self.init_mask, float("-inf"))
        lt = params.log_trans.masked_fill(~self.trans_mask, float("-inf"))
        li = li - torch.logsumexp(li, -1, keepdim=True)
        norm = torch.logsumexp(lt, -1, keepdim=True)
        lt = torch.where(torch.isfinite(norm), lt - norm, lt)
        return params._replace(log_init=li, log_trans=lt)

    # ------------------------------------------------------------------ MAP M-step

    def emission_map(self, Nk: Tensor, mean: Tensor, cov: Tensor):
        """NIW-MAP means (..., K, n) and covariances (..., K, n, n) from N_k, x̄_k, S_k/N_k."""
        n = mean.shape[-1]
        tiny = torch.finfo(mean.dtype).tiny
        means = torch.empty_like(mean)
        out = torch.zeros_like(cov)
        for name, dims in self.blocks.items():
            m0, kappa, df, psi = self.niw[name]
            d = len(dims)
            idx = torch.tensor(dims)
            xb = mean[..., idx]
            C = cov[..., idx[:, None], idx[None, :]]
            tot = kappa + Nk
            safe = tot.clamp_min(tiny)
            mu = (kappa.unsqueeze(-1) * m0 + Nk.unsqueeze(-1) * xb) / safe.unsqueeze(-1)
            mu = torch.where((tot > 0).unsqueeze(-1), mu, m0.expand_as(mu))
            dev = xb - m0
            shrink = (kappa * Nk / safe)[..., None, None]
            psi_n = psi + Nk[..., None, None] * C + shrink * dev.unsqueeze(-1) * dev.unsqueeze(-2)
            sigma = psi_n / (df + Nk + d + 2)[..., None, None]
            means[..., idx] = mu
            out[..., idx[:, None], idx[None, :]] = 0.5 * (sigma + sigma.transpose(-1, -2))
        return means, out

    def emission_scale_tril(self, cov: Tensor) -> Tensor:
        L, info = torch.linalg.cholesky_ex(cov)
        if (info > 0).any():
            raise ValueError("MAP M-step: a covariance is not positive definite; the prior's niw[...].scale "
                             "must be positive definite (or the data must fill every block)")
        return L

    def duration_map(self, counts: Tensor):
        """NIG-MAP duration mean and std (..., K) from expected segment counts (..., K, Dmax)."""
        dbar, std, n = duration_moments(counts, 0.0)
        S = n * std * std
        m0, kappa, a, b = self.dur_loc, self.dur_kappa, self.dur_shape, self.dur_rate
        tot = kappa + n
        safe = tot.clamp_min(torch.finfo(counts.dtype).tiny)
        mu = torch.where(tot > 0, (kappa * m0 + n * dbar) / safe, m0.expand_as(dbar))
        var = (2 * b + S + kappa * n / safe * (dbar - m0) ** 2) / (n + 2 * a + 3)
        return mu, var.sqrt()

    def map_update(self, stats: Stats, prev: Params) -> Params:
        """The MAP M-step: every parameter at the mode of its conjugate posterior given ``stats``."""
        if stats.durations is None:
            raise ValueError("the MAP M-step needs HSMM statistics (stats.durations is None)")
        means, cov = self.emission_map(stats.weight, stats.mean, stats.cov)
        L = self.emission_scale_tril(cov)
        log_init = _dirichlet_map(stats.init, self.init_concentration, self.init_mask)
        log_trans = _dirichlet_map(stats.trans, self.trans_concentration, self.trans_mask)
        dmean, dstd = self.duration_map(stats.durations)
        # the end event (if any): its ML update, i.e. the mode under a flat Beta(1, 1) prior
        return Params(log_init, log_trans, dmean, dstd, means, L, end_m_step(stats, prev))

    # ------------------------------------------------------------------ density

    def log_prob(self, params: Params, block_weights: Optional[Mapping[str, Tensor]] = None) -> Tensor:
        """log p(θ) of (batched) parameters, shape (...,) for leading dimensions of ``params``.

        ``block_weights``: optional dict block → weight (a float or a (...,) tensor) multiplying
        that block's emission (NIW) log-prior: the objective of MAP-EM with E-step emission
        weights (:func:`torchhsmm.em.run_em`).
        """
        if not self.proper:
            raise ValueError("log_prob needs a proper prior (kappa > 0, df > d - 1, positive definite scale, "
                             "dur_kappa, dur_shape, dur_rate > 0); this one is improper, e.g. eq. 19's equivalent")
        total = _dirichlet_log_prob(params.log_init.exp(), self.init_concentration, self.init_mask)
        total = total + _dirichlet_log_prob(params.log_trans.exp(), self.trans_concentration, self.trans_mask).sum(-1)
        var = params.dur_std ** 2
        m0, kappa, a, b = self.dur_loc, self.dur_kappa, self.dur_shape, self.dur_rate
        lp_mu = -0.5 * math.log(2 * math.pi) + 0.5 * torch.log(kappa / var) - 0.5 * kappa * (params.dur_mean - m0) ** 2 / var
        lp_var = a * torch.log(b) - torch.lgamma(a) - (a + 1) * torch.log(var) - b / var
        total = total + (lp_mu + lp_var).sum(-1)
        cov = params.scale_tril @ params.scale_tril.transpose(-1, -2)
        for name, dims in self.blocks.items():
            m0, kappa, df, psi = self.niw[name]
            d = len(dims)
            idx = torch.tensor(dims)
            if dims == list(range(self.n_dims)):
                Lg = params.scale_tril
            else:
                Lg = torch.linalg.cholesky(cov[..., idx[:, None], idx[None, :]])
            mu = params.means[..., idx]
            lp = (inverse_wishart_log_prob(Lg, psi, df) - 0.5 * d * math.log(2 * math.pi)
                  + 0.5 * d * torch.log(kappa) - 0.5 * _logdet(Lg) - 0.5 * kappa * _mvn_quad(Lg, mu - m0))
            if block_weights is not None:
                lp = lp * torch.as_tensor(block_weights[name], dtype=lp.dtype).unsqueeze(-1)
            total = total + lp.sum(-1)
        return total

    def __repr__(self) -> str:
        return f"HSMMPrior(n_states={self.n_states}, n_dims={self.n_dims}, blocks={list(self.blocks)})"


# ---------------------------------------------------------------------- constructors


def _observations(model, demos):
    """A list of observation tensors; a ``Demos`` goes through ``model.demo_observations``."""
    if hasattr(demos, "n_demos"):
        if not hasattr(model, "demo_observations"):
            raise TypeError("demos is a Demos; pass a SensorimotorHSMM (or a list of observation tensors)")
        return model.demo_observations(demos)
    return demos


def _shared_priors(hsmm, demos_lengths: Tensor, init_mask, trans_mask, dtype) -> dict:
    K = hsmm.n_states
    m0 = float(demos_lengths.to(dtype).mean()) / K
    return dict(
        init_concentration=torch.full((K,), 1.0 + 1.0 / K, dtype=dtype),
        trans_concentration=torch.full((K, K), 1.0 + 1.0 / max(K - 1, 1), dtype=dtype),
        dur_loc=torch.full((K,), m0, dtype=dtype), dur_kappa=torch.full((K,), 0.01, dtype=dtype),
        dur_shape=torch.full((K,), 1.0, dtype=dtype), dur_rate=torch.full((K,), 2.5, dtype=dtype),
        init_mask=init_mask, trans_mask=trans_mask)


def weak_prior(model, demos, init_mask: Optional[Tensor] = None, trans_mask: Optional[Tensor] = None) -> HSMMPrior:
    """A weakly informative prior at the data's scale: what to reach for first.

    ``model`` an :class:`~torchhsmm.HSMM` or ``SensorimotorHSMM``; ``demos`` the training demos
    (list of (T_n, n) tensors, or a ``Demos`` for a SensorimotorHSMM). With K states and the pooled
    per-dimension data variances v (block g of dimension d):

    * NIW: m₀ = data mean, κ₀ = 0.01, ν₀ = d + 2, Ψ₀ = (ν₀ + d + 2) · diag(v) / K^{2/d}, so a state
      without data gets the covariance of one K-th of the data's volume (diag(v) / K^{2/d}) as its
      mode, and a state with N points is pulled towards it with the weight of ν₀ + d + 2 = 2d + 4
      points: ``Σ = (S + Ψ₀)/(N + 2d + 4)``. (Fraley & Raftery's mclust default, Ψ₀ = diag(v) / K^{2/d},
      is 2d + 4 times weaker; on the dressing demos it let the sensory block over-fit, the
      failure of the paper's Fig. 10, see ``experiments.priors``.)
    * Dirichlet: α = 1 + 1/K on the initial distribution and 1 + 1/(K−1) on every allowed
      off-diagonal transition: one pseudo-count per row spread over the row, so a switch the demos
      never show keeps a small probability instead of an exact zero.
    * durations (steps): m₀ = mean demo length / K, κ₀ = 0.01, a₀ = 1, b₀ = 2.5, whose mode for
      an unvisited state is σ_d = 1 step (the default ``min_duration_std``) and which acts as a
      soft floor for visited ones.
    """
    hsmm = model
    ys = hsmm._check_demos(_observations(model, demos))
    X = torch.cat(ys, 0)
    dtype, K = hsmm.means.dtype, hsmm.n_states
    lengths = torch.tensor([y.shape[0] for y in ys])
    blocks = model_blocks(hsmm)
    niw = {}
    for name, dims in blocks.items():
        d = len(dims)
        x = X[:, dims]
        v = x.var(0, unbiased=False).clamp_min(torch.finfo(dtype).eps * (1.0 + x.abs().max().item()) ** 2)
        df = float(d + 2)
        niw[name] = NIW(x.mean(0), torch.tensor(0.01, dtype=dtype), torch.tensor(df, dtype=dtype),
                        torch.diag(v) * (df + d + 2) / K ** (2.0 / d))
    return HSMMPrior(K, hsmm.n_dims, blocks, niw, dtype=dtype, **_shared_priors(hsmm, lengths, init_mask, trans_mask, dtype))


def prior_from_sigmas(model, demos, sigmas, init_mask: Optional[Tensor] = None,
                      trans_mask: Optional[Tensor] = None) -> HSMMPrior:
    """A proper, fixed prior of about the strength of eq. (19) with the paper's σ's.

    ``sigmas``: one σ (data units: metres for positions σ_P, m/s for velocities σ_v, the sensory
    unit for σ_S) or a dict group → σ, as ``reg`` of :meth:`HSMM.fit`. With N̄ = M/K points per
    state (M points in all) and block g of dimension d:

        ν₀ = d + 2,   κ₀ = 0.01,   m₀ = data mean,   Ψ₀ = (N̄ + ν₀ + d + 2) · diag(σ²),

    so a state with N̄ points gets ``Σ = N̄/(N̄ + 2d + 4) · S/N̄ + σ² I``: eq. (19) up to the factor
    N̄/(N̄ + 2d + 4) on the data term, with a fixed Ψ₀ instead of eq. 19's N_k-dependent one.
    Dirichlet and duration priors as :func:`weak_prior`.
    """
    hsmm = model
    ys = hsmm._check_demos(_observations(model, demos))
    X = torch.cat(ys, 0)
    dtype, K = hsmm.means.dtype, hsmm.n_states
    var = hsmm._reg_variance(sigmas)  # checks the groups and values, σ² per dimension
    if (var <= 0).any():
        raise ValueError(f"sigmas must be > 0 for every dimension (a proper prior); got σ² = {var.tolist()}")
    n_bar = X.shape[0] / K
    lengths = torch.tensor([y.shape[0] for y in ys])
    blocks = model_blocks(hsmm)
    niw = {}
    for name, dims in blocks.items():
        d = len(dims)
        df = float(d + 2)
        niw[name] = NIW(X[:, dims].mean(0), torch.tensor(0.01, dtype=dtype), torch.tensor(df, dtype=dtype),
                        torch.diag(var[dims]) * (n_bar + df + d + 2))
    return HSMMPrior(K, hsmm.n_dims, blocks, niw, dtype=dtype, **_shared_priors(hsmm, lengths, init_mask, trans_mask, dtype))


def tikhonov_prior(model, reg_var: Tensor, Nk: Tensor) -> HSMMPrior:
    """The improper, N_k-dependent NIW prior whose MAP update is eq. (19) (see the module docstring).

    ``reg_var`` (n,) σ_g² per dimension; ``Nk`` (K,) the current E-step's state weights. Only the
    emission part matters; the other factors are flat (α = 1, κ₀ = a₀ = b₀ = 0).
    """
    hsmm = model
    K, dtype = hsmm.n_states, hsmm.means.dtype
    blocks = model_blocks(hsmm)
    niw = {}
    for name, dims in blocks.items():
        d = len(dims)
        niw[name] = NIW(torch.zeros(d, dtype=dtype), torch.tensor(0.0, dtype=dtype),
                        torch.tensor(-(d + 2.0), dtype=dtype), Nk[:, None, None] * torch.diag(reg_var[dims]))
    z = torch.zeros(K, dtype=dtype)
    return HSMMPrior(K, hsmm.n_dims, blocks, niw, torch.ones(K, dtype=dtype), torch.ones(K, K, dtype=dtype),
                     z, z, z, z, dtype=dtype)
