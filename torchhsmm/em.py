"""EM for the explicit-duration HSMM, with restarts as a batch dimension.

Split as :func:`e_step` (expected sufficient statistics :class:`Stats` from
:func:`forward_backward`; pomegranate's "summarize") and :func:`m_step` ("from summaries",
dynamax's ``m_step``). The M-step takes either the Tikhonov term of paper eq. (19),
``Σ ← Σ + σ_g² I`` per dimension group (σ is a standard deviation), or a conjugate prior
(:class:`torchhsmm.bayes.HSMMPrior`, MAP-EM; eq. 19 is the MAP update of an improper,
N_k-dependent prior, see :mod:`torchhsmm.bayes.prior`).

Two procedures:

* ``"hsmm"`` (default): genuine HSMM EM. Durations and transitions are re-estimated from the
  expected segment statistics; the cut last segment of each demo is right-censored.
* ``"hmm-then-count"``: the reference library's procedure, kept as a baseline. Plain HMM
  Baum-Welch with self-loops; then, per demo, a Viterbi path whose runs give the durations and
  transitions. Unlike the reference library, runs are never merged across demos, the last
  (censored) run of a demo is not counted as a complete duration, and transitions are normalised
  per row.

End event (both procedures, ``Params.log_end``; see :mod:`torchhsmm.messages`). Each state has a
probability ``p_end[k]`` that the skill ends when a segment of ``k`` ends, instead of switching
(HTK's exit state). Each demo's recording ends in its last segment: the E-step counts that as one
end, spread over the states by the last step's marginal ``e_k``; the M-step is exact,
``p_end[k] = e_k / (e_k + Σ_j n_kj)`` with ``n_kj`` the expected switches, and the transition row
keeps its normalisation among switches. A state the demos end in and never leave gets
``p_end = 1``: a reproduction stays there (absorbing) instead of following a transition row the
data never showed. ``log_end=None`` is the model without an end event.
"""

from __future__ import annotations

import dataclasses
import math
import secrets
import warnings
from typing import Dict, List, Mapping, NamedTuple, Optional, Sequence, Union

import torch
from torch import Tensor

from .duration import duration_moments, gaussian_log_durations
from .gaussian import emission_log_prob
from .messages import filter_messages, forward_backward, hmm_forward_backward, hmm_viterbi, last_marginals

__all__ = ["EMConfig", "DEFAULT_REG", "fresh_seed", "Params", "FitResult", "Anneal", "EmissionWeights", "emission_weight_schedule", "PackedDemos", "Stats",
           "pack_demos", "gaussian_stats", "tikhonov_covariance",
           "gaussian_m_step", "e_step", "summarise", "m_step", "end_m_step", "run_em", "params_from_labels",
           "demo_log_likelihoods"]


class Params(NamedTuple):
    """HSMM parameters; every field may carry leading (restart) dimensions.

    log_init (..., K); log_trans (..., K, K) (from, to) with a -inf diagonal, normalised among
    switches; dur_mean, dur_std (..., K) in steps; means (..., K, n); scale_tril (..., K, n, n)
    Cholesky factors; log_end (..., K) log end probabilities (module docstring), or None for a
    model without an end event.
    """

    log_init: Tensor
    log_trans: Tensor
    dur_mean: Tensor
    dur_std: Tensor
    means: Tensor
    scale_tril: Tensor
    log_end: Optional[Tensor] = None

    def index(self, idx) -> "Params":
        return Params(*(None if p is None else p[idx] for p in self))


#: σ of eq. 19 when neither ``reg`` nor ``prior`` is given, for every model class: 1 cm for
#: positions in metres (the paper's motor σ)
DEFAULT_REG = 0.01


@dataclasses.dataclass(frozen=True)
class EMConfig:
    """How :meth:`HSMM.fit <torchhsmm.hsmm.HSMM.fit>` learns; each field as documented there.

    ``fit(demos, config, **overrides)`` takes a config (default ``EMConfig()``) and keyword
    overrides of its fields (``fit(demos, n_restarts=5)`` is ``fit(demos, EMConfig(n_restarts=5))``).
    The generator and ``verbose`` are run options of ``fit``, not part of the config.
    """

    n_restarts: int = 20
    init: str = "kmeans"
    reg: Union[float, Mapping, Tensor, None] = None
    prior: Optional[object] = None
    max_iter: int = 100
    tol: float = 1e-4
    procedure: str = "hsmm"
    min_duration_std: float = 1.0
    censored: bool = True
    select: str = "likelihood"
    folds: Optional[int] = None
    missing: str = "error"
    end: bool = True
    emission_weight: object = 1.0
    accelerate: Optional[bool] = None
    duration_tol: Optional[float] = None

    def updated(self, **overrides) -> "EMConfig":
        """This config with ``overrides`` (field names) replaced; a TypeError names an unknown one."""
        names = [f.name for f in dataclasses.fields(self)]
        unknown = sorted(set(overrides) - set(names))
        if unknown:
            raise TypeError(f"fit got unknown setting(s) {unknown}; expected EMConfig fields {names}, "
                            "or generator= / verbose=")
        return dataclasses.replace(self, **overrides) if overrides else self


def fresh_seed() -> int:
    """A new random seed in 0..2⁶³ − 1 (from the OS), for a fit given no generator."""
    return secrets.randbits(63)


class FitResult(NamedTuple):
    """What :meth:`HSMM.fit` returns; every restart is kept.

    best: index of the selected restart (highest final log-likelihood, or with
        ``select="heldout"`` highest held-out predictive log-likelihood).
    log_likelihood: (R,) final total log-likelihood of each restart.
    history: R lists, mean log-likelihood per data point at each EM iteration.
    n_iter: (R,) iterations run (E-steps, including the rejected extrapolations of an
        accelerated MAP-EM, whose ``history`` then has fewer entries); converged: (R,) bool;
        decreased: (R,) bool, True when the log-likelihood fell by more than rounding at some
        iteration (possible with eq. 19's regularisation or a re-seeded state, which make the
        M-step inexact).
    params: :class:`Params` of every restart, leading dimension R.
    log_prior: (R,) final log-prior of each restart under MAP-EM (``fit(prior=...)``), else None;
        then ``best`` maximises log-likelihood + log-prior and ``history`` holds that objective.
    heldout: with ``select="heldout"``, the :class:`~torchhsmm.selection.HeldoutScores` of every
        restart; None otherwise.
    dropped: (R,) bool, True for a restart EM dropped because its log-likelihood was −inf (the
        data impossible under its parameters, e.g. a demo that cannot end under
        ``censored=False``); warned about, its ``log_likelihood`` is −inf and it is never selected.
    objective: what ``history``, ``objective_value`` and ``best`` refer to: "log-likelihood",
        "log-likelihood + log-prior", or with E-step emission weights w ≠ 1 "tempered
        log-likelihood" (+ " + tempered log-prior" under MAP-EM), see :class:`EmissionWeights`.
        ``log_likelihood`` is always the untempered log p(demos).
    objective_value: (R,) final value of that objective (equal to log_likelihood (+ log_prior)
        without tempering); under annealing, that of the last level (w = 1).
    emission_weight: per restart (row), the emission-weight setting it was fitted with (a float,
        a dict group → float, or an :class:`Anneal`), as resolved ("auto" replaced by its value).
    history_level: under annealing, per restart, the annealing level of each ``history`` entry
        (the objective changes between levels, so only entries of one level are comparable);
        None otherwise.
    seed: the seed :meth:`HSMM.fit` drew for its generator when none was given (so the fit can be
        repeated with ``generator=torch.Generator().manual_seed(seed)``); None when a generator
        was passed.
    """

    best: int
    log_likelihood: Tensor
    history: List[List[float]]
    n_iter: Tensor
    converged: Tensor
    decreased: Tensor
    params: Params
    log_prior: Optional[Tensor] = None
    heldout: Optional[object] = None
    dropped: Optional[Tensor] = None
    objective: str = "log-likelihood"
    objective_value: Optional[Tensor] = None
    emission_weight: Optional[list] = None
    history_level: Optional[List[List[int]]] = None
    seed: Optional[int] = None

    def __repr__(self) -> str:
        """A summary (restarts, the kept one, its objective and iterations), not the tensors."""
        R = int(self.log_likelihood.shape[0])
        b = self.best
        parts = [f"restarts={R}", f"best={b}", f"log_likelihood={float(self.log_likelihood[b]):.6g}"]
        if self.log_prior is not None:
            parts.append(f"log_prior={float(self.log_prior[b]):.6g}")
        parts.append(f"objective={self.objective!r}")
        parts.append(f"n_iter={int(self.n_iter[b])}, converged={bool(self.converged[b])}")
        if self.dropped is not None and bool(self.dropped.any()):
            parts.append(f"dropped={int(self.dropped.sum())}")
        if self.heldout is not None:
            parts.append("select='heldout'")
        K, n = self.params.means.shape[-2:]
        parts.append(f"K={K}, n_dims={n}")
        if self.seed is not None:
            parts.append(f"seed={self.seed}")
        return f"FitResult({', '.join(parts)})"


class PackedDemos(NamedTuple):
    """Demos as a flat point matrix plus the padding map (never concatenated for messages).

    X (M, n) all points in demo order; lengths (N,); index (N, Tmax) into X (0 at padding);
    valid (N, Tmax) bool.
    """

    X: Tensor
    lengths: Tensor
    index: Tensor
    valid: Tensor


def pack_demos(demos: Sequence[Tensor]) -> PackedDemos:
    lengths = torch.tensor([d.shape[0] for d in demos], dtype=torch.long)
    X = torch.cat(list(demos), 0)
    T = int(lengths.max())
    offsets = torch.cumsum(lengths, 0) - lengths
    steps = torch.arange(T)
    valid = steps < lengths[:, None]
    index = torch.where(valid, offsets[:, None] + steps, torch.zeros_like(steps))
    return PackedDemos(X, lengths, index, valid)


def gaussian_stats(X: Tensor, weights: Tensor):
    """Weighted sufficient statistics of the emissions (the Gaussian part of the E-step summary).

    Shapes: X (M, n); weights (..., K, M). Returns total weights N_k (..., K), weighted means
    x̄_k (..., K, n) and weighted covariances S_k / N_k (..., K, n, n) (full, unregularised).
    """
    Nk = weights.sum(-1)
    safe = Nk.clamp_min(torch.finfo(X.dtype).tiny).unsqueeze(-1)
    means = (weights @ X) / safe
    # the (K, M, n) deviations a few batch elements at a time: they stay in cache (the same
    # products, matrix by matrix, as one batched call)
    batch, (K, M), n = weights.shape[:-2], weights.shape[-2:], X.shape[-1]
    flat_w, flat_m = weights.reshape(-1, K, M), means.reshape(-1, K, n)
    step = max(1, _STATS_CHUNK // max(1, K * M * n))
    parts = []
    for i in range(0, flat_w.shape[0], step):
        diff = X - flat_m[i:i + step].unsqueeze(-2)  # (chunk, K, M, n)
        parts.append((diff * flat_w[i:i + step].unsqueeze(-1)).transpose(-1, -2) @ diff)
    cov = (torch.cat(parts) if parts else X.new_zeros(0, K, n, n)).view(*batch, K, n, n) / safe.unsqueeze(-1)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    return Nk, means, cov


_STATS_CHUNK = 1 << 18  # elements of the deviations per chunk in gaussian_stats (2 MB in float64)


def tikhonov_covariance(cov: Tensor, reg_var: Tensor, block_mask: Optional[Tensor]) -> Tensor:
    """Eq. (19): ``Σ ← S/N_k + σ_g² I``, restricted to the within-group blocks (block_mask (n, n)) if given."""
    if block_mask is not None:
        cov = cov * block_mask
    return cov + torch.diag_embed(reg_var.expand(cov.shape[:-1]))


def gaussian_m_step(X: Tensor, weights: Tensor, reg_var: Tensor, block_mask: Optional[Tensor]):
    """Weighted means and covariances with the Tikhonov term of eq. (19).

    Shapes: X (M, n); weights (..., K, M); reg_var (n,) = σ_g² per dimension;
    block_mask (n, n) bool keeping the within-group blocks, or None for full covariances.
    Returns means (..., K, n), covariances (..., K, n, n), total weights (..., K).
    """
    Nk, means, cov = gaussian_stats(X, weights)
    return means, tikhonov_covariance(cov, reg_var, block_mask), Nk


def _cholesky(cov: Tensor, what: str) -> Tensor:
    L, info = torch.linalg.cholesky_ex(cov)
    if (info > 0).any():
        raise ValueError(
            f"{what}: a state covariance is not positive definite; the data has a degenerate direction. "
            "Increase the regularisation reg (σ per dimension group, eq. 19)."
        )
    return L


def _row_log_normalise(counts: Tensor, fallback: Tensor) -> Tensor:
    total = counts.sum(-1, keepdim=True)
    normed = (counts / total.clamp_min(torch.finfo(counts.dtype).tiny)).log()
    return torch.where(total > 0, normed, fallback)


def _offdiag_uniform(K: int, batch, dtype) -> Tensor:
    eye = torch.eye(K, dtype=torch.bool)
    value = -math.log(K - 1) if K > 1 else 0.0
    return torch.full((*batch, K, K), value, dtype=dtype).masked_fill(eye, float("-inf"))


def _runs(path: Tensor):
    """Runs (state, length) of a 1-D label sequence."""
    change = torch.ones(path.shape[0], dtype=torch.bool)
    change[1:] = path[1:] != path[:-1]
    starts = change.nonzero().flatten()
    lengths = torch.diff(torch.cat([starts, torch.tensor([path.shape[0]])]))
    return path[starts], lengths


def _duration_and_transition_counts(paths: Sequence[Tensor], K: int, dtype, count_last: bool):
    """Per-demo run statistics: durations (K,) lists, transition counts (K, K), first states (K,).

    The last run of a demo is cut by the end of the recording; with ``count_last=False`` it does
    not count as a complete duration.
    """
    durs = [[] for _ in range(K)]
    cut = [[] for _ in range(K)]
    firsts, pairs = [], []  # counted with one bincount each: k-means labels have many runs
    for path in paths:
        states, lengths = _runs(path)
        states = states.tolist()
        firsts.append(states[0])
        for i, (k, L) in enumerate(zip(states, lengths.tolist())):
            (durs if (i + 1 < len(states) or count_last) else cut)[k].append(float(L))
        pairs.extend(a * K + b for a, b in zip(states[:-1], states[1:]))
    trans = torch.bincount(torch.tensor(pairs, dtype=torch.long), minlength=K * K).view(K, K).to(dtype)
    first = torch.bincount(torch.tensor(firsts, dtype=torch.long), minlength=K).to(dtype)
    return durs, cut, trans, first


def _moments_from_runs(durs, cut, default_mean: float, min_std: float, dtype):
    """Duration mean/std per state from complete runs; cut runs only where nothing else exists."""
    mean, std = [], []
    for complete, censored in zip(durs, cut):
        values = complete if complete else censored
        if values:
            v = torch.tensor(values, dtype=dtype)
            mean.append(v.mean())
            std.append(v.std(unbiased=False).clamp_min(min_std))
        else:
            mean.append(torch.tensor(default_mean, dtype=dtype))
            std.append(torch.tensor(max(default_mean / 2, min_std), dtype=dtype))
    return torch.stack(mean), torch.stack(std)


def _last_counts(paths: Sequence[Tensor], K: int, dtype) -> Tensor:
    """(K,) number of label sequences ending in each state."""
    last = torch.stack([p[-1] for p in paths])
    return torch.bincount(last, minlength=K).to(dtype)


def _end_log_prob(ends: Tensor, switches: Tensor, fallback: Optional[Tensor]) -> Tensor:
    """log p_end = log e / (e + n) from end counts e and switch counts n (..., K); where both are
    zero (a state never visited) the fallback (or log 0.5 when None)."""
    total = ends + switches
    value = (ends / total.clamp_min(torch.finfo(ends.dtype).tiny)).log()
    if fallback is None:
        fallback = torch.full_like(value, -math.log(2.0))
    return torch.where(total > 0, value, fallback)


def end_m_step(stats: "Stats", prev: Params) -> Optional[Tensor]:
    """M-step of the end event: ``log p_end = log e / (e + Σ_j n_kj)`` (module docstring), or None
    for a model without one. A state neither ended in nor left keeps ``prev.log_end``."""
    if prev.log_end is None or stats.ends is None:
        return None
    return _end_log_prob(stats.ends, stats.trans.sum(-1), prev.log_end)


def params_from_labels(packed: PackedDemos, labels: Tensor, K: int, reg_var: Optional[Tensor], block_mask,
                       min_std: float, prior=None, end: bool = False) -> Params:
    """Initial parameters of every restart from hard labels (R, M).

    Emissions from the labelled points (M-step with one-hot weights: eq. 19 with ``reg_var``, or
    the MAP update of ``prior``, whose mode also fills an empty cluster), durations and
    transitions from the label runs of each demo, with one pseudo-count per off-diagonal entry.
    With ``end``, end probabilities from the demos' last labels with one pseudo-count per state
    (so that EM can still move an end to a state the initial labels never end in).
    """
    X, lengths = packed.X, packed.lengths
    dtype = X.dtype
    R = labels.shape[0]
    onehot = torch.nn.functional.one_hot(labels, K).to(dtype).transpose(-1, -2)  # (R, K, M)
    if prior is not None:
        means, cov = prior.emission_map(*gaussian_stats(X, onehot))
        empty = torch.zeros(1, dtype=torch.bool)
    else:
        means, cov, Nk = gaussian_m_step(X, onehot, reg_var, block_mask)
        empty = Nk == 0
    if empty.any():
        # an empty cluster starts from the whole data set
        g_mean, g_cov, _ = gaussian_m_step(X, torch.ones(1, 1, X.shape[0], dtype=dtype), reg_var, block_mask)
        means = torch.where(empty.unsqueeze(-1), g_mean[0], means)
        cov = torch.where(empty[..., None, None], g_cov[0], cov)
    scale_tril = _cholesky(cov, "initialisation")
    splits = torch.cumsum(lengths, 0)[:-1].tolist()
    default_mean = float(lengths.double().mean()) / K
    offdiag = ~torch.eye(K, dtype=torch.bool)
    log_init, log_trans, dmean, dstd, log_end = [], [], [], [], []
    for r in range(R):
        paths = torch.tensor_split(labels[r], splits)
        durs, cut, trans, first = _duration_and_transition_counts(paths, K, dtype, count_last=False)
        m, s = _moments_from_runs(durs, cut, default_mean, min_std, dtype)
        dmean.append(m)
        dstd.append(s)
        trans = trans + offdiag.to(dtype)
        if end:
            log_end.append(_end_log_prob(_last_counts(paths, K, dtype) + 1, trans.sum(-1), None))
        log_trans.append(_row_log_normalise(trans * offdiag, _offdiag_uniform(K, (), dtype)).masked_fill(~offdiag, float("-inf")))
        log_init.append(((first + 1) / (first + 1).sum()).log())
    params = Params(torch.stack(log_init), torch.stack(log_trans), torch.stack(dmean), torch.stack(dstd), means,
                    scale_tril, torch.stack(log_end) if end else None)
    return prior.apply_masks(params) if prior is not None else params


def _padded_emissions(packed: PackedDemos, means: Tensor, scale_tril: Tensor) -> Tensor:
    """(R, N, Tmax, K) emission log-densities of every demo; padding is ignored through lengths.

    A few restarts at a time (as :func:`gaussian_stats`): the (K, n, M) deviations of one chunk
    stay in cache instead of a fresh (R, K, n, M) buffer per temporary; the same numbers."""
    batch, (K, n), M = means.shape[:-2], means.shape[-2:], packed.X.shape[0]
    flat_m, flat_l = means.reshape(-1, K, n), scale_tril.reshape(-1, K, n, n)
    step = max(1, _STATS_CHUNK // max(1, K * M * n))
    parts = [emission_log_prob(packed.X, flat_m[i:i + step], flat_l[i:i + step])[..., packed.index, :]
             for i in range(0, flat_m.shape[0], step)]
    out = torch.cat(parts) if len(parts) != 1 else parts[0]
    return out.view(*batch, *packed.index.shape, K)


def _flat_weights(packed: PackedDemos, gamma: Tensor) -> Tensor:
    """(R, N, Tmax, K) marginals → (R, K, M) point weights in the order of X."""
    return gamma[:, packed.valid].transpose(-1, -2)


# ---------------------------------------------------------------------- E-step emission weights


class Anneal(NamedTuple):
    """Deterministic annealing of the E-step emission weight (Ueda & Nakano 1998), for ``fit(emission_weight=...)``.

    EM runs at ``levels`` weights rising geometrically from ``start`` to 1,
    ``w_l = start^(1 − l / (levels − 1))`` for l = 0 … levels − 1, each level from the parameters
    of the one before and to convergence (``tol``, at most ``max_iter`` iterations per level).
    The last level is plain EM, so the result is a (local) maximum-likelihood fit: the tempered
    levels only choose which basin EM ends in. ``start``: a float in (0, 1], "auto" or a dict
    group → float / "auto" (each group's weight rises to 1).
    """

    start: Union[float, str, Mapping] = "auto"
    levels: int = 4


class EmissionWeights(NamedTuple):
    """E-step emission weights resolved for a batch of R restarts (what :func:`run_em` takes).

    schedule (R, L, G): the weight of each of G groups at each of L annealing levels (L = 1: a
    fixed weight; a row with fewer levels than L repeats its last one). groups: None (G = 1, the
    weight multiplies the whole emission log-density) or an ordered dict name → dimension indices
    of the model's covariance blocks (the log-density of a block-diagonal Gaussian is the sum of
    one term per block; each term is multiplied by its group's weight). specs: per row, the
    resolved setting, reported as :attr:`FitResult.emission_weight`.
    """

    schedule: Tensor
    groups: Optional[Dict[str, List[int]]]
    specs: list


def _check_weight(value, what: str, auto: float) -> float:
    if isinstance(value, str):
        if value != "auto":
            raise ValueError(f"{what} must be a float in (0, 1], 'auto' or an Anneal; got {value!r}")
        return auto
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{what} must be a float in (0, 1], 'auto', a dict group -> weight or an Anneal; "
                        f"got {type(value).__name__}")
    value = float(value)
    if not (0.0 < value <= 1.0):
        raise ValueError(f"{what} must be a float in (0, 1]; got {value}")
    return value


def emission_weight_schedule(spec, groups: Mapping[str, Sequence[int]], block: bool, n_states: int,
                             mean_length: float):
    """One ``emission_weight`` setting of :meth:`HSMM.fit` as a (L, G) schedule.

    spec: a float w in (0, 1], "auto" (w = K / mean demo length, clipped to 1: about one sample's
    worth of evidence per segment), a dict group → w (groups not named keep w = 1; needs
    block-diagonal covariances, ``block``), or an :class:`Anneal`. Returns (schedule (L, G) float64,
    per_group: whether G counts the model's groups (else G = 1), the resolved setting).
    """
    auto = min(1.0, n_states / mean_length)
    levels = None
    if isinstance(spec, Anneal):
        levels = spec.levels
        if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
            raise ValueError(f"emission_weight=Anneal(levels=...) must be an int >= 2 (the last level is w = 1); "
                             f"got {levels!r}")
        spec = spec.start
    if isinstance(spec, Mapping):
        if not block:
            raise ValueError("emission_weight as a dict group -> weight needs block-diagonal covariances "
                             "(covariance='block'), so that the log-density splits into one term per group; "
                             "this model's groups share one full covariance block")
        unknown = [name for name in spec if name not in groups]
        if unknown:
            raise ValueError(f"emission_weight names unknown group(s) {unknown}; the model has groups {list(groups)}")
        w = torch.tensor([_check_weight(spec.get(name, 1.0), f"emission_weight[{name!r}]", auto) for name in groups],
                         dtype=torch.float64)
        resolved = {name: float(v) for name, v in zip(groups, w)}
        per_group = True
    else:
        w = torch.tensor([_check_weight(spec, "emission_weight", auto)], dtype=torch.float64)
        resolved = float(w[0])
        per_group = False
    if levels is None:
        return w[None], per_group, resolved
    frac = torch.linspace(1.0, 0.0, levels, dtype=torch.float64)[:, None]
    schedule = w[None] ** frac
    schedule[-1] = 1.0  # exactly plain EM at the end
    return schedule, per_group, Anneal(resolved, levels)


def _weighted_emissions(packed: PackedDemos, means: Tensor, scale_tril: Tensor, weights: Optional[Tensor],
                        groups: Optional[Dict[str, List[int]]]) -> Tensor:
    """(R, N, Tmax, K) emission log-densities multiplied by the E-step weights (R, G) (None: untempered)."""
    if weights is None:
        return _padded_emissions(packed, means, scale_tril)
    if groups is None:
        return _padded_emissions(packed, means, scale_tril) * weights[:, 0, None, None, None]
    cov = scale_tril @ scale_tril.transpose(-1, -2)
    out = 0.0
    for g, dims in enumerate(groups.values()):
        idx = torch.tensor(dims)
        Lg = torch.linalg.cholesky(cov[..., idx[:, None], idx[None, :]])
        part = emission_log_prob(packed.X[:, idx], means[..., idx], Lg)[..., packed.index, :]
        out = out + weights[:, g, None, None, None] * part
    return out


def _reseed_collapsed(X, means, cov, Nk, threshold, generator, global_cov, restarts):
    """Move states whose total weight fell below ``threshold`` to random data points, with a warning."""
    collapsed = Nk < threshold
    if not collapsed.any():
        return means, cov, collapsed
    idx = collapsed.nonzero().tolist()
    named = [(int(restarts[r]), k) for r, k in idx]
    warnings.warn(f"{len(idx)} state(s) lost their weight, as (restart, state): {named[:5]}; "
                  "re-seeded at random data points", RuntimeWarning, stacklevel=6)
    picks = torch.randint(X.shape[0], (len(idx),), generator=generator)
    means = means.clone()
    cov = cov.clone()
    for (r, k), p in zip(idx, picks.tolist()):
        means[r, k] = X[p]
        cov[r, k] = global_cov
    return means, cov, collapsed


class Stats(NamedTuple):
    """Expected sufficient statistics of one E-step, summed over demos (pomegranate's ``summarize``).

    Every field carries the leading (restart) dimension R.
    log_likelihood (R,) total log p(demos); weight (R, K) N_k = Σ_t γ_tk; mean (R, K, n) weighted
    means x̄_k; cov (R, K, n, n) weighted covariances S_k / N_k (full, unregularised); init (R, K)
    expected first states; trans (R, K, K) expected switches (from, to); durations (R, K, Dmax)
    expected segment counts per duration, or None for the HMM procedure; ends (R, K) expected
    number of demos ending in each state (the last step's marginals), the end event's statistic.
    """

    log_likelihood: Tensor
    weight: Tensor
    mean: Tensor
    cov: Tensor
    init: Tensor
    trans: Tensor
    durations: Optional[Tensor]
    ends: Optional[Tensor] = None

    def index(self, idx) -> "Stats":
        return Stats(*(None if p is None else p[idx] for p in self))


def _posterior(packed: PackedDemos, params: Params, max_duration: int, censored: bool,
               weights: Optional[Tensor] = None, groups: Optional[Dict[str, List[int]]] = None,
               duration_tol: Optional[float] = None):
    """Forward-backward of every restart; ``weights`` (R, G) temper the emissions (E-step only);
    ``duration_tol``: the duration band of :func:`~torchhsmm.messages.forward_backward`."""
    log_emit = _weighted_emissions(packed, params.means, params.scale_tril, weights, groups)
    log_dur = gaussian_log_durations(params.dur_mean, params.dur_std, max_duration)
    R = params.log_init.shape[0]
    log_end = None if params.log_end is None else params.log_end[:, None]
    return forward_backward(params.log_init[:, None], params.log_trans[:, None], log_dur[:, None], log_emit,
                            lengths=packed.lengths.expand(R, -1), censored=censored, log_end=log_end,
                            duration_tol=duration_tol)


def summarise(packed: PackedDemos, post) -> Stats:
    """:class:`Stats` from a batched (R, N, ...) posterior of every demo."""
    gamma = post.state_marginals
    Nk, mean, cov = gaussian_stats(packed.X, _flat_weights(packed, gamma))
    durations = getattr(post, "expected_durations", None)
    ends = last_marginals(gamma, packed.lengths.expand(gamma.shape[:2])).sum(1)
    return Stats(post.log_likelihood.sum(-1), Nk, mean, cov, gamma[:, :, 0, :].sum(1),
                 post.expected_transitions.sum(1), None if durations is None else durations.sum(1), ends)


def e_step(packed: PackedDemos, params: Params, max_duration: int, censored: bool = True,
           duration_tol: Optional[float] = None) -> Stats:
    """E-step of HSMM EM for every restart of ``params`` (leading dimension R): one forward-backward,
    on each state's duration band (``duration_tol`` as in :func:`~torchhsmm.messages.forward_backward`;
    the default is exact to the dtype, 0 the full Dmax table)."""
    return summarise(packed, _posterior(packed, params, max_duration, censored, duration_tol=duration_tol))


def m_step(stats: Stats, prev: Params, reg_var: Optional[Tensor] = None, block_mask: Optional[Tensor] = None,
           min_dur_std: float = 1.0, prior=None, reseed=None) -> Params:
    """M-step of HSMM EM from :class:`Stats` (pomegranate's ``from_summaries``, dynamax's ``m_step``).

    Either the Tikhonov term of eq. (19) (``reg_var`` (n,) σ_g² per dimension, ``block_mask``)
    or a conjugate prior (``prior``, a :class:`torchhsmm.bayes.HSMMPrior`: the MAP update). ``prev``
    (R restarts) supplies what the statistics cannot decide: the transition row of a state that was
    never left and the duration of a state never visited (Tikhonov only; a prior decides those by its
    mode). ``reseed(means, cov, N_k) -> (means, cov)`` may replace collapsed states (Tikhonov only).
    With ``prev.log_end`` set, the end probabilities are re-estimated too (:func:`end_m_step`).
    """
    if prior is not None:
        if reg_var is not None:
            raise ValueError("m_step takes either reg_var (eq. 19) or prior, not both")
        return prior.map_update(stats, prev)
    K = stats.weight.shape[-1]
    cov = tikhonov_covariance(stats.cov, reg_var, block_mask)
    means = stats.mean
    if reseed is not None:
        means, cov = reseed(means, cov, stats.weight)
    L = _cholesky(cov, "M-step")
    log_init = (stats.init / stats.init.sum(-1, keepdim=True)).log()
    log_trans = _row_log_normalise(stats.trans, prev.log_trans)
    if stats.durations is None:  # HMM with self-loops: prev carries the (stay-including) matrix
        return Params(log_init, log_trans, prev.dur_mean, prev.dur_std, means, L, prev.log_end)
    log_trans = log_trans.masked_fill(torch.eye(K, dtype=torch.bool), float("-inf"))
    dmean, dstd, seg = duration_moments(stats.durations, min_dur_std)
    # a state that was never visited keeps its duration (nothing to learn it from)
    dmean = torch.where(seg > 0, dmean, prev.dur_mean)
    dstd = torch.where(seg > 0, dstd, prev.dur_std)
    return Params(log_init, log_trans, dmean, dstd, means, L, end_m_step(stats, prev))


def run_em(packed: PackedDemos, params: Params, max_duration: int, reg_var: Optional[Tensor], block_mask, max_iter: int,
           tol: float, generator: torch.Generator, procedure: str = "hsmm", min_dur_std: float = 1.0,
           censored: bool = True, verbose: bool = False, prior=None,
           emission_weights: Optional[EmissionWeights] = None, accelerate: bool = False,
           duration_tol: Optional[float] = None) -> FitResult:
    """EM over all restarts at once; converged restarts leave the batch.

    With ``prior`` (HSMM procedure only) this is MAP-EM: the M-step is the prior's MAP update, no
    state is re-seeded, and the objective recorded in ``history`` is (log-likelihood + log-prior)
    per point. Convergence: ``|ΔL| ≤ tol · |L|`` for that objective per point L (relative tolerance),
    over one EM step (consecutive ``history`` entries), the same criterion as eq. 19's EM on its
    log-likelihood.
    ``accelerate`` (MAP-EM only, no tempering): SQUAREM steps (:mod:`torchhsmm.bayes.squarem`)
    between EM steps; an extrapolated point enters ``history`` only when its objective is at least
    the last entry's (so ``history`` never decreases), a rejected one costs an E-step (counted in
    ``n_iter``) and EM continues from the plain step. Convergence is tested on the EM steps only
    (the gain of an extrapolation is not an EM step's change). The fixed points are those of EM.
    A restart whose log-likelihood becomes −inf is dropped (a RuntimeWarning says how many and
    why; ``FitResult.dropped``); only when every restart is dropped does EM raise.

    ``emission_weights`` (HSMM procedure only; :class:`EmissionWeights`) multiply the emission
    log-densities of the E-step by w (per group): the posterior is ∝ p(z) p(x | z)^w, and the
    (untempered) M-step maximises E_q[log p(z)] + w E_q[log p(x | z)] exactly (w scales the
    emission term only, so its maximiser is unchanged). EM is then monotone in the *tempered*
    log-likelihood ``log Σ_z p(z) p(x | z)^w`` (the forward-backward normaliser), which is what
    ``history`` holds; it is not maximum likelihood. Under MAP-EM the emission log-prior of each
    group is weighted by the same w (the MAP update is exact for that objective). Annealing
    schedules move a restart to its next level when it converges (or after ``max_iter``
    iterations at a level); the last level is w = 1. ``FitResult.log_likelihood`` is always the
    untempered log-likelihood of the final parameters.

    ``duration_tol`` (HSMM procedure): the E-step's duration band
    (:func:`~torchhsmm.messages.forward_backward`); None, the default, is exact to the dtype.
    """
    from tqdm.auto import tqdm

    X, lengths = packed.X, packed.lengths
    R, K = params.log_init.shape
    M = X.shape[0]
    dtype = X.dtype
    hmm = procedure == "hmm-then-count"
    if prior is not None and hmm:
        raise ValueError("prior works with procedure='hsmm' only; got procedure='hmm-then-count'")
    tempered = emission_weights is not None and not bool((emission_weights.schedule == 1).all())
    if accelerate and (prior is None or tempered):
        raise ValueError("accelerate=True needs MAP-EM (a prior: its log-posterior is the objective that accepts or "
                         "rejects a step) without tempering (emission_weight 1); got "
                         + ("no prior" if prior is None else "emission weights != 1"))
    if tempered and hmm:
        raise ValueError("emission_weight != 1 works with procedure='hsmm' only; got procedure='hmm-then-count'")
    if tempered:
        schedule = emission_weights.schedule.to(dtype)
        if schedule.shape[0] != R:
            raise ValueError(f"emission_weights.schedule has {schedule.shape[0]} rows; expected one per restart ({R})")
        n_levels = schedule.shape[1]
        # a row's last level: later ones repeat it (padding of a shorter schedule)
        changed = (schedule[:, 1:] != schedule[:, :-1]).any(-1)
        last_level = (changed * torch.arange(1, n_levels)).amax(-1) if n_levels > 1 else torch.zeros(R, dtype=torch.long)
        w_groups = emission_weights.groups
    else:
        n_levels, last_level = 1, torch.zeros(R, dtype=torch.long)
    level = torch.zeros(R, dtype=torch.long)  # annealing level of each restart
    at_level = torch.zeros(R, dtype=torch.long)  # iterations run at that level
    history_level: List[List[int]] = [[] for _ in range(R)]
    if prior is None:
        _, g_cov, _ = gaussian_m_step(X, torch.ones(1, 1, M, dtype=dtype), reg_var, block_mask)
        g_cov = g_cov[0, 0]
        collapse_threshold = 1e-6 * M / K + torch.finfo(dtype).eps
    if hmm:
        # HMM with self-loops: expected stay probability from the initial mean durations
        stay = (1.0 - 1.0 / params.dur_mean.clamp_min(1.0 + 1e-6)).log()
        leave = (1.0 - stay.exp()).log()
        log_A = (params.log_trans + leave.unsqueeze(-1)).clone()
        log_A.diagonal(dim1=-2, dim2=-1).copy_(stay)
        state = [params.log_init, log_A, params.dur_mean, params.dur_std, params.means, params.scale_tril, None]
    else:
        state = list(params)
    history: List[List[float]] = [[] for _ in range(R)]
    converged = torch.zeros(R, dtype=torch.bool)
    decreased = torch.zeros(R, dtype=torch.bool)
    dropped = torch.zeros(R, dtype=torch.bool)
    n_iter = torch.zeros(R, dtype=torch.long)
    final_ll = torch.full((R,), float("-inf"), dtype=dtype)
    final_lp = torch.zeros(R, dtype=dtype)
    active = torch.arange(R)
    if accelerate:
        from .bayes.squarem import STEP_FACTOR, extrapolate

        # per restart: 0 at an accepted point θ0 (the next one is θ1 = M(θ0)), 1 at θ1 (the next
        # is θ' extrapolated from θ0, θ1, θ2 = M(θ1)), 2 at θ' (accept it, or fall back to θ2)
        phase = torch.zeros(R, dtype=torch.long)
        step_max = torch.ones(R, dtype=dtype)
        alpha_used = torch.full((R,), -1.0, dtype=dtype)
        theta0 = [None if p is None else p.clone() for p in state]
        theta1 = [None if p is None else p.clone() for p in state]
        theta2 = [None if p is None else p.clone() for p in state]
    bar = tqdm(total=max_iter, desc=f"EM ({procedure}, {R} restarts)", disable=not verbose, leave=False)
    lengths_b = lengths.expand(1, -1)
    for it in range(max_iter * n_levels):
        cur = Params(*(None if p is None else p[active] for p in state))
        w_cur = schedule[active, level[active]] if tempered else None  # (A, G)
        if hmm:
            log_emit = _padded_emissions(packed, cur.means, cur.scale_tril)
            post = hmm_forward_backward(cur.log_init[:, None], cur.log_trans[:, None], log_emit,
                                        lengths=lengths_b.expand(len(active), -1))
        else:
            post = _posterior(packed, cur, max_duration, censored, w_cur, w_groups if tempered else None, duration_tol)
        ll = post.log_likelihood.sum(-1)  # tempered when tempered
        finite = torch.isfinite(ll)
        trial = (phase[active] == 2) if accelerate else torch.zeros(len(active), dtype=torch.bool)
        if accelerate and (trial & ~finite).any():
            # an extrapolated point the data cannot have: a rejected step, not a dropped restart
            finite = finite | trial
        if not finite.all():
            # zero likelihood under one restart's parameters: drop that restart, not the whole fit
            dropped[active[~finite]] = True
            final_ll[active[~finite]] = float("-inf")
            if bool(dropped.all()):
                raise ValueError("the data has zero likelihood under the current parameters of every restart (a demo "
                                 "longer than max_duration × n_states allows, or one that cannot end under "
                                 f"censored=False?); got log-likelihood {ll.tolist()}")
            if not finite.any():
                break
            keep_finite = finite.nonzero().flatten()
            post = type(post)(*(p[keep_finite] for p in post))
            cur, ll, active = cur.index(keep_finite), ll[keep_finite], active[keep_finite]
            w_cur = w_cur[keep_finite] if tempered else None
            trial = trial[keep_finite]
        if prior is None:
            lp = torch.zeros_like(ll)
        elif tempered:
            lp = prior.log_prob(cur, block_weights={name: w_cur[:, list(w_groups).index(name) if w_groups else 0]
                                                    for name in prior.blocks})
        else:
            lp = prior.log_prob(cur)
        objective = ll + lp
        done = torch.zeros(len(active), dtype=torch.bool)
        rejected = torch.zeros(len(active), dtype=torch.bool)
        for i, r in enumerate(active.tolist()):
            value = objective[i].item() / M
            conv = False
            if accelerate and trial[i]:
                phase[r] = 0  # θ' accepted: the new θ0; rejected: θ2 is the next point, the new θ0
                if not (value >= history[r][-1]):  # also rejects NaN
                    rejected[i] = True
                    step_max[r] = max(1.0, float(step_max[r]) / STEP_FACTOR)
                    at_level[r] += 1
                    n_iter[r] = it + 1
                    if at_level[r] >= max_iter:  # out of iterations: end at the last accepted point, θ1
                        done[i] = True
                        for p, q in zip(state, theta1):
                            if p is not None:
                                p[r] = q[r]
                    continue
                if float(alpha_used[r]) == -float(step_max[r]):
                    step_max[r] = float(step_max[r]) * STEP_FACTOR
            if at_level[r] > 0:  # the objective changes with the level: compare within one only
                prev = history[r][-1]
                delta = value - prev
                if delta < -1e-9 * max(1.0, abs(prev)):
                    decreased[r] = True
                # the criterion is one EM step's change: an extrapolated point's gain is not one
                conv = abs(delta) <= tol * abs(prev) and not (accelerate and trial[i])
            history[r].append(value)
            history_level[r].append(int(level[r]))
            at_level[r] += 1
            final_ll[r] = ll[i]
            final_lp[r] = lp[i]
            n_iter[r] = it + 1
            if conv or at_level[r] >= max_iter:
                if level[r] < last_level[r]:
                    level[r] += 1
                    at_level[r] = 0
                else:
                    done[i] = True
                    converged[r] = conv
        bar.update(1)
        bar.set_postfix(active=int((~done).sum()), best=f"{max(h[-1] for h in history if h):.4f}")
        keep = ~done
        if not keep.any():
            break
        if accelerate and (keep & rejected).any():
            # a rejected θ': EM continues from θ2 = M(θ1), already computed
            back = active[keep & rejected]
            for p, q in zip(state, theta2):
                if p is not None:
                    p[back] = q[back]
            keep = keep & ~rejected
        if accelerate:
            active = active[~done]
            if not keep[~done].any():
                continue  # only fall-backs left: their θ2 is evaluated next
            post = type(post)(*(p[~done] for p in post))
            cur, keep = cur.index((~done).nonzero().flatten()), keep[~done]
        # ---- M-step for the restarts still running
        sel = keep.nonzero().flatten()
        rows = active[sel]
        stats = summarise(packed, type(post)(*(p[sel] for p in post)))
        if prior is not None:
            new = m_step(stats, cur.index(sel), prior=prior)
        else:
            def reseed(means, cov, Nk):
                means, cov, _ = _reseed_collapsed(X, means, cov, Nk, collapse_threshold, generator, g_cov, rows)
                return means, cov
            new = m_step(stats, cur.index(sel), reg_var, block_mask, min_dur_std, reseed=reseed)
        if accelerate:
            ph = phase[rows]
            at0, at1 = rows[ph == 0], rows[ph == 1]
            for p0, p1, p2, c, v in zip(theta0, theta1, theta2, cur.index(sel), new):
                if p0 is not None:
                    p0[at0] = c[ph == 0]  # the accepted point just evaluated, and its EM step
                    p1[at0] = v[ph == 0]
                    p2[at1] = v[ph == 1]
            if len(at1):
                t0, t1, t2 = (Params(*(None if p is None else p[at1] for p in th)) for th in (theta0, theta1, theta2))
                t_new, alpha = extrapolate(t0, t1, t2, step_max[at1])
                alpha_used[at1] = alpha
                # the plain step at the maximum step length counts as accepted at it (θ2 never loses)
                grow = (alpha == -1.0) & (step_max[at1] == 1.0)
                step_max[at1[grow]] = STEP_FACTOR
                # α = −1 is the plain step θ2: evaluate it as the next accepted point
                phase[at1] = torch.where(alpha == -1.0, 0, 2)
                new = Params(*(None if v is None else v.clone() for v in new))
                for v, t in zip(new, t_new):
                    if v is not None:
                        v[ph == 1] = t
            phase[rows[ph == 0]] = 1
        for p, v in zip(state, new):
            if p is not None:
                p[rows] = v
        active = active[sel] if not accelerate else active
    bar.close()

    if dropped.any():
        warnings.warn(f"{int(dropped.sum())} of {R} restart(s) dropped, {dropped.nonzero().flatten().tolist()}: their "
                      "log-likelihood was -inf (the data has zero likelihood under their parameters); the fit "
                      "selects among the others", RuntimeWarning)
    if hmm:
        state = _count_from_viterbi(packed, [state[0], state[1], state[4], state[5]], max_duration, min_dur_std,
                                    end=params.log_end is not None)
    result_params = Params(*state)
    score = final_ll + final_lp
    best = int(score.argmax())
    objective_name = "log-likelihood + log-prior" if prior is not None else "log-likelihood"
    log_lik, log_prior = final_ll, final_lp
    specs = emission_weights.specs if emission_weights is not None else None
    if tempered:
        final_w = schedule[torch.arange(R), level]
        if (final_w != 1).any():
            objective_name = "tempered log-likelihood" + (" + tempered log-prior" if prior is not None else "")
        log_lik = demo_log_likelihoods(packed, result_params, max_duration, censored).sum(-1).masked_fill(dropped, float("-inf"))
        if prior is not None:
            log_prior = prior.log_prob(result_params)
    return FitResult(best, log_lik, history, n_iter, converged, decreased, result_params,
                     log_prior if prior is not None else None, dropped=dropped, objective=objective_name,
                     objective_value=score, emission_weight=specs,
                     history_level=history_level if tempered and n_levels > 1 else None)


def demo_log_likelihoods(packed: PackedDemos, params: Params, max_duration: int, censored: bool) -> Tensor:
    """(R, N) untempered log p(y_n) of every demo under every restart's parameters (one forward
    pass, with the end event when ``params`` has one)."""
    log_emit = _padded_emissions(packed, params.means, params.scale_tril)
    log_dur = gaussian_log_durations(params.dur_mean, params.dur_std, max_duration)
    R = params.log_init.shape[0]
    log_end = None if params.log_end is None else params.log_end[:, None]
    out = filter_messages(params.log_init[:, None], params.log_trans[:, None], log_dur[:, None], log_emit,
                          lengths=packed.lengths.expand(R, -1), censored=censored, log_end=log_end)
    return out.log_likelihood


def _count_from_viterbi(packed: PackedDemos, state, max_duration: int, min_std: float, end: bool = False):
    """Second half of "hmm-then-count": durations, transitions (and with ``end`` the end
    probabilities: demos ending in a state over those plus the switches out of it) from per-demo
    Viterbi runs."""
    log_init, log_A, means, L = state
    R, K = log_init.shape
    dtype = means.dtype
    log_emit = _padded_emissions(packed, means, L)
    paths = hmm_viterbi(log_init[:, None], log_A[:, None], log_emit, lengths=packed.lengths.expand(R, -1)).path
    offdiag = ~torch.eye(K, dtype=torch.bool)
    default_mean = float(packed.lengths.double().mean()) / K
    log_trans, dmean, dstd, log_end = [], [], [], []
    for r in range(R):
        demos = [paths[r, n, : int(packed.lengths[n])] for n in range(paths.shape[1])]
        durs, cut, trans, _ = _duration_and_transition_counts(demos, K, dtype, count_last=False)
        if end:
            log_end.append(_end_log_prob(_last_counts(demos, K, dtype), trans.sum(-1), None))
        m, s = _moments_from_runs(durs, cut, default_mean, min_std, dtype)
        dmean.append(m)
        dstd.append(s)
        log_trans.append(_row_log_normalise(trans * offdiag, _offdiag_uniform(K, (), dtype)).masked_fill(~offdiag, float("-inf")))
    return [log_init, torch.stack(log_trans), torch.stack(dmean), torch.stack(dstd), means, L,
            torch.stack(log_end) if end else None]
