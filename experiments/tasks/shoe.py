"""Synthetic shoe-dressing task with an obstacle (paper sec. 4.3, Fig. 18-22), in 2-D, metres.

The robot holds the shoe at ``start`` and brings it to the user's foot; a round obstacle of
radius ``radius`` may stand in the way. A demonstration is

* a short rest at the start (``rest_s``),
* the approach (``move_s``): a quadratic Bézier curve from the start to the foot, timed by a
  minimum-jerk profile, whose midpoint is the *via point*: the foot-start midpoint when the path
  is straight, or ``obstacle + side · clearance · n`` (n the unit normal of the start → foot line)
  when the demonstrator goes round the obstacle,
* a hold at the foot (``hold_s``).

The demonstrator's variability: every phase lasts a duration drawn uniformly within ±``timing``
of its nominal value, and the via point moves by a Gaussian offset of ``via_std`` (m) per axis;
so two demonstrations of the same situation differ by about a centimetre, which gives eq. 20 its
denominator.

Two variants (the paper's):

* :func:`variant_b` (Table 2, Fig. 19, 21, 22): the foot is fixed, the obstacle moves. Frames
  j = 1 robot base, j = 2 obstacle; sensory data: the obstacle position. When the obstacle is
  within ``in_the_way`` of the start → foot line the path goes round it (always on the same
  side, ``side = −1``); otherwise it is straight. ``demos_per_situation`` demonstrations per
  obstacle position.
* :func:`variant_a` (Fig. 18, 20): the obstacle is static, the foot moves. Frames j = 1 robot
  base, j = 2 foot; sensory data: the foot position. The demonstrator goes round the obstacle on
  the side of the foot (``side = sign(foot_y − obstacle_y)``); a foot beyond ``reach`` from the
  start is out of reach and the robot waits at the start for the whole demonstration.

Every generator returns a :class:`ShoeData`: the :class:`~torchhsmm.data.Demos` (labels are the
option shown, not used for learning), the situation index of each demo, the obstacle and foot
positions and the side of each demo (+1, −1, 0 for straight or waiting).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, NamedTuple, Optional, Sequence

import torch

from torchhsmm.data import Demos, stack_demos

__all__ = ["ShoeTask", "ShoeData", "shoe_path", "variant_a", "variant_b", "VARIANT_A_FEET", "VARIANT_B_OBSTACLES"]

F64 = torch.float64


@dataclass(frozen=True)
class ShoeTask:
    """Geometry and pace of the task (metres, seconds)."""

    start: tuple = (0.0, 0.0)
    foot: tuple = (0.6, 0.0)            # variant (b): fixed
    obstacle: tuple = (0.3, 0.0)        # variant (a): fixed
    radius: float = 0.05                # obstacle radius
    clearance: float = 0.13             # via point distance from the obstacle centre when going round
    in_the_way: float = 0.10            # variant (b): obstacle this close to the line → go round
    reach: float = 0.9                  # variant (a): a foot farther than this from the start is out of reach
    rest_s: float = 0.15
    move_s: float = 1.2
    hold_s: float = 0.2
    wait_s: float = 1.5                 # length of a waiting demonstration
    timing: float = 0.06                # ± relative spread of each phase duration
    via_std: float = 0.01               # m, per axis
    dt: float = 0.01


#: variant (b): obstacle positions (m). The first three are in the way (go round below), the last
#: three far from the straight path (above it).
VARIANT_B_OBSTACLES = ((0.28, 0.02), (0.33, -0.03), (0.38, 0.01), (0.22, 0.27), (0.32, 0.33), (0.42, 0.26))
#: variant (a): 5 feet on one side (above), 4 on the other (below), 2 out of reach.
VARIANT_A_FEET = ((0.55, 0.22), (0.62, 0.12), (0.5, 0.3), (0.66, 0.2), (0.58, 0.08),
                  (0.6, -0.18), (0.52, -0.26), (0.66, -0.1), (0.56, -0.3),
                  (1.25, 0.05), (1.3, -0.1))


class ShoeData(NamedTuple):
    """Demonstrations of one variant and their ground truth.

    Shapes: situation (N,) int64; obstacle (N, 2); foot (N, 2); side (N,) int64 (+1 / −1 round
    the obstacle above / below, 0 straight or waiting).
    """

    demos: Demos
    situation: torch.Tensor
    obstacle: torch.Tensor
    foot: torch.Tensor
    side: torch.Tensor


def _minimum_jerk(n: int) -> torch.Tensor:
    sigma = torch.arange(1, n + 1, dtype=F64) / n
    return sigma**3 * (10 - 15 * sigma + 6 * sigma**2)


def _steps(seconds: float, task: ShoeTask, u: Optional[float]) -> int:
    scale = 1.0 if u is None else 1.0 + task.timing * (2.0 * u - 1.0)
    return max(1, round(seconds * scale / task.dt))


def shoe_path(task: ShoeTask, foot: torch.Tensor, via: Optional[torch.Tensor], *,
              uniforms: Optional[Sequence[float]] = None) -> torch.Tensor:
    """One path (T, 2): rest, the Bézier approach through ``via`` (None: wait at the start), hold.

    ``uniforms``: three numbers in [0, 1] that stretch the three phases (None: nominal durations).
    """
    start = torch.tensor(task.start, dtype=F64)
    u = [None] * 3 if uniforms is None else list(uniforms)
    if via is None:
        return start.expand(_steps(task.wait_s, task, u[1]), 2).clone()
    n_rest, n_move, n_hold = (_steps(s, task, ui) for s, ui in zip((task.rest_s, task.move_s, task.hold_s), u))
    sigma = _minimum_jerk(n_move)[:, None]
    control = 2.0 * via - 0.5 * (start + foot)  # the curve passes through via at σ = ½
    move = (1 - sigma) ** 2 * start + 2 * sigma * (1 - sigma) * control + sigma**2 * foot
    return torch.cat([start.expand(n_rest, 2), move, foot.expand(n_hold, 2)])


def _normal(task: ShoeTask, foot: torch.Tensor) -> torch.Tensor:
    direction = foot - torch.tensor(task.start, dtype=F64)
    direction = direction / direction.norm()
    return torch.stack([-direction[1], direction[0]])


def _distance_to_line(task: ShoeTask, foot: torch.Tensor, point: torch.Tensor) -> float:
    return float(((point - torch.tensor(task.start, dtype=F64)) @ _normal(task, foot)).abs())


def _demo(task, foot, obstacle, side, waiting, generator):
    u = torch.rand(3, generator=generator, dtype=F64).tolist()
    if waiting:
        return shoe_path(task, foot, None, uniforms=u)
    noise = task.via_std * torch.randn(2, generator=generator, dtype=F64)
    if side == 0:
        via = 0.5 * (torch.tensor(task.start, dtype=F64) + foot)
    else:
        via = obstacle + side * task.clearance * _normal(task, foot)
    return shoe_path(task, foot, via + noise, uniforms=u)


def _assemble(task, paths, feet, obstacles, situation, sides, labels, second_frame) -> ShoeData:
    A = torch.eye(2, dtype=F64).expand(len(paths), 2, 2, 2).clone()
    origin = torch.tensor(task.start, dtype=F64).expand(len(paths), 2)
    b = torch.stack([origin, torch.stack(second_frame)], 1)
    sensory = [s.expand(len(p), 2) for s, p in zip(obstacles if second_frame is obstacles else feet, paths)]
    demos = stack_demos(paths, sensory, A, b, labels=labels, dt=task.dt)
    return ShoeData(demos, torch.tensor(situation), torch.stack(obstacles), torch.stack(feet),
                    torch.tensor(sides))


def variant_b(demos_per_situation: int = 3, obstacles: Sequence = VARIANT_B_OBSTACLES, *,
              task: ShoeTask = ShoeTask(), generator: Optional[torch.Generator] = None) -> ShoeData:
    """Variant (b): fixed foot, moving obstacle; frames robot and obstacle, sensory: the obstacle."""
    if isinstance(demos_per_situation, bool) or not isinstance(demos_per_situation, int) or demos_per_situation < 2:
        raise ValueError(f"demos_per_situation is {demos_per_situation!r}; expected an int ≥ 2 (eq. 20 needs "
                         "two demonstrations of a situation)")
    foot = torch.tensor(task.foot, dtype=F64)
    paths, feet, obs, situation, sides, labels = [], [], [], [], [], []
    for i, o in enumerate(obstacles):
        o = torch.tensor(o, dtype=F64)
        side = -1 if _distance_to_line(task, foot, o) < task.in_the_way else 0
        for _ in range(demos_per_situation):
            paths.append(_demo(task, foot, o, side, False, generator))
            feet.append(foot)
            obs.append(o)
            situation.append(i)
            sides.append(side)
            labels.append("avoid" if side else "straight")
    return _assemble(task, paths, feet, obs, situation, sides, labels, obs)


def variant_a(feet: Sequence = VARIANT_A_FEET, *, task: ShoeTask = ShoeTask(),
              generator: Optional[torch.Generator] = None) -> ShoeData:
    """Variant (a): static obstacle, moving foot; frames robot and foot, sensory: the foot position."""
    obstacle = torch.tensor(task.obstacle, dtype=F64)
    start = torch.tensor(task.start, dtype=F64)
    paths, fs, obs, situation, sides, labels = [], [], [], [], [], []
    for i, f in enumerate(feet):
        f = torch.tensor(f, dtype=F64)
        waiting = float((f - start).norm()) > task.reach
        side = 0 if waiting else (1 if float(f[1]) >= float(obstacle[1]) else -1)
        paths.append(_demo(task, f, obstacle, side, waiting, generator))
        fs.append(f)
        obs.append(obstacle)
        situation.append(i)
        sides.append(side)
        labels.append("waiting" if waiting else ("above" if side > 0 else "below"))
    return _assemble(task, paths, fs, obs, situation, sides, labels, fs)
