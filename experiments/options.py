"""Options chosen by sensing: the paper's Figs 5 and 6 (sec. 3.2), and the recorded pbdlib demos
with options (``HMR/test_HMR``, ``HMR/test_options``).

The sensorimotor HSMM (eq. 1) is learned by EM from unlabelled demonstrations of a task whose
situation decides which option the robot takes: reach a close or a far target along an S
(Fig. 5), go straight or around an obstacle (Fig. 6), go left or right (pbdlib). The forward
messages computed from the sensory reading (eq. 13, the "sensory-constant" prediction of
:class:`torchhsmm.policy.ReplanningPolicy`, filtering on the sensory reading alone as in Fig. 9)
should give the primitives that a situation's demonstrations never used a low probability, and
activate them where they were used.

For every demonstration: reproduced in its own situation (start, frames, sensory reading) by the
100 Hz receding-horizon policy on a point mass driven at 500 Hz, once with the model learned from
all demos (training set) and once with the model learned without it (leave-one-out). Measures:

* the option taken, read from the paths by the same rule for demo and reproduction (lobes of the
  S across the start-target line; a detour of more than half the avoidance depth off the
  start-goal line; the side the path ends on), never from labels given to the model;
* the final distance to the demo's end point (the target), the time-aligned RMSE and the
  timing-free path error (cm), and the obstacle clearance (cm, negative: a collision);
* the primitives used per situation (Viterbi occupancy of the training demos, ≥ 2 % of the
  situation's steps), and in each reproduction the largest forward-message mass on the primitives
  only *other* situations used (eq. 13 should keep it low), and the largest mass on the
  primitives only this situation used (they should be activated).

Settings (chosen by hand on seed 0 from a few fits, not swept): K = 8 for the S shape (each lobe
needs about one primitive; relative-time GMR makes a primitive's mean linear in φ), K = 5 for the
obstacle (with K = 4, two primitives per option as in the paper, the detour became two near-straight
segments and one training reproduction touched the obstacle; K = 6 gave one free demo a state of
its own), K = 6 for the pbdlib demos; k-means initialisation (time bins would
force one left-to-right sequence for every option); sensory σ of eq. 19 = 5 cm for the synthetic
tasks, below the 20 cm between situations (with 10 cm the first reading put up to 20 % of the
filtered mass on the other option's primitives), 10 cm for the recordings (objects spread over
about 30 cm within one option).

Known limitation, seen in the tables: the HSMM has no end state, and with a constant sensory
reading the filter's timing is open-loop, so a reproduction that outlasts its last primitive's
learned duration moves on to another primitive near the end, which shows in the final distance.

Run: ``python -m experiments.options [--quick] [--seed N] [--out DIR]``.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional

import torch
from tqdm.auto import tqdm

from torchhsmm.data import Demos
from torchhsmm.frames import frame_gaussians_to_world
from torchhsmm.online import Filter
from torchhsmm.plot import ellipse

from ._common import ClaimCheck, markdown_table, parser, pbdlib_missing, pbdlib_root, write_outputs
from ._harness import (Settings, add_workers_option, fit_skill, fit_skills, path_error_cm, reproduce_batch,
                       reproduce_oracle_batch, rmse_cm, workers_of)
from .tasks.options import (ObstacleTask, SShapeTask, clearance, count_lobes, detour_option, load_hmr_series,
                            obstacle_demos, s_shape_demos, side_option)

NAME = "options"
USED_FRACTION = 0.02   # a state is used in a situation if it covers >= 2 % of its demos' steps (Viterbi)
LOW_MASS = 0.05        # "low probability": the forward messages never put more than 5 % on those states
ACTIVE_MASS = 0.5      # "activated": the forward messages put more than half their mass on them at some tick
SHARE = 0.8            # a claim over reproductions holds when it holds in >= 80 % of them
NEAR_CM = 2.0          # "target reached": final distance below 2 cm


@dataclass
class TaskSetup:
    """One data set: its demos, how to read the option from a path, and the model settings."""

    name: str
    title: str
    demos: Demos
    situation: List[str]                    # per demo, for evaluation only (groups for usage)
    option: Callable[[torch.Tensor, int], str]   # (path (T, 2), demo index) -> option name
    cfg: Settings
    obstacle: Optional[torch.Tensor] = None  # (N, 2)
    radius: Optional[float] = None
    basic: Optional[str] = None              # the situation of the paper's panel (a): close / free
    extended: Optional[str] = None           # panel (b): far / blocked


def _duration_bound(demos: Demos, fraction: float) -> int:
    return int(fraction * int(demos.lengths.max())) + 10


def s_shape_setup(quick: bool, seed: int) -> TaskSetup:
    g = torch.Generator().manual_seed(seed)
    task = SShapeTask(dt=0.02) if quick else SShapeTask()
    od = s_shape_demos(3, 3, task=task, generator=g) if quick else s_shape_demos(4, 4, task=task, generator=g)
    threshold = 0.5 * task.amplitude
    option = lambda path, n: f"{count_lobes(path, od.start[n], od.goal[n], threshold)} lobes"
    cfg = Settings(n_states=8, max_duration=_duration_bound(od.demos, 0.6), reg_motor=0.01, reg_sensory=0.05,
                   restarts=2 if quick else 6, control_weight=1e-3, horizon=25 if quick else 50, init="kmeans")
    return TaskSetup("s_shape", "Fig. 5: S shape to a close or a far target", od.demos, od.situation, option, cfg,
                     basic="close", extended="far")


def obstacle_setup(quick: bool, seed: int) -> TaskSetup:
    g = torch.Generator().manual_seed(seed + 1)
    task = ObstacleTask(dt=0.02) if quick else ObstacleTask()
    od = obstacle_demos(3, 3, task=task, generator=g) if quick else obstacle_demos(4, 4, task=task, generator=g)
    threshold = 0.5 * task.detour
    option = lambda path, n: detour_option(path, od.start[n], od.goal[n], threshold)
    cfg = Settings(n_states=5, max_duration=_duration_bound(od.demos, 0.8), reg_motor=0.01, reg_sensory=0.05,
                   restarts=2 if quick else 6, control_weight=1e-3, horizon=25 if quick else 50, init="kmeans")
    return TaskSetup("obstacle", "Fig. 6: obstacle in front or beside", od.demos, od.situation, option, cfg,
                     obstacle=od.obstacle, radius=od.radius, basic="free", extended="blocked")


def pbdlib_setup(name: str, quick: bool) -> Optional[TaskSetup]:
    demos = load_hmr_series(name, pbdlib_root())
    if demos is None:
        return None
    if quick:  # every second step: a smoke run
        demos = Demos(demos.x[:, ::2], demos.s[:, ::2], (demos.lengths + 1) // 2, demos.A, demos.b, demos.labels,
                      2 * demos.dt)
    cfg = Settings(n_states=6, max_duration=_duration_bound(demos, 0.8), reg_motor=0.01, reg_sensory=0.1,
                   restarts=2 if quick else 6, control_weight=1e-3, horizon=20 if quick else 40, init="kmeans")
    titles = {"test_HMR": "pbdlib HMR/test_HMR: two options chosen by the object's side",
              "test_options": "pbdlib HMR/test_options: hand on the right or on the left"}
    return TaskSetup(f"pbdlib_{name}", titles[name], demos, list(demos.labels), lambda path, n: side_option(path), cfg)


# ------------------------------------------------------------------ fitting and evaluation


def fit(setup: TaskSetup, train: List[int], seed: int):
    """Sensorimotor HSMM (frames + sensory block) and its relative-time model on demos ``train``.

    Returns (model, phase, the training demos' observations, EM's warnings named by the data set).
    """
    return _unpack(setup, fit_skill(setup.demos, train, setup.cfg, seed=seed), train)


def _unpack(setup: TaskSetup, fitted, train: List[int]):
    """:func:`fit`'s tuple from a :class:`~experiments._harness.Fitted` on demos ``train``."""
    observations = fitted.model.demo_observations(setup.demos)
    ys = [observations[n] for n in train]
    return fitted.model, fitted.phase, ys, [f"{setup.name}: {m}" for m in fitted.notes]


def state_usage(model, ys: List[torch.Tensor], groups: List[str]) -> Dict[str, List[int]]:
    """Per situation, the states covering >= USED_FRACTION of its demos' steps on their Viterbi paths."""
    counts: Dict[str, torch.Tensor] = {}
    for y, grp in zip(ys, groups):
        path = model.viterbi(y).path
        c = torch.bincount(path, minlength=model.n_states).to(torch.float64)
        counts[grp] = counts.get(grp, torch.zeros_like(c)) + c
    return {grp: [k for k in range(model.n_states) if float(c[k] / c.sum()) >= USED_FRACTION]
            for grp, c in sorted(counts.items())}


def exclusive_states(usage: Dict[str, List[int]]) -> Dict[str, List[int]]:
    """Per situation, the states it uses and no other situation does."""
    return {g: sorted(set(u) - set().union(*[set(v) for h, v in usage.items() if h != g])) for g, u in usage.items()}


def planned_messages(model, s0: torch.Tensor, horizon: int) -> torch.Tensor:
    """Eq. 13 from the first reading: p(z_{1..horizon} | s_0), the sensory part held constant. (horizon, K)."""
    f = Filter(model, dims=model.sensory_dims, predict_dims=model.sensory_dims)
    f.step(s0)
    return f.predict(horizon, mode="sensory-constant")


def reproduce_many(setup: TaskSetup, fits, ns: List[int]) -> List[tuple]:
    """Every demo of ns reproduced in its situation, and along its own timing (the oracle), in two
    batched rollouts; fits: one (model, phase) pair, or one per demo (the folds). [((out, x), x_oracle)]."""
    runs = reproduce_batch(fits, setup.demos, ns, mode="sensory-constant", observe="sensory", cfg=setup.cfg)
    oracle = reproduce_oracle_batch(fits, setup.demos, ns, cfg=setup.cfg)
    return [(run, xo) for run, (_, xo) in zip(runs, oracle)]


def reproduce_one(setup: TaskSetup, model, phase, n: int, usage: Dict[str, List[int]], reproduced) -> dict:
    """Demo n reproduced in its situation (``reproduced``: its entry of :func:`reproduce_many`); the
    option, errors, clearance and eq. 13 masses."""
    demo = setup.demos.demo(n)
    (out, x), x_oracle = reproduced
    group = setup.situation[n]
    excl = exclusive_states(usage)
    others = sorted(set().union(*[set(v) for h, v in excl.items() if h != group]))
    own = excl.get(group, [])
    plan = planned_messages(model, demo.s[0], demo.x.shape[0])
    mass = lambda p, states: float(p[:, states].sum(-1).max()) if states else 0.0
    row = {
        "demo": n, "situation": group,
        "option_demo": setup.option(demo.x, n), "option_reproduction": setup.option(x, n),
        "final_distance_cm": 100 * float((x[-1] - demo.x[-1]).norm()),
        "rmse_cm": rmse_cm(x, demo.x), "path_error_cm": path_error_cm(x, demo.x),
        # the same model along the demo's own Viterbi timing (a left-out demo: its path under the fold's model)
        "timing_oracle_rmse_cm": rmse_cm(x_oracle, demo.x),
        "other_states": others, "own_states": own,
        "other_mass_filtered": mass(out.filtered, others), "other_mass_plan": mass(plan, others),
        "own_mass_filtered": mass(out.filtered, own) if own else None,
        "filtered": out.filtered, "plan": plan, "x": x,
    }
    row["option_correct"] = row["option_demo"] == row["option_reproduction"]
    if setup.obstacle is not None:
        row["clearance_cm"] = 100 * clearance(x, setup.obstacle[n], setup.radius)
        row["demo_clearance_cm"] = 100 * clearance(demo.x, setup.obstacle[n], setup.radius)
    return row


def evaluate(setup: TaskSetup, seed: int, loo: Optional[List[int]] = None, workers: Optional[int] = None) -> dict:
    """Training-set and leave-one-out reproductions of every demo (``loo``: which demos to leave out).

    Every fit is computed first, in :func:`~experiments._harness.fit_skills`'s pool of ``workers``."""
    N = setup.demos.n_demos
    loo = list(range(N)) if loo is None else loo
    everyone = list(range(N))
    trains = [everyone] + [[m for m in everyone if m != n] for n in loo]
    all_fits = fit_skills(setup.demos, trains, setup.cfg, seed=seed, workers=workers)
    bar = tqdm(total=1 + N + 2 * len(loo), desc=f"{setup.name}: fits and reproductions", leave=False)
    model, phase, ys, notes = _unpack(setup, all_fits[0], everyone)
    usage = state_usage(model, ys, setup.situation)
    bar.update(1)
    train = []
    for n, reproduced in zip(everyone, reproduce_many(setup, (model, phase), everyone)):  # one batched rollout
        train.append(reproduce_one(setup, model, phase, n, usage, reproduced))
        bar.update(1)
    folds = []  # every fold fitted first (all_fits), then the left-out demos reproduced together by their models
    for n, fold in zip(loo, all_fits[1:]):
        held = [m for m in everyone if m != n]
        m_loo, ph_loo, ys_loo, fold_notes = _unpack(setup, fold, held)
        notes.extend(fold_notes)
        folds.append((m_loo, ph_loo, state_usage(m_loo, ys_loo, [setup.situation[m] for m in held])))
        bar.update(1)
    test = []
    for n, (m_loo, ph_loo, usage_loo), reproduced in zip(loo, folds, reproduce_many(setup, [f[:2] for f in folds], loo)):
        test.append(reproduce_one(setup, m_loo, ph_loo, n, usage_loo, reproduced))
        bar.update(1)
    bar.close()
    return {"model": (model, phase), "usage": usage, "train": train, "test": test, "notes": notes}


def summarise(rows: List[dict], setup: TaskSetup) -> dict:
    """Per set (training / leave-one-out): shares, means and extremes over the reproductions."""
    mean = lambda v: float(torch.tensor(v, dtype=torch.float64).mean()) if v else None
    out = {
        "n": len(rows),
        "option_correct": mean([float(r["option_correct"]) for r in rows]),
        "final_distance_cm": {"mean": mean([r["final_distance_cm"] for r in rows]),
                              "max": max(r["final_distance_cm"] for r in rows)},
        "reached_share": mean([float(r["final_distance_cm"] < NEAR_CM) for r in rows]),
        "rmse_cm": mean([r["rmse_cm"] for r in rows]), "path_error_cm": mean([r["path_error_cm"] for r in rows]),
        "timing_oracle_rmse_cm": mean([r["timing_oracle_rmse_cm"] for r in rows]),
        "other_mass": {}, "own_mass": {},
    }
    for g in sorted(set(setup.situation)):
        mine = [r for r in rows if r["situation"] == g]
        if not mine:
            continue
        other = [max(r["other_mass_filtered"], r["other_mass_plan"]) for r in mine]
        out["other_mass"][g] = {"max": max(other), "low_share": mean([float(v < LOW_MASS) for v in other])}
        own = [r["own_mass_filtered"] for r in mine if r["own_mass_filtered"] is not None]
        if own:
            out["own_mass"][g] = {"min": min(own), "active_share": mean([float(v > ACTIVE_MASS) for v in own])}
    if setup.obstacle is not None:
        ext = [r["clearance_cm"] for r in rows if r["situation"] == setup.extended] or [r["clearance_cm"] for r in rows]
        out["clearance_cm"] = {"min": min(r["clearance_cm"] for r in rows), "min_blocked": min(ext),
                               "no_collision_share": mean([float(r["clearance_cm"] > 0) for r in rows])}
    return out


def claims(summary: dict, usage: Dict[str, List[int]], setup: TaskSetup) -> ClaimCheck:
    """The paper's statements as booleans computed from the numbers (criteria: module constants), with reasons."""
    c = ClaimCheck()
    n = summary["n"]
    c.compare("option_correct", "the reproduction takes the demonstration's option",
              f"the share of the {n} reproductions taking the demo's option", summary["option_correct"], ">=",
              "the criterion", SHARE)
    c.compare("target_reached", f"the reproduction ends within {NEAR_CM:g} cm of the demo's end",
              f"the share of the {n} reproductions ending within {NEAR_CM:g} cm (largest final distance "
              f"{summary['final_distance_cm']['max']:.2f} cm)", summary["reached_share"], ">=", "the criterion", SHARE)
    if setup.basic is not None:
        b, e = setup.basic, setup.extended
        nb, ne = len(usage.get(b, [])), len(usage.get(e, []))
        c.compare(f"fewer_primitives_when_{b}", f"fewer primitives are used when {b} than when {e}",
                  f"the number of primitives used when {b}", nb, "<", f"the number used when {e}", ne, fmt="d")
        if b in summary["other_mass"]:
            c.compare(f"unused_primitives_low_when_{b}", f"primitives unused when {b} keep a low probability",
                      f"the share of reproductions when {b} keeping others' primitives below {LOW_MASS} (largest "
                      f"mass {summary['other_mass'][b]['max']:.3f})", summary["other_mass"][b]["low_share"], ">=",
                      "the criterion", SHARE)
        if e in summary["own_mass"]:
            c.compare(f"extra_primitives_activated_when_{e}", f"the extra primitives are activated when {e}",
                      f"the share of reproductions when {e} putting more than {ACTIVE_MASS} on their own primitives "
                      f"(smallest mass {summary['own_mass'][e]['min']:.3f})", summary["own_mass"][e]["active_share"],
                      ">=", "the criterion", SHARE)
    elif not summary["other_mass"]:  # symmetric options, but no situation has primitives only the others use
        c.check("other_option_primitives_low", "each side keeps the other side's primitives at a low probability",
                True, "no situation has primitives that only the other situations use")
    else:  # symmetric options: each side keeps the other side's primitives low
        worst = min(summary["other_mass"], key=lambda g: summary["other_mass"][g]["low_share"])
        c.compare("other_option_primitives_low", "each side keeps the other side's primitives at a low probability",
                  f"the smallest share, over the situations ({worst}), of reproductions keeping the other side's "
                  f"primitives below {LOW_MASS}", summary["other_mass"][worst]["low_share"], ">=", "the criterion", SHARE)
    if setup.obstacle is not None:
        c.compare("no_collision", "no collision with the obstacle",
                  f"the share of reproductions clear of the obstacle (smallest clearance "
                  f"{summary['clearance_cm']['min']:.1f} cm)", summary["clearance_cm"]["no_collision_share"], ">=",
                  "the criterion", SHARE)
    return c


def _fmt(v, spec=".2f"):
    return "–" if v is None else format(v, spec)


def summary_table(res: dict, setup: TaskSetup) -> str:
    header = ["set", "option correct", "final distance [cm] mean / max", f"reached (< {NEAR_CM:g} cm)",
              "RMSE [cm]", "timing-oracle RMSE [cm]", "path error [cm]"]
    groups = sorted(set(setup.situation))
    header += [f"mass on others' MPs when {g} (max)" for g in groups]
    header += [f"mass on own MPs when {g} (min)" for g in groups]
    if setup.obstacle is not None:
        header += ["clearance [cm] min (blocked)"]
    rows = []
    for key, label in (("train_summary", "training set"), ("test_summary", "leave-one-out")):
        s = res[key]
        row = [label, f"{s['option_correct']:.0%} of {s['n']}",
               f"{s['final_distance_cm']['mean']:.2f} / {s['final_distance_cm']['max']:.2f}",
               f"{s['reached_share']:.0%}", _fmt(s["rmse_cm"]), _fmt(s["timing_oracle_rmse_cm"]),
               _fmt(s["path_error_cm"])]
        row += [_fmt(s["other_mass"].get(g, {}).get("max"), ".3f") for g in groups]
        row += [_fmt(s["own_mass"].get(g, {}).get("min"), ".3f") for g in groups]
        if setup.obstacle is not None:
            row += [f"{s['clearance_cm']['min_blocked']:.1f}"]
        rows.append(row)
    return markdown_table(header, rows)


def demo_table(rows: List[dict], setup: TaskSetup) -> str:
    header = ["demo", "situation", "option (demo → reproduction)", "final distance [cm]", "RMSE [cm]",
              "timing-oracle RMSE [cm]", "mass on others' MPs (filter / plan)", "mass on own MPs"]
    if setup.obstacle is not None:
        header += ["clearance [cm] (demo)"]
    out = []
    for r in rows:
        row = [r["demo"], r["situation"], f"{r['option_demo']} → {r['option_reproduction']}" +
               ("" if r["option_correct"] else " ✗"), f"{r['final_distance_cm']:.2f}", f"{r['rmse_cm']:.2f}",
               f"{r['timing_oracle_rmse_cm']:.2f}", f"{r['other_mass_filtered']:.3f} / {r['other_mass_plan']:.3f}", _fmt(r["own_mass_filtered"], ".3f")]
        if setup.obstacle is not None:
            row += [f"{r['clearance_cm']:.1f} ({r['demo_clearance_cm']:.1f})"]
        out.append(row)
    return markdown_table(header, out)


def _public(rows: List[dict]) -> List[dict]:
    return [{k: v for k, v in r.items() if k not in ("filtered", "plan", "x")} for r in rows]


def run_task(setup: TaskSetup, seed: int, out: Path, loo: Optional[List[int]] = None, workers: Optional[int] = None):
    """Evaluate one data set, print its tables, draw its figure; returns (metrics, markdown, EM's warnings)."""
    t0 = time.time()
    res = evaluate(setup, seed, loo, workers)
    res["train_summary"] = summarise(res["train"], setup)
    res["test_summary"] = summarise(res["test"], setup)
    usage = res["usage"]
    checked = claims(res["test_summary"], usage, setup)
    cl, cl_train = checked.holds, claims(res["train_summary"], usage, setup).holds
    text = summary_table(res, setup)
    text += "\n\nPrimitives used per situation (training model, Viterbi): " + "; ".join(
        f"{g}: {v}" for g, v in usage.items())
    text += "\n\nLeave-one-out, per demo:\n\n" + demo_table(res["test"], setup)
    text += "\n\nTraining set, per demo:\n\n" + demo_table(res["train"], setup)
    text += "\n\nClaims (leave-one-out / training): " + ", ".join(
        f"`{k}` {cl[k]} / {cl_train[k]}" for k in cl)
    print(f"\n{setup.title}\n{text}")
    figure = f"{setup.name}.png"
    _figure(setup, res, out / figure)
    metrics = {
        "n_demos": setup.demos.n_demos, "situations": setup.situation, "dt": setup.demos.dt,
        "n_states": setup.cfg.n_states, "max_duration": setup.cfg.max_duration, "n_restarts": setup.cfg.restarts,
        "init": setup.cfg.init, "reg_motor_m": setup.cfg.reg_motor, "reg_sensory_m": setup.cfg.reg_sensory,
        "control_weight": setup.cfg.control_weight, "horizon": setup.cfg.horizon,
        "states_used": usage, "exclusive_states": exclusive_states(usage),
        "train": res["train_summary"], "leave_one_out": res["test_summary"],
        "train_per_demo": _public(res["train"]), "leave_one_out_per_demo": _public(res["test"]),
        "claims": cl, "claims_training": cl_train, "claim_names": checked.names, "claim_reasons": checked.reasons,
        "figure": figure, "seconds": time.time() - t0,
    }
    return metrics, text, res["notes"]


CRITERIA = (f"Criteria: a state is *used* in a situation when it covers ≥ {USED_FRACTION:.0%} of that situation's "
            f"training demos' steps (Viterbi); *others' MPs* are the states only other situations use, *own MPs* "
            f"those only this situation uses. Their mass is the largest, over the reproduction, of the summed "
            f"forward messages (filtered on the sensory reading, and the eq. 13 plan from the first reading over "
            f"the demo's length). *Low*: < {LOW_MASS}; *activated*: > {ACTIVE_MASS}; a claim over reproductions "
            f"holds when it holds in ≥ {SHARE:.0%} of them; *reached*: final distance < {NEAR_CM:g} cm to the "
            f"demo's end; *option correct*: the option read from the reproduced path equals the one read from "
            f"the demo's path.")


def main(argv=None) -> dict:
    p = parser(__doc__.splitlines()[0], NAME)
    add_workers_option(p)
    args = p.parse_args(argv)
    workers = workers_of(args)
    t0 = time.time()
    fit_warnings: List[str] = []
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    quick = args.quick
    metrics: dict = {"seed": args.seed, "quick": quick}
    sections = []
    claims_all: Dict[str, dict] = {}
    for make in (s_shape_setup, obstacle_setup):
        setup = make(quick, args.seed)
        loo = _quick_loo(setup) if quick else None
        m, text, notes = run_task(setup, args.seed, args.out, loo, workers)
        fit_warnings.extend(notes)
        metrics[setup.name] = m
        claims_all[setup.name] = m["claims"]
        sections.append((setup.title, text))
    if pbdlib_root() is None:
        reason = pbdlib_missing()
        print(f"\nskipped the recorded demos: {reason}")
        metrics["pbdlib"] = {"skipped": reason}
        sections.append(("recorded pbdlib demos", f"Skipped: {reason}."))
    else:
        for name in (["test_HMR"] if quick else ["test_HMR", "test_options"]):
            setup = pbdlib_setup(name, quick)
            # quick: one left out
            m, text, notes = run_task(setup, args.seed, args.out, [0] if quick else None, workers)
            fit_warnings.extend(notes)
            metrics[setup.name] = m
            claims_all[setup.name] = m["claims"]
            sections.append((setup.title, text))
        if quick:
            sections.append(("pbdlib HMR/test_options", "Skipped in --quick."))
    metrics["claims"] = claims_all
    # the index's dotted names: <data set>.<claim>
    metrics["claim_names"] = {f"{g}.{k}": v for g in claims_all for k, v in metrics[g]["claim_names"].items()}
    metrics["claim_reasons"] = {f"{g}.{k}": v for g in claims_all for k, v in metrics[g]["claim_reasons"].items()}
    metrics["fit_warnings"] = sorted(set(fit_warnings))
    metrics["seconds"] = time.time() - t0
    body = CRITERIA + "\n\n" + "\n\n".join(f"## {t}\n\n{s}" for t, s in sections)
    write_outputs(args.out, metrics, body, "Options chosen by sensing (Figs 5 and 6)")
    print(f"\nresults in {args.out}/ ({metrics['seconds']:.0f} s)")
    return metrics


def _quick_loo(setup: TaskSetup) -> List[int]:
    """One left-out demo per situation: enough for a smoke run."""
    return sorted({setup.situation.index(g) for g in set(setup.situation)})


# ------------------------------------------------------------------ figures


def _figure(setup: TaskSetup, res: dict, path: Path) -> None:
    """Demos and states | panel (a) | panel (b): top the paths, bottom the forward messages over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model, _ = res["model"]
    demos = setup.demos
    groups = [setup.basic, setup.extended] if setup.basic else sorted(set(setup.situation))
    picks = [setup.situation.index(g) for g in groups]
    colors = plt.cm.tab10.colors
    fig, axes = plt.subplots(2, 1 + len(picks), figsize=(5.5 * (1 + len(picks)), 7.5),
                             gridspec_kw={"height_ratios": [2, 1]}, squeeze=False)
    # demos, coloured by situation, with the state Gaussians in the robot frame
    ax = axes[0, 0]
    means, covs = model.frame_gaussians()
    line_colors = {g: c for g, c in zip(groups, ("tab:blue", "tab:orange", "tab:green", "tab:red"))}
    for n in range(demos.n_demos):
        d = demos.demo(n)
        ax.plot(d.x[:, 0], d.x[:, 1], color=line_colors.get(setup.situation[n], "0.5"), lw=1)
        ax.plot(*d.s[0].tolist(), "o", color=line_colors.get(setup.situation[n], "0.5"), ms=4)
    b0 = demos.b[0, 0]
    for k in range(model.n_states):
        ellipse(ax, (means[k, 0] + b0)[:2], covs[k, 0][:2, :2], colors[k % 10], alpha=0.25, n_std=2.0)
        ax.annotate(str(k), (means[k, 0] + b0).tolist(), color=colors[k % 10])
    ax.set(title=f"demonstrations ({', '.join(groups)}) and states (robot frame)", xlabel="x [m]", ylabel="y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    # state usage per situation
    ax = axes[1, 0]
    width = 0.8 / len(groups)
    for i, g in enumerate(groups):
        ys = [y for y, s in zip(model.demo_observations(demos), setup.situation) if s == g]
        occ = sum(torch.bincount(model.viterbi(y).path, minlength=model.n_states) for y in ys).to(torch.float64)
        ax.bar(torch.arange(model.n_states) + i * width, (occ / occ.sum()).tolist(), width=width,
               color=line_colors.get(g), label=g)
    ax.set(xlabel="state", ylabel="share of steps (Viterbi)", title="primitives used per situation")
    ax.legend(fontsize=8)
    rows = {r["demo"]: r for r in res["train"]}
    for col, (g, n) in enumerate(zip(groups, picks), start=1):
        r, d = rows[n], demos.demo(n)
        ax = axes[0, col]
        world = frame_gaussians_to_world(means, covs, d.A, d.b)
        like = model.sensory_log_emissions(d.s[:1]).squeeze(0)
        weight = (like - like.max()).exp()  # transparency: the sensory likelihood of eq. 13
        for k in range(model.n_states):
            ellipse(ax, world.loc[k][:2], world.cov[k][:2, :2], colors[k % 10],
                    alpha=0.05 + 0.45 * float(weight[k]), n_std=2.0)
        ax.plot(d.x[:, 0], d.x[:, 1], "k--", lw=1, label="demonstration")
        ax.plot(r["x"][:, 0], r["x"][:, 1], "r", lw=1.5, label="reproduction")
        if setup.obstacle is not None:
            import matplotlib.patches as patches

            ax.add_patch(patches.Circle(setup.obstacle[n].tolist(), setup.radius, color="0.3", alpha=0.6))
        else:
            ax.plot(*d.s[0].tolist(), "ko", label="object / target")
        ax.set(title=f"({chr(96 + col)}) {g}: demo {n}, option {r['option_reproduction']}", xlabel="x [m]",
               ylabel="y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
        ax = axes[1, col]
        t = torch.arange(r["filtered"].shape[0]) * demos.dt
        for k in range(model.n_states):
            ax.plot(t, r["filtered"][:, k], color=colors[k % 10], label=f"state {k}")
            ax.plot(t[1:] if len(t) > 1 else t, r["plan"][: max(len(t) - 1, 1), k], color=colors[k % 10], ls=":",
                    lw=0.8)
        ax.set(xlabel="t [s]", ylabel="forward messages", ylim=(-0.05, 1.05),
               title="filtered (solid), eq. 13 plan from t = 0 (dotted)")
    axes[1, -1].legend(fontsize=7, ncol=2)
    fig.suptitle(setup.title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
