"""Shared output of the benchmark scripts: a markdown table on stdout and a JSON file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Sequence


def report(rows: Iterable[Sequence[str]], results: dict, path, header=("measure", "value", "note")) -> None:
    """Print ``rows`` as a markdown table under ``header`` and write ``results`` to ``path`` (JSON)."""
    print("| " + " | ".join(header) + " |\n|" + "|".join("---" for _ in header) + "|")
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {path}")
