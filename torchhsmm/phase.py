"""Relative-time encoding and Gaussian mixture regression on the phase φ (paper sec. 2.3, eq. 2-4).

After the HSMM is fitted on spatial data, each demonstration's Viterbi path cuts it into segments;
inside a segment the relative time φ runs from −1 (entering the state) to +1 (leaving it). Per
state and per frame we then fit the joint Gaussian of ``[φ, ξ⁽ʲ⁾]`` (eq. 2): the frames stay
block-diagonal among themselves while φ is correlated with every block. At run time each frame
block is conditioned on φ (eq. 3-4) before the frames are combined (eq. 5-8). For a model with
velocity blocks, ξ⁽ʲ⁾ is the frame's [position, velocity] (D = 2d) and the GMR gives both.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .gaussian import condition

__all__ = ["PhaseModel", "relative_time", "fit_phase", "run_durations", "path_phase", "gmr", "static_targets", "phase_schedule",
           "phase_schedule_numpy", "phase_schedule_batch_numpy"]


class PhaseModel(NamedTuple):
    """Per state and frame, the joint Gaussian of [φ, ξ⁽ʲ⁾] (eq. 2).

    loc (K, P, 1 + D) with φ first; cov (K, P, 1 + D, 1 + D); counts (K,) data points per state;
    D = the model's ``frame_dim`` (d, or 2d = [position, velocity]); durations (K,) the run length
    ℓ̄_k in steps over which φ went from −1 to 1 in the fit (:func:`fit_phase`), which the policy's
    φ schedule uses at run time (None in phase models built elsewhere: the HSMM's duration means).
    """

    loc: Tensor
    cov: Tensor
    counts: Tensor
    durations: Optional[Tensor] = None


def relative_time(path: Tensor) -> Tensor:
    """φ = linspace(−1, 1, ℓ) over every run of ℓ equal states (φ = 0 for a run of one step).

    Shapes: path (T,) int → φ (T,) in the default float dtype of ``torch.float64``.
    """
    if not isinstance(path, Tensor) or path.ndim != 1 or path.numel() == 0:
        raise ValueError(f"path must be a non-empty 1-D tensor of states; got shape {tuple(getattr(path, 'shape', ()))}")
    T = path.shape[0]
    change = torch.ones(T, dtype=torch.bool)
    change[1:] = path[1:] != path[:-1]
    starts = change.nonzero().flatten()
    lengths = torch.diff(torch.cat([starts, torch.tensor([T])]))
    run_start = starts.repeat_interleave(lengths)
    run_len = lengths.repeat_interleave(lengths).to(torch.float64)
    tau = torch.arange(T, dtype=torch.float64) - run_start
    return torch.where(run_len > 1, -1 + 2 * tau / (run_len - 1).clamp(min=1), torch.zeros_like(tau))


def fit_phase(model, ys: Sequence[Tensor], reg: float = 0.01, reg_phase: float = 0.05,
              reg_velocity: float = 0.05) -> PhaseModel:
    """Joint Gaussians of [φ, ξ⁽ʲ⁾] per state from the Viterbi segmentation of each demo.

    Args:
        model: a fitted :class:`~torchhsmm.sensorimotor.SensorimotorHSMM`.
        ys: the observation sequences it was fitted on, each (T_n, n).
        reg: σ added to the position variances (eq. 19); reg_phase: σ added to the φ variance;
        reg_velocity: σ_v added to the velocity variances of a model with velocity blocks (eq. 19).

    A state that no Viterbi path visits keeps its spatial Gaussian with φ uncorrelated
    (φ ~ uniform on [−1, 1]: mean 0, variance 1/3).

    Run lengths (``PhaseModel.durations``, the clock of the policy). A demo's last run is cut by
    the end of the recording (a hold at the end of a demo is not a short state, and lasts as long
    as the recording goes on): ℓ̄_k is the mean length of the complete runs of k, i.e. every run but
    each demo's last. Inside a complete run φ = linspace(−1, 1, ℓ); inside a demo's last run φ
    follows the run-time clock, ``−1 + 2τ/(ℓ̄_k − 1)`` held at 1 once τ passes ℓ̄_k − 1, so that a
    hold after the motion sits at φ = 1 (where the policy holds φ) instead of stretching the
    motion, and a motion cut by the recording does not reach 1. A state seen only in last runs
    (where demos end) gets the mean of their motion parts as ℓ̄_k: each such run without its final
    hold (the steps after the robot, in the first frame, came within ``HOLD_FRACTION`` of the
    run's range from its final position), so that φ reaches 1, and the policy holds the target,
    where the motion ends; a state never visited gets the HSMM's duration mean.
    """
    if not ys:
        raise ValueError("ys is empty; expected the observation sequences of the demonstrations")
    K, P, d = model.n_states, model.n_frames, getattr(model, "frame_dim", model.motor_dim)
    dtype = model.means.dtype
    motor, states = [], []
    paths = [model.viterbi(y).path for y in ys]
    # the motion part of each demo's last run: a final hold (the robot at rest until the
    # recording stops) says nothing about how long the state's motion lasts
    moving = [_motion_length(y[:, :model.motor_dim].to(dtype), path) for y, path in zip(ys, paths)]
    durations = run_durations(paths, model.dur_mean.detach().to(dtype), moving)
    phis = [path_phase(path, durations).to(dtype) for path in paths]
    for y, path in zip(ys, paths):
        motor.append(y[:, : P * d].to(dtype))
        states.append(path)
    phi, xi, z = torch.cat(phis), torch.cat(motor).view(-1, P, d), torch.cat(states)
    means, covs = model.frame_gaussians()
    loc = torch.zeros(K, P, 1 + d, dtype=dtype)
    cov = torch.zeros(K, P, 1 + d, 1 + d, dtype=dtype)
    counts = torch.zeros(K, dtype=dtype)
    sigma = [reg_phase] + [reg] * model.motor_dim + [reg_velocity] * (d - model.motor_dim)
    reg_diag = torch.tensor(sigma, dtype=dtype) ** 2
    for k in range(K):
        sel = z == k
        counts[k] = sel.sum()
        if sel.sum() < 2:
            loc[k, :, 0] = 0.0
            loc[k, :, 1:] = means[k]
            cov[k, :, 0, 0] = 1.0 / 3.0
            cov[k, :, 1:, 1:] = covs[k]
            continue
        data = torch.cat([phi[sel, None, None].expand(-1, P, 1), xi[sel]], -1)  # (n_k, P, 1 + d)
        mu = data.mean(0)
        diff = (data - mu).permute(1, 0, 2)  # (P, n_k, 1 + d)
        loc[k] = mu
        cov[k] = diff.transpose(-1, -2) @ diff / sel.sum() + torch.diag(reg_diag)
    return PhaseModel(loc, cov, counts, durations)


def _runs(path: Tensor):
    change = torch.ones(path.shape[0], dtype=torch.bool)
    change[1:] = path[1:] != path[:-1]
    starts = change.nonzero().flatten()
    lengths = torch.diff(torch.cat([starts, torch.tensor([path.shape[0]])]))
    return path[starts].tolist(), starts.tolist(), lengths.tolist()


HOLD_FRACTION = 0.05  # a final hold: within this fraction of the last run's range of its final position


def _motion_length(xi: Tensor, path: Tensor) -> int:
    """Steps of the path's last run before its final hold (:func:`fit_phase`). xi (T, d) positions."""
    _, starts, lengths = _runs(path)
    run = xi[starts[-1]:]
    dist = (run - run[-1]).norm(dim=-1)
    far = (dist > HOLD_FRACTION * dist.max()).nonzero().flatten()
    return lengths[-1] if far.numel() == 0 else min(lengths[-1], int(far[-1]) + 2)


def run_durations(paths: Sequence[Tensor], fallback: Tensor, last_lengths: Optional[Sequence[int]] = None) -> Tensor:
    """ℓ̄_k (K,): mean length of the complete Viterbi runs of each state (each path's last run is
    cut by the end of its recording and left out); a state seen only in last runs gets the mean of
    ``last_lengths`` (their motion parts; default their lengths), a state never visited
    ``fallback[k]`` (:func:`fit_phase`). Shapes: paths, each (T_n,); fallback (K,)."""
    K = fallback.shape[0]
    complete = [[] for _ in range(K)]
    cut = [[] for _ in range(K)]
    for n, path in enumerate(paths):
        states, _, lengths = _runs(path)
        if last_lengths is not None:
            lengths = lengths[:-1] + [int(last_lengths[n])]
        for i, (k, length) in enumerate(zip(states, lengths)):
            (complete if i + 1 < len(states) else cut)[k].append(float(length))
    out = fallback.clone()
    for k in range(K):
        values = complete[k] or cut[k]
        if values:
            out[k] = sum(values) / len(values)
    return out


def path_phase(path: Tensor, durations: Optional[Tensor] = None) -> Tensor:
    """φ along one Viterbi path, as :func:`fit_phase` fits it: linspace in complete runs; in the
    last (cut) run the run-time clock ``−1 + 2τ/(ℓ̄ − 1)`` of its state, held at 1 past ℓ̄ (a hold)
    and short of 1 when the recording stops earlier (a cut motion). ``durations`` (K,) ℓ̄ per state
    (``PhaseModel.durations``); None: :func:`relative_time` (the last run treated as complete).

    Shapes: path (T,) int → φ (T,) float64.
    """
    if durations is None:
        return relative_time(path)
    phi = relative_time(path)
    states, starts, lengths = _runs(path)
    k, start, length = states[-1], starts[-1], lengths[-1]
    ell = float(durations[k])
    if ell > 1:
        tau = torch.arange(length, dtype=torch.float64)
        phi[start:] = (-1 + 2 * tau / (ell - 1)).clamp(max=1.0)
    return phi


def gmr(phase: PhaseModel, states: Tensor, phi: Tensor):
    """Frame targets conditioned on the relative time (eq. 3-4), each frame block on its own.

    Shapes: states (H,) int, phi (H,) → loc (H, P, D), cov (H, P, D, D).
    """
    K = phase.loc.shape[0]
    if not isinstance(states, Tensor) or states.ndim != 1 or states.is_floating_point():
        raise ValueError(f"states must be a 1-D integer tensor; got {_describe(states)}")
    if not isinstance(phi, Tensor) or phi.shape != states.shape:
        raise ValueError(f"phi has shape {tuple(getattr(phi, 'shape', ()))}; expected {tuple(states.shape)} like states")
    if states.numel() and (int(states.min()) < 0 or int(states.max()) >= K):
        raise ValueError(f"states must lie in 0..{K - 1} for a PhaseModel of {K} states; "
                         f"got values in {int(states.min())}..{int(states.max())}")
    loc = phase.loc[states]  # (H, P, 1 + d)
    cov = phase.cov[states]
    value = phi.to(loc.dtype)[:, None, None].expand(-1, loc.shape[1], 1)
    out = condition(loc, cov, [0], value)
    return out.loc, out.cov


def static_targets(model, states: Tensor):
    """Frame targets of the discrete states, without φ (the variant Fig. 13 compares against).

    Shapes: states (H,) int → loc (H, P, D), cov (H, P, D, D).
    """
    means, covs = model.frame_gaussians()
    return means[states], covs[states]


def phase_schedule(states: Tensor, expected: Tensor, elapsed: Optional[int] = None) -> Tensor:
    """φ for a planned state sequence (sec. 2.3, at run time).

    With ``elapsed`` given, the first run continues the current segment: ``φ = −1 + 2τ/(ℓ−1)``
    with τ = elapsed, elapsed + 1, … and ℓ the state's expected duration. Every other run uses its
    planned length, except a run cut by the end of the horizon, which uses
    ``max(expected, planned so far)``. φ is clipped to [−1, 1]; a one-step segment gets φ = 0.

    Shapes: states (H,) int; expected (K,) expected durations in steps → φ (H,).
    """
    if not isinstance(states, Tensor) or states.ndim != 1 or states.numel() == 0 or states.is_floating_point():
        raise ValueError(f"states must be a non-empty 1-D integer tensor; got {_describe(states)}")
    if not isinstance(expected, Tensor) or expected.ndim != 1 or not expected.is_floating_point():
        raise ValueError(f"expected must be a 1-D float tensor of expected durations (K,); got {_describe(expected)}")
    if int(states.min()) < 0 or int(states.max()) >= expected.shape[0]:
        raise ValueError(f"states must lie in 0..{expected.shape[0] - 1} (expected has {expected.shape[0]} "
                         f"durations); got values in {int(states.min())}..{int(states.max())}")
    if elapsed is not None and (isinstance(elapsed, bool) or not isinstance(elapsed, numbers.Integral) or elapsed < 0):
        raise ValueError(f"elapsed must be None or an int >= 0; got {elapsed!r}")
    return torch.from_numpy(phase_schedule_numpy(states.cpu().numpy(), expected.detach().cpu().numpy(),
                                      None if elapsed is None else int(elapsed)))


def _describe(value) -> str:
    if isinstance(value, Tensor):
        return f"a {value.dtype} tensor of shape {tuple(value.shape)}"
    return type(value).__name__


def phase_schedule_numpy(states: np.ndarray, expected: np.ndarray, elapsed: Optional[int]) -> np.ndarray:
    """:func:`phase_schedule` on numpy arrays, unchecked (a dozen small array operations per
    replanning tick; the policy calls it). states (H,) int, expected (K,) float → φ (H,) of expected's dtype."""
    H = states.shape[0]
    change = np.empty(H, dtype=bool)
    change[0] = True
    np.not_equal(states[1:], states[:-1], out=change[1:])
    starts = np.flatnonzero(change)
    lengths = np.diff(starts, append=H)
    ell = lengths.astype(expected.dtype)
    exp_len = expected[states[starts]]
    ell[-1] = max(exp_len[-1], ell[-1])  # cut by the horizon
    offset = np.zeros_like(ell)
    if elapsed is not None:
        ell[0] = exp_len[0]
        offset[0] = elapsed
    tau = np.arange(H, dtype=expected.dtype) - np.repeat(starts, lengths).astype(expected.dtype) + np.repeat(offset, lengths)
    ell_t = np.repeat(ell, lengths)
    phi = np.where(ell_t > 1, -1 + 2 * tau / np.maximum(ell_t - 1, 1), 0).astype(expected.dtype, copy=False)
    return np.clip(phi, -1.0, 1.0, out=phi)


def phase_schedule_batch_numpy(states: np.ndarray, expected: np.ndarray, elapsed: np.ndarray) -> np.ndarray:
    """:func:`phase_schedule_numpy` for a batch of B plans at once (the batched policy's tick).

    states (B, H) int; expected (B, K) float, row i the clock of plan i's model; elapsed (B,)
    int, −1 where plan i starts a new run (``elapsed=None`` of the single call). Returns φ (B, H).
    Row i is ``phase_schedule_numpy(states[i], expected[i], elapsed[i] or None)`` bit for bit:
    the same elementwise operations, with each step's run start, length and clock gathered
    per step instead of per run.
    """
    B, H = states.shape
    dtype = expected.dtype
    change = np.empty((B, H), dtype=bool)
    change[:, 0] = True
    np.not_equal(states[:, 1:], states[:, :-1], out=change[:, 1:])
    steps = np.arange(H)
    start = np.maximum.accumulate(np.where(change, steps, 0), axis=1)  # (B, H): first step of each step's run
    after = np.empty((B, H), dtype=np.int64)  # one past the last step of each step's run
    after[:, -1] = H
    after[:, :-1] = np.where(change[:, 1:], steps[1:], H)
    after = np.minimum.accumulate(after[:, ::-1], axis=1)[:, ::-1]
    ell = (after - start).astype(dtype)
    exp_len = np.take_along_axis(expected, states, axis=1)  # (B, H): each step's state's clock
    last = start == start[:, -1:]
    ell = np.where(last, np.maximum(exp_len, ell), ell)  # the last run is cut by the horizon
    first = (start == 0) & (elapsed >= 0)[:, None]  # a continued run: its clock and elapsed steps
    ell = np.where(first, exp_len, ell)
    offset = np.where(first, elapsed[:, None], 0).astype(dtype)
    tau = steps.astype(dtype) - start.astype(dtype) + offset
    phi = np.where(ell > 1, -1 + 2 * tau / np.maximum(ell - 1, 1), 0).astype(dtype, copy=False)
    return np.clip(phi, -1.0, 1.0, out=phi)

