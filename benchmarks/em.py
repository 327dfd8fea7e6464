"""Benchmark: HSMM EM (batched restarts) and the online filter against hmmlearn, in one run.

Workload (issue 2): 5 demos of lengths 180/190/196/202/212 (980 points), 15 dims, K = 10,
Dmax = 100, full covariance, sampled from a fixed left-to-right HSMM with a fixed seed.

Peers in the same run: hmmlearn's GaussianHMM in its strongest honest configuration
(``implementation="scaling"``, the same relative tolerance as ours converted to its absolute one,
no iteration cap below convergence, the same covariance floor) and in its defaults (labelled);
our own pure-torch kernels (``kernels.set_backend("torch")``) against the compiled ones; and, for
the differentiable log-likelihood, the unrolled autograd of ``filter_messages``.

The restarts row (20 EM restarts against hmmlearn's 20 fits to the same tolerance) and the
HMM-mode iteration row run ours and hmmlearn's round by round, interleaved, and take medians.

Duration band rows (issue 17): the same 20-restart EM iterations at Dmax = 100 and 300 with the
E-step on each state's duration band (the default, exact to the dtype) and on the full Dmax table
(``duration_tol=0``), interleaved round by round, with the band/full ratio of the same run; and a
user tolerance (``duration_tol=1e-12``) for comparison.

Online rows: "all dims" filters the 15-D workload with every dimension as the prediction reading;
"policy setting" is the filter of ``ReplanningPolicy(observe="sensory")`` on the fitted model of
benchmarks/policy.py (K = 8, Dmax = 300, the 3-D sensory reading for filtering and prediction).

Prints a markdown table and writes ``benchmarks/results/em.json`` (seconds unless named; repeated
timings are medians). Every timing runs on one thread, torch and BLAS alike (threadpoolctl): on a
shared 2-core machine small torch ops slow down by 10× or more when their second thread waits for
a busy core, and the peer (hmmlearn, C and numpy) gets the same single core.
Run: ``python benchmarks/em.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from _report import report  # benchmarks/ is on sys.path when a script runs

from torchhsmm import kernels
from torchhsmm.duration import gaussian_log_durations
from torchhsmm.em import pack_demos, params_from_labels, run_em
from torchhsmm.hsmm import HSMM
from torchhsmm.init import initial_labels
from torchhsmm.messages import filter_messages, log_likelihood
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
    return [true.sample(T, generator=g).x for T in LENGTHS]


def timed(fn, repeats):
    """Median seconds of ``repeats`` calls, and the last result."""
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def em_iterations(demos, n_restarts, n_iter, procedure="hsmm", max_duration=DMAX, duration_tol=None):
    """Seconds per EM iteration (fixed iteration count, no early stop), initialisation excluded."""
    model = HSMM(K, N_DIMS, max_duration)
    packed = pack_demos(demos)
    g = torch.Generator().manual_seed(0)
    labels = initial_labels("kmeans", packed.X, packed.lengths.tolist(), K, n_restarts, g)
    reg = model._reg_variance(1e-3)
    start = params_from_labels(packed, labels, K, reg, None, 1.0)
    t0 = time.perf_counter()
    run_em(packed, start, max_duration, reg, None, n_iter, 1e-300, g, procedure=procedure, verbose=False,
           duration_tol=duration_tol)
    return (time.perf_counter() - t0) / n_iter


def start_widths(demos, n_restarts, max_duration):
    """Mean and largest per-state band width of the k-means start of em_iterations."""
    packed = pack_demos(demos)
    g = torch.Generator().manual_seed(0)
    labels = initial_labels("kmeans", packed.X, packed.lengths.tolist(), K, n_restarts, g)
    start = params_from_labels(packed, labels, K, HSMM(K, N_DIMS, max_duration)._reg_variance(1e-3), None, 1.0)
    widths = kernels.duration_band(gaussian_log_durations(start.dur_mean, start.dur_std, max_duration)).widths
    return float(widths.double().mean()), int(widths.max())


def band_rows(demos, rounds, n_iter=3):
    """ms per 20-restart EM iteration at Dmax 100 and 300: band (default), full table, tolerance 1e-12."""
    out = {}
    for D in (100, 300):
        times = {"band": [], "full": [], "tol": []}
        for _ in range(rounds):  # interleaved: the machine's load drifts
            times["band"].append(em_iterations(demos, 20, n_iter, max_duration=D))
            times["full"].append(em_iterations(demos, 20, n_iter, max_duration=D, duration_tol=0))
            times["tol"].append(em_iterations(demos, 20, n_iter, max_duration=D, duration_tol=1e-12))
        band, full, tol = (statistics.median(times[k]) * 1e3 for k in ("band", "full", "tol"))
        mean_w, max_w = start_widths(demos, 20, D)
        out.update({f"em_iter_ms_20_dmax{D}_band": band, f"em_iter_ms_20_dmax{D}_full": full,
                    f"band_ratio_dmax{D}": band / full, f"em_iter_ms_20_dmax{D}_tol1e-12": tol,
                    f"band_tol1e-12_ratio_dmax{D}": tol / full,
                    f"band_start_width_mean_dmax{D}": mean_w, f"band_start_width_max_dmax{D}": max_w})
    return out


def percentile(values, q):
    values = sorted(values)
    return values[max(0, int(math.ceil(q * len(values))) - 1)]


def online_latency(filt, stream, horizon=100, n=600, reset_every=200):
    """Seconds of ``step`` + ``predict(horizon)`` per tick (first 50 dropped: warm-up)."""
    filt.reset()
    lat = []
    for t in range(n):
        t0 = time.perf_counter()
        filt.step(stream[t % stream.shape[0]])
        filt.predict(horizon)
        lat.append(time.perf_counter() - t0)
        if (t + 1) % reset_every == 0:
            filt.reset()
    return lat[50:]


def policy_filter():
    """The filter of the policy's setting and a stream of sensory readings (benchmarks/policy.py)."""
    from policy import fitted_model

    data, model, _ = fitted_model()
    dims = model.sensory_dims
    filt = Filter(model, dims=dims, predict_dims=dims)
    stream = torch.cat([y[:, dims] for y in model.demo_observations(data.demos)])
    return filt, stream


def loglik_and_grad(params, lengths, differentiable):
    """Value and gradient of log p(y) summed over the demos, through ``differentiable``."""
    leaves = [p.detach().clone().requires_grad_(True) for p in params]
    value = differentiable(*leaves, lengths=lengths).sum()
    value.backward()
    return value.detach(), [x.grad for x in leaves]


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
    backend = kernels.get_backend()  # builds the compiled kernels before any clock starts

    demos = workload()
    X = torch.cat(demos).numpy()
    lengths = list(LENGTHS)
    R = args.repeats

    # em_iterations returns seconds per iteration (initialisation excluded)
    em_iter_1 = statistics.median(em_iterations(demos, 1, 10) for _ in range(R))
    em_iter_20 = statistics.median(em_iterations(demos, 20, 5) for _ in range(R))
    with kernels.use_backend("torch"):
        em_iter_20_torch = em_iterations(demos, 20, 3)
        hmm_iter_1_torch = em_iterations(demos, 1, 10, procedure="hmm-then-count")

    def fit20(dtype=torch.float64):
        m = HSMM(K, N_DIMS, DMAX, dtype=dtype)
        return m.fit([d.to(dtype) for d in demos], n_restarts=20, reg=1e-3, tol=TOL,
                     generator=torch.Generator().manual_seed(0), verbose=False)

    res = fit20()  # its log-likelihood sets hmmlearn's absolute tolerance below
    em_20_f32_s, res32 = timed(lambda: fit20(torch.float32), R)
    with kernels.use_backend("torch"):
        em_20_torch_s, _ = timed(fit20, 1)

    def hmmlearn_fits(n, **kw):
        iters = []
        for seed in range(n):
            ref = GaussianHMM(n_components=K, covariance_type="full", random_state=seed, **kw)
            ref.fit(X, lengths)
            iters.append(ref.monitor_.iter)
        return iters

    # hmmlearn run to the same convergence criterion: its tol is absolute on the total log-likelihood;
    # its covariance floor min_covar is a variance, ours (reg = 1e-3) a standard deviation
    abs_tol = TOL * abs(float(res.log_likelihood[res.best]))
    strong = dict(implementation="scaling", n_iter=100000, tol=abs_tol, min_covar=1e-6)
    hl_1_s, hl_iters = timed(lambda: hmmlearn_fits(1), R)
    hl_20_s, hl_iters20 = timed(lambda: hmmlearn_fits(20), 1)
    # the restarts row: ours and hmmlearn's 20 fits interleaved round by round (the machine's load drifts)
    ours, theirs = [], []
    for _ in range(R):
        seconds, res = timed(fit20, 1)
        ours.append(seconds)
        seconds, hl_conv_iters = timed(lambda: hmmlearn_fits(20, **strong), 1)
        theirs.append(seconds)
    em_20_s, hl_conv_s = statistics.median(ours), statistics.median(theirs)
    hl_conv_log_s, _ = timed(lambda: hmmlearn_fits(20, **{**strong, "implementation": "log"}), 1)

    # one hmmlearn iteration: (30-iteration fit - 10-iteration fit) / 20, which cancels its initialisation
    def hl_iteration(implementation):
        kw = dict(implementation=implementation, tol=-np.inf, min_covar=1e-6)
        hl_10, _ = timed(lambda: hmmlearn_fits(1, n_iter=10, **kw), R)
        hl_30, _ = timed(lambda: hmmlearn_fits(1, n_iter=30, **kw), R)
        return (hl_30 - hl_10) / 20

    # ours and hmmlearn's (scaling) iteration interleaved round by round: the machine's load drifts
    ours, tens, thirties = [], [], []
    kw = dict(implementation="scaling", tol=-np.inf, min_covar=1e-6)
    for _ in range(max(R, 5)):
        ours.append(em_iterations(demos, 1, 10, procedure="hmm-then-count"))
        tens.append(timed(lambda: hmmlearn_fits(1, n_iter=10, **kw), 1)[0])
        thirties.append(timed(lambda: hmmlearn_fits(1, n_iter=30, **kw), 1)[0])
    hmm_iter_1 = statistics.median(ours)
    hl_iter_s = (statistics.median(thirties) - statistics.median(tens)) / 20
    hl_iter_log_s = hl_iteration("log")

    # online latency: step + 100-step prediction on the fitted model ("all dims")
    model = HSMM(K, N_DIMS, DMAX)
    model.set_params(res.params.index(res.best))
    stream = torch.cat(demos)
    lat = online_latency(Filter(model), stream)
    with kernels.use_backend("torch"):
        lat_torch = online_latency(Filter(model), stream)
    pfilt, pstream = policy_filter()
    lat_policy = online_latency(pfilt, pstream)
    with kernels.use_backend("torch"):
        lat_policy_torch = online_latency(policy_filter()[0], pstream)

    band = band_rows(demos, R)

    # value and gradient of log p(y): one forward-backward against the unrolled filter
    packed = pack_demos(demos)
    log_emit = model.log_emissions(packed.X)  # (N, K) flat
    padded = log_emit.new_zeros(len(LENGTHS), max(LENGTHS), K)
    for n, (start, L) in enumerate(zip(np.cumsum((0,) + LENGTHS[:-1]), LENGTHS)):
        padded[n, :L] = log_emit[start:start + L]
    params = [model.log_init.detach(), model.log_trans.detach(), model.log_duration().detach(), padded.detach()]
    lens = torch.tensor(LENGTHS)
    grad_s, (v_fb, g_fb) = timed(lambda: loglik_and_grad(params, lens, log_likelihood), max(R, 5))
    unrolled = lambda *p, lengths: filter_messages(*p, lengths=lengths).log_likelihood  # noqa: E731
    with kernels.use_backend("torch"):
        grad_unrolled_s, (v_ur, g_ur) = timed(lambda: loglik_and_grad(params, lens, unrolled), R)
        grad_torch_s, _ = timed(lambda: loglik_and_grad(params, lens, log_likelihood), R)
    # where both are finite: the unrolled graph gives NaN (0 · inf through log(mass = 0)) wherever a
    # probability underflows to zero, e.g. a Gaussian duration tail; log_likelihood stays finite
    both = [(a - b)[torch.isfinite(a) & torch.isfinite(b)].abs() for a, b in zip(g_fb, g_ur)]
    grad_gap = max((float(x.max()) for x in both if x.numel()), default=float("nan"))
    grad_nan_unrolled = sum(int(torch.isnan(b).sum()) for b in g_ur)
    grad_nan_ours = sum(int(torch.isnan(a).sum()) for a in g_fb)

    us = 1e6
    out = {
        "kernels": backend,
        "em_iter_ms_1": em_iter_1 * 1e3,
        "em_iter_ms_20": em_iter_20 * 1e3,
        "em_iter_ms_20_torch_kernels": em_iter_20_torch * 1e3,
        "em_20_restarts_s": em_20_s,
        "em_20_restarts_iterations": [int(n) for n in res.n_iter],
        "em_20_restarts_torch_kernels_s": em_20_torch_s,
        "em_20_restarts_float32_s": em_20_f32_s,
        "em_20_restarts_float32_iterations": [int(n) for n in res32.n_iter],
        "hmmlearn_1_fit_s": hl_1_s,
        "hmmlearn_20_fits_s": hl_20_s,
        "hmmlearn_iterations_default": hl_iters20,
        "hmmlearn_20_fits_same_tol_s": hl_conv_s,
        "hmmlearn_20_fits_same_tol_log_s": hl_conv_log_s,
        "hmmlearn_iterations_same_tol": hl_conv_iters,
        "ratio_20_vs_hmmlearn": em_20_s / hl_20_s,
        "ratio_20_vs_hmmlearn_same_tol": em_20_s / hl_conv_s,
        "hmm_mode_iter_ms": hmm_iter_1 * 1e3,
        "hmm_mode_iter_torch_kernels_ms": hmm_iter_1_torch * 1e3,
        "hmmlearn_iter_ms": hl_iter_s * 1e3,
        "hmmlearn_iter_log_ms": hl_iter_log_s * 1e3,
        "hmm_mode_iter_ratio_vs_hmmlearn": hmm_iter_1 / hl_iter_s,
        "online_median_us": statistics.median(lat) * us,
        "online_p99_us": percentile(lat, 0.99) * us,
        "online_torch_kernels_median_us": statistics.median(lat_torch) * us,
        "online_policy_median_us": statistics.median(lat_policy) * us,
        "online_policy_p99_us": percentile(lat_policy, 0.99) * us,
        "online_policy_torch_kernels_median_us": statistics.median(lat_policy_torch) * us,
        "loglik_grad_ms": grad_s * 1e3,
        "loglik_grad_torch_kernels_ms": grad_torch_s * 1e3,
        "loglik_grad_unrolled_ms": grad_unrolled_s * 1e3,
        "loglik_grad_max_abs_difference": grad_gap,
        "loglik_grad_nan_entries": grad_nan_ours,
        "loglik_grad_unrolled_nan_entries": grad_nan_unrolled,
        **band,
        "load_average": os.getloadavg()[0],
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
    its = out["em_20_restarts_iterations"]
    rows = [
        ("HSMM EM iteration, 1 restart", f"{out['em_iter_ms_1']:.1f} ms", "", ""),
        ("HSMM EM iteration, 20 restarts batched", f"{out['em_iter_ms_20']:.1f} ms", "",
         f"torch kernels {out['em_iter_ms_20_torch_kernels']:.1f} ms"),
        ("20 EM restarts to convergence (980 × 15, K = 10, Dmax = 100)", f"{em_20_s:.2f} s", "≤ 1.5 s",
         f"iterations {min(its)}-{max(its)}; torch kernels {em_20_torch_s:.2f} s"),
        ("  the same in float32", f"{em_20_f32_s:.2f} s", "", ""),
        ("hmmlearn 20 fits, scaling, same relative tol, same floor", f"{hl_conv_s:.2f} s", "",
         f"iterations {min(hl_conv_iters)}-{max(hl_conv_iters)}; implementation='log' {hl_conv_log_s:.2f} s"),
        ("ratio 20 restarts / hmmlearn 20 fits (scaling, same tol)", f"{out['ratio_20_vs_hmmlearn_same_tol']:.2f}",
         "≤ 0.25", ""),
        ("hmmlearn 20 fits, defaults (n_iter = 10, tol = 1e-2, log)", f"{hl_20_s:.2f} s", "",
         f"ratio {out['ratio_20_vs_hmmlearn']:.2f} (not converged: {max(hl_iters20)} iterations)"),
        ("HMM-mode Baum-Welch iteration (ours)", f"{out['hmm_mode_iter_ms']:.2f} ms", "",
         f"torch kernels {out['hmm_mode_iter_torch_kernels_ms']:.2f} ms"),
        ("hmmlearn iteration (scaling)", f"{out['hmmlearn_iter_ms']:.2f} ms", "", f"log {out['hmmlearn_iter_log_ms']:.2f} ms"),
        ("ratio HMM-mode iteration / hmmlearn (scaling)", f"{out['hmm_mode_iter_ratio_vs_hmmlearn']:.2f}", "≤ 0.5", ""),
        *[(f"HSMM EM iteration, 20 restarts, Dmax = {D}: duration band / full table",
           f"{out[f'em_iter_ms_20_dmax{D}_band']:.1f} / {out[f'em_iter_ms_20_dmax{D}_full']:.1f} ms", "",
           f"ratio {out[f'band_ratio_dmax{D}']:.2f} (exact); duration_tol=1e-12 "
           f"{out[f'em_iter_ms_20_dmax{D}_tol1e-12']:.1f} ms, ratio {out[f'band_tol1e-12_ratio_dmax{D}']:.2f}; "
           f"start widths mean {out[f'band_start_width_mean_dmax{D}']:.0f}, max {out[f'band_start_width_max_dmax{D}']}")
          for D in (100, 300)],
        ("online step + predict(100), all dims, median", f"{out['online_median_us']:.0f} µs", "≤ 150 µs",
         f"torch kernels {out['online_torch_kernels_median_us']:.0f} µs"),
        ("online step + predict(100), all dims, p99", f"{out['online_p99_us']:.0f} µs", "≤ 500 µs", ""),
        ("online, policy setting (sensory reading, K = 8, Dmax = 300), median", f"{out['online_policy_median_us']:.0f} µs",
         "≤ 200 µs", f"torch kernels {out['online_policy_torch_kernels_median_us']:.0f} µs"),
        ("online, policy setting, p99", f"{out['online_policy_p99_us']:.0f} µs", "", ""),
        ("log p(y) and gradient, 980 points, K = 10, Dmax = 100 (log_likelihood)", f"{out['loglik_grad_ms']:.1f} ms", "",
         f"torch kernels {out['loglik_grad_torch_kernels_ms']:.1f} ms"),
        ("peer: unrolled autograd of filter_messages", f"{out['loglik_grad_unrolled_ms']:.1f} ms", "",
         f"{out['loglik_grad_unrolled_ms'] / out['loglik_grad_ms']:.1f}× log_likelihood; gradients differ by "
         f"{grad_gap:.1e} where both are finite; NaN entries: unrolled {grad_nan_unrolled}, ours {grad_nan_ours}"),
    ]
    print(f"kernels: {backend}; load average {out['load_average']:.1f} on {os.cpu_count()} cores")
    report(rows, out, args.out, header=("measure", "now", "target", "note"))
    return out


if __name__ == "__main__":
    main()
