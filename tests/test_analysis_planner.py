"""The planner's headroom (hfrl.analysis.planner): the planner replays its start and improves on it through the
differentiable solver; its cached run-level form and the headroom table by hand."""

import numpy as np
import pytest
import torch

from hfrl.analysis import planner
from hfrl.experiments import sweep
from hfrl.experiments.evaluation import evaluate_policy
from hfrl.experiments.profiles import make_config
from hfrl.physics.baselines import LQR
from hfrl.physics.env import KSControlEnv

TINY = dict(total_env_steps=8 * 8, eval_every=8 * 8, random_fraction=0.5, final_test=True, rollout_mu=())


def test_planned_returns_replays_its_start_and_improves_on_it():
    """The planner (planner.planned_returns) starts from LQR's own actions, so with no iterations its replayed
    plan returns what LQR returns; a few projected-Adam steps through the differentiable solver raise every
    episode's return (a wrong gradient sign or a model that differs from the env would not), the float64 model
    agrees with the env's replay, the plan stays admissible, and bad arguments are refused by name."""
    kw = dict(case=1, mu_values=[0.0, -0.25], episodes_per_mu=2, seed=5, episode_steps=40, plan_steps=8)
    lqr = evaluate_policy(LQR().policy_for, case=1, mu_values=kw["mu_values"], episodes_per_mu=2, seed=5,
                          episode_steps=40)["returns"].numpy()
    zero = planner.planned_returns(LQR().policy_for, iters=0, **kw)
    assert zero["returns"] == zero["start_returns"] and zero["grad_steps"] == 40 and len(zero["history"]) == 1
    np.testing.assert_allclose(zero["start_returns"], lqr, rtol=1e-5, atol=0)
    np.testing.assert_allclose(zero["model_returns"], lqr, rtol=1e-5, atol=0)
    res = planner.planned_returns(LQR().policy_for, iters=6, lr=0.02, **kw)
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
    short = planner.planned_returns(LQR().policy_for, iters=2, grad_steps=12, **kw)
    np.testing.assert_allclose(short["model_returns"], short["returns"], rtol=1e-5, atol=0)
    assert (np.asarray(short["returns"]) >= start - 1e-7).all()
    # case 2 (tracking a reference): the planner gains there too
    c2 = planner.planned_returns(LQR().policy_for, iters=3, **{**kw, "case": 2, "mu_values": [0.1]})
    assert c2["mean"] > c2["start_mean"]
    # a broken start (a controller that returns NaN) leaves no finite plan: an error, never a NaN in the result
    def blow_up_for(env):
        return lambda obs: torch.full((obs.shape[0], 8), float("nan"), dtype=obs.dtype, device=obs.device)

    with pytest.raises(RuntimeError, match="no finite plan"):
        planner.planned_returns(blow_up_for, iters=1, **{**kw, "mu_values": [0.0], "episodes_per_mu": 1})
    for bad, match in ((dict(plan_steps=0), "plan_steps"), (dict(plan_steps=41), "plan_steps"),
                       (dict(grad_steps=5), "grad_steps"), (dict(grad_steps=41), "grad_steps"),
                       (dict(lr=0.0), "lr"), (dict(lr=float("nan")), "lr"), (dict(iters=-1), "iters")):
        with pytest.raises(ValueError, match=match):
            planner.planned_returns(LQR().policy_for, **{**kw, "iters": 0, **bad})


def test_planned_test_is_cached_on_the_final_test_states_and_headroom_table_by_hand(runs_dir, monkeypatch):
    """``planned_test`` runs the planner on the run's final-test protocol (its start replays LQR's cached
    test exactly, up to the float64 model), caches under runs/baselines/ (a second call plans nothing), and
    ``headroom_table`` gives gains above LQR and shares of the planner's gain, checked by hand."""
    cfg = make_config("smoke", encoder="concat", **TINY)
    res = planner.planned_test(cfg, plan_steps=3, iters=2)
    lqr = sweep.baseline_results(cfg, names=("lqr",))["lqr"]
    assert res["mu"] == lqr["test_mu"] and np.shape(res["returns"]) == np.shape(lqr["returns"])
    np.testing.assert_allclose(res["start_returns"], lqr["returns"], rtol=1e-5, atol=0)
    assert res["mean"] > res["start_mean"]
    assert len(list((runs_dir / "baselines").glob("planned_lqr_case1_*_P3_I2_lr0.02.json"))) == 1

    def replanned(*args, **kwargs):
        raise AssertionError("replanned")

    monkeypatch.setattr(planner, "planned_returns", replanned)
    assert planner.planned_test(cfg, plan_steps=3, iters=2) == res
    with pytest.raises(AssertionError, match="replanned"):
        planner.planned_test(cfg, plan_steps=3, iters=3)  # other planner settings: another file
    with pytest.raises(FileNotFoundError, match="not complete"):
        planner.planned_test(cfg, init="trained")
    with pytest.raises(ValueError, match="init must be"):
        planner.planned_test(cfg, init="optimal")
    # by hand: LQR −1 / −2 at μ = 0 / 0.1, the planner −0.5 / −1.5, a policy (two seeds) −0.75 / −2.25
    base = {"test_mu": [0.0, 0.1], "returns": [[-1.0, -1.0], [-2.0, -2.0]]}
    plan = {"mu": [0.0, 0.1], "returns": [[-0.5, -0.5], [-1.5, -1.5]]}
    pol = [{"returns": [[-0.7, -0.7], [-2.2, -2.2]]}, {"returns": [[-0.8, -0.8], [-2.3, -2.3]]}]
    tab = planner.headroom_table(plan, {"mlp": pol}, base)
    assert list(tab.mu) == [0.0, 0.1, "mean"]
    np.testing.assert_allclose(tab.planned_gain, [0.5, 0.5, 0.5])
    np.testing.assert_allclose(tab.gain_mlp, [0.25, -0.25, 0.0])
    np.testing.assert_allclose(tab.share_mlp, [0.5, -0.5, 0.0])
    with pytest.raises(ValueError, match="same test"):
        planner.headroom_table({**plan, "mu": [0.0, 0.2]}, {"mlp": pol}, base)
    with pytest.raises(ValueError, match="same test"):  # other states: another seed or episode count
        planner.headroom_table({**plan, "seed": 1}, {"mlp": pol}, {**base, "seed": 2})
    with pytest.raises(ValueError, match="every test of 'mlp'"):
        planner.headroom_table(plan, {"mlp": [{"returns": [[-0.7], [-2.2]]}]}, base)

