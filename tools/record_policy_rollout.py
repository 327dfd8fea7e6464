"""Record the single rollouts tests/test_policy_batch.py compares the unbatched policy with (torch.equal).

Recorded with the policy as it was before the batched path (issue 17); run from the repository root:
``python tools/record_policy_rollout.py`` rewrites tests/data/policy_single_rollout.pt (only if the
single path is meant to change)."""
import math, warnings, torch
from experiments.tasks.dressing import synthetic_dressing
from torchhsmm import kernels
from torchhsmm.phase import fit_phase
from torchhsmm.policy import PointMass, ReplanningPolicy, rollout
from torchhsmm.sensorimotor import SensorimotorHSMM
torch.set_num_threads(1)
data = synthetic_dressing(3, 2, generator=torch.Generator().manual_seed(0))
model = SensorimotorHSMM(4, 2, 2, 2, 120)
ys = model.demo_observations(data.demos)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    model.fit(ys, reg=model.regularisation(0.01, 0.02), n_restarts=1, max_iter=10,
              generator=torch.Generator().manual_seed(0), verbose=False)
phase = fit_phase(model, ys)
demo = data.demos.demo(0)
out = {"model": {k: v.clone() for k, v in model.state_dict().items()}, "args": (4, 2, 2, 2, 120),
       "phase": {"loc": phase.loc, "cov": phase.cov, "counts": phase.counts, "durations": phase.durations},
       "x0": demo.x[0].clone(), "A": demo.A.clone(), "b": demo.b.clone(), "s": demo.s[0].clone(),
       "has_end": bool(model.has_end)}
for backend in ("torch", "cpp"):
    with kernels.use_backend(backend):
        policy = ReplanningPolicy(model, phase, horizon=40)
        s = demo.s[0].clone()
        def sensory(t):  # a dropout of 3 ticks in the middle
            return torch.full_like(s, math.nan) if 0.1 <= t < 0.13 else s
        r = rollout(policy, PointMass(demo.x[0], dt=policy.dt / 5), 30, sensory, lambda t: (demo.A, demo.b))
        out[backend] = {k: getattr(r, k).clone() for k in ("x", "v", "u", "filtered", "states", "phi", "K_P", "K_V",
                                                          "reference", "missing_ticks", "hold")}
print({k: v for k, v in out.items() if k in ("has_end",)}, out["torch"]["states"][:, 0].tolist())
torch.save(out, "tests/data/policy_single_rollout.pt")
