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

from typing import Callable, List, NamedTuple, Optional

import torch
from torch import Tensor

from .frames import frame_gaussians_to_world, lift_frames, project, validate_frames
from .gaussian import condition
from .lqt import LQTGains, LQTSolver, double_integrator, tracking_reference
from .online import Filter
from .phase import PhaseModel, _schedule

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
    (optional: None in plans built elsewhere).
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


class ReplanningPolicy:
    """Steps 1-4 of the reproduction loop for a fitted :class:`~torchhsmm.sensorimotor.SensorimotorHSMM`.

    Args:
        model: the fitted sensorimotor (or motor-only) model.
        phase: a :class:`~torchhsmm.phase.PhaseModel` for relative-time GMR, or None for one
            static target per state (the variant of Fig. 13).
        dt: seconds per HSMM step = replanning period.
        horizon: T of the plan, in steps.
        mode: "sensory-constant" (eq. 13), "transitions" (eq. 12) or "time-only" (no sensing).
        control_weight: R of eq. 15 (R = r I), in (m/s²)⁻² for a unit mass.
        observe: what the filter sees at each tick: "sensorimotor" (robot position in every frame
            and the sensory reading, eq. 1) or "sensory" (the sensory reading alone, eq. 13).
            Ignored in "time-only" mode.
    """

    def __init__(self, model, phase: Optional[PhaseModel] = None, dt: float = 0.01, horizon: int = 100,
                 mode: str = "sensory-constant", control_weight: float = 1e-3, observe: str = "sensorimotor"):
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
        self.model, self.phase, self.dt, self.horizon, self.mode = model, phase, dt, horizon, mode
        self.observe = observe
        d = model.motor_dim
        D = getattr(model, "frame_dim", d)  # d, or 2d with velocity blocks
        self._blocks = D // d
        self.dtype = model.hsmm.means.dtype
        predict_dims = model.sensory_dims or None
        dims = model.sensory_dims if observe == "sensory" and mode != "time-only" else None
        self.filter = Filter(model.hsmm, dims=dims, predict_dims=predict_dims)
        self.system = double_integrator(d, dt, dtype=self.dtype)
        self.solver = LQTSolver(self.system.A, self.system.B, control_weight)
        self.expected = model.hsmm.dur_mean.detach().clone()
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
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self.current: Optional[int] = None
        self.elapsed = 0

    def _check(self, x, v, s, A, b):
        d, ds = self.model.motor_dim, self.model.sensory_dim
        for name, value in (("x", x), ("v", v)):
            if not isinstance(value, Tensor) or value.shape != (d,):
                raise ValueError(f"{name} has shape {tuple(getattr(value, 'shape', ()))}; expected ({d},)")
        if ds:
            if not isinstance(s, Tensor) or s.shape != (ds,):
                raise ValueError(f"s has shape {tuple(getattr(s, 'shape', ()))}; expected ({ds},) sensory values")
        readings = (("x", x), ("v", v), ("s", s)) if ds else (("x", x), ("v", v))
        if not bool(torch.isfinite(torch.cat([value.to(self.dtype) for _, value in readings])).all()):
            bad = next(name for name, value in readings if not bool(torch.isfinite(value).all()))
            raise ValueError(f"{bad} contains NaN or inf")
        # frames are usually the same tensors tick after tick: validate them again only when changed
        if (self._validated is None or A is not self._validated[0] or b is not self._validated[2]
                or A._version != self._validated[1] or b._version != self._validated[3]):
            validate_frames(A, b)
            if A.shape != (self.model.n_frames, d, d):
                raise ValueError(f"A has shape {tuple(A.shape)}; expected ({self.model.n_frames}, {d}, {d})")
            self._validated = (A, A._version, b, b._version)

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
            self._sensory_factor = self.filter.log_emission(s, self.filter.predict_dims)
            self._sensory_for = s.clone()
        return self._sensory_factor

    @torch.inference_mode()
    def replan(self, x: Tensor, v: Tensor, s: Optional[Tensor], A: Tensor, b: Tensor, validate: bool = True) -> Plan:
        """One tick: filter, predict, targets, gains (steps 1-4).

        Shapes: x, v (d,) robot position and velocity (world); s (ds,) sensory reading (or None
        for a motor-only model); A (P, d, d), b (P, d) the current frames. Returns :class:`Plan`.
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
        # 1. filter (eq. 9-11, 14) on the observation of eq. 1: ξ_j = A_j⁻¹ (x − b_j), then s
        if self.mode == "time-only":
            step = self.filter._step(None)
        elif self.observe == "sensory":
            step = self.filter._step(s)
        elif self._blocks == 1:
            xi = torch.linalg.solve(A, (x - b).unsqueeze(-1)).reshape(-1)
            step = self.filter._step(xi if s is None else torch.cat([xi, s]))
        else:  # [ξ_P, ξ_V] per frame: velocities rotated, not translated
            xi = project(torch.cat([x, v.to(dtype)]).unsqueeze(0), A, b, validate=False).reshape(-1)
            step = self.filter._step(xi if s is None else torch.cat([xi, s]))
        current = int(step.probs.argmax())
        self.elapsed = self.elapsed + 1 if current == self.current else 0
        self.current = current
        # 2. plan (eq. 12 or 13) and the most probable state per step
        factor = self._prediction_factor(s) if self.mode == "sensory-constant" else self.filter._zeros
        probs = self.filter._predict(factor, self.horizon)
        states = probs.argmax(-1)
        # 3. targets: φ per step, GMR (eq. 3-4), frames and their product (eq. 5-8)
        planned = states.numpy()
        continues = int(planned[0]) == current
        phi = torch.from_numpy(_schedule(planned, self._expected_np, self.elapsed + 1 if continues else None))
        return self._plan(step.probs, probs, states, phi, A, b)

    def _plan(self, filtered: Tensor, probs: Tensor, states: Tensor, phi: Tensor, A: Tensor, b: Tensor) -> Plan:
        """Steps 3-4 for a given state sequence and φ: targets (eq. 3-8), gains (eq. 15-17).

        Shapes: filtered (K,), probs (H, K) (recorded only); states (H,) int; phi (H,); A (P, d, d),
        b (P, d) in the policy's dtype. Also used by a reproduction that follows a given timing
        (the experiments' timing oracle) instead of the filter and the prediction.
        """
        m0, m1, cov, precision = self._frame_targets(A, b)
        target = torch.addcmul(m0.index_select(0, states), m1.index_select(0, states), phi.unsqueeze(-1))
        precision = precision.index_select(0, states)
        # 4. gains (eq. 15-17) and the eq. 16 reference of the first step
        gains = self.solver.solve(target, precision, validate=False)
        reference = _first_reference(gains, target[0, : self.model.motor_dim])
        return Plan(filtered, probs, states, phi, target, cov.index_select(0, states), gains.K_P, gains.K_V,
                    gains.k, reference, gains.K[0].contiguous())

    @staticmethod
    def control(plan: Plan, x: Tensor, v: Tensor) -> Tensor:
        """Eq. 16 with the first step's gains: u = K^P (x̂^P − x) + K^V (x̂^V − v). Shapes (d,) → (d,)."""
        if plan.gain is not None:  # [K^P K^V] ([x̂^P; x̂^V] − [x; v]) in one product
            return plan.gain @ (plan.reference - torch.cat([x, v]))
        d = x.shape[-1]
        return plan.K_P[0] @ (plan.reference[:d] - x) + plan.K_V[0] @ (plan.reference[d:] - v)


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
    return tracking_reference(first, target_position.unsqueeze(0))[0]


class PointMass:
    """Unit-mass point in d dimensions, ``m ẍ = u + f_ext``, semi-implicit Euler at ``dt``."""

    def __init__(self, position: Tensor, velocity: Optional[Tensor] = None, dt: float = 0.002, mass: float = 1.0):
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
    reference (M, 2d) first-step eq. 16 reference; extra: plant-specific records (dict of lists).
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
    )
