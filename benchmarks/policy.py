"""Benchmark: one replanning tick of the receding-horizon policy and one controller tick (paper sec. 3).

Workload (issue 3 §7): a SensorimotorHSMM (K = 8, Dmax = 300, P = 2 frames in 3-D plus the 3-D
hand position) fitted on ``synthetic_dressing(dim=3)`` demos with a fixed seed, a relative-time
PhaseModel, and a ReplanningPolicy with horizon 100 in "sensory-constant" mode. A point mass is
driven through a dressing situation; every replanning tick (filter step + 100-step prediction +
φ + GMR + product of the 2 frames + LQT over 100 steps) is timed on its own.

Peers in the same run: the same tick with the pure-torch kernels (``kernels.set_backend("torch")``:
the blocked renewal prediction instead of the compiled exact recursion, the blocked torch Riccati
instead of the compiled one), the same tick with only the Riccati sweep in torch (the blocked
recursion: the tick as it was before the compiled sweep, issue 17 §2) and with the plain one-step
torch recursion (``LQTSolver(block_size=1)``), with the naive step-by-step prediction
(``Filter._predict_stepwise`` in pure torch: one filter step per horizon step), the LQT solve alone
(compiled against both torch recursions, on the last plan's targets), and the controller tick
against ``lqt.feedback_control``. The first 10 ticks of each measurement are dropped (warm-up); the
policy's caches (frame targets, prediction constants) are filled during the run, as in a rollout.

Where the time goes (one more run with a clock around each part; medians per part, the rest is
the tick's median minus their sum): the filter step (eq. 9-11, 14: ξ's emission and the compiled
step), the prediction (eq. 13, compiled), the φ schedule, the targets (GMR at φ and the product of
frames: cached per frame pair, so per tick two gathers and one affine map), the LQT solve (eq. 15-17,
compiled sweep plus its torch set-up), the eq. 16 reference of the first step, and the rest (Python
of replan: dtype casts, the NaN check of the reading, ξ = A⁻¹(x − b), argmaxes, the Plan). Measured
on a 2-core machine shared with other jobs, 2026-12-17, before the sweep was compiled (median tick
1.49 ms): LQT 740 µs, prediction 163, filter step 127, φ 102, reference 89, rest ≈ 270; after
(same machine, load ≈ 3 from other jobs; median tick 0.58-0.69 ms against 1.54-1.68 ms for the
tick before, run just before it): LQT ≈ 115 µs (the compiled sweep ≈ 40 µs, the rest its torch
set-up and the gains' split), prediction ≈ 100, filter step ≈ 95, φ ≈ 80, reference ≈ 70,
targets ≈ 50, rest ≈ 100.

Batch of situations (issue 17 §1): ``replan_batch16_ms`` is the median of one batched tick for
16 situations at once (the same model; the 9 demos' starts, frames and readings, cycled, each
start moved by a few mm so that no two are equal), 16 batched point masses following the plans;
its peer in the same run, ``replan_16_singles_ms``, is the median over ticks of the sum of 16
single ticks, one policy per situation (what a loop over the situations costs). Measured on the
2-core machine shared with other jobs (load ≈ 3.5), 2026-12-17: batched 3.1 ms for all 16 against
26.8 ms for the 16 single ticks in a loop (the single tick alone: 0.73 ms median; interleaving 16
policies costs each about 1.7 ms, not measured further) — per tick of the batch: 16 compiled
predictions ≈ 1.1 ms, one compiled Riccati sweep over 16 plans ≈ 0.85 ms, the rest (filter step,
frame targets, φ, reference) ≈ 1 ms.

Prints a markdown table and writes ``benchmarks/results/policy.json`` (times in ms / µs as named).
Run: ``python benchmarks/policy.py [--ticks N]``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time
import warnings
from pathlib import Path

import torch
from _report import report  # benchmarks/ is on sys.path when a script runs

from experiments.tasks.dressing import synthetic_dressing
from torchhsmm import kernels
from torchhsmm.lqt import LQTSolver, feedback_control
from torchhsmm.phase import fit_phase
from torchhsmm.policy import PointMass, ReplanningPolicy
from torchhsmm.sensorimotor import SensorimotorHSMM

K, DMAX, HORIZON = 8, 300, 100


def fitted_model(seed=0):
    data = synthetic_dressing(6, 3, dim=3, generator=torch.Generator().manual_seed(seed))
    model = SensorimotorHSMM(K, data.demos.n_frames, 3, 3, DMAX)
    ys = model.demo_observations(data.demos)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a duration reaching beyond Dmax only truncates its table
        model.fit(ys, reg=model.regularisation(0.01, 0.02), n_restarts=5, max_iter=50,
                  generator=torch.Generator().manual_seed(seed), verbose=False)
    return data, model, fit_phase(model, ys)


def percentile(values, q):
    values = sorted(values)
    return values[max(0, int(math.ceil(q * len(values))) - 1)]


def replan_times(policy, demo, n_ticks, validate):
    """Seconds per replan call while a point mass follows the plans (5 control ticks per plan)."""
    policy.reset()
    plant = PointMass(demo.x[0], dt=policy.dt / 5)
    s = demo.s[0]
    times, plan = [], None
    for _ in range(n_ticks):
        t0 = time.perf_counter()
        plan = policy.replan(plant.position, plant.velocity, s, demo.A, demo.b, validate=validate)
        times.append(time.perf_counter() - t0)
        for _ in range(5):
            plant.step(policy.control(plan, plant.position, plant.velocity))
    return times[10:], plan  # the first ticks warm up caches


class _TorchSolver:
    """An LQTSolver whose solve runs on the torch kernels (the rest of the tick stays compiled)."""

    def __init__(self, solver):
        self.solver = solver

    def solve(self, *args, **kwargs):
        with kernels.use_backend("torch"):
            return self.solver.solve(*args, **kwargs)


def breakdown(policy, demo, n_ticks):
    """Median µs of each part of the replanning tick (a clock around each; see the module docstring)."""
    import torchhsmm.policy as module

    parts = {name: [] for name in ("filter step", "prediction", "φ schedule", "targets", "LQT solve",
                                   "eq. 16 reference", "plan")}

    def clocked(fn, name):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            parts[name].append(time.perf_counter() - t0)
            return out
        return wrapper

    saved = module.phase_schedule_numpy, module._first_reference
    policy.filter._step = clocked(policy.filter._step, "filter step")
    policy.filter._predict = clocked(policy.filter._predict, "prediction")
    policy.solver.solve = clocked(policy.solver.solve, "LQT solve")
    policy.plan_from = clocked(policy.plan_from, "plan")
    module.phase_schedule_numpy = clocked(module.phase_schedule_numpy, "φ schedule")
    module._first_reference = clocked(module._first_reference, "eq. 16 reference")
    try:
        ticks, _ = replan_times(policy, demo, n_ticks, validate=False)
    finally:
        module.phase_schedule_numpy, module._first_reference = saved
        for obj, name in ((policy.filter, "_step"), (policy.filter, "_predict"), (policy.solver, "solve"),
                          (policy, "plan_from")):
            obj.__dict__.pop(name, None)
    med = {name: statistics.median(v[10:]) * 1e6 for name, v in parts.items() if name != "targets"}
    med["targets"] = med.pop("plan") - med["LQT solve"] - med["eq. 16 reference"]
    med["rest"] = statistics.median(ticks) * 1e6 - sum(med.values())
    return med


def situations(data, n=16):
    """n situations from the demos (cycled): starts (n, d) moved by a few mm, readings (n, ds), frames."""
    demos = [data.demos.demo(i % data.demos.n_demos) for i in range(n)]
    shift = 0.003 * torch.arange(n, dtype=demos[0].x.dtype).unsqueeze(-1) / n
    return (torch.stack([d.x[0] for d in demos]) + shift, torch.stack([d.s[0] for d in demos]),
            torch.stack([d.A for d in demos]), torch.stack([d.b for d in demos]))


def batch_times(policy, starts, s, A, b, n_ticks):
    """Seconds per batched replan call for len(starts) situations at once (5 control ticks per plan)."""
    policy.reset()
    plant = PointMass(starts, dt=policy.dt / 5)
    times = []
    for _ in range(n_ticks):
        t0 = time.perf_counter()
        plan = policy.replan(plant.position, plant.velocity, s, A, b, validate=False)
        times.append(time.perf_counter() - t0)
        for _ in range(5):
            plant.step(policy.control(plan, plant.position, plant.velocity))
    return times[10:]


def singles_times(policies, starts, s, A, b, n_ticks):
    """Seconds per tick for len(starts) single policies, one per situation, one after the other."""
    plants = [PointMass(x, dt=p.dt / 5) for p, x in zip(policies, starts)]
    for p in policies:
        p.reset()
    times = []
    for _ in range(n_ticks):
        total = 0.0
        for i, (p, plant) in enumerate(zip(policies, plants)):
            t0 = time.perf_counter()
            plan = p.replan(plant.position, plant.velocity, s[i], A[i], b[i], validate=False)
            total += time.perf_counter() - t0
            for _ in range(5):
                plant.step(p.control(plan, plant.position, plant.velocity))
        times.append(total)
    return times[10:]


def per_call(fn, n):
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=300, help="replanning ticks per measurement")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "policy.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    data, model, phase = fitted_model()
    demo = data.demos.demo(0)  # a dressing situation: the hand is within reach
    policy = ReplanningPolicy(model, phase, dt=data.demos.dt, horizon=HORIZON, mode="sensory-constant")

    backend = kernels.get_backend()  # builds the compiled kernels before any clock starts
    fast, plan = replan_times(policy, demo, args.ticks, validate=False)
    with kernels.use_backend("torch"):
        torch_kernels, _ = replan_times(policy, demo, args.ticks, validate=False)
    checked, _ = replan_times(policy, demo, args.ticks, validate=True)

    solver = policy.solver
    policy.solver = _TorchSolver(solver)  # the blocked torch recursion: the tick's Riccati before the compiled sweep
    torch_riccati, _ = replan_times(policy, demo, args.ticks, validate=False)
    one_step = LQTSolver(solver.A, solver.B, solver.R, block_size=1)
    policy.solver = _TorchSolver(one_step)
    one_step_lqt, _ = replan_times(policy, demo, args.ticks, validate=False)
    policy.solver = solver
    parts = breakdown(policy, demo, args.ticks)

    # the LQT solve alone on the last plan's targets and precisions
    with torch.inference_mode():
        precision = policy._frame_targets(demo.A.to(policy.dtype), demo.b.to(policy.dtype))[3].index_select(0, plan.states)
        target = plan.target
        lqt_times = {}
        for name, choice, which in (("compiled", backend, solver), ("torch", "torch", solver),
                                    ("torch_one_step", "torch", one_step)):
            with kernels.use_backend(choice):
                lqt_times[name] = per_call(lambda: which.solve(target, precision, validate=False), 500)[50:]
        with kernels.use_backend("torch"):
            reference = solver.solve(target, precision, validate=False)
        compiled = solver.solve(target, precision, validate=False)
        lqt_gap = max(float((compiled.K - reference.K).abs().max() / reference.K.abs().max()),
                      float((compiled.k - reference.k).abs().max() / reference.k.abs().max()))

    # the naive prediction: one filter step per horizon step, in place of the one replan calls
    filt = policy.filter
    if hasattr(filt, "_predict"):
        filt._predict = lambda log_factor, horizon: filt._predict_stepwise((log_factor - log_factor.max()).exp(),
                                                                           horizon)
    else:  # library versions before the blocked prediction: replan calls predict
        def naive(horizon, mode="sensory-constant", y=None):
            le = filt.log_emission(filt.last_y[[filt.dims.index(d) for d in filt.predict_dims]], filt.predict_dims)
            return filt._predict_stepwise((le - le.max()).exp(), horizon)
        filt.predict = naive
    with kernels.use_backend("torch"):  # the naive prediction in plain torch, as before the compiled kernels
        stepwise_predict, _ = replan_times(policy, demo, args.ticks, validate=False)
    filt.__dict__.pop("_predict", None)
    filt.__dict__.pop("predict", None)

    # 16 situations in one batched tick against 16 single ticks (issue 17 §1)
    starts, s16, A16, b16 = situations(data, 16)
    batched_policy = ReplanningPolicy(model, phase, dt=data.demos.dt, horizon=HORIZON, mode="sensory-constant")
    batch16 = batch_times(batched_policy, starts, s16, A16, b16, args.ticks)
    single_policies = [ReplanningPolicy(model, phase, dt=data.demos.dt, horizon=HORIZON, mode="sensory-constant")
                       for _ in range(16)]
    singles16 = singles_times(single_policies, starts, s16, A16, b16, args.ticks)

    x, v = demo.x[0] + 0.01, torch.zeros(3, dtype=demo.x.dtype)
    control = per_call(lambda: policy.control(plan, x, v), 5000)[100:]
    state = torch.cat([x, v])
    peer_control = per_call(lambda: feedback_control(plan.K_P[0], plan.K_V[0], plan.reference, state), 5000)[100:]

    ms = 1e3
    out = {
        "n_states": model.n_states,
        "max_duration": model.max_duration,
        "horizon": HORIZON,
        "n_frames": model.n_frames,
        "motor_dim": model.motor_dim,
        "ticks": len(fast),
        "replan_median_ms": statistics.median(fast) * ms,
        "replan_p99_ms": percentile(fast, 0.99) * ms,
        "kernels": backend,
        "replan_torch_kernels_median_ms": statistics.median(torch_kernels) * ms,
        "replan_validated_median_ms": statistics.median(checked) * ms,
        "replan_validated_p99_ms": percentile(checked, 0.99) * ms,
        "replan_torch_riccati_median_ms": statistics.median(torch_riccati) * ms,
        "replan_torch_riccati_p99_ms": percentile(torch_riccati, 0.99) * ms,
        "replan_one_step_lqt_median_ms": statistics.median(one_step_lqt) * ms,
        "lqt_solve_us": statistics.median(lqt_times["compiled"]) * 1e6,
        "lqt_solve_torch_us": statistics.median(lqt_times["torch"]) * 1e6,
        "lqt_solve_torch_one_step_us": statistics.median(lqt_times["torch_one_step"]) * 1e6,
        "lqt_compiled_vs_torch_max_rel_difference": lqt_gap,
        "breakdown_us": parts,
        "load_average": os.getloadavg()[0],
        "replan_stepwise_predict_median_ms": statistics.median(stepwise_predict) * ms,
        "control_tick_us": statistics.median(control) * 1e6,
        "feedback_control_us": statistics.median(peer_control) * 1e6,
        "replan_batch16_ms": statistics.median(batch16) * ms,
        "replan_batch16_p99_ms": percentile(batch16, 0.99) * ms,
        "replan_16_singles_ms": statistics.median(singles16) * ms,
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
    out["ratio_torch_kernels"] = out["replan_torch_kernels_median_ms"] / out["replan_median_ms"]
    out["ratio_torch_riccati"] = out["replan_torch_riccati_median_ms"] / out["replan_median_ms"]
    out["ratio_one_step_lqt"] = out["replan_one_step_lqt_median_ms"] / out["replan_median_ms"]
    out["ratio_stepwise_predict"] = out["replan_stepwise_predict_median_ms"] / out["replan_median_ms"]
    out["ratio_validated"] = out["replan_validated_median_ms"] / out["replan_median_ms"]
    out["ratio_feedback_control"] = out["feedback_control_us"] / out["control_tick_us"]
    out["ratio_16_singles"] = out["replan_16_singles_ms"] / out["replan_batch16_ms"]
    rows = [
        (f"replanning tick (K={K}, Dmax={DMAX}, H={HORIZON}, P=2, 3-D), median", f"{out['replan_median_ms']:.3f} ms",
         "target ≤ 1 ms"),
        ("replanning tick, p99", f"{out['replan_p99_ms']:.3f} ms", "target ≤ 2 ms"),
        ("peer: tick with the torch Riccati sweep (blocked, as before), median",
         f"{out['replan_torch_riccati_median_ms']:.3f} ms",
         f"{out['ratio_torch_riccati']:.2f}× the tick; p99 {out['replan_torch_riccati_p99_ms']:.3f} ms"),
        ("peer: tick with the pure-torch kernels, median", f"{out['replan_torch_kernels_median_ms']:.3f} ms",
         f"{out['ratio_torch_kernels']:.2f}× the tick"),
        ("replanning tick for a batch of 16 situations (one batched tick), median",
         f"{out['replan_batch16_ms']:.3f} ms", f"target ≤ 4 ms for all 16; p99 {out['replan_batch16_p99_ms']:.3f} ms"),
        ("peer: 16 single ticks (one policy per situation), median of their sum",
         f"{out['replan_16_singles_ms']:.3f} ms",
         f"{out['ratio_16_singles']:.2f}× the batched tick; 16 × the single tick's median: "
         f"{16 * out['replan_median_ms']:.3f} ms"),
        ("replanning tick with input validation, median", f"{out['replan_validated_median_ms']:.3f} ms",
         f"{out['ratio_validated']:.2f}× the unvalidated tick"),
        ("peer: tick with the torch one-step Riccati (block_size=1), median",
         f"{out['replan_one_step_lqt_median_ms']:.3f} ms",
         f"{out['ratio_one_step_lqt']:.2f}× the tick"),
        ("peer: tick with step-by-step prediction, median", f"{out['replan_stepwise_predict_median_ms']:.3f} ms",
         f"{out['ratio_stepwise_predict']:.2f}× the tick"),
        ("LQT solve alone (compiled sweep), median", f"{out['lqt_solve_us']:.0f} µs",
         f"torch blocked {out['lqt_solve_torch_us']:.0f} µs, torch one-step {out['lqt_solve_torch_one_step_us']:.0f} µs; "
         f"gains differ by {lqt_gap:.1e} of the largest"),
        *((f"  tick part: {name}, median", f"{value:.0f} µs", f"{value / (out['replan_median_ms'] * 1e3):.0%} of the tick")
          for name, value in parts.items()),
        ("controller tick (ReplanningPolicy.control), median", f"{out['control_tick_us']:.1f} µs", "target ≤ 50 µs"),
        ("peer: lqt.feedback_control, median", f"{out['feedback_control_us']:.1f} µs",
         f"{out['ratio_feedback_control']:.2f}× the controller tick"),
    ]
    report(rows, out, args.out)
    return out


if __name__ == "__main__":
    main()
