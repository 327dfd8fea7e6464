"""Every script in examples/ runs (small sizes), and what it prints holds."""

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = {"reach_own_data.py"}


def _load(name):
    spec = importlib.util.spec_from_file_location(name.removesuffix(".py"), REPO / "examples" / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_example_is_tested():
    assert {p.name for p in (REPO / "examples").glob("*.py")} == EXAMPLES


def test_reach_own_data(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    result = _load("reach_own_data.py").main(quick=True, out=tmp_path)
    printed = capsys.readouterr().out
    assert result["identical_after_load"] is True
    assert (tmp_path / "skill.pt").is_file() and (tmp_path / "reach.png").is_file()
    # the new situation (target outside the demos' range): reached within 2 cm, via the approach point
    assert result["closest_distance_cm"] < 2.0 and result["approach_distance_cm"] < 3.0
    assert "Skill(SensorimotorHSMM(K=4" in printed and "metres after conversion" in printed


def test_readme_library_section_runs(tmp_path, monkeypatch, capsys):
    """The README's library code block is the example with every name defined: it runs as written."""
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    text = (REPO / "README.md").read_text()
    section = text[text.index("## The library"):]
    code = section[section.index("```python") + len("```python"):]
    code = code[: code.index("```")]
    monkeypatch.chdir(tmp_path)  # the block saves reach_skill.pt in the working folder
    monkeypatch.syspath_prepend(str(REPO))  # for `from examples.reach_own_data import record_demos`
    exec(compile(code, "README.md", "exec"), {"__name__": "readme"})
    assert (tmp_path / "reach_skill.pt").is_file()
    assert "Skill(SensorimotorHSMM(K=6" in capsys.readouterr().out
