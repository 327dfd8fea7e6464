"""The task-parametrized sensorimotor HSMM of the paper (sec. 2.2, eq. 1).

An observation is ``y_t = [ξ_t⁽¹⁾ … ξ_t⁽ᴾ⁾, ξ_t^S]``: the robot's position seen from each of the P
frames (``ξ⁽ʲ⁾ = A_j⁻¹ (x − b_j)``) and the sensory data (e.g. the person's hand). Each state has one
Gaussian block per frame and one for the sensory data, regularised per group (eq. 19). With
``sensory_dim=0`` the same class is the "only motor" HSMM of Table 1.
"""

from __future__ import annotations

from typing import Dict, List, Mapping, Optional, Union

import torch
from torch import Tensor, nn

from .em import FitResult
from .frames import project, validate_frames
from .hsmm import HSMM

__all__ = ["SensorimotorHSMM"]


class SensorimotorHSMM(nn.Module):
    """HSMM over the motor data seen from P frames plus sensory data (eq. 1).

    Args:
        n_states: K.
        n_frames: P, number of task frames.
        motor_dim: d, dimension of the robot position (2 or 3).
        sensory_dim: dimension of the sensory data (0: the "only motor" model).
        max_duration: Dmax of the HSMM, in steps.

    Dimension groups of the underlying :class:`HSMM`: ``"frame1" … "frameP"`` and ``"sensory"``.
    """

    def __init__(self, n_states: int, n_frames: int, motor_dim: int, sensory_dim: int, max_duration: int,
                 dtype=torch.float64):
        super().__init__()
        for name, value, low in (("n_frames", n_frames, 1), ("motor_dim", motor_dim, 1), ("sensory_dim", sensory_dim, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}; got {value!r}")
        self.n_frames, self.motor_dim, self.sensory_dim = n_frames, motor_dim, sensory_dim
        groups = {f"frame{j + 1}": list(range(j * motor_dim, (j + 1) * motor_dim)) for j in range(n_frames)}
        if sensory_dim:
            start = n_frames * motor_dim
            groups["sensory"] = list(range(start, start + sensory_dim))
        self.hsmm = HSMM(n_states, n_frames * motor_dim + sensory_dim, max_duration, groups=groups,
                         covariance="block", dtype=dtype)

    @property
    def n_states(self) -> int:
        return self.hsmm.n_states

    @property
    def motor_dims(self) -> List[int]:
        return list(range(self.n_frames * self.motor_dim))

    @property
    def sensory_dims(self) -> List[int]:
        return self.hsmm.groups.get("sensory", [])

    def frame_gaussians(self):
        """Per-state Gaussians of each frame block: means (K, P, d), covariances (K, P, d, d)."""
        K, P, d = self.n_states, self.n_frames, self.motor_dim
        cov = self.hsmm.covariances
        idx = torch.arange(P * d).view(P, d)
        means = self.hsmm.means[:, : P * d].reshape(K, P, d)
        covs = cov[:, idx[:, :, None], idx[:, None, :]]  # (K, P, d, d)
        return means, covs

    def observations(self, x: Tensor, s: Optional[Tensor], A: Tensor, b: Tensor) -> Tensor:
        """Observation vectors of eq. 1 from world data.

        Shapes: x (..., T, d) robot positions; s (..., T, ds) sensory data (None when ds = 0);
        A (..., P, d, d), b (..., P, d) frames, constant over T, or (..., T, P, d, d) varying.
        Returns y (..., T, P·d + ds).
        """
        if not isinstance(x, Tensor) or x.ndim < 2 or x.shape[-1] != self.motor_dim:
            raise ValueError(f"x has shape {tuple(getattr(x, 'shape', ()))}; expected (..., T, {self.motor_dim})")
        validate_frames(A, b)
        if A.shape[-3] != self.n_frames or A.shape[-1] != self.motor_dim:
            raise ValueError(f"A has shape {tuple(A.shape)}; expected (..., {self.n_frames}, {self.motor_dim}, "
                             f"{self.motor_dim}) for this model")
        if A.ndim == x.ndim + 1:  # constant frames (..., P, d, d): broadcast over time
            A, b = A.unsqueeze(-4), b.unsqueeze(-3)
        xi = project(x, A, b, validate=False).flatten(-2)  # (..., T, P·d)
        if self.sensory_dim:
            if s is None or not isinstance(s, Tensor) or s.shape[-1] != self.sensory_dim or s.shape[:-1] != x.shape[:-1]:
                raise ValueError(f"s has shape {tuple(getattr(s, 'shape', ()))}; expected {tuple(x.shape[:-1])} + "
                                 f"({self.sensory_dim},) for this model's sensory dimension")
            return torch.cat([xi, s.to(xi.dtype)], -1)
        return xi

    def demo_observations(self, demos) -> List[Tensor]:
        """Unpadded observation sequences of a :class:`torchhsmm.data.Demos`."""
        out = []
        for n in range(demos.n_demos):
            demo = demos.demo(n)
            out.append(self.observations(demo.x, demo.s if self.sensory_dim else None, demo.A, demo.b))
        return out

    def regularisation(self, motor: float, sensory: float = 0.0) -> Dict[str, float]:
        """The per-group σ of eq. 19: ``motor`` for every frame block, ``sensory`` for the sensory one."""
        reg = {f"frame{j + 1}": motor for j in range(self.n_frames)}
        if self.sensory_dim:
            reg["sensory"] = sensory
        return reg

    def fit(self, demos, reg: Union[float, Mapping[str, float]] = 0.01, **kwargs) -> FitResult:
        """Fit the HSMM by EM on the observations of ``demos`` (a ``Demos`` or a list of y tensors).

        ``reg`` as in :meth:`HSMM.fit` (σ per group; see :meth:`regularisation`). Other keyword
        arguments go to :meth:`HSMM.fit`.
        """
        ys = demos if isinstance(demos, (list, tuple)) else self.demo_observations(demos)
        return self.hsmm.fit(ys, reg=reg, **kwargs)

    def sensory_log_emissions(self, s: Tensor) -> Tensor:
        """Sensory-only emission log-densities (eq. 13). Shapes: s (..., T, ds) → (..., T, K)."""
        if not self.sensory_dim:
            raise ValueError("this model has no sensory dimensions (sensory_dim = 0)")
        return self.hsmm.log_emissions(s, dims=self.sensory_dims)
