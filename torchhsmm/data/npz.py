"""The ``.npz`` demonstration format (``--demos FILE.npz`` of the experiments).

A numpy ``.npz`` archive (``numpy.savez`` / ``numpy.savez_compressed``; no pickled objects), as
written by :func:`save_demos_npz` and read by :func:`load_demos_npz`, with these arrays:

* ``x`` -- (N, Tmax, d) real: end-effector positions in world coordinates, padded beyond each length
  (any values; edge padding recommended).
* ``s`` -- (N, Tmax, ds) real: sensory data per step (ds may be 0 for motor-only demos).
* ``lengths`` -- (N,) integer: valid steps per demo, each in 1..Tmax.
* ``A`` -- (N, P, d, d) real: invertible frame matrices, local to world (``x = A ξ + b``), or
  (N, Tmax, P, d, d) for frames that move.
* ``b`` -- (N, P, d) real: frame origins in world coordinates, or (N, Tmax, P, d).
* ``labels`` (optional) -- (N,) strings (numpy unicode array, e.g. ``np.array(["dressing", ...])``).
* ``dt`` (optional) -- scalar (shape ()) positive: seconds per step; 0.01 s (the paper's 100 Hz)
  when absent.

Other array names are rejected (a typo such as ``lenghts`` would otherwise go unnoticed). Every
array is checked on load and an error names the file, the array, the shape that came and the one
expected, e.g. ``FILE.npz: array 'A' has shape (4, 2, 3); expected (N, P, d, d) ...``.
Example (numpy only)::

    np.savez("demos.npz", x=x, s=s, lengths=lengths, A=A, b=b,
             labels=np.array(["dressing", "waiting"]), dt=np.float64(0.01))
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from .demos import DEFAULT_DT, Demos, _check_demo_fields, _is_positive_real, validate_demos

__all__ = ["load_demos_npz", "save_demos_npz"]



_NPZ_REQUIRED = ("x", "s", "lengths", "A", "b")
_NPZ_OPTIONAL = ("labels", "dt")


def save_demos_npz(path: str | os.PathLike, demos: Demos) -> Path:
    """Write demos to a ``.npz`` file in the format of this module's docstring; returns the path.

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
    """Read and validate a ``.npz`` demonstration file (format: this module's docstring).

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

