"""Readers of the demonstrations recorded with pbdlib-python's GUI (the paper's reference library).

:func:`load_pbdlib_test_wait` and :func:`load_pbdlib_tp_hmm_reg` read them into :class:`Demos`.
The data is not shipped with this package: the folder that contains ``HMR/`` and ``TPGMM/`` is
the ``root`` argument, else the environment variable ``TORCHHSMM_PBDLIB_DATA``;
:func:`pbdlib_data_dir` tells whether it is available.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from .demos import Demos, _is_positive_real, _pad_last, _shape, stack_demos

__all__ = ["PBDLIB_ENV_VAR", "PbdlibTPDemos", "load_pbdlib_test_wait", "load_pbdlib_tp_hmm_reg", "pbdlib_data_dir"]

PBDLIB_ENV_VAR = "TORCHHSMM_PBDLIB_DATA"
"""Environment variable pointing to the pbdlib data folder (the one that contains HMR/ and TPGMM/)."""



def _pbdlib_candidates(root) -> list[tuple[Path | None, str]]:
    if root is not None:
        return [(Path(root), "the root argument")]
    env = os.environ.get(PBDLIB_ENV_VAR)
    if env:
        return [(Path(env), f"${PBDLIB_ENV_VAR}")]
    return [(None, f"neither root nor ${PBDLIB_ENV_VAR} was given")]


def _is_pbdlib_dir(path: Path | None) -> bool:
    return path is not None and path.is_dir() and ((path / "HMR").is_dir() or (path / "TPGMM").is_dir())


def pbdlib_data_dir(root: str | os.PathLike | None = None) -> Path | None:
    """The pbdlib data folder (containing ``HMR/`` and/or ``TPGMM/``), or None when absent.

    Looks at ``root`` if given, else at ``$TORCHHSMM_PBDLIB_DATA`` if set (and only there: a
    wrong setting is not silently replaced by another copy); None when neither is given.
    """
    path, _ = _pbdlib_candidates(root)[0]
    return path.resolve() if _is_pbdlib_dir(path) else None


def _require_pbdlib_dir(root) -> Path:
    path, source = _pbdlib_candidates(root)[0]
    if not _is_pbdlib_dir(path):
        where = f"looked in {path} ({source})" if path is not None else source
        raise FileNotFoundError(
            f"pbdlib demonstration data not found: {where} for a folder containing "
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

