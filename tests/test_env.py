"""Control-environment checks (hfrl.physics.env): reward by hand, actuators, termination/reset, soak, seeding."""

import math
import warnings

import numpy as np
import pytest
import torch

from hfrl.physics.env import MU_EVAL_RANGE, MU_TRAIN, KSControlEnv, periodic_gaussian_actuators


def test_reward_matches_hand_computation():
    env = KSControlEnv(num_envs=2, case=1, seed=0)
    x = env.ks.x.float()
    y = torch.stack([torch.sin(2 * math.pi * x / 22.0), torch.zeros(64)])
    u = torch.tensor([[0.5] * 8, [1.0, 0, 0, 0, 0, 0, 0, -1.0]])
    # Δx Σ sin² = L/2 = 11; α Δx Σ u² = 0.1 · 22/64 · (8 · 0.25) and 0.1 · 22/64 · 2; divided by −2·250
    expected = -torch.tensor([11.0 + 0.1 * 22 / 64 * 2.0, 0.1 * 22 / 64 * 2.0]) / 500.0
    assert torch.allclose(env.reward(y, u), expected, atol=1e-6)


def test_step_reward_is_reward_of_next_state_and_clipped_action():
    env = KSControlEnv(num_envs=8, case=2, seed=1)
    env.reset()
    a = torch.linspace(-3, 3, 64).reshape(8, 8)
    obs, r, term, trunc, info = env.step(a)
    assert torch.allclose(r, env.reward(info["final_obs"], a.clamp(-1, 1)), atol=1e-7)
    # case 2: reward uses y − y_ref
    e = info["final_obs"] - env.reference
    assert torch.allclose(r, -(env.dx * (e * e).sum(-1) + 0.1 * env.dx * (a.clamp(-1, 1) ** 2).sum(-1)) / 500,
                          atol=1e-7)


def test_out_of_range_actions_are_clipped():
    e1, e2 = KSControlEnv(num_envs=4, seed=3), KSControlEnv(num_envs=4, seed=3)
    e1.reset(), e2.reset()
    o1, r1, *_ = e1.step(torch.full((4, 8), 7.0))
    o2, r2, *_ = e2.step(torch.ones(4, 8))
    assert torch.equal(o1, o2) and torch.equal(r1, r2)


def test_actuator_profiles():
    x = torch.arange(64, dtype=torch.float64) * 22.0 / 64
    G = periodic_gaussian_actuators(x, 22.0)
    assert G.shape == (8, 64)
    # centres (i + ½)·L/8 fall on grid points 4, 12, …, 60: peak value exactly A = 1 there
    assert torch.allclose(G.max(1).values, torch.ones(8, dtype=torch.float64))
    assert torch.equal(G.argmax(1), torch.arange(4, 64, 8))
    # periodic distance: actuator 0 (centre 1.375) seen across the boundary equals the direct side
    d = 1.375 + 22.0 - x[60]  # distance from x[60] to centre through the wrap
    assert torch.isclose(G[0, 60], torch.exp(-((d / 0.8) ** 2)))
    # independent formula: the minimum over periodic images
    c = 1.375
    imgs = torch.stack([torch.exp(-(((x - c - s) / 0.8) ** 2)) for s in (-22.0, 0.0, 22.0)]).max(0).values
    assert torch.allclose(G[0], imgs, atol=1e-12)


def test_mu_assignment_and_mu_tilde():
    env = KSControlEnv(num_envs=100, seed=0)
    env.reset()
    counts = torch.stack([(env.mu.double() - m).abs().lt(1e-6).sum() for m in MU_TRAIN])
    assert counts.sum() == 100 and counts.max() - counts.min() <= 1
    assert torch.allclose(env.mu_tilde.abs().max(), torch.tensor(10.0), atol=1e-4)
    env.reset(mu=0.1125)
    assert torch.allclose(env.mu, torch.full((100,), 0.1125))


def test_staggered_clocks_and_truncation():
    env = KSControlEnv(num_envs=256, seed=0, episode_steps=50)
    env.reset()
    t0 = env.t.clone()
    assert t0.min() >= 0 and t0.max() < 50 and t0.unique().numel() > 30
    trunc_steps = []
    for k in range(50):
        _, _, term, trunc, info = env.step(torch.zeros(256, 8))
        assert not term.any()
        trunc_steps.append(trunc)
    first = torch.stack(trunc_steps).float().argmax(0)  # each env truncates once, after 50 − t0 steps
    assert torch.equal(first + 1, 50 - t0)


def test_time_limit_truncates_early_and_keeps_the_reward_scale():
    """time_limit 50 of episode_steps 250: the same states and rewards as the 250-step env, truncation after 50
    steps, and the shadow initial states (2 blocks instead of 8) still get their full 100-step burn-in."""
    full = KSControlEnv(num_envs=6, seed=3, staggered=False)
    short = KSControlEnv(num_envs=6, seed=3, staggered=False, time_limit=50)
    assert short.episode_steps == 250 and len(short._blocks) == 2 and len(full._blocks) == 6  # ≤ num_envs blocks
    o_f, _ = full.reset(seed=3)
    o_s, _ = short.reset(seed=3)
    assert torch.equal(o_f, o_s)
    u = torch.linspace(-0.5, 0.5, 48).reshape(6, 8)
    for k in range(50):
        o_f, r_f, _, tr_f, _ = full.step(u)
        o_s, r_s, _, tr_s, info = short.step(u)
        assert torch.allclose(r_s, r_f, rtol=1e-4, atol=0)  # same 1/(2·250) scale (batch size rounds the solve)
        assert not tr_f.any() and bool(tr_s.all()) == (k == 49)
    assert torch.equal(info["episode_length"], torch.full((6,), 50))
    assert torch.equal(short.t, torch.zeros(6, dtype=torch.long))
    for k in range(50):  # the shadows begun at the first truncation: 25 rides × 4 solver steps by the second
        _, _, _, tr_s, info = short.step(u)
    assert bool(tr_s.all()) and torch.equal(info["burn_in"], torch.full((6,), 100))
    stag = KSControlEnv(num_envs=256, seed=0, time_limit=20)
    stag.reset()
    assert stag.t.max() < 20 and stag.t.unique().numel() == 20  # clocks spread over the shorter episode
    for bad in (0, 251, 2.5, True):
        with pytest.raises(ValueError, match="time_limit"):
            KSControlEnv(num_envs=2, time_limit=bad)


def test_termination_and_auto_reset_on_blow_up():
    env = KSControlEnv(num_envs=4, seed=0)
    env.reset()
    env.v[1] = env.ks.to_spectral(100.0 * torch.sin(2 * math.pi * env.ks.x.float() / 22.0))
    env.v[2, 5] = float("nan")
    t_before = env.t.clone()
    obs, r, term, trunc, info = env.step(torch.zeros(4, 8))
    assert term.tolist() == [False, True, True, False]
    for tensor in (obs, r, info["final_obs"], info["episode_return"]):
        assert torch.isfinite(tensor).all()
    assert (info["final_obs"].abs() <= env.max_abs_y).all()
    assert (r[1:3] < r[[0, 3]].min()).all()  # blow-up is penalised, not rewarded
    assert env.t[1] == 0 and env.t[2] == 0 and env.t[0] == t_before[0] + 1
    assert obs[1:3].abs().max() < 5.0  # a fresh, burned-in field
    assert info["burn_in"][1] >= env.burn_in


@pytest.mark.slow
def test_soak_1024_envs_2000_steps_random_actions():
    env = KSControlEnv(num_envs=1024, seed=0, case=3)
    obs, _ = env.reset()
    g = torch.Generator().manual_seed(0)
    bad = torch.zeros((), dtype=torch.bool)
    for _ in range(2000):
        a = torch.rand(1024, 8, generator=g) * 2 - 1
        obs, r, term, trunc, info = env.step(a)
        bad |= ~torch.isfinite(obs).all() | ~torch.isfinite(r).all()
    assert not bad
    assert torch.allclose(obs.mean(-1), torch.full((1024,), 0.5), atol=1e-5)  # case 3 mean stays pinned


def test_determinism():
    def roll(seed):
        env = KSControlEnv(num_envs=16, seed=seed, episode_steps=20)
        obs, _ = env.reset()
        out = [obs]
        for k in range(30):
            obs, *_ = env.step(torch.full((16, 8), 0.3 * math.sin(k)))
            out.append(obs)
        return torch.stack(out)

    a, b, c = roll(7), roll(7), roll(8)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_bad_inputs_raise_value_errors():
    env = KSControlEnv(num_envs=4)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(4, 7))
    with pytest.raises(ValueError, match="floating"):
        env.step(torch.zeros(4, 8, dtype=torch.long))
    with pytest.raises(ValueError, match="device"):
        env.step(torch.zeros(4, 8, device="meta"))
    with pytest.raises(ValueError, match="finite"):
        env.step(torch.full((4, 8), float("nan")))
    with pytest.raises(ValueError, match="torch.Tensor"):
        env.step([[0.0] * 8] * 4)
    with pytest.raises(ValueError, match="case"):
        KSControlEnv(case=4)
    with pytest.raises(ValueError, match="mu"):
        KSControlEnv(num_envs=2, mu=[0.1, float("inf")]).reset()
    with pytest.raises(ValueError, match="mu"):
        env.reset(mu=[0.1, 0.2])


def test_nan_action_does_not_corrupt_state():
    env = KSControlEnv(num_envs=2, seed=0)
    env.reset()
    with pytest.raises(ValueError):
        env.step(torch.tensor([[float("nan")] * 8, [0.0] * 8]))
    assert torch.isfinite(env.v).all()


def test_reset_with_explosive_forcing_never_returns_non_finite_values():
    with pytest.warns(UserWarning, match="outside"):
        env = KSControlEnv(num_envs=3, mu=[0.0, 1000.0, -1000.0], seed=0)
    obs, info = env.reset()
    assert torch.isfinite(obs).all() and torch.isfinite(env.shadow).all()
    obs, r, term, trunc, info = env.step(torch.zeros(3, 8))
    assert term.tolist() == [False, True, True]  # the huge forcing blows the field up at once
    assert torch.isfinite(obs).all() and torch.isfinite(r).all() and torch.isfinite(info["final_obs"]).all()


def test_model_rollout_is_the_envs_own_dynamics_and_leaves_the_env_alone():
    """``model_rollout`` with a fixed action sequence reproduces ``step``'s fields and rewards from the same
    state (γ = 1 sums them; γ < 1 discounts them), keeps gradients to the actions, and does not move the env."""
    env = KSControlEnv(3, 3, seed=2, staggered=False, episode_steps=20, dtype=torch.float64)
    y0, _ = env.reset(seed=2)
    state = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in env.state_dict().items()}
    # some clipped
    acts = [torch.linspace(-1.5, 1.5, 24, dtype=torch.float64).reshape(3, 8) * (k + 1) / 3 for k in range(3)]
    it = iter(acts)
    w = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    ret, ok, y3 = env.model_rollout(y0, lambda y: next(it) * w / 0.7, 3)
    ret.sum().backward()
    assert w.grad is not None and float(w.grad.abs()) > 0
    for k, v in env.state_dict().items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(v, state[k]), k
    it = iter(acts)
    ret_d, _, _ = env.model_rollout(y0, lambda y: next(it), 3, gamma=0.5)
    rs, y = [], y0
    for a in acts:
        y, r, term, trunc, _ = env.step(a)
        rs.append(r)
    torch.testing.assert_close(y3.detach(), y, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(ret.detach(), sum(rs), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(ret_d, rs[0] + 0.5 * rs[1] + 0.25 * rs[2], rtol=1e-9, atol=1e-12)
    assert torch.equal(ok, torch.ones(3, dtype=torch.float64))


@pytest.mark.parametrize("mu", [3000.0, 1e6])
def test_no_non_finite_value_leaves_step_at_extreme_mu(mu):
    """At μ = 3000 and 1e6 the shadow initial states blow up during their burn-in; the same-step auto-reset must not
    swap a NaN state in (it did: NaN observations from the first step at μ = 3000). Every step terminates and
    resets with finite values, for zero, extreme (±1) and far-out-of-range (clipped) actions."""
    with pytest.warns(UserWarning, match="outside"):
        env = KSControlEnv(num_envs=6, mu=[mu, -mu, mu, -mu, 0.0, 0.1], seed=0, shadow_blocks=2)
    obs, _ = env.reset()
    assert torch.isfinite(obs).all()
    acts = [torch.zeros(6, 8), torch.ones(6, 8), -torch.ones(6, 8), torch.full((6, 8), 1e30),
            torch.tensor([[1.0, -1.0] * 4] * 6)]
    for k in range(60):
        obs, r, term, trunc, info = env.step(acts[k % len(acts)])
        for name, t in (("obs", obs), ("reward", r), ("final_obs", info["final_obs"]),
                        ("episode_return", info["episode_return"]), ("mu_tilde", info["mu_tilde"])):
            assert torch.isfinite(t).all(), (k, name)
        assert bool(term[:4].all()), k  # the extreme-μ envs blow up at once, every step
        assert not term[4:].any()
        assert torch.isfinite(env.v).all() and torch.isfinite(env.shadow).all()
        assert (obs.abs() <= env.max_abs_y).all()


def test_mu_beyond_the_dtype_is_refused_and_mu_outside_the_eval_range_warns_once():
    with pytest.raises(ValueError, match="mu.*largest finite"):
        KSControlEnv(num_envs=2, mu=1e39)  # finite in float64, inf in the env's float32
    env = KSControlEnv(num_envs=2, mu=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset()
        env.reset(mu=list(MU_EVAL_RANGE))  # the range's ends are inside it
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        env.reset(mu=5.0)
        env.reset(mu=[0.0, -7.0])
        env.reset()
    assert len(w) == 1 and "mu=5" in str(w[0].message) and "[-0.3, 0.3]" in str(w[0].message)
    assert w[0].filename == __file__  # attributed to the caller's line
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        KSControlEnv(num_envs=2, mu=[0.0, -0.31])  # once per env instance: a new env warns again
    assert len(w) == 1 and "mu=-0.31" in str(w[0].message)


def test_eval_range_is_the_dense_sweeps_range():
    from hfrl.experiments.evaluation import DENSE_MU

    assert (float(np.min(DENSE_MU)), float(np.max(DENSE_MU))) == MU_EVAL_RANGE


def test_bad_mu_in_reset_leaves_the_env_as_it_was():
    """A refused ``reset(mu=...)`` used to be stored before it was checked, so every later plain ``reset()`` raised."""
    env = KSControlEnv(num_envs=4, mu=0.05, seed=3)
    o1, _ = env.reset(seed=3)
    for bad in ([0.1, 0.2], "abc", [0.1, "x", 0.2, 0.3], True, [float("nan")] * 4):
        with pytest.raises(ValueError, match="mu"):
            env.reset(seed=11, mu=bad)
    o2, info = env.reset(seed=3)  # the constructor's μ, and the refused calls did not reseed or move anything
    assert torch.equal(o1, o2) and torch.allclose(info["mu"], torch.full((4,), 0.05))


@pytest.mark.parametrize("n", [np.int64(4), np.int32(4), torch.tensor(4).item()])
def test_integer_types_are_accepted(n):
    env = KSControlEnv(num_envs=n, case=np.int64(2), substeps=np.int16(4), seed=np.int64(1), time_limit=np.int64(250))
    assert type(env.num_envs) is int and env.num_envs == 4
    obs, _ = env.reset(seed=np.int64(1))
    ref = KSControlEnv(num_envs=4, case=2, seed=1)
    assert torch.equal(obs, ref.reset(seed=1)[0])


@pytest.mark.parametrize("bad", [True, False, 4.0, "4", 0, -2, None])
def test_bad_num_envs_is_one_clear_value_error(bad):
    with pytest.raises(ValueError, match=r"num_envs must be a positive integer.*got"):
        KSControlEnv(num_envs=bad)


@pytest.mark.parametrize("mu", ["abc", True, [0.1, True], [0.1, "a"], {"a": 1}, object(), torch.tensor([True, False]),
                                 [0.1, 0.2, 0.3]])
def test_bad_mu_is_one_clear_value_error(mu):
    with pytest.raises(ValueError, match=r"^mu must"):
        KSControlEnv(num_envs=2, mu=mu)


@pytest.mark.parametrize("mu", [0.1, np.float32(0.1), np.int64(0), [0.1, -0.1], (0.1, -0.1), np.array([0.1, -0.1]),
                                torch.tensor([0.1, -0.1]), torch.tensor(0.1), [np.float64(0.1), 0]])
def test_mu_forms(mu):
    env = KSControlEnv(num_envs=2, mu=mu)
    _, info = env.reset()
    want = torch.as_tensor(np.broadcast_to(np.asarray(mu if not isinstance(mu, torch.Tensor) else mu.numpy(),
                                                      dtype=np.float64), (2,)).copy())
    assert torch.allclose(info["mu"].double(), want, atol=1e-7)


@pytest.mark.parametrize("env_dev, act_dev", [("cpu:0", "cpu"), ("cpu", "cpu:0"), (torch.device("cpu", 0), "cpu")])
def test_device_spellings_are_one_device(env_dev, act_dev):
    """An env on "cpu:0" refused zero actions made on "cpu" ("actions must be on the env's device cpu:0, got cpu");
    on CUDA the same happened for "cuda" against tensors on "cuda:0". Both spellings now step the same env."""
    env = KSControlEnv(num_envs=4, device=env_dev, seed=0)
    ref = KSControlEnv(num_envs=4, device="cpu", seed=0)
    assert env.device == torch.device("cpu") and env.ks.device == torch.device("cpu")
    o, _ = env.reset()
    assert torch.equal(o, ref.reset()[0])
    a = torch.full((4, 8), 0.5, device=act_dev)
    o, r, *_ = env.step(a)
    o_ref, r_ref, *_ = ref.step(a)
    assert torch.equal(o, o_ref) and torch.equal(r, r_ref)
    with pytest.raises(ValueError, match="device"):
        KSControlEnv(num_envs=2, device="gpu")
