"""Relative time against discrete states: the paper's Fig. 13 (sec. 4.2) and the Fig. 2 comparison.

The dressing movement without sensory data (the person's arm is in a pose to be dressed from the
start) is regenerated from durations and transitions only (the policy's "time-only" mode: the
forward variable is predicted from the HSMM's durations and transitions, no observation enters
it) in three ways:

* (a) relative-time GMR with velocity: the velocity HSMM (frame blocks [position, velocity]) and
  its phase model; targets conditioned on φ (eq. 2-4), full-state LQT;
* (b) discrete HSMM states without velocity: the position-only HSMM, targets = each state's mean
  (no φ), LQT on the position only;
* (c) discrete HSMM states with velocity: the velocity HSMM, targets = each state's [position,
  velocity] mean (no φ), full-state LQT.

Both HSMMs are learned from the same demonstrations (left-to-right initialisation, the paper's σ_P
= 0.01 m and σ_v = 0.05 m/s of eq. 19). Each demonstration is reproduced in its own situation
(start, frames) with the 100 Hz receding-horizon policy on a 1 kg point mass driven at 500 Hz, on
the training set and by leave-one-out (each demo from a model learned without it).

Measures (per reproduction, then mean ± std over demos):

* position RMSE [cm] and velocity RMSE [m/s], time-aligned against the demonstration (the demo's
  velocity is its finite-difference derivative, as the model sees it);
* velocity peak [m/s]: the largest speed within ``PEAK_WINDOW_S`` after a switch of the tracked
  state (the first planned state), the stepwise motion of Fig. 13(b);
* jerk: the integrated squared jerk ∫‖d³x/dt³‖² dt [m²/s⁵] of the reproduced path at the planning
  steps (third differences), the smoothness measure of the paper's claim;
* stiffness: the mean spectral norm of the first-step position gain K^P of eq. 16 [N/m];
* at the reference R, the timing-oracle position RMSE [cm]: the same variant following the demo's
  own Viterbi states (and φ) under its model (:func:`experiments._harness.reproduce_oracle`), the
  spatial part of the position RMSE.

The paper's claim is checked at the same control weight R (``--control-weight``, default 1e-3):
(a) is smoother than (c), which is smoother than (b). A second table sweeps R: the paper says (a)
stays smooth without tuning R while (b) needs a large R, i.e. a compliant robot (low K^P), to get
as smooth. Data: the synthetic 3-D dressing task (forward X, left Y, up Z; dressing option only)
and the recorded S-shapes ``TPGMM/hmmr_plot_{0..3}`` of pbdlib (the Fig. 2 comparison), skipped
with a message when the recordings are absent.

Run: ``python -m experiments.relative_time [--quick] [--seed N] [--out DIR]``.
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from tqdm.auto import tqdm

from torchhsmm.data import Demos, stack_demos

from ._common import ClaimCheck, markdown_table, parser, pbdlib_missing, pbdlib_root, write_outputs
from ._harness import (Settings, add_workers_option, duration_bound, fit_skill, fit_skills, leave_one_out,
                       reproduce_batch, reproduce_oracle_batch, rmse_cm, stats, workers_of)
from .dressing import synthetic_task
from .tasks.dressing import DressingTask, dressing_ground_truth, synthetic_dressing

NAME = "relative_time"
VARIANTS = {
    # name: (description, velocity HSMM, relative-time GMR)
    "a": ("relative-time GMR with velocity", True, True),
    "b": ("discrete states without velocity", False, False),
    "c": ("discrete states with velocity", True, False),
}
MEASURES = ("rmse_cm", "velocity_rmse", "velocity_peak", "jerk", "stiffness")
PEAK_WINDOW_S = 0.25
R_SWEEP = (1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
R_SWEEP_QUICK = (1e-3, 1e-1)


def fit_models(demos: Demos, train: List[int], cfg: Settings, seed: int) -> Tuple[dict, List[str]]:
    """The position-only HSMM (for b) and the velocity HSMM with its phase model (for a and c) on ``train``.

    Returns ({velocity: (model, phase or None)}, EM's warnings). ``cfg.velocity`` is ignored: both are fitted.
    """
    fitted, notes = {}, []
    for velocity in (False, True):
        fit = fit_skill(demos, train, replace(cfg, velocity=velocity), seed=seed, sensory=False)
        notes.extend(fit.notes)
        fitted[velocity] = (fit.model, fit.phase if velocity else None)
    return fitted, notes


def fit_all_models(demos: Demos, trains: List[List[int]], cfg: Settings, seed: int, workers: Optional[int] = None
                   ) -> List[Tuple[dict, List[str]]]:
    """:func:`fit_models` of every training set of ``trains``, all fits in one pool
    (:func:`~experiments._harness.fit_skills`; ``workers`` as there): the same fits, in that order."""
    cfgs = [replace(cfg, velocity=velocity) for _ in trains for velocity in (False, True)]
    fits = fit_skills(demos, [t for t in trains for _ in (False, True)], cfgs, seed=seed, sensory=False,
                      workers=workers)
    out = []
    for i in range(len(trains)):
        position, velocity = fits[2 * i], fits[2 * i + 1]
        out.append(({False: (position.model, None), True: (velocity.model, velocity.phase)},
                    position.notes + velocity.notes))
    return out


def variant_policy(fitted: dict, variant: str):
    """(model, phase) for the policy of one variant; phase None = one static target per state."""
    _, velocity, gmr = VARIANTS[variant]
    model, phase = fitted[velocity]
    return model, (phase if gmr else None)


def switch_ticks(states: torch.Tensor) -> torch.Tensor:
    """Replanning ticks at which the tracked state (the first planned one) changes. states (M, H) → (S,)."""
    first = states[:, 0]
    return (first[1:] != first[:-1]).nonzero().flatten() + 1


def integrated_squared_jerk(x: torch.Tensor, dt: float) -> float:
    """∫‖d³x/dt³‖² dt of a path sampled every ``dt`` (third finite differences). (T, d) → m²/s⁵."""
    jerk = torch.diff(x, n=3, dim=0) / dt**3
    return float((jerk**2).sum() * dt)


def demo_velocity(x: torch.Tensor, dt: float) -> torch.Tensor:
    """The demonstration's velocity as the velocity HSMM sees it (central differences). (T, d) → (T, d)."""
    return torch.gradient(x, spacing=float(dt), dim=0)[0]


def measure(out, x: torch.Tensor, demo_x: torch.Tensor, dt: float, substeps: int) -> Dict[str, float]:
    """The five measures of one reproduction (module docstring); ``x`` the positions at the planning steps."""
    dt_c = dt / substeps
    v = out.v[::substeps]
    speed = out.v.norm(dim=-1)
    window = max(1, round(PEAK_WINDOW_S / dt_c))
    peaks = [float(speed[int(i) * substeps: int(i) * substeps + window].max()) for i in switch_ticks(out.states)]
    return {
        "rmse_cm": rmse_cm(x, demo_x),
        "velocity_rmse": float(((v - demo_velocity(demo_x, dt)) ** 2).sum(-1).mean().sqrt()),
        "velocity_peak": max(peaks) if peaks else 0.0,
        "jerk": integrated_squared_jerk(x, dt),
        "stiffness": float(torch.linalg.matrix_norm(out.K_P, ord=2).mean()),
    }


def reproduce_all(fitted, demos: Demos, ns: List[int], cfg: Settings, weights: Sequence[float], keep: bool = False):
    """Every variant at every control weight for every demo of ``ns``, each variant and R one batched
    rollout of all of them: per demo {R: {variant: measures}} (and the rollouts at R_ref).

    ``fitted``: the models of :func:`fit_models`, or one such dict per demo of ``ns`` (the folds)."""
    per_demo = fitted if isinstance(fitted, list) else [fitted] * len(ns)
    scores: List[Dict[float, Dict[str, dict]]] = [{} for _ in ns]
    kept: List[dict] = [{} for _ in ns]
    for R in weights:
        for i in range(len(ns)):
            scores[i][R] = {}
        for v in VARIANTS:
            pairs = [variant_policy(f, v) for f in per_demo]
            fits = pairs[0] if not isinstance(fitted, list) else pairs
            runs = reproduce_batch(fits, demos, ns, mode="time-only", observe="sensorimotor", horizon=cfg.horizon,
                                   control_weight=R, substeps=cfg.substeps)
            oracle = None
            if R == cfg.control_weight:  # the timing oracle at the reference R only (the sweep is about R)
                oracle = reproduce_oracle_batch(fits, demos, ns, horizon=cfg.horizon, control_weight=R,
                                                substeps=cfg.substeps)
            for i, (n, (out, x)) in enumerate(zip(ns, runs)):
                demo_x = demos.demo(n).x
                scores[i][R][v] = measure(out, x, demo_x, demos.dt, cfg.substeps)
                if oracle is not None:
                    scores[i][R][v]["timing_oracle_rmse_cm"] = rmse_cm(oracle[i][1], demo_x)
                if keep and R == cfg.control_weight:
                    kept[i][v] = out
    return (scores, kept) if keep else scores


def summarise(per_demo: List[dict], weights: Sequence[float]) -> Dict[float, Dict[str, Dict[str, dict]]]:
    """{R: {variant: {measure: stats}}} from a list (over demos) of {R: {variant: measures}}."""
    return {R: {v: {m: stats([d[R][v][m] for d in per_demo]) for m in per_demo[0][R][v]} for v in VARIANTS}
            for R in weights}


def evaluate(demos: Demos, cfg: Settings, seed: int, label: str, workers: Optional[int] = None) -> dict:
    """Training-set and leave-one-out measures of (a), (b), (c) at every R of the sweep.

    Every fit (the whole set and each fold) is computed first, in one pool of ``workers``
    processes (:func:`fit_all_models`), then the reproductions."""
    everyone = list(range(demos.n_demos))
    loo = everyone if cfg.loo is None else cfg.loo
    shown = everyone if cfg.reproduce_train is None else cfg.reproduce_train
    trains = [everyone] + [[m for m in everyone if m != n] for n in loo]
    all_fits = fit_all_models(demos, trains, cfg, seed, workers)
    fold_fits = {tuple(t): f for t, f in zip(trains[1:], all_fits[1:])}
    bar = tqdm(total=len(shown) + len(loo), desc=f"{label}: reproductions (train, then leave-one-out)",
               leave=False)
    fitted, notes = all_fits[0]

    def fit_fold(idx):
        fold, fold_notes = fold_fits[tuple(idx)]
        notes.extend(fold_notes)
        return fold

    train, kept = reproduce_all(fitted, demos, shown, cfg, cfg.r_sweep, keep=True)  # all demos at once
    rollouts = dict(zip(shown, kept))
    bar.update(len(shown))
    # every fold fitted first, then the left-out demos reproduced together by their folds' models
    folds = leave_one_out(everyone, loo, fit_fold, lambda f, n: f, progress=lambda: bar.update(1))
    test = reproduce_all(folds, demos, loo, cfg, cfg.r_sweep)
    bar.close()
    return {"train": summarise(train, cfg.r_sweep), "test": summarise(test, cfg.r_sweep),
            "fitted": fitted, "rollouts": rollouts, "train_demos": shown, "leave_one_out_demos": loo, "notes": notes}


# ------------------------------------------------------------------ claims and tables


def claims(res: dict, cfg: Settings, split: str) -> Tuple[dict, ClaimCheck]:
    """The paper's claims from the measured numbers of one split ("train" or "test").

    Returns the booleans with the numbers kept beside them (as metrics.json holds them) and the
    :class:`~experiments._common.ClaimCheck` with each claim's name and reason.
    """
    R0 = cfg.control_weight
    jerk = {R: {v: res[split][R][v]["jerk"]["mean"] for v in VARIANTS} for R in cfg.r_sweep}
    stiff = {R: {v: res[split][R][v]["stiffness"]["mean"] for v in VARIANTS} for R in cfg.r_sweep}
    # the smallest R at which (b) is as smooth as (a) is at the reference R, and (b)'s stiffness there
    reach = [R for R in cfg.r_sweep if jerk[R]["b"] <= jerk[R0]["a"]]
    R_b = min(reach) if reach else None
    a_spread = max(jerk[R]["a"] for R in cfg.r_sweep) / min(jerk[R]["a"] for R in cfg.r_sweep)
    b_spread = max(jerk[R]["b"] for R in cfg.r_sweep) / min(jerk[R]["b"] for R in cfg.r_sweep)
    c = ClaimCheck()
    unit = " m²/s⁵"
    c.compare("a_smoother_than_c", "Fig. 13: relative-time GMR (a) is smoother than discrete states with velocity (c)",
              f"(a)'s integrated squared jerk at R = {R0:g}", jerk[R0]["a"], "<", "(c)'s", jerk[R0]["c"], ".3g", unit)
    c.compare("c_smoother_than_b", "Fig. 13: discrete states with velocity (c) are smoother than without (b)",
              f"(c)'s integrated squared jerk at R = {R0:g}", jerk[R0]["c"], "<", "(b)'s", jerk[R0]["b"], ".3g", unit)
    worse = [R for R in cfg.r_sweep if not jerk[R]["a"] < jerk[R]["b"]]
    c.check("a_smoother_than_b_at_every_R", "(a) is smoother than (b) at every control weight R", not worse,
            f"(a)'s jerk is below (b)'s at every R of the sweep ({', '.join(f'{R:g}' for R in cfg.r_sweep)})" if not worse
            else f"at R = {worse[0]:g}, (a)'s jerk {jerk[worse[0]]['a']:.3g}{unit} is not below (b)'s "
                 f"{jerk[worse[0]]['b']:.3g}{unit}.")
    needs = R_b is None or (R_b > R0 and stiff[R_b]["b"] < stiff[R0]["a"])
    if R_b is None:
        why = (f"(b) never gets as smooth as (a) at R = {R0:g} (jerk {jerk[R0]['a']:.3g}{unit}) within the sweep "
               f"up to R = {max(cfg.r_sweep):g}.")
    else:
        why = (f"(b) gets as smooth as (a) at R = {R0:g} from R = {R_b:g} on, where its stiffness is "
               f"{stiff[R_b]['b']:.1f} N/m against (a)'s {stiff[R0]['a']:.1f} N/m"
               + ("." if needs else ": not a larger R with a more compliant robot."))
    c.check("b_needs_large_R", "(b) needs a large R (a compliant robot) to be as smooth as (a)", needs, why)
    values = {
        "R_at_which_b_as_smooth_as_a": R_b,
        "stiffness_b_there": None if R_b is None else stiff[R_b]["b"],
        "stiffness_a_at_reference_R": stiff[R0]["a"],
        "jerk_ratio_over_R_sweep": {"a": a_spread, "b": b_spread},
        "control_weight": R0,
    }
    return {**c.holds, **values}, c


def _pm(s: dict, fmt: str) -> str:
    return f"{s['mean']:{fmt}} ± {s['std']:{fmt}}"


def main_table(res: dict, cfg: Settings) -> str:
    """Fig. 13 numbers at the reference R, training set and leave-one-out."""
    R0 = cfg.control_weight
    rows = []
    for v, (desc, _, _) in VARIANTS.items():
        for split, name in (("train", "training"), ("test", "leave-one-out")):
            r = res[split][R0][v]
            rows.append([f"({v}) {desc}", name, _pm(r["rmse_cm"], ".2f"), _pm(r["timing_oracle_rmse_cm"], ".2f"),
                         _pm(r["velocity_rmse"], ".3f"),
                         _pm(r["velocity_peak"], ".3f"), _pm(r["jerk"], ".3g"), f"{r['stiffness']['mean']:.1f}"])
    header = ["variant", "set", "position RMSE [cm]", "timing-oracle RMSE [cm]", "velocity RMSE [m/s]", "velocity peak at a switch [m/s]",
              "integrated squared jerk [m²/s⁵]", "stiffness ‖K^P‖ [N/m]"]
    return markdown_table(header, rows)


def sweep_table(res: dict, cfg: Settings, split: str) -> str:
    """Jerk, stiffness and RMSE of (a), (b), (c) over the control weight R."""
    rows = []
    for R in cfg.r_sweep:
        row = [f"{R:g}" + (" (reference)" if R == cfg.control_weight else "")]
        for v in VARIANTS:
            r = res[split][R][v]
            row += [f"{r['jerk']['mean']:.3g}", f"{r['stiffness']['mean']:.1f}", f"{r['rmse_cm']['mean']:.2f}"]
        rows.append(row)
    header = ["R"] + [f"({v}) {m}" for v in VARIANTS for m in ("jerk [m²/s⁵]", "‖K^P‖ [N/m]", "RMSE [cm]")]
    return markdown_table(header, rows)


def claims_text(c: dict, split: str) -> str:
    R_b = c["R_at_which_b_as_smooth_as_a"]
    there = ("never within the sweep" if R_b is None else
             f"from R = {R_b:g} on, where its stiffness is {c['stiffness_b_there']:.1f} N/m "
             f"against {c['stiffness_a_at_reference_R']:.1f} N/m for (a) at the reference R")
    return (f"Claims ({split}, R = {c['control_weight']:g}): (a) smoother than (c): **{c['a_smoother_than_c']}**; "
            f"(c) smoother than (b): **{c['c_smoother_than_b']}**; (a) smoother than (b) at every R: "
            f"**{c['a_smoother_than_b_at_every_R']}**; (b) reaches the smoothness of (a) {there}: "
            f"b_needs_large_R = **{c['b_needs_large_R']}**. The jerk varies over the sweep by a factor "
            f"{c['jerk_ratio_over_R_sweep']['a']:.3g} for (a) and {c['jerk_ratio_over_R_sweep']['b']:.3g} for (b).")


def reference_floor(demos: Demos, task: DressingTask, dt_c: float) -> dict:
    """The noise-free demonstration at the mean pace (same hand): its jerk and peak speed, for scale."""
    jerks, peaks = [], []
    for n in range(demos.n_demos):
        x = dressing_ground_truth(demos.demo(n).s[0], task=task, option="dressing").demos.demo(0).x
        jerks.append(integrated_squared_jerk(x, demos.dt))
        peaks.append(float(demo_velocity(x, demos.dt).norm(dim=-1).max()))
    return {"jerk": stats(jerks), "peak_speed": stats(peaks)}


# ------------------------------------------------------------------ data


def dressing_task_3d() -> DressingTask:
    """The 3-D dressing layout (forward X, left Y, up Z) at the steady pace of the dressing experiment."""
    pace = synthetic_task(False)
    fields = ("rest_s", "reach_s", "dwell_s", "arm_s", "hold_s")
    return DressingTask.for_dim(3, **{f: getattr(pace, f) for f in fields})


def load_hmmr_plot(root: Path, scale: float = 0.01, dt: float = 0.05) -> Demos:
    """The recorded S-shapes ``TPGMM/hmmr_plot_{0..3}`` as world positions in metres (one frame, the world).

    Columns 0-1 are ξ in frame 0; its frame files give x = A ξ + b (A = I). Both frames are the
    same in every demo (one situation), so the second carries no extra information: one world frame
    (A = I, b = 0). Columns 4-5 (a constant point) are not used: the experiment has no sensory data.
    Units as in :func:`torchhsmm.data.load_pbdlib_test_wait`: cm to m, dt = 0.05 s.
    """
    folder = root / "TPGMM"
    xs, ss = [], []
    for n in range(4):
        data = np.load(folder / f"hmmr_plot_{n}.npy", allow_pickle=False)
        A = np.load(folder / f"hmmr_plot_tp_0_d_{n}_A.npy", allow_pickle=False)
        b = np.load(folder / f"hmmr_plot_tp_0_d_{n}_b.npy", allow_pickle=False)
        if data.ndim != 2 or data.shape[1] != 6 or A.shape != (2, 2) or b.shape != (2,):
            raise ValueError(f"{folder}: hmmr_plot_{n} has shape {data.shape} (expected (T, 6)), frame A "
                             f"{A.shape}, b {b.shape}")
        x = torch.as_tensor(data[:, :2] @ A.T + b, dtype=torch.float64) * scale
        xs.append(x)
        ss.append(torch.as_tensor(data[:, 4:6], dtype=torch.float64) * scale)
    eye = torch.eye(2, dtype=torch.float64).expand(4, 1, 2, 2).clone()
    return stack_demos(xs, ss, eye, torch.zeros(4, 1, 2, dtype=torch.float64), dt=dt)


# ------------------------------------------------------------------ figure


def figure(demos: Demos, rollouts: Dict[str, object], n: int, cfg: Settings, axes_idx, names, path: Path,
           title: str) -> None:
    """Fig. 13 layout: per variant, the two position profiles and the velocity of the second coordinate,
    with the retrieved targets (first planned step, ±2σ) and the demonstrations (grey); a fourth
    column shows the path in the plane of the two coordinates (Fig. 2)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    i, j = axes_idx
    d = demos.dim
    fig, axes = plt.subplots(len(VARIANTS), 4, figsize=(18, 3.2 * len(VARIANTS)), squeeze=False)
    for row, (v, (desc, _, _)) in enumerate(VARIANTS.items()):
        out = rollouts[v]
        t_plan = out.plan_t.numpy()
        target = out.targets[:, 0]
        std = out.target_cov[:, 0].diagonal(dim1=-2, dim2=-1).clamp(min=0).sqrt()
        for col, (k, name, what) in enumerate(((i, names[0], "position"), (j, names[1], "position"),
                                               (j, names[1], "velocity"))):
            ax = axes[row, col]
            for m in range(demos.n_demos):
                demo = demos.demo(m)
                t = np.arange(demo.x.shape[0]) * demos.dt
                y = demo.x[:, k] if what == "position" else demo_velocity(demo.x, demos.dt)[:, k]
                ax.plot(t, y, color="0.75", lw=0.8, label="demonstrations" if m == 0 else None)
            idx = k if what == "position" else d + k
            if idx < target.shape[-1]:
                mu, s = target[:, idx].numpy(), std[:, idx].numpy()
                ax.fill_between(t_plan, mu - 2 * s, mu + 2 * s, color="tab:orange", alpha=0.25, lw=0)
                ax.plot(t_plan, mu, color="tab:orange", lw=1.2, label="retrieved target (±2σ)")
            y = out.x[:, k] if what == "position" else out.v[:, k]
            ax.plot(out.t.numpy(), y.numpy(), color="tab:blue", lw=1.5, label="reproduction")
            for s_ in switch_ticks(out.states):
                ax.axvline(float(out.plan_t[s_]), color="0.85", lw=0.5, zorder=0)
            unit = "m" if what == "position" else "m/s"
            ax.set_ylabel(f"{name}{'' if what == 'position' else ' velocity'} [{unit}]")
            if row == 0:
                ax.set_title(f"{name} {what}")
        ax = axes[row, 3]
        for m in range(demos.n_demos):
            demo = demos.demo(m)
            ax.plot(demo.x[:, i], demo.x[:, j], color="0.75", lw=0.8)
        ax.plot(target[:, i].numpy(), target[:, j].numpy(), color="tab:orange", lw=1.2)
        ax.plot(out.x[:, i].numpy(), out.x[:, j].numpy(), color="tab:blue", lw=1.5)
        ax.set(xlabel=f"{names[0]} [m]", ylabel=f"{names[1]} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        if row == 0:
            ax.set_title("path")
        axes[row, 0].annotate(f"({v}) {desc}", (0.02, 0.9), xycoords="axes fraction", fontsize=9,
                              fontweight="bold")
    for ax in axes[-1, :3]:
        ax.set_xlabel("t [s]")
    axes[0, 2].legend(fontsize=7, loc="best")
    fig.suptitle(f"{title}: demo {n} reproduced from durations and transitions only, R = {cfg.control_weight:g} "
                 "(thin lines: state switches)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------ main


def _strip(res: dict) -> dict:
    """The JSON part of an evaluation: float keys of R written as strings."""
    return {split: {f"{R:g}": res[split][R] for R in res[split]} for split in ("train", "test")}


def run_dataset(demos: Demos, cfg: Settings, seed: int, label: str, workers: Optional[int] = None):
    res = evaluate(demos, cfg, seed, label, workers)
    out: dict = {}
    for group, split in (("claims", "train"), ("claims_leave_one_out", "test")):
        values, checked = claims(res, cfg, split)
        checked.record(out, group, extra=values)
    R0 = cfg.control_weight
    at_r0 = MEASURES + ("timing_oracle_rmse_cm",)  # the oracle is measured at the reference R only
    for m in at_r0:
        out[m] = {v: res["train"][R0][v][m]["mean"] for v in VARIANTS}
    out["leave_one_out"] = {m: {v: res["test"][R0][v][m]["mean"] for v in VARIANTS} for m in at_r0}
    out["by_control_weight"] = _strip(res)
    out["settings"] = {"n_states": cfg.n_states, "max_duration": cfg.max_duration, "n_restarts": cfg.restarts,
                       "horizon": cfg.horizon, "control_weight": R0, "r_sweep": list(cfg.r_sweep),
                       "reg_position_m": cfg.reg_motor, "reg_velocity_m_s": cfg.reg_velocity, "dt": demos.dt,
                       "n_demos": demos.n_demos, "reproduced_train_demos": res["train_demos"],
                       "leave_one_out_demos": res["leave_one_out_demos"],
                       "peak_window_s": PEAK_WINDOW_S}
    text = (f"### At the reference R = {R0:g}\n\n{main_table(res, cfg)}\n\n{claims_text(out['claims'], 'training')}\n\n"
            f"{claims_text(out['claims_leave_one_out'], 'leave-one-out')}\n\n"
            f"### Sweep of R, training set\n\n{sweep_table(res, cfg, 'train')}\n\n"
            f"### Sweep of R, leave-one-out\n\n{sweep_table(res, cfg, 'test')}")
    return out, text, res


def main(argv=None) -> dict:
    p = parser(__doc__.splitlines()[0], NAME)
    p.add_argument("--control-weight", type=float, default=1e-3, help="R of eq. 15 for the main comparison")
    add_workers_option(p)
    args = p.parse_args(argv)
    workers = workers_of(args)
    t0 = time.time()
    fit_warnings: List[str] = []
    torch.set_num_threads(1)
    quick = args.quick
    sweep = R_SWEEP_QUICK if quick else R_SWEEP
    metrics: dict = {"seed": args.seed, "quick": quick}
    sections = []
    args.out.mkdir(parents=True, exist_ok=True)

    # synthetic 3-D dressing, dressing option only (no sensory data)
    task = dressing_task_3d()
    g = torch.Generator().manual_seed(args.seed)
    demos = synthetic_dressing(3 if quick else 5, 0, task=task, generator=g).demos
    # K = 8: rest and hold one state each, the two movements about three each (enough for the
    # discrete variants to track the path, few enough that their steps show, as in Fig. 13)
    # --quick: one restart, a 0.5 s horizon, two demos reproduced and one left out, two values of R
    cfg = Settings(n_states=8, max_duration=duration_bound(demos), restarts=1 if quick else 8,
                   horizon=50 if quick else 100, control_weight=args.control_weight, r_sweep=sweep,
                   reproduce_train=[0, 1] if quick else None, loo=[0] if quick else None)
    print(f"synthetic 3-D dressing: {demos.n_demos} demonstrations, dt = {demos.dt} s, K = {cfg.n_states}")
    out, text, res = run_dataset(demos, cfg, args.seed, "synthetic", workers)
    fit_warnings.extend(res["notes"])
    floor = reference_floor(demos, task, demos.dt)
    out["noise_free_reference"] = floor
    text += (f"\n\nFor scale: the noise-free demonstration at the mean pace has an integrated squared jerk of "
             f"{floor['jerk']['mean']:.3g} m²/s⁵ (at the 100 Hz demo rate) and a peak speed of "
             f"{floor['peak_speed']['mean']:.3f} m/s.")
    metrics.update(out)
    sections.append(("Synthetic dressing (3-D, dressing option, no sensory data)", text))
    print("\n" + text)
    figure(demos, res["rollouts"][0], 0, cfg, (1, 2), ("Y", "Z"), args.out / "fig13_dressing.png",
           "synthetic dressing")

    # the recorded S-shapes of Fig. 2
    root = pbdlib_root()
    if quick:
        print("\n--quick: the recorded S-shapes are not run")
        metrics["pbdlib_hmmr_plot"] = {"skipped": "--quick"}
    elif root is None or not (root / "TPGMM" / "hmmr_plot_0.npy").is_file():
        reason = pbdlib_missing("TPGMM/hmmr_plot_*")
        print(f"\nskipped the recorded S-shapes: {reason}")
        metrics["pbdlib_hmmr_plot"] = {"skipped": reason}
    else:
        rec = load_hmmr_plot(root)
        rec_cfg = Settings(n_states=8, max_duration=duration_bound(rec), restarts=8, horizon=40,
                           control_weight=args.control_weight, r_sweep=sweep)
        print(f"\nrecorded S-shapes (pbdlib TPGMM/hmmr_plot): {rec.n_demos} demonstrations, dt = {rec.dt} s")
        rec_out, rec_text, rec_res = run_dataset(rec, rec_cfg, args.seed, "pbdlib", workers)
        fit_warnings.extend(rec_res["notes"])
        metrics["pbdlib_hmmr_plot"] = rec_out
        sections.append(("Recorded S-shapes, pbdlib TPGMM/hmmr_plot (Fig. 2)", rec_text))
        print("\n" + rec_text)
        figure(rec, rec_res["rollouts"][0], 0, rec_cfg, (0, 1), ("x", "y"), args.out / "fig13_s_shapes.png",
               "recorded S-shapes")
    metrics["fit_warnings"] = sorted(set(fit_warnings))
    metrics["seconds"] = time.time() - t0
    preface = ("Every demonstration is reproduced in its situation from durations and transitions only "
               "(policy mode time-only), on the training set (model learned from every demo) and by "
               "leave-one-out (model learned without it); mean ± std over demos. Position and velocity RMSE "
               "are time-aligned against the demo (its finite-difference velocity). Velocity peak: the "
               f"largest speed within {PEAK_WINDOW_S} s after a switch of the tracked state. Jerk: "
               "∫‖d³x/dt³‖² dt of the reproduced path at the planning steps. Stiffness: the mean spectral "
               "norm of the first-step K^P of eq. 16 (1 kg point mass). Claims are computed from the jerk "
               "means at the reference R.")
    write_outputs(args.out, metrics, preface + "\n\n" + "\n\n".join(f"## {t}\n\n{s}" for t, s in sections),
                  "Relative time against discrete states (Fig. 13)")
    print(f"\nresults in {args.out}/ ({metrics['seconds']:.0f} s)")
    return metrics


if __name__ == "__main__":
    main(sys.argv[1:])
