"""experiments._harness: eq. 20 (relative RMSE) and the obstacle clearance, on cases worked by hand."""

import math
import os

import pytest
import torch

from experiments._harness import clearance_cm, demo_spread_cm, relative_rmse, rmse_cm


@pytest.fixture(autouse=True, scope="module")
def _no_pool_left_behind():
    """End the fit pools this module starts, and their management threads: a thread left running
    would make later tests' process pools spawn instead of fork (experiments._sweep.start_method)."""
    import threading

    from experiments._harness import end_pools

    yield
    end_pools()
    for thread in threading.enumerate():
        if thread is not threading.main_thread() and type(thread).__name__ == "_ExecutorManagerThread":
            thread.join(10)

F64 = torch.float64


def test_demo_spread_is_the_mean_pairwise_rmse_with_the_last_point_held():
    a = torch.zeros(4, 2, dtype=F64)
    b = torch.tensor([[0.01, 0.0]] * 4, dtype=F64)            # 1 cm from a at every step
    c = torch.tensor([[0.0, 0.02]] * 2, dtype=F64)            # 2 cm from a, shorter: held for 2 more steps
    # pairs: (a, b) 1 cm; (a, c) 2 cm; (b, c) √5 cm
    assert demo_spread_cm([a, b, c]) == pytest.approx((1 + 2 + math.sqrt(5)) / 3, rel=1e-12)
    with pytest.raises(ValueError, match="at least two"):
        demo_spread_cm([a])


def test_relative_rmse_divides_by_the_spread_of_the_situation():
    a = torch.zeros(5, 2, dtype=F64)
    b = torch.full((5, 2), 0.01, dtype=F64)                    # √2 cm from a
    x = torch.cat([torch.full((5, 2), 0.03, dtype=F64), torch.ones(3, 2, dtype=F64)])  # longer: cut to the demo
    assert relative_rmse(x, a, [a, b]) == pytest.approx(rmse_cm(x[:5], a) / math.sqrt(2), rel=1e-12)
    assert relative_rmse(x, a, [a, b]) == pytest.approx(3.0, rel=1e-12)  # 3√2 cm / √2 cm
    with pytest.raises(ValueError, match="at least the demo's"):
        relative_rmse(x[:3], a, [a, b])


def test_clearance_is_the_distance_to_the_obstacle_edge():
    x = torch.tensor([[0.0, 0.3], [0.3, 0.12], [0.6, 0.3]], dtype=F64)
    centre = torch.tensor([0.3, 0.0], dtype=F64)
    assert clearance_cm(x, centre, 0.05) == pytest.approx(7.0, rel=1e-12)
    assert clearance_cm(x, centre, 0.2) == pytest.approx(-8.0, rel=1e-12)  # a collision is negative


def test_leave_one_out_never_trains_on_the_left_out_demo():
    from experiments._harness import leave_one_out

    seen = []
    scores = leave_one_out([0, 1, 2, 3], [1, 3], lambda train: seen.append(train) or tuple(train),
                           lambda fitted, n: (n, fitted))
    assert seen == [[0, 2, 3], [0, 1, 2]]
    assert scores == [(1, (0, 2, 3)), (3, (0, 1, 2))]


def test_reproduce_needs_the_policy_settings():
    from experiments._harness import reproduce

    with pytest.raises(ValueError, match="reproduce needs horizon and control_weight, or cfg"):
        reproduce(None, None, None, 0, mode="time-only", observe="sensorimotor")


def _four_demos():
    """Four distinct 1-frame demos (identity frame), 2-D motion and a 1-D reading, each with its
    own offset so that every observation sequence says which demo it came from."""
    from torchhsmm.data import Demos

    N, T = 4, 24
    t = torch.linspace(0, 1, T, dtype=F64)
    x = torch.stack([torch.stack([t, 0.1 * n + 0.2 * t ** 2], -1) for n in range(N)])
    s = torch.stack([torch.full((T, 1), 0.3 + 0.05 * n, dtype=F64) for n in range(N)])
    A = torch.eye(2, dtype=F64).expand(N, 1, 2, 2).clone()
    b = torch.zeros(N, 1, 2, dtype=F64)
    return Demos(x, s, torch.full((N,), T), A, b, None, 0.01)


@pytest.mark.parametrize("train", [[0, 2], [3, 1]])
def test_fit_skill_fits_on_the_train_demos_only(monkeypatch, train):
    """A leave-one-out leak (fitting on every demo whatever ``train`` says) only improves scores,
    so the smoke tests cannot see it: the fit and the phase model must get exactly these demos."""
    from experiments import _harness
    from experiments._harness import Settings, fit_skill

    demos = _four_demos()
    seen = {}
    real_fit, real_phase = _harness.fit_collecting_notes, _harness.fit_phase

    def spy_fit(model, ys, **kw):
        seen["fit"] = [y.clone() for y in ys]
        return real_fit(model, ys, **kw)

    def spy_phase(model, ys, **kw):
        seen["phase"] = [y.clone() for y in ys]
        return real_phase(model, ys, **kw)

    monkeypatch.setattr(_harness, "fit_collecting_notes", spy_fit)
    monkeypatch.setattr(_harness, "fit_phase", spy_phase)
    cfg = Settings(n_states=2, max_duration=40, reg_motor=1e-3, reg_sensory=1e-3, restarts=1, control_weight=1e-4,
                   horizon=10, init="bins")
    model = fit_skill(demos, train, cfg, seed=0).model
    every = model.demo_observations(demos)
    for stage in ("fit", "phase"):
        assert len(seen[stage]) == len(train), stage
        for got, n in zip(seen[stage], train):
            assert torch.equal(got, every[n]), (stage, n)
def _small_dressing(n_dressing=3):
    """Three synthetic dressing demos (no waiting), cut to every 4th step, and a sensorimotor fit on them."""
    from torchhsmm.data import Demos
    from experiments._harness import Settings, duration_bound, fit_skill
    from experiments.tasks.dressing import synthetic_dressing

    torch.set_num_threads(1)
    demos = synthetic_dressing(n_dressing, 0, generator=torch.Generator().manual_seed(3)).demos
    demos = Demos(demos.x[:, ::4], demos.s[:, ::4], (demos.lengths + 3) // 4, demos.A, demos.b, demos.labels,
                  demos.dt * 4)
    cfg = Settings(n_states=4, max_duration=duration_bound(demos), reg_motor=0.01, reg_sensory=0.3, restarts=1,
                   control_weight=1e-3, horizon=15)
    fitted = fit_skill(demos, list(range(demos.n_demos)), cfg, seed=0)
    return demos, cfg, (fitted.model, fitted.phase)


def test_fit_skill_returns_ems_notes_and_result_and_sets_nothing_on_the_model():
    """EM's warnings and the FitResult come back with the fit (no module-level list, no attribute set
    on the model); a seed and the same-seeded generator give the same fit; sensory=False drops the block."""
    import warnings

    from experiments._harness import Settings, fit_skill

    demos = _four_demos()
    # Dmax far below the demos' length: EM warns that durations press against it
    cfg = Settings(n_states=2, max_duration=3, reg_motor=1e-3, reg_sensory=1e-3, restarts=1, control_weight=1e-4,
                   horizon=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the notes are collected, not re-issued
        fitted = fit_skill(demos, [0, 1, 2, 3], cfg, seed=0)
    assert fitted.notes and all(isinstance(m, str) for m in fitted.notes)
    assert fitted.fit_result.log_likelihood.shape == (1,)
    assert not hasattr(fitted.model, "fit_result")
    again = fit_skill(demos, [0, 1, 2, 3], cfg, generator=torch.Generator().manual_seed(0))
    assert torch.equal(again.model.means, fitted.model.means)
    motor = fit_skill(demos, [0, 1], cfg, seed=0, sensory=False)
    assert motor.model.sensory_dim == 0 and fitted.model.sensory_dim == demos.s.shape[-1]


def test_fit_skill_needs_exactly_one_source_of_randomness():
    from experiments._harness import Settings, fit_skill

    cfg = Settings(n_states=2, max_duration=40, restarts=1, control_weight=1e-4, horizon=10)
    with pytest.raises(ValueError, match="exactly one of seed and generator; got seed=None"):
        fit_skill(_four_demos(), [0, 1], cfg)
    with pytest.raises(ValueError, match="exactly one of seed and generator; got seed=0"):
        fit_skill(_four_demos(), [0, 1], cfg, seed=0, generator=torch.Generator())


def test_settings_r_sweep_always_holds_the_control_weight():
    from experiments._harness import Settings

    cfg = Settings(n_states=2, max_duration=40, restarts=1, control_weight=1e-3, horizon=10, r_sweep=(1e-1, 1e-4))
    assert cfg.r_sweep == (1e-4, 1e-3, 1e-1)
    assert Settings(n_states=2, max_duration=40, restarts=1, control_weight=1e-3, horizon=10).r_sweep == ()


def test_timing_oracle_follows_the_demos_own_viterbi_runs():
    from experiments._harness import reproduce, reproduce_oracle, timing_path
    from torchhsmm.phase import path_phase

    demos, cfg, (model, phase) = _small_dressing()
    n = 1
    path = timing_path(model, demos, n)
    demo = demos.demo(n)
    y = model.observations(demo.x, demo.s, demo.A, demo.b)
    assert torch.equal(path, model.viterbi(y).path)  # the demo's own Viterbi path under the model
    assert len(set(path.tolist())) > 1  # a path with runs to follow
    out, x = reproduce_oracle(model, phase, demos, n, cfg=cfg)
    T, H = path.shape[0], cfg.horizon
    assert x.shape == demo.x.shape
    steps = (torch.arange(T)[:, None] + 1 + torch.arange(H)).clamp(max=T - 1)  # tick i plans steps i+1..i+H
    assert torch.equal(out.states, path[steps])
    assert torch.allclose(out.phi, path_phase(path, phase.durations)[steps].to(out.phi.dtype), atol=0, rtol=0)
    assert torch.equal(out.filtered.argmax(-1), path)
    # following the demo's timing, the training demo is reproduced closely (the model's own timing: no better)
    oracle, normal = rmse_cm(x, demo.x), rmse_cm(reproduce(model, phase, demos, n, mode="sensory-constant",
                                                           observe="sensory", cfg=cfg)[1], demo.x)
    assert oracle < 3.0 and oracle <= normal + 0.5
    # a given path is followed instead: every step in the first state, φ from that one run
    flat = torch.full((T,), int(path[0]))
    assert torch.equal(reproduce_oracle(model, phase, demos, n, cfg=cfg, path=flat)[0].states, flat[steps])


def test_timing_oracle_never_uses_another_demo():
    from torchhsmm.data import Demos
    from experiments._harness import reproduce_oracle

    demos, cfg, (model, phase) = _small_dressing()
    x0 = reproduce_oracle(model, phase, demos, 0, cfg=cfg)[1]
    other = demos.x.clone()
    other[1:] += 0.2  # the other demos moved away: demo 0's oracle is unchanged
    s = demos.s.clone()
    s[1:] -= 0.1
    moved = Demos(other, s, demos.lengths, demos.A, demos.b, demos.labels, demos.dt)
    assert torch.equal(reproduce_oracle(model, phase, moved, 0, cfg=cfg)[1], x0)
    assert not torch.equal(reproduce_oracle(model, phase, moved, 1, cfg=cfg)[1],
                           reproduce_oracle(model, phase, demos, 1, cfg=cfg)[1])


def test_timing_oracle_checks_its_path():
    from experiments._harness import reproduce_oracle

    demos, cfg, (model, phase) = _small_dressing()
    with pytest.raises(ValueError, match=r"path must hold states in 0\.\.3; got values in 0\.\.7"):
        reproduce_oracle(model, phase, demos, 0, cfg=cfg, path=torch.tensor([0, 7]))
    with pytest.raises(ValueError, match="path must be a non-empty 1-D integer tensor"):
        reproduce_oracle(model, phase, demos, 0, cfg=cfg, path=torch.zeros(5))
    with pytest.raises(ValueError, match="reproduce_oracle needs horizon and control_weight, or cfg"):
        reproduce_oracle(model, phase, demos, 0, path=torch.tensor([0, 1]))


# ---------------------------------------------------------------- fit_skills: the fits of an experiment in a pool


def _same_fit(a, b):
    """Bit-for-bit the same Fitted: every buffer of the model, the phase model, notes and restart chosen."""
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    assert a.model.config() == b.model.config()
    for x, y in zip(a.phase, b.phase):
        assert (x is None and y is None) or torch.equal(x, y)
    assert a.notes == b.notes
    assert a.fit_result.best == b.fit_result.best
    assert torch.equal(a.fit_result.log_likelihood, b.fit_result.log_likelihood)


def test_fit_skills_in_two_workers_equals_the_serial_loop_bit_for_bit():
    """Each fit draws from its own seeded generator, so a pool (which finishes in any order and
    returns the models pickled) gives the serial loop's fits, in the order asked; the models that
    come back work (same Viterbi path and log-likelihood as the serial ones); notes come back."""
    from experiments._harness import Settings, fit_skill, fit_skills, submit_fits

    torch.set_num_threads(1)
    demos = _four_demos()
    cfg = Settings(n_states=2, max_duration=40, reg_motor=1e-3, reg_sensory=1e-3, restarts=2, control_weight=1e-4,
                   horizon=10)
    warn = Settings(n_states=2, max_duration=3, reg_motor=1e-3, reg_sensory=1e-3, restarts=1, control_weight=1e-4,
                    horizon=10)  # Dmax far below the demos' length: EM's notes
    trains = [[0, 1, 2, 3], [1, 2, 3], [0, 2], [0, 1, 2, 3]]
    cfgs, sensory = [cfg, cfg, cfg, warn], [True, False, True, True]
    serial = [fit_skill(demos, t, c, seed=5, sensory=s) for t, c, s in zip(trains, cfgs, sensory)]
    calls = []
    pooled = fit_skills(demos, trains, cfgs, seed=5, sensory=sensory, workers=2, progress=lambda: calls.append(1))
    in_process = fit_skills(demos, trains, cfgs, seed=5, sensory=sensory, workers=1)
    ahead = submit_fits(demos, trains, cfgs, seed=5, sensory=sensory, workers=2).result()  # submitted, then awaited
    assert len(calls) == len(trains) and len(pooled) == len(trains)
    for a, b in zip(serial, ahead):
        _same_fit(a, b)
    assert pooled[3].notes, "EM's notes must come back from the worker"
    for a, b, c in zip(serial, pooled, in_process):
        _same_fit(a, b)
        _same_fit(a, c)
    y = pooled[0].model.demo_observations(demos)[0]
    assert torch.equal(pooled[0].model.viterbi(y).path, serial[0].model.viterbi(y).path)
    assert torch.equal(pooled[0].model.log_prob(y), serial[0].model.log_prob(y))
    assert pooled[1].model.sensory_dim == 0 and pooled[0].model.sensory_dim == 1


def test_fit_skills_raises_a_workers_error_in_the_caller_with_its_message():
    from experiments._harness import Settings, fit_skills

    good = Settings(n_states=2, max_duration=40, restarts=1, control_weight=1e-4, horizon=10)
    bad = Settings(n_states=0, max_duration=40, restarts=1, control_weight=1e-4, horizon=10)
    with pytest.raises(ValueError, match="n_states must be >= 1; got 0") as info:
        fit_skills(_four_demos(), [[0, 1], [2, 3]], [good, bad], seed=0, workers=2)
    assert any("fit 1 of 2" in note for note in getattr(info.value, "__notes__", []))
    # the next call starts a fresh pool and works
    assert len(fit_skills(_four_demos(), [[0, 1], [2, 3]], good, seed=0, workers=2)) == 2


def test_fit_skills_checks_its_arguments():
    from experiments._harness import Settings, fit_skills

    cfg = Settings(n_states=2, max_duration=40, restarts=1, control_weight=1e-4, horizon=10)
    with pytest.raises(ValueError, match="workers must be an int >= 1 .*; got 0"):
        fit_skills(_four_demos(), [[0, 1]], cfg, seed=0, workers=0)
    with pytest.raises(ValueError, match=r"one per training set \(2\); got 1 settings and 2 sensory flags"):
        fit_skills(_four_demos(), [[0, 1], [2]], [cfg], seed=0)


def _children(pid):
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry))
    return out


def _cmdline(pid):
    try:
        with open(f"/proc/{pid}/cmdline") as f:
            return f.read()
    except OSError:
        return ""


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


CHILD = """
import torch
from experiments._harness import Settings, fit_skills
from torchhsmm.data import Demos
N, T = 4, 600
t = torch.linspace(0, 1, T, dtype=torch.float64)
x = torch.stack([torch.stack([t, 0.1 * n + 0.2 * t ** 2], -1) for n in range(N)])
s = torch.stack([torch.full((T, 1), 0.3 + 0.05 * n, dtype=torch.float64) for n in range(N)])
demos = Demos(x, s, torch.full((N,), T), torch.eye(2, dtype=torch.float64).expand(N, 1, 2, 2).clone(),
              torch.zeros(N, 1, 2, dtype=torch.float64), None, 0.01)
cfg = Settings(n_states=6, max_duration=200, restarts=40, control_weight=1e-4, horizon=10)
fit_skills(demos, [[0, 1, 2, 3]] * 20, cfg, seed=0, workers=2)
"""


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads the process table from /proc")
def test_ctrl_c_ends_the_workers_of_fit_skills():
    """SIGINT to the experiment while its fits run in the pool: it stops at once, and no worker is left behind."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    repo = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([repo] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    child = subprocess.Popen([sys.executable, "-c", CHILD], env=env, stderr=subprocess.PIPE, text=True)
    try:
        workers, deadline = [], time.monotonic() + 120
        while time.monotonic() < deadline and child.poll() is None:
            # the pool's workers (a resource tracker may be there too, and ends with its parent)
            workers = [p for p in _children(child.pid) if "spawn_main" in _cmdline(p)]
            if len(workers) == 2:
                break
            time.sleep(0.2)
        assert len(workers) == 2, f"the pool did not start; stderr: {child.stderr.read() if child.poll() is not None else ''}"
        time.sleep(1.0)  # let the workers start fitting
        child.send_signal(signal.SIGINT)
        interrupted = time.monotonic()
        _, err = child.communicate(timeout=120)
        # at once: a worker left to finish its fit (tens of seconds here) would keep the experiment waiting
        assert time.monotonic() - interrupted < 10, "the interrupted experiment waited for its workers' fits"
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode != 0 and "KeyboardInterrupt" in err
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers), "a worker outlived the interrupted experiment"


def test_workers_option_defaults_to_the_cpus_at_most_two_and_to_one_for_quick(capsys):
    import argparse

    from experiments._harness import add_workers_option, default_workers, workers_of

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert default_workers() == max(1, min(2, cpus))
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    add_workers_option(p)
    assert workers_of(p.parse_args([])) == default_workers()
    assert workers_of(p.parse_args(["--quick"])) == 1
    assert workers_of(p.parse_args(["--quick", "--workers", "2"])) == 2
    with pytest.raises(SystemExit):
        p.parse_args(["--workers", "0"])
    assert "invalid an int >= 1 value: '0'" in capsys.readouterr().err


def test_a_failing_dressing_run_ends_the_workers_of_its_submitted_fits(tmp_path, monkeypatch):
    """The main job hands every fit to the pool first; if it then fails (or is interrupted), the
    queued fits are dropped and the workers end at once (the process would otherwise wait for them)."""
    import time

    from experiments import _harness, dressing

    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(dressing, "evaluate", boom)
    start = time.monotonic()
    with pytest.raises(RuntimeError, match="boom"):
        dressing.main(["--quick", "--workers", "2", "--out", str(tmp_path)])
    assert not _harness._POOLS, "the pool must be ended, not kept with fits queued"
    assert time.monotonic() - start < 60
    if os.path.isdir("/proc/self"):
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(p) for p in _workers_of(os.getpid())):
            time.sleep(0.1)
        assert not any(_alive(p) for p in _workers_of(os.getpid())), "a worker outlived the failed run"


def _workers_of(pid):
    return [p for p in _children(pid) if "spawn_main" in _cmdline(p)]
