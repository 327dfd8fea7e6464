"""One evaluation harness for every experiment: reproduce a demonstration in its situation with
the receding-horizon policy, leave-one-out over demonstrations, and the paper's error measures.

Reproduction: the policy of :class:`torchhsmm.policy.ReplanningPolicy` plans at the demos' rate
(``dt``, 100 Hz in the paper) and its controller drives a point mass ``substeps`` times per plan
(500 Hz for dt = 0.01 s and 5 substeps), in the situation of the demonstration: its start, its
frames and its sensory reading (constant over the demo unless a stream is given).
"""

from __future__ import annotations

from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import torch

from torchhsmm.data import Demos
from torchhsmm.policy import PointMass, ReplanningPolicy, Rollout, rollout

__all__ = ["leave_one_out", "path_error_cm", "reproduce", "rmse_cm", "stats", "waiting_displacement_cm"]


def reproduce(model, phase, demos: Demos, n: int, *, mode: str, observe: str, horizon: int,
              control_weight: float, n_ticks: Optional[int] = None, substeps: int = 5,
              sensory: Optional[Callable[[float], Optional[torch.Tensor]]] = None) -> Tuple[Rollout, torch.Tensor]:
    """Roll the policy out in the situation of demo ``n``.

    ``n_ticks`` planning steps (default: the demo's length); ``sensory`` maps time in seconds to
    the reading (default: the demo's first reading, held). Returns the rollout and the positions
    at the planning steps, (n_ticks, d), to compare step by step with the demo.
    """
    demo = demos.demo(n)
    policy = ReplanningPolicy(model, phase, dt=demos.dt, horizon=horizon, mode=mode,
                              control_weight=control_weight, observe=observe)
    plant = PointMass(demo.x[0], dt=demos.dt / substeps)
    s0 = demo.s[0] if model.sensory_dim else None
    ticks = demo.x.shape[0] if n_ticks is None else n_ticks

    def frames(t):
        if not demos.moving_frames:
            return demo.A, demo.b
        i = min(round(t / demos.dt), len(demo.A) - 1)  # moving frames: the demo's, held after its end
        return demo.A[i], demo.b[i]

    sensory = sensory or (lambda t: s0)
    out = rollout(policy, plant, ticks, sensory, frames, substeps=substeps)
    return out, out.x[::substeps]


def rmse_cm(x: torch.Tensor, ref: torch.Tensor) -> float:
    """Time-aligned RMSE in cm (the paper's metric, Table 1): step t of ``x`` against step t of ``ref``.

    Shapes: x, ref (T, d) in metres.
    """
    return 100 * float(((x - ref) ** 2).sum(-1).mean().sqrt())


def path_error_cm(x: torch.Tensor, ref: torch.Tensor) -> float:
    """Timing-free spatial error in cm: mean distance of each path's points to the other path (symmetric).

    Shapes: x (T, d), ref (T', d) in metres.
    """
    d = torch.cdist(x, ref)
    return 100 * float(0.5 * (d.min(1).values.mean() + d.min(0).values.mean()))


def waiting_displacement_cm(x: torch.Tensor) -> float:
    """How far a reproduction travels from its start, in cm (the robot should stay when waiting)."""
    return 100 * float((x - x[0]).norm(dim=-1).max())


def stats(values: Sequence[float]) -> Dict[str, float]:
    """Mean and (population) standard deviation, as the paper's tables report them."""
    t = torch.tensor(list(values), dtype=torch.float64)
    return {"mean": float(t.mean()), "std": float(t.std(unbiased=False)) if len(t) > 1 else 0.0}


def leave_one_out(pool: Sequence[int], test: Iterable[int], fit: Callable[[List[int]], object],
                  score: Callable[[object, int], object], progress: Optional[Callable[[], None]] = None) -> list:
    """Leave each demo of ``test`` out in turn: ``fit`` on ``pool`` without it, then ``score`` it.

    ``fit(train_indices)`` returns whatever ``score(fitted, n)`` needs; the left-out demo is never
    among the training indices. Returns the scores in the order of ``test``.
    """
    out = []
    for n in test:
        fitted = fit([m for m in pool if m != n])
        out.append(score(fitted, n))
        if progress is not None:
            progress()
    return out
