"""Input checks shared by the public entry points."""

from __future__ import annotations

import torch


def check_batch_broadcast(name_a: str, batch_a, name_b: str, batch_b) -> torch.Size:
    """Broadcast two batch shapes or raise a ValueError that names both arguments."""
    try:
        return torch.broadcast_shapes(tuple(batch_a), tuple(batch_b))
    except RuntimeError:
        raise ValueError(
            f"{name_a} batch shape {tuple(batch_a)} does not broadcast with {name_b} batch shape {tuple(batch_b)}"
        ) from None
