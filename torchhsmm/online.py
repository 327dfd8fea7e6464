"""Online HSMM forward messages: filtering and receding-horizon prediction (paper sec. 3.2).

:class:`Filter` carries the filtered (K × Dmax) residual-time table: fixed memory, O(K·Dmax) per
step, and the same numbers as the offline :func:`~torchhsmm.messages.filter_messages` at every t.
Prediction starts from the current table (elapsed time is not forgotten) and leaves it unchanged.
The per-step recursions are those of :mod:`torchhsmm.kernels`: with the compiled kernels the
prediction runs the exact recursion (``kernels.predict_steps``) on the table cut to the horizon;
in pure torch it solves the renewal equation a block of steps at a time (Filter._predict_blocked),
whose few large operations beat a hundred small ones.

End event. For a model with one (``HSMM.has_end``), the filter and the prediction follow the
reproduction semantics: when a segment of ``k`` ends, with probability ``p_end[k]`` the skill has
ended and stays in ``k`` for ever (absorbing, survival only), otherwise it switches along the
transition row. This runs on the same kernels with a table of ``K + E`` rows: each of the ``E``
states with ``p_end > 0`` gets an "ended" copy (one-step segments that re-enter themselves, same
emissions), entered with probability ``p_end[k]``; the switches carry ``1 − p_end[k]``. A state's
probability is the sum over its two rows. Models without an end event keep the plain table.
End probabilities below ``min_end`` (default :data:`MIN_END`) are taken as 0 here (see
:class:`Filter`).
(Offline, :func:`~torchhsmm.messages.filter_messages` with ``log_end`` scores a recording that
ends with the skill, and its filtered probabilities are those of a skill not ended yet; the online
numbers of a model with an end event are those of the absorbing end, which reproduction needs.)
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Dict, NamedTuple, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor

from . import kernels
from .gaussian import _check_observed, marginal
from .kernels import emit_step

__all__ = ["Filter", "FilterStep", "PREDICT_MODES", "MIN_END"]

PREDICT_MODES = ("sensory-constant", "transitions")
MIN_END = 0.05  # run-time floor of the end probabilities (Filter, min_end)
PREDICT_BLOCK = 34  # steps per block of the renewal prediction (3 blocks for a 100-step horizon)
_CONSTANTS_KEPT = 32  # per-factor block constants kept (least recently used dropped), ~0.6 MB each at K = 8


class _RenewalBlocks(NamedTuple):
    """Constants of the blocked prediction for one block size B (they depend on the durations only)."""

    size: int
    dur: Tensor  # (K, B) p_k(d), d = 1..B (zero beyond Dmax)
    surv: Tensor  # (K, B) S_k(l) = P(d ≥ l), l = 1..B
    exponents: Tensor  # (B + 1,) 0, 1, …, B
    lag_end: Tensor  # (B, B) column of kern[h-1-j] for j < h, else B (a zero slot)
    lag_surv: Tensor  # (B, B) column of S(h-m+1) g^(h-m+1) for m ≤ h, else B


def _renewal_blocks(dur: Tensor, surv: Tensor, B: int) -> _RenewalBlocks:
    D = dur.shape[-1]
    h = torch.arange(B).unsqueeze(-1)
    j = torch.arange(B).unsqueeze(0)
    return _RenewalBlocks(B, F.pad(dur, (0, max(0, B - D)))[:, :B].contiguous(),
                          F.pad(surv, (0, max(0, B - D)))[:, :B].contiguous(), torch.arange(B + 1, dtype=dur.dtype),
                          torch.where(j < h, h - 1 - j, B), torch.where(j <= h, h - j, B))


class FilterStep(NamedTuple):
    """probs (K,) = p(z_t | y_0..y_t); log_increment () = log p(y_t | y_<t)."""

    probs: Tensor
    log_increment: Tensor


class Filter:
    """Stateful HSMM filter for one stream (paper eq. 10, 11, 14).

    The model's parameters are read once, at construction (``Filter(model)`` after fitting); the
    filter never writes to the model.

    Args:
        model: a fitted :class:`~torchhsmm.hsmm.HSMM`.
        dims: dimensions observed by :meth:`step` (all by default).
        predict_dims: dimensions whose emissions drive "sensory-constant" prediction (eq. 13),
            e.g. the sensory block; default: the model's "sensory" group if it has one, else
            ``dims``.
        min_end: for a model with an end event, end probabilities below this are taken as 0 at
            run time (module docstring). EM's soft counts give states that no demo ends in end
            probabilities like 1e-15; an ended (absorbing) copy never decays, so with a constant
            sensory reading whose density favours such a state by a few nats per step, that
            crumb takes over the filter after a dozen steps (seen on the shoe task and the pbdlib
            test_HMR demos: the reproduction jumped back to the first state of a demo).
    """

    def __init__(self, model, dims: Optional[Sequence[int]] = None, predict_dims: Optional[Sequence[int]] = None,
                 min_end: float = MIN_END):
        if isinstance(min_end, bool) or not isinstance(min_end, (int, float)) or not 0 <= min_end <= 1:
            raise ValueError(f"min_end must be a probability in [0, 1]; got {min_end!r}")
        with torch.no_grad():
            self.n_states = model.n_states
            self.max_duration = model.max_duration
            self.dtype = model.means.dtype
            self._log_init = model.log_init.detach().clone()
            self._init = self._log_init.exp()
            self._trans = model.log_trans.detach().exp().contiguous()
            self._dur = model.log_duration().detach().exp().contiguous()
            self._ended: Optional[Tensor] = None  # states with an "ended" copy (module docstring)
            log_end = getattr(model, "end_log_prob", None)
            if log_end is not None:
                # below min_end the end is taken as 0 (class docstring): an ended copy never decays,
                # so a crumb of mass there is revived by a constant reading's accumulated evidence
                end = log_end.detach().exp()
                end = torch.where(end >= min_end, end, torch.zeros_like(end))
                if bool((end > 0).any()):
                    self._init, self._trans, self._dur, self._ended = _with_ended_copies(
                        self._init, self._trans, self._dur, end)
            self._rows = self._trans.shape[0]  # rows of the table: K, or K + E with ended copies
            # survival S(j) = Σ_{d ≥ j} p(d), j = 1..D, for the state marginals of a prediction
            self._surv = self._dur.flip(-1).cumsum(-1).flip(-1)
            self._trans_t = self._trans.T.contiguous()
            self._neg_trans_t = -self._trans_t  # [a, c] = −p(c → a)
            self._block_size = PREDICT_BLOCK  # prediction in blocks of this many steps (_predict_blocked)
            tiny = torch.finfo(self.dtype).tiny
            self._band = (tiny ** (1 / 3), tiny ** (-1 / 3))  # 1e±102 in float64, 1e±12 in float32
            self._blocks: Dict[int, _RenewalBlocks] = {}
            self._cut_durations: Dict[int, Tensor] = {}
            self._hankels: Dict[Tuple[int, int], Tensor] = {}
            self._gather_indices: Dict[Tuple[str, int, int], Tensor] = {}
            self._constants: "OrderedDict[Tuple[int, ...], Tuple[Tensor, ...]]" = OrderedDict()  # _block_constants
            self._drifts: Dict[Tuple[int, int, int], int] = {}  # see _predict_blocked
            self._constants_for: Optional[Tensor] = None
            self._emission: Dict[Tuple[int, ...], tuple] = {}  # dims → (means, scale_tril, (n log 2π, ½ log det))
            self.dims = tuple(range(model.n_dims)) if dims is None else tuple(model._check_dims(dims))
            if predict_dims is None:
                predict_dims = model.groups.get("sensory", self.dims)
            self.predict_dims = tuple(model._check_dims(predict_dims))
            for d in {self.dims, self.predict_dims}:
                if d == tuple(range(model.n_dims)):
                    means, L = model.means.detach().clone(), model.scale_tril.detach().clone()
                else:
                    means, L = (t.detach().clone() for t in model.marginal(d))
                half_logdet = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)  # (K,)
                self._emission[d] = (means, L, (len(d) * math.log(2 * math.pi), half_logdet))
            self._zeros = torch.zeros(self.n_states, dtype=self.dtype)
            # where predict_dims sit in dims: predict's default reading is a slice of the last one
            self._predict_index = (torch.tensor([self.dims.index(d) for d in self.predict_dims])
                                   if set(self.predict_dims) <= set(self.dims) else None)
            self._zero_column = torch.zeros(self.n_states, 1, dtype=self.dtype)
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next step is t = 0."""
        self.t = 0
        self.table: Optional[Tensor] = None  # (K, D) filtered residual-time table
        self._mass: Optional[Tensor] = None
        # the last valid value of each of ``dims`` (NaN where never observed): what eq. 13 holds
        self.last_y: Optional[Tensor] = None
        # the (K,) log-density of last_y over dims when it was observed whole: predict's eq. 13 factor
        # for predict_dims == dims, computed once per step
        self._last_emission: Optional[Tensor] = None

    def _check_y(self, y, dims, name="y", allow_nan=False) -> Tensor:
        if not isinstance(y, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(y).__name__}")
        if y.shape != (len(dims),):
            raise ValueError(f"{name} has shape {tuple(y.shape)}; expected ({len(dims)},) for dims {list(dims)}")
        if allow_nan:
            if bool(torch.isinf(y).any()):
                raise ValueError(f"{name} contains inf; a missing entry is NaN, inf is an error")
        elif not torch.isfinite(y).all():
            raise ValueError(f"{name} contains NaN or inf")
        return y.to(self.dtype)

    def _marginal_dims(self, dims: Tuple[int, ...], observed) -> Tuple[int, ...]:
        """The observed subset of ``dims`` (a key of the emission cache; its marginal added once).

        Dropouts repeat a few mask patterns, so each pattern's marginal factor is computed once
        (:func:`~torchhsmm.gaussian.marginal`) and kept; there are at most 2^len(dims) of them.
        """
        sub = tuple(d for d, o in zip(dims, observed) if o)
        if sub not in self._emission:
            means, L, _ = self._emission[dims]
            mask = torch.tensor([bool(o) for o in observed])
            with torch.no_grad():
                means, L = marginal(means, L, mask)
            half_logdet = torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
            self._emission[sub] = (means, L, (len(sub) * math.log(2 * math.pi), half_logdet))
        return sub

    def _masked_emission(self, y: Tensor, dims: Tuple[int, ...], observed=None) -> Tensor:
        """(K,) log-densities of the observed entries of ``y`` (over ``dims``); 0 if none is observed.

        ``observed`` None: NaN entries are missing; else a bool sequence over ``dims``.
        """
        if observed is None:
            nan = torch.isnan(y)
            if not bool(nan.any()):
                return self.log_emission(y, dims)
            observed = (~nan).tolist()
        elif all(observed):
            return self.log_emission(y, dims)
        if not any(observed):
            return self._zeros
        sub = self._marginal_dims(dims, observed)
        return self.log_emission(y[torch.tensor(list(observed))], sub)

    def log_emission(self, y: Tensor, dims: Tuple[int, ...]) -> Tensor:
        """(K,) emission log-densities of one observation restricted to ``dims``."""
        if dims not in self._emission:
            raise ValueError(f"dims {list(dims)} are neither the filter's dims {list(self.dims)} "
                             f"nor its predict_dims {list(self.predict_dims)}")
        means, L, constant = self._emission[dims]
        # the expression of gaussian.emission_log_prob, with the log-determinant term computed once
        white = torch.linalg.solve_triangular(L, (y - means).unsqueeze(-1), upper=False)
        return -0.5 * (white.pow(2).sum((-2, -1)) + constant[0]) - constant[1]

    def _check_observed_y(self, y, observed) -> Tuple[Tensor, Optional[Tuple[bool, ...]]]:
        """Validate ``y`` and its mask for :meth:`step`; returns y and the mask (None: all observed)."""
        n = len(self.dims)
        if not isinstance(y, Tensor):
            raise TypeError(f"y must be a torch.Tensor; got {type(y).__name__}")
        if y.shape != (n,):
            raise ValueError(f"y has shape {tuple(y.shape)}; expected ({n},) for dims {list(self.dims)}")
        if observed is None:
            if bool(torch.isinf(y).any()):
                raise ValueError(f"y contains inf at entries {torch.isinf(y).nonzero().flatten().tolist()}; "
                                 "a missing entry is NaN (or pass observed=), inf is an error")
            nan = torch.isnan(y)
            mask = None if not bool(nan.any()) else tuple((~nan).tolist())
        else:
            _check_observed(observed, n)
            if observed.shape != (n,):
                raise ValueError(f"observed has shape {tuple(observed.shape)}; expected ({n},) like y")
            bad = observed & ~torch.isfinite(y)
            if bool(bad.any()):
                raise ValueError(f"y contains NaN or inf at entries {bad.nonzero().flatten().tolist()} "
                                 "that observed marks as observed")
            mask = None if bool(observed.all()) else tuple(observed.tolist())
        return y.to(self.dtype), mask

    @torch.no_grad()
    def step(self, y: Optional[Tensor], observed: Optional[Tensor] = None) -> FilterStep:
        """Absorb observation ``y`` (len(dims),) at the next time step (eq. 14).

        Missing readings (sensor dropout, occlusion) are marginalised: the emission of each state
        is the marginal Gaussian of the observed dimensions (the covariance's rows and columns of
        the missing ones dropped, :func:`~torchhsmm.gaussian.marginal`). ``observed`` (len(dims),)
        bool marks them (True = observed; the other entries of y are not read); with
        ``observed=None`` the NaN entries of y are the missing ones. inf is always an error.
        With nothing observed, and with ``y=None``, the step is the duration-only propagation
        (durations and transitions, log_increment 0: also the time-only baseline).
        Returns :class:`FilterStep` with probs (K,) and log_increment ().
        """
        if y is None:
            if observed is not None:
                raise ValueError("observed was given without y; pass y=None alone for a step without observation")
            return self._step(None)
        return self._step(*self._check_observed_y(y, observed))

    def _step(self, y: Optional[Tensor], observed: Optional[Tuple[bool, ...]] = None) -> FilterStep:
        """:meth:`step` on a trusted observation (right shape and dtype, no inf).

        ``observed``: None (the NaN entries of y, if any, are missing) or a bool tuple over dims.
        """
        if y is None:
            le = self._zeros
        else:
            if observed is None:
                nan = torch.isnan(y)
                if bool(nan.any()):
                    observed = tuple((~nan).tolist())
            le = self._masked_emission(y, self.dims, observed if observed is not None else (True,) * len(y))
        self.table, mass, inc = kernels.filter_step(self.table, self._init, self._trans, self._dur, self._lift(le))
        self._mass = self._fold(mass)
        log_inc = torch.tensor(inc, dtype=self.dtype)
        self.t += 1
        if y is not None:
            if observed is None:
                self.last_y = y
                self._last_emission = le
            else:
                self._last_emission = None  # eq. 13 holds the last valid value of each dimension through a dropout
                seen = torch.tensor(observed)
                held = y.new_full(y.shape, math.nan) if self.last_y is None else self.last_y
                self.last_y = torch.where(seen, y, held)
        return FilterStep(self._mass, log_inc)

    @torch.no_grad()
    def predict(self, horizon: int, mode: str = "sensory-constant", y: Optional[Tensor] = None) -> Tensor:
        """State probabilities over the next ``horizon`` steps, from the current table.

        mode "sensory-constant" (eq. 13, default): the emissions of ``predict_dims`` stay those
        of ``y`` (default: the last valid value of each of ``predict_dims``); NaN entries of y
        are missing (their marginal is held; with all of them missing, durations alone);
        "transitions" (eq. 12): durations and transitions only. The table is not changed.

        Shapes: y (len(predict_dims),) or None; returns (horizon, K), row h-1 =
        p(z_{t+h} | y_0..y_t, assumption of the mode).
        """
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an int >= 1; got {horizon!r}")
        if mode not in PREDICT_MODES:
            raise ValueError(f"mode must be one of {PREDICT_MODES}; got {mode!r}")
        if self.table is None:
            raise ValueError("predict needs at least one observation: call step(y) first")
        if mode == "transitions":
            log_factor = self._zeros
        else:
            if y is None and self.last_y is None:
                raise ValueError("y is required: no observation has been seen yet")
            if y is None and self._last_emission is not None and self.predict_dims == self.dims:
                return self._predict(self._last_emission, horizon)  # the step's own emission of last_y
            if y is None:
                if self._predict_index is None:
                    raise ValueError(f"y is required: the filter's dims {list(self.dims)} do not contain "
                                     f"predict_dims {list(self.predict_dims)}")
                y = self.last_y.index_select(0, self._predict_index)
            else:
                y = self._check_y(y, self.predict_dims, allow_nan=True)
            log_factor = self._masked_emission(y, self.predict_dims)
        return self._predict(log_factor, horizon)

    def _predict(self, log_factor: Tensor, horizon: int) -> Tensor:
        """(horizon, K) predicted state probabilities with constant per-state log-factors (K,).

        With the compiled kernels: the exact recursion (:func:`~torchhsmm.kernels.predict_steps`,
        about 100 µs for K = 8, H = 100); in pure torch: the blocked renewal solve, whose few large
        operations beat H small steps of Python.
        """
        log_factor = self._lift(log_factor)
        if kernels.uses_cpp(self.table, log_factor):
            table, dur = self._prediction_tables(horizon)
            return self._fold(kernels.predict_steps(table, self._trans, dur, log_factor, horizon))
        return self._fold(self._predict_blocked(log_factor, horizon))

    def _lift(self, log_factor: Tensor) -> Tensor:
        """(K,) per-state log-factors → one per table row (the ended copies share their state's)."""
        if self._ended is None:
            return log_factor
        return torch.cat([log_factor, log_factor.index_select(0, self._ended)])

    def _fold(self, probs: Tensor) -> Tensor:
        """(..., K + E) row probabilities → (..., K) state probabilities (running + ended)."""
        if self._ended is None:
            return probs
        K = self.n_states
        return probs[..., :K].index_add(-1, self._ended, probs[..., K:])

    def _prediction_tables(self, horizon: int):
        """The current table and the duration table cut to the horizon (the latter cached)."""
        cut = self._cut_durations.get(horizon)
        if cut is None:
            cut = self._cut_durations[horizon] = kernels.prediction_tables(self._dur, self._dur, self._surv, horizon)[1]
        return kernels.prediction_tables(self.table, self._dur, self._surv, horizon)[0], cut

    def _blocks_for(self, size: int) -> _RenewalBlocks:
        blocks = self._blocks.get(size)
        if blocks is None:
            blocks = self._blocks[size] = _renewal_blocks(self._dur, self._surv, size)
        return blocks

    def _durations_to(self, width: int) -> Tensor:
        """(K, width + 1): p(1) … p(width), then the tail S(width + 1) = P(d > width)."""
        dur = F.pad(self._dur, (0, max(0, width - self.max_duration)))[:, :width]
        surv = F.pad(self._surv, (0, max(0, width + 1 - self.max_duration)))
        return torch.cat([dur, surv[:, width:width + 1]], -1)

    def _hankel(self, B: int, width: int) -> Tensor:
        """(K, width + 1, B): p(B − m + r) for a segment entered at block step m = 1..B with residual
        r = 1..width after the block, then the tail S(B − m + width + 1) = P(residual > width) (cached)."""
        hankel = self._hankels.get((B, width))
        if hankel is None:
            D = self.max_duration
            m = torch.arange(1, B + 1).unsqueeze(-1)
            dur = F.pad(self._dur, (0, max(0, B + width - D)))
            surv = F.pad(self._surv, (0, max(0, B + width + 1 - D)))
            body = dur[:, (B - m) + torch.arange(width)]  # column d - 1 = B - m + r - 1
            hankel = torch.cat([body, surv[:, B - m + width]], -1).transpose(1, 2).contiguous()
            self._hankels[(B, width)] = hankel
        return hankel

    def _block_constants(self, blk: _RenewalBlocks, log_factor: Tensor, ref: int, drift: int, n: int):
        """What a block needs besides the table, for factors g = e / e_ref · exp(−drift) (cached).

        Returns powers (K, B + 1) = g^0 … g^B; the n·K × n·K system whose strict lower part holds
        the blocks −diag(p(l) g^l) Aᵀ at lag l (layout (h, a, j, c)); the survival Toeplitz
        (K, n, n) S(h−m+1) g^(h−m+1); and g^(B−m+1) for m = 1..B. The cache is cleared by
        :meth:`_predict_blocked` whenever the factors change.
        """
        key = (ref, drift, blk.size, n)
        constants = self._constants.get(key)
        if constants is not None:
            self._constants.move_to_end(key)
            return constants
        K = self._rows
        powers = ((log_factor - (log_factor[ref] + drift)).unsqueeze(-1) * blk.exponents).exp()
        g = powers[:, 1:]
        kern = F.pad(blk.dur * g, (0, 1))  # (K, B + 1): p(d) g^d for d = 1..B, then a zero slot
        blocks = kern.unsqueeze(-1) * self._neg_trans_t.unsqueeze(1)  # (K, B + 1, K): [a, l, c]
        system = blocks.view(-1).index_select(0, self._gather_index("system", blk, n)).view(n * K, n * K)
        survival = F.pad(blk.surv * g, (0, 1))  # (K, B + 1): S(l) g^l for l = 1..B, then a zero slot
        toeplitz = survival.view(-1).index_select(0, self._gather_index("survival", blk, n)).view(K, n, n)
        constants = (powers, system, toeplitz, g.flip(-1))
        self._constants[key] = constants
        if len(self._constants) > _CONSTANTS_KEPT:
            self._constants.popitem(last=False)
        return constants

    def _gather_index(self, name: str, blk: _RenewalBlocks, n: int) -> Tensor:
        """Flat gather indices (cached; index_select is much faster than advanced indexing here).

        "system": into the (K, B + 1, K) lag blocks [a, l, c], giving the (h, a, j, c) layout;
        "survival": into the (K, B + 1) survival powers [k, l], giving (k, h, m).
        """
        index = self._gather_indices.get((name, blk.size, n))
        if index is None:
            K, L = self._rows, blk.size + 1
            k = torch.arange(K)
            if name == "system":
                lag = blk.lag_end[:n, :n].view(n, 1, n, 1)
                index = (k.view(1, K, 1, 1) * L + lag) * K + k.view(1, 1, 1, K)
            else:
                index = k.view(K, 1, 1) * L + blk.lag_surv[:n, :n]
            index = self._gather_indices[(name, blk.size, n)] = index.reshape(-1)
        return index

    def _predict_blocked(self, log_factor: Tensor, H: int) -> Tensor:
        """Renewal form of the prediction, solved ``block_size`` steps at a time.

        With constant per-state emission factors e_k, a segment of state k lasting d steps carries
        p_k(d) e_k^d. Inside a block of B steps the masses of segments ending at each step solve
        one unit lower-triangular system of size B·K (ends = pending + Σ kern ∘ Aᵀ ends); the
        state marginals follow from the survival function, and the residual-time table after the
        block (renormalised) starts the next one. Only residual times within the rest of the
        horizon are kept one by one; a last column sums the longer ones.

        Range. The factors of a block are taken relative to its most probable state. The block's
        unnormalised totals must stay within 1e±102 in float64 (the middle third of the exponent
        range), so that a mass 1e-200 times smaller than the dominant one, which may become the
        dominant one later, is kept. The factors are also divided by exp(drift) per step, the
        drift that kept the same block in range at the previous call (0 at first). A block
        outside the band is redone once with the drift corrected by its mean decay per step,
        then halved; at size 1, one exact step of the filter recursion (eq. 14) is taken.
        """
        if self._constants_for is None or not torch.equal(self._constants_for, log_factor):
            self._constants.clear()
            self._constants_for = log_factor.clone()
        # (K, H + 1): residual times 1..H one by one, then all longer ones summed
        table = self.table
        D = self.max_duration
        if D > H:
            table = torch.cat([table[:, :H], table[:, H:].sum(-1, keepdim=True)], -1)
        else:
            table = F.pad(table, (0, H + 1 - D))
        out = []
        done, size = 0, min(self._block_size, H)
        while done < H:
            n = min(size, H - done)
            blk, more = self._blocks_for(size), done + n < H
            ref = int(table.sum(-1).argmax())
            key = (done, size, ref)
            drift = self._drifts.get(key, 0)  # what kept this block in range last time (ticks are alike)
            probs, next_table, total = self._renewal_block(blk, table, log_factor, ref, drift, n, more)
            if not self._in_band(total):
                last = float(total[n - 1])
                usable = 0 < last < math.inf
                if usable:
                    drift += round(math.log(last) / n)
                    probs, next_table, total = self._renewal_block(blk, table, log_factor, ref, drift, n, more)
                if not usable or not self._in_band(total):
                    if size > 1:
                        size = (size + 1) // 2
                        continue
                    probs, next_table = self._exact_step(table, log_factor)
                else:
                    self._drifts[key] = drift
            out.append(probs)
            table = next_table
            done += n
        return (torch.cat(out, -1) if len(out) > 1 else out[0]).T.contiguous()

    def _in_band(self, total: Tensor) -> bool:
        low, high = torch.aminmax(total)
        return self._band[0] <= float(low) and float(high) <= self._band[1]  # False for NaN

    def _renewal_block(self, blk: _RenewalBlocks, table: Tensor, log_factor: Tensor, ref: int, drift: int, n: int,
                       more: bool):
        """n ≤ B predicted steps from ``table`` (K, R + 1), R ≥ n the steps left in the horizon, as
        probabilities (K, n); if ``more`` (then n = B), the renormalised table (K, R − B + 1) after
        the block (else None); and the unnormalised totals of both, whose range shows whether the
        block kept its precision."""
        K = self._rows
        powers, system, toeplitz, g_rev = self._block_constants(blk, log_factor, ref, drift, n)
        pending = (table[:, :n] * powers[:, :n]).T.reshape(n * K, 1)  # segments of the table ending at h
        ends = torch.linalg.solve_triangular(system, pending, upper=False, unitriangular=True)
        starts = self._trans_t @ ends.view(n, K).T  # (K, n): mass entering each state at step m
        running = table.flip(-1).cumsum(-1).flip(-1)  # column h: Σ_{r > h} table(k, r), still running at h
        mass = torch.baddbmm((running[:, 1:n + 1] * powers[:, 1:n + 1]).unsqueeze(-1), toeplitz,
                             starts.unsqueeze(-1)).squeeze(-1)
        total = mass.sum(0)
        probs = mass / total
        if not more:
            return probs, None, total
        # table after the block: segments entered in it, and the pending ones shifted by B steps
        after = torch.bmm(self._hankel(n, table.shape[-1] - 1 - n), (starts * g_rev).unsqueeze(-1)).squeeze(-1)
        after += table[:, n:] * powers[:, n:]
        after_total = after.sum()
        return probs, after / after_total, torch.cat([total, after_total.unsqueeze(0)])

    def _exact_step(self, table: Tensor, log_factor: Tensor):
        """One step of the filter recursion (eq. 14) on a (K, R + 1) table whose last column sums
        residual times > R: the range-safe fallback of :meth:`_predict_blocked`."""
        width = table.shape[-1] - 2  # exact residual times after the step
        # propagate with durations cut at the new width (a zero column makes the table one shorter)
        pred = kernels.propagate(table, self._trans, F.pad(self._durations_to(width), (0, 1)))[0][:, :-1]
        new, mass, _ = emit_step(pred, log_factor)
        return mass.unsqueeze(-1), new

    def _predict_stepwise(self, factor: Tensor, H: int) -> Tensor:
        """The plain reference of the prediction: H steps of the filter recursion on the full table."""
        return self._fold(kernels.predict_steps(self.table, self._trans, self._dur, self._lift(factor.log()), H))


def _with_ended_copies(init: Tensor, trans: Tensor, dur: Tensor, end: Tensor):
    """Tables of the absorbing end (module docstring): init (K + E,), trans (K + E, K + E),
    dur (K + E, D) from init (K,), trans (K, K), dur (K, D) and end probabilities (K,); returns them
    and the (E,) states with an ended copy."""
    K, D = dur.shape
    ended = (end > 0).nonzero().flatten()
    E = ended.numel()
    rows = torch.arange(E)
    big = trans.new_zeros(K + E, K + E)
    big[:K, :K] = trans * (1 - end).unsqueeze(-1)
    big[ended, K + rows] = end[ended]
    big[K + rows, K + rows] = 1.0  # an ended copy re-enters itself after each one-step segment
    one_step = dur.new_zeros(E, D)
    one_step[:, 0] = 1.0
    return (torch.cat([init, init.new_zeros(E)]), big.contiguous(), torch.cat([dur, one_step]).contiguous(), ended)
