"""Options chosen by sensing (paper sec. 3.2, Figs 5 and 6): two synthetic 2-D tasks, the recorded
pbdlib demos with options, and the path measures that tell which option a path took.

In both synthetic tasks the situation (where the target or the obstacle is) decides how many
motion primitives a demonstration needs; nothing tells the model which option a demo shows. The
generators return the situation of each demo for evaluation only (``Demos.labels``, never given
to EM). All lengths are in metres, times in seconds; the robot frame (j = 1) sits at the start,
frames map local to world (``x = A ξ + b``, A = I here), and the sensory data is the object's
world position, constant over a demo.

* **S shape, Fig. 5** (:func:`s_shape_demos`). The robot goes from its start to a target along an
  S made of lobes of a fixed size in the world (a sine of amplitude ``amplitude`` across the
  start-target line, one half-period per lobe). A close target (``close_range``) is reached with
  one S (2 lobes); a far one (``far_range``, about twice as far) with a double S (4 lobes). The
  first lobe leaves the start and the last one ends at the target in both options, so the close
  S can be encoded by primitives shared with the far one, and the far demos need extra ones.
  Frame j = 2 is the target; the sensory data is the target position.
* **Obstacle, Fig. 6** (:func:`obstacle_demos`). The robot goes from its start to a fixed goal.
  When the obstacle (a disc of radius ``radius``) is beside the path (``free_*`` ranges) the
  motion is straight; when it is in front (``blocked_*``) the path bends around it, passing
  ``detour`` below its centre over a cos² window of half-width ``half_width``. Frame j = 2 is the
  obstacle; the sensory data is the obstacle position.

Each path follows a minimum-jerk progression, then holds the end for ``hold_s``; per-demo pace and
amplitude vary by a few percent and a smooth noise (``noise`` m, vanishing at both ends) is added.

The recorded pbdlib demos (:func:`load_hmr_series`) are the ``HMR/<name>{n}.npy`` files of
pbdlib-python: end-effector and a constant object (``test_HMR``: two spatial options chosen by the
object's side; ``test_options``: reach next to a hand on the right or on the left).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch

from torchhsmm.data import Demos, pbdlib_data_dir, stack_demos

__all__ = ["SShapeTask", "ObstacleTask", "OptionDemos", "s_shape_demos", "obstacle_demos", "count_lobes",
           "lateral_deviation", "detour_option", "clearance", "side_option", "load_hmr_series"]


class OptionDemos(NamedTuple):
    """Demonstrations of a task with options and what the generator knows about them.

    demos: the :class:`~torchhsmm.data.Demos` (labels = the situation, for evaluation only);
    situation: N names ("close"/"far" or "free"/"blocked"); start, goal (N, 2): the start and the
    point the path ends at; obstacle (N, 2) or None; radius: obstacle radius (m) or None.
    """

    demos: Demos
    situation: list
    start: torch.Tensor
    goal: torch.Tensor
    obstacle: Optional[torch.Tensor]
    radius: Optional[float]


@dataclass(frozen=True)
class SShapeTask:
    """Geometry and timing of the S-shape task (Fig. 5); lengths in m, times in s."""

    start: Tuple[float, float] = (0.0, 0.0)
    close_range: Tuple[float, float] = (0.20, 0.25)   # target distance of the single S
    far_range: Tuple[float, float] = (0.42, 0.50)     # target distance of the double S
    lateral: float = 0.02                             # target offset across the line, ± this
    amplitude: float = 0.05                           # lobe height
    lobe_s: float = 0.5                               # seconds per lobe
    hold_s: float = 0.4
    pace_jitter: float = 0.05
    amplitude_jitter: float = 0.1
    noise: float = 0.002
    dt: float = 0.01


@dataclass(frozen=True)
class ObstacleTask:
    """Geometry and timing of the obstacle task (Fig. 6); lengths in m, times in s."""

    start: Tuple[float, float] = (0.0, 0.0)
    goal: Tuple[float, float] = (0.6, 0.0)
    radius: float = 0.05
    blocked_x: Tuple[float, float] = (0.26, 0.34)     # obstacle in front: on the line
    blocked_y: Tuple[float, float] = (-0.03, 0.03)
    free_x: Tuple[float, float] = (0.25, 0.35)        # obstacle beside the path (above it)
    free_y: Tuple[float, float] = (0.18, 0.24)
    detour: float = 0.13                              # the path passes this far below the centre
    half_width: float = 0.15                          # half-width of the detour window along x
    straight_s: float = 1.5
    detour_s: float = 1.8
    hold_s: float = 0.4
    pace_jitter: float = 0.05
    noise: float = 0.002
    dt: float = 0.01


def _minimum_jerk(n: int) -> torch.Tensor:
    s = torch.linspace(0, 1, n, dtype=torch.float64)
    return s**3 * (10 - 15 * s + 6 * s**2)


def _uniform(lo_hi, g) -> float:
    lo, hi = lo_hi
    return lo + (hi - lo) * float(torch.rand((), generator=g, dtype=torch.float64))


def _smooth_noise(T: int, sigma: float, g: torch.Generator, width: float = 8.0) -> torch.Tensor:
    """(T, 2) Gaussian-filtered white noise of std ≈ sigma, tapered to zero at both ends."""
    if sigma == 0:
        return torch.zeros(T, 2, dtype=torch.float64)
    half = int(3 * width)
    k = torch.exp(-0.5 * (torch.arange(-half, half + 1, dtype=torch.float64) / width) ** 2)
    w = torch.randn(2, 1, T + 2 * half, generator=g, dtype=torch.float64)
    n = torch.nn.functional.conv1d(w, k.view(1, 1, -1)).squeeze(1).T  # (T, 2)
    n = n / n.std() * sigma
    taper = torch.sin(torch.linspace(0, math.pi, T, dtype=torch.float64)).clamp(min=0) ** 0.5
    return n * taper[:, None]


def _assemble(paths, objects, starts, situation, dt, dtype) -> Demos:
    A = torch.eye(2, dtype=dtype).repeat(len(paths), 2, 1, 1)
    b = torch.stack([torch.stack([s0, o]) for s0, o in zip(starts, objects)]).to(dtype)
    s = [o.to(dtype).expand(len(p), -1) for o, p in zip(objects, paths)]
    return stack_demos([p.to(dtype) for p in paths], s, A, b, labels=situation, dt=dt)


def _generator(generator):
    return torch.Generator().manual_seed(0) if generator is None else generator


def _check_counts(**counts):
    for name, value in counts.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be an int >= 0; got {value!r}")
    if sum(counts.values()) < 1:
        raise ValueError(f"need at least one demonstration; got {counts}")


def s_shape_demos(n_close: int = 4, n_far: int = 4, task: Optional[SShapeTask] = None,
                  generator: Optional[torch.Generator] = None, dtype=torch.float64) -> OptionDemos:
    """S-shape demos (Fig. 5): ``n_close`` single S to a close target, then ``n_far`` double S.

    Shapes: demos.x (N, Tmax, 2); s (N, Tmax, 2) the target; frames robot (start) and target.
    """
    _check_counts(n_close=n_close, n_far=n_far)
    task = task or SShapeTask()
    g = _generator(generator)
    start = torch.tensor(task.start, dtype=torch.float64)
    paths, targets, situation = [], [], []
    for n in range(n_close + n_far):
        far = n >= n_close
        dist = _uniform(task.far_range if far else task.close_range, g)
        lateral = _uniform((-task.lateral, task.lateral), g)
        target = start + torch.tensor([dist, lateral], dtype=torch.float64)
        lobes = 4 if far else 2
        pace = 1 + _uniform((-task.pace_jitter, task.pace_jitter), g)
        amp = task.amplitude * (1 + _uniform((-task.amplitude_jitter, task.amplitude_jitter), g))
        T = round(lobes * task.lobe_s * pace / task.dt)
        u = _minimum_jerk(T)[:, None]
        line = target - start
        normal = torch.stack([-line[1], line[0]]) / line.norm()
        path = start + u * line + amp * torch.sin(math.pi * lobes * u) * normal + _smooth_noise(T, task.noise, g)
        path = torch.cat([path, path[-1:].expand(round(task.hold_s / task.dt), -1)])
        paths.append(path)
        targets.append(target)
        situation.append("far" if far else "close")
    starts = [start] * len(paths)
    demos = _assemble(paths, targets, starts, situation, task.dt, dtype)
    return OptionDemos(demos, situation, torch.stack(starts).to(dtype), torch.stack(targets).to(dtype), None, None)


def obstacle_demos(n_free: int = 4, n_blocked: int = 4, task: Optional[ObstacleTask] = None,
                   generator: Optional[torch.Generator] = None, dtype=torch.float64) -> OptionDemos:
    """Obstacle demos (Fig. 6): ``n_free`` straight motions (obstacle beside), then ``n_blocked`` detours.

    Shapes: demos.x (N, Tmax, 2); s (N, Tmax, 2) the obstacle centre; frames robot and obstacle.
    """
    _check_counts(n_free=n_free, n_blocked=n_blocked)
    task = task or ObstacleTask()
    g = _generator(generator)
    start = torch.tensor(task.start, dtype=torch.float64)
    goal = torch.tensor(task.goal, dtype=torch.float64)
    line = goal - start
    along, normal = line / line.norm(), torch.stack([-line[1], line[0]]) / line.norm()
    paths, obstacles, situation = [], [], []
    for n in range(n_free + n_blocked):
        blocked = n >= n_free
        ox = _uniform(task.blocked_x if blocked else task.free_x, g)
        oy = _uniform(task.blocked_y if blocked else task.free_y, g)
        obstacle = start + ox * along + oy * normal
        pace = 1 + _uniform((-task.pace_jitter, task.pace_jitter), g)
        T = round((task.detour_s if blocked else task.straight_s) * pace / task.dt)
        u = _minimum_jerk(T)
        x_along = u * line.norm()
        lateral = torch.zeros_like(u)
        if blocked:
            z = (x_along - ox) / task.half_width
            window = torch.where(z.abs() < 1, torch.cos(0.5 * math.pi * z) ** 2, torch.zeros_like(z))
            lateral = (oy - task.detour) * window
        path = start + x_along[:, None] * along + lateral[:, None] * normal + _smooth_noise(T, task.noise, g)
        path = torch.cat([path, path[-1:].expand(round(task.hold_s / task.dt), -1)])
        paths.append(path)
        obstacles.append(obstacle)
        situation.append("blocked" if blocked else "free")
    starts = [start] * len(paths)
    demos = _assemble(paths, obstacles, starts, situation, task.dt, dtype)
    goals = torch.stack([goal] * len(paths)).to(dtype)
    return OptionDemos(demos, situation, torch.stack(starts).to(dtype), goals, torch.stack(obstacles).to(dtype),
                       task.radius)


# ------------------------------------------------------------------ which option a path took


def lateral_deviation(path: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Signed distance (m) of each point of ``path`` (T, 2) from the start-goal line → (T,)."""
    line = goal - start
    normal = torch.stack([-line[1], line[0]]) / line.norm()
    return (path - start) @ normal


def count_lobes(path: torch.Tensor, start: torch.Tensor, goal: torch.Tensor, threshold: float) -> int:
    """Number of excursions of alternating sign beyond ``threshold`` (m) across the start-goal line.

    A single S has 2 lobes, a double S 4: the S-shape option a path took, read from the path.
    """
    e = lateral_deviation(path, start, goal)
    lobes, sign = 0, 0
    for v in e.tolist():
        if abs(v) > threshold:
            s = 1 if v > 0 else -1
            if s != sign:
                lobes, sign = lobes + 1, s
    return lobes


def detour_option(path: torch.Tensor, start: torch.Tensor, goal: torch.Tensor, threshold: float) -> str:
    """"avoid" if the path leaves the start-goal line by more than ``threshold`` (m), else "straight"."""
    return "avoid" if float(lateral_deviation(path, start, goal).abs().max()) > threshold else "straight"


def clearance(path: torch.Tensor, obstacle: torch.Tensor, radius: float) -> float:
    """Smallest distance (m) between the path (T, 2) and the obstacle's disc (negative: a collision)."""
    return float((path - obstacle).norm(dim=-1).min()) - radius


def side_option(path: torch.Tensor) -> str:
    """"left" or "right": the side of the start the path ends on (x of the last point vs the first)."""
    return "left" if float(path[-1, 0]) < float(path[0, 0]) else "right"


# ------------------------------------------------------------------ the recorded pbdlib demos


def load_hmr_series(name: str, root: Optional[os.PathLike] = None, scale: float = 0.01, dt: float = 0.05,
                    dtype=torch.float64) -> Optional[Demos]:
    """The pbdlib recordings ``HMR/<name>0.npy, <name>1.npy, …`` (end-effector x, y; object x, y).

    The object columns must be constant. Positions are taken as cm and scaled to m; dt as in
    :func:`torchhsmm.data.load_pbdlib_test_wait`. Frames: the robot frame at the mean start
    (A = I) and the object frame (A = I); sensory data: the object position. Labels: the side the
    recorded path ends on (:func:`side_option`), read from the path. Returns None when the data
    folder is absent (see :func:`torchhsmm.data.pbdlib_data_dir`).

    Shapes: x (N, Tmax, 2), s (N, Tmax, 2), A (N, 2, 2, 2), b (N, 2, 2).
    """
    base_dir = pbdlib_data_dir(root)
    if base_dir is None:
        return None
    folder = Path(base_dir) / "HMR"
    files = []
    while (folder / f"{name}{len(files)}.npy").is_file():
        files.append(folder / f"{name}{len(files)}.npy")
    if not files:
        raise FileNotFoundError(f"no files {folder / (name + '0.npy')} …; expected pbdlib HMR recordings")
    raw = []
    for f in files:
        data = np.load(f, allow_pickle=False)
        if data.ndim != 2 or data.shape[1] != 4 or not np.isfinite(data).all():
            raise ValueError(f"{f} has shape {data.shape} (or non-finite values); expected finite (T, 4)")
        if np.ptp(data[:, 2:4], axis=0).max() > 0:
            raise ValueError(f"{f}: columns 2-3 (object) vary over time; expected constant")
        raw.append(torch.as_tensor(data, dtype=torch.float64) * scale)
    base = torch.stack([t[0, :2] for t in raw]).mean(0)
    N = len(raw)
    A = torch.eye(2, dtype=torch.float64).repeat(N, 2, 1, 1)
    b = torch.stack([torch.stack([base, t[0, 2:4]]) for t in raw])
    labels = [side_option(t[:, :2]) for t in raw]
    return stack_demos([t[:, :2].to(dtype) for t in raw], [t[:, 2:4].to(dtype) for t in raw], A.to(dtype),
                       b.to(dtype), labels=labels, dt=float(dt))
