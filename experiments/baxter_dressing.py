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
* start configuration ``Q0``: the upper arm hanging forward below the shoulder, the elbow bent, the
  gripper pointing forward at about 34 cm in front of the base origin and 8 cm below it (well inside
  the joint limits and away from singularities: smallest singular value of J_v ≈ 0.27 m/rad along
  the task).  The place was chosen for torque: Baxter's shoulder pitch s1 has 50 N·m, and with the
  task further out (the earlier x0 = (0.59, −0.36, −0.06) m) gravity alone took 84-106 % of it.
  Here gravity takes at most about 50 % of any joint's limit along every path (printed at the end
  of a run), as a real dressing set-up would be placed, close in front of the arm.  The task's base
  frame sits at the end-effector position x0, so the demonstrations start where the arm does;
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

The comparison of sec. 4.2 (``compare_controllers``, table "Proposed vs GMR-only vs time-only",
``comparison.png``): a person whose hand is not there at first (it rests at the waiting
position, out of reach), then approaches a random place of the dressing box at a random time
(0.5-1.5 s, :mod:`experiments.tasks.approach`) and stays; in the last scenario it moves 4 cm
sideways during the dressing. The demos follow the paper's set: sleeve demos at several hand
positions, waiting demos, and demos of the whole task (hand absent, approaching, dressing), with
the hand frame following the hand. One sensorimotor HSMM is learned from them; three controllers
drive the arm through eq. (18) at 500 Hz with planning at 100 Hz:

* proposed: forward messages on the hand reading (eq. 13), relative-time GMR, LQT;
* GMR-only: the target is p(x | hand) by GMR over the states (one Gaussian by moment matching)
  for the LQT: it reacts to the hand, but the states of the whole dressing movement share the
  same hand, so the target is their blend;
* time-only: durations and transitions only (the person is not sensed).

The two baselines know the frames a real robot would know before the person arrives: frozen at
their pose at t = 0 (the hand frame where the absent hand rests); the proposed controller's hand
frame follows the hand.

Per scenario: completed (the sleeve ends within ``COMPLETION_TOLERANCE`` = 5 cm of the shoulder,
having passed within 5 cm of the hand), |start delay| on the state sequence (when the controller's
forward variable, for GMR-only its responsibilities, first puts half its mass on the states of the
dressing movement, against when the hand came to rest; those states, from the reach states on,
are the ones in which most Viterbi steps of the segmented demos are reach, dwell, arm or hold
steps, :func:`segment_states`), the same delay by
distance beside it (when the end-effector has covered a quarter of the way from its start to the
hand: that mixes where the target is with when the robot starts), the final distance to the
shoulder, the largest distance between the sleeve and the forearm segment (hand → shoulder)
during the slide, and the torque use: the largest |τ| of eq. (18) as requested (gravity included)
over Baxter's effort limit, before saturation, the share of control ticks in which the torque law
had to scale the task part to fit the limits (:meth:`robots.baxter.Baxter.saturated_torque`:
gravity and posture kept), and the largest share of a limit that gravity alone takes along the
path. Force peaks during a push are measured for the proposed controller only (the push tables
above).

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
from .tasks.dressing import DRESSING_PHASES, DressingTask, dressing_ground_truth, synthetic_dressing
from torchhsmm.policy import PointMass, ReplanningPolicy, rollout

from ._common import ClaimCheck, markdown_table, parser, write_outputs
from ._harness import Settings, duration_bound, fit_skill, stats
from .tasks.approach import approach_demos, random_scenarios

NAME = "baxter_dressing"
F64 = torch.float64

#: start (and null-space rest) configuration of the right arm, s0 s1 e0 e1 w0 w1 w2 (rad)
Q0 = (-0.82, 0.56, -0.15, 1.79, 1.10, 1.40, 0.0)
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
    # time bins (left-to-right) initialisation: k-means on this data splits the demos into
    # separate short paths (the over-fitting of Fig. 10) for most seeds
    cfg = Settings(n_states=8, max_duration=300, restarts=restarts, control_weight=CONTROL_WEIGHT, horizon=100,
                   reg_motor=0.01, reg_sensory=0.3, init="bins")
    model, phase, fit_notes, fit = fit_skill(demos, list(range(demos.n_demos)), cfg, generator=g)
    # the expected note: the waiting state is only ever seen cut by the end of its demonstration
    # (right-censored), so EM pushes its duration against max_duration whatever that bound is; the
    # truncated table only drops the far tail of waiting, which the 3 s rollout never reaches
    for note in fit_notes:
        print(f"note from EM: {note}")
    policy = ReplanningPolicy(model, phase, dt=demos.dt, horizon=cfg.horizon, mode="sensory-constant",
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
    pushed_done = time.perf_counter()

    # sec. 4.2: the proposed controller against GMR-only and time-only, person absent at first
    comparison = compare_controllers(robot, q0, x0, mass, args.quick, g, restarts)
    elapsed = time.perf_counter() - clock

    metrics = _metrics(args, robot, task, demos, fit, situation, gt_path, point, free, pushes,
                       directions, mass, workspace, mappings)
    metrics["fit_notes"] = fit_notes
    for name, summary in comparison["summary"].items():
        metrics[name] = summary
    comparison["claim_check"].record(metrics)
    metrics["comparison"] = {
        "controllers": CONTROLLERS, "completion_tolerance_cm": comparison["completion_tolerance_cm"],
        "moved_threshold_cm": comparison["moved_threshold_cm"], "towards_fraction": comparison["towards_fraction"],
        "reach_states": comparison["reach_states"], "movement_states": comparison["movement_states"],
        "baseline_frames": "frozen at t = 0 (before the person arrives)",
        "n_demos": comparison["n_demos"],
        "fit_notes": comparison["fit_notes"],
        "scenarios": [{"hand_m": [round(float(c), 4) for c in sc.near], "arrives_s": round(sc.arrived(), 3),
                       "moves": sc.shift is not None} for sc in comparison["scenarios"]]}
    metrics["seconds"] = {"setup_and_fit": round(fitted - clock, 1), "push": round(pushed_done - fitted, 1),
                          "comparison": round(elapsed - (pushed_done - clock), 1), "total": round(elapsed, 1)}
    table = _tables(metrics) + "\n\n## Proposed vs GMR-only vs time-only (sec. 4.2)\n\n" + _comparison_table(comparison)
    metrics["gravity_share"] = _gravity_summary(metrics)
    table += "\n\n" + metrics["gravity_share"]["text"]
    print(table)
    write_outputs(args.out, metrics, table, "Baxter dressing: the policy on the simulated arm")
    _figure_paths(demos, situation, gt_path, point, free, pushes, args.out / "paths.png")
    _figure_push(free, pushes, directions, mass, args.out / "push.png")
    _figure_comparison(comparison, args.out / "comparison.png")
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
    gravity = robot.gravity(out.q).abs() / robot.effort_limit
    return {"targets": len(targets), "max_error_cm": 100 * float(error.max()),
            "min_singular_value": float(torch.linalg.svdvals(jacobian).min()),
            "limit_hits": sim.limit_hits, "gravity_share": round(float(gravity.max()), 4),
            "gravity_share_at_targets": round(float(gravity[:, -1].max()), 4),
            "min_task_scale": round(float(out.task_scale.min()), 4)}


def _gravity_summary(m: dict) -> dict:
    """The largest share of an effort limit that gravity alone takes along the paths of the runs."""
    arm = max(m["torque"][k]["gravity_share"] for k in ("free", "push_varied", "push_agreed"))
    per = {name: m[name]["gravity_share"] for name in CONTROLLERS}
    scenarios = [r["gravity_share"] for r in m["proposed"]["per_scenario"]]
    text = (f"Gravity alone needs at most {100 * arm:.0f} % of any joint's effort limit along the arm runs above, "
            f"{100 * max(scenarios):.0f} % along every scenario's path of the proposed controller (per scenario "
            f"{', '.join(f'{100 * v:.0f}' for v in scenarios)} %), and "
            + ", ".join(f"{100 * v:.0f} % for {name}" for name, v in per.items() if name != "proposed")
            + f" (target: at most {100 * GRAVITY_SHARE:.0f} %).")
    return {"arm_runs": arm, "proposed_scenarios": max(scenarios), "per_controller": per, "text": text}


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
    q, tau = free.extra["q"], free.extra["tau_requested"]
    active = (tau[1:] - robot.gravity(q[:-1])).abs().max(0).values  # τ − g(q) of each tick, as requested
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
                   "joint_limit_hits": int(free.extra["limit_hit"].sum()),
                   "free": _torque_use(free.extra, robot),
                   **{f"push_{name}": _torque_use(pushed.extra, robot) for name, pushed in pushes.items()}},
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
             f"{w['min_singular_value']:.3f}; gravity along its paths at most {100 * w['gravity_share']:.0f} % of an "
             f"effort limit). Push {m['push']['force_N']} N for {m['push']['duration_s']} s at "
             f"t = {m['push']['start_s']} s. Peak |τ − g(q)| per joint {q['max_abs_tau_minus_gravity_Nm']} N·m "
             f"(effort limits {q['effort_limit_Nm']}); joint-limit hits {q['joint_limit_hits']}. "
             "Same-time errors include the timing difference (the ground truth uses the mid-range phase "
             "durations); path errors are timing-free. The arm stiffness is m nᵀK_P n with m the effective "
             f"mass {m['effective_mass_kg']} kg of the force map F = m u.")
    torque_rows = [[label, u["max_torque_ratio"], u["max_torque_ratio_joint"], f"{100 * u['saturation_share']:.2f} %",
                    u["min_task_scale"], f"{100 * u['gravity_share']:.0f} % ({u['gravity_share_joint']})"]
                   for label, u in (("unpushed", q["free"]), ("pushed (demos varied)", q["push_varied"]),
                                    ("pushed (demos agreed)", q["push_agreed"]))]
    torques = markdown_table(["arm run", "max torque / effort limit before saturation", "joint", "saturated ticks",
                              "smallest task scale", "max gravity / effort limit"], torque_rows)
    return f"{tracking}\n\n{push}\n\n{mappings}\n\n{torques}\n\n{notes}"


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


# --------------------------------------------------------------------------- the comparison of sec. 4.2

#: the sleeve counts as on when it ends within this distance of the shoulder, having passed within it of the hand
COMPLETION_TOLERANCE = 0.05  # m
MOVED = 0.03                 # m from the start: the robot has started moving (reported)
TOWARDS = 0.25               # fraction of the start → hand distance covered: it moves towards the hand
SATURATION_SHARE = 0.01      # issue 15: saturating in under 1 % of the ticks is acceptable
GRAVITY_SHARE = 0.6          # gravity at most this share of any joint's effort limit along the paths
CONTROLLERS = {
    "proposed": "sensorimotor HSMM, forward messages on the hand (eq. 13), relative-time GMR, LQT",
    "gmr_only": "p(ξ | ξ^S) by GMR on the hand position, one Gaussian target for the LQT",
    "time_only": "durations and transitions only (the person is not sensed)",
}


class GMRPolicy:
    """The GMR-only baseline: the target is p(x | s) of the states' joint Gaussians, moment-matched.

    Each state k gives a world Gaussian N(μ_k, Σ_k) (its frame Gaussians through the current
    frames and their product, eq. 5-8) and a sensory one; conditioning on the hand reading s gives
    the mixture Σ_k w_k(s) N(μ_k, Σ_k) with w_k ∝ π_k N(s | μ_k^S, Σ_k^S) (the sensory and motor
    blocks are independent within a state), π_k the state's share of the training data. Its mean
    and covariance (moment matching) are the single target of the LQT, held over the horizon.
    Same interface as :class:`~torchhsmm.policy.ReplanningPolicy` for :func:`~torchhsmm.policy.rollout`.
    """

    def __init__(self, model, ys, dt: float, horizon: int, control_weight: float):
        from torchhsmm.lqt import LQTSolver, double_integrator

        self.model, self.dt, self.horizon = model, dt, horizon
        self.dtype = model.means.dtype
        system = double_integrator(model.motor_dim, dt, dtype=self.dtype)
        self.solver = LQTSolver(system.A, system.B, control_weight)
        with torch.no_grad():
            occupancy = sum(model.posterior(y).state_marginals.sum(0) for y in ys)
        self.log_prior = (occupancy / occupancy.sum()).clamp(min=1e-12).log()

    def reset(self) -> None:
        pass

    @torch.no_grad()
    def replan(self, x, v, s, A, b, validate: bool = True):
        from torchhsmm.frames import frame_gaussians_to_world
        from torchhsmm.lqt import tracking_reference
        from torchhsmm.policy import Plan

        means, covs = self.model.frame_gaussians()
        world = frame_gaussians_to_world(means, covs, A, b)
        w = torch.softmax(self.log_prior + self.model.sensory_log_emissions(s[None])[0], -1)  # (K,)
        mean = w @ world.loc
        spread = world.loc - mean
        cov = (w[:, None, None] * (world.cov + spread[:, :, None] * spread[:, None, :])).sum(0)
        H, d = self.horizon, self.model.motor_dim
        target = mean.expand(H, d)
        precision = torch.linalg.inv(cov).expand(H, d, d)
        gains = self.solver.solve(target, 0.5 * (precision + precision.mT))
        reference = tracking_reference(gains, target)[0]
        return Plan(w, w.expand(H, -1), w.argmax().expand(H), torch.zeros(H, dtype=self.dtype), target,
                    cov.expand(H, d, d), gains.K_P, gains.K_V, gains.k, reference, gains.K[0].contiguous())

    control = staticmethod(ReplanningPolicy.control)


def _segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance from points p (T, d) to the segments [a_t, b_t] (T, d): the sleeve to the forearm."""
    ab = b - a
    s = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1)).clamp(0.0, 1.0)
    return (p - (a + s[:, None] * ab)).norm(dim=-1)


def segment_states(model, ys, phase: torch.Tensor) -> dict:
    """Which states hold which part of the task, by Viterbi on the demos with their known segmentation.

    ``phase`` (N, Tmax): codes of :data:`DRESSING_PHASES` of the first N demos of ``ys`` (-1 padding; the
    approach demos "wait" until the hand has arrived). Each state is labelled by the phase of most of its
    Viterbi steps: "reach" the states mostly in the reach (a state that also holds the short rest before
    it counts when the reach dominates), "movement" the states mostly in the reach, dwell, arm or hold,
    the dressing movement from its start on (the others hold the waiting).

    Shapes: ys list of (T_n, D) -> {"reach": [...], "movement": [...]} sorted state indices.
    """
    counts = torch.zeros(model.n_states, len(DRESSING_PHASES), dtype=F64)
    with torch.no_grad():
        for n in range(phase.shape[0]):
            path = model.viterbi(ys[n]).path
            labels = phase[n, : path.shape[0]]
            valid = labels >= 0
            counts.index_put_((path[valid], labels[valid]), torch.ones(int(valid.sum()), dtype=F64),
                              accumulate=True)
    total = counts.sum(-1).clamp(min=1)
    codes = [DRESSING_PHASES.index(p) for p in ("reach", "dwell", "arm", "hold")]
    reach = torch.nonzero(counts[:, codes[0]] > 0.5 * total).flatten().tolist()
    movement = torch.nonzero(counts[:, codes].sum(-1) > 0.5 * total).flatten().tolist()
    return {"reach": reach, "movement": movement}


def _torque_use(extra, robot) -> dict:
    """Torque figures of one arm rollout (rows 1.. of ``ArmPlant.record``; row 0 precedes the first tick).

    max_torque_ratio: max |τ| / effort limit of eq. (18) as requested, before saturation;
    saturation_share: fraction of control ticks in which the torque law scaled the task part or the
    simulator clipped; gravity_share: max |g(q)| / effort limit along the path (what the pose costs).
    """
    limit = robot.effort_limit
    requested = extra["tau_requested"][1:].abs() / limit                # (N-1, 7)
    peak = int(requested.max(-1).values.argmax())
    gravity = robot.gravity(extra["q"]).abs() / limit                   # (N, 7)
    saturated = (extra["task_scale"][1:] < 1) | extra["saturated"][1:].any(-1)
    return {"max_torque_ratio": round(float(requested[peak].max()), 4),
            "max_torque_ratio_joint": robot.joint_names[int(requested[peak].argmax())],
            "max_torque_ratio_tick": peak + 1,
            "max_torque_ratio_per_joint": [round(float(r), 3) for r in requested.max(0).values],
            "max_applied_torque_ratio": round(float((extra["tau"][1:].abs() / limit).max()), 4),
            "saturation_share": round(float(saturated.to(F64).mean()), 5),
            "saturated_ticks": int(saturated.sum()), "control_ticks": int(saturated.numel()),
            "min_task_scale": round(float(extra["task_scale"][1:].min()), 4),
            "clipped_ticks_per_joint": [int(c) for c in extra["saturated"][1:].sum(0)],
            "gravity_share": round(float(gravity.max()), 4),
            "gravity_share_joint": robot.joint_names[int(gravity.max(0).values.argmax())],
            "gravity_share_per_joint": [round(float(r), 3) for r in gravity.max(0).values]}


def _scenario_metrics(out, scenario, robot, segments: dict) -> dict:
    t = out.t
    x = out.x
    hands = torch.stack([scenario.hand(float(ti)) for ti in t])
    shoulders = hands + scenario.arm_vector
    moved = torch.nonzero((x - x[0]).norm(dim=-1) > MOVED).flatten()
    t_first = float(t[moved[0]]) if len(moved) else None
    arrived = scenario.arrived()
    # timing on the state sequence: the reach starts when the controller's forward variable (GMR-only: its
    # responsibilities) puts at least half its mass on the states of the dressing movement, against when the
    # hand came to rest (mass, not the argmax: a forward variable without observations spreads over the
    # states, and its argmax can skip a state)
    current = out.filtered.argmax(-1)
    moving = out.filtered[:, segments["movement"]].sum(-1)
    in_reach = torch.nonzero(moving >= 0.5).flatten()
    t_reach = float(out.plan_t[in_reach[0]]) if len(in_reach) else None
    # the spatial measure kept beside it: a quarter of the way from the start to where the hand comes to
    # rest covered (it mixes where the target is with when the robot starts)
    progress = (x - scenario.near).norm(dim=-1) <= (1 - TOWARDS) * float((x[0] - scenario.near).norm())
    towards = torch.nonzero(progress).flatten()
    t_move = float(t[towards[0]]) if len(towards) else None
    to_hand = (x - hands).norm(dim=-1)
    near = torch.nonzero((to_hand < COMPLETION_TOLERANCE) & (t >= arrived - 1e-9)).flatten()
    final = float((x[-1] - shoulders[-1]).norm())
    slide = (100 * float(_segment_distance(x[near[0]:], hands[near[0]:], shoulders[near[0]:]).max())
             if len(near) else None)
    torque = _torque_use(out.extra, robot)
    torque["max_torque_ratio_at_s"] = round(float(t[torque.pop("max_torque_ratio_tick")]), 3)
    visited, counts = torch.unique_consecutive(current, return_counts=True)
    entered = torch.cumsum(counts, 0) - counts                          # tick each run of a state starts
    end = float(out.plan_t[-1])
    return {"completed": bool(len(near) > 0 and final < COMPLETION_TOLERANCE),
            "reached_hand": bool(len(near) > 0),
            "hand_arrived_s": round(arrived, 3),
            "reach_state_starts_s": None if t_reach is None else round(t_reach, 3),
            # never in a reach state: the delay is at least the rest of the run
            "start_delay_s": round(abs(t_reach - arrived) if t_reach is not None else end - arrived, 3),
            "start_delay_signed_s": None if t_reach is None else round(t_reach - arrived, 3),
            "never_reach_state": t_reach is None,
            "states_visited": [int(k) for k in visited],
            "state_entered_s": [round(float(out.plan_t[i]), 2) for i in entered],
            "started_moving_s": None if t_first is None else round(t_first, 3),
            "started_towards_hand_s": None if t_move is None else round(t_move, 3),
            "start_delay_distance_s": round(abs(t_move - arrived) if t_move is not None else float(t[-1]) - arrived, 3),
            "never_moved": t_move is None,
            "final_distance_to_shoulder_cm": round(100 * final, 2),
            "max_distance_sleeve_to_arm_during_slide_cm": None if slide is None else round(slide, 2),
            **torque,
            "joint_limit_hits": int(out.extra["limit_hit"].sum()),
            "moving_hand": scenario.shift is not None}


def compare_controllers(robot, q0, x0, mass, quick: bool, generator, restarts: int, bar=None) -> dict:
    """The three controllers of sec. 4.2 on the same scenarios, all on the arm through eq. (18)."""
    task = DressingTask.for_dim(3, base=tuple(x0.tolist()), **TASK)
    n_dressing, n_waiting, n_approach = (5, 2, 2) if quick else (8, 3, 3)
    data = approach_demos(synthetic_dressing(n_dressing, n_waiting, task=task, generator=generator), task,
                          n_approach, generator=generator)
    demos = data.demos
    cfg = Settings(n_states=8, max_duration=duration_bound(demos), restarts=2 if quick else restarts,
                   control_weight=CONTROL_WEIGHT, horizon=100, reg_motor=0.01, reg_sensory=0.3, init="bins")
    model, phase, notes, _ = fit_skill(demos, list(range(demos.n_demos)), cfg, generator=generator)
    ys = model.demo_observations(demos)
    segments = segment_states(model, ys, data.phase)
    policies = {
        "proposed": ReplanningPolicy(model, phase, dt=demos.dt, horizon=100, mode="sensory-constant",
                                     observe="sensory", control_weight=CONTROL_WEIGHT),
        "gmr_only": GMRPolicy(model, ys, dt=demos.dt, horizon=100, control_weight=CONTROL_WEIGHT),
        "time_only": ReplanningPolicy(model, phase, dt=demos.dt, horizon=100, mode="time-only",
                                      control_weight=CONTROL_WEIGHT),
    }
    scenarios = random_scenarios(task, 1 if quick else 5, generator=generator)  # the last one moves
    substeps = round(demos.dt / CONTROL_DT)
    per_scenario = {name: [] for name in policies}
    paths = {name: [] for name in policies}
    for scenario in scenarios:
        n_ticks = round((scenario.arrived() + (2.6 if quick else 3.2)) / demos.dt)
        # the baselines know the frames as they were before the person arrived (a robot without a
        # person tracker); the proposed controller follows the hand frame as it moves
        frozen = scenario.frames(0.0)
        for name, policy in policies.items():
            plant = ArmPlant(robot, ArmSimulator(robot, q0.clone(), dt=demos.dt / substeps), q0, K_NULL, mass=mass)
            frames = scenario.frames if name == "proposed" else (lambda t, f=frozen: f)
            out = rollout(policy, plant, n_ticks, sensory=scenario.hand, frames=frames,
                          substeps=substeps, record=ArmPlant.record)
            per_scenario[name].append(_scenario_metrics(out, scenario, robot, segments))
            paths[name].append(out.x[::substeps])
            if bar is not None:
                bar.update(1)
    summary = {}
    for name, rows in per_scenario.items():
        slides = [r["max_distance_sleeve_to_arm_during_slide_cm"] for r in rows
                  if r["max_distance_sleeve_to_arm_during_slide_cm"] is not None]
        signed = [r["start_delay_signed_s"] for r in rows if r["start_delay_signed_s"] is not None]
        summary[name] = {
            "completed": sum(r["completed"] for r in rows) / len(rows),
            # mean over scenarios (the keys), spread beside
            "start_delay_s": stats([r["start_delay_s"] for r in rows])["mean"],
            "start_delay_s_std": stats([r["start_delay_s"] for r in rows])["std"],
            "final_distance_to_shoulder_cm": stats([r["final_distance_to_shoulder_cm"] for r in rows])["mean"],
            "final_distance_to_shoulder_cm_std": stats([r["final_distance_to_shoulder_cm"] for r in rows])["std"],
            # before saturation: what eq. (18) asked for
            "max_torque_ratio": max(r["max_torque_ratio"] for r in rows),
            "max_applied_torque_ratio": max(r["max_applied_torque_ratio"] for r in rows),
            "saturation_share": round(sum(r["saturated_ticks"] for r in rows) / sum(r["control_ticks"] for r in rows), 5),
            "saturation_share_max": max(r["saturation_share"] for r in rows),
            "gravity_share": max(r["gravity_share"] for r in rows),
            "start_delay_signed_s": stats(signed)["mean"] if signed else None,
            "never_reach_state": sum(r["never_reach_state"] for r in rows),
            "start_delay_distance_s": stats([r["start_delay_distance_s"] for r in rows])["mean"],
            "max_distance_sleeve_to_arm_during_slide_cm": max(slides) if slides else None,
            "never_moved": sum(r["never_moved"] for r in rows),
            "per_scenario": rows,
        }
    claims = check_claims(summary)
    return {"summary": summary, "claims": claims.holds, "claim_check": claims, "paths": paths, "scenarios": scenarios, "demos": demos,
            "fit_notes": notes, "n_demos": {lab: demos.labels.count(lab) for lab in set(demos.labels)},
            "completion_tolerance_cm": 100 * COMPLETION_TOLERANCE, "moved_threshold_cm": 100 * MOVED,
            "towards_fraction": TOWARDS, "reach_states": segments["reach"], "movement_states": segments["movement"]}


LABELS = {"proposed": "proposed", "gmr_only": "GMR-only", "time_only": "time-only"}


def check_claims(summary: dict) -> ClaimCheck:
    """The claims of sec. 4.2 and issue 15 §2 on the comparison's numbers, each with a reason quoting them."""
    proposed = summary["proposed"]
    others = ("gmr_only", "time_only")
    each = lambda key, fmt: ", ".join(f"{LABELS[n]} {summary[n][key]:{fmt}}" for n in summary)  # noqa: E731
    c = ClaimCheck()
    c.check("only_proposed_completes", "sec. 4.2: only the proposed controller dresses in every scenario",
            proposed["completed"] == 1.0 and all(summary[n]["completed"] < 1.0 for n in others),
            f"Share of scenarios completed: {each('completed', '.2f')}.")
    late = [n for n in others if not proposed["start_delay_s"] < summary[n]["start_delay_s"]]
    c.check("proposed_synchronises_best",
            "sec. 4.2: the proposed controller starts the reach closest to when the hand comes to rest",
            not late, f"The absolute start delay on the state sequence (mean over scenarios): {each('start_delay_s', '.2f')} s"
            + (f"; {', '.join(LABELS[n] for n in late)} not later than the proposed." if late else "."))
    over = [n for n in summary if summary[n]["max_torque_ratio"] > 1.0]
    c.check("torques_within_effort_limits", "every controller asks at most the effort limits of the joints",
            not over, f"Largest torque / effort limit before saturation: {each('max_torque_ratio', '.2f')}"
            + "".join(f"; {LABELS[n]} had its task part scaled in {100 * summary[n]['saturation_share']:.1f} % of "
                      f"the ticks, with gravity alone at {100 * summary[n]['gravity_share']:.0f} % of a limit "
                      "along its path" for n in over) + ".")
    ratio, share = proposed["max_torque_ratio"], proposed["saturation_share"]
    c.check("proposed_within_effort_limits",
            "issue 15: the proposed controller within the effort limits (or saturating in under 1 % of the ticks)",
            ratio <= 1.0 or (share < SATURATION_SHARE and proposed["completed"] == 1.0),
            f"The proposed controller's largest torque / effort limit before saturation is {ratio:.2f}, its task "
            f"part scaled in {100 * share:.2f} % of the ticks (at most 1.00 or under {100 * SATURATION_SHARE:.0f} % "
            f"with every scenario completed; completed {proposed['completed']:.2f}).")
    c.compare("gravity_leaves_torque_to_spare",
              "issue 15: gravity takes at most 60 % of any joint's limit along the proposed controller's paths",
              "the largest gravity torque / effort limit along the proposed controller's paths", proposed["gravity_share"],
              "<=", "the target", GRAVITY_SHARE)
    return c


def _comparison_table(c: dict) -> str:
    rows = []
    for name, s in c["summary"].items():
        slide = s["max_distance_sleeve_to_arm_during_slide_cm"]
        rows.append([name, f"{s['completed']:.2f}", f"{s['start_delay_s']:.2f} ± {s['start_delay_s_std']:.2f}",
                     "–" if s["start_delay_signed_s"] is None else f"{s['start_delay_signed_s']:+.2f}",
                     s["never_reach_state"], f"{s['start_delay_distance_s']:.2f}",
                     f"{s['final_distance_to_shoulder_cm']:.1f} ± {s['final_distance_to_shoulder_cm_std']:.1f}",
                     "–" if slide is None else f"{slide:.1f}", f"{s['max_torque_ratio']:.3f}",
                     f"{100 * s['saturation_share']:.2f} %", f"{100 * s['gravity_share']:.0f} %"])
    table = markdown_table(["controller", "completed (fraction)", "start delay, absolute [s]", "signed [s]",
                            "reach never started", "absolute delay by distance [s]", "final distance to shoulder [cm]",
                            "max sleeve-arm distance in slide [cm]", "max torque / effort limit before saturation",
                            "saturated ticks", "gravity / effort limit"], rows)
    check = c["claim_check"]
    claims = markdown_table(["claim", "", "holds", "why"],
                            [[k, check.names[k], v, check.reasons[k]] for k, v in check.holds.items()])
    return (f"{table}\n\nCompleted: the sleeve ends within {c['completion_tolerance_cm']:.0f} cm of the shoulder "
            f"after passing within {c['completion_tolerance_cm']:.0f} cm of the hand. Start delay: |time the "
            f"controller's forward variable (GMR-only: its responsibilities) first puts half its mass on the states of "
            f"the dressing movement {c['movement_states']} (reach states {c['reach_states']} and those after them) − "
            "time the hand came to rest| (signed: mean of reach start − rest, over the scenarios that reach); a run "
            "that never gets there counts the rest of the run. "
            f"By distance: the same with the time the end-effector has covered {c['towards_fraction']:.0%} of the way "
            "from its start to the hand (spatial tracking, not timing). The baselines see the frames frozen at their "
            "pose before the person arrives. Torque before saturation: eq. (18) as requested; saturated ticks: "
            "control ticks in which the task part was scaled to fit the effort limits; gravity: max |g(q)| / limit "
            "along the path. "
            f"Demos: {c['n_demos']}. The last scenario moves the hand during the dressing.\n\n{claims}")


def _figure_comparison(c: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = c["scenarios"]
    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.5 * len(scenarios), 4.2), squeeze=False)
    colors = {"proposed": "tab:orange", "gmr_only": "tab:blue", "time_only": "tab:green"}
    for i, (ax, sc) in enumerate(zip(axes[0], scenarios)):
        for name, xs in c["paths"].items():
            x = xs[i]
            ax.plot(x[:, 0], x[:, 2], color=colors[name], lw=1.5, label=name)
        end = sc.hand(1e6)
        ax.plot(float(sc.near[0]), float(sc.near[2]), "o", color="tab:red", label="hand")
        ax.plot(float(end[0] + sc.arm_vector[0]), float(end[2] + sc.arm_vector[2]), "s", color="tab:red",
                label="shoulder")
        ax.set(xlabel="x (forward) [m]", ylabel="z (up) [m]", aspect="equal",
               title=f"hand arrives at {sc.arrived():.2f} s" + (", then moves" if sc.shift is not None else ""))
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Baxter: proposed vs GMR-only vs time-only (side view)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
