"""Tests for hfrl.agents.hypernet: Table 5 counts, fan-in-correct init, grouped == naive, API contracts."""

import copy
import math

import pytest
import torch
import torch.nn.functional as F

from hfrl.agents.hypernet import (HyperConfig, GroupedWeights, SNLinear, batch_groups, build_agent, count_parameters, naive_per_sample,
                           polyak_update)

SMALL = dict(widths=(16, 32), blocks_per_stage=1, hidden=32, fourier_features=16, kan_basis=4)
HYPER_ENCODERS = ["mlp", "fourier", "kan"]


# ---------------------------------------------------------------------------------------------------- counts
def _mlp_backbone(widths, blocks, in_features=1):
    n = in_features * widths[0] + widths[0]
    for i, w in enumerate(widths):
        n += blocks * 2 * (w * w + w) + 2 * w
        if i + 1 < len(widths):
            n += w * widths[i + 1] + widths[i + 1]
    return n


def _target_sizes(obs=64, act=8, hidden=256, m=25):
    actor = obs * hidden + 2 * hidden + hidden * act + 2 * act
    critic = (obs + act) * hidden + 2 * hidden + hidden * m + 2 * m
    return actor, critic


def test_target_sizes_match_reference_facts():
    assert _target_sizes() == (18_960, 25_394)  # reference-facts.md, Table 5 layout


@pytest.fixture(scope="module")
def full_agents():
    torch.manual_seed(0)
    return {enc: build_agent(enc) for enc in HYPER_ENCODERS}


def test_mlp_and_fourier_counts_match_table5(full_agents):
    assert count_parameters(full_agents["mlp"]) == {"trainable": 90_011_252, "non_trainable": 0,
                                                    "total": 90_011_252}
    c = count_parameters(full_agents["fourier"])
    assert (c["trainable"], c["non_trainable"], c["total"]) == (90_404_468, 771, 90_405_239)
    # the spec's own statement: trainable count = sum over requires_grad parameters
    assert sum(p.numel() for p in full_agents["mlp"].parameters() if p.requires_grad) == 90_011_252


def test_independent_layout_formula_gives_counts():
    actor, critic = _target_sizes()
    heads = 1025 * (actor + 2 * critic)
    assert 3 * _mlp_backbone((256, 512, 1024), 2) + heads == 90_011_252
    assert 3 * _mlp_backbone((256, 512, 1024), 2, in_features=513) + heads == 90_404_468


def test_kan_count_matches_layout_formula(full_agents):
    K, w = 8, (256, 512, 1024)

    def act_layer(d, m):  # Λ, β, ω, φ, w0, W_lin, b
        return d * m + K * m + 2 * K + 1 + d * m + m

    backbone = act_layer(1, w[0])
    for i, wi in enumerate(w):
        backbone += 2 * (act_layer(wi, wi) + 2 * wi) + 2 * wi
        if i + 1 < len(w):
            backbone += act_layer(wi, w[i + 1])
    actor, critic = _target_sizes()
    heads = 3 * (2 * K + 1) + 1025 * (actor + 2 * critic) + 18 * 1024 * K  # shared basis + Λ,c + per-head β
    expected = 3 * backbone + heads
    assert count_parameters(full_agents["kan"]) == {"trainable": expected, "non_trainable": 0, "total": expected}


def test_kan_head_inputs_are_each_heads_edge_functions():
    # φ_j(t) = Σ_k β_jk ψ̂_k(t), ψ̂_k(t) = (sin(w_k t + φ_k) − e^{−w_k²/2} sin φ_k) / √(Var + eps), per head, by hand
    torch.manual_seed(3)
    hyper = build_agent("kan", **SMALL, critic_hidden_layers=2, critic_shared_hidden=True).critic_hypers[0]
    heads = hyper.heads
    with torch.no_grad():  # a non-zero phase, so the mean term is exercised
        heads.basis.phase.uniform_(-1.0, 1.0)
    z = torch.randn(5, SMALL["widths"][-1], dtype=torch.float64)
    heads = heads.double()
    b = heads.basis
    w, ph = (b.omega * b.w0).tolist(), b.phase.tolist()
    betas = iter(heads.betas)
    got = heads.head_inputs(z)
    assert len(got) == len(heads.heads) and not all(heads._takes_z)  # a rank-0 shared W takes z itself
    for h, takes_z in enumerate(heads._takes_z):
        if not takes_z:
            assert got[h] is z
            continue
        beta = next(betas).detach()
        want = torch.zeros_like(z)
        for k in range(len(w)):
            mean = math.exp(-0.5 * w[k] ** 2) * math.sin(ph[k])
            var = 0.5 - 0.5 * math.exp(-2 * w[k] ** 2) * math.cos(2 * ph[k]) - mean ** 2
            want += beta[:, k] * (torch.sin(w[k] * z + ph[k]) - mean) / math.sqrt(var + b.eps)
        torch.testing.assert_close(got[h], want, rtol=1e-10, atol=1e-10)


def test_param_groups_partition_trainables(full_agents):
    a = full_agents["mlp"]
    ids_a = {id(p) for p in a.actor_parameters()}
    ids_c = {id(p) for p in a.critic_parameters()}
    assert not ids_a & ids_c
    assert ids_a | ids_c == {id(p) for p in a.parameters() if p.requires_grad}
    assert len(a.critic_hypers) == 2


def test_concat_and_td3_counts():
    c = count_parameters(build_agent("concat"))["trainable"]
    assert c == (65 * 256 + 256 + 256 * 8 + 8) + 2 * (73 * 256 + 256 + 256 * 25 + 25)
    td3 = count_parameters(build_agent("mlp", critic="td3", **SMALL))["trainable"]
    tqc = count_parameters(build_agent("mlp", critic="tqc", **SMALL))["trainable"]
    # only the critics' output heads shrink: (W2: 32·24, b2: 24, s2: 24 entries fewer) × (z+1) × 2 critics
    assert tqc - td3 == 2 * (32 * 24 + 24 + 24) * (32 + 1)


# ---------------------------------------------------------------------------------------------------- init
MU_INIT = torch.linspace(-11.2, 11.2, 15)  # μ ∈ [-0.25, 0.25] scaled to μ̃


def _check_init(agent, gain=1.0):
    with torch.no_grad():
        nets = [agent.actor_weights(MU_INIT)] + agent.critic_weights(MU_INIT)
    for w in nets:
        for W, b, s in w.layers:
            ratio = W.flatten(1).std(1) * math.sqrt(W.shape[-1]) / gain  # per μ̃: std(W) · √fan_in / gain
            assert ratio.min() > 0.5 and ratio.max() < 2.0, ratio
            assert (s - 1).abs().max() < 0.1
            assert b.abs().max() < 0.1
    return nets


@pytest.mark.parametrize("enc", HYPER_ENCODERS)
def test_init_fan_in_correct_full_size(full_agents, enc):
    nets = _check_init(full_agents[enc])
    # and the hypernetwork is not degenerate: the weights depend on μ̃
    W = nets[0].layers[0][0]
    assert (W[0] - W[-1]).std() > 0.05 * W[0].std()


@pytest.mark.parametrize("enc", HYPER_ENCODERS)
def test_init_fan_in_correct_small_width(enc):
    torch.manual_seed(1)
    _check_init(build_agent(enc, widths=(32, 64, 128)))


@pytest.mark.parametrize("rho", [1.0, 0.1])
def test_init_gain_scales_the_generated_weights(rho):
    """init_gain g: std(W) = g/√fan_in, for the μ-dependent and the shared init alike, and exactly g × the
    gain-1 weights of the same seed (only the heads' output scales change)."""
    torch.manual_seed(1)
    ref = _check_init(build_agent("mlp", widths=(32, 64), mu_dependent_init=rho))
    torch.manual_seed(1)
    low = _check_init(build_agent("mlp", widths=(32, 64), mu_dependent_init=rho, init_gain=3 ** -0.5), gain=3 ** -0.5)
    for w_ref, w_low in zip(ref, low):
        for (W1, b1, s1), (W2, b2, s2) in zip(w_ref.layers, w_low.layers):
            torch.testing.assert_close(W2, W1 * 3 ** -0.5)
            torch.testing.assert_close(b2, b1)
            torch.testing.assert_close(s2, s1)
    with pytest.raises(ValueError, match="init_gain"):
        build_agent("mlp", init_gain=0.0)


def _cos_far_mu(W):
    v = F.normalize(W.flatten(1), dim=1)
    return float(v[0] @ v[-1])  # μ̃ = −11.2 against +11.2


@pytest.mark.parametrize("enc", HYPER_ENCODERS)
def test_mu_dependent_init_shares_one_network_across_mu(enc):
    """ρ = 0.1: still fan-in-correct, the networks of the extreme μ̃ nearly equal (cosine of the generated W ≥
    0.95, where ρ = 1 gives unrelated or anti-correlated ones), but still μ̃-dependent, and trainable through z."""
    torch.manual_seed(1)
    full = _check_init(build_agent(enc, widths=(32, 64)))
    torch.manual_seed(1)
    agent = build_agent(enc, widths=(32, 64), mu_dependent_init=0.1)
    shared = _check_init(agent)
    for w_full, w_sh in zip(full, shared):
        for (W1, _, _), (W2, _, _) in zip(w_full.layers, w_sh.layers):
            assert _cos_far_mu(W1) < 0.8 and _cos_far_mu(W2) > 0.95
            assert (W2[0] - W2[-1]).std() > 0.01 * W2[0].std()
    W = agent.actor_weights(MU_INIT).layers[0][0]
    (W[-1] - W[0]).pow(2).sum().backward()  # the μ̃-dependent part gets gradient (ρ > 0)
    head = agent.actor_hyper.heads.heads[0]
    assert head.weight.grad.abs().sum() > 0
    for bad in (0.0, 1.5, True):
        with pytest.raises(ValueError, match="mu_dependent_init"):
            build_agent(enc, widths=(32, 64), mu_dependent_init=bad)


@pytest.mark.parametrize("enc", HYPER_ENCODERS)
def test_critic_mu_dependent_init_sets_the_critics_rho_only(enc):
    """critic_mu_dependent_init 0.01 beside mu_dependent_init 0.1: the actor is the ρ = 0.1 actor of the same
    seed, the critics stay fan-in-correct and their μ̃-dependent part (W(μ̃) − W(−μ̃)) is ≈ 0.1 × as large."""
    def spread(W):
        return float((W[-1] - W[0]).std())

    torch.manual_seed(1)
    ref = _check_init(build_agent(enc, widths=(32, 64), mu_dependent_init=0.1))
    torch.manual_seed(1)
    agent = build_agent(enc, widths=(32, 64), mu_dependent_init=0.1, critic_mu_dependent_init=0.01)
    low = _check_init(agent)
    for (W1, b1, s1), (W2, b2, s2) in zip(ref[0].layers, low[0].layers):
        torch.testing.assert_close(W2, W1)
    for w_ref, w_low in zip(ref[1:], low[1:]):
        for (W1, _, _), (W2, _, _) in zip(w_ref.layers, w_low.layers):
            assert 0.05 < spread(W2) / spread(W1) < 0.2, (spread(W2), spread(W1))
    assert agent.config.critic_rho == 0.01 and build_agent(enc, widths=(32, 64)).config.critic_rho == 1.0
    for bad in (0.0, 1.5, True):
        with pytest.raises(ValueError, match="critic_mu_dependent_init"):
            build_agent(enc, widths=(32, 64), critic_mu_dependent_init=bad)
    with pytest.raises(ValueError, match="critic_mu_dependent_init"):
        build_agent(enc, widths=(32, 64), plain_part="critics", critic_mu_dependent_init=0.1)


@pytest.mark.parametrize("enc", HYPER_ENCODERS)
def test_critic_scale_heads_false_generates_critics_without_s(enc):
    """critic_scale_heads False: the critics' s_ℓ are exactly 1, their s heads are gone (one fewer head per layer,
    fewer parameters), their output equals σ(W h + b) computed by hand, and the actor keeps its s heads."""
    torch.manual_seed(1)
    full = build_agent(enc, widths=(32, 64))
    torch.manual_seed(1)
    agent = build_agent(enc, widths=(32, 64), critic_scale_heads=False)
    n_layers = len(agent.config.critic_layers)
    for h_full, h in zip(full.critic_hypers, agent.critic_hypers):
        assert len(h.heads.heads) == len(h_full.heads.heads) - n_layers
    assert count_parameters(agent)["trainable"] < count_parameters(full)["trainable"]
    assert len(agent.actor_hyper.heads.heads) == len(full.actor_hyper.heads.heads)
    mu = MU_INIT[[0, 7]]
    cw = agent.critic_weights(mu)
    for W, b, s in cw[0].layers:
        assert torch.equal(s, torch.ones_like(b))
    obs, act = torch.randn(2, 64), torch.rand(2, 8) * 2 - 1
    q = agent.q_values(obs, act, mu, cw)[0]
    (W1, b1, _), (W2, b2, _) = cw[0].layers
    x = torch.cat([obs, act], 1)
    h = F.silu if agent.config.hidden_act == "silu" else F.relu
    ref = torch.stack([W2[i] @ h(W1[i] @ x[i] + b1[i]) + b2[i] for i in range(2)])
    torch.testing.assert_close(q, ref)
    with pytest.raises(ValueError, match="critic_scale_heads"):
        build_agent(enc, widths=(32, 64), plain_part="critics", critic_scale_heads=False)


def test_spectral_norm_overwrites_scale_without_gain():
    """Without the gain the SN head output would not be fan-in-correct (the warning in reference-facts)."""
    torch.manual_seed(0)
    head = SNLinear(1024, 8 * 256, sn=True, init_iters=50, out_std=1 / 16, zero_bias=True)  # actor W2 head
    z = F.layer_norm(torch.randn(64, 1024), (1024,))
    raw = (head(z) - head.bias) / head.gain  # = (W/σ) z
    assert raw.std() > 3 / math.sqrt(256)  # ≥ 3× too large for fan-in 256
    assert abs(head(z).std() * math.sqrt(256) - 1) < 0.25  # gain fixes it


def _sn_with_gap(fan_in, fan_out, seed):
    """SNLinear whose weight has a clear spectral gap (σ1 = 3, others ≤ 1) and a converged power vector."""
    g = torch.Generator().manual_seed(seed)
    lin = SNLinear(fan_in, fan_out, sn=True, init_iters=1).double()
    q1, _ = torch.linalg.qr(torch.randn(fan_out, fan_out, generator=g, dtype=torch.float64))
    q2, _ = torch.linalg.qr(torch.randn(fan_in, fan_in, generator=g, dtype=torch.float64))
    k = min(fan_in, fan_out)
    sv = torch.cat([torch.tensor([3.0], dtype=torch.float64), torch.rand(k - 1, generator=g, dtype=torch.float64)])
    with torch.no_grad():
        lin.weight.copy_(q1[:, :k] @ torch.diag(sv) @ q2[:, :k].t())
        for _ in range(60):
            lin._power_step(F.normalize(lin.weight @ lin._sn_v, dim=0))
    return lin


def test_spectral_norm_sigma_and_power_iteration_schedule():
    lin = _sn_with_gap(40, 30, 0)
    x = torch.randn(5, 40, dtype=torch.float64)
    true_sigma = torch.linalg.matrix_norm(lin.weight, 2)
    torch.testing.assert_close(true_sigma, torch.tensor(3.0, dtype=torch.float64))
    torch.testing.assert_close(lin(x), x @ lin.weight.t() / true_sigma + lin.bias, rtol=1e-9, atol=1e-12)
    v0 = lin._sn_v.clone()
    with torch.no_grad():
        lin.weight.add_(0.3 * torch.randn_like(lin.weight))
        lin(x)
    assert torch.equal(lin._sn_v, v0)  # no update under no_grad
    lin(x).sum().backward()
    assert not torch.equal(lin._sn_v, v0)  # exactly one power step per training forward
    u = F.normalize(lin.weight.detach() @ v0, dim=0)
    torch.testing.assert_close(lin._sn_v, F.normalize(lin.weight.detach().t() @ u, dim=0))


def test_spectral_norm_gradient_matches_autograd_reference():
    lin = _sn_with_gap(12, 9, 1).eval()
    x = torch.randn(4, 12, dtype=torch.float64)
    lin(x).pow(2).sum().backward()
    W = lin.weight.detach().clone().requires_grad_(True)
    (x @ (W / torch.linalg.matrix_norm(W, 2)).t() + lin.bias.detach()).pow(2).sum().backward()
    torch.testing.assert_close(lin.weight.grad, W.grad, rtol=1e-7, atol=1e-10)


# ---------------------------------------------------------------------------------------------------- grouped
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
    from hfrl.agents.hypernet import _groups_for

    torch.manual_seed(2)
    # eval(): a training-mode forward with grad takes one SN power step, which would change later calls
    agent = build_agent(enc, critic=critic, dtype=torch.float64, **SMALL).eval()
    B = 23
    grid = torch.linspace(-10, 10, 5, dtype=torch.float64)
    mu = torch.cat([grid[torch.randint(0, 5, (B - 3,))], torch.tensor([0.123, -7.77, 0.123], dtype=torch.float64)])
    if order == "grouped":  # a batch already sorted by μ̃ (stratified sampling) takes the no-gather path
        mu = mu.sort().values
    assert _groups_for(mu, agent.actor_weights(mu)).presorted == (order == "grouped")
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


def test_critic_mu_input_is_one_more_input_column():
    """critic_mu_input: the generated critic's first layer takes [obs, action, μ̃ · concat_mu_scale] — checked
    against the generated weights applied by hand — and its μ̃ column changes Q."""
    torch.manual_seed(10)
    agent = build_agent("mlp", critic_mu_input=True, hidden=16, widths=(8, 16), hidden_act="silu").eval()
    obs, act, mu = torch.randn(5, 64), torch.rand(5, 8) * 2 - 1, torch.tensor([0.0, 1.0, 1.0, 2.0, 3.0])
    w = agent.critic_weights(mu)[0]  # eval(): no power iteration, so every generation gives the same weights
    assert w.layers[0][0].shape[-1] == 64 + 8 + 1
    x = torch.cat([obs, act, mu[:, None] * agent.config.concat_mu_scale], 1)
    idx = w.index_of(mu)
    (W1, b1, s1), (W2, b2, s2) = w.layers
    h = F.silu(s1[idx] * torch.einsum("boi,bi->bo", W1[idx], x) + b1[idx])
    ref = s2[idx] * torch.einsum("boi,bi->bo", W2[idx], h) + b2[idx]
    torch.testing.assert_close(agent.q1(obs, act, mu), ref)
    with torch.no_grad():  # the μ̃ column's weights matter: zeroing them in the generated W changes Q
        W1z = W1.clone()
        W1z[..., -1] = 0
    h0 = F.silu(s1[idx] * torch.einsum("boi,bi->bo", W1z[idx], x) + b1[idx])
    assert not torch.allclose(s2[idx] * torch.einsum("boi,bi->bo", W2[idx], h0) + b2[idx], ref)
    with pytest.raises(ValueError, match="critic_mu_input"):
        build_agent("mlp", critic_mu_input=1)
    for kw in (dict(encoder="concat"), dict(encoder="mlp", plain_part="critics")):
        with pytest.raises(ValueError, match="critic_mu_input"):
            build_agent(critic_mu_input=True, **kw)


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
    assert [(i, o) for i, o, _ in gen.config.actor_layers] == [(i, o) for i, o, _ in build_agent("mlp", **kw).config.actor_layers]
    w = gen.critic_weights(mu)[0]
    idx = w.index_of(mu)
    h = torch.cat([obs, act], 1)
    for k, (W, b, sc) in enumerate(w.layers):
        h = sc[idx] * torch.einsum("boi,bi->bo", W[idx], h) + b[idx]
        h = F.silu(h) if k < 2 else h
    torch.testing.assert_close(gen.q1(obs, act, mu), h)
    with pytest.raises(ValueError, match="critic_hidden_layers"):
        build_agent("concat", critic_hidden_layers=0, **kw)


@pytest.mark.parametrize("enc,rank", [("mlp", 0), ("kan", 0), ("mlp", 4), ("kan", 4)])
def test_critic_shared_hidden_shares_w_and_generates_scale_and_shift(enc, rank):
    """critic_shared_hidden: the critics' hidden-to-hidden W is one matrix C for every μ̃ (its head, hidden² × z
    entries, and for KAN its β, are gone; with critic_hidden_rank r a shared U (out, r), V (in, r) and an r-output
    head are added), b and s of that layer still vary with μ̃, the other layers are generated as before, and the
    whole-batch application equals the per-sample reference (which materialises C + U diag(a) Vᵀ per sample),
    on a batch in any order. C is a full-lr (μ̃-shared) parameter for optimiser_groups; the option needs
    generated critics with ≥ 2 hidden layers, and a rank needs it."""
    from hfrl.agents.hypernet import naive_per_sample, optimiser_groups
    kw = dict(hidden=16, widths=(8,), hidden_act="silu", kan_basis=3, critic_hidden_layers=3)
    full, shared = build_agent(enc, **kw), build_agent(enc, critic_shared_hidden=True, critic_hidden_rank=rank, **kw)
    assert shared.config.critic_shared_layers == (1, 2) and full.config.critic_shared_layers == ()
    beta = 8 * 3 if enc == "kan" else 0  # a head's KAN β (z_dim × K)
    per_layer = 8 * 16 * 16 + beta - (rank * (16 + 16) + 8 * rank + rank + (beta if rank else 0))
    assert count_parameters(full)["trainable"] - count_parameters(shared)["trainable"] == 2 * 2 * per_layer
    shared.eval()
    mu = torch.tensor([7.0, 0.0, -3.0, 7.0, 2.0, 0.0])  # unsorted: the grouping's gather/scatter is exercised
    w = shared.critic_weights(mu)[1]
    for li in (1, 2):  # shared: one 2-D C for every μ̃
        C = w.layers[li][0]
        assert C.shape == (16, 16) and C.std().item() == pytest.approx(1 / 4, rel=0.25)  # 1/√16
        assert len(w.layers[li]) == (6 if rank else 3)
    generated = [w.layers[0][0], w.layers[3][0], *w.layers[1][1:3], *w.layers[2][1:3]] + ([w.layers[1][5]] if rank else [])
    for t in generated:  # differs between μ̃
        assert (t[0] - t[-1]).abs().max() > 1e-6
    obs, act = torch.randn(6, 64), torch.rand(6, 8) * 2 - 1
    torch.testing.assert_close(shared.q_values(obs, act, mu),
                               naive_per_sample(shared, torch.cat([obs, act], 1), mu, "critics"))
    one = torch.tensor([2.0] * 6)  # a single group
    torch.testing.assert_close(shared.q_values(obs, act, one),
                               naive_per_sample(shared, torch.cat([obs, act], 1), one, "critics"))
    assert w.detach().n_params() == full.critic_weights(mu)[1].n_params()  # one generated critic's entries
    agent = build_agent(enc, critic_shared_hidden=True, critic_hidden_rank=rank, critic_mu_dependent_lr=0.1, **kw)
    fast = {id(p) for p in optimiser_groups(agent, "critics", 1e-3)[0]["params"]}
    assert all(id(h.heads.heads[3 * li].bias) in fast for h in agent.critic_hypers for li in (1, 2))
    with pytest.raises(ValueError, match="critic_shared_hidden"):
        build_agent(enc, critic_shared_hidden=True, hidden=16, widths=(8,))  # one hidden layer: nothing to share
    with pytest.raises(ValueError, match="critic_shared_hidden"):
        build_agent("concat", critic_shared_hidden=True, critic_hidden_layers=2)
    with pytest.raises(ValueError, match="critic_shared_hidden"):
        build_agent(enc, critic_shared_hidden=1, critic_hidden_layers=2)
    with pytest.raises(ValueError, match="critic_hidden_rank"):
        build_agent(enc, critic_hidden_rank=2, critic_hidden_layers=2)  # a rank without shared layers
    with pytest.raises(ValueError, match="critic_hidden_rank"):
        build_agent(enc, critic_shared_hidden=True, critic_hidden_rank=-1, critic_hidden_layers=2)


@pytest.mark.parametrize("enc", ["mlp", "kan", "concat"])
def test_actor_skip_adds_a_linear_path_from_the_state_to_the_output(enc):
    """actor_skip: the output layer takes [h, y], so u = tanh(W₂ h + W_s y + b₂) (by hand below from the generated
    or plain weights); k symmetry images and the cached per-env policy give the same actions; the critics are
    untouched."""
    torch.manual_seed(5)
    kw = dict(hidden=16, widths=(8,), hidden_act="silu", actor_out="tanh")
    agent = build_agent(enc, actor_skip=True, **kw).eval()
    obs, mu = torch.randn(7, 64), torch.tensor([3.0, -1.0, 3.0, 0.0, -1.0, 3.0, 0.0])
    u = agent.act(obs, mu)
    if enc == "concat":
        lin1, lin2 = agent.actor_net.net[0], agent.actor_net.net[2]
        x = torch.cat([obs, mu[:, None] * agent.config.concat_mu_scale], 1)
        assert lin2.weight.shape == (8, 16 + 65)
        hand = torch.tanh(lin2(torch.cat([F.silu(lin1(x)), x], 1)))
    else:
        assert [(i, o) for i, o, _ in agent.config.actor_layers] == [(64, 16), (16 + 64, 8)]
        w = agent.actor_weights(mu)
        idx = w.index_of(mu)
        (W1, b1, s1), (W2, b2, s2) = w.layers
        h = F.silu(s1[idx] * torch.einsum("boi,bi->bo", W1[idx], obs) + b1[idx])
        pre = torch.einsum("boi,bi->bo", W2[idx][:, :, :16], h) + torch.einsum("boi,bi->bo", W2[idx][:, :, 16:], obs)
        hand = torch.tanh(s2[idx] * pre + b2[idx])
    torch.testing.assert_close(u, hand)
    torch.testing.assert_close(agent.act(torch.stack([obs, -obs]), mu)[1], agent.act(-obs, mu))
    torch.testing.assert_close(agent.policy_for(mu)(obs), u)
    plain = build_agent(enc, **kw)
    assert sum(p.numel() for p in agent.critic_parameters()) == sum(p.numel() for p in plain.critic_parameters())
    with pytest.raises(ValueError, match="actor_skip"):
        build_agent(enc, actor_skip="yes", **kw)


@pytest.mark.parametrize("plain", ["actor", "critics"])
def test_plain_part_is_concat_there_and_hypernetwork_elsewhere(plain):
    """plain_part swaps one part for concat's plain MLP: with concat's and a hypernetwork agent's weights copied
    in, that part computes what concat computes and the other part what the hypernetwork agent computes."""
    torch.manual_seed(8)
    kw = dict(hidden=16, widths=(8, 16))
    hyb, hyper, concat = build_agent("mlp", plain_part=plain, **kw), build_agent("mlp", **kw), build_agent("concat", **kw)
    with torch.no_grad():
        plain_src, plain_dst = (concat.actor_net, hyb.actor_hyper) if plain == "actor" else (concat.critic_nets, hyb.critic_hypers)
        hyper_src, hyper_dst = (hyper.critic_hypers, hyb.critic_hypers) if plain == "actor" else (hyper.actor_hyper, hyb.actor_hyper)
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


@pytest.mark.parametrize("enc", ["mlp", "kan"])
def test_mu_dependent_lr_groups(enc):
    """optimiser_groups: the head biases (shared by every μ̃) at lr, all other hypernetwork parameters at k·lr;
    Adam's first step moves every entry with a gradient by its group's lr (m̂/√v̂ = sign g), so the μ-dependent
    parameters move k × as far."""
    from hfrl.agents.hypernet import optimiser_groups
    torch.manual_seed(9)
    agent = build_agent(enc, mu_dependent_lr=0.1, hidden=16, widths=(8, 16))
    groups = optimiser_groups(agent, "actor", 1e-3)
    shared = {id(h.bias) for h in agent.actor_hyper.heads.heads}
    assert [g["lr"] for g in groups] == [1e-3, 1e-4]
    assert {id(p) for p in groups[0]["params"]} == shared
    assert {id(p) for g in groups for p in g["params"]} == {id(p) for p in agent.actor_parameters()}
    assert {id(p) for p in agent.actor_hyper.encoder.parameters()} <= {id(p) for p in groups[1]["params"]}
    before = [[p.detach().clone() for p in g["params"]] for g in groups]
    opt = torch.optim.AdamW(groups, lr=1e-3, weight_decay=0.0)
    obs, mu = torch.randn(6, 64), torch.tensor([0.0, 1.0, 1.0, 2.0, 0.0, 3.0])
    agent.act(obs, mu).square().sum().backward()
    opt.step()
    for g, b in zip(groups, before):
        for p, p0 in zip(g["params"], b):
            moved = (p.detach() - p0).abs()[p.grad.abs() > 1e-6]
            if moved.numel():
                torch.testing.assert_close(moved, torch.full_like(moved, g["lr"]), rtol=1e-2, atol=1e-3 * g["lr"])
    one = optimiser_groups(build_agent(enc, hidden=16, widths=(8, 16)), "critics", 1e-3)  # k = 1: one group
    assert len(one) == 1 and one[0]["lr"] == 1e-3
    assert len(optimiser_groups(build_agent("concat", mu_dependent_lr=0.1), "critics", 1e-3)) == 1
    with pytest.raises(ValueError, match="mu_dependent_lr"):
        build_agent(enc, mu_dependent_lr=0.0)
    with pytest.raises(ValueError, match="part"):
        optimiser_groups(agent, "critic", 1e-3)
    # critic_mu_dependent_lr: the critics' own k, the actor keeps mu_dependent_lr
    agent = build_agent(enc, critic_mu_dependent_lr=0.01, hidden=16, widths=(8, 16))
    assert len(optimiser_groups(agent, "actor", 1e-3)) == 1
    crit = optimiser_groups(agent, "critics", 1e-3)
    assert [g["lr"] for g in crit] == [1e-3, 1e-5]
    assert {id(p) for p in crit[0]["params"]} == {id(h.bias) for net in agent.critic_hypers for h in net.heads.heads}
    with pytest.raises(ValueError, match="critic_mu_dependent_lr"):
        build_agent(enc, critic_mu_dependent_lr=1.5)
    with pytest.raises(ValueError, match="critic_mu_dependent_lr"):
        build_agent(enc, plain_part="critics", critic_mu_dependent_lr=0.1)
    # critic_mu_dependent_eps: the same split at the full lr, with that ε on the μ-dependent group only
    agent = build_agent(enc, critic_mu_dependent_eps=1e-5, hidden=16, widths=(8, 16))
    crit = optimiser_groups(agent, "critics", 1e-3)
    assert [g["lr"] for g in crit] == [1e-3, 1e-3] and "eps" not in crit[0] and crit[1]["eps"] == 1e-5
    assert len(optimiser_groups(agent, "actor", 1e-3)) == 1
    opt = torch.optim.AdamW(crit, lr=1e-3, fused=True)
    assert [g["eps"] for g in opt.param_groups] == [1e-8, 1e-5]
    for bad in (0.0, -1e-5, float("nan")):
        with pytest.raises(ValueError, match="critic_mu_dependent_eps"):
            build_agent(enc, critic_mu_dependent_eps=bad)
    # critic_mu_dependent_on: the slow group is the critics' encoders only, or their heads' non-bias parameters
    for on in ("encoder", "heads"):
        agent = build_agent(enc, critic_mu_dependent_lr=0.01, critic_mu_dependent_on=on, hidden=16, widths=(8, 16))
        slow = {id(p) for net in agent.critic_hypers for p in (net.encoder if on == "encoder" else net.heads).parameters()}
        if on == "heads":
            slow -= {id(h.bias) for net in agent.critic_hypers for h in net.heads.heads}
        crit = optimiser_groups(agent, "critics", 1e-3)
        assert [g["lr"] for g in crit] == [1e-3, 1e-5]
        assert {id(p) for p in crit[1]["params"]} == slow
        assert {id(p) for g in crit for p in g["params"]} == {id(p) for p in agent.critic_parameters()}
        assert len(optimiser_groups(agent, "actor", 1e-3)) == 1
    with pytest.raises(ValueError, match="critic_mu_dependent_on"):
        build_agent(enc, critic_mu_dependent_on="bias")
    with pytest.raises(ValueError, match="critic_mu_dependent_on"):
        build_agent("concat", critic_mu_dependent_on="encoder")
    with pytest.raises(ValueError, match="critic_mu_dependent_on"):  # nothing slow to place: refused, not ignored
        build_agent(enc, critic_mu_dependent_on="heads")
    assert len(optimiser_groups(build_agent(enc, mu_dependent_lr=0.1, critic_mu_dependent_on="heads", hidden=16,
                                            widths=(8, 16)), "critics", 1e-3)) == 2


@pytest.mark.parametrize("encoder", ["mlp", "concat"])
def test_tanh_actor_output(encoder):
    torch.manual_seed(7)
    obs, mu = torch.randn(5, 64) * 3, torch.tensor([0.0, 1.0, 1.0, 2.0, 3.0])
    soft, tanh = build_agent(encoder, hidden=16, widths=(8, 16)), build_agent(encoder, hidden=16, widths=(8, 16), actor_out="tanh")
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


def test_big_head_gradient_buffer_matches_autograd():
    """Heads ≥ 2^20 weights write dW into a reused buffer; values, accumulation and deepcopy must be right."""
    torch.manual_seed(9)
    lin = SNLinear(1024, 1024, sn=True, init_iters=3, out_std=0.1, zero_bias=True).eval()
    x = torch.randn(5, 1024)
    ref_w = lin.weight.detach().clone().requires_grad_(True)
    sigma = torch.linalg.vector_norm(ref_w @ lin._sn_v)  # same σ estimate (eval: no power step)

    def ref_loss(w):
        return ((x @ w.t()) * (lin.gain / torch.linalg.vector_norm(w @ lin._sn_v)) + lin.bias.detach()).pow(2).sum()

    ref_loss(ref_w).backward()
    lin(x).pow(2).sum().backward()
    torch.testing.assert_close(lin.weight.grad, ref_w.grad, rtol=1e-4, atol=1e-6)
    buf = lin.weight.grad
    lin(x).pow(2).sum().backward()  # accumulates in place
    torch.testing.assert_close(lin.weight.grad, 2 * ref_w.grad, rtol=1e-4, atol=1e-6)
    lin.weight.grad = None  # zero_grad(set_to_none=True): the buffer is reused, not accumulated into
    lin(x).pow(2).sum().backward()
    assert lin.weight.grad.data_ptr() == buf.data_ptr()
    torch.testing.assert_close(lin.weight.grad, ref_w.grad, rtol=1e-4, atol=1e-6)
    assert "_grad_buf" not in copy.deepcopy(lin).__dict__
    assert sigma > 0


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
            ref_q1 = _per_sample_reference(silu.critic_hypers[0], silu.config.critic_layers, torch.cat([obs, act], 1), mu)
        torch.testing.assert_close(silu.act(obs, mu), ref_a, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(silu.q1(obs, act, mu), ref_q1, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="hidden_act"):
        build_agent(encoder, hidden_act="gelu")


@pytest.mark.parametrize("enc", ["mlp", "concat"])
def test_critic_action_gain_feeds_the_critics_c_times_the_action(enc):
    """critic_action_gain c: the critics see [obs, c·a] — with the same parameters, Q(o, a) of the gained agent is
    Q(o, c·a) of the plain one, for both critics and for critic 1 alone; the actor is untouched; bad gains are
    refused by name."""
    kw = dict(hidden=16, widths=(8,), hidden_act="silu", actor_out="tanh")
    torch.manual_seed(3)
    plain = build_agent(enc, **kw).eval()
    torch.manual_seed(3)
    gained = build_agent(enc, critic_action_gain=2.5, **kw).eval()
    for p, q in zip(plain.parameters(), gained.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    obs, act = torch.randn(5, 64), torch.rand(5, 8) * 2 - 1
    mu = torch.tensor([3.0, -1.0, 3.0, 0.0, -1.0])
    torch.testing.assert_close(gained.q_values(obs, act, mu), plain.q_values(obs, 2.5 * act, mu))
    torch.testing.assert_close(gained.q1(obs, act, mu), plain.q1(obs, 2.5 * act, mu))
    assert not torch.allclose(gained.q_values(obs, act, mu), plain.q_values(obs, act, mu))
    torch.testing.assert_close(gained.act(obs, mu), plain.act(obs, mu))
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="critic_action_gain"):
            build_agent(enc, critic_action_gain=bad, **kw)
