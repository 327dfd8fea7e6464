"""Benchmark: is EM's E-step compute-bound in the batch of restarts? (issue 17 §3, folds as a batch)

The question: would fitting the F leave-one-out folds of an experiment as one batched call
(folds × restarts stacked, as ``HSMM.fit`` already stacks restarts) beat F separate fits? Only if
the per-restart cost of an EM iteration falls as the batch grows; if the time is linear in the
batch, stacking buys nothing.

Workload: the dressing experiment's full data (synthetic, seed 0: 5 dressing and 3 waiting
demos), its model (``SensorimotorHSMM``, K = 10, Dmax from ``duration_bound``, the sensory block)
and its restarts' initialisation ("bins"), the training set of one leave-one-out fold (7 demos).
Timed, per kernel backend, the fastest of ``--repeats`` calls on one torch thread (the calls
interleaved round by round; a shared machine's load only ever adds time; medians recorded too):

* ``e_step`` (forward-backward of every restart and the statistics) for R = 1, 2, 4, 8, 16, 32
  restarts; ``m_step`` beside it, to show the E-step is what counts;
* the stacked folds: one E-step of F × 10 restarts over all 8 demos (each fold's restarts would
  see every demo, its left-out one masked out of the statistics) against F E-steps of 10
  restarts over 7 demos, F = 8.

``per_restart_ms`` is t(R) / R; ``vs_linear`` is t(R) / (R · t(1)): 1 for compute-bound work
(linear in the batch), below 1 where batching amortises fixed costs.

Prints a markdown table and writes ``benchmarks/results/folds.json``.
Run: ``python benchmarks/folds.py [--repeats N] [--backends cpp,torch]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from _report import report  # benchmarks/ is on sys.path when a script runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments._harness import duration_bound  # noqa: E402
from experiments.dressing import synthetic_task  # noqa: E402
from experiments.tasks.dressing import synthetic_dressing  # noqa: E402
from torchhsmm import kernels  # noqa: E402
from torchhsmm.em import e_step, m_step, pack_demos, params_from_labels  # noqa: E402
from torchhsmm.init import initial_labels  # noqa: E402
from torchhsmm.sensorimotor import SensorimotorHSMM  # noqa: E402

SIZES = (1, 2, 4, 8, 16, 32)
RESTARTS = 10  # the dressing experiment's restarts per fit


def _start(model, packed, n_restarts: int, reg_var, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    labels = initial_labels("bins", packed.X, packed.lengths.tolist(), model.n_states, n_restarts, g)
    return params_from_labels(packed, labels, model.n_states, reg_var, model.block_mask(), 1.0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--backends", default="cpp,torch")
    p.add_argument("--sizes", default=",".join(map(str, SIZES)), help="restart batch sizes R (comma-separated)")
    p.add_argument("--folds", type=int, default=None, help="folds stacked (default: every demo, 8)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "folds.json"))
    args = p.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    if sizes[0] != 1:
        raise ValueError(f"--sizes must start with 1 (the linear reference); got {args.sizes!r}")
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    demos = synthetic_dressing(5, 3, task=synthetic_task(False), generator=g).demos
    Dmax = duration_bound(demos)
    model = SensorimotorHSMM(10, demos.n_frames, demos.dim, demos.s.shape[-1], Dmax, dtype=demos.x.dtype)
    obs = model.demo_observations(demos)
    reg_var = model._reg_variance(model.regularisation(0.01, 0.3))
    fold = pack_demos([obs[n] for n in range(1, demos.n_demos)])  # the fold leaving demo 0 out
    every = pack_demos(list(obs))
    F = demos.n_demos if args.folds is None else args.folds
    out = {"n_demos": demos.n_demos, "n_train": demos.n_demos - 1, "n_states": model.n_states, "max_duration": Dmax,
           "n_dims": model.n_dims, "points_train": int(fold.lengths.sum()), "sizes": sizes, "n_folds": F,
           "repeats": args.repeats, "cpu_count": os.cpu_count(), "torch": torch.__version__,
           "loadavg_before": list(os.getloadavg())}
    rows = []
    for backend in args.backends.split(","):
        if backend == "cpp" and kernels.get_backend() != "cpp":
            out[backend] = None
            rows.append([f"{backend}", "–", "the compiled kernels could not be built"])
            continue
        with kernels.use_backend(backend):
            starts = {R: _start(model, fold, R, reg_var) for R in sizes}
            stats = {R: e_step(fold, starts[R], Dmax) for R in sizes}  # also the warm-up
            stacked = _start(model, every, F * RESTARTS, reg_var)
            single = _start(model, fold, RESTARTS, reg_var)
            jobs = {**{("e", R): (lambda R=R: e_step(fold, starts[R], Dmax)) for R in sizes},
                    **{("m", R): (lambda R=R: m_step(stats[R], starts[R], reg_var, model.block_mask())) for R in sizes},
                    ("stacked",): lambda: e_step(every, stacked, Dmax), ("single",): lambda: e_step(fold, single, Dmax)}
            e_step(every, stacked, Dmax)
            times = {k: [] for k in jobs}
            for _ in range(args.repeats):  # rounds over every job: a burst of load touches them alike
                for k, fn in jobs.items():
                    t0 = time.perf_counter()
                    fn()
                    times[k].append(time.perf_counter() - t0)
            best = {k: 1e3 * min(v) for k, v in times.items()}  # load only ever adds time
            res = {"e_step_ms": {R: best[("e", R)] for R in sizes},
                   "e_step_median_ms": {R: 1e3 * statistics.median(times[("e", R)]) for R in sizes},
                   "m_step_ms": {R: best[("m", R)] for R in sizes}}
            res["per_restart_ms"] = {R: res["e_step_ms"][R] / R for R in sizes}
            res["vs_linear"] = {R: res["e_step_ms"][R] / (R * res["e_step_ms"][1]) for R in sizes}
            # folds stacked: one E-step of F × 10 restarts over all demos, against F E-steps of 10 over N - 1
            res["stacked_folds_e_step_ms"] = best[("stacked",)]
            res["separate_folds_e_step_ms"] = F * best[("single",)]
            res["stacked_vs_separate"] = res["stacked_folds_e_step_ms"] / res["separate_folds_e_step_ms"]
        out[backend] = res
        for R in sizes:
            rows.append([f"{backend}: E-step, R = {R}", f"{res['e_step_ms'][R]:.1f} ms",
                         f"{res['per_restart_ms'][R]:.2f} ms per restart, {res['vs_linear'][R]:.2f} × linear; "
                         f"M-step {res['m_step_ms'][R]:.1f} ms"])
        rows.append([f"{backend}: {F} folds × {RESTARTS} restarts stacked, one E-step",
                     f"{res['stacked_folds_e_step_ms']:.0f} ms",
                     f"{F} separate E-steps of {RESTARTS}: {res['separate_folds_e_step_ms']:.0f} ms "
                     f"(ratio {res['stacked_vs_separate']:.2f})"])
    out["loadavg_after"] = list(os.getloadavg())
    rows.append(["load average", f"{out['loadavg_before'][0]:.2f} → {out['loadavg_after'][0]:.2f}",
                 "a 2-core machine shared with other jobs"])
    report(rows, out, args.out)


if __name__ == "__main__":
    main()
