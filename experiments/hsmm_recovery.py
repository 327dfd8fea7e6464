"""HSMM recovery: learn an HSMM with 20 restarts from demos sampled from a known model.

Not a figure of the paper: a check of the learning machinery that the paper's experiments stand
on (sec. 2.1-2.2). Prints true vs recovered durations and transitions, and writes a figure of the
state marginals over time and the duration distributions.

Run: ``python -m experiments.hsmm_recovery [--quick] [--seed N] [--out DIR]``.
"""

from __future__ import annotations

import sys

import torch

from torchhsmm.hsmm import HSMM

from ._common import markdown_table, parser, write_outputs

NAME = "hsmm_recovery"


def true_model(K: int, n_dims: int, max_duration: int, generator: torch.Generator) -> HSMM:
    """A reaching-like skill: states along a path, left-to-right with one branch back."""
    m = HSMM(K, n_dims, max_duration)
    m.means.copy_(torch.cumsum(1.5 * torch.randn(K, n_dims, generator=generator, dtype=torch.float64), 0))
    m.scale_tril.copy_(0.3 * torch.eye(n_dims, dtype=torch.float64).expand(K, n_dims, n_dims))
    m.dur_mean.copy_(torch.linspace(8, 30, K, dtype=torch.float64)[torch.randperm(K, generator=generator)])
    m.dur_std.copy_(0.15 * m.dur_mean)
    trans = torch.full((K, K), float("-inf"), dtype=torch.float64)
    for k in range(K - 1):
        trans[k, k + 1] = 0.0
    trans[K - 1, 0] = 0.0  # the skill repeats
    m.log_trans.copy_(trans)
    init = torch.full((K,), float("-inf"), dtype=torch.float64)
    init[0] = 0.0
    m.log_init.copy_(init)
    return m


def main(argv=None) -> dict:
    args = parser(__doc__.splitlines()[0], NAME).parse_args(argv)
    g = torch.Generator().manual_seed(args.seed)
    K, n_dims, D = (4, 2, 60) if args.quick else (6, 3, 80)
    n_demos, T = (4, 120) if args.quick else (8, 200)
    restarts = 4 if args.quick else 20
    true = true_model(K, n_dims, D, g)
    demos = [true.sample(T + 10 * i, generator=g).x for i in range(n_demos)]
    model = HSMM(K, n_dims, D)
    res = model.fit(demos, n_restarts=restarts, reg=1e-3, generator=g, verbose=True)

    # learned states are matched to true ones by their means
    match = torch.cdist(true.means, model.means).argmin(-1)
    trans_true, trans_hat = true.log_trans.exp(), model.log_trans.exp()[match][:, match]
    rows = []
    for k in range(K):
        j_true = int(trans_true[k].argmax())
        rows.append([k, f"{true.dur_mean[k]:.1f} ± {true.dur_std[k]:.1f}",
                     f"{model.dur_mean[match[k]]:.1f} ± {model.dur_std[match[k]]:.1f}",
                     f"{k}→{j_true}: {trans_hat[k, j_true]:.3f}"])
    table = markdown_table(["state", "true duration (steps)", "learned duration", "learned p(true next state)"], rows)
    rel_err = ((model.dur_mean[match] - true.dur_mean).abs() / true.dur_mean)
    metrics = {
        "seed": args.seed, "n_states": K, "n_restarts": restarts,
        "duration_mean_rel_error_max": float(rel_err.max()),
        "transition_abs_error_max": float((trans_hat - trans_true).abs().max()),
        "states_matched_one_to_one": len(set(match.tolist())) == K,
        "best_restart": res.best,
        "final_log_likelihood": [float(v) for v in res.log_likelihood],
        "iterations": [int(v) for v in res.n_iter],
        "converged": [bool(v) for v in res.converged],
    }
    print(table)
    print(f"largest relative error of a duration mean: {metrics['duration_mean_rel_error_max']:.3f}; "
          f"of a transition probability (absolute): {metrics['transition_abs_error_max']:.3f}")
    write_outputs(args.out, metrics, table, "HSMM recovery: true vs learned")
    _figure(model, true, demos[0], args.out / "recovery.png")
    print(f"results in {args.out}/")
    return metrics


def _figure(model: HSMM, true: HSMM, demo: torch.Tensor, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    post = model.posterior(demo)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6))
    ax1.stackplot(torch.arange(demo.shape[0]).numpy(), post.state_marginals.T.numpy())
    ax1.set(xlabel="time step", ylabel="p(z_t | demo)", title="state marginals of the first demo")
    d = torch.arange(1, model.max_duration + 1)
    for k in range(model.n_states):
        line, = ax2.plot(d, model.log_duration()[k].exp(), label=f"state {k}")
    for k in range(true.n_states):
        ax2.plot(d, true.log_duration()[k].exp(), color="k", lw=0.8, ls=":")
    ax2.set(xlabel="duration d (steps)", ylabel="p(d)", title="learned durations (dotted: true)")
    ax2.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
