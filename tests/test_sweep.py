"""The sweep runner: cached cells, resume, and the serial, process and Ray backends agree."""

import importlib.util
import json
import math

import pytest

from experiments._sweep import cell_key, code_version, run_sweep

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
