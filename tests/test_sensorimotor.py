"""Tests of torchhsmm.sensorimotor: the task-parametrized sensorimotor HSMM (sec. 2.2, eq. 1)."""

import math

import pytest
import torch

from experiments.tasks.dressing import synthetic_dressing
from torchhsmm.hsmm import HSMM
from torchhsmm.sensorimotor import SensorimotorHSMM

F64 = torch.float64


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(11)


def rotation(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=F64)


def short_demos():
    """Synthetic dressing demos subsampled to 60-72 steps (every 4th sample) to keep EM fast."""
    demos = synthetic_dressing(3, 2, generator=torch.Generator().manual_seed(3)).demos
    return [(demos.demo(n).x[::4], demos.demo(n).s[::4]) for n in range(demos.n_demos)]


def test_one_identity_frame_is_the_plain_model():
    K, D = 4, 100
    data = short_demos()
    model = SensorimotorHSMM(K, 1, 2, 2, D)
    eye, zero = torch.eye(2, dtype=F64)[None], torch.zeros(1, 2, dtype=F64)
    ys = [model.observations(x, s, eye, zero) for x, s in data]
    raw = [torch.cat([x, s], -1) for x, s in data]
    for y, r in zip(ys, raw):
        torch.testing.assert_close(y, r, rtol=0, atol=1e-15)
    settings = dict(n_restarts=2, max_iter=15, verbose=False)
    fit = model.fit(ys, reg=model.regularisation(0.01, 0.02), generator=torch.Generator().manual_seed(0), **settings)
    plain = HSMM(K, 4, D, groups={"motor": [0, 1], "sensory": [2, 3]})
    ref = plain.fit(raw, reg={"motor": 0.01, "sensory": 0.02}, generator=torch.Generator().manual_seed(0), **settings)
    torch.testing.assert_close(fit.log_likelihood, ref.log_likelihood, rtol=1e-12, atol=1e-9)
    for name in ("log_init", "log_trans", "dur_mean", "dur_std", "means", "scale_tril"):
        torch.testing.assert_close(getattr(model, name), getattr(plain, name), rtol=1e-9, atol=1e-10)
    for y, r in zip(ys, raw):
        torch.testing.assert_close(model.log_prob(y), plain.log_prob(r), rtol=1e-12, atol=1e-9)
    assert model.dur_mean.min() > 1.0  # a real fit: segments of several steps


def test_observations_are_the_data_seen_from_every_frame(gen):
    model = SensorimotorHSMM(3, 2, 2, 3, 20)
    T = 6
    x = torch.randn(T, 2, generator=gen, dtype=F64)
    s = torch.randn(T, 3, generator=gen, dtype=F64)
    A = torch.stack([rotation(0.3) * 1.5, torch.tensor([[1.0, 0.4], [0.0, 0.8]], dtype=F64)])
    b = torch.randn(2, 2, generator=gen, dtype=F64)
    y = model.observations(x, s, A, b)
    assert y.shape == (T, 2 * 2 + 3)
    for j in range(2):
        torch.testing.assert_close(y[:, 2 * j:2 * j + 2], torch.linalg.solve(A[j], (x - b[j]).T).T, rtol=0, atol=1e-14)
    torch.testing.assert_close(y[:, 4:], s, rtol=0, atol=0)
    # time-varying frames (T, P, d, d) give the per-step projection
    At = A.expand(T, 2, 2, 2).clone()
    At[3] = torch.eye(2, dtype=F64)
    yt = model.observations(x, s, At, b.expand(T, 2, 2))
    torch.testing.assert_close(yt[3, :2], x[3] - b[0], rtol=0, atol=1e-15)
    torch.testing.assert_close(yt[[0, 1, 2, 4, 5]], y[[0, 1, 2, 4, 5]], rtol=0, atol=1e-14)
    # a batch of demos
    yb = model.observations(x.expand(4, T, 2), s.expand(4, T, 3), A.expand(4, 2, 2, 2), b.expand(4, 2, 2))
    torch.testing.assert_close(yb, y.expand(4, T, 7), rtol=0, atol=1e-14)


def test_motor_only_model_and_groups():
    model = SensorimotorHSMM(3, 2, 3, 0, 20)
    assert model.sensory_dims == [] and model.motor_dims == list(range(6))
    assert set(model.groups) == {"frame1", "frame2"}
    assert model.regularisation(0.01, 0.5) == {"frame1": 0.01, "frame2": 0.01}
    x = torch.zeros(5, 3, dtype=F64)
    y = model.observations(x, None, torch.eye(3, dtype=F64).expand(2, 3, 3), torch.ones(2, 3, dtype=F64))
    torch.testing.assert_close(y, -torch.ones(5, 6, dtype=F64), rtol=0, atol=0)
    with_sensory = SensorimotorHSMM(3, 2, 3, 2, 20)
    assert with_sensory.sensory_dims == [6, 7]
    assert with_sensory.regularisation(0.01, 0.5) == {"frame1": 0.01, "frame2": 0.01, "sensory": 0.5}


def test_frame_gaussians_are_the_blocks_of_the_emissions(gen):
    model = SensorimotorHSMM(2, 2, 2, 1, 10)
    L = torch.randn(2, 5, 5, generator=gen, dtype=F64).tril() * model.block_mask()
    L.diagonal(dim1=-2, dim2=-1).copy_(1.0 + torch.rand(2, 5, generator=gen, dtype=F64))
    model.scale_tril.copy_(L)
    model.means.copy_(torch.randn(2, 5, generator=gen, dtype=F64))
    means, covs = model.frame_gaussians()
    assert means.shape == (2, 2, 2) and covs.shape == (2, 2, 2, 2)
    full = L @ L.mT
    for j in range(2):
        torch.testing.assert_close(means[:, j], model.means[:, 2 * j:2 * j + 2], rtol=0, atol=0)
        torch.testing.assert_close(covs[:, j], full[:, 2 * j:2 * j + 2, 2 * j:2 * j + 2], rtol=0, atol=1e-15)
    # eq. 13: the sensory log-density alone
    s = torch.randn(4, 1, generator=gen, dtype=F64)
    var = full[:, 4, 4]
    ref = -0.5 * ((s - model.means[:, 4]) ** 2 / var + var.log() + math.log(2 * math.pi))
    torch.testing.assert_close(model.sensory_log_emissions(s), ref, rtol=0, atol=1e-13)


def test_bad_input_errors_name_the_argument():
    model = SensorimotorHSMM(3, 2, 2, 1, 20)
    x = torch.zeros(5, 2, dtype=F64)
    s = torch.zeros(5, 1, dtype=F64)
    A = torch.eye(2, dtype=F64).expand(2, 2, 2)
    b = torch.zeros(2, 2, dtype=F64)
    with pytest.raises(ValueError, match=r"x has shape \(5,\); expected \(\.\.\., T, 2\)"):
        model.observations(torch.zeros(5, dtype=F64), s, A, b)
    with pytest.raises(ValueError, match=r"x has shape \(5, 3\); expected \(\.\.\., T, 2\)"):
        model.observations(torch.zeros(5, 3, dtype=F64), s, A, b)
    with pytest.raises(ValueError, match=r"A has shape \(3, 2, 2\); expected \(\.\.\., 2, 2, 2\) for this model"):
        model.observations(x, s, torch.eye(2, dtype=F64).expand(3, 2, 2), torch.zeros(3, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"b has shape \(2, 3\); expected \(\.\.\., 2, 2\)"):
        model.observations(x, s, A, torch.zeros(2, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"A has shape \(2, 2, 3\); expected \(\.\.\., P, d, d\)"):
        model.observations(x, s, torch.zeros(2, 2, 3, dtype=F64), b)
    singular = A.clone()
    singular[1] = torch.tensor([[1.0, 2.0], [2.0, 4.0]], dtype=F64)
    with pytest.raises(ValueError, match=r"A\[1\] is singular or ill-conditioned"):
        model.observations(x, s, singular, b)
    with pytest.raises(ValueError, match=r"s has shape \(5, 2\); expected \(5,\) \+ \(1,\)"):
        model.observations(x, torch.zeros(5, 2, dtype=F64), A, b)
    with pytest.raises(ValueError, match=r"s has shape \(4, 1\); expected \(5,\) \+ \(1,\)"):
        model.observations(x, torch.zeros(4, 1, dtype=F64), A, b)
    with pytest.raises(ValueError, match=r"s has shape \(\); expected \(5,\) \+ \(1,\)"):
        model.observations(x, None, A, b)
    with pytest.raises(ValueError, match=r"this model has no sensory dimensions"):
        SensorimotorHSMM(3, 2, 2, 0, 20).sensory_log_emissions(s)
    for kwargs, pattern in ((dict(n_frames=0), r"n_frames must be an int >= 1; got 0"),
                            (dict(motor_dim=2.0), r"motor_dim must be an int >= 1; got 2.0"),
                            (dict(sensory_dim=-1), r"sensory_dim must be an int >= 0; got -1")):
        args = dict(n_states=3, n_frames=2, motor_dim=2, sensory_dim=1, max_duration=20)
        args.update(kwargs)
        with pytest.raises(ValueError, match=pattern):
            SensorimotorHSMM(**args)


@pytest.mark.parametrize("velocity", [False, True])
def test_motor_observations_is_the_projection_of_observations(gen, velocity):
    # the one copy of eq. 1's projection: observations (checked) and the policy's tick call it
    model = SensorimotorHSMM(3, 2, 2, 1, 20, velocity=velocity)
    T = 5
    x = torch.randn(T, 2, generator=gen, dtype=F64)
    v = torch.randn(T, 2, generator=gen, dtype=F64)
    s = torch.randn(T, 1, generator=gen, dtype=F64)
    A = torch.stack([rotation(0.7) * 0.9, torch.tensor([[1.0, 0.4], [0.0, 0.8]], dtype=F64)])
    b = torch.randn(2, 2, generator=gen, dtype=F64)
    y = model.observations(x, s, A, b, v=v if velocity else None)
    xi = model.motor_observations(x, A, b, v if velocity else None)
    assert torch.equal(y[:, :-1], xi)
    for j in range(2):  # frame j's block: A_j⁻¹ (x − b_j), then A_j⁻¹ v (rotated, not translated)
        D = model.frame_dim
        torch.testing.assert_close(xi[:, D * j:D * j + 2], torch.linalg.solve(A[j], (x - b[j]).T).T, rtol=0, atol=1e-14)
        if velocity:
            torch.testing.assert_close(xi[:, D * j + 2:D * j + 4], torch.linalg.solve(A[j], v.T).T, rtol=0, atol=1e-14)
    # one tick, as the policy calls it: (1, d) data, (P, d, d) frames
    one = model.motor_observations(x[2:3], A, b, v[2:3] if velocity else None)[0]
    assert torch.equal(one, xi[2])


def test_the_model_is_an_hsmm_with_its_buffers():
    model = SensorimotorHSMM(3, 2, 2, 1, 20)
    plain = HSMM(3, 5, 20, groups=model.groups, covariance="block")
    assert isinstance(model, HSMM) and not hasattr(model, "hsmm")
    assert list(model.state_dict()) == list(plain.state_dict())  # no "hsmm." prefix: the same buffers
    assert model.n_dims == 5 and model.max_duration == 20 and model.covariance == "block"


def test_readable_reprs_of_the_model_and_the_fit():
    model = SensorimotorHSMM(3, 2, 2, 0, 300)
    demos = synthetic_dressing(2, 1, generator=torch.Generator().manual_seed(3)).demos
    assert repr(model) == "SensorimotorHSMM(K=3, frames=2, d=2, sensory=0, velocity=False, Dmax=300, end=False)"
    assert repr(HSMM(2, 3, 9)) == "HSMM(K=2, n_dims=3, Dmax=9, covariance='full', end=False)"
    res = model.fit(demos, n_restarts=2, max_iter=3, init="bins", generator=torch.Generator().manual_seed(0))
    text = repr(res)
    assert text.startswith(f"FitResult(restarts=2, best={res.best}, log_likelihood=") and "K=3, n_dims=4" in text
    assert len(text) < 300 and "tensor" not in text  # a summary, not the tensors
    assert repr(model).endswith("end=True)")  # fit learns an end event by default
