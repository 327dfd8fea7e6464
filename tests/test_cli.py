"""python -m torchhsmm fit|reproduce on a small generated .npz (main(argv) in-process, one subprocess for -m)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchhsmm.__main__ import main
from torchhsmm.data import save_demos_npz

from test_skill import _reach_demos

REPO = Path(__file__).resolve().parents[1]
LABELS = ["reach A", "reach A", "stay-put #2", "reach A"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """4 demos in cm: three reaches and one that stays at its start because its target is out of
    reach (sensed 1 m away), with free-form labels."""
    demos = _reach_demos(n=4)
    x, s, b = demos.x.clone(), demos.s.clone(), demos.b.clone()
    x[2] = x[2, :1].expand_as(x[2]) + 1e-4 * torch.randn(x[2].shape, generator=torch.Generator().manual_seed(1),
                                                         dtype=x.dtype)
    far = torch.tensor([0.9, 0.6], dtype=x.dtype)
    s[2], b[2, 1] = far, far
    demos = demos._replace(x=x, s=s, b=b, labels=LABELS)
    path = tmp_path_factory.mktemp("data") / "my_reaches.npz"
    save_demos_npz(path, demos, length_unit="cm")
    return path


@pytest.fixture(scope="module")
def fitted(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "fit"
    metrics = main(["fit", str(data), "--states", "4", "--restarts", "2", "--horizon", "30", "--out", str(out)])
    return out, metrics


def test_fit_writes_the_skill_and_reports_per_label(fitted, capsys):
    out, metrics = fitted
    names = {p.name for p in out.iterdir()}
    assert {"skill.pt", "metrics.json", "results.md", "run.json", "states.png", "sequences.png",
            "reproductions.png"} <= names
    by_label = metrics["by_label"]
    assert list(by_label) == ["reach A", "stay-put #2"] and by_label["reach A"]["n"] == 3
    assert max(by_label["reach A"]["rmse_cm"]) < 10.0  # reaches of about 40 cm
    assert by_label["stay-put #2"]["demo_travel_cm"][0] < 0.1
    text = (out / "results.md").read_text()
    assert "| stay-put #2 | 1 |" in text and "dressing" not in text and "waiting" not in text
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["settings"]["states"] == 4 and saved["provenance"]["labels"] == LABELS


def test_refuses_another_runs_folder_and_overwrites_on_request(fitted, data, tmp_path):
    out, _ = fitted
    with pytest.raises(SystemExit, match="holds the results of another run .*pass --overwrite"):
        main(["fit", str(data), "--states", "2", "--out", str(out)])
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit, match="is not empty and holds no run of this command"):
        main(["fit", str(data), "--states", "2", "--out", str(foreign), "--overwrite"])
    assert (foreign / "notes.txt").read_text() == "mine"
    copy = tmp_path / "copy"
    main(["fit", str(data), "--states", "2", "--restarts", "1", "--no-reproduce", "--out", str(copy)])
    (copy / "extra.png").write_text("someone else's")
    with pytest.raises(SystemExit, match=r"holds files the earlier run did not write \(extra.png\)"):
        main(["fit", str(data), "--states", "2", "--out", str(copy), "--overwrite"])
    assert (copy / "skill.pt").is_file()  # nothing removed before the refusal
    (copy / "extra.png").unlink()
    main(["fit", str(data), "--states", "2", "--restarts", "1", "--no-reproduce", "--no-plots", "--out", str(copy),
          "--overwrite"])
    assert json.loads((copy / "run.json").read_text())["files"] == ["metrics.json", "skill.pt"]


def test_reproduce_in_a_demo_situation_and_a_new_one(fitted, data, tmp_path):
    out, metrics = fitted
    res = main(["reproduce", str(out / "skill.pt"), "--situation", str(data), "--demo", "1", "--horizon", "30",
                "--out", str(tmp_path / "r1")])
    # the same situation, start and policy settings as fit's own replay of demo 1 (the sensory
    # reading is constant in these demos), so the same RMSE
    assert res["rmse_cm"] == pytest.approx(metrics["demos"][1]["rmse_cm"], rel=1e-9)
    situation = tmp_path / "new_place.npz"
    R = np.array([[-1.0, 0.0], [0.0, -1.0]])
    np.savez(situation, start=np.array([0.0, 0.0]), A=np.stack([np.eye(2), R]), b=np.array([[0.0, 0.0], [45.0, 5.0]]),
             s=np.array([45.0, 5.0]), length_unit=np.array("cm"))
    res = main(["reproduce", str(out / "skill.pt"), "--situation", str(situation), "--steps", "120",
                "--out", str(tmp_path / "r2")])
    final = np.array(res["final_position_m"])
    assert np.linalg.norm(final - np.array([0.45, 0.05])) < 0.05  # reaches the new target, metres
    files = {p.name for p in (tmp_path / "r2").iterdir()}
    assert files == {"path.npz", "metrics.json", "reproduction.png", "run.json"}
    with np.load(tmp_path / "r2" / "path.npz") as f:
        assert f["x"].shape == (res["steps"], 2) and str(f["length_unit"]) == "m"


def test_bad_inputs_name_the_argument(fitted, data, tmp_path):
    out, _ = fitted
    with pytest.raises(SystemExit, match="pass --demo N with N in 0..3"):
        main(["reproduce", str(out / "skill.pt"), "--situation", str(data), "--out", str(tmp_path / "a")])
    bad = tmp_path / "bad.npz"
    np.savez(bad, start=np.zeros(3), A=np.stack([np.eye(2)] * 2), b=np.zeros((2, 2)), s=np.zeros(2))
    with pytest.raises(SystemExit, match=r"array 'start' has shape \(3,\); the skill expects \(2,\)"):
        main(["reproduce", str(out / "skill.pt"), "--situation", str(bad), "--out", str(tmp_path / "b")])
    with pytest.raises(SystemExit, match=r"error: path '.*nope.pt' is not a file"):
        main(["reproduce", str(tmp_path / "nope.pt"), "--situation", str(bad)])
    with pytest.raises(SystemExit):
        main(["fit", str(data)])  # --states is required
    with pytest.raises(SystemExit, match="n_states must be an int >= 1; got 0 .*flags: --states"):
        main(["fit", str(data), "--states", "0", "--out", str(tmp_path / "c")])
    with pytest.raises(SystemExit, match=r"error: .*missing\.npz"):
        main(["fit", str(tmp_path / "missing.npz"), "--states", "2", "--out", str(tmp_path / "d")])


def test_module_entry_point_help():
    env = {"PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-m", "torchhsmm", "fit", "--help"], capture_output=True, text=True,
                         cwd=REPO, env=env, timeout=120)
    assert out.returncode == 0 and "--states" in out.stdout and "--sigma-motor" in out.stdout
    assert "dressing" not in out.stdout
