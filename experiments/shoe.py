"""Putting on a shoe with an obstacle: the paper's Table 2 and Fig. 18-22 (sec. 4.3).

Task generator: :mod:`experiments.tasks.shoe` (2-D, metres). Reproductions run the 100 Hz
receding-horizon policy (relative-time GMR, minimal-intervention LQT) on a simulated unit point
mass driven at 500 Hz (a robot with a known dynamic model, as in the paper's evaluation).

**Variant (b)** (Table 2, Fig. 19, 21, 22): the foot is fixed, the obstacle moves; frames j = 1
robot, j = 2 obstacle; sensory data: the obstacle position. Six obstacle positions (three in the
way, three far), three demonstrations each. Three models with K = 8:

* sensorimotor (this paper): frame blocks plus the sensory block, k-means initialisation on all
  data (sensory block included), reproduced with the forward variable computed from the obstacle
  reading (eq. 13, ``observe="sensory"``);
* TP model (a): the standard task-parametrized HSMM (no sensory block), k-means initialisation;
* TP model (b): the same with equal time-bin initialisation (left-to-right).

The TP models have no sensory data: as in the standard TP-HSMM (the paper's ref. [1]), their
forward variable is driven by the durations and transitions alone ("time-only", no observation
at reproduction). Two extra rows, labelled, keep the variant that filters the TP models on the
robot's own position seen in both frames and plans with eq. 12 (same fitted models): feedback
from the robot's own position is not part of the baseline the paper compares with.
Relative RMSE (eq. 20): the time-aligned RMSE between a demonstration and the reproduction in its
situation, divided by the mean RMSE between the demonstrations of that situation (pairs padded
with their last point to a common length). Training set: every demo in the model; testing set:
leave one *situation* out (all its demonstrations), so that the reproduction is tested in an
unseen situation. Beside each relative RMSE, the timing oracle
(:func:`experiments._harness.reproduce_oracle`): each demo reproduced following its own Viterbi
states and φ under the same model, so what is left is spatial error. The pull towards a far obstacle (Fig. 21): in the far situations, how much
closer to the obstacle the reproduction comes than the demonstration (cm, positive = drawn
towards it).

**Variant (a)** (Fig. 18, 20): the obstacle is static, the foot moves; frames j = 1 robot, j = 2
foot; sensory data: the foot position. 11 demonstrations (5 round one side, 4 round the other, 2
with the foot out of reach, where the robot waits); sensorimotor model with K = 7; leave-one-out.
Metrics: the side the reproduction goes round the obstacle against the demonstration's, the
smallest clearance to the obstacle's edge, the largest displacement while waiting.

Run: ``python -m experiments.shoe [--quick] [--seed N] [--out DIR]``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import List, Optional

import torch
from tqdm.auto import tqdm

from ._common import ClaimCheck, markdown_table, parser, write_outputs
from ._harness import clearance_cm, demo_spread_cm, relative_rmse, rmse_cm, stats, waiting_displacement_cm
from ._harness import (Settings, add_workers_option, duration_bound, fit_skills, reproduce_batch,
                       reproduce_oracle_batch, workers_of)
from .tasks.shoe import VARIANT_B_OBSTACLES, ShoeData, ShoeTask, variant_a, variant_b

NAME = "shoe"
TASK = ShoeTask()
#: name: (uses the sensory block, initialisation, policy mode, what the filter observes)
MODELS_B = {
    "sensorimotor": (True, "kmeans", "sensory-constant", "sensory"),
    "tp_a": (False, "kmeans", "time-only", "sensorimotor"),
    "tp_b": (False, "bins", "time-only", "sensorimotor"),
    # not the paper's baselines: the same TP models filtered on the robot's own position (eq. 12)
    "tp_a_robot_feedback": (False, "kmeans", "transitions", "sensorimotor"),
    "tp_b_robot_feedback": (False, "bins", "transitions", "sensorimotor"),
}
ROW_NAMES = {"sensorimotor": "sensorimotor", "tp_a": "TP model (a), k-means", "tp_b": "TP model (b), time bins",
             "tp_a_robot_feedback": "extra: TP (a) filtered on the robot's position",
             "tp_b_robot_feedback": "extra: TP (b) filtered on the robot's position"}
PAPER_TABLE2 = {"sensorimotor": ("1.26 ± 0.45", "1.48 ± 0.47"), "tp_a": ("2.69 ± 1.96", "2.99 ± 1.65"),
                "tp_b": ("1.35 ± 0.49", "2.23 ± 1.59"), "tp_a_robot_feedback": ("—", "—"),
                "tp_b_robot_feedback": ("—", "—")}
REG_MOTOR, REG_SENSORY = 0.01, 0.05  # σ of eq. 19 (m): the sensory σ is about the spread of obstacle positions
CONTROL_WEIGHT, HORIZON = 1e-3, 100


# ------------------------------------------------------------------ evaluation


def _reproduce_situations(fits, demos, groups, spec, cfg):
    """One rollout in the situation of each group of ``groups`` (its members share start, foot and
    obstacle), as long as its longest member, all in one batched rollout; ``fits``: one Fitted, or
    one per group (the folds). Returns the paths at the planning steps."""
    mode, observe = spec[2], spec[3]
    if not groups:
        return []
    fits = fits if isinstance(fits, list) else [fits] * len(groups)
    pairs = [(f.model, f.phase) for f in fits]
    one = all(f is fits[0] for f in fits)
    T = [max(int(demos.lengths[n]) for n in members) for members in groups]
    runs = reproduce_batch(pairs[0] if one else pairs, demos, [members[0] for members in groups], mode=mode,
                           observe=observe, cfg=cfg, n_ticks=T)
    return [x for _, x in runs]


def _settings(demos, K, init, quick):
    return Settings(n_states=K, max_duration=duration_bound(demos), reg_motor=REG_MOTOR, reg_sensory=REG_SENSORY,
                    restarts=2 if quick else 10, control_weight=CONTROL_WEIGHT, horizon=HORIZON, init=init)


def evaluate_b(data: ShoeData, seed: int, quick: bool, bar, workers: Optional[int] = None) -> dict:
    """Table 2: relative RMSE on the training set and leaving one situation out (quick: only the last one).

    Every fit is computed first, in :func:`~experiments._harness.fit_skills`'s pool of ``workers``."""
    demos = data.demos
    situations = sorted(set(data.situation.tolist()))
    members = {i: [n for n in range(demos.n_demos) if int(data.situation[n]) == i] for i in situations}
    spread = {i: demo_spread_cm([demos.demo(n).x for n in members[i]]) for i in situations}
    far = [i for i in situations if int(data.side[members[i][0]]) == 0]
    tested = situations[-1:] if quick else situations
    results, paths = {}, {}
    fits, oracles = {}, {}  # the extra rows reuse the fits (and timing oracles) of the same model
    notes: List[str] = []  # EM's warnings over every fit

    # every fit first, in a pool: (sensory, init, training set) -> Fitted, looked up by fit() below
    jobs: dict = {}
    for spec in MODELS_B.values():
        for train in [list(range(demos.n_demos))] + [[n for n in range(demos.n_demos) if n not in members[i]]
                                                     for i in tested]:
            jobs.setdefault((spec[0], spec[1], tuple(train)), _settings(demos, 8, spec[1], quick))
    computed = dict(zip(jobs, fit_skills(demos, [k[2] for k in jobs], list(jobs.values()), seed=seed,
                                         sensory=[k[0] for k in jobs], workers=workers)))

    def fit(spec, cfg, train):
        key = (spec[0], spec[1], tuple(train))
        if key not in fits:
            fits[key] = computed[key]
            notes.extend(fits[key].notes)
        return fits[key]

    def oracle_paths(spec, cfg, trains, fitted, ns):
        """Demo ns[j]'s reproduction along its own timing under fitted[j] (fitted on trains[j]); the
        missing ones in one batched rollout."""
        keys = [(spec[0], spec[1], tuple(train), n) for train, n in zip(trains, ns)]
        todo = [j for j, key in enumerate(keys) if key not in oracles]
        if todo:
            runs = reproduce_oracle_batch([(fitted[j].model, fitted[j].phase) for j in todo], demos,
                                          [ns[j] for j in todo], cfg=cfg)
            for j, (_, x) in zip(todo, runs):
                oracles[keys[j]] = x

    everyone = list(range(demos.n_demos))
    for name, spec in MODELS_B.items():
        cfg = _settings(demos, 8, spec[1], quick)
        full = fit(spec, cfg, everyone)
        rel = {"train": [], "test": []}
        rmse = {"train": [], "test": []}
        rel_oracle = {"train": [], "test": []}
        rmse_oracle = {"train": [], "test": []}
        pull = {"train": [], "test": []}
        paths[name] = {"train": {}, "test": {}}
        # the full model's reproductions of every situation in one batched rollout, then the tested
        # situations' folds (fitted first, in the same order) stacked in another; the timing oracles likewise
        held = {i: [n for n in everyone if n not in members[i]] for i in situations}
        folds = [fit(spec, cfg, held[i]) for i in tested]
        reproduced = {"train": dict(zip(situations, _reproduce_situations(full, demos, [members[i] for i in situations],
                                                                          spec, cfg))),
                      "test": dict(zip(tested, _reproduce_situations(folds, demos, [members[i] for i in tested],
                                                                     spec, cfg)))}
        oracle_paths(spec, cfg, [everyone] * len(everyone), [full] * len(everyone), everyone)
        fold_of = dict(zip(tested, folds))
        test_ns = [n for i in tested for n in members[i]]
        oracle_paths(spec, cfg, [held[int(data.situation[n])] for n in test_ns],
                     [fold_of[int(data.situation[n])] for n in test_ns], test_ns)
        for i in situations:
            held_out = held[i]
            splits = [("train", everyone)]
            if i in tested:
                splits.append(("test", held_out))
            for split, train in splits:
                x = reproduced[split][i]
                paths[name][split][i] = x
                obstacle = data.obstacle[members[i][0]]
                for n in members[i]:
                    ref = demos.demo(n).x
                    same = [demos.demo(m).x for m in members[i]]
                    rmse[split].append(rmse_cm(x[: ref.shape[0]], ref))
                    rel[split].append(relative_rmse(x, ref, same))
                    xo = oracles[(spec[0], spec[1], tuple(train), n)]  # demo n's own timing under the same model
                    rmse_oracle[split].append(rmse_cm(xo, ref))
                    rel_oracle[split].append(relative_rmse(xo, ref, same))
                    if i in far:  # how much closer than the demo the reproduction comes to the obstacle
                        pull[split].append(clearance_cm(ref, obstacle, 0.0) - clearance_cm(x[: ref.shape[0]], obstacle, 0.0))
            bar.update(1)
        results[name] = {"relative": {s: stats(v) for s, v in rel.items()},
                         "rmse_cm": {s: stats(v) for s, v in rmse.items()},
                         "oracle_relative": {s: stats(v) for s, v in rel_oracle.items()},
                         "oracle_rmse_cm": {s: stats(v) for s, v in rmse_oracle.items()},
                         "pull_far_obstacle_cm": {s: stats(v) for s, v in pull.items()},
                         "per_demo_relative": rel, "pull_per_demo": pull, "models": full}
    return {"results": results, "paths": paths, "spread_cm": spread, "members": members, "far": far, "notes": notes}


def _side(x: torch.Tensor, obstacle: torch.Tensor) -> int:
    """+1 / −1: the path passes the obstacle above / below (at its closest point)."""
    closest = x[(x - obstacle).norm(dim=-1).argmin()]
    return 1 if float(closest[1] - obstacle[1]) >= 0 else -1


def evaluate_a(data: ShoeData, seed: int, quick: bool, bar, workers: Optional[int] = None) -> dict:
    demos = data.demos
    spec = (True, "kmeans", "sensory-constant", "sensory")
    cfg = _settings(demos, 7, "kmeans", quick)
    everyone = list(range(demos.n_demos))
    loo = everyone[:1] + everyone[-1:] if quick else everyone
    # every fit first (the whole set, then each demo left out), in a pool
    all_fits = fit_skills(demos, [everyone] + [[m for m in everyone if m != n] for n in loo], cfg, seed=seed,
                          workers=workers)
    full = all_fits[0]
    notes = list(full.notes)  # EM's warnings over every fit
    obstacle = data.obstacle[0]
    out = {"train": {}, "test": {}}
    folds = all_fits[1:]  # the left-out demos reproduced together by their folds' models
    for fold in folds:
        notes.extend(fold.notes)
    reproduced = {"train": _reproduce_situations(full, demos, [[n] for n in everyone], spec, cfg),
                  "test": _reproduce_situations(folds, demos, [[n] for n in loo], spec, cfg)}
    for split in ("train", "test"):
        for n, x in zip(loo if split == "test" else everyone, reproduced[split]):
            side = int(data.side[n])
            row = {"demo_side": side, "path": x}
            if side == 0:
                row["displacement_cm"] = waiting_displacement_cm(x)
            else:
                row["side"] = _side(x, obstacle)
                row["clearance_cm"] = clearance_cm(x, obstacle, TASK.radius)
                row["final_distance_to_foot_cm"] = 100 * float((x[-1] - data.foot[n]).norm())
            out[split][n] = row
            bar.update(1)
    summary = {}
    for split, rows in out.items():
        reach = [n for n, r in rows.items() if r["demo_side"] != 0]
        wait = [n for n, r in rows.items() if r["demo_side"] == 0]
        wrong = [n for n in reach if rows[n]["side"] != rows[n]["demo_side"]]
        summary[split] = {
            "side_correct": (len(reach) - len(wrong)) / len(reach) if reach else None,
            "wrong_side_demos": wrong,
            "wrong_side_feet_m": [[round(float(c), 3) for c in data.foot[n]] for n in wrong],
            "min_clearance_cm": min(rows[n]["clearance_cm"] for n in reach) if reach else None,
            "waiting_displacement_cm": max(rows[n]["displacement_cm"] for n in wait) if wait else None,
            "max_final_distance_to_foot_cm": max(rows[n]["final_distance_to_foot_cm"] for n in reach) if reach else None,
            "per_demo": {int(n): {k: v for k, v in r.items() if k != "path"} for n, r in rows.items()},
        }
    return {"summary": summary, "rows": out, "model": full, "loo_demos": loo, "notes": notes}


# ------------------------------------------------------------------ main


def claims(m: dict) -> ClaimCheck:
    """The paper's claims checked on the numbers of metrics.json (Table 2, Fig. 21, Fig. 20), each with its reason."""
    test = {name: m["relative_rmse"][name]["test"]["mean"] for name in ("sensorimotor", "tp_a", "tp_b")}
    pull = {name: m["pull_far_obstacle_cm"][name]["test"]["mean"] for name in ("sensorimotor", "tp_b")}
    best_tp = min(("tp_a", "tp_b"), key=lambda n: test[n])
    c = ClaimCheck()
    c.compare("sensorimotor_best_test", "Table 2: the sensorimotor model has the lowest testing error",
              "the sensorimotor testing relative RMSE", test["sensorimotor"], "<",
              f"the better TP baseline's, {ROW_NAMES[best_tp]}", test[best_tp])
    c.compare("tp_b_better_than_tp_a_test", "Table 2: TP (b), time bins, tests better than TP (a), k-means",
              "TP (b)'s testing relative RMSE", test["tp_b"], "<", "TP (a)'s", test["tp_a"])
    # Fig. 21: on average the left-to-right model comes closer to a far obstacle than the demos; Fig. 22: ours does not
    c.compare("tp_b_drawn_to_far_obstacle", "Fig. 21: TP (b) is drawn towards a far obstacle",
              "TP (b)'s mean pull towards a far obstacle (testing)", pull["tp_b"], ">", "zero", 0.0, unit=" cm")
    c.compare("sensorimotor_not_drawn_to_far_obstacle", "Fig. 22: the sensorimotor model is not drawn to a far obstacle",
              "the sensorimotor model's mean pull towards a far obstacle (testing)", pull["sensorimotor"], "<=",
              "zero", 0.0, unit=" cm")
    c.compare("variant_a_no_collision_test", "Fig. 20: no collision with the obstacle by leave-one-out (variant a)",
              "the smallest clearance to the obstacle by leave-one-out", m["variant_a"]["min_clearance_cm"], ">",
              "zero", 0.0, fmt=".1f", unit=" cm")
    return c


def main(argv=None) -> dict:
    p = parser(__doc__.splitlines()[0], NAME)
    add_workers_option(p)
    args = p.parse_args(argv)
    workers = workers_of(args)
    t0 = time.time()
    torch.set_num_threads(1)
    quick = args.quick
    g = torch.Generator().manual_seed(args.seed)
    # quick: two situations in the way, two far, two demos each
    obstacles = [VARIANT_B_OBSTACLES[i] for i in ((0, 1, 3, 4) if quick else range(len(VARIANT_B_OBSTACLES)))]
    data_b = variant_b(2 if quick else 3, obstacles, generator=g, task=TASK)
    data_a = variant_a(generator=g, task=TASK)
    n_sit = len(set(data_b.situation.tolist()))
    n_a = data_a.demos.n_demos
    bar = tqdm(total=len(MODELS_B) * n_sit + n_a + (2 if quick else n_a), desc="shoe: fits and reproductions")
    res_b = evaluate_b(data_b, args.seed, quick, bar, workers)
    res_a = evaluate_a(data_a, args.seed, quick, bar, workers)
    bar.close()

    r = res_b["results"]
    relative = {name: {s: v["relative"][s] for s in ("train", "test")} for name, v in r.items()}
    pull = {name: v["pull_far_obstacle_cm"] for name, v in r.items()}
    sa = res_a["summary"]
    metrics = {
        "seed": args.seed, "quick": quick, "robot": "unit point mass, 500 Hz control, 100 Hz planning",
        "relative_rmse": relative,
        "rmse_cm": {name: v["rmse_cm"] for name, v in r.items()},
        # the same reproductions following each demo's own Viterbi timing (spatial error only)
        "timing_oracle_relative_rmse": {name: v["oracle_relative"] for name, v in r.items()},
        "timing_oracle_rmse_cm": {name: v["oracle_rmse_cm"] for name, v in r.items()},
        "tp_policy_mode": {name: MODELS_B[name][2] for name in r if name.startswith("tp_")},
        "pull_far_obstacle_cm": pull,
        "demo_spread_cm": {str(i): v for i, v in res_b["spread_cm"].items()},
        "per_demo_relative_rmse": {name: v["per_demo_relative"] for name, v in r.items()},
        "variant_a": {"side_correct": sa["test"]["side_correct"], "min_clearance_cm": sa["test"]["min_clearance_cm"],
                      "waiting_displacement_cm": sa["test"]["waiting_displacement_cm"],
                      "wrong_side_demos": sa["test"]["wrong_side_demos"],
                      "wrong_side_feet_m": sa["test"]["wrong_side_feet_m"],
                      "max_final_distance_to_foot_cm": sa["test"]["max_final_distance_to_foot_cm"],
                      "train": {k: v for k, v in sa["train"].items()}, "test_per_demo": sa["test"]["per_demo"],
                      "leave_one_out_demos": res_a["loo_demos"], "n_states": 7},
        "variant_b": {"n_situations": n_sit, "demos_per_situation": 2 if quick else 3, "n_states": 8,
                      "far_situations": res_b["far"], "obstacles_m": [list(map(float, o)) for o in obstacles],
                      "tested_situations": "last only (quick)" if quick else "all"},
        "reg_motor_m": REG_MOTOR, "reg_sensory_m": REG_SENSORY, "control_weight": CONTROL_WEIGHT,
        "horizon": HORIZON, "n_restarts": 2 if quick else 10,
        "pull_far_obstacle_per_demo_cm": {name: v["pull_per_demo"] for name, v in r.items()},
    }
    claims(metrics).record(metrics)
    text = _tables(metrics)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    _figures(data_b, res_b, data_a, res_a, args.out)
    metrics["fit_warnings"] = sorted(set(res_b["notes"] + res_a["notes"]))
    metrics["seconds"] = time.time() - t0
    write_outputs(args.out, metrics, text, "Shoe with an obstacle (Table 2, Fig. 18-22)")
    print(f"\nresults in {args.out}/ ({metrics['seconds']:.0f} s)")
    return metrics


def _fmt(s: dict) -> str:
    return f"{s['mean']:.2f} ± {s['std']:.2f}"


def _tables(m: dict) -> str:
    oracle = m["timing_oracle_relative_rmse"]
    rows = [[ROW_NAMES[n], _fmt(v["train"]), _fmt(v["test"]), _fmt(oracle[n]["train"]), _fmt(oracle[n]["test"]),
             *PAPER_TABLE2[n], _fmt(m["pull_far_obstacle_cm"][n]["test"])] for n, v in m["relative_rmse"].items()]
    table2 = markdown_table(["relative RMSE (eq. 20)", "training set", "testing set (leave one situation out)",
                             "timing oracle: training", "timing oracle: testing",
                             "paper: training", "paper: testing", "pull towards a far obstacle [cm] (test)"], rows)
    table2 += ("\n\nTP models: the time-only forward variable (durations and transitions, the paper's [1]); the "
               "extra rows filter them on the robot's own position (not the paper's baseline). Timing oracle: each "
               "demo reproduced along its own Viterbi states and φ under the same model (spatial error only).")
    a = m["variant_a"]
    tr = a["train"]
    rows_a = [["leave-one-out", f"{a['side_correct']:.2f}", f"{a['min_clearance_cm']:.1f}",
               f"{a['waiting_displacement_cm']:.1f}", f"{a['max_final_distance_to_foot_cm']:.1f}",
               a["wrong_side_demos"] or "none"],
              ["training set", f"{tr['side_correct']:.2f}", f"{tr['min_clearance_cm']:.1f}",
               f"{tr['waiting_displacement_cm']:.1f}", f"{tr['max_final_distance_to_foot_cm']:.1f}",
               tr["wrong_side_demos"] or "none"]]
    table_a = markdown_table(["variant (a), K = 7", "side correct (fraction)", "min clearance [cm]",
                              "waiting displacement [cm]", "max final distance to foot [cm]", "wrong-side demos"],
                             rows_a)
    claims = markdown_table(["claim", "name", "holds", "why"], [[k, m["claim_names"][k], v, m["claim_reasons"][k]]
                                                           for k, v in m["claims"].items()])
    return (f"## Table 2 — variant (b)\n\n{table2}\n\n## Variant (a)\n\n{table_a}\n\n"
            f"The paper reports one ambiguous case in variant (a) (the reproduction went round the other side); "
            f"here: {a['wrong_side_feet_m'] or 'none'} (feet of the wrong-side demos, m).\n\n## Claims\n\n{claims}")


# ------------------------------------------------------------------ figures


def _obstacle(ax, centre, **kw):
    import matplotlib.patches as patches

    ax.add_patch(patches.Circle((float(centre[0]), float(centre[1])), TASK.radius, **kw))


def _figures(data_b, res_b, data_a, res_a, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plt.cm.tab10.colors
    demos = data_b.demos
    members = res_b["members"]
    # Fig. 19: variant (b) demonstrations; Fig. 21 (TP b), 22 (sensorimotor) and TP a: reproductions
    for fname, name, title in (("variant_b_demos.png", None, "Fig. 19: variant (b) demonstrations"),
                               ("variant_b_tp_b.png", "tp_b", "Fig. 21: TP model (b), time-bin initialisation"),
                               ("variant_b_sensorimotor.png", "sensorimotor", "Fig. 22: sensorimotor model"),
                               ("variant_b_tp_a.png", "tp_a", "TP model (a), k-means initialisation")):
        splits = ("test", "train") if name else ("demos",)
        fig, axes = plt.subplots(len(splits), 1, figsize=(6.5, 4.2 * len(splits)), squeeze=False)
        for ax, split in zip(axes[:, 0], splits):
            for c, (i, ns) in enumerate(members.items()):
                col = colors[c % 10]
                _obstacle(ax, data_b.obstacle[ns[0]], color=col, alpha=0.3)
                for n in ns:
                    d = demos.demo(n).x
                    ax.plot(d[:, 0], d[:, 1], color=col, lw=0.7, ls="--" if name else "-")
                if name and i in res_b["paths"][name][split]:
                    x = res_b["paths"][name][split][i]
                    ax.plot(x[:, 0], x[:, 1], color=col, lw=2)
            ax.plot(*TASK.foot, "ks", label="foot")
            ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal",
                   title={"test": "leave one situation out", "train": "all demonstrations used",
                          "demos": "dashed/solid: demonstrations; circles: obstacles"}[split])
        fig.suptitle(title + ("" if name is None else "\n(dashed: demos, thick: reproduction)"))
        fig.tight_layout()
        fig.savefig(out / fname, dpi=120)
        plt.close(fig)

    # Fig. 18 / 20: variant (a)
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), sharey=True)
    da = data_a.demos
    for ax, split in zip(axes, ("demos", "test", "train")):
        _obstacle(ax, data_a.obstacle[0], color="0.5", alpha=0.5)
        for n in range(da.n_demos):
            col = colors[n % 10]
            d = da.demo(n).x
            ax.plot(*data_a.foot[n].tolist(), "s", color=col)
            ax.plot(d[:, 0], d[:, 1], color=col, lw=0.8 if split != "demos" else 1.5,
                    ls="--" if split != "demos" else "-")
            row = res_a["rows"].get(split, {}).get(n)
            if row is not None:
                ax.plot(row["path"][:, 0], row["path"][:, 1], color=col, lw=2)
                if row["demo_side"] != 0 and row["side"] != row["demo_side"]:
                    ax.annotate("wrong side", row["path"][-1].tolist(), color=col, fontsize=8)
        ax.set(xlabel="x [m]", aspect="equal",
               title={"demos": "Fig. 18: demonstrations (squares: feet)", "test": "Fig. 20 (left): leave-one-out",
                      "train": "Fig. 20 (right): all demos used"}[split])
    axes[0].set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(out / "variant_a.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
