"""Tests for hfrl.agents.heads (with the encoders): Table 5 parameter counts, fan-in-correct init, the KAN heads'
edge functions, ``mu_dependent_init``."""

import math

import pytest
import torch
import torch.nn.functional as F

from hfrl.agents import build_agent, count_parameters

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
    hyper = build_agent("kan", **SMALL, critic_hidden_layers=2).critic_hypers[0]
    heads = hyper.heads
    with torch.no_grad():  # a non-zero phase, so the mean term is exercised
        heads.basis.phase.uniform_(-1.0, 1.0)
    z = torch.randn(5, SMALL["widths"][-1], dtype=torch.float64)
    heads = heads.double()
    b = heads.basis
    w, ph = (b.omega * b.w0).tolist(), b.phase.tolist()
    got = heads.head_inputs(z)
    assert len(got) == len(heads.heads) == len(heads.betas)  # one edge-function β per head
    for h, beta in enumerate(heads.betas):
        beta = beta.detach()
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


MU_INIT = torch.linspace(-11.2, 11.2, 15)  # μ ∈ [-0.25, 0.25] scaled to μ̃


def _check_init(agent):
    with torch.no_grad():
        nets = [agent.actor_weights(MU_INIT)] + agent.critic_weights(MU_INIT)
    for w in nets:
        for W, b, s in w.layers:
            ratio = W.flatten(1).std(1) * math.sqrt(W.shape[-1])  # per μ̃: std(W) · √fan_in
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
