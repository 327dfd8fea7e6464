"""Priors against eq. 19: held-out log-likelihood, degenerate restarts and posterior duration spread.

Two problems. (1) "ring": a known HSMM (K = 4, 3-D) with rare switches (p = 0.1) that a few
training demos miss, scored on held-out demos sampled from it. (2) "dressing": the synthetic
dressing demos of sec. 4.1 through the sensorimotor observations of eq. 1, scored leave-one-out.
Compared: eq. 19 (the paper's Tikhonov term, σ_P = 0.01 m, σ_S = 0.3 on dressing), MAP-EM with
the fixed prior of the same σ's (``prior_from_sigmas``), MAP-EM with ``weak_prior``, and the Pyro
posterior (SVI from the weak-prior MAP fit; its posterior predictive on the ring problem, and the
spread of every state's duration, i.e. of when the robot will move, as a figure).

Run: ``python -m experiments.priors [--quick] [--seed N] [--out DIR]``.
"""

from __future__ import annotations

import math
import sys
import time

import torch

from torchhsmm.bayes import BayesianHSMM, HSMMDistribution, prior_from_sigmas, relabel, weak_prior
from experiments.tasks.dressing import synthetic_dressing
from torchhsmm.em import e_step, pack_demos
from torchhsmm.hsmm import HSMM
from torchhsmm.sensorimotor import SensorimotorHSMM

from ._common import fit_collecting_notes, markdown_table, parser, write_outputs
from .tasks.ring import heldout_per_point, ring_model, sample_set

NAME = "priors"


def degenerate_restarts(model: HSMM, demos, result) -> int:
    """Restarts whose final parameters leave a state with less than one point of posterior weight."""
    stats = e_step(pack_demos(demos), result.params, model.max_duration)
    return int((stats.weight.min(-1).values < 1.0).sum())


def fit_variants(model_factory, train, sigmas, restarts, seed):
    """The three EM variants on ``train``: name -> (model, FitResult, notes)."""
    out = {}
    for name in ("eq. 19", "prior from σ's", "weak_prior"):
        model = model_factory()
        kw = dict(n_restarts=restarts, generator=torch.Generator().manual_seed(seed), verbose=False)
        if name == "eq. 19":
            kw["reg"] = sigmas
        elif name == "prior from σ's":
            kw["prior"] = prior_from_sigmas(model, train, sigmas)
        else:
            kw["prior"] = weak_prior(model, train)
        res, notes = fit_collecting_notes(model, train, **kw)
        out[name] = (model, res, notes)
    return out


def posterior_predictive_per_point(samples, max_duration, demos) -> float:
    """Σ_n log mean_s p(x_n | θ_s) / Σ_n T_n over posterior samples θ_s (leading dimension S)."""
    d = HSMMDistribution(samples, max_duration)
    total = 0.0
    for x in demos:
        lp = d.log_prob(x)  # (S,)
        total += float(torch.logsumexp(lp, 0) - math.log(lp.shape[0]))
    return total / sum(x.shape[0] for x in demos)


def posterior_samples(model: HSMM, prior, train, steps, n_samples, seed):
    import pyro

    pyro.set_rng_seed(seed)
    bh = BayesianHSMM(model, prior)
    guide, losses = bh.svi(train, num_steps=steps, lr=0.01, init_scale=0.05)
    samples = relabel(bh.guide_samples(guide, n_samples, train), model.params())
    return samples, losses


VARIANTS = ("eq. 19", "prior from σ's", "weak_prior")


def ring_draw(quick: bool, seed: int):
    """One data draw of the ring problem: every variant's held-out score, restarts and zero switches."""
    g = torch.Generator().manual_seed(seed)
    true = ring_model(g)
    train = sample_set(true, 4 if quick else 8, 100, 61, g)
    test = sample_set(true, 6 if quick else 20, 100, 61, g)
    restarts = 3 if quick else 20
    fits = fit_variants(lambda: HSMM(4, 3, 40), train, 1e-3, restarts, seed)
    res = {"true model": {"heldout_nats_per_point": heldout_per_point(true, test)}}
    for name, (model, fit, notes) in fits.items():
        res[name] = {"heldout_nats_per_point": heldout_per_point(model, test),
                     "degenerate_restarts": degenerate_restarts(model, train, fit), "restarts": restarts,
                     "zero_switches": int((model.log_trans.exp() < 1e-30).sum()) - 4, "notes": notes}
    model = fits["weak_prior"][0]
    samples, losses = posterior_samples(model, weak_prior(model, train), train, 30 if quick else 200,
                                        20 if quick else 100, seed)
    res["Pyro posterior (SVI)"] = {"heldout_nats_per_point": posterior_predictive_per_point(samples, 40, test),
                                   "svi_loss_first_last": [losses[0], losses[-1]]}
    return res, samples


def ring_study(quick: bool, seed: int, n_draws: int = 5):
    """``n_draws`` independent draws (training and held-out demos); means over draws and pooled gap."""
    draws = []
    samples = None
    for i in range(1 if quick else n_draws):
        res, s = ring_draw(quick, seed + 1000 * i)
        draws.append(res)
        samples = s if samples is None else samples
    names = ["true model", *VARIANTS, "Pyro posterior (SVI)"]
    out = {}
    for name in names:
        v = [d[name]["heldout_nats_per_point"] for d in draws]
        out[name] = {"heldout_nats_per_point": sum(v) / len(v), "per_draw": v}
        if name in VARIANTS:
            out[name]["degenerate_restarts"] = sum(d[name]["degenerate_restarts"] for d in draws)
            out[name]["restarts"] = sum(d[name]["restarts"] for d in draws)
            out[name]["zero_switches"] = sum(d[name]["zero_switches"] for d in draws)
            out[name]["zero_switches_per_draw"] = [d[name]["zero_switches"] for d in draws]

    def closed(idx):
        t = sum(draws[i]["true model"]["heldout_nats_per_point"] for i in idx)
        p = sum(draws[i]["eq. 19"]["heldout_nats_per_point"] for i in idx)
        b = sum(draws[i]["weak_prior"]["heldout_nats_per_point"] for i in idx)
        return (b - p) / (t - p) if idx else None

    with_zeros = [i for i, d in enumerate(draws) if d["eq. 19"]["zero_switches"] > 0]
    out["gap_closed_by_weak_prior"] = closed(list(range(len(draws))))
    out["gap_closed_by_weak_prior_where_eq19_has_zero_switches"] = closed(with_zeros)
    out["draws_where_eq19_has_zero_switches"] = len(with_zeros)
    out["n_draws"] = len(draws)
    out["draws"] = draws
    return out, samples, 1.0


def dressing_study(quick: bool, seed: int, step: int = 5) -> dict:
    """Synthetic dressing demos subsampled every ``step`` steps (dt = 0.05 s keeps LOO affordable)."""
    g = torch.Generator().manual_seed(seed)
    data = synthetic_dressing(3 if quick else 5, 2 if quick else 3, generator=g)
    probe = SensorimotorHSMM(6, data.demos.n_frames, data.demos.dim, data.demos.s.shape[-1], 10)
    ys = [y[::step] for y in probe.demo_observations(data.demos)]
    dt = float(data.demos.dt) * step
    D = int(1.3 * max(y.shape[0] for y in ys)) + 10
    K = 6

    def factory():
        # a plain HSMM over eq. 1's observations (its fit takes the list of y, with HSMM.fit's defaults)
        return HSMM(K, probe.n_dims, D, groups=probe.groups, covariance="block")

    sigmas = probe.regularisation(motor=0.01, sensory=0.3)
    restarts = 2 if quick else 5
    loo = {name: [] for name in ("eq. 19", "prior from σ's", "weak_prior")}
    degenerate = {name: 0 for name in loo}
    n_out = range(len(ys)) if not quick else range(1)
    for i in n_out:
        train = [y for j, y in enumerate(ys) if j != i]
        for name, (model, fit, _) in fit_variants(factory, train, sigmas, restarts, seed).items():
            loo[name].append(heldout_per_point(model, [ys[i]]))
            degenerate[name] += degenerate_restarts(model, train, fit)
    res = {name: {"loo_nats_per_point": sum(v) / len(v), "loo_per_demo": v, "degenerate_restarts": degenerate[name],
                  "restarts": restarts * len(n_out)} for name, v in loo.items()}
    model = factory()
    prior = weak_prior(model, ys)
    model.fit(ys, n_restarts=restarts, prior=prior, generator=torch.Generator().manual_seed(seed), verbose=False)
    samples, losses = posterior_samples(model, prior, ys, 20 if quick else 300, 20 if quick else 200, seed)
    res["svi_loss_first_last"] = [losses[0], losses[-1]]
    res["dt_s"] = dt
    return res, samples, dt


def duration_figure(path, studies):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(studies), figsize=(5 * len(studies), 3.6))
    for ax, (title, samples, dt) in zip(axes, studies):
        K = samples.dur_mean.shape[-1]
        data = [(samples.dur_mean[:, k] * dt).numpy() for k in range(K)]
        ax.violinplot(data, showmedians=True)
        ax.set_xticks(range(1, K + 1))
        ax.set_xlabel("state")
        ax.set_ylabel("posterior mean duration [s]" if dt != 1.0 else "posterior mean duration [steps]")
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def heldout_figure(path, ring, dressing):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    names = [n for n in ring if isinstance(ring[n], dict) and "heldout_nats_per_point" in ring[n]]
    axes[0].bar(range(len(names)), [ring[n]["heldout_nats_per_point"] for n in names])
    axes[0].set_xticks(range(len(names)), names, rotation=20, fontsize=8)
    axes[0].set_ylabel("held-out log-likelihood [nats / point]")
    axes[0].set_title("ring HSMM (K = 4, 3-D)")
    names = [n for n in dressing if isinstance(dressing[n], dict) and "loo_nats_per_point" in dressing[n]]
    axes[1].bar(range(len(names)), [dressing[n]["loo_nats_per_point"] for n in names])
    axes[1].set_xticks(range(len(names)), names, rotation=20, fontsize=8)
    axes[1].set_title("dressing demos, leave-one-out")
    for ax in axes:
        lo = min(p.get_height() for p in ax.patches)
        hi = max(p.get_height() for p in ax.patches)
        ax.set_ylim(lo - 0.1 * (hi - lo + 1e-9) - 0.05, hi + 0.1 * (hi - lo + 1e-9) + 0.05)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    args = parser(__doc__.splitlines()[0], NAME).parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.time()
    ring, ring_samples, _ = ring_study(args.quick, args.seed)
    dressing, dress_samples, dt = dressing_study(args.quick, args.seed)
    rows = []
    for name in ("true model", "eq. 19", "prior from σ's", "weak_prior", "Pyro posterior (SVI)"):
        r = ring[name]
        d = dressing.get(name, {})
        deg = f"{r['degenerate_restarts']} / {r['restarts']}" if "restarts" in r else "–"
        ddeg = f"{d['degenerate_restarts']} / {d['restarts']}" if "restarts" in d else "–"
        rows.append([name, f"{r['heldout_nats_per_point']:.4f}", deg,
                     f"{d['loo_nats_per_point']:.4f}" if d else "–", ddeg])
    table = markdown_table(["variant", "ring: held-out [nats/pt]", "ring: degenerate restarts",
                            "dressing: LOO [nats/pt]", "dressing: degenerate restarts"], rows)
    spread = {f"state {k}": [float((dress_samples.dur_mean[:, k] * dt).quantile(q)) for q in (0.05, 0.5, 0.95)]
              for k in range(dress_samples.dur_mean.shape[-1])}
    zc = ring["gap_closed_by_weak_prior_where_eq19_has_zero_switches"]
    table += (f"\n\nRing: {ring['n_draws']} data draws; weak_prior closes {ring['gap_closed_by_weak_prior']:.1%} of the "
              "held-out gap between eq. 19 and the true model over all draws, "
              + ("–" if zc is None else f"{zc:.1%}") + f" over the {ring['draws_where_eq19_has_zero_switches']} draws "
              "where eq. 19 learned a zero-probability switch.\n\n"
              "Posterior duration of each dressing state, 5 / 50 / 95 % [s]:\n\n")
    table += markdown_table(["state", "5 %", "median", "95 %"],
                            [[k, *(f"{v:.2f}" for v in q)] for k, q in spread.items()])
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    heldout_figure(args.out / "heldout.png", ring, dressing)
    duration_figure(args.out / "duration_spread.png", [("ring (posterior, SVI)", ring_samples, 1.0),
                                                        ("dressing (posterior, SVI)", dress_samples, dt)])
    metrics = {"seed": args.seed, "quick": args.quick, "ring": ring, "dressing": dressing,
               "dressing_duration_quantiles_s": spread, "run_time_s": time.time() - t0}
    write_outputs(args.out, metrics, table, "Priors against eq. 19")
    return metrics


if __name__ == "__main__":
    main(sys.argv[1:])
