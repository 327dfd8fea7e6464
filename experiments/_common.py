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


_RELATIONS = {"<": ("below", lambda a, b: a < b), "<=": ("at most", lambda a, b: a <= b),
              ">": ("above", lambda a, b: a > b), ">=": ("at least", lambda a, b: a >= b)}


class ClaimCheck:
    """An experiment's claims, each computed from its numbers, with a readable name and a reason.

    ``holds`` maps a claim's key to its boolean (what ``metrics.json["claims"]`` always held);
    ``names`` and ``reasons`` map the same keys to a readable name and to one sentence, built from
    the numbers the claim compares, that says why it holds or not. :meth:`record` writes them into
    metrics.json: ``claims`` (or ``claims_<group>``) as before, and two flat mappings
    ``claim_names`` and ``claim_reasons`` keyed by the claim's dotted name as the index lists it
    (:func:`experiments.paper.claim_list`: ``<group>.<within>.<key>``), which ``results/index.md``
    shows beside each claim.
    """

    def __init__(self):
        self.holds: dict = {}
        self.names: dict = {}
        self.reasons: dict = {}

    def check(self, key: str, name: str, holds: bool, reason: str) -> bool:
        """A claim whose ``reason`` the caller built from the numbers (e.g. several comparisons)."""
        self.holds[key], self.names[key], self.reasons[key] = bool(holds), name, reason
        return bool(holds)

    def compare(self, key: str, name: str, a_label: str, a, relation: str, b_label: str, b, fmt: str = ".2f",
                unit: str = "") -> bool:
        """The claim ``a <relation> b`` (relation one of < <= > >=); the reason quotes both numbers."""
        word, test = _RELATIONS[relation]
        if a is None or b is None:
            missing = a_label if a is None else b_label
            return self.check(key, name, False, f"{missing} was not measured, so {a_label} cannot be {word} {b_label}.")
        holds = bool(test(a, b))
        return self.check(key, name, holds, f"{a_label} is {a:{fmt}}{unit}, {'' if holds else 'not '}{word} "
                                            f"{b_label} ({b:{fmt}}{unit}).")

    def record(self, metrics: dict, group: str = "claims", within: Optional[str] = None,
               extra: Optional[dict] = None) -> None:
        """Write the claims into ``metrics`` (``metrics[group]``, or ``metrics[group][within]``), with
        ``extra`` values kept beside the booleans, and the names and reasons under their dotted keys."""
        holds = {**self.holds, **(extra or {})}
        prefix = "" if group == "claims" else group[len("claims_"):] + "."
        if within is None:
            metrics[group] = holds
        else:
            metrics.setdefault(group, {})[within] = holds
            prefix += within + "."
        metrics.setdefault("claim_names", {}).update({prefix + k: v for k, v in self.names.items()})
        metrics.setdefault("claim_reasons", {}).update({prefix + k: v for k, v in self.reasons.items()})
