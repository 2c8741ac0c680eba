"""Tests for hfrl.agents.agent, hfrl.agents.concat and hfrl.agents.hyperconfig: the concat baseline, deeper
critics, the plain_part ablation, optimiser groups, output and hidden activations, config validation, Polyak."""

import copy

import pytest
import torch
import torch.nn.functional as F

from hfrl.agents import HyperConfig, build_agent, optimiser_groups, polyak_update

SMALL = dict(widths=(16, 32), blocks_per_stage=1, hidden=32, fourier_features=16, kan_basis=4)


def test_concat_agent_api():
    torch.manual_seed(6)
    agent = build_agent("concat")
    obs, mu = torch.randn(6, 64), torch.tensor([0.0, 1.0, 1.0, 2.0, 0.0, 3.0])
    a = agent.act(obs, mu)
    assert a.shape == (6, 8) and a.abs().max() <= 1
    q = agent.q_values(obs, a, mu, agent.critic_weights(mu))
    assert q.shape == (2, 6, 25)
    # μ̃ really enters: the first actor layer sees [obs, μ̃ / std(μ̃ on its range)] = [obs, μ̃·√3/10]
    lin = agent.actor_net[0]
    x = torch.cat([obs, mu[:, None] * 3 ** 0.5 / 10], 1)
    torch.testing.assert_close(a, F.softsign(agent.actor_net[2](torch.relu(x @ lin.weight.t() + lin.bias))))
    torch.testing.assert_close(agent.policy_for(mu)(obs), a.detach())
    torch.testing.assert_close(agent.q1(obs, a, mu), q[0])


def test_critic_hidden_layers_deepens_plain_and_generated_critics_alike():
    """critic_hidden_layers = 2: a plain critic computes Linear → act → Linear → act → Linear, and a generated one
    applies its three generated layers the same way (both by hand below); the actor is unchanged, and 1 is the
    default layout (so older checkpoints load)."""
    torch.manual_seed(3)
    kw = dict(hidden=16, widths=(8,), hidden_act="silu")
    one, two = build_agent("concat", **kw), build_agent("concat", critic_hidden_layers=2, **kw)
    assert [type(m).__name__ for m in one.critic_nets[0]] == ["Linear", "SiLU", "Linear"]
    assert len(two.critic_nets[0]) == 5 and two.actor_net[0].weight.shape == one.actor_net[0].weight.shape
    obs, act, mu = torch.randn(5, 64), torch.rand(5, 8) * 2 - 1, torch.tensor([0.0, 1.0, 1.0, 2.0, 3.0])
    L1, L2, L3 = two.critic_nets[1][0], two.critic_nets[1][2], two.critic_nets[1][4]
    x = torch.cat([obs, act, mu[:, None] * two.config.concat_mu_scale], 1)
    torch.testing.assert_close(two.q_values(obs, act, mu)[1], L3(F.silu(L2(F.silu(L1(x))))))
    hyb = build_agent("kan", plain_part="critics", critic_hidden_layers=3, **kw)
    assert sum(isinstance(m, torch.nn.Linear) for m in hyb.critic_hypers[0]) == 4
    gen = build_agent("mlp", critic_hidden_layers=2, **kw).eval()
    assert [(i, o) for i, o, _ in gen.config.critic_layers] == [(72, 16), (16, 16), (16, 25)]
    one_layer = build_agent("mlp", **kw).config.actor_layers
    assert [(i, o) for i, o, _ in gen.config.actor_layers] == [(i, o) for i, o, _ in one_layer]
    w = gen.critic_weights(mu)[0]
    idx = w.index_of(mu)
    h = torch.cat([obs, act], 1)
    for k, (W, b, sc) in enumerate(w.layers):
        h = sc[idx] * torch.einsum("boi,bi->bo", W[idx], h) + b[idx]
        h = F.silu(h) if k < 2 else h
    torch.testing.assert_close(gen.q1(obs, act, mu), h)
    with pytest.raises(ValueError, match="critic_hidden_layers"):
        build_agent("concat", critic_hidden_layers=0, **kw)


@pytest.mark.parametrize("plain", ["actor", "critics"])
def test_plain_part_is_concat_there_and_hypernetwork_elsewhere(plain):
    """plain_part swaps one part for concat's plain MLP: with concat's and a hypernetwork agent's weights copied
    in, that part computes what concat computes and the other part what the hypernetwork agent computes."""
    torch.manual_seed(8)
    kw = dict(hidden=16, widths=(8, 16))
    hyb = build_agent("mlp", plain_part=plain, **kw)
    hyper, concat = build_agent("mlp", **kw), build_agent("concat", **kw)
    with torch.no_grad():
        if plain == "actor":
            plain_src, plain_dst = concat.actor_net, hyb.actor_hyper
            hyper_src, hyper_dst = hyper.critic_hypers, hyb.critic_hypers
        else:
            plain_src, plain_dst = concat.critic_nets, hyb.critic_hypers
            hyper_src, hyper_dst = hyper.actor_hyper, hyb.actor_hyper
        plain_dst.load_state_dict(plain_src.state_dict())
        hyper_dst.load_state_dict(hyper_src.state_dict())
    obs, act, mu = torch.randn(6, 64), torch.rand(6, 8) * 2 - 1, torch.tensor([0.0, 1.0, 1.0, 2.0, 0.0, 3.0])
    actor_ref, critic_ref = (concat, hyper) if plain == "actor" else (hyper, concat)
    torch.testing.assert_close(hyb.act(obs, mu), actor_ref.act(obs, mu))
    torch.testing.assert_close(hyb.q_values(obs, act, mu, hyb.critic_weights(mu)), critic_ref.q_values(obs, act, mu))
    torch.testing.assert_close(hyb.q1(obs, act, mu), critic_ref.q1(obs, act, mu))
    torch.testing.assert_close(hyb.policy_for(mu)(obs), actor_ref.act(obs, mu).detach())
    assert (hyb.actor_weights(mu) is None) == (plain == "actor")
    assert (hyb.critic_weights(mu)[0] is None) == (plain == "critics")
    # the two parameter groups still partition the trainables, and the plain part gets gradient
    ids_a, ids_c = {id(p) for p in hyb.actor_parameters()}, {id(p) for p in hyb.critic_parameters()}
    assert not ids_a & ids_c and ids_a | ids_c == {id(p) for p in hyb.parameters() if p.requires_grad}
    hyb.q_values(obs, hyb.act(obs, mu), mu).mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in plain_dst.parameters())
    with pytest.raises(ValueError, match="plain_part"):
        build_agent("mlp", plain_part="both")
    with pytest.raises(ValueError, match="plain_part"):
        build_agent("concat", plain_part=plain)


@pytest.mark.parametrize("enc", ["mlp", "kan", "concat"])
def test_optimiser_groups_are_one_group_in_parameter_order(enc):
    """optimiser_groups: one group per part at the given lr, holding the part's trainable parameters in module
    order (AdamW's step runs over them in that order); an unknown part is refused by name."""
    torch.manual_seed(9)
    agent = build_agent(enc, hidden=16, widths=(8, 16))
    for part, params in (("actor", agent.actor_parameters()), ("critics", agent.critic_parameters())):
        groups = optimiser_groups(agent, part, 1e-3)
        assert len(groups) == 1 and groups[0]["lr"] == 1e-3
        assert [id(p) for p in groups[0]["params"]] == [id(p) for p in params]
    with pytest.raises(ValueError, match="part"):
        optimiser_groups(agent, "critic", 1e-3)


@pytest.mark.parametrize("encoder", ["mlp", "concat"])
def test_tanh_actor_output(encoder):
    torch.manual_seed(7)
    obs, mu = torch.randn(5, 64) * 3, torch.tensor([0.0, 1.0, 1.0, 2.0, 3.0])
    soft = build_agent(encoder, hidden=16, widths=(8, 16))
    tanh = build_agent(encoder, hidden=16, widths=(8, 16), actor_out="tanh")
    tanh.load_state_dict(soft.state_dict())  # the same weights: only the squashing differs
    s = soft.act(obs, mu).double()
    pre = s / (1 - s.abs())  # the pre-activation, inverting softsign(x) = x / (1 + |x|)
    assert pre.abs().max() > 0.1  # not all near zero, where the two squashings agree
    torch.testing.assert_close(tanh.act(obs, mu).double(), torch.tanh(pre), atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="actor_out"):
        build_agent(encoder, actor_out="sigmoid")


def test_config_validation():
    with pytest.raises(ValueError, match="widthz"):
        build_agent("mlp", widthz=(1, 2))
    with pytest.raises(ValueError, match="encoder"):
        build_agent("transformer")
    with pytest.raises(ValueError, match="critic"):
        build_agent("mlp", critic="sac")
    with pytest.raises(ValueError, match="widths"):
        build_agent("mlp", widths=(0, 4))
    with pytest.raises(ValueError, match="n_quantiles"):
        build_agent("mlp", n_quantiles=0)
    with pytest.raises(ValueError, match="fourier_sigma"):
        build_agent("fourier", fourier_sigma=-1.0)
    cfg = build_agent("kan", **SMALL).config
    assert isinstance(cfg, HyperConfig) and cfg.z_dim == 32 and cfg.kan_basis == 4
    with pytest.raises(Exception):
        cfg.widths = (1,)  # frozen


@pytest.mark.parametrize("name", ["critic_mu_dependent_init", "critic_scale_heads", "init_gain",
                                  "critic_action_gain", "critic_mu_input", "mu_dependent_lr", "critic_mu_dependent_lr",
                                  "critic_mu_dependent_eps", "critic_mu_dependent_on", "critic_shared_hidden",
                                  "critic_hidden_rank", "actor_skip"])
def test_removed_ablation_fields_are_unknown(name):
    with pytest.raises(ValueError, match=f"unknown HyperConfig field.*{name}"):
        build_agent("mlp", **{name: 1})


def test_polyak_update():
    torch.manual_seed(7)
    a = build_agent("mlp", **SMALL)
    t = copy.deepcopy(a)
    with torch.no_grad():
        for p in a.parameters():
            p.add_(1.0)
    before = [p.clone() for p in t.parameters()]
    polyak_update(t, a, 0.01)
    for p0, pt, ps in zip(before, t.parameters(), a.parameters()):
        torch.testing.assert_close(pt, 0.99 * p0 + 0.01 * ps)
    for bt, bs in zip(t.buffers(), a.buffers()):
        assert torch.equal(bt, bs)
    with pytest.raises(ValueError, match="tau"):
        polyak_update(t, a, 1.5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_runs_on_cuda():
    agent = build_agent("kan", device="cuda", **SMALL)
    mu = torch.tensor([0.0, 1.0, 0.0], device="cuda")
    obs = torch.randn(3, 64, device="cuda")
    assert agent.q_values(obs, agent.act(obs, mu), mu).shape == (2, 3, 25)
