"""Synthetic dressing task: the paper's Table 1 and Fig. 7-9 (sec. 4.1), and the same pipeline on
the recorded pbdlib demonstrations ``HMR/test_wait`` (reach vs wait).

Demonstrations show two options that are not labelled for learning: dressing (bring the sleeve
opening to the hand, then move along the arm to the shoulder) when the hand is within reach, and
waiting when it is not. Frames: the robot base (j = 1) and the hand (j = 2); sensory data: the
hand position. Two models are learned from the same demonstrations:

* only motor: the HSMM over the frame blocks alone, reproduced from durations and transitions
  only ("time-only": p(ξ | t)). Without sensing it cannot choose an option, so, as Table 1
  evaluates the dressing option, it learns from the dressing demonstrations only (in a waiting
  situation it dresses anyway, and the table shows how far it moves);
* sensorimotor: the HSMM of eq. 1 with the sensory block, reproduced with the forward variable
  computed from the hand observation (eq. 13, Fig. 9), predicting with the sensory reading held
  constant. A third row filters on the robot's own position too (``observe="sensorimotor"``).

Each dressing demonstration is reproduced in its own situation (hand position, frames, start)
with the 100 Hz receding-horizon policy (relative-time GMR, minimal-intervention LQT) on a point
mass driven at 500 Hz; the RMSE against the demonstration is reported on the training set and by
leave-one-out (mean ± std over demos, cm). For the waiting demonstrations the table reports how
far the robot travels from its start.

Run: ``python -m experiments.dressing [--quick] [--seed N] [--out DIR] [--demos FILE.npz]``
(``FILE.npz`` in the format of :mod:`torchhsmm.data.npz`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import torch
from tqdm.auto import tqdm

from torchhsmm.data import Demos, load_demos_npz, load_pbdlib_test_wait
from torchhsmm.phase import fit_phase
from torchhsmm.sensorimotor import SensorimotorHSMM

from ._common import fit_collecting_notes, markdown_table, parser, pbdlib_root, write_outputs
from ._harness import leave_one_out, path_error_cm, reproduce as _reproduce, rmse_cm, stats, waiting_displacement_cm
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


class Settings:
    """Model and policy settings of one data set."""

    def __init__(self, n_states: int, max_duration: int, reg_motor: float, reg_sensory: float, restarts: int,
                 control_weight: float, horizon: int, init: str = "bins"):
        self.n_states, self.max_duration, self.init = n_states, max_duration, init
        self.reg_motor, self.reg_sensory = reg_motor, reg_sensory
        self.restarts, self.control_weight, self.horizon = restarts, control_weight, horizon


def duration_bound(demos: Demos) -> int:
    """Dmax from the data: a state may cover a whole demonstration (waiting), with margin for its spread."""
    return int(1.3 * int(demos.lengths.max())) + 10


FIT_WARNINGS: List[str] = []  # what EM warned about (a waiting state's duration beyond Dmax, a re-seeded state)


def fit_variant(demos: Demos, train: List[int], sensory: bool, cfg: Settings, seed: int):
    """Fit the HSMM (with or without the sensory block) and its relative-time model on ``train``.

    EM's warnings are collected into ``FIT_WARNINGS`` and reported in metrics.json: a waiting
    state is time-independent (a wide duration), so its table is often cut by Dmax, harmlessly.
    """
    g = torch.Generator().manual_seed(seed)
    model = SensorimotorHSMM(cfg.n_states, demos.n_frames, demos.dim, demos.s.shape[-1] if sensory else 0,
                             cfg.max_duration, dtype=demos.x.dtype)
    ys = [model.demo_observations(demos)[n] for n in train]
    _, notes = fit_collecting_notes(model, ys, reg=model.regularisation(cfg.reg_motor, cfg.reg_sensory),
                                    n_restarts=cfg.restarts, init=cfg.init, generator=g, verbose=False)
    FIT_WARNINGS.extend(notes)
    phase = fit_phase(model, ys, reg=cfg.reg_motor)
    return model, phase


def reproduce(model, phase, demos: Demos, n: int, mode: str, observe: str, cfg: Settings, n_ticks=None):
    """The harness's reproduction with this data set's policy settings."""
    return _reproduce(model, phase, demos, n, mode=mode, observe=observe, horizon=cfg.horizon,
                      control_weight=cfg.control_weight, n_ticks=n_ticks)


def evaluate(demos: Demos, cfg: Settings, seed: int, loo: Optional[List[int]] = None, label: str = "",
             variants=VARIANTS) -> dict:
    """Table 1 numbers for one data set: RMSE on the training set and by leave-one-out, waiting displacement."""
    labels = demos.labels or ["dressing"] * demos.n_demos
    dressing = [n for n in range(demos.n_demos) if labels[n] == "dressing"]
    waiting = [n for n in range(demos.n_demos) if labels[n] == "waiting"]
    if not dressing:
        raise ValueError("the demonstrations contain no 'dressing' demo to reproduce (labels: "
                         f"{sorted(set(labels))})")
    loo = dressing if loo is None else loo
    everyone = list(range(demos.n_demos))
    fitted = {}
    results: Dict[str, dict] = {}
    bar = tqdm(total=len(variants) * (1 + len(loo)), desc=f"{label} fits and reproductions", leave=False)
    for name, (sensory, mode, observe) in variants.items():
        key = ("sm" if sensory else "mo")
        pool = everyone if sensory else dressing
        if key not in fitted:
            fitted[key] = fit_variant(demos, pool, sensory, cfg, seed)
        model, phase = fitted[key]
        train_err, train_path = [], []
        for n in dressing:
            x = reproduce(model, phase, demos, n, mode, observe, cfg)[1]
            train_err.append(rmse_cm(x, demos.demo(n).x))
            train_path.append(path_error_cm(x, demos.demo(n).x))
        wait_disp = [waiting_displacement_cm(reproduce(model, phase, demos, n, mode, observe, cfg)[1])
                     for n in waiting]
        bar.update(1)

        def score(fitted_fold, n):
            x = reproduce(*fitted_fold, demos, n, mode, observe, cfg)[1]
            return rmse_cm(x, demos.demo(n).x), path_error_cm(x, demos.demo(n).x)

        scores = leave_one_out(pool, loo, lambda train: fit_variant(demos, train, sensory, cfg, seed), score,
                               progress=lambda: bar.update(1))
        test_err, test_path = [e for e, _ in scores], [p for _, p in scores]
        results[name] = {
            "train": stats(train_err), "test": stats(test_err),
            "path_train": stats(train_path), "path_test": stats(test_path),
            "train_per_demo": train_err, "test_per_demo": test_err,
            "waiting_displacement_cm": max(wait_disp) if wait_disp else None,
            "waiting_displacement_per_demo": wait_disp,
        }
    bar.close()
    return {
        "rmse_cm": {k: {"train": v["train"], "test": v["test"]} for k, v in results.items()},
        "waiting_displacement_cm": {k: v["waiting_displacement_cm"] for k, v in results.items()},
        "path_error_cm": {k: {"train": v["path_train"], "test": v["path_test"]} for k, v in results.items()},
        "per_demo": {k: {kk: v[kk] for kk in ("train_per_demo", "test_per_demo", "waiting_displacement_per_demo")}
                     for k, v in results.items()},
        "n_states": cfg.n_states, "max_duration": cfg.max_duration, "n_restarts": cfg.restarts, "init": cfg.init,
        "reg_motor_m": cfg.reg_motor, "reg_sensory_m": cfg.reg_sensory, "control_weight": cfg.control_weight,
        "dressing_demos": dressing, "waiting_demos": waiting, "leave_one_out_demos": loo, "dt": demos.dt,
        "models": fitted,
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


def table(res: dict, paper: bool) -> str:
    """Table 1 layout (time-aligned RMSE), the waiting displacement and the timing-free path error."""
    rows = []
    for name in res["rmse_cm"]:
        r, pth = res["rmse_cm"][name], res["path_error_cm"][name]
        w = res["waiting_displacement_cm"][name]
        row = [ROW_NAMES[name], f"{r['train']['mean']:.2f} ± {r['train']['std']:.2f}",
               f"{r['test']['mean']:.2f} ± {r['test']['std']:.2f}"]
        if paper:
            row += list(PAPER_TABLE1.get(name, ("–", "–")))
        row += ["–" if w is None else f"{w:.1f}",
                f"{pth['train']['mean']:.2f} / {pth['test']['mean']:.2f}"]
        rows.append(row)
    header = ["RMSE [cm]", "training set", "testing set (leave-one-out)"]
    if paper:
        header += ["paper: training", "paper: testing"]
    header += ["waiting: largest displacement [cm]", "path error [cm] train / test"]
    return markdown_table(header, rows)


def synthetic_task(quick: bool) -> DressingTask:
    """The paper's layout (Fig. 7); the demonstrator keeps a steady pace (phase times ±5 %)."""
    return DressingTask(reach_s=(0.95, 1.05), dwell_s=(0.18, 0.22), arm_s=(0.85, 0.95), rest_s=(0.15, 0.2),
                        hold_s=(0.08, 0.12))


def main(argv=None) -> dict:
    p = parser(__doc__.splitlines()[0], NAME)
    p.add_argument("--demos", type=Path, default=None, help="your own demonstrations (.npz, see torchhsmm.data.npz)")
    args = p.parse_args(argv)
    t0 = time.time()
    FIT_WARNINGS.clear()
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
    cfg = Settings(n_states=10, max_duration=duration_bound(demos), reg_motor=0.01, reg_sensory=0.3,
                   restarts=3 if quick else 10, control_weight=1e-3, horizon=100)
    print(f"data: {source}, {demos.n_demos} demonstrations ({', '.join(demos.labels or [])}), dt = {demos.dt} s")
    res = evaluate(demos, cfg, args.seed, loo=None, label="synthetic" if args.demos is None else "npz")
    models = res.pop("models")
    text = table(res, paper=args.demos is None)
    if args.demos is None:
        res["timing_floor_rmse_cm"] = timing_floor_cm(demos, synthetic_task(quick))
        floor = res["timing_floor_rmse_cm"]
        text += (f"\n\nTiming floor: the noise-free path at the mean pace scores {floor['mean']:.2f} ± "
                 f"{floor['std']:.2f} cm RMSE against the dressing demos (their own timing varies).")
    print("\nTable 1 — " + ("synthetic dressing" if args.demos is None else source))
    print(text)
    metrics = {**res, "seed": args.seed, "data": source}
    sections = [("synthetic dressing" if args.demos is None else source, text)]
    args.out.mkdir(parents=True, exist_ok=True)
    _figures(demos, models, cfg, args.out)

    # the recorded pbdlib demos, same pipeline
    root = pbdlib_root()
    if args.demos is None:
        if root is None:
            reason = ("pbdlib recordings not found (set TORCHHSMM_PBDLIB_DATA to the folder holding HMR/ "
                      "and TPGMM/)")
            print(f"\nskipped the recorded demos: {reason}")
            metrics["pbdlib_test_wait"] = {"skipped": reason}
        else:
            rec = load_pbdlib_test_wait(root)
            rec_cfg = Settings(n_states=8, max_duration=duration_bound(rec), reg_motor=0.01, reg_sensory=0.3,
                               restarts=3 if quick else 10, control_weight=1e-3, horizon=40)
            rec_res = evaluate(rec, rec_cfg, args.seed, loo=[0, 1] if quick else None, label="pbdlib")
            rec_models = rec_res.pop("models")
            rec_text = table(rec_res, paper=False)
            print("\nTable 1 layout — recorded pbdlib demos HMR/test_wait (0-3 reach, 4-7 wait)")
            print(rec_text)
            metrics["pbdlib_test_wait"] = rec_res
            sections.append(("recorded pbdlib demos HMR/test_wait", rec_text))
            _reproduction_figure(rec, rec_models["sm"], rec_cfg, [0, 4], args.out / "pbdlib_reproduction.png",
                                 title="pbdlib HMR/test_wait")
    metrics["fit_warnings"] = sorted(set(FIT_WARNINGS))
    if FIT_WARNINGS:
        print(f"\nEM warned {len(FIT_WARNINGS)} time(s), e.g.: {FIT_WARNINGS[0]}")
    metrics["seconds"] = time.time() - t0
    write_outputs(args.out, metrics, "\n\n".join(f"## {t}\n\n{s}" for t, s in sections),
                  "Dressing: RMSE between demonstrations and reproductions (Table 1)")
    print(f"\nresults in {args.out}/ ({metrics['seconds']:.0f} s)")
    return metrics


# ------------------------------------------------------------------ figures


def _ellipse(ax, mean, cov, color, alpha=0.3):
    import matplotlib.patches as patches

    vals, vecs = torch.linalg.eigh(cov[:2, :2])
    angle = float(torch.atan2(vecs[1, 1], vecs[0, 1]) * 180 / torch.pi)
    w, h = 2 * 2 * vals.clamp(min=0).sqrt()  # ±2 standard deviations
    ax.add_patch(patches.Ellipse((float(mean[0]), float(mean[1])), float(h), float(w), angle=angle,
                                 color=color, alpha=alpha))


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
    model = models["sm"][0]
    means, covs = model.frame_gaussians()
    sens = model.sensory_dims
    cov_all = model.hsmm.covariances
    colors = plt.cm.tab10.colors
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    titles = ["(a) end-effector, robot frame", "(b) end-effector, hand frame", "(c) hand, robot frame (sensory)"]
    for k in range(model.n_states):
        c = colors[k % 10]
        for j in range(2):
            _ellipse(axes[j], means[k, j], covs[k, j], c)
            axes[j].plot(*means[k, j, :2].tolist(), "+", color=c)
        ms = model.hsmm.means[k, sens]
        _ellipse(axes[2], ms, cov_all[k][sens][:, sens], c, alpha=0.15)
        axes[2].plot(*ms[:2].tolist(), "+", color=c)
        axes[2].annotate(str(k), ms[:2].tolist(), color=c)
    for j in range(2):
        for n in range(demos.n_demos):
            y = model.demo_observations(demos)[n]
            axes[j].plot(y[:, j * 2], y[:, j * 2 + 1], color="0.7", lw=0.5)
    for ax, t in zip(axes, titles):
        ax.set(title=t, xlabel="x [m]", ylabel="y [m]")
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle("States learned by EM (ellipses: ±2σ)")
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

    model, phase = fitted
    colors = plt.cm.tab10.colors
    fig, axes = plt.subplots(2, len(picks), figsize=(6 * len(picks), 7), gridspec_kw={"height_ratios": [2, 1]},
                             squeeze=False)
    for col, n in enumerate(picks):
        out, x = reproduce(model, phase, demos, n, "sensory-constant", "sensory", cfg)
        demo = demos.demo(n)
        ax = axes[0, col]
        # state Gaussians in the world for this situation, transparency = sensory likelihood (Fig. 9)
        from torchhsmm.frames import frame_gaussians_to_world

        means, covs = model.frame_gaussians()
        world = frame_gaussians_to_world(means, covs, demo.A, demo.b)
        like = model.sensory_log_emissions(demo.s[:1]).squeeze(0)
        weight = (like - like.max()).exp()
        for k in range(model.n_states):
            _ellipse(ax, world.loc[k], world.cov[k], colors[k % 10], alpha=0.05 + 0.45 * float(weight[k]))
        ax.plot(demo.x[:, 0], demo.x[:, 1], "k--", lw=1, label="demonstration")
        ax.plot(x[:, 0], x[:, 1], "r", lw=1.5, label="reproduction")
        ax.plot(demo.s[0, 0], demo.s[0, 1], "ko", label="hand")
        ax.set(title=f"{title}: demo {n} ({(demos.labels or ['?'] * (n + 1))[n]})", xlabel="x [m]", ylabel="y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=8)
        ax2 = axes[1, col]
        t = out.plan_t.numpy()
        for k in range(model.n_states):
            ax2.plot(t, out.filtered[:, k], color=colors[k % 10], label=f"state {k}")
        ax2.set(xlabel="t [s]", ylabel="forward variable", ylim=(-0.05, 1.05))
    axes[1, -1].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
