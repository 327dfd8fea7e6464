"""Benchmark: wall time of the main job (``make run`` = ``python -m experiments.dressing``), beside today's.

Runs the experiment as a subprocess once per kernel backend (``TORCHHSMM_KERNELS``), writing its
results to a temporary folder, and takes the experiment's own time, ``main_job_s`` of its
metrics.json (from its start to its outputs; the subprocess wall time, interpreter start-up
included, is kept beside it). The peer: the same experiment at the commit ``--peer`` (default
:data:`PEER`, the code before the batch-evaluation work), exported with ``git archive`` into a
temporary folder and run in the same run with the same interpreter, backend and recorded pbdlib
demos; its time is its metrics.json ``seconds`` (the same clock: that code had no ``main_job_s``).
The printed ratio is ours over the peer's, beside the target (``≤ 0.3x``). The compiled kernels
of both checkouts are built (or found in the cache) before the clocks start. The load average of
the machine before and after each run is recorded with it (the machine is shared).

Writes ``benchmarks/results/main_job.json``: ``main_job_s`` (the first backend), ``runs`` (one
entry per backend), ``peer`` and ``main_job_over_peer``. Run:
``python benchmarks/main_job.py [--backends cpp[,torch]] [--peer COMMIT | --peer none] [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parents[1]  # the checkout whose main job is measured
sys.path.insert(0, str(REPO))

from _report import report  # noqa: E402 (benchmarks/ is on sys.path when a script runs)
from experiments._common import pbdlib_root  # noqa: E402
PEER = "00e090a"  # main before issue 17 (batch evaluation): "today's" main job
TARGET = 0.3  # issue 17: the main job at most 0.3x today's, same run, same machine


def _env(checkout: Path, backend: str) -> dict:
    env = {**os.environ, "TORCHHSMM_KERNELS": backend, "PYTHONPATH": str(checkout)}
    root = pbdlib_root()  # the recorded demos for both checkouts (a peer in a temp folder has no ../shared)
    if root is not None:
        env["TORCHHSMM_PBDLIB_DATA"] = str(root)
    return env


def run_once(checkout: Path, backend: str, key: str = "main_job_s", keep: Optional[Path] = None) -> dict:
    """``python -m experiments.dressing`` of ``checkout``; its own time from metrics.json[key].
    ``keep``: write the run's outputs there (default: a temporary folder, removed)."""
    env = _env(checkout, backend)
    subprocess.run([sys.executable, "-c", "from torchhsmm import kernels; kernels.get_backend()"], cwd=checkout,
                   env=env, check=True)  # build the compiled kernels outside the timed run
    with tempfile.TemporaryDirectory() as tmp:
        out = str(keep) if keep is not None else tmp
        load_before = os.getloadavg()[0]
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "experiments.dressing", "--out", out], cwd=checkout, env=env, check=True,
                       stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        metrics = json.loads((Path(out) / "metrics.json").read_text())
    return {"seconds": float(metrics[key]), "wall_s": wall, "load_before": load_before,
            "load_after": os.getloadavg()[0]}


def export(commit: str, into: Path) -> Path:
    """The tree of ``commit`` (``git archive``) in ``into``; returns the folder."""
    blob = subprocess.run(["git", "archive", "--format=tar", commit], cwd=REPO, check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    return into


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", default="cpp", help="comma-separated, first one is main_job_s (and the peer's)")
    parser.add_argument("--peer", default=PEER, help=f"commit of today's main job (default {PEER}); 'none' skips it")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "main_job.json"))
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep each run's outputs in KEEP/<backend> and KEEP/peer (e.g. to compare their metrics)")
    args = parser.parse_args(argv)
    backends = args.backends.split(",")
    keep = (lambda name: None) if args.keep is None else (lambda name: args.keep / name)
    runs = {b: run_once(REPO, b, keep=keep(b)) for b in backends}
    out = {"main_job_s": runs[backends[0]]["seconds"], "main_job_backend": backends[0], "runs": runs}
    rows = [(f"`python -m experiments.dressing`, {b} kernels", f"{r['seconds']:.0f} s",
             f"process {r['wall_s']:.0f} s; load average {r['load_before']:.1f} → {r['load_after']:.1f}")
            for b, r in runs.items()]
    if "torch" in runs and "cpp" in runs:
        rows.append(("ratio torch / cpp", f"{runs['torch']['seconds'] / runs['cpp']['seconds']:.2f}", ""))
    if args.peer.lower() != "none":
        with tempfile.TemporaryDirectory() as tmp:
            peer = run_once(export(args.peer, Path(tmp)), backends[0], key="seconds", keep=keep("peer"))
        ratio = out["main_job_s"] / peer["seconds"]
        out.update({"peer": {"commit": args.peer, **peer}, "main_job_peer_s": peer["seconds"],
                    "main_job_over_peer": ratio, "main_job_over_peer_target": TARGET})
        rows.append((f"peer: the same at {args.peer} (today's), {backends[0]} kernels", f"{peer['seconds']:.0f} s",
                     f"process {peer['wall_s']:.0f} s; load average {peer['load_before']:.1f} → {peer['load_after']:.1f}"))
        rows.append(("main job / peer", f"{ratio:.2f}x", f"target ≤ {TARGET}x: {'met' if ratio <= TARGET else 'missed'}"))
    report(rows, out, args.out)
    return out


if __name__ == "__main__":
    main()
