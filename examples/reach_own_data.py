"""Your own demonstrations, end to end: arrays in centimetres → Demos → Skill → file → new situation.

The demonstrations here are generated (a 2-D reach: approach a target from the side its frame
faces, then move onto it), but they enter the library exactly as recorded ones would: numpy
arrays in centimetres, padded per demo, with their lengths, frames and sensory data. Replace
``record_demos`` by your loader and keep the rest.

Run: ``python examples/reach_own_data.py [--quick] [--out DIR]`` (figure and skill file in DIR,
default ``reach_own_data/``). The test suite runs ``main(quick=True)``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

from torchhsmm import Skill
from torchhsmm.data import stack_demos

DT = 0.01  # seconds per recorded step (100 Hz); the policy replans at this rate


def record_demos(n_demos: int, seed: int = 0):
    """Stand-in for your recordings: N reaches, each to a target at its own place and angle.

    Returns (numpy, centimetres):
        x: list of N arrays (T_n, 2), the robot's hand position in the world, cm;
        s: list of N arrays (T_n, 2), the sensed target position, cm (a position: same unit as x);
        A: (N, 2, 2, 2), b: (N, 2, 2), P = 2 frames per demo, local to world (x = A ξ + b):
           frame 1 the robot base (identity, origin 0), frame 2 the target (origin at the target,
           its x axis pointing from the target back to the approach side), cm for b.
    """
    rng = np.random.default_rng(seed)
    xs, ss, A, b = [], [], np.zeros((n_demos, 2, 2, 2)), np.zeros((n_demos, 2, 2))
    for n in range(n_demos):
        target = np.array([40.0 + 15.0 * rng.uniform(-1, 1), 25.0 + 15.0 * rng.uniform(-1, 1)])  # cm
        angle = math.radians(rng.uniform(-40, 40) + 180)  # approach from the robot's side
        R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        A[n, 0], b[n, 0] = np.eye(2), 0.0
        A[n, 1], b[n, 1] = R, target
        start = rng.normal(0.0, 1.0, 2)  # cm, near the base
        approach = target + R @ np.array([12.0, 0.0])  # 12 cm in front of the target, in its frame
        t1, t2, hold = (int(round(v * rng.uniform(0.93, 1.07) / DT)) for v in (0.9, 0.5, 0.2))
        path = [_min_jerk(start, approach, t1), _min_jerk(approach, target, t2), np.repeat(target[None], hold, 0)]
        x = np.concatenate(path) + rng.normal(0.0, 0.05, (t1 + t2 + hold, 2))  # 0.5 mm sensor noise
        xs.append(x)
        ss.append(np.repeat(target[None], len(x), 0))  # the target is seen throughout
    return xs, ss, A, b


def _min_jerk(p0: np.ndarray, p1: np.ndarray, steps: int) -> np.ndarray:
    """(steps, 2) minimum-jerk path from p0 to p1."""
    tau = np.linspace(0.0, 1.0, steps)[:, None]
    return p0 + (p1 - p0) * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)


def main(quick: bool = False, out: Path = Path("reach_own_data"), seed: int = 0, plot: bool = True) -> dict:
    torch.set_num_threads(1)
    # 1. arrays in cm → Demos in metres. stack_demos pads the ragged demos (last row repeated) and
    #    converts x, s and b from length_unit to metres; A has no unit. Demos fields after this:
    #    x (N, Tmax, 2) m, s (N, Tmax, 2) m, lengths (N,), A (N, 2, 2, 2), b (N, 2, 2) m, dt s.
    xs, ss, A, b = record_demos(4 if quick else 8, seed)
    demos = stack_demos([torch.as_tensor(x) for x in xs], [torch.as_tensor(s) for s in ss],
                        torch.as_tensor(A), torch.as_tensor(b), dt=DT, length_unit="cm")
    print(f"{demos.n_demos} demonstrations of {demos.lengths.min()}-{demos.lengths.max()} steps at {demos.dt} s, "
          f"{demos.n_frames} frames, {demos.s.shape[-1]} sensory values (metres after conversion)")

    # 2. fit: K states, σ of eq. 19 in metres (1 cm motor, 30 cm sensory: the target position is
    #    informative about the option, not about the step), a fixed seed so the run repeats.
    skill = Skill.fit(demos, n_states=4 if quick else 6, reg_motor=0.01, reg_sensory=0.3,
                      n_restarts=2 if quick else 10, seed=seed)
    print(skill)

    # 3. save and load: one file, tensors and JSON-able settings (torch.load weights_only=True)
    out.mkdir(parents=True, exist_ok=True)
    path = skill.save(out / "skill.pt")
    loaded = Skill.load(path)
    log_p = loaded.log_prob(demos)  # (N,) log-likelihood of each demo, nats
    same = bool(torch.equal(skill.log_prob(demos), log_p))
    print(f"saved {path.name} ({path.stat().st_size} bytes); log p(demos) after load identical: {same} "
          f"({log_p.sum() / demos.lengths.sum():.2f} nats per step)")

    # 4. a situation not in the data: target at (70, −5) cm, its frame turned to 120°, 20° beyond the demos' 140-220°
    #    (frames in metres: A (2, 2, 2), b (2, 2); start (2,) m; sensory reading (2,) m)
    target = torch.tensor([0.70, -0.05], dtype=torch.float64)
    angle = math.radians(180 - 60)
    R = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
    A_new = torch.stack([torch.eye(2, dtype=torch.float64), R])
    b_new = torch.stack([torch.zeros(2, dtype=torch.float64), target])
    start = torch.tensor([0.0, 0.02], dtype=torch.float64)
    n_steps = int(demos.lengths.max())
    run = loaded.reproduce(start, A_new, b_new, s=target, n_steps=n_steps, horizon=50)
    x = run.x[::5]  # (n_steps, 2) m, positions at the 100 Hz planning ticks (controller at 500 Hz)
    to_target = 100 * (x - target).norm(dim=-1)  # (n_steps,) cm
    closest = int(to_target.argmin())
    final_cm = float(to_target[-1])
    approach = target + R @ torch.tensor([0.12, 0.0], dtype=torch.float64)
    via_cm = 100 * float((x - approach).norm(dim=-1).min())
    # the final distance is reported apart from the closest one: with an end state learned (every
    # demo ends in the last state, fit(end=True)) the plan keeps it and the two agree; a model
    # fitted with end=False would follow the last state's transition row back to earlier states
    print(f"new situation (target at 70, -5 cm, outside the demos' 25-55 × 10-40 cm): closest to the target "
          f"{float(to_target[closest]):.2f} cm at {closest * demos.dt:.2f} s, {final_cm:.2f} cm at the end "
          f"({(n_steps - 1) * demos.dt:.2f} s); closest pass to the approach point 12 cm in front of it "
          f"{via_cm:.2f} cm; first planned state per tick {list(dict.fromkeys(run.states[:, 0].tolist()))}")

    if plot:
        figure = _figure(loaded, demos, run, A_new, b_new, target, out / "reach.png")
        print(f"figure: {figure}")
    return {"skill_file": str(path), "identical_after_load": same, "final_distance_cm": final_cm,
            "closest_distance_cm": float(to_target[closest]), "approach_distance_cm": via_cm}


def _figure(skill: Skill, demos, run, A_new, b_new, target, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchhsmm import plot
    from torchhsmm.frames import frame_gaussians_to_world

    model = skill.model
    colors = plot.state_colors(model.n_states)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), gridspec_kw={"width_ratios": [1, 1, 1.2]})
    # (a) each state's Gaussian in the target frame (frame 2), cm, over the demos seen from it
    means, covs = model.frame_gaussians()  # (K, P, 2) m, (K, P, 2, 2) m²
    ys = skill.observations(demos)  # N tensors (T_n, 6): [ξ frame 1, ξ frame 2, s], m
    for y in ys:
        axes[0].plot(100 * y[:, 2], 100 * y[:, 3], color="0.75", lw=0.6)
    plot.gaussians(axes[0], 100 * means[:, 1], 1e4 * covs[:, 1], colors=colors)
    axes[0].set(title="states in the target frame (±2σ)", xlabel="ξ1 [cm]", ylabel="ξ2 [cm]")
    axes[0].set_aspect("equal", adjustable="datalim")
    # (b) Viterbi state sequence of each demo, with the colour key
    plot.state_sequences(axes[1], skill.state_sequences(demos), dt=demos.dt, n_states=model.n_states, colors=colors,
                         names=[f"demo {n}" for n in range(demos.n_demos)])
    axes[1].set_title("state sequences (Viterbi)")
    # (c) the new situation: states mapped to the world by its frames, reproduction, demos in grey
    world = frame_gaussians_to_world(means, covs, A_new, b_new)  # product over frames (eq. 5-8)
    plot.gaussians(axes[2], 100 * world.loc, 1e4 * world.cov, colors=colors, alpha=0.2)
    plot.reproduction(axes[2], 100 * run.x, demos=[100 * demos.demo(n).x for n in range(demos.n_demos)],
                      b=100 * b_new, s=100 * target, unit="cm")
    axes[2].set_title("new situation (grey: demos in their own situations)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":
    p = argparse.ArgumentParser(description="Fit, save, load and reproduce a reaching skill from arrays in cm.")
    p.add_argument("--quick", action="store_true", help="4 demos, 4 states, 2 restarts (seconds)")
    p.add_argument("--out", type=Path, default=Path("reach_own_data"), help="folder for skill.pt and reach.png")
    p.add_argument("--seed", type=int, default=0, help="seed of the data and of EM (default 0)")
    args = p.parse_args(sys.argv[1:])
    main(quick=args.quick, out=args.out, seed=args.seed)
