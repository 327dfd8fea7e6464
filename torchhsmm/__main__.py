"""Fit a skill on any demonstrations and reproduce it: ``python -m torchhsmm fit|reproduce``.

``fit DATA.npz --states K`` learns a :class:`~torchhsmm.skill.Skill` from a file in the format of
:mod:`torchhsmm.data.npz` (lengths converted to metres by its ``length_unit``), writes
``skill.pt``, reproduces every demonstration in its own situation and reports the errors per
label (any label strings; one group when the file has none), with figures.
``reproduce SKILL.pt --situation FILE.npz`` runs the skill in a new situation: a file with
``start`` (d,), ``A`` (P, d, d), ``b`` (P, d), optional ``s`` (ds,) and ``length_unit``, or a
demonstration file with ``--demo N`` for that demo's situation.

The command needs no experiment code: it is a client of the library alone. Outputs go to
``--out`` (default: a folder named after the input); a folder that holds another run's results
is refused unless ``--overwrite`` (which removes that run's files first), and a non-empty folder
that no run of this command wrote is always refused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import torch

RUN_FILE = "run.json"  # lists the files a run wrote, so that --overwrite removes exactly those


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m torchhsmm", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="learn a skill from a demonstration file (.npz)",
                       description="Learn a skill (sensorimotor HSMM and relative-time model) from a .npz "
                                   "demonstration file (torchhsmm.data.npz); lengths in metres after conversion.")
    f.add_argument("data", type=Path, help="demonstrations, .npz (arrays x, s, lengths, A, b; labels, dt, length_unit)")
    f.add_argument("--states", type=int, required=True, help="number of HSMM states K")
    f.add_argument("--sigma-motor", type=float, default=0.01, help="σ of eq. 19 for the frame blocks, m (default 0.01)")
    f.add_argument("--sigma-sensory", type=float, default=0.3, help="σ of eq. 19 for the sensory block (default 0.3)")
    f.add_argument("--sigma-velocity", type=float, default=None,
                   help="σ of eq. 19 for velocities, m/s (with --velocity; default 0.05)")
    f.add_argument("--sigma-phase", type=float, default=0.05, help="σ added to the relative-time variance (default 0.05)")
    f.add_argument("--velocity", action="store_true", help="frame blocks hold [position, velocity]")
    f.add_argument("--motor-only", action="store_true", help="ignore the sensory data (the only-motor model)")
    f.add_argument("--max-duration", type=int, default=None,
                   help="Dmax in steps (default 1.3 × the longest demo + 10)")
    f.add_argument("--restarts", type=int, default=10, help="EM initialisations (default 10)")
    f.add_argument("--init", choices=("bins", "kmeans", "random"), default="bins", help="EM initialisation (default bins)")
    f.add_argument("--select", choices=("likelihood", "heldout"), default="likelihood",
                   help="how the restart is chosen (default likelihood)")
    f.add_argument("--seed", type=int, default=0, help="seed of EM's initialisations (default 0)")
    _policy_flags(f)
    f.add_argument("--no-reproduce", action="store_true", help="skip reproducing the demos (fit and save only)")
    _output_flags(f)

    r = sub.add_parser("reproduce", help="run a saved skill in a situation",
                       description="Run a saved skill on a point mass in one situation (frames and sensory "
                                   "reading held) and write the path.")
    r.add_argument("skill", type=Path, help="a skill file written by 'fit' (skill.pt)")
    r.add_argument("--situation", type=Path, required=True,
                   help=".npz with start (d,), A (P, d, d), b (P, d), optional s (ds,) and length_unit; or a "
                        "demonstration file with --demo N")
    r.add_argument("--demo", type=int, default=None, help="with a demonstration file: the demo whose situation to use")
    r.add_argument("--steps", type=int, default=None,
                   help="replanning ticks (default: the longest training demo, or the chosen demo's length)")
    _policy_flags(r)
    _output_flags(r)
    return p


def _policy_flags(p) -> None:
    p.add_argument("--horizon", type=int, default=100, help="planning horizon in steps (default 100)")
    p.add_argument("--control-weight", type=float, default=1e-3, help="R of eq. 15 (default 1e-3)")
    p.add_argument("--mode", choices=("sensory-constant", "transitions", "time-only"), default=None,
                   help="prediction (default sensory-constant with sensory data, else time-only)")
    p.add_argument("--observe", choices=("sensorimotor", "sensory"), default=None,
                   help="what the filter sees (default sensory with sensory data, else sensorimotor)")


def _output_flags(p) -> None:
    p.add_argument("--out", type=Path, default=None, help="output folder (default: named after the input)")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier run in --out")
    p.add_argument("--no-plots", action="store_true", help="write no figures (no matplotlib needed)")


def _prepare_out(out: Path, overwrite: bool) -> None:
    """Create ``out``, refusing a folder with another run's results (module docstring)."""
    if out.exists() and not out.is_dir():
        raise SystemExit(f"error: --out {out} is a file; expected a folder")
    if out.is_dir() and any(out.iterdir()):
        marker = out / RUN_FILE
        if not marker.is_file():
            raise SystemExit(f"error: --out {out} is not empty and holds no run of this command; choose another --out")
        try:
            run = json.loads(marker.read_text())
        except ValueError:
            raise SystemExit(f"error: --out {out}/{RUN_FILE} is not a run record of this command; choose another "
                             "--out") from None
        if not overwrite:
            raise SystemExit(f"error: --out {out} holds the results of another run ({run.get('command')} of "
                             f"{run.get('input')}, {run.get('created')}); pass --overwrite to replace them or "
                             "choose another --out")
        ours = set(run.get("files", [])) | {RUN_FILE}
        others = sorted(p.name for p in out.iterdir() if p.name not in ours)
        if others:  # checked before anything is removed
            raise SystemExit(f"error: --out {out} holds files the earlier run did not write ({', '.join(others[:3])}); "
                             "choose another --out")
        for name in ours:
            if (out / name).is_file():
                (out / name).unlink()
    out.mkdir(parents=True, exist_ok=True)


def _write_run(out: Path, command: str, source: Path, files: List[str]) -> None:
    from datetime import datetime, timezone

    from . import __version__

    (out / RUN_FILE).write_text(json.dumps({
        "command": command, "input": str(source), "files": sorted(files), "torchhsmm": __version__,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}, indent=2))


def _replay(skill, demos, n: int, args):
    """The policy in demo n's situation: its start, its frames (per step if they move) and its
    sensory stream as recorded (held after its end). Returns the positions at the planning ticks."""
    from .policy import PointMass, rollout

    demo = demos.demo(n)
    T = demo.x.shape[0]
    policy = skill.policy(horizon=args.horizon, mode=args.mode, control_weight=args.control_weight,
                          observe=args.observe)
    substeps = 5
    plant = PointMass(demo.x[0], dt=policy.dt / substeps)

    def at(t):
        return min(round(t / policy.dt), T - 1)

    def frames(t):
        return (demo.A[at(t)], demo.b[at(t)]) if demos.moving_frames else (demo.A, demo.b)

    sensory = (lambda t: demo.s[at(t)]) if skill.model.sensory_dim else (lambda t: None)
    return rollout(policy, plant, T, sensory, frames, substeps=substeps).x[::substeps]


def _rmse_cm(x, ref) -> float:
    """Time-aligned RMSE in cm (step t against step t). Shapes: (T, d) in metres."""
    return 100 * float(((x - ref) ** 2).sum(-1).mean().sqrt())


def _travel_cm(x) -> float:
    """Farthest distance from the start, cm (a demo that stays scores about 0)."""
    return 100 * float((x - x[0]).norm(dim=-1).max())


def _stat(values: List[float]) -> str:
    t = torch.tensor(values, dtype=torch.float64)
    return f"{float(t.mean()):.2f} ± {float(t.std(unbiased=False)) if len(values) > 1 else 0.0:.2f}"


def fit(args) -> dict:
    from .data import load_demos_npz
    from .skill import Skill

    try:
        demos = load_demos_npz(args.data)
    except (OSError, ValueError, TypeError) as err:  # the loader's messages name the file and the array
        raise SystemExit(f"error: {err}") from None
    out = args.out or Path(f"{args.data.stem}_skill")
    _prepare_out(out, args.overwrite)
    t0 = time.time()
    try:
        skill = Skill.fit(demos, args.states, sensory=not args.motor_only, velocity=args.velocity,
                          max_duration=args.max_duration, reg_motor=args.sigma_motor, reg_sensory=args.sigma_sensory,
                          reg_velocity=args.sigma_velocity, reg_phase=args.sigma_phase, n_restarts=args.restarts,
                          init=args.init, select=args.select, seed=args.seed)
    except ValueError as err:  # settings that do not fit the data, e.g. more states than points
        raise SystemExit(f"error: {err} (flags: --states, --sigma-*, --restarts, --max-duration)") from None
    files = [skill.save(out / "skill.pt").name]
    labels = demos.labels or ["(no label)"] * demos.n_demos
    print(f"{args.data}: {demos.n_demos} demonstrations, {demos.dim}-D motion, {demos.s.shape[-1]} sensory "
          f"values, {demos.n_frames} frames, dt = {demos.dt} s, {int(demos.lengths.min())}-"
          f"{int(demos.lengths.max())} steps")
    print(skill)
    metrics: Dict[str, object] = {"data": str(args.data), "settings": vars_json(args), "skill": "skill.pt",
                                  "fit_seconds": round(time.time() - t0, 2)}
    rows = []
    if not args.no_reproduce:
        per_demo, paths = [], []
        for n in range(demos.n_demos):
            x = _replay(skill, demos, n, args)
            ref = demos.demo(n).x
            paths.append(x)
            per_demo.append({"demo": n, "label": labels[n], "rmse_cm": _rmse_cm(x, ref),
                             "travel_cm": _travel_cm(x), "demo_travel_cm": _travel_cm(ref)})
        metrics["demos"] = per_demo
        by_label = {}
        for label in dict.fromkeys(labels):  # in order of first appearance
            group = [r for r in per_demo if r["label"] == label]
            by_label[label] = {"n": len(group), **{k: [r[k] for r in group] for k in
                                                   ("rmse_cm", "travel_cm", "demo_travel_cm")}}
            rows.append(f"| {label} | {len(group)} | {_stat(by_label[label]['rmse_cm'])} | "
                        f"{_stat(by_label[label]['travel_cm'])} | {_stat(by_label[label]['demo_travel_cm'])} |")
        metrics["by_label"] = by_label
        table = "\n".join(["| label | demos | RMSE (cm) | reproduction travel (cm) | demo travel (cm) |",
                           "|---|---|---|---|---|", *rows])
        print("\nEach demonstration reproduced in its own situation (its start, frames and sensory stream):")
        print(table)
        (out / "results.md").write_text(f"# {args.data.name}: reproductions of the demonstrations\n\n{skill!r}\n\n"
                                        f"{table}\n\nRMSE: step t of the reproduction against step t of the demo. "
                                        "Travel: farthest distance from the start.\n")
        files.append("results.md")
        if not args.no_plots:
            files += _fit_figures(skill, demos, labels, paths, out)
    (out / "metrics.json").write_text(json.dumps({**metrics, "provenance": skill.provenance}, indent=2))
    files.append("metrics.json")
    _write_run(out, "fit", args.data, files)
    print(f"\nwrote {', '.join(sorted(files))} to {out}/")
    return metrics


def vars_json(args) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}


def _load_situation(args, skill):
    """(start (d,), A (P, d, d), b (P, d), s (ds,) or None, reference path or None), metres."""
    from .data import load_demos_npz
    from .data.npz import LENGTH_UNITS

    path = args.situation
    with np.load(path, allow_pickle=False) as archive:
        names = set(archive.files)
        if "lengths" in names:  # a demonstration file: one demo's situation
            demos = load_demos_npz(path)
            if args.demo is None or not 0 <= args.demo < demos.n_demos:
                raise SystemExit(f"error: --situation {path} is a demonstration file of {demos.n_demos} demos; "
                                 f"pass --demo N with N in 0..{demos.n_demos - 1} (got {args.demo})")
            d = demos.demo(args.demo)
            A, b = (d.A[0], d.b[0]) if demos.moving_frames else (d.A, d.b)
            return d.x[0], A, b, d.s[0] if d.s.shape[-1] else None, d.x
        if args.demo is not None:
            raise SystemExit(f"error: --demo needs a demonstration file; --situation {path} has no 'lengths' array")
        missing = [k for k in ("start", "A", "b") if k not in names]
        unknown = sorted(names - {"start", "A", "b", "s", "length_unit"})
        if missing or unknown:
            raise SystemExit(f"error: --situation {path}: missing arrays {missing}, unexpected {unknown}; expected "
                             "start (d,), A (P, d, d), b (P, d), optional s (ds,) and length_unit")
        unit = str(archive["length_unit"]) if "length_unit" in names else "m"
        if unit not in LENGTH_UNITS:
            raise SystemExit(f"error: --situation {path}: length_unit = {unit!r}; expected one of {sorted(LENGTH_UNITS)}")
        scale = LENGTH_UNITS[unit]
        dtype = skill.model.means.dtype
        arr = {k: torch.as_tensor(archive[k].astype(np.float64)).to(dtype) for k in names if k != "length_unit"}
    d, P = skill.model.motor_dim, skill.model.n_frames
    for key, shape in (("start", (d,)), ("A", (P, d, d)), ("b", (P, d)), ("s", (skill.model.sensory_dim,))):
        if key in arr and tuple(arr[key].shape) != shape:
            raise SystemExit(f"error: --situation {path}: array '{key}' has shape {tuple(arr[key].shape)}; the skill "
                             f"expects {shape}")
    if skill.model.sensory_dim and "s" not in arr:
        raise SystemExit(f"error: --situation {path} has no 's'; the skill senses {skill.model.sensory_dim} values")
    s = arr["s"] * scale if skill.model.sensory_dim else None
    return arr["start"] * scale, arr["A"], arr["b"] * scale, s, None


def reproduce(args) -> dict:
    from .skill import Skill

    try:
        skill = Skill.load(args.skill)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    out = args.out or Path(f"{args.situation.stem}{'' if args.demo is None else f'_demo{args.demo}'}_reproduction")
    start, A, b, s, ref = _load_situation(args, skill)
    _prepare_out(out, args.overwrite)
    steps = args.steps or (ref.shape[0] if ref is not None else max(skill.provenance.get("demo_lengths", [100])))
    run = skill.reproduce(start, A, b, s=s, n_steps=steps, horizon=args.horizon, mode=args.mode,
                          control_weight=args.control_weight, observe=args.observe)
    x = run.x[::5]
    visited = list(dict.fromkeys(run.states[:, 0].tolist()))
    metrics = {"skill": str(args.skill), "situation": str(args.situation), "demo": args.demo, "steps": steps,
               "dt": skill.dt, "final_position_m": x[-1].tolist(), "travel_cm": _travel_cm(x),
               "states_in_order": visited}
    print(f"{args.skill}: {steps} steps of {skill.dt} s in the situation of {args.situation}"
          + ("" if args.demo is None else f", demo {args.demo}"))
    print(f"final position {[round(v, 4) for v in x[-1].tolist()]} m, travel {metrics['travel_cm']:.2f} cm, "
          f"states in order {visited}")
    if ref is not None:
        metrics["rmse_cm"] = _rmse_cm(x[: ref.shape[0]], ref[: x.shape[0]])
        print(f"RMSE against demo {args.demo}: {metrics['rmse_cm']:.2f} cm")
    np.savez(out / "path.npz", t=run.plan_t.numpy(), x=x.numpy(), length_unit=np.array("m"))
    files = ["path.npz"]
    if not args.no_plots:
        files.append(_reproduction_figure(skill, x, ref, b, s, out))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    files.append("metrics.json")
    _write_run(out, "reproduce", args.skill, files)
    print(f"wrote {', '.join(sorted(files))} to {out}/")
    return metrics


# ------------------------------------------------------------------ figures (matplotlib only here)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _fit_figures(skill, demos, labels, paths, out: Path) -> List[str]:
    from . import plot

    plt = _pyplot()
    model = skill.model
    colors = plot.state_colors(model.n_states)
    ys = model.demo_observations(demos)
    means, covs = model.frame_gaussians()
    d = model.motor_dim
    # states.png: each frame's state Gaussians over the demos seen from it (first two dims)
    panels = model.n_frames + (1 if model.sensory_dim >= 2 else 0)
    if d >= 2:
        fig, axes = plt.subplots(1, panels, figsize=(4.5 * panels, 4.6), squeeze=False)
        D = model.frame_dim
        for j in range(model.n_frames):
            ax = axes[0, j]
            for y in ys:
                ax.plot(y[:, j * D], y[:, j * D + 1], color="0.75", lw=0.6)
            plot.gaussians(ax, means[:, j, :2], covs[:, j, :2, :2], colors=colors)
            ax.set(title=f"frame {j + 1}", xlabel="ξ1 [m]", ylabel="ξ2 [m]")
            ax.set_aspect("equal", adjustable="datalim")
        if panels > model.n_frames:
            ax = axes[0, -1]
            sens = model.sensory_dims[:2]
            for y in ys:
                ax.plot(y[:, sens[0]], y[:, sens[1]], ".", color="0.75", ms=2)
            plot.gaussians(ax, skill.model.means[:, sens], skill.model.covariances[:, sens][:, :, sens], colors=colors)
            ax.set(title="sensory data", xlabel="s1", ylabel="s2")
        plot.state_key(axes[0, 0], model.n_states, colors, loc="upper center", bbox_to_anchor=(0.5, -0.18),
                       frameon=False)
        fig.suptitle("State Gaussians (ellipses ±2σ, numbered), grey: the demonstrations")
        fig.tight_layout()
        fig.savefig(out / "states.png", dpi=110)
        plt.close(fig)
    # sequences.png: each demo's Viterbi path
    fig, ax = plt.subplots(figsize=(8, 1.2 + 0.35 * demos.n_demos))
    plot.state_sequences(ax, skill.state_sequences(demos), dt=demos.dt, n_states=model.n_states,
                         colors=colors, names=[f"{n} {labels[n]}" for n in range(demos.n_demos)])
    ax.set_title("Most probable state sequence of each demonstration (Viterbi)")
    fig.tight_layout()
    fig.savefig(out / "sequences.png", dpi=110)
    plt.close(fig)
    # reproductions.png: up to 6 demos, reproduction against the demo
    picks = list(range(min(6, demos.n_demos)))
    fig, axes = plt.subplots(1, len(picks), figsize=(4 * len(picks), 4), squeeze=False)
    for ax, n in zip(axes[0], picks):
        ref = demos.demo(n).x
        if d >= 2:
            plot.reproduction(ax, paths[n], demos=[ref], b=demos.demo(n).b if not demos.moving_frames else None)
        else:
            t = torch.arange(ref.shape[0]) * demos.dt
            ax.plot(t, ref[:, 0], color="0.6", label="demonstration")
            ax.plot(t, paths[n][:, 0], color="C3", label="reproduction")
            ax.set(xlabel="t [s]", ylabel="x [m]")
            ax.legend(fontsize=7)
        ax.set_title(f"demo {n} ({labels[n]}): RMSE {_rmse_cm(paths[n], ref):.2f} cm", fontsize=9)
    fig.suptitle("Reproductions in each demo's situation (red) against the demonstration (grey)")
    fig.tight_layout()
    fig.savefig(out / "reproductions.png", dpi=110)
    plt.close(fig)
    return (["states.png"] if d >= 2 else []) + ["sequences.png", "reproductions.png"]


def _reproduction_figure(skill, x, ref, b, s, out: Path) -> str:
    from . import plot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 5))
    if skill.model.motor_dim >= 2:
        reading = s if s is not None and s.shape[0] == skill.model.motor_dim else None  # a position: mark it
        plot.reproduction(ax, x, demos=None if ref is None else [ref], b=b, s=reading)
    else:
        t = torch.arange(x.shape[0]) * skill.dt
        ax.plot(t, x[:, 0], color="C3", label="reproduction")
        ax.set(xlabel="t [s]", ylabel="x [m]")
    ax.set_title("Reproduction" + ("" if ref is None else " (grey: the demonstration)"))
    fig.tight_layout()
    fig.savefig(out / "reproduction.png", dpi=110)
    plt.close(fig)
    return "reproduction.png"


def main(argv: Optional[List[str]] = None) -> dict:
    args = _parser().parse_args(argv)
    torch.set_num_threads(1)  # the per-step work is small: one thread is faster than contention
    return fit(args) if args.command == "fit" else reproduce(args)


if __name__ == "__main__":
    main(sys.argv[1:])
