"""Baxter dressing: the sensorimotor dressing skill executed on the simulated right arm of Baxter.

The simulated counterpart of the paper's real-robot experiment (sec. 4.2, Fig. 11-12): a
sensorimotor HSMM (two frames, robot base and user's hand; sensory data = the hand position in the
robot frame) is learned from 3-D dressing demonstrations, and the receding-horizon policy (sec. 3,
eq. 13-17) drives Baxter's right arm through the torque law of eq. (18) in :mod:`robots.sim`. The
same policy also drives the unit point mass it plans for, which gives the reference the arm is
compared with. A push in the middle of the movement then shows the minimal-intervention
controller (sec. 3.3): the arm yields more along the direction in which the demonstrations varied
(low target precision, low stiffness) than along the one in which they agreed, and recovers.

Set-up (all in Baxter's ``base`` frame, which is the world frame):
* start configuration ``Q0`` (gripper pointing down, in front of the robot, well inside the joint
  limits and away from singularities: smallest singular value of J_v ≈ 0.31 m/rad); the task's
  base frame sits at its end-effector position x0, so the demonstrations start where the arm does;
* the synthetic dressing task of :func:`experiments.tasks.dressing.synthetic_dressing` in 3-D, scaled to
  the arm's reach (``TASK``): the hand 15 cm forward and 15 cm below x0 (± 5 cm in each axis),
  the shoulder 15 cm forward and 15 cm above the hand; "waiting" hands 75 cm ahead of x0;
* ``ArmPlant(mass=m)`` with m the mean eigenvalue of the operational-space inertia Λ(q0) (F = m u,
  see robots/plant.py): the LQT structure of the stiffness is kept, only scaled by m, and m near
  the arm's inertia damps the heavy vertical axis as the LQT planned.  The table of mappings (full
  run) compares m = 1 kg (the paper's F = u: the arm lags and rings on its 6 kg vertical axis)
  and F = Λ(q) u (tracks best, but the felt stiffness Λ K^P no longer follows the
  demonstrations: the two pushes below come out in the wrong order);
* the push: 20 N for 0.3 s from t = 0.6 s (mid-reach, where the demonstrations' detours and hand
  positions spread the target), once along the direction in which the demonstrations varied most
  and once along the one in which they agreed most: the eigenvectors of the largest and smallest
  eigenvalue of the target covariance Σ̂_t (eq. 6-8) at the push time in the unpushed run. The
  filter observes the hand only (``observe="sensory"``), so the push does not change the planned
  state sequence: the yielding and the recovery are the LQT feedback's (eq. 16).

The same-time error against :func:`~experiments.tasks.dressing.dressing_ground_truth` mixes in timing
(the ground truth takes the mid-range phase durations, the policy its learned ones); the path
error (distance from each ground-truth point to the nearest point of the path) does not.

Run: ``python -m experiments.baxter_dressing [--quick] [--seed N] [--out DIR]``.
"""

from __future__ import annotations

import sys
import time
from typing import NamedTuple

import torch

from robots.baxter import Baxter
from robots.plant import ArmPlant
from robots.sim import ArmSimulator
from .tasks.dressing import DressingTask, dressing_ground_truth, synthetic_dressing
from torchhsmm.phase import fit_phase
from torchhsmm.policy import PointMass, ReplanningPolicy, rollout
from torchhsmm.sensorimotor import SensorimotorHSMM

from ._common import fit_collecting_notes, markdown_table, parser, write_outputs

NAME = "baxter_dressing"
F64 = torch.float64

#: start (and null-space rest) configuration of the right arm, s0 s1 e0 e1 w0 w1 w2 (rad)
Q0 = (0.6, -0.9, 0.0, 1.9, 0.0, 0.6, 0.0)
#: the 3-D dressing task relative to the start x0, shrunk to the arm's workspace
TASK = dict(hand_center=(0.15, 0.0, -0.15), hand_range=0.05, arm_vector=(0.15, 0.0, 0.15),
            wait_center=(0.75, 0.0, 0.10), reach_threshold=0.30, wait_s=(1.2, 2.0))
#: the test situation: the hand relative to x0 (inside the demonstrated box, not a demo)
TEST_HAND = (0.17, 0.03, -0.12)
K_NULL = 10.0          # posture stiffness of eq. (18), N·m/rad
CONTROL_WEIGHT = 0.04  # R of eq. (15) for the unit mass, (m/s²)⁻²
PUSH_START, PUSH_DURATION, PUSH_FORCE = 0.6, 0.3, 20.0  # s, s, N
PUSH_COLORS = {"varied": "tab:purple", "agreed": "tab:green"}
CONTROL_DT = 0.002     # the 500 Hz control tick of the plants (5 per 100 Hz replanning tick)


class Situation(NamedTuple):
    """The test situation: the hand, its shoulder and the frames (robot base, hand) of eq. 5.

    Shapes: hand, shoulder (3,); A (2, 3, 3); b (2, 3).
    """

    hand: torch.Tensor
    shoulder: torch.Tensor
    A: torch.Tensor
    b: torch.Tensor


def main(argv=None) -> dict:
    args = parser(__doc__.splitlines()[0], NAME).parse_args(argv)
    torch.set_num_threads(1)  # single-configuration robot calls: one thread is fastest
    g = torch.Generator().manual_seed(args.seed)
    n_dressing, n_waiting, restarts = (6, 2, 3) if args.quick else (10, 3, 10)
    clock = time.perf_counter()

    robot = Baxter("right")
    q0 = torch.tensor(Q0, dtype=F64)
    x0 = robot.ee_state(q0, torch.zeros(7, dtype=F64)).position
    task = DressingTask.for_dim(3, base=tuple(x0.tolist()), **TASK)
    workspace = _workspace_check(robot, q0, task, 1.0 if args.quick else 2.0)

    # demonstrations and model
    data = synthetic_dressing(n_dressing, n_waiting, task=task, generator=g)
    demos = data.demos
    model = SensorimotorHSMM(8, 2, 3, 3, max_duration=300)
    ys = model.demo_observations(demos)
    # time bins (left-to-right) initialisation: k-means on this data splits the demos into
    # separate short paths (the over-fitting of Fig. 10) for most seeds
    fit, fit_notes = fit_collecting_notes(model, ys, reg=model.regularisation(0.01, 0.3), n_restarts=restarts,
                                          init="bins", generator=g, verbose=False)
    # the expected note: the waiting state is only ever seen cut by the end of its demonstration
    # (right-censored), so EM pushes its duration against max_duration whatever that bound is; the
    # truncated table only drops the far tail of waiting, which the 3 s rollout never reaches
    for note in fit_notes:
        print(f"note from EM: {note}")
    phase = fit_phase(model, ys)
    policy = ReplanningPolicy(model, phase, dt=demos.dt, horizon=100, mode="sensory-constant",
                              observe="sensory", control_weight=CONTROL_WEIGHT)
    fitted = time.perf_counter()

    situation = _situation(task, x0 + torch.tensor(TEST_HAND, dtype=F64))
    truth = dressing_ground_truth(situation.hand, task=task).demos
    gt_path = truth.x[0, : int(truth.lengths[0])]
    n_ticks = int(gt_path.shape[0]) + (30 if args.quick else 60)  # the movement plus a hold
    substeps = round(policy.dt / CONTROL_DT)

    def run(plant, force=None, record=None):
        return rollout(policy, plant, n_ticks, sensory=lambda t: situation.hand,
                       frames=lambda t: (situation.A, situation.b), force=force,
                       substeps=substeps, record=record)

    def arm(mass):
        return ArmPlant(robot, ArmSimulator(robot, q0.clone(), dt=policy.dt / substeps), q0,
                        K_NULL, mass=mass)

    point = run(PointMass(x0.clone(), dt=policy.dt / substeps))
    mass = _mean_operational_inertia(robot, q0)
    free = run(arm(mass), record=ArmPlant.record)

    # the push: along the most and the least variable direction of the target at the push time
    tick = round(PUSH_START / policy.dt)
    directions = _principal_directions(free.target_cov[tick, 0])
    pushes = {name: run(arm(mass), force=_push(n), record=ArmPlant.record)
              for name, n in directions.items()}

    mappings = {}
    if not args.quick:  # the alternatives of robots/plant.py, for the table of mappings
        for label, alt in (("1 kg (F = u)", 1.0), ("Λ(q) (F = Λ(q) u)", "operational")):
            alt_free = run(arm(alt))
            alt_push = {name: run(arm(alt), force=_push(n)) for name, n in directions.items()}
            mappings[label] = _mapping_row(alt_free, alt_push, point, directions)
    mappings[f"{mass:.2f} kg = mean eig Λ(q0) (chosen)"] = _mapping_row(free, pushes, point, directions)
    elapsed = time.perf_counter() - clock

    metrics = _metrics(args, robot, task, demos, fit, situation, gt_path, point, free, pushes,
                       directions, mass, workspace, mappings)
    metrics["fit_notes"] = fit_notes
    metrics["seconds"] = {"setup_and_fit": round(fitted - clock, 1), "total": round(elapsed, 1)}
    table = _tables(metrics)
    print(table)
    write_outputs(args.out, metrics, table, "Baxter dressing: the policy on the simulated arm")
    _figure_paths(demos, situation, gt_path, point, free, pushes, args.out / "paths.png")
    _figure_push(free, pushes, directions, mass, args.out / "push.png")
    print(f"results in {args.out}/")
    return metrics


# --------------------------------------------------------------------------- set-up


def _situation(task: DressingTask, hand: torch.Tensor) -> Situation:
    A = torch.stack([torch.eye(3, dtype=F64), task.hand_rotation().to(F64)])
    b = torch.stack([torch.tensor(task.base, dtype=F64), hand])
    return Situation(hand, hand + torch.tensor(task.arm_vector, dtype=F64), A, b)


def _workspace_check(robot: Baxter, q0: torch.Tensor, task: DressingTask, duration: float) -> dict:
    """Reach every corner of the hand box and its shoulder with a stiff Cartesian spring.

    No inverse kinematics: a batch of arms, one per target, runs eq. (16) with constant gains
    through eq. (18); the final distance says whether the target is reachable from q0.
    """
    base = torch.tensor(task.base, dtype=F64)
    centre = base + torch.tensor(task.hand_center, dtype=F64)
    corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0], dtype=F64)] * 3) * task.hand_range
    hands = centre + corners
    targets = torch.cat([hands, hands + torch.tensor(task.arm_vector, dtype=F64)])
    sim = ArmSimulator(robot, q0.expand(len(targets), 7).clone())
    out = sim.rollout(lambda t, q, qd, x, xd: 400.0 * (targets - x) - 40.0 * xd, duration,
                      k_null=K_NULL)
    error = (out.x[:, -1] - targets).norm(dim=-1)
    jacobian = robot.jacobian(out.q[:, -1])[:, :3]
    return {"targets": len(targets), "max_error_cm": 100 * float(error.max()),
            "min_singular_value": float(torch.linalg.svdvals(jacobian).min()),
            "limit_hits": sim.limit_hits}


def _mean_operational_inertia(robot: Baxter, q: torch.Tensor) -> float:
    """tr Λ(q) / 3 with Λ = (J_v M⁻¹ J_vᵀ)⁻¹: the mean inertia the end-effector offers (kg)."""
    dyn = robot.dynamics(q, torch.zeros_like(q))
    jv = dyn.position_jacobian
    inverse = jv @ torch.cholesky_solve(jv.T, torch.linalg.cholesky(dyn.mass_matrix))
    return float((1.0 / torch.linalg.eigvalsh(inverse)).mean())


def _principal_directions(cov: torch.Tensor) -> dict:
    """Unit eigenvectors of the target covariance with the largest and the smallest eigenvalue,
    signed so that their largest component is positive."""
    _, vectors = torch.linalg.eigh(cov)
    out = {}
    for name, v in (("varied", vectors[:, -1]), ("agreed", vectors[:, 0])):
        out[name] = v * torch.sign(v[v.abs().argmax()])
    return out


def _push(direction: torch.Tensor):
    force = PUSH_FORCE * direction
    zero = torch.zeros(3, dtype=F64)
    return lambda t, x, v: force if PUSH_START <= t + 1e-9 < PUSH_START + PUSH_DURATION else zero


# --------------------------------------------------------------------------- metrics


def _cm(x: torch.Tensor) -> float:
    return round(100.0 * float(x), 3)


def _deviation(pushed, free, direction) -> dict:
    diff = pushed.x - free.x
    window = pushed.t >= PUSH_START - 1e-9
    after = pushed.t >= PUSH_START + PUSH_DURATION - 1e-9
    norm = diff.norm(dim=-1)
    peak = int((norm * window).argmax())
    settled = torch.nonzero(after & (norm > 0.005)).flatten()
    return {"max_deviation_cm": _cm(norm.max()),
            "max_along_push_cm": _cm((diff @ direction).max()),
            "time_of_max_s": round(float(pushed.t[peak]), 3),
            "recovery_error_cm": _cm(norm[-1]),
            "back_within_5mm_s": (round(float(pushed.t[settled[-1]]) - PUSH_START - PUSH_DURATION, 3)
                                  if len(settled) else 0.0)}


def _mapping_row(free, pushes, point, directions) -> dict:
    error = (free.x - point.x).norm(dim=-1)
    row = {"rmse_vs_point_mass_cm": _cm(error.pow(2).mean().sqrt()), "max_vs_point_mass_cm": _cm(error.max())}
    for name, pushed in pushes.items():
        row[f"push_{name}_max_deviation_cm"] = _deviation(pushed, free, directions[name])["max_deviation_cm"]
    return row


def _path_error(path: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Distance from each point of ``reference`` to the nearest point of ``path`` (timing-free)."""
    return torch.cdist(reference, path).min(-1).values


def _metrics(args, robot, task, demos, fit, situation, gt_path, point, free, pushes, directions,
             mass, workspace, mappings) -> dict:
    error = (free.x - point.x).norm(dim=-1)
    per_axis = (free.x - point.x).pow(2).mean(0).sqrt()
    n = min(free.plan_t.shape[0], len(gt_path))
    truth = {}
    for name, r in (("arm", free), ("point_mass", point)):
        sampled = r.x[:: round(r.x.shape[0] / r.plan_t.shape[0])]  # at the 100 Hz ticks
        truth[name] = {"rmse_same_time_cm": _cm((sampled[:n] - gt_path[:n]).norm(dim=-1).pow(2).mean().sqrt()),
                       "path_error_mean_cm": _cm(_path_error(r.x, gt_path).mean()),
                       "path_error_max_cm": _cm(_path_error(r.x, gt_path).max())}
    tick = round(PUSH_START / (free.plan_t[1] - free.plan_t[0]).item())
    window = slice(tick, tick + round(PUSH_DURATION / (free.plan_t[1] - free.plan_t[0]).item()))
    push = {}
    for name, pushed in pushes.items():
        v = directions[name]
        stiffness = torch.einsum("i,tij,j->t", v, free.K_P, v)
        push[name] = {
            "direction": [round(float(c), 4) for c in v],
            "target_std_along_cm": _cm((v @ free.target_cov[tick, 0] @ v).sqrt()),
            "K_P_along_at_push_per_s2": round(float(stiffness[tick]), 1),
            "K_P_along_push_window_mean_per_s2": round(float(stiffness[window].mean()), 1),
            "arm_stiffness_along_N_per_m": round(mass * float(stiffness[tick]), 1),
            **_deviation(pushed, free, v),
            "final_distance_to_shoulder_cm": _cm((pushed.x[-1] - situation.shoulder).norm()),
        }
    q, tau = free.extra["q"], free.extra["tau"]
    active = (tau[1:] - robot.gravity(q[:-1])).abs().max(0).values  # τ − g(q) of each tick
    visited = [int(s) for s in torch.unique_consecutive(free.states[:, 0])]
    return {
        "seed": args.seed, "quick": args.quick,
        "n_demos": {"dressing": int(sum(lab == "dressing" for lab in demos.labels)),
                    "waiting": int(sum(lab == "waiting" for lab in demos.labels))},
        "n_restarts": int(fit.log_likelihood.shape[0]), "best_restart": int(fit.best),
        "start_configuration_rad": list(Q0), "start_position_m": [round(float(c), 4) for c in task.base],
        "test_hand_m": [round(float(c), 4) for c in situation.hand],
        "workspace_check": workspace,
        "effective_mass_kg": round(mass, 3), "control_weight": CONTROL_WEIGHT, "k_null": K_NULL,
        "states_visited": visited,
        "tracking_vs_point_mass": {"rmse_cm": _cm(error.pow(2).mean().sqrt()), "max_cm": _cm(error.max()),
                                   "final_cm": _cm(error[-1]),
                                   "rmse_per_axis_cm": [_cm(c) for c in per_axis]},
        "vs_ground_truth": truth,
        "reached": {"min_distance_to_hand_cm": _cm((free.x - situation.hand).norm(dim=-1).min()),
                    "final_distance_to_shoulder_cm": _cm((free.x[-1] - situation.shoulder).norm()),
                    "point_mass_final_distance_to_shoulder_cm": _cm((point.x[-1] - situation.shoulder).norm())},
        "push": {"force_N": PUSH_FORCE, "start_s": PUSH_START, "duration_s": PUSH_DURATION, **push},
        "torque": {"max_abs_tau_minus_gravity_Nm": [round(float(c), 2) for c in active],
                   "effort_limit_Nm": [float(c) for c in robot.effort_limit],
                   "joint_limit_hits": int(free.extra["limit_hit"].sum())},
        "force_mappings": mappings,
    }


def _tables(m: dict) -> str:
    t = m["tracking_vs_point_mass"]
    gt = m["vs_ground_truth"]
    rows = [["arm vs point mass (same policy)", t["rmse_cm"], t["max_cm"], t["final_cm"]],
            ["arm vs ground truth (same time)", gt["arm"]["rmse_same_time_cm"], "", ""],
            ["point mass vs ground truth (same time)", gt["point_mass"]["rmse_same_time_cm"], "", ""],
            ["arm path vs ground-truth path", gt["arm"]["path_error_mean_cm"], gt["arm"]["path_error_max_cm"], ""],
            ["point-mass path vs ground-truth path", gt["point_mass"]["path_error_mean_cm"],
             gt["point_mass"]["path_error_max_cm"], ""]]
    tracking = markdown_table(["end-effector error [cm]", "RMSE / mean", "max", "final"], rows)
    push_rows = []
    for name in ("varied", "agreed"):
        p = m["push"][name]
        push_rows.append([f"demos {name}", p["direction"], p["target_std_along_cm"], p["K_P_along_at_push_per_s2"],
                          p["arm_stiffness_along_N_per_m"], p["max_deviation_cm"], p["recovery_error_cm"],
                          p["back_within_5mm_s"]])
    push = markdown_table(["push direction", "n (base frame)", "target σ along n [cm]", "nᵀK_P n [1/s²]",
                           "arm stiffness [N/m]", "max deviation [cm]", "final deviation [cm]",
                           "back within 5 mm after [s]"], push_rows)
    map_rows = [[label, r["rmse_vs_point_mass_cm"], r["max_vs_point_mass_cm"], r["push_varied_max_deviation_cm"],
                 r["push_agreed_max_deviation_cm"]] for label, r in m["force_mappings"].items()]
    mappings = markdown_table(["force map m (F = m u)", "RMSE vs point mass [cm]", "max [cm]",
                               "push 'varied' max dev [cm]", "push 'agreed' max dev [cm]"], map_rows)
    r, w, q = m["reached"], m["workspace_check"], m["torque"]
    notes = (f"Start x0 = {m['start_position_m']} m (q0 = {m['start_configuration_rad']}); test hand "
             f"{m['test_hand_m']} m. Closest approach to the hand {r['min_distance_to_hand_cm']} cm, final distance "
             f"to the shoulder {r['final_distance_to_shoulder_cm']} cm (point mass "
             f"{r['point_mass_final_distance_to_shoulder_cm']} cm). Workspace check: {w['targets']} box corners "
             f"and shoulders reached within {w['max_error_cm']:.2f} cm (smallest singular value of J_v "
             f"{w['min_singular_value']:.3f}). Push {m['push']['force_N']} N for {m['push']['duration_s']} s at "
             f"t = {m['push']['start_s']} s. Peak |τ − g(q)| per joint {q['max_abs_tau_minus_gravity_Nm']} N·m "
             f"(effort limits {q['effort_limit_Nm']}); joint-limit hits {q['joint_limit_hits']}. "
             "Same-time errors include the timing difference (the ground truth uses the mid-range phase "
             "durations); path errors are timing-free. The arm stiffness is m nᵀK_P n with m the effective "
             f"mass {m['effective_mass_kg']} kg of the force map F = m u.")
    return f"{tracking}\n\n{push}\n\n{mappings}\n\n{notes}"


# --------------------------------------------------------------------------- figures


def _figure_paths(demos, situation, gt_path, point, free, pushes, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    for ax, (i, j, xlabel, ylabel, title) in zip(axes, ((0, 2, "x (forward) [m]", "z (up) [m]", "side view"),
                                                        (0, 1, "x (forward) [m]", "y (left) [m]", "top view"))):
        for n in range(demos.n_demos):
            if demos.labels[n] != "dressing":
                continue
            d = demos.demo(n)
            ax.plot(d.x[:, i], d.x[:, j], color="0.75", lw=0.8, label="demonstrations" if n == 0 else None)
            ax.plot(d.s[0, i], d.s[0, j], "o", color="0.75", ms=3)
        ax.plot(gt_path[:, i], gt_path[:, j], "k--", lw=1.2, label="ground truth (test hand)")
        ax.plot(point.x[:, i], point.x[:, j], color="tab:blue", lw=1.5, label="point mass")
        ax.plot(free.x[:, i], free.x[:, j], color="tab:orange", lw=1.5, label="Baxter arm")
        for name, pushed in pushes.items():
            ax.plot(pushed.x[:, i], pushed.x[:, j], color=PUSH_COLORS[name], lw=0.8, ls=":",
                    label=f"arm pushed (demos {name})")
        ax.plot(situation.hand[i], situation.hand[j], "o", color="tab:red", label="test hand")
        ax.plot(situation.shoulder[i], situation.shoulder[j], "s", color="tab:red", label="its shoulder")
        ax.set(xlabel=xlabel, ylabel=ylabel, title=title, aspect="equal")
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle("End-effector paths in Baxter's base frame")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _figure_push(free, pushes, directions, mass, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = PUSH_COLORS
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for name, pushed in pushes.items():
        v = directions[name]
        label = f"push along the direction where the demos {name}"
        ax1.plot(pushed.t, 100 * (pushed.x - free.x).norm(dim=-1), color=colors[name], label=label)
        stiffness = mass * torch.einsum("i,tij,j->t", v, free.K_P, v)
        ax2.step(free.plan_t, stiffness, where="post", color=colors[name], label=f"m nᵀK_P n, n: demos {name}")
    for ax in (ax1, ax2):
        ax.axvspan(PUSH_START, PUSH_START + PUSH_DURATION, color="0.9", zorder=0)
    ax1.set(ylabel="deviation from the unpushed arm [cm]",
            title=f"{PUSH_FORCE:.0f} N push for {PUSH_DURATION} s (shaded) on the arm")
    ax1.legend(fontsize=8)
    ax2.set(xlabel="time [s]", ylabel="stiffness along n [N/m]",
            title="stiffness of the controller along the push directions (first plan step)")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
