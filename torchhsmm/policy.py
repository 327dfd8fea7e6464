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
"""

from __future__ import annotations

import math
from typing import Callable, List, NamedTuple, Optional

import torch
from torch import Tensor

from .frames import frame_gaussians_to_world, lift_frames, validate_frames
from .gaussian import condition
from ._checks import warn_at_caller
from .lqt import LQTGains, LQTSolver, double_integrator, stacked_feedback, tracking_reference
from .online import Filter
from .phase import PhaseModel, phase_schedule_numpy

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
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self.current: Optional[int] = None
        self.elapsed = 0
        self.missing_ticks = 0
        self._held_s: Optional[Tensor] = None  # last valid value of each sensory entry (eq. 13)

    def _check(self, x, v, s, A, b):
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
            warn_at_caller(f"s = {[round(float(v), 4) for v in s]} lies {nearest:.1f} standard deviations from "
                            f"the nearest state's sensory Gaussian (more than {FAR_READING_SD:g} from every state): "
                            "far outside the demonstrations, or in other units (the model's lengths are in "
                            "metres); the policy extrapolates from it", UserWarning)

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
        ``validate=False`` skips the input checks (a trusted loop; frames are re-validated only
        when they change anyway). Runs in inference mode (less per-operation overhead than
        no_grad): the Plan's tensors are inference tensors, to be read or cloned, not modified
        in place.
        """
        if validate:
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
        timing oracle) calls it with that timing instead.
        """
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
        (:func:`~torchhsmm.lqt.stacked_feedback`). Shapes (d,) → (d,)."""
        gain = plan.gain if plan.gain is not None else torch.cat([plan.K_P[0], plan.K_V[0]], -1)
        return stacked_feedback(gain, plan.reference, torch.cat([x, v]))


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
    """Unit-mass point in d dimensions, ``m ẍ = u + f_ext``, semi-implicit Euler at ``dt``."""

    def __init__(self, position: Tensor, velocity: Optional[Tensor] = None, dt: float = 0.002, mass: float = 1.0):
        """position, velocity: (d,) tensors in m and m/s (velocity default zero); dt in s; mass in kg."""
        if not isinstance(position, Tensor) or position.ndim != 1 or not position.dtype.is_floating_point:
            raise TypeError(f"position must be a floating (d,) torch.Tensor in metres; got "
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


def rollout(policy: ReplanningPolicy, plant, n_ticks: int, sensory: Callable[[float], Optional[Tensor]],
            frames: Callable[[float], tuple], force: Optional[Callable[[float, Tensor, Tensor], Tensor]] = None,
            substeps: int = 5, record: Optional[Callable[[object], dict]] = None) -> Rollout:
    """Drive ``plant`` with the policy for ``n_ticks`` replanning ticks of ``policy.dt``.

    Args:
        plant: has ``position``, ``velocity`` (d,) and ``step(u, f_ext)`` at ``policy.dt / substeps``.
        sensory: t → sensory reading (the person may move), or None for a motor-only model.
        frames: t → (A (P, d, d), b (P, d)), the current task parameters.
        force: optional (t, x, v) → external force (d,) on the plant (a push).
        substeps: control ticks per replanning tick (500 Hz for 100 Hz planning: 5).
        record: optional plant → dict of extra per-control-tick values (e.g. joint states).
    """
    if isinstance(n_ticks, bool) or not isinstance(n_ticks, int) or n_ticks < 1:
        raise ValueError(f"n_ticks must be an int >= 1; got {n_ticks!r}")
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
            u = policy.control(plan, x, v)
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
