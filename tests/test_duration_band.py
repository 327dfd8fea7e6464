"""The E-step's duration band (kernels.duration_band, forward_backward(duration_tol=...)).

The band cuts each state's duration table (and so the residual-time table) after its last
duration with probability ≥ tol × the state's peak. Exact by default (tol = finfo.tiny): banded
and full tables agree to 1e-12 in float64. With a tolerance the result is exactly the model whose
longer durations have probability zero, checked against enumeration, and it stays within the
bound the docstring states.
"""

import math

import pytest
import torch

from torchhsmm import kernels
from torchhsmm.duration import gaussian_log_durations
from torchhsmm.em import Params, e_step, pack_demos, params_from_labels, run_em
from torchhsmm.hsmm import HSMM
from torchhsmm.init import initial_labels
from torchhsmm.messages import filter_messages, forward_backward, log_likelihood

from test_messages import brute_force

F64, F32 = torch.float64, torch.float32
NINF = float("-inf")


def gaussian_case(K=4, D=120, T=60, batch=(3,), seed=0, dtype=F64):
    """Narrow Gaussian durations on a long support: the exact band cuts well inside Dmax."""
    g = torch.Generator().manual_seed(seed)
    log_init = torch.randn(K, generator=g, dtype=dtype).log_softmax(-1)
    logits = torch.randn(K, K, generator=g, dtype=dtype).masked_fill(torch.eye(K, dtype=torch.bool), NINF)
    log_trans = logits.log_softmax(-1)
    mean = 4 + 10 * torch.rand(K, generator=g, dtype=dtype)
    std = 0.5 + torch.rand(K, generator=g, dtype=dtype)
    log_dur = gaussian_log_durations(mean, std, D)
    log_emit = 2 * torch.randn(*batch, T, K, generator=g, dtype=dtype)
    lengths = torch.tensor([T, T - 17, 9][: batch[0]]) if batch else None
    return log_init, log_trans, log_dur, log_emit, lengths


def close(a, b, tol):
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=tol, atol=tol)


def test_band_of_a_gaussian_is_its_range_above_tiny():
    mean = torch.tensor([5.0, 20.0, 60.0], dtype=F64)
    std = torch.tensor([0.7, 2.0, 30.0], dtype=F64)
    log_dur = gaussian_log_durations(mean, std, 300)
    band = kernels.duration_band(log_dur)
    d = torch.arange(1, 301, dtype=F64)
    log_p = -0.5 * ((d - mean[:, None]) / std[:, None]) ** 2
    expected = [int(d[lp >= lp.max() - kernels.exp_bound(F64)].max()) for lp in log_p]
    assert band.widths.tolist() == expected
    assert expected[0] < 35 and expected[-1] == 300  # the narrow state is cut, the wide one is not
    assert band.log_dur.shape == (3, 300)
    # entries beyond a state's own width are impossible; inside it, the table is unchanged
    inside = d[: band.log_dur.shape[-1]] <= band.widths[:, None]
    assert bool((band.log_dur[~inside] == NINF).all())
    assert torch.equal(band.log_dur[inside], log_dur[:, : band.log_dur.shape[-1]][inside])
    # tol = 0 keeps the full table; a tolerance cuts at the relative level it names
    assert torch.equal(kernels.duration_band(log_dur, 0).log_dur, log_dur)
    assert kernels.duration_band(log_dur, 0.0).widths.tolist() == [300] * 3
    w6 = kernels.duration_band(log_dur, 1e-6).widths
    assert w6.tolist() == [int(d[lp >= lp.max() + math.log(1e-6)].max()) for lp in log_p]


@pytest.mark.parametrize("tol", [-0.1, 1.0, 2, "1e-6", True, float("nan")])
def test_duration_tol_errors_name_the_argument(tol):
    log_dur = gaussian_log_durations(torch.tensor([5.0]), torch.tensor([1.0]), 20)
    with pytest.raises(ValueError, match=r"duration_tol must be None or a number in \[0, 1\); got "):
        kernels.duration_band(log_dur, tol)
    log_init, log_trans, log_dur, log_emit, _ = gaussian_case(K=2, D=20, T=5, batch=())
    with pytest.raises(ValueError, match=r"duration_tol must be None or a number in \[0, 1\)"):
        forward_backward(log_init, log_trans, log_dur, log_emit, duration_tol=tol)


@pytest.mark.parametrize("censored", [True, False])
@pytest.mark.parametrize("end", [False, True])
def test_exact_band_equals_the_full_table(kernel_backend, censored, end):
    log_init, log_trans, log_dur, log_emit, lengths = gaussian_case()
    assert int(kernels.duration_band(log_dur).widths.max()) < log_dur.shape[-1] // 2  # the band does cut
    log_end = torch.tensor([0.3, 0.1, 0.6, 0.2], dtype=F64).log() if end else None
    kw = dict(lengths=lengths, censored=censored, log_end=log_end)
    band = forward_backward(log_init, log_trans, log_dur, log_emit, **kw)
    full = forward_backward(log_init, log_trans, log_dur, log_emit, duration_tol=0, **kw)
    assert band.expected_durations.shape == full.expected_durations.shape
    assert bool(torch.isfinite(full.log_likelihood).all())
    close(band, full, 1e-12)
    f_band = filter_messages(log_init, log_trans, log_dur, log_emit, **kw)
    f_full = filter_messages(log_init, log_trans, log_dur, log_emit, duration_tol=0, **kw)
    close(f_band, f_full, 1e-12)


def test_exact_band_gradient_equals_the_full_table(kernel_backend):
    log_init, log_trans, log_dur, log_emit, lengths = gaussian_case()
    grads = []
    for tol in (None, 0):
        leaves = [x.clone().requires_grad_(True) for x in (log_init, log_trans, log_dur, log_emit)]
        log_likelihood(*leaves, lengths=lengths, duration_tol=tol).sum().backward()
        grads.append([x.grad for x in leaves])
    close(grads[0], grads[1], 1e-12)


def test_exact_band_with_missing_readings(kernel_backend):
    """Emissions marginalised over NaN entries (a fully missing step among them)."""
    g = torch.Generator().manual_seed(3)
    m = HSMM(3, 2, 80)
    m.means.copy_(torch.tensor([[0.0, 0.0], [2.0, 1.0], [4.0, -1.0]], dtype=F64))
    m.dur_mean.copy_(torch.tensor([6.0, 9.0, 5.0], dtype=F64))
    m.dur_std.copy_(torch.tensor([1.0, 1.5, 0.8], dtype=F64))
    x = m.sample(40, generator=g).x
    x[3, 0] = x[10, 1] = float("nan")
    x[20] = float("nan")
    log_emit = m.log_emissions(x, missing="marginalise")
    args = (m.log_init, m.log_trans, m.log_duration(), log_emit)
    assert int(kernels.duration_band(m.log_duration()).widths.max()) < 80
    close(forward_backward(*args), forward_backward(*args, duration_tol=0), 1e-12)


def test_exact_band_in_float32(kernel_backend):
    """float32 inputs compute in float64 (kernels.work_dtype) on the band of that dtype."""
    log_init, log_trans, log_dur, log_emit, lengths = gaussian_case(dtype=F32)
    band = forward_backward(log_init, log_trans, log_dur, log_emit, lengths=lengths)
    full = forward_backward(log_init, log_trans, log_dur, log_emit, lengths=lengths, duration_tol=0)
    assert all(x.dtype == F32 for x in band)
    close(band, full, 1e-6)
    # the same numbers as the float64 full table, rounded
    ref = forward_backward(*(x.double() for x in (log_init, log_trans, log_dur, log_emit)), lengths=lengths,
                           duration_tol=0)
    close(band, [x.float() for x in ref], 1e-5)


def _truncated(log_dur, tol):
    """The full-width table with the durations beyond each state's band made impossible."""
    widths = kernels.duration_band(log_dur, tol).widths
    d = torch.arange(1, log_dur.shape[-1] + 1)
    return log_dur.masked_fill(d > widths.unsqueeze(-1), NINF)


@pytest.mark.parametrize("censored", [True, False])
def test_band_with_a_tolerance_is_the_truncated_model_by_enumeration(kernel_backend, censored):
    log_init = torch.tensor([0.5, 0.3, 0.2], dtype=F64).log()
    log_trans = torch.tensor([[0.0, 0.7, 0.3], [0.4, 0.0, 0.6], [0.5, 0.5, 0.0]], dtype=F64).log()
    log_dur = torch.tensor([[0.5, 0.3, 0.15, 0.04, 0.01, 1e-9], [0.2, 0.6, 0.2, 0.0, 0.0, 0.0],
                            [0.1, 0.2, 0.3, 0.2, 0.199, 0.001]], dtype=F64).log()
    log_emit = 2 * torch.randn(7, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    tol = 1e-2
    assert kernels.duration_band(log_dur, tol).widths.tolist() == [5, 3, 5]
    post = forward_backward(log_init, log_trans, log_dur, log_emit, censored=censored, duration_tol=tol)
    logz, marg, trans, dur, _, _ = brute_force(log_init, log_trans, _truncated(log_dur, tol), log_emit, censored)
    torch.testing.assert_close(post.log_likelihood, logz, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(post.state_marginals, marg, rtol=0, atol=1e-12)
    torch.testing.assert_close(post.expected_transitions, trans, rtol=0, atol=1e-12)
    torch.testing.assert_close(post.expected_durations, dur, rtol=0, atol=1e-12)


@pytest.mark.parametrize("tol", [1e-3, 1e-8])
@pytest.mark.parametrize("end", [False, True])
def test_band_with_a_tolerance_stays_within_the_stated_bound(kernel_backend, tol, end):
    """log p(y) lower by −log(1 − P), marginals within P, P ≤ the full model's expected number
    of segments longer than the widths (forward_backward's docstring); and equal to the full
    reference on the truncated table."""
    log_init, log_trans, log_dur, log_emit, lengths = gaussian_case(D=60, T=80)
    log_end = torch.tensor([0.3, 0.1, 0.6, 0.2], dtype=F64).log() if end else None
    kw = dict(lengths=lengths, log_end=log_end)
    band = forward_backward(log_init, log_trans, log_dur, log_emit, duration_tol=tol, **kw)
    full = forward_backward(log_init, log_trans, log_dur, log_emit, duration_tol=0, **kw)
    widths = kernels.duration_band(log_dur, tol).widths
    beyond = torch.arange(1, 61) > widths.unsqueeze(-1)  # (K, D)
    P = (full.expected_durations * beyond).sum((-2, -1))  # (batch,) expected segments beyond the band
    assert bool((P > 0).all()) and bool((P < 0.5).all())  # the cut matters, and the bound is informative
    gap = full.log_likelihood - band.log_likelihood
    assert bool((gap >= -1e-12).all())
    assert bool((gap <= -torch.log1p(-P) + 1e-12).all())
    live = (torch.arange(80) < lengths.unsqueeze(-1)).unsqueeze(-1)
    assert bool((((band.state_marginals - full.state_marginals).abs() * live).amax((-2, -1)) <= P + 1e-12).all())
    ref = forward_backward(log_init, log_trans, _truncated(log_dur, tol), log_emit, duration_tol=0, **kw)
    close(band, ref, 1e-12)


def test_e_step_and_em_with_the_exact_band_equal_the_full_table(kernel_backend):
    g = torch.Generator().manual_seed(0)
    true = HSMM(3, 2, 300)
    true.means.copy_(torch.tensor([[0.0, 0.0], [3.0, 1.0], [6.0, -1.0]], dtype=F64))
    true.dur_mean.copy_(torch.tensor([8.0, 12.0, 6.0], dtype=F64))
    true.dur_std.copy_(torch.tensor([1.0, 2.0, 1.0], dtype=F64))
    demos = [true.sample(T, generator=g).x for T in (30, 41, 36)]
    packed = pack_demos(demos)
    labels = initial_labels("kmeans", packed.X, packed.lengths.tolist(), 3, 2, g)
    reg = torch.full((2,), 1e-4, dtype=F64)
    start = params_from_labels(packed, labels, 3, reg, None, 1.0)
    assert int(kernels.duration_band(gaussian_log_durations(start.dur_mean, start.dur_std, 300)).widths.max()) < 300
    close(e_step(packed, start, 300), e_step(packed, start, 300, duration_tol=0), 1e-12)
    fits = [run_em(packed, Params(*(p.clone() for p in start[:6])), 300, reg, None, 8, 1e-300,
                   torch.Generator().manual_seed(1), duration_tol=tol) for tol in (None, 0)]  # run_em updates in place
    assert fits[0].n_iter.tolist() == fits[1].n_iter.tolist()
    close(fits[0].params, fits[1].params, 1e-10)
    close([fits[0].log_likelihood], [fits[1].log_likelihood], 1e-10)


def test_fit_takes_the_duration_band_from_its_config(kernel_backend):
    """HSMM.fit(duration_tol=...) reaches the E-step: the exact default equals the full table, a
    loose tolerance changes the fit, a bad value is named."""
    g = torch.Generator().manual_seed(3)
    true = HSMM(3, 2, 200)
    true.means.copy_(torch.tensor([[0.0, 0.0], [3.0, 1.0], [6.0, -1.0]], dtype=F64))
    true.dur_mean.copy_(torch.tensor([8.0, 12.0, 6.0], dtype=F64))
    true.dur_std.copy_(torch.tensor([1.0, 2.0, 1.0], dtype=F64))
    demos = [true.sample(T, generator=g).x for T in (30, 41, 36)]

    def fit(**kw):
        model = HSMM(3, 2, 200)
        res = model.fit(demos, n_restarts=2, max_iter=6, reg=1e-4, generator=torch.Generator().manual_seed(0), **kw)
        return res.log_likelihood

    exact, full, loose = fit(), fit(duration_tol=0), fit(duration_tol=0.5)
    assert torch.allclose(exact, full, rtol=1e-10, atol=0)
    assert not torch.allclose(exact, loose, rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match="duration_tol must be None or a number in"):
        fit(duration_tol=1.5)


@pytest.mark.parametrize("dtype", [F64, F32])
def test_per_state_loop_bounds_equal_the_dense_loops(dtype):
    """The compiled loops that stop at each state's width against the same loops over the whole
    table (and the torch reference), forward with tables, fast and masked backward."""
    if kernels._library() is None:
        pytest.skip("no compiled kernels on this machine")
    from torchhsmm.messages import _band_widths, _end_weights, _prepare

    tol = dict(rtol=1e-12, atol=1e-14) if dtype == F64 else dict(rtol=1e-5, atol=1e-6)
    log_init, log_trans, _, log_emit, lengths = gaussian_case(D=150, T=50)
    mean = torch.tensor([[5.0, 8.0, 12.0, 6.0], [7.0, 5.0, 9.0, 4.0], [3.0, 3.0, 20.0, 10.0]], dtype=F64)
    std = torch.tensor([[0.5, 1.0, 3.0, 0.7], [1.0, 0.6, 0.8, 0.5], [0.5, 0.5, 2.0, 1.0]], dtype=F64)
    log_dur = gaussian_log_durations(mean, std, 150)[:, None]  # (3, 1, K, D): three models
    batch, lengths, init, trans, dur, emit, widths = _prepare(log_init, log_trans, log_dur, log_emit,
                                                             lengths.expand(3, 3), False, None, band=True)
    assert widths is not None and int(widths.min()) < int(widths.max()) == dur.shape[-1]  # ragged widths
    assert _band_widths(torch.full((2, 4), 7), (2,), 4) is None  # nothing to skip: the common cut
    init, trans, dur, emit = (x.to(dtype) for x in (init, trans, dur, emit))
    out = {}
    for name, w, backend in (("dense", None, "cpp"), ("band", widths, "cpp"), ("torch", None, "torch")):
        with kernels.use_backend(backend):
            fw = kernels.forward_pass(init, trans, dur, emit, lengths, tables=True, widths=w)
            beta_end = _end_weights(fw.last, True) / fw.last.sum((-2, -1))[..., None, None]
            fast = kernels.backward_pass(fw, emit, init, trans, dur, beta_end, lengths, False, w)
            masked = kernels.backward_pass(fw, emit, init, trans, dur, beta_end, lengths, True, w)
        live = (torch.arange(50) < lengths.unsqueeze(-1)).unsqueeze(-1)
        out[name] = [fw.alpha * live.unsqueeze(-1), fw.alpha0 * live, fw.probs * live, fw.log_c, fw.last,
                     fast[0] * live, fast[1] * live, fast[2] * dur, masked[0] * live, masked[1] * live,
                     masked[2] * dur]
    close(out["band"], out["dense"], tol["rtol"])
    close(out["band"], out["torch"], 1e-10 if dtype == F64 else 1e-4)
    with pytest.raises(ValueError, match=rf"widths must lie in 1..D = {dur.shape[-1]}; got values from 0 to 0"):
        kernels.forward_pass(init, trans, dur, emit, lengths, widths=widths * 0)
