"""Online HSMM forward messages: filtering and receding-horizon prediction (paper sec. 3.2).

:class:`Filter` carries the filtered (K × Dmax) residual-time table: fixed memory, O(K·Dmax) per
step, and the same numbers as the offline :func:`~torchhsmm.messages.filter_messages` at every t.
Prediction starts from the current table (elapsed time is not forgotten) and leaves it unchanged.
"""

from __future__ import annotations

from typing import Dict, NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor

from .em import emission_log_prob
from .messages import emit_step, propagate

__all__ = ["Filter", "FilterStep", "PREDICT_MODES"]

PREDICT_MODES = ("sensory-constant", "transitions")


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
    """

    def __init__(self, model, dims: Optional[Sequence[int]] = None, predict_dims: Optional[Sequence[int]] = None):
        with torch.no_grad():
            self.n_states = model.n_states
            self.max_duration = model.max_duration
            self.dtype = model.means.dtype
            self._log_init = model.log_init.detach().clone()
            self._trans = model.log_trans.detach().exp()
            self._dur = model.log_duration().detach().exp()
            # survival S(j) = Σ_{d ≥ j} p(d), j = 1..D, for the state marginals of a prediction
            self._surv = self._dur.flip(-1).cumsum(-1).flip(-1)
            self._emission: Dict[Tuple[int, ...], Tuple[Tensor, Tensor]] = {}
            self.dims = tuple(range(model.n_dims)) if dims is None else tuple(model._check_dims(dims))
            if predict_dims is None:
                predict_dims = model.groups.get("sensory", self.dims)
            self.predict_dims = tuple(model._check_dims(predict_dims))
            for d in {self.dims, self.predict_dims}:
                if d == tuple(range(model.n_dims)):
                    self._emission[d] = (model.means.detach().clone(), model.scale_tril.detach().clone())
                else:
                    means, L = model.marginal(d)
                    self._emission[d] = (means.detach().clone(), L.detach().clone())
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next step is t = 0."""
        self.t = 0
        self.table: Optional[Tensor] = None  # (K, D) filtered residual-time table
        self._mass: Optional[Tensor] = None
        self.last_y: Optional[Tensor] = None

    def _check_y(self, y, dims, name="y") -> Tensor:
        if not isinstance(y, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(y).__name__}")
        if y.shape != (len(dims),):
            raise ValueError(f"{name} has shape {tuple(y.shape)}; expected ({len(dims)},) for dims {list(dims)}")
        if not torch.isfinite(y).all():
            raise ValueError(f"{name} contains NaN or inf")
        return y.to(self.dtype)

    def log_emission(self, y: Tensor, dims: Tuple[int, ...]) -> Tensor:
        """(K,) emission log-densities of one observation restricted to ``dims``."""
        if dims not in self._emission:
            raise ValueError(f"dims {list(dims)} are neither the filter's dims {list(self.dims)} "
                             f"nor its predict_dims {list(self.predict_dims)}")
        means, L = self._emission[dims]
        return emission_log_prob(y.unsqueeze(0), means, L)[0]

    @torch.no_grad()
    def step(self, y: Optional[Tensor]) -> FilterStep:
        """Absorb observation ``y`` (len(dims),) at the next time step.

        ``y=None`` advances one step without an observation (durations and transitions only: the
        time-only baseline); its log_increment is 0.
        Returns :class:`FilterStep` with probs (K,) and log_increment ().
        """
        if y is None:
            le = torch.zeros(self.n_states, dtype=self.dtype)
        else:
            y = self._check_y(y, self.dims)
            le = self.log_emission(y, self.dims)
        if self.table is None:
            pred = self._log_init.exp().unsqueeze(-1) * self._dur
        else:
            pred, _ = propagate(self.table, self._trans, self._dur)
        self.table, self._mass, log_inc = emit_step(pred, le)
        self.t += 1
        if y is not None:
            self.last_y = y
        return FilterStep(self._mass.clone(), log_inc)

    @torch.no_grad()
    def predict(self, horizon: int, mode: str = "sensory-constant", y: Optional[Tensor] = None) -> Tensor:
        """State probabilities over the next ``horizon`` steps, from the current table.

        mode "sensory-constant" (eq. 13, default): the emissions of ``predict_dims`` stay those
        of ``y`` (default: the last observation, restricted to ``predict_dims``);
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
        K, D = self._dur.shape
        if mode == "transitions":
            factor = torch.ones(K, dtype=self.dtype)
        else:
            if y is None and self.last_y is None:
                raise ValueError("y is required: no observation has been seen yet")
            if y is None:
                y = self.last_y[[self.dims.index(d) for d in self.predict_dims]] if set(self.predict_dims) <= set(self.dims) else None
                if y is None:
                    raise ValueError(f"y is required: the filter's dims {list(self.dims)} do not contain "
                                     f"predict_dims {list(self.predict_dims)}")
            else:
                y = self._check_y(y, self.predict_dims)
            le = self.log_emission(y, self.predict_dims)
            factor = (le - le.max()).exp()
        probs = self._predict_renewal(factor, horizon)
        if probs is None:  # every reachable path underflowed: exact, normalised step-by-step pass
            probs = self._predict_stepwise(factor, horizon)
        return probs

    def _predict_renewal(self, factor: Tensor, H: int) -> Optional[Tensor]:
        """Renewal form: O(H) steps of two small ops, then one convolution for the marginals.

        With constant per-state emission factors e_k a segment of k lasting d carries
        p_k(d) e_k^d; ``end[h]`` holds the mass of segments ending at t+h and ``start[h]`` the
        mass entering a state at t+h.
        """
        K, D = self._dur.shape
        dtype = self.dtype
        powers = factor.unsqueeze(-1) ** torch.arange(D + H + 1, dtype=dtype)  # (K, D+H+1): e_k^j
        kern = (self._dur * powers[:, 1:D + 1]).T.contiguous()  # (D, K): p_k(d) e_k^d
        end = torch.zeros(H + D, K, dtype=dtype)
        # pending segments: (k, r) ends at t + r - 1 after r - 1 more emissions
        end[:D] = (self.table * powers[:, :D]).T
        start = torch.empty(H + 1, K, dtype=dtype)
        trans_t = self._trans.T.contiguous()  # start = Aᵀ end, written in place
        for h in range(1, H + 1):
            torch.mv(trans_t, end[h - 1], out=start[h])
            end[h:h + D].addcmul_(start[h], kern)
        hs = torch.arange(1, H + 1)
        # pending part: Σ_{r > h} table(k, r) e_k^h
        suffix = torch.cat([self.table.flip(-1).cumsum(-1).flip(-1), torch.zeros(K, H + 1, dtype=dtype)], -1)
        probs = (suffix[:, hs] * powers[:, hs]).T  # (H, K)
        # started part: Σ_m start[m] S_k(h - m + 1) e_k^(h - m + 1), a causal convolution
        surv = torch.cat([torch.zeros(K, 1, dtype=dtype), self._surv, torch.zeros(K, H, dtype=dtype)], -1)
        lag = (hs[:, None] - hs[None, :] + 1).clamp(min=0)  # (H, H); lag 0 picks S(0) := 0
        toeplitz = (surv * powers)[:, lag]  # (K, H, H)
        probs = probs + (toeplitz @ start[1:].T.unsqueeze(-1)).squeeze(-1).T
        total = probs.sum(-1, keepdim=True)
        if not (total > 0).all() or not torch.isfinite(total).all():
            return None
        return probs / total

    def _predict_stepwise(self, factor: Tensor, H: int) -> Tensor:
        le = factor.log()
        table = self.table
        out = []
        for _ in range(H):
            pred, _ = propagate(table, self._trans, self._dur)
            table, mass, _ = emit_step(pred, le)
            out.append(mass)
        return torch.stack(out)
