"""The explicit-duration hidden semi-Markov model as an ``nn.Module`` (paper sec. 2.1-2.2).

Parameters live in buffers, so ``.to()``, ``state_dict()`` and ``load_state_dict()`` work and
round-trip exactly. Inference methods never write attributes; only :meth:`HSMM.fit` changes the
model.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Dict, List, Mapping, Optional, Sequence

import torch
from torch import Tensor, nn

from . import messages, sampling
from .duration import censored_only, gaussian_log_durations, warn_if_outside_support
from .em import DEFAULT_REG, Anneal, EMConfig, EmissionWeights, FitResult, Params, fresh_seed, emission_weight_schedule, pack_demos, params_from_labels, run_em
from .gaussian import emission_log_prob, marginal, masked_emission_log_prob
from .init import INIT_METHODS, initial_labels
from ._checks import warn_at_caller
from .selection import SELECT_METHODS, demo_folds, heldout_log_likelihood

__all__ = ["HSMM"]

PROCEDURES = ("hsmm", "hmm-then-count")
MISSING = ("error", "marginalise")  # what log_emissions / log_prob / posterior / viterbi do with NaN entries


def _check_groups(groups, n_dims: int) -> Dict[str, List[int]]:
    if groups is None:
        return {}
    if not isinstance(groups, Mapping):
        raise TypeError(f"groups must be a dict name -> list of dimension indices; got {type(groups).__name__}")
    seen: Dict[int, str] = {}
    out = {}
    for name, dims in groups.items():
        dims = [int(d) for d in dims]
        if not dims:
            raise ValueError(f"groups[{name!r}] is empty; expected at least one dimension index")
        for d in dims:
            if not 0 <= d < n_dims:
                raise ValueError(f"groups[{name!r}] contains dimension {d}; expected indices in 0..{n_dims - 1}")
            if d in seen:
                raise ValueError(f"groups[{name!r}] and groups[{seen[d]!r}] overlap in dimension {d}")
            seen[d] = name
        out[str(name)] = dims
    missing = [d for d in range(n_dims) if d not in seen]
    if missing:
        raise ValueError(f"groups must cover every dimension 0..{n_dims - 1}; dimensions {missing} are in no group")
    return out


def _dtype(name) -> torch.dtype:
    """A floating torch dtype from its name in a config ("float64", "float32", ...)."""
    dtype = getattr(torch, name, None) if isinstance(name, str) else None
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"config['dtype'] must name a floating torch dtype such as 'float64'; got {name!r}")
    return dtype


class HSMM(nn.Module):
    """Hidden semi-Markov model with Gaussian durations and Gaussian emissions.

    Args:
        n_states: K, number of states (sensorimotor primitives).
        n_dims: dimension of an observation.
        max_duration: Dmax; durations live on 1..Dmax, fixed for the model's life so that online
            and offline computations agree. Choose it ≥ the longest expected segment (μ + 4σ).
        groups: optional dict name → dimension indices partitioning 0..n_dims-1 (e.g. one group
            per frame and one for the sensory data, eq. 1). Used for block-diagonal covariances
            and per-group regularisation.
        covariance: "block" (one block per group, eq. 1; the default when groups are given) or
            "full".
        dtype: parameter dtype (float64 by default).

    Buffers: log_init (K), log_trans (K, K) (from, to) with a -inf diagonal, dur_mean (K),
    dur_std (K) in steps, means (K, n), scale_tril (K, n, n); has_end () bool and log_end (K):
    whether the model has an end event and its log end probabilities (:mod:`torchhsmm.em`; a
    new model has none, :meth:`fit` learns one unless ``end=False``).
    """

    def __init__(self, n_states: int, n_dims: int, max_duration: int, groups=None, covariance: Optional[str] = None,
                 dtype=torch.float64):
        super().__init__()
        for name, value in (("n_states", n_states), ("n_dims", n_dims), ("max_duration", max_duration)):
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"{name} must be an int; got {type(value).__name__}")
            if value < 1:
                raise ValueError(f"{name} must be >= 1; got {value}")
        self.n_states = n_states
        self.n_dims = n_dims
        self.max_duration = max_duration
        self.groups = _check_groups(groups, n_dims)
        if covariance is None:
            covariance = "block" if self.groups else "full"
        if covariance not in ("block", "full"):
            raise ValueError(f"covariance must be 'block' or 'full'; got {covariance!r}")
        if covariance == "block" and not self.groups:
            raise ValueError("covariance='block' needs groups (dimension blocks); got groups=None")
        self.covariance = covariance
        self.censored_only_states: List[int] = []  # set by fit (see there)
        K, n = n_states, n_dims
        eye = torch.eye(K, dtype=torch.bool)
        log_trans = torch.full((K, K), -math.log(K - 1) if K > 1 else 0.0, dtype=dtype).masked_fill(eye, float("-inf"))
        self.register_buffer("log_init", torch.full((K,), -math.log(K), dtype=dtype))
        self.register_buffer("log_trans", log_trans)
        self.register_buffer("dur_mean", torch.full((K,), max(1.0, max_duration / 4), dtype=dtype))
        self.register_buffer("dur_std", torch.full((K,), max(1.0, max_duration / 8), dtype=dtype))
        self.register_buffer("means", torch.zeros(K, n, dtype=dtype))
        self.register_buffer("scale_tril", torch.eye(n, dtype=dtype).expand(K, n, n).clone())
        self.register_buffer("has_end", torch.tensor(False))
        self.register_buffer("log_end", torch.full((K,), float("-inf"), dtype=dtype))

    def extra_repr(self) -> str:
        """What ``print(model)`` shows: the structure and whether it has an end event."""
        return (f"K={self.n_states}, n_dims={self.n_dims}, Dmax={self.max_duration}, covariance={self.covariance!r}, "
                f"end={bool(self.has_end)}")

    # ------------------------------------------------------------------ configuration

    def config(self) -> dict:
        """What rebuilds this model's structure, as JSON-able values (:meth:`from_config`).

        The constructor arguments (``dtype`` by name), ``groups``, the covariance layout and the
        ``censored_only_states`` found by :meth:`fit`; the parameters are the buffers
        (``state_dict()``). ``HSMM.from_config(m.config())`` + ``load_state_dict(m.state_dict())``
        gives back the model exactly (:class:`torchhsmm.skill.Skill` saves it so).
        """
        return {"n_states": self.n_states, "n_dims": self.n_dims, "max_duration": self.max_duration,
                "groups": {name: list(dims) for name, dims in self.groups.items()} or None,
                "covariance": self.covariance, "dtype": str(self.means.dtype).removeprefix("torch."),
                "censored_only_states": list(self.censored_only_states)}

    @classmethod
    def from_config(cls, config: Mapping) -> "HSMM":
        """A model with the structure of :meth:`config` (parameters at their initial values); a
        subclass's :meth:`config` holds its own constructor arguments, so this serves it too."""
        config = dict(config)
        censored = config.pop("censored_only_states", [])
        config["dtype"] = _dtype(config.get("dtype", "float64"))
        try:
            model = cls(**config)
        except TypeError as err:
            raise ValueError(f"config does not describe the model {cls.__name__} ({err}); got keys {sorted(config)}") from None
        model.censored_only_states = [int(k) for k in censored]
        return model

    # ------------------------------------------------------------------ parameters

    def params(self) -> Params:
        return Params(self.log_init, self.log_trans, self.dur_mean, self.dur_std, self.means, self.scale_tril,
                      self.end_log_prob)

    @property
    def end_log_prob(self) -> Optional[Tensor]:
        """(K,) log end probabilities, or None for a model without an end event."""
        return self.log_end if bool(self.has_end) else None

    def set_params(self, params: Params) -> None:
        """Copy a (single-restart) :class:`Params` into the buffers (``log_end=None``: no end event)."""
        params = Params(*params)
        for name, value in zip(Params._fields, params):
            if name == "log_end":
                self.has_end.fill_(value is not None)
                if value is None:
                    self.log_end.fill_(float("-inf"))
                    continue
            buf = getattr(self, name)
            if value.shape != buf.shape:
                raise ValueError(f"params.{name} has shape {tuple(value.shape)}; expected {tuple(buf.shape)}")
            buf.copy_(value)

    def log_duration(self) -> Tensor:
        """(K, Dmax) duration table log p(d), column d-1."""
        return gaussian_log_durations(self.dur_mean, self.dur_std, self.max_duration)

    @property
    def covariances(self) -> Tensor:
        """(K, n, n) emission covariances."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    def block_mask(self) -> Optional[Tensor]:
        if self.covariance == "full":
            return None
        mask = torch.zeros(self.n_dims, self.n_dims, dtype=torch.bool)
        for dims in self.groups.values():
            idx = torch.tensor(dims)
            mask[idx[:, None], idx[None, :]] = True
        return mask

    def group_dims(self, name: str) -> List[int]:
        if name not in self.groups:
            raise ValueError(f"unknown group {name!r}; the model has groups {list(self.groups)}")
        return self.groups[name]

    def marginal(self, dims: Sequence[int]):
        """Means (K, m) and Cholesky factors (K, m, m) of the emissions restricted to ``dims``."""
        dims = self._check_dims(dims)
        observed = torch.zeros(self.n_dims, dtype=torch.bool)
        observed[dims] = True
        means, L = marginal(self.means, self.scale_tril, observed)  # dims in increasing order
        order = torch.tensor(dims).argsort().argsort()  # back to the order of ``dims``
        if bool((order == torch.arange(len(dims))).all()):
            return means, L
        cov = (L @ L.mT)[:, order[:, None], order[None, :]]
        return means[:, order], torch.linalg.cholesky(cov)

    def _check_dims(self, dims) -> List[int]:
        dims = [int(d) for d in dims]
        if not dims or any(not 0 <= d < self.n_dims for d in dims) or len(set(dims)) != len(dims):
            raise ValueError(f"dims must be distinct indices in 0..{self.n_dims - 1}; got {dims}")
        return dims

    # ------------------------------------------------------------------ inference

    def _check_x(self, x, name="x", width=None, missing: str = "error") -> Tensor:
        width = self.n_dims if width is None else width
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(x).__name__}")
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor; got dtype {x.dtype}")
        if x.ndim < 2 or x.shape[-1] != width:
            raise ValueError(f"{name} has shape {tuple(x.shape)}; expected (..., T, {width})")
        if x.shape[-2] < 1:
            raise ValueError(f"{name} has no time steps; expected T >= 1")
        if missing not in MISSING:
            raise ValueError(f"missing must be one of {MISSING}; got {missing!r}")
        if missing == "marginalise":
            if torch.isinf(x).any():
                raise ValueError(f"{name} contains inf; with missing='marginalise' a missing entry is NaN, "
                                 "inf is an error")
        elif not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf (for data with gaps marked by NaN pass "
                             "missing='marginalise')")
        return x.to(self.means.dtype)

    def log_emissions(self, x: Tensor, dims: Optional[Sequence[int]] = None, missing: str = "error") -> Tensor:
        """Emission log-densities (eq. 1), optionally of a subset of dimensions (eq. 13).

        ``missing="error"`` (default): NaN or inf in x is an error. ``missing="marginalise"``: NaN
        entries are missing; each step's emission is the marginal Gaussian of its observed
        dimensions (:func:`~torchhsmm.gaussian.masked_emission_log_prob`), and a step with nothing
        observed has log-density 0 (durations and transitions only); inf stays an error.

        Shapes: x (..., T, n) or (..., T, len(dims)) → (..., T, K).
        """
        if dims is None:
            x = self._check_x(x, missing=missing)
            means, L = self.means, self.scale_tril
        else:
            dims = self._check_dims(dims)
            x = self._check_x(x, width=len(dims), missing=missing)
            means, L = self.marginal(dims)
        flat = x.reshape(-1, x.shape[-1])
        if missing == "marginalise":
            observed = ~torch.isnan(flat)
            if not bool(observed.all()):
                out = masked_emission_log_prob(flat, means, L, observed)
                return out.reshape(*x.shape[:-1], self.n_states)
        return emission_log_prob(flat, means, L).reshape(*x.shape[:-1], self.n_states)

    def _message_args(self, x, lengths, missing="error"):
        log_emit = self.log_emissions(x, missing=missing)
        return self.log_init, self.log_trans, self.log_duration(), log_emit, lengths

    def log_prob(self, x: Tensor, lengths: Optional[Tensor] = None, censored: bool = True,
                 missing: str = "error") -> Tensor:
        """log p(x) per sequence, with the end event when the model has one (the recording ends
        with the skill); ``missing="marginalise"``: NaN entries are missing (the log-likelihood of
        the observed entries, see :meth:`log_emissions`).
        Shapes: x (..., T, n), lengths (...,) → (...,)."""
        return messages.filter_messages(*self._message_args(x, lengths, missing), censored=censored,
                                        log_end=self.end_log_prob).log_likelihood

    def posterior(self, x: Tensor, lengths: Optional[Tensor] = None, censored: bool = True,
                  missing: str = "error") -> messages.Posterior:
        """State marginals and expected statistics given x (see :func:`messages.forward_backward`;
        ``missing`` as in :meth:`log_emissions`)."""
        return messages.forward_backward(*self._message_args(x, lengths, missing), censored=censored,
                                         log_end=self.end_log_prob)

    def viterbi(self, x: Tensor, lengths: Optional[Tensor] = None, censored: bool = True,
                missing: str = "error") -> messages.ViterbiResult:
        """Most probable state path, (..., T) with -1 at padding (the last segment carries the
        end probability of its state when the model has an end event; ``missing`` as in
        :meth:`log_emissions`)."""
        return messages.viterbi(*self._message_args(x, lengths, missing), censored=censored,
                                log_end=self.end_log_prob)

    @torch.no_grad()
    def sample(self, T: int, generator: Optional[torch.Generator] = None, n: Optional[int] = None):
        """Draw ``T`` steps from the generative process (states and observations).

        Returns :class:`~torchhsmm.sampling.Sample` ``(x, states)`` (observations first, as
        hmmlearn): x (T, n_dims) and states (T,), or with ``n`` given a batch (n, T, n_dims), (n, T).
        A state whose transition row is all zero (the last state of a left-to-right model) keeps
        the process until T. With an end event, a segment of ``k`` ends the skill with probability
        ``p_end[k]``: the process then stays in ``k`` until T (the end state is absorbing).
        The draws are :func:`torchhsmm.sampling.sample` of :meth:`params`.
        """
        if n is None:
            x, z = self.sample(T, generator, n=1)
            return sampling.Sample(x[0], z[0])
        return sampling.sample(self.params(), self.max_duration, T, generator, n)

    # ------------------------------------------------------------------ learning

    def _reg_variance(self, reg) -> Tensor:
        dtype = self.means.dtype
        if isinstance(reg, Mapping):
            var = torch.zeros(self.n_dims, dtype=dtype)
            for name, sigma in reg.items():
                dims = self.group_dims(name)
                sigma = float(sigma)
                if not sigma >= 0 or not math.isfinite(sigma):
                    raise ValueError(f"reg[{name!r}] must be a finite standard deviation >= 0; got {sigma}")
                var[dims] = sigma ** 2
            return var
        if isinstance(reg, Tensor) and reg.ndim == 1:
            if reg.shape[0] != self.n_dims or not reg.is_floating_point():
                raise ValueError(f"reg as a tensor must hold one σ per dimension, shape ({self.n_dims},) floats; "
                                 f"got {reg.dtype} of shape {tuple(reg.shape)}")
            if not (torch.isfinite(reg).all() and (reg >= 0).all()):
                raise ValueError(f"reg must hold finite standard deviations >= 0; got {reg.tolist()}")
            return reg.to(dtype) ** 2
        try:
            sigma = float(reg)
        except (TypeError, ValueError):
            raise TypeError(f"reg must be a float or a dict group -> float; got {type(reg).__name__}") from None
        if not sigma >= 0 or not math.isfinite(sigma):
            raise ValueError(f"reg must be a finite standard deviation >= 0; got {sigma}")
        return torch.full((self.n_dims,), sigma ** 2, dtype=dtype)

    def _check_demos(self, demos) -> List[Tensor]:
        if isinstance(demos, Tensor):
            demos = list(demos) if demos.ndim == 3 else [demos]
        if not isinstance(demos, (list, tuple)):
            raise TypeError(f"demos must be a list of (T_n, {self.n_dims}) tensors; got {type(demos).__name__}")
        if len(demos) == 0:
            raise ValueError("demos is empty; expected at least one (T_n, n_dims) tensor")
        out = []
        for i, d in enumerate(demos):
            if not isinstance(d, Tensor):
                raise TypeError(f"demos[{i}] must be a torch.Tensor; got {type(d).__name__}")
            if d.ndim != 2:
                raise ValueError(f"demos[{i}] has shape {tuple(d.shape)}; expected (T_n, {self.n_dims})")
            if d.shape[1] != self.n_dims:
                raise ValueError(f"demos[{i}] has {d.shape[1]} columns; the model was built for {self.n_dims}")
            if d.shape[0] == 0:
                raise ValueError(f"demos[{i}] is empty (0 time steps)")
            if not torch.isfinite(d).all():
                raise ValueError(f"demos[{i}] contains NaN or inf; fit needs complete demonstrations (NaN as "
                                 "missing is for log_prob, posterior, viterbi and the online Filter)")
            out.append(d.to(self.means.dtype))
        return out

    def _emission_weights(self, spec, select: str, n_restarts: int, mean_length: float) -> Optional[EmissionWeights]:
        """``fit(emission_weight=...)`` resolved for the restart batch; None for plain EM (w = 1 everywhere)."""
        grid = isinstance(spec, list) or (isinstance(spec, tuple) and not isinstance(spec, Anneal))
        if grid:
            if select != "heldout":
                raise ValueError(f"emission_weight as a list (a grid of settings) needs select='heldout' "
                                 f"(training objectives of different weights are not comparable); got select={select!r}")
            if not spec:
                raise ValueError("emission_weight is an empty list; expected at least one setting")
        specs = list(spec) if grid else [spec]
        block = self.covariance == "block"
        resolved = [emission_weight_schedule(s, self.groups, block, self.n_states, mean_length) for s in specs]
        if all(bool((sched == 1).all()) for sched, _, _ in resolved) and len(specs) == 1:
            return None
        per_group = any(pg for _, pg, _ in resolved)
        G = len(self.groups) if per_group else 1
        L = max(sched.shape[0] for sched, _, _ in resolved)
        rows = []
        for sched, _, _ in resolved:
            sched = sched.expand(-1, G)
            rows.append(torch.cat([sched, sched[-1:].expand(L - sched.shape[0], -1)]))  # pad: repeat the last level
        schedule = torch.stack(rows).repeat_interleave(n_restarts, 0)  # (C·R, L, G), setting-major
        return EmissionWeights(schedule, dict(self.groups) if per_group else None,
                               [r for _, _, r in resolved for _ in range(n_restarts)])

    def fit(self, demos: Sequence[Tensor], config: Optional[EMConfig] = None, *,
            generator: Optional[torch.Generator] = None, verbose: bool = False, **overrides) -> FitResult:
        """Learn the parameters from unsegmented demonstrations by EM; keeps the best restart.

        ``config``: an :class:`~torchhsmm.em.EMConfig` (default ``EMConfig()``); ``overrides``:
        any of its fields by name, e.g. ``fit(demos, n_restarts=5, reg=0.01)``.

        Args:
            demos: list of (T_n, n_dims) tensors (ragged; padded internally, never concatenated
                for message passing).
            generator: the random generator of the initialisation and re-seeding; None draws a
                fresh seed (:func:`~torchhsmm.em.fresh_seed`), recorded in ``FitResult.seed``.
            verbose: progress bar over EM iterations (off by default).

        Fields of the config:
            n_restarts: initialisations run together as one batch.
            init: "kmeans", "bins" (left-to-right, equal time bins) or "random".
            reg: σ of the Tikhonov term Σ += σ² I (eq. 19), a standard deviation in data units:
                one float for every dimension, a dict group → σ, or a (n_dims,) tensor of σ per
                dimension (e.g. σ_P and σ_v inside one [position, velocity] group);
                :data:`~torchhsmm.em.DEFAULT_REG` (0.01, for every model class) when neither
                ``reg`` nor ``prior`` is given.
            max_iter, tol: EM stops when the mean log-likelihood per point (under ``prior``: the
                log-posterior per point) changes by at most ``tol`` relative over one EM step.
                ``max_iter`` counts E-steps.
            procedure: "hsmm" (genuine HSMM EM) or "hmm-then-count" (baseline, see :mod:`em`).
            min_duration_std: floor of the duration standard deviation, in steps.
            censored: the last segment of each demo is right-censored (cut by the recording).
            prior: a :class:`torchhsmm.bayes.HSMMPrior` in place of ``reg``: MAP-EM with conjugate
                priors (the objective in ``history`` is log-likelihood + log-prior per point; no
                state is re-seeded and ``min_duration_std`` is replaced by the duration prior).
            accelerate: SQUAREM steps between the EM steps of MAP-EM (:mod:`torchhsmm.bayes.squarem`):
                None (default) uses them wherever they apply, i.e. with ``prior`` and
                ``emission_weight`` 1; True requires that (a ValueError otherwise: eq. 19 has no
                objective to accept or reject a step by); False is plain EM. An extrapolated point
                is kept only when it raises the log-posterior, so the fixed points and the
                convergence criterion are EM's; it pays where EM crawls (several times fewer
                E-steps at tight ``tol``), and a restart that converges in a few steps may take
                one or two more.
            duration_tol: the E-step's duration band (:func:`~torchhsmm.messages.forward_backward`):
                each state's residual-time table stops after its last duration whose probability
                is at least ``duration_tol`` times the state's peak. None (default): the
                smallest normal number of the dtype (``finfo.tiny``), exact to the dtype; 0: the
                full Dmax table; a tolerance in (0, 1) trades the stated bound on the likelihood
                and the marginals for speed.
            select: which restart the model keeps. "likelihood": the best training
                log-likelihood. "heldout": the best held-out predictive log-likelihood, each
                restart's initialisation refitted by EM on each fold's training demos and scored
                on the fold's held-out demos (:mod:`torchhsmm.selection`); the model keeps the
                all-demo fit of the winning initialisation. Costs about ``folds − 1`` more fits.
            folds: with ``select="heldout"``: None for leave-one-demo-out, or an int k for k
                contiguous folds over the demos.
            missing: only "error": training needs complete demonstrations. Data with gaps is
                taken by inference only (``missing="marginalise"`` in :meth:`log_prob`,
                :meth:`posterior`, :meth:`viterbi`; NaN readings in :class:`~torchhsmm.online.Filter`),
                because a correct M-step would need EM for Gaussians with missing values (conditional
                means and covariances of the missing entries), which is not implemented.
            end: learn an end event (:mod:`torchhsmm.em`): each recording ends with the skill, so
                a state the demos end in and never leave becomes absorbing for reproduction.
                ``end=False`` gives the model without it (``has_end`` False). With ``prior`` the
                end probabilities take their ML update (a flat Beta(1, 1) prior, no log-prior term).
            emission_weight: E-step stream weight w multiplying the emission log-densities in the
                forward-backward pass only (the M-step, :meth:`log_prob`, the filter and the policy
                stay untempered), so that durations and transitions, not one demo's exact
                positions, decide the segmentation (samples along a smooth trajectory are far
                from independent). 1.0 (default): plain EM, maximum likelihood. A float in (0, 1]:
                EM on the *tempered* likelihood ``Σ_z p(z) p(x | z)^w`` (not ML; ``history`` and
                the choice of restart use it, ``FitResult.objective`` says so). "auto":
                w = K / mean demo length, about one sample's worth of evidence per segment. A
                dict group → w (or "auto"; unnamed groups keep 1): one weight per covariance
                block (needs ``covariance="block"``). :class:`~torchhsmm.em.Anneal` (start,
                levels): deterministic annealing EM (Ueda & Nakano 1998), w rising from ``start``
                to 1, ending in plain EM (an ML fit). With ``select="heldout"`` also a list of
                such settings: a grid, every setting × restart scored by the held-out
                log-likelihood of the *untempered* model, the model keeping the winner.

        Returns: :class:`~torchhsmm.em.FitResult` with every restart; the model takes the selected one.
        Afterwards ``censored_only_states`` lists the states seen only censored (e.g. a waiting
        state that lasts until each recording stops, :func:`~torchhsmm.duration.censored_only`):
        their duration is bounded from below only, so their table reaching Dmax is not warned about.
        A duration reaching beyond Dmax is warned about only when a recording is longer than Dmax
        (otherwise every segment the data can show fits in 1..Dmax).
        """
        if config is not None and not isinstance(config, EMConfig):
            raise TypeError(f"config must be a torchhsmm.em.EMConfig or None; got {type(config).__name__}")
        cfg = (EMConfig() if config is None else config).updated(**overrides)
        (n_restarts, init, reg, prior, max_iter, tol, procedure, min_duration_std, censored, select, folds, missing,
         end, emission_weight, accelerate, duration_tol) = (getattr(cfg, f.name) for f in dataclasses.fields(cfg))
        if missing != "error":
            raise ValueError(f"fit takes missing='error' only; got missing={missing!r}: training on data with gaps "
                             "would need EM for Gaussians with missing values (not implemented); "
                             "missing='marginalise' is for log_prob, posterior and viterbi")
        demos = self._check_demos(demos)
        for name, value in (("n_restarts", n_restarts), ("max_iter", max_iter)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1; got {value!r}")
        if init not in INIT_METHODS:
            raise ValueError(f"init must be one of {INIT_METHODS}; got {init!r}")
        if procedure not in PROCEDURES:
            raise ValueError(f"procedure must be one of {PROCEDURES}; got {procedure!r}")
        if not isinstance(end, bool):
            raise TypeError(f"end must be a bool; got {type(end).__name__}")
        if select not in SELECT_METHODS:
            raise ValueError(f"select must be one of {SELECT_METHODS}; got {select!r}")
        fold_sets = demo_folds(len(demos), folds) if select == "heldout" else None
        if not (isinstance(tol, (int, float)) and tol > 0):
            raise ValueError(f"tol must be a positive float; got {tol!r}")
        if prior is not None:
            if reg is not None:
                raise ValueError("give either reg (eq. 19) or prior, not both; got reg and prior")
            from .bayes.prior import HSMMPrior

            if not isinstance(prior, HSMMPrior):
                raise TypeError(f"prior must be a torchhsmm.bayes.HSMMPrior; got {type(prior).__name__}")
            prior.check(self)
            if not prior.proper:
                raise ValueError("prior must be proper for MAP-EM (its log-density is the objective); see HSMMPrior.proper")
            if procedure != "hsmm":
                raise ValueError(f"prior works with procedure='hsmm' only; got procedure={procedure!r}")
            reg_var = None
        else:
            reg_var = self._reg_variance(DEFAULT_REG if reg is None else reg)
        seed = None
        if generator is None:  # a fresh seed, recorded in the result so that the fit can be repeated
            seed = fresh_seed()
            generator = torch.Generator().manual_seed(seed)
        short = [i for i, d in enumerate(demos) if d.shape[0] < self.n_states]
        if short:  # e.g. (n_dims, T) demos read as n_dims steps, or single points given as demos
            warn_at_caller(f"demos {short} have {[demos[i].shape[0] for i in short]} time step(s), fewer than "
                            f"n_states = {self.n_states}: such a demo cannot pass through every state; expected "
                            f"(T_n, {self.n_dims}) sequences, time first", UserWarning)
        packed = pack_demos(demos)
        if packed.X.shape[0] < self.n_states:
            raise ValueError(f"demos hold {packed.X.shape[0]} points in all; need at least n_states = {self.n_states}")
        weights = self._emission_weights(emission_weight, select, n_restarts, float(packed.lengths.double().mean()))
        if weights is not None and procedure != "hsmm":
            raise ValueError(f"emission_weight != 1 works with procedure='hsmm' only; got procedure={procedure!r}")
        tempered = weights is not None and not bool((weights.schedule == 1).all())
        if accelerate is not None and not isinstance(accelerate, bool):
            raise TypeError(f"accelerate must be None, True or False; got {type(accelerate).__name__} {accelerate!r}")
        if accelerate and prior is None:
            raise ValueError("accelerate=True needs MAP-EM (prior=...): eq. 19 has no objective to accept or reject "
                             "an extrapolated step; got reg without a prior")
        if accelerate and tempered:
            raise ValueError("accelerate=True works with emission_weight=1 only (the tempered objective changes "
                             f"between levels); got emission_weight={emission_weight!r}")
        if accelerate is None:  # default: on wherever it applies
            accelerate = prior is not None and not tempered
        labels = initial_labels(init, packed.X, packed.lengths.tolist(), self.n_states, n_restarts, generator)
        start = params_from_labels(packed, labels, self.n_states, reg_var, self.block_mask(), min_duration_std,
                                   prior=prior, end=end)
        if weights is not None:  # a grid of settings: every setting runs every restart (rows setting-major)
            start = Params(*(None if p is None else p.repeat(len(weights.specs) // n_restarts, *[1] * (p.ndim - 1))
                             for p in start))
        result = run_em(packed, start, self.max_duration, reg_var, self.block_mask(), max_iter, tol, generator,
                        procedure=procedure, min_dur_std=min_duration_std, censored=censored, verbose=verbose,
                        prior=prior, emission_weights=weights, accelerate=accelerate, duration_tol=duration_tol)
        if fold_sets is not None:
            scores = heldout_log_likelihood(demos, labels, self.n_states, self.max_duration, reg_var, self.block_mask(),
                                            fold_sets, max_iter, tol, generator, procedure=procedure,
                                            min_duration_std=min_duration_std, censored=censored, prior=prior,
                                            end=end, emission_weights=weights, accelerate=accelerate,
                                            duration_tol=duration_tol)
            total = scores.total.masked_fill(result.dropped, float("-inf"))  # a dropped restart is never kept
            result = result._replace(best=int(total.argmax()), heldout=scores)
        self.set_params(result.params.index(result.best))
        self.censored_only_states: List[int] = []
        seen_cut = None
        if censored:
            with torch.no_grad():
                post = self.posterior(packed.X[packed.index], packed.lengths)
            seen_cut = censored_only(post.expected_durations.sum(0), post.expected_transitions.sum(0))
            self.censored_only_states = seen_cut.nonzero().flatten().tolist()
        warn_if_outside_support(self.dur_mean, self.dur_std, self.max_duration, censored=seen_cut,
                                longest=int(packed.lengths.max()))
        return result._replace(seed=seed)
