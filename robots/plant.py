"""The simulated Baxter arm as a plant of the receding-horizon policy (paper sec. 3.3, eq. 16-18).

:func:`torchhsmm.policy.rollout` drives any object with ``position``, ``velocity`` (d,) and
``step(u, f_ext)``; :class:`ArmPlant` is that object for one arm of :class:`robots.sim.ArmSimulator`.
Each :meth:`ArmPlant.step` is one control tick of the simulator (``sim.dt``, 2 ms by default, with
the simulator's own integration substeps inside): the policy's command u becomes an end-effector
force F, the torque law of eq. (18) turns F into joint torques,

    τ = J_vᵀ F + g(q) + (I − Jᵀ J^{T†}) k_null (q_rest − q)              (Baxter.torque)

and the simulator integrates the arm under τ and the optional external end-effector force f_ext
(the person pushing), which acts through J_vᵀ f_ext.  Effort limits: by default (``limit_effort``)
each tick sends :meth:`Baxter.saturated_torque`, eq. (18) with its task part J_vᵀ F scaled to fit
the URDF's effort limits (gravity and posture kept); the requested, unscaled τ and the scale are
recorded (:meth:`ArmPlant.record`), so a run reports how much torque the plan asked for.  ``position`` and ``velocity`` are the
end-effector's x^P, x^V in the base frame after the tick (Baxter.ee_state).

From the point-mass command to a force.  The policy plans for a unit point mass (eq. 17 with
m = 1 kg), so u = ẍ_desired in m/s².  ``mass`` says how u becomes the force F:

* a number m (default 1 kg): F = m u.  This is the paper's choice for m = 1 (u is the force
  command of eq. 18) and, for any m, exactly the LQT optimum for a virtual point mass of m kg
  with control weight R / m² (the cost uᵀRu is unchanged), so the stiffness and damping felt at
  the end-effector are m K^P and m K^V: the minimal-intervention structure of K^P (stiff where the
  demonstrations agree, compliant where they vary) is kept, only scaled.  The arm's own inertia
  Λ(q) = (J M⁻¹ Jᵀ)⁻¹ is not a multiple of the identity (about 0.6-0.8 kg horizontally and 4-7 kg
  vertically in front of Baxter), so the arm lags the point mass, and its damping m K^V is
  below the planned one, where Λ exceeds m.  With m near the mean eigenvalue of Λ (2.6 kg at the
  start pose of experiments/baxter_dressing.py) the arm tracks the point mass to about 0.6 cm RMSE
  in that experiment, against 1.6 cm for m = 1 kg.
* ``"operational"``: F = Λ(q) u, the operational-space inertia.  The end-effector then
  accelerates as the point mass does (ẍ = u up to the Coriolis terms, the joint damping and the
  posture torque, which the plain projector of eq. 18 does not decouple), so it tracks best; but
  the stiffness felt is Λ(q) K^P, which Λ's anisotropy distorts: a push on the heavy vertical axis
  meets up to ten times the stiffness of a horizontal one, whatever the demonstrations said.

Orientation: as in eq. (18) as written, the task term controls the position only and the
orientation follows the null-space posture term; ``rotation``, ``k_rot``, ``d_rot`` pass an
orientation hold to :meth:`Baxter.torque` instead.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Union

import torch

from robots.baxter import Baxter
from robots.sim import ArmSimulator

__all__ = ["ArmPlant", "ArmStep", "FORCE_MAPS"]

#: the non-numeric force mappings ``ArmPlant(mass=...)`` accepts
FORCE_MAPS = ("operational",)


class ArmStep(NamedTuple):
    """One control tick of :meth:`ArmPlant.step`.

    force: the end-effector force F that the torque law applied (N, base frame); tau: the joint
    torques of eq. (18) held over the tick; q, qd: joint state after the tick; limit_hit: joints
    that touched a limit during the tick; tau_requested: eq. (18) before saturation; task_scale:
    the scale α of its task part (1 when within the limits); saturated: joints the simulator
    clipped at their effort limit.

    Shapes: force (3,); tau, q, qd, tau_requested (7,); limit_hit, saturated (7,) bool;
    task_scale ().
    """

    force: torch.Tensor
    tau: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    limit_hit: torch.Tensor
    tau_requested: torch.Tensor
    task_scale: torch.Tensor
    saturated: torch.Tensor


def _number(value, name: str, *, positive: bool) -> float:
    ok = (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
          and (value > 0 if positive else value >= 0))
    if not ok:
        expected = "a positive finite number" if positive else "a finite number >= 0"
        raise ValueError(f"{name} must be {expected}; got {value!r}")
    return float(value)


class ArmPlant:
    """One simulated Baxter arm with the plant interface of :func:`torchhsmm.policy.rollout`.

    Args:
        robot: the :class:`Baxter` model the torque law uses (the one ``sim`` integrates).
        sim: an :class:`ArmSimulator` of that robot with one arm (q of shape (7,)); the plant
            steps it and reads its state, so its current q, q̇ are the plant's start.
        q_rest: preferred posture q̂ of the null-space term (within the joint limits).
        k_null: posture stiffness K of eq. (18) (N·m/rad), a number >= 0 or a (7,) tensor.
        mass: how the unit-mass command u becomes the end-effector force F: a positive number m
            (F = m u, kg) or ``"operational"`` (F = Λ(q) u); see the module docstring.
        rotation, k_rot, d_rot: optional orientation hold, passed to :meth:`Baxter.torque`.
        limit_effort: send eq. (18) within the effort limits (:meth:`Baxter.saturated_torque`,
            default) or as written (:meth:`Baxter.torque`; the simulator still clips).

    Attributes:
        position, velocity: end-effector x^P, x^V (3,) in the base frame, after the last tick.
        dt: seconds per :meth:`step` (= ``sim.dt``); the policy's rollout must use the same
            control period (``policy.dt / substeps``).
        last: the :class:`ArmStep` of the last tick (None before the first).

    Shapes: q_rest (7,), k_null () or (7,), rotation (3, 3); position, velocity (3,).
    Paper: the robot side of eq. (16)-(18), sec. 3.3 and 4.2.
    """

    def __init__(self, robot: Baxter, sim: ArmSimulator, q_rest: torch.Tensor,
                 k_null: Union[float, torch.Tensor] = 10.0, *, mass: Union[float, str] = 1.0,
                 rotation: Optional[torch.Tensor] = None, k_rot: float = 0.0, d_rot: float = 0.0,
                 limit_effort: bool = True):
        if not isinstance(robot, Baxter):
            raise TypeError(f"robot must be a robots.baxter.Baxter; got {type(robot).__name__}")
        if not isinstance(sim, ArmSimulator):
            raise TypeError(f"sim must be a robots.sim.ArmSimulator; got {type(sim).__name__}")
        if sim.robot is not robot:
            raise ValueError("sim simulates a different Baxter object than robot; expected "
                             "ArmSimulator(robot, ...) of the same robot")
        if sim.q.shape != (7,):
            raise ValueError(f"sim has q of shape {tuple(sim.q.shape)}; expected (7,) "
                             "(ArmPlant drives one arm)")
        robot.check_limits(robot.check_tensor(q_rest, "q_rest"), "q_rest")
        if q_rest.shape != (7,):
            raise ValueError(f"q_rest has shape {tuple(q_rest.shape)}; expected (7,)")
        if isinstance(k_null, torch.Tensor):
            if k_null.shape != (7,) or bool((k_null < 0).any()):
                raise ValueError(f"k_null has shape {tuple(k_null.shape)}; expected a number "
                                 "or a (7,) tensor of gains >= 0")
            robot.check_tensor(k_null, "k_null")
        else:
            k_null = _number(k_null, "k_null", positive=False)
        if isinstance(mass, str):
            if mass not in FORCE_MAPS:
                raise ValueError(f"mass must be a positive number (kg) or one of {FORCE_MAPS}; "
                                 f"got {mass!r}")
        else:
            mass = _number(mass, "mass", positive=True)
        if rotation is not None:
            robot.check_tensor(rotation, "rotation", 3)
            if rotation.shape != (3, 3):
                raise ValueError(f"rotation has shape {tuple(rotation.shape)}; expected (3, 3)")
        self.robot, self.sim = robot, sim
        self.q_rest, self.k_null, self.mass = q_rest.clone(), k_null, mass
        self._torque_kwargs = {} if rotation is None else dict(rotation=rotation, k_rot=float(k_rot),
                                                                d_rot=float(d_rot))
        self.dt = sim.dt
        self.limit_effort = bool(limit_effort)
        self.last: Optional[ArmStep] = None
        self._read_state()

    def __repr__(self) -> str:
        return (f"ArmPlant(arm={self.robot.arm!r}, mass={self.mass!r}, k_null={self.k_null!r}, "
                f"dt={self.dt})")

    def _read_state(self) -> None:
        state = self.robot.ee_state(self.sim.q, self.sim.qd)
        self.position, self.velocity = state.position, state.velocity

    def _check_force(self, value, name: str) -> torch.Tensor:
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(value).__name__}")
        if value.shape != (3,):
            raise ValueError(f"{name} has shape {tuple(value.shape)}; expected (3,) "
                             "(an end-effector vector in the base frame)")
        if value.dtype != self.robot.dtype:
            raise TypeError(f"{name} has dtype {value.dtype}; this Baxter model uses {self.robot.dtype}")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return value

    def force(self, u: torch.Tensor) -> torch.Tensor:
        """End-effector force F for the unit-mass command u at the current state.

        F = m u for a numeric ``mass``; F = Λ(q) u with Λ = (J_v M⁻¹ J_vᵀ)⁻¹ for
        ``"operational"``, computed by two Cholesky solves (no explicit inverse).

        Shapes: u (3,) -> F (3,).
        Paper: the operational-space force u_t of eq. (16) that enters eq. (18).
        """
        self._check_force(u, "u")
        if self.mass != "operational":
            return self.mass * u
        dyn = self.robot.dynamics(self.sim.q, self.sim.qd)
        jv = dyn.position_jacobian
        chol_m = torch.linalg.cholesky(dyn.mass_matrix)
        inverse_inertia = jv @ torch.cholesky_solve(jv.transpose(-1, -2), chol_m)  # J M⁻¹ Jᵀ
        chol = torch.linalg.cholesky(inverse_inertia)
        return torch.cholesky_solve(u[:, None], chol)[:, 0]

    def torque(self, u: torch.Tensor) -> torch.Tensor:
        """Joint torques of eq. (18) for the unit-mass command u at the current state.

        τ = J_vᵀ F + g(q) + (I − Jᵀ J^{T†}) k_null (q_rest − q) with F = :meth:`force` (u).

        No effort limit is applied here; :meth:`step` sends the saturated law (``limit_effort``).

        Shapes: u (3,) -> τ (7,).
        Paper: eq. (18).
        """
        return self.robot.torque(self.sim.q, self.sim.qd, self.force(u), self.q_rest, self.k_null,
                                 **self._torque_kwargs)

    def _torque_law(self, force: torch.Tensor) -> tuple:
        """(τ sent, τ requested by eq. 18, scale of the task part)."""
        args = (self.sim.q, self.sim.qd, force, self.q_rest, self.k_null)
        if self.limit_effort:
            command = self.robot.saturated_torque(*args, **self._torque_kwargs)
            return command.tau, command.requested, command.scale
        tau = self.robot.torque(*args, **self._torque_kwargs)
        return tau, tau, torch.ones((), dtype=tau.dtype)

    def step(self, u: torch.Tensor, f_ext: Optional[torch.Tensor] = None) -> ArmStep:
        """One control tick: τ = eq. (18) for u (within the effort limits with ``limit_effort``),
        then the simulator advances by ``dt``.

        f_ext is an external force on the end-effector (base frame, N), e.g. the person pushing;
        it is not seen by the controller (no force sensing) and enters the dynamics as J_vᵀ f_ext.

        Shapes: u (3,), f_ext (3,) or None -> ArmStep.
        Paper: eq. (16) → eq. (18) → the arm of sec. 4.2.
        """
        force = self.force(u)
        if f_ext is not None:
            self._check_force(f_ext, "f_ext")
        tau, requested, scale = self._torque_law(force)
        result = self.sim.step(tau, f_ext)
        self._read_state()
        self.last = ArmStep(force, result.tau, result.q, result.qd, result.limit_hit, requested,
                            scale, result.saturated)
        return self.last

    def record(self) -> dict:
        """Per-tick joint record for ``torchhsmm.policy.rollout(..., record=ArmPlant.record)``.

        The rollout calls its hook just before each step, so q and qd are the state the
        controller sees at that tick (aligned with ``Rollout.x``), while tau, force and
        limit_hit belong to the tick that led to it (zeros / False before the first step):
        row k of ``extra["tau"]`` was applied over [t_{k−1}, t_k].  ``tau`` is the torque applied,
        ``tau_requested`` eq. (18) before saturation, ``task_scale`` the scale of its task part,
        ``saturated`` the joints the simulator clipped.

        Shapes: returns q, qd, tau, tau_requested (7,), force (3,), task_scale (),
        limit_hit, saturated (7,) bool.
        Paper: the joint-space side of eq. (18).
        """
        if self.last is None:
            zeros = torch.zeros(7, dtype=self.robot.dtype)
            tau, requested, force = zeros, zeros, torch.zeros(3, dtype=self.robot.dtype)
            limit_hit = saturated = torch.zeros(7, dtype=torch.bool)
            scale = torch.ones((), dtype=self.robot.dtype)
        else:
            last = self.last
            tau, requested, force, scale = last.tau, last.tau_requested, last.force, last.task_scale
            limit_hit, saturated = last.limit_hit, last.saturated
        return {"q": self.sim.q.clone(), "qd": self.sim.qd.clone(), "tau": tau, "force": force,
                "limit_hit": limit_hit, "tau_requested": requested, "task_scale": scale,
                "saturated": saturated}
