"""Synthetic dressing task: the paper's Table 1 and Fig. 7-9 (sec. 4.1), and the same pipeline on
the recorded pbdlib demonstrations ``HMR/test_wait`` (reach vs wait).

Demonstrations show two options that are not labelled for learning: dressing (bring the sleeve
opening to the hand, then move along the arm to the shoulder) when the hand is within reach, and
waiting when it is not. Frames: the robot base (j = 1) and the hand (j = 2); sensory data: the
hand position. Two models are learned from the same demonstrations:

* only motor: the HSMM over the frame blocks alone, reproduced from durations and transitions
  only ("time-only": p(ξ | t)). Without sensing it cannot choose an option;
* sensorimotor: the HSMM of eq. 1 with the sensory block, reproduced with the forward variable
  computed from the hand observation (eq. 13, Fig. 9), predicting with the sensory reading held
  constant. A third row filters on the robot's own position too (``observe="sensorimotor"``).

Both rows always learn from the same demonstrations, under two protocols reported side by side:
(i) ``all_demos``: all demos, dressing and waiting (the paper's setting; the only-motor model then
mixes the options and cannot wait), (ii) ``dressing_only``: the dressing demos only (the option
Table 1 scores). metrics.json keeps its top-level keys for protocol (i) and holds both under
``protocols``. Leave-one-out leaves every demo of the pool out in turn, waiting demos included:
a left-out dressing demo is scored by RMSE, a left-out waiting demo by how far the robot moves.

Each dressing demonstration is reproduced in its own situation (hand position, frames, start)
with the 100 Hz receding-horizon policy (relative-time GMR, minimal-intervention LQT) on a point
mass driven at 500 Hz; the RMSE against the demonstration is reported on the training set and by
leave-one-out (mean ± std over demos, cm). For the waiting demonstrations the table reports how
far the robot travels from its start. Beside each RMSE, the timing oracle
(:func:`experiments._harness.reproduce_oracle`): the same model reproducing the demo along the
demo's own Viterbi states and φ (by leave-one-out, the left-out demo's path under the fold's
model), so that the table separates timing from spatial error.

Run: ``python -m experiments.dressing [--quick] [--seed N] [--out DIR] [--demos FILE.npz] [--workers N]``
(``FILE.npz`` in the format of :mod:`torchhsmm.data.npz`; ``--workers``: processes for the fits,
default :func:`experiments._harness.workers_of`: the CPUs, at most 2, and 1 (in this process)
for ``--quick``; the numbers do not depend on it). metrics.json holds the run's wall time as
``seconds``, and for the main job (``make run``: full settings, the built-in data) also as
``main_job_s``, which ``benchmarks/main_job.py`` reads.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import torch
from torch import Tensor
from tqdm.auto import tqdm

from torchhsmm.data import Demos, load_demos_npz, load_pbdlib_test_wait
from torchhsmm.plot import ellipse, state_colors, state_key
from torchhsmm.structure import analyse, format_route

from ._common import markdown_table, parser, pbdlib_missing, pbdlib_root, write_outputs
from ._harness import (Settings, add_workers_option, duration_bound, end_pools, leave_one_out, path_error_cm,
                       reproduce, reproduce_batch, reproduce_oracle_batch, rmse_cm, stats, submit_fits,
                       waiting_displacement_cm, workers_of)
from .tasks.dressing import DressingTask, dressing_ground_truth, synthetic_dressing

NAME = "dressing"
VARIANTS = {
    # name: (uses sensory block, policy mode, what the filter observes)
    "only_motor": (False, "time-only", "sensorimotor"),
    "sensorimotor": (True, "sensory-constant", "sensory"),
    "sensorimotor_robot_feedback": (True, "sensory-constant", "sensorimotor"),
}
ROW_NAMES = {
    "only_motor": "only motor",
    "sensorimotor": "sensorimotor",
    "sensorimotor_robot_feedback": "sensorimotor, filter also on robot position",
}
PAPER_TABLE1 = {"only_motor": ("1.37 ± 0.21", "1.51 ± 0.16"), "sensorimotor": ("1.26 ± 0.31", "1.48 ± 0.21")}


# Restart selection of the main job. Measured on the synthetic data (sensorimotor, leave-one-out of
# dressing demo 0): "likelihood" 7.21 cm, "heldout" with 4 folds 10.06 cm (its full-data fit chose
# the same restart), at four times the fitting cost; so the default stays "likelihood".
DEFAULT_SELECT = "likelihood"
# E-step emission weight (HSMM.fit emission_weight=): "auto" (w = K / mean demo length). Measured by
# experiments/stream_weights.py, leave-one-out RMSE: synthetic dressing, 3 seeds, sensorimotor (i)
# 8.01 ± 1.96 (w = 1) → 2.69 ± 0.14 cm, only motor (ii) 4.97 ± 0.15 → 2.79 ± 0.06; pbdlib test_wait
# (i) 12.28 → 11.60, (ii) 13.89 → 11.15.
EMISSION_WEIGHT = "auto"
DEFAULT_FOLDS = 4  # folds of the held-out selection (leave-one-out inside leave-one-out costs N - 1 fits per fit)
PROTOCOLS = {
    # name: (which demos both models learn from, description for the tables)
    "all_demos": ("all", "both models learn from all demos, dressing and waiting (the only-motor model cannot wait)"),
    "dressing_only": ("dressing", "both models learn from the dressing demos only"),
}


def structure_summary(model, res, ys: List[Tensor], train: List[int]) -> dict:
    """What EM chose (:func:`torchhsmm.structure.analyse`): the restart, each demo's state sequence,
    the states only one demo uses (per-demo branches), broad or bimodal durations, the routes.

    Per-demo branches and broad durations are the overfitting that costs leave-one-out accuracy.
    ``res``: the model's :class:`~torchhsmm.em.FitResult` (None: unknown).
    """
    h = model  # the model is the HSMM
    st = analyse(h, ys)
    return {
        "restart": None if res is None else res.best,
        "heldout_log_likelihood": None if res is None or res.heldout is None else res.heldout.total.tolist(),
        "training_log_likelihood": None if res is None else res.log_likelihood.tolist(),
        "state_sequences": {str(n): seq for n, seq in zip(train, st.sequences)},
        "single_demo_states": sorted(k for states in st.branches.values() for k in states),
        "branches": {str(train[n]): states for n, states in st.branches.items()},
        "broad_duration_states": st.broad, "bimodal_duration_states": st.bimodal,
        "routes": [[format_route(route), [train[n] for n in demos]] for route, demos in st.routes],
        "duration_mean_steps": [round(float(v), 1) for v in h.dur_mean],
        "duration_std_steps": [round(float(v), 1) for v in h.dur_std],
        "censored_only_states": h.censored_only_states,
        "describe": st.describe(),
    }

def _pool_and_loo(demos: Demos, protocol: str, loo: Optional[List[int]]):
    """(labels, dressing demos, waiting demos, the protocol's training pool, the demos left out)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {list(PROTOCOLS)}; got {protocol!r}")
    labels = demos.labels or ["dressing"] * demos.n_demos
    dressing = [n for n in range(demos.n_demos) if labels[n] == "dressing"]
    waiting = [n for n in range(demos.n_demos) if labels[n] == "waiting"]
    if not dressing:
        raise ValueError("the demonstrations contain no 'dressing' demo to reproduce (labels: "
                         f"{sorted(set(labels))})")
    pool = list(range(demos.n_demos)) if PROTOCOLS[protocol][0] == "all" else dressing
    return labels, dressing, waiting, pool, (pool if loo is None else loo)


def submit_evaluation_fits(demos: Demos, cfg: Settings, seed: int, protocol: str = "all_demos",
                           loo: Optional[List[int]] = None, variants=VARIANTS, workers: Optional[int] = None):
    """Every fit :func:`evaluate` needs (both models on the pool and on each leave-one-out fold),
    handed to the pool now (:func:`~experiments._harness.submit_fits`): pass the result to
    :func:`evaluate` as ``fits``. Returns (jobs: (model key, sensory, training set) per fit, pending fits)."""
    _, _, _, pool, loo = _pool_and_loo(demos, protocol, loo)
    jobs = list(dict.fromkeys((("sm" if sensory else "mo"), sensory, tuple(train))
                              for sensory in dict.fromkeys(v[0] for v in variants.values())
                              for train in [pool] + [[m for m in pool if m != n] for n in loo]))
    return jobs, submit_fits(demos, [t for _, _, t in jobs], cfg, seed=seed, sensory=[s for _, s, _ in jobs],
                             workers=workers)


def evaluate(demos: Demos, cfg: Settings, seed: int, protocol: str = "all_demos", loo: Optional[List[int]] = None,
             label: str = "", variants=VARIANTS, workers: Optional[int] = None, fits=None) -> dict:
    """Table 1 numbers for one data set under one protocol (:data:`PROTOCOLS`).

    Training set: every dressing demo reproduced by the models fitted on the protocol's pool;
    every waiting situation scored by how far the robot moves. Leave-one-out: each demo of
    ``loo`` (default: the whole pool, waiting demos included) left out in turn; a dressing demo is
    scored by RMSE, a waiting one by the displacement. The leave-one-out fits are shared by the
    rows that use the same model.

    Every fit (both models on the pool and on each leave-one-out fold) is computed first, in
    :func:`~experiments._harness.fit_skills`'s pool of ``workers`` processes (None: the default,
    1: in this process); the reproductions follow. ``fits``: those fits already handed to the pool
    by :func:`submit_evaluation_fits` with the same arguments (so that they ran while the caller
    reproduced something else). Each fit has its own seeded generator, so the numbers do not
    depend on ``workers`` nor on when the fits ran.
    """
    labels, dressing, waiting, pool, loo = _pool_and_loo(demos, protocol, loo)
    fitted, loo_fits, oracles = {}, {}, {}
    notes: List[str] = []  # EM's warnings over every fit of this evaluation
    results: Dict[str, dict] = {}

    def oracle_cms(key, trains, fits, ns):
        """Timing-oracle RMSE of each demo of ns under its model (fits[i], fitted on trains[i]), one per
        model, not per policy row (the oracle ignores the policy mode); the missing ones in one batched rollout."""
        todo = [i for i, n in enumerate(ns) if (key, tuple(trains[i]), n) not in oracles]
        if todo:
            xs = reproduce_oracle_batch([(fits[i].model, fits[i].phase) for i in todo], demos, [ns[i] for i in todo],
                                        cfg=cfg)
            for i, (_, x) in zip(todo, xs):
                oracles[(key, tuple(trains[i]), ns[i])] = rmse_cm(x, demos.demo(ns[i]).x)
        return [oracles[(key, tuple(trains[i]), n)] for i, n in enumerate(ns)]

    # every fit first, in a pool: (model key, training set) -> Fitted, looked up by the loops below
    started = time.perf_counter()
    jobs, pending = fits or submit_evaluation_fits(demos, cfg, seed, protocol, loo, variants, workers)
    fit_bar = tqdm(total=len(jobs), desc=f"{label} {protocol}: fits", leave=False)
    fits = pending.result(progress=lambda: fit_bar.update(1))
    fit_bar.close()
    computed = {(key, train): f for (key, _, train), f in zip(jobs, fits)}
    fits_done = time.perf_counter()

    bar = tqdm(total=len(variants) * (1 + len(loo)), desc=f"{label} {protocol}: reproductions", leave=False)
    for name, (sensory, mode, observe) in variants.items():
        key = "sm" if sensory else "mo"
        if key not in fitted:
            fitted[key] = computed[(key, tuple(pool))]
            notes.extend(fitted[key].notes)
        model, phase = fitted[key].model, fitted[key].phase
        # every training situation (dressing and waiting) in one batched rollout
        xs = [x for _, x in reproduce_batch((model, phase), demos, dressing + waiting, mode=mode, observe=observe,
                                            cfg=cfg)]
        train_err = [rmse_cm(x, demos.demo(n).x) for n, x in zip(dressing, xs)]
        train_path = [path_error_cm(x, demos.demo(n).x) for n, x in zip(dressing, xs)]
        train_oracle = oracle_cms(key, [pool] * len(dressing), [fitted[key]] * len(dressing), dressing)
        wait_disp = [waiting_displacement_cm(x) for x in xs[len(dressing):]]
        bar.update(1)

        def fit(train, key=key):  # the fold fitted in the pool; its notes counted once
            cache = (key, tuple(train))
            if cache not in loo_fits:
                loo_fits[cache] = computed[cache]
                notes.extend(loo_fits[cache].notes)
            return loo_fits[cache]

        # every fold fitted first, then the left-out demos reproduced by their folds' models in one batched
        # rollout (leave_one_out's order; the fold of demo n never saw it)
        trains = [[m for m in pool if m != n] for n in loo]
        folds = leave_one_out(pool, loo, fit, lambda fitted_fold, n: fitted_fold, progress=lambda: bar.update(1))
        xs = [x for _, x in reproduce_batch([(f.model, f.phase) for f in folds], demos, loo, mode=mode,
                                            observe=observe, cfg=cfg)]
        left_dressing = [i for i, n in enumerate(loo) if labels[n] != "waiting"]
        fold_oracle = dict(zip(left_dressing, oracle_cms(key, [trains[i] for i in left_dressing],
                                                         [folds[i] for i in left_dressing],
                                                         [loo[i] for i in left_dressing])))
        scores = [("waiting", waiting_displacement_cm(x)) if labels[n] == "waiting" else
                  ("dressing", (rmse_cm(x, demos.demo(n).x), path_error_cm(x, demos.demo(n).x), fold_oracle[i]))
                  for i, (n, x) in enumerate(zip(loo, xs))]
        test_err = [v[0] for kind, v in scores if kind == "dressing"]
        test_path = [v[1] for kind, v in scores if kind == "dressing"]
        test_oracle = [v[2] for kind, v in scores if kind == "dressing"]
        test_wait = [v for kind, v in scores if kind == "waiting"]
        results[name] = {
            "train": stats(train_err), "test": stats(test_err) if test_err else None,
            "path_train": stats(train_path), "path_test": stats(test_path) if test_path else None,
            "oracle_train": stats(train_oracle), "oracle_test": stats(test_oracle) if test_oracle else None,
            "oracle_train_per_demo": train_oracle, "oracle_test_per_demo": test_oracle,
            "train_per_demo": train_err, "test_per_demo": test_err,
            "waiting_displacement_cm": max(wait_disp) if wait_disp else None,
            "waiting_displacement_per_demo": wait_disp,
            "waiting_displacement_loo_cm": max(test_wait) if test_wait else None,
            "waiting_displacement_loo_per_demo": test_wait,
        }
    bar.close()
    # fits: the wait for them here (less than their run time when they were submitted earlier)
    seconds = {"fits": fits_done - started, "reproductions": time.perf_counter() - fits_done, "n_fits": len(jobs)}

    def ys_of(m):
        observations = m.demo_observations(demos)
        return [observations[n] for n in pool]

    return {
        "protocol": protocol, "protocol_description": PROTOCOLS[protocol][1], "training_demos": pool,
        "rmse_cm": {k: {"train": v["train"], "test": v["test"]} for k, v in results.items()},
        "waiting_displacement_cm": {k: v["waiting_displacement_cm"] for k, v in results.items()},
        "waiting_displacement_loo_cm": {k: v["waiting_displacement_loo_cm"] for k, v in results.items()},
        "path_error_cm": {k: {"train": v["path_train"], "test": v["path_test"]} for k, v in results.items()},
        # the same models following each demo's own Viterbi timing: the spatial part of the RMSE
        "timing_oracle_rmse_cm": {k: {"train": v["oracle_train"], "test": v["oracle_test"]} for k, v in results.items()},
        "loo_rmse_over_timing_oracle": {k: (v["test"]["mean"] / v["oracle_test"]["mean"] if v["test"] else None)
                                        for k, v in results.items()},
        "per_demo": {k: {kk: v[kk] for kk in ("train_per_demo", "test_per_demo", "waiting_displacement_per_demo",
                                               "waiting_displacement_loo_per_demo", "oracle_train_per_demo",
                                               "oracle_test_per_demo")}
                     for k, v in results.items()},
        "structure": {k: structure_summary(f.model, f.fit_result, ys_of(f.model), pool) for k, f in fitted.items()},
        "n_states": cfg.n_states, "max_duration": cfg.max_duration, "n_restarts": cfg.restarts, "init": cfg.init,
        "select": cfg.select, "folds": cfg.folds,
        "reg_motor_m": cfg.reg_motor, "reg_sensory_m": cfg.reg_sensory, "control_weight": cfg.control_weight,
        "dressing_demos": dressing, "waiting_demos": waiting, "leave_one_out_demos": loo, "dt": demos.dt,
        "models": fitted, "notes": notes,
        "timing_s": seconds,  # wall time waiting for the fits (in the pool) and of the reproductions after
    }


def timing_floor_cm(demos: Demos, task: DressingTask) -> dict:
    """RMSE of the noise-free path at the mean pace against each dressing demo (same hand).

    What a reproduction that follows the mean phase durations perfectly would score: the part of
    the time-aligned RMSE that comes from the demonstrator's timing, not from the model.
    """
    errs = []
    for n in range(demos.n_demos):
        if demos.labels[n] != "dressing":
            continue
        demo = demos.demo(n)
        truth = dressing_ground_truth(demo.s[0], task=task, option="dressing").demos.demo(0).x
        T = max(truth.shape[0], demo.x.shape[0])
        pad = lambda x: torch.cat([x, x[-1:].expand(T - x.shape[0], -1)])  # hold the last point
        errs.append(rmse_cm(pad(truth), pad(demo.x)))
    return stats(errs)


def _cell(st) -> str:
    return "–" if st is None else f"{st['mean']:.2f} ± {st['std']:.2f}"


def table(res: dict, paper: bool) -> str:
    """Table 1 layout (time-aligned RMSE) under one protocol, the waiting displacement and the path error."""
    rows = []
    for name in res["rmse_cm"]:
        r, pth = res["rmse_cm"][name], res["path_error_cm"][name]
        o = res["timing_oracle_rmse_cm"][name]
        w, wl = res["waiting_displacement_cm"][name], res["waiting_displacement_loo_cm"][name]
        row = [ROW_NAMES[name], _cell(r["train"]), _cell(r["test"]), _cell(o["train"]), _cell(o["test"])]
        if paper:
            row += list(PAPER_TABLE1.get(name, ("–", "–")))
        row += ["–" if w is None else f"{w:.1f}", "–" if wl is None else f"{wl:.1f}",
                f"{pth['train']['mean']:.2f} / " + ("–" if pth["test"] is None else f"{pth['test']['mean']:.2f}")]
        rows.append(row)
    header = ["RMSE [cm]", "training set", "testing set (leave-one-out)", "timing oracle: training",
              "timing oracle: testing"]
    if paper:
        header += ["paper: training", "paper: testing"]
    header += ["waiting: largest displacement [cm] train", "leave-one-out", "path error [cm] train / test"]
    return (f"Protocol: {res['protocol_description']}; restarts chosen by {res['select']!r}. Timing oracle: the "
            "same model following the demo's own Viterbi states and φ (spatial error only).\n\n"
            + markdown_table(header, rows))


def synthetic_task(quick: bool) -> DressingTask:
    """The paper's layout (Fig. 7); the demonstrator keeps a steady pace (phase times ±5 %)."""
    return DressingTask(reach_s=(0.95, 1.05), dwell_s=(0.18, 0.22), arm_s=(0.85, 0.95), rest_s=(0.15, 0.2),
                        hold_s=(0.08, 0.12))


def fail_on_notes(notes: List[str]) -> None:
    """An experiment run stops on an EM warning instead of turning it into text (after writing its outputs)."""
    if notes:
        raise RuntimeError(f"EM warned {len(notes)} time(s) during the run, e.g.: {notes[0]} "
                           "(all of them are in metrics.json under fit_warnings)")


def _headline(res: dict) -> dict:
    """The keys metrics.json has always had (rmse_cm, waiting_displacement_cm, ...) from one protocol."""
    return {k: v for k, v in res.items() if k not in ("models", "notes")}


def main(argv=None) -> dict:
    try:
        return _main(argv)
    except BaseException:  # an error or Ctrl-C with fits still queued: end the workers now, not after them
        end_pools()
        raise


def _main(argv=None) -> dict:
    p = parser(__doc__.splitlines()[0], NAME)
    p.add_argument("--demos", type=Path, default=None, help="your own demonstrations (.npz, see torchhsmm.data.npz)")
    p.add_argument("--select", choices=("likelihood", "heldout"), default=DEFAULT_SELECT,
                   help=f"how EM's restarts are chosen (HSMM.fit select=; default {DEFAULT_SELECT})")
    add_workers_option(p)
    args = p.parse_args(argv)
    workers = workers_of(args)
    t0 = time.time()
    fit_warnings: List[str] = []
    torch.set_num_threads(1)  # many small ops: one thread is faster on a shared 2-core machine
    quick = args.quick
    if args.demos is not None:
        demos = load_demos_npz(args.demos)
        source = str(args.demos)
    else:
        g = torch.Generator().manual_seed(args.seed)
        data = synthetic_dressing(3 if quick else 5, 2 if quick else 3, task=synthetic_task(quick), generator=g)
        demos = data.demos
        source = "synthetic"
    folds = 3 if quick else DEFAULT_FOLDS
    cfg = Settings(n_states=10, max_duration=duration_bound(demos), reg_motor=0.01, reg_sensory=0.3,
                   restarts=3 if quick else 10, control_weight=1e-3, horizon=100, select=args.select, folds=folds,
                   emission_weight=EMISSION_WEIGHT)
    print(f"data: {source}, {demos.n_demos} demonstrations ({', '.join(demos.labels or [])}), dt = {demos.dt} s")
    title = "synthetic dressing" if args.demos is None else source
    # quick: one protocol, leave out one dressing and one waiting demo
    protocols = ["all_demos"] if quick else list(PROTOCOLS)
    labels = demos.labels or ["dressing"] * demos.n_demos
    quick_loo = [labels.index("dressing")] + ([labels.index("waiting")] if "waiting" in labels else [])
    root = pbdlib_root() if args.demos is None else None
    if root is not None:
        rec = load_pbdlib_test_wait(root)
        rec_cfg = Settings(n_states=8, max_duration=duration_bound(rec), reg_motor=0.01, reg_sensory=0.3,
                           restarts=3 if quick else 10, control_weight=1e-3, horizon=40, select=args.select,
                           folds=folds, emission_weight=EMISSION_WEIGHT)
    # every fit of the run handed to the pool now, in the order they are needed: the workers fit the
    # next evaluation's models while this process reproduces with the models of the one before
    ahead = {protocol: submit_evaluation_fits(demos, cfg, args.seed, protocol, quick_loo if quick else None,
                                              workers=workers) for protocol in protocols}
    if root is not None:
        ahead["pbdlib"] = submit_evaluation_fits(rec, rec_cfg, args.seed, "all_demos", [0, 4] if quick else None,
                                                 workers=workers)
    by_protocol, texts, models = {}, [], None
    for protocol in protocols:
        res = evaluate(demos, cfg, args.seed, protocol=protocol, loo=quick_loo if quick else None,
                       label="synthetic" if args.demos is None else "npz", workers=workers, fits=ahead[protocol])
        fitted = res.pop("models")
        fit_warnings.extend(res.pop("notes"))
        models = fitted if protocol == "all_demos" else models
        by_protocol[protocol] = res
        texts.append(table(res, paper=args.demos is None))
    text = "\n\n".join(texts)
    metrics = {**_headline(by_protocol["all_demos"]), "protocols": by_protocol}
    if args.demos is None:
        metrics["timing_floor_rmse_cm"] = timing_floor_cm(demos, synthetic_task(quick))
        floor = metrics["timing_floor_rmse_cm"]
        text += (f"\n\nTiming floor: the noise-free path at the mean pace scores {floor['mean']:.2f} ± "
                 f"{floor['std']:.2f} cm RMSE against the dressing demos (their own timing varies).")
    print("\nTable 1 — " + title)
    print(text)
    metrics.update({"seed": args.seed, "data": source})
    sections = [(title, text)]
    args.out.mkdir(parents=True, exist_ok=True)
    _figures(demos, models, cfg, args.out)

    # the recorded pbdlib demos, same pipeline
    if args.demos is None:
        if root is None:
            reason = pbdlib_missing()
            print(f"\nskipped the recorded demos: {reason}")
            metrics["pbdlib_test_wait"] = {"skipped": reason}
        else:
            rec_res = evaluate(rec, rec_cfg, args.seed, protocol="all_demos", loo=[0, 4] if quick else None,
                               label="pbdlib", workers=workers, fits=ahead["pbdlib"])
            rec_models = rec_res.pop("models")
            fit_warnings.extend(rec_res.pop("notes"))
            rec_text = table(rec_res, paper=False)
            print("\nTable 1 layout — recorded pbdlib demos HMR/test_wait (0-3 reach, 4-7 wait)")
            print(rec_text)
            metrics["pbdlib_test_wait"] = rec_res
            sections.append(("recorded pbdlib demos HMR/test_wait", rec_text))
            _reproduction_figure(rec, rec_models["sm"], rec_cfg, [0, 4], args.out / "pbdlib_reproduction.png",
                                 title="pbdlib HMR/test_wait")
    metrics["fit_warnings"] = sorted(set(fit_warnings))
    metrics["seconds"] = time.time() - t0
    if not quick and args.demos is None:  # the main job (`make run`): its own wall time, for benchmarks/main_job.py
        metrics["main_job_s"] = metrics["seconds"]
    write_outputs(args.out, metrics, "\n\n".join(f"## {t}\n\n{s}" for t, s in sections),
                  "Dressing: RMSE between demonstrations and reproductions (Table 1)")
    print(f"\nresults in {args.out}/ ({metrics['seconds']:.0f} s)")
    fail_on_notes(fit_warnings)
    return metrics


# ------------------------------------------------------------------ figures


def _figures(demos: Demos, models: dict, cfg: Settings, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = demos.labels or ["dressing"] * demos.n_demos
    # Fig. 7: the demonstrations, coloured by demo, split by option
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharex=True, sharey=True)
    for ax, option in zip(axes, ("dressing", "waiting")):
        for n in range(demos.n_demos):
            if labels[n] != option:
                continue
            d = demos.demo(n)
            line, = ax.plot(d.x[:, 0], d.x[:, 1], lw=1.2)
            ax.plot(d.s[0, 0], d.s[0, 1], "o", color=line.get_color())
        ax.set(title=f"({'a' if option == 'dressing' else 'b'}) {option} option", xlabel="x [m]", ylabel="y [m]")
        ax.set_aspect("equal")
    fig.suptitle("Demonstrations (dots: the person's hand)")
    fig.tight_layout()
    fig.savefig(out / "demonstrations.png", dpi=120)
    plt.close(fig)

    # Fig. 8: state Gaussians in each frame and the sensory block
    model = models["sm"].model
    means, covs = model.frame_gaussians()
    sens = model.sensory_dims
    cov_all = model.covariances
    colors = state_colors(model.n_states)
    fig, axes = plt.subplots(1, 3, figsize=(14, 5))
    titles = ["(a) end-effector, robot frame", "(b) end-effector, hand frame", "(c) hand, robot frame (sensory)"]
    for k in range(model.n_states):
        c = colors[k]
        for j in range(2):
            ellipse(axes[j], means[k, j][:2], covs[k, j][:2, :2], c, n_std=2.0)
            axes[j].plot(*means[k, j, :2].tolist(), "+", color=c)
        ms = model.means[k, sens]
        ellipse(axes[2], ms[:2], cov_all[k][sens][:, sens][:2, :2], c, alpha=0.15, n_std=2.0)
        axes[2].plot(*ms[:2].tolist(), "+", color=c)
        axes[2].annotate(str(k), ms[:2].tolist(), color=c)
    observations = model.demo_observations(demos)
    for j in range(2):
        for y in observations:
            axes[j].plot(y[:, j * 2], y[:, j * 2 + 1], color="0.7", lw=0.5)
    for ax, t in zip(axes, titles):
        ax.set(title=t, xlabel="x [m]", ylabel="y [m]")
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
    state_key(axes[2], model.n_states, colors, loc="best")
    fig.suptitle("States learned by EM, sensorimotor model (ellipses: ±2σ, + the mean, one colour per state: see the key;\n"
                 "grey lines: every demonstration seen from that frame)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "states.png", dpi=120)
    plt.close(fig)

    # Fig. 9: reproductions for a reachable and an unreachable hand
    picks = [labels.index("waiting")] if "waiting" in labels else []
    picks = picks + [labels.index("dressing")]
    _reproduction_figure(demos, models["sm"], cfg, picks, out / "reproduction.png", title="synthetic dressing")


def _reproduction_figure(demos: Demos, fitted, cfg: Settings, picks, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model, phase = fitted.model, fitted.phase
    colors = state_colors(model.n_states)
    fig, axes = plt.subplots(2, len(picks), figsize=(6 * len(picks), 7.5), gridspec_kw={"height_ratios": [2, 1]},
                             squeeze=False)
    for col, n in enumerate(picks):
        out, x = reproduce(model, phase, demos, n, mode="sensory-constant", observe="sensory", cfg=cfg)
        demo = demos.demo(n)
        label = (demos.labels or ["?"] * (n + 1))[n]
        ax = axes[0, col]
        # state Gaussians in the world for this situation, transparency = sensory likelihood (Fig. 9)
        from torchhsmm.frames import frame_gaussians_to_world

        means, covs = model.frame_gaussians()
        world = frame_gaussians_to_world(means, covs, demo.A, demo.b)
        like = model.sensory_log_emissions(demo.s[:1]).squeeze(0)
        weight = (like - like.max()).exp()
        for k in range(model.n_states):
            ellipse(ax, world.loc[k][:2], world.cov[k][:2, :2], colors[k], alpha=0.05 + 0.45 * float(weight[k]),
                    n_std=2.0)
        ax.plot(demo.x[:, 0], demo.x[:, 1], "k--", lw=1, label="demonstration")
        ax.plot(x[:, 0], x[:, 1], "r", lw=1.5, label="reproduction")
        # markers, so that a reproduction that stays put (waiting) is visible at this scale
        ax.plot(*x[0, :2].tolist(), "rs", ms=5, label="reproduction: start")
        ax.plot(*x[-1, :2].tolist(), "r^", ms=7, label="reproduction: end")
        ax.plot(demo.s[0, 0], demo.s[0, 1], "ko", label="hand")
        moved = 100 * float((x - x[0]).norm(dim=-1).max())
        score = (f"RMSE {rmse_cm(x, demo.x):.2f} cm" if label != "waiting" else f"moved at most {moved:.1f} cm")
        ax.set_title(f"{title}: demo {n} ({label})\nsensorimotor model, training set: {score}", fontsize=9)
        ax.set(xlabel="x [m]", ylabel="y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
        ax2 = axes[1, col]
        t = out.plan_t.numpy()
        for k in range(model.n_states):
            ax2.plot(t, out.filtered[:, k], color=colors[k], label=f"state {k}")
        ax2.set(xlabel="t [s]", ylabel="forward variable", ylim=(-0.05, 1.05))
    axes[1, -1].legend(fontsize=7, ncol=2)
    fig.suptitle("Ellipses: the states' Gaussians (±2σ) in this situation, one colour per state (as in the lower panels); "
                 "opacity: how likely each state is\nunder the first hand reading (Fig. 9). Lower panels: the forward "
                 "variable of each state over the reproduction.", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
