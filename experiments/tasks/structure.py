"""Generated demonstrations of the paper's skill-structure task (sec. 4.3, Figs 14-17).

The robot repeats a circular periodic motion. In the *periodic* demos the person moves at random
about 1 m away the whole time; in the *hand-over* demos the person, at some point, brings the
hand close; the robot completes its current loop, then moves to just above the hand (a
minimum-jerk hand-over) and the demonstration ends there. The paper gives 5 demos, 980 points
in all, 15 dimensions: two frames (global and hand), each with the 3-D end-effector position
and velocity, and the 3-D hand position as sensory data. It gives no dimensions of the motion;
the ones below are plausible for a table-top arm (a 12 cm circle run at about 0.4 m/s, time step
0.05 s) and are documented so the task can be reproduced.

Variants: ``n_demos`` 5 (2 periodic + 3 hand-over, the paper's), 8 (3 + 5) and 10 (4 + 6), each
with 196 points per demo on average (980 for five): the periodic demos take up the points the
hand-over demos leave.

The model side, in one place so it can later become ``SensorimotorHSMM(velocity=True)``:
:func:`observations` builds the 15-D observation from a demo with ``torchhsmm.frames`` (velocities
rotated, not translated) and :func:`structure_model` a plain ``HSMM`` whose dimension groups
let eq. 19 give position, velocity and sensory data their own σ (:func:`regularisation`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List

import torch

from torchhsmm.frames import project
from torchhsmm.hsmm import HSMM

DT = 0.05  # s per step
CENTRE = (0.55, 0.0, 0.30)  # circle centre in the robot's base frame (m)
RADIUS = 0.12  # m
PERIOD = 40  # steps per loop (2 s)
POINTS_PER_DEMO = 196  # 980 / 5, the paper's density
ABOVE_HAND = 0.08  # m: the hand-over ends this far above the hand
SPLITS = {5: 3, 8: 5, 10: 6}  # n_demos → number of hand-over demos
HAND_WANDER = 0.05  # m: size of the far hand's random motion (per axis, about its std)
HAND_YAW = 0.2  # rad: the hand frame's orientation varies by ± this about the vertical
APPROACH = (15, 26)  # steps the hand takes to come close (uniform integer range)
ARRIVE = (0.05, 0.4)  # the hand is close this fraction of a loop before the robot completes it

# the 15 observation dimensions: [global position, global velocity, hand-frame position,
# hand-frame velocity, hand position (sensory)]
GROUPS = {
    "global_position": [0, 1, 2], "global_velocity": [3, 4, 5],
    "hand_position": [6, 7, 8], "hand_velocity": [9, 10, 11],
    "sensory": [12, 13, 14],
}


@dataclass
class StructureDemo:
    """One demonstration: robot position x (T, 3) and velocity v (T, 3) in the base frame (m, m/s),
    hand position h (T, 3), hand frame rotation A (3, 3) (local to world), and whether the demo
    contains a hand-over (the generator's ground truth; never given to the model)."""

    x: torch.Tensor
    v: torch.Tensor
    hand: torch.Tensor
    A: torch.Tensor
    handover: bool
    handover_start: int  # first step of the hand-over motion (T for periodic demos)


def _rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _wander(T: int, amplitude: float, g: torch.Generator) -> torch.Tensor:
    """(T, 3) smooth bounded random motion (three random sinusoids per axis, periods 2-8 s):
    a person moving about at random; starts at 0."""
    t = torch.arange(T, dtype=torch.float64)[:, None, None] * DT
    period = 2.0 + 6.0 * torch.rand(3, 3, generator=g, dtype=torch.float64)
    phase = 2 * math.pi * torch.rand(3, 3, generator=g, dtype=torch.float64)
    out = (amplitude / math.sqrt(3)) * torch.sin(2 * math.pi * t / period + phase).sum(-1)
    return out - out[0]


def _minimum_jerk(n: int) -> torch.Tensor:
    s = torch.linspace(0, 1, n, dtype=torch.float64)
    return 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5


def _demo(T: int, handover: bool, g: torch.Generator) -> StructureDemo:
    centre = torch.tensor(CENTRE, dtype=torch.float64)
    radius = RADIUS * (1 + 0.05 * float(torch.randn(1, generator=g)))
    period = PERIOD * (1 + 0.05 * float(torch.randn(1, generator=g)))
    far = centre + torch.tensor([1.0, 0.0, -0.1], dtype=torch.float64)
    far = far + 0.05 * torch.randn(3, generator=g, dtype=torch.float64)
    yaw = HAND_YAW * float(2 * torch.rand(1, generator=g, dtype=torch.float64) - 1)
    A = _rot_z(math.pi + yaw)  # the hand faces the robot
    if not handover:
        t = torch.arange(T, dtype=torch.float64)
        phase = 2 * math.pi * t / period
        x = centre + radius * torch.stack([phase.cos(), phase.sin(), torch.zeros_like(phase)], -1)
        hand = far + _wander(T, HAND_WANDER, g)
        return _finish(x, hand, A, False, T, g)
    # hand-over: the hand approaches during loop n_loops, the robot completes that loop, then reaches
    n_loops = int(torch.randint(2, 4, (1,), generator=g))
    loop_steps = int(round(n_loops * period))
    reach = int(torch.randint(30, 41, (1,), generator=g))
    near = centre + torch.tensor([0.30, 0.0, -0.12], dtype=torch.float64)
    near = near + torch.tensor([0.05, 0.12, 0.04], dtype=torch.float64) * (2 * torch.rand(3, generator=g, dtype=torch.float64) - 1)
    approach = int(torch.randint(*APPROACH, (1,), generator=g))
    T = loop_steps + reach
    t = torch.arange(loop_steps, dtype=torch.float64)
    phase = 2 * math.pi * t / period
    circle = centre + radius * torch.stack([phase.cos(), phase.sin(), torch.zeros_like(phase)], -1)
    start = centre + torch.tensor([radius, 0.0, 0.0], dtype=torch.float64)
    goal = near + torch.tensor([0.0, 0.0, ABOVE_HAND], dtype=torch.float64)
    move = start + _minimum_jerk(reach + 1)[1:, None] * (goal - start)
    x = torch.cat([circle, move])
    hand = far + _wander(T, HAND_WANDER, g)
    # the hand is close at some point of the last loop, which the robot then completes
    lo, hi = ARRIVE
    arrive = loop_steps - int((lo + (hi - lo) * float(torch.rand(1, generator=g, dtype=torch.float64))) * period)
    begin = max(arrive - approach, 1)
    w = torch.zeros(T, 1, dtype=torch.float64)
    w[begin:arrive, 0] = _minimum_jerk(arrive - begin)
    w[arrive:] = 1.0
    still = near + _wander(T, 0.1 * HAND_WANDER, g)  # the offered hand barely moves
    hand = (1 - w) * hand + w * still
    return _finish(x, hand, A, True, loop_steps, g)


def _finish(x, hand, A, handover, start, g) -> StructureDemo:
    v = torch.gradient(x, spacing=DT, dim=0)[0]
    x = x + 0.002 * torch.randn(x.shape, generator=g, dtype=x.dtype)
    v = v + 0.01 * torch.randn(v.shape, generator=g, dtype=v.dtype)
    hand = hand + 0.002 * torch.randn(hand.shape, generator=g, dtype=hand.dtype)
    return StructureDemo(x, v, hand, A, handover, start)


def structure_demos(n_demos: int = 5, seed: int = 0) -> List[StructureDemo]:
    """The demonstrations of the structure task (module docstring); pure function of its arguments.

    The hand-over demos come first in the generator's order but are shuffled in the returned list,
    so that nothing downstream can rely on their position.
    """
    if n_demos not in SPLITS:
        raise ValueError(f"n_demos must be one of {sorted(SPLITS)}; got {n_demos!r}")
    g = torch.Generator().manual_seed(int(seed))
    n_hand = SPLITS[n_demos]
    demos = [_demo(0, True, g) for _ in range(n_hand)]
    rest = POINTS_PER_DEMO * n_demos - sum(d.x.shape[0] for d in demos)
    n_per = n_demos - n_hand
    lengths = [rest // n_per + (1 if i < rest % n_per else 0) for i in range(n_per)]
    demos += [_demo(L, False, g) for L in lengths]
    order = torch.randperm(n_demos, generator=g).tolist()
    return [demos[i] for i in order]


def observations(demo: StructureDemo) -> torch.Tensor:
    """The 15-D observation of eq. 1 with velocities: [ξ_global (pos, vel), ξ_hand (pos, vel), hand].

    The hand frame moves with the hand (b_t = hand position) and is rotated by the demo's A;
    :func:`torchhsmm.frames.project` translates positions and only rotates velocities.
    Shapes: returns (T, 15).
    """
    T = demo.x.shape[0]
    eye = torch.eye(3, dtype=torch.float64)
    A = torch.stack([eye, demo.A]).expand(T, 2, 3, 3)
    b = torch.stack([torch.zeros(T, 3, dtype=torch.float64), demo.hand], 1)
    xi = project(torch.cat([demo.x, demo.v], -1), A, b)  # (T, 2, 6)
    return torch.cat([xi.flatten(-2), demo.hand], -1)


def structure_model(n_states: int, max_duration: int) -> HSMM:
    """A plain HSMM over the 15-D observations, one covariance block per dimension group."""
    return HSMM(n_states, 15, max_duration, groups=GROUPS)


def regularisation(sigma_p: float, sigma_v: float, sigma_s: float) -> Dict[str, float]:
    """σ per group for eq. 19: positions σ_P (m), velocities σ_v (m/s), sensory σ_s (m)."""
    return {"global_position": sigma_p, "hand_position": sigma_p, "global_velocity": sigma_v,
            "hand_velocity": sigma_v, "sensory": sigma_s}
