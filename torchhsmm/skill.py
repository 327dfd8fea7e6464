"""A learned skill as one object and one file: the model, its relative-time model, how it was fitted.

:class:`Skill` bundles what the reproduction of the paper needs (sec. 2-3): the fitted
:class:`~torchhsmm.sensorimotor.SensorimotorHSMM` (eq. 1; or a plain :class:`~torchhsmm.hsmm.HSMM`),
its :class:`~torchhsmm.phase.PhaseModel` (eq. 2), the settings it was fitted with and where it
came from (seed, versions, a digest of the training data). :meth:`Skill.fit` learns both models
from a :class:`~torchhsmm.data.Demos`; :meth:`Skill.policy` builds the receding-horizon policy;
:meth:`Skill.save` / :meth:`Skill.load` write and read one file that ``torch.load(...,
weights_only=True)`` accepts: tensors and JSON-able values only, never pickled objects.

File layout (a dict), format version :data:`FORMAT_VERSION`::

    {"format": "torchhsmm.skill", "version": 2,
     "model": {"class": "SensorimotorHSMM" | "HSMM", "config": model.config(), "state": model.state_dict()},
     "phase": None | {name: tensor for each PhaseModel field},
     "settings": FitSettings as a dict | None, "provenance": dict}

The phase model is stored by its fields and the model by its constructor config plus its
``state_dict``, so a field or buffer added to them later is saved without a change here; loading
checks that the file's fields and buffers are exactly the current ones (``strict`` loading).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch
from torch import Tensor

from .hsmm import HSMM
from .phase import PhaseModel, fit_phase
from .policy import POLICY_MODES, PointMass, ReplanningPolicy, Rollout, rollout
from .sensorimotor import SensorimotorHSMM

__all__ = ["FORMAT", "FORMAT_VERSION", "FitSettings", "Skill", "data_digest", "default_max_duration"]

FORMAT = "torchhsmm.skill"
FORMAT_VERSION = 2
"""Version of the file layout written by :meth:`Skill.save`. :meth:`Skill.load` reads it and
version 1, whose SensorimotorHSMM buffers were stored under an ``hsmm.`` prefix (the model then
wrapped an HSMM; it now is one)."""

READ_VERSIONS = (1, FORMAT_VERSION)

MODEL_CLASSES = {"SensorimotorHSMM": SensorimotorHSMM, "HSMM": HSMM}


def _state_v1(spec: dict) -> dict:
    """A version-1 model state in the version-2 layout: ``hsmm.means`` → ``means`` for a SensorimotorHSMM."""
    state = spec["state"]
    if spec.get("class") != "SensorimotorHSMM":
        return state
    return {k.removeprefix("hsmm."): v for k, v in state.items()}


@dataclass(frozen=True)
class FitSettings:
    """How a :class:`Skill` was fitted (all lengths in metres, durations in steps of ``dt``).

    n_states: K. max_duration: Dmax in steps. sensory: the model has the sensory block (eq. 1;
    False: the "only motor" model). velocity: frame blocks are [position, velocity].
    reg_motor, reg_sensory, reg_velocity: σ of eq. 19 in m, m and m/s; reg_phase: σ added to the
    φ variance of the phase model. n_restarts, init, select, folds, max_iter, tol, censored,
    procedure: as in :meth:`torchhsmm.hsmm.HSMM.fit`. seed: the seed of the generator EM ran
    with (drawn fresh when none was given, so that a fit can be repeated). dt: seconds per step
    of the demonstrations, which is the policy's replanning period.
    """

    n_states: int
    max_duration: int
    sensory: bool
    velocity: bool
    reg_motor: float
    reg_sensory: float
    reg_velocity: Optional[float]
    reg_phase: float
    n_restarts: int
    init: str
    select: str
    folds: Optional[int]
    max_iter: int
    tol: float
    censored: bool
    procedure: str
    seed: int
    dt: float


def default_max_duration(demos) -> int:
    """Dmax from the data: a state may cover a whole demonstration (e.g. waiting), with margin.

    ``int(1.3 · longest demo) + 10`` steps (the experiments use the same rule as ``duration_bound``).
    """
    return int(1.3 * int(demos.lengths.max())) + 10


def data_digest(demos) -> str:
    """SHA-256 of the valid steps of a :class:`~torchhsmm.data.Demos` (padding excluded).

    Covers x, s, the frames, lengths, labels and dt, each demo unpadded and in float64, so the
    same demonstrations give the same digest whatever their padding or dtype.
    """
    h = hashlib.sha256()
    h.update(json.dumps({"dt": float(demos.dt), "labels": demos.labels, "lengths": demos.lengths.tolist()}).encode())
    for n in range(demos.n_demos):
        demo = demos.demo(n)
        for t in (demo.x, demo.s, demo.A, demo.b):
            h.update(t.detach().to(torch.float64).cpu().contiguous().numpy().tobytes())
    return "sha256:" + h.hexdigest()


def _positive_int(name, value, low=1):
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an int >= {low}; got {value!r}")


def _sigma(name, value, allow_none=False):
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite standard deviation >= 0 (in metres, or m/s for velocity); "
                         f"got {value!r}")
    return float(value)


class Skill:
    """A fitted model with its phase model, fit settings and provenance (module docstring).

    Args:
        model: a fitted :class:`~torchhsmm.sensorimotor.SensorimotorHSMM` or
            :class:`~torchhsmm.hsmm.HSMM`.
        phase: its :class:`~torchhsmm.phase.PhaseModel` (eq. 2), or None (static targets per state
            in the policy; no policy for a plain HSMM).
        settings: the :class:`FitSettings` it was fitted with, or None for a model fitted by hand.
        provenance: JSON-able dict (versions, data digest, ...); :meth:`fit` fills it.

    Attributes: ``fit_result`` is the :class:`~torchhsmm.em.FitResult` of :meth:`fit` (every
    restart; not saved: a loaded skill has None).
    """

    def __init__(self, model, phase: Optional[PhaseModel] = None, settings: Optional[FitSettings] = None,
                 provenance: Optional[dict] = None):
        if not isinstance(model, (SensorimotorHSMM, HSMM)):
            raise TypeError(f"model must be a SensorimotorHSMM or an HSMM; got {type(model).__name__}")
        if phase is not None and not isinstance(phase, PhaseModel):
            raise TypeError(f"phase must be a torchhsmm.phase.PhaseModel or None; got {type(phase).__name__}")
        if phase is not None and not isinstance(model, SensorimotorHSMM):
            raise ValueError("phase needs a SensorimotorHSMM (frames to condition); got a plain HSMM with a phase")
        if settings is not None and not isinstance(settings, FitSettings):
            raise TypeError(f"settings must be a FitSettings or None; got {type(settings).__name__}")
        provenance = {} if provenance is None else dict(provenance)
        try:
            json.dumps(provenance)
        except (TypeError, ValueError) as err:
            raise TypeError(f"provenance must hold JSON-able values only ({err})") from None
        self.model, self.phase, self.settings, self.provenance = model, phase, settings, provenance
        self.fit_result = None

    # ------------------------------------------------------------------ learning

    @classmethod
    def fit(cls, demos, n_states: int, *, sensory: bool = True, velocity: bool = False,
            max_duration: Optional[int] = None, reg_motor: float = 0.01, reg_sensory: float = 0.3,
            reg_velocity: Optional[float] = None, reg_phase: float = 0.05, n_restarts: int = 10,
            init: str = "bins", select: str = "likelihood", folds: Optional[int] = None, max_iter: int = 100,
            tol: float = 1e-4, censored: bool = True, procedure: str = "hsmm",
            seed: Optional[int] = None, verbose: bool = False) -> "Skill":
        """Fit the sensorimotor HSMM (EM, eq. 1 and 19) and its phase model (eq. 2) on ``demos``.

        Args:
            demos: a :class:`~torchhsmm.data.Demos`, lengths in metres.
            n_states: K.
            sensory: use the demos' sensory data (eq. 1); False gives the "only motor" model.
                Demos without sensory columns (ds = 0) give the motor-only model either way.
            velocity: [position, velocity] frame blocks (needs ``reg_velocity``, σ_v in m/s;
                0.05 when None).
            max_duration: Dmax in steps; default :func:`default_max_duration`.
            reg_motor, reg_sensory: σ of eq. 19 in metres for the frame blocks and the sensory
                block; reg_phase: σ added to the φ variance.
            n_restarts, init, select, folds, max_iter, tol, censored, procedure, verbose: as in
                :meth:`~torchhsmm.hsmm.HSMM.fit`.
            seed: seed of the generator of EM's initialisations; None draws a fresh one. Either
                way it is recorded in ``settings.seed``, and ``seed=skill.settings.seed`` repeats
                the fit exactly.

        Returns the :class:`Skill`; ``skill.fit_result`` holds every EM restart.
        """
        from .data import Demos, validate_demos

        if not isinstance(demos, Demos):
            raise TypeError(f"demos must be a torchhsmm.data.Demos; got {type(demos).__name__}")
        validate_demos(demos)
        _positive_int("n_states", n_states)
        for name, value in (("sensory", sensory), ("velocity", velocity)):
            if not isinstance(value, bool):
                raise TypeError(f"{name} must be a bool; got {type(value).__name__}")
        if max_duration is None:
            max_duration = default_max_duration(demos)
        _positive_int("max_duration", max_duration)
        reg_motor, reg_sensory, reg_phase = (_sigma("reg_motor", reg_motor), _sigma("reg_sensory", reg_sensory),
                                             _sigma("reg_phase", reg_phase))
        reg_velocity = _sigma("reg_velocity", reg_velocity, allow_none=True)
        if velocity and reg_velocity is None:
            reg_velocity = 0.05
        if not velocity and reg_velocity is not None:
            raise ValueError(f"reg_velocity = {reg_velocity} was given for a model without velocity blocks "
                             "(velocity=False)")
        if seed is None:
            seed = int.from_bytes(os.urandom(8), "little") >> 1  # fresh, recorded in settings.seed
        elif isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be None or an int >= 0; got {seed!r}")
        generator = torch.Generator().manual_seed(seed)
        ds = demos.s.shape[-1] if sensory else 0
        model = SensorimotorHSMM(n_states, demos.n_frames, demos.dim, ds, max_duration, dtype=demos.x.dtype,
                                 velocity=velocity)
        ys = model.demo_observations(demos)
        reg = model.regularisation(reg_motor, reg_sensory, velocity=reg_velocity if velocity else None)
        result = model.fit(ys, reg=reg, n_restarts=n_restarts, init=init, select=select, folds=folds,
                           max_iter=max_iter, tol=tol, censored=censored, procedure=procedure,
                           generator=generator, verbose=verbose)
        phase = fit_phase(model, ys, reg=reg_motor, reg_phase=reg_phase,
                          **({"reg_velocity": reg_velocity} if velocity else {}))
        settings = FitSettings(n_states, max_duration, bool(ds), velocity, reg_motor, reg_sensory, reg_velocity,
                               reg_phase, n_restarts, init, select, folds, max_iter, float(tol), censored, procedure,
                               seed, float(demos.dt))
        provenance = {**versions(), "data_digest": data_digest(demos), "n_demos": demos.n_demos,
                      "demo_lengths": demos.lengths.tolist(), "labels": demos.labels,
                      "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        skill = cls(model, phase, settings, provenance)
        skill.fit_result = result
        return skill

    # ------------------------------------------------------------------ the model on data

    def observations(self, demos) -> list:
        """The model's observation sequences of a :class:`~torchhsmm.data.Demos` (eq. 1), each (T_n, n)."""
        if isinstance(self.model, SensorimotorHSMM):
            return self.model.demo_observations(demos)
        return [demos.demo(n).x for n in range(demos.n_demos)]

    def log_prob(self, demos) -> Tensor:
        """log p(demo) of each demonstration under the model (forward pass, censored end). Shape (N,)."""
        return torch.stack([self.model.log_prob(y) for y in self.observations(demos)])

    def state_sequences(self, demos) -> list:
        """Each demonstration's most probable state sequence (Viterbi), a list of (T_n,) int tensors."""
        return [self.model.viterbi(y).path for y in self.observations(demos)]

    # ------------------------------------------------------------------ reproduction

    @property
    def dt(self) -> Optional[float]:
        """Seconds per step of the training demos (None for a skill without settings)."""
        return None if self.settings is None else self.settings.dt

    def policy(self, dt: Optional[float] = None, horizon: int = 100, mode: Optional[str] = None,
               control_weight: float = 1e-3, observe: Optional[str] = None) -> ReplanningPolicy:
        """The receding-horizon policy of sec. 3 (:class:`~torchhsmm.policy.ReplanningPolicy`).

        Args:
            dt: seconds per replanning tick. Durations are counted in steps of the training demos,
                so it must equal their ``dt`` (None takes it; required for a skill without settings).
            horizon: planned steps. mode: default "sensory-constant" (eq. 13) with a sensory block,
                "time-only" without. observe: default "sensory" with a sensory block (as Fig. 9),
                "sensorimotor" without. control_weight: R of eq. 15.
        """
        if not isinstance(self.model, SensorimotorHSMM):
            raise ValueError("policy needs a SensorimotorHSMM (frames and motor dimensions); this skill holds a "
                             "plain HSMM")
        if dt is None:
            if self.dt is None:
                raise ValueError("dt is None and the skill has no settings to take it from; pass dt (seconds per step)")
            dt = self.dt
        elif self.dt is not None and dt != self.dt:
            raise ValueError(f"dt = {dt!r} s differs from the {self.dt} s per step the durations were learned in; "
                             "pass dt=None or resample the demonstrations")
        sensory = bool(self.model.sensory_dim)
        mode = ("sensory-constant" if sensory else "time-only") if mode is None else mode
        if mode not in POLICY_MODES:
            raise ValueError(f"mode must be one of {POLICY_MODES}; got {mode!r}")
        observe = ("sensory" if sensory else "sensorimotor") if observe is None else observe
        return ReplanningPolicy(self.model, self.phase, dt=dt, horizon=horizon, mode=mode,
                                control_weight=control_weight, observe=observe)

    def reproduce(self, start: Tensor, A: Tensor, b: Tensor, s: Optional[Tensor] = None, n_steps: int = 100,
                  substeps: int = 5, **policy_args) -> Rollout:
        """Run the policy on a point mass in one fixed situation (frames and sensory reading held).

        Shapes (metres): start (d,) the robot's start position, at rest; A (P, d, d), b (P, d) the
        frames (local to world, ``x = A ξ + b``); s (ds,) the sensory reading (None for a
        motor-only skill). ``n_steps`` replanning ticks of ``dt``, the controller ``substeps``
        times per tick (500 Hz for 100 Hz planning). ``policy_args`` go to :meth:`policy`.
        Returns the :class:`~torchhsmm.policy.Rollout`; ``out.x[::substeps]`` are the positions
        at the planning ticks, (n_steps, d). For moving frames or readings, call
        :func:`~torchhsmm.policy.rollout` with :meth:`policy`.
        """
        policy = self.policy(**policy_args)
        d = self.model.motor_dim
        if not isinstance(start, Tensor) or start.shape != (d,):
            raise ValueError(f"start has shape {tuple(getattr(start, 'shape', ()))}; expected ({d},) in metres")
        if self.model.sensory_dim and s is None:
            raise ValueError(f"s is None; this skill senses {self.model.sensory_dim} values: pass s "
                             f"({self.model.sensory_dim},)")
        _positive_int("n_steps", n_steps)
        _positive_int("substeps", substeps)
        dtype = policy.dtype
        plant = PointMass(start.to(dtype), dt=policy.dt / substeps)
        reading = None if s is None or not self.model.sensory_dim else s
        return rollout(policy, plant, n_steps, lambda t: reading, lambda t: (A, b), substeps=substeps)

    # ------------------------------------------------------------------ file

    def save(self, path: Union[str, os.PathLike]) -> Path:
        """Write the skill to ``path`` (format of the module docstring); returns the path."""
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"path must be a str or os.PathLike; got {type(path).__name__}")
        path = Path(path)
        if not path.parent.is_dir():
            raise ValueError(f"path {str(path)!r}: folder {str(path.parent)!r} does not exist")
        model_cls = "SensorimotorHSMM" if isinstance(self.model, SensorimotorHSMM) else "HSMM"
        config = _plain(self.model.config(), "the model's config")
        payload = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "model": {"class": model_cls, "config": config,
                      "state": {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}},
            "phase": None if self.phase is None else {f: _stored(getattr(self.phase, f), f) for f in self.phase._fields},
            "settings": None if self.settings is None else _plain(dataclasses.asdict(self.settings), "settings"),
            "provenance": _plain(self.provenance, "provenance"),
        }
        torch.save(payload, path)
        return path

    @classmethod
    def load(cls, path: Union[str, os.PathLike]) -> "Skill":
        """Read a skill written by :meth:`save` (with ``torch.load(..., weights_only=True)``).

        Raises ValueError naming ``path`` for a missing file, a file that is not a torchhsmm skill,
        or an unknown format version.
        """
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"path must be a str or os.PathLike; got {type(path).__name__}")
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"path {str(path)!r} is not a file; expected a skill saved by Skill.save")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises many kinds (pickle, zip, unpickler) for a foreign file
            raise ValueError(f"path {str(path)!r} is not a torchhsmm skill file (torch.load failed: "
                             f"{type(err).__name__})") from err
        if not isinstance(payload, dict) or payload.get("format") != FORMAT:
            raise ValueError(f"path {str(path)!r} is not a torchhsmm skill file (no format {FORMAT!r} marker)")
        version = payload.get("version")
        if version not in READ_VERSIONS:
            raise ValueError(f"path {str(path)!r} has skill format version {version!r}; this torchhsmm "
                             f"({versions()['torchhsmm']}) reads versions {list(READ_VERSIONS)}")
        spec = payload["model"]
        if spec.get("class") not in MODEL_CLASSES:
            raise ValueError(f"path {str(path)!r}: model class {spec.get('class')!r} is not one of {list(MODEL_CLASSES)}")
        model = MODEL_CLASSES[spec["class"]].from_config(spec["config"])
        state = _state_v1(spec) if version == 1 else spec["state"]
        try:
            model.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise ValueError(f"path {str(path)!r}: the saved buffers do not fit a {spec['class']} of this "
                             f"torchhsmm ({err})") from None
        phase = None
        if payload["phase"] is not None:
            fields = dict(payload["phase"])
            unknown = sorted(set(fields) - set(PhaseModel._fields))
            if unknown:
                raise ValueError(f"path {str(path)!r}: phase field(s) {unknown} unknown to this torchhsmm's "
                                 f"PhaseModel {PhaseModel._fields}")
            try:
                phase = PhaseModel(**fields)
            except TypeError as err:
                raise ValueError(f"path {str(path)!r}: phase model incomplete ({err})") from None
        try:
            settings = None if payload["settings"] is None else FitSettings(**payload["settings"])
        except TypeError as err:
            raise ValueError(f"path {str(path)!r}: fit settings do not match this torchhsmm's FitSettings "
                             f"({err})") from None
        return cls(model, phase, settings, payload["provenance"])

    # ------------------------------------------------------------------ display

    def __repr__(self) -> str:
        m = h = self.model
        if isinstance(m, SensorimotorHSMM):
            what = (f"SensorimotorHSMM(K={m.n_states}, frames={m.n_frames}, d={m.motor_dim}, "
                    f"sensory={m.sensory_dim}, velocity={m.velocity}, Dmax={h.max_duration})")
        else:
            what = f"HSMM(K={h.n_states}, n_dims={h.n_dims}, Dmax={h.max_duration}, covariance={h.covariance!r})"
        lines = [f"Skill({what}", f"  phase model: {'yes' if self.phase is not None else 'no'}"]
        if self.settings is not None:
            st = self.settings
            sig = f"σ motor {st.reg_motor:g} m, sensory {st.reg_sensory:g} m"
            if st.velocity:
                sig += f", velocity {st.reg_velocity:g} m/s"
            lines.append(f"  fit: {st.n_restarts} restarts, init {st.init!r}, select {st.select!r}, {sig}, "
                         f"seed {st.seed}, dt {st.dt:g} s")
        mean = [round(float(v), 1) for v in h.dur_mean]
        lines.append(f"  mean durations (steps): {mean}")
        if h.censored_only_states:
            lines.append(f"  seen only cut by the end of a recording: states {h.censored_only_states}")
        p = self.provenance
        if "data_digest" in p:
            lines.append(f"  data: {p.get('n_demos')} demos, {p['data_digest'][:19]}…; torchhsmm "
                         f"{p.get('torchhsmm')}, torch {p.get('torch')}")
        return "\n".join(lines) + ")"


def _plain(value, what: str):
    """``value`` as plain JSON types (str subclasses such as torch's version become str, tuples lists),
    which is what ``torch.load(weights_only=True)`` accepts besides tensors."""
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError) as err:
        raise TypeError(f"{what} must hold JSON-able values only ({err})") from None


def _stored(value, field: str):
    if isinstance(value, Tensor):
        return value.detach().cpu().clone()
    return _plain(value, f"PhaseModel.{field}")


def versions() -> dict:
    """Versions of the software a skill was fitted with (provenance)."""
    from . import __version__

    return {"torchhsmm": __version__, "torch": str(torch.__version__), "numpy": np.__version__,
            "python": platform.python_version(), "platform": sys.platform}
