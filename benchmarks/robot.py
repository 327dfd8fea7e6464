"""Benchmark of the Baxter model against Pinocchio in the same run.

Single configuration (one thread): one controller tick of eq. (18), i.e. end-effector
Jacobian + gravity + torque law (``Baxter.torque``), median over many calls; the parts
alone; Pinocchio doing the same tick (Jacobian, gravity, the projector in numpy) as the anchor.
Batch of 1000 configurations: gravity and mass matrix in one batched call against
Pinocchio looping over the same configurations.

Targets (issue 4): tick <= 0.3 ms (the 500 Hz budget is 2 ms); batched gravity for 1000
configurations within 10x Pinocchio's loop.  Prints a markdown table and writes
``benchmarks/results/robot.json``.

    python benchmarks/robot.py [--repeats 2000] [--batch 1000]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import torch
from _report import report  # benchmarks/ is on sys.path when a script runs

from robots.baxter import Baxter
from robots.sim import ArmSimulator

RESULTS = Path(__file__).resolve().parent / "results"
TICK_TARGET_MS = 0.3
GRAVITY_RATIO_TARGET = 10.0


def median_ms(fn, repeats: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def reduced_pinocchio_model(robot: Baxter):
    full = pin.buildModelFromUrdf(str(robot.urdf_path))
    locked = [full.getJointId(n) for n in full.names[1:] if n not in robot.joint_names]
    model = pin.buildReducedModel(full, locked, pin.neutral(full))
    return model, model.createData(), model.getFrameId(robot.ee_link)


def main(args) -> dict:
    torch.set_num_threads(1)
    robot = Baxter("right")
    model, data, frame = reduced_pinocchio_model(robot)
    gen = torch.Generator().manual_seed(0)
    span = robot.upper - robot.lower
    q = robot.lower + span * torch.rand(7, generator=gen, dtype=torch.float64)
    qd = 0.3 * torch.randn(7, generator=gen, dtype=torch.float64)
    u = 10.0 * torch.randn(3, generator=gen, dtype=torch.float64)
    q_rest = robot.lower + 0.5 * span
    k_null = 10.0

    # --- single configuration: one tick of eq. (18)
    tick = median_ms(lambda: robot.torque(q, qd, u, q_rest, k_null), args.repeats)
    gravity_one = median_ms(lambda: robot.gravity(q), args.repeats)
    ee_state = median_ms(lambda: robot.ee_state(q, qd), args.repeats)
    jacobian_pk = median_ms(lambda: robot.jacobian(q), args.repeats // 4)
    dynamics_one = median_ms(lambda: robot.dynamics(q, qd), args.repeats // 4)
    sim = ArmSimulator(robot, q)
    tau_hold = robot.gravity(q)
    sim_tick = median_ms(lambda: sim.step(tau_hold), args.repeats // 10)

    qn, un, restn = q.numpy(), u.numpy(), q_rest.numpy()

    def pinocchio_tick():
        jac = pin.computeFrameJacobian(model, data, qn, frame, pin.LOCAL_WORLD_ALIGNED)[:3]
        gravity = pin.computeGeneralizedGravity(model, data, qn)
        posture = k_null * (restn - qn)
        null = posture - jac.T @ np.linalg.solve(jac @ jac.T, jac @ posture)
        return jac.T @ un + gravity + null

    torch.testing.assert_close(torch.from_numpy(pinocchio_tick()),
                               robot.torque(q, qd, u, q_rest, k_null), rtol=0, atol=1e-9)
    pin_tick = median_ms(pinocchio_tick, args.repeats)

    # --- batch: gravity and mass matrix
    batch = robot.lower + span * torch.rand(args.batch, 7, generator=gen, dtype=torch.float64)
    batch_np = batch.numpy()
    reps = max(5, args.repeats // 100)
    gravity_batch = median_ms(lambda: robot.gravity(batch), reps, warmup=3)
    mass_batch = median_ms(lambda: robot.mass_matrix(batch), reps, warmup=3)

    def pin_gravity_loop():
        return [pin.computeGeneralizedGravity(model, data, qi) for qi in batch_np]

    def pin_mass_loop():
        return [pin.crba(model, data, qi) for qi in batch_np]

    pin_gravity = median_ms(pin_gravity_loop, reps, warmup=2)
    pin_mass = median_ms(pin_mass_loop, reps, warmup=2)
    torch.testing.assert_close(robot.gravity(batch), torch.from_numpy(np.array(pin_gravity_loop())),
                               rtol=0, atol=1e-9)

    results = {
        "tick_ms": tick,
        "pinocchio_tick_ms": pin_tick,
        "gravity_ms": gravity_one,
        "ee_state_ms": ee_state,
        "jacobian_pytorch_kinematics_ms": jacobian_pk,
        "dynamics_ms": dynamics_one,
        "sim_tick_ms": sim_tick,
        "sim_substeps": sim.substeps,
        "gravity_batch_%d_ms" % args.batch: gravity_batch,
        "mass_matrix_batch_%d_ms" % args.batch: mass_batch,
        "pinocchio_gravity_%d_ms" % args.batch: pin_gravity,
        "pinocchio_mass_matrix_%d_ms" % args.batch: pin_mass,
        "tick_target_ms": TICK_TARGET_MS,
        "tick_ok": tick <= TICK_TARGET_MS,
        "gravity_batch_ratio": gravity_batch / pin_gravity,
        "gravity_batch_ratio_target": GRAVITY_RATIO_TARGET,
        "gravity_batch_ok": gravity_batch <= GRAVITY_RATIO_TARGET * pin_gravity,
        "batch": args.batch,
        "repeats": args.repeats,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "pinocchio": pin.__version__,
        "python": platform.python_version(),
    }

    rows = [
        ("tick: J + g + torque law (eq. 18), 1 config", tick, pin_tick, f"<= {TICK_TARGET_MS} ms",
         results["tick_ok"]),
        ("gravity, 1 config", gravity_one, None, "", None),
        ("end-effector x, xd (own chain), 1 config", ee_state, None, "", None),
        ("Jacobian via pytorch-kinematics, 1 config", jacobian_pk, None, "", None),
        ("M, C q̇, g, J_v, 1 config", dynamics_one, None, "", None),
        (f"simulator tick ({sim.substeps} substeps), 1 arm", sim_tick, None,
         "(real time: 2 ms)", None),
        (f"gravity, batch of {args.batch}", gravity_batch, pin_gravity,
         f"<= {GRAVITY_RATIO_TARGET:g}x pinocchio", results["gravity_batch_ok"]),
        (f"mass matrix, batch of {args.batch}", mass_batch, pin_mass, "", None),
    ]
    table = []
    for name, ours, anchor, target, ok in rows:
        anchor_s = f"{anchor:.4f}" if anchor is not None else "–"
        ratio_s = f"{ours / anchor:.1f}x" if anchor is not None else "–"
        ok_s = "" if ok is None else ("yes" if ok else "NO")
        table.append((name, f"{ours:.4f}", anchor_s, ratio_s, target, ok_s))
    report(table, results, RESULTS / "robot.json",
           header=("quantity", "torch (ms)", "pinocchio (ms)", "ratio", "target", "ok"))
    return results


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000, help="calls per single-config median")
    parser.add_argument("--batch", type=int, default=1000, help="configurations in the batch")
    return parser.parse_args(argv)


if __name__ == "__main__":
    main(parse_args())
