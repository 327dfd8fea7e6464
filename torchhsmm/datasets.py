"""Demonstration data for the dressing experiment: container, synthetic task, pbdlib recordings, .npz files.

Every source returns the same container, :class:`Demos`: N demonstrations padded to a common length
``Tmax`` with their frames (task parameters) and sensory data (the layout of the paper's eq. 1):

==========  ==================  =====================================================================
field       shape               meaning
==========  ==================  =====================================================================
``x``       (N, Tmax, d)        robot end-effector position in world coordinates (floating)
``s``       (N, Tmax, ds)       sensory data, e.g. the person's hand position in world coordinates
``lengths`` (N,) int64          number of valid steps of each demo, 1 <= lengths[n] <= Tmax
``A``       (N, P, d, d)        frame orientations, local to world (``x = A ξ + b``), constant per demo
``b``       (N, P, d)           frame origins in world coordinates, constant per demo
``labels``  list of N str|None  the option each demo shows (e.g. "dressing" / "waiting"); not used
                                for learning (the paper does not tell the robot), only for evaluation
``dt``      float               seconds per step
==========  ==================  =====================================================================

Padding: every source in this module pads ``x`` and ``s`` beyond ``lengths[n]`` with the demo's
last valid row (edge padding), so that padded steps add no jumps; consumers must still use
``lengths`` and never read padded steps as data. :func:`validate_demos` does not look at the
padding values except to require them finite.

The ``.npz`` demonstration format (``--demos FILE.npz``)
--------------------------------------------------------
A numpy ``.npz`` archive (``numpy.savez`` / ``numpy.savez_compressed``; no pickled objects), as
written by :func:`save_demos_npz` and read by :func:`load_demos_npz`, with these arrays:

* ``x`` -- (N, Tmax, d) real: end-effector positions in world coordinates, padded beyond each length
  (any values; edge padding recommended).
* ``s`` -- (N, Tmax, ds) real: sensory data per step (ds may be 0 for motor-only demos).
* ``lengths`` -- (N,) integer: valid steps per demo, each in 1..Tmax.
* ``A`` -- (N, P, d, d) real: invertible frame matrices, local to world (``x = A ξ + b``).
* ``b`` -- (N, P, d) real: frame origins in world coordinates.
* ``labels`` (optional) -- (N,) strings (numpy unicode array, e.g. ``np.array(["dressing", ...])``).
* ``dt`` (optional) -- scalar (shape ()) positive: seconds per step; 0.01 s (the paper's 100 Hz)
  when absent.

Other array names are rejected (a typo such as ``lenghts`` would otherwise go unnoticed). Every
array is checked on load and an error names the file, the array, the shape that came and the one
expected, e.g. ``FILE.npz: array 'A' has shape (4, 2, 3); expected (N, P, d, d) with N = 4, d = 2``.
Example (numpy only)::

    np.savez("demos.npz", x=x, s=s, lengths=lengths, A=A, b=b,
             labels=np.array(["dressing", "waiting"]), dt=np.float64(0.01))

The pbdlib recordings
---------------------
:func:`load_pbdlib_test_wait` and :func:`load_pbdlib_tp_hmm_reg` read the demonstrations recorded
with the GUI of pbdlib-python (the reference library of the paper; not shipped with this package).
The folder that contains ``HMR/`` and ``TPGMM/`` is taken from the ``root`` argument, else from the
environment variable ``TORCHHSMM_PBDLIB_DATA``, else from ``shared/data/pbdlib`` next to the
repository checkout. :func:`pbdlib_data_dir` tells whether it is available.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch

__all__ = [
    "DEFAULT_DT",
    "DRESSING_PHASES",
    "PBDLIB_ENV_VAR",
    "Demo",
    "Demos",
    "DressingTask",
    "PbdlibTPDemos",
    "SyntheticDressing",
    "dressing_ground_truth",
    "load_demos_npz",
    "load_pbdlib_test_wait",
    "load_pbdlib_tp_hmm_reg",
    "pbdlib_data_dir",
    "save_demos_npz",
    "stack_demos",
    "synthetic_dressing",
    "validate_demos",
]

DEFAULT_DT = 0.01
"""Seconds per step when nothing says otherwise: the paper's 100 Hz planning rate (sec. 3)."""

PBDLIB_ENV_VAR = "TORCHHSMM_PBDLIB_DATA"
"""Environment variable pointing to the pbdlib data folder (the one that contains HMR/ and TPGMM/)."""

DRESSING_PHASES = ("rest", "reach", "dwell", "arm", "hold", "wait")
"""Names of the phase codes 0..5 in :attr:`SyntheticDressing.phase` (-1 marks padding)."""


# --------------------------------------------------------------------------------------------
# container


class Demo(NamedTuple):
    """One unpadded demonstration, as returned by :meth:`Demos.demo`.

    Shapes:
        x: (T, d); s: (T, ds); A: (P, d, d); b: (P, d).
    """

    x: torch.Tensor
    s: torch.Tensor
    A: torch.Tensor
    b: torch.Tensor
    label: str | None
    dt: float


class Demos(NamedTuple):
    """A batch of padded demonstrations with constant frames (see the module docstring).

    Frames map local to world coordinates, ``x = A_j ξ_j + b_j`` (paper eq. 5); ``x`` and ``s``
    are padded beyond ``lengths`` with each demo's last valid row.

    Shapes:
        x: (N, Tmax, d); s: (N, Tmax, ds); lengths: (N,) int64; A: (N, P, d, d); b: (N, P, d);
        labels: N strings or None; dt: scalar.
    """

    x: torch.Tensor
    s: torch.Tensor
    lengths: torch.Tensor
    A: torch.Tensor
    b: torch.Tensor
    labels: list[str] | None = None
    dt: float = DEFAULT_DT

    @property
    def n_demos(self) -> int:
        return self.x.shape[0]

    @property
    def dim(self) -> int:
        return self.x.shape[-1]

    @property
    def n_frames(self) -> int:
        return self.A.shape[1]

    def demo(self, n: int) -> Demo:
        """The unpadded tensors of demo ``n`` (negative indices count from the end).

        Shapes:
            returns x: (T_n, d), s: (T_n, ds), A: (P, d, d), b: (P, d) with T_n = lengths[n].
        """
        if isinstance(n, bool) or not isinstance(n, numbers.Integral):
            raise TypeError(f"n is {type(n).__name__}; expected an int")
        N = self.n_demos
        if not -N <= n < N:
            raise IndexError(f"n = {n} is out of range for {N} demos")
        n = int(n) % N
        T = int(self.lengths[n])
        label = None if self.labels is None else self.labels[n]
        return Demo(self.x[n, :T], self.s[n, :T], self.A[n], self.b[n], label, float(self.dt))


def _is_positive_real(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, numbers.Real) and math.isfinite(value) and value > 0


def _shape(t) -> str:
    return str(tuple(t.shape))


def _check_demo_fields(x, s, lengths, A, b, labels, dt, name: Callable[[str], str]) -> None:
    """Shared checks of :func:`validate_demos` and :func:`load_demos_npz`; ``name(field)`` words errors."""
    for field, value in (("x", x), ("s", s), ("lengths", lengths), ("A", A), ("b", b)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name(field)} is {type(value).__name__}; expected a torch.Tensor")
    if not x.dtype.is_floating_point:
        raise TypeError(f"{name('x')} has dtype {x.dtype}; expected a floating dtype")
    if x.dim() != 3 or min(x.shape) < 1:
        raise ValueError(f"{name('x')} has shape {_shape(x)}; expected (N, Tmax, d) with N, Tmax, d >= 1")
    N, Tmax, d = x.shape
    for field, value in (("s", s), ("A", A), ("b", b)):
        if value.dtype != x.dtype:
            raise TypeError(f"{name(field)} has dtype {value.dtype}; expected {x.dtype} like {name('x')}")
    if s.dim() != 3 or s.shape[:2] != (N, Tmax):
        raise ValueError(f"{name('s')} has shape {_shape(s)}; expected (N, Tmax, ds) with N = {N}, Tmax = {Tmax}")
    if lengths.dtype != torch.int64:
        raise TypeError(f"{name('lengths')} has dtype {lengths.dtype}; expected torch.int64")
    if lengths.shape != (N,):
        raise ValueError(f"{name('lengths')} has shape {_shape(lengths)}; expected (N,) with N = {N}")
    bad = ((lengths < 1) | (lengths > Tmax)).nonzero()
    if len(bad):
        n = int(bad[0, 0])
        raise ValueError(f"{name('lengths')} entry [{n}] = {int(lengths[n])} is outside 1..Tmax = {Tmax}")
    if A.dim() != 4 or A.shape[0] != N or A.shape[1] < 1 or A.shape[2:] != (d, d):
        raise ValueError(f"{name('A')} has shape {_shape(A)}; expected (N, P, d, d) with N = {N}, d = {d}")
    P = A.shape[1]
    if b.shape != (N, P, d):
        raise ValueError(f"{name('b')} has shape {_shape(b)}; expected (N, P, d) with N = {N}, P = {P}, d = {d}")
    for field, value in (("x", x), ("s", s), ("A", A), ("b", b)):
        bad = (~torch.isfinite(value)).nonzero()
        if len(bad):
            raise ValueError(f"{name(field)} contains NaN or inf (first at index {tuple(bad[0].tolist())})")
    # singular when the smallest singular value is below the rank tolerance of numpy/torch matrix_rank
    sv = torch.linalg.svdvals(A)
    tol = sv[..., :1] * d * torch.finfo(A.dtype).eps
    bad = (sv[..., -1:] <= tol).squeeze(-1).nonzero()
    if len(bad):
        n, j = bad[0].tolist()
        raise ValueError(
            f"{name('A')} entry [{n}, {j}] is singular (singular values {sv[n, j].tolist()}); "
            "frames map local to world, x = A ξ + b, and must be invertible"
        )
    if labels is not None:
        if not isinstance(labels, (list, tuple)):
            raise TypeError(f"{name('labels')} is {type(labels).__name__}; expected a list of N = {N} str or None")
        if len(labels) != N:
            raise ValueError(f"{name('labels')} has {len(labels)} entries; expected N = {N}")
        for n, label in enumerate(labels):
            if not isinstance(label, str):
                raise TypeError(f"{name('labels')} entry [{n}] is {type(label).__name__}; expected str")
    if not _is_positive_real(dt):
        raise ValueError(f"{name('dt')} = {dt!r}; expected a positive finite number (seconds per step)")


def validate_demos(demos: Demos) -> Demos:
    """Check a :class:`Demos` and return it unchanged.

    Raises ValueError naming the field for shape mismatches, lengths outside 1..Tmax, NaN/inf in
    ``x``, ``s``, ``A``, ``b``, singular frame matrices (``x = A ξ + b``, eq. 5, needs A invertible),
    a wrong number of labels or a non-positive ``dt``; TypeError for wrong types or dtypes
    (``x``, ``s``, ``A``, ``b`` share one floating dtype; ``lengths`` is int64).

    Shapes:
        demos.x: (N, Tmax, d); s: (N, Tmax, ds); lengths: (N,); A: (N, P, d, d); b: (N, P, d).
    """
    if not isinstance(demos, Demos):
        raise TypeError(f"demos is {type(demos).__name__}; expected torchhsmm.datasets.Demos")
    _check_demo_fields(*demos, name=lambda field: f"demos.{field}")
    return demos


def _pad_last(seqs: Sequence[torch.Tensor], Tmax: int) -> torch.Tensor:
    """Stack (T_n, k) tensors into (N, Tmax, k), repeating each one's last row."""
    rows = [torch.cat([q, q[-1:].expand(Tmax - len(q), q.shape[1])]) for q in seqs]
    return torch.stack(rows)


def stack_demos(
    x: Sequence[torch.Tensor],
    s: Sequence[torch.Tensor],
    A: torch.Tensor,
    b: torch.Tensor,
    *,
    labels: Sequence[str] | None = None,
    dt: float = DEFAULT_DT,
) -> Demos:
    """Pad ragged demonstrations into a validated :class:`Demos` (edge padding with the last row).

    Shapes:
        x: N tensors (T_n, d); s: N tensors (T_n, ds); A: (N, P, d, d); b: (N, P, d).
        Returns Demos with x: (N, max T_n, d), s: (N, max T_n, ds), lengths: (N,).
    """
    if isinstance(x, torch.Tensor) or isinstance(s, torch.Tensor):
        raise TypeError("x and s must be sequences of (T_n, ·) tensors, one per demo; for padded tensors build Demos")
    if len(x) == 0:
        raise ValueError("x is empty; expected at least one demo")
    if len(s) != len(x):
        raise ValueError(f"s has {len(s)} demos; expected {len(x)} like x")
    for n, (xn, sn) in enumerate(zip(x, s)):
        if not isinstance(xn, torch.Tensor) or not isinstance(sn, torch.Tensor):
            raise TypeError(f"x[{n}] and s[{n}] must be torch.Tensors")
        if xn.dim() != 2 or xn.shape[0] < 1 or xn.shape[1] != x[0].shape[-1]:
            raise ValueError(f"x[{n}] has shape {_shape(xn)}; expected (T, {x[0].shape[-1]}) with T >= 1 like x[0]")
        if sn.dim() != 2 or sn.shape[0] != xn.shape[0] or sn.shape[1] != s[0].shape[-1]:
            raise ValueError(
                f"s[{n}] has shape {_shape(sn)}; expected ({xn.shape[0]}, {s[0].shape[-1]}) like x[{n}], s[0]"
            )
    lengths = torch.tensor([len(xn) for xn in x], dtype=torch.int64)
    Tmax = int(lengths.max())
    demos = Demos(_pad_last(x, Tmax), _pad_last(s, Tmax), lengths, A, b, None if labels is None else list(labels), dt)
    return validate_demos(demos)


# --------------------------------------------------------------------------------------------
# synthetic dressing task (sec. 4.1, Fig. 7)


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


# --------------------------------------------------------------------------------------------
# pbdlib recordings


def _repository_pbdlib_dir() -> Path:
    # the shared data folder sits next to the checkout: <repo>/../shared/data/pbdlib
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pbdlib"


def _pbdlib_candidates(root) -> list[tuple[Path, str]]:
    if root is not None:
        return [(Path(root), "the root argument")]
    env = os.environ.get(PBDLIB_ENV_VAR)
    if env:
        return [(Path(env), f"${PBDLIB_ENV_VAR}")]
    return [(_repository_pbdlib_dir(), "the default next to the repository")]


def _is_pbdlib_dir(path: Path) -> bool:
    return path.is_dir() and ((path / "HMR").is_dir() or (path / "TPGMM").is_dir())


def pbdlib_data_dir(root: str | os.PathLike | None = None) -> Path | None:
    """The pbdlib data folder (containing ``HMR/`` and/or ``TPGMM/``), or None when absent.

    Looks at ``root`` if given, else at ``$TORCHHSMM_PBDLIB_DATA`` if set (and only there: a
    wrong setting is not silently replaced by another copy), else at ``shared/data/pbdlib``
    next to the repository checkout.
    """
    path, _ = _pbdlib_candidates(root)[0]
    return path.resolve() if _is_pbdlib_dir(path) else None


def _require_pbdlib_dir(root) -> Path:
    path, source = _pbdlib_candidates(root)[0]
    if not _is_pbdlib_dir(path):
        raise FileNotFoundError(
            f"pbdlib demonstration data not found: looked in {path} ({source}) for a folder containing "
            f"HMR/ and TPGMM/; set the environment variable {PBDLIB_ENV_VAR} to that folder (the "
            "data/ folder of pbdlib-python) or pass root="
        )
    return path


def _load_npy(path: Path, columns: int | None = None) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"pbdlib file {path} not found")
    data = np.load(path, allow_pickle=False)
    if columns is not None and (data.ndim != 2 or data.shape[0] < 1 or data.shape[1] != columns):
        raise ValueError(f"{path} has shape {data.shape}; expected (T, {columns})")
    if not np.isfinite(data).all():
        raise ValueError(f"{path} contains NaN or inf")
    return data


def _check_scale_dt(scale, dt):
    for name, value in (("scale", scale), ("dt", dt)):
        if not _is_positive_real(value):
            raise ValueError(f"{name} = {value!r}; expected a positive finite number")


def load_pbdlib_test_wait(
    root: str | os.PathLike | None = None,
    *,
    scale: float = 0.01,
    dt: float = 0.05,
    dtype: torch.dtype = torch.float64,
) -> Demos:
    """The recorded reach-or-wait demos of pbdlib (``HMR/test_wait{0..7}.npy``), the layout of Fig. 7.

    Each file has one row per step: columns 0-1 the end-effector (x, y), 2-3 the person's hand
    (constant). Demos 0-3 reach a reachable hand ("dressing"), 4-7 wait near the start while
    the hand is out of reach ("waiting"). They are 181-278 steps long.

    Units: the GUI recorded on a 0.3467-unit pixel grid and its plots label the axes in cm; by
    default positions are taken as cm and converted to metres (``scale`` = 0.01 multiplies every
    position). The files have no timestamps: ``dt`` = 0.05 s is the step of pbdlib's later GUI.

    Frames: j = 1 is the robot frame at a fixed base, the mean start position of the 8 demos
    (about (0.543, 0.653) m), A = I, the same for every demo; j = 2 is the hand frame at the
    hand, A = I. Sensory data: the hand position in world coordinates. The folder is found as
    described in :func:`pbdlib_data_dir`; FileNotFoundError says where it looked.

    Shapes:
        returns x: (8, 278, 2), s: (8, 278, 2), lengths: (8,), A: (8, 2, 2, 2), b: (8, 2, 2).
    """
    _check_scale_dt(scale, dt)
    folder = _require_pbdlib_dir(root) / "HMR"
    raw = [_load_npy(folder / f"test_wait{n}.npy", columns=4) for n in range(8)]
    for n, data in enumerate(raw):
        if np.ptp(data[:, 2:4], axis=0).max() > 0:
            raise ValueError(f"{folder / f'test_wait{n}.npy'}: columns 2-3 (hand) vary over time; expected constant")
    tensors = [torch.as_tensor(data, dtype=torch.float64) * scale for data in raw]
    base = torch.stack([t[0, 0:2] for t in tensors]).mean(0)
    A = torch.eye(2, dtype=torch.float64).repeat(8, 2, 1, 1)
    b = torch.stack([torch.stack([base, t[0, 2:4]]) for t in tensors])
    labels = ["dressing"] * 4 + ["waiting"] * 4
    return stack_demos(
        [t[:, 0:2].to(dtype) for t in tensors], [t[:, 2:4].to(dtype) for t in tensors],
        A.to(dtype), b.to(dtype), labels=labels, dt=float(dt),
    )


class PbdlibTPDemos(NamedTuple):
    """Task-parametrized pbdlib demos: world data plus the recorded per-frame coordinates.

    Shapes:
        demos: Demos with x: (N, Tmax, d) world positions, s: (N, Tmax, ds), A: (N, P, d, d),
        b: (N, P, d); xi: (N, Tmax, P, d) the positions in each frame as recorded (padded like x),
        so that ``x = A_j ξ_j + b_j`` for every frame j; frame_names: P names in file order.
    """

    demos: Demos
    xi: torch.Tensor
    frame_names: tuple[str, ...]


def load_pbdlib_tp_hmm_reg(
    root: str | os.PathLike | None = None,
    *,
    scale: float = 0.01,
    dt: float = 0.05,
    dtype: torch.dtype = torch.float64,
) -> PbdlibTPDemos:
    """The sensorimotor task-parametrized demos of pbdlib (``TPGMM/tp_hmm_reg{0..7}`` + frame files).

    Each file has columns 0-1 ξ in frame 0 (the target), 2-3 ξ in frame 1 (the start), 4-5 the
    sensory data = the target position (constant): the layout of eq. (1). The frames come from
    ``tp_hmm_reg_tp_{j}_d_{n}_A.npy`` / ``_b.npy`` and map local to world (eq. 5); the world
    position ``x`` is reconstructed from frame 0, and the loader checks that frame 1 gives the
    same path (to 1e-9 of the data's magnitude). Frames keep the files' order (0 = target,
    1 = start). Labels: "right" (0-3) or "left" (4-7), the target's side. Units and ``dt`` as in
    :func:`load_pbdlib_test_wait` (cm converted to m by ``scale``; 0.05 s); ``A`` is not scaled.

    Shapes:
        returns demos.x: (8, 219, 2), demos.s: (8, 219, 2), demos.A: (8, 2, 2, 2),
        demos.b: (8, 2, 2), xi: (8, 219, 2, 2).
    """
    _check_scale_dt(scale, dt)
    folder = _require_pbdlib_dir(root) / "TPGMM"
    xs, ss, xis, As, bs = [], [], [], [], []
    for n in range(8):
        data = torch.as_tensor(_load_npy(folder / f"tp_hmm_reg{n}.npy", columns=6), dtype=torch.float64)
        A = torch.stack([
            torch.as_tensor(_load_npy(folder / f"tp_hmm_reg_tp_{j}_d_{n}_A.npy"), dtype=torch.float64) for j in range(2)
        ])
        b = torch.stack([
            torch.as_tensor(_load_npy(folder / f"tp_hmm_reg_tp_{j}_d_{n}_b.npy"), dtype=torch.float64) for j in range(2)
        ])
        if A.shape != (2, 2, 2) or b.shape != (2, 2):
            raise ValueError(
                f"{folder}: frames of tp_hmm_reg{n} have A {_shape(A)}, b {_shape(b)}; expected (2, 2) and (2,) each"
            )
        xi = torch.stack([data[:, 0:2], data[:, 2:4]], dim=1)  # (T, P, d)
        world = (A @ xi.unsqueeze(-1)).squeeze(-1) + b  # (T, P, d)
        gap = (world[:, 0] - world[:, 1]).abs().max()
        if gap > 1e-9 * max(1.0, float(world.abs().max())):
            raise ValueError(
                f"{folder / f'tp_hmm_reg{n}.npy'}: frames 0 and 1 disagree on the world position by {float(gap):.3g}"
            )
        xs.append(world[:, 0] * scale)
        ss.append(data[:, 4:6] * scale)
        xis.append(xi * scale)
        As.append(A)
        bs.append(b * scale)
    demos = stack_demos(
        [x.to(dtype) for x in xs], [s.to(dtype) for s in ss], torch.stack(As).to(dtype), torch.stack(bs).to(dtype),
        labels=["right"] * 4 + ["left"] * 4, dt=float(dt),
    )
    Tmax = demos.x.shape[1]
    xi = _pad_last([q.reshape(len(q), -1) for q in xis], Tmax).reshape(8, Tmax, 2, 2).to(dtype)
    return PbdlibTPDemos(demos, xi, ("target", "start"))


# --------------------------------------------------------------------------------------------
# .npz files


_NPZ_REQUIRED = ("x", "s", "lengths", "A", "b")
_NPZ_OPTIONAL = ("labels", "dt")


def save_demos_npz(path: str | os.PathLike, demos: Demos) -> Path:
    """Write demos to a ``.npz`` file in the format of the module docstring; returns the path.

    The file is written at exactly ``path`` (numpy would otherwise append ``.npz``); tensors are
    stored in their dtype, labels as a numpy unicode array, dt as a float64 scalar.

    Shapes:
        demos.x: (N, Tmax, d); s: (N, Tmax, ds); lengths: (N,); A: (N, P, d, d); b: (N, P, d).
    """
    validate_demos(demos)
    path = Path(path)
    arrays = {field: getattr(demos, field).detach().cpu().numpy() for field in _NPZ_REQUIRED}
    if demos.labels is not None:
        arrays["labels"] = np.array(demos.labels, dtype=str)
    arrays["dt"] = np.float64(demos.dt)
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def load_demos_npz(
    path: str | os.PathLike,
    *,
    dt: float | None = None,
    dtype: torch.dtype | None = None,
) -> Demos:
    """Read and validate a ``.npz`` demonstration file (format: module docstring).

    ``dtype`` None gives float32 tensors x, s, A, b when the file's ``x`` is float32 and float64
    otherwise. ``dt`` is used when the file has no ``dt`` array (default 0.01 s); a file ``dt``
    that differs from a given ``dt`` is an error. Errors name the file and the array, e.g.
    ``FILE.npz: array 'A' has shape (4, 2, 3); expected (N, P, d, d) with N = 4, d = 2``.

    Shapes:
        returns x: (N, Tmax, d), s: (N, Tmax, ds), lengths: (N,) int64, A: (N, P, d, d), b: (N, P, d).
    """
    path = Path(path)
    if dtype is not None and (not isinstance(dtype, torch.dtype) or not dtype.is_floating_point):
        raise TypeError(f"dtype is {dtype!r}; expected a floating torch.dtype or None")
    if dt is not None and not _is_positive_real(dt):
        raise ValueError(f"dt = {dt!r}; expected None or a positive finite number (seconds per step)")
    archive = np.load(path, allow_pickle=False)
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(
            f"{path}: not a .npz archive; expected arrays {', '.join(_NPZ_REQUIRED)} saved with numpy.savez"
        )
    with archive:
        names = set(archive.files)
        unknown = sorted(names - set(_NPZ_REQUIRED + _NPZ_OPTIONAL))
        if unknown:
            raise ValueError(
                f"{path}: unexpected array '{unknown[0]}'; allowed: {', '.join(_NPZ_REQUIRED + _NPZ_OPTIONAL)}"
            )
        arrays = {}
        for key in _NPZ_REQUIRED + _NPZ_OPTIONAL:
            if key not in names:
                if key in _NPZ_REQUIRED:
                    raise ValueError(
                        f"{path}: missing array '{key}'; expected arrays {', '.join(_NPZ_REQUIRED)} "
                        f"(optional: {', '.join(_NPZ_OPTIONAL)})"
                    )
                continue
            try:
                arrays[key] = archive[key]
            except ValueError:  # numpy refuses pickled object arrays with allow_pickle=False
                raise ValueError(
                    f"{path}: array '{key}' is a pickled object array; store numbers, and labels as a "
                    "numpy string array (dtype '<U')"
                ) from None

    def name(field: str) -> str:
        return f"{path}: array '{field}'"

    for field in ("x", "s", "A", "b"):
        if arrays[field].dtype.kind not in "fiu":
            raise ValueError(f"{name(field)} has dtype {arrays[field].dtype}; expected real numbers")
    if arrays["lengths"].dtype.kind not in "iu":
        raise ValueError(f"{name('lengths')} has dtype {arrays['lengths'].dtype}; expected integers")
    if dtype is None:  # keep single precision files single; everything else becomes float64
        dtype = torch.float32 if arrays["x"].dtype == np.float32 else torch.float64
    tensors = {f: torch.as_tensor(arrays[f]).to(dtype) for f in ("x", "s", "A", "b")}
    lengths = torch.as_tensor(arrays["lengths"].astype(np.int64))

    _check_demo_fields(
        tensors["x"], tensors["s"], lengths, tensors["A"], tensors["b"], None, DEFAULT_DT, name=name
    )
    N = tensors["x"].shape[0]
    labels = None
    if "labels" in arrays:
        raw = arrays["labels"]
        if raw.dtype.kind != "U":
            raise ValueError(f"{name('labels')} has dtype {raw.dtype}; expected strings (numpy dtype '<U')")
        if raw.shape != (N,):
            raise ValueError(f"{name('labels')} has shape {raw.shape}; expected (N,) with N = {N}")
        labels = [str(v) for v in raw]
    if "dt" in arrays:
        raw = arrays["dt"]
        if raw.shape != () or raw.dtype.kind not in "fiu":
            raise ValueError(
                f"{name('dt')} has shape {raw.shape} and dtype {raw.dtype}; expected a real scalar, shape ()"
            )
        file_dt = float(raw)
        if not (math.isfinite(file_dt) and file_dt > 0):
            raise ValueError(f"{name('dt')} = {file_dt}; expected a positive finite number (seconds per step)")
        if dt is not None and file_dt != dt:
            raise ValueError(f"{name('dt')} = {file_dt} differs from the dt = {dt} passed to load_demos_npz")
        dt = file_dt
    elif dt is None:
        dt = DEFAULT_DT
    return Demos(tensors["x"], tensors["s"], lengths, tensors["A"], tensors["b"], labels, dt)
