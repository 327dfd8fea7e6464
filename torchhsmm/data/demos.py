"""The demonstration container of the library: :class:`Demos`, its checks and padding.

N demonstrations padded to a common length ``Tmax`` with their frames (task parameters) and
sensory data (the layout of the paper's eq. 1):

==========  ======================================  ================================================
field       shape                                   meaning
==========  ======================================  ================================================
``x``       (N, Tmax, d)                            robot end-effector position in world coordinates
``s``       (N, Tmax, ds)                           sensory data, e.g. the person's hand position
``lengths`` (N,) int64                              valid steps of each demo, 1 <= lengths[n] <= Tmax
``A``       (N, P, d, d) or (N, Tmax, P, d, d)      frame orientations, local to world (``x = A ξ + b``),
                                                    constant per demo or moving (given per step)
``b``       (N, P, d) or (N, Tmax, P, d)            frame origins in world coordinates
``labels``  list of N str|None                      the option each demo shows (e.g. "dressing" /
                                                    "waiting"); never used for learning (the paper
                                                    does not tell the robot), only for evaluation
``dt``      float                                   seconds per step
==========  ======================================  ================================================

Padding: :func:`stack_demos` pads ``x`` and ``s`` beyond ``lengths[n]`` with the demo's last valid
row (edge padding), so that padded steps add no jumps; consumers must still use ``lengths`` and
never read padded steps as data. :func:`validate_demos` does not look at the padding values
except to require them finite.
"""

from __future__ import annotations

import math
import numbers
from typing import Callable, NamedTuple, Sequence

import torch

__all__ = ["DEFAULT_DT", "Demo", "Demos", "stack_demos", "validate_demos"]

DEFAULT_DT = 0.01
"""Seconds per step when nothing says otherwise: the paper's 100 Hz planning rate (sec. 3)."""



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
    """A batch of padded demonstrations with their frames (see the module docstring).

    Frames map local to world coordinates, ``x = A_j ξ_j + b_j`` (paper eq. 5); ``x`` and ``s``
    are padded beyond ``lengths`` with each demo's last valid row.

    Shapes:
        x: (N, Tmax, d); s: (N, Tmax, ds); lengths: (N,) int64; frames constant per demo,
        A: (N, P, d, d), b: (N, P, d), or moving, A: (N, Tmax, P, d, d), b: (N, Tmax, P, d)
        (padded like x); labels: N strings or None; dt: scalar.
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
        return self.A.shape[-3]

    @property
    def moving_frames(self) -> bool:
        """True when the frames are given per step, A (N, Tmax, P, d, d)."""
        return self.A.dim() == 5

    def demo(self, n: int) -> Demo:
        """The unpadded tensors of demo ``n`` (negative indices count from the end).

        Shapes:
            returns x: (T_n, d), s: (T_n, ds), A: (P, d, d), b: (P, d) with T_n = lengths[n], or
            A: (T_n, P, d, d), b: (T_n, P, d) for moving frames.
        """
        if isinstance(n, bool) or not isinstance(n, numbers.Integral):
            raise TypeError(f"n is {type(n).__name__}; expected an int")
        N = self.n_demos
        if not -N <= n < N:
            raise IndexError(f"n = {n} is out of range for {N} demos")
        n = int(n) % N
        T = int(self.lengths[n])
        label = None if self.labels is None else self.labels[n]
        A, b = (self.A[n, :T], self.b[n, :T]) if self.moving_frames else (self.A[n], self.b[n])
        return Demo(self.x[n, :T], self.s[n, :T], A, b, label, float(self.dt))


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
    if A.dim() in (4, 5) and A.shape[-1] == A.shape[-2] == x.shape[1] != d:
        # (N, d, T): x's last axis is not the frames' dimension but its middle one is; blame x, not s
        raise ValueError(f"{name('x')} has shape {_shape(x)}; expected (N, Tmax, d) with d = {A.shape[-1]} like "
                         f"the frames {name('A')} {_shape(A)} (time and space swapped? use x.transpose(1, 2))")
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
    moving = A.dim() == 5
    lead = (N, Tmax) if moving else (N,)
    if A.dim() not in (4, 5) or A.shape[: len(lead)] != lead or A.shape[-3] < 1 or A.shape[-2:] != (d, d):
        raise ValueError(f"{name('A')} has shape {_shape(A)}; expected (N, P, d, d) or, for frames that move, "
                         f"(N, Tmax, P, d, d) with N = {N}, Tmax = {Tmax}, d = {d}")
    P = A.shape[-3]
    if b.shape != (*lead, P, d):
        expected = "(N, Tmax, P, d)" if moving else "(N, P, d)"
        raise ValueError(f"{name('b')} has shape {_shape(b)}; expected {expected} like A with N = {N}, P = {P}, d = {d}")
    for field, value in (("x", x), ("s", s), ("A", A), ("b", b)):
        bad = (~torch.isfinite(value)).nonzero()
        if len(bad):
            raise ValueError(f"{name(field)} contains NaN or inf (first at index {tuple(bad[0].tolist())})")
    # singular when the smallest singular value is below the rank tolerance of numpy/torch matrix_rank
    sv = torch.linalg.svdvals(A)
    tol = sv[..., :1] * d * torch.finfo(A.dtype).eps
    bad = (sv[..., -1:] <= tol).squeeze(-1).nonzero()
    if len(bad):
        idx = tuple(bad[0].tolist())
        raise ValueError(
            f"{name('A')} entry {list(idx)} is singular (singular values {sv[idx].tolist()}); "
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
        raise TypeError(f"demos is {type(demos).__name__}; expected torchhsmm.data.Demos")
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
    length_unit: str = "m",
) -> Demos:
    """Pad ragged demonstrations into a validated :class:`Demos` (edge padding with the last row).

    ``length_unit`` ("m", "cm" or "mm") is the unit of the lengths ``x``, ``s`` and ``b`` given
    (the sensory data are positions, as in the ``.npz`` format of :mod:`torchhsmm.data.npz`); the
    returned Demos are in metres, so that the library's metre settings (σ of eq. 19) apply.

    Shapes:
        x: N tensors (T_n, d); s: N tensors (T_n, ds); A: (N, P, d, d); b: (N, P, d) (constant frames).
        Returns Demos with x: (N, max T_n, d), s: (N, max T_n, ds), lengths: (N,).
    """
    from .npz import _check_length_unit  # the unit table lives with the file format

    scale = _check_length_unit(length_unit)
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
    validate_demos(demos)
    if scale != 1.0:
        demos = demos._replace(x=demos.x * scale, s=demos.s * scale, b=demos.b * scale)
    return demos

