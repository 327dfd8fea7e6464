"""torchhsmm.plot: draws what it is given, checks shapes, and keeps matplotlib out of the imports."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def test_library_import_does_not_load_matplotlib():
    code = "import sys, torchhsmm, torchhsmm.plot, torchhsmm.skill; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         env={"PYTHONPATH": str(REPO)}, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.fixture
def ax():
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    yield ax
    plt.close(fig)


def test_ellipse_axes_follow_the_covariance(ax):
    from torchhsmm import plot

    cov = np.array([[4.0, 0.0], [0.0, 1.0]])
    plot.ellipse(ax, [1.0, 2.0], cov, n_std=2.0)
    patch = ax.patches[0]
    assert patch.center == (1.0, 2.0)
    assert sorted([patch.width, patch.height]) == pytest.approx([4.0, 8.0])  # 2 · 2σ with σ = 1 and 2
    with pytest.raises(ValueError, match=r"mean has shape \(3,\) and cov \(2, 2\); expected \(2,\) and \(2, 2\)"):
        plot.ellipse(ax, [0.0, 0.0, 0.0], cov)


def test_gaussians_sequences_and_key(ax):
    from torchhsmm import plot

    means = torch.tensor([[0.0, 0.0, 5.0], [1.0, 1.0, 5.0]], dtype=torch.float64)
    covs = torch.eye(3, dtype=torch.float64).expand(2, 3, 3) * 0.01
    plot.gaussians(ax, means, covs, dims=(0, 2), alpha=[0.1, 0.9])
    assert len(ax.patches) == 2 and [t.get_text() for t in ax.texts] == ["0", "1"]
    assert ax.patches[1].get_alpha() == pytest.approx(0.9)
    with pytest.raises(ValueError, match=r"dims must be two indices in 0..2; got \[0, 3\]"):
        plot.gaussians(ax, means, covs, dims=(0, 3))
    with pytest.raises(ValueError, match=r"covs has shape \(2, 2, 2\); expected \(2, 3, 3\) like means"):
        plot.gaussians(ax, means, covs[:, :2, :2])
    ax.clear()
    plot.state_sequences(ax, [torch.tensor([0, 0, 1, 1, 1, 2]), torch.tensor([0, 2, 2, -1])], dt=0.5,
                         names=["a", "b"])
    bars = ax.collections
    assert len(bars) == 2 and len(bars[0].get_paths()) == 3 and len(bars[1].get_paths()) == 2
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["state 0", "state 1", "state 2"]
    assert ax.get_xlim() == (0.0, 3.0)  # 6 steps of 0.5 s
    with pytest.raises(ValueError, match="paths is empty"):
        plot.state_sequences(ax, [])


def test_reproduction_and_forward_variable(ax):
    from torchhsmm import plot

    x = torch.linspace(0, 1, 10, dtype=torch.float64)[:, None].expand(10, 2)
    plot.reproduction(ax, x, demos=[x + 0.1], b=torch.zeros(2, 2), s=torch.ones(2), unit="cm")
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["demonstrations", "reproduction", "start", "sensory reading"]
    assert ax.get_xlabel() == "x1 [cm]"
    ax.clear()
    plot.forward_variable(ax, torch.arange(4) * 0.01, torch.full((4, 3), 1 / 3))
    assert len(ax.lines) == 3
    with pytest.raises(ValueError, match=r"probs has shape \(3, 3\); expected \(4, K\) like t"):
        plot.forward_variable(ax, torch.arange(4), torch.ones(3, 3))
    with pytest.raises(ValueError, match="n_states must be an int >= 1; got 0"):
        plot.state_colors(0)
