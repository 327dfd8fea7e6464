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
"""

from __future__ import annotations

import math
import warnings
from typing import List, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from .duration import duration_moments, gaussian_log_durations
from .gaussian import emission_log_prob
from .messages import forward_backward, hmm_forward_backward, hmm_viterbi

__all__ = ["Params", "FitResult", "PackedDemos", "Stats", "pack_demos", "gaussian_stats", "tikhonov_covariance",
           "gaussian_m_step", "e_step", "summarise", "m_step", "run_em", "params_from_labels"]


class Params(NamedTuple):
    """HSMM parameters; every field may carry leading (restart) dimensions.

    log_init (..., K); log_trans (..., K, K) (from, to) with a -inf diagonal; dur_mean,
    dur_std (..., K) in steps; means (..., K, n); scale_tril (..., K, n, n) Cholesky factors.
    """

    log_init: Tensor
    log_trans: Tensor
    dur_mean: Tensor
    dur_std: Tensor
    means: Tensor
    scale_tril: Tensor

    def index(self, idx) -> "Params":
        return Params(*(p[idx] for p in self))


class FitResult(NamedTuple):
    """What :meth:`HSMM.fit` returns; every restart is kept.

    best: index of the selected restart (highest final log-likelihood, or with
        ``select="heldout"`` highest held-out predictive log-likelihood).
    log_likelihood: (R,) final total log-likelihood of each restart.
    history: R lists, mean log-likelihood per data point at each EM iteration.
    n_iter: (R,) iterations run; converged: (R,) bool; decreased: (R,) bool, True when the
        log-likelihood fell by more than rounding at some iteration (possible with eq. 19's
        regularisation or a re-seeded state, which make the M-step inexact).
    params: :class:`Params` of every restart, leading dimension R.
    log_prior: (R,) final log-prior of each restart under MAP-EM (``fit(prior=...)``), else None;
        then ``best`` maximises log-likelihood + log-prior and ``history`` holds that objective.
    heldout: with ``select="heldout"``, the :class:`~torchhsmm.selection.HeldoutScores` of every
        restart; None otherwise.
    dropped: (R,) bool, True for a restart EM dropped because its log-likelihood was −inf (the
        data impossible under its parameters, e.g. a demo that cannot end under
        ``censored=False``); warned about, its ``log_likelihood`` is −inf and it is never selected.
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
    diff = X - means.unsqueeze(-2)  # (..., K, M, n)
    cov = (diff * weights.unsqueeze(-1)).transpose(-1, -2) @ diff / safe.unsqueeze(-1)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    return Nk, means, cov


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
    trans = torch.zeros(K, K, dtype=dtype)
    first = torch.zeros(K, dtype=dtype)
    for path in paths:
        states, lengths = _runs(path)
        first[states[0]] += 1
        for i, (k, L) in enumerate(zip(states.tolist(), lengths.tolist())):
            (durs if (i + 1 < len(states) or count_last) else cut)[k].append(float(L))
        for a, b in zip(states[:-1].tolist(), states[1:].tolist()):
            trans[a, b] += 1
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


def params_from_labels(packed: PackedDemos, labels: Tensor, K: int, reg_var: Optional[Tensor], block_mask,
                       min_std: float, prior=None) -> Params:
    """Initial parameters of every restart from hard labels (R, M).

    Emissions from the labelled points (M-step with one-hot weights: eq. 19 with ``reg_var``, or
    the MAP update of ``prior``, whose mode also fills an empty cluster), durations and
    transitions from the label runs of each demo, with one pseudo-count per off-diagonal entry.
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
    log_init, log_trans, dmean, dstd = [], [], [], []
    for r in range(R):
        paths = torch.tensor_split(labels[r], splits)
        durs, cut, trans, first = _duration_and_transition_counts(paths, K, dtype, count_last=False)
        m, s = _moments_from_runs(durs, cut, default_mean, min_std, dtype)
        dmean.append(m)
        dstd.append(s)
        trans = trans + offdiag.to(dtype)
        log_trans.append(_row_log_normalise(trans * offdiag, _offdiag_uniform(K, (), dtype)).masked_fill(~offdiag, float("-inf")))
        log_init.append(((first + 1) / (first + 1).sum()).log())
    params = Params(torch.stack(log_init), torch.stack(log_trans), torch.stack(dmean), torch.stack(dstd), means,
                    scale_tril)
    return prior.apply_masks(params) if prior is not None else params


def _padded_emissions(packed: PackedDemos, means: Tensor, scale_tril: Tensor) -> Tensor:
    """(R, N, Tmax, K) emission log-densities of every demo; padding is ignored through lengths."""
    return emission_log_prob(packed.X, means, scale_tril)[..., packed.index, :]


def _flat_weights(packed: PackedDemos, gamma: Tensor) -> Tensor:
    """(R, N, Tmax, K) marginals → (R, K, M) point weights in the order of X."""
    return gamma[:, packed.valid].transpose(-1, -2)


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
    expected segment counts per duration, or None for the HMM procedure.
    """

    log_likelihood: Tensor
    weight: Tensor
    mean: Tensor
    cov: Tensor
    init: Tensor
    trans: Tensor
    durations: Optional[Tensor]

    def index(self, idx) -> "Stats":
        return Stats(*(None if p is None else p[idx] for p in self))


def _posterior(packed: PackedDemos, params: Params, max_duration: int, censored: bool):
    log_emit = _padded_emissions(packed, params.means, params.scale_tril)
    log_dur = gaussian_log_durations(params.dur_mean, params.dur_std, max_duration)
    R = params.log_init.shape[0]
    return forward_backward(params.log_init[:, None], params.log_trans[:, None], log_dur[:, None], log_emit,
                            lengths=packed.lengths.expand(R, -1), censored=censored)


def summarise(packed: PackedDemos, post) -> Stats:
    """:class:`Stats` from a batched (R, N, ...) posterior of every demo."""
    gamma = post.state_marginals
    Nk, mean, cov = gaussian_stats(packed.X, _flat_weights(packed, gamma))
    durations = getattr(post, "expected_durations", None)
    return Stats(post.log_likelihood.sum(-1), Nk, mean, cov, gamma[:, :, 0, :].sum(1),
                 post.expected_transitions.sum(1), None if durations is None else durations.sum(1))


def e_step(packed: PackedDemos, params: Params, max_duration: int, censored: bool = True) -> Stats:
    """E-step of HSMM EM for every restart of ``params`` (leading dimension R): one forward-backward."""
    return summarise(packed, _posterior(packed, params, max_duration, censored))


def m_step(stats: Stats, prev: Params, reg_var: Optional[Tensor] = None, block_mask: Optional[Tensor] = None,
           min_dur_std: float = 1.0, prior=None, reseed=None) -> Params:
    """M-step of HSMM EM from :class:`Stats` (pomegranate's ``from_summaries``, dynamax's ``m_step``).

    Either the Tikhonov term of eq. (19) (``reg_var`` (n,) σ_g² per dimension, ``block_mask``)
    or a conjugate prior (``prior``, a :class:`torchhsmm.bayes.HSMMPrior`: the MAP update). ``prev``
    (R restarts) supplies what the statistics cannot decide: the transition row of a state that was
    never left and the duration of a state never visited (Tikhonov only; a prior decides those by its
    mode). ``reseed(means, cov, N_k) -> (means, cov)`` may replace collapsed states (Tikhonov only).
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
        return Params(log_init, log_trans, prev.dur_mean, prev.dur_std, means, L)
    log_trans = log_trans.masked_fill(torch.eye(K, dtype=torch.bool), float("-inf"))
    dmean, dstd, seg = duration_moments(stats.durations, min_dur_std)
    # a state that was never visited keeps its duration (nothing to learn it from)
    dmean = torch.where(seg > 0, dmean, prev.dur_mean)
    dstd = torch.where(seg > 0, dstd, prev.dur_std)
    return Params(log_init, log_trans, dmean, dstd, means, L)


def run_em(packed: PackedDemos, params: Params, max_duration: int, reg_var: Optional[Tensor], block_mask, max_iter: int,
           tol: float, generator: torch.Generator, procedure: str = "hsmm", min_dur_std: float = 1.0,
           censored: bool = True, verbose: bool = True, prior=None) -> FitResult:
    """EM over all restarts at once; converged restarts leave the batch.

    With ``prior`` (HSMM procedure only) this is MAP-EM: the M-step is the prior's MAP update, no
    state is re-seeded, and the objective recorded in ``history`` is (log-likelihood + log-prior)
    per point. Convergence: ``|ΔL| ≤ tol · |L|`` for that objective per point L (relative tolerance).
    A restart whose log-likelihood becomes −inf is dropped (a RuntimeWarning says how many and
    why; ``FitResult.dropped``); only when every restart is dropped does EM raise.
    """
    from tqdm.auto import tqdm

    X, lengths = packed.X, packed.lengths
    R, K = params.log_init.shape
    M = X.shape[0]
    dtype = X.dtype
    hmm = procedure == "hmm-then-count"
    if prior is not None and hmm:
        raise ValueError("prior works with procedure='hsmm' only; got procedure='hmm-then-count'")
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
        state = [params.log_init, log_A, params.dur_mean, params.dur_std, params.means, params.scale_tril]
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
    bar = tqdm(total=max_iter, desc=f"EM ({procedure}, {R} restarts)", disable=not verbose, leave=False)
    lengths_b = lengths.expand(1, -1)
    for it in range(max_iter):
        cur = Params(*(p[active] for p in state))
        if hmm:
            log_emit = _padded_emissions(packed, cur.means, cur.scale_tril)
            post = hmm_forward_backward(cur.log_init[:, None], cur.log_trans[:, None], log_emit,
                                        lengths=lengths_b.expand(len(active), -1))
        else:
            post = _posterior(packed, cur, max_duration, censored)
        ll = post.log_likelihood.sum(-1)
        finite = torch.isfinite(ll)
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
        lp = prior.log_prob(cur) if prior is not None else torch.zeros_like(ll)
        objective = ll + lp
        done = torch.zeros(len(active), dtype=torch.bool)
        for i, r in enumerate(active.tolist()):
            value = objective[i].item() / M
            if history[r]:
                prev = history[r][-1]
                delta = value - prev
                if delta < -1e-9 * max(1.0, abs(prev)):
                    decreased[r] = True
                if abs(delta) <= tol * abs(prev):
                    done[i] = True
            history[r].append(value)
            final_ll[r] = ll[i]
            final_lp[r] = lp[i]
            n_iter[r] = it + 1
        converged[active[done]] = True
        bar.update(1)
        bar.set_postfix(active=int((~done).sum()), best=f"{max(h[-1] for h in history if h):.4f}")
        keep = ~done
        if it == max_iter - 1 or not keep.any():
            break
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
        for p, v in zip(state, new):
            p[rows] = v
        active = active[sel]
    bar.close()

    if dropped.any():
        warnings.warn(f"{int(dropped.sum())} of {R} restart(s) dropped, {dropped.nonzero().flatten().tolist()}: their "
                      "log-likelihood was -inf (the data has zero likelihood under their parameters); the fit "
                      "selects among the others", RuntimeWarning)
    if hmm:
        state = _count_from_viterbi(packed, [state[0], state[1], state[4], state[5]], max_duration, min_dur_std)
    result_params = Params(*state)
    score = final_ll + final_lp
    best = int(score.argmax())
    return FitResult(best, final_ll, history, n_iter, converged, decreased, result_params,
                     final_lp if prior is not None else None, dropped=dropped)


def _count_from_viterbi(packed: PackedDemos, state, max_duration: int, min_std: float):
    """Second half of "hmm-then-count": durations and transitions from per-demo Viterbi runs."""
    log_init, log_A, means, L = state
    R, K = log_init.shape
    dtype = means.dtype
    log_emit = _padded_emissions(packed, means, L)
    paths = hmm_viterbi(log_init[:, None], log_A[:, None], log_emit, lengths=packed.lengths.expand(R, -1)).path
    offdiag = ~torch.eye(K, dtype=torch.bool)
    default_mean = float(packed.lengths.double().mean()) / K
    log_trans, dmean, dstd = [], [], []
    for r in range(R):
        demos = [paths[r, n, : int(packed.lengths[n])] for n in range(paths.shape[1])]
        durs, cut, trans, _ = _duration_and_transition_counts(demos, K, dtype, count_last=False)
        m, s = _moments_from_runs(durs, cut, default_mean, min_std, dtype)
        dmean.append(m)
        dstd.append(s)
        log_trans.append(_row_log_normalise(trans * offdiag, _offdiag_uniform(K, (), dtype)).masked_fill(~offdiag, float("-inf")))
    return [log_init, torch.stack(log_trans), torch.stack(dmean), torch.stack(dstd), means, L]
