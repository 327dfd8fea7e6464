"""Benchmark: wall time of the main job (``make run`` = ``python -m experiments.dressing``).

Runs the experiment once per kernel backend as a subprocess (``TORCHHSMM_KERNELS``), writing its
results to a temporary folder, and records the seconds; ``--backends cpp`` skips the pure-torch
peer. The compiled kernels are built (or found in the cache) before the clock starts. The load
average of the machine before and after each run is recorded with it (the machine is shared).

Writes ``benchmarks/results/main_job.json`` with ``main_job_s`` (the default backend) and one
entry per backend. Run: ``python benchmarks/main_job.py [--backends cpp,torch]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _report import report  # benchmarks/ is on sys.path when a script runs


def run_once(backend: str) -> dict:
    env = {**os.environ, "TORCHHSMM_KERNELS": backend}
    with tempfile.TemporaryDirectory() as out:
        load_before = os.getloadavg()[0]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "experiments.dressing", "--out", out], env=env, check=True,
                       stdout=subprocess.DEVNULL)
        seconds = time.perf_counter() - t0
    return {"seconds": seconds, "load_before": load_before, "load_after": os.getloadavg()[0]}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", default="cpp,torch", help="comma-separated, first one is main_job_s")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "main_job.json"))
    args = parser.parse_args(argv)
    from torchhsmm import kernels

    kernels.get_backend()  # build the compiled kernels outside the timed runs
    backends = args.backends.split(",")
    runs = {b: run_once(b) for b in backends}
    out = {"main_job_s": runs[backends[0]]["seconds"], "main_job_backend": backends[0], "runs": runs}
    rows = [(f"`python -m experiments.dressing`, {b} kernels", f"{r['seconds']:.0f} s",
             f"load average {r['load_before']:.1f} → {r['load_after']:.1f}" + ("; target ≤ 120 s" if b == backends[0] else ""))
            for b, r in runs.items()]
    if len(runs) > 1:
        rows.append(("ratio torch / cpp", f"{runs['torch']['seconds'] / runs['cpp']['seconds']:.2f}", ""))
    report(rows, out, args.out)
    return out


if __name__ == "__main__":
    main()
