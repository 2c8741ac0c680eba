"""Tests for hfrl.agents.grouping: grouped unique-μ̃ application == per-sample reference (values and gradients),
symmetry images, explicit and cached groupings, weight reuse and validation, the cached acting policy."""

import pytest
import torch
import torch.nn.functional as F

from hfrl.agents import GroupedWeights, batch_groups, build_agent, naive_per_sample
from hfrl.agents.grouping import groups_for

SMALL = dict(widths=(16, 32), blocks_per_stage=1, hidden=32, fourier_features=16, kan_basis=4)
HYPER_ENCODERS = ["mlp", "fourier", "kan"]


def _per_sample_reference(hyper, spec, x, mu):
    """Independent: hypernet on each sample's μ̃ alone, then the eq. (target_fwd) loop per sample."""
    outs = []
    for i in range(x.shape[0]):
        w = hyper(mu[i:i + 1])
        h = x[i]
        for (W, b, s), (_, _, a) in zip(w.layers, spec):
            pre = s[0] * (W[0] @ h) + b[0]
            h = {"relu": torch.relu, "silu": lambda t: t * torch.sigmoid(t),
                 "softsign": lambda t: t / (1 + t.abs())}.get(a, lambda t: t)(pre)
        outs.append(h)
    return torch.stack(outs)


@pytest.mark.parametrize("enc", HYPER_ENCODERS)
@pytest.mark.parametrize("critic", ["tqc", "td3"])
@pytest.mark.parametrize("order", ["shuffled", "grouped"])
def test_grouped_equals_per_sample_float64(enc, critic, order):
    torch.manual_seed(2)
    # eval(): a training-mode forward with grad takes one SN power step, which would change later calls
    agent = build_agent(enc, critic=critic, dtype=torch.float64, **SMALL).eval()
    B = 23
    grid = torch.linspace(-10, 10, 5, dtype=torch.float64)
    mu = torch.cat([grid[torch.randint(0, 5, (B - 3,))], torch.tensor([0.123, -7.77, 0.123], dtype=torch.float64)])
    if order == "grouped":  # a batch already sorted by μ̃ (stratified sampling) takes the no-gather path
        mu = mu.sort().values
    assert groups_for(mu, agent.actor_weights(mu)).presorted == (order == "grouped")
    obs = torch.randn(B, 64, dtype=torch.float64)
    act = torch.rand(B, 8, dtype=torch.float64) * 2 - 1
    a = agent.act(obs, mu)
    q = agent.q_values(obs, act, mu)
    M = 25 if critic == "tqc" else 1
    assert a.shape == (B, 8) and q.shape == (2, B, M)
    with torch.no_grad():
        ref_a = _per_sample_reference(agent.actor_hyper, agent.config.actor_layers, obs, mu)
        x = torch.cat([obs, act], 1)
        ref_q = torch.stack([_per_sample_reference(h, agent.config.critic_layers, x, mu) for h in agent.critic_hypers])
    torch.testing.assert_close(a, ref_a, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(q, ref_q, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(agent.q1(obs, act, mu), ref_q[0], rtol=1e-10, atol=1e-12)
    # the same through an explicit grouping built once (the trainer's stratified / compiled path)
    g = batch_groups(mu, torch.unique(mu))
    assert g.presorted == (order == "grouped")
    torch.testing.assert_close(agent.act(obs, mu, groups=g), ref_a, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(agent.q_values(obs, act, mu, groups=g), ref_q, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(agent.q1(obs, act, mu, groups=g), ref_q[0], rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="groups were built for a batch of 23"):
        agent.act(obs[:-1], mu[:-1], groups=g)


@pytest.mark.parametrize("enc", HYPER_ENCODERS + ["concat"])
@pytest.mark.parametrize("order", ["shuffled", "grouped"])
def test_stacked_images_equal_separate_batches(enc, order):
    """obs (k, B, 64) — k images of one batch, as the symmetry group's average passes them — gives each image's
    actions as a separate (B, 64) call would (and the per-sample reference), through ``act`` with and without
    an explicit grouping and through the cached policy; a bad shape names the allowed ones."""
    torch.manual_seed(4)
    agent = build_agent(enc, dtype=torch.float64, **SMALL).eval()
    B, k = 13, 3
    mu = torch.linspace(-10, 10, 4, dtype=torch.float64)[torch.randint(0, 4, (B,))]
    if order == "grouped":
        mu = mu.sort().values
    obs = torch.randn(k, B, 64, dtype=torch.float64)
    separate = torch.stack([agent.act(obs[i], mu) for i in range(k)])
    if enc != "concat":
        with torch.no_grad():
            ref = torch.stack([_per_sample_reference(agent.actor_hyper, agent.config.actor_layers, obs[i], mu)
                               for i in range(k)])
        torch.testing.assert_close(separate, ref, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(agent.act(obs, mu, groups=batch_groups(mu, torch.unique(mu))), separate,
                                   rtol=1e-10, atol=1e-12)
    out = agent.act(obs, mu)
    assert out.shape == (k, B, 8)
    torch.testing.assert_close(out, separate, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(agent.policy_for(mu)(obs), separate.detach(), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match=r"obs must have shape \(B, 64\) or \(k, B, 64\)"):
        agent.act(obs[None], mu)


@pytest.mark.parametrize("enc", HYPER_ENCODERS)
def test_grouped_gradients_equal_naive(enc):
    torch.manual_seed(3)
    agent = build_agent(enc, dtype=torch.float64, **SMALL).eval()  # eval: SN vector fixed for both passes
    B = 17
    mu = torch.tensor([1.0, -2.0, 1.0, 5.5] * 4 + [-2.0], dtype=torch.float64)
    obs = torch.randn(B, 64, dtype=torch.float64)
    act = torch.rand(B, 8, dtype=torch.float64) * 2 - 1

    def grads(fn):
        agent.zero_grad()
        fn().backward()
        return [p.grad.clone() for p in agent.parameters() if p.grad is not None]

    g1 = grads(lambda: agent.act(obs, mu).pow(2).sum() + agent.q_values(obs, act, mu).sum())
    g2 = grads(lambda: naive_per_sample(agent, obs, mu, "actor").pow(2).sum()
               + naive_per_sample(agent, torch.cat([obs, act], 1), mu, "critic").sum())
    assert len(g1) == len(g2) > 0
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)


def test_weights_reuse_and_validation():
    torch.manual_seed(4)
    agent = build_agent("mlp", **SMALL).eval()
    mu = torch.tensor([0.0, 1.0, 0.0, 2.0])
    obs = torch.randn(4, 64)
    aw = agent.actor_weights(torch.tensor([2.0, 0.0, 1.0, 3.0]))  # superset, unsorted input
    assert isinstance(aw, GroupedWeights) and aw.mu.tolist() == [0.0, 1.0, 2.0, 3.0]
    torch.testing.assert_close(agent.act(obs, mu, aw), agent.act(obs, mu))
    torch.testing.assert_close(agent.act(obs, mu, (aw.mu, aw)), agent.act(obs, mu))
    cw = agent.critic_weights(torch.unique(mu))
    assert len(cw) == 2
    actions = agent.act(obs, mu)
    torch.testing.assert_close(agent.q_values(obs, actions, mu, cw), agent.q_values(obs, actions, mu))
    with pytest.raises(ValueError, match="mu_tilde"):
        agent.act(obs, torch.tensor([0.0, 1.0, 0.0, 5.0]), aw)
    with pytest.raises(ValueError, match="obs"):
        agent.act(torch.randn(4, 63), mu)
    with pytest.raises(ValueError, match="mu_tilde"):
        agent.act(obs, mu[:3])
    with pytest.raises(ValueError, match="actions"):
        agent.q_values(obs, torch.randn(4, 7), mu)


def test_policy_for_caches_weights():
    torch.manual_seed(5)
    agent = build_agent("fourier", **SMALL).eval()
    mu_env = torch.tensor([-10.0, 0.0, 10.0, 0.0, -10.0])
    pol = agent.policy_for(mu_env)
    calls = []
    agent.actor_hyper.register_forward_hook(lambda *a: calls.append(1))
    obs = torch.randn(5, 64) * 5
    out = pol(obs)
    assert calls == []  # cached: no hypernetwork pass per step
    torch.testing.assert_close(out, agent.act(obs, mu_env).detach())
    assert out.abs().max() < 1  # softsign bound
    with torch.no_grad():  # after a parameter change refresh() regenerates
        for p in agent.actor_hyper.parameters():
            p.add_(0.05 * torch.randn_like(p))
    torch.testing.assert_close(pol.refresh()(obs), agent.act(obs, mu_env).detach())


def test_grouping_cache_sees_in_place_changes():
    torch.manual_seed(8)
    agent = build_agent("mlp", **SMALL).eval()
    obs = torch.randn(6, 64)
    mu = torch.tensor([0.0, 1.0, 0.0, 2.0, 1.0, 2.0])
    w = agent.actor_weights(torch.tensor([0.0, 1.0, 2.0]))
    first = agent.act(obs, mu, w)
    mu[0] = 2.0  # same tensor object, new contents: the cached grouping must not be reused
    again = agent.act(obs, mu, w)
    torch.testing.assert_close(again, agent.act(obs, mu.clone(), w))
    torch.testing.assert_close(again[1:], first[1:])
    assert not torch.allclose(again[0], first[0])


def test_float64_agent_accepts_float32_mu():
    torch.manual_seed(10)
    agent = build_agent("fourier", dtype=torch.float64, **SMALL).eval()
    obs = torch.randn(4, 64, dtype=torch.float64)
    mu32 = torch.tensor([0.5, -3.0, 0.5, 9.0])
    a = agent.act(obs, mu32)
    assert a.dtype == torch.float64
    torch.testing.assert_close(a, agent.act(obs, mu32.double()))
    assert agent.actor_weights(mu32).mu.dtype == torch.float64


@pytest.mark.parametrize("encoder", ["mlp", "concat"])
def test_silu_hidden_activation(encoder):
    """hidden_act="silu" changes only the generated (or concat) hidden layers: x·sigmoid(x) instead of ReLU."""
    torch.manual_seed(8)
    obs, mu = torch.randn(5, 64, dtype=torch.float64), torch.tensor([0.0, 1.0, 1.0, 2.0, 3.0], dtype=torch.float64)
    act = torch.rand(5, 8, dtype=torch.float64) * 2 - 1
    kw = dict(hidden=16, widths=(8, 16), dtype=torch.float64)
    relu, silu = build_agent(encoder, **kw).eval(), build_agent(encoder, hidden_act="silu", **kw).eval()
    silu.load_state_dict(relu.state_dict())
    assert not torch.allclose(silu.act(obs, mu), relu.act(obs, mu))
    if encoder == "concat":
        x = torch.cat([obs, act, mu[:, None] * silu.config.concat_mu_scale], 1)
        l1, l2 = silu.critic_nets[0][0], silu.critic_nets[0][2]
        ref_q1 = l2(F.silu(l1(x)))
    else:
        with torch.no_grad():
            ref_a = _per_sample_reference(silu.actor_hyper, silu.config.actor_layers, obs, mu)
            ref_q1 = _per_sample_reference(silu.critic_hypers[0], silu.config.critic_layers,
                                           torch.cat([obs, act], 1), mu)
        torch.testing.assert_close(silu.act(obs, mu), ref_a, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(silu.q1(obs, act, mu), ref_q1, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="hidden_act"):
        build_agent(encoder, hidden_act="gelu")
