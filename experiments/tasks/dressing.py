"""The synthetic dressing task of sec. 4.1 (Fig. 7): geometry, demonstrations and ground truth.

Two options that are never labelled for learning: dressing (bring the sleeve opening to the hand,
then move along the arm to the shoulder) when the hand is within reach, and waiting when it is
not. Frames: the robot base (j = 1) and the hand (j = 2); sensory data: the hand position.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import torch

from torchhsmm.data import DEFAULT_DT, Demos, stack_demos
from torchhsmm.data.demos import _shape

__all__ = ["DRESSING_PHASES", "DressingTask", "SyntheticDressing", "dressing_ground_truth", "synthetic_dressing"]

DRESSING_PHASES = ("rest", "reach", "dwell", "arm", "hold", "wait")
"""Names of the phase codes 0..5 in :attr:`SyntheticDressing.phase` (-1 marks padding)."""



def _as_vector(value, field: str) -> tuple[float, ...]:
    try:
        vec = tuple(float(v) for v in value)
    except TypeError:
        raise TypeError(f"DressingTask.{field} is {type(value).__name__}; expected a sequence of floats") from None
    return vec


@dataclass(frozen=True)
class DressingTask:
    """Geometry, timing and noise of the synthetic dressing task (all lengths in metres, times in s).

    Coordinates: 2-D is the vertical plane (forward, up); 3-D is (forward, left, up), the axes of
    Baxter's base frame, and contains the 2-D task as its (forward, up) plane. All positions are
    relative to ``base``, the robot's frame (j = 1), whose origin is the end-effector's home pose.

    Dressing option: the person's hand lies in the box ``base + hand_center ± hand_range``; the
    robot rests at its start (``base`` + N(0, start_std²)), reaches the hand with a minimum-jerk
    movement plus a smooth random detour (a bump ``16 s²(1−s)²`` scaled by N(0, via_std²), zero at
    both ends) so that the sleeve opening arrives exactly at the hand, dwells while the hand
    enters the sleeve, pulls the sleeve along the arm to the shoulder ``hand + arm_vector`` with a
    minimum-jerk profile (the time-dependent part of the task) and holds there.

    Waiting option: the hand lies in the box ``base + wait_center ± hand_range``, beyond
    ``reach_threshold`` from the base (out of reach); the robot stays at its start with a smooth
    drift of at most ``2 wait_amplitude`` per coordinate (three random sinusoids of 0.2-1 Hz).

    Phase durations are drawn uniformly (in whole steps) from the ``(low, high)`` ranges in
    seconds; white noise N(0, noise_std²) is added to every end-effector sample. The default
    timing gives lengths of 185-295 steps (dressing) and 150-300 steps (waiting) at dt = 0.01 s.

    The hand frame (j = 2) has its origin at the hand and A = I, or with ``rotate_hand_frame`` the
    rotation whose first axis is the forearm direction ``arm_vector / |arm_vector|`` (second axis:
    the up direction made orthogonal to it), the same in every demo since the arm vector is fixed.
    """

    dt: float = DEFAULT_DT
    base: tuple[float, ...] = (0.0, 0.0)
    hand_center: tuple[float, ...] = (0.40, 0.10)
    wait_center: tuple[float, ...] = (0.90, 0.30)
    hand_range: float = 0.10
    arm_vector: tuple[float, ...] = (0.25, 0.15)
    reach_threshold: float = 0.70
    rest_s: tuple[float, float] = (0.10, 0.30)
    reach_s: tuple[float, float] = (0.80, 1.20)
    dwell_s: tuple[float, float] = (0.10, 0.30)
    arm_s: tuple[float, float] = (0.80, 1.00)
    hold_s: tuple[float, float] = (0.05, 0.15)
    wait_s: tuple[float, float] = (1.50, 3.00)
    start_std: float = 0.01
    via_std: float = 0.02
    noise_std: float = 0.0005
    wait_amplitude: float = 0.0075
    rotate_hand_frame: bool = False

    @classmethod
    def for_dim(cls, dim: int, **overrides) -> "DressingTask":
        """The default task in ``dim`` = 2 (forward, up) or 3 (forward, left, up) dimensions."""
        if dim == 2:
            return cls(**overrides)
        if dim == 3:
            geometry = dict(
                base=(0.0, 0.0, 0.0), hand_center=(0.40, 0.0, 0.10), wait_center=(0.90, 0.0, 0.30),
                arm_vector=(0.25, 0.0, 0.15),
            )
            return cls(**{**geometry, **overrides})
        raise ValueError(f"dim = {dim!r}; expected 2 or 3")

    def __post_init__(self):
        for field in ("base", "hand_center", "wait_center", "arm_vector"):
            object.__setattr__(self, field, _as_vector(getattr(self, field), field))
        d = len(self.base)
        if d not in (2, 3):
            raise ValueError(f"DressingTask.base has {d} coordinates; expected 2 or 3")
        for field in ("hand_center", "wait_center", "arm_vector"):
            if len(getattr(self, field)) != d:
                got = len(getattr(self, field))
                raise ValueError(f"DressingTask.{field} has {got} coordinates; expected {d} like base")
        if math.hypot(*self.arm_vector) == 0:
            raise ValueError("DressingTask.arm_vector is zero; expected the hand-to-shoulder vector")
        for field in ("dt", "reach_threshold"):
            if not getattr(self, field) > 0:
                raise ValueError(f"DressingTask.{field} = {getattr(self, field)!r}; expected > 0")
        for field in ("hand_range", "start_std", "via_std", "noise_std", "wait_amplitude"):
            if not getattr(self, field) >= 0:
                raise ValueError(f"DressingTask.{field} = {getattr(self, field)!r}; expected >= 0")
        for field in ("rest_s", "reach_s", "dwell_s", "arm_s", "hold_s", "wait_s"):
            lo, hi = getattr(self, field)
            must_move = field in ("reach_s", "arm_s", "wait_s")
            if not (0 <= lo <= hi) or (must_move and round(lo / self.dt) < 1):
                least = "at least one step" if must_move else ">= 0"
                raise ValueError(f"DressingTask.{field} = {(lo, hi)!r}; expected 0 <= low <= high, {least}")
        # the demonstrator's rule: dressing hands within reach, waiting hands beyond it
        near = np.abs(np.asarray(self.hand_center)) + self.hand_range
        if np.linalg.norm(near) > self.reach_threshold:
            raise ValueError(
                f"DressingTask.hand_center ± hand_range reaches {np.linalg.norm(near):.3f} m from the base; "
                f"expected within reach_threshold = {self.reach_threshold}"
            )
        far = np.maximum(np.abs(np.asarray(self.wait_center)) - self.hand_range, 0.0)
        if np.linalg.norm(far) <= self.reach_threshold:
            raise ValueError(
                f"DressingTask.wait_center ± hand_range comes within {np.linalg.norm(far):.3f} m of the base; "
                f"expected beyond reach_threshold = {self.reach_threshold}"
            )

    @property
    def dim(self) -> int:
        return len(self.base)

    def steps(self, field: str) -> tuple[int, int]:
        """The ``(low, high)`` step counts of a duration range such as ``"reach_s"``."""
        lo, hi = getattr(self, field)
        return round(lo / self.dt), round(hi / self.dt)

    def hand_rotation(self) -> torch.Tensor:
        """The hand frame's orientation (d, d) float64: identity, or aligned with the forearm."""
        d = self.dim
        if not self.rotate_hand_frame:
            return torch.eye(d, dtype=torch.float64)
        u = torch.tensor(self.arm_vector, dtype=torch.float64)
        u = u / u.norm()
        if d == 2:
            return torch.stack([u, torch.stack([-u[1], u[0]])], dim=1)
        up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        if torch.linalg.cross(u, up).norm() < 1e-6:  # vertical forearm: use "left" as reference
            up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        v = up - (up @ u) * u
        v = v / v.norm()
        return torch.stack([u, v, torch.linalg.cross(u, v)], dim=1)


class SyntheticDressing(NamedTuple):
    """Synthetic dressing demos with their ground-truth situation and segmentation.

    Shapes:
        demos: Demos with x: (N, Tmax, d), s: (N, Tmax, d), A: (N, 2, d, d), b: (N, 2, d);
        hand: (N, d) the hand position in world coordinates;
        phase: (N, Tmax) int64, codes into :data:`DRESSING_PHASES`, -1 on padded steps.
    """

    demos: Demos
    hand: torch.Tensor
    phase: torch.Tensor


def _minimum_jerk(n: int) -> torch.Tensor:
    """Minimum-jerk profile 10σ³ − 15σ⁴ + 6σ⁵ at σ = 1/n, ..., 1 (the last sample is the goal)."""
    sigma = torch.arange(1, n + 1, dtype=torch.float64) / n
    return sigma**3 * (10 - 15 * sigma + 6 * sigma**2)


def _dressing_path(start, hand, shoulder, steps, via):
    """Noise-free dressing path (T, d) and phase codes (T,) for step counts (rest, reach, dwell, arm, hold)."""
    n_rest, n_reach, n_dwell, n_arm, n_hold = steps
    sigma = torch.arange(1, n_reach + 1, dtype=torch.float64) / n_reach
    bump = 16 * sigma**2 * (1 - sigma) ** 2
    reach = start + (hand - start) * _minimum_jerk(n_reach)[:, None] + via * bump[:, None]
    arm = hand + (shoulder - hand) * _minimum_jerk(n_arm)[:, None]
    path = torch.cat(
        [start.expand(n_rest, -1), reach, hand.expand(n_dwell, -1), arm, shoulder.expand(n_hold, -1)]
    )
    phase = torch.repeat_interleave(torch.arange(5), torch.tensor(steps))
    return path, phase


def _frames(task: DressingTask, hand: torch.Tensor):
    base = torch.tensor(task.base, dtype=torch.float64)
    A = torch.stack([torch.eye(task.dim, dtype=torch.float64), task.hand_rotation()])
    return A, torch.stack([base, hand])


def _assemble(task, paths, phases, hands, labels, dtype) -> SyntheticDressing:
    N = len(paths)
    frames = [_frames(task, h) for h in hands]
    A = torch.stack([f[0] for f in frames]).to(dtype)
    b = torch.stack([f[1] for f in frames]).to(dtype)
    x = [p.to(dtype) for p in paths]
    s = [h.to(dtype).expand(len(p), -1) for h, p in zip(hands, paths)]
    demos = stack_demos(x, s, A, b, labels=labels, dt=task.dt)
    phase = torch.full((N, demos.x.shape[1]), -1, dtype=torch.int64)
    for n, ph in enumerate(phases):
        phase[n, : len(ph)] = ph
    return SyntheticDressing(demos, torch.stack(hands).to(dtype), phase)


def _check_count(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} is {type(value).__name__}; expected an int")
    if value < 0:
        raise ValueError(f"{name} = {value}; expected >= 0")
    return int(value)


def _resolve_task(task, dim) -> DressingTask:
    if task is None:
        return DressingTask.for_dim(2 if dim is None else dim)
    if not isinstance(task, DressingTask):
        raise TypeError(f"task is {type(task).__name__}; expected DressingTask or None")
    if dim is not None and dim != task.dim:
        raise ValueError(f"dim = {dim} but task has {task.dim} dimensions")
    return task


def synthetic_dressing(
    n_dressing: int = 5,
    n_waiting: int = 3,
    *,
    dim: int | None = None,
    task: DressingTask | None = None,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float64,
) -> SyntheticDressing:
    """Synthetic demonstrations of the dressing task of sec. 4.1 (Fig. 7), deterministic given the generator.

    The geometry, timing and noise are those of ``task`` (default ``DressingTask.for_dim(dim)``,
    dim = 2); see :class:`DressingTask`. In short (defaults, metres, dt = 0.01 s): the robot's
    frame (j = 1, A = I) is at ``base`` = 0, where the end-effector starts (±1 cm); dressing demos
    put the hand at (0.40, 0.10) ± 0.10 (0.3-0.54 m away), reach it in 0.8-1.2 s along a
    minimum-jerk path with a smooth random detour, wait 0.1-0.3 s, then pull the sleeve to the
    shoulder at hand + (0.25, 0.15) in 0.8-1.0 s; waiting demos put the hand at (0.90, 0.30) ±
    0.10, out of reach, and the robot drifts by at most 1.5 cm per coordinate around its start.
    The sensory data is the hand position in world coordinates, constant during a demo; the hand
    frame (j = 2) is at the hand. Demos come as ``n_dressing`` dressing ones, then ``n_waiting``
    waiting ones, labelled accordingly. ``generator=None`` uses torch's default generator.
    Values are computed in float64 and cast to ``dtype`` at the end.

    Shapes:
        returns demos.x: (N, Tmax, d), demos.s: (N, Tmax, d), demos.A: (N, 2, d, d),
        demos.b: (N, 2, d), hand: (N, d), phase: (N, Tmax) with N = n_dressing + n_waiting.
    """
    n_dressing = _check_count(n_dressing, "n_dressing")
    n_waiting = _check_count(n_waiting, "n_waiting")
    if n_dressing + n_waiting == 0:
        raise ValueError("n_dressing + n_waiting = 0; expected at least one demo")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator is {type(generator).__name__}; expected torch.Generator or None")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype is {dtype!r}; expected a floating torch.dtype")
    task = _resolve_task(task, dim)
    d, f64, g = task.dim, torch.float64, generator

    def uniform(*shape):
        return torch.rand(*shape, generator=g, dtype=f64)

    def normal(*shape):
        return torch.randn(*shape, generator=g, dtype=f64)

    def steps(field):
        lo, hi = task.steps(field)
        return int(torch.randint(lo, hi + 1, (1,), generator=g))

    base = torch.tensor(task.base, dtype=f64)
    arm = torch.tensor(task.arm_vector, dtype=f64)
    paths, phases, hands = [], [], []
    for _ in range(n_dressing):
        durations = tuple(steps(f) for f in ("rest_s", "reach_s", "dwell_s", "arm_s", "hold_s"))
        hand = base + torch.tensor(task.hand_center, dtype=f64) + task.hand_range * (2 * uniform(d) - 1)
        start = base + task.start_std * normal(d)
        via = task.via_std * normal(d)
        path, phase = _dressing_path(start, hand, hand + arm, durations, via)
        paths.append(path + task.noise_std * normal(*path.shape))
        phases.append(phase)
        hands.append(hand)
    for _ in range(n_waiting):
        T = steps("wait_s")
        hand = base + torch.tensor(task.wait_center, dtype=f64) + task.hand_range * (2 * uniform(d) - 1)
        start = base + task.start_std * normal(d)
        # three sinusoids per coordinate, amplitudes summing to <= wait_amplitude, zero at t = 0
        amplitude = task.wait_amplitude / 3 * uniform(3, 1, d)
        omega = 2 * math.pi * (0.2 + 0.8 * uniform(3, 1, d))
        offset = 2 * math.pi * uniform(3, 1, d)
        t = (torch.arange(T, dtype=f64) * task.dt)[:, None]
        drift = (amplitude * (torch.sin(omega * t + offset) - torch.sin(offset))).sum(0)
        paths.append(start + drift + task.noise_std * normal(T, d))
        phases.append(torch.full((T,), DRESSING_PHASES.index("wait"), dtype=torch.int64))
        hands.append(hand)
    labels = ["dressing"] * n_dressing + ["waiting"] * n_waiting
    return _assemble(task, paths, phases, hands, labels, dtype)


def dressing_ground_truth(
    hand: torch.Tensor,
    *,
    task: DressingTask | None = None,
    option: str | None = None,
    phase_steps: Sequence[int] | None = None,
    wait_steps: int | None = None,
    dtype: torch.dtype | None = None,
) -> SyntheticDressing:
    """The noise-free demo :func:`synthetic_dressing` would produce for a given hand position.

    Used to score reproductions against "the demonstration in the same situation" (sec. 4.1,
    Table 1) in situations that were not demonstrated. The start is exactly ``task.base``, the
    reach has no detour, no noise is added, and the phase durations are the midpoints of the
    task's ranges (or ``phase_steps`` = (rest, reach, dwell, arm, hold) steps for dressing,
    ``wait_steps`` for waiting). ``option`` None picks "dressing" when the hand is within
    ``task.reach_threshold`` of the base and "waiting" otherwise (the demonstrator's rule).

    Shapes:
        hand: (d,) or (M, d). Returns a SyntheticDressing with M (or 1) demos.
    """
    if not isinstance(hand, torch.Tensor):
        raise TypeError(f"hand is {type(hand).__name__}; expected a torch.Tensor")
    if hand.dim() not in (1, 2) or hand.shape[-1] not in (2, 3) or hand.numel() == 0:
        raise ValueError(f"hand has shape {_shape(hand)}; expected (d,) or (M, d) with d = 2 or 3")
    if not torch.isfinite(hand).all():
        raise ValueError("hand contains NaN or inf")
    if dtype is None:
        dtype = hand.dtype if hand.dtype.is_floating_point else torch.float64
    if isinstance(task, DressingTask) and task.dim != hand.shape[-1]:
        raise ValueError(f"hand has shape {_shape(hand)}; expected (..., {task.dim}) like task")
    task = _resolve_task(task, hand.shape[-1])
    if option not in (None, "dressing", "waiting"):
        raise ValueError(f"option = {option!r}; expected None, 'dressing' or 'waiting'")

    def mid(field):
        lo, hi = task.steps(field)
        return (lo + hi) // 2

    if phase_steps is None:
        phase_steps = tuple(mid(f) for f in ("rest_s", "reach_s", "dwell_s", "arm_s", "hold_s"))
    phase_steps = tuple(int(n) for n in phase_steps)
    if len(phase_steps) != 5 or min(phase_steps) < 0 or phase_steps[1] < 1 or phase_steps[3] < 1:
        raise ValueError(f"phase_steps = {phase_steps}; expected 5 step counts >= 0 with reach and arm >= 1")
    wait_steps = mid("wait_s") if wait_steps is None else int(wait_steps)
    if wait_steps < 1:
        raise ValueError(f"wait_steps = {wait_steps}; expected >= 1")

    base = torch.tensor(task.base, dtype=torch.float64)
    arm = torch.tensor(task.arm_vector, dtype=torch.float64)
    hands = list(hand.detach().to("cpu", torch.float64).reshape(-1, task.dim))
    paths, phases, labels = [], [], []
    for h in hands:
        chosen = option or ("dressing" if (h - base).norm() <= task.reach_threshold else "waiting")
        if chosen == "dressing":
            path, phase = _dressing_path(base, h, h + arm, phase_steps, torch.zeros_like(base))
        else:
            path = base.expand(wait_steps, -1).clone()
            phase = torch.full((wait_steps,), DRESSING_PHASES.index("wait"), dtype=torch.int64)
        paths.append(path)
        phases.append(phase)
        labels.append(chosen)
    return _assemble(task, paths, phases, hands, labels, dtype)

