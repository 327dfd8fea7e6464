"""Explicit-duration HSMM message passing: forward filter, forward-backward and Viterbi.

Generative semantics (every function here follows them exactly):

* ``z_0 ~ init``; a segment of state ``k`` lasts ``d ∈ {1..Dmax}`` steps with probability
  ``exp(log_dur[k, d-1])``; the next segment's state ``j ≠ k`` is drawn from ``trans[k, j]``
  (the diagonal is structurally ``-inf``); every step ``t`` emits ``log_emit[t, z_t]``.
* ``censored=True``: the last segment is cut by the end of the data and contributes
  ``log Σ_{d ≥ ℓ} p_k(d)`` for its observed length ``ℓ``. ``censored=False``: it ends exactly at
  the last step.
* ``log_end`` (..., K), optional: an explicit end event (HTK-style exit). When a segment of ``k``
  ends, the skill ends with probability ``p_end[k]`` instead of switching, so every switch
  ``k → j`` carries ``(1 − p_end[k]) trans[k, j]`` and the last segment of the data (the one the
  recording ends in) carries ``p_end[k]``. ``log_end=None`` is the model without an end event
  (bit-for-bit the numbers of the functions without the argument). The end event is folded into
  what the kernels see (:func:`fold_end`): ``log(1 − p_end)`` into the transition rows, ``p_end``
  into the end weights of the last table, so the kernels are unchanged.

The recursions run over a residual-time "shift register" ``(k, r)``: state ``k`` with ``r`` steps
left including the current one (column ``r-1``). Per step this costs O(K·Dmax + K²) and is
vectorised over durations; batches carry any leading dimensions.

Numerics. The forward-backward pass works in *scaled probability space* (Rabiner's scaling):
the filtered table is renormalised at every step and the log normalisers are summed, so nothing
underflows over long sequences, structural zeros stay exact zeros (no ``log(p + eps)``), and the
cost is that of products instead of ``logaddexp``. The emission at each step is shifted by
``max_k [log_emit[t, k] + log p(z_t = k | y_<t)]`` (not by the bare emission maximum), so the
normalised table never collapses to zero when the only reachable states emit badly. Hypotheses
whose relative posterior weight drops below the floating-point range (≈ e⁻⁷⁰⁰ in float64) are
dropped, as in any scaled forward pass. Viterbi works in log space.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor

from . import kernels
from .kernels import emit_step, propagate  # noqa: F401  (public here since the first release)

__all__ = [
    "FilterResult",
    "Posterior",
    "ViterbiResult",
    "filter_messages",
    "forward_backward",
    "viterbi",
    "log_likelihood",
    "check_inputs",
    "check_end",
    "fold_end",
    "last_marginals",
    "emit_step",
    "propagate",
    "HMMPosterior",
    "hmm_forward_backward",
    "hmm_viterbi",
]


class FilterResult(NamedTuple):
    """Output of :func:`filter_messages`.

    log_likelihood: (...,) ``log p(y_0..y_{L-1})``.
    filtered: (..., T, K) ``p(z_t | y_0..y_t)``; zero at padded steps.
    log_increments: (..., T) ``log p(y_t | y_<t)``; zero at padded steps.
    """

    log_likelihood: Tensor
    filtered: Tensor
    log_increments: Tensor


class Posterior(NamedTuple):
    """Output of :func:`forward_backward`.

    log_likelihood: (...,) log p(y).
    state_marginals: (..., T, K) ``p(z_t = k | y)``; zero at padded steps.
    expected_transitions: (..., K, K) expected number of switches ``k → j`` (from, to).
    expected_durations: (..., K, Dmax) expected number of segments of state ``k`` lasting ``d``
        (column ``d-1``). With ``censored=True`` the last, cut segment of observed length ``ℓ``
        counts once, spread over ``d ≥ ℓ`` by its posterior ``p(d | d ≥ ℓ, y)``: the E-step of EM
        for right-censored durations.
    """

    log_likelihood: Tensor
    state_marginals: Tensor
    expected_transitions: Tensor
    expected_durations: Tensor


class ViterbiResult(NamedTuple):
    """Output of :func:`viterbi`.

    path: (..., T) int64 most probable state sequence; ``-1`` at padded steps.
    log_prob: (...,) ``log p(path, y)`` (joint, not conditional).
    """

    path: Tensor
    log_prob: Tensor


def check_inputs(log_init, log_trans, log_dur, log_emit, lengths=None, validate=False):
    """Validate message-passing inputs; returns ``(batch_shape, lengths or None)``.

    Raises ``TypeError``/``ValueError`` naming the argument, the expectation and what came.
    ``validate=True`` also checks that init, every transition row and every duration row
    normalise (to 1e-6 in float64, 1e-4 otherwise).
    """
    named = {"log_init": (log_init, 1), "log_trans": (log_trans, 2), "log_dur": (log_dur, 2), "log_emit": (log_emit, 2)}
    for name, (value, ndim) in named.items():
        if not isinstance(value, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(value).__name__}")
        if not value.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor; got dtype {value.dtype}")
        if value.ndim < ndim:
            raise ValueError(f"{name} must have at least {ndim} dimensions; got shape {tuple(value.shape)}")
        top = value.amax() if value.numel() else None  # one pass: amax propagates NaN and shows +inf
        if top is not None and (torch.isnan(top) or top == float("inf")):
            raise ValueError(f"{name} contains NaN or +inf; log-probabilities must be finite or -inf")
    K = log_init.shape[-1]
    if log_trans.shape[-2:] != (K, K):
        raise ValueError(f"log_trans has shape {tuple(log_trans.shape)}; expected (..., {K}, {K}) for K = {K} states")
    if log_dur.shape[-2] != K or log_dur.shape[-1] < 1:
        raise ValueError(f"log_dur has shape {tuple(log_dur.shape)}; expected (..., {K}, Dmax) with Dmax >= 1")
    if log_emit.shape[-1] != K:
        raise ValueError(f"log_emit has shape {tuple(log_emit.shape)}; expected (..., T, {K})")
    if log_emit.shape[-2] < 1:
        raise ValueError("log_emit has T = 0 time steps; expected T >= 1")
    diag = torch.diagonal(log_trans, dim1=-2, dim2=-1)
    if (diag != float("-inf")).any():
        raise ValueError("log_trans must have a -inf diagonal (an HSMM has no self-transitions); "
                         f"got diagonal values such as {diag[diag != float('-inf')].flatten()[:3].tolist()}")
    try:
        batch = torch.broadcast_shapes(log_init.shape[:-1], log_trans.shape[:-2], log_dur.shape[:-2], log_emit.shape[:-2])
    except RuntimeError:
        raise ValueError(
            "batch dimensions do not broadcast: log_init (..., K) "
            f"{tuple(log_init.shape)}, log_trans (..., K, K) {tuple(log_trans.shape)}, "
            f"log_dur (..., K, D) {tuple(log_dur.shape)}, log_emit (..., T, K) {tuple(log_emit.shape)}"
        ) from None
    T = log_emit.shape[-2]
    if lengths is not None:
        if not isinstance(lengths, Tensor):
            lengths = torch.as_tensor(lengths)
        if lengths.is_floating_point() or lengths.is_complex() or lengths.dtype == torch.bool:
            raise TypeError(f"lengths must be an integer tensor; got dtype {lengths.dtype}")
        if lengths.shape != batch:
            raise ValueError(f"lengths has shape {tuple(lengths.shape)}; expected the batch shape {tuple(batch)}")
        if lengths.numel() and (lengths.min() < 1 or lengths.max() > T):
            raise ValueError(f"lengths must lie in 1..T = {T}; got values from {int(lengths.min())} to {int(lengths.max())}")
        lengths = lengths.to(device=log_emit.device, dtype=torch.long)
    if validate:
        tol = 1e-6 if log_emit.dtype == torch.float64 else 1e-4
        rows = {
            "log_init": torch.logsumexp(log_init, -1),
            "log_dur": torch.logsumexp(log_dur, -1),
        }
        if K > 1:
            rows["log_trans"] = torch.logsumexp(log_trans, -1)
        for name, lse in rows.items():
            bad = lse.abs() > tol
            if bad.any():
                raise ValueError(f"{name} rows must normalise (logsumexp 0); got logsumexp {lse[bad].flatten()[0].item():.3g}")
    return batch, lengths


def check_end(log_end, K: int):
    """Validate an optional end term ``log_end`` (..., K) of log end probabilities (≤ 0, no NaN)."""
    if log_end is None:
        return None
    if not isinstance(log_end, Tensor) or not log_end.is_floating_point():
        raise TypeError(f"log_end must be None or a floating-point torch.Tensor; got {type(log_end).__name__}"
                        + (f" of dtype {log_end.dtype}" if isinstance(log_end, Tensor) else ""))
    if log_end.ndim < 1 or log_end.shape[-1] != K:
        raise ValueError(f"log_end has shape {tuple(log_end.shape)}; expected (..., {K}) for K = {K} states")
    if torch.isnan(log_end).any() or (log_end > 0).any():
        raise ValueError("log_end must hold log-probabilities (<= 0, no NaN); got values such as "
                         f"{log_end[torch.isnan(log_end) | (log_end > 0)].flatten()[:3].tolist()}")
    return log_end


def fold_end(log_trans: Tensor, log_end: Optional[Tensor]) -> Tensor:
    """Transitions with the end event folded in: ``log trans[k, j] + log(1 − p_end[k])``.

    Shapes: log_trans (..., K, K), log_end (..., K) or None (then log_trans is returned as is).
    A state with ``p_end = 1`` gets an all ``-inf`` row: it never switches.
    """
    if log_end is None:
        return log_trans
    return log_trans + torch.log1p(-log_end.exp()).unsqueeze(-1)


def _out_dtype(*tensors):
    out = tensors[0].dtype
    for x in tensors[1:]:
        out = torch.promote_types(out, x.dtype)
    return out


def _upcast(*tensors):
    """The inputs in :func:`~torchhsmm.kernels.work_dtype` (float64 for lower precisions)."""
    work = kernels.work_dtype(*(x.dtype for x in tensors))
    return [x.to(work) for x in tensors]


def _with_end(log_init, log_trans, log_dur, log_emit, lengths, validate, log_end):
    """Check the end term and fold it into the transitions (rows validated before folding).

    Returns (log_trans to give the kernels, validate still to do, log_end or None)."""
    log_end = check_end(log_end, log_init.shape[-1])
    if log_end is None:
        return log_trans, validate, None
    check_inputs(log_init, log_trans, log_dur, log_emit, lengths, validate)
    return fold_end(log_trans, log_end), False, log_end


#: per-state loop bounds are handed to the compiled kernels when they skip at least this share of
#: the (common-cut) table; below it the dense loops of the common cut are as fast
PER_STATE_BAND_SAVING = 0.25


def _band_widths(widths: Tensor, batch, K: int) -> Optional[Tensor]:
    """The per-state widths (batch..., K) for the kernels, or None when the common cut is what pays."""
    widths = widths.expand(*batch, K)
    W = int(widths.max()) if widths.numel() else 1
    if float(widths.sum()) > (1 - PER_STATE_BAND_SAVING) * widths.numel() * W:
        return None
    return widths


def _prepare(log_init, log_trans, log_dur, log_emit, lengths, validate, duration_tol=0.0, band=False):
    """Checked, upcast, broadcast probabilities; the duration table cut to its band
    (:func:`~torchhsmm.kernels.duration_band` in the working dtype; ``duration_tol=0``: the full
    table). Returns (batch, lengths, init, trans, dur (..., K, W), log_emit), and with ``band``
    also the per-state widths for the kernels (or None, :func:`_band_widths`)."""
    batch, lengths = check_inputs(log_init, log_trans, log_dur, log_emit, lengths, validate)
    log_init, log_trans, log_dur, log_emit = _upcast(log_init, log_trans, log_dur, log_emit)
    T, K = log_emit.shape[-2:]
    log_dur, widths = kernels.duration_band(log_dur, duration_tol)
    D = log_dur.shape[-1]
    init = log_init.exp().expand(*batch, K)
    trans = log_trans.exp().expand(*batch, K, K)
    dur = log_dur.exp().expand(*batch, K, D)
    log_emit = log_emit.expand(*batch, T, K)
    if band:
        return batch, lengths, init, trans, dur, log_emit, _band_widths(widths, batch, K)
    return batch, lengths, init, trans, dur, log_emit


def _end_weights(alpha_last, censored, end=None):
    """End condition on the last live table: all residual times (censored) or r = 1 only, times
    the end probability ``end`` (..., K) of the state when the model has an end event."""
    if censored:
        weights = torch.ones_like(alpha_last)
    else:
        weights = torch.zeros_like(alpha_last)
        weights[..., 0] = 1.0
    if end is not None:
        weights = weights * end.unsqueeze(-1)
    return weights


def _prepare_end(log_end, batch, K, work):
    """p_end (batch..., K) in the working dtype, or None."""
    if log_end is None:
        return None
    return log_end.to(work).exp().expand(*batch, K)


def filter_messages(log_init, log_trans, log_dur, log_emit, lengths=None, censored=True, validate=False, log_end=None,
                    duration_tol=None):
    """HSMM forward messages: filtered state probabilities and the log-likelihood (paper eq. 10, 14).

    Shapes:
        log_init (..., K); log_trans (..., K, K) ordered (from, to) with a -inf diagonal;
        log_dur (..., K, Dmax), column d-1 holding duration d; log_emit (..., T, K);
        lengths (...,) int in 1..T or None. Batch dimensions broadcast.
        Returns :class:`FilterResult` with filtered (..., T, K) and log_increments (..., T).

    With ``censored=False`` the log-likelihood includes the requirement that the last segment ends
    at the last step; the filtered probabilities (which only look at the past) do not depend on it.
    With ``log_end`` (..., K) the end event of the module docstring: the filtered probabilities
    are then those of a skill that has not ended yet, and the log-likelihood includes the end in
    the last segment's state. ``duration_tol``: the duration band, as in :func:`forward_backward`.
    """
    log_trans, validate, log_end = _with_end(log_init, log_trans, log_dur, log_emit, lengths, validate, log_end)
    batch, lengths, init, trans, dur, log_emit_w, widths = _prepare(log_init, log_trans, log_dur, log_emit, lengths,
                                                                    validate, duration_tol, band=True)
    dtype = _out_dtype(log_init, log_trans, log_dur, log_emit)  # after the checks of _prepare
    log_emit = log_emit_w
    fw = kernels.forward_pass(init, trans, dur, log_emit, lengths, tables=False, widths=widths)
    log_c, last = fw.log_c, fw.last
    ll = log_c.sum(-1)
    if log_end is not None:
        end = _prepare_end(log_end, batch, init.shape[-1], init.dtype)
        ll = ll + (last * _end_weights(last, censored, end)).sum((-2, -1)).log()
    elif not censored:
        ll = ll + last[..., 0].sum(-1).log()
    filtered = fw.probs
    if lengths is not None:
        live = torch.arange(log_emit.shape[-2], device=log_emit.device) < lengths.unsqueeze(-1)
        filtered = filtered * live.unsqueeze(-1)
    return FilterResult(ll.to(dtype), filtered.to(dtype), log_c.to(dtype))


def forward_backward(log_init, log_trans, log_dur, log_emit, lengths=None, censored=True, validate=False,
                     log_end=None, duration_tol=None):
    """Explicit-duration forward-backward: posteriors and expected sufficient statistics.

    Implements the HSMM forward recursion (paper eq. 14) with the matching backward pass in
    residual-time form; O(T·K·Dmax + T·K²), vectorised over durations.

    Shapes:
        log_init (..., K); log_trans (..., K, K) ordered (from, to) with a -inf diagonal;
        log_dur (..., K, Dmax), column d-1 holding duration d; log_emit (..., T, K);
        lengths (...,) int in 1..T or None (padded batches give the numbers of one call per
        sequence). Returns :class:`Posterior`: log_likelihood (...,), state_marginals (..., T, K),
        expected_transitions (..., K, K), expected_durations (..., K, Dmax).

    A sequence whose likelihood is zero (log_likelihood = -inf) gets all-zero posteriors.
    With ``log_end`` (..., K) (the end event of the module docstring) the expected switches are
    those of the folded model, and the expected number of ends in state k is the last live step's
    marginal (:func:`last_marginals`).

    The outputs carry no autograd graph: they are themselves the gradients of log p(y)
    (∂/∂log_emit, ∂/∂log_trans, ∂/∂log_dur); differentiate
    ``filter_messages(...).log_likelihood`` to get them, or to train through the likelihood.

    Duration band (``duration_tol``). The residual-time table of state k stops at its width
    ``W_k``, the longest duration with ``p_k(d) ≥ duration_tol · max_d p_k(d)``
    (:func:`~torchhsmm.kernels.duration_band`, computed in the working dtype), and the tables
    are cut to the largest width: the cost is O(T·K·max W) instead of O(T·K·Dmax). The compiled
    kernels stop at each state's own width when that skips at least a quarter of the table
    (``PER_STATE_BAND_SAVING``): O(T·Σ_k W_k).

    * ``None`` (default): ``finfo(float64).tiny``, exact to the dtype. The dropped probabilities
      are below e⁻⁷⁰⁸ relative to the state's most probable duration (a Gaussian's beyond
      mean + 37.6σ), where the scaled recursions and the compiled kernels hold zeros anyway.
    * ``0``: the full Dmax table, the plain reference the band is tested against.
    * ``duration_tol ∈ (0, 1)``: the results are exactly those of the model whose durations
      beyond each width have probability zero (not renormalised). Writing ``P`` for the
      posterior probability, under the full model, that some segment outlasts its state's width
      (a censored last segment by its full duration), log p(y) is lower by ``−log(1 − P)``, the
      posteriors are the full model's conditioned on no such segment, so state marginals move by
      at most ``P``; and ``P`` is at most the full model's expected number of segments longer
      than the widths, ``Σ_k Σ_{d > W_k} expected_durations[k, d-1]``.

    ``expected_durations`` keeps its Dmax columns (zero beyond the widths).
    """
    with torch.no_grad():
        log_trans, validate, log_end = _with_end(log_init, log_trans, log_dur, log_emit, lengths, validate, log_end)
        return _forward_backward(log_init, log_trans, log_dur, log_emit, lengths, censored, validate, log_end,
                                 duration_tol)


def _forward_backward(log_init, log_trans, log_dur, log_emit, lengths, censored, validate, log_end=None,
                      duration_tol=None):
    """forward_backward with the end already folded into log_trans (``log_end`` gives the end weights)."""
    batch, lengths, init, trans, dur, log_emit_w, widths = _prepare(log_init, log_trans, log_dur, log_emit, lengths,
                                                                    validate, duration_tol, band=True)
    dtype = _out_dtype(log_init, log_trans, log_dur, log_emit)  # after the checks of _prepare
    log_emit = log_emit_w
    end = _prepare_end(log_end, batch, init.shape[-1], init.dtype)
    post = _posterior(init, trans, dur, log_emit, lengths, censored, end, widths)
    D = log_dur.shape[-1]
    durations = post.expected_durations
    if durations.shape[-1] < D:  # back to the Dmax columns of the input
        durations = torch.nn.functional.pad(durations, (0, D - durations.shape[-1]))
    return Posterior(*(x.to(dtype) for x in post._replace(expected_durations=durations)))


def last_marginals(state_marginals: Tensor, lengths: Optional[Tensor] = None) -> Tensor:
    """Each sequence's marginal at its last live step, ``p(z_{L-1} = k | y)``: the expected end counts.

    Shapes: state_marginals (..., T, K); lengths (...,) or None → (..., K).
    """
    if lengths is None:
        return state_marginals[..., -1, :]
    idx = (lengths.to(state_marginals.device) - 1).clamp_min(0)[..., None, None]
    idx = idx.expand(*state_marginals.shape[:-2], 1, state_marginals.shape[-1])
    return state_marginals.gather(-2, idx).squeeze(-2)


def _posterior(init, trans, dur, log_emit, lengths, censored, end_prob=None, widths=None):
    """forward_backward on prepared probabilities (full batch shape), any (K, K) transitions;
    ``end_prob`` (..., K) the end probabilities (the end event already folded into ``trans``);
    ``widths`` (..., K) per-state loop bounds for the compiled kernels, or None."""
    T, K = log_emit.shape[-2:]
    fw = kernels.forward_pass(init, trans, dur, log_emit, lengths, tables=False, widths=widths)
    last = fw.last
    end = _end_weights(last, censored, end_prob)
    z_end = (last * end).sum((-2, -1))
    ok = z_end > 0
    beta_end = end / torch.where(ok, z_end, torch.ones_like(z_end))[..., None, None]
    ll = fw.log_c.sum(-1) + z_end.log()

    # fast pass first; if an unreachable entry's backward weight overflowed into the statistics,
    # redo it with those entries masked at every step (exact, two more passes per step)
    gamma, exit_next, dur_acc = kernels.backward_pass(fw, log_emit, init, trans, dur, beta_end, lengths, False, widths)
    # one sum per output (NaN or inf if any entry is; a finite sum that overflows only costs the
    # exact pass): an elementwise isfinite is ~40x slower than the sum
    if not torch.isfinite(gamma.sum() + exit_next.sum() + dur_acc.sum()):
        kernels.counters["masked_backward"] += 1
        if fw.alpha is None:
            fw = kernels.forward_pass(init, trans, dur, log_emit, lengths, tables=True, widths=widths)
        gamma, exit_next, dur_acc = kernels.backward_pass(fw, log_emit, init, trans, dur, beta_end, lengths, True,
                                                          widths)

    expected_durations = dur_acc * dur
    expected_transitions = trans * (fw.alpha0[..., :-1, :].transpose(-1, -2) @ exit_next[..., 1:, :])
    if lengths is not None:
        live = torch.arange(T, device=log_emit.device) < lengths.unsqueeze(-1)
        gamma = gamma * live.unsqueeze(-1)
    okf = ok.to(gamma.dtype)
    return Posterior(
        ll,
        gamma * okf[..., None, None],
        expected_transitions * okf[..., None, None],
        expected_durations * okf[..., None, None],
    )


def viterbi(log_init, log_trans, log_dur, log_emit, lengths=None, censored=True, validate=False, log_end=None):
    """Most probable state path of an explicit-duration HSMM (max-product in log space).

    Runs over an *elapsed*-time table ``(k, e)`` with continuation ``S(e+1)/S(e)`` and exit hazard
    ``p(e)/S(e)``, where ``S(e) = Σ_{d ≥ e} p(d)``: the factors telescope to ``p(d)`` for a finished
    segment and to the survival ``S(ℓ)`` for a censored one, so both end conditions are exact.

    Shapes:
        as :func:`forward_backward`. Returns :class:`ViterbiResult` with path (..., T) int64
        (``-1`` at padded steps) and log_prob (...,) = ``log p(path, y)``; with ``censored=True``
        the last segment contributes its survival probability ``Σ_{d ≥ ℓ} p_k(d)``. With ``log_end``
        (..., K) switches carry ``log(1 − p_end)`` and the last segment ``log p_end`` of its state.
    """
    log_trans, validate, log_end = _with_end(log_init, log_trans, log_dur, log_emit, lengths, validate, log_end)
    batch, lengths = check_inputs(log_init, log_trans, log_dur, log_emit, lengths, validate)
    dtype = _out_dtype(log_init, log_trans, log_dur, log_emit)
    log_init, log_trans, log_dur, log_emit = _upcast(log_init, log_trans, log_dur, log_emit)
    T, K = log_emit.shape[-2:]
    D = log_dur.shape[-1]
    device = log_emit.device
    log_trans = log_trans.expand(*batch, K, K)
    log_emit = log_emit.expand(*batch, T, K)
    log_surv = log_dur.flip(-1).logcumsumexp(-1).flip(-1).expand(*batch, K, D)  # log S(e), e = 1..D
    log_dur = log_dur.expand(*batch, K, D)
    neg_inf = torch.tensor(float("-inf"), dtype=log_emit.dtype, device=device)
    finite_s = log_surv > float("-inf")
    # exit hazard log p(e)/S(e) and continuation log S(e+1)/S(e); -inf once the support is exhausted
    log_exit = torch.where(finite_s, log_dur - log_surv, neg_inf)
    log_cont = torch.where(finite_s[..., 1:], log_surv[..., 1:] - log_surv[..., :-1], neg_inf)

    log_start = log_init.expand(*batch, K) + log_surv[..., 0]
    delta, prev_k, prev_e = kernels.viterbi_pass(log_start, log_trans, log_exit, log_cont, log_emit, lengths)

    final = delta if censored else delta + log_exit
    if log_end is not None:
        final = final + log_end.to(final.dtype).unsqueeze(-1)
    log_prob, idx = final.flatten(-2).max(-1)
    cur_k, cur_e = idx // D, idx % D  # e stored 0-based
    last = (lengths - 1) if lengths is not None else torch.full(batch, T - 1, dtype=torch.long, device=device)
    path = torch.full((*batch, T), -1, dtype=torch.long, device=device)
    for t in range(T - 1, -1, -1):
        active = t <= last
        path[..., t] = torch.where(active, cur_k, path[..., t])
        if t == 0:
            break
        entered = cur_e == 0
        back_k = prev_k[..., t, :].gather(-1, cur_k.unsqueeze(-1)).squeeze(-1)
        back_e = prev_e[..., t, :].gather(-1, cur_k.unsqueeze(-1)).squeeze(-1)
        cur_k, cur_e = (
            torch.where(active & entered, back_k, cur_k),
            torch.where(active, torch.where(entered, back_e, cur_e - 1), cur_e),
        )
    return ViterbiResult(path, log_prob.to(dtype))


def _sum_to(grad: Tensor, shape) -> Tensor:
    """Reduce a broadcast gradient back to an input's shape."""
    extra = grad.ndim - len(shape)
    if extra:
        grad = grad.sum(tuple(range(extra)))
    keep = [i for i, n in enumerate(shape) if n == 1 and grad.shape[i] != 1]
    return grad.sum(keep, keepdim=True) if keep else grad


class _LogLikelihood(torch.autograd.Function):
    """log p(y) whose backward is the E-step: one forward-backward, no stored graph."""

    @staticmethod
    def forward(ctx, log_init, log_trans, log_dur, log_emit, lengths, censored, validate, log_end, duration_tol):
        # log_trans has the end folded in (autograd carries log(1 − p_end) back to log_end);
        # log_end here is the last segment's end factor, whose gradient is the last marginal
        post = _forward_backward(log_init, log_trans, log_dur, log_emit, lengths, censored, validate, log_end,
                                 duration_tol)
        ctx.shapes = (log_init.shape, log_trans.shape, log_dur.shape, log_emit.shape)
        ctx.dtypes = (log_init.dtype, log_trans.dtype, log_dur.dtype, log_emit.dtype)
        ctx.end = None if log_end is None else (log_end.shape, log_end.dtype)
        ctx.lengths = lengths
        ctx.save_for_backward(post.state_marginals, post.expected_transitions, post.expected_durations)
        return post.log_likelihood

    @staticmethod
    def backward(ctx, grad_ll):
        gamma, xi, dur = ctx.saved_tensors
        s_init, s_trans, s_dur, s_emit = ctx.shapes
        g_end = None
        if ctx.end is not None and ctx.needs_input_grad[7]:
            lengths = None if ctx.lengths is None else torch.as_tensor(ctx.lengths).expand(gamma.shape[:-2])
            g_end = _sum_to(grad_ll[..., None] * last_marginals(gamma, lengths), ctx.end[0]).to(ctx.end[1])
        g = grad_ll[..., None]
        g2 = grad_ll[..., None, None]
        grads = (
            _sum_to(g * gamma[..., 0, :], s_init) if ctx.needs_input_grad[0] else None,
            _sum_to(g2 * xi, s_trans) if ctx.needs_input_grad[1] else None,
            _sum_to(g2 * dur, s_dur) if ctx.needs_input_grad[2] else None,
            _sum_to(g2 * gamma, s_emit) if ctx.needs_input_grad[3] else None,
        )
        grads = [None if gr is None else gr.to(dt) for gr, dt in zip(grads, ctx.dtypes)]
        return (*grads, None, None, None, g_end, None)


def log_likelihood(log_init, log_trans, log_dur, log_emit, lengths=None, censored=True, validate=False,
                   log_end=None, duration_tol=None):
    """Differentiable ``log p(y)`` of an explicit-duration HSMM at the cost of one forward-backward.

    log p(y) = log Σ_paths Π (initial, transition, duration and emission factors) is multilinear
    in the exponentiated parameters, so its gradient with respect to each log-parameter is that
    factor's expected count under the posterior (Fisher's identity): the initial marginal
    ``γ_0`` for ``log_init``, the expected switches for ``log_trans``, the expected segment
    durations (a censored last segment spread over ``d ≥ ℓ``) for ``log_dur`` and the state
    marginals for ``log_emit``. The backward pass therefore reuses :func:`forward_backward`'s
    statistics instead of unrolling T steps of autograd (compare ``filter_messages``, which is
    differentiable by unrolling and stores every step's graph). The gradient holds for
    unnormalised parameters too; it is first order only (no double backward).

    With ``log_end`` (..., K) the end event (module docstring) is part of the likelihood and its
    gradient: the last step's marginal through the end factor, minus the expected switches
    weighted by ``p_end / (1 − p_end)`` through the folded transitions.

    Shapes: as :func:`forward_backward`; returns (...,). A sequence with ``p(y) = 0`` gives
    ``-inf`` and a zero gradient. ``duration_tol``: the duration band of :func:`forward_backward`
    (the gradient for durations beyond the band is zero).
    """
    log_trans, validate, log_end = _with_end(log_init, log_trans, log_dur, log_emit, lengths, validate, log_end)
    return _LogLikelihood.apply(log_init, log_trans, log_dur, log_emit, lengths, censored, validate, log_end,
                                duration_tol)


# ------------------------------------------------------------------ plain HMM (baseline procedure)


class HMMPosterior(NamedTuple):
    """Output of :func:`hmm_forward_backward`.

    log_likelihood (...,); state_marginals (..., T, K); expected_transitions (..., K, K),
    self-transitions included.
    """

    log_likelihood: Tensor
    state_marginals: Tensor
    expected_transitions: Tensor


def _check_hmm(log_init, log_trans, log_emit, lengths):
    for name, value, ndim in (("log_init", log_init, 1), ("log_trans", log_trans, 2), ("log_emit", log_emit, 2)):
        if not isinstance(value, Tensor) or not value.is_floating_point():
            raise TypeError(f"{name} must be a floating-point torch.Tensor; got {type(value).__name__}")
        if value.ndim < ndim:
            raise ValueError(f"{name} must have at least {ndim} dimensions; got shape {tuple(value.shape)}")
    K = log_init.shape[-1]
    if log_trans.shape[-2:] != (K, K) or log_emit.shape[-1] != K:
        raise ValueError(f"log_trans {tuple(log_trans.shape)} and log_emit {tuple(log_emit.shape)} "
                         f"must end in ({K}, {K}) and ({K},) for K = {K}")
    # the same batch/lengths checks as the HSMM, with a dummy duration table
    dummy_trans = torch.full_like(log_trans, float("-inf"))
    return check_inputs(log_init, dummy_trans, log_init.new_zeros(K, 1), log_emit, lengths)


def hmm_forward_backward(log_init, log_trans, log_emit, lengths=None):
    """Scaled forward-backward of a plain HMM with self-transitions (paper eq. 9-10).

    Used by the ``hmm-then-count`` baseline procedure. A fast pass shifts each emission by its
    maximum over states (precomputed for all t, five small operations per step); when that
    collapses (every reachable state emits ~e⁻⁷⁰⁰ below the best one) or overflows, the pass is
    redone with the per-step reachable shift of :func:`forward_backward`. Not differentiable.

    Shapes:
        log_init (..., K); log_trans (..., K, K) (from, to), diagonal allowed; log_emit (..., T, K);
        lengths (...,) or None. Returns :class:`HMMPosterior`.
    """
    batch, lengths = _check_hmm(log_init, log_trans, log_emit, lengths)
    dtype = _out_dtype(log_init, log_trans, log_emit)
    log_init, log_trans, log_emit = _upcast(log_init, log_trans, log_emit)
    with torch.no_grad():
        out = _hmm_posterior(batch, lengths, log_init, log_trans, log_emit)
    return HMMPosterior(*(x.to(dtype) for x in out))


def _hmm_posterior(batch, lengths, log_init, log_trans, log_emit):
    if kernels.uses_cpp(log_init, log_trans, log_emit):
        # an HMM is an HSMM whose segments all last one step, self-transitions allowed: the same
        # compiled kernels with Dmax = 1 (their D = 1 backward reads the marginals off the tables)
        T, K = log_emit.shape[-2:]
        init = log_init.exp().expand(*batch, K)
        trans = log_trans.exp().expand(*batch, K, K)
        post = _posterior(init, trans, log_emit.new_ones(*batch, K, 1), log_emit.expand(*batch, T, K), lengths, True)
        return HMMPosterior(post.log_likelihood, post.state_marginals, post.expected_transitions)
    out = _hmm_fast(batch, lengths, log_init, log_trans, log_emit)
    if out is None:
        out = _hmm_safe(batch, lengths, log_init, log_trans, log_emit)
    return out


def _hmm_fast(batch, lengths, log_init, log_trans, log_emit):
    T, K = log_emit.shape[-2:]
    trans = log_trans.exp().expand(*batch, K, K)
    log_emit = log_emit.expand(*batch, T, K)
    shift = log_emit.amax(-1, keepdim=True)
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
    emit = (log_emit - shift).exp()
    alpha = log_emit.new_empty(*batch, T, K)
    norms = log_emit.new_empty(*batch, T, 1)
    pred = log_init.exp().expand(*batch, K).unsqueeze(-2)  # (..., 1, K)
    for t in range(T):
        a = torch.mul(pred.squeeze(-2), emit[..., t, :], out=alpha[..., t, :])
        n = torch.sum(a, -1, keepdim=True, out=norms[..., t, :])
        a.div_(n)
        pred = a.unsqueeze(-2) @ trans
    if lengths is not None:
        live = torch.arange(T, device=log_emit.device) < lengths.unsqueeze(-1)  # (..., T)
        norms = torch.where(live.unsqueeze(-1), norms, torch.ones_like(norms))
    if not (norms > 0).all():
        return None
    log_c = (norms.log() + shift).squeeze(-1)
    scale = emit / norms  # (..., T, K): emission over the forward normaliser, for the backward pass
    if lengths is not None:
        log_c = log_c * live
        scale = scale * live.unsqueeze(-1)
    first_end = int(lengths.min()) - 1 if lengths is not None else T - 1
    weights = torch.zeros_like(alpha)
    betas = torch.empty_like(alpha)
    beta = torch.ones_like(alpha[..., 0, :])
    betas[..., T - 1, :] = beta
    trans_t = trans.transpose(-1, -2)
    for t in range(T - 2, -1, -1):
        w = torch.mul(beta, scale[..., t + 1, :], out=weights[..., t + 1, :])
        beta = (w.unsqueeze(-2) @ trans_t).squeeze(-2)
        if t >= first_end:
            beta = torch.where((t >= lengths - 1).unsqueeze(-1), torch.ones_like(beta), beta)
        beta.masked_fill_(alpha[..., t, :] == 0, 0.0)
        betas[..., t, :] = beta
    gamma = alpha * betas
    xi = trans * (alpha[..., :-1, :].transpose(-1, -2) @ weights[..., 1:, :])
    if lengths is not None:
        gamma = gamma * live.unsqueeze(-1)
    if not (torch.isfinite(gamma).all() and torch.isfinite(xi).all()):
        return None
    return HMMPosterior(log_c.sum(-1), gamma, xi)


def _hmm_safe(batch, lengths, log_init, log_trans, log_emit):
    T, K = log_emit.shape[-2:]
    trans = log_trans.exp().expand(*batch, K, K)
    log_emit = log_emit.expand(*batch, T, K)
    pred = log_init.exp().expand(*batch, K)
    tables, log_c = [], []
    for t in range(T):
        # an HMM step is the HSMM's emission step on a table with a single residual time
        a, _, lc = emit_step(pred.unsqueeze(-1), log_emit[..., t, :])
        a = a.squeeze(-1)
        if lengths is not None and t > 0:
            live = t < lengths
            a = torch.where(live.unsqueeze(-1), a, tables[-1])
            lc = torch.where(live, lc, torch.zeros_like(lc))
        tables.append(a)
        log_c.append(lc)
        pred = (a.unsqueeze(-2) @ trans).squeeze(-2)
    alpha = torch.stack(tables, -2)
    log_c = torch.stack(log_c, -1)
    beta = torch.ones_like(alpha[..., 0, :])
    betas = [beta]
    weights = [None] * T
    bound = kernels.exp_bound(log_emit.dtype)
    for t in range(T - 2, -1, -1):
        w = beta * (log_emit[..., t + 1, :] - log_c[..., t + 1, None]).clamp(max=bound).exp()
        if lengths is not None:
            w = w * (t + 1 < lengths).unsqueeze(-1)
        weights[t + 1] = w
        beta = (trans @ w.unsqueeze(-1)).squeeze(-1)
        if lengths is not None:
            beta = torch.where((t >= lengths - 1).unsqueeze(-1), torch.ones_like(beta), beta)
        beta = torch.where(alpha[..., t, :] > 0, beta, 0.0)
        betas.append(beta)
    beta = torch.stack(betas[::-1], -2)
    gamma = alpha * beta
    if T > 1:
        W = torch.stack(weights[1:], -2)
        xi = trans * (alpha[..., :-1, :].transpose(-1, -2) @ W)
    else:
        xi = torch.zeros_like(trans)
    if lengths is not None:
        gamma = gamma * (torch.arange(T, device=log_emit.device) < lengths.unsqueeze(-1)).unsqueeze(-1)
    return HMMPosterior(log_c.sum(-1), gamma, xi)


def hmm_viterbi(log_init, log_trans, log_emit, lengths=None):
    """Most probable state path of a plain HMM (self-transitions allowed), log space.

    Shapes: as :func:`hmm_forward_backward`; returns :class:`ViterbiResult`.
    """
    batch, lengths = _check_hmm(log_init, log_trans, log_emit, lengths)
    dtype = _out_dtype(log_init, log_trans, log_emit)
    log_init, log_trans, log_emit = _upcast(log_init, log_trans, log_emit)
    T, K = log_emit.shape[-2:]
    log_trans = log_trans.expand(*batch, K, K)
    log_emit = log_emit.expand(*batch, T, K)
    delta = log_init.expand(*batch, K) + log_emit[..., 0, :]
    back = torch.zeros(*batch, T, K, dtype=torch.long, device=log_emit.device)
    for t in range(1, T):
        score, arg = (delta.unsqueeze(-1) + log_trans).max(-2)
        new = score + log_emit[..., t, :]
        if lengths is not None:
            new = torch.where((t < lengths).unsqueeze(-1), new, delta)
        delta = new
        back[..., t, :] = arg
    log_prob, cur = delta.max(-1)
    last = (lengths - 1) if lengths is not None else torch.full(batch, T - 1, dtype=torch.long, device=log_emit.device)
    path = torch.full((*batch, T), -1, dtype=torch.long, device=log_emit.device)
    for t in range(T - 1, -1, -1):
        active = t <= last
        path[..., t] = torch.where(active, cur, path[..., t])
        if t > 0:
            prev = back[..., t, :].gather(-1, cur.unsqueeze(-1)).squeeze(-1)
            cur = torch.where(active, prev, cur)
    return ViterbiResult(path, log_prob.to(dtype))
