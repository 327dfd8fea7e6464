"""Benchmark: MAP-EM with conjugate priors against eq. 19's Tikhonov EM, SVI and NUTS, in one run.

Workload: the ring HSMM of ``experiments.priors`` (K = 4, 3-D, Dmax = 40), 8 training demos of
100-160 steps. EM: ``fit`` with 20 restarts at the default tolerance (1e-4 relative), eq. 19
(σ = 1e-3) against ``weak_prior``, MAP-EM at its default (SQUAREM-accelerated, ``accelerate=None``)
and plain (``accelerate=False``, the peer of before the acceleration); repeats interleave the three.
The variants converge in different numbers of iterations (E-steps, rejected extrapolations
included), so the cost per restart-iteration (time / Σ n_iter) is reported as well, and the best
restart's objective per point of both MAP-EM runs (the same fixed point to the tolerance). The
restarts run as one batch, so the time follows the slowest restart's iterations (printed too);
process (CPU) time beside the wall time, as the machine may be shared. SVI: one step (full latent
set, low-rank guide from the MAP fit) on the same demos. NUTS: the tiny model of the test suite
(K = 2, 1-D, means latent, two demos of 30 steps), 100 warmup and 100 samples.

Prints a markdown table and writes ``benchmarks/results/bayes.json`` (seconds unless named).
One thread. Run: ``python benchmarks/bayes.py [--repeats N] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from _report import report  # benchmarks/ is on sys.path when a script runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.tasks.ring import ring_model, sample_set  # noqa: E402
from torchhsmm.bayes import BayesianHSMM, weak_prior  # noqa: E402
from torchhsmm.hsmm import HSMM  # noqa: E402

F64 = torch.float64


def em_seconds(demos, prior, reg, accelerate=None):
    model = HSMM(4, 3, 40)
    kw = dict(n_restarts=20, generator=torch.Generator().manual_seed(0), verbose=False)
    t0, c0 = time.perf_counter(), time.process_time()
    if prior is not None:
        res = model.fit(demos, prior=prior, accelerate=accelerate, **kw)
    else:
        res = model.fit(demos, reg=reg, **kw)
    return time.perf_counter() - t0, model, int(res.n_iter.sum()), (res, time.process_time() - c0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bayes.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import pyro

    g = torch.Generator().manual_seed(0)
    true = ring_model(g)
    demos = sample_set(true, 8, 100, 61, g)
    prior = weak_prior(HSMM(4, 3, 40), demos)
    tik, mp, plain = [], [], []
    cpu = {"tik": [], "map": [], "plain": []}
    for _ in range(args.repeats):
        t, _, it_tik, (res_tik, c) = em_seconds(demos, None, 1e-3)
        tik.append(t)
        cpu["tik"].append(c)
        t, model, it_map, (res_map, c) = em_seconds(demos, prior, None)
        mp.append(t)
        cpu["map"].append(c)
        t, _, it_plain, (res_plain, c) = em_seconds(demos, prior, None, accelerate=False)
        plain.append(t)
        cpu["plain"].append(c)
    t_tik, t_map, t_plain = statistics.median(tik), statistics.median(mp), statistics.median(plain)
    c_tik, c_map, c_plain = (statistics.median(cpu[k]) for k in ("tik", "map", "plain"))
    slow = {k: int(r.n_iter.max()) for k, r in (("tik", res_tik), ("map", res_map), ("plain", res_plain))}
    per_tik, per_map, per_plain = 1000 * t_tik / it_tik, 1000 * t_map / it_map, 1000 * t_plain / it_plain
    best_map = res_map.history[res_map.best][-1]
    best_plain = res_plain.history[res_plain.best][-1]

    # SVI: time steps after a short warm-up (the first builds the guide)
    pyro.set_rng_seed(0)
    bh = BayesianHSMM(model, prior)
    from pyro.infer import SVI, Trace_ELBO
    from pyro.infer.autoguide import AutoLowRankMultivariateNormal, init_to_value

    x, lengths = bh._pad(demos)
    pyro.clear_param_store()
    guide = AutoLowRankMultivariateNormal(bh.model, init_loc_fn=init_to_value(values=bh.sites_from_params(model.params())),
                                          init_scale=0.05)
    svi = SVI(bh.model, guide, pyro.optim.Adam({"lr": 0.01}), Trace_ELBO())
    for _ in range(3):
        svi.step(x, lengths)
    n_steps = 20
    t0 = time.perf_counter()
    for _ in range(n_steps):
        svi.step(x, lengths)
    svi_ms = 1000 * (time.perf_counter() - t0) / n_steps

    # NUTS on the tiny model
    gt = torch.Generator().manual_seed(5)
    tiny = HSMM(2, 1, 10)
    tiny.means.copy_(torch.tensor([[-1.5], [1.5]], dtype=F64))
    tiny.scale_tril.copy_(torch.full((2, 1, 1), 0.6, dtype=F64))
    tiny.dur_mean.copy_(torch.tensor([4.0, 6.0], dtype=F64))
    tiny.dur_std.copy_(torch.tensor([1.0, 1.5], dtype=F64))
    tdemos = [tiny.sample(30, generator=gt).x for _ in range(2)]
    pyro.set_rng_seed(1)
    t0 = time.perf_counter()
    BayesianHSMM(tiny, weak_prior(tiny, tdemos), latent=("means",)).nuts(tdemos, num_samples=100, warmup_steps=100,
                                                                         max_tree_depth=3)
    nuts_s = time.perf_counter() - t0

    ratio = t_map / t_tik
    ratio_plain = t_plain / t_tik
    results = {"map_em_20_restarts_s": t_map, "tikhonov_em_20_restarts_s": t_tik, "map_over_tikhonov": ratio,
               "map_em_runs_s": mp, "tikhonov_em_runs_s": tik, "map_em_restart_iterations": it_map,
               "tikhonov_em_restart_iterations": it_tik, "map_em_ms_per_restart_iteration": per_map,
               "tikhonov_em_ms_per_restart_iteration": per_tik,
               "map_em_plain_20_restarts_s": t_plain, "map_em_plain_runs_s": plain,
               "map_em_plain_restart_iterations": it_plain, "map_em_plain_ms_per_restart_iteration": per_plain,
               "map_plain_over_tikhonov": ratio_plain, "map_over_tikhonov_iterations": it_map / it_tik,
               "map_over_tikhonov_target": 1.2, "map_em_accelerate": "default (SQUAREM)",
               "map_em_20_restarts_cpu_s": c_map, "map_em_plain_20_restarts_cpu_s": c_plain,
               "tikhonov_em_20_restarts_cpu_s": c_tik, "map_over_tikhonov_cpu": c_map / c_tik,
               "map_plain_over_tikhonov_cpu": c_plain / c_tik, "map_em_slowest_restart_iterations": slow["map"],
               "map_em_plain_slowest_restart_iterations": slow["plain"],
               "tikhonov_em_slowest_restart_iterations": slow["tik"],
               "map_em_best_objective_per_point": best_map, "map_em_plain_best_objective_per_point": best_plain,
               "svi_step_ms": svi_ms, "nuts_tiny_s": nuts_s, "nuts_tiny_samples": 100, "nuts_tiny_warmup": 100,
               "workload": "ring HSMM K=4, 3-D, Dmax=40, 8 demos of 100-160 steps",
               "torch": torch.__version__, "pyro": pyro.__version__, "python": platform.python_version(),
               "threads": torch.get_num_threads()}
    rows = [["map_em_20_restarts_s", f"{t_map:.2f}", f"median of {args.repeats}; weak_prior, default (SQUAREM); "
                                                      f"{it_map} restart-iterations"],
            ["map_em_plain_20_restarts_s", f"{t_plain:.2f}", f"peer: accelerate=False (before); {it_plain} "
                                                            "restart-iterations"],
            ["tikhonov_em_20_restarts_s", f"{t_tik:.2f}", f"peer: eq. 19, same data; {it_tik} restart-iterations"],
            ["MAP / Tikhonov", f"{ratio:.2f}× wall, {c_map / c_tik:.2f}× CPU ({it_map} vs {it_tik} restart-iterations, "
                               f"slowest restart {slow['map']} vs {slow['tik']})", "target ≤ 1.2×"],
            ["MAP plain / Tikhonov", f"{ratio_plain:.2f}× wall, {c_plain / c_tik:.2f}× CPU ({it_plain} vs {it_tik} "
                                     f"restart-iterations, slowest restart {slow['plain']} vs {slow['tik']})",
             "before (accelerate=False)"],
            ["ms per restart-iteration, MAP / plain / Tikhonov", f"{per_map:.1f} / {per_plain:.1f} / {per_tik:.1f}",
             f"{per_map / per_tik:.2f}×"],
            ["best objective per point, MAP / plain", f"{best_map:.6f} / {best_plain:.6f}",
             "log-likelihood + log-prior; same fixed point"],
            ["svi_step_ms", f"{svi_ms:.1f}", "one ELBO step, low-rank MVN guide, 8 demos"],
            ["nuts_tiny_s", f"{nuts_s:.1f}", "K=2, 1-D, means latent; 100 warmup + 100 samples"]]
    report(rows, results, args.out)


if __name__ == "__main__":
    main()
