"""Online HSMM forward messages: filtering and receding-horizon prediction (paper sec. 3.2).

:class:`Filter` carries the filtered (K × Dmax) residual-time table: fixed memory, O(K·Dmax) per
step, and the same numbers as the offline :func:`~torchhsmm.messages.filter_messages` at every t.
Prediction starts from the current table (elapsed time is not forgotten) and leaves it unchanged.
The per-step recursions are those of :mod:`torchhsmm.kernels`: with the compiled kernels the
prediction runs the exact recursion (``kernels.predict_steps``) on the table cut to the horizon;
in pure torch it solves the renewal equation a block of steps at a time
(:class:`~torchhsmm.kernels.BlockedPredictor`), whose few large operations beat a hundred small ones.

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
from typing import Dict, NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor

from . import kernels
from .gaussian import _check_observed, marginal, whitened_log_prob

__all__ = ["Filter", "FilterBatch", "FilterStep", "PREDICT_MODES", "MIN_END"]

PREDICT_MODES = ("sensory-constant", "transitions")
MIN_END = 0.05  # run-time floor of the end probabilities (Filter, min_end)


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
            # the pure-torch prediction: the blocked renewal solve of kernels (its caches live there)
            self._predictor = kernels.BlockedPredictor(self._trans, self._dur)
            self._surv = self._predictor.surv  # S(j) = Σ_{d ≥ j} p(d), for the cut tables of the compiled path
            self._cut_durations: Dict[int, Tensor] = {}
            self._emission: Dict[Tuple[int, ...], tuple] = {}  # dims → (means, scale_tril, ½ log det)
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
                self._emission[d] = (means, L, half_logdet)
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
            self._emission[sub] = (means, L, half_logdet)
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
        means, L, half_logdet = self._emission[dims]
        # the log-determinant term is computed once per dims, at construction
        return whitened_log_prob((y - means).unsqueeze(-1), L, half_logdet)[:, 0]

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
    def step(self, y: Optional[Tensor], observed=None, validate: bool = True) -> FilterStep:
        """Absorb observation ``y`` (len(dims),) at the next time step (eq. 14).

        Missing readings (sensor dropout, occlusion) are marginalised: the emission of each state
        is the marginal Gaussian of the observed dimensions (the covariance's rows and columns of
        the missing ones dropped, :func:`~torchhsmm.gaussian.marginal`). ``observed`` (len(dims),)
        bool marks them (True = observed; the other entries of y are not read); with
        ``observed=None`` the NaN entries of y are the missing ones. inf is always an error.
        With nothing observed, and with ``y=None``, the step is the duration-only propagation
        (durations and transitions, log_increment 0: also the time-only baseline).
        ``validate=False`` skips the checks for a trusted per-tick loop (the policy): y must then
        have the right shape and dtype and no inf, and ``observed`` may also be a tuple of bools.
        Returns :class:`FilterStep` with probs (K,) and log_increment ().
        """
        if not validate:
            return self._step(y, None if observed is None else tuple(bool(o) for o in observed))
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

    def emission_factor(self, y: Tensor, dims: Optional[Sequence[int]] = None, validate: bool = True) -> Tensor:
        """(K,) emission log-densities of the observed (non-NaN) entries of ``y`` over ``dims``.

        ``dims``: the filter's ``dims`` or ``predict_dims`` (default); a missing entry's
        marginal is taken (:meth:`step`), and with nothing observed the factor is 0 (durations
        alone). The factor :meth:`predict_from` holds over a horizon (eq. 13). Shapes:
        y (len(dims),) → (K,). ``validate=False`` skips the checks (trusted y of the filter's dtype).
        """
        dims = self.predict_dims if dims is None else tuple(int(d) for d in dims)
        if dims not in (self.dims, self.predict_dims):
            raise ValueError(f"dims {list(dims)} are neither the filter's dims {list(self.dims)} "
                             f"nor its predict_dims {list(self.predict_dims)}")
        return self._masked_emission(self._check_y(y, dims, allow_nan=True) if validate else y, dims)

    @torch.no_grad()
    def predict_from(self, log_factor: Optional[Tensor], horizon: int) -> Tensor:
        """State probabilities over the next ``horizon`` steps from the current table, with the
        (K,) log emission factor ``log_factor`` applied at every predicted step.

        ``log_factor`` None: durations and transitions alone (eq. 12); a reading's
        :meth:`emission_factor` held constant: eq. 13. No checks (a per-tick call of the policy;
        :meth:`predict` is the checked entry). The table is not changed. Returns (horizon, K).
        """
        return self._predict(self._zeros if log_factor is None else log_factor, horizon)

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
        return self._fold(self._predictor.predict(self.table, log_factor, horizon))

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

    def _predict_stepwise(self, factor: Tensor, H: int) -> Tensor:
        """The plain reference of the prediction: H steps of the filter recursion on the full table."""
        return self._fold(kernels.predict_steps(self.table, self._trans, self._dur, self._lift(factor.log()), H))


class FilterBatch:
    """B streams filtered together: one table (B, R, D) stepped and predicted in one call per tick.

    Built from :class:`Filter` objects: one (every stream uses its model) or one per stream
    (stacked models, e.g. the leave-one-out folds: stream i uses ``filters[i]``'s model). The
    models must share the number of states, the dims and predict_dims and the dtype; their
    table sizes may differ and are padded exactly: a model with fewer rows (R_i = K + E_i, E_i
    its states with an ended copy) gets rows of zero initial, transition and duration
    probability, which never carry mass; a shorter Dmax gets duration columns of probability
    0. Zero rows and columns add exact zeros to every sum, so each stream's numbers are those of
    its own :class:`Filter` up to the order of the rounding.

    :meth:`step` is :meth:`Filter.step` for all B at once (eq. 14; NaN entries of a stream's
    reading are marginalised for that stream alone), :meth:`predict_from` is
    :meth:`Filter.predict_from` (eq. 12-13) by the exact recursion
    (:func:`~torchhsmm.kernels.predict_steps` over the batch). No input checks: the batched
    policy (:class:`~torchhsmm.policy.ReplanningPolicy`) validates its inputs.
    """

    def __init__(self, filters: Sequence[Filter], batch: int):
        filters = list(filters)
        if len(filters) not in (1, batch):
            raise ValueError(f"filters has {len(filters)} filters; expected 1 or the batch size {batch}")
        first = filters[0]
        for i, f in enumerate(filters[1:], 1):
            same = (f.n_states == first.n_states and f.dims == first.dims and f.predict_dims == first.predict_dims
                    and f.dtype == first.dtype)
            if not same:
                raise ValueError(f"filters[{i}] has {f.n_states} states, dims {list(f.dims)}, predict_dims "
                                 f"{list(f.predict_dims)} and dtype {f.dtype}; expected those of filters[0] "
                                 f"({first.n_states}, {list(first.dims)}, {list(first.predict_dims)}, {first.dtype})")
        self.batch, self.n_states, self.dtype = batch, first.n_states, first.dtype
        self.dims, self.predict_dims = first.dims, first.predict_dims
        self.members = filters if len(filters) == batch else filters * batch  # stream i's own Filter
        K = self.n_states
        R = max(f._rows for f in filters)
        D = max(f.max_duration for f in filters)
        dtype = self.dtype

        def padded(f):
            r, d = f._rows, f.max_duration
            init = torch.zeros(R, dtype=dtype)
            init[:r] = f._init
            trans = torch.zeros(R, R, dtype=dtype)
            trans[:r, :r] = f._trans
            dur = torch.zeros(R, D, dtype=dtype)
            dur[:r, :d] = f._dur
            row_state = torch.zeros(R, dtype=torch.long)  # a padded row has no mass: any state will do
            row_state[:K] = torch.arange(K)
            if f._ended is not None:
                row_state[K:r] = f._ended
            fold = torch.zeros(R, K, dtype=dtype)
            fold[torch.arange(r), row_state[:r]] = 1.0
            return init, trans, dur, row_state, fold

        per = [padded(f) for f in filters]
        stack = lambda i: torch.stack([p[i] for p in per]).expand(batch, *per[0][i].shape).contiguous()
        self._init, self._trans, self._dur, self._row_state, fold = (stack(i) for i in range(5))
        self._surv = self._dur.flip(-1).cumsum(-1).flip(-1)
        # rows are the states themselves (no ended copy, no padding): lift and fold are identities
        self._plain = R == K
        self._fold_matrix = fold
        self._cut_durations: Dict[int, Tensor] = {}
        self._emission: Dict[Tuple[int, ...], tuple] = {}
        for d in {self.dims, self.predict_dims}:
            parts = [f._emission[d] for f in filters]
            self._emission[d] = tuple(torch.stack([p[i] for p in parts]).expand(batch, *parts[0][i].shape)
                                      for i in range(3))
        self._zeros = torch.zeros(batch, K, dtype=dtype)
        self.reset()

    def reset(self) -> None:
        """Forget every stream: the next step is t = 0."""
        self.t = 0
        self.table: Optional[Tensor] = None  # (B, R, D)

    def emission(self, y: Tensor, dims: Tuple[int, ...]) -> Tensor:
        """(B, K) log-densities of the observed (non-NaN) entries of each stream's reading y (B, len(dims));
        a stream with a missing entry takes its own filter's marginal (:meth:`Filter.emission_factor`)."""
        means, L, half_logdet = self._emission[dims]
        out = whitened_log_prob((y.unsqueeze(-2) - means).unsqueeze(-1), L, half_logdet)[..., 0]
        missing = torch.isnan(y).any(-1)
        if bool(missing.any()):
            out = out.clone()
            for i in missing.nonzero().flatten().tolist():
                out[i] = self.members[i]._masked_emission(y[i], dims)
        return out

    def _lift(self, factor: Tensor) -> Tensor:
        return factor if self._plain else factor.gather(-1, self._row_state)

    def _fold(self, probs: Tensor) -> Tensor:
        """(B, ..., R) row probabilities → (B, ..., K): a 0/1 matrix, so each state's value is the exact
        sum of its running and ended rows (the other terms are exact zeros)."""
        if self._plain:
            return probs
        if probs.dim() == 2:
            return (probs.unsqueeze(-2) @ self._fold_matrix).squeeze(-2)
        return probs @ self._fold_matrix

    @torch.no_grad()
    def step(self, y: Optional[Tensor]) -> FilterStep:
        """One step for every stream (eq. 14): y (B, len(dims)) with NaN entries missing, or None
        (the duration-only step). Returns FilterStep(probs (B, K), log_increment (B,))."""
        le = self._zeros if y is None else self.emission(y, self.dims)
        self.table, mass, inc = kernels.filter_step(self.table, self._init, self._trans, self._dur, self._lift(le))
        self.t += 1
        return FilterStep(self._fold(mass), inc)

    @torch.no_grad()
    def predict_from(self, log_factor: Optional[Tensor], horizon: int) -> Tensor:
        """(B, horizon, K) predicted state probabilities from the current tables with constant
        (B, K) log-factors (None: eq. 12, durations and transitions alone; an :meth:`emission`
        held constant: eq. 13), on the tables cut to the horizon (exact)."""
        factor = self._lift(self._zeros if log_factor is None else log_factor)
        cut = self._cut_durations.get(horizon)
        if cut is None:
            cut = self._cut_durations[horizon] = kernels.prediction_tables(self._dur, self._dur, self._surv, horizon)[1]
        table = kernels.prediction_tables(self.table, self._dur, self._surv, horizon)[0]
        return self._fold(kernels.predict_steps(table, self._trans, cut, factor, horizon))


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
