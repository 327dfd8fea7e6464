"""One evaluation harness for every experiment: reproduce a demonstration in its situation with
the receding-horizon policy, leave-one-out over demonstrations, and the paper's error measures.

Reproduction: the policy of :class:`torchhsmm.policy.ReplanningPolicy` plans at the demos' rate
(``dt``, 100 Hz in the paper) and its controller drives a point mass ``substeps`` times per plan
(500 Hz for dt = 0.01 s and 5 substeps), in the situation of the demonstration: its start, its
frames and its sensory reading (constant over the demo unless a stream is given).

Timing oracle (:func:`reproduce_oracle`): the same reproduction, but the state sequence and the
relative time φ over the horizon come from the Viterbi path of the reproduced demo under the
model (its own timing), instead of the filter and the predicted durations. Its RMSE is the
spatial part of the error; the gap to the normal RMSE is the timing the model gets wrong.
"""

from __future__ import annotations

import os
import signal
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Callable, Dict, Iterable, List, NamedTuple, Optional, Sequence, Tuple, Union

import torch

from torchhsmm.data import Demos
from torchhsmm.phase import PhaseModel, fit_phase, path_phase
from torchhsmm.policy import Plan, PointMass, ReplanningPolicy, Rollout, rollout
from torchhsmm.sensorimotor import SensorimotorHSMM
from torchhsmm.skill import default_max_duration as duration_bound  # Dmax from the data (one rule, the library's)

from ._common import fit_collecting_notes

__all__ = ["Fitted", "PendingFits", "Settings", "add_workers_option", "clearance_cm", "default_workers", "demo_spread_cm",
           "duration_bound", "end_pools", "fit_skill", "fit_skills", "leave_one_out", "path_error_cm", "relative_rmse",
           "reproduce", "reproduce_batch", "reproduce_oracle", "reproduce_oracle_batch", "rmse_cm", "stats",
           "submit_fits", "timing_path", "waiting_displacement_cm", "workers_of"]


@dataclass
class Settings:
    """Model, EM and policy settings of one data set (``select``, ``folds``, ``emission_weight``: see
    :meth:`HSMM.fit`; σ in metres and m/s, R in (m/s²)⁻² for 1 kg).

    ``emission_weight`` defaults to 1.0 (plain EM); :mod:`experiments.dressing` sets "auto", where
    ``experiments/stream_weights.py`` measured it (not a default for every task: with "auto" the
    S-shape options task chose the wrong option in 7 of 8 training reproductions).

    ``velocity`` fits the velocity HSMM (σ ``reg_velocity`` on the velocity block, also for its
    phase model); ``r_sweep``, ``substeps``, ``reproduce_train`` and ``loo`` are the extra knobs of
    :mod:`experiments.relative_time` (``r_sweep`` always holds ``control_weight``; None: every demo).
    """

    n_states: int
    max_duration: int
    restarts: int
    control_weight: float
    horizon: int
    reg_motor: float = 0.01
    reg_sensory: float = 0.0
    init: str = "bins"
    select: str = "likelihood"
    folds: Optional[int] = None
    emission_weight: object = 1.0
    velocity: bool = False
    reg_velocity: float = 0.05
    r_sweep: Tuple[float, ...] = ()
    substeps: int = 5
    reproduce_train: Optional[List[int]] = None
    loo: Optional[List[int]] = None

    def __post_init__(self):
        if self.r_sweep:
            self.r_sweep = tuple(sorted(set(self.r_sweep) | {self.control_weight}))


class Fitted(NamedTuple):
    """What :func:`fit_skill` returns: the HSMM, its relative-time model, EM's warnings (messages) and
    the :class:`~torchhsmm.em.FitResult` (restart chosen, held-out scores)."""

    model: SensorimotorHSMM
    phase: PhaseModel
    notes: List[str]
    fit_result: object


def fit_skill(demos: Demos, train: List[int], cfg: Settings, *, seed: Optional[int] = None,
              generator: Optional[torch.Generator] = None, sensory: bool = True) -> Fitted:
    """Fit the sensorimotor HSMM (eq. 19's σ from ``cfg``) and its relative-time model on ``train``.

    Only the demos of ``train`` reach :meth:`HSMM.fit`, so a held-out restart selection nested in
    a leave-one-out never sees the left-out demo. ``sensory=False`` drops the sensory block. EM's
    RuntimeWarnings come back as ``notes``: an experiment reports them and fails on them once its
    outputs are written. Randomness: a fresh generator from ``seed``, or ``generator`` (drawn from).
    """
    if (seed is None) == (generator is None):
        raise ValueError(f"fit_skill needs exactly one of seed and generator; got seed={seed!r}, "
                         f"generator={generator!r}")
    g = torch.Generator().manual_seed(seed) if generator is None else generator
    model = SensorimotorHSMM(cfg.n_states, demos.n_frames, demos.dim, demos.s.shape[-1] if sensory else 0,
                             cfg.max_duration, dtype=demos.x.dtype, velocity=cfg.velocity)
    observations = model.demo_observations(demos)  # once, not once per training demo
    ys = [observations[n] for n in train]
    reg = model.regularisation(cfg.reg_motor, cfg.reg_sensory, velocity=cfg.reg_velocity if cfg.velocity else None)
    result, notes = fit_collecting_notes(model, ys, reg=reg, n_restarts=cfg.restarts, init=cfg.init, generator=g,
                                         verbose=False,
                                         select=cfg.select if len(train) > 1 else "likelihood",  # one demo: nothing to hold out
                                         folds=min(cfg.folds, len(train)) if cfg.folds else None,
                                         emission_weight=cfg.emission_weight)
    phase = fit_phase(model, ys, reg=cfg.reg_motor, reg_velocity=cfg.reg_velocity)
    return Fitted(model, phase, notes, result)


def default_workers() -> int:
    """Worker processes for :func:`fit_skills`: the CPUs this process may use, at most 2.

    Measured on the 2-core machine of the README: 2 workers, one torch thread each, pay; a fit is
    one batched EM (restarts batched) that one thread keeps busy, so more processes than cores
    only share them.
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(2, cpus))


def add_workers_option(p) -> None:
    """``--workers N`` of an experiment's command line; :func:`workers_of` reads it."""
    def workers(text: str) -> int:
        value = int(text)
        if value < 1:
            raise ValueError(text)
        return value

    workers.__name__ = "an int >= 1"  # argparse's error: "invalid an int >= 1 value: '0'"
    p.add_argument("--workers", type=workers, default=None,
                   help=f"processes for the fits (default {default_workers()} here: the CPUs, at most 2; with --quick "
                        "1 = in this process); the numbers do not depend on it")


def workers_of(args) -> int:
    """The ``--workers`` of ``args``, by default :func:`default_workers`, or 1 for ``--quick``: a smoke
    run's few small fits take less time than the workers take to start (about 3 s each)."""
    if args.workers is not None:
        return args.workers
    return 1 if getattr(args, "quick", False) else default_workers()


# ---- fit_skills' pool: spawned once per process and number of workers, kept for the next call
_POOLS: Dict[int, ProcessPoolExecutor] = {}


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it ends the workers
    torch.set_num_threads(1)  # one core per worker


def _worker_fit(demos: Demos, train: List[int], cfg: "Settings", seed: int, sensory: bool):
    """One fit in a worker; warnings other than EM's notes are recorded for the parent to re-issue."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fitted = fit_skill(demos, train, cfg, seed=seed, sensory=sensory)
    return fitted, [(str(w.message), w.category, w.filename, w.lineno) for w in caught]


def _pool(workers: int) -> ProcessPoolExecutor:
    if workers not in _POOLS:
        # spawn, not fork: a forked copy of a process that has run torch's thread pools can hang
        _POOLS[workers] = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                              initializer=_worker_init)
    return _POOLS[workers]


def _end_workers(workers: int) -> None:
    """Stop a pool now: queued fits are cancelled and running workers terminated (no orphans)."""
    pool = _POOLS.pop(workers, None)
    if pool is None:
        return
    processes = list((getattr(pool, "_processes", None) or {}).values())  # before shutdown forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    terminate = getattr(pool, "terminate_workers", None)  # public from Python 3.14
    if terminate is not None:
        terminate()
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    for proc in processes:
        proc.join(5)


def end_pools() -> None:
    """Terminate the workers of every pool of this process, dropping their queued fits (for an
    experiment that fails or is interrupted with fits still submitted: see :func:`submit_fits`)."""
    for workers in list(_POOLS):
        _end_workers(workers)


class PendingFits:
    """Fits handed to the pool by :func:`submit_fits`: :meth:`result` waits for them (or, with one
    worker, computes them in this process); :meth:`cancel` drops them and ends the workers."""

    def __init__(self, demos: Demos, jobs: list, workers: int):
        self._demos, self._jobs, self._workers = demos, jobs, workers
        self._futures: Dict[object, int] = {}
        if workers > 1 and len(jobs) > 1:
            # longest first (EM's cost grows with the training frames); ties keep the given order
            order = sorted(range(len(jobs)), key=lambda i: -sum(int(demos.lengths[m]) for m in jobs[i][0]))
            try:
                pool = _pool(workers)
                self._futures = {pool.submit(_worker_fit, demos, *jobs[i]): i for i in order}
            except BaseException:
                _end_workers(workers)
                raise

    def result(self, progress: Optional[Callable[[], None]] = None) -> List[Fitted]:
        """The fits in the order of the training sets (``progress()`` after each)."""
        n = len(self._jobs)
        if not self._futures:
            out = []
            for train, cfg, seed, sensory in self._jobs:
                out.append(fit_skill(self._demos, train, cfg, seed=seed, sensory=sensory))
                if progress is not None:
                    progress()
            return out
        results: List[Optional[Fitted]] = [None] * n
        try:
            pending = set(self._futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = self._futures[fut]
                    try:
                        fitted, caught = fut.result()
                    except Exception as e:
                        e.add_note(f"(in fit_skills: fit {i} of {n}, train={self._jobs[i][0]}, "
                                   f"sensory={self._jobs[i][3]}, computed in a worker process)")
                        raise
                    for message, category, filename, lineno in caught:
                        warnings.warn_explicit(message, category, filename, lineno)
                    results[i] = fitted
                    if progress is not None:
                        progress()
        except BaseException:
            self.cancel()
            raise
        return results

    def cancel(self) -> None:
        """Drop these fits: the pool's queued fits are cancelled and its workers terminated."""
        if self._futures:
            _end_workers(self._workers)


def submit_fits(demos: Demos, trains: Sequence[Sequence[int]], cfg: Union["Settings", Sequence["Settings"]], *,
                seed: int, sensory: Union[bool, Sequence[bool]] = True, workers: Optional[int] = None) -> PendingFits:
    """:func:`fit_skills` without waiting: the fits start in the pool now (FIFO after fits submitted
    earlier), so the caller can reproduce with earlier fits meanwhile; ``.result()`` returns them.
    If the caller fails before that, it must ``.cancel()`` them or call :func:`end_pools` (else the
    process, at its exit, waits for the workers to finish them)."""
    n = len(trains)
    cfgs = list(cfg) if isinstance(cfg, (list, tuple)) else [cfg] * n
    flags = list(sensory) if isinstance(sensory, (list, tuple)) else [sensory] * n
    if len(cfgs) != n or len(flags) != n:
        raise ValueError(f"cfg and sensory must be one value or one per training set ({n}); got {len(cfgs)} "
                         f"settings and {len(flags)} sensory flags")
    workers = default_workers() if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1 (1: fit in this process); got {workers!r}")
    return PendingFits(demos, [(list(t), c, seed, bool(s)) for t, c, s in zip(trains, cfgs, flags)], workers)


def fit_skills(demos: Demos, trains: Sequence[Sequence[int]], cfg: Union["Settings", Sequence["Settings"]], *,
               seed: int, sensory: Union[bool, Sequence[bool]] = True, workers: Optional[int] = None,
               progress: Optional[Callable[[], None]] = None) -> List[Fitted]:
    """:func:`fit_skill` of every training set of ``trains``, in a pool of ``workers`` processes.

    ``cfg`` and ``sensory`` are one value for all fits or one per training set. Every fit draws
    from its own generator seeded with ``seed``, so the results are those of the serial loop
    ``[fit_skill(demos, t, c, seed=seed, sensory=s) ...]`` bit for bit, in the order of ``trains``,
    whatever the order the workers finish in. ``workers``: None is :func:`default_workers`; 1 fits
    in this process (no pool). Workers are spawned (about 3 s each to import torch), run one torch
    thread each and are kept for the next call of this process; the larger fits are handed out
    first, so that no worker idles at the end on a long one. :func:`submit_fits` starts them
    without waiting.

    A fit that raises in a worker raises here, the same exception type and message, with a note
    naming the fit; Ctrl-C (or any error) cancels the queued fits and terminates the workers.
    EM's RuntimeWarnings come back in each :class:`Fitted`'s ``notes`` as with :func:`fit_skill`;
    other warnings of a worker are re-issued here. ``progress()`` is called after each fit.
    """
    return submit_fits(demos, trains, cfg, seed=seed, sensory=sensory, workers=workers).result(progress)


def _policy_settings(cfg: Optional[Settings], horizon: Optional[int], control_weight: Optional[float], who: str):
    if cfg is not None:
        horizon = cfg.horizon if horizon is None else horizon
        control_weight = cfg.control_weight if control_weight is None else control_weight
    if horizon is None or control_weight is None:
        raise ValueError(f"{who} needs horizon and control_weight, or cfg: a Settings holding them")
    return horizon, control_weight


def _roll(policy: ReplanningPolicy, demos: Demos, n: int, n_ticks: Optional[int], substeps: int,
          sensory: Optional[Callable[[float], Optional[torch.Tensor]]]) -> Tuple[Rollout, torch.Tensor]:
    """The policy on a point mass in the situation of demo ``n`` (its start, frames and reading)."""
    demo = demos.demo(n)
    plant = PointMass(demo.x[0], dt=demos.dt / substeps)
    s0 = demo.s[0] if policy.model.sensory_dim else None
    ticks = demo.x.shape[0] if n_ticks is None else n_ticks

    def frames(t):
        if not demos.moving_frames:
            return demo.A, demo.b
        i = min(round(t / demos.dt), len(demo.A) - 1)  # moving frames: the demo's, held after its end
        return demo.A[i], demo.b[i]

    sensory = sensory or (lambda t: s0)
    out = rollout(policy, plant, ticks, sensory, frames, substeps=substeps)
    return out, out.x[::substeps]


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
    horizon, control_weight = _policy_settings(cfg, horizon, control_weight, "reproduce")
    policy = ReplanningPolicy(model, phase, dt=demos.dt, horizon=horizon, mode=mode,
                              control_weight=control_weight, observe=observe)
    return _roll(policy, demos, n, n_ticks, substeps, sensory)


def _fits_for(fits, ns: Sequence[int], who: str) -> List[tuple]:
    """One (model, phase) pair for every demo of ``ns``: ``fits`` is one pair, or one per demo."""
    if isinstance(fits, tuple) and len(fits) == 2 and not isinstance(fits[0], tuple):
        return [fits] * len(ns)
    fits = list(fits)
    if len(fits) != len(ns):
        raise ValueError(f"{who}: fits has {len(fits)} (model, phase) pairs; expected one, or one per demo of ns "
                         f"({len(ns)})")
    return [tuple(f) for f in fits]


def _roll_batch(policy: ReplanningPolicy, demos: Demos, ns: Sequence[int], n_ticks, substeps: int
                ) -> List[Tuple[Rollout, torch.Tensor]]:
    """:func:`_roll` for the situations of every demo of ``ns`` in one batched rollout (each element
    its own length: the demo's, ``n_ticks`` if an int, ``n_ticks[i]`` if a list)."""
    members = [demos.demo(n) for n in ns]
    plant = PointMass(torch.stack([demo.x[0] for demo in members]), dt=demos.dt / substeps)
    s0 = torch.stack([demo.s[0] for demo in members]) if policy.model.sensory_dim else None
    if isinstance(n_ticks, (list, tuple)):
        if len(n_ticks) != len(ns):
            raise ValueError(f"n_ticks has {len(n_ticks)} lengths; expected one per demo of ns ({len(ns)})")
        lengths = list(n_ticks)
    else:
        lengths = [demo.x.shape[0] if n_ticks is None else n_ticks for demo in members]
    if not demos.moving_frames:
        A, b = torch.stack([demo.A for demo in members]), torch.stack([demo.b for demo in members])

        def frames(t):
            return A, b
    else:  # each demo's frames, held after its end (padding with the last frame = the clamp of _roll)
        T = max(len(demo.A) for demo in members)
        A = torch.stack([torch.cat([demo.A, demo.A[-1:].expand(T - len(demo.A), *demo.A.shape[1:])]) for demo in members])
        b = torch.stack([torch.cat([demo.b, demo.b[-1:].expand(T - len(demo.b), *demo.b.shape[1:])]) for demo in members])

        def frames(t):
            i = min(round(t / demos.dt), T - 1)
            return A[:, i], b[:, i]

    outs = rollout(policy, plant, lengths, lambda t: s0, frames, substeps=substeps)
    return [(out, out.x[::substeps]) for out in outs]


def reproduce_batch(fits, demos: Demos, ns: Sequence[int], *, mode: str, observe: str, cfg: Optional[Settings] = None,
                    horizon: Optional[int] = None, control_weight: Optional[float] = None,
                    n_ticks=None, substeps: int = 5) -> List[Tuple[Rollout, torch.Tensor]]:
    """:func:`reproduce` of every demo of ``ns`` in one batched rollout (issue 17 §1).

    ``fits``: one (model, phase) pair for all (e.g. the training-set reproductions), or one pair
    per demo of ``ns`` (e.g. the leave-one-out folds, each demo reproduced by the model fitted
    without it: :meth:`ReplanningPolicy.stack`). Each demo runs for its own length (``n_ticks``:
    None, one int for all, or one per demo) in its own situation (start, frames, first reading
    held). Returns, per demo of
    ``ns``, what :func:`reproduce` returns for it (the same numbers to rounding, ~1e-15).
    """
    horizon, control_weight = _policy_settings(cfg, horizon, control_weight, "reproduce_batch")
    pairs = _fits_for(fits, ns, "reproduce_batch")
    kwargs = dict(dt=demos.dt, horizon=horizon, mode=mode, control_weight=control_weight, observe=observe)
    if all(p is pairs[0] or (p[0] is pairs[0][0] and p[1] is pairs[0][1]) for p in pairs):
        policy = ReplanningPolicy(*pairs[0], **kwargs)
    else:
        policy = ReplanningPolicy.stack([ReplanningPolicy(m, ph, **kwargs) for m, ph in pairs])
    return _roll_batch(policy, demos, ns, n_ticks, substeps)


def timing_path(model, demos: Demos, n: int) -> torch.Tensor:
    """The Viterbi state path (T_n,) of demo ``n`` alone under ``model`` (its own observations, eq. 1).

    For a leave-one-out score, pass the fold's model: the left-out demo's path under a model that
    never saw it.
    """
    demo = demos.demo(n)
    y = model.observations(demo.x, demo.s if model.sensory_dim else None, demo.A, demo.b, dt=demos.dt)
    return model.viterbi(y).path


class _TimingOraclePolicy(ReplanningPolicy):
    """:class:`ReplanningPolicy` whose steps 1-2 follow a given state path instead of the filter.

    At tick i the plan covers steps i+1 … i+H (as the prediction does): the states of ``path`` and
    φ = :func:`~torchhsmm.phase.path_phase` of it (what :func:`~torchhsmm.phase.fit_phase`
    fitted φ on: linspace in complete runs, the phase model's clock in the last one), both held at the path's last step once it ends. Steps 3-4 (targets, gains) are
    the policy's own (:meth:`ReplanningPolicy.plan_from`).
    """

    def __init__(self, model, phase, path: torch.Tensor, **kwargs):
        super().__init__(model, phase, mode="time-only", observe="sensorimotor", **kwargs)
        K = model.n_states
        if not isinstance(path, torch.Tensor) or path.ndim != 1 or path.numel() == 0 or path.is_floating_point():
            raise ValueError(f"path must be a non-empty 1-D integer tensor of states; got "
                             f"{getattr(path, 'dtype', type(path).__name__)} of shape {tuple(getattr(path, 'shape', ()))}")
        if int(path.min()) < 0 or int(path.max()) >= K:
            raise ValueError(f"path must hold states in 0..{K - 1}; got values in {int(path.min())}..{int(path.max())}")
        self._path = path.long()
        self._phi = path_phase(self._path, None if phase is None else phase.durations).to(self.dtype)
        self._onehot = torch.nn.functional.one_hot(self._path, K).to(self.dtype)

    def reset(self) -> None:
        super().reset()
        self._tick = 0

    @torch.inference_mode()
    def replan(self, x, v, s, A, b, validate: bool = True) -> Plan:
        if isinstance(x, torch.Tensor) and x.dim() == 2:
            return self._replan_paths(x, v, s, A, b, validate)
        if validate:
            self._check(x, v, s, A, b)
        i, T = self._tick, self._path.shape[0]
        self._tick += 1
        steps = torch.arange(i + 1, i + 1 + self.horizon).clamp(max=T - 1)
        self.current = int(self._path[min(i, T - 1)])
        return self.plan_from(self._path[steps], self._phi[steps], A.to(self.dtype), b.to(self.dtype),
                              filtered=self._onehot[min(i, T - 1)], probs=self._onehot[steps])


    def _replan_paths(self, x, v, s, A, b, validate: bool) -> Plan:
        """:meth:`replan` for a batch: element i follows its own path (of the stacked policy i,
        :meth:`ReplanningPolicy.stack`; the one path for all otherwise), held at its last step."""
        if validate:
            self._check(x, v, s, A, b)
        B = x.shape[0]
        self._batch_size = B
        paths = self._paths_for(B)
        i = self._tick
        self._tick += 1
        last = paths["last"]  # (B,) T_i − 1
        steps = torch.minimum(torch.arange(i + 1, i + 1 + self.horizon).unsqueeze(0), last.unsqueeze(-1))  # (B, H)
        now = torch.clamp(last, max=i)  # min(i, T_i − 1)
        rows, row = paths["rows"], paths["rows"][:, 0]
        self.current = paths["path"][row, now]
        return self.plan_from(paths["path"][rows, steps], paths["phi"][rows, steps], A.to(self.dtype),
                              b.to(self.dtype), filtered=paths["onehot"][row, now], probs=paths["onehot"][rows, steps])

    def _paths_for(self, B: int) -> dict:
        """The members' paths, φ and one-hot rows padded with their last step to one (B, T_max) table."""
        members = self._members if self._members is not None else [self] * B
        key = (B, tuple(map(id, members)))  # a stacked copy must not reuse the tables of the policy it copied
        cached = getattr(self, "_path_tables", None)
        if cached is not None and cached["key"] == key:
            return cached

        def pad(t, T):
            return torch.cat([t, t[-1:].expand(T - t.shape[0], *t.shape[1:])])

        T = max(m._path.shape[0] for m in members)
        self._path_tables = {
            "path": torch.stack([pad(m._path, T) for m in members]),
            "phi": torch.stack([pad(m._phi, T) for m in members]),
            "onehot": torch.stack([pad(m._onehot, T) for m in members]),
            "last": torch.tensor([m._path.shape[0] - 1 for m in members]),
            "rows": torch.arange(B).unsqueeze(-1), "key": key,
        }
        return self._path_tables


def reproduce_oracle_batch(fits, demos: Demos, ns: Sequence[int], *, paths: Optional[Sequence[torch.Tensor]] = None,
                           cfg: Optional[Settings] = None, horizon: Optional[int] = None,
                           control_weight: Optional[float] = None, n_ticks: Optional[int] = None, substeps: int = 5
                           ) -> List[Tuple[Rollout, torch.Tensor]]:
    """:func:`reproduce_oracle` of every demo of ``ns`` in one batched rollout.

    ``fits``: one (model, phase) pair, or one per demo of ``ns`` (the fold models); ``paths``:
    one state path per demo (default :func:`timing_path` of demo n under its model). Returns,
    per demo, what :func:`reproduce_oracle` returns for it (the same numbers to rounding).
    """
    horizon, control_weight = _policy_settings(cfg, horizon, control_weight, "reproduce_oracle_batch")
    pairs = _fits_for(fits, ns, "reproduce_oracle_batch")
    if paths is None:
        paths = [timing_path(m, demos, n) for (m, _), n in zip(pairs, ns)]
    elif len(paths) != len(ns):
        raise ValueError(f"reproduce_oracle_batch: paths has {len(paths)} paths; expected one per demo of ns ({len(ns)})")
    policy = _TimingOraclePolicy.stack([_TimingOraclePolicy(m, ph, path, dt=demos.dt, horizon=horizon,
                                                            control_weight=control_weight)
                                        for (m, ph), path in zip(pairs, paths)])
    return _roll_batch(policy, demos, ns, n_ticks, substeps)


def reproduce_oracle(model, phase, demos: Demos, n: int, *, path: Optional[torch.Tensor] = None,
                     cfg: Optional[Settings] = None, horizon: Optional[int] = None,
                     control_weight: Optional[float] = None, n_ticks: Optional[int] = None, substeps: int = 5
                     ) -> Tuple[Rollout, torch.Tensor]:
    """The timing-oracle reproduction of demo ``n``: :func:`reproduce` with the demo's own timing.

    The planned states and φ come from ``path`` (default :func:`timing_path`: the demo's Viterbi
    path under ``model``), not from the filter and the predicted durations; targets, gains,
    plant and situation are those of :func:`reproduce`. Only demo ``n`` is used (its situation
    and its path). Scored by :func:`rmse_cm` against the demo, it is the error left when the
    timing is right. Returns the rollout and the positions at the planning steps, (n_ticks, d).
    """
    horizon, control_weight = _policy_settings(cfg, horizon, control_weight, "reproduce_oracle")
    path = timing_path(model, demos, n) if path is None else path
    policy = _TimingOraclePolicy(model, phase, path, dt=demos.dt, horizon=horizon, control_weight=control_weight)
    return _roll(policy, demos, n, n_ticks, substeps, None)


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
