"""Input checks shared by the public entry points."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import torch

# the library's and torch's own files, as imported and with symlinks resolved: frames a warning skips
_NOT_THE_CALLER = tuple({str(Path(m.__file__).parent) + os.sep for m in (sys.modules[__name__], torch)}
                        | {str(Path(m.__file__).resolve().parent) + os.sep for m in (sys.modules[__name__], torch)})


def warn_at_caller(message: str, category=RuntimeWarning) -> None:
    """A warning attributed to the first frame outside torchhsmm and torch (the user's line)."""
    frame, level = sys._getframe(0), 1
    while frame is not None and frame.f_code.co_filename.startswith(_NOT_THE_CALLER):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level)


def check_batch_broadcast(name_a: str, batch_a, name_b: str, batch_b) -> torch.Size:
    """Broadcast two batch shapes or raise a ValueError that names both arguments."""
    try:
        return torch.broadcast_shapes(tuple(batch_a), tuple(batch_b))
    except RuntimeError:
        raise ValueError(
            f"{name_a} batch shape {tuple(batch_a)} does not broadcast with {name_b} batch shape {tuple(batch_b)}"
        ) from None
