"""Diagnostics of one policy (hfrl.analysis.diagnostics): phases, hand-over, action values, ring modes and fixed
points, against hand-rolled env loops and control theory."""

import numpy as np
import pytest
import torch

from hfrl.analysis import diagnostics
from hfrl.experiments.evaluation import evaluate_policy
from hfrl.physics.baselines import LQR, Uncontrolled
from hfrl.physics.env import KSControlEnv
from conftest import capturing


def test_phase_returns_split_the_episode_return():
    """Windows that tile the episode add up to evaluate_policy's return (hand-rolled env above: the same
    rewards); windows are validated; a stabilising controller (LQR) collects almost all its cost in the
    transient — a physical check that the windows are taken in step order, not reversed or shuffled."""
    kw = dict(case=1, mu_values=[0.0, 0.15], episodes_per_mu=2, seed=3, episode_steps=60)
    res = evaluate_policy(LQR().policy_for, keep_rewards=True, **kw)
    assert res["rewards"].shape == (60, 2, 2)
    torch.testing.assert_close(res["rewards"].sum(0), res["returns"], rtol=0, atol=1e-12)
    ph = diagnostics.phase_returns(LQR().policy_for, windows=((0, 10), (10, 30), (30, 60)), **kw)
    assert ph["windows"] == [[0, 10], [10, 30], [30, 60]] and ph["mu"] == [0.0, 0.15]
    np.testing.assert_allclose(np.sum(ph["returns"], 0), ph["total"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ph["total"], res["returns"].mean(1).numpy(), rtol=0, atol=1e-12)
    first, last = np.asarray(ph["returns"][0]), np.asarray(ph["returns"][2])
    assert (first < 20 * last).all()  # returns are negative: the first 10 steps cost > 20× the last 30
    part = diagnostics.phase_returns(LQR().policy_for, windows=((30, 60),), **kw)
    np.testing.assert_allclose(part["returns"][0], ph["returns"][2], rtol=0, atol=1e-12)
    assert diagnostics.phases_for(250) == ((0, 25), (25, 100), (100, 250))  # the paper's 250-step episodes
    default = diagnostics.phase_returns(LQR().policy_for, **kw)  # windows scale with the episode: 60 → 0–6–24–60
    assert default["windows"] == [[0, 6], [6, 24], [24, 60]]
    np.testing.assert_allclose(np.sum(default["returns"], 0), ph["total"], rtol=0, atol=1e-12)
    for bad in (((0, 70),), ((10, 5),), ((0, 30), (20, 60)), (), ((0.0, 10),)):
        with pytest.raises(ValueError, match="windows"):
            diagnostics.phase_returns(LQR().policy_for, windows=bad, **kw)


def test_handover_returns_switch_controllers_at_step_k():
    """Constant action 0.6 for the first k steps, then u = 0: each k's return equals a hand-rolled env loop;
    k = 0 is the second controller alone and k = episode_steps the first alone; bad switch steps are refused."""
    kw = dict(case=1, mu_values=[0.0, 0.15], episodes_per_mu=2, seed=4, episode_steps=30)
    const = capturing([], action=0.6)
    res = diagnostics.handover_returns(const, Uncontrolled().policy_for, [0, 3, 30], **kw)
    assert res["switch_steps"] == [0, 3, 30] and res["mu"] == [0.0, 0.15]
    alone = [evaluate_policy(p, **kw)["returns"] for p in (Uncontrolled().policy_for, const)]
    np.testing.assert_allclose(res["returns"][0], alone[0].numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(res["returns"][2], alone[1].numpy(), rtol=0, atol=1e-12)
    env = KSControlEnv(num_envs=4, case=1, mu=torch.tensor([0.0, 0.0, 0.15, 0.15]), seed=4, staggered=False,
                       episode_steps=30)
    env.reset(seed=4)
    total = torch.zeros(4, dtype=torch.float64)
    for t in range(30):
        _, r, _, _, _ = env.step(torch.full((4, 8), 0.6 if t < 3 else 0.0))
        total += r.double()
    np.testing.assert_allclose(np.asarray(res["returns"][1]).flatten(), total.numpy(), rtol=0, atol=1e-12)
    assert res["mean"][1] == pytest.approx(float(total.mean()))
    assert len({round(m, 9) for m in res["mean"]}) == 3  # the three switch steps give three different returns
    for bad in ([], [31], [-1], [2.0], 3, [True]):
        with pytest.raises(ValueError, match="switch_steps"):
            diagnostics.handover_returns(const, Uncontrolled().policy_for, bad, **kw)


def test_action_value_check_against_lqr_optimality():
    """Ground-truth bookkeeping of diagnostics.action_value_check, from control theory: with LQR as the policy the
    closed loop settles at the cost-optimal steady state (μ = 0: y = 0, u = 0), so moving the first action
    either way along any direction lowers Q (dq < 0), symmetrically to first order (the linear term vanishes at
    the optimum). A policy with a constant offset on top of LQR gains by moving the first action back towards
    LQR (the default direction), and loses by moving it further out."""
    lqr = LQR().policy_for
    alt = torch.tensor([(-1.0) ** i for i in range(8)]) / 8 ** 0.5  # the alternating (mode-4) actuator pattern
    q = lambda o, a, m: -(a * a).sum(1)  # a stand-in critic, to check the critic bookkeeping too
    r = diagnostics.action_value_check(lqr, q, mu=0.0, direction=alt, eps=(0.05, -0.05), settle_steps=200, horizon=150)
    d1, d2 = r["true_dq"]
    assert d1 < 0 and d2 < 0 and abs(d1 - d2) < 0.05 * abs(d1), r
    assert r["state_rms"] < 1e-4 and r["offset"] < 1e-4
    torch.testing.assert_close(torch.tensor(r["critic_dq"]), torch.tensor([-0.0025, -0.0025]), rtol=1e-5, atol=1e-7)

    def biased(env):
        base = lqr(env)
        return lambda obs: base(obs) + 0.05 * alt.to(obs.dtype)

    b = diagnostics.action_value_check(biased, mu=0.0, eps=(0.02, -0.02), settle_steps=200, horizon=150)
    assert b["true_dq"][0] > 0 > b["true_dq"][1] and b["critic_dq"] is None, b
    with pytest.raises(ValueError, match="direction"):
        diagnostics.action_value_check(lqr, mu=0.0, direction=torch.zeros(8), settle_steps=1, horizon=1)


def test_ring_modes_hand_worked():
    """A cosine of mode m and amplitude c on n points has amp[m] = c and nothing else; a constant is mode 0, the
    alternating pattern (−1)^i the last mode n/2."""
    i = np.arange(8)
    for m, c in ((1, 0.3), (2, 0.25), (3, 0.1)):
        amp = diagnostics.ring_modes(c * np.cos(2 * np.pi * m * i / 8 + 0.4))
        assert amp[m] == pytest.approx(c, abs=1e-12) and sum(amp) == pytest.approx(c, abs=1e-12)
    assert diagnostics.ring_modes(np.full(8, -0.2)) == pytest.approx([0.2, 0, 0, 0, 0], abs=1e-12)
    assert diagnostics.ring_modes(torch.tensor([(-1.0) ** k * 0.05 for k in i])) == pytest.approx([0, 0, 0, 0, 0.05],
                                                                                                  abs=1e-12)
    assert len(diagnostics.ring_modes(np.arange(64.0))) == 33
    for bad in (np.ones((2, 4)), [1.0], [0.0, float("nan")]):
        with pytest.raises(ValueError, match="u must be"):
            diagnostics.ring_modes(bad)


def test_fixed_point_of_lqr_is_the_linear_models_optimal_steady_state():
    """Physics check of diagnostics.fixed_point: under LQR the nonlinear flow settles (drift ≈ 0) at the steady pair
    (x_s, u_s) of the linear model, up to the nonlinear term's O(μ) relative correction, and holding it costs the
    stage cost x_s'Qx_s + u_s'Ru_s per step (at the reward's 1/(2·250) scale). The uncontrolled flow is chaotic
    and never settles (negative control for ``drift``)."""
    errs = []
    for mu in (0.02, 0.1):
        fp = diagnostics.fixed_point(LQR().policy_for, mu=mu, settle_steps=300, average_steps=50)
        env = KSControlEnv(num_envs=1, case=1, mu=mu)
        d = LQR().design(env)
        v = env.ks.to_spectral(torch.tensor(fp["y"], dtype=torch.float64)[None])[0].numpy()[d.model.active]
        xs, us = d.x_s0 + mu * d.x_s1, d.u_s0 + mu * d.u_s1
        errs.append(np.linalg.norm(v - xs) / np.linalg.norm(xs))
        assert errs[-1] < 1e-3 and np.linalg.norm(np.asarray(fp["u"]) - us) < 1e-3 * np.linalg.norm(us)
        assert fp["cost_per_step"] == pytest.approx((xs @ d.model.Q @ xs + us @ d.model.R @ us) / 500, rel=1e-3)
        assert fp["drift"] < 1e-6 and fp["state_rms"] > 0
        assert fp["u_modes"][2] == pytest.approx(max(fp["u_modes"]))  # the feed-forward against μ cos(4πx/L)
    assert 3 < errs[1] / errs[0] < 7  # the nonlinear correction grows ∝ μ
    chaos = diagnostics.fixed_point(Uncontrolled().policy_for, mu=0.0, settle_steps=300, average_steps=50)
    assert chaos["drift"] > 1e-2 and chaos["state_rms"] > 0.5
    with pytest.raises(ValueError, match="average_steps"):
        diagnostics.fixed_point(Uncontrolled().policy_for, settle_steps=5, average_steps=6)

