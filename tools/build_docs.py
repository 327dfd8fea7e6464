"""Build the API reference from the docstrings with pdoc: ``make docs`` (or ``python tools/build_docs.py [OUT]``).

Writes HTML to ``docs/`` (git-ignored build output), one page per public module of ``torchhsmm``,
Google-style sections ("Args:", "Returns:") and reST roles rendered, math through MathJax. Every
warning pdoc issues fails the build, except one known pdoc bug: for a ``NamedTuple`` defined under
``from __future__ import annotations`` pdoc evaluates the generated ``__init__``'s annotations in
the wrong namespace and warns "Error parsing type annotation ... for X.__init__"
(https://github.com/mitmproxy/pdoc/issues/765); those are dropped only when X is a NamedTuple.

Two adaptations to our docstrings: Sphinx's ``:class:`~a.b.C``` (show the last name) becomes
``:class:`a.b.C``` (pdoc keeps the tilde as text), and the modules are listed explicitly
(``torchhsmm.__all__`` names classes, which would hide the submodules).
"""

from __future__ import annotations

import importlib
import pkgutil
import re
import sys
import warnings
from pathlib import Path
from typing import List

REPO = Path(__file__).resolve().parents[1]
SKIP = {"torchhsmm.__main__", "torchhsmm._checks"}  # the command line (documented in the README) and a private helper
NAMEDTUPLE_BUG = re.compile(r"Error parsing type annotation .* for (?P<owner>[\w.]+)\.__init__\.")


def modules() -> List[str]:
    """Every public module of the package, sorted (``torchhsmm`` first)."""
    import torchhsmm

    names = ["torchhsmm"]
    for info in pkgutil.walk_packages(torchhsmm.__path__, "torchhsmm."):
        if info.name not in SKIP and not info.name.rsplit(".", 1)[-1].startswith("_"):
            names.append(info.name)
    return names


def _is_namedtuple(qualified: str) -> bool:
    module, _, name = qualified.rpartition(".")
    try:
        obj = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError):
        return False
    return isinstance(obj, type) and issubclass(obj, tuple) and hasattr(obj, "_fields")


def build(out: Path) -> List[str]:
    """Write the HTML to ``out``; returns the warnings (empty for a clean build)."""
    import pdoc
    import pdoc.docstrings
    import pdoc.render

    rst = pdoc.docstrings.rst
    tilde = re.compile(r"(:(?:class|func|meth|mod|attr|data|exc|obj):`)~")

    def rst_without_tilde(contents, source_file):
        return rst(tilde.sub(r"\1", contents), source_file)

    pdoc.docstrings.rst = rst_without_tilde
    pdoc.docstrings.convert.cache_clear()
    try:
        pdoc.render.configure(docformat="google", math=True, show_source=True)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            pdoc.pdoc(*modules(), output_directory=out)
    finally:
        pdoc.docstrings.rst = rst
    problems = []
    for w in caught:
        match = NAMEDTUPLE_BUG.search(str(w.message))
        if match and _is_namedtuple(match["owner"]):
            continue
        problems.append(f"{w.category.__name__}: {w.message}")
    return problems


def main(argv=None) -> int:
    out = Path(argv[0]) if argv else REPO / "docs"
    problems = build(out)
    for p in problems:
        print(p, file=sys.stderr)
    print(f"API reference: {out / 'index.html'} ({len(modules())} modules, {len(problems)} warnings)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
