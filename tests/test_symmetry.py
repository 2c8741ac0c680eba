"""Symmetries of case 1 (hfrl.symmetry): checked against the solver itself, the group structure, the
equivariant group average, replay augmentation, config validation and the trainer's equivariant policy."""

import pytest
import torch

from hfrl.config import make_config
from hfrl.env import KSControlEnv
from hfrl.symmetry import KSSymmetry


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


def test_augment_moves_obs_action_and_next_obs_by_the_same_element():
    sym = KSSymmetry(64, 8)
    B = 400
    y, y2, u = torch.randn(B, 64), torch.randn(B, 64), torch.rand(B, 8) * 2 - 1
    batch = {"obs": y, "next_obs": y2, "action": u, "reward_n": torch.randn(B), "mu": torch.randn(B)}
    out = sym.augment(batch, torch.Generator().manual_seed(0))
    assert out["reward_n"] is batch["reward_n"] and out["mu"] is batch["mu"]
    seen = set()
    for i in range(B):
        g = next(g for g in range(4) if torch.equal(sym.obs(y[i:i + 1], g), out["obs"][i:i + 1]))
        seen.add(g)
        assert torch.equal(sym.obs(y2[i:i + 1], g), out["next_obs"][i:i + 1])
        assert torch.equal(sym.action(u[i:i + 1], g), out["action"][i:i + 1])
    assert seen == {0, 1, 2, 3}


def test_config_refuses_symmetry_where_it_does_not_hold():
    with pytest.raises(ValueError, match="symmetry"):
        make_config("smoke", case=2, symmetry="augment")
    with pytest.raises(ValueError, match="symmetry"):
        make_config("smoke", symmetry="equivariant", obs_norm=True)
    with pytest.raises(ValueError, match="symmetry"):
        make_config("smoke", symmetry="augment", env_kwargs={"n_actuators": 6})
    with pytest.raises(ValueError, match="symmetry"):
        make_config("smoke", symmetry="mirror")
    make_config("smoke", symmetry="augment", obs_norm=True)  # augmentation alone works on raw samples
    # the cpu profile's symmetry applies to case 1 only; other cases get none unless it is asked for explicitly
    assert make_config("cpu").symmetry == "equivariant" and make_config("cpu", case=2).symmetry == "none"


@pytest.mark.parametrize("encoder", ["mlp", "concat"])
def test_equivariant_training_gives_an_equivariant_policy(tmp_path, monkeypatch, encoder):
    from hfrl import runs
    from hfrl.trainer import train

    monkeypatch.setenv(runs.RUNS_ENV_VAR, str(tmp_path))
    torch.set_num_threads(1)
    cfg = make_config("smoke", encoder=encoder, symmetry="equivariant", obs_norm=False, final_test=False)
    tr = train(cfg, progress=False).trainer
    env = KSControlEnv(num_envs=3, mu=[0.1, 0.0, -0.2], seed=0)
    obs, _ = env.reset(seed=0)
    pol = tr.policy_for()(env)
    sym = tr.sym
    for g in range(4):
        torch.testing.assert_close(pol(sym.obs(obs, g)), sym.action(pol(obs), g), rtol=1e-5, atol=1e-6)
