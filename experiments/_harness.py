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
from torchhsmm.phase import fit_phase
from torchhsmm.policy import PointMass, ReplanningPolicy, Rollout, rollout
from torchhsmm.sensorimotor import SensorimotorHSMM

from ._common import fit_collecting_notes

__all__ = ["FIT_WARNINGS", "Settings", "clearance_cm", "demo_spread_cm", "duration_bound", "fit_variant", "leave_one_out",
           "path_error_cm", "relative_rmse", "reproduce", "rmse_cm", "stats", "waiting_displacement_cm"]


class Settings:
    """Model and policy settings of one data set (``select``, ``folds``: see :meth:`HSMM.fit`)."""

    def __init__(self, n_states: int, max_duration: int, reg_motor: float, reg_sensory: float, restarts: int,
                 control_weight: float, horizon: int, init: str = "bins", select: str = "likelihood",
                 folds: Optional[int] = None):
        self.n_states, self.max_duration, self.init = n_states, max_duration, init
        self.reg_motor, self.reg_sensory = reg_motor, reg_sensory
        self.restarts, self.control_weight, self.horizon = restarts, control_weight, horizon
        self.select, self.folds = select, folds


def duration_bound(demos: Demos) -> int:
    """Dmax from the data: a state may cover a whole demonstration (waiting), with margin for its spread."""
    return int(1.3 * int(demos.lengths.max())) + 10


FIT_WARNINGS: List[str] = []  # what EM warned about: the run fails on these at the end (after writing its outputs)


def fit_variant(demos: Demos, train: List[int], sensory: bool, cfg: Settings, seed: int):
    """Fit the HSMM (with or without the sensory block) and its relative-time model on ``train``.

    Only the demos of ``train`` reach :meth:`HSMM.fit`, so a held-out restart selection nested in
    a leave-one-out never sees the left-out demo. EM's warnings are collected into
    ``FIT_WARNINGS``; an experiment fails on them once its outputs are written.
    """
    g = torch.Generator().manual_seed(seed)
    model = SensorimotorHSMM(cfg.n_states, demos.n_frames, demos.dim, demos.s.shape[-1] if sensory else 0,
                             cfg.max_duration, dtype=demos.x.dtype)
    observations = model.demo_observations(demos)  # once, not once per training demo
    ys = [observations[n] for n in train]
    result, notes = fit_collecting_notes(model, ys, reg=model.regularisation(cfg.reg_motor, cfg.reg_sensory),
                                         n_restarts=cfg.restarts, init=cfg.init, generator=g, verbose=False,
                                         select=cfg.select if len(train) > 1 else "likelihood",  # one demo: nothing to hold out
                                         folds=min(cfg.folds, len(train)) if cfg.folds else None)
    FIT_WARNINGS.extend(notes)
    phase = fit_phase(model, ys, reg=cfg.reg_motor)
    model.fit_result = result  # for the structure summary
    return model, phase


def reproduce(model, phase, demos: Demos, n: int, *, mode: str, observe: str, cfg: Optional[Settings] = None,
              horizon: Optional[int] = None, control_weight: Optional[float] = None, n_ticks: Optional[int] = None,
              substeps: int = 5, sensory: Optional[Callable[[float], Optional[torch.Tensor]]] = None
              ) -> Tuple[Rollout, torch.Tensor]:
    """Roll the policy out in the situation of demo ``n``.

    ``horizon`` and ``control_weight`` default to those of ``cfg``; ``n_ticks`` planning steps
    (default: the demo's length); ``sensory`` maps time in seconds to the reading (default: the
    demo's first reading, held). Returns the rollout and the positions at the planning steps,
    (n_ticks, d), to compare step by step with the demo.
    """
    if cfg is not None:
        horizon = cfg.horizon if horizon is None else horizon
        control_weight = cfg.control_weight if control_weight is None else control_weight
    if horizon is None or control_weight is None:
        raise ValueError("reproduce needs horizon and control_weight, or cfg: a Settings holding them")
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


def _hold_last(x: torch.Tensor, T: int) -> torch.Tensor:
    return torch.cat([x, x[-1:].expand(T - x.shape[0], -1)])


def demo_spread_cm(paths: Sequence[torch.Tensor]) -> float:
    """Denominator of eq. 20: the mean time-aligned RMSE (cm) between the demonstrations of one situation.

    Every pair is compared step by step, the shorter one holding its last point. Shapes: paths, at
    least two (T_n, d) tensors in metres.
    """
    if len(paths) < 2:
        raise ValueError(f"paths has {len(paths)} demonstration(s); eq. 20 needs at least two of the same situation")
    errs = []
    for i, a in enumerate(paths):
        for b in paths[i + 1:]:
            T = max(a.shape[0], b.shape[0])
            errs.append(rmse_cm(_hold_last(a, T), _hold_last(b, T)))
    return sum(errs) / len(errs)


def relative_rmse(x: torch.Tensor, ref: torch.Tensor, same_situation: Sequence[torch.Tensor]) -> float:
    """Eq. 20: RMSE(demo, reproduction) / mean RMSE between the demos of the same situation.

    ``x`` is the reproduction, compared step by step with the demonstration ``ref`` over the
    demo's length (x must be at least as long); ``same_situation`` are the demos of that situation
    (``ref`` among them), see :func:`demo_spread_cm`. Shapes: x (T', d), T' ≥ T; ref (T, d).
    """
    if x.shape[0] < ref.shape[0]:
        raise ValueError(f"x has {x.shape[0]} steps; expected at least the demo's {ref.shape[0]}")
    return rmse_cm(x[: ref.shape[0]], ref) / demo_spread_cm(same_situation)


def clearance_cm(x: torch.Tensor, centre: torch.Tensor, radius: float) -> float:
    """Smallest distance (cm) from a path to the edge of a round obstacle (negative: a collision).

    Shapes: x (T, d), centre (d,) in metres; radius in metres.
    """
    return 100 * (float((x - centre).norm(dim=-1).min()) - radius)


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
