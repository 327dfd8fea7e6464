"""Tests of torchhsmm.phase: relative time φ, its run-time schedule and GMR on φ (sec. 2.3, eq. 2-4)."""

import pytest
import torch

from torchhsmm.phase import PhaseModel, fit_phase, gmr, phase_schedule, relative_time, static_targets
from torchhsmm.sensorimotor import SensorimotorHSMM

F64 = torch.float64


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(7)


def random_spd(generator, *shape):
    d = shape[-1]
    M = torch.randn(*shape, generator=generator, dtype=F64)
    return M @ M.mT / d + 0.2 * torch.eye(d, dtype=F64)


# ------------------------------------------------------------------------------ relative time


def test_relative_time_runs_from_minus_one_to_one_in_every_segment():
    path = torch.tensor([2, 2, 2, 0, 5, 5, 1, 1, 1, 1, 2])
    phi = relative_time(path)
    expected = [-1.0, 0.0, 1.0, 0.0, -1.0, 1.0, -1.0, -1 / 3, 1 / 3, 1.0, 0.0]  # one-step runs get 0
    torch.testing.assert_close(phi, torch.tensor(expected, dtype=F64), rtol=0, atol=1e-15)
    assert phi.dtype == F64


def test_relative_time_of_one_long_segment_is_a_linspace():
    phi = relative_time(torch.zeros(37, dtype=torch.int64))
    torch.testing.assert_close(phi, torch.linspace(-1, 1, 37, dtype=F64), rtol=0, atol=1e-15)


def test_relative_time_bad_input():
    with pytest.raises(ValueError, match=r"path must be a non-empty 1-D tensor of states; got shape \(0,\)"):
        relative_time(torch.zeros(0, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"path must be a non-empty 1-D tensor of states; got shape \(2, 3\)"):
        relative_time(torch.zeros(2, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"path must be a non-empty 1-D tensor"):
        relative_time([0, 0, 1])


# ------------------------------------------------------------------------------ run-time schedule


def test_schedule_continues_the_current_segment_from_elapsed_over_expected():
    expected = torch.tensor([4.0, 5.0, 6.0, 5.0], dtype=F64)
    states = torch.tensor([3, 3, 3, 1, 1, 1, 1, 2, 2])
    phi = phase_schedule(states, expected, elapsed=2)
    want = [
        -1 + 2 * 2 / 4, -1 + 2 * 3 / 4, -1 + 2 * 4 / 4,  # current segment: τ = 2, 3, 4 of ℓ = expected[3] = 5
        -1.0, -1 / 3, 1 / 3, 1.0,  # a future segment: its planned length 4
        -1.0, -1 + 2 / 5,  # cut by the horizon: ℓ = max(expected[2] = 6, 2 planned)
    ]
    torch.testing.assert_close(phi, torch.tensor(want, dtype=F64), rtol=0, atol=1e-15)


def test_schedule_without_elapsed_starts_a_new_segment():
    expected = torch.tensor([4.0, 3.0], dtype=F64)
    states = torch.tensor([0, 0, 0, 1, 1])
    phi = phase_schedule(states, expected)
    # first run: planned length 3; last run cut by the horizon: ℓ = max(3, 2) = 3
    torch.testing.assert_close(phi, torch.tensor([-1.0, 0.0, 1.0, -1.0, 0.0], dtype=F64), rtol=0, atol=1e-15)


def test_schedule_is_clipped_and_one_step_segments_get_zero():
    expected = torch.tensor([3.0, 1.0, 10.0], dtype=F64)
    # overdue current segment: τ = 4, 5 > ℓ - 1 = 2 would give φ = 3, 5
    phi = phase_schedule(torch.tensor([0, 0]), expected, elapsed=4)
    torch.testing.assert_close(phi, torch.tensor([1.0, 1.0], dtype=F64), rtol=0, atol=0)
    # a single run continuing the current segment uses the expected length, not the horizon
    phi = phase_schedule(torch.tensor([2, 2, 2]), expected, elapsed=0)
    torch.testing.assert_close(phi, torch.tensor([-1.0, -1 + 2 / 9, -1 + 4 / 9], dtype=F64), rtol=0, atol=1e-15)
    # a planned one-step segment in the middle, and a current state whose expected length is 1
    phi = phase_schedule(torch.tensor([1, 0, 2, 2]), expected, elapsed=0)
    assert float(phi[0]) == 0.0 and float(phi[1]) == 0.0
    assert bool((phi >= -1).all() and (phi <= 1).all())


# ------------------------------------------------------------------------------ GMR


def test_gmr_with_one_state_is_gaussian_conditioning(gen):
    P, d, H = 2, 3, 7
    loc = torch.randn(1, P, 1 + d, generator=gen, dtype=F64)
    cov = random_spd(gen, 1, P, 1 + d, 1 + d)
    phase = PhaseModel(loc, cov, torch.tensor([10.0], dtype=F64))
    phi = torch.linspace(-1, 1, H, dtype=F64)
    mean, covariance = gmr(phase, torch.zeros(H, dtype=torch.int64), phi)
    assert mean.shape == (H, P, d) and covariance.shape == (H, P, d, d)
    for j in range(P):
        mu_phi, mu_o = loc[0, j, 0], loc[0, j, 1:]
        s_pp, s_op, s_oo = cov[0, j, 0, 0], cov[0, j, 1:, 0], cov[0, j, 1:, 1:]
        for h in range(H):
            # eq. 3 and eq. 4 with a scalar φ block
            torch.testing.assert_close(mean[h, j], mu_o + s_op / s_pp * (phi[h] - mu_phi), rtol=0, atol=1e-13)
            torch.testing.assert_close(covariance[h, j], s_oo - torch.outer(s_op, s_op) / s_pp, rtol=0, atol=1e-13)


def test_gmr_picks_each_steps_state(gen):
    K, P, d = 3, 2, 2
    phase = PhaseModel(torch.randn(K, P, 1 + d, generator=gen, dtype=F64), random_spd(gen, K, P, 1 + d, 1 + d),
                       torch.ones(K, dtype=F64))
    states = torch.tensor([2, 0, 0, 1])
    phi = torch.tensor([0.3, -1.0, 0.5, 1.0], dtype=F64)
    mean, cov = gmr(phase, states, phi)
    for h in range(4):
        one = PhaseModel(phase.loc[states[h]][None], phase.cov[states[h]][None], phase.counts[:1])
        m1, c1 = gmr(one, torch.zeros(1, dtype=torch.int64), phi[h:h + 1])
        torch.testing.assert_close(mean[h], m1[0], rtol=0, atol=1e-14)
        torch.testing.assert_close(cov[h], c1[0], rtol=0, atol=1e-14)


# ------------------------------------------------------------------------------ fitting on φ


def linear_model():
    """K = 3, P = 2, d = 2, one sensory dim that identifies the state (0 → s = 0, 1 → s = 10);
    state 2 (s = 100) is never visited."""
    m = SensorimotorHSMM(3, 2, 2, 1, 80)
    h = m
    h.log_init.copy_(torch.tensor([0.5, 0.5, 0.0], dtype=F64).log())
    inf = float("-inf")
    h.log_trans.copy_(torch.tensor([[inf, 0.0, inf], [0.0, inf, inf], [0.0, inf, inf]], dtype=F64))
    h.dur_mean.copy_(torch.tensor([25.0, 25.0, 25.0], dtype=F64))
    h.dur_std.copy_(torch.tensor([10.0, 10.0, 10.0], dtype=F64))
    means = torch.zeros(3, 5, dtype=F64)
    means[:, 4] = torch.tensor([0.0, 10.0, 100.0], dtype=F64)
    h.means.copy_(means)
    h.scale_tril.copy_(torch.diag(torch.tensor([5.0, 5.0, 5.0, 5.0, 0.1], dtype=F64)).expand(3, 5, 5))
    return m


# per state: intercept (P, d) and slope (P, d) of ξ⁽ʲ⁾ = a + c φ
INTERCEPT = torch.tensor([[[1.0, -2.0], [0.5, 0.0]], [[-1.0, 3.0], [2.0, 1.0]]], dtype=F64)
SLOPE = torch.tensor([[[0.4, 0.1], [-0.3, 0.2]], [[0.0, -0.5], [0.25, 0.6]]], dtype=F64)


def linear_demos(lengths):
    """Demos alternating states 0, 1, ... with ξ exactly linear in φ inside each segment: φ =
    linspace(−1, 1, ℓ) in complete segments, and in each demo's last (cut) segment the clock of
    its state's mean complete length ℓ̄, −1 + 2τ/(ℓ̄ − 1) held at 1 (what fit_phase assumes)."""
    complete = {}
    for segs in lengths:
        for i, ell in enumerate(segs[:-1]):
            complete.setdefault(i % 2, []).append(ell)
    ys, paths = [], []
    for segs in lengths:
        parts, path = [], []
        for i, ell in enumerate(segs):
            k = i % 2
            phi = torch.linspace(-1, 1, ell, dtype=F64)
            if i == len(segs) - 1:
                mean = sum(complete[k]) / len(complete[k])
                phi = (-1 + 2 * torch.arange(ell, dtype=F64) / (mean - 1)).clamp(max=1.0)
            xi = INTERCEPT[k] + SLOPE[k] * phi[:, None, None]  # (ℓ, P, d)
            s = torch.full((ell, 1), 10.0 * k, dtype=F64)
            parts.append(torch.cat([xi.flatten(-2), s], -1))
            path.append(torch.full((ell,), k))
        ys.append(torch.cat(parts))
        paths.append(torch.cat(path))
    return ys, paths


def test_fit_phase_recovers_a_line_in_phi():
    model = linear_model()
    ys, paths = linear_demos([(20, 25, 18), (30, 15), (22, 27, 31)])
    for y, path in zip(ys, paths):  # the segmentation fit_phase will use
        assert torch.equal(model.viterbi(y).path, path)
    reg = 1e-3
    phase = fit_phase(model, ys, reg=reg, reg_phase=0.0)
    assert phase.loc.shape == (3, 2, 3) and phase.cov.shape == (3, 2, 3, 3)
    # the clock: mean complete run lengths (each demo's last run left out); state 2 is never visited
    torch.testing.assert_close(phase.durations, torch.stack([torch.tensor((20 + 30 + 22) / 3, dtype=F64),
                                                             torch.tensor((25 + 27) / 2, dtype=F64),
                                                             model.dur_mean[2]]))
    torch.testing.assert_close(phase.counts, torch.tensor([20 + 18 + 30 + 22 + 31, 25 + 15 + 27, 0], dtype=F64))
    phi = torch.linspace(-1, 1, 9, dtype=F64)
    for k in (0, 1):
        mean, cov = gmr(phase, torch.full((9,), k), phi)
        torch.testing.assert_close(mean, INTERCEPT[k] + SLOPE[k] * phi[:, None, None], rtol=0, atol=1e-12)
        # exactly linear data: conditioning on φ leaves only the regularisation
        torch.testing.assert_close(cov, reg ** 2 * torch.eye(2, dtype=F64).expand(9, 2, 2, 2), rtol=0, atol=1e-12)


def test_fit_phase_regularised_phi_shrinks_the_slope_by_the_ridge_factor():
    model = linear_model()
    ys, paths = linear_demos([(20, 25, 18), (30, 15)])
    reg_phase = 0.2
    phase = fit_phase(model, ys, reg=1e-3, reg_phase=reg_phase)
    phi_all, z = torch.cat([relative_time(p) for p in paths]), torch.cat(paths)
    # each demo's last run is on the clock of its state's complete runs (20 + 30 and 25 steps)
    phi_all[20 + 25:63] = (-1 + 2 * torch.arange(18, dtype=F64) / 24).clamp(max=1.0)
    phi_all[63 + 30:] = (-1 + 2 * torch.arange(15, dtype=F64) / 24).clamp(max=1.0)
    for k in (0, 1):
        var = phi_all[z == k].var(unbiased=False)
        slope = phase.cov[k, :, 1:, 0] / phase.cov[k, :, :1, 0]
        torch.testing.assert_close(slope, SLOPE[k] * var / (var + reg_phase ** 2), rtol=1e-12, atol=1e-14)


def test_fit_phase_unvisited_state_keeps_its_spatial_gaussian():
    model = linear_model()
    ys, _ = linear_demos([(20, 25, 18)])
    phase = fit_phase(model, ys)
    means, covs = model.frame_gaussians()
    torch.testing.assert_close(phase.loc[2, :, 0], torch.zeros(2, dtype=F64), rtol=0, atol=0)
    torch.testing.assert_close(phase.cov[2, :, 0, 0], torch.full((2,), 1 / 3, dtype=F64), rtol=0, atol=0)
    torch.testing.assert_close(phase.loc[2, :, 1:], means[2], rtol=0, atol=0)
    torch.testing.assert_close(phase.cov[2, :, 1:, 1:], covs[2], rtol=0, atol=0)
    torch.testing.assert_close(phase.cov[2, :, 1:, 0], torch.zeros(2, 2, dtype=F64), rtol=0, atol=0)
    # without φ, static targets are the state's frame Gaussians
    loc, cov = static_targets(model, torch.tensor([2, 0]))
    torch.testing.assert_close(loc, means[[2, 0]], rtol=0, atol=0)
    torch.testing.assert_close(cov, covs[[2, 0]], rtol=0, atol=0)


def test_fit_phase_bad_input():
    with pytest.raises(ValueError, match=r"ys is empty"):
        fit_phase(linear_model(), [])



def test_schedule_and_gmr_bad_input(gen):
    expected = torch.tensor([4.0, 5.0], dtype=F64)
    with pytest.raises(ValueError, match=r"states must be a non-empty 1-D integer tensor; got a torch.float64 tensor"):
        phase_schedule(torch.zeros(3, dtype=F64), expected)
    with pytest.raises(ValueError, match=r"states must be a non-empty 1-D integer tensor; got a torch.int64 tensor of shape \(0,\)"):
        phase_schedule(torch.zeros(0, dtype=torch.int64), expected)
    with pytest.raises(ValueError, match=r"expected must be a 1-D float tensor of expected durations \(K,\); got a torch.int64"):
        phase_schedule(torch.zeros(3, dtype=torch.int64), torch.tensor([4, 5]))
    with pytest.raises(ValueError, match=r"states must lie in 0..1 \(expected has 2 durations\); got values in 0..2"):
        phase_schedule(torch.tensor([0, 2]), expected)
    with pytest.raises(ValueError, match=r"elapsed must be None or an int >= 0; got -1"):
        phase_schedule(torch.tensor([0, 1]), expected, elapsed=-1)
    phase = PhaseModel(torch.zeros(2, 1, 3, dtype=F64), random_spd(gen, 2, 1, 3, 3), torch.ones(2, dtype=F64))
    with pytest.raises(ValueError, match=r"states must lie in 0..1 for a PhaseModel of 2 states; got values in 0..3"):
        gmr(phase, torch.tensor([0, 3]), torch.zeros(2, dtype=F64))
    with pytest.raises(ValueError, match=r"phi has shape \(3,\); expected \(2,\) like states"):
        gmr(phase, torch.tensor([0, 1]), torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"states must be a 1-D integer tensor; got a torch.float64 tensor of shape \(2,\)"):
        gmr(phase, torch.zeros(2, dtype=F64), torch.zeros(2, dtype=F64))


def test_a_final_hold_is_not_part_of_the_run_length():
    """A demo's last run: a motion of 30 steps, then a hold of 20 until the recording stops."""
    from torchhsmm.phase import _motion_length, run_durations

    path = torch.cat([torch.zeros(20, dtype=torch.long), torch.ones(50, dtype=torch.long)])
    ramp = torch.cat([torch.zeros(20), torch.linspace(0, 1, 30), torch.ones(20)]).to(F64)
    xi = torch.stack([ramp, 0.5 * ramp], -1)
    moving = _motion_length(xi, path)
    assert 28 <= moving <= 31  # the hold is cut off (up to the 5 % tolerance of the final approach)
    durations = run_durations([path], torch.tensor([7.0, 9.0, 11.0], dtype=F64), [moving])
    # state 0's run is complete: its length; state 1 only ends demos: its motion; state 2: fallback
    torch.testing.assert_close(durations, torch.tensor([20.0, float(moving), 11.0], dtype=F64))
    assert torch.equal(run_durations([path], torch.tensor([7.0, 9.0, 11.0], dtype=F64))[1], torch.tensor(50.0, dtype=F64))
