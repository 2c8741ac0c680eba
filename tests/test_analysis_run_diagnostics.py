"""Diagnostics of completed runs (hfrl.analysis.run_diagnostics): they run the final test's (or the wide test's)
protocol exactly; their tables against hand-worked numbers."""

import numpy as np
import pytest

from hfrl.analysis import run_diagnostics, wide
from hfrl.analysis.diagnostics import fixed_point
from hfrl.experiments import sweep
from hfrl.experiments.profiles import make_config
from hfrl.physics.baselines import LQR

TINY = dict(total_env_steps=8 * 8, eval_every=8 * 8, random_fraction=0.5, final_test=True, rollout_mu=())


def test_phase_breakdown_totals_are_the_final_test_returns(runs_dir):
    """The phase split runs the final test's protocol (same μ, episodes, seed, env settings): its totals are
    exactly the per-μ test means the run wrote, for the trained policy and for LQR's cached baseline."""
    cfg = make_config("smoke", encoder="concat", **TINY)
    sweep.run_sweep([cfg], executor="local", progress=False)
    ph = run_diagnostics.phase_breakdown(cfg, windows=((0, 4), (4, cfg.episode_steps)))
    assert ph["windows"] == [[0, 4], [4, cfg.episode_steps]]
    assert ph["total"] == pytest.approx(sweep.load_test(cfg)["per_mu_mean"], rel=0, abs=1e-12)
    lqr = run_diagnostics.phase_breakdown(cfg, policy="lqr", windows=((0, cfg.episode_steps),))
    assert lqr["returns"][0] == pytest.approx(sweep.baseline_results(cfg, names=("lqr",))["lqr"]["per_mu_mean"],
                                              rel=0, abs=1e-12)
    with pytest.raises(ValueError, match="policy must be"):
        run_diagnostics.phase_breakdown(cfg, policy="nope")
    # the hand-over runs the same protocol: k = 0 is LQR's test, k = episode_steps the run's own
    T = cfg.episode_steps
    ho = run_diagnostics.handover_breakdown(cfg, switch_steps=(0, 3, T))
    assert np.mean(ho["returns"][0], 1) == pytest.approx(lqr["returns"][0], rel=0, abs=1e-12)
    assert np.mean(ho["returns"][2], 1) == pytest.approx(ph["total"], rel=0, abs=1e-12)
    # the action-value table passes its settle/horizon on to every check
    av = run_diagnostics.action_value_table({"concat": cfg}, mus=(0.0,), settle_steps=2, horizon=3)
    chk = run_diagnostics.action_value_check(cfg, 0.0, settle_steps=2, horizon=3)
    assert list(av.eps) == chk["eps"] and list(av.true_dQ) == chk["true_dq"] and list(av.critic_dQ) == chk["critic_dq"]
    assert av.state_rms.iloc[0] != run_diagnostics.action_value_check(cfg, 0.0, settle_steps=4, horizon=3)["state_rms"]
    # the fixed-point table: each policy's own fixed point, against LQR's (which is 0 apart from itself)
    fpt = run_diagnostics.fixed_point_table({"concat": cfg}, mus=(0.0, 0.1), baselines={"lqr": LQR().policy_for},
                                  settle_steps=6, average_steps=3)
    assert list(fpt.policy) == ["concat", "lqr"] * 2 and list(fpt.mu) == [0.0, 0.0, 0.1, 0.1]
    own = fixed_point(sweep.run_policy_for(cfg, "trained"), mu=0.1, settle_steps=6, average_steps=3,
                      episode_steps=cfg.episode_steps, env_kwargs=cfg.env_settings)
    lqr_fp = fixed_point(LQR().policy_for, mu=0.1, settle_steps=6, average_steps=3, episode_steps=cfg.episode_steps,
                         env_kwargs=cfg.env_settings)
    row = fpt.iloc[2]
    assert row.cost_per_step == own["cost_per_step"]
    assert row.minus_lqr_150 == pytest.approx(150 * (lqr_fp["cost_per_step"] - own["cost_per_step"]))
    assert row.du == pytest.approx(np.linalg.norm(np.subtract(own["u"], lqr_fp["u"])))
    assert (fpt[fpt.policy == "lqr"][["minus_lqr_150", "du", "du_m2", "du_m4"]] == 0).all().all()


def test_phase_and_handover_on_the_wide_states_are_the_wide_test_episodes(runs_dir):
    """``states="wide"`` plays the wide test's initial states: the phase totals are ``wide_test``'s per-μ means
    (a separate path through ``final_test``), per episode for the hand-over, and they differ from the run's own
    test states; a bad ``states`` or an ``episodes_per_mu`` the test states cannot take is refused."""
    cfg = make_config("smoke", encoder="concat", **TINY)
    sweep.run_sweep([cfg], executor="local", progress=False)
    E, T = 3, cfg.episode_steps
    w, wide_lqr = wide.wide_test(cfg, episodes_per_mu=E), wide.wide_test(cfg, "lqr", episodes_per_mu=E)
    ph = run_diagnostics.phase_breakdown(cfg, windows=((0, 4), (4, T)), states="wide", episodes_per_mu=E)
    assert ph["total"] == pytest.approx(w["per_mu_mean"], rel=0, abs=1e-12)
    assert np.add(*ph["returns"]) == pytest.approx(w["per_mu_mean"], rel=0, abs=1e-9)
    assert ph["total"] != pytest.approx(sweep.load_test(cfg)["per_mu_mean"], rel=0, abs=1e-9)
    ho = run_diagnostics.handover_breakdown(cfg, switch_steps=(0, T), states="wide", episodes_per_mu=E)
    assert np.asarray(ho["returns"][0]) == pytest.approx(np.asarray(wide_lqr["returns"]), rel=0, abs=1e-12)
    assert np.asarray(ho["returns"][1]) == pytest.approx(np.asarray(w["returns"]), rel=0, abs=1e-12)
    with pytest.raises(ValueError, match="states must be"):
        run_diagnostics.phase_breakdown(cfg, states="train")
    with pytest.raises(ValueError, match="episodes_per_mu applies to states='wide'"):
        run_diagnostics.handover_breakdown(cfg, switch_steps=(0, T), episodes_per_mu=E)
    with pytest.raises(ValueError, match="episodes_per_mu"):
        run_diagnostics.phase_breakdown(cfg, states="wide", episodes_per_mu=0)


def test_phase_and_handover_tables_hand_worked():
    wins = [[0, 25], [25, 250]]
    ref = {"mu": [0.0, 0.1], "windows": wins, "returns": [[-1.0, -2.0], [-0.1, -0.2]]}
    pol = {"mu": [0.0, 0.1], "windows": wins, "returns": [[-0.9, -2.3], [-0.3, -0.2]]}
    tab = run_diagnostics.phase_table({"mlp": pol, "lqr": ref})
    assert list(tab.policy) == ["mlp", "mlp", "lqr", "lqr"] and list(tab.phase) == ["0-25", "25-250"] * 2
    r = tab.iloc[0]  # mlp, steps 0–25: differences (+0.1, −0.3)
    assert r.return_mean_over_mu == pytest.approx(-1.6)
    assert (r.minus_lqr_mean, r.minus_lqr_worst_mu, r.minus_lqr_best_mu) == pytest.approx((-0.1, -0.3, 0.1))
    assert (tab[tab.policy == "lqr"][["minus_lqr_mean", "minus_lqr_worst_mu"]].to_numpy() == 0).all()
    with pytest.raises(ValueError, match="same windows"):
        run_diagnostics.phase_table({"lqr": ref, "mlp": dict(pol, windows=[[0, 50], [50, 250]])})
    with pytest.raises(ValueError, match="no reference entry 'lqr'"):
        run_diagnostics.phase_table({"mlp": pol})
    # hand-over: 2 μ × 2 episodes, k = 0 (LQR alone), 3, 10; per-μ means (−1.1, −2), (−1, −2.1), (−1, −2.2)
    h = {"switch_steps": [0, 3, 10], "mu": [0.0, 0.1],
         "returns": [[[-1.0, -1.2], [-2.0, -2.0]], [[-0.9, -1.1], [-2.2, -2.0]], [[-1.0, -1.0], [-2.0, -2.4]]]}
    ho = run_diagnostics.handover_table({"mlp": h})
    assert list(ho.k) == [3, 10]
    assert list(ho.return_mean) == pytest.approx([-1.55, -1.6])
    assert list(ho.minus_lqr_mean) == pytest.approx([0.0, -0.05], abs=1e-12)
    assert list(ho.minus_lqr_worst_mu) == pytest.approx([-0.1, -0.2])
    assert list(ho.minus_lqr_best_mu) == pytest.approx([0.1, 0.1])
    with pytest.raises(ValueError, match="switch step 0"):
        run_diagnostics.handover_table({"mlp": dict(h, switch_steps=[1, 3, 10])})

