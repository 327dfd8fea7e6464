"""The HSMM as a Pyro model: a full posterior over its parameters (SVI and NUTS).

* :class:`HSMMDistribution`: a Pyro ``TorchDistribution`` over sequences whose ``log_prob`` is the
  differentiable marginal log-likelihood :func:`torchhsmm.messages.log_likelihood` (its backward
  is one forward-backward), equal to :meth:`HSMM.log_prob`.
* :class:`BayesianHSMM`: the generative model with the priors of :class:`HSMMPrior` written as
  Pyro distributions, SVI with an automatic guide started from the MAP-EM solution, NUTS for small
  models, and the posterior samples as :class:`~torchhsmm.em.Params` with a leading sample
  dimension (the layout of ``FitResult.params``), on which ``messages.forward_backward`` and
  friends run unchanged.

Priors as Pyro sites (per state k, block g of dimension d, NIW hyperparameters m₀, κ₀, ν₀, Ψ₀):
the variances ``var_g ~ InverseGamma((ν₀ − d + 1)/2, diag(Ψ₀)/2)`` (the NIW's marginal of each
diagonal entry), the correlations ``corr_g ~ LKJCholesky(d, η = max(1, (ν₀ − d + 1)/2))`` (the
correlation law of a Wishart with ν₀ degrees of freedom), ``Σ_g = diag(√var) C Cᵀ diag(√var)``
and ``mean_g | Σ_g ~ N(m₀, Σ_g / κ₀)``; ``init`` and each transition row ``trans_k`` are Dirichlet
over the allowed entries only (scattered off the diagonal, structural zeros exact); durations
``dur_var ~ InverseGamma(a₀, b₀)``, ``dur_mean | dur_var ~ N(m₀, dur_var / κ₀)``. The emission
part is therefore the issue's "scale × LKJ" form, close to but not identical with the NIW of
MAP-EM (whose mode is the MAP-EM update).

Label switching: the posterior is invariant under permutations of the states. Inference starts at
the MAP-EM solution, and :func:`relabel` maps every sample to it by the permutation that
minimises the summed squared distance of the state means (Hungarian matching), so per-state
summaries (e.g. the spread of a state's duration) are meaningful.
"""

from __future__ import annotations

import math
from typing import Dict, Iterable, NamedTuple, Optional, Sequence

import pyro
import pyro.distributions as dist
import torch
from pyro.distributions import constraints
from pyro.distributions.torch_distribution import TorchDistribution
from torch import Tensor

from .. import messages
from ..duration import gaussian_log_durations
from ..em import Params
from ..gaussian import mvn_log_prob
from ..sampling import sample
from .prior import HSMMPrior

__all__ = ["HSMMDistribution", "BayesianHSMM", "relabel", "LATENT", "as_models", "posterior_state_marginals",
           "posterior_predictive"]

LATENT = ("init", "trans", "durations", "covariances", "means")


class HSMMDistribution(TorchDistribution):
    """Distribution of (T, n) observation sequences under an explicit-duration HSMM.

    ``HSMMDistribution(model)`` for an :class:`~torchhsmm.HSMM`, or
    ``HSMMDistribution(params, max_duration=D)`` for :class:`~torchhsmm.em.Params` (any leading
    batch dimensions, e.g. posterior samples). ``lengths`` (...,) marks padded sequences;
    ``censored`` as :meth:`HSMM.log_prob`. ``duration`` T sets ``event_shape = (T, n)`` for
    sampling; ``log_prob`` accepts any T.

    batch_shape: the parameters' leading dimensions broadcast with ``lengths``' shape.
    """

    arg_constraints: Dict = {}
    support = constraints.independent(constraints.real, 2)
    has_rsample = False

    def __init__(self, model_or_params, max_duration: Optional[int] = None, lengths: Optional[Tensor] = None,
                 censored: bool = True, duration: Optional[int] = None, validate_args=None):
        if isinstance(model_or_params, Params):
            if max_duration is None:
                raise ValueError("max_duration is required when HSMMDistribution is built from Params")
            self.params = model_or_params
            self.max_duration = int(max_duration)
        elif hasattr(model_or_params, "params") and hasattr(model_or_params, "max_duration"):
            self.params = model_or_params.params()
            self.max_duration = model_or_params.max_duration if max_duration is None else int(max_duration)
        else:
            raise TypeError(f"HSMMDistribution takes an HSMM or Params; got {type(model_or_params).__name__}")
        p = self.params
        if p.means.ndim < 2 or p.scale_tril.shape[-3:] != (*p.means.shape[-2:], p.means.shape[-1]):
            raise ValueError(f"params.means (..., K, n) and params.scale_tril (..., K, n, n) disagree: "
                             f"{tuple(p.means.shape)} and {tuple(p.scale_tril.shape)}")
        self.lengths = lengths
        self.censored = censored
        self.duration = duration
        self.n_states, self.n_dims = p.means.shape[-2:]
        batch = p.log_init.shape[:-1]
        if lengths is not None:
            batch = torch.broadcast_shapes(batch, lengths.shape)
        T = 1 if duration is None else int(duration)
        super().__init__(batch_shape=batch, event_shape=torch.Size([T, self.n_dims]), validate_args=validate_args)

    def _validate_sample(self, value: Tensor) -> None:
        if not isinstance(value, Tensor) or value.ndim < 2 or value.shape[-1] != self.n_dims:
            raise ValueError(f"value has shape {tuple(getattr(value, 'shape', ()))}; expected (..., T, {self.n_dims})")

    def log_duration(self) -> Tensor:
        return gaussian_log_durations(self.params.dur_mean, self.params.dur_std, self.max_duration)

    def log_emissions(self, value: Tensor) -> Tensor:
        """(..., T, K) emission log-densities, broadcasting the parameters' batch dimensions."""
        p = self.params
        return mvn_log_prob(value.unsqueeze(-2), p.means.unsqueeze(-3), p.scale_tril.unsqueeze(-4))

    def log_prob(self, value: Tensor) -> Tensor:
        if self._validate_args:
            self._validate_sample(value)
        p = self.params
        log_emit = self.log_emissions(value.to(p.means.dtype))
        batch = log_emit.shape[:-2]
        lengths = None if self.lengths is None else self.lengths.expand(batch)
        return messages.log_likelihood(p.log_init, p.log_trans, self.log_duration(), log_emit, lengths=lengths,
                                       censored=self.censored, log_end=p.log_end)

    @torch.no_grad()
    def sample(self, sample_shape=torch.Size()) -> Tensor:
        if self.duration is None:
            raise ValueError("sample needs duration (the number of steps T); build with duration=T")
        shape = torch.Size(sample_shape) + self.batch_shape
        p = _expand_params(self.params, self.batch_shape)
        flat = Params(*(None if t is None else t.reshape(-1, *t.shape[len(self.batch_shape):]) for t in p))
        n_batch = flat.log_init.shape[0]
        n_draw = int(torch.Size(sample_shape).numel())
        out = torch.empty(n_draw, n_batch, self.duration, self.n_dims, dtype=p.means.dtype)
        for b in range(n_batch):
            out[:, b] = sample(flat.index(b), self.max_duration, self.duration, n=n_draw).x
        return out.reshape(*shape, self.duration, self.n_dims)

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        p = _expand_params(self.params, batch_shape)
        lengths = None if self.lengths is None else self.lengths.expand(batch_shape)
        return HSMMDistribution(p, self.max_duration, lengths, self.censored, self.duration, validate_args=False)


def _expand_params(p: Params, batch_shape) -> Params:
    """Every field of ``p`` expanded to ``batch_shape`` (an absent end event stays None)."""
    return Params(*(None if t is None else t.expand(*batch_shape, *t.shape[t.ndim - base:])
                    for t, base in zip(p, (1, 2, 1, 1, 2, 3, 1))))


def _contiguous(dims: Sequence[int]) -> bool:
    return list(dims) == list(range(dims[0], dims[0] + len(dims)))


def _allowed(mask_row: Tensor) -> Tensor:
    return mask_row.nonzero().flatten()


class BayesianHSMM:
    """Pyro model of an HSMM's parameters given demos, with the priors of ``prior``.

    Args:
        model: the :class:`~torchhsmm.HSMM` (or SensorimotorHSMM) whose structure (K, n, Dmax,
            covariance blocks) it shares; its current parameters fix every part not in ``latent``
            and are the usual starting point (the MAP-EM fit).
        prior: an :class:`HSMMPrior` of that model.
        latent: which parts are random, a subset of :data:`LATENT`
            ("init", "trans", "durations", "covariances", "means").
        censored: as :meth:`HSMM.fit`.
    """

    def __init__(self, model, prior: HSMMPrior, latent: Iterable[str] = LATENT, censored: bool = True):
        self.hsmm = model
        if not isinstance(prior, HSMMPrior):
            raise TypeError(f"prior must be an HSMMPrior; got {type(prior).__name__}")
        prior.check(self.hsmm)
        if not prior.proper:
            raise ValueError("prior must be proper for the Pyro model; see HSMMPrior.proper")
        latent = tuple(latent)
        bad = [x for x in latent if x not in LATENT]
        if bad:
            raise ValueError(f"latent must be a subset of {LATENT}; got {bad}")
        self.prior, self.latent, self.censored = prior, set(latent), censored
        self.fixed = Params(*(None if t is None else t.detach().clone() for t in self.hsmm.params()))
        self.K, self.n, self.D = self.hsmm.n_states, self.hsmm.n_dims, self.hsmm.max_duration

    # ------------------------------------------------------------------ the generative model

    def _block_hyper(self, name):
        m0, kappa, df, psi = self.prior.niw[name]
        d = len(self.prior.blocks[name])
        K = self.K
        return (m0.expand(K, d), kappa.expand(K), df.expand(K), torch.diagonal(psi.expand(K, d, d), dim1=-2, dim2=-1))

    def _fixed_block_tril(self, dims):
        idx = torch.tensor(dims)
        cov = self.fixed.scale_tril @ self.fixed.scale_tril.mT
        return torch.linalg.cholesky(cov[:, idx[:, None], idx[None, :]])

    def model(self, x: Tensor, lengths: Optional[Tensor] = None) -> Params:
        """The Pyro model; x (N, T, n) padded demos, lengths (N,). Returns the sampled Params."""
        params = self.sample_params()
        d_obs = HSMMDistribution(params, self.D, lengths=lengths, censored=self.censored, duration=x.shape[-2])
        with pyro.plate("demos", x.shape[0], dim=-1):
            pyro.sample("obs", d_obs, obs=x)
        return params

    def sample_params(self) -> Params:
        """The prior part of the model: every latent site, assembled into Params."""
        pr, K, dtype = self.prior, self.K, self.fixed.means.dtype
        fx = self.fixed
        if "init" in self.latent:
            idx = _allowed(pr.init_mask)
            p = pyro.sample("init", dist.Dirichlet(pr.init_concentration[idx]))
            log_init = torch.full((*p.shape[:-1], K), float("-inf"), dtype=dtype)
            log_init[..., idx] = p.log()
        else:
            log_init = fx.log_init
        if "trans" in self.latent:
            log_trans = torch.full((K, K), float("-inf"), dtype=dtype)
            for k in range(K):
                idx = _allowed(pr.trans_mask[k])
                if len(idx) >= 2:
                    row = pyro.sample(f"trans_{k}", dist.Dirichlet(pr.trans_concentration[k, idx]))
                    log_trans = log_trans.expand(*row.shape[:-1], K, K).clone()
                    log_trans[..., k, idx] = row.log()
                elif len(idx) == 1:
                    log_trans[..., k, idx] = 0.0
        else:
            log_trans = fx.log_trans
        if "durations" in self.latent:
            var = pyro.sample("dur_var", dist.InverseGamma(pr.dur_shape, pr.dur_rate).to_event(1))
            dmean = pyro.sample("dur_mean", dist.Normal(pr.dur_loc, (var / pr.dur_kappa).sqrt()).to_event(1))
            dstd = var.sqrt()
        else:
            dmean, dstd = fx.dur_mean, fx.dur_std
        means_parts, tril_parts = {}, {}
        for name, dims in pr.blocks.items():
            d = len(dims)
            m0, kappa, df, psi_diag = self._block_hyper(name)
            if "covariances" in self.latent:
                shape = (0.5 * (df - d + 1)).unsqueeze(-1).expand(K, d)
                var = pyro.sample(f"var_{name}", dist.InverseGamma(shape, 0.5 * psi_diag).to_event(2))
                if d > 1:
                    eta = torch.clamp(0.5 * (df - d + 1), min=1.0)
                    corr = pyro.sample(f"corr_{name}", dist.LKJCholesky(d, eta).to_event(1))
                    L = var.sqrt().unsqueeze(-1) * corr
                else:
                    L = var.sqrt().unsqueeze(-1)
            else:
                L = self._fixed_block_tril(dims)
            if "means" in self.latent:
                mu = pyro.sample(f"mean_{name}", dist.MultivariateNormal(
                    m0, scale_tril=L / kappa.sqrt()[..., None, None]).to_event(1))
            else:
                mu = fx.means[:, dims]
            means_parts[name], tril_parts[name] = mu, L
        return self._assemble(log_init, log_trans, dmean, dstd, means_parts, tril_parts)

    def _assemble(self, log_init, log_trans, dmean, dstd, means_parts, tril_parts) -> Params:
        pr = self.prior
        batch = torch.broadcast_shapes(*(t.shape[:-3] for t in tril_parts.values()),
                                       *(t.shape[:-2] for t in means_parts.values()),
                                       log_init.shape[:-1], log_trans.shape[:-2], dmean.shape[:-1])
        K, n = self.K, self.n
        dtype = self.fixed.means.dtype
        means = torch.zeros(*batch, K, n, dtype=dtype)
        tril = torch.zeros(*batch, K, n, n, dtype=dtype)
        contiguous = all(_contiguous(d) for d in pr.blocks.values())
        for name, dims in pr.blocks.items():
            idx = torch.tensor(dims)
            means[..., idx] = means_parts[name]
            L = tril_parts[name]
            tril[..., idx[:, None], idx[None, :]] = L if contiguous else L @ L.mT
        if not contiguous:
            tril = torch.linalg.cholesky(tril)
        # the model's end event (if any) is not a latent site: it stays at its fitted value
        log_end = None if self.fixed.log_end is None else self.fixed.log_end.expand(*batch, K)
        return Params(log_init.expand(*batch, K), log_trans.expand(*batch, K, K), dmean.expand(*batch, K),
                      dstd.expand(*batch, K), means, tril, log_end)

    # ------------------------------------------------------------------ sites <-> parameters

    def sites_from_params(self, params: Params) -> Dict[str, Tensor]:
        """The latent site values of one set of parameters (for ``init_to_value``)."""
        pr, out = self.prior, {}
        if "init" in self.latent:
            p = params.log_init.exp()[_allowed(pr.init_mask)]
            out["init"] = p / p.sum()
        if "trans" in self.latent:
            for k in range(self.K):
                idx = _allowed(pr.trans_mask[k])
                if len(idx) >= 2:
                    row = params.log_trans[k, idx].exp().clamp_min(1e-12)
                    out[f"trans_{k}"] = row / row.sum()
        if "durations" in self.latent:
            out["dur_var"] = params.dur_std ** 2
            out["dur_mean"] = params.dur_mean.clone()
        cov = params.scale_tril @ params.scale_tril.mT
        for name, dims in pr.blocks.items():
            idx = torch.tensor(dims)
            C = cov[:, idx[:, None], idx[None, :]]
            var = torch.diagonal(C, dim1=-2, dim2=-1)
            if "covariances" in self.latent:
                out[f"var_{name}"] = var.clone()
                if len(dims) > 1:
                    s = var.sqrt()
                    out[f"corr_{name}"] = torch.linalg.cholesky(C / (s.unsqueeze(-1) * s.unsqueeze(-2)))
            if "means" in self.latent:
                out[f"mean_{name}"] = params.means[:, idx].clone()
        return out

    def params_from_sites(self, sites: Dict[str, Tensor]) -> Params:
        """Params with the sites' leading sample dimensions (S, ...) from a dict of site values."""
        with pyro.poutine.block():
            return pyro.poutine.condition(self.sample_params, data=sites)()

    # ------------------------------------------------------------------ inference

    @staticmethod
    def _pad(demos):
        lengths = torch.tensor([d.shape[0] for d in demos])
        x = torch.nn.utils.rnn.pad_sequence(list(demos), batch_first=True)
        return x, lengths

    def svi(self, demos, num_steps: int = 300, lr: float = 0.01, rank: Optional[int] = None,
            start: Optional[Params] = None, init_scale: float = 0.01, num_particles: int = 1,
            verbose: bool = False):
        """SVI with an ``AutoLowRankMultivariateNormal`` guide started at ``start`` (default: the
        model's current, e.g. MAP-EM, parameters). Returns (guide, losses)."""
        from pyro.infer import SVI, Trace_ELBO
        from pyro.infer.autoguide import AutoLowRankMultivariateNormal, init_to_value
        from tqdm.auto import tqdm

        x, lengths = self._pad(demos)
        start = self.fixed if start is None else start
        pyro.clear_param_store()
        guide = AutoLowRankMultivariateNormal(self.model, init_loc_fn=init_to_value(values=self.sites_from_params(start)),
                                              init_scale=init_scale, rank=rank)
        svi = SVI(self.model, guide, pyro.optim.Adam({"lr": lr}), Trace_ELBO(num_particles=num_particles))
        losses = []
        for _ in tqdm(range(num_steps), desc="SVI", disable=not verbose, leave=False):
            losses.append(svi.step(x, lengths))
        return guide, losses

    def guide_samples(self, guide, num_samples: int, demos) -> Params:
        """Posterior samples of the parameters from an SVI guide, leading dimension S."""
        x, lengths = self._pad(demos)
        with torch.no_grad():
            draws = [guide(x, lengths) for _ in range(num_samples)]
            sites = {k: torch.stack([d[k] for d in draws]) for k in draws[0]}
            return self.params_from_sites(sites)

    def nuts(self, demos, num_samples: int = 200, warmup_steps: int = 200, start: Optional[Params] = None,
             max_tree_depth: int = 6, verbose: bool = False):
        """NUTS from ``start`` (default: the model's parameters). Returns (Params samples (S, ...), MCMC)."""
        from pyro.infer import MCMC, NUTS
        from pyro.infer.autoguide import init_to_value

        x, lengths = self._pad(demos)
        start = self.fixed if start is None else start
        kernel = NUTS(self.model, init_strategy=init_to_value(values=self.sites_from_params(start)),
                      max_tree_depth=max_tree_depth)
        mcmc = MCMC(kernel, num_samples=num_samples, warmup_steps=warmup_steps, disable_progbar=not verbose)
        mcmc.run(x, lengths)
        with torch.no_grad():
            return self.params_from_sites(mcmc.get_samples()), mcmc


def relabel(samples: Params, reference: Params) -> Params:
    """Permute the states of every sample (leading dimension S) to match ``reference`` (one model).

    The permutation minimises Σ_k ‖μ_sample[π(k)] − μ_ref[k]‖² (Hungarian matching, scipy).
    """
    from scipy.optimize import linear_sum_assignment

    S = samples.means.shape[0]
    perms = []
    for s in range(S):
        cost = torch.cdist(reference.means, samples.means[s]).pow(2)
        _, col = linear_sum_assignment(cost.detach().cpu().numpy())
        perms.append(torch.as_tensor(col))
    P = torch.stack(perms)  # (S, K): new state k is old state P[s, k]
    ar = torch.arange(S)[:, None]
    return Params(samples.log_init[ar, P], samples.log_trans[ar[:, :, None], P[:, :, None], P[:, None, :]],
                  samples.dur_mean[ar, P], samples.dur_std[ar, P], samples.means[ar, P], samples.scale_tril[ar, P],
                  None if samples.log_end is None else samples.log_end[ar, P])


def as_models(model, samples: Params) -> list:
    """One copy of ``model`` (HSMM or SensorimotorHSMM) per posterior sample, for the single-model
    consumers (the online :class:`~torchhsmm.online.Filter`, the policy)."""
    import copy

    out = []
    for s in range(samples.means.shape[0]):
        m = copy.deepcopy(model)
        m.set_params(samples.index(s))
        out.append(m)
    return out


def posterior_state_marginals(samples: Params, max_duration: int, x: Tensor, censored: bool = True) -> Tensor:
    """p(z_t = k | x) averaged over posterior samples: x (T, n) → (T, K); one batched forward-backward."""
    d = HSMMDistribution(samples, max_duration, censored=censored)
    post = messages.forward_backward(samples.log_init, samples.log_trans, d.log_duration(), d.log_emissions(x),
                                     censored=censored, log_end=samples.log_end)
    return post.state_marginals.mean(0)


def posterior_predictive(samples: Params, max_duration: int, T: int) -> Tensor:
    """One sequence of T steps per posterior sample: (S, T, n) draws of the posterior predictive."""
    return HSMMDistribution(samples, max_duration, duration=T).sample()
