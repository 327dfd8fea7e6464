"""The generated skill-structure task (experiments.tasks.structure): the paper's sizes and frames."""

import pytest
import torch

from experiments.tasks.structure import GROUPS, observations, regularisation, structure_demos, structure_model


@pytest.mark.parametrize("n, n_hand", [(5, 3), (8, 5), (10, 6)])
def test_sizes_match_the_paper(n, n_hand):
    demos = structure_demos(n, seed=3)
    assert len(demos) == n and sum(d.handover for d in demos) == n_hand
    assert sum(d.x.shape[0] for d in demos) == 196 * n  # 980 points for five demos
    y = observations(demos[0])
    assert y.shape == (demos[0].x.shape[0], 15)


def test_observations_rotate_velocities_and_translate_positions():
    d = structure_demos(5, seed=1)[0]
    y = observations(d)
    assert torch.allclose(y[:, 0:3], d.x) and torch.allclose(y[:, 3:6], d.v)  # global frame
    assert torch.allclose(y[:, 6:9], (d.x - d.hand) @ d.A)  # ξ = Aᵀ (x − b) for a rotation
    assert torch.allclose(y[:, 9:12], d.v @ d.A)  # velocity rotated, not translated
    assert torch.allclose(y[:, 12:15], d.hand)


def test_handover_ends_just_above_the_hand_and_is_deterministic():
    demos = structure_demos(5, seed=2)
    for d in demos:
        if d.handover:
            offset = d.x[-1] - d.hand[-1]
            assert torch.allclose(offset, torch.tensor([0.0, 0.0, 0.08], dtype=torch.float64), atol=0.02)
        else:  # the periodic demos' person stays about 1 m away
            assert (d.x - d.hand).norm(dim=-1).min() > 0.6
    again = structure_demos(5, seed=2)
    assert all(torch.equal(a.x, b.x) for a, b in zip(demos, again))


def test_model_groups_and_regularisation():
    m = structure_model(6, 60)
    assert m.groups == GROUPS and m.covariance == "block"
    var = m._reg_variance(regularisation(0.01, 0.05, 0.2))
    assert torch.allclose(var[[0, 1, 2, 6, 7, 8]], torch.full((6,), 1e-4, dtype=torch.float64))
    assert torch.allclose(var[[3, 4, 5, 9, 10, 11]], torch.full((6,), 0.05 ** 2, dtype=torch.float64))
    assert torch.allclose(var[12:], torch.full((3,), 0.04, dtype=torch.float64))
    with pytest.raises(ValueError, match="n_demos must be one of"):
        structure_demos(6)
