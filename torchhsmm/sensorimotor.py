"""The task-parametrized sensorimotor HSMM of the paper (sec. 2.2, eq. 1).

An observation is ``y_t = [ξ_t⁽¹⁾ … ξ_t⁽ᴾ⁾, ξ_t^S]``: the robot's position seen from each of the P
frames (``ξ⁽ʲ⁾ = A_j⁻¹ (x − b_j)``) and the sensory data (e.g. the person's hand). Each state has one
Gaussian block per frame and one for the sensory data, regularised per group (eq. 19). With
``sensory_dim=0`` the same class is the "only motor" HSMM of Table 1.

With ``velocity=True`` (the paper's later experiments, Fig. 13-17) each frame block is
``[ξ_P⁽ʲ⁾, ξ_V⁽ʲ⁾] = [A_j⁻¹ (x − b_j), A_j⁻¹ ẋ]``: velocities are rotated into the frame, not
translated. Position and velocity share one covariance block per frame (they are correlated), and
eq. 19 gives each its own σ (σ_P, σ_v) through a per-dimension regularisation.
"""

from __future__ import annotations

from typing import List, Optional

import torch
from torch import Tensor

from .em import EMConfig, FitResult
from .frames import project, validate_frames
from .hsmm import HSMM

__all__ = ["SensorimotorHSMM"]


class SensorimotorHSMM(HSMM):
    """HSMM over the motor data seen from P frames plus sensory data (eq. 1).

    It *is* an :class:`HSMM` (every inference method, the buffers, :class:`~torchhsmm.online.Filter`
    take it as is) with an observation layout: the frames, the motor dimension, velocity blocks
    and the sensory dimension, which :meth:`observations` turns world data into.

    Args:
        n_states: K.
        n_frames: P, number of task frames.
        motor_dim: d, dimension of the robot position (2 or 3).
        sensory_dim: dimension of the sensory data (0: the "only motor" model).
        max_duration: Dmax of the HSMM, in steps.
        velocity: each frame block is [position, velocity] (module docstring); the demos' velocity
            is their finite-difference derivative at the demos' ``dt``.

    Dimension groups (:attr:`HSMM.groups`): ``"frame1" … "frameP"`` (each of
    :attr:`frame_dim` = d, or 2d with velocity: position first) and ``"sensory"``.
    """

    def __init__(self, n_states: int, n_frames: int, motor_dim: int, sensory_dim: int, max_duration: int,
                 dtype=torch.float64, velocity: bool = False):
        for name, value, low in (("n_frames", n_frames, 1), ("motor_dim", motor_dim, 1), ("sensory_dim", sensory_dim, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}; got {value!r}")
        if not isinstance(velocity, bool):
            raise TypeError(f"velocity must be a bool; got {type(velocity).__name__}")
        D = motor_dim * (2 if velocity else 1)
        groups = {f"frame{j + 1}": list(range(j * D, (j + 1) * D)) for j in range(n_frames)}
        if sensory_dim:
            start = n_frames * D
            groups["sensory"] = list(range(start, start + sensory_dim))
        super().__init__(n_states, n_frames * D + sensory_dim, max_duration, groups=groups, covariance="block",
                         dtype=dtype)
        self.n_frames, self.motor_dim, self.sensory_dim = n_frames, motor_dim, sensory_dim
        self.velocity = velocity

    def extra_repr(self) -> str:
        return (f"K={self.n_states}, frames={self.n_frames}, d={self.motor_dim}, sensory={self.sensory_dim}, "
                f"velocity={self.velocity}, Dmax={self.max_duration}, end={bool(self.has_end)}")

    def config(self) -> dict:
        """What rebuilds this model's structure, as JSON-able values (:meth:`from_config`).

        The constructor arguments (``dtype`` by name) and the ``censored_only_states`` found by
        :meth:`fit`; the frame/sensory groups and the block covariance follow from them. The
        parameters are the buffers (``state_dict()``).
        """
        return {"n_states": self.n_states, "n_frames": self.n_frames, "motor_dim": self.motor_dim,
                "sensory_dim": self.sensory_dim, "max_duration": self.max_duration,
                "dtype": str(self.means.dtype).removeprefix("torch."), "velocity": self.velocity,
                "censored_only_states": list(self.censored_only_states)}

    @property
    def frame_dim(self) -> int:
        """Size of one frame block: d, or 2d = [position, velocity] with ``velocity=True``."""
        return self.motor_dim * (2 if self.velocity else 1)

    @property
    def motor_dims(self) -> List[int]:
        return list(range(self.n_frames * self.frame_dim))

    @property
    def sensory_dims(self) -> List[int]:
        return self.groups.get("sensory", [])

    def frame_gaussians(self):
        """Per-state Gaussians of each frame block: means (K, P, D), covariances (K, P, D, D), D = :attr:`frame_dim`."""
        K, P, d = self.n_states, self.n_frames, self.frame_dim
        cov = self.covariances
        idx = torch.arange(P * d).view(P, d)
        means = self.means[:, : P * d].reshape(K, P, d)
        covs = cov[:, idx[:, :, None], idx[:, None, :]]  # (K, P, d, d)
        return means, covs

    def observations(self, x: Tensor, s: Optional[Tensor], A: Tensor, b: Tensor, dt: Optional[float] = None,
                     v: Optional[Tensor] = None) -> Tensor:
        """Observation vectors of eq. 1 from world data.

        Shapes: x (..., T, d) robot positions; s (..., T, ds) sensory data (None when ds = 0);
        A (..., P, d, d), b (..., P, d) frames, constant over T, or (..., T, P, d, d) varying.
        With ``velocity=True``: the world velocities ``v`` (..., T, d), or ``dt`` (seconds per
        step) to take them as the finite-difference derivative of x (central inside, one-sided
        at the ends; needs T ≥ 2).
        Returns y (..., T, P·D + ds), D = :attr:`frame_dim`.
        """
        for name, value in (("x", x), ("s", s), ("A", A), ("b", b), ("v", v)):
            if value is not None and not isinstance(value, Tensor):  # say so, rather than "has shape ()"
                raise TypeError(f"{name} is a {type(value).__name__}; expected a torch.Tensor")
        if not isinstance(x, Tensor) or x.ndim < 2 or x.shape[-1] != self.motor_dim:
            raise ValueError(f"x has shape {tuple(getattr(x, 'shape', ()))}; expected (..., T, {self.motor_dim})")
        validate_frames(A, b)
        v = self._velocity(x, dt, v) if self.velocity else None
        if A.shape[-3] != self.n_frames or A.shape[-1] != self.motor_dim:
            raise ValueError(f"A has shape {tuple(A.shape)}; expected (..., {self.n_frames}, {self.motor_dim}, "
                             f"{self.motor_dim}) for this model")
        if A.ndim == x.ndim + 1:  # constant frames (..., P, d, d): broadcast over time
            A, b = A.unsqueeze(-4), b.unsqueeze(-3)
        xi = self.motor_observations(x, A, b, v)  # (..., T, P·D)
        if self.sensory_dim:
            if s is None or not isinstance(s, Tensor) or s.shape[-1] != self.sensory_dim or s.shape[:-1] != x.shape[:-1]:
                raise ValueError(f"s has shape {tuple(getattr(s, 'shape', ()))}; expected {tuple(x.shape[:-1])} + "
                                 f"({self.sensory_dim},) for this model's sensory dimension")
            return torch.cat([xi, s.to(xi.dtype)], -1)
        return xi

    def motor_observations(self, x: Tensor, A: Tensor, b: Tensor, v: Optional[Tensor] = None) -> Tensor:
        """The motor part of eq. 1, ``[ξ⁽¹⁾ … ξ⁽ᴾ⁾]``, from trusted world data (no checks).

        ``ξ⁽ʲ⁾ = A_j⁻¹ (x − b_j)``, and with ``velocity=True`` ``[A_j⁻¹ (x − b_j), A_j⁻¹ v]``
        (velocities rotated, not translated; :func:`~torchhsmm.frames.project`). The one place
        eq. 1's projection is written: :meth:`observations` (checked, whole recordings) and the
        policy's per-tick observation (:class:`~torchhsmm.policy.ReplanningPolicy`) both call it.
        Shapes: x, v (..., T, d) in the dtype of A; A (..., T or 1, P, d, d) or (P, d, d);
        b (..., T or 1, P, d) or (P, d). Returns (..., T, P·D), D = :attr:`frame_dim`.
        """
        if self.velocity:
            x = torch.cat([x, v], -1)
        return project(x, A, b, validate=False).flatten(-2)

    def _velocity(self, x: Tensor, dt: Optional[float], v: Optional[Tensor]) -> Tensor:
        if v is not None:
            if not isinstance(v, Tensor) or v.shape != x.shape:
                raise ValueError(f"v has shape {tuple(getattr(v, 'shape', ()))}; expected {tuple(x.shape)} like x")
            return v.to(x.dtype)
        if not (isinstance(dt, (int, float)) and not isinstance(dt, bool) and dt > 0):
            raise ValueError(f"dt must be a positive float (seconds per step) to difference x for velocity=True; "
                             f"got {dt!r}")
        if x.shape[-2] < 2:
            raise ValueError(f"x has {x.shape[-2]} time step(s); velocity=True needs at least 2 to difference")
        return torch.gradient(x, spacing=float(dt), dim=-2)[0]

    def demo_observations(self, demos) -> List[Tensor]:
        """Unpadded observation sequences of a :class:`torchhsmm.data.Demos`."""
        out = []
        for n in range(demos.n_demos):
            demo = demos.demo(n)
            if self.velocity and demo.x.shape[0] < 2:
                raise ValueError(f"demos: demo {n} has {demo.x.shape[0]} time step(s); velocity=True needs at "
                                 "least 2 to difference")
            out.append(self.observations(demo.x, demo.s if self.sensory_dim else None, demo.A, demo.b, dt=demos.dt))
        return out

    def regularisation(self, motor: float, sensory: float = 0.0, velocity: Optional[float] = None):
        """The σ of eq. 19: ``motor`` (σ_P) for every frame block, ``sensory`` for the sensory one.

        Position-only models get a dict group → σ. With ``velocity=True`` the model needs
        ``velocity`` (σ_v, e.g. 0.05 m/s in the paper) and gets a (n_dims,) tensor of σ per
        dimension, since position and velocity share a covariance block but not a σ.
        """
        if not self.velocity:
            if velocity is not None:
                raise ValueError("velocity (σ_v) was given but the model has no velocity blocks (velocity=False)")
            reg = {f"frame{j + 1}": motor for j in range(self.n_frames)}
            if self.sensory_dim:
                reg["sensory"] = sensory
            return reg
        if velocity is None:
            raise ValueError("velocity (σ_v of eq. 19, in m/s) is required for a model with velocity blocks")
        d = self.motor_dim
        block = [float(motor)] * d + [float(velocity)] * d
        sigma = block * self.n_frames + [float(sensory)] * self.sensory_dim
        return torch.tensor(sigma, dtype=self.means.dtype)

    def fit(self, demos, config: Optional[EMConfig] = None, **kwargs) -> FitResult:
        """Fit the HSMM by EM on the observations of ``demos`` (a ``Demos`` or a list of y tensors).

        ``config`` and keyword arguments as in :meth:`HSMM.fit` (``reg``: σ per group, see
        :meth:`regularisation`; the same default as :meth:`HSMM.fit`).
        Returns the :class:`~torchhsmm.em.FitResult`; the model takes the selected restart.
        """
        # a Demos is itself a (named) tuple: recognise it first
        ys = self.demo_observations(demos) if hasattr(demos, "demo") else demos
        return super().fit(ys, config, **kwargs)

    def sensory_log_emissions(self, s: Tensor) -> Tensor:
        """Sensory-only emission log-densities (eq. 13). Shapes: s (..., T, ds) → (..., T, K)."""
        if not self.sensory_dim:
            raise ValueError("this model has no sensory dimensions (sensory_dim = 0)")
        return self.log_emissions(s, dims=self.sensory_dims)
