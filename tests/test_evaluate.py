"""Evaluation protocol (hfrl.experiments.evaluation): fixed initial states, raw returns, termination, test dict,
rollouts."""

import json

import numpy as np
import pytest
import torch

import hfrl.experiments.evaluation as ev
from hfrl.experiments.evaluation import evaluate_policy, final_test, periodic_eval, periodic_eval_mu, record_rollout
from hfrl.physics.baselines import LQR, Uncontrolled
from hfrl.physics.env import MU_TEST, MU_TRAIN, KSControlEnv
from conftest import capturing


def test_same_initial_states_for_every_policy_and_mu_major_layout():
    s1, s2, s3 = [], [], []
    kw = dict(mu_values=[0.0, 0.2], episodes_per_mu=3, episode_steps=3)
    evaluate_policy(capturing(s1), seed=5, **kw)
    evaluate_policy(capturing(s2, action=0.7), seed=5, **kw)
    evaluate_policy(capturing(s3), seed=6, **kw)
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
    total, alive = torch.zeros(3, dtype=torch.float64), torch.ones(3, dtype=torch.bool)
    length = torch.zeros(3, dtype=torch.long)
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
    expect = -(dx * (out["y"][1:].astype(np.float64) ** 2).sum(1)
               + 0.1 * dx * (out["actions"].astype(np.float64) ** 2).sum(1)) / 500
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
    evaluate_policy(capturing(s1), **{**kw, "episode_steps": 2})
    evaluate_policy(capturing(s2), **{**kw, "episode_steps": 2})
    assert torch.equal(s1[0]["y0"], s2[0]["y0"])
    out = record_rollout(LQR().policy_for, mu=0.0, T_heat=20, control_from=10, device="cuda")
    assert np.all(out["actions"][:10] == 0) and np.isfinite(out["y"]).all()

