"""A small sweep runner: cells are pure functions of their settings, cached on disk, run anywhere.

A sweep is a list of *cells*, each a dict of JSON settings; ``fn(settings) -> dict`` computes one
cell and must depend on nothing else (seeds are settings). Every finished cell is written at once
to ``cache_dir/<key>.json``, with ``key`` a hash of the function's name, its settings and the
code's version (the sources of ``torchhsmm`` and of the folder of the function's module), so a rerun skips
finished cells and a run killed half way loses only the cells that were running. Changing the
code invalidates the cache by construction.

Backends: ``"serial"`` (in this process), ``"process"`` (the default: a local pool of
``workers`` processes, each on one torch thread, started by spawn) and ``"ray"`` (``ray.init``
locally with ``workers`` CPUs, or ``address`` of an existing cluster; the optional extra
``pip install ".[ray]"``). A progress bar runs over cells with the time per cell. Restarts stay
batched inside a cell (one ``HSMM.fit`` call), so a cell is the unit worth distributing.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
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


def _call(module: str, name: str, settings: dict, path: Sequence[str] = ()):
    """Run one cell in a worker: the function is found by name so spawned processes can import it;
    ``path``: the driver's import path, for workers (Ray's) that do not inherit it."""
    import sys

    sys.path.extend(p for p in path if p not in sys.path)
    _one_thread()
    fn = getattr(importlib.import_module(module), name)
    start = time.perf_counter()
    result = fn(settings)
    return result, time.perf_counter() - start


def _importable(fn):
    """A function of a module run as ``python -m pkg.mod`` is ``__main__.f``; workers import ``pkg.mod.f``."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if callable(fn) and fn.__module__ == "__main__" and spec is not None and "<locals>" not in fn.__qualname__:
        return getattr(importlib.import_module(spec.name), fn.__qualname__)
    return fn


def _check(fn, cells, backend, workers):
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


class SweepStats(dict):
    """Counts of a run: ``cached``, ``computed``, ``seconds`` (wall), ``cell_seconds`` per computed cell."""


def run_sweep(fn: Callable[[dict], dict], cells: Sequence[dict], cache_dir, backend: str = "process",
              workers: int = 2, address: Optional[str] = None, desc: str = "cells", verbose: bool = True):
    """Compute ``fn(cell)`` for every cell, reusing finished ones from ``cache_dir``.

    Args:
        fn: a module-level function settings → JSON-serialisable dict (a pure function).
        cells: list of settings dicts.
        cache_dir: folder of finished cells (created).
        backend: "serial", "process" or "ray"; workers: processes (or Ray CPUs).
        address: Ray cluster address (``ray.init(address=...)``); None starts Ray locally.

    Returns: (results in the order of ``cells``, :class:`SweepStats`).
    """
    from tqdm.auto import tqdm

    fn = _importable(fn)
    _check(fn, cells, backend, workers)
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
    stats = SweepStats(cached=len(cells) - len(todo), computed=0, seconds=0.0, cell_seconds=[])
    start = time.perf_counter()
    bar = tqdm(total=len(cells), initial=stats["cached"], desc=desc, disable=not verbose)

    def done(i, result, seconds):
        _write_atomic(cache / f"{keys[i]}.json", {"settings": cells[i], "version": version, "seconds": seconds,
                                                  "result": result})
        results[i] = result
        stats["computed"] += 1
        stats["cell_seconds"].append(seconds)
        bar.update(1)
        bar.set_postfix(s_per_cell=f"{seconds:.1f}")

    module, name = fn.__module__, fn.__qualname__
    if todo and backend == "serial":
        for i in todo:
            done(i, *_call(module, name, cells[i]))
    elif todo and backend == "process":
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=mp.get_context("spawn"),
                                 initializer=_one_thread) as pool:
            futures = {pool.submit(_call, module, name, cells[i]): i for i in todo}
            for fut in as_completed(futures):
                done(futures[fut], *fut.result())
    elif todo and backend == "ray":
        _run_ray(module, name, cells, todo, workers, address, done)
    bar.close()
    # duplicate settings share one computation
    for i, key in enumerate(keys):
        if results[i] is None:
            results[i] = json.loads((cache / f"{key}.json").read_text())["result"]
    stats["seconds"] = time.perf_counter() - start
    return results, stats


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
