"""E-step stream weights (issue 14 §3): every emission-weight candidate on the same folds.

The candidates of :data:`CANDIDATES` differ only in ``HSMM.fit(emission_weight=...)`` (and, for
the held-out row, ``select="heldout"`` over a grid of weights): plain EM (w = 1), fixed weights
0.3 / 0.1 / 0.03, "auto" (w = K / mean demo length), deterministic annealing from "auto" to 1,
and the weight chosen per fit by held-out log-likelihood. Every other setting is the data set's
own (:mod:`experiments.dressing`). Reported per candidate, averaged over demos and then over seeds:

* the sensorimotor model (sensory block, forward variable on the held hand reading) and the
  only-motor model (time-only), training and leave-one-out RMSE (cm), under both protocols of
  the dressing experiment ((i) all demos, (ii) dressing demos only);
* the timing-oracle leave-one-out RMSE of the sensorimotor model (the left-out demo reproduced
  along its own Viterbi timing under the fold's model, :func:`~experiments._harness.reproduce_oracle`):
  the spatial part of the error;
* how far the robot moves when a left-out waiting demo is reproduced (it should stay);
* the held-out log-likelihood (nats per point, untempered model) of each left-out demo, to
  compare the two selection criteria: which candidate the held-out likelihood would pick and which
  the leave-one-out reproduction error picks.

Cells (one fit and its reproductions each) run through :mod:`experiments._sweep`, cached and
resumable. Run: ``python -m experiments.stream_weights [--quick] [--seed N] [--seeds K]
[--data dressing pbdlib] [--out DIR] [--workers W]``.
"""

from __future__ import annotations

import math
import time
from typing import Dict, List, Optional

import torch

from torchhsmm.em import Anneal

from ._common import markdown_table, parser, pbdlib_missing, pbdlib_root, write_outputs
from ._harness import (Settings, duration_bound, fit_skill, reproduce_batch, reproduce_oracle_batch, rmse_cm, stats,
                       waiting_displacement_cm)
from ._sweep import add_arguments, run_sweep

NAME = "stream_weights"
HELDOUT_GRID = [1.0, 0.1, 0.03, "auto"]
CANDIDATES = {
    # name: (emission_weight, select)
    "w = 1": (1.0, "likelihood"),
    "w = 0.3": (0.3, "likelihood"),
    "w = 0.1": (0.1, "likelihood"),
    "w = 0.03": (0.03, "likelihood"),
    "auto": ("auto", "likelihood"),
    "anneal auto → 1": (Anneal("auto", 4), "likelihood"),
    "held-out grid": (HELDOUT_GRID, "heldout"),
}
MODELS = {"sm": (True, "sensory-constant", "sensory"), "mo": (False, "time-only", "sensorimotor")}
PROTOCOLS = {"all_demos": "(i) all demos", "dressing_only": "(ii) dressing demos only"}
# the models of the table: (i) the sensorimotor model, (ii) the only-motor model
# (``--all-models`` runs both under both protocols)
PROTOCOL_MODELS = {"all_demos": ["sm"], "dressing_only": ["mo"]}
DATA = ("dressing", "pbdlib")


def load(data: str, seed: int, quick: bool):
    """The demos and Settings of a data set, as :mod:`experiments.dressing` builds them."""
    from experiments.dressing import synthetic_task
    from experiments.tasks.dressing import synthetic_dressing
    from torchhsmm.data import load_pbdlib_test_wait

    if data == "dressing":
        g = torch.Generator().manual_seed(seed)
        demos = synthetic_dressing(3 if quick else 5, 2 if quick else 3, task=synthetic_task(quick), generator=g).demos
        cfg = Settings(n_states=10, max_duration=duration_bound(demos), reg_motor=0.01, reg_sensory=0.3,
                       restarts=3 if quick else 10, control_weight=1e-3, horizon=100, folds=3)
        return demos, cfg
    if data == "pbdlib":
        root = pbdlib_root()
        if root is None:
            raise FileNotFoundError(pbdlib_missing())
        demos = load_pbdlib_test_wait(root)
        demos = demos._replace(labels=["dressing"] * 4 + ["waiting"] * 4) if not demos.labels else demos
        cfg = Settings(n_states=8, max_duration=duration_bound(demos), reg_motor=0.01, reg_sensory=0.3,
                       restarts=3 if quick else 10, control_weight=1e-3, horizon=40, folds=3)
        return demos, cfg
    raise ValueError(f"data must be one of {DATA}; got {data!r}")


def _pool(demos, protocol: str) -> List[int]:
    labels = demos.labels
    return list(range(demos.n_demos)) if protocol == "all_demos" else [n for n in range(demos.n_demos)
                                                                        if labels[n] == "dressing"]


def cell(s: dict) -> dict:
    """One fit (``fold`` −1: the whole pool; else the pool without demo ``fold``) and its reproductions."""
    torch.set_num_threads(1)
    demos, cfg = load(s["data"], s["seed"], s["quick"])
    weight, select = CANDIDATES[s["candidate"]]
    cfg.emission_weight, cfg.select = weight, select
    sensory, mode, observe = MODELS[s["model"]]
    pool = _pool(demos, s["protocol"])
    fold = s["fold"]
    train = pool if fold < 0 else [m for m in pool if m != fold]
    model, phase, notes, res = fit_skill(demos, train, cfg, seed=s["seed"], sensory=sensory)
    chosen = res.emission_weight[res.best] if res.emission_weight else 1.0
    out = {"emission_weight": chosen if not isinstance(chosen, Anneal) else f"anneal from {chosen.start:.4g}",
           "objective": res.objective, "fit_warnings": list(notes), "dressing": {}, "waiting": {},
           "oracle": {}, "heldout_nats_per_point": None}
    targets = pool if fold < 0 else [fold]
    reproduced = reproduce_batch((model, phase), demos, targets, mode=mode, observe=observe, cfg=cfg)  # all at once
    dressing = [n for n in targets if demos.labels[n] != "waiting"]
    oracles = reproduce_oracle_batch((model, phase), demos, dressing, cfg=cfg) if s["model"] == "sm" and dressing else []
    oracle_x = {n: x for n, (_, x) in zip(dressing, oracles)}
    for n, (_, x) in zip(targets, reproduced):
        demo = demos.demo(n)
        if demos.labels[n] == "waiting":
            out["waiting"][str(n)] = waiting_displacement_cm(x)
            continue
        out["dressing"][str(n)] = rmse_cm(x, demo.x)
        if s["model"] == "sm":
            out["oracle"][str(n)] = rmse_cm(oracle_x[n], demo.x)
    if fold >= 0:
        y = model.demo_observations(demos)[fold]
        out["heldout_nats_per_point"] = float(model.log_prob(y)) / y.shape[0]
    return out


def cells_for(data: List[str], seeds: List[int], quick: bool, candidates: List[str], all_models: bool = False
              ) -> List[dict]:
    """Cells in the order they should finish: data set, then seed, then candidate (a run cut short
    keeps whole seeds)."""
    cells = []
    for d in data:
        for seed in seeds:
            demos, _ = load(d, seed, quick)
            for cand in candidates:
                for protocol in PROTOCOLS:
                    pool = _pool(demos, protocol)
                    loo = pool if not quick else [pool[0]] + [n for n in pool if demos.labels[n] == "waiting"][:1]
                    for m in (MODELS if all_models else PROTOCOL_MODELS[protocol]):
                        for fold in [-1] + loo:
                            cells.append({"data": d, "seed": seed, "protocol": protocol, "candidate": cand, "model": m,
                                          "fold": fold, "quick": quick})
    return cells


def _mean(values: List[float]) -> Optional[float]:
    return sum(values) / len(values) if values else None


def summarise(cells: List[dict], results: List[dict]) -> dict:
    """Per (data, protocol, candidate, seed) the demo means; then mean and spread over seeds."""
    per_seed: Dict[tuple, dict] = {}
    for c, r in zip(cells, results):
        key = (c["data"], c["protocol"], c["candidate"], c["seed"])
        e = per_seed.setdefault(key, {})
        split = "train" if c["fold"] < 0 else "loo"
        e.setdefault(f"{c['model']}_{split}", []).extend(r["dressing"].values())
        if c["model"] == "sm":
            e.setdefault(f"oracle_{split}", []).extend(r["oracle"].values())
            e.setdefault(f"wait_{split}", []).extend(r["waiting"].values())
        if r["heldout_nats_per_point"] is not None:
            e.setdefault(f"{c['model']}_heldout_nats", []).append(r["heldout_nats_per_point"])
        if split == "loo":
            e.setdefault(f"{c['model']}_weights", []).append(r["emission_weight"])
        e.setdefault("fit_warnings", []).extend(r["fit_warnings"])
    table: Dict[str, dict] = {}
    for (d, p, cand, seed), e in per_seed.items():
        row = {k: (max(v) if k.startswith("wait") else _mean(v)) for k, v in e.items()
               if not k.endswith("weights") and k != "fit_warnings" and v}
        row["weights_chosen"] = e.get("sm_weights", []) + e.get("mo_weights", [])
        row["n_fit_warnings"] = len(e.get("fit_warnings", []))
        table.setdefault(d, {}).setdefault(p, {}).setdefault(cand, {})[str(seed)] = row
    return table


def selection(table: dict) -> dict:
    """Per data set, protocol and seed: the candidate held-out likelihood picks, the one LOO RMSE picks,
    and the LOO RMSE of each pick (what the criterion would have delivered)."""
    out = {}
    for d, by_p in table.items():
        for p, by_c in by_p.items():
            seeds = sorted({s for rows in by_c.values() for s in rows}, key=int)
            for seed in seeds:
                rows = {c: v[seed] for c, v in by_c.items() if seed in v and c != "held-out grid"}
                for m in MODELS:
                    scored = {c: r for c, r in rows.items()
                              if r.get(f"{m}_heldout_nats") is not None and r.get(f"{m}_loo") is not None}
                    if len(scored) < 2:
                        continue
                    by_ll = max(scored, key=lambda c: scored[c][f"{m}_heldout_nats"])
                    by_rmse = min(scored, key=lambda c: scored[c][f"{m}_loo"])
                    out[f"{d}/{p}/{m}/seed{seed}"] = {
                        "by_heldout_likelihood": by_ll, "its_loo_rmse": scored[by_ll][f"{m}_loo"],
                        "by_loo_rmse": by_rmse, "best_loo_rmse": scored[by_rmse][f"{m}_loo"],
                        "candidates": sorted(scored)}
    return out


def _fmt(values: List[Optional[float]], spec: str = ".2f") -> str:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "–"
    st = stats(v)
    return f"{st['mean']:{spec}}" + (f" ± {st['std']:{spec}}" if len(v) > 1 else "")


def render(table: dict, sel: dict) -> str:
    parts = []
    header = ["candidate", "seeds", "sm train", "sm LOO", "sm oracle LOO", "waiting LOO [cm]", "mo train", "mo LOO",
              "held-out nats/pt", "w chosen (LOO fits)"]
    for d, by_p in table.items():
        for p, by_c in by_p.items():
            rows = []
            for cand in CANDIDATES:
                if cand not in by_c:
                    continue
                seeds = by_c[cand]
                col = lambda k: [r.get(k) for r in seeds.values()]
                chosen = sorted({str(w if isinstance(w, str) else round(w, 4)) for r in seeds.values()
                                 for w in r["weights_chosen"]})
                m = "sm" if any(r.get("sm_loo") is not None for r in seeds.values()) else "mo"
                rows.append([cand, len(seeds), _fmt(col("sm_train")), _fmt(col("sm_loo")), _fmt(col("oracle_loo")),
                             _fmt(col("wait_loo"), ".1f"), _fmt(col("mo_train")), _fmt(col("mo_loo")),
                             _fmt(col(f"{m}_heldout_nats"), ".3f"), ", ".join(chosen) if cand == "held-out grid" else ""])
            parts.append(f"### {d}, {PROTOCOLS[p]} — RMSE [cm], mean ± std over seeds of the demo means\n\n"
                         + markdown_table(header, rows))
    srows = [[k, v["by_heldout_likelihood"], f"{v['its_loo_rmse']:.2f}", v["by_loo_rmse"], f"{v['best_loo_rmse']:.2f}",
              len(v["candidates"])] for k, v in sel.items()]
    parts.append("### Selection criteria (outer leave-one-out): the candidate each picks and its LOO RMSE\n\n"
                 + markdown_table(["data / protocol / model / seed", "best held-out likelihood", "its LOO RMSE",
                                   "best LOO RMSE", "its LOO RMSE", "candidates compared"], srows))
    return "\n\n".join(parts)


def main(argv=None) -> dict:
    p = parser(__doc__.splitlines()[0], NAME)
    p.add_argument("--seeds", type=int, default=3, help="seeds seed … seed+K-1 (default 3)")
    p.add_argument("--data", nargs="+", choices=DATA, default=list(DATA), help="data sets (default all)")
    p.add_argument("--candidates", nargs="+", choices=list(CANDIDATES), default=list(CANDIDATES))
    p.add_argument("--cache", default=None, help="cell cache folder (default OUT/cache)")
    p.add_argument("--all-models", action="store_true", help="both models under both protocols")
    p.add_argument("--pbdlib-seeds", type=int, default=None, help="seeds of the pbdlib demos (default --seeds)")
    add_arguments(p)
    args = p.parse_args(argv)
    t0 = time.time()
    torch.set_num_threads(1)
    if args.quick and args.data == list(DATA):
        args.data = ["dressing"]  # a smoke run: the synthetic data only
    data = [d for d in args.data if d != "pbdlib" or pbdlib_root() is not None]
    skipped = {d: pbdlib_missing() for d in args.data if d not in data}
    seeds = list(range(args.seed, args.seed + (1 if args.quick else args.seeds)))
    candidates = ["w = 1", "auto"] if args.quick and args.candidates == list(CANDIDATES) else args.candidates
    cells = []
    for d in data:
        n_seeds = args.pbdlib_seeds if d == "pbdlib" and args.pbdlib_seeds else len(seeds)
        cells += cells_for([d], seeds[:n_seeds], args.quick, candidates, args.all_models)
    results, sweep = run_sweep(cell, cells, args.cache or args.out / "cache", backend=args.backend,
                               workers=args.workers, address=args.address, desc=NAME)
    table = summarise(cells, results)
    sel = selection(table)
    text = render(table, sel)
    print(text)
    warnings = sorted({w for r in results for w in r["fit_warnings"]})
    metrics = {"table": table, "selection": sel, "seeds": seeds, "data": data, "skipped": skipped,
               "candidates": {k: repr(v[0]) for k, v in CANDIDATES.items() if k in candidates},
               "heldout_grid": [repr(w) for w in HELDOUT_GRID], "n_cells": len(cells),
               "cells_computed": sweep["computed"], "fit_warnings": warnings, "seconds": time.time() - t0}
    metrics["seed"] = args.seed
    write_outputs(args.out, metrics, text, "E-step stream weights: every candidate on the same folds")
    _figure(table, args.out / "stream_weights.png")
    print(f"\nresults in {args.out}/ ({metrics['seconds']:.0f} s)")
    return metrics


def _figure(table: dict, path) -> None:
    """Leave-one-out RMSE of every candidate (sensorimotor under (i), only motor under (ii)), one panel per data set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(table), figsize=(6 * len(table), 4), squeeze=False)
    for ax, (d, by_p) in zip(axes[0], table.items()):
        cands = [c for c in CANDIDATES if any(c in by_c for by_c in by_p.values())]
        for j, (p, key) in enumerate((("all_demos", "sm_loo"), ("dressing_only", "mo_loo"))):
            vals = [[r.get(key) for r in by_p.get(p, {}).get(c, {}).values()] for c in cands]
            means = [stats([v for v in vs if v is not None])["mean"] if any(v is not None for v in vs) else float("nan")
                     for vs in vals]
            ax.bar([i + 0.4 * j for i in range(len(cands))], means, width=0.4,
                   label=f"{PROTOCOLS[p]}: {'sensorimotor' if key == 'sm_loo' else 'only motor'}")
        ax.set_xticks([i + 0.2 for i in range(len(cands))], cands, rotation=30, ha="right")
        ax.set(title=d, ylabel="leave-one-out RMSE [cm]")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
