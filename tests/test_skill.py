"""torchhsmm.skill: fit, save/load round trip (bit-identical), format version, errors, repr."""

import math

import pytest
import torch

from torchhsmm import HSMM, Filter, Skill
from torchhsmm.data import stack_demos
from torchhsmm.phase import PhaseModel
from torchhsmm.sensorimotor import SensorimotorHSMM
from torchhsmm.skill import FORMAT_VERSION, data_digest


def _reach_demos(n=3, seed=0, velocity_len=60):
    """Small 2-D reaches to a target (frame 2, also sensed), in cm: two phases, then a hold."""
    g = torch.Generator().manual_seed(seed)
    xs, ss, A, b = [], [], torch.zeros(n, 2, 2, 2, dtype=torch.float64), torch.zeros(n, 2, 2, dtype=torch.float64)
    for i in range(n):
        target = torch.tensor([30.0, 20.0], dtype=torch.float64) + 8 * torch.rand(2, generator=g, dtype=torch.float64)
        a = math.radians(170 + 20 * float(torch.rand(1, generator=g)))
        R = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
        A[i, 0], A[i, 1], b[i, 1] = torch.eye(2, dtype=torch.float64), R, target
        via = target + R @ torch.tensor([10.0, 0.0], dtype=torch.float64)
        T1, T2 = 25 + i, 15 + i
        s1 = torch.linspace(0, 1, T1, dtype=torch.float64)[:, None]
        s2 = torch.linspace(0, 1, T2, dtype=torch.float64)[:, None]
        x = torch.cat([via * s1, via + (target - via) * s2, target.expand(8, 2)])
        x = x + 0.05 * torch.randn(x.shape, generator=g, dtype=torch.float64)
        xs.append(x)
        ss.append(target.expand(len(x), 2).clone())
    return stack_demos(xs, ss, A, b, dt=0.01, length_unit="cm", labels=["reach"] * n)


@pytest.fixture(scope="module")
def demos():
    return _reach_demos()


@pytest.fixture(scope="module")
def skill(demos):
    return Skill.fit(demos, n_states=3, n_restarts=2, max_iter=20, seed=3)


def test_stack_demos_converts_the_unit_to_metres():
    d = _reach_demos(n=2)
    assert float(d.x[..., 0].max()) < 1.0  # 30-38 cm targets, in metres
    cm = stack_demos([d.demo(0).x * 100], [d.demo(0).s * 100], d.A[:1], d.b[:1] * 100, length_unit="cm")
    torch.testing.assert_close(cm.x[0, : d.lengths[0]], d.demo(0).x, rtol=1e-15, atol=0)
    torch.testing.assert_close(cm.b, d.b[:1], rtol=1e-15, atol=0)
    with pytest.raises(ValueError, match="length_unit must be one of"):
        stack_demos([d.demo(0).x], [d.demo(0).s], d.A[:1], d.b[:1], length_unit="inch")


def test_fit_records_settings_and_provenance(skill, demos):
    st = skill.settings
    assert (st.n_states, st.seed, st.dt, st.sensory, st.n_restarts) == (3, 3, 0.01, True, 2)
    assert skill.provenance["data_digest"] == data_digest(demos)
    assert skill.provenance["n_demos"] == 3 and skill.provenance["labels"] == ["reach"] * 3
    assert skill.fit_result is not None and skill.fit_result.log_likelihood.shape == (2,)
    assert isinstance(skill.model, SensorimotorHSMM) and isinstance(skill.phase, PhaseModel)


def test_same_seed_repeats_the_fit_and_no_seed_draws_one(demos, skill):
    again = Skill.fit(demos, n_states=3, n_restarts=2, max_iter=20, seed=skill.settings.seed)
    for k, v in skill.model.state_dict().items():
        assert torch.equal(v, again.model.state_dict()[k]), k
    fresh = Skill.fit(demos, n_states=3, n_restarts=1, max_iter=2)
    assert isinstance(fresh.settings.seed, int) and fresh.settings.seed >= 0


def test_data_digest_ignores_padding_and_sees_the_data(demos):
    padded = demos._replace(x=torch.cat([demos.x, demos.x[:, -1:]], 1), s=torch.cat([demos.s, demos.s[:, -1:]], 1))
    assert data_digest(padded) == data_digest(demos)
    moved = demos._replace(x=demos.x.clone())
    moved.x[0, 0, 0] += 1e-9
    assert data_digest(moved) != data_digest(demos)


def test_round_trip_is_bit_identical(skill, demos, tmp_path, kernel_backend):
    path = skill.save(tmp_path / "skill.pt")
    raw = torch.load(path, weights_only=True)  # the file needs nothing but tensors and plain values
    assert raw["version"] == FORMAT_VERSION and raw["model"]["class"] == "SensorimotorHSMM"
    loaded = Skill.load(path)
    assert loaded.settings == skill.settings and loaded.provenance == skill.provenance
    assert loaded.model.config() == skill.model.config()
    for f in PhaseModel._fields:
        assert torch.equal(getattr(loaded.phase, f), getattr(skill.phase, f)), f
    ys = skill.model.demo_observations(demos)
    for y in ys:
        assert torch.equal(skill.model.log_prob(y), loaded.model.log_prob(y))
    assert torch.equal(skill.log_prob(demos), loaded.log_prob(demos)) and skill.log_prob(demos).shape == (3,)
    assert all(torch.equal(a, b) for a, b in zip(skill.state_sequences(demos), loaded.state_sequences(demos)))
    # filter steps
    f1, f2 = Filter(skill.model), Filter(loaded.model)
    for t in range(ys[0].shape[0]):
        a, b = f1.step(ys[0][t]), f2.step(ys[0][t])
        assert torch.equal(a.probs, b.probs) and torch.equal(a.log_increment, b.log_increment)
    # a whole rollout in a situation of the data
    demo = demos.demo(1)
    r1 = skill.reproduce(demo.x[0], demo.A, demo.b, s=demo.s[0], n_steps=30, horizon=20)
    r2 = loaded.reproduce(demo.x[0], demo.A, demo.b, s=demo.s[0], n_steps=30, horizon=20)
    for name in ("x", "v", "u", "filtered", "states", "phi", "targets", "K_P"):
        assert torch.equal(getattr(r1, name), getattr(r2, name)), name
    assert loaded.fit_result is None


def test_reproduction_follows_the_demos(skill, demos):
    for n in range(demos.n_demos):
        demo = demos.demo(n)
        run = skill.reproduce(demo.x[0], demo.A, demo.b, s=demo.s[0], n_steps=int(demos.lengths[n]))
        x = run.x[::5]  # planning ticks, aligned with the demo's steps
        # reaches of about 43 cm: within 5 cm RMSE of the demo and passing within 2 cm of its target
        assert 100 * float(((x - demo.x) ** 2).sum(-1).mean().sqrt()) < 5.0
        assert float((x - demo.b[1]).norm(dim=-1).min()) < 0.02


def test_plain_hsmm_round_trip(tmp_path, kernel_backend):
    g = torch.Generator().manual_seed(0)
    model = HSMM(2, 3, 40, groups={"a": [0, 1], "b": [2]}, covariance="full")
    x = [torch.randn(30, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 3.0]) * (i % 2)
         for i in range(4)]
    model.fit(x, n_restarts=2, max_iter=5, generator=g, verbose=False)
    model.censored_only_states = [1]
    path = Skill(model).save(tmp_path / "h.pt")
    loaded = Skill.load(path)
    assert isinstance(loaded.model, HSMM) and loaded.phase is None and loaded.settings is None
    assert loaded.model.groups == model.groups and loaded.model.covariance == "full"
    assert loaded.model.censored_only_states == [1]
    assert torch.equal(loaded.model.log_prob(x[0]), model.log_prob(x[0]))
    with pytest.raises(ValueError, match="policy needs a SensorimotorHSMM"):
        loaded.policy(dt=0.01)


def test_float32_model_round_trip(demos, tmp_path):
    d32 = demos._replace(x=demos.x.float(), s=demos.s.float(), A=demos.A.float(), b=demos.b.float())
    skill = Skill.fit(d32, n_states=2, n_restarts=1, max_iter=5, seed=0)
    loaded = Skill.load(skill.save(tmp_path / "f32.pt"))
    assert loaded.model.means.dtype == torch.float32
    y = skill.model.demo_observations(d32)[0]
    assert torch.equal(skill.model.log_prob(y), loaded.model.log_prob(y))


def test_version_1_file_with_wrapped_buffers_loads(skill, demos, tmp_path):
    # format 1 stored a SensorimotorHSMM's buffers as "hsmm.<name>" (the model wrapped an HSMM then)
    raw = torch.load(skill.save(tmp_path / "skill.pt"), weights_only=True)
    raw["version"] = 1
    raw["model"]["state"] = {f"hsmm.{k}": v for k, v in raw["model"]["state"].items()}
    torch.save(raw, tmp_path / "v1.pt")
    loaded = Skill.load(tmp_path / "v1.pt")
    for k, v in skill.model.state_dict().items():
        assert torch.equal(loaded.model.state_dict()[k], v), k
    y = skill.model.demo_observations(demos)[0]
    assert torch.equal(loaded.model.log_prob(y), skill.model.log_prob(y))
    raw["version"] = 2  # the same prefixed keys under version 2 are not this model's buffers
    torch.save(raw, tmp_path / "v2_prefixed.pt")
    with pytest.raises(ValueError, match=r"the saved buffers do not fit a SensorimotorHSMM"):
        Skill.load(tmp_path / "v2_prefixed.pt")


def test_unknown_version_and_foreign_files(skill, tmp_path):
    path = skill.save(tmp_path / "skill.pt")
    raw = torch.load(path, weights_only=True)
    raw["version"] = 99
    torch.save(raw, tmp_path / "future.pt")
    with pytest.raises(ValueError, match=r"future\.pt' has skill format version 99; .* reads versions \[1, 2\]"):
        Skill.load(tmp_path / "future.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"other\.pt' is not a torchhsmm skill file \(no format"):
        Skill.load(tmp_path / "other.pt")
    (tmp_path / "text.pt").write_text("not a torch file")
    with pytest.raises(ValueError, match=r"text\.pt' is not a torchhsmm skill file \(torch.load failed"):
        Skill.load(tmp_path / "text.pt")
    with pytest.raises(ValueError, match=r"path '.*missing\.pt' is not a file"):
        Skill.load(tmp_path / "missing.pt")
    with pytest.raises(TypeError, match="path must be a str or os.PathLike; got int"):
        Skill.load(3)
    with pytest.raises(ValueError, match=r"folder '.*nowhere' does not exist"):
        skill.save(tmp_path / "nowhere" / "s.pt")
    raw = torch.load(path, weights_only=True)
    raw["phase"]["extra_field"] = torch.zeros(1)
    torch.save(raw, tmp_path / "extra.pt")
    with pytest.raises(ValueError, match=r"phase field\(s\) \['extra_field'\] unknown"):
        Skill.load(tmp_path / "extra.pt")
    raw = torch.load(path, weights_only=True)
    raw["model"]["state"].pop(next(k for k in raw["model"]["state"] if k.endswith("means")))
    torch.save(raw, tmp_path / "short.pt")
    with pytest.raises(ValueError, match="saved buffers do not fit a SensorimotorHSMM"):
        Skill.load(tmp_path / "short.pt")


def test_bad_arguments(demos, skill):
    with pytest.raises(TypeError, match="demos must be a torchhsmm.data.Demos; got list"):
        Skill.fit([demos.x[0]], n_states=2)
    with pytest.raises(ValueError, match="n_states must be an int >= 1; got 0"):
        Skill.fit(demos, n_states=0)
    with pytest.raises(ValueError, match="reg_motor must be a finite standard deviation >= 0"):
        Skill.fit(demos, n_states=2, reg_motor=-1.0)
    with pytest.raises(ValueError, match="reg_velocity = 0.1 was given for a model without velocity"):
        Skill.fit(demos, n_states=2, reg_velocity=0.1)
    with pytest.raises(ValueError, match="seed must be None or an int >= 0; got -1"):
        Skill.fit(demos, n_states=2, seed=-1)
    with pytest.raises(ValueError, match=r"dt = 0.02 s differs from the 0.01 s per step"):
        skill.policy(dt=0.02)
    with pytest.raises(ValueError, match=r"start has shape \(3,\); expected \(2,\)"):
        skill.reproduce(torch.zeros(3, dtype=torch.float64), demos.A[0], demos.b[0], s=demos.s[0, 0])
    with pytest.raises(ValueError, match="s is None; this skill senses 2 values"):
        skill.reproduce(torch.zeros(2, dtype=torch.float64), demos.A[0], demos.b[0])
    with pytest.raises(TypeError, match="model must be a SensorimotorHSMM or an HSMM; got str"):
        Skill("model")
    with pytest.raises(TypeError, match="provenance must hold JSON-able values only"):
        Skill(skill.model, provenance={"t": torch.zeros(1)})


def test_config_round_trip_and_errors():
    sm = SensorimotorHSMM(3, 2, 2, 1, 20, velocity=True, dtype=torch.float32)
    sm.censored_only_states = [2]
    back = SensorimotorHSMM.from_config(sm.config())
    assert back.config() == sm.config() and back.groups == sm.groups
    assert back.covariance == "block" and back.means.dtype == torch.float32
    with pytest.raises(ValueError, match="config\\['dtype'\\] must name a floating torch dtype"):
        HSMM.from_config({**HSMM(2, 2, 5).config(), "dtype": "int64"})
    with pytest.raises(ValueError, match="config does not describe the model HSMM"):
        HSMM.from_config({"n_states": 2})


def test_repr_is_a_summary(skill):
    text = repr(skill)
    assert text.startswith("Skill(SensorimotorHSMM(K=3, frames=2, d=2, sensory=2")
    assert "seed 3" in text and "sha256:" in text and "tensor(" not in text
    assert len(text) < 800


def test_velocity_skill_round_trip(demos, tmp_path):
    skill = Skill.fit(demos, n_states=3, velocity=True, n_restarts=1, max_iter=10, seed=1)
    assert skill.settings.reg_velocity == 0.05 and skill.phase.loc.shape == (3, 2, 5)  # [φ, ξ_P, ξ_V]
    loaded = Skill.load(skill.save(tmp_path / "v.pt"))
    assert loaded.model.velocity and torch.equal(loaded.log_prob(demos), skill.log_prob(demos))
    demo = demos.demo(0)
    r1 = skill.reproduce(demo.x[0], demo.A, demo.b, s=demo.s[0], n_steps=10, horizon=15)
    r2 = loaded.reproduce(demo.x[0], demo.A, demo.b, s=demo.s[0], n_steps=10, horizon=15)
    assert torch.equal(r1.x, r2.x) and torch.equal(r1.targets, r2.targets)
