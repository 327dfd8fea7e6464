"""The sweep runner: cached cells, resume, and the serial, process and Ray backends agree."""

import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments import _sweep
from experiments._sweep import cell_key, code_version, run_sweep, schedule, start_method

REPO = Path(__file__).resolve().parents[1]

CALLS = []


def square_cell(s: dict) -> dict:
    """A pure cell: a small torch computation of its settings."""
    import torch

    CALLS.append(s["x"])
    g = torch.Generator().manual_seed(s["seed"])
    return {"y": s["x"] ** 2, "noise": float(torch.randn(1, generator=g, dtype=torch.float64))}


CELLS = [{"x": x, "seed": x % 2} for x in range(4)]


def _expected():
    import torch

    return [{"y": c["x"] ** 2, "noise": float(torch.randn(1, generator=torch.Generator().manual_seed(c["seed"]),
                                                        dtype=torch.float64))} for c in CELLS]


def test_serial_caches_every_cell_and_resumes(tmp_path):
    CALLS.clear()
    results, stats = run_sweep(square_cell, CELLS, tmp_path, backend="serial", verbose=False)
    assert results == _expected()
    assert stats["computed"] == 4 and stats["cached"] == 0 and CALLS == [0, 1, 2, 3]
    files = sorted(tmp_path.glob("*.json"))
    assert len(files) == 4
    saved = json.loads(files[0].read_text())
    assert set(saved) == {"settings", "version", "seconds", "result"}
    # a rerun computes nothing
    again, stats = run_sweep(square_cell, CELLS, tmp_path, backend="serial", verbose=False)
    assert again == results and stats["computed"] == 0 and stats["cached"] == 4 and CALLS == [0, 1, 2, 3]
    # a run killed half way: only the missing cell is recomputed
    (tmp_path / f"{cell_key(square_cell, CELLS[2], code_version(square_cell))}.json").unlink()
    again, stats = run_sweep(square_cell, CELLS, tmp_path, backend="serial", verbose=False)
    assert again == results and stats["computed"] == 1 and CALLS[-1] == 2


def test_key_depends_on_settings_and_version():
    v = code_version(square_cell)
    # the same settings in another order (JSON objects have none) are the same cell
    assert cell_key(square_cell, {"x": 1, "seed": 0}, v) == cell_key(square_cell, {"seed": 0, "x": 1}, v)
    assert cell_key(square_cell, {"x": 1}, v) != cell_key(square_cell, {"x": 2}, v)
    assert cell_key(square_cell, {"x": 1}, v) != cell_key(square_cell, {"x": 1}, "other")
    assert cell_key(square_cell, {"x": 1}, v) != cell_key(_expected, {"x": 1}, v)  # another function
    # every setting counts, seeds included: a seed is what makes two cells different runs
    for name in ("seed", "init_seed", "data_seed", "Seed"):
        keys = {cell_key(square_cell, {"x": 1, name: k}, v) for k in (0, 1, 2)}
        assert len(keys) == 3, name
    assert cell_key(square_cell, {"x": 1, "seed": 0}, v) != cell_key(square_cell, {"x": 1}, v)


def test_code_version_changes_with_a_file_beside_the_cell_module(tmp_path):
    """A new, changed or moved source file in the folder of the cell's module is a new code version."""
    pkg = tmp_path / "cellpkg"
    pkg.mkdir()
    (pkg / "cells.py").write_text("def cell(s):\n    return {'y': s['x']}\n")
    spec = importlib.util.spec_from_file_location("cellpkg_cells", pkg / "cells.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    versions = [code_version(module.cell)]
    (pkg / "helper.py").write_text("SCALE = 1\n")
    versions.append(code_version(module.cell))
    (pkg / "helper.py").write_text("SCALE = 2\n")
    versions.append(code_version(module.cell))
    (pkg / "sub").mkdir()
    (pkg / "helper.py").rename(pkg / "sub" / "helper.py")
    versions.append(code_version(module.cell))
    assert len(set(versions)) == 4, versions
    assert code_version(module.cell) == versions[-1]  # and nothing else moves it


def hsmm_cell(s: dict) -> dict:
    """A real cell: a two-restart HSMM fit of seeded data (float64)."""
    import torch

    from torchhsmm import HSMM

    g = torch.Generator().manual_seed(s["seed"])
    demos = [torch.cat([torch.randn(6, 2, generator=g, dtype=torch.float64) * 0.1 + 1,
                        torch.randn(5, 2, generator=g, dtype=torch.float64) * 0.1 - 1]) for _ in range(3)]
    model = HSMM(2, 2, 12)
    fit = model.fit(demos, n_restarts=2, init="random", max_iter=s["max_iter"], generator=g)
    return {"log_likelihood": fit.log_likelihood.tolist(), "means": fit.params.means.tolist(),
            "n_iter": fit.n_iter.tolist(), "pid": os.getpid()}


def where_cell(s: dict) -> dict:
    """A cell that reports where it ran. In the driver (``s["driver"]``) it first waits until a
    worker has written its marker, so both the driver and a spawned worker surely compute cells;
    with ``s["fail"]`` a worker's cell raises after writing the marker."""
    mark = Path(s["dir"]) / "worker_started"
    if os.getpid() == s["driver"]:
        deadline = time.monotonic() + 120
        while not mark.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
    else:
        mark.touch()
        if s.get("fail"):
            raise ArithmeticError(f"cell {s['x']} failed in a worker")
    return {"x": s["x"], "pid": os.getpid()}


_FORK_CHILD = "TORCHHSMM_TEST_FORK_CHILD"  # set in the fresh interpreter the fork case reruns in


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_process_backend_matches_serial_on_real_fits(tmp_path, monkeypatch, method):
    """The same HSMM cells give bit-identical results in the driver, in a forked or spawned worker and serially."""
    if method == "fork" and start_method() != "fork":
        import multiprocessing as mp

        if sys.platform != "linux" or "fork" not in mp.get_all_start_methods() or os.environ.get(_FORK_CHILD):
            pytest.skip("fork is not available or not safe here")
        # an earlier test left a thread in this process (e.g. multiprocessing's resource sharer after
        # tensors came back from a pool), so the runner would spawn: run this case in a fresh interpreter
        run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                              f"{__file__}::test_process_backend_matches_serial_on_real_fits[fork]"],
                             cwd=str(Path(__file__).resolve().parents[1]), capture_output=True, text=True,
                             timeout=600, env={**os.environ, _FORK_CHILD: "1"})
        assert run.returncode == 0 and "1 passed" in run.stdout, run.stdout[-2000:] + run.stderr[-2000:]
        return
    monkeypatch.setattr(_sweep, "start_method", lambda: method)
    cells = [{"seed": k, "max_iter": 3 + k % 2} for k in range(4)]
    serial, _ = run_sweep(hsmm_cell, cells, tmp_path / "s", backend="serial", verbose=False)
    process, stats = run_sweep(hsmm_cell, cells, tmp_path / "p", backend="process", workers=2, verbose=False)
    assert stats["computed"] == 4
    strip = [[{k: v for k, v in r.items() if k != "pid"} for r in rs] for rs in (serial, process)]
    assert strip[0] == strip[1]
    assert {r["pid"] for r in serial} == {os.getpid()}


def test_start_method_forks_only_without_other_threads(monkeypatch):
    import threading

    import multiprocessing as mp

    if sys.platform != "linux" or "fork" not in mp.get_all_start_methods():
        assert start_method() == "spawn"
        return
    # the rule, on this process's threads as the test makes them (other tests may leave a pool's
    # management thread running: that one alone must mean spawn, as any other thread does)
    main = threading.main_thread()
    monkeypatch.setattr(threading, "enumerate", lambda: [main])
    assert start_method() == "fork"
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    monkeypatch.setattr(threading, "enumerate", lambda: [main, other])
    try:
        assert start_method() == "spawn"  # that thread might hold a lock a forked child would wait on
    finally:
        stop.set()
        other.join()
    monkeypatch.setattr(threading, "enumerate", lambda: [main])
    assert start_method() == "fork"


def test_process_backend_computes_in_the_driver_and_a_worker(tmp_path):
    """workers=2: the driver computes cells while one spawned worker does too, each cell once;
    the driver's torch thread count is what it was."""
    import torch

    cells = [{"x": x, "driver": os.getpid(), "dir": str(tmp_path)} for x in range(6)]
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        results, stats = run_sweep(where_cell, cells, tmp_path / "c", backend="process", workers=2, verbose=False)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    assert [r["x"] for r in results] == list(range(6)) and stats["computed"] == 6
    pids = {r["pid"] for r in results}
    assert os.getpid() in pids and len(pids) == 2
    # the record of where and when: one entry per computed cell, in the order they finished
    assert sorted(stats["cell_pid"]) == sorted(r["pid"] for r in results)
    assert stats["cell_finished_s"] == sorted(stats["cell_finished_s"]) and len(stats["cell_seconds"]) == 6
    assert 0 < stats["cell_finished_s"][-1] <= stats["seconds"]
    assert len(list((tmp_path / "c").glob("*.json"))) == 6


def test_process_backend_raises_a_workers_error(tmp_path):
    cells = [{"x": x, "driver": os.getpid(), "dir": str(tmp_path), "fail": True} for x in range(4)]
    with pytest.raises(ArithmeticError, match="failed in a worker"):
        run_sweep(where_cell, cells, tmp_path / "c", backend="process", workers=2, verbose=False)
    # what the driver finished is cached, the failed cell is not
    assert 1 <= len(list((tmp_path / "c").glob("*.json"))) < 4


def test_cost_hands_out_the_longest_cells_first(tmp_path):
    cells = [{"x": x, "seed": 0} for x in (3, 1, 4, 1, 5)]
    cost = lambda s: s["x"] % 4  # noqa: E731 (costs 3, 1, 0, 1, 1: ties keep their order)
    assert schedule(cells, range(5), cost) == [0, 1, 3, 4, 2]
    assert schedule(cells, [4, 2, 1], None) == [4, 2, 1]
    CALLS.clear()
    results, _ = run_sweep(square_cell, cells, tmp_path, backend="serial", verbose=False, cost=cost)
    assert CALLS == [3, 1, 5, 4]  # x = 1 twice is one cell, computed once
    assert [r["y"] for r in results] == [9, 1, 16, 1, 25]  # results in the order of cells
    process, _ = run_sweep(square_cell, cells, tmp_path / "p", backend="process", workers=2, verbose=False,
                           cost=cost)
    assert process == results
    with pytest.raises(TypeError, match="cost must be None or a callable"):
        run_sweep(square_cell, cells, tmp_path, cost=3)
    with pytest.raises(TypeError, match=r"cost\(cells\[0\]\) must be a real number; got 'big'"):
        schedule(cells, [0], lambda s: "big")


SLOW_SWEEP = """
import sys, time
sys.path[:0] = [{tests!r}, {repo!r}]
from experiments._sweep import run_sweep
import test_sweep
cells = [dict(x=x, seed=0, sleep=0.4) for x in range(8)]
run_sweep(test_sweep.slow_cell, cells, {cache!r}, backend="process", workers=2, verbose=False)
"""


def slow_cell(s: dict) -> dict:
    time.sleep(s["sleep"])
    return {"y": s["x"] ** 2}


def test_a_killed_process_sweep_resumes(tmp_path):
    """Kill a running process sweep (driver and worker, SIGKILL): finished cells are on disk and
    a rerun computes only the others, with the same results as an uninterrupted sweep."""
    cache = tmp_path / "cache"
    script = SLOW_SWEEP.format(tests=str(REPO / "tests"), repo=str(REPO), cache=str(cache))
    run = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list(cache.glob("*.json"))) < 3 and time.monotonic() < deadline and run.poll() is None:
            time.sleep(0.05)
    finally:
        os.killpg(run.pid, signal.SIGKILL)
        run.wait()
    finished = len(list(cache.glob("*.json")))
    assert 3 <= finished < 8, finished
    cells = [dict(x=x, seed=0, sleep=0.4) for x in range(8)]
    results, stats = run_sweep(slow_cell, cells, cache, backend="process", workers=2, verbose=False)
    assert stats["cached"] == finished and stats["computed"] == 8 - finished
    assert results == [{"y": x ** 2} for x in range(8)]


def test_process_backend_matches_serial(tmp_path):
    results, stats = run_sweep(square_cell, CELLS, tmp_path / "p", backend="process", workers=2, verbose=False)
    assert results == _expected() and stats["computed"] == 4
    assert all(math.isfinite(t) for t in stats["cell_seconds"])


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is not installed (pip install '.[ray]')")
def test_ray_backend_matches_serial(tmp_path):
    results, stats = run_sweep(square_cell, CELLS, tmp_path / "r", backend="ray", workers=2, verbose=False)
    assert results == _expected() and stats["computed"] == 4


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="backend must be one of"):
        run_sweep(square_cell, CELLS, tmp_path, backend="threads")
    with pytest.raises(ValueError, match="workers must be an int >= 1"):
        run_sweep(square_cell, CELLS, tmp_path, workers=0)
    with pytest.raises(TypeError, match="cells must be a list of settings dicts"):
        run_sweep(square_cell, [1, 2], tmp_path)
    with pytest.raises(TypeError, match=r"cells\[0\] is not JSON-serialisable"):
        run_sweep(square_cell, [{"x": object()}], tmp_path)
    with pytest.raises(ValueError, match="module-level function"):
        run_sweep(lambda s: s, CELLS, tmp_path)
