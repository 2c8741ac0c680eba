"""Symmetries of case 1 (hfrl.training.symmetry): checked against the solver itself, the group structure, the
equivariant group average, replay augmentation, config validation and the trainer's equivariant policy."""

import pytest
import torch

from hfrl.experiments.profiles import make_config
from hfrl.physics.env import KSControlEnv
from hfrl.training.symmetry import KSSymmetry


def _one_control_step(env, y, u, mu):
    v = env.ks.step_spectral(env.ks.to_spectral(y), env.forcing_spectral(mu, u), env.substeps, mean=0.0)
    return env.ks.to_physical(v)


@pytest.fixture(scope="module")
def setup():
    env = KSControlEnv(num_envs=5, device="cpu", seed=3, dtype=torch.float64, staggered=False)
    mu = torch.tensor([0.2, -0.1, 0.0, 0.15, -0.225], dtype=torch.float64)
    y, _ = env.reset(seed=3, mu=mu)  # burned-in chaotic fields
    u = torch.rand(5, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 2 - 1
    return env, y, u, mu


def test_every_element_commutes_with_a_control_step_and_keeps_the_reward(setup):
    env, y, u, mu = setup
    sym = KSSymmetry(64, 8)
    y1 = _one_control_step(env, y, u, mu)
    for g in range(sym.order):
        gy1 = _one_control_step(env, sym.obs(y, g), sym.action(u, g), mu)  # same μ: the subgroup keeps it
        assert (gy1 - sym.obs(y1, g)).abs().max() < 1e-12 * y1.abs().max()
        torch.testing.assert_close(env.reward(gy1, sym.action(u, g)), env.reward(y1, u), rtol=1e-12, atol=0)


def test_flip_elements_map_a_control_step_at_mu_to_one_at_minus_mu(setup):
    """The four elements outside the Klein group (T_{L/4}, T_{3L/4}, R, R∘T_{L/2}) negate μ (D4 = ⟨T_{L/4}, R⟩)."""
    env, y, u, mu = setup
    sym = KSSymmetry(64, 8, mu_flip=True)
    assert sym.order == 8 and sym.mu_sign.tolist() == [1.0] * 4 + [-1.0] * 4
    y1 = _one_control_step(env, y, u, mu)
    for g in range(4, 8):
        gy1 = _one_control_step(env, sym.obs(y, g), sym.action(u, g), -mu)
        assert (gy1 - sym.obs(y1, g)).abs().max() < 1e-12 * y1.abs().max()
        torch.testing.assert_close(env.reward(gy1, sym.action(u, g)), env.reward(y1, u), rtol=1e-12, atol=0)
        # negative control: at +μ the same image is not a control step (μ ≠ 0 rows)
        wrong = _one_control_step(env, sym.obs(y, g), sym.action(u, g), mu)
        assert (wrong - sym.obs(y1, g)).abs().amax(1)[mu != 0].min() > 1e-4


def test_an_eighth_domain_shift_is_not_a_symmetry_at_nonzero_mu(setup):
    """Negative control: T_{L/8} turns the forcing cos(4πx/L) into a sine, so the check above would fail."""
    env, y, u, mu = setup
    shift = lambda z, k: z[:, (torch.arange(z.shape[1]) - k * z.shape[1] // 8) % z.shape[1]]
    a = shift(_one_control_step(env, y, u, mu), 1)
    b = _one_control_step(env, shift(y, 1), shift(u, 1), mu)
    err = (a - b).abs().amax(1)
    assert err[mu != 0].min() > 1e-4 and err[mu == 0].max() < 1e-12  # at μ = 0 every shift is a symmetry


def test_group_structure_klein_four():
    sym = KSSymmetry(16, 4)
    y = torch.randn(3, 16, dtype=torch.float64)
    u = torch.randn(3, 4, dtype=torch.float64)
    images = []
    for g in range(4):
        torch.testing.assert_close(sym.obs(sym.obs(y, g), g), y)  # involutions
        torch.testing.assert_close(sym.action(sym.action(u, g), g), u)
        images.append(sym.obs(y, g))
    for g in range(4):  # closure: g∘h is again an element
        for h in range(4):
            gh = sym.obs(sym.obs(y, h), g)
            assert any(torch.allclose(gh, im) for im in images)
    # hand-worked: element 1 is the half-domain shift, element 2 the reflection after a quarter shift
    torch.testing.assert_close(sym.action(u, 1), u[:, [2, 3, 0, 1]])
    torch.testing.assert_close(sym.action(u, 2), -u[:, [2, 1, 0, 3]])  # u_i ← −u_{n−1−(i−1)}
    with pytest.raises(ValueError, match="n_grid"):
        KSSymmetry(62, 8)


def test_group_structure_d4_with_mu_flip():
    sym = KSSymmetry(16, 4, mu_flip=True)
    y = torch.randn(3, 16, dtype=torch.float64)
    u = torch.randn(3, 4, dtype=torch.float64)
    images = [sym.obs(y, g) for g in range(8)]
    for g in range(8):
        torch.testing.assert_close(sym.action_inverse(sym.action(u, g), g), u)
        for h in range(8):  # closure, and μ's sign multiplies: s_{g∘h} = s_g s_h
            gh = sym.obs(sym.obs(y, h), g)
            k = [i for i, im in enumerate(images) if torch.allclose(gh, im)]
            assert len(k) == 1 and sym.mu_sign[k[0]] == sym.mu_sign[g] * sym.mu_sign[h]
    # hand-worked: element 4 is the quarter shift (T u)_i = u_{i−1}, not an involution; element 6 is R
    torch.testing.assert_close(sym.action(u, 4), u[:, [3, 0, 1, 2]])
    torch.testing.assert_close(sym.action_inverse(u, 4), u[:, [1, 2, 3, 0]])
    torch.testing.assert_close(sym.action(u, 6), -u[:, [3, 2, 1, 0]])
    with pytest.raises(ValueError, match="mu_flip"):
        KSSymmetry(16, 4, mu_flip=1)


def test_group_average_with_mu_flip_is_d4_equivariant():
    sym = KSSymmetry(64, 8, mu_flip=True)
    gen = torch.Generator().manual_seed(2)
    W = 0.1 * torch.randn(64, 8, dtype=torch.float64, generator=gen)
    c = torch.randn(8, dtype=torch.float64, generator=gen)
    policy = lambda y, mu: torch.tanh(y @ W + mu * c + 0.3)  # no symmetry of its own, μ-dependent
    avg = lambda y, mu: sym.average(lambda z: policy(z, mu), y, lambda z: policy(z, -mu))
    y, mu = torch.randn(5, 64, dtype=torch.float64), 0.7
    base = avg(y, mu)
    for g in range(8):
        torch.testing.assert_close(avg(sym.obs(y, g), float(sym.mu_sign[g]) * mu), sym.action(base, g))
    # without the flipped policy the μ-flipping half would be silently dropped: refused, and vice versa
    with pytest.raises(ValueError, match="flipped"):
        sym.average(lambda z: policy(z, mu), y)
    with pytest.raises(ValueError, match="flipped"):
        KSSymmetry(64, 8).average(lambda z: policy(z, mu), y, lambda z: policy(z, -mu))


def test_group_average_is_equivariant_and_per_row_elements_match_the_scalar_form():
    sym = KSSymmetry(64, 8)
    W = 0.1 * torch.randn(64, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    policy = lambda y: torch.tanh(y @ W + 0.3)  # no symmetry of its own
    y = torch.randn(6, 64, dtype=torch.float64)
    avg = sym.average(policy, y)
    for g in range(sym.order):
        if g:  # the identity is trivially equivariant
            assert not torch.allclose(policy(sym.obs(y, g)), sym.action(policy(y), g))
        torch.testing.assert_close(sym.average(policy, sym.obs(y, g)), sym.action(avg, g))
    g = torch.tensor([0, 1, 2, 3, 2, 1])
    rows = torch.stack([sym.obs(y[i:i + 1], int(g[i]))[0] for i in range(6)])
    torch.testing.assert_close(sym.obs(y, g), rows)


@pytest.mark.parametrize("mu_flip", [False, True])
def test_augment_moves_obs_action_and_next_obs_by_the_same_element(mu_flip):
    """…and μ: unchanged (the very tensor) without the flip; negated exactly on the flipping elements with it."""
    sym = KSSymmetry(64, 8, mu_flip=mu_flip)
    B = 400
    y, y2, u = torch.randn(B, 64), torch.randn(B, 64), torch.rand(B, 8) * 2 - 1
    batch = {"obs": y, "next_obs": y2, "action": u, "reward_n": torch.randn(B), "mu": torch.rand(B) * 20 - 10}
    out = sym.augment(batch, torch.Generator().manual_seed(0))
    assert out["reward_n"] is batch["reward_n"] and (mu_flip or out["mu"] is batch["mu"])
    seen = set()
    for i in range(B):
        g = next(g for g in range(sym.order) if torch.equal(sym.obs(y[i:i + 1], g), out["obs"][i:i + 1]))
        seen.add(g)
        assert torch.equal(sym.obs(y2[i:i + 1], g), out["next_obs"][i:i + 1])
        assert torch.equal(sym.action(u[i:i + 1], g), out["action"][i:i + 1])
        assert out["mu"][i] == (batch["mu"][i] if g < 4 else -batch["mu"][i])
    assert seen == set(range(sym.order))


def test_config_refuses_symmetry_where_it_does_not_hold():
    with pytest.raises(ValueError, match="symmetry"):
        make_config("smoke", case=2, symmetry="augment")
    with pytest.raises(ValueError, match="symmetry"):
        make_config("smoke", symmetry="equivariant", obs_norm=True)
    with pytest.raises(ValueError, match="symmetry"):
        make_config("smoke", symmetry="augment", env_kwargs={"n_actuators": 6})
    with pytest.raises(ValueError, match="symmetry"):
        make_config("smoke", symmetry="mirror")
    with pytest.raises(ValueError, match="mu_flip"):
        make_config("smoke", mu_flip=True)  # symmetry "none"
    with pytest.raises(ValueError, match="mu_flip"):
        make_config("smoke", symmetry="augment", mu_flip=True, mu_grid=(-0.2, 0.0, 0.1))
    with pytest.raises(ValueError, match="mu_flip"):
        make_config("smoke", symmetry="augment", mu_flip=True, sampling="stratified")
    with pytest.raises(ValueError, match="mu_flip"):
        make_config("smoke", symmetry="augment", mu_flip="yes")
    make_config("smoke", symmetry="augment", mu_flip=True, mu_grid=(-0.2, 0.0, 0.2))
    make_config("smoke", symmetry="augment", obs_norm=True)  # augmentation alone works on raw samples
    # the cpu profile's symmetry applies to case 1 only; other cases get none unless it is asked for explicitly
    assert make_config("cpu").symmetry == "equivariant" and make_config("cpu", case=2).symmetry == "none"
    # and so does its μ flip (which also needs uniform sampling)
    assert make_config("cpu").mu_flip and not make_config("cpu", case=2).mu_flip
    # turning the group or uniform sampling off alone is refused (what a user sets is what runs), not adjusted
    for change in (dict(symmetry="none"), dict(sampling="stratified")):
        with pytest.raises(ValueError, match="mu_flip"):
            make_config("cpu", **change)
        assert not make_config("cpu", mu_flip=False, **change).mu_flip
    # the profile's shared start (ρ 0.1) is case 1's too; cases 2-3 get the paper's ρ = 1 unless it is given
    from hfrl.agents import make_hyper_config as hyper_config
    assert make_config("cpu").agent_kwargs["mu_dependent_init"] == 0.1
    for case in (2, 3):
        cfg = make_config("cpu", case=case)
        assert hyper_config("mlp", **cfg.agent_kwargs).mu_dependent_init == 1.0
        assert cfg.agent_kwargs["hidden"] == 256  # the rest of the profile's agent_kwargs stays
        kept = make_config("cpu", case=case, agent_kwargs={"mu_dependent_init": 0.1})
        assert kept.agent_kwargs["mu_dependent_init"] == 0.1


@pytest.mark.parametrize("encoder,mu_flip", [("mlp", False), ("concat", False), ("mlp", True), ("concat", True)])
def test_equivariant_training_gives_an_equivariant_policy(tmp_path, monkeypatch, encoder, mu_flip):
    from hfrl.experiments import runs
    from hfrl.experiments.runner import train

    monkeypatch.setenv(runs.RUNS_ENV_VAR, str(tmp_path))
    torch.set_num_threads(1)
    # the smoke profile's 8 envs hold only μ < 0 of the grid: with mu_flip the updates also generate and train
    # the networks at their −μ (a mu_all that missed them would fail in the first update)
    cfg = make_config("smoke", encoder=encoder, symmetry="equivariant", obs_norm=False, final_test=False,
                      mu_flip=mu_flip)
    tr = train(cfg, progress=False).trainer
    assert tr.sym.order == (8 if mu_flip else 4)
    mus = [0.1, 0.0, -0.2]
    env, env_neg = KSControlEnv(num_envs=3, mu=mus, seed=0), KSControlEnv(num_envs=3, mu=[-m for m in mus], seed=0)
    obs, _ = env.reset(seed=0)
    env_neg.reset(seed=0)  # an env's μ is set by reset
    pol, pol_neg = tr.policy_for()(env), tr.policy_for()(env_neg)
    sym = tr.sym
    for g in range(sym.order):
        p = pol if g < 4 else pol_neg  # the flipping elements take the state at μ to one at −μ
        torch.testing.assert_close(p(sym.obs(obs, g)), sym.action(pol(obs), g), rtol=1e-5, atol=1e-6)
    if not mu_flip:  # negative control: without the flip the policy at −μ is not tied to the one at μ
        quarter = KSSymmetry(64, 8, mu_flip=True)  # element 4: T_{L/4}
        assert not torch.allclose(pol_neg(quarter.obs(obs, 4)), quarter.action(pol(obs), 4), atol=1e-4)
