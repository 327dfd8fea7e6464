"""The dressing task with a person who is not there at first: the hand approaches, then stays (sec. 4.2).

Builds on :mod:`experiments.tasks.dressing`. The hand is "absent" while it rests at the waiting
position (beyond reach, where the demonstrator waits); at ``t_arrive`` it moves to a reachable
place along a minimum-jerk path of ``approach_s`` seconds, and stays there (in one scenario it
then shifts by ``offset`` during the dressing). The hand frame (j = 2) follows the hand, so the
demonstrations that contain an approach have per-step frames.

* :func:`with_approaches`: the paper's demo set — the sleeve demos at several hand positions and
  the waiting demos of :func:`~experiments.tasks.dressing.synthetic_dressing`, plus ``n_approach``
  demos of the whole task (hand absent, approaching, robot waiting until it has arrived, then
  dressing). All demos get per-step frames (constant ones are repeated).
  :func:`approach_demos` is the same set with its ground-truth segmentation (the robot's phase
  per step; "wait" while the person is not there yet).
* :class:`Scenario`: one test situation (arrival time and place, optional shift); ``hand(t)``,
  ``frames(t)`` and ``shoulder(t)`` give the person at time t.
"""

from __future__ import annotations

from typing import List, NamedTuple, Optional

import torch

from torchhsmm.data import Demos, validate_demos

from .dressing import DRESSING_PHASES, DressingTask, SyntheticDressing, _dressing_path

__all__ = ["Scenario", "approach_demos", "random_scenarios", "with_approaches"]

F64 = torch.float64


class Scenario(NamedTuple):
    """The person of one test: absent (hand at ``far``) until ``t_arrive``, then at ``near``.

    ``shift``: None, or (t_start, offset (d,), duration) — the hand moves by ``offset`` from
    t_start on (minimum jerk), e.g. during the dressing. Shapes: far, near (d,).
    """

    far: torch.Tensor
    near: torch.Tensor
    t_arrive: float
    approach_s: float
    arm_vector: torch.Tensor
    rotation: torch.Tensor
    base: torch.Tensor
    shift: Optional[tuple] = None

    def hand(self, t: float) -> torch.Tensor:
        s = min(max((t - self.t_arrive) / self.approach_s, 0.0), 1.0)
        blend = s**3 * (10 - 15 * s + 6 * s**2)
        h = self.far + (self.near - self.far) * blend
        if self.shift is not None:
            t0, offset, duration = self.shift
            s = min(max((t - t0) / duration, 0.0), 1.0)
            h = h + offset * (s**3 * (10 - 15 * s + 6 * s**2))
        return h

    def arrived(self) -> float:
        """When the hand comes to rest at ``near`` (s)."""
        return self.t_arrive + self.approach_s

    def shoulder(self, t: float) -> torch.Tensor:
        return self.hand(t) + self.arm_vector

    def frames(self, t: float):
        """(A (2, d, d), b (2, d)): the robot base and the hand frame at time t."""
        return torch.stack([torch.eye(len(self.base), dtype=F64), self.rotation]), torch.stack([self.base, self.hand(t)])


def _uniform(g, *shape):
    return torch.rand(*shape, generator=g, dtype=F64)


def random_scenarios(task: DressingTask, n: int, *, generator: torch.Generator, arrive_s=(0.5, 1.5),
                     approach_s: float = 0.4, shifted: int = 1, shift=(0.0, 0.04, 0.0), shift_after_s: float = 1.6,
                     shift_duration_s: float = 0.3) -> List[Scenario]:
    """``n`` scenarios: arrival time uniform in ``arrive_s``, place uniform in the dressing box;
    the last ``shifted`` of them shift the hand by ``shift`` (m) ``shift_after_s`` after it arrived."""
    base = torch.tensor(task.base, dtype=F64)
    out = []
    for i in range(n):
        far = base + torch.tensor(task.wait_center, dtype=F64)
        near = base + torch.tensor(task.hand_center, dtype=F64) + task.hand_range * (2 * _uniform(generator, task.dim) - 1)
        t_arrive = arrive_s[0] + (arrive_s[1] - arrive_s[0]) * float(_uniform(generator, 1))
        moving = None
        if i >= n - shifted:
            moving = (t_arrive + approach_s + shift_after_s, torch.tensor(shift, dtype=F64), shift_duration_s)
        out.append(Scenario(far, near, t_arrive, approach_s, torch.tensor(task.arm_vector, dtype=F64),
                            task.hand_rotation().to(F64), base, moving))
    return out


def with_approaches(data: SyntheticDressing, task: DressingTask, n_approach: int, *, generator: torch.Generator,
                    approach_s: float = 0.4, absent_s=(0.4, 1.0)) -> Demos:
    """The sleeve and waiting demos of ``data`` plus ``n_approach`` whole-task demos, all with per-step frames.

    A whole-task demo: the hand rests at the waiting position for a time uniform in ``absent_s``,
    approaches a place in the dressing box in ``approach_s``, and the demonstrator, who waited at
    the start, then dresses as in a sleeve demo. Labels: "dressing", "waiting", "approach".
    """
    return approach_demos(data, task, n_approach, generator=generator, approach_s=approach_s,
                          absent_s=absent_s).demos


def approach_demos(data: SyntheticDressing, task: DressingTask, n_approach: int, *, generator: torch.Generator,
                   approach_s: float = 0.4, absent_s=(0.4, 1.0)) -> SyntheticDressing:
    """:func:`with_approaches` with the ground truth of every demo: the hand where it comes to rest and
    the phase codes of :data:`~experiments.tasks.dressing.DRESSING_PHASES` per step (an approach demo is
    "wait" until the hand has arrived, then rest, reach, dwell, arm, hold; -1 on padded steps).

    Shapes: demos as :func:`with_approaches`; hand (N, d); phase (N, Tmax) int64.
    """
    g = generator
    wait = DRESSING_PHASES.index("wait")
    base = torch.tensor(task.base, dtype=F64)
    demos = data.demos
    xs, ss, As, bs = [], [], [], []
    rotation = task.hand_rotation().to(F64)
    eye = torch.eye(task.dim, dtype=F64)
    hands = [h.to(F64) for h in data.hand]
    phases = [data.phase[n, : int(demos.lengths[n])] for n in range(demos.n_demos)]
    for n in range(demos.n_demos):
        d = demos.demo(n)
        T = d.x.shape[0]
        xs.append(d.x.to(F64))
        ss.append(d.s.to(F64))
        As.append(d.A.to(F64).expand(T, *d.A.shape))
        bs.append(d.b.to(F64).expand(T, *d.b.shape))
    labels = list(demos.labels or ["dressing"] * demos.n_demos)
    for _ in range(n_approach):
        scenario = Scenario(base + torch.tensor(task.wait_center, dtype=F64),
                            base + torch.tensor(task.hand_center, dtype=F64)
                            + task.hand_range * (2 * _uniform(g, task.dim) - 1),
                            absent_s[0] + (absent_s[1] - absent_s[0]) * float(_uniform(g, 1)), approach_s,
                            torch.tensor(task.arm_vector, dtype=F64), rotation, base)
        n_wait = round(scenario.arrived() / task.dt)
        steps = []
        for field in ("rest_s", "reach_s", "dwell_s", "arm_s", "hold_s"):
            lo, hi = task.steps(field)
            steps.append(int(torch.randint(lo, hi + 1, (1,), generator=g)))
        start = base + task.start_std * torch.randn(task.dim, generator=g, dtype=F64)
        via = task.via_std * torch.randn(task.dim, generator=g, dtype=F64)
        path, phase = _dressing_path(start, scenario.near, scenario.near + scenario.arm_vector, tuple(steps), via)
        x = torch.cat([start.expand(n_wait, -1), path])
        phases.append(torch.cat([torch.full((n_wait,), wait, dtype=torch.int64), phase]))
        hands.append(scenario.near)
        x = x + task.noise_std * torch.randn(*x.shape, generator=g, dtype=F64)
        t = torch.arange(x.shape[0], dtype=F64) * task.dt
        s = torch.stack([scenario.hand(float(ti)) for ti in t])
        xs.append(x)
        ss.append(s)
        As.append(torch.stack([eye, rotation]).expand(x.shape[0], 2, task.dim, task.dim))
        bs.append(torch.stack([base.expand_as(s), s], 1))
        labels.append("approach")
    lengths = torch.tensor([len(x) for x in xs], dtype=torch.int64)
    Tmax = int(lengths.max())

    def pad(seq):
        return torch.stack([torch.cat([q, q[-1:].expand(Tmax - len(q), *q.shape[1:])]) for q in seq])

    phase = torch.stack([torch.cat([p, torch.full((Tmax - len(p),), -1, dtype=torch.int64)]) for p in phases])
    demos = validate_demos(Demos(pad(xs), pad(ss), lengths, pad(As), pad(bs), labels, task.dt))
    return SyntheticDressing(demos, torch.stack(hands), phase)


