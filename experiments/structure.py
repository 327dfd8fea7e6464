"""Skill structure over initialisations and sensory regularisation: the paper's Figs 14-17 (sec. 4.3).

The task (:mod:`experiments.tasks.structure`): the robot repeats a circle; in some demos the
person brings the hand close and the robot completes the loop, then hands over. An HSMM over the
15-D observations (two frames with position and velocity, and the hand position as sensory data)
is fitted from 20 random initialisations (one batched ``HSMM.fit``); every converged restart is
classified by :func:`torchhsmm.structure.classify_loop_and_exit` into the classes of Fig. 16:
(a) one periodic loop and one hand-over path shared by all demos that leave it, (b) the hand-over
split into two or more paths, (c) anything else (the issue's definition, in ``proportions``).
A restart whose loop is walked along two or more paths (per-demo copies of an arc) while the rest
of the skeleton holds is (c) there; ``proportions_any_part_split`` counts it as (b), after the
paper's caption of Fig. 16(b) ("a part of the skill was divided in two paths"), with its own
``claims_any_part_split``. The generator's labels (which demos hand over) are used only to check
the classifier (``a_exits_match_truth``).

Fig. 17: σ_P = 0.01 m, σ_v = 0.05 m/s (eq. 19), the sensory σ from 0.025 m to 0.225 m (9
levels), 20 initialisations each, with 5 demos (the paper's) and with 8 and 10. The paper's
claims checked from the numbers: less sensory regularisation gives more (b), then more (c)
(``less_reg_more_b_then_c``: the σ-centroid of the (a) mass lies above that of (b), which lies
above that of (c)), and more demos give more (a) (``more_demos_more_a``: the mean proportion of
(a) over the levels is larger with 8 and with 10 demos than with 5).

K = 6: the circle needs at least four states (a Gaussian per quarter keeps the velocity direction
within ±45° and a loop needs ≥ 2 states anyway), the hand-over one or two (a single straight
reach); more states leave spare ones that EM spends on per-demo copies of loop arcs (measured
with K = 8, 10 restarts at σ_s = 0.225 and 0.025 m: no (a), every restart's loop walked along
two or more paths). Dmax = 60 steps (3 s,
1.5 loops): loop segments last ~10 steps, the hand-over ~20-40.

Each (variant, level) cell is a pure function of its settings run by :mod:`experiments._sweep`
(cached in ``OUT/cells``, so a rerun skips finished cells).

Run: ``python -m experiments.structure [--quick] [--seed N] [--out DIR] [--workers N]
[--backend serial|process|ray] [--address ADDR]``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

import torch

from torchhsmm.em import Params
from torchhsmm.structure import analyse, classify_loop_and_exit, format_route

from . import _sweep
from ._common import ClaimCheck, fit_collecting_notes, markdown_table, parser, write_outputs
from .tasks.structure import observations, regularisation, structure_demos, structure_model

NAME = "structure"
N_STATES = 6
MAX_DURATION = 60
SIGMA_P, SIGMA_V = 0.01, 0.05
FULL = dict(levels=[round(0.025 + 0.025 * i, 3) for i in range(9)], variants=[5, 8, 10], n_inits=20, max_iter=100)
QUICK = dict(levels=[0.225, 0.025], variants=[5], n_inits=3, max_iter=25)


def _params_to_json(p: Params) -> Dict[str, list]:
    return {name: value.tolist() for name, value in zip(Params._fields, p) if value is not None}


def params_from_json(d: Dict[str, list]) -> Params:
    # a model without an end event (or a cell cached before there was one) has no "log_end"
    return Params(*(torch.tensor(d[name], dtype=torch.float64) if name in d else None for name in Params._fields))


def structure_cell(s: dict) -> dict:
    """One cell of the sweep: fit ``n_inits`` random restarts and classify each (pure function of ``s``)."""
    torch.manual_seed(s["fit_seed"])
    demos = structure_demos(s["n_demos"], s["data_seed"])
    ys = [observations(d) for d in demos]
    model = structure_model(s["n_states"], s["max_duration"])
    start = time.perf_counter()
    result, notes = fit_collecting_notes(
        model, ys, n_restarts=s["n_inits"], init="random", max_iter=s["max_iter"],
        reg=regularisation(s["sigma_p"], s["sigma_v"], s["sigma_s"]),
        generator=torch.Generator().manual_seed(s["fit_seed"]), verbose=False)
    fit_s = time.perf_counter() - start
    truth = sorted(n for n, d in enumerate(demos) if d.handover)
    restarts = []
    for r in range(s["n_inits"]):
        model.set_params(result.params.index(r))
        st = analyse(model, ys)
        c = classify_loop_and_exit(st)
        restarts.append({"class": c.label, "class_any_part": c.label_any_part, "loop_split": c.loop_split,
                         "reason": c.reason, "log_likelihood": float(result.log_likelihood[r]),
                         "converged": bool(result.converged[r]), "n_iter": int(result.n_iter[r]),
                         "exiting_demos": c.exiting_demos, "exits_match_truth": c.exiting_demos == truth,
                         "routes": [[format_route(route), demos_] for route, demos_ in st.routes],
                         "branches": sum(len(v) for v in st.branches.values()), "bimodal": st.bimodal,
                         "broad": st.broad})
    best = {}
    for label in BEST_KINDS:
        idx = [r for r, x in enumerate(restarts) if _is_kind(x, label)]
        if idx:
            r = max(idx, key=lambda r: restarts[r]["log_likelihood"])
            best[label] = {"restart": r, "params": _params_to_json(result.params.index(r))}
    return {"restarts": restarts, "best": best, "notes": sorted(set(notes)), "fit_seconds": fit_s,
            "handover_demos": truth}


BEST_KINDS = ("a", "b", "c", "b_loop", "c_strict")  # b_loop: loop walked two ways; c_strict: (c) in both countings


def _is_kind(x: dict, kind: str) -> bool:
    if kind == "b_loop":
        return x["loop_split"]
    if kind == "c_strict":
        return x["class_any_part"] == "c"
    return x["class"] == kind


def sweep_cells(cfg: dict, seed: int) -> List[dict]:
    return [{"n_demos": n, "sigma_s": sigma, "sigma_p": SIGMA_P, "sigma_v": SIGMA_V, "n_inits": cfg["n_inits"],
             "n_states": N_STATES, "max_duration": MAX_DURATION, "max_iter": cfg["max_iter"],
             "data_seed": seed, "fit_seed": seed * 1000 + i}
            for n in cfg["variants"] for i, sigma in enumerate(cfg["levels"])]


def cell_cost(s: dict) -> float:
    """A cell's relative cost for the sweep's longest-first order: EM's work grows with demos × restarts."""
    return s["n_demos"] * s["n_inits"] * s["max_iter"]


def proportions(cells: List[dict], results: List[dict], key: str = "class") -> List[dict]:
    out = []
    for s, res in zip(cells, results):
        labels = [x[key] for x in res["restarts"]]
        out.append({"sigma_s": s["sigma_s"], "n_demos": s["n_demos"], "n_inits": len(labels),
                    **{c: labels.count(c) / len(labels) for c in "abc"}})
    return out


def _centroid(rows: List[dict], label: str):
    mass = sum(r[label] for r in rows)
    return sum(r["sigma_s"] * r[label] for r in rows) / mass if mass > 0 else None


def claims(props: List[dict]) -> Tuple[dict, ClaimCheck]:
    """The paper's two claims computed from the proportions (module docstring).

    Returns the booleans with the numbers kept beside them (as metrics.json holds them) and the
    :class:`~experiments._common.ClaimCheck` with each claim's name and reason.
    """
    five = [p for p in props if p["n_demos"] == 5]
    cent = {c: _centroid(five, c) for c in "abc"}
    ordered = all(v is not None for v in cent.values()) and cent["a"] > cent["b"] > cent["c"]
    mean_a = {n: sum(p["a"] for p in props if p["n_demos"] == n) / max(1, sum(p["n_demos"] == n for p in props))
              for n in sorted({p["n_demos"] for p in props})}
    more = len(mean_a) > 1 and all(mean_a[n] > mean_a[5] for n in mean_a if n != 5)
    c = ClaimCheck()
    absent = [k for k, v in cent.items() if v is None]
    c.check("less_reg_more_b_then_c", "Fig. 16: less sensory regularisation gives (b), then (c), more often",
            bool(ordered),
            f"class ({absent[0]}) never occurs with 5 demos, so the σ_S centroids cannot be ordered." if absent else
            f"with 5 demos the σ_S centroids of classes (a), (b), (c) are {cent['a']:.3g}, {cent['b']:.3g}, "
            f"{cent['c']:.3g}: {'' if ordered else 'not '}decreasing.")
    others = ", ".join(f"{mean_a[n]:.2f} with {n}" for n in mean_a if n != 5)
    c.check("more_demos_more_a", "Fig. 17: more demonstrations give the shared structure (a) more often", bool(more),
            f"the mean share of class (a) is {mean_a.get(5, float('nan')):.2f} with 5 demos against "
            f"{others or 'no other number of demos'}: {'' if more else 'not '}larger with more demos.")
    values = {"sigma_centroid_5_demos": cent, "mean_a_by_n_demos": {str(n): v for n, v in mean_a.items()}}
    return {**c.holds, **values}, c


def main(argv=None) -> dict:
    p = parser(__doc__.splitlines()[0], NAME)
    _sweep.add_arguments(p)
    args = p.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    cells = sweep_cells(cfg, args.seed)
    t0 = time.perf_counter()
    results, stats = _sweep.run_sweep(structure_cell, cells, args.out / "cells", backend=args.backend,
                                      workers=args.workers, address=args.address, desc="structure cells",
                                      cost=cell_cost)
    wall = time.perf_counter() - t0
    props = proportions(cells, results)
    cl, checked = claims(props)
    props_any = proportions(cells, results, "class_any_part")
    cl_any, checked_any = claims(props_any)
    restarts = [x for res in results for x in res["restarts"]]
    a_runs = [x for x in restarts if x["class"] == "a"]
    metrics = {
        "seed": args.seed, "quick": args.quick, "n_states": N_STATES, "max_duration": MAX_DURATION,
        "sigma_p": SIGMA_P, "sigma_v": SIGMA_V, "proportions": props, "claims": cl,
        "proportions_any_part_split": props_any, "claims_any_part_split": cl_any,
        "a_exits_match_truth": (sum(x["exits_match_truth"] for x in a_runs) / len(a_runs)) if a_runs else None,
        "converged_share": sum(x["converged"] for x in restarts) / len(restarts),
        "fit_seconds_per_cell": [res["fit_seconds"] for res in results],
        "em_notes": sorted({n for res in results for n in res["notes"]})[:10],
        "sweep": {"cells": len(cells), "cached": stats["cached"], "computed": stats["computed"],
                  "wall_seconds": wall, "backend": args.backend, "workers": args.workers},
    }
    checked.record(metrics, "claims", extra=cl)  # the names and reasons beside the booleans
    checked_any.record(metrics, "claims_any_part_split", extra=cl_any)
    rows = [[p_["n_demos"], f"{p_['sigma_s']:.3f}", p_["n_inits"], f"{p_['a']:.2f}", f"{p_['b']:.2f}", f"{p_['c']:.2f}",
             f"{q['b']:.2f}", f"{q['c']:.2f}"] for p_, q in zip(props, props_any)]
    table = markdown_table(["demos", "σ_s (m)", "inits", "(a)", "(b) hand-over split", "(c)",
                            "(b) any part split", "(c) then"], rows)
    table += (f"\n\nClaims: less sensory regularisation → more (b), then more (c): **{cl['less_reg_more_b_then_c']}** "
              f"(σ-centroids, 5 demos: {_fmt(cl['sigma_centroid_5_demos'])}); more demos → more (a): "
              f"**{cl['more_demos_more_a']}** (mean share of (a): {_fmt(cl['mean_a_by_n_demos'])}).\n"
              f"(a) models whose exit demos are exactly the hand-over demos: {metrics['a_exits_match_truth']}.\n"
              f"Counting a loop walked along two paths as (b) too (Fig. 16's caption: \"a part of the skill was "
              f"divided in two paths\"): less reg → more (b) then (c): **{cl_any['less_reg_more_b_then_c']}** "
              f"(σ-centroids: {_fmt(cl_any['sigma_centroid_5_demos'])}); more demos → more (a): "
              f"**{cl_any['more_demos_more_a']}**.")
    print(table)
    write_outputs(args.out, metrics, table, "Skill structure over initialisations (Figs 14-17)")
    _figures(cells, results, props, args.out, props_any)
    print(f"results in {args.out}/")
    return metrics


def _fmt(d: dict) -> str:
    return ", ".join(f"{k}: {'–' if v is None else f'{v:.3f}'}" for k, v in d.items())


def _pick(cells, results, label: str):
    """The 5-demo cell with the most restarts of ``label`` (ties: larger σ), and its best restart."""
    cand = [(sum(_is_kind(x, label) for x in res["restarts"]), s["sigma_s"], i)
            for i, (s, res) in enumerate(zip(cells, results)) if s["n_demos"] == min(c["n_demos"] for c in cells)
            and label in res["best"]]
    if not cand:
        return None
    i = max(cand)[2]
    return cells[i], results[i]["best"][label]


def _rebuild(s: dict, best: dict):
    demos = structure_demos(s["n_demos"], s["data_seed"])
    ys = [observations(d) for d in demos]
    model = structure_model(s["n_states"], s["max_duration"])
    model.set_params(params_from_json(best["params"]))
    return demos, ys, model


def _figures(cells, results, props, out: Path, props_any=None) -> None:
    from torchhsmm.plot import ellipse

    from ._plots import agg, structure_graph

    plt = agg()
    variants = sorted({p["n_demos"] for p in props})
    panels = [(props, "(b): hand-over split")] + ([(props_any, "(b): any part split")] if props_any else [])
    fig, axes = plt.subplots(len(panels), len(variants), figsize=(4.2 * len(variants), 3.4 * len(panels)),
                             squeeze=False)
    for (table, rule), ax_row in zip(panels, axes):
        _bars(ax_row, table, variants, rule)
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle("Fig. 17: classes of structure over random initialisations")
    fig.tight_layout()
    fig.savefig(out / "proportions.png", dpi=120)
    plt.close(fig)
    _graphs_and_states(cells, results, out, plt, structure_graph, ellipse)


def _bars(ax_row, props, variants, rule):
    for ax, n in zip(ax_row, variants):
        rows = sorted((p for p in props if p["n_demos"] == n), key=lambda p: p["sigma_s"])
        x = list(range(len(rows)))
        bottom = [0.0] * len(rows)
        for label, color in zip("abc", ("C2", "C1", "C3")):
            h = [r[label] for r in rows]
            ax.bar(x, h, bottom=bottom, color=color, label=f"({label})")
            bottom = [b + v for b, v in zip(bottom, h)]
        ax.set_xticks(x, [f"{r['sigma_s']:.3f}" for r in rows], rotation=60, fontsize=7)
        ax.set(xlabel="sensory σ (m)", ylabel="proportion", ylim=(0, 1), title=f"{n} demos; {rule}")


def _graphs_and_states(cells, results, out, plt, structure_graph, ellipse):
    colors = [f"C{k}" for k in range(10)]
    best_a = None
    for label, title in (("a", "best (a): the desired structure"), ("b", "(b): hand-over split"),
                         ("c", "(c): other structure")):
        pick = _pick(cells, results, "c_strict" if label == "c" else label)
        if pick is None and label == "c":
            pick = _pick(cells, results, "c")
        elif label == "c":
            title = "(c): other structure (also (c) when loop splits count as (b))"
        if pick is None and label == "b":
            pick = _pick(cells, results, "b_loop")
            title = "(b) any part split: the loop walked along two paths (no hand-over split found)"
        fig, ax = plt.subplots(figsize=(6, 3.5))
        if pick is None:
            ax.text(0.5, 0.5, f"no restart of class ({label}) in the sweep", ha="center", transform=ax.transAxes)
            ax.axis("off")
        else:
            s, best = pick
            demos, ys, model = _rebuild(s, best)
            st = analyse(model, ys)
            structure_graph(ax, st, f"{title}\n{s['n_demos']} demos, σ_s = {s['sigma_s']} m, restart {best['restart']}",
                            colors)
            if label == "a":
                best_a = (demos, ys, model)
        fig.tight_layout()
        fig.savefig(out / f"graph_{label}.png", dpi=120)
        plt.close(fig)

    if best_a is None:
        return
    demos, ys, model = best_a
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    panels = ((12, 13, "(a) user's hand (sensory), m"), (0, 1, "(b) robot, global frame, m"),
              (6, 7, "(c) robot, hand frame, m"))
    for ax, (i, j, title) in zip(axes, panels):
        for d, y in zip(demos, ys):
            ax.plot(y[:, i], y[:, j], color="k" if d.handover else "0.6", lw=0.7)
        cov = model.covariances
        for k in range(model.n_states):
            ellipse(ax, model.means[k, [i, j]], cov[k][[i, j]][:, [i, j]], colors[k % 10], alpha=0.35, n_std=2)
            ax.text(float(model.means[k, i]), float(model.means[k, j]), str(k), fontsize=8, ha="center")
        ax.set(title=title, aspect="equal")
    fig.suptitle("Fig. 15: demos (black: hand-over, grey: periodic) and the states of the best (a) model (2σ)")
    fig.tight_layout()
    fig.savefig(out / "demos_states.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
