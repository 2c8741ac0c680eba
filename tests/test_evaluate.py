"""Evaluation protocol (hfrl.experiments.evaluation): fixed initial states, raw returns, termination, test dict, rollouts."""

import json

import numpy as np
import pytest
import torch

import hfrl.experiments.evaluation as ev
from hfrl.experiments.evaluation import evaluate_policy, final_test, periodic_eval, periodic_eval_mu, record_rollout
from hfrl.physics.baselines import LQR, Uncontrolled
from hfrl.physics.env import MU_TEST, MU_TRAIN, KSControlEnv


def _capturing(store, action=0.0):
    def policy_for(env):
        store.append({"y0": env.ks.to_physical(env.v).clone(), "mu": env.mu.clone(), "staggered": env.staggered,
                      "t": env.t.clone()})

        def policy(obs):
            return torch.full((obs.shape[0], 8), action, dtype=obs.dtype, device=obs.device)

        return policy

    return policy_for


def test_same_initial_states_for_every_policy_and_mu_major_layout():
    s1, s2, s3 = [], [], []
    kw = dict(mu_values=[0.0, 0.2], episodes_per_mu=3, episode_steps=3)
    evaluate_policy(_capturing(s1), seed=5, **kw)
    evaluate_policy(_capturing(s2, action=0.7), seed=5, **kw)
    evaluate_policy(_capturing(s3), seed=6, **kw)
    assert torch.equal(s1[0]["y0"], s2[0]["y0"])
    assert not torch.allclose(s1[0]["y0"], s3[0]["y0"])
    assert torch.allclose(s1[0]["mu"], torch.tensor([0, 0, 0, 0.2, 0.2, 0.2]))
    assert not s1[0]["staggered"] and (s1[0]["t"] == 0).all()
    # the three episodes of one μ start from different fields
    assert not torch.allclose(s1[0]["y0"][0], s1[0]["y0"][1])


def test_zero_policy_return_equals_manual_rollout():
    res = evaluate_policy(Uncontrolled().policy_for, case=2, mu_values=[-0.1, 0.15], episodes_per_mu=2, seed=9,
                          episode_steps=40)
    env = KSControlEnv(num_envs=4, case=2, mu=torch.tensor([-0.1, -0.1, 0.15, 0.15]), seed=9, staggered=False,
                       episode_steps=40)
    env.reset(seed=9)
    total = torch.zeros(4, dtype=torch.float64)
    for _ in range(40):
        _, r, term, trunc, info = env.step(torch.zeros(4, 8))
        total += r.double()
    assert trunc.all() and torch.allclose(info["episode_return"].double(), total, rtol=1e-5)
    assert res["returns"].shape == (2, 2) and res["returns"].dtype == torch.float64
    assert torch.allclose(res["returns"].flatten(), total, rtol=0, atol=1e-12)
    assert res["mean"] == pytest.approx(float(total.mean()))
    assert res["min"] == pytest.approx(float(total.min())) and res["max"] == pytest.approx(float(total.max()))
    assert res["std"] == pytest.approx(float(total.std(correction=0)))
    assert (res["lengths"] == 40).all() and res["terminated"] == 0


def test_terminated_episode_stops_accumulating():
    # a tiny blow-up threshold makes the uncontrolled fields "terminate" early
    kw = dict(case=1, mu_values=[0.0], episodes_per_mu=3, seed=2, episode_steps=30, env_kwargs={"max_abs_y": 2.2})
    res = evaluate_policy(Uncontrolled().policy_for, **kw)
    env = KSControlEnv(num_envs=3, case=1, mu=0.0, seed=2, staggered=False, episode_steps=30, max_abs_y=2.2)
    env.reset(seed=2)
    total, alive, length = torch.zeros(3, dtype=torch.float64), torch.ones(3, dtype=torch.bool), torch.zeros(3, dtype=torch.long)
    for _ in range(30):
        _, r, term, *_ = env.step(torch.zeros(3, 8))
        total += torch.where(alive, r.double(), 0.0)
        length += alive.long()
        alive &= ~term
    assert (~alive).any(), "test needs at least one terminated episode"
    assert res["terminated"] == int((~alive).sum())
    assert torch.equal(res["lengths"][0], length)
    assert torch.allclose(res["returns"][0], total, atol=1e-12)


def test_periodic_eval_grid_and_summary():
    mus = periodic_eval_mu(10)
    assert mus == [MU_TRAIN[i * 19 // 10] for i in range(10)]
    assert mus[0] == -0.225 and len(set(mus)) == 10
    out = periodic_eval(Uncontrolled().policy_for, case=1, n_episodes=10, episode_steps=5)
    assert out["mu"] == mus and len(out["returns"]) == 10
    assert out["min"] <= out["mean"] <= out["max"] < 0
    json.dumps(out)


def test_final_test_dict_is_json_and_has_all_nine_mu():
    out = final_test(LQR().policy_for, case=3, episodes_per_mu=2, dense_mu=np.linspace(-0.3, 0.3, 3), dense_episodes=1,
                     episode_steps=8)
    back = json.loads(json.dumps(out))
    assert back["test_mu"] == list(MU_TEST) and len(back["returns"]) == 9
    assert all(len(r) == 2 for r in back["returns"])
    assert len(back["per_mu_mean"]) == 9 and back["dense"]["mu"] == pytest.approx([-0.3, 0.0, 0.3])
    assert {0.1125, -0.25} <= set(back["test_mu"])
    for v in (back["mean"], back["min"], back["max"], back["std"], *back["per_mu_mean"], *back["dense"]["mean"]):
        assert isinstance(v, float) and np.isfinite(v)
    assert final_test(Uncontrolled().policy_for, episodes_per_mu=1, dense_mu=None, episode_steps=2)["dense"] is None


def test_non_finite_return_is_refused(monkeypatch):
    class NaNRewardEnv(KSControlEnv):
        def step(self, actions):
            obs, r, *rest = super().step(actions)
            return (obs, r * float("nan"), *rest)

    monkeypatch.setattr(ev, "KSControlEnv", NaNRewardEnv)
    with pytest.raises(RuntimeError, match="non-finite"):
        final_test(Uncontrolled().policy_for, episodes_per_mu=1, dense_mu=None, episode_steps=2)


def test_record_rollout_control_switches_on_at_500():
    out = record_rollout(LQR().policy_for, case=1, mu=0.1125)
    T = 1000
    assert out["y"].shape == (T + 1, 64) and out["y"].dtype == np.float32
    assert out["actions"].shape == (T, 8) and out["rewards"].shape == (T,)
    assert np.all(out["actions"][:500] == 0) and np.abs(out["actions"][500]).max() > 0
    assert not out["terminated"].any()
    # y[0] is the seeded initial state
    env = KSControlEnv(num_envs=1, case=1, mu=0.1125, seed=ev.ROLLOUT_SEED, staggered=False, episode_steps=T)
    obs, _ = env.reset(seed=ev.ROLLOUT_SEED)
    assert np.allclose(out["y"][0], obs[0].numpy())
    # rewards on the 250-step scale: r_k = −(Δx Σ y_{k+1}² + αΔx Σ u_k²)/500
    dx = 22 / 64
    expect = -(dx * (out["y"][1:].astype(np.float64) ** 2).sum(1) + 0.1 * dx * (out["actions"].astype(np.float64) ** 2).sum(1)) / 500
    assert np.allclose(out["rewards"], expect, rtol=1e-4, atol=1e-7)
    # control works: the energy of the last 100 steps is far below the uncontrolled first half
    e = (out["y"].astype(np.float64) ** 2).mean(1)
    assert e[-100:].mean() < 0.05 * e[100:500].mean()


def test_record_rollout_short_and_bad_inputs():
    out = record_rollout(Uncontrolled().policy_for, case=2, mu=0.0, T_heat=6, control_from=6, seed=1)
    assert out["y"].shape == (7, 64) and np.all(out["actions"] == 0)
    with pytest.raises(ValueError, match="control_from"):
        record_rollout(Uncontrolled().policy_for, T_heat=5, control_from=6)
    with pytest.raises(ValueError, match="mu"):
        record_rollout(Uncontrolled().policy_for, mu=[0.1, 0.2], T_heat=2, control_from=1)


def test_bad_arguments_raise_value_errors():
    pf = Uncontrolled().policy_for
    with pytest.raises(ValueError, match="episodes_per_mu"):
        evaluate_policy(pf, mu_values=[0.0], episodes_per_mu=0)
    with pytest.raises(ValueError, match="mu_values"):
        evaluate_policy(pf, mu_values=[])
    with pytest.raises(ValueError, match="mu_values"):
        evaluate_policy(pf, mu_values=[float("nan")])
    with pytest.raises(ValueError, match="env_kwargs"):
        evaluate_policy(pf, mu_values=[0.0], env_kwargs={"seed": 3})
    with pytest.raises(ValueError, match="policy_for"):
        evaluate_policy(None, mu_values=[0.0])
    with pytest.raises(ValueError, match="case"):
        evaluate_policy(pf, mu_values=[0.0], case=7, episode_steps=1)
    with pytest.raises(ValueError, match="n_episodes"):
        periodic_eval_mu(0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_evaluate_on_cuda():
    # the env's generator lives on its device, so CUDA initial states differ from CPU ones: check the protocol
    kw = dict(case=1, mu_values=[0.0, 0.225], episodes_per_mu=2, episode_steps=250, device="cuda")
    unc = evaluate_policy(Uncontrolled().policy_for, **kw)
    lqr = evaluate_policy(LQR().policy_for, **kw)
    assert lqr["returns"].device.type == "cpu" and lqr["terminated"] == 0
    assert (lqr["returns"] > 0.1 * unc["returns"]).all()
    s1, s2 = [], []
    evaluate_policy(_capturing(s1), **{**kw, "episode_steps": 2})
    evaluate_policy(_capturing(s2), **{**kw, "episode_steps": 2})
    assert torch.equal(s1[0]["y0"], s2[0]["y0"])
    out = record_rollout(LQR().policy_for, mu=0.0, T_heat=20, control_from=10, device="cuda")
    assert np.all(out["actions"][:10] == 0) and np.isfinite(out["y"]).all()


def test_phase_returns_split_the_episode_return():
    """Windows that tile the episode add up to evaluate_policy's return (hand-rolled env above: the same
    rewards); windows are validated; a stabilising controller (LQR) collects almost all its cost in the
    transient — a physical check that the windows are taken in step order, not reversed or shuffled."""
    kw = dict(case=1, mu_values=[0.0, 0.15], episodes_per_mu=2, seed=3, episode_steps=60)
    res = evaluate_policy(LQR().policy_for, keep_rewards=True, **kw)
    assert res["rewards"].shape == (60, 2, 2)
    torch.testing.assert_close(res["rewards"].sum(0), res["returns"], rtol=0, atol=1e-12)
    ph = ev.phase_returns(LQR().policy_for, windows=((0, 10), (10, 30), (30, 60)), **kw)
    assert ph["windows"] == [[0, 10], [10, 30], [30, 60]] and ph["mu"] == [0.0, 0.15]
    np.testing.assert_allclose(np.sum(ph["returns"], 0), ph["total"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ph["total"], res["returns"].mean(1).numpy(), rtol=0, atol=1e-12)
    first, last = np.asarray(ph["returns"][0]), np.asarray(ph["returns"][2])
    assert (first < 20 * last).all()  # returns are negative: the first 10 steps cost > 20× the last 30
    part = ev.phase_returns(LQR().policy_for, windows=((30, 60),), **kw)
    np.testing.assert_allclose(part["returns"][0], ph["returns"][2], rtol=0, atol=1e-12)
    assert ev.phases_for(250) == ((0, 25), (25, 100), (100, 250))  # the paper's 250-step episodes
    default = ev.phase_returns(LQR().policy_for, **kw)  # windows scale with the episode: 60 → 0–6–24–60
    assert default["windows"] == [[0, 6], [6, 24], [24, 60]]
    np.testing.assert_allclose(np.sum(default["returns"], 0), ph["total"], rtol=0, atol=1e-12)
    for bad in (((0, 70),), ((10, 5),), ((0, 30), (20, 60)), (), ((0.0, 10),)):
        with pytest.raises(ValueError, match="windows"):
            ev.phase_returns(LQR().policy_for, windows=bad, **kw)


def test_handover_returns_switch_controllers_at_step_k():
    """Constant action 0.6 for the first k steps, then u = 0: each k's return equals a hand-rolled env loop;
    k = 0 is the second controller alone and k = episode_steps the first alone; bad switch steps are refused."""
    kw = dict(case=1, mu_values=[0.0, 0.15], episodes_per_mu=2, seed=4, episode_steps=30)
    const = _capturing([], action=0.6)
    res = ev.handover_returns(const, Uncontrolled().policy_for, [0, 3, 30], **kw)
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
            ev.handover_returns(const, Uncontrolled().policy_for, bad, **kw)


def test_mean_policy_averages_the_members_actions():
    """The ensemble of constant actions 0.75 and −0.25 returns exactly what constant 0.25 does; LQR with
    u = 0 is half LQR's action at every step, checked against a hand-rolled env loop; one member is that member;
    an empty or non-callable list is refused."""
    kw = dict(case=1, mu_values=[0.0, -0.225], episodes_per_mu=2, seed=6, episode_steps=25)
    mean = ev.mean_policy([_capturing([], 0.75), _capturing([], -0.25)])
    np.testing.assert_array_equal(evaluate_policy(mean, **kw)["returns"], evaluate_policy(_capturing([], 0.25), **kw)["returns"])
    half = evaluate_policy(ev.mean_policy([LQR().policy_for, Uncontrolled().policy_for]), **kw)["returns"]
    env = KSControlEnv(num_envs=4, case=1, mu=torch.tensor([0.0, 0.0, -0.225, -0.225]), seed=6, staggered=False,
                       episode_steps=25)
    obs, _ = env.reset(seed=6)
    lqr, total = LQR().policy_for(env), torch.zeros(4, dtype=torch.float64)
    for _ in range(25):
        obs, r, _, _, _ = env.step(0.5 * lqr(obs))
        total += r.double()
    np.testing.assert_allclose(half.flatten().numpy(), total.numpy(), rtol=0, atol=1e-12)
    alone = evaluate_policy(LQR().policy_for, **kw)["returns"]
    assert (half != alone).all()  # half the feedback is a different controller
    np.testing.assert_array_equal(evaluate_policy(ev.mean_policy([LQR().policy_for]), **kw)["returns"], alone)
    with pytest.raises(ValueError, match="policy_fors"):
        ev.mean_policy([])
    with pytest.raises((TypeError, ValueError), match="policy_for"):
        ev.mean_policy([LQR().policy_for, 3])


def test_planned_returns_replays_its_start_and_improves_on_it():
    """The planner (evaluate.planned_returns) starts from LQR's own actions, so with no iterations its replayed
    plan returns what LQR returns; a few projected-Adam steps through the differentiable solver raise every
    episode's return (a wrong gradient sign or a model that differs from the env would not), the float64 model
    agrees with the env's replay, the plan stays admissible, and bad arguments are refused by name."""
    kw = dict(case=1, mu_values=[0.0, -0.25], episodes_per_mu=2, seed=5, episode_steps=40, plan_steps=8)
    lqr = evaluate_policy(LQR().policy_for, case=1, mu_values=kw["mu_values"], episodes_per_mu=2, seed=5,
                          episode_steps=40)["returns"].numpy()
    zero = ev.planned_returns(LQR().policy_for, iters=0, **kw)
    assert zero["returns"] == zero["start_returns"] and zero["grad_steps"] == 40 and len(zero["history"]) == 1
    np.testing.assert_allclose(zero["start_returns"], lqr, rtol=1e-5, atol=0)
    np.testing.assert_allclose(zero["model_returns"], lqr, rtol=1e-5, atol=0)
    res = ev.planned_returns(LQR().policy_for, iters=6, lr=0.02, **kw)
    start, plan = np.asarray(res["start_returns"]), np.asarray(res["returns"])
    np.testing.assert_allclose(start, zero["start_returns"], rtol=0, atol=0)
    np.testing.assert_allclose(res["model_returns"], plan, rtol=1e-5, atol=0)
    assert (plan > start).all() and res["mean"] > res["start_mean"]
    assert np.all(np.diff(res["history"]) >= 0) and res["history"][-1] == pytest.approx(plan.mean(), rel=1e-5)
    # the per-step rewards add up to the returns; the plan is admissible and starts from LQR's first action
    np.testing.assert_allclose(np.sum(res["step_rewards"], 1), plan.mean(1), rtol=1e-9, atol=0)
    np.testing.assert_allclose(np.sum(res["start_step_rewards"], 1), start.mean(1), rtol=1e-9, atol=0)
    acts, start_acts = np.asarray(res["actions"]), np.asarray(res["start_actions"])
    assert acts.shape == start_acts.shape == (2, 8, 8) and np.abs(acts).max() <= 1.0
    env = KSControlEnv(num_envs=4, case=1, mu=torch.tensor([0.0, 0.0, -0.25, -0.25]), seed=5, staggered=False,
                       episode_steps=40)
    obs, _ = env.reset(seed=5)
    u0 = LQR().policy_for(env)(obs).double().numpy()
    np.testing.assert_allclose(start_acts[:, 0], u0[[0, 2]], rtol=0, atol=1e-5)
    assert not np.allclose(acts, start_acts)
    # a short gradient horizon still scores the whole episode (the rest of it runs without autograd)
    short = ev.planned_returns(LQR().policy_for, iters=2, grad_steps=12, **kw)
    np.testing.assert_allclose(short["model_returns"], short["returns"], rtol=1e-5, atol=0)
    assert (np.asarray(short["returns"]) >= start - 1e-7).all()
    # case 2 (tracking a reference): the planner gains there too
    c2 = ev.planned_returns(LQR().policy_for, iters=3, **{**kw, "case": 2, "mu_values": [0.1]})
    assert c2["mean"] > c2["start_mean"]
    # a broken start (a controller that returns NaN) leaves no finite plan: an error, never a NaN in the result
    def blow_up_for(env):
        return lambda obs: torch.full((obs.shape[0], 8), float("nan"), dtype=obs.dtype, device=obs.device)

    with pytest.raises(RuntimeError, match="no finite plan"):
        ev.planned_returns(blow_up_for, iters=1, **{**kw, "mu_values": [0.0], "episodes_per_mu": 1})
    for bad, match in ((dict(plan_steps=0), "plan_steps"), (dict(plan_steps=41), "plan_steps"),
                       (dict(grad_steps=5), "grad_steps"), (dict(grad_steps=41), "grad_steps"),
                       (dict(lr=0.0), "lr"), (dict(lr=float("nan")), "lr"), (dict(iters=-1), "iters")):
        with pytest.raises(ValueError, match=match):
            ev.planned_returns(LQR().policy_for, **{**kw, "iters": 0, **bad})


def test_action_value_check_against_lqr_optimality():
    """Ground-truth bookkeeping of evaluate.action_value_check, from control theory: with LQR as the policy the
    closed loop settles at the cost-optimal steady state (μ = 0: y = 0, u = 0), so moving the first action
    either way along any direction lowers Q (dq < 0), symmetrically to first order (the linear term vanishes at
    the optimum). A policy with a constant offset on top of LQR gains by moving the first action back towards
    LQR (the default direction), and loses by moving it further out."""
    lqr = LQR().policy_for
    alt = torch.tensor([(-1.0) ** i for i in range(8)]) / 8 ** 0.5  # the alternating (mode-4) actuator pattern
    q = lambda o, a, m: -(a * a).sum(1)  # a stand-in critic, to check the critic bookkeeping too
    r = ev.action_value_check(lqr, q, mu=0.0, direction=alt, eps=(0.05, -0.05), settle_steps=200, horizon=150)
    d1, d2 = r["true_dq"]
    assert d1 < 0 and d2 < 0 and abs(d1 - d2) < 0.05 * abs(d1), r
    assert r["state_rms"] < 1e-4 and r["offset"] < 1e-4
    torch.testing.assert_close(torch.tensor(r["critic_dq"]), torch.tensor([-0.0025, -0.0025]), rtol=1e-5, atol=1e-7)

    def biased(env):
        base = lqr(env)
        return lambda obs: base(obs) + 0.05 * alt.to(obs.dtype)

    b = ev.action_value_check(biased, mu=0.0, eps=(0.02, -0.02), settle_steps=200, horizon=150)
    assert b["true_dq"][0] > 0 > b["true_dq"][1] and b["critic_dq"] is None, b
    with pytest.raises(ValueError, match="direction"):
        ev.action_value_check(lqr, mu=0.0, direction=torch.zeros(8), settle_steps=1, horizon=1)


def test_ring_modes_hand_worked():
    """A cosine of mode m and amplitude c on n points has amp[m] = c and nothing else; a constant is mode 0, the
    alternating pattern (−1)^i the last mode n/2."""
    i = np.arange(8)
    for m, c in ((1, 0.3), (2, 0.25), (3, 0.1)):
        amp = ev.ring_modes(c * np.cos(2 * np.pi * m * i / 8 + 0.4))
        assert amp[m] == pytest.approx(c, abs=1e-12) and sum(amp) == pytest.approx(c, abs=1e-12)
    assert ev.ring_modes(np.full(8, -0.2)) == pytest.approx([0.2, 0, 0, 0, 0], abs=1e-12)
    assert ev.ring_modes(torch.tensor([(-1.0) ** k * 0.05 for k in i])) == pytest.approx([0, 0, 0, 0, 0.05], abs=1e-12)
    assert len(ev.ring_modes(np.arange(64.0))) == 33
    for bad in (np.ones((2, 4)), [1.0], [0.0, float("nan")]):
        with pytest.raises(ValueError, match="u must be"):
            ev.ring_modes(bad)


def test_fixed_point_of_lqr_is_the_linear_models_optimal_steady_state():
    """Physics check of evaluate.fixed_point: under LQR the nonlinear flow settles (drift ≈ 0) at the steady pair
    (x_s, u_s) of the linear model, up to the nonlinear term's O(μ) relative correction, and holding it costs the
    stage cost x_s'Qx_s + u_s'Ru_s per step (at the reward's 1/(2·250) scale). The uncontrolled flow is chaotic
    and never settles (negative control for ``drift``)."""
    errs = []
    for mu in (0.02, 0.1):
        fp = ev.fixed_point(LQR().policy_for, mu=mu, settle_steps=300, average_steps=50)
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
    chaos = ev.fixed_point(Uncontrolled().policy_for, mu=0.0, settle_steps=300, average_steps=50)
    assert chaos["drift"] > 1e-2 and chaos["state_rms"] > 0.5
    with pytest.raises(ValueError, match="average_steps"):
        ev.fixed_point(Uncontrolled().policy_for, settle_steps=5, average_steps=6)
