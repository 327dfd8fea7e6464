"""`make docs`: the API reference builds from the docstrings without a warning (tools/build_docs.py)."""

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytest.importorskip("pdoc", reason="pdoc is not installed (the `docs` extra: pip install pdoc)")


def _builder():
    spec = importlib.util.spec_from_file_location("build_docs", REPO / "tools" / "build_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_api_reference_builds_without_warnings(tmp_path):
    builder = _builder()
    problems = builder.build(tmp_path)
    assert problems == []
    names = builder.modules()
    assert "torchhsmm.skill" in names and "torchhsmm.plot" in names and "torchhsmm.data.npz" in names
    for name in names:  # one page per module
        page = tmp_path.joinpath(*name.split(".")).with_suffix(".html")
        assert page.is_file(), name
    skill = (tmp_path / "torchhsmm" / "skill.html").read_text()
    assert "Skill.fit" in skill and ":meth:" not in skill.split("View Source")[0]
    assert "~torchhsmm." not in skill.split("View Source")[0]  # Sphinx's tilde resolved


def test_a_warning_fails_the_build(tmp_path, monkeypatch):
    """The filter drops only pdoc's NamedTuple annotation bug; any other warning is reported."""
    import warnings

    import pdoc

    builder = _builder()
    original = pdoc.pdoc

    def noisy(*modules, output_directory=None):
        warnings.warn("Error parsing type annotation ForwardRef('Tensor') for torchhsmm.skill.Skill.__init__. x")
        warnings.warn("Error parsing type annotation ForwardRef('Tensor') for torchhsmm.phase.PhaseModel.__init__. x")
        return original(*modules[:1], output_directory=output_directory)

    monkeypatch.setattr(pdoc, "pdoc", noisy)
    problems = builder.build(tmp_path)
    assert len(problems) == 1 and "Skill.__init__" in problems[0]
