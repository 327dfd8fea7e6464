"""The receding-horizon policy of the paper (sec. 3, DESIGN §1 steps 1-4) and its rollout loop.

Every replanning tick (the HSMM's time step, 100 Hz by default):

1. filter the current state with the sensorimotor reading (eq. 9-11, 14);
2. predict the state sequence over the horizon (eq. 13 "sensory-constant", eq. 12
   "transitions", or "time-only", which ignores sensing as the paper's baseline) and take the most
   probable state per step;
3. φ per step, GMR in every frame (eq. 3-4), transform (eq. 5) and product over frames (eq. 6-8)
   give the targets ``{x̂_t, Σ̂_t}``;
4. minimal-intervention LQT with ``Q_t = Σ̂_t⁻¹`` on the position (eq. 15-17) gives the gains;
   for a model with velocity blocks the targets are full states [x̂^P, x̂^V] and Q_t the full-state
   precision of the product of frames.

A controller at a higher rate (500 Hz by default) applies the first step's feedback,
``u = K^P (x̂^P − x^P) + K^V (x̂^V − x^V)`` (eq. 16), to a plant: the :class:`PointMass` here, or
any object with ``position``, ``velocity`` and ``step(u, f_ext)`` (the Baxter arm in ``robots``).

A batch of B situations (starts, frames, readings, plants; one model, or one per element with
:meth:`ReplanningPolicy.stack`) runs through the same steps once per tick for all B: see
:class:`ReplanningPolicy` and :func:`rollout`.
"""

from __future__ import annotations

import copy
import math
from typing import Callable, List, NamedTuple, Optional, Sequence, Union

import numpy as np

import torch
from torch import Tensor

from .frames import frame_gaussians_to_world, lift_frames, validate_frames
from .gaussian import condition
from ._checks import warn_at_caller
from .lqt import LQTGains, LQTSolver, double_integrator, stacked_feedback, tracking_reference
from .online import Filter, FilterBatch
from .phase import PhaseModel, phase_schedule_batch_numpy, phase_schedule_numpy

__all__ = ["Plan", "ReplanningPolicy", "PointMass", "Rollout", "rollout", "POLICY_MODES"]

POLICY_MODES = ("sensory-constant", "transitions", "time-only")


class Plan(NamedTuple):
    """One replanning tick.

    filtered (K,) p(z_t | y_0..t); probs (H, K) predicted; states (H,) argmax per step;
    phi (H,); target (H, D) and target_cov (H, D, D) = x̂_t, Σ̂_t for t+1..t+H (D = d, or 2d =
    [position, velocity] for a model with velocity blocks);
    K_P, K_V (H, d, d) gains of eq. 16; feedforward (H, d): u_t = k_t − K_t x_t;
    reference (d2,) = [x̂^P; x̂^V] of the first step in eq. 16 form;
    gain (d, 2d) = [K^P K^V] of the first step, contiguous for :meth:`ReplanningPolicy.control`
    (optional: None in plans built elsewhere);
    missing_ticks: consecutive ticks, up to and including this one, whose sensory reading had a
    missing (NaN) entry (0: the reading is complete);
    hold: True when the reading has been missing for longer than ``max_missing_s`` and the plan
    is the safe hold (target at the current position, K^P = 0, damping K^V only).

    A plan of a batch of B situations (:meth:`ReplanningPolicy.replan` with x of shape (B, d))
    has a leading B on every tensor above, and missing_ticks (B,) int and hold (B,) bool tensors.
    """

    filtered: Tensor
    probs: Tensor
    states: Tensor
    phi: Tensor
    target: Tensor
    target_cov: Tensor
    K_P: Tensor
    K_V: Tensor
    feedforward: Tensor
    reference: Tensor
    gain: Optional[Tensor] = None
    missing_ticks: int = 0
    hold: bool = False

    def __repr__(self) -> str:
        """A summary (horizon, current and planned states, φ range, hold), not the tensors."""
        if self.states.dim() == 2:
            return (f"Plan(batch of {self.states.shape[0]}, H={self.states.shape[1]}, now={self.filtered.argmax(-1).tolist()}, "
                    f"hold={self.hold.tolist()})")
        H = int(self.states.shape[0])
        runs = torch.unique_consecutive(self.states).tolist()
        shown = runs if len(runs) <= 8 else runs[:8] + ["…"]
        phi = f"{float(self.phi.min()):.2f}..{float(self.phi.max()):.2f}" if H else "-"
        text = (f"Plan(H={H}, now={int(self.filtered.argmax())} (p={float(self.filtered.max()):.3f}), "
                f"planned states {shown}, phi {phi}, target[0]={[round(float(v), 4) for v in self.target[0]]}")
        if self.missing_ticks:
            text += f", missing_ticks={self.missing_ticks}"
        return text + (", hold)" if self.hold else ")")


FAR_READING_SD = 5.0  # a reading farther than this from every state's sensory Gaussian is warned about


class ReplanningPolicy:
    """Steps 1-4 of the reproduction loop for a fitted :class:`~torchhsmm.sensorimotor.SensorimotorHSMM`.

    Args:
        model: the fitted sensorimotor (or motor-only) model.
        phase: a :class:`~torchhsmm.phase.PhaseModel` for relative-time GMR, or None for one
            static target per state (the variant of Fig. 13). φ runs over the phase model's run
            lengths (``PhaseModel.durations``, those φ was fitted on), is clamped to [−1, 1] and
            held at 1 past a state's run length (and so in an end state, which the plan keeps):
            the GMR target is held at φ = 1, never extrapolated.
        dt: seconds per HSMM step = replanning period.
        horizon: T of the plan, in steps.
        mode: "sensory-constant" (eq. 13), "transitions" (eq. 12) or "time-only" (no sensing).
        control_weight: R of eq. 15 (R = r I), in (m/s²)⁻² for a unit mass.
        observe: what the filter sees at each tick: "sensorimotor" (robot position in every frame
            and the sensory reading, eq. 1) or "sensory" (the sensory reading alone, eq. 13).
            Ignored in "time-only" mode.
        max_missing_s: seconds a sensory reading may stay missing (NaN entries of ``s``, e.g. an
            occluded hand) before the policy switches to the safe hold; None: never. Until then
            the filter marginalises the missing entries (:meth:`Filter.step
            <torchhsmm.online.Filter.step>`) and eq. 13 holds the last valid value of each entry
            (durations alone before any valid reading). Once the reading is complete again the
            policy plans as usual. Not used in "time-only" mode, which ignores the reading.
        hold_damping: c of the safe hold, u = −c v (s⁻¹ for a unit mass): no stiffness, so the
            robot only brakes (its speed decays as e^(−c t)) and ``Plan.hold`` says so.

    Batch of situations. :meth:`replan` and :func:`rollout` also take a leading batch of B
    situations (x, v (B, d), s (B, ds), A (B, P, d, d), b (B, P, d), a plant with (B, d)
    position and velocity): per tick one filter step, one prediction
    (:class:`~torchhsmm.online.FilterBatch`), one GMR and product of frames and one Riccati
    solve (eq. 15-17, a leading batch of the LQT solver) for all B, and the controller tick
    (eq. 16) for all B at once. Each element keeps its own filter table, dropout count and safe
    hold. Element i equals a single policy run on situation i to rounding (tested to 1e-12 in
    float64); the single (1-D x) call is unchanged. :meth:`stack` makes one batched policy of
    several fitted models (element i uses model i).
    """

    def __init__(self, model, phase: Optional[PhaseModel] = None, dt: float = 0.01, horizon: int = 100,
                 mode: str = "sensory-constant", control_weight: float = 1e-3, observe: str = "sensorimotor",
                 max_missing_s: Optional[float] = 1.0, hold_damping: float = 10.0):
        if mode not in POLICY_MODES:
            raise ValueError(f"mode must be one of {POLICY_MODES}; got {mode!r}")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an int >= 1; got {horizon!r}")
        if not (isinstance(dt, (int, float)) and dt > 0):
            raise ValueError(f"dt must be a positive float (seconds); got {dt!r}")
        if mode != "time-only" and mode == "sensory-constant" and not model.sensory_dim:
            raise ValueError("mode 'sensory-constant' needs a model with sensory dimensions; "
                             "use 'transitions' or 'time-only' for a motor-only model")
        if observe not in ("sensorimotor", "sensory"):
            raise ValueError(f"observe must be 'sensorimotor' or 'sensory'; got {observe!r}")
        if observe == "sensory" and not model.sensory_dim and mode != "time-only":
            raise ValueError("observe='sensory' needs a model with sensory dimensions")
        if max_missing_s is not None and not (isinstance(max_missing_s, (int, float)) and not isinstance(max_missing_s, bool)
                                              and max_missing_s >= 0 and not math.isnan(max_missing_s)):
            raise ValueError(f"max_missing_s must be None or a float >= 0 (seconds); got {max_missing_s!r}")
        if not (isinstance(hold_damping, (int, float)) and not isinstance(hold_damping, bool)
                and 0 < hold_damping < math.inf):
            raise ValueError(f"hold_damping must be a positive finite float (1/s); got {hold_damping!r}")
        self.max_missing_s, self.hold_damping = max_missing_s, float(hold_damping)
        # hold once the reading has been missing for more ticks than this (None or inf: never)
        self._max_missing_ticks = (None if max_missing_s is None or max_missing_s == math.inf
                                   else math.floor(max_missing_s / dt + 1e-9))
        self.model, self.phase, self.dt, self.horizon, self.mode = model, phase, dt, horizon, mode
        self.observe = observe
        d = model.motor_dim
        D = getattr(model, "frame_dim", d)  # d, or 2d with velocity blocks
        self._blocks = D // d
        self.dtype = model.means.dtype
        predict_dims = model.sensory_dims or None
        dims = model.sensory_dims if observe == "sensory" and mode != "time-only" else None
        self.filter = Filter(model, dims=dims, predict_dims=predict_dims)
        self.system = double_integrator(d, dt, dtype=self.dtype)
        self.solver = LQTSolver(self.system.A, self.system.B, control_weight)
        # φ's clock: the run lengths fit_phase put φ on (PhaseModel.durations), not the HSMM's
        # duration means, which censored EM makes long for states the demos end in
        durations = None if phase is None else getattr(phase, "durations", None)
        source = model.dur_mean if durations is None else durations
        self.expected = source.detach().to(model.means.dtype).clone()
        if phase is not None:
            K, P = model.n_states, model.n_frames
            if tuple(phase.loc.shape) != (K, P, 1 + D) or tuple(phase.cov.shape) != (K, P, 1 + D, 1 + D):
                raise ValueError(f"phase has loc {tuple(phase.loc.shape)} and cov {tuple(phase.cov.shape)}; expected "
                                 f"({K}, {P}, {1 + D}) and ({K}, {P}, {1 + D}, {1 + D}) for this model")
        # Per-tick work is kept to what changes between ticks; see _frame_targets and _check.
        with torch.no_grad():
            self._local = _local_targets(model, phase)
        self._expected_np = self.expected.numpy()
        self._world_for: Optional[tuple] = None  # (A, b) copies the per-state world targets belong to
        self._world: Optional[tuple] = None
        self._validated: Optional[tuple] = None  # (A, version, b, version) last validated by _check
        self._sensory_for: Optional[Tensor] = None  # the reading the prediction factors belong to
        self._sensory_factor: Optional[Tensor] = None
        self._sensory_whiten = None  # (mean (K, ds), inverse Cholesky factor (K, ds, ds)) of each state's reading
        self._warned_far = False
        if model.sensory_dim and mode != "time-only":
            idx = torch.tensor(model.sensory_dims)
            with torch.no_grad():
                cov = model.covariances[:, idx[:, None], idx[None, :]]
                L, info = torch.linalg.cholesky_ex(cov)
                if not bool(info.any()):  # a singular block (a hand-made model): nothing to measure against
                    eye = torch.eye(len(idx), dtype=cov.dtype).expand_as(cov)
                    whiten = torch.linalg.solve_triangular(L, eye, upper=False)
                    self._sensory_whiten = (model.means.detach()[:, idx].clone(), whiten)
        self._members: Optional[List["ReplanningPolicy"]] = None  # stack(): one policy per batch element
        self._bt: Optional[dict] = None  # constants of the batched path for one batch size (_batch_tables)
        self.reset()

    @classmethod
    def stack(cls, policies: Sequence["ReplanningPolicy"]) -> "ReplanningPolicy":
        """One batched policy of B policies built with the same settings: element i of every
        batched :meth:`replan` uses ``policies[i]``'s model and phase model (e.g. the
        leave-one-out folds, each fitted without its left-out demo).

        The models must share K, the frames, the dimensions and the dtype; their Dmax and end
        states may differ: the filter's tables are padded exactly (rows and columns of zero
        probability, :class:`~torchhsmm.online.FilterBatch`). The stacked policy plans batches
        of exactly B situations (x of shape (B, d)); the policies themselves are not changed.
        """
        policies = list(policies)
        if not policies or not all(isinstance(p, ReplanningPolicy) for p in policies):
            raise TypeError(f"policies must be a non-empty sequence of ReplanningPolicy; got "
                            f"{[type(p).__name__ for p in policies]}")
        first = policies[0]

        def settings(p):
            m = p.model
            return (type(p).__name__, p.dt, p.horizon, p.mode, p.observe, p.max_missing_s, p.hold_damping,
                    tuple(p.solver.R.flatten().tolist()), m.n_states, m.n_frames, m.motor_dim, m.sensory_dim,
                    p._blocks, p.dtype, tuple(m.sensory_dims), p.phase is None)

        names = ("class", "dt", "horizon", "mode", "observe", "max_missing_s", "hold_damping", "control_weight",
                 "n_states", "n_frames", "motor_dim", "sensory_dim", "velocity blocks", "dtype", "sensory_dims",
                 "phase is None")
        want = settings(first)
        for i, p in enumerate(policies[1:], 1):
            got = settings(p)
            if got != want:
                j = next(j for j in range(len(got)) if got[j] != want[j])
                raise ValueError(f"policies[{i}] has {names[j]} {got[j]!r}; expected {want[j]!r} like policies[0]")
        out = copy.copy(first)
        out._members, out._bt = policies, None
        out.filter = copy.copy(first.filter)  # the stacked policy's reset must not touch policies[0]
        out.reset()
        return out

    def reset(self) -> None:
        self.filter.reset()
        self.current: Optional[int] = None
        self.elapsed = 0
        self.missing_ticks = 0
        self._held_s: Optional[Tensor] = None  # last valid value of each sensory entry (eq. 13)
        self._batch_size: Optional[int] = None  # B of the batched calls since the reset
        if self._bt is not None:
            self._bt["filter"].reset()

    def _check(self, x, v, s, A, b):
        if isinstance(x, Tensor) and x.dim() == 2:
            return self._check_batch(x, v, s, A, b)
        if self._members is not None:
            raise ValueError(f"x has shape {tuple(getattr(x, 'shape', ()))}; a stacked policy plans a batch of "
                             f"{len(self._members)} situations: expected ({len(self._members)}, {self.model.motor_dim})")
        d, ds = self.model.motor_dim, self.model.sensory_dim
        for name, value, shape in (("x", x, f"({d},) position"), ("v", v, f"({d},) velocity"),
                                   ("s", s, f"({ds},) sensory values")):
            if value is not None and not isinstance(value, Tensor):  # a list or an array: say so, not "shape ()"
                raise TypeError(f"{name} is a {type(value).__name__}; expected a torch.Tensor of shape {shape}")
        for name, value in (("x", x), ("v", v)):
            if not isinstance(value, Tensor) or value.shape != (d,):
                raise ValueError(f"{name} has shape {tuple(getattr(value, 'shape', ()))}; expected ({d},)")
        if ds:
            if not isinstance(s, Tensor) or s.shape != (ds,):
                raise ValueError(f"s has shape {tuple(getattr(s, 'shape', ()))}; expected ({ds},) sensory values")
        # a missing sensory entry is NaN (marginalised); the robot's own x and v must be readings
        readings = (("x", x), ("v", v))
        if not bool(torch.isfinite(torch.cat([value.to(self.dtype) for _, value in readings])).all()):
            bad = next(name for name, value in readings if not bool(torch.isfinite(value).all()))
            raise ValueError(f"{bad} contains NaN or inf; only the sensory reading s may have missing (NaN) entries")
        if ds and bool(torch.isinf(s).any()):
            raise ValueError("s contains inf; a missing sensory entry is NaN, inf is an error")
        # frames are usually the same tensors tick after tick: validate them again only when changed
        if (self._validated is None or A is not self._validated[0] or b is not self._validated[2]
                or A._version != self._validated[1] or b._version != self._validated[3]):
            validate_frames(A, b)
            if A.shape != (self.model.n_frames, d, d):
                raise ValueError(f"A has shape {tuple(A.shape)}; expected ({self.model.n_frames}, {d}, {d})")
            self._validated = (A, A._version, b, b._version)
        if self._sensory_whiten is not None and not self._warned_far:
            self._warn_if_far(s)

    def _warn_if_far(self, s: Tensor) -> None:
        """One warning per policy when a reading lies more than :data:`FAR_READING_SD` standard
        deviations (Mahalanobis) from every state's sensory Gaussian: a reading in other units
        (cm into a metre model) or far outside the demonstrations, which the policy extrapolates
        without a word otherwise. A reading with a missing (NaN) entry is not judged."""
        mean, whiten = self._sensory_whiten
        s = s.to(mean.dtype)
        if not bool(torch.isfinite(s).all()):
            return
        distance = (whiten @ (s - mean).unsqueeze(-1)).squeeze(-1).norm(dim=-1)  # (K,)
        nearest = float(distance.min())
        if nearest > FAR_READING_SD:
            self._warned_far = True
            _warn_far_reading("s", s, nearest)

    def _frame_targets(self, A: Tensor, b: Tensor):
        """Per-state world targets for these frames (eq. 5-8), recomputed only when the frames change.

        Returns m0, m1 (K, D), cov (K, D, D) and precision (K, D, D): the target of state k at
        relative time φ is N(m0_k + φ m1_k, cov_k) (the product mean is linear in the frame means,
        which are affine in φ; the covariances do not depend on φ).
        """
        if self._world_for is not None and torch.equal(A, self._world_for[0]) and torch.equal(b, self._world_for[1]):
            return self._world
        # velocity blocks: every block rotated by A_j, only the position translated by b_j
        self._world = _world_targets(*self._local, *lift_frames(A, b, self._blocks))
        self._world_for = (A.clone(), b.clone())
        return self._world

    def _prediction_factor(self, s: Tensor) -> Tensor:
        """(K,) sensory log-densities of eq. 13 for the reading held constant over the horizon."""
        if self._sensory_for is None or not torch.equal(s, self._sensory_for):
            # NaN entries (never observed yet): their marginal; none observed: durations alone
            self._sensory_factor = self.filter.emission_factor(s, validate=False)
            self._sensory_for = s.clone()
        return self._sensory_factor

    @torch.inference_mode()
    def replan(self, x: Tensor, v: Tensor, s: Optional[Tensor], A: Tensor, b: Tensor, validate: bool = True) -> Plan:
        """One tick: filter, predict, targets, gains (steps 1-4).

        Shapes: x, v (d,) robot position and velocity (world); s (ds,) sensory reading (or None
        for a motor-only model), NaN entries missing (dropout: see ``max_missing_s``);
        A (P, d, d), b (P, d) the current frames. Returns :class:`Plan`.
        A batch of B situations: x, v (B, d), s (B, ds), A (B, P, d, d), b (B, P, d) (class
        docstring); the Plan then has a leading B. The batch size is fixed from the first batched
        call until :meth:`reset`.
        ``validate=False`` skips the input checks (a trusted loop; frames are re-validated only
        when they change anyway). Runs in inference mode (less per-operation overhead than
        no_grad): the Plan's tensors are inference tensors, to be read or cloned, not modified
        in place.
        """
        if isinstance(x, Tensor) and x.dim() == 2:
            return self._replan_batch(x, v, s, A, b, validate)
        if validate or self._members is not None:
            self._check(x, v, s, A, b)
        dtype = self.dtype
        x, A, b = x.to(dtype), A.to(dtype), b.to(dtype)
        if s is not None and self.model.sensory_dim:
            s = s.to(dtype)
        else:
            s = None
        # a dropped reading: NaN entries of s, marginalised by the filter (observed mask below)
        s_seen = None  # bool tuple over s when an entry is missing
        if s is not None:
            nan = torch.isnan(s)
            if bool(nan.any()):
                s_seen = tuple((~nan).tolist())
        self.missing_ticks = self.missing_ticks + 1 if s_seen is not None else 0
        if s is not None:  # eq. 13 holds the last valid value of each entry
            self._held_s = s if s_seen is None else torch.where(
                ~nan, s, s.new_full(s.shape, math.nan) if self._held_s is None else self._held_s)
        # 1. filter (eq. 9-11, 14) on the observation of eq. 1: ξ_j = A_j⁻¹ (x − b_j), then s
        if self.mode == "time-only":
            step = self.filter.step(None, validate=False)
        elif self.observe == "sensory":
            step = self.filter.step(s, s_seen, validate=False)
        else:
            xi = self.model.motor_observations(x.unsqueeze(0), A, b, v.to(dtype).unsqueeze(0))[0]  # (P·D,)
            seen = None if s_seen is None else (True,) * xi.shape[0] + s_seen
            step = self.filter.step(xi if s is None else torch.cat([xi, s]), seen, validate=False)
        current = int(step.probs.argmax())
        self.elapsed = self.elapsed + 1 if current == self.current else 0
        self.current = current
        # 2. plan (eq. 12 or 13) and the most probable state per step
        factor = self._prediction_factor(self._held_s) if self.mode == "sensory-constant" else None
        probs = self.filter.predict_from(factor, self.horizon)
        states = probs.argmax(-1)
        # 3. targets: φ per step, GMR (eq. 3-4), frames and their product (eq. 5-8)
        planned = states.numpy()
        continues = int(planned[0]) == current
        phi = torch.from_numpy(phase_schedule_numpy(planned, self._expected_np, self.elapsed + 1 if continues else None))
        if (self.mode != "time-only" and self._max_missing_ticks is not None
                and self.missing_ticks > self._max_missing_ticks):
            cov = self._frame_targets(A, b)[2]
            return self._safe_hold(step.probs, probs, states, phi, cov.index_select(0, states), x)
        return self.plan_from(states, phi, A, b, filtered=step.probs, probs=probs)

    def plan_from(self, states: Tensor, phi: Tensor, A: Tensor, b: Tensor, *, filtered: Tensor, probs: Tensor) -> Plan:
        """Steps 3-4 for a given state sequence and φ: targets (eq. 3-8), gains (eq. 15-17).

        Shapes: states (H,) int; phi (H,); A (P, d, d), b (P, d) in the policy's dtype (unchecked);
        filtered (K,), probs (H, K) are recorded in the Plan only. :meth:`replan` calls it with
        the filter's prediction; a reproduction that follows a given timing (the experiments'
        timing oracle) calls it with that timing instead. A batch: states, phi (B, H); A (B, P, d, d),
        b (B, P, d); filtered (B, K), probs (B, H, K) (the Plan's missing_ticks and hold are then
        the batch's counts and False: :meth:`replan` applies the safe hold after it).
        """
        if states.dim() == 2:
            return self._plan_from_batch(states, phi, A, b, filtered, probs)
        m0, m1, cov, precision = self._frame_targets(A, b)
        target = torch.addcmul(m0.index_select(0, states), m1.index_select(0, states), phi.unsqueeze(-1))
        precision = precision.index_select(0, states)
        # 4. gains (eq. 15-17) and the eq. 16 reference of the first step
        gains = self.solver.solve(target, precision, validate=False)
        reference = _first_reference(gains, target[0, : self.model.motor_dim])
        return Plan(filtered, probs, states, phi, target, cov.index_select(0, states), gains.K_P, gains.K_V,
                    gains.k, reference, gains.K[0].contiguous(), self.missing_ticks)

    def _safe_hold(self, filtered: Tensor, probs: Tensor, states: Tensor, phi: Tensor, target_cov: Tensor,
                   x: Tensor) -> Plan:
        """The plan after a dropout longer than ``max_missing_s``: target at the current position
        (zero velocity), K^P = 0 and K^V = c I (damping only), so u = −c v brakes the robot and
        pulls it nowhere. filtered, probs, states, phi and target_cov are what the filter and the
        prediction say meanwhile (for the record; the hold does not track them)."""
        H, d = self.horizon, self.model.motor_dim
        zeros = x.new_zeros(d)
        target = (x if self._blocks == 1 else torch.cat([x, zeros.expand(self._blocks - 1, d).reshape(-1)]))
        damping = self.hold_damping * torch.eye(d, dtype=x.dtype)
        K_P = x.new_zeros(H, d, d)
        K_V = damping.expand(H, d, d)
        gain = torch.cat([K_P[0], damping], -1)
        return Plan(filtered, probs, states, phi, target.expand(H, -1), target_cov, K_P, K_V, x.new_zeros(H, d),
                    torch.cat([x, zeros]), gain, self.missing_ticks, True)

    @staticmethod
    def control(plan: Plan, x: Tensor, v: Tensor) -> Tensor:
        """Eq. 16 with the first step's gains: u = K^P (x̂^P − x) + K^V (x̂^V − v)
        (:func:`~torchhsmm.lqt.stacked_feedback`). Shapes (d,) → (d,), or a batch (B, d) → (B, d)
        with a batched plan."""
        gain = plan.gain if plan.gain is not None else torch.cat([plan.K_P[..., 0, :, :], plan.K_V[..., 0, :, :]], -1)
        return stacked_feedback(gain, plan.reference, torch.cat([x, v], -1))


    # ------------------------------------------------------------------ batch of situations

    def _batch_tables(self, B: int) -> dict:
        """Constants of the batched path for B elements (built once per batch size): the
        :class:`~torchhsmm.online.FilterBatch`, the per-state local targets (B, K, P, D), the φ
        clocks (B, K) and the far-reading test of every element's model."""
        members = self._members if self._members is not None else [self]
        if self._bt is not None and self._bt["B"] == B:
            return self._bt
        many = len(members) > 1

        def stacked(values):
            t = torch.stack(values) if many else values[0].unsqueeze(0)
            return t.expand(B, *t.shape[1:])

        whiten = None
        if all(m._sensory_whiten is not None for m in members):
            whiten = tuple(stacked([m._sensory_whiten[i] for m in members]) for i in range(2))
        self._bt = {
            "B": B, "filter": FilterBatch([m.filter for m in members], B),
            "local": tuple(stacked([m._local[i] for m in members]) for i in range(3)),
            "expected": np.stack([m._expected_np for m in members] * (1 if many else B)),
            "whiten": whiten, "rows": torch.arange(B).unsqueeze(-1),
            "world_for": None, "world": None, "validated": None, "factor_for": None, "factor": None,
        }
        return self._bt

    def _check_batch(self, x, v, s, A, b):
        """The input checks of :meth:`_check` for a batch: every argument names its expected (B, ...) shape."""
        d, ds, P = self.model.motor_dim, self.model.sensory_dim, self.model.n_frames
        for name, value in (("x", x), ("v", v), ("s", s), ("A", A), ("b", b)):
            if value is not None and not isinstance(value, Tensor):
                raise TypeError(f"{name} is a {type(value).__name__}; expected a torch.Tensor")
        B = x.shape[0]
        if self._members is not None and B != len(self._members):
            raise ValueError(f"x has a batch of {B} situations; expected {len(self._members)}, one per stacked model")
        if self._batch_size is not None and B != self._batch_size:
            raise ValueError(f"x has a batch of {B} situations; expected {self._batch_size} like the previous "
                             "ticks (reset() to change the batch)")
        expected = [("x", x, (B, d), "position"), ("v", v, (B, d), "velocity"), ("A", A, (B, P, d, d), "frames"),
                    ("b", b, (B, P, d), "frame origins")]
        if ds:
            expected.append(("s", s, (B, ds), "sensory values"))
        for name, value, shape, what in expected:
            if not isinstance(value, Tensor) or tuple(value.shape) != shape:
                raise ValueError(f"{name} has shape {tuple(getattr(value, 'shape', ()))}; expected {shape} {what} "
                                 f"for a batch of {B} situations")
        if not bool(torch.isfinite(torch.cat([x.to(self.dtype), v.to(self.dtype)], -1)).all()):
            bad = "x" if not bool(torch.isfinite(x).all()) else "v"
            raise ValueError(f"{bad} contains NaN or inf; only the sensory reading s may have missing (NaN) entries")
        if ds and bool(torch.isinf(s).any()):
            raise ValueError("s contains inf; a missing sensory entry is NaN, inf is an error")
        bt = self._batch_tables(B)
        seen = bt["validated"]
        if seen is None or A is not seen[0] or b is not seen[2] or A._version != seen[1] or b._version != seen[3]:
            validate_frames(A, b)
            bt["validated"] = (A, A._version, b, b._version)
        if bt["whiten"] is not None and not self._warned_far:
            self._warn_if_far_batch(s.to(self.dtype), *bt["whiten"])

    def _warn_if_far_batch(self, s: Tensor, mean: Tensor, whiten: Tensor) -> None:
        """:meth:`_warn_if_far` for every element at once (one warning per policy)."""
        distance = (whiten @ (s.unsqueeze(-2) - mean).unsqueeze(-1)).squeeze(-1).norm(dim=-1).amin(-1)  # (B,)
        judged = torch.isfinite(s).all(-1)
        if bool((judged & (distance > FAR_READING_SD)).any()):
            i = int((judged & (distance > FAR_READING_SD)).nonzero()[0])
            self._warned_far = True
            _warn_far_reading(f"s[{i}]", s[i], float(distance[i]))

    def _frame_targets_batch(self, A: Tensor, b: Tensor):
        """:meth:`_frame_targets` for a batch: m0, m1 (B, K, D), cov and precision (B, K, D, D), for
        each element's model and frames (eq. 5-8), recomputed only when the frames change."""
        bt = self._bt
        seen = bt["world_for"]
        if seen is not None and torch.equal(A, seen[0]) and torch.equal(b, seen[1]):
            return bt["world"]
        intercept, slope, cov = bt["local"]
        A_l, b_l = lift_frames(A, b, self._blocks)  # (B, P, D, D), (B, P, D)
        offsets = torch.stack([b_l, torch.zeros_like(b_l)]).unsqueeze(2)  # (2, B, 1, P, D)
        world = frame_gaussians_to_world(torch.stack([intercept, slope]), cov, A_l.unsqueeze(1), offsets,
                                         validate=False)
        bt["world"] = (world.loc[0], world.loc[1], world.cov[0], world.precision[0])
        bt["world_for"] = (A.clone(), b.clone())
        return bt["world"]

    def _replan_batch(self, x: Tensor, v: Tensor, s: Optional[Tensor], A: Tensor, b: Tensor, validate: bool) -> Plan:
        """:meth:`replan` for a batch of B situations (shapes: :meth:`replan`)."""
        if validate:
            self._check_batch(x, v, s, A, b)
        B = x.shape[0]
        self._batch_size = B
        bt = self._batch_tables(B)
        dtype = self.dtype
        x, v, A, b = x.to(dtype), v.to(dtype), A.to(dtype), b.to(dtype)
        s = s.to(dtype) if s is not None and self.model.sensory_dim else None
        first = not isinstance(self.missing_ticks, Tensor)
        if first:  # the first tick since reset: per-element state
            self.missing_ticks = torch.zeros(B, dtype=torch.long)
            self.elapsed = torch.zeros(B, dtype=torch.long)
        if s is not None:
            nan = torch.isnan(s)
            missing = nan.any(-1)
            self.missing_ticks = torch.where(missing, self.missing_ticks + 1, 0)
            held = s.new_full(s.shape, math.nan) if self._held_s is None else self._held_s
            self._held_s = torch.where(nan, held, s)  # eq. 13 holds the last valid value of each entry
        else:
            self.missing_ticks = torch.zeros(B, dtype=torch.long)
        filt = bt["filter"]
        # 1. filter (eq. 9-11, 14) on eq. 1's observation per element; NaN entries of s marginalised
        if self.mode == "time-only":
            step = filt.step(None)
        elif self.observe == "sensory":
            step = filt.step(s)
        else:
            xi = self.model.motor_observations(x.unsqueeze(-2), A.unsqueeze(-4), b.unsqueeze(-3),
                                               v.unsqueeze(-2))[:, 0]  # (B, P·D)
            step = filt.step(xi if s is None else torch.cat([xi, s], -1))
        current = step.probs.argmax(-1)
        if self.current is not None:
            self.elapsed = torch.where(current == self.current, self.elapsed + 1, 0)
        self.current = current
        # 2. plan (eq. 12 or 13) and the most probable state per step
        factor = None
        if self.mode == "sensory-constant":
            if bt["factor_for"] is None or not torch.equal(self._held_s, bt["factor_for"]):
                bt["factor"] = filt.emission(self._held_s, filt.predict_dims)
                bt["factor_for"] = self._held_s.clone()
            factor = bt["factor"]
        probs = filt.predict_from(factor, self.horizon)  # (B, H, K)
        states = probs.argmax(-1)
        # 3. φ per element (its own model's clock), then targets and gains for all at once
        continues = states[:, 0] == current
        phi = torch.from_numpy(phase_schedule_batch_numpy(
            states.numpy(), bt["expected"], torch.where(continues, self.elapsed + 1, -1).numpy()))
        plan = self._plan_from_batch(states, phi, A, b, step.probs, probs)
        if self.mode == "time-only" or self._max_missing_ticks is None:
            return plan
        hold = self.missing_ticks > self._max_missing_ticks
        if not bool(hold.any()):
            return plan
        return self._safe_hold_batch(plan, hold, x)

    def _plan_from_batch(self, states: Tensor, phi: Tensor, A: Tensor, b: Tensor, filtered: Tensor,
                         probs: Tensor) -> Plan:
        """:meth:`plan_from` for a batch: states, phi (B, H); one Riccati solve for all B."""
        B = states.shape[0]
        bt = self._batch_tables(B)
        m0, m1, cov, precision = self._frame_targets_batch(A, b)
        rows = bt["rows"]
        target = torch.addcmul(m0[rows, states], m1[rows, states], phi.unsqueeze(-1))  # (B, H, D)
        gains = self.solver.solve(target, precision[rows, states], validate=False)
        d = self.model.motor_dim
        first = LQTGains(gains.K[:, :1], gains.k[:, :1])
        reference = tracking_reference(first, target[:, :1, :d], validate=False)[:, 0]
        missing = self.missing_ticks if isinstance(self.missing_ticks, Tensor) else torch.zeros(B, dtype=torch.long)
        return Plan(filtered, probs, states, phi, target, cov[rows, states], gains.K_P, gains.K_V, gains.k,
                    reference, gains.K[:, 0].contiguous(), missing, torch.zeros(B, dtype=torch.bool))

    def _safe_hold_batch(self, plan: Plan, hold: Tensor, x: Tensor) -> Plan:
        """:meth:`_safe_hold` for the elements where ``hold`` (B,) is True; the others keep their plan."""
        B, H, d = x.shape[0], self.horizon, self.model.motor_dim
        zeros = x.new_zeros(B, d)
        target = torch.cat([x] + [zeros] * (self._blocks - 1), -1)  # (B, D): here, at rest
        damping = self.hold_damping * torch.eye(d, dtype=x.dtype)
        h3, h4 = hold.view(B, 1, 1), hold.view(B, 1, 1, 1)
        gain_hold = torch.cat([torch.zeros_like(damping), damping], -1)
        return plan._replace(
            target=torch.where(h3, target.unsqueeze(1).expand(B, H, -1), plan.target),
            K_P=torch.where(h4, 0.0, plan.K_P), K_V=torch.where(h4, damping, plan.K_V),
            feedforward=torch.where(h3, 0.0, plan.feedforward),
            reference=torch.where(hold.view(B, 1), torch.cat([x, zeros], -1), plan.reference),
            gain=torch.where(h3, gain_hold, plan.gain), hold=hold)

def _warn_far_reading(name: str, s: Tensor, nearest: float) -> None:
    """The warning of :meth:`ReplanningPolicy._warn_if_far` for reading ``name`` = ``s`` (ds,), ``nearest``
    standard deviations from the closest state's sensory Gaussian (single and batched ticks alike)."""
    warn_at_caller(f"{name} = {[round(float(u), 4) for u in s]} lies {nearest:.1f} standard deviations from "
                   f"the nearest state's sensory Gaussian (more than {FAR_READING_SD:g} from every state): "
                   "far outside the demonstrations, or in other units (the model's lengths are in "
                   "metres); the policy extrapolates from it", UserWarning)


def _local_targets(model, phase: Optional[PhaseModel]):
    """Per state and frame, the target in the frame as an affine function of φ (eq. 3-4).

    Returns intercept, slope (K, P, D) and cov (K, P, D, D): N(intercept + φ slope, cov), with
    slope Σ^Oφ Σ^φ⁻¹ and cov the conditional covariance of eq. 4 (independent of φ). Without a
    phase model: the static frame Gaussians of the states, slope 0.
    """
    if phase is None:
        means, covs = model.frame_gaussians()
        return means.detach().clone(), torch.zeros_like(means), covs.detach().clone()
    loc, cov = phase.loc.detach(), phase.cov.detach()
    at_zero = condition(loc, cov, [0], torch.zeros_like(loc[..., :1]))
    return at_zero.loc, cov[..., 1:, 0] / cov[..., :1, 0], at_zero.cov


def _world_targets(intercept: Tensor, slope: Tensor, cov: Tensor, A: Tensor, b: Tensor):
    """Eq. 5-8 for every state at once: :func:`~torchhsmm.frames.frame_gaussians_to_world`.

    The product's mean is Λ⁻¹ Σ_j Λ_j μ_j, linear in the frame means, which are affine in φ:
    intercept and slope go through one call as a leading batch of two, the slope (a direction)
    untranslated. A and b act on the whole block (lifted for velocity blocks, see
    :func:`~torchhsmm.frames.lift_frames`). Returns m0, m1 (K, D), cov (K, D, D), precision (K, D, D).
    """
    offsets = torch.stack([b, torch.zeros_like(b)]).unsqueeze(1)  # (2, 1, P, d)
    world = frame_gaussians_to_world(torch.stack([intercept, slope]), cov, A, offsets, validate=False)
    return world.loc[0], world.loc[1], world.cov[0], world.precision[0]


def _first_reference(gains, target_position: Tensor) -> Tensor:
    """:func:`~torchhsmm.lqt.tracking_reference` of the first step only."""
    first = LQTGains(gains.K[:1], gains.k[:1])
    return tracking_reference(first, target_position.unsqueeze(0), validate=False)[0]


def _describe(value) -> str:
    if isinstance(value, Tensor):
        return f"a {value.dtype} tensor of shape {tuple(value.shape)}"
    return f"a {type(value).__name__}"


class PointMass:
    """Unit-mass point in d dimensions, ``m ẍ = u + f_ext``, semi-implicit Euler at ``dt``.

    A batch of B independent points: position and velocity (B, d), u and f_ext (B, d)."""

    def __init__(self, position: Tensor, velocity: Optional[Tensor] = None, dt: float = 0.002, mass: float = 1.0):
        """position, velocity: (d,) or (B, d) tensors in m and m/s (velocity default zero); dt in s; mass in kg."""
        if not isinstance(position, Tensor) or position.ndim not in (1, 2) or not position.dtype.is_floating_point:
            raise TypeError(f"position must be a floating (d,) or (B, d) torch.Tensor in metres; got "
                            f"{_describe(position)}")
        if velocity is not None and (not isinstance(velocity, Tensor) or velocity.shape != position.shape):
            raise TypeError(f"velocity must be a torch.Tensor of shape {tuple(position.shape)} like position; got "
                            f"{_describe(velocity)}")
        for name, value in (("dt", dt), ("mass", mass)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
                raise ValueError(f"{name} must be a positive finite number; got {value!r}")
        self.position = position.clone()
        self.velocity = torch.zeros_like(position) if velocity is None else velocity.clone()
        self.dt, self.mass = dt, mass

    def step(self, u: Tensor, f_ext: Optional[Tensor] = None) -> None:
        force = u if f_ext is None else u + f_ext
        self.velocity = self.velocity + self.dt * force / self.mass
        self.position = self.position + self.dt * self.velocity


class Rollout(NamedTuple):
    """Record of a rollout: control ticks (N) and replanning ticks (M).

    t (N,) seconds; x, v, u, f_ext (N, d); plan_t (M,); filtered (M, K); states (M, H);
    phi (M, H); targets (M, H, D); target_cov (M, H, D, D) (D = 2d with velocity blocks); K_P, K_V (M, d, d) first-step gains;
    reference (M, 2d) first-step eq. 16 reference; extra: plant-specific records (dict of lists);
    missing_ticks (M,) and hold (M,) bool: :attr:`Plan.missing_ticks` and :attr:`Plan.hold` per plan.
    A batched :func:`rollout` returns one Rollout per element, each with its own N and M.
    """

    t: Tensor
    x: Tensor
    v: Tensor
    u: Tensor
    f_ext: Tensor
    plan_t: Tensor
    filtered: Tensor
    states: Tensor
    phi: Tensor
    targets: Tensor
    target_cov: Tensor
    K_P: Tensor
    K_V: Tensor
    reference: Tensor
    extra: dict
    missing_ticks: Optional[Tensor] = None
    hold: Optional[Tensor] = None


def rollout(policy: ReplanningPolicy, plant, n_ticks: Union[int, Sequence[int], Tensor],
            sensory: Callable[[float], Optional[Tensor]], frames: Callable[[float], tuple],
            force: Optional[Callable[[float, Tensor, Tensor], Tensor]] = None, substeps: int = 5,
            record: Optional[Callable[[object], dict]] = None) -> Union[Rollout, List[Rollout]]:
    """Drive ``plant`` with the policy for ``n_ticks`` replanning ticks of ``policy.dt``.

    Args:
        plant: has ``position``, ``velocity`` (d,) and ``step(u, f_ext)`` at ``policy.dt / substeps``.
        sensory: t → sensory reading (the person may move), or None for a motor-only model.
        frames: t → (A (P, d, d), b (P, d)), the current task parameters.
        force: optional (t, x, v) → external force (d,) on the plant (a push).
        substeps: control ticks per replanning tick (500 Hz for 100 Hz planning: 5).
        record: optional plant → dict of extra per-control-tick values (e.g. joint states).

    A batch of B situations: a plant with (B, d) position and velocity (e.g. a batched
    :class:`PointMass`); sensory t → (B, ds), frames t → (A (B, P, d, d), b (B, P, d)), force
    (t, x, v) → (B, d), all B elements planned and controlled together (one batched
    :meth:`~ReplanningPolicy.replan` and one eq. 16 tick per step). ``n_ticks`` is an int or B
    per-element lengths: the loop runs the longest, and element i's record stops after its own
    ``n_ticks[i]`` ticks (masked, not padded: what happens to it afterwards is not recorded, so
    the callbacks must only accept any t up to the longest). Returns a list of B
    :class:`Rollout`, element i's own record, exactly what a single rollout of it returns in
    shapes (record values that are tensors with a leading B are split per element).
    """
    position = getattr(plant, "position", None)
    if isinstance(position, Tensor) and position.dim() == 2:
        return _rollout_batch(policy, plant, n_ticks, sensory, frames, force, substeps, record)
    if isinstance(n_ticks, bool) or not isinstance(n_ticks, int) or n_ticks < 1:
        raise ValueError(f"n_ticks must be an int >= 1; got {n_ticks!r}")
    log, plans, plan_t, extra = _drive(policy, plant, n_ticks, sensory, frames, force, substeps, record)
    stack = torch.stack
    dtype = policy.dtype
    return Rollout(
        torch.tensor(log["t"], dtype=dtype), stack(log["x"]), stack(log["v"]), stack(log["u"]), stack(log["f"]),
        torch.tensor(plan_t, dtype=dtype), stack([p.filtered for p in plans]), stack([p.states for p in plans]),
        stack([p.phi for p in plans]), stack([p.target for p in plans]), stack([p.target_cov for p in plans]),
        stack([p.K_P[0] for p in plans]), stack([p.K_V[0] for p in plans]), stack([p.reference for p in plans]),
        {k: torch.stack(v) if isinstance(v[0], Tensor) else v for k, v in extra.items()},
        torch.tensor([p.missing_ticks for p in plans]), torch.tensor([p.hold for p in plans]),
    )


def _drive(policy: ReplanningPolicy, plant, n_ticks: int, sensory, frames, force, substeps: int, record):
    """The loop of :func:`rollout` (single or batched plant alike): ``n_ticks`` plans, each followed by
    ``substeps`` eq. 16 control ticks. Returns the per-control-tick log (t, x, v, u, f lists), the
    plans, their times and the ``record`` values."""
    policy.reset()
    dt_c = policy.dt / substeps
    log = {k: [] for k in ("t", "x", "v", "u", "f")}
    plans: List[Plan] = []
    plan_t = []
    extra: dict = {}
    no_force = None
    for i in range(n_ticks):
        t = i * policy.dt
        A, b = frames(t)
        plan = policy.replan(plant.position, plant.velocity, sensory(t), A, b)
        plans.append(plan)
        plan_t.append(t)
        for j in range(substeps):
            tc = t + j * dt_c
            x, v = plant.position, plant.velocity
            u = policy.control(plan, x, v)  # eq. 16 (for all B at once with a batched plant)
            if force is not None:
                f = force(tc, x, v)
            else:  # one zero tensor for every tick (the log stacks copies)
                no_force = torch.zeros_like(u) if no_force is None else no_force
                f = no_force
            log["t"].append(tc)
            log["x"].append(x)
            log["v"].append(v)
            log["u"].append(u)
            log["f"].append(f)
            if record is not None:
                for k, value in record(plant).items():
                    extra.setdefault(k, []).append(value)
            plant.step(u, f)
    return log, plans, plan_t, extra


def _rollout_batch(policy, plant, n_ticks, sensory, frames, force, substeps, record) -> List[Rollout]:
    """:func:`rollout` for a batched plant (see there)."""
    B = plant.position.shape[0]
    if isinstance(n_ticks, Tensor):
        n_ticks = n_ticks.tolist()
    if isinstance(n_ticks, (list, tuple)):
        if len(n_ticks) != B:
            raise ValueError(f"n_ticks has {len(n_ticks)} lengths; expected one per situation: B = {B} "
                             f"(the plant's position is {tuple(plant.position.shape)})")
        lengths = list(n_ticks)
    else:
        lengths = [n_ticks] * B
    for n in lengths:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n_ticks must be an int >= 1 or B such ints; got {n_ticks!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps must be an int >= 1; got {substeps!r}")
    log, plans, plan_t, extra = _drive(policy, plant, max(lengths), sensory, frames, force, substeps, record)
    dtype = policy.dtype
    t_all = torch.tensor(log["t"], dtype=dtype)
    plan_t = torch.tensor(plan_t, dtype=dtype)
    stack = {k: torch.stack(log[k], 1) for k in ("x", "v", "u", "f")}  # (B, N, d)
    fields = {
        "filtered": torch.stack([p.filtered for p in plans], 1), "states": torch.stack([p.states for p in plans], 1),
        "phi": torch.stack([p.phi for p in plans], 1), "targets": torch.stack([p.target for p in plans], 1),
        "target_cov": torch.stack([p.target_cov for p in plans], 1),
        "K_P": torch.stack([p.K_P[:, 0] for p in plans], 1), "K_V": torch.stack([p.K_V[:, 0] for p in plans], 1),
        "reference": torch.stack([p.reference for p in plans], 1),
        "missing_ticks": torch.stack([p.missing_ticks for p in plans], 1),
        "hold": torch.stack([p.hold for p in plans], 1),
    }
    extra_t = {k: torch.stack(v, 1) if isinstance(v[0], Tensor) and v[0].dim() >= 1 and v[0].shape[0] == B else v
               for k, v in extra.items()}
    out = []
    for e, M in enumerate(lengths):
        N = M * substeps
        f = {k: value[e, :M].contiguous() for k, value in fields.items()}
        ex = {k: value[e, :N].contiguous() if isinstance(value, Tensor) else value[:N] for k, value in extra_t.items()}
        out.append(Rollout(t_all[:N], *(stack[k][e, :N].contiguous() for k in ("x", "v", "u", "f")), plan_t[:M],
                           f["filtered"], f["states"], f["phi"], f["targets"], f["target_cov"], f["K_P"], f["K_V"],
                           f["reference"], ex, f["missing_ticks"], f["hold"]))
    return out
