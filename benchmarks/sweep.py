"""Benchmark: the sweep runner's backends on the same 8 cells of the structure sweep (issue 10 §5).

Workload: the first 8 cells of ``experiments.structure`` (5 demos, sensory σ 0.025..0.2 m, 20
random initialisations each, one batched ``HSMM.fit`` per cell), each backend into a fresh cache:
``serial`` (this process, one torch thread), ``process`` (2 spawned workers, one torch thread
each), ``ray`` (2 local workers, when Ray is installed). ``resume_overhead_s`` is the wall time
of rerunning the finished serial sweep (every cell read back from disk). Startup (spawning the
pool, ``ray.init``) is inside the timed run: it is what a user waits for.

Prints a markdown table and writes ``benchmarks/results/sweep.json``.
Run: ``python benchmarks/sweep.py [--inits N]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch
from _report import report  # benchmarks/ is on sys.path when a script runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments import structure  # noqa: E402
from experiments._sweep import run_sweep  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--inits", type=int, default=structure.FULL["n_inits"], help="initialisations per cell")
    args = p.parse_args()
    torch.set_num_threads(1)
    cfg = dict(structure.FULL, n_inits=args.inits)
    cells = structure.sweep_cells(cfg, seed=0)[:8]
    out = {"n_cells": len(cells), "n_inits": args.inits, "cpu_count": os.cpu_count(), "platform": platform.platform(),
           "torch": torch.__version__}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        backends = [("serial", 1), ("process", 2)]
        if importlib.util.find_spec("ray") is not None:
            backends.append(("ray", 2))
        else:
            out["cells_per_s_ray"] = None
            rows.append(["cells/s, ray", "–", "Ray is not installed"])
        for backend, workers in backends:
            start = time.perf_counter()
            _, stats = run_sweep(structure.structure_cell, cells, Path(tmp) / backend, backend=backend, workers=workers,
                                 desc=backend)
            wall = time.perf_counter() - start
            out[f"cells_per_s_{backend}"] = len(cells) / wall
            out[f"wall_s_{backend}"] = wall
            out[f"mean_cell_s_{backend}"] = sum(stats["cell_seconds"]) / len(stats["cell_seconds"])
            rows.append([f"cells/s, {backend}", f"{len(cells) / wall:.4f}",
                         f"{workers} worker(s); {wall:.1f} s wall, {out[f'mean_cell_s_{backend}']:.1f} s per cell"])
        start = time.perf_counter()
        _, stats = run_sweep(structure.structure_cell, cells, Path(tmp) / "serial", backend="serial", verbose=False)
        out["resume_overhead_s"] = time.perf_counter() - start
        assert stats["computed"] == 0
        rows.append(["resume overhead", f"{out['resume_overhead_s']:.3f} s", "rerun of the finished serial sweep"])
    if out.get("cells_per_s_process"):
        rows.append(["speed-up process / serial", f"{out['cells_per_s_process'] / out['cells_per_s_serial']:.2f}×",
                     "2 workers on a shared 2-core machine"])
    report(rows, out, Path(__file__).resolve().parent / "results" / "sweep.json")


if __name__ == "__main__":
    main()
