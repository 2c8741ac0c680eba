"""The wide test and ensembles (hfrl.analysis.wide): the final test's protocol on more states, cached; the notebooks'
size rule; the mean-action ensemble and its pairing with LQR."""

import numpy as np
import pandas as pd
import pytest
import torch

from hfrl.analysis import stats, wide
from hfrl.experiments import evaluation as evaluate
from hfrl.experiments import runs, sweep
from hfrl.experiments.evaluation import evaluate_policy
from hfrl.experiments.profiles import make_config
from hfrl.physics.baselines import LQR, Uncontrolled
from hfrl.physics.env import KSControlEnv
from conftest import capturing

TINY = dict(total_env_steps=8 * 8, eval_every=8 * 8, random_fraction=0.5, final_test=True, rollout_mu=())


def test_mean_policy_averages_the_members_actions():
    """The ensemble of constant actions 0.75 and −0.25 returns exactly what constant 0.25 does; LQR with
    u = 0 is half LQR's action at every step, checked against a hand-rolled env loop; one member is that member;
    an empty or non-callable list is refused."""
    kw = dict(case=1, mu_values=[0.0, -0.225], episodes_per_mu=2, seed=6, episode_steps=25)
    mean = wide.mean_policy([capturing([], 0.75), capturing([], -0.25)])
    np.testing.assert_array_equal(evaluate_policy(mean, **kw)["returns"],
                                  evaluate_policy(capturing([], 0.25), **kw)["returns"])
    half = evaluate_policy(wide.mean_policy([LQR().policy_for, Uncontrolled().policy_for]), **kw)["returns"]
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
    np.testing.assert_array_equal(evaluate_policy(wide.mean_policy([LQR().policy_for]), **kw)["returns"], alone)
    with pytest.raises(ValueError, match="policy_fors"):
        wide.mean_policy([])
    with pytest.raises((TypeError, ValueError), match="policy_for"):
        wide.mean_policy([LQR().policy_for, 3])


def test_wide_test_is_the_final_test_protocol_on_more_states_and_is_cached(runs_dir, monkeypatch):
    """``wide_test`` with the run's own episodes and seed reproduces its test.json and LQR's cached test
    exactly (the same protocol); by default it draws WIDE_EPISODES other states per μ; it is cached in the run
    folder (a second call computes nothing), cleared with the run, and pairs with LQR's wide test."""
    cfg = make_config("smoke", encoder="concat", **TINY)
    with pytest.raises(FileNotFoundError, match="not complete"):
        wide.wide_test(cfg)
    sweep.run_sweep([cfg], executor="local", progress=False)
    own = wide.wide_test(cfg, episodes_per_mu=cfg.test_episodes, seed=evaluate.TEST_SEED)
    assert own["returns"] == sweep.load_test(cfg)["returns"]
    lqr_own = wide.wide_test(cfg, "lqr", episodes_per_mu=cfg.test_episodes, seed=evaluate.TEST_SEED)
    assert lqr_own["returns"] == sweep.baseline_results(cfg, names=("lqr",))["lqr"]["returns"]
    E = 3
    w = wide.wide_test(cfg, episodes_per_mu=E)
    assert w["seed"] == evaluate.WIDE_SEED and w["episodes_per_mu"] == E and w["dense"] is None
    assert np.shape(w["returns"]) == (len(cfg_mu := sweep.load_test(cfg)["test_mu"]), E)
    assert w["test_mu"] == cfg_mu
    store = runs.RunStore(runs.run_dir_for(cfg))
    assert store.wide_test_path(E, evaluate.WIDE_SEED).is_file()
    # cached: the second call does not evaluate (final_test would raise), force does
    def recomputed(*args, **kwargs):
        raise AssertionError("recomputed")

    with monkeypatch.context() as m:
        m.setattr(wide, "final_test", recomputed)
        assert wide.wide_test(cfg, episodes_per_mu=E) == w
        with pytest.raises(AssertionError, match="recomputed"):
            wide.wide_test(cfg, episodes_per_mu=E, force=True)
    lqr = wide.wide_test(cfg, "lqr", episodes_per_mu=E)
    paired = stats.paired_lqr_gaps({"concat": [w]}, lqr)
    want = np.asarray(w["returns"]) - np.asarray(lqr["returns"])
    assert list(paired.episodes) == [E] * len(cfg_mu)
    assert paired.gap.to_numpy() == pytest.approx(want.mean(1), rel=0, abs=1e-12)
    # the 4-state test and the wide one draw different states, so they cannot be paired with each other
    with pytest.raises(ValueError, match="same test episodes"):
        stats.paired_lqr_gaps({"concat": [w]}, sweep.baseline_results(cfg, names=("lqr",))["lqr"])
    for bad, match in ((dict(episodes_per_mu=0), "episodes_per_mu"), (dict(episodes_per_mu=2.5), "episodes_per_mu"),
                       (dict(seed=-1), "seed"), (dict(policy="nope"), "policy must be")):
        with pytest.raises(ValueError, match=match):
            wide.wide_test(cfg, **bad)
    store.clear()  # force=True retraining removes the wide tests with the other results
    assert not store.wide_test_path(E, evaluate.WIDE_SEED).exists()


def test_wide_episodes_is_the_notebooks_rule():
    """Notebooks 03 / 06 / 08 size their wide test with it: 2 states per μ on smoke, WIDE_EPISODES otherwise,
    a given number as it is; a bad number is refused by name."""
    assert wide.wide_episodes("smoke") == 2
    assert wide.wide_episodes("cpu") == wide.wide_episodes("paper") == evaluate.WIDE_EPISODES == 64
    assert wide.wide_episodes("smoke", 5) == wide.wide_episodes("cpu", 5) == 5
    for bad in (0, 2.5, "8"):
        with pytest.raises(ValueError, match="episodes_per_mu"):
            wide.wide_episodes("cpu", bad)


def test_ensemble_wide_test_pairs_with_its_members_and_is_cached(runs_dir, monkeypatch):
    """The ensemble of one run is that run's wide test; of two seeds it lies on the same states (pairs with LQR
    and each member), names its members and differs from both; cached under runs/ensembles/ (a second call
    computes nothing), a changed member result is a new entry; mismatched protocols, incomplete runs and an
    empty list are refused. ``paired_wide_test`` pairs the members' wide tests with LQR's, leaving untrained runs
    out."""
    cfgs = [make_config("smoke", encoder="concat", seed=s, **TINY) for s in (0, 1)]
    with pytest.raises(FileNotFoundError, match="not complete"):
        wide.ensemble_wide_test(cfgs, episodes_per_mu=2)
    sweep.run_sweep(cfgs, executor="local", progress=False)
    E = 2
    one = wide.ensemble_wide_test(cfgs[:1], episodes_per_mu=E)
    assert one["returns"] == wide.wide_test(cfgs[0], episodes_per_mu=E)["returns"]
    assert one["members"] == [runs.run_dir_for(cfgs[0]).name]
    both = wide.ensemble_wide_test(cfgs, episodes_per_mu=E)
    assert both["members"] == sorted(runs.run_dir_for(c).name for c in cfgs)
    assert both["seed"] == evaluate.WIDE_SEED and both["test_mu"] == one["test_mu"]
    members = [np.asarray(wide.wide_test(c, episodes_per_mu=E)["returns"]) for c in cfgs]
    assert all((np.asarray(both["returns"]) != m).any() for m in members)
    lqr = wide.wide_test(cfgs[0], "lqr", episodes_per_mu=E)
    assert stats.paired_lqr_gaps({"ensemble": [both]}, lqr).episodes.tolist() == [E] * len(one["test_mu"])
    # the notebooks' pairing helper: completed runs only (seed 2 is not trained), LQR tested once on their protocol
    untrained = make_config("smoke", encoder="concat", seed=2, **TINY)
    paired, tests, lqr_w = wide.paired_wide_test({"concat": cfgs + [untrained], "none yet": [untrained]},
                                                  episodes_per_mu=E)
    assert lqr_w == lqr and [t["returns"] for t in tests["concat"]] == [m.tolist() for m in members]
    assert tests["none yet"] == [] and set(paired.policy) == {"concat"} and set(paired.seeds) == {2}
    pd.testing.assert_frame_equal(paired, stats.paired_lqr_gaps({"concat": tests["concat"]}, lqr))
    with pytest.raises(ValueError, match="groups must share case"):
        wide.paired_wide_test({"a": cfgs[:1], "b": [make_config("smoke", encoder="concat", case=2, **TINY)]})
    with pytest.raises(ValueError, match="groups must hold"):
        wide.paired_wide_test({"a": []})
    assert len(list((runs_dir / "ensembles").glob("*.json"))) == 2

    def recomputed(*args, **kwargs):
        raise AssertionError("recomputed")

    with monkeypatch.context() as m:
        m.setattr(wide, "final_test", recomputed)
        assert wide.ensemble_wide_test(cfgs[::-1], episodes_per_mu=E) == both  # order does not matter
        store = runs.RunStore(runs.run_dir_for(cfgs[1]))
        store.test_path.write_text(store.test_path.read_text() + " ")  # a member's result changed
        with pytest.raises(AssertionError, match="recomputed"):
            wide.ensemble_wide_test(cfgs, episodes_per_mu=E)
    # members given by folder (e.g. outside the store): the same ensemble
    assert wide.ensemble_wide_test(cfgs, episodes_per_mu=E, run_dirs=[runs.run_dir_for(c) for c in cfgs],
                                    force=True)["returns"] == both["returns"]
    with pytest.raises(ValueError, match="run_dirs"):
        wide.ensemble_wide_test(cfgs, episodes_per_mu=E, run_dirs=[runs.run_dir_for(cfgs[0])])
    with pytest.raises(ValueError, match="share case"):
        wide.ensemble_wide_test([cfgs[0], make_config("smoke", encoder="concat", case=2, **TINY)])
    with pytest.raises(ValueError, match="cfgs"):
        wide.ensemble_wide_test([])
    with pytest.raises(ValueError, match="episodes_per_mu"):
        wide.ensemble_wide_test(cfgs, episodes_per_mu=0)

