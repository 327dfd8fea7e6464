"""Baxter arm model: kinematics, rigid-body dynamics and the torque law of eq. (18).

The URDF ships in the ``example-robot-data`` package (found with ``importlib.metadata``).
One :class:`Baxter` object models one 7-joint arm (``right`` or ``left``) with the rest
of the robot fixed, everything expressed in the URDF ``base`` frame (the robot's own
frame, z up, gravity ``(0, 0, -9.81)`` as in Pinocchio).

Kinematics.  The end-effector is the URDF link ``<arm>_gripper``: the endpoint frame of
the electric gripper (0.1327 m beyond ``<arm>_gripper_base_link``), the frame Baxter's
own SDK reports as the arm's endpoint.  :meth:`Baxter.fk` and :meth:`Baxter.jacobian`
run through pytorch-kinematics (a ``SerialChain`` from ``base`` to ``<arm>_gripper``).
pytorch-kinematics rounds every URDF origin to float32 while parsing, so the chain's
joint offsets are replaced by float64 transforms parsed here with ``xml.etree``; it is
then exact in float64.  The dynamics, the torque law and :meth:`Baxter.ee_state` use a
small batched chain of our own (the same float64 origins, 7 matrix products), about five
times faster than pytorch-kinematics' generic tree traversal on one configuration (0.07
against 0.4 ms); the two agree to rounding (both are tested against Pinocchio).

Dynamics.  pytorch-kinematics drops inertial data, so masses, centres of mass and
inertias are read from the URDF.  Every link rigidly attached after joint ``i`` (through
fixed joints, and through the gripper's prismatic finger joints, which are locked at
their zero position) is lumped into one body per joint, exactly as Pinocchio merges
fixed joints; the gripper, fingers, cameras and sensor links are therefore included.
Gravity, mass matrix and Coriolis terms come from the Jacobian (Newton-Euler in the
base frame) formulation, vectorised over bodies and joints:

    M(q)      = Σ_b  J_v,bᵀ m_b J_v,b + J_ω,bᵀ I_b J_ω,b
    g(q)      = −Σ_b J_v,bᵀ m_b g_vec
    C(q, q̇)q̇ = Σ_b  J_v,bᵀ m_b J̇_v,b q̇ + J_ω,bᵀ (I_b J̇_ω,b q̇ + ω_b × I_b ω_b)

with J_v,b the Jacobian of body b's centre of mass and I_b its inertia in the base frame
(the mass matrix is evaluated as one product X Xᵀ, X stacking √m_b J_v,b and L_bᵀ J_ω,b
with I_b = L_b L_bᵀ).

Torque law (eq. 18).  τ = J_vᵀ u + g(q) + N k_null (q_rest − q), with u the 3-D
operational-space force from the LQT controller (eq. 16) and J_v the 3 × 7 position
Jacobian of the end-effector.  N = I − Jᵀ (J Jᵀ)⁻¹ J is the plain-pseudo-inverse
null-space projector of the paper (Jᵀ† = (J Jᵀ)⁻¹ J for a full-row-rank J, computed by a
Cholesky solve, no explicit pseudo-inverse): the posture torque produces no
end-effector force, J^{T†} N = 0.  It is not the dynamically consistent projector, so
the posture term can still accelerate the end-effector through M⁻¹; the paper uses the
plain one.  Orientation: by default the task term controls position only, and the
orientation follows from the null-space posture term (eq. 18 as written).  Passing
``rotation`` adds an orientation hold, a rotational spring-damper
m = k_rot · ½ vee(R_d Rᵀ − R R_dᵀ) − d_rot ω mapped through J_ωᵀ; the projector then
uses the full 6 × 7 Jacobian so that the posture term disturbs neither the force nor the
moment at the end-effector.

Effort limits.  ``Baxter.effort_limit`` (7,) are the URDF's ``<limit effort=...>`` of the arm
joints (50 N·m for s0-e1, 15 N·m for the wrist), read from the model like every other
parameter.  :meth:`Baxter.torque` is eq. (18) as written; :meth:`Baxter.saturated_torque` is
the same law as a real controller must send it: gravity and the posture term are kept, the
task part J_vᵀ u is scaled by the largest α ∈ [0, 1] that keeps every joint within its limit
(:func:`saturate`), and only then is the result clipped (which acts only where gravity and
posture alone exceed a limit).
"""

from __future__ import annotations

import importlib.metadata
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Optional, Sequence

import torch

__all__ = ["Baxter", "Pose", "EEState", "Dynamics", "TorqueTerms", "Saturation", "SaturatedTorque",
           "saturate", "baxter_urdf_path", "ARM_JOINTS", "GRAVITY"]

#: joint name suffixes of one arm, shoulder to wrist
ARM_JOINTS = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
#: gravity magnitude (m/s²); Pinocchio's default, so that the oracle agrees
GRAVITY = 9.81
_URDF_SUFFIX = "baxter_description/urdf/baxter.urdf"


class Pose(NamedTuple):
    """End-effector pose in the ``base`` frame.

    Shapes: position (..., 3), rotation (..., 3, 3).
    """

    position: torch.Tensor
    rotation: torch.Tensor


class EEState(NamedTuple):
    """End-effector position and linear velocity in the ``base`` frame.

    Shapes: position (..., 3), velocity (..., 3).
    """

    position: torch.Tensor
    velocity: torch.Tensor


class Dynamics(NamedTuple):
    """Joint-space dynamics M(q) q̈ + C(q, q̇) q̇ + g(q) = τ + J_vᵀ f at one state.

    ``position_jacobian`` is the end-effector's 3 × 7 J_v at the same q, which maps an
    external end-effector force f to joint torques.

    Shapes: mass_matrix (..., 7, 7), coriolis (..., 7) (the vector C(q, q̇) q̇),
    gravity (..., 7), position_jacobian (..., 3, 7).
    """

    mass_matrix: torch.Tensor
    coriolis: torch.Tensor
    gravity: torch.Tensor
    position_jacobian: torch.Tensor


class TorqueTerms(NamedTuple):
    """The parts of eq. (18): τ = task + gravity + posture.

    task: J_vᵀ u (plus J_ωᵀ m with an orientation hold); gravity: g(q); posture: the null-space
    term (I − Jᵀ J^{T†}) K (q̂ − q).

    Shapes: each (..., 7).
    """

    task: torch.Tensor
    gravity: torch.Tensor
    posture: torch.Tensor


class Saturation(NamedTuple):
    """Result of :func:`saturate`.

    tau: the torque within the limits; scale: α applied to the task part; clipped: joints
    whose base torque alone exceeded the limit (clipped after scaling).

    Shapes: tau (..., 7), scale (...), clipped (..., 7) bool.
    """

    tau: torch.Tensor
    scale: torch.Tensor
    clipped: torch.Tensor


class SaturatedTorque(NamedTuple):
    """Result of :meth:`Baxter.saturated_torque`.

    tau: the command sent to the joints (within the limits); requested: eq. (18) as written
    (:meth:`Baxter.torque`), before saturation; scale: α of the task part; clipped: joints where
    gravity and posture alone exceed the limit.

    Shapes: tau, requested (..., 7); scale (...); clipped (..., 7) bool.
    """

    tau: torch.Tensor
    requested: torch.Tensor
    scale: torch.Tensor
    clipped: torch.Tensor


def saturate(base: torch.Tensor, task: torch.Tensor, limit: torch.Tensor) -> Saturation:
    """Scale ``task`` by the largest α ∈ [0, 1] that keeps base + α task within ±limit, then clip.

    Per joint i with |base_i| ≤ limit_i, the constraint |base_i + α task_i| ≤ limit_i holds
    for α ≤ α_i = (sign(task_i) limit_i − base_i) / task_i (α_i = ∞ where task_i = 0); α is
    min(1, min_i α_i), one scale for all joints, so the task torque keeps its direction.
    Joints with |base_i| > limit_i are left out of the min (no α brings them back) and clipped:
    τ = clamp(base + α task, −limit, limit).  The clamp also removes the rounding of the
    division, so |τ| ≤ limit holds exactly.

    Args:
        base: the torque that must not be traded away (gravity + posture), N·m.
        task: the task torque that may be shortened, N·m.
        limit: positive finite effort limits, N·m.

    Shapes: base (..., n), task (..., n), limit (n,) -> Saturation(tau (..., n), scale (...),
    clipped (..., n)).
    Paper: not in the paper (the effort limits of a real arm, applied to eq. 18).
    """
    for name, value in (("base", base), ("task", task), ("limit", limit)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(value).__name__}")
        if value.ndim == 0:
            raise ValueError(f"{name} has shape (); expected (..., n) with n joints")
        if not value.dtype.is_floating_point:
            raise TypeError(f"{name} has dtype {value.dtype}; expected a floating dtype")
    if not (base.dtype == task.dtype == limit.dtype):
        raise TypeError(f"base, task and limit have dtypes {base.dtype}, {task.dtype}, "
                        f"{limit.dtype}; expected one dtype")
    n = limit.shape[-1]
    if limit.ndim != 1 or base.shape[-1] != n or task.shape[-1] != n:
        raise ValueError(f"base {tuple(base.shape)}, task {tuple(task.shape)}, limit "
                         f"{tuple(limit.shape)}; expected (..., n), (..., n) and (n,)")
    if not bool((limit > 0).all()) or not bool(torch.isfinite(limit).all()):
        raise ValueError(f"limit must be positive and finite; got {limit.tolist()}")
    base, task = torch.broadcast_tensors(base, task)
    clipped = base.abs() > limit
    moving = (task != 0) & ~clipped
    safe = torch.where(moving, task, torch.ones_like(task))
    bound = torch.where(moving, (torch.sign(task) * limit - base) / safe,
                        torch.full_like(task, math.inf))
    scale = bound.min(-1).values.clamp(0.0, 1.0)
    tau = torch.clamp(base + scale[..., None] * task, -limit, limit)
    return Saturation(tau, scale, clipped)


def baxter_urdf_path() -> Path:
    """Path of ``baxter.urdf`` inside the installed ``example-robot-data`` package.

    Shapes: none (returns a path).
    Paper: the Baxter robot of sec. 4.
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise ModuleNotFoundError(
            "the Baxter URDF comes from the 'example-robot-data' package; "
            "install the robots extra: pip install 'torchhsmm[robots]'"
        ) from err
    for file in dist.files or ():
        if str(file).replace("\\", "/").endswith(_URDF_SUFFIX):
            return Path(dist.locate_file(file))
    raise FileNotFoundError(f"example-robot-data {dist.version} has no {_URDF_SUFFIX}")


# --------------------------------------------------------------------------- URDF parsing
# Plain Python floats (float64) throughout: nothing is rounded before the model is built.

Mat3 = tuple  # 3 × 3 nested tuples of floats
Vec3 = tuple


@dataclass(frozen=True)
class _UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    rotation: Mat3
    translation: Vec3
    axis: Vec3
    lower: float
    upper: float
    effort: float
    velocity: float
    damping: float


@dataclass(frozen=True)
class _UrdfInertial:
    mass: float
    com: Vec3
    inertia: Mat3  # about the centre of mass, in the link frame


def _floats(text: Optional[str], default: Sequence[float]) -> tuple:
    return tuple(float(v) for v in text.split()) if text else tuple(default)


def _rpy_matrix(roll: float, pitch: float, yaw: float) -> Mat3:
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )


def _origin(element: Optional[ET.Element]) -> tuple:
    if element is None:
        return _rpy_matrix(0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    return (_rpy_matrix(*_floats(element.get("rpy"), (0, 0, 0))),
            _floats(element.get("xyz"), (0, 0, 0)))


def _parse_urdf(path: Path) -> tuple:
    root = ET.parse(path).getroot()
    joints = {}
    for el in root.findall("joint"):
        rotation, translation = _origin(el.find("origin"))
        axis_el, limit, dyn = el.find("axis"), el.find("limit"), el.find("dynamics")
        axis = _floats(axis_el.get("xyz") if axis_el is not None else None, (1, 0, 0))
        norm = math.sqrt(sum(a * a for a in axis))

        def lim(key: str, default: float) -> float:
            return float(limit.get(key, default)) if limit is not None else default

        joint = _UrdfJoint(
            name=el.get("name"), kind=el.get("type"),
            parent=el.find("parent").get("link"), child=el.find("child").get("link"),
            rotation=rotation, translation=translation, axis=tuple(a / norm for a in axis),
            lower=lim("lower", -math.inf), upper=lim("upper", math.inf),
            effort=lim("effort", math.inf), velocity=lim("velocity", math.inf),
            damping=float(dyn.get("damping", 0.0)) if dyn is not None else 0.0,
        )
        joints[joint.child] = joint  # a tree: each link has at most one parent joint
    inertials = {}
    for el in root.findall("link"):
        inertial = el.find("inertial")
        if inertial is None:
            continue
        rot, com = _origin(inertial.find("origin"))
        i = inertial.find("inertia")
        ixx, ixy, ixz, iyy, iyz, izz = (float(i.get(k, 0.0)) for k in
                                        ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"))
        inertia = torch.tensor([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]],
                               dtype=torch.float64)
        r = torch.tensor(rot, dtype=torch.float64)
        inertials[el.get("name")] = _UrdfInertial(
            mass=float(inertial.find("mass").get("value")), com=com,
            inertia=tuple(map(tuple, (r @ inertia @ r.T).tolist())))
    return joints, inertials


def _homogeneous(rotation: Mat3, translation: Vec3) -> torch.Tensor:
    t = torch.eye(4, dtype=torch.float64)
    t[:3, :3] = torch.tensor(rotation, dtype=torch.float64)
    t[:3, 3] = torch.tensor(translation, dtype=torch.float64)
    return t


def _fixed_path(joints: dict, start: str, end: str) -> torch.Tensor:
    """Transform from link ``start`` to its descendant ``end`` through fixed joints."""
    transform = torch.eye(4, dtype=torch.float64)
    link = end
    while link != start:
        joint = joints.get(link)
        if joint is None:
            raise ValueError(f"URDF: link {end!r} does not descend from {start!r}")
        if joint.kind != "fixed":
            raise ValueError(f"URDF: joint {joint.name!r} between {start!r} and {end!r} "
                             f"is {joint.kind}; expected fixed")
        transform = _homogeneous(joint.rotation, joint.translation) @ transform
        link = joint.parent
    return transform


def _lumped_body(joints: dict, inertials: dict, link: str, stop: set) -> tuple:
    """Mass, COM and inertia (about the COM, in ``link``'s frame) of everything rigidly
    attached to ``link``; joints in ``stop`` start the next body.  Non-fixed joints that
    are not arm joints (the gripper fingers) are locked at zero.  Also returns the names
    of the links lumped and of the joints locked."""
    children = {}
    for joint in joints.values():
        children.setdefault(joint.parent, []).append(joint)
    parts, locked, names = [], [], []
    pending = [(link, torch.eye(4, dtype=torch.float64))]
    while pending:
        name, transform = pending.pop()
        names.append(name)
        if name in inertials and inertials[name].mass > 0:
            inertial = inertials[name]
            r = transform[:3, :3]
            com = transform[:3, 3] + r @ torch.tensor(inertial.com, dtype=torch.float64)
            inertia = r @ torch.tensor(inertial.inertia, dtype=torch.float64) @ r.T
            parts.append((inertial.mass, com, inertia))
        for joint in children.get(name, []):
            if joint.name in stop:
                continue
            if joint.kind != "fixed":
                locked.append(joint.name)
            pending.append((joint.child,
                            transform @ _homogeneous(joint.rotation, joint.translation)))
    mass = sum(m for m, _, _ in parts)
    com = sum(m * c for m, c, _ in parts) / mass
    inertia = torch.zeros(3, 3, dtype=torch.float64)
    for m, c, i in parts:
        d = c - com  # parallel-axis theorem
        inertia += i + m * (d.dot(d) * torch.eye(3, dtype=torch.float64) - torch.outer(d, d))
    return mass, com, inertia, names, locked


def _skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([torch.stack([zero, -z, y], -1),
                        torch.stack([z, zero, -x], -1),
                        torch.stack([-y, x, zero], -1)], -2)


def _kinematic_urdf(joints: dict, links: Sequence[str]) -> str:
    """A minimal URDF with only the serial path ``links`` (no visuals, no transmissions),
    for pytorch-kinematics; its origins are replaced by float64 ones afterwards."""
    lines = ['<robot name="baxter_arm">'] + [f'<link name="{n}"/>' for n in links]
    for name in links[1:]:
        j = joints[name]
        lines.append(f'<joint name="{j.name}" type="{j.kind}"><parent link="{j.parent}"/>'
                     f'<child link="{j.child}"/><axis xyz="{" ".join(map(repr, j.axis))}"/>'
                     f'<limit lower="{j.lower!r}" upper="{j.upper!r}" effort="{j.effort!r}" '
                     f'velocity="{j.velocity!r}"/></joint>')
    return "\n".join(lines + ["</robot>"])


def _build_pk_chain(joints: dict, base: str, end: str, dtype: torch.dtype):
    import pytorch_kinematics as pk
    import pytorch_kinematics.transforms as pk_tf

    path = [end]
    while path[-1] != base:
        path.append(joints[path[-1]].parent)
    path.reverse()
    chain = pk.build_chain_from_urdf(_kinematic_urdf(joints, path))
    pending = [chain._root]
    while pending:  # float64 origins instead of pytorch-kinematics' float32 parse
        frame = pending.pop()
        frame.link.offset = None
        if frame.name in joints and frame.name != base:
            j = joints[frame.name]
            frame.joint.offset = pk_tf.Transform3d(
                matrix=_homogeneous(j.rotation, j.translation).to(dtype), dtype=dtype)
            frame.joint.axis = torch.tensor(j.axis, dtype=dtype)
        pending.extend(frame.children)
    return pk.SerialChain(chain, end, base, dtype=dtype)


# --------------------------------------------------------------------------- the model


class _Kinematics(NamedTuple):
    rotation: torch.Tensor  # (..., 7, 3, 3) frame of each joint's child link
    origin: torch.Tensor    # (..., 7, 3) joint origins
    axis: torch.Tensor      # (..., 7, 3) joint axes
    ee: torch.Tensor        # (..., 4, 4) end-effector transform
    com: torch.Tensor       # (..., 7, 3) centres of mass of the 7 lumped bodies


class _Bodies(NamedTuple):
    lever: torch.Tensor           # (..., 7b, 7i, 3) c_b − p_i
    jv: torch.Tensor              # (..., 7b, 7i, 3) [i ≤ b] z_i × (c_b − p_i)
    inertia_factor: torch.Tensor  # (..., 7, 3, 3) R_b L_b with L_b L_bᵀ the local inertia
    inertia: torch.Tensor         # (..., 7, 3, 3) inertia about the COM in the base frame


class Baxter:
    """One 7-joint Baxter arm, the rest of the robot fixed, in the URDF ``base`` frame.

    Args:
        arm: ``"right"`` or ``"left"``.
        dtype: floating dtype of every tensor the model returns; inputs must match it.

    Attributes:
        joint_names: the 7 URDF joint names, shoulder to wrist.
        ee_link: the end-effector link, ``"<arm>_gripper"``.
        lower, upper: joint limits (7,) from the URDF (rad).
        effort_limit, velocity_limit, damping: (7,) from the URDF.
        locked_joints: non-arm joints held at zero in the arm model (gripper fingers).
        masses: (7,) mass of the body moved by each joint (all links lumped, kg).

    Shapes: every method takes q (..., 7) with any batch dims on the left.
    Paper: the robot of sec. 4 and the quantities J, g of eq. (18).
    """

    def __init__(self, arm: str = "right", dtype: torch.dtype = torch.float64):
        if arm not in ("right", "left"):
            raise ValueError(f"arm must be 'right' or 'left'; got {arm!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype; got {dtype!r}")
        self.arm, self.dtype = arm, dtype
        self.urdf_path = baxter_urdf_path()
        joints, inertials = _parse_urdf(self.urdf_path)
        self.joint_names = tuple(f"{arm}_{s}" for s in ARM_JOINTS)
        self.ee_link = f"{arm}_gripper"
        by_name = {j.name: j for j in joints.values()}
        arm_joints = [by_name[n] for n in self.joint_names]
        for j in arm_joints:
            if j.kind != "revolute":
                raise ValueError(f"URDF: {j.name} is {j.kind}; expected revolute")

        # origin of joint i relative to the child link of joint i-1 (the base for i = 0)
        origins, previous = [], "base"
        for j in arm_joints:
            origins.append(_fixed_path(joints, previous, j.parent)
                           @ _homogeneous(j.rotation, j.translation))
            previous = j.child
        ee = _fixed_path(joints, previous, self.ee_link)
        axes = torch.tensor([j.axis for j in arm_joints], dtype=torch.float64)

        stop = set(self.joint_names)
        bodies = [_lumped_body(joints, inertials, j.child, stop) for j in arm_joints]
        self.locked_joints = tuple(sorted({n for b in bodies for n in b[4]}))
        self.body_links = tuple(tuple(b[3]) for b in bodies)

        def const(values) -> torch.Tensor:
            return torch.as_tensor(values, dtype=torch.float64).to(dtype).contiguous()

        skew = _skew(axes)
        skew4 = torch.zeros(7, 4, 4, dtype=torch.float64)
        skew4[:, :3, :3] = skew
        origin4 = torch.stack(origins)
        # local transform of joint i at angle θ (Rodrigues):
        # origin_i · (I + sin θ K_i + (1 − cos θ) K_i²) = O_i + sin θ O_i K_i + (1 − cos θ) O_i K_i²
        self._origin4 = const(origin4)
        self._origin_k = const(origin4 @ skew4)
        self._origin_k2 = const(origin4 @ skew4 @ skew4)
        self._ee4 = const(ee)
        self._axes = const(axes)
        self._all_z = bool((axes == torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).all())
        self.masses = const([b[0] for b in bodies])
        self._com_local = const(torch.stack([b[1] for b in bodies]))
        # I_b = L_b L_bᵀ: the mass matrix becomes one product X Xᵀ
        self._inertia_factor = const(torch.linalg.cholesky(torch.stack([b[2] for b in bodies])))
        self._sqrt_masses = self.masses.sqrt()
        self._masses_col = self.masses[:, None]
        # masks[b, i] = 1 when joint i moves body b (i ≤ b)
        lower_tri = torch.tril(torch.ones(7, 7, dtype=torch.float64))
        self._moves = const(lower_tri)
        self._suffix = const(lower_tri.T)  # (suffix @ x)_i = Σ_{b ≥ i} x_b
        self._suffix_mass = self._suffix @ self.masses
        self._suffix_weight = self._suffix * self.masses  # [i, b] = m_b for b ≥ i
        self.gravity_vector = const([0.0, 0.0, -GRAVITY])
        self._gravity_skew = _skew(self.gravity_vector)
        self.lower = const([j.lower for j in arm_joints])
        self.upper = const([j.upper for j in arm_joints])
        self.effort_limit = const([j.effort for j in arm_joints])
        self.velocity_limit = const([j.velocity for j in arm_joints])
        self.damping = const([j.damping for j in arm_joints])
        self._joints = joints
        self._pk_chain = None

    def __repr__(self) -> str:
        return f"Baxter(arm={self.arm!r}, dtype={self.dtype}, ee_link={self.ee_link!r})"

    # ------------------------------------------------------------------ validation
    def check_tensor(self, x, name: str, size: int = 7) -> torch.Tensor:
        """Raise TypeError/ValueError unless ``x`` is a tensor of this model's dtype with a
        last dimension of ``size``; the message names ``name``.

        Shapes: x (..., size) -> x.
        Paper: none (input validation).
        """
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor; got {type(x).__name__}")
        if x.ndim == 0 or x.shape[-1] != size:
            raise ValueError(f"{name} has shape {tuple(x.shape)}; expected (..., {size})")
        if x.dtype != self.dtype:
            raise TypeError(f"{name} has dtype {x.dtype}; this Baxter model uses {self.dtype}")
        return x

    def check_limits(self, q: torch.Tensor, name: str = "q") -> torch.Tensor:
        """Raise ValueError when any joint of ``q`` lies outside the URDF limits.

        Shapes: q (..., 7) -> q.
        Paper: none (input validation).
        """
        self.check_tensor(q, name)
        outside = (q < self.lower) | (q > self.upper)
        if bool(outside.any()):
            bad = sorted({self.joint_names[i] for i in outside.reshape(-1, 7).any(0).nonzero()[:, 0].tolist()})
            raise ValueError(f"{name} is outside the joint limits at {', '.join(bad)}; "
                             f"expected lower <= {name} <= upper (see Baxter.lower, Baxter.upper)")
        return q

    # ------------------------------------------------------------------ kinematics
    def _kinematics(self, q: torch.Tensor) -> _Kinematics:
        c, s = torch.cos(q)[..., None, None], torch.sin(q)[..., None, None]
        local = torch.addcmul(torch.addcmul(self._origin4, s, self._origin_k),
                              1 - c, self._origin_k2)                       # (..., 7, 4, 4)
        local = local.unbind(-3)
        frames = [local[0]]
        for i in range(1, 7):
            frames.append(frames[-1] @ local[i])
        world = torch.stack(frames, -3)                                     # (..., 7, 4, 4)
        rotation, origin = world[..., :3, :3], world[..., :3, 3]
        if self._all_z:  # the axis is fixed in the joint frame: z_i = R_i a_i
            axis = rotation[..., :, 2]
        else:
            axis = (rotation @ self._axes[:, :, None])[..., 0]
        ee = frames[-1] @ self._ee4
        com = origin + (rotation @ self._com_local[:, :, None])[..., 0]
        return _Kinematics(rotation, origin, axis, ee, com)

    def _pk(self):
        if self._pk_chain is None:
            self._pk_chain = _build_pk_chain(self._joints, "base", self.ee_link, self.dtype)
        return self._pk_chain

    def fk(self, q: torch.Tensor) -> Pose:
        """End-effector (``<arm>_gripper``) pose in the ``base`` frame, via pytorch-kinematics.

        Shapes: q (..., 7) -> Pose(position (..., 3), rotation (..., 3, 3)).
        Paper: x^P of eq. (16) is the position part.
        """
        self.check_tensor(q, "q")
        batch = q.shape[:-1]
        matrix = self._pk().forward_kinematics(q.reshape(-1, 7)).get_matrix()
        matrix = matrix.reshape(*batch, 4, 4)
        return Pose(matrix[..., :3, 3], matrix[..., :3, :3])

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian of the end-effector in the ``base`` frame, via pytorch-kinematics.

        Rows 0-2 are the linear velocity of the end-effector origin, rows 3-5 the angular
        velocity, both in base-frame coordinates (Pinocchio's LOCAL_WORLD_ALIGNED).

        Shapes: q (..., 7) -> (..., 6, 7).
        Paper: J(q) of eq. (18).
        """
        self.check_tensor(q, "q")
        batch = q.shape[:-1]
        return self._pk().jacobian(q.reshape(-1, 7)).reshape(*batch, 6, 7)

    def ee_state(self, q: torch.Tensor, qd: torch.Tensor) -> "EEState":
        """End-effector position and linear velocity J_v q̇ in the base frame.

        Uses the model's own float64 chain (no pytorch-kinematics), the fast path for
        a 500 Hz loop; it agrees with :meth:`fk` and :meth:`jacobian` to rounding.

        Shapes: q (..., 7), qd (..., 7) -> EEState(position (..., 3), velocity (..., 3)).
        Paper: x^P, x^V of eq. (16).
        """
        self.check_tensor(q, "q")
        self.check_tensor(qd, "qd")
        kin = self._kinematics(q)
        jv = self._position_jacobian(kin)
        return EEState(kin.ee[..., :3, 3], (jv @ qd[..., None])[..., 0])

    @staticmethod
    def _position_jacobian(kin: _Kinematics) -> torch.Tensor:
        lever = kin.ee[..., None, :3, 3] - kin.origin                    # (..., 7, 3)
        return torch.linalg.cross(kin.axis, lever).transpose(-1, -2)    # (..., 3, 7)

    # ------------------------------------------------------------------ dynamics
    def _gravity(self, kin: _Kinematics) -> torch.Tensor:
        # g_i = −z_i · ((Σ_{b≥i} m_b c_b − (Σ_{b≥i} m_b) p_i) × g_vec)
        moment_arm = self._suffix_weight @ kin.com - self._suffix_mass[:, None] * kin.origin
        # r × g_vec as the row-vector product r [g_vec]×
        return -((moment_arm @ self._gravity_skew) * kin.axis).sum(-1)

    def _bodies(self, kin: _Kinematics) -> _Bodies:
        lever = kin.com[..., :, None, :] - kin.origin[..., None, :, :]   # (..., 7b, 7i, 3)
        jv = torch.linalg.cross(kin.axis[..., None, :, :].expand_as(lever), lever)
        factor = kin.rotation @ self._inertia_factor                     # R_b L_b
        return _Bodies(lever, jv * self._moves[:, :, None], factor,
                       factor @ factor.transpose(-1, -2))

    def _mass_matrix(self, kin: _Kinematics, bodies: _Bodies) -> torch.Tensor:
        # M = X Xᵀ with X[i, b] = [√m_b J_v,b[:, i]ᵀ, [i ≤ b] z_iᵀ R_b L_b] (I_b = L_b L_bᵀ):
        # one matrix product instead of a sum over bodies, and positive semi-definite by form
        linear = bodies.jv * self._sqrt_masses[:, None, None]
        angular = (kin.axis[..., None, :, :] @ bodies.inertia_factor) * self._moves[:, :, None]
        x = torch.cat([linear, angular], -1).transpose(-2, -3)           # (..., 7i, 7b, 6)
        x = x.reshape(*x.shape[:-2], 42)
        return x @ x.transpose(-1, -2)

    def _coriolis(self, kin: _Kinematics, bodies: _Bodies, qd: torch.Tensor) -> torch.Tensor:
        z, p, jv = kin.axis, kin.origin, bodies.jv
        qd_row = qd[..., None, None, :]                                  # (..., 1, 1, 7)
        omega = torch.cumsum(z * qd[..., None], -2)                      # ω of each body
        z_dot = torch.linalg.cross(omega, z)                             # ż_i = ω_i × z_i
        alpha = torch.cumsum(z_dot * qd[..., None], -2)                  # J̇_ω q̇ of each body
        com_vel = (qd_row @ jv)[..., 0, :]                               # (..., 7b, 3)
        # velocity of each joint origin: Σ_{k ≤ i} z_k × (p_i − p_k) q̇_k
        lever = p[..., :, None, :] - p[..., None, :, :]                  # (..., 7i, 7k, 3)
        origin_jac = torch.linalg.cross(z[..., None, :, :].expand_as(lever), lever)
        masked_qd = (self._moves * qd[..., None, :])[..., None, :]       # (..., 7, 1, 7)
        origin_vel = (masked_qd @ origin_jac)[..., 0, :]                 # (..., 7i, 3)
        # J̇_v,b q̇ = Σ_{i ≤ b} q̇_i [ż_i × (c_b − p_i) + z_i × (ċ_b − ṗ_i)]
        rel_vel = com_vel[..., :, None, :] - origin_vel[..., None, :, :]
        bias = (torch.linalg.cross(z_dot[..., None, :, :].expand_as(bodies.lever), bodies.lever)
                + torch.linalg.cross(z[..., None, :, :].expand_as(rel_vel), rel_vel))
        acc = (masked_qd @ bias)[..., 0, :]                              # (..., 7b, 3)
        force = self._masses_col * acc
        spin = (bodies.inertia @ omega[..., None])[..., 0]
        moment = (bodies.inertia @ alpha[..., None])[..., 0] + torch.linalg.cross(omega, spin)
        # τ_i = Σ_b J_v,b[:, i] · f_b + z_i · Σ_{b ≥ i} n_b
        linear = (jv * force[..., :, None, :]).sum((-3, -1))
        return linear + (z * (self._suffix @ moment)).sum(-1)

    def gravity(self, q: torch.Tensor) -> torch.Tensor:
        """Gravity torques g(q) over every massive link of the arm, gripper included.

        Shapes: q (..., 7) -> (..., 7).
        Paper: g(q) of eq. (18).
        """
        return self._gravity(self._kinematics(self.check_tensor(q, "q")))

    def potential_energy(self, q: torch.Tensor) -> torch.Tensor:
        """Gravitational potential energy −Σ_b m_b g_vecᵀ c_b of the arm (base origin as zero).

        Shapes: q (..., 7) -> (...).
        Paper: not in the paper; g(q) of eq. (18) is its gradient.
        """
        com = self._kinematics(self.check_tensor(q, "q")).com
        return -(self.masses * (com @ self.gravity_vector)).sum(-1)

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """Joint-space inertia matrix M(q), symmetric positive definite.

        Shapes: q (..., 7) -> (..., 7, 7).
        Paper: the arm dynamics behind eq. (17)-(18).
        """
        kin = self._kinematics(self.check_tensor(q, "q"))
        return self._mass_matrix(kin, self._bodies(kin))

    def coriolis(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Coriolis and centrifugal torques C(q, q̇) q̇ (a vector, no gravity).

        Shapes: q (..., 7), qd (..., 7) -> (..., 7) (broadcast batch).
        Paper: the arm dynamics behind eq. (17)-(18).
        """
        kin = self._kinematics(self.check_tensor(q, "q"))
        qd = self.check_tensor(qd, "qd")
        return self._coriolis(kin, self._bodies(kin), qd)

    def dynamics(self, q: torch.Tensor, qd: torch.Tensor) -> Dynamics:
        """M(q), C(q, q̇) q̇, g(q) and the end-effector J_v(q) from one kinematic pass.

        Shapes: q (..., 7), qd (..., 7) -> Dynamics((..., 7, 7), (..., 7), (..., 7), (..., 3, 7)).
        Paper: the arm dynamics behind eq. (17)-(18).
        """
        kin = self._kinematics(self.check_tensor(q, "q"))
        qd = self.check_tensor(qd, "qd")
        bodies = self._bodies(kin)
        return Dynamics(self._mass_matrix(kin, bodies),
                        self._coriolis(kin, bodies, qd), self._gravity(kin),
                        self._position_jacobian(kin))

    # ------------------------------------------------------------------ control
    def torque_terms(self, q: torch.Tensor, qd: torch.Tensor, u: torch.Tensor,
                     q_rest: torch.Tensor, k_null, *, rotation: Optional[torch.Tensor] = None,
                     k_rot: float = 0.0, d_rot: float = 0.0) -> "TorqueTerms":
        """The three parts of eq. (18): task J_vᵀ u (+ J_ωᵀ m), gravity g(q), posture N K (q̂ − q).

        Their sum is :meth:`torque`; :meth:`saturated_torque` keeps gravity and posture and
        scales the task part.  Arguments as :meth:`torque`.

        Shapes: as :meth:`torque` -> TorqueTerms(task, gravity, posture), each (..., 7).
        Paper: eq. (18), term by term.
        """
        self.check_tensor(q, "q")
        self.check_tensor(qd, "qd")
        self.check_tensor(u, "u", 3)
        self.check_limits(q_rest, "q_rest")
        if isinstance(k_null, bool) or not isinstance(k_null, (int, float, torch.Tensor)):
            raise TypeError(f"k_null must be a number or a tensor; got {type(k_null).__name__}")
        kin = self._kinematics(q)
        jv = self._position_jacobian(kin)                                # (..., 3, 7)
        task_torque = (jv.transpose(-1, -2) @ u[..., None])[..., 0]
        if rotation is None:
            task = jv
        else:
            if not isinstance(rotation, torch.Tensor) or rotation.shape[-2:] != (3, 3):
                raise ValueError(f"rotation has shape {tuple(getattr(rotation, 'shape', ()))}; "
                                 "expected (..., 3, 3)")
            jw = kin.axis.transpose(-1, -2)                              # (..., 3, 7)
            err = rotation @ kin.ee[..., :3, :3].transpose(-1, -2)       # R_d Rᵀ
            skew = err - err.transpose(-1, -2)
            vee = 0.5 * torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1)
            moment = k_rot * vee - d_rot * (jw @ qd[..., None])[..., 0]
            task_torque = task_torque + (jw.transpose(-1, -2) @ moment[..., None])[..., 0]
            task = torch.cat([jv, jw], -2)                               # (..., 6, 7)
        posture = k_null * (q_rest - q)
        # N posture = posture − Jᵀ (J Jᵀ)⁻¹ J posture
        gram = task @ task.transpose(-1, -2)
        chol, info = torch.linalg.cholesky_ex(gram)
        if bool(info.any()):
            raise ValueError("J(q) J(q)ᵀ is not positive definite (q is at a kinematic "
                             "singularity or not finite); the null-space projector of "
                             "eq. (18) is undefined there")
        coeff = torch.cholesky_solve((task @ posture[..., None]), chol)
        null_posture = posture - (task.transpose(-1, -2) @ coeff)[..., 0]
        gravity = self._gravity(kin)
        task_torque, gravity, null_posture = torch.broadcast_tensors(task_torque, gravity, null_posture)
        return TorqueTerms(task_torque, gravity, null_posture)

    def torque(self, q: torch.Tensor, qd: torch.Tensor, u: torch.Tensor,
               q_rest: torch.Tensor, k_null, *, rotation: Optional[torch.Tensor] = None,
               k_rot: float = 0.0, d_rot: float = 0.0) -> torch.Tensor:
        """Torque command τ = J_vᵀ u + g(q) + (I − Jᵀ J^{T†}) k_null (q_rest − q).

        u is the operational-space force on the end-effector (base frame, from the LQT
        controller of eq. 16).  Without ``rotation`` J is the 3 × 7 position Jacobian and the
        orientation is left to the null-space posture term (eq. 18 as written).  With a target
        ``rotation`` R_d, a moment m = k_rot · ½ vee(R_d Rᵀ − R R_dᵀ) − d_rot ω (ω = J_ω q̇) is
        added through J_ωᵀ, and the projector uses the full 6 × 7 Jacobian.  The projector is
        the plain pseudo-inverse one (J^{T†} = (J Jᵀ)⁻¹ J via Cholesky), so the posture
        torque adds no end-effector force (or moment): J^{T†} (τ − g) = u (and m).  It is
        undefined at an exact kinematic singularity (ValueError).  q̇ is used only by the
        orientation damping; the force u carries the controller's own damping (eq. 16).
        No effort limit is applied here: :meth:`saturated_torque` is the same law within
        the URDF's limits.

        Args:
            q, qd: joint positions and velocities.
            u: end-effector force (N), base frame.
            q_rest: preferred posture q̂ (must be within the joint limits).
            k_null: posture stiffness K (N·m/rad), a scalar or a (..., 7) tensor of gains.
            rotation: optional target end-effector rotation R_d (..., 3, 3).
            k_rot, d_rot: orientation stiffness (N·m/rad) and damping (N·m·s/rad).

        Shapes: q (..., 7), qd (..., 7), u (..., 3), q_rest (..., 7), k_null () or (..., 7),
        rotation (..., 3, 3) -> τ (..., 7).
        Paper: eq. (18).
        """
        terms = self.torque_terms(q, qd, u, q_rest, k_null, rotation=rotation, k_rot=k_rot,
                                  d_rot=d_rot)
        return (terms.gravity + terms.posture) + terms.task  # the order saturate() sums in

    def saturated_torque(self, q: torch.Tensor, qd: torch.Tensor, u: torch.Tensor,
                         q_rest: torch.Tensor, k_null, *, rotation: Optional[torch.Tensor] = None,
                         k_rot: float = 0.0, d_rot: float = 0.0,
                         limit: Optional[torch.Tensor] = None) -> "SaturatedTorque":
        """Eq. (18) within the effort limits: the task part is scaled first, then τ is clipped.

        τ = clip(g(q) + N K (q̂ − q) + α J_vᵀ u, −τ_max, τ_max), with α ∈ [0, 1] the largest
        scale that keeps every joint within its limit (see :func:`saturate`).  Gravity and the
        posture term are never traded away: when the command would exceed a limit, the
        end-effector force is shortened along its own direction (α u is still a force of the
        LQT's direction, and the posture torque still adds none, eq. 18), instead of clipping
        joint by joint, which would bend the force and drop part of the gravity compensation.
        Only where gravity and posture alone exceed a joint's limit is that joint clipped
        (``clipped``), since no scale of the task part can help there.  Without saturation
        (α = 1, nothing clipped) τ equals :meth:`torque` exactly.

        Args:
            as :meth:`torque`; limit: τ_max (7,) in N·m, the URDF's ``effort_limit`` by default.

        Shapes: as :meth:`torque`; limit (7,) -> SaturatedTorque(tau (..., 7), requested (..., 7),
        scale (...), clipped (..., 7)).
        Paper: eq. (18), plus the effort limits of a real arm (not in the paper).
        """
        terms = self.torque_terms(q, qd, u, q_rest, k_null, rotation=rotation, k_rot=k_rot,
                                  d_rot=d_rot)
        if limit is None:
            limit = self.effort_limit
        else:
            self.check_tensor(limit, "limit")
        out = saturate(terms.gravity + terms.posture, terms.task, limit)
        return SaturatedTorque(out.tau, (terms.gravity + terms.posture) + terms.task,
                               out.scale, out.clipped)
