"""Inputs a new user got wrong or misleading answers for (issue 15 §4), each now a clear error
or warning naming the argument. Reproduced the way they were met: data built by hand, a list
where a tensor goes, readings in centimetres."""

import warnings

import pytest
import torch

from experiments.tasks.dressing import synthetic_dressing
from torchhsmm.data import Demos, validate_demos
from torchhsmm.hsmm import HSMM
from torchhsmm.phase import fit_phase
from torchhsmm.policy import PointMass, ReplanningPolicy, rollout
from torchhsmm.sensorimotor import SensorimotorHSMM

F64 = torch.float64


@pytest.fixture(scope="module")
def fitted():
    """A small sensorimotor model (K = 5) of 3 dressing + 2 waiting demos (as in test_policy)."""
    data = synthetic_dressing(3, 2, generator=torch.Generator().manual_seed(0))
    model = SensorimotorHSMM(5, 2, 2, 2, 300)
    ys = model.demo_observations(data.demos)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="durations of states", category=RuntimeWarning)
        model.fit(ys, reg=model.regularisation(0.01, 0.02), n_restarts=1, max_iter=15,
                  generator=torch.Generator().manual_seed(0), verbose=False)
    return data, model, fit_phase(model, ys)


def test_demos_with_time_last_blame_x_not_s():
    """x given as (N, d, T) used to fail on s ("s has shape (N, T, ds); expected (N, Tmax, ds) with
    Tmax = d"), sending the user to look at the wrong array."""
    N, T, d = 3, 40, 2
    x = torch.randn(N, d, T, dtype=F64)
    s = torch.zeros(N, T, 1, dtype=F64)
    A = torch.eye(d, dtype=F64).expand(N, 1, d, d).clone()
    b = torch.zeros(N, 1, d, dtype=F64)
    lengths = torch.full((N,), T)
    with pytest.raises(ValueError, match=r"demos.x has shape \(3, 2, 40\); expected \(N, Tmax, d\) with d = 2 like the "
                                         r"frames demos.A \(3, 1, 2, 2\) \(time and space swapped\? use x.transpose\(1, 2\)\)"):
        validate_demos(Demos(x, s, lengths, A, b))
    validate_demos(Demos(x.transpose(1, 2).contiguous(), s, lengths, A, b))  # the fix it names works


def test_demos_shorter_than_the_number_of_states_are_warned_about():
    """Demos of 1-3 steps (single points, or (n_dims, T) arrays read as n_dims steps) were fitted
    silently; a demo shorter than K steps cannot pass through every state."""
    g = torch.Generator().manual_seed(0)
    long_ones = [torch.randn(30, 2, generator=g, dtype=F64) for _ in range(2)]
    short = [torch.randn(2, 2, generator=g, dtype=F64), torch.randn(3, 2, generator=g, dtype=F64)]
    model = HSMM(4, 2, 20)
    with pytest.warns(UserWarning, match=r"demos \[1, 2\] have \[2, 3\] time step\(s\), fewer than n_states = 4: "
                                         r"such a demo cannot pass through every state; expected \(T_n, 2\) "
                                         r"sequences, time first") as record:
        model.fit([long_ones[0], *short, long_ones[1]], n_restarts=1, max_iter=3, verbose=False, generator=torch.Generator().manual_seed(0))
    assert [w.filename for w in record if issubclass(w.category, UserWarning)] == [__file__]
    HSMM(4, 2, 20).fit(long_ones, n_restarts=1, max_iter=3, verbose=False, generator=torch.Generator().manual_seed(0))  # no warning (warnings are errors here)


def test_a_list_for_point_mass_or_a_reading_is_named(fitted):
    data, model, phase = fitted
    demo = data.demos.demo(0)
    with pytest.raises(TypeError, match=r"position must be a floating \(d,\) or \(B, d\) torch.Tensor in metres; got a list"):
        PointMass([0.1, 0.2])
    with pytest.raises(TypeError, match=r"velocity must be a torch.Tensor of shape \(2,\) like position; got a list"):
        PointMass(demo.x[0], [0.0, 0.0])
    with pytest.raises(TypeError, match=r"position must be .* got a torch.int64 tensor of shape \(2,\)"):
        PointMass(torch.tensor([1, 2]))
    for kwargs, pattern in ((dict(dt=0.0), r"dt must be a positive finite number; got 0.0"),
                            (dict(mass=-1.0), r"mass must be a positive finite number; got -1.0")):
        with pytest.raises(ValueError, match=pattern):
            PointMass(demo.x[0], **kwargs)
    policy = ReplanningPolicy(model, phase, horizon=10)
    x, v, s, A, b = demo.x[0], torch.zeros(2, dtype=F64), demo.s[0], demo.A, demo.b
    with pytest.raises(TypeError, match=r"s is a list; expected a torch.Tensor of shape \(2,\) sensory values"):
        policy.replan(x, v, s.tolist(), A, b)
    with pytest.raises(TypeError, match=r"x is a tuple; expected a torch.Tensor of shape \(2,\) position"):
        policy.replan(tuple(x.tolist()), v, s, A, b)
    with pytest.raises(TypeError, match=r"s is a list; expected a torch.Tensor"):
        model.observations(demo.x, demo.s.tolist(), A, b)
    with pytest.raises(TypeError, match=r"x is a list; expected a torch.Tensor"):
        model.observations(demo.x.tolist(), demo.s, A, b)
    policy.replan(x, v, s, A, b)  # the tensors themselves are fine


def test_a_reading_far_outside_every_state_is_warned_about_once(fitted):
    """Readings in centimetres into a metre model drove the point mass tens of "metres" away
    without a word. Now: one warning per policy, at the caller's line; in-range readings none."""
    data, model, phase = fitted
    demo = data.demos.demo(0)
    A, b = demo.A, demo.b

    def run(scale, ticks=30):
        policy = ReplanningPolicy(model, phase, horizon=20)
        plant = PointMass(demo.x[0], dt=0.002)
        return rollout(policy, plant, ticks, lambda t: demo.s[min(int(t / 0.01), demo.s.shape[0] - 1)] * scale,
                       lambda t: (A, b), substeps=5)

    run(1.0)  # the demo's own readings: no warning (the suite turns warnings into errors)
    with pytest.warns(UserWarning, match=r"standard deviations from the nearest state's sensory Gaussian \(more "
                                         r"than 5 from every state\): far outside the demonstrations, or in other "
                                         r"units") as record:
        run(100.0)  # centimetres
    far = [w for w in record if "standard deviations" in str(w.message)]
    assert len(far) == 1 and far[0].filename == __file__


def test_a_batched_policy_warns_once_naming_the_far_reading(fitted):
    """The batched tick judges every element's reading: one warning, naming the element (s[1]), at the caller's line."""
    data, model, phase = fitted
    demo = data.demos.demo(0)
    A, b = demo.A.expand(2, *demo.A.shape), demo.b.expand(2, *demo.b.shape)
    scale = torch.tensor([[1.0], [100.0]], dtype=demo.s.dtype)  # element 1 in centimetres
    policy = ReplanningPolicy(model, phase, horizon=20)
    plant = PointMass(demo.x[0].expand(2, -1).clone(), dt=0.002)
    with pytest.warns(UserWarning, match=r"s\[1\] = .* standard deviations from the nearest state's sensory Gaussian") \
            as record:
        rollout(policy, plant, 10, lambda t: demo.s[0].expand(2, -1) * scale, lambda t: (A, b), substeps=5)
    far = [w for w in record if "standard deviations" in str(w.message)]
    assert len(far) == 1 and far[0].filename == __file__
