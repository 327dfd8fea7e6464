"""Every experiment of the paper's section 4, then one summary: ``results/index.md``.

Runs each experiment of :data:`EXPERIMENTS` in its own process (``python -m experiments.<name>``,
full settings unless ``--quick``) with a progress bar over the experiments, then writes
``<out>/index.md``. It opens with a summary: how many claims hold and how many are false (per
experiment), the headline tables (the paper's numbers beside ours, with the timing-oracle RMSE,
:data:`PAPER_TABLES`, read from each experiment's ``metrics.json``), and for each false claim one
sentence that says why. Then every claim an experiment checked (its ``metrics.json["claims"]``)
with its readable name, each experiment's own tables (``results.md``), links to every figure, the
run time of each experiment, and the machine and versions.

Claims, names and reasons come from each experiment's ``metrics.json`` (written by
:class:`experiments._common.ClaimCheck`): ``claims`` and ``claims_<group>`` hold the booleans
(nested groups allowed, numbers beside them ignored); ``claim_names`` and ``claim_reasons`` map a
claim's dotted name as :func:`claim_list` gives it (``<group>.<key>``, e.g.
``leave_one_out.a_smoother_than_c`` or ``s_shape.option_correct``) to a readable name and to one
sentence built from the experiment's numbers. A false claim without a reason is flagged in the
index. An experiment whose module is not there is
reported as missing; one that fails is reported with its exit code and the tail of its log
(``<out>/<name>/log.txt``); neither stops the others.

Run time: ``index.json`` holds ``paper_s`` (the whole run) and each experiment's seconds; a full
run of every experiment (``make paper``) also writes them, with the machine and its load average,
to ``benchmarks/results/paper.json`` (or ``--timing-out FILE`` for any run).

Run: ``python -m experiments.paper [--quick] [--only a,b] [--seed N] [--out DIR] [--timing-out FILE]``
(``make paper``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import List, NamedTuple, Optional, Sequence, Tuple

from tqdm.auto import tqdm

from ._common import REPO, git_commit, markdown_table

#: (module name, what it reproduces), in the paper's order; a module not present is reported, not run
EXPERIMENTS = [
    ("dressing", "sec. 4.1: synthetic dressing, Table 1, Fig. 7-9"),
    ("relative_time", "sec. 4.2, Fig. 13 (and Fig. 2): relative time against discrete states"),
    ("baxter_dressing", "sec. 4.2: dressing on the simulated Baxter arm, push, GMR-only and time-only baselines"),
    ("structure", "sec. 4.2: structures learned by EM over initialisations and regularisation, Fig. 14-17"),
    ("options", "sec. 2, Fig. 5-6: options chosen by sensing (S shape, obstacle)"),
    ("shoe", "sec. 4.3: shoe with an obstacle, Table 2, Fig. 18-22"),
    ("priors", "Bayesian priors on the HSMM parameters"),
    ("hsmm_recovery", "EM recovers a known HSMM (a check of the learner, not in the paper)"),
    ("stream_weights", "E-step emission weights on the same folds, w = 1 against 'auto' and annealing (not in the paper)"),
]

#: arguments of an experiment's full run here, where its own full default does not fit a paper run:
#: the whole candidate table of stream_weights (7 candidates, 3 seeds, both data sets) takes hours
FULL_ARGS = {"stream_weights": ["--candidates", "w = 1", "auto", "anneal auto → 1", "--pbdlib-seeds", "1"]}


class PaperRow(NamedTuple):
    """One row of a paper table: our value is metrics[key path] as mean ± std (or a single number);
    ``oracle``: the dotted path of the same reproductions' timing-oracle RMSE, shown beside it."""

    label: str
    paper: str
    key: str  # dotted path into metrics.json to a {"mean", "std"} dict or a number
    oracle: Optional[str] = None


#: tables of the paper with their numbers; (title, experiment, column names, rows per column)
PAPER_TABLES = [
    ("Table 1: RMSE [cm], synthetic dressing (option a)", "dressing", ("training set", "testing set"), [
        [PaperRow("only motor", "1.37 ± 0.21", "rmse_cm.only_motor.train", "timing_oracle_rmse_cm.only_motor.train"),
         PaperRow("only motor", "1.51 ± 0.16", "rmse_cm.only_motor.test", "timing_oracle_rmse_cm.only_motor.test")],
        [PaperRow("sensorimotor", "1.26 ± 0.31", "rmse_cm.sensorimotor.train",
                  "timing_oracle_rmse_cm.sensorimotor.train"),
         PaperRow("sensorimotor", "1.48 ± 0.21", "rmse_cm.sensorimotor.test",
                  "timing_oracle_rmse_cm.sensorimotor.test")],
    ]),
    ("Table 2: relative RMSE (eq. 20), shoe variant (b)", "shoe", ("training set", "testing set"), [
        [PaperRow("sensorimotor", "1.26 ± 0.45", "relative_rmse.sensorimotor.train",
                  "timing_oracle_relative_rmse.sensorimotor.train"),
         PaperRow("sensorimotor", "1.48 ± 0.47", "relative_rmse.sensorimotor.test",
                  "timing_oracle_relative_rmse.sensorimotor.test")],
        [PaperRow("TP model (a)", "2.69 ± 1.96", "relative_rmse.tp_a.train", "timing_oracle_relative_rmse.tp_a.train"),
         PaperRow("TP model (a)", "2.99 ± 1.65", "relative_rmse.tp_a.test", "timing_oracle_relative_rmse.tp_a.test")],
        [PaperRow("TP model (b)", "1.35 ± 0.49", "relative_rmse.tp_b.train", "timing_oracle_relative_rmse.tp_b.train"),
         PaperRow("TP model (b)", "2.23 ± 1.59", "relative_rmse.tp_b.test", "timing_oracle_relative_rmse.tp_b.test")],
    ]),
]


class Outcome(NamedTuple):
    name: str
    status: str  # "ok", "failed (exit N)", "missing"
    seconds: Optional[float]
    out: Path


def available(name: str) -> bool:
    return importlib.util.find_spec(f"experiments.{name}") is not None


def run_one(name: str, out: Path, quick: bool, seed: int) -> Outcome:
    """``python -m experiments.<name>`` in a child process, its output in ``out/log.txt``."""
    if not available(name):
        return Outcome(name, "missing", None, out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", f"experiments.{name}", "--out", str(out), "--seed", str(seed)]
    cmd += ["--quick"] if quick else FULL_ARGS.get(name, [])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    start = time.perf_counter()
    with open(out / "log.txt", "w") as log:
        code = subprocess.call(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    seconds = time.perf_counter() - start
    return Outcome(name, "ok" if code == 0 else f"failed (exit {code})", seconds, out)


def existing(name: str, out: Path) -> Outcome:
    """The outcome of an earlier run in ``out``: its metrics.json, run time from its ``seconds``."""
    path = out / "metrics.json"
    if not path.exists():
        return Outcome(name, "missing" if not available(name) else "not run", None, out)
    seconds = json.loads(path.read_text()).get("seconds")
    if isinstance(seconds, dict):
        seconds = seconds.get("total")
    return Outcome(name, "ok", float(seconds) if isinstance(seconds, (int, float)) else None, out)


def _lookup(metrics: dict, key: str):
    value = metrics
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def _format(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, dict) and "mean" in value:
        return f"{value['mean']:.2f} ± {value.get('std', 0.0):.2f}"
    if isinstance(value, (int, float)):
        return f"{value:.3g}"
    return str(value)


def _metrics(outcome: Outcome) -> Optional[dict]:
    path = outcome.out / "metrics.json"
    if outcome.status != "ok" or not path.exists():
        return None
    return json.loads(path.read_text())


def _machine() -> dict:
    import numpy
    import torch

    import torchhsmm

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "numpy": numpy.__version__, "torchhsmm": torchhsmm.__version__, "git_commit": git_commit()}


def claim_list(metrics: dict) -> List[Tuple[str, bool]]:
    """Every checked claim of an experiment: the booleans under ``claims`` and any other
    ``claims_<variant>`` key, nested groups flattened to dotted names (``s_shape.option_correct``).
    Numbers kept beside the claims (e.g. the R at which a variant catches up) are values, not claims."""
    out: List[Tuple[str, bool]] = []

    def walk(prefix: str, value) -> None:
        if isinstance(value, bool):
            out.append((prefix, value))
        elif isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)

    for key in sorted(k for k in metrics if k == "claims" or k.startswith("claims_")):
        walk("" if key == "claims" else key[len("claims_"):], metrics[key])
    return out


NO_REASON = "no reason recorded: the experiment's metrics.json has no claim_reasons entry for this claim"


class Claim(NamedTuple):
    """One checked claim of one experiment, as the index shows it."""

    experiment: str
    key: str     # dotted name (:func:`claim_list`)
    holds: bool
    name: str    # readable name from metrics.json["claim_names"], or the key
    reason: Optional[str]  # metrics.json["claim_reasons"], None when the experiment recorded none


def claims_of(name: str, metrics: dict) -> List[Claim]:
    """The claims of one experiment with their names and reasons (module docstring: the format)."""
    names, reasons = metrics.get("claim_names") or {}, metrics.get("claim_reasons") or {}
    return [Claim(name, key, holds, names.get(key, key), reasons.get(key)) for key, holds in claim_list(metrics)]


def _paper_tables(metrics: dict, outcomes: Sequence[Outcome]) -> List[str]:
    lines = []
    for title, name, columns, rows in PAPER_TABLES:
        m = metrics.get(name)
        if name not in metrics:
            title += f" ({name} not run)"
        elif m is None:
            title += f" ({name}: {next(o.status for o in outcomes if o.name == name)})"
        header = ["", *[f"paper: {c}" for c in columns], *[f"ours: {c}" for c in columns],
                  *[f"ours, timing oracle: {c}" for c in columns]]
        look = lambda key: _format(None if m is None or key is None else _lookup(m, key))  # noqa: E731
        body = [[row[0].label, *[r.paper for r in row], *[look(r.key) for r in row], *[look(r.oracle) for r in row]]
                for row in rows]
        lines += [f"### {title}", "", markdown_table(header, body), ""]
    lines += ["Timing oracle: the same model reproducing each demo along the demo's own Viterbi states and φ "
              "(its spatial error; the gap to our value is timing).", ""]
    return lines


def _summary(outcomes: Sequence[Outcome], claims: List[Claim]) -> List[str]:
    n_true = sum(c.holds for c in claims)
    ran = [o.name for o in outcomes if o.status == "ok"]
    other = [f"{o.name}: {o.status}" for o in outcomes if o.status != "ok"]
    lines = ["## Summary", "",
             f"**{n_true} of {len(claims)} claims hold, {len(claims) - n_true} are false**, over {len(ran)} of "
             f"{len(outcomes)} experiments run" + (f" ({'; '.join(other)})" if other else "") + ".", ""]
    rows = []
    for o in outcomes:
        mine = [c for c in claims if c.experiment == o.name]
        rows.append([o.name, len(mine), sum(c.holds for c in mine), sum(not c.holds for c in mine)])
    lines += [markdown_table(["experiment", "claims", "true", "false"], rows), ""]
    return lines


def _false_claims(claims: List[Claim]) -> List[str]:
    false = [c for c in claims if not c.holds]
    if not false:
        return ["### Why the false claims are false", "", "Every checked claim holds.", ""]
    lines = ["### Why the false claims are false", ""]
    lines += [f"- **{c.experiment}**, {c.name} (`{c.key}`): {c.reason or NO_REASON}" for c in false]
    return lines + [""]


def write_index(outcomes: Sequence[Outcome], root: Path, quick: bool, seconds: float) -> str:
    """results/index.md from the outcomes and each experiment's metrics.json / results.md / figures."""
    metrics = {o.name: _metrics(o) for o in outcomes}
    claims = [c for o in outcomes for c in claims_of(o.name, metrics.get(o.name) or {})]
    lines = [f"# Results{' (quick mode: small settings, not the paper protocol)' if quick else ''}", ""]
    lines += _summary(outcomes, claims)
    lines += ["### The paper's tables beside ours", ""]
    lines += [line.replace("### ", "#### ", 1) if line.startswith("### ") else line
              for line in _paper_tables(metrics, outcomes)]
    lines += _false_claims(claims)
    lines += ["## Experiments", "", markdown_table(
        ["experiment", "reproduces", "status", "run time [s]"],
        [[f"[{o.name}]({o.name}/results.md)" if o.status == "ok" else o.name, dict(EXPERIMENTS).get(o.name, ""),
          o.status, "–" if o.seconds is None else f"{o.seconds:.0f}"] for o in outcomes]), ""]
    lines += ["## Claims", ""]
    claim_rows = []
    for o in outcomes:
        mine = [c for c in claims if c.experiment == o.name]
        if mine:
            claim_rows += [[o.name, c.key, "" if c.name == c.key else c.name, "**true**" if c.holds else "**false**",
                            "" if c.holds else (c.reason or NO_REASON)] for c in mine]
        else:
            claim_rows.append([o.name, "–", "", "no claims recorded" if o.status == "ok" else o.status, ""])
    lines += [markdown_table(["experiment", "claim", "name", "holds", "why (false claims)"], claim_rows), ""]
    lines += ["## Each experiment's tables", ""]
    for o in outcomes:
        lines += [f"### {o.name}", ""]
        md = o.out / "results.md"
        if o.status == "ok" and md.exists():
            text = md.read_text().split("\n", 1)[-1].strip()  # drop its title
            text = ("\n" + text).replace("\n# ", "\n#### ").replace("\n## ", "\n#### ").strip()
            lines += [text, ""]
        elif o.status == "missing":
            lines += [f"`experiments/{o.name}.py` is not in this checkout.", ""]
        else:
            tail = (o.out / "log.txt").read_text().splitlines()[-15:] if (o.out / "log.txt").exists() else []
            lines += [f"{o.status}; last lines of `{o.name}/log.txt`:", "", "```", *tail, "```", ""]
        figures = sorted(o.out.glob("*.png")) if o.out.exists() else []
        if figures:
            lines += ["Figures: " + ", ".join(f"[{p.name}]({o.name}/{p.name})" for p in figures), ""]
    machine = _machine()
    lines += ["## Machine and versions", "", markdown_table(["", ""], [[k, v] for k, v in machine.items()]), "",
              f"Total run time {seconds:.0f} s.", ""]
    text = "\n".join(lines)
    root.mkdir(parents=True, exist_ok=True)
    (root / "index.md").write_text(text)
    (root / "index.json").write_text(json.dumps(
        {"quick": quick, "seconds": seconds, "paper_s": seconds, "machine": machine,
         "claims": {"total": len(claims), "true": sum(c.holds for c in claims),
                    "false": [{"experiment": c.experiment, "claim": c.key, "name": c.name, "why": c.reason}
                              for c in claims if not c.holds]},
         "experiments": {o.name: {"status": o.status, "seconds": o.seconds,
                                  "claims": (metrics.get(o.name) or {}).get("claims")} for o in outcomes}},
        indent=2))
    return text


#: where a full ``make paper`` records its run time (:func:`write_timing`)
TIMING_OUT = REPO / "benchmarks" / "results" / "paper.json"


def write_timing(path: Path, outcomes: Sequence[Outcome], seconds: float, quick: bool, load_before: float) -> dict:
    """``paper_s`` (the whole run, seconds) and each experiment's seconds and status, with the
    machine and its load average before and after (the machine may be shared), as JSON in ``path``."""
    out = {"paper_s": seconds, "quick": quick,
           "experiments_s": {o.name: o.seconds for o in outcomes},
           "status": {o.name: o.status for o in outcomes},
           "load_before": load_before, "load_after": os.getloadavg()[0], "machine": _machine()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    return out


def main(argv=None) -> List[Outcome]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="every experiment in its --quick mode (a smoke run)")
    p.add_argument("--only", default=None, help="comma-separated experiment names (default: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results"), help="results root (default results/)")
    p.add_argument("--index-only", action="store_true",
                   help="run nothing: rebuild index.md from the results already in --out (run times from metrics.json)")
    p.add_argument("--timing-out", type=Path, default=None,
                   help=f"write paper_s and the experiments' seconds here (default: {TIMING_OUT.relative_to(REPO)} "
                        "for a full run of every experiment, nothing otherwise)")
    args = p.parse_args(argv)
    names = [n for n, _ in EXPERIMENTS]
    if args.only:
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = [n for n in names if n not in dict(EXPERIMENTS)]
        if unknown:
            raise SystemExit(f"--only: unknown experiment(s) {unknown}; expected some of {[n for n, _ in EXPERIMENTS]}")
    start, load_before = time.perf_counter(), os.getloadavg()[0]
    if args.index_only:
        outcomes = [existing(name, args.out / name) for name in names]
        text = write_index(outcomes, args.out, args.quick, sum(o.seconds or 0.0 for o in outcomes))
        print(text)
        return outcomes
    outcomes = []
    bar = tqdm(names, desc="experiments", unit="exp")
    for name in bar:
        bar.set_postfix_str(name)
        outcome = run_one(name, args.out / name, args.quick, args.seed)
        outcomes.append(outcome)
        tqdm.write(f"{name}: {outcome.status}" + ("" if outcome.seconds is None else f" ({outcome.seconds:.0f} s)"))
    seconds = time.perf_counter() - start
    text = write_index(outcomes, args.out, args.quick, seconds)
    print(text)
    print(f"\nwrote {args.out / 'index.md'}")
    timing = args.timing_out or (TIMING_OUT if not args.quick and not args.only else None)
    if timing is not None:
        write_timing(timing, outcomes, seconds, args.quick, load_before)
        print(f"wrote {timing} (paper_s = {seconds:.0f} s)")
    return outcomes


if __name__ == "__main__":
    main(sys.argv[1:])
