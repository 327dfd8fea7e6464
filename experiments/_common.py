"""Shared plumbing of the experiment scripts: arguments, output folder, provenance, tables."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import warnings
from pathlib import Path
from typing import Iterable, Optional, Sequence

import torchhsmm
from torchhsmm.data import PBDLIB_ENV_VAR, pbdlib_data_dir

REPO = Path(__file__).resolve().parents[1]


def pbdlib_missing(files: str = "") -> str:
    """Why an experiment skips the recorded pbdlib demos (``files``: which ones, e.g. ``TPGMM/hmmr_plot_*``)."""
    what = f"pbdlib recordings {files} not found" if files else "pbdlib recordings not found"
    return f"{what} (set {PBDLIB_ENV_VAR} to the folder holding HMR/ and TPGMM/)"


def pbdlib_root() -> Optional[Path]:
    """The pbdlib recordings for the experiments: ``$TORCHHSMM_PBDLIB_DATA`` if set, else
    ``shared/data/pbdlib`` beside the checkout (the project's layout); None when absent."""
    if os.environ.get(PBDLIB_ENV_VAR):
        return pbdlib_data_dir()
    return pbdlib_data_dir(REPO.parent / "shared" / "data" / "pbdlib")


def parser(description: str, name: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", type=Path, default=Path("results") / name, help=f"output folder (default results/{name})")
    p.add_argument("--quick", action="store_true", help="small settings for a smoke run")
    return p


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance() -> dict:
    return {"torchhsmm_version": torchhsmm.__version__, "git_commit": git_commit()}


def markdown_table(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_outputs(out: Path, metrics: dict, table: str, title: str) -> None:
    """metrics.json and results.md in ``out`` (created)."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = {**metrics, **provenance()}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "results.md").write_text(f"# {title}\n\n{table}\n\n_torchhsmm {metrics['torchhsmm_version']}, "
                                    f"commit {metrics['git_commit']}_\n")


def fit_collecting_notes(model, ys, **fit_kwargs):
    """``model.fit(ys, **fit_kwargs)`` with EM's RuntimeWarnings returned as messages.

    An experiment reports them in metrics.json (e.g. a waiting state, only ever seen cut by the end
    of its demonstration, pushes its duration against Dmax) instead of stopping on them; other
    warnings are re-issued. Returns (fit result, list of messages).
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = model.fit(ys, **fit_kwargs)
    notes = []
    for w in caught:
        if issubclass(w.category, RuntimeWarning):
            notes.append(str(w.message))
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return result, notes
