"""EM for the explicit-duration HSMM, with restarts as a batch dimension.

Split as "summarise" (E-step: expected sufficient statistics from :func:`forward_backward`) and
"from summaries" (M-step). Emission covariances get the Tikhonov term of paper eq. (19),
``Σ ← Σ + σ_g² I`` per dimension group, at every M-step (σ is a standard deviation).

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

__all__ = ["Params", "FitResult", "PackedDemos", "pack_demos", "gaussian_m_step", "run_em",
           "params_from_labels"]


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
    heldout: with ``select="heldout"``, the :class:`~torchhsmm.selection.HeldoutScores` of every
        restart; None otherwise.
    """

    best: int
    log_likelihood: Tensor
    history: List[List[float]]
    n_iter: Tensor
    converged: Tensor
    decreased: Tensor
    params: Params
    heldout: Optional[object] = None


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


def gaussian_m_step(X: Tensor, weights: Tensor, reg_var: Tensor, block_mask: Optional[Tensor]):
    """Weighted means and covariances with the Tikhonov term of eq. (19).

    Shapes: X (M, n); weights (..., K, M); reg_var (n,) = σ_g² per dimension;
    block_mask (n, n) bool keeping the within-group blocks, or None for full covariances.
    Returns means (..., K, n), covariances (..., K, n, n), total weights (..., K).
    """
    Nk = weights.sum(-1)
    safe = Nk.clamp_min(torch.finfo(X.dtype).tiny).unsqueeze(-1)
    means = (weights @ X) / safe
    diff = X - means.unsqueeze(-2)  # (..., K, M, n)
    cov = (diff * weights.unsqueeze(-1)).transpose(-1, -2) @ diff / safe.unsqueeze(-1)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    if block_mask is not None:
        cov = cov * block_mask
    cov = cov + torch.diag_embed(reg_var.expand_as(means))
    return means, cov, Nk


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


def params_from_labels(packed: PackedDemos, labels: Tensor, K: int, reg_var: Tensor, block_mask, min_std: float) -> Params:
    """Initial parameters of every restart from hard labels (R, M).

    Emissions from the labelled points (M-step with one-hot weights), durations and
    transitions from the label runs of each demo, with one pseudo-count per off-diagonal entry.
    """
    X, lengths = packed.X, packed.lengths
    dtype = X.dtype
    R = labels.shape[0]
    onehot = torch.nn.functional.one_hot(labels, K).to(dtype).transpose(-1, -2)  # (R, K, M)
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
    return Params(torch.stack(log_init), torch.stack(log_trans), torch.stack(dmean), torch.stack(dstd), means, scale_tril)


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
                  "re-seeded at random data points", RuntimeWarning, stacklevel=4)
    picks = torch.randint(X.shape[0], (len(idx),), generator=generator)
    means = means.clone()
    cov = cov.clone()
    for (r, k), p in zip(idx, picks.tolist()):
        means[r, k] = X[p]
        cov[r, k] = global_cov
    return means, cov, collapsed


def run_em(packed: PackedDemos, params: Params, max_duration: int, reg_var: Tensor, block_mask, max_iter: int,
           tol: float, generator: torch.Generator, procedure: str = "hsmm", min_dur_std: float = 1.0,
           censored: bool = True, verbose: bool = True) -> FitResult:
    """EM over all restarts at once; converged restarts leave the batch.

    Convergence: ``|ΔL| ≤ tol · |L|`` for the mean log-likelihood per point L (relative tolerance).
    """
    from tqdm.auto import tqdm

    X, lengths = packed.X, packed.lengths
    R, K = params.log_init.shape
    M = X.shape[0]
    dtype = X.dtype
    _, g_cov, _ = gaussian_m_step(X, torch.ones(1, 1, M, dtype=dtype), reg_var, block_mask)
    g_cov = g_cov[0, 0]
    collapse_threshold = 1e-6 * M / K + torch.finfo(dtype).eps
    hmm = procedure == "hmm-then-count"
    if hmm:
        # HMM with self-loops: expected stay probability from the initial mean durations
        stay = (1.0 - 1.0 / params.dur_mean.clamp_min(1.0 + 1e-6)).log()
        leave = (1.0 - stay.exp()).log()
        log_A = (params.log_trans + leave.unsqueeze(-1)).clone()
        log_A.diagonal(dim1=-2, dim2=-1).copy_(stay)
        state = [params.log_init, log_A, params.means, params.scale_tril]
    else:
        state = list(params)
    history: List[List[float]] = [[] for _ in range(R)]
    converged = torch.zeros(R, dtype=torch.bool)
    decreased = torch.zeros(R, dtype=torch.bool)
    n_iter = torch.zeros(R, dtype=torch.long)
    final_ll = torch.full((R,), float("-inf"), dtype=dtype)
    active = torch.arange(R)
    bar = tqdm(total=max_iter, desc=f"EM ({procedure}, {R} restarts)", disable=not verbose, leave=False)
    lengths_b = lengths.expand(1, -1)
    for it in range(max_iter):
        cur = [p[active] for p in state]
        if hmm:
            log_init, log_A, means, L = cur
        else:
            log_init, log_trans, dmean, dstd, means, L = cur
        log_emit = _padded_emissions(packed, means, L)
        if hmm:
            post = hmm_forward_backward(log_init[:, None], log_A[:, None], log_emit, lengths=lengths_b.expand(len(active), -1))
        else:
            log_dur = gaussian_log_durations(dmean, dstd, max_duration)
            post = forward_backward(log_init[:, None], log_trans[:, None], log_dur[:, None], log_emit,
                                    lengths=lengths_b.expand(len(active), -1), censored=censored)
        ll = post.log_likelihood.sum(-1)
        if not torch.isfinite(ll).all():
            raise ValueError("the data has zero likelihood under the current parameters (a demo longer than "
                             f"max_duration × n_states allows?); got log-likelihood {ll.tolist()}")
        done = torch.zeros(len(active), dtype=torch.bool)
        for i, r in enumerate(active.tolist()):
            value = ll[i].item() / M
            if history[r]:
                prev = history[r][-1]
                delta = value - prev
                if delta < -1e-9 * max(1.0, abs(prev)):
                    decreased[r] = True
                if abs(delta) <= tol * abs(prev):
                    done[i] = True
            history[r].append(value)
            final_ll[r] = ll[i]
            n_iter[r] = it + 1
        converged[active[done]] = True
        bar.update(1)
        bar.set_postfix(active=int((~done).sum()), best=f"{max(h[-1] for h in history if h):.4f}")
        keep = ~done
        if it == max_iter - 1 or not keep.any():
            break
        # ---- M-step for the restarts still running
        sel = keep.nonzero().flatten()
        gamma = post.state_marginals[sel]
        w = _flat_weights(packed, gamma)
        rows = active[sel]
        means_new, cov, Nk = gaussian_m_step(X, w, reg_var, block_mask)
        means_new, cov, _ = _reseed_collapsed(X, means_new, cov, Nk, collapse_threshold, generator, g_cov, rows)
        L_new = _cholesky(cov, "M-step")
        init_counts = gamma[:, :, 0, :].sum(1)
        log_init_new = (init_counts / init_counts.sum(-1, keepdim=True)).log()
        trans_counts = post.expected_transitions[sel].sum(1)
        if hmm:
            log_A_new = _row_log_normalise(trans_counts, state[1][rows])
            for p, v in zip(state, (log_init_new, log_A_new, means_new, L_new)):
                p[rows] = v
        else:
            log_trans_new = _row_log_normalise(trans_counts, state[1][rows]).masked_fill(
                torch.eye(K, dtype=torch.bool), float("-inf"))
            dmean_new, dstd_new, seg = duration_moments(post.expected_durations[sel].sum(1), min_dur_std)
            # a state that was never visited keeps its duration (nothing to learn it from)
            dmean_new = torch.where(seg > 0, dmean_new, state[2][rows])
            dstd_new = torch.where(seg > 0, dstd_new, state[3][rows])
            for p, v in zip(state, (log_init_new, log_trans_new, dmean_new, dstd_new, means_new, L_new)):
                p[rows] = v
        active = active[sel]
    bar.close()

    if hmm:
        state = _count_from_viterbi(packed, state, max_duration, min_dur_std)
    result_params = Params(*state)
    best = int(final_ll.argmax())
    return FitResult(best, final_ll, history, n_iter, converged, decreased, result_params)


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
