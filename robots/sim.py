"""A light arm simulator for the Baxter model, driven by joint torques.

Dynamics: M(q) q̈ = τ + J_vᵀ f_ext − C(q, q̇) q̇ − g(q) − D q̇, with M, C, g from
:class:`robots.baxter.Baxter` and D the joint damping (the URDF's 0.7 N·m·s/rad by default).

Integration: one control tick lasts ``dt`` (2 ms, 500 Hz, by default) and holds τ and
f_ext constant over ``substeps`` semi-implicit (symplectic) Euler steps of h = dt/substeps
(4 substeps, h = 0.5 ms, 2 kHz, by default):

    (M + h D) q̇⁺ = M q̇ + h (τ + J_vᵀ f_ext − C − g)        # damping taken at q̇⁺
    q⁺ = q + h q̇⁺

The energy error is first order in h: swinging the undamped, unactuated arm for 2 s (the
scenario of tests/test_sim.py), the largest deviation of the total energy was 4.4 %, 1.2 %,
0.6 % and 0.3 % of the largest kinetic energy at h = 2, 1, 0.5 and 0.25 ms, hence the 2 kHz
default (a tick then costs about 1.4 ms on one core, within the 2 ms of real time).  Treating the damping implicitly keeps large
damping stable.  Joint limits: a joint that
leaves [lower, upper] is put back on the limit and its outward velocity is zeroed (an
inelastic stop); every step reports which joints hit a limit.

Effort limits: the motors deliver at most the URDF's effort limit (``Baxter.effort_limit``,
per joint): a torque asked beyond it is clipped to ±limit before it enters the dynamics, and
the simulator counts, per joint, the ticks in which that happened and by how much the
request exceeded the limit (``saturation_ticks``, ``saturation_max_excess``, over
``ticks``).  ``enforce_effort=False`` applies any torque (only for checks of the integrator).

Controller interface: :meth:`ArmSimulator.rollout` calls ``controller(t, q, qd, x, xd)``
once per tick for the operational-space force u (3-D, base frame; x, xd are the
end-effector position and velocity) and turns it into joint torques with the torque law
of eq. (18) within the effort limits, :meth:`Baxter.saturated_torque` (gravity and posture
kept, the task part scaled), so the simulator's own clipping acts only where gravity and
posture alone exceed a limit.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional, Union

import torch

from robots.baxter import Baxter

__all__ = ["ArmSimulator", "StepResult", "Rollout"]

Controller = Callable[[float, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class StepResult(NamedTuple):
    """State after one control tick.

    Shapes: q, qd, qdd (..., 7) (qdd is the mean acceleration over the tick);
    limit_hit (..., 7) bool, True where a joint touched its limit during the tick;
    tau (..., 7) the torque applied (clipped at the effort limits); saturated (..., 7) bool,
    True where the torque asked exceeded the limit.
    """

    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    limit_hit: torch.Tensor
    tau: torch.Tensor
    saturated: torch.Tensor


class Rollout(NamedTuple):
    """Per-tick record of :meth:`ArmSimulator.rollout`.

    Row k holds the state at time t[k] = t0 + k dt (what the controller saw), the force u
    it returned and the torque τ applied over [t[k], t[k] + dt); limit_hit[k] says which
    joints touched a limit during that tick.  tau_requested is eq. (18) as written, before
    any saturation; task_scale the scale α of its task part (1 where nothing saturated);
    saturated[k] the joints the simulator clipped.

    Shapes: t (T,); q, qd, tau, tau_requested (..., T, 7); x, xd, u (..., T, 3);
    limit_hit, saturated (..., T, 7); task_scale (..., T).
    """

    t: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    tau: torch.Tensor
    x: torch.Tensor
    xd: torch.Tensor
    u: torch.Tensor
    limit_hit: torch.Tensor
    tau_requested: torch.Tensor
    task_scale: torch.Tensor
    saturated: torch.Tensor


def _positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 \
            or not math.isfinite(value):
        raise ValueError(f"{name} must be a positive finite number; got {value!r}")
    return float(value)


class ArmSimulator:
    """Torque-driven simulation of one Baxter arm, batched over independent arms.

    Args:
        robot: the :class:`Baxter` model.
        q0: initial joint positions, within the joint limits when they are enforced.
        qd0: initial joint velocities (zeros by default).
        dt: control period (s); :meth:`step` advances by dt.
        substeps: integration steps per tick (h = dt / substeps).
        damping: joint damping D (N·m·s/rad), scalar or (7,); ``None`` takes the URDF's.
        enforce_limits: clamp at the joint limits (True) or let joints pass them (False,
            only for checks of the integrator itself).
        enforce_effort: clip the torques at the URDF's effort limits (True) or apply any
            torque (False, only for checks of the integrator itself).

    Attributes:
        q, qd: current state (..., 7); t: current time (s); limit_hits: number of
        (joint, tick) pairs that touched a limit so far, summed over the batch.
        ticks: number of (arm, tick) pairs stepped so far (ticks × batch size).
        saturation_ticks: (7,) int64, per joint, the (arm, tick) pairs whose torque was
        clipped at the effort limit; saturation_max_excess: (7,) the largest |τ| − τ_max
        asked of each joint (N·m, 0 if never); saturated_ticks: (arm, tick) pairs with any
        joint clipped (saturated_ticks / ticks is the saturation share).

    Shapes: q0, qd0 (..., 7).
    Paper: the robot of sec. 4 driven by eq. (18).
    """

    def __init__(self, robot: Baxter, q0: torch.Tensor, qd0: Optional[torch.Tensor] = None,
                 *, dt: float = 0.002, substeps: int = 4,
                 damping: Union[None, float, torch.Tensor] = None,
                 enforce_limits: bool = True, enforce_effort: bool = True):
        if not isinstance(robot, Baxter):
            raise TypeError(f"robot must be a robots.baxter.Baxter; got {type(robot).__name__}")
        self.robot = robot
        self.dt = _positive(dt, "dt")
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps must be a positive int; got {substeps!r}")
        self.substeps = substeps
        if damping is None:
            damping = robot.damping
        elif isinstance(damping, (int, float)) and not isinstance(damping, bool):
            if damping < 0:
                raise ValueError(f"damping must be >= 0; got {damping!r}")
            damping = torch.full((7,), float(damping), dtype=robot.dtype)
        elif isinstance(damping, torch.Tensor):
            if damping.shape != (7,) or bool((damping < 0).any()):
                raise ValueError(f"damping has shape {tuple(damping.shape)}; expected (7,) "
                                 "with non-negative entries")
            damping = damping.to(robot.dtype)
        else:
            raise TypeError(f"damping must be None, a float or a (7,) tensor; "
                            f"got {type(damping).__name__}")
        self.damping = damping
        self.enforce_limits = bool(enforce_limits)
        if self.enforce_limits:
            robot.check_limits(q0, "q0")
        else:
            robot.check_tensor(q0, "q0")
        if qd0 is None:
            qd0 = torch.zeros_like(q0)
        robot.check_tensor(qd0, "qd0")
        q0, qd0 = torch.broadcast_tensors(q0, qd0)
        self.q, self.qd = q0.clone(), qd0.clone()
        self.t = 0.0
        self.limit_hits = 0
        self.enforce_effort = bool(enforce_effort)
        self.ticks = 0
        self.saturated_ticks = 0
        self.saturation_ticks = torch.zeros(7, dtype=torch.int64)
        self.saturation_max_excess = torch.zeros(7, dtype=robot.dtype)

    # ------------------------------------------------------------------ dynamics
    def _substep(self, tau: torch.Tensor, f_ext: Optional[torch.Tensor], h: float) -> torch.Tensor:
        dyn = self.robot.dynamics(self.q, self.qd)
        force = tau - dyn.coriolis - dyn.gravity
        if f_ext is not None:
            force = force + (dyn.position_jacobian.transpose(-1, -2) @ f_ext[..., None])[..., 0]
        lhs = dyn.mass_matrix + h * torch.diag_embed(self.damping)
        rhs = (dyn.mass_matrix @ self.qd[..., None])[..., 0] + h * force
        chol = torch.linalg.cholesky(lhs)
        qd = torch.cholesky_solve(rhs[..., None], chol)[..., 0]
        q = self.q + h * qd
        hit = torch.zeros_like(q, dtype=torch.bool)
        if self.enforce_limits:
            low, high = q < self.robot.lower, q > self.robot.upper
            hit = low | high
            q = torch.clamp(q, self.robot.lower, self.robot.upper)
            qd = torch.where((low & (qd < 0)) | (high & (qd > 0)), torch.zeros_like(qd), qd)
        self.q, self.qd = q, qd
        return hit

    def step(self, tau: torch.Tensor, f_ext: Optional[torch.Tensor] = None) -> StepResult:
        """Advance one control tick dt with joint torques τ and an end-effector force f_ext.

        f_ext is an external force on the end-effector origin (base frame, N), e.g. the
        person pushing the arm; it enters as J_vᵀ f_ext.

        Shapes: tau (..., 7), f_ext (..., 3) -> StepResult.
        Paper: applies the torque of eq. (18) to the arm.
        """
        self.robot.check_tensor(tau, "tau")
        if f_ext is not None:
            self.robot.check_tensor(f_ext, "f_ext", 3)
        if not bool(torch.isfinite(tau).all()):
            raise ValueError("tau contains NaN or inf; expected finite joint torques")
        tau, saturated = self._saturate(tau.expand(torch.broadcast_shapes(self.q.shape, tau.shape)))
        qd_start = self.qd
        h = self.dt / self.substeps
        hit = torch.zeros(torch.broadcast_shapes(self.q.shape, tau.shape), dtype=torch.bool)
        for _ in range(self.substeps):
            hit = hit | self._substep(tau, f_ext, h)
        self.t += self.dt
        self.limit_hits += int(hit.sum())
        return StepResult(self.q, self.qd, (self.qd - qd_start) / self.dt, hit, tau, saturated)

    def _saturate(self, tau: torch.Tensor) -> tuple:
        """Clip τ at ±effort_limit (the motors' maximum) and count the saturated joints."""
        limit = self.robot.effort_limit
        excess = tau.abs() - limit
        saturated = excess > 0
        if not self.enforce_effort:
            saturated = torch.zeros_like(saturated)
        batch = excess.reshape(-1, 7)
        self.ticks += batch.shape[0]
        self.saturated_ticks += int(saturated.reshape(-1, 7).any(-1).sum())
        self.saturation_ticks += saturated.reshape(-1, 7).sum(0)
        if bool(saturated.any()):
            self.saturation_max_excess = torch.maximum(self.saturation_max_excess,
                                                       batch.clamp(min=0).max(0).values)
            tau = torch.clamp(tau, -limit, limit)
        return tau, saturated

    def energy(self) -> torch.Tensor:
        """Total mechanical energy ½ q̇ᵀ M q̇ + V(q) of the current state (J).

        Shapes: -> (...).
        Paper: not in the paper (a check of the simulator).
        """
        mass = self.robot.mass_matrix(self.q)
        kinetic = 0.5 * (self.qd[..., None, :] @ mass @ self.qd[..., :, None])[..., 0, 0]
        return kinetic + self.robot.potential_energy(self.q)

    # ------------------------------------------------------------------ closed loop
    def rollout(self, controller: Controller, duration: float, *,
                q_rest: Optional[torch.Tensor] = None, k_null: float = 0.0,
                f_ext: Union[None, torch.Tensor, Controller] = None, saturate: bool = True,
                **torque_kwargs) -> Rollout:
        """Run ``controller`` in closed loop through the torque law for ``duration`` seconds.

        Every tick: x, xd = end-effector position and velocity; u = controller(t, q, qd, x, xd)
        (3-D operational force, base frame); τ = robot.torque(q, qd, u, q_rest, k_null,
        **torque_kwargs), i.e. eq. (18) with gravity compensation and the null-space posture
        term; then :meth:`step` (τ, f_ext).  f_ext may be a fixed force or a callable with the
        controller's signature.  ``torque_kwargs`` (``rotation``, ``k_rot``, ``d_rot``) hold
        the orientation, see :meth:`Baxter.torque`.  With ``saturate`` (default) the torque
        law is :meth:`Baxter.saturated_torque` (the task part scaled to fit the effort
        limits, gravity and posture kept); without it, eq. (18) as written, and the
        simulator clips what exceeds the limits.

        Args:
            controller: callable (t, q, qd, x, xd) -> u (..., 3).
            duration: seconds to simulate; round(duration / dt) ticks.
            q_rest: preferred posture of the null-space term (the initial q by default).
            k_null: null-space stiffness K of eq. (18).
            f_ext: external end-effector force, fixed (..., 3) or callable.
            saturate: scale the task part within the effort limits (True) or send eq. (18)
                unscaled (False).

        Shapes: u (..., 3) -> Rollout with T = round(duration / dt) rows.
        Paper: eq. (16) feeding eq. (18).
        """
        if not callable(controller):
            raise TypeError(f"controller must be callable (t, q, qd, x, xd) -> u; "
                            f"got {type(controller).__name__}")
        steps = round(_positive(duration, "duration") / self.dt)
        if q_rest is None:
            q_rest = self.q.clone()
        if f_ext is not None and not callable(f_ext):
            self.robot.check_tensor(f_ext, "f_ext", 3)
        names = ("t", "q", "qd", "tau", "x", "xd", "u", "limit_hit", "tau_requested", "task_scale",
                 "saturated")
        record = {name: [] for name in names}
        for _ in range(steps):
            q, qd, t = self.q, self.qd, self.t
            x, xd = self.robot.ee_state(q, qd)
            u = controller(t, q, qd, x, xd)
            if not isinstance(u, torch.Tensor) or u.shape[-1:] != (3,):
                raise ValueError(f"controller returned {getattr(u, 'shape', type(u).__name__)}; "
                                 "expected a (..., 3) force tensor")
            if saturate:
                command = self.robot.saturated_torque(q, qd, u, q_rest, k_null, **torque_kwargs)
                tau, requested, scale = command.tau, command.requested, command.scale
            else:
                tau = requested = self.robot.torque(q, qd, u, q_rest, k_null, **torque_kwargs)
                scale = torch.ones(tau.shape[:-1], dtype=tau.dtype)
            force = f_ext(t, q, qd, x, xd) if callable(f_ext) else f_ext
            result = self.step(tau, force)
            for name, value in zip(names, (t, q, qd, result.tau, x, xd, u, result.limit_hit,
                                           requested, scale, result.saturated)):
                record[name].append(value)
        t = torch.tensor(record.pop("t"), dtype=self.robot.dtype)
        stacked = {name: torch.stack(values, -2) for name, values in record.items()
                   if name != "task_scale"}
        stacked["task_scale"] = torch.stack(record["task_scale"], -1)
        return Rollout(t=t, **stacked)
