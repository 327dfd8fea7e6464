"""Benchmark: HSMM EM (batched restarts) and the online filter against hmmlearn, in one run.

Workload (issue 2): 5 demos of lengths 180/190/196/202/212 (980 points), 15 dims, K = 10,
Dmax = 100, full covariance, sampled from a fixed left-to-right HSMM with a fixed seed.

Prints a markdown table and writes ``benchmarks/results/em.json`` (seconds unless named).
Every timing runs on one thread, torch and BLAS alike (threadpoolctl): on a shared 2-core machine
small torch ops slow down by 10× or more when their second thread waits for a busy core, and the
peer (hmmlearn, C and numpy) gets the same single core.
Run: ``python benchmarks/em.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from _report import report  # benchmarks/ is on sys.path when a script runs

from torchhsmm.em import pack_demos, params_from_labels, run_em
from torchhsmm.hsmm import HSMM
from torchhsmm.init import initial_labels
from torchhsmm.online import Filter

LENGTHS = (180, 190, 196, 202, 212)
K, N_DIMS, DMAX = 10, 15, 100
TOL = 1e-4  # relative tolerance on the mean log-likelihood per point, ours and (converted) hmmlearn's


def workload(seed=0):
    g = torch.Generator().manual_seed(seed)
    true = HSMM(K, N_DIMS, DMAX)
    true.means.copy_(torch.cumsum(torch.randn(K, N_DIMS, generator=g, dtype=torch.float64), 0))
    A = 0.3 * torch.randn(K, N_DIMS, N_DIMS, generator=g, dtype=torch.float64)
    cov = A @ A.transpose(-1, -2) + 0.2 * torch.eye(N_DIMS, dtype=torch.float64)
    true.scale_tril.copy_(torch.linalg.cholesky(cov))
    true.dur_mean.copy_(torch.full((K,), 19.6, dtype=torch.float64))
    true.dur_std.copy_(torch.full((K,), 3.0, dtype=torch.float64))
    trans = torch.full((K, K), float("-inf"), dtype=torch.float64)
    trans[torch.arange(K - 1), torch.arange(1, K)] = 0.0  # left-to-right; the last state absorbs
    true.log_trans.copy_(trans)
    init = torch.full((K,), float("-inf"), dtype=torch.float64)
    init[0] = 0.0
    true.log_init.copy_(init)
    return [true.sample(T, generator=g)[1] for T in LENGTHS]


def timed(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def em_iterations(demos, n_restarts, n_iter, procedure="hsmm"):
    """Seconds per EM iteration (fixed iteration count, no early stop), initialisation excluded."""
    model = HSMM(K, N_DIMS, DMAX)
    packed = pack_demos(demos)
    g = torch.Generator().manual_seed(0)
    labels = initial_labels("kmeans", packed.X, packed.lengths.tolist(), K, n_restarts, g)
    reg = model._reg_variance(1e-3)
    start = params_from_labels(packed, labels, K, reg, None, 1.0)
    t0 = time.perf_counter()
    run_em(packed, start, DMAX, reg, None, n_iter, 1e-300, g, procedure=procedure, verbose=False)
    return (time.perf_counter() - t0) / n_iter


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "em.json"))
    args = parser.parse_args(argv)
    import logging

    from hmmlearn.hmm import GaussianHMM
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    threadpool_limits(1)
    logging.getLogger("hmmlearn").setLevel(logging.ERROR)  # its "not converging" notes on stderr

    demos = workload()
    X = torch.cat(demos).numpy()
    lengths = list(LENGTHS)
    R = args.repeats

    # em_iterations returns seconds per iteration (initialisation excluded); keep the best of R runs
    em_iter_1 = min(em_iterations(demos, 1, 10) for _ in range(R))
    em_iter_20 = min(em_iterations(demos, 20, 5) for _ in range(R))
    hmm_iter_1 = min(em_iterations(demos, 1, 10, procedure="hmm-then-count") for _ in range(R))

    def fit20():
        m = HSMM(K, N_DIMS, DMAX)
        res = m.fit(demos, n_restarts=20, tol=TOL, generator=torch.Generator().manual_seed(0), verbose=False)
        return res

    em_20_s, res = timed(fit20, R)

    def fit20_f32():
        m = HSMM(K, N_DIMS, DMAX, dtype=torch.float32)
        return m.fit([d.float() for d in demos], n_restarts=20, tol=TOL, generator=torch.Generator().manual_seed(0),
                     verbose=False)

    em_20_f32_s, res32 = timed(fit20_f32, R)

    def hmmlearn_fits(n, **kw):
        iters = []
        for seed in range(n):
            ref = GaussianHMM(n_components=K, covariance_type="full", random_state=seed, **kw)
            ref.fit(X, lengths)
            iters.append(ref.monitor_.iter)
        return iters

    hl_1_s, hl_iters = timed(lambda: hmmlearn_fits(1), R)
    hl_20_s, hl_iters20 = timed(lambda: hmmlearn_fits(20), 1)
    # hmmlearn run to the same convergence criterion: its tol is absolute on the total log-likelihood
    abs_tol = TOL * abs(float(res.log_likelihood[res.best]))
    hl_conv_s, hl_conv_iters = timed(lambda: hmmlearn_fits(20, n_iter=1000, tol=abs_tol), 1)
    # one hmmlearn iteration: (30-iteration fit - 10-iteration fit) / 20, which cancels its initialisation
    hl_10, _ = timed(lambda: hmmlearn_fits(1, n_iter=10, tol=-np.inf), R)
    hl_30, _ = timed(lambda: hmmlearn_fits(1, n_iter=30, tol=-np.inf), R)
    hl_iter_s = (hl_30 - hl_10) / 20

    # online latency: step + 100-step prediction on the fitted model
    model = HSMM(K, N_DIMS, DMAX)
    model.set_params(res.params.index(res.best))
    f = Filter(model)
    stream = torch.cat(demos)
    lat = []
    for t in range(600):
        t0 = time.perf_counter()
        f.step(stream[t % stream.shape[0]])
        f.predict(100)
        lat.append(time.perf_counter() - t0)
        if (t + 1) % 200 == 0:
            f.reset()
    lat = sorted(lat[50:])
    online_median = statistics.median(lat) * 1e6
    online_p99 = lat[int(math.ceil(0.99 * len(lat))) - 1] * 1e6

    out = {
        "em_iter_ms_1": em_iter_1 * 1e3,
        "em_iter_ms_20": em_iter_20 * 1e3,
        "em_20_restarts_s": em_20_s,
        "em_20_restarts_iterations": [int(n) for n in res.n_iter],
        "em_20_restarts_float32_s": em_20_f32_s,
        "em_20_restarts_float32_iterations": [int(n) for n in res32.n_iter],
        "hmmlearn_1_fit_s": hl_1_s,
        "hmmlearn_20_fits_s": hl_20_s,
        "hmmlearn_iterations_default": hl_iters20,
        "hmmlearn_20_fits_same_tol_s": hl_conv_s,
        "hmmlearn_iterations_same_tol": hl_conv_iters,
        "ratio_20_vs_hmmlearn": em_20_s / hl_20_s,
        "ratio_20_vs_hmmlearn_same_tol": em_20_s / hl_conv_s,
        "hmm_mode_iter_ms": hmm_iter_1 * 1e3,
        "hmmlearn_iter_ms": hl_iter_s * 1e3,
        "hmm_mode_iter_ratio_vs_hmmlearn": hmm_iter_1 / hl_iter_s,
        "online_median_us": online_median,
        "online_p99_us": online_p99,
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
    rows = [
        ("HSMM EM iteration, 1 restart", f"{out['em_iter_ms_1']:.1f} ms", ""),
        ("HSMM EM iteration, 20 restarts batched", f"{out['em_iter_ms_20']:.1f} ms",
         f"{out['em_iter_ms_20'] / out['em_iter_ms_1'] / 20:.2f}× of 20 × one restart"),
        ("HSMM EM, 20 restarts to convergence", f"{em_20_s:.2f} s", f"iterations {min(out['em_20_restarts_iterations'])}-{max(out['em_20_restarts_iterations'])}"),
        ("HSMM EM, 20 restarts to convergence, float32", f"{em_20_f32_s:.2f} s",
         f"ratio {em_20_f32_s / hl_20_s:.2f} to hmmlearn 20 fits"),
        ("hmmlearn GaussianHMM fit (defaults), 1 fit", f"{hl_1_s:.3f} s", f"{hl_iters[0]} iterations"),
        ("hmmlearn GaussianHMM fit (defaults), 20 fits", f"{hl_20_s:.2f} s", ""),
        ("ratio HSMM 20 restarts / hmmlearn 20 fits", f"{out['ratio_20_vs_hmmlearn']:.2f}", "target < 1.0"),
        ("hmmlearn 20 fits, same relative tol", f"{hl_conv_s:.2f} s", f"ratio {out['ratio_20_vs_hmmlearn_same_tol']:.2f}"),
        ("HMM-mode Baum-Welch iteration (ours)", f"{out['hmm_mode_iter_ms']:.2f} ms", ""),
        ("hmmlearn iteration", f"{out['hmmlearn_iter_ms']:.2f} ms", ""),
        ("ratio HMM-mode iteration / hmmlearn", f"{out['hmm_mode_iter_ratio_vs_hmmlearn']:.2f}", "target ≤ 0.5"),
        ("online step + predict(100), median", f"{online_median:.0f} µs", "target ≤ 200 µs"),
        ("online step + predict(100), p99", f"{online_p99:.0f} µs", "target ≤ 1000 µs"),
    ]
    report(rows, out, args.out)
    return out


if __name__ == "__main__":
    main()
