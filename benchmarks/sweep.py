"""Benchmark: the sweep runner's backends on the same 8 cells of the structure sweep (issues 10 §5, 17 §3).

Workload: the first 8 cells of ``experiments.structure`` (5 demos, sensory σ 0.025..0.2 m, 20
random initialisations each, one batched ``HSMM.fit`` per cell), each backend into a fresh cache:
``serial`` (one process, one torch thread), ``process`` (2 workers: the driver and one forked
(or, where unsafe, spawned) process, one torch thread each), ``ray`` (2 local workers, when Ray is installed) and, as the peer
of today's figure, ``pool``: the process backend as it was before issue 17 (2 spawned workers,
every cell submitted at once, the driver waiting, workers torn down normally).

Each run is a fresh Python process (so no backend inherits another's warmed-up interpreter: the
first cell of a process pays torch's lazy imports), timed from before ``run_sweep`` to its return;
start-up (spawning the pool, ``ray.init``) is inside the timed run: it is what a user waits for.
``--repeats`` rounds run serial, process and pool back to back (the order rotating), so that
the machine's load, shared with other jobs, touches all three alike; the speed-ups are the
medians of the per-round ratios (``speedup_process_vs_pool``: the new backend against the old in
the same rounds), and the load average before and after is recorded.
``resume_overhead_s`` is the wall time of rerunning a finished serial sweep (every cell read
back from disk).

Where the process backend's time goes (``lost_s``: workers × wall minus the seconds spent
inside cells) is split with separate measurements: ``worker_start_s`` (start a worker as the
process backend does, fork here, until it answers; ``worker_start_s_spawn``: a spawned one,
importing torch and the cell's module), ``first_cell_extra_s`` (the first cell of a fresh process
minus the same cell again: torch's lazy imports and first-call costs), ``teardown_s`` (closing a
pool of one worker, now and as before), ``pickle_s`` (a cell's settings there and its result
back); and from each run's record of which process finished which cell when
(``SweepStats.cell_pid``, ``cell_finished_s``): ``startup_idle_s_*`` (each worker's time before
its first cell, summed) and ``tail_idle_s_*`` (each worker's time after its last, summed).

Prints a markdown table and writes ``benchmarks/results/sweep.json``.
Run: ``python benchmarks/sweep.py [--inits N] [--repeats R]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import multiprocessing as mp
import os
import pickle
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import torch
from _report import report  # benchmarks/ is on sys.path when a script runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import _sweep, structure  # noqa: E402
from experiments._sweep import run_sweep  # noqa: E402

MODULE, NAME = structure.structure_cell.__module__, structure.structure_cell.__qualname__
BACKENDS = {"serial": 1, "process": 2, "pool": 2, "ray": 2}


def _cells(n_inits: int):
    return structure.sweep_cells(dict(structure.FULL, n_inits=n_inits), seed=0)[:8]


def _pool_before_issue_17(cells, cache: Path, start: float):
    """Today's peer: the process backend as it was (2 spawned workers, all cells submitted, driver idle)."""
    cache.mkdir(parents=True, exist_ok=True)
    seconds, finished, pids = [], [], []
    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn"), initializer=_sweep._one_thread) as pool:
        futures = {pool.submit(_sweep._call, MODULE, NAME, c): i for i, c in enumerate(cells)}
        for fut in as_completed(futures):
            result, sec, pid = fut.result()
            _sweep._write_atomic(cache / f"{futures[fut]}.json", {"settings": cells[futures[fut]], "result": result})
            seconds.append(sec)
            finished.append(time.perf_counter() - start)
            pids.append(pid)
    return {"cell_seconds": seconds, "cell_finished_s": finished, "cell_pid": pids}


def _idle(run: dict, workers: int) -> dict:
    """Idle time of a run's workers: before each one's first cell (start-up) and after its last (tail).

    A worker that computed no cell idles the whole run (counted as start-up)."""
    wall, by_pid = run["wall_s"], {}
    for sec, end, pid in zip(run["cell_seconds"], run["cell_finished_s"], run["cell_pid"]):
        by_pid.setdefault(pid, []).append((end - sec, end))
    start = sum(min(a for a, _ in v) for v in by_pid.values()) + (workers - len(by_pid)) * wall
    tail = sum(wall - max(b for _, b in v) for v in by_pid.values())
    return {"startup_idle_s": start, "tail_idle_s": tail}


def _one(backend: str, n_inits: int, cache: Path) -> dict:
    """One timed run in this (fresh) process."""
    torch.set_num_threads(1)
    cells = _cells(n_inits)
    start = time.perf_counter()
    if backend == "pool":
        out = _pool_before_issue_17(cells, cache, start)
    else:
        _, stats = run_sweep(structure.structure_cell, cells, cache, backend=backend, workers=BACKENDS[backend],
                             verbose=False, cost=structure.cell_cost)  # as the experiment runs it
        out = {k: stats[k] for k in ("cell_seconds", "cell_finished_s", "cell_pid")}
    return {"wall_s": time.perf_counter() - start, **out}


def _first_cell_extra(n_inits: int) -> dict:
    """In this (fresh) process: the first cell, then the same cell again."""
    torch.set_num_threads(1)
    cell = _cells(n_inits)[0]
    first = _sweep._call(MODULE, NAME, cell)[1]
    again = _sweep._call(MODULE, NAME, cell)[1]
    return {"first_s": first, "again_s": again}


def _subprocess(*args) -> dict:
    run = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, check=False)
    if run.returncode != 0:
        raise RuntimeError(f"benchmark subprocess {args} failed:\n{run.stderr[-3000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def _pool_start_and_teardown(initializer, method: str) -> dict:
    pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context(method), initializer=initializer)
    start = time.perf_counter()
    pool.submit(_sweep._ready, MODULE).result()
    started = time.perf_counter()
    pool.shutdown(wait=True)
    return {"start_s": started - start, "teardown_s": time.perf_counter() - started}


def _pickle_s(cell: dict, result: dict, n: int = 20) -> float:
    start = time.perf_counter()
    for _ in range(n):
        pickle.loads(pickle.dumps((MODULE, NAME, cell)))
        pickle.loads(pickle.dumps((result, 1.0)))
    return (time.perf_counter() - start) / n


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--inits", type=int, default=structure.FULL["n_inits"], help="initialisations per cell")
    p.add_argument("--repeats", type=int, default=3, help="rounds of serial, process and pool")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "sweep.json"))
    p.add_argument("--one", choices=sorted(BACKENDS) + ["first_cell"], help=argparse.SUPPRESS)  # a child run
    p.add_argument("--cache", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1; got {args.repeats}")
    if args.one == "first_cell":
        print(json.dumps(_first_cell_extra(args.inits)))
        return
    if args.one:
        print(json.dumps(_one(args.one, args.inits, Path(args.cache))))
        return

    torch.set_num_threads(1)
    cells = _cells(args.inits)
    out = {"n_cells": len(cells), "n_inits": args.inits, "cpu_count": os.cpu_count(), "platform": platform.platform(),
           "torch": torch.__version__, "repeats": args.repeats, "loadavg_before": list(os.getloadavg())}
    order = ["serial", "process", "pool"]
    runs = {b: [] for b in order}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for backend in order[r % 3:] + order[:r % 3]:
                runs[backend].append(_subprocess("--one", backend, "--inits", str(args.inits),
                                                 "--cache", str(Path(tmp) / f"{backend}{r}")))
        has_ray = importlib.util.find_spec("ray") is not None
        if has_ray:
            runs["ray"] = [_subprocess("--one", "ray", "--inits", str(args.inits), "--cache", str(Path(tmp) / "ray"))]
        start = time.perf_counter()
        _, stats = run_sweep(structure.structure_cell, cells, Path(tmp) / "serial0", backend="serial", verbose=False)
        out["resume_overhead_s"] = time.perf_counter() - start
        assert stats["computed"] == 0
        result = json.loads(next((Path(tmp) / "serial0").glob("*.json")).read_text())["result"]
    out["loadavg_after"] = list(os.getloadavg())

    rows = []
    if not has_ray:
        out["cells_per_s_ray"] = None
        rows.append(["cells/s, ray", "–", "Ray is not installed"])
    for backend, rs in runs.items():
        walls = [x["wall_s"] for x in rs]
        wall = statistics.median(walls)
        cell_s = [s for x in rs for s in x["cell_seconds"]]
        out[f"cells_per_s_{backend}"] = len(cells) / wall
        out[f"wall_s_{backend}"] = wall
        out[f"walls_s_{backend}"] = walls
        out[f"mean_cell_s_{backend}"] = sum(cell_s) / len(cell_s)
        out[f"busy_s_{backend}"] = statistics.median(sum(x["cell_seconds"]) for x in rs)
        note = {"serial": "1 process", "process": f"2 workers: the driver + 1 {_sweep.start_method()}ed",
                "pool": "before issue 17: 2 spawned, driver idle", "ray": "2 local workers"}[backend]
        rows.append([f"cells/s, {backend}", f"{len(cells) / wall:.4f}",
                     f"{note}; {wall:.1f} s wall (median of {', '.join(f'{w:.1f}' for w in walls)}), "
                     f"{out[f'mean_cell_s_{backend}']:.2f} s per cell"])
    rows.append(["resume overhead", f"{out['resume_overhead_s']:.3f} s", "rerun of the finished serial sweep"])

    # where the time goes: measured apart, in fresh processes as in the runs
    out["start_method"] = _sweep.start_method()  # as in the process runs (fresh processes like this one)
    new = _pool_start_and_teardown(_sweep._worker_start, out["start_method"])
    spawned = _pool_start_and_teardown(_sweep._worker_start, "spawn")
    old = _pool_start_and_teardown(_sweep._one_thread, "spawn")
    first = [_subprocess("--one", "first_cell", "--inits", str(args.inits)) for _ in range(2)]
    out["decomposition"] = parts = {
        "worker_start_s": new["start_s"], "worker_start_s_before": old["start_s"],
        "worker_start_s_spawn": spawned["start_s"], "teardown_s_spawn": spawned["teardown_s"],
        "teardown_s": new["teardown_s"], "teardown_s_before": old["teardown_s"],
        "first_cell_extra_s": statistics.median(x["first_s"] - x["again_s"] for x in first),
        "pickle_s": _pickle_s(cells[0], result)}
    for backend in ("process", "pool"):
        # capacity (workers × wall) not spent inside a cell, and its start-up and tail parts (medians over rounds)
        parts[f"lost_s_{backend}"] = 2 * out[f"wall_s_{backend}"] - out[f"busy_s_{backend}"]
        idle = [_idle(x, 2) for x in runs[backend]]
        for k in ("startup_idle_s", "tail_idle_s"):
            parts[f"{k}_{backend}"] = statistics.median(x[k] for x in idle)
    rows.append([f"worker start ({out['start_method']}, until it answers)", f"{parts['worker_start_s']:.3f} s",
                 f"spawned (fresh interpreter importing torch + module): {parts['worker_start_s_spawn']:.2f} s, "
                 f"{parts['worker_start_s_before']:.2f} s with the old initializer"])
    rows.append(["first cell of a process, extra", f"{parts['first_cell_extra_s']:.2f} s",
                 "torch's lazy imports (sympy via broadcast_shapes) and first calls"])
    rows.append([f"pool teardown, 1 worker ({out['start_method']})", f"{parts['teardown_s']:.3f} s",
                 f"spawned: {parts['teardown_s_spawn']:.3f} s without the interpreter teardown of torch, "
                 f"{parts['teardown_s_before']:.3f} s before, with it"])
    rows.append(["pickling per cell", f"{1e3 * parts['pickle_s']:.2f} ms", "settings there, result back"])
    for backend in ("process", "pool"):
        rows.append([f"lost capacity, {backend}", f"{parts[f'lost_s_{backend}']:.1f} s",
                     f"2 × wall − seconds inside cells ({out[f'busy_s_{backend}']:.1f} s); of which start-up "
                     f"{parts[f'startup_idle_s_{backend}']:.1f} s, idle tail {parts[f'tail_idle_s_{backend}']:.1f} s "
                     "(summed over the 2 workers), the rest between cells and teardown"])
    for backend in ("process", "pool", "ray"):
        if backend not in runs:
            continue
        n = min(len(runs[backend]), len(runs["serial"]))
        ratios = [runs["serial"][r]["wall_s"] / runs[backend][r]["wall_s"] for r in range(n)]
        out[f"speedup_{backend}_vs_serial"] = statistics.median(ratios)
        out[f"speedups_{backend}_vs_serial"] = ratios
        label = {"process": "speed-up process / serial", "pool": "speed-up pool (before) / serial",
                 "ray": "speed-up ray / serial"}[backend]
        rows.append([label, f"{out[f'speedup_{backend}_vs_serial']:.2f}×",
                     f"median of {', '.join(f'{x:.2f}' for x in ratios)}; 2 workers on a shared 2-core machine, "
                     f"load average {out['loadavg_before'][0]:.2f} before, {out['loadavg_after'][0]:.2f} after"])
    # what the machine gives: a cell's time with two at once against alone (1 on two free cores); the
    # speed-up of 2 workers cannot pass 2 × this, whatever the runner does
    out["cell_time_alone_vs_two_at_once"] = out["mean_cell_s_serial"] / out["mean_cell_s_process"]
    rows.append(["cell time alone / two at once", f"{out['cell_time_alone_vs_two_at_once']:.2f}",
                 f"{out['mean_cell_s_serial']:.2f} s against {out['mean_cell_s_process']:.2f} s: the machine's share "
                 f"bounds the speed-up by {2 * out['cell_time_alone_vs_two_at_once']:.2f}×"])
    # the same-run peer: today's process backend against the one before issue 17, round by round
    ratios = [runs["pool"][r]["wall_s"] / runs["process"][r]["wall_s"] for r in range(args.repeats)]
    out["speedup_process_vs_pool"] = statistics.median(ratios)
    out["speedups_process_vs_pool"] = ratios
    rows.append(["speed-up process / pool (before)", f"{out['speedup_process_vs_pool']:.2f}×",
                 f"median of {', '.join(f'{x:.2f}' for x in ratios)}, same rounds"])
    report(rows, out, args.out)


if __name__ == "__main__":
    main()
