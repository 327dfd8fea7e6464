import pytest
import torch

from torchhsmm import kernels
from torchhsmm.hsmm import HSMM
from torchhsmm.messages import filter_messages
from torchhsmm.online import Filter

F64 = torch.float64


# every test of this file runs on both kernel backends (the fixture lives in conftest.py)
pytestmark = pytest.mark.usefixtures("kernel_backend")


def reference_filter(*args):
    """The offline filter on the torch backend: the plain reference, whichever backend the online
    code under test runs on (a compiled-vs-compiled comparison would share a kernel's bug)."""
    with kernels.use_backend("torch"):
        return filter_messages(*args)


def random_model(K=4, n=3, D=12, seed=0, groups=None):
    g = torch.Generator().manual_seed(seed)
    m = HSMM(K, n, D, groups=groups)
    m.log_init.copy_(torch.randn(K, generator=g, dtype=F64).log_softmax(-1))
    logits = torch.randn(K, K, generator=g, dtype=F64).masked_fill(torch.eye(K, dtype=torch.bool), float("-inf"))
    m.log_trans.copy_(logits.log_softmax(-1))
    m.dur_mean.copy_(2 + 6 * torch.rand(K, generator=g, dtype=F64))
    m.dur_std.copy_(0.5 + 2 * torch.rand(K, generator=g, dtype=F64))
    m.means.copy_(torch.randn(K, n, generator=g, dtype=F64))
    L = torch.randn(K, n, n, generator=g, dtype=F64).tril() * 0.3
    L.diagonal(dim1=-2, dim2=-1).copy_(0.5 + torch.rand(K, n, generator=g, dtype=F64))
    if groups:
        mask = m.block_mask()
        L = L * mask
    m.scale_tril.copy_(L)
    return m


def test_step_equals_offline_forward_at_every_t():
    m = random_model()
    x, _ = m.sample(40, generator=torch.Generator().manual_seed(1))
    offline = reference_filter(m.log_init, m.log_trans, m.log_duration(), m.log_emissions(x))
    f = Filter(m)
    for t in range(40):
        out = f.step(x[t])
        torch.testing.assert_close(out.probs, offline.filtered[t], rtol=0, atol=1e-12)
        torch.testing.assert_close(out.log_increment, offline.log_increments[t], rtol=0, atol=1e-10)
    assert f.table.shape == (4, 12)


@pytest.mark.parametrize("mode", ["transitions", "sensory-constant"])
def test_predict_equals_forward_on_extended_sequence(mode):
    groups = {"motor": [0, 1], "sensory": [2]}
    m = random_model(groups=groups)
    x, _ = m.sample(15, generator=torch.Generator().manual_seed(2))
    f = Filter(m)
    for t in range(15):
        f.step(x[t])
    H = 30
    table_before = f.table.clone()
    pred = f.predict(H, mode=mode)
    assert torch.equal(f.table, table_before)  # prediction leaves the table alone
    if mode == "transitions":
        future = torch.zeros(H, 4, dtype=F64)
    else:
        future = m.log_emissions(x[-1:, 2:], dims=[2]).expand(H, 4)
    log_emit = torch.cat([m.log_emissions(x), future])
    ref = reference_filter(m.log_init, m.log_trans, m.log_duration(), log_emit).filtered[15:]
    torch.testing.assert_close(pred, ref, rtol=0, atol=1e-10)
    torch.testing.assert_close(pred.sum(-1), torch.ones(H, dtype=F64))


def test_predict_with_explicit_sensory_reading_and_stepwise_fallback():
    m = random_model(groups={"motor": [0, 1], "sensory": [2]})
    f = Filter(m)
    x, _ = m.sample(5, generator=torch.Generator().manual_seed(3))
    for t in range(5):
        f.step(x[t])
    y_s = torch.tensor([0.7], dtype=F64)
    factor = (f.log_emission(y_s, (2,)) - f.log_emission(y_s, (2,)).max()).exp()
    with kernels.use_backend("torch"):  # the reference in plain torch, not the compiled loop again
        ref = f._predict_stepwise(factor, 20)
    torch.testing.assert_close(f.predict(20, y=y_s), ref, rtol=0, atol=1e-10)


def test_sensory_only_filter():
    m = random_model(groups={"motor": [0, 1], "sensory": [2]})
    x, _ = m.sample(10, generator=torch.Generator().manual_seed(4))
    f = Filter(m, dims=[2])
    offline = reference_filter(m.log_init, m.log_trans, m.log_duration(), m.log_emissions(x[:, 2:], dims=[2]))
    for t in range(10):
        torch.testing.assert_close(f.step(x[t, 2:]).probs, offline.filtered[t], rtol=0, atol=1e-12)


def test_bad_input():
    m = random_model()
    f = Filter(m)
    with pytest.raises(ValueError, match=r"predict needs at least one observation"):
        f.predict(5)
    with pytest.raises(ValueError, match=r"y has shape \(2,\); expected \(3,\)"):
        f.step(torch.zeros(2, dtype=F64))
    # NaN marks a missing entry in the online filter (tests/test_missing.py); inf is an error
    with pytest.raises(ValueError, match=r"y contains inf at entries \[1\]"):
        f.step(torch.tensor([0.0, float("inf"), 0.0], dtype=F64))
    f.step(torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"horizon must be an int >= 1; got 0"):
        f.predict(0)
    with pytest.raises(ValueError, match=r"mode must be one of"):
        f.predict(3, mode="psychic")
    with pytest.raises(ValueError, match=r"dims must be distinct indices in 0..2; got \[5\]"):
        Filter(m, dims=[5])


# ------------------------------------------------------------------------------ blocked prediction


def _oracle(m, x, future, H):
    """Exact log-space reference: the offline forward pass over the data followed by H steps whose
    emissions are the (constant) prediction log-factors."""
    log_emit = torch.cat([m.log_emissions(x), future.expand(H, m.n_states)])
    return reference_filter(m.log_init, m.log_trans, m.log_duration(), log_emit).filtered[x.shape[0]:]


@pytest.mark.parametrize("D", [6, 40])
@pytest.mark.parametrize("block", [1, 5, 34])
def test_blocked_prediction_equals_the_exact_forward_recursion(D, block):
    """Horizons shorter and longer than Dmax and the block, ordinary and out-of-range factors."""
    groups = {"motor": [0, 1], "sensory": [2]}
    for seed in range(3):
        m = random_model(D=D, seed=seed, groups=groups)
        x, _ = m.sample(12, generator=torch.Generator().manual_seed(10 + seed))
        f = Filter(m)
        f._predictor.block_size = block
        for t in range(12):
            f.step(x[t])
        table = f.table.clone()
        # the last reading, far ones (factors e^-1000 per step and beyond: blocks leave the
        # floating-point range and are redone, checked, down to single exact steps) and the
        # transitions-only prediction
        for y_s in (x[-1, 2:], x[-1, 2:] * 40 + 3, torch.tensor([50.0], dtype=F64)):
            le = f.log_emission(y_s, (2,))
            for H in (1, 7, 60):
                torch.testing.assert_close(f.predict(H, y=y_s), _oracle(m, x, le, H), rtol=0, atol=1e-10)
        for H in (3, 50):
            torch.testing.assert_close(f.predict(H, mode="transitions"), _oracle(m, x, torch.zeros(4, dtype=F64), H),
                                       rtol=0, atol=1e-10)
        assert torch.equal(f.table, table)


def test_blocked_prediction_follows_changing_factors_and_tables():
    """Cached per-factor constants must not leak into a prediction with other factors or another table."""
    m = random_model(D=30, seed=5, groups={"motor": [0, 1], "sensory": [2]})
    x, _ = m.sample(20, generator=torch.Generator().manual_seed(6))
    f = Filter(m)
    for t in range(20):
        f.step(x[t])
        for y_s in (x[t, 2:], x[max(t - 3, 0), 2:] + 0.5):
            le = f.log_emission(y_s, (2,))
            torch.testing.assert_close(f.predict(45, y=y_s), _oracle(m, x[:t + 1], le, 45), rtol=0, atol=1e-10)


def test_public_per_step_api_equals_the_checked_calls():
    # what the policy drives per tick: step(validate=False) with a mask, emission_factor, predict_from
    groups = {"motor": [0, 1], "sensory": [2]}
    m = random_model(groups=groups)
    x, _ = m.sample(12, generator=torch.Generator().manual_seed(5))
    checked, fast = Filter(m), Filter(m)
    for t in range(12):
        y = x[t].clone()
        observed = torch.tensor([True, True, t % 3 != 0])
        if t % 3 == 0:
            y[2] = float("nan")
        a = checked.step(y, observed)
        b = fast.step(y, tuple(observed.tolist()), validate=False)
        assert torch.equal(a.probs, b.probs) and torch.equal(a.log_increment, b.log_increment)
    assert torch.equal(checked.last_y, fast.last_y)  # t = 11 observed every entry
    s = x[-1, 2:]
    factor = fast.emission_factor(s)
    torch.testing.assert_close(factor, m.log_emissions(s[None], dims=[2])[0], rtol=1e-12, atol=1e-12)
    assert torch.equal(fast.emission_factor(s, validate=False), factor)
    assert torch.equal(fast.emission_factor(torch.tensor([float("nan")], dtype=F64)), torch.zeros(4, dtype=F64))
    assert torch.equal(fast.predict_from(factor, 7), checked.predict(7, y=s))
    assert torch.equal(fast.predict_from(None, 7), checked.predict(7, mode="transitions"))
    with pytest.raises(ValueError, match=r"dims \[0\] are neither the filter's dims"):
        fast.emission_factor(x[0, :1], dims=[0])
    with pytest.raises(ValueError, match=r"y has shape \(2,\); expected \(1,\)"):
        fast.emission_factor(x[0, :2])
    fast.reset()
    assert fast.t == 0 and fast.table is None


def test_default_reading_reuses_the_steps_emission_exactly():
    """predict() with no reading holds the last one (eq. 13): with predict_dims == dims it takes the
    step's own emission of it, bit for bit what predict(y=last reading) computes; after a reading
    with a missing entry, the held values; after a step without reading, still the last one."""
    m = random_model()
    f = Filter(m)  # dims = predict_dims = all
    x, _ = m.sample(8, generator=torch.Generator().manual_seed(5))
    for t in range(4):
        f.step(x[t])
        assert f._last_emission is not None  # the shortcut is taken
        assert torch.equal(f.predict(15), f.predict(15, y=x[t].clone()))
    f.step(None)  # no reading: the last one is still what eq. 13 holds
    assert torch.equal(f.predict(15), f.predict(15, y=x[3].clone()))
    dropped = x[4].clone()
    dropped[1] = float("nan")
    f.step(dropped)
    assert f._last_emission is None
    held = torch.where(torch.isnan(dropped), x[3], dropped)
    assert torch.equal(f.predict(15), f.predict(15, y=held))
    f.reset()
    with pytest.raises(ValueError, match="at least one observation"):
        f.predict(15)
