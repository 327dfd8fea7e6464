"""A small sweep runner: cells are pure functions of their settings, cached on disk, run anywhere.

A sweep is a list of *cells*, each a dict of JSON settings; ``fn(settings) -> dict`` computes one
cell and must depend on nothing else (seeds are settings). Every finished cell is written at once
to ``cache_dir/<key>.json``, with ``key`` a hash of the function's name, its settings and the
code's version (the sources of ``torchhsmm`` and of the folder of the function's module), so a rerun skips
finished cells and a run killed half way loses only the cells that were running. Changing the
code invalidates the cache by construction.

Backends: ``"serial"`` (in this process), ``"process"`` (the default: ``workers`` cells at a
time, one in this process and the others in ``workers - 1`` processes, forked where that is
safe, else spawned (:func:`start_method`), each on one torch thread) and ``"ray"`` (``ray.init`` locally with ``workers`` CPUs, or ``address`` of an
existing cluster; the optional extra ``pip install ".[ray]"``). A progress bar runs over cells
with the time per cell. Restarts stay batched inside a cell (one ``HSMM.fit`` call), so a cell is
the unit worth distributing.

Scheduling (issue 17 §3): cells go out one at a time to whoever is free, longest first when a
``cost`` estimate is given (a sweep ordered small-to-large would otherwise leave one worker alone
with the largest cell at the end). The driver computes cells itself instead of waiting: a spawned
worker needs about a second to start (a fresh interpreter importing torch) and the first cell of
any process pays torch's lazy imports, which the driver, already started, hides behind its own
cells; a forked worker starts in milliseconds instead. Spawned workers skip the interpreter's
teardown when the pool closes (their results have gone through the pipe already; the cache is
written by the driver), which took 0.4-1 s per worker.
"""

from __future__ import annotations

import atexit
import hashlib
import importlib
import inspect
import json
import numbers
import os
import sys
import threading
import time
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

BACKENDS = ("serial", "process", "ray")


def code_version(fn: Callable) -> str:
    """Hash of the sources of ``torchhsmm`` and of the package folder holding ``fn``'s module."""
    import torchhsmm

    h = hashlib.sha256()
    for root in (Path(torchhsmm.__file__).parent, Path(inspect.getsourcefile(fn)).parent):
        h.update(str(root.name).encode() + b"\0")
        for f in sorted(root.rglob("*.py")):
            # the path inside the folder, not just the name: a file moved to a subfolder is a change
            rel = f.relative_to(root).as_posix().encode()
            data = f.read_bytes()
            h.update(len(rel).to_bytes(8, "little") + rel + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()[:16]


def cell_key(fn: Callable, settings: dict, version: str) -> str:
    blob = json.dumps({"fn": f"{fn.__module__}.{fn.__qualname__}", "settings": settings, "version": version},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _write_atomic(path: Path, payload: dict) -> None:
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(payload))
    os.replace(tmp, path)


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _exit_now() -> None:
    # a worker's last atexit handler: its results went through the pipe, nothing is left to save,
    # and the interpreter's teardown of torch costs 0.4-1 s that the pool's shutdown would wait for
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _worker_start() -> None:
    """Initializer of a spawned worker: one torch thread, and no interpreter teardown at exit."""
    _one_thread()
    atexit.register(_exit_now)


def start_method() -> str:
    """How the process backend starts its workers: "fork" where that is safe, else "spawn".

    fork (Linux) starts a worker in milliseconds with torch and the cell's module already
    imported, where spawn starts a fresh interpreter (about a second to import torch). It is used
    only when this process runs no thread but tqdm's monitor (whose lock is held across the fork,
    see :func:`_run_processes`; any other thread might hold a lock the child would wait on for
    ever) and has not initialised CUDA (which a forked child cannot use).
    """
    import multiprocessing as mp

    if sys.platform != "linux" or "fork" not in mp.get_all_start_methods():
        return "spawn"
    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_initialized():
        return "spawn"
    others = [t for t in threading.enumerate() if t is not threading.main_thread()]
    if threading.current_thread() is not threading.main_thread() or any(type(t).__name__ != "TMonitor" for t in others):
        return "spawn"
    return "fork"


def _ready(module: str) -> int:
    """A worker's first task: import the cell's module, so that a cell is handed out only to a started worker."""
    importlib.import_module(module)
    return os.getpid()


def _call(module: str, name: str, settings: dict, path: Sequence[str] = ()):
    """Run one cell in a worker: the function is found by name so spawned processes can import it;
    ``path``: the driver's import path, for workers (Ray's) that do not inherit it.
    Returns (result, seconds inside ``fn``, the process id that ran it)."""
    import sys

    sys.path.extend(p for p in path if p not in sys.path)
    _one_thread()
    fn = getattr(importlib.import_module(module), name)
    start = time.perf_counter()
    result = fn(settings)
    return result, time.perf_counter() - start, os.getpid()


def _importable(fn):
    """A function of a module run as ``python -m pkg.mod`` is ``__main__.f``; workers import ``pkg.mod.f``."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if callable(fn) and fn.__module__ == "__main__" and spec is not None and "<locals>" not in fn.__qualname__:
        return getattr(importlib.import_module(spec.name), fn.__qualname__)
    return fn


def _check(fn, cells, backend, workers, cost=None):
    if not callable(fn):
        raise TypeError(f"fn must be a callable settings -> dict; got {type(fn).__name__}")
    if "<locals>" in fn.__qualname__ or fn.__module__ == "__main__":
        raise ValueError(f"fn must be a module-level function importable by workers; got {fn.__module__}.{fn.__qualname__}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1; got {workers!r}")
    if not isinstance(cells, (list, tuple)) or not all(isinstance(c, dict) for c in cells):
        raise TypeError("cells must be a list of settings dicts")
    for i, c in enumerate(cells):
        try:
            json.dumps(c, sort_keys=True)
        except TypeError as e:
            raise TypeError(f"cells[{i}] is not JSON-serialisable settings: {e}") from None
    if cost is not None and not callable(cost):
        raise TypeError(f"cost must be None or a callable settings -> number; got {type(cost).__name__}")


def schedule(cells: Sequence[dict], todo: Sequence[int], cost: Optional[Callable[[dict], float]]) -> List[int]:
    """The order in which the cells ``todo`` (indices into ``cells``) are handed out.

    Without ``cost``: as given. With ``cost`` (settings -> estimated seconds or any number in the
    same unit): longest first, ties in the given order (the longest-processing-time rule: the last
    cells to finish are the short ones, so no worker waits long for another at the end).
    """
    if cost is None:
        return list(todo)
    costs = {}
    for i in todo:
        c = cost(cells[i])
        if isinstance(c, bool) or not isinstance(c, numbers.Real) or c != c:
            raise TypeError(f"cost(cells[{i}]) must be a real number; got {c!r}")
        costs[i] = float(c)
    return sorted(todo, key=lambda i: -costs[i])  # sorted is stable: ties keep their order


class SweepStats(dict):
    """Counts of a run: ``cached``, ``computed``, ``seconds`` (wall); per computed cell, in the order
    they finished: ``cell_seconds`` (inside the cell), ``cell_finished_s`` (since the run started,
    when it was recorded) and ``cell_pid`` (the process that computed it: where the time went)."""


def run_sweep(fn: Callable[[dict], dict], cells: Sequence[dict], cache_dir, backend: str = "process",
              workers: int = 2, address: Optional[str] = None, desc: str = "cells", verbose: bool = True,
              cost: Optional[Callable[[dict], float]] = None):
    """Compute ``fn(cell)`` for every cell, reusing finished ones from ``cache_dir``.

    Args:
        fn: a module-level function settings → JSON-serialisable dict (a pure function).
        cells: list of settings dicts.
        cache_dir: folder of finished cells (created).
        backend: "serial", "process" or "ray"; workers: cells computed at once ("process": this
            process and ``workers - 1`` spawned ones; "ray": Ray CPUs).
        address: Ray cluster address (``ray.init(address=...)``); None starts Ray locally.
        cost: optional estimate settings -> number (larger: longer); cells are then handed out
            longest first (:func:`schedule`). It changes the order of work, never a result.

    Returns: (results in the order of ``cells``, :class:`SweepStats`).
    """
    from tqdm.auto import tqdm

    fn = _importable(fn)
    _check(fn, cells, backend, workers, cost)
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    version = code_version(fn)
    keys = [cell_key(fn, c, version) for c in cells]
    results: List[Optional[dict]] = [None] * len(cells)
    todo = []
    for i, key in enumerate(keys):
        path = cache / f"{key}.json"
        if path.exists():
            results[i] = json.loads(path.read_text())["result"]
        elif key not in {keys[j] for j in todo}:
            todo.append(i)
    stats = SweepStats(cached=len(cells) - len(todo), computed=0, seconds=0.0, cell_seconds=[], cell_finished_s=[],
                       cell_pid=[])
    todo = schedule(cells, todo, cost)
    start = time.perf_counter()
    bar = tqdm(total=len(cells), initial=stats["cached"], desc=desc, disable=not verbose)

    def done(i, result, seconds, pid):
        _write_atomic(cache / f"{keys[i]}.json", {"settings": cells[i], "version": version, "seconds": seconds,
                                                  "result": result})
        results[i] = result
        stats["computed"] += 1
        stats["cell_seconds"].append(seconds)
        stats["cell_finished_s"].append(time.perf_counter() - start)
        stats["cell_pid"].append(pid)
        bar.update(1)
        bar.set_postfix(s_per_cell=f"{seconds:.1f}")

    module, name = fn.__module__, fn.__qualname__
    threads = None
    if todo and backend in ("serial", "process"):
        import torch

        threads = torch.get_num_threads()  # the driver's cells run on one thread; restored below
    try:
        if todo and (backend == "serial" or (backend == "process" and (workers == 1 or len(todo) == 1))):
            for i in todo:
                done(i, *_call(module, name, cells[i]))
        elif todo and backend == "process":
            _run_processes(module, name, cells, todo, min(workers, len(todo)) - 1, done)
        elif todo and backend == "ray":
            _run_ray(module, name, cells, todo, workers, address, done)
    finally:
        if threads is not None:
            torch.set_num_threads(threads)
        bar.close()
    # duplicate settings share one computation
    for i, key in enumerate(keys):
        if results[i] is None:
            results[i] = json.loads((cache / f"{key}.json").read_text())["result"]
    stats["seconds"] = time.perf_counter() - start
    return results, stats


def _run_processes(module, name, cells, todo, n_spawned, done):
    """Cells in ``todo`` order to whoever is free: this thread and ``n_spawned`` workers started by
    :func:`start_method`.

    A helper thread keeps each worker on one cell and records a finished cell at once (so a killed
    sweep loses only the cells that were running); a worker gets its first cell only once it has
    started (:func:`_ready`), so a slow start never holds a cell the driver could have computed.
    """
    import multiprocessing as mp

    queue, lock, failures = deque(todo), threading.Lock(), []

    def take():
        with lock:
            return queue.popleft() if queue and not failures else None

    def record(i, *out):
        with lock:
            done(i, *out)

    def feed(pool, pings):
        running = dict.fromkeys(pings)
        try:
            if not running:
                running.update({pool.submit(_ready, module): None for _ in range(n_spawned)})
            while running:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    i = running.pop(fut)
                    out = fut.result()
                    if i is not None:
                        record(i, *out)
                    j = take()
                    if j is not None:
                        running[pool.submit(_call, module, name, cells[j])] = j
        except BaseException as e:  # raised in the driver once its own cell is done
            with lock:
                failures.append(e)

    from tqdm import tqdm

    method = start_method()
    pool = ProcessPoolExecutor(max_workers=n_spawned, mp_context=mp.get_context(method), initializer=_worker_start)
    pings = []
    if method == "fork":
        # fork every worker now, from this thread, before the feeder thread exists; with tqdm's lock
        # held, so that its monitor thread cannot be inside it at the fork (a child's bar would wait on it)
        with tqdm.get_lock():
            pings = [pool.submit(_ready, module) for _ in range(n_spawned)]
    feeder = threading.Thread(target=feed, args=(pool, pings), name="sweep-feeder", daemon=True)
    feeder.start()
    try:
        while True:
            i = take()
            if i is None:
                break
            record(i, *_call(module, name, cells[i]))
        feeder.join()
    except BaseException:
        with lock:
            queue.clear()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=not failures, cancel_futures=bool(failures))
    if failures:
        raise failures[0]


def _run_ray(module, name, cells, todo, workers, address, done):
    try:
        import ray
    except ImportError:
        raise ImportError("backend='ray' needs Ray: pip install '.[ray]'") from None
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, log_to_driver=False, include_dashboard=False)
    try:
        remote = ray.remote(num_cpus=1)(_call)
        path = list(sys.path)
        pending: Dict[object, int] = {remote.remote(module, name, cells[i], path): i for i in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                done(pending.pop(ref), *ray.get(ref))
    finally:
        if started:
            ray.shutdown()


def add_arguments(p) -> None:
    """The sweep options of an experiment's command line."""
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--backend", choices=BACKENDS, default="process", help="where cells run (default process)")
    p.add_argument("--address", default=None, help="Ray cluster address (with --backend ray)")
