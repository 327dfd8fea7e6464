"""Choosing among EM restarts by how well they predict a held-out demonstration.

EM is fast and has many local optima (paper sec. 4.3, around Fig. 17): with a handful of demos,
the restart with the best *training* log-likelihood is often the one that gives individual
demos their own branches and a state reused at two places a broad, bimodal duration. The
structure that generalises is found by holding demonstrations out:

* the demos are split into folds (leave-one-demo-out by default, or ``k`` folds over demos);
* every restart's initialisation (its hard labels, restricted to the fold's training demos) is
  fitted by EM on each fold's training demos, the restarts of a fold running as one batch exactly
  as in :meth:`HSMM.fit <torchhsmm.hsmm.HSMM.fit>`;
* a restart's score is the summed predictive log-likelihood ``log p(y_held-out)`` (eq. 14, the
  same forward pass as :meth:`HSMM.log_prob`) of the held-out demos over the folds.

The model then keeps the **all-demo fit of the winning initialisation** (already computed in the
restart batch): the score says which initialisation leads EM to a structure that generalises, and
the model returned should use every demonstration. Taking one fold's fit instead would drop a
demonstration for no gain in honesty, since the held-out score was already spent on the choice.

Folds are run one after the other, not stacked into a larger batch: the forward-backward pass is
compute-bound at these sizes (its time grows linearly with the batch), so stacking would save
nothing and would carry each fold's held-out demos through the E-step for nothing.
Nested inside an experiment's own leave-one-out, :meth:`HSMM.fit` only ever receives that fold's
training demos, so the held-out demo of the experiment never reaches the selection.
"""

from __future__ import annotations

import warnings
from typing import List, NamedTuple, Optional, Sequence

import torch
from torch import Tensor

from .em import Params, demo_log_likelihoods, pack_demos, params_from_labels, run_em

__all__ = ["SELECT_METHODS", "demo_folds", "heldout_log_likelihood", "HeldoutScores"]

SELECT_METHODS = ("likelihood", "heldout")


class HeldoutScores(NamedTuple):
    """Per restart, the held-out predictive log-likelihood summed over folds.

    total (R,); per_demo (R, N) log p(y_n) of each demo under the fit that did not see it;
    per_point (R,) total divided by the number of held-out points; folds: the held-out demo
    indices of each fold.
    """

    total: Tensor
    per_demo: Tensor
    per_point: Tensor
    folds: List[List[int]]


def demo_folds(n_demos: int, folds: Optional[int] = None) -> List[List[int]]:
    """Held-out demo indices of each fold: leave-one-out (``folds=None``) or ``folds`` contiguous folds.

    Contiguous folds keep the assignment deterministic; pass shuffled demos for random folds.
    """
    if isinstance(n_demos, bool) or not isinstance(n_demos, int) or n_demos < 2:
        raise ValueError(f"held-out selection needs at least 2 demos; got {n_demos!r}")
    if folds is None:
        return [[n] for n in range(n_demos)]
    if isinstance(folds, bool) or not isinstance(folds, int) or not 2 <= folds <= n_demos:
        raise ValueError(f"folds must be None (leave-one-out) or an int in 2..{n_demos} (the number of demos); "
                         f"got {folds!r}")
    edges = torch.linspace(0, n_demos, folds + 1).round().long().tolist()
    return [list(range(edges[f], edges[f + 1])) for f in range(folds)]


def _predictive_log_prob(params: Params, demos: Sequence[Tensor], max_duration: int, censored: bool) -> Tensor:
    """log p(y_n) of every demo under every restart's parameters. Returns (R, N)."""
    return demo_log_likelihoods(pack_demos(demos), params, max_duration, censored)


def heldout_log_likelihood(demos: Sequence[Tensor], labels: Tensor, n_states: int, max_duration: int,
                           reg_var: Tensor, block_mask: Optional[Tensor], folds: List[List[int]], max_iter: int,
                           tol: float, generator: torch.Generator, procedure: str = "hsmm",
                           min_duration_std: float = 1.0, censored: bool = True, prior=None,
                           end: bool = False, emission_weights=None, accelerate: bool = False,
                           duration_tol: Optional[float] = None) -> HeldoutScores:
    """Score every restart's initialisation by held-out predictive log-likelihood (module docstring).

    Args:
        demos: the N training sequences, each (T_n, n).
        labels: (R, M) initial hard labels of the R restarts over the M points of all demos (demo
            order), as :func:`torchhsmm.init.initial_labels` returns them.
        folds: held-out demo indices per fold (:func:`demo_folds`).
        other arguments: as in :func:`torchhsmm.em.run_em` (``prior``: MAP-EM in the folds too,
            ``reg_var`` then None); ``end``: the fold fits learn the end event too (``HSMM.fit``).
        emission_weights: the :class:`~torchhsmm.em.EmissionWeights` of the fit, C·R rows for C
            settings (setting-major); each fold fits every setting × restart, and the score is
            the held-out log-likelihood under the *untempered* fitted model (the weight only
            chooses how EM segments; what is scored is the model the user gets).

    Returns scores with one row per setting × restart (R rows without ``emission_weights``).

    EM's RuntimeWarnings inside the fold fits (a re-seeded state) concern those auxiliary fits,
    not the model returned, and are not re-issued.
    """
    lengths = [int(d.shape[0]) for d in demos]
    offsets = torch.cumsum(torch.tensor([0] + lengths), 0).tolist()
    repeats = 1 if emission_weights is None else emission_weights.schedule.shape[0] // labels.shape[0]
    R = labels.shape[0] * repeats
    per_demo = torch.full((R, len(demos)), float("nan"), dtype=demos[0].dtype)
    for held in folds:
        train = [n for n in range(len(demos)) if n not in held]
        fold_demos = [demos[n] for n in train]
        packed = pack_demos(fold_demos)
        if packed.X.shape[0] < n_states:
            raise ValueError(f"a fold's training demos hold {packed.X.shape[0]} points; need at least "
                             f"n_states = {n_states}; use fewer folds")
        fold_labels = torch.cat([labels[:, offsets[n]:offsets[n + 1]] for n in train], 1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            start = params_from_labels(packed, fold_labels, n_states, reg_var, block_mask, min_duration_std,
                                       prior=prior, end=end)
            start = Params(*(None if p is None else p.repeat(repeats, *[1] * (p.ndim - 1)) for p in start))
            fitted = run_em(packed, start, max_duration, reg_var, block_mask, max_iter, tol, generator,
                            procedure=procedure, min_dur_std=min_duration_std, censored=censored, verbose=False,
                            prior=prior, emission_weights=emission_weights, accelerate=accelerate,
                            duration_tol=duration_tol)
        ll = _predictive_log_prob(fitted.params, [demos[n] for n in held], max_duration, censored)
        ll = ll.masked_fill(fitted.dropped.unsqueeze(-1), float("-inf"))  # EM dropped it in this fold
        per_demo[:, held] = torch.nan_to_num(ll, nan=float("-inf"))  # a demo the fold fit cannot explain at all
    total = per_demo.sum(-1)
    n_points = sum(lengths[n] for fold in folds for n in fold)
    return HeldoutScores(total, per_demo, total / n_points, folds)
