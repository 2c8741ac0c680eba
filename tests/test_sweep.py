"""Sweeps (hfrl.experiments.sweep): grid expansion, cached execution, failure isolation, submitit's local executor."""

import os

import numpy as np
import pandas as pd
import pytest

from hfrl.experiments import runs, sweep
from hfrl.experiments.profiles import make_config
from hfrl.training.config import TrainConfig

TINY = dict(total_env_steps=8 * 8, eval_every=8 * 8, random_fraction=0.5, final_test=True, rollout_mu=())


@pytest.fixture
def runs_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("HFRL_RUNS_DIR", str(tmp_path / "runs"))
    return tmp_path / "runs"


def test_expand_grid_products_and_validates():
    cfgs = sweep.expand_grid("smoke", {"encoder": ["mlp", "concat"], "gs": [1, 2, 3]}, case=2)
    assert len(cfgs) == 6
    assert {(c.encoder, c.gs) for c in cfgs} == {(e, g) for e in ("mlp", "concat") for g in (1, 2, 3)}
    assert all(c.case == 2 for c in cfgs)
    with pytest.raises(ValueError, match="unknown TrainConfig field"):
        sweep.expand_grid("smoke", {"bogus": [1]})
    with pytest.raises(ValueError, match="list of values"):
        sweep.expand_grid("smoke", {"encoder": "mlp"})


def test_policy_label_names_the_plain_part():
    assert sweep.policy_label(make_config("smoke", encoder="kan")) == "kan"
    assert sweep.policy_label(make_config("smoke", encoder="concat")) == "concat"
    assert sweep.policy_label(make_config("smoke", encoder="kan", agent_kwargs={"plain_part": "critics"})) \
        == "kan actor + plain critics"
    assert sweep.policy_label(make_config("smoke", encoder="mlp", agent_kwargs={"plain_part": "actor"})) \
        == "plain actor + mlp critics"
    # the table carries it, so results can be grouped by policy
    assert sweep.run_summary(make_config("smoke", encoder="mlp", agent_kwargs={"plain_part": "actor"}))["policy"] \
        == "plain actor + mlp critics"
    assert sweep.policy_label(make_config("smoke", encoder="concat", finetune_iters=3, finetune_horizon=4)) \
        == "concat + fine-tune"


def test_local_sweep_trains_then_reuses_cache_and_isolates_failures(runs_dir):
    good = sweep.expand_grid("smoke", {"seed": [0, 1]}, encoder="concat", **TINY)
    bad = make_config("smoke", encoder="concat", env_kwargs={"no_such_env_option": 1}, **TINY)  # fails at run time
    table = sweep.run_sweep(good + [bad], executor="local", progress=False)
    assert list(table["status"]) == ["complete", "complete", "failed"]
    assert "no_such_env_option" in table["error"].iloc[2]
    assert os.path.exists(table["log"].iloc[2])
    assert table["test_mean"].iloc[:2].notna().all()
    # second call: nothing is retrained (checkpoints untouched) and the table is the same
    ck = [os.path.getmtime(os.path.join(d, "checkpoint.pt")) for d in table["run_dir"].iloc[:2]]
    again = sweep.run_sweep(good, executor="local", progress=False)
    assert [os.path.getmtime(os.path.join(d, "checkpoint.pt")) for d in again["run_dir"]] == ck
    assert list(again["test_mean"]) == list(table["test_mean"].iloc[:2])
    # executor "auto" outside the cpu profile is the local path; unset (None) slurm entries are dropped
    auto = sweep.run_sweep(good, executor="auto", profile="smoke", slurm={"partition": None}, progress=False)
    assert list(auto["test_mean"]) == list(table["test_mean"].iloc[:2])


def test_submitit_local_executor_runs_the_same_code_path(runs_dir):
    cfgs = sweep.expand_grid("smoke", {"seed": [3]}, encoder="concat", **TINY)
    table = sweep.run_sweep(cfgs, executor="submitit-local", progress=False, slurm={"timeout_min": 5})
    assert list(table["status"]) == ["complete"], table.to_dict("records")
    # and the result is the one a local run would have produced (same config → same folder, reused)
    assert sweep.run_sweep(cfgs, executor="local", progress=False)["test_mean"].iloc[0] == table["test_mean"].iloc[0]


def test_a_requeued_slurm_job_releases_its_run_locks_before_it_is_killed(runs_dir):
    from hfrl.analysis.finetune import base_config
    from hfrl.experiments import runs

    cfg = make_config("smoke", encoder="concat", finetune_iters=2, finetune_horizon=2, finetune_batch=2, **TINY)
    ft, base = runs.RunStore(runs.run_dir_for(cfg)), runs.RunStore(runs.run_dir_for(base_config(cfg)))
    ft.lock(), base.lock()  # as while this job trains the fine-tune's base run
    other = runs.RunStore(runs.run_dir_for(cfg.replace(seed=cfg.seed + 1)))
    other.lock()  # a run of another job of this process: not this job's to release
    again = sweep._CheckpointableRun().checkpoint(cfg.to_dict())
    assert ft.lock_holder() is None and base.lock_holder() is None and other.lock_holder() is not None
    assert again.args == (cfg.to_dict(), False)  # submitit requeues the same call


def test_bad_arguments():
    cfgs = sweep.expand_grid("smoke", {"seed": [0]})
    with pytest.raises(ValueError, match="executor"):
        sweep.run_sweep(cfgs, executor="kubernetes")
    with pytest.raises(ValueError, match="workers"):
        sweep.run_sweep(cfgs, executor="process", workers=0)
    with pytest.raises(ValueError, match="configs is empty"):
        sweep.run_sweep([])


def test_mean_ci_matches_t_distribution():
    m, h = sweep.mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert m == 3.0 and abs(h - 2.776 * (2.5 ** 0.5) / 5 ** 0.5) < 1e-9
    assert sweep.mean_ci([2.0]) == (2.0, 0.0)


def test_summary_table_against_a_hand_worked_two_seed_table():
    """Two complete seeds of one group (a failed run left out) and one baseline: seeds, summed time, means
    and population σ over seeds, the test range over seeds and μ, the test σ as the seeds' mean σ over μ;
    the baseline row has test columns only and a blank ``seeds`` (it is not a run)."""
    import pandas as pd

    from hfrl.plots import table_markdown

    table = pd.DataFrame([
        dict(encoder="mlp", critic="tqc", gs=1, status="complete", train_wall_s=10.0, final_train=-1.0,
             final_eval=-0.5, test_mu_a=-0.2, test_mu_b=-0.6),
        dict(encoder="mlp", critic="tqc", gs=1, status="complete", train_wall_s=30.0, final_train=-3.0,
             final_eval=-0.7, test_mu_a=-0.4, test_mu_b=-0.4),
        dict(encoder="mlp", critic="tqc", gs=1, status="failed", train_wall_s=5.0, final_train=-9.0,
             final_eval=-9.0, test_mu_a=-9.0, test_mu_b=-9.0)])
    out = sweep.summary_table(table, baselines={"lqr": {"per_mu_mean": [-0.1, -0.3]}})
    r, b = out.iloc[0], out.iloc[1]
    assert (r.policy, r.encoder, r.gs, r.seeds, r.time_s) == ("mlp-tqc", "mlp", 1, 2, 40.0)
    assert (r.final_train, r.final_train_sd) == pytest.approx((-2.0, 1.0))
    assert (r.final_eval, r.final_eval_sd) == pytest.approx((-0.6, 0.1))
    assert (r.test_min, r.test_max, r.test_mean) == pytest.approx((-0.6, -0.2, -0.4))
    assert r.test_sd == pytest.approx((0.2 + 0.0) / 2)  # σ over μ: seed 0 ±0.2, seed 1 0
    assert b.policy == "lqr" and np.isnan(b.seeds) and np.isnan(b.final_train)
    assert (b.test_min, b.test_max, b.test_mean, b.test_sd) == pytest.approx((-0.3, -0.1, -0.2, 0.1))
    lqr_line = table_markdown(out).split("\n")[-1].split(" | ")
    assert lqr_line[list(out.columns).index("seeds")] == ""
    # each seed's test mean, in seed order whatever the table's row order
    table["seed"], table.loc[0, "test_mu_a"] = [1, 0, 2], -0.1  # seed 1: (-0.1 - 0.6) / 2
    assert sweep.summary_table(table).test_mean_per_seed.iloc[0] == "-0.4000 / -0.3500"


def test_mean_ci_beyond_the_table_uses_t_not_z():
    v = [0.0, 1.0] * 6  # n = 12, df = 11: t = 2.201 (tables), not 1.96
    m, h = sweep.mean_ci(v)
    sd = float(__import__("numpy").std(v, ddof=1))
    assert abs(h / (sd / 12 ** 0.5) - 2.201) < 5e-3


def test_phase_breakdown_totals_are_the_final_test_returns(runs_dir):
    """The phase split runs the final test's protocol (same μ, episodes, seed, env settings): its totals are
    exactly the per-μ test means the run wrote, for the trained policy and for LQR's cached baseline."""
    cfg = make_config("smoke", encoder="concat", **TINY)
    sweep.run_sweep([cfg], executor="local", progress=False)
    ph = sweep.phase_breakdown(cfg, windows=((0, 4), (4, cfg.episode_steps)))
    assert ph["windows"] == [[0, 4], [4, cfg.episode_steps]]
    assert ph["total"] == pytest.approx(sweep.load_test(cfg)["per_mu_mean"], rel=0, abs=1e-12)
    lqr = sweep.phase_breakdown(cfg, policy="lqr", windows=((0, cfg.episode_steps),))
    assert lqr["returns"][0] == pytest.approx(sweep.baseline_results(cfg, names=("lqr",))["lqr"]["per_mu_mean"],
                                              rel=0, abs=1e-12)
    with pytest.raises(ValueError, match="policy must be"):
        sweep.phase_breakdown(cfg, policy="nope")
    # the hand-over runs the same protocol: k = 0 is LQR's test, k = episode_steps the run's own
    T = cfg.episode_steps
    ho = sweep.handover_breakdown(cfg, switch_steps=(0, 3, T))
    assert np.mean(ho["returns"][0], 1) == pytest.approx(lqr["returns"][0], rel=0, abs=1e-12)
    assert np.mean(ho["returns"][2], 1) == pytest.approx(ph["total"], rel=0, abs=1e-12)
    # the action-value table passes its settle/horizon on to every check
    av = sweep.action_value_table({"concat": cfg}, mus=(0.0,), settle_steps=2, horizon=3)
    chk = sweep.action_value_check(cfg, 0.0, settle_steps=2, horizon=3)
    assert list(av.eps) == chk["eps"] and list(av.true_dQ) == chk["true_dq"] and list(av.critic_dQ) == chk["critic_dq"]
    assert av.state_rms.iloc[0] != sweep.action_value_check(cfg, 0.0, settle_steps=4, horizon=3)["state_rms"]
    # the fixed-point table: each policy's own fixed point, against LQR's (which is 0 apart from itself)
    from hfrl.experiments.evaluation import fixed_point
    from hfrl.physics.baselines import LQR
    fpt = sweep.fixed_point_table({"concat": cfg}, mus=(0.0, 0.1), baselines={"lqr": LQR().policy_for},
                                  settle_steps=6, average_steps=3)
    assert list(fpt.policy) == ["concat", "lqr"] * 2 and list(fpt.mu) == [0.0, 0.0, 0.1, 0.1]
    own = fixed_point(sweep._policy_for(cfg, "trained"), mu=0.1, settle_steps=6, average_steps=3,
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
    wide, wide_lqr = sweep.wide_test(cfg, episodes_per_mu=E), sweep.wide_test(cfg, "lqr", episodes_per_mu=E)
    ph = sweep.phase_breakdown(cfg, windows=((0, 4), (4, T)), states="wide", episodes_per_mu=E)
    assert ph["total"] == pytest.approx(wide["per_mu_mean"], rel=0, abs=1e-12)
    assert np.add(*ph["returns"]) == pytest.approx(wide["per_mu_mean"], rel=0, abs=1e-9)
    assert ph["total"] != pytest.approx(sweep.load_test(cfg)["per_mu_mean"], rel=0, abs=1e-9)
    ho = sweep.handover_breakdown(cfg, switch_steps=(0, T), states="wide", episodes_per_mu=E)
    assert np.asarray(ho["returns"][0]) == pytest.approx(np.asarray(wide_lqr["returns"]), rel=0, abs=1e-12)
    assert np.asarray(ho["returns"][1]) == pytest.approx(np.asarray(wide["returns"]), rel=0, abs=1e-12)
    with pytest.raises(ValueError, match="states must be"):
        sweep.phase_breakdown(cfg, states="train")
    with pytest.raises(ValueError, match="episodes_per_mu applies to states='wide'"):
        sweep.handover_breakdown(cfg, switch_steps=(0, T), episodes_per_mu=E)
    with pytest.raises(ValueError, match="episodes_per_mu"):
        sweep.phase_breakdown(cfg, states="wide", episodes_per_mu=0)


def test_wide_test_is_the_final_test_protocol_on_more_states_and_is_cached(runs_dir, monkeypatch):
    """``wide_test`` with the run's own episodes and seed reproduces its test.json and LQR's cached test
    exactly (the same protocol); by default it draws WIDE_EPISODES other states per μ; it is cached in the run
    folder (a second call computes nothing), cleared with the run, and pairs with LQR's wide test."""
    from hfrl.experiments import evaluation as evaluate, runs

    cfg = make_config("smoke", encoder="concat", **TINY)
    with pytest.raises(FileNotFoundError, match="not complete"):
        sweep.wide_test(cfg)
    sweep.run_sweep([cfg], executor="local", progress=False)
    own = sweep.wide_test(cfg, episodes_per_mu=cfg.test_episodes, seed=evaluate.TEST_SEED)
    assert own["returns"] == sweep.load_test(cfg)["returns"]
    lqr_own = sweep.wide_test(cfg, "lqr", episodes_per_mu=cfg.test_episodes, seed=evaluate.TEST_SEED)
    assert lqr_own["returns"] == sweep.baseline_results(cfg, names=("lqr",))["lqr"]["returns"]
    E = 3
    wide = sweep.wide_test(cfg, episodes_per_mu=E)
    assert wide["seed"] == evaluate.WIDE_SEED and wide["episodes_per_mu"] == E and wide["dense"] is None
    assert np.shape(wide["returns"]) == (len(cfg_mu := sweep.load_test(cfg)["test_mu"]), E)
    assert wide["test_mu"] == cfg_mu
    store = runs.RunStore(runs.run_dir_for(cfg))
    assert store.wide_test_path(E, evaluate.WIDE_SEED).is_file()
    # cached: the second call does not evaluate (final_test would raise), force does
    def recomputed(*args, **kwargs):
        raise AssertionError("recomputed")

    with monkeypatch.context() as m:
        m.setattr(evaluate, "final_test", recomputed)
        assert sweep.wide_test(cfg, episodes_per_mu=E) == wide
        with pytest.raises(AssertionError, match="recomputed"):
            sweep.wide_test(cfg, episodes_per_mu=E, force=True)
    lqr = sweep.wide_test(cfg, "lqr", episodes_per_mu=E)
    paired = sweep.paired_lqr_gaps({"concat": [wide]}, lqr)
    want = np.asarray(wide["returns"]) - np.asarray(lqr["returns"])
    assert list(paired.episodes) == [E] * len(cfg_mu)
    assert paired.gap.to_numpy() == pytest.approx(want.mean(1), rel=0, abs=1e-12)
    # the 4-state test and the wide one draw different states, so they cannot be paired with each other
    with pytest.raises(ValueError, match="same test episodes"):
        sweep.paired_lqr_gaps({"concat": [wide]}, sweep.baseline_results(cfg, names=("lqr",))["lqr"])
    for bad, match in ((dict(episodes_per_mu=0), "episodes_per_mu"), (dict(episodes_per_mu=2.5), "episodes_per_mu"),
                       (dict(seed=-1), "seed"), (dict(policy="nope"), "policy must be")):
        with pytest.raises(ValueError, match=match):
            sweep.wide_test(cfg, **bad)
    store.clear()  # force=True retraining removes the wide tests with the other results
    assert not store.wide_test_path(E, evaluate.WIDE_SEED).exists()


def test_wide_episodes_is_the_notebooks_rule():
    """Notebooks 03 / 06 / 08 size their wide test with it: 2 states per μ on smoke, WIDE_EPISODES otherwise,
    a given number as it is; a bad number is refused by name."""
    from hfrl.experiments import evaluation as evaluate

    assert sweep.wide_episodes("smoke") == 2
    assert sweep.wide_episodes("cpu") == sweep.wide_episodes("paper") == evaluate.WIDE_EPISODES == 64
    assert sweep.wide_episodes("smoke", 5) == sweep.wide_episodes("cpu", 5) == 5
    for bad in (0, 2.5, "8"):
        with pytest.raises(ValueError, match="episodes_per_mu"):
            sweep.wide_episodes("cpu", bad)


def test_notebook_variant_parses_overrides_and_names_their_figures():
    """Notebook 03's ``overrides``: none → the profile's names; a dict or its JSON text (papermill -p) → the same
    fields and a suffix that tells variants apart; the notebook's own fields and non-dicts are refused by name;
    the fields reach the run configs (an unknown one is refused there)."""
    assert sweep.notebook_variant(None) == sweep.notebook_variant("") == sweep.notebook_variant({}) == ({}, "")
    d, sfx = sweep.notebook_variant({"model_actor_steps": 5})
    assert d == {"model_actor_steps": 5} and sfx == "_model_actor_steps5"
    assert sweep.notebook_variant('{"model_actor_steps": 5}') == (d, sfx)
    # sorted, so the order the fields were given in does not matter; nested values keep their content
    a = sweep.notebook_variant({"explore_noise": 0.3, "agent_kwargs": {"actor_skip": True}})
    b = sweep.notebook_variant('{"agent_kwargs": {"actor_skip": true}, "explore_noise": 0.3}')
    assert a == b and a[1] == "_agent_kwargsactor_skiptrue_explore_noise0.3"
    assert sweep.notebook_variant({"explore_noise": 0.5})[1] != sweep.notebook_variant({"explore_noise": 0.3})[1]
    with pytest.raises(ValueError, match=r"overrides may not set \['seed'\]"):
        sweep.notebook_variant({"seed": 3, "tau": 0.01}, reserved=("encoder", "seed"))
    for bad in ("not json", "[1, 2]", 5, {1: 2}):
        with pytest.raises(ValueError, match="overrides must be"):
            sweep.notebook_variant(bad)
    cfg = sweep.expand_grid("smoke", {"seed": [0]}, **d)[0]
    assert cfg.model_actor_steps == 5 and cfg != sweep.expand_grid("smoke", {"seed": [0]})[0]
    with pytest.raises(ValueError, match="unknown"):
        sweep.expand_grid("smoke", {"seed": [0]}, **sweep.notebook_variant({"no_such_field": 1})[0])


def test_notebook_list_takes_papermill_text_and_refuses_what_is_not_a_list():
    """A list parameter given through ``papermill -p`` reaches the notebook as papermill's CLI parses it (text, or
    a number); each form becomes the intended list, never a list of characters; bad values are refused by name."""
    from papermill.cli import _resolve_type  # what `papermill -p NAME VALUE` hands the parameters cell

    cases = {"[0, 1]": [0, 1], "0,1": [0, 1], " 0, 1 ": [0, 1], "2": [2], "mlp": ["mlp"], "mlp,kan": ["mlp", "kan"],
             '["mlp", "kan"]': ["mlp", "kan"], "0.1125,-0.25": [0.1125, -0.25], "[0.1125, -0.25]": [0.1125, -0.25]}
    for text, want in cases.items():
        got = sweep.notebook_list(_resolve_type(text), "seeds")
        assert got == want and all(type(g) is type(w) for g, w in zip(got, want)), (text, got)
    assert sweep.notebook_list(None, "seeds", [0, 1, 2, 3]) == [0, 1, 2, 3]
    assert sweep.notebook_list(("none", "actor"), "parts") == ["none", "actor"]
    for bad in ("", "[]", "a,,b", "[[0, 1]]", '{"a": 1}', True, {"a": 1}, None):
        with pytest.raises(ValueError, match="^seeds must be"):
            sweep.notebook_list(bad, "seeds")


def test_ensemble_wide_test_pairs_with_its_members_and_is_cached(runs_dir, monkeypatch):
    """The ensemble of one run is that run's wide test; of two seeds it lies on the same states (pairs with LQR
    and each member), names its members and differs from both; cached under runs/ensembles/ (a second call
    computes nothing), a changed member result is a new entry; mismatched protocols, incomplete runs and an
    empty list are refused. ``paired_wide_test`` pairs the members' wide tests with LQR's, leaving untrained runs
    out."""
    from hfrl.experiments import evaluation as evaluate, runs

    cfgs = [make_config("smoke", encoder="concat", seed=s, **TINY) for s in (0, 1)]
    with pytest.raises(FileNotFoundError, match="not complete"):
        sweep.ensemble_wide_test(cfgs, episodes_per_mu=2)
    sweep.run_sweep(cfgs, executor="local", progress=False)
    E = 2
    one = sweep.ensemble_wide_test(cfgs[:1], episodes_per_mu=E)
    assert one["returns"] == sweep.wide_test(cfgs[0], episodes_per_mu=E)["returns"]
    assert one["members"] == [runs.run_dir_for(cfgs[0]).name]
    both = sweep.ensemble_wide_test(cfgs, episodes_per_mu=E)
    assert both["members"] == sorted(runs.run_dir_for(c).name for c in cfgs)
    assert both["seed"] == evaluate.WIDE_SEED and both["test_mu"] == one["test_mu"]
    members = [np.asarray(sweep.wide_test(c, episodes_per_mu=E)["returns"]) for c in cfgs]
    assert all((np.asarray(both["returns"]) != m).any() for m in members)
    lqr = sweep.wide_test(cfgs[0], "lqr", episodes_per_mu=E)
    assert sweep.paired_lqr_gaps({"ensemble": [both]}, lqr).episodes.tolist() == [E] * len(one["test_mu"])
    # the notebooks' pairing helper: completed runs only (seed 2 is not trained), LQR tested once on their protocol
    untrained = make_config("smoke", encoder="concat", seed=2, **TINY)
    paired, tests, lqr_w = sweep.paired_wide_test({"concat": cfgs + [untrained], "none yet": [untrained]},
                                                  episodes_per_mu=E)
    assert lqr_w == lqr and [t["returns"] for t in tests["concat"]] == [m.tolist() for m in members]
    assert tests["none yet"] == [] and set(paired.policy) == {"concat"} and set(paired.seeds) == {2}
    pd.testing.assert_frame_equal(paired, sweep.paired_lqr_gaps({"concat": tests["concat"]}, lqr))
    with pytest.raises(ValueError, match="groups must share case"):
        sweep.paired_wide_test({"a": cfgs[:1], "b": [make_config("smoke", encoder="concat", case=2, **TINY)]})
    with pytest.raises(ValueError, match="groups must hold"):
        sweep.paired_wide_test({"a": []})
    assert len(list((runs_dir / "ensembles").glob("*.json"))) == 2

    def recomputed(*args, **kwargs):
        raise AssertionError("recomputed")

    with monkeypatch.context() as m:
        m.setattr(evaluate, "final_test", recomputed)
        assert sweep.ensemble_wide_test(cfgs[::-1], episodes_per_mu=E) == both  # order does not matter
        store = runs.RunStore(runs.run_dir_for(cfgs[1]))
        store.test_path.write_text(store.test_path.read_text() + " ")  # a member's result changed
        with pytest.raises(AssertionError, match="recomputed"):
            sweep.ensemble_wide_test(cfgs, episodes_per_mu=E)
    # members given by folder (e.g. outside the store): the same ensemble
    assert sweep.ensemble_wide_test(cfgs, episodes_per_mu=E, run_dirs=[runs.run_dir_for(c) for c in cfgs],
                                    force=True)["returns"] == both["returns"]
    with pytest.raises(ValueError, match="run_dirs"):
        sweep.ensemble_wide_test(cfgs, episodes_per_mu=E, run_dirs=[runs.run_dir_for(cfgs[0])])
    with pytest.raises(ValueError, match="share case"):
        sweep.ensemble_wide_test([cfgs[0], make_config("smoke", encoder="concat", case=2, **TINY)])
    with pytest.raises(ValueError, match="cfgs"):
        sweep.ensemble_wide_test([])
    with pytest.raises(ValueError, match="episodes_per_mu"):
        sweep.ensemble_wide_test(cfgs, episodes_per_mu=0)


def test_planned_test_is_cached_on_the_final_test_states_and_headroom_table_by_hand(runs_dir, monkeypatch):
    """``planned_test`` runs the planner on the run's final-test protocol (its start replays LQR's cached
    test exactly, up to the float64 model), caches under runs/baselines/ (a second call plans nothing), and
    ``headroom_table`` gives gains above LQR and shares of the planner's gain, checked by hand."""
    from hfrl.experiments import evaluation as evaluate

    cfg = make_config("smoke", encoder="concat", **TINY)
    res = sweep.planned_test(cfg, plan_steps=3, iters=2)
    lqr = sweep.baseline_results(cfg, names=("lqr",))["lqr"]
    assert res["mu"] == lqr["test_mu"] and np.shape(res["returns"]) == np.shape(lqr["returns"])
    np.testing.assert_allclose(res["start_returns"], lqr["returns"], rtol=1e-5, atol=0)
    assert res["mean"] > res["start_mean"]
    assert len(list((runs_dir / "baselines").glob("planned_lqr_case1_*_P3_I2_lr0.02.json"))) == 1

    def replanned(*args, **kwargs):
        raise AssertionError("replanned")

    monkeypatch.setattr(evaluate, "planned_returns", replanned)
    assert sweep.planned_test(cfg, plan_steps=3, iters=2) == res
    with pytest.raises(AssertionError, match="replanned"):
        sweep.planned_test(cfg, plan_steps=3, iters=3)  # other planner settings: another file
    with pytest.raises(FileNotFoundError, match="not complete"):
        sweep.planned_test(cfg, init="trained")
    with pytest.raises(ValueError, match="init must be"):
        sweep.planned_test(cfg, init="optimal")
    # by hand: LQR −1 / −2 at μ = 0 / 0.1, the planner −0.5 / −1.5, a policy (two seeds) −0.75 / −2.25
    base = {"test_mu": [0.0, 0.1], "returns": [[-1.0, -1.0], [-2.0, -2.0]]}
    plan = {"mu": [0.0, 0.1], "returns": [[-0.5, -0.5], [-1.5, -1.5]]}
    pol = [{"returns": [[-0.7, -0.7], [-2.2, -2.2]]}, {"returns": [[-0.8, -0.8], [-2.3, -2.3]]}]
    tab = sweep.headroom_table(plan, {"mlp": pol}, base)
    assert list(tab.mu) == [0.0, 0.1, "mean"]
    np.testing.assert_allclose(tab.planned_gain, [0.5, 0.5, 0.5])
    np.testing.assert_allclose(tab.gain_mlp, [0.25, -0.25, 0.0])
    np.testing.assert_allclose(tab.share_mlp, [0.5, -0.5, 0.0])
    with pytest.raises(ValueError, match="same test"):
        sweep.headroom_table({**plan, "mu": [0.0, 0.2]}, {"mlp": pol}, base)
    with pytest.raises(ValueError, match="same test"):  # other states: another seed or episode count
        sweep.headroom_table({**plan, "seed": 1}, {"mlp": pol}, {**base, "seed": 2})
    with pytest.raises(ValueError, match="every test of 'mlp'"):
        sweep.headroom_table(plan, {"mlp": [{"returns": [[-0.7], [-2.2]]}]}, base)


def _lqr_test(returns, mu=(0.0, 0.1), seed=5):
    return {"test_mu": list(mu), "episodes_per_mu": len(returns[0]), "seed": seed, "returns": returns,
            "per_mu_mean": [float(np.mean(r)) for r in returns]}


def test_paired_lqr_gaps_hand_worked():
    lqr = _lqr_test([[-1.0, -2.0, -3.0], [-1.0, -1.0, -1.0]])
    s0 = _lqr_test([[-0.9, -1.9, -2.9], [-1.5, -1.2, -1.1]])
    s1 = _lqr_test([[-0.9, -1.9, -2.9], [-1.5, -1.0, -1.1]])
    df = sweep.paired_lqr_gaps({"mlp": [s0, s1]}, lqr)
    r0, r1 = df.iloc[0], df.iloc[1]
    # μ = 0: every episode 0.1 above LQR although the episodes' returns spread over 2 → resolved, "better"
    assert r0["gap"] == pytest.approx(0.1) and r0["se"] == pytest.approx(0.0, abs=1e-12) and r0["vs_lqr"] == "better"
    # μ = 0.1: seed means −1.5, −1.1, −1.1 → d = −0.5, −0.1, −0.1: gap −0.2333, se = sd/√3 = 0.1333 → within 2 SE
    assert r1["gap"] == pytest.approx(-0.7 / 3) and r1["se"] == pytest.approx(np.sqrt(0.16 / 9))
    assert r1["vs_lqr"] == "level" and (r1["seeds"], r1["episodes"]) == (2, 3)
    assert sweep.paired_lqr_gaps({"mlp": [s0, s1]}, lqr, z=1.0).iloc[1]["vs_lqr"] == "worse"
    one = sweep.paired_lqr_gaps({"x": [_lqr_test([[-1.0], [-2.0]])]}, _lqr_test([[-1.5], [-1.0]]))
    assert list(one["vs_lqr"]) == ["n/a", "n/a"] and list(one["gap"]) == [0.5, -1.0]
    with pytest.raises(ValueError, match="seed"):
        sweep.paired_lqr_gaps({"mlp": [_lqr_test(s0["returns"], seed=6)]}, lqr)
    with pytest.raises(ValueError, match="z"):
        sweep.paired_lqr_gaps({"mlp": [s0]}, lqr, z=0)
    # one row per policy in the given order (absent names skipped), one "gap ± se (class)" column per μ
    both = sweep.paired_lqr_gaps({"mlp": [s0, s1], "kan": [s0]}, lqr)
    wide = sweep.paired_wide(both, ["kan", "fourier", "mlp"])
    assert list(wide["policy"]) == ["kan", "mlp"] and len(wide.columns) == 3
    assert wide.iloc[1, 1] == "+0.1000 ± 0.0000 (better)" and wide.iloc[1, 2].endswith("(level)")
    # counts per policy: mlp better at μ = 0, level at 0.1; kan (s0 alone) μ = 0.1: d = −0.5, −0.2, −0.1
    # → gap −0.2667, se 0.1202: beyond 2 SE, worse; mean gaps (0.1 − 0.2333) / 2 and (0.1 − 0.2667) / 2
    counts = sweep.paired_counts(both)
    assert list(counts.policy) == ["mlp", "kan"]
    assert counts[["worse", "level", "better"]].values.tolist() == [[0, 1, 1], [1, 0, 1]]
    assert sweep.paired_counts(one)[["worse", "level", "better", "n/a"]].values.tolist() == [[0, 0, 0, 2]]
    assert sweep.paired_counts(sweep.paired_lqr_gaps({"mlp": [None]}, lqr)).empty  # no completed run: no rows
    assert list(counts.mean_gap) == pytest.approx([(0.1 - 0.7 / 3) / 2, (0.1 - 0.8 / 3) / 2])


def test_verdict_counts_per_mu_and_paired_classes():
    import pandas as pd

    lqr = _lqr_test([[-1.0, -2.0, -3.0], [-1.0, -1.0, -1.0]])
    runs_ = {"mlp": [_lqr_test([[-0.9, -1.9, -2.9], [-1.5, -1.1, -1.1]])],
             "concat": [_lqr_test([[-1.1, -2.1, -3.1], [-1.0, -0.9, -0.8]])]}
    table = pd.DataFrame([{"encoder": n, "status": "complete", "test_mu_+0.0000": float(np.mean(t[0]["returns"][0])),
                           "test_mu_+0.1000": float(np.mean(t[0]["returns"][1]))} for n, t in runs_.items()])
    text = sweep.verdict(table, {"lqr": lqr}, paired=sweep.paired_lqr_gaps(runs_, lqr))
    mlp, concat = [line for line in text.splitlines() if line.startswith("- mlp")][0], text.splitlines()[1]
    assert "at 1/2 test μ" in mlp and "on the same 3 episodes per μ, worse than LQR beyond 2 SE at 0, level at 1, " \
        "better at 1" in mlp
    assert "at 1/2 test μ" in concat and "worse than LQR beyond 2 SE at 1, level at 1, better at 0" in concat
    assert text.splitlines()[-1].endswith("(no hypernetwork, -1.5000): none.")  # mlp's mean is −1.5667
    assert "mlp: mean test return -1.5667 vs LQR -1.5000" in mlp and "(mean gap -0.0667)" in mlp


def test_phase_and_handover_tables_hand_worked():
    wins = [[0, 25], [25, 250]]
    ref = {"mu": [0.0, 0.1], "windows": wins, "returns": [[-1.0, -2.0], [-0.1, -0.2]]}
    pol = {"mu": [0.0, 0.1], "windows": wins, "returns": [[-0.9, -2.3], [-0.3, -0.2]]}
    tab = sweep.phase_table({"mlp": pol, "lqr": ref})
    assert list(tab.policy) == ["mlp", "mlp", "lqr", "lqr"] and list(tab.phase) == ["0-25", "25-250"] * 2
    r = tab.iloc[0]  # mlp, steps 0–25: differences (+0.1, −0.3)
    assert r.return_mean_over_mu == pytest.approx(-1.6)
    assert (r.minus_lqr_mean, r.minus_lqr_worst_mu, r.minus_lqr_best_mu) == pytest.approx((-0.1, -0.3, 0.1))
    assert (tab[tab.policy == "lqr"][["minus_lqr_mean", "minus_lqr_worst_mu"]].to_numpy() == 0).all()
    with pytest.raises(ValueError, match="same windows"):
        sweep.phase_table({"lqr": ref, "mlp": dict(pol, windows=[[0, 50], [50, 250]])})
    with pytest.raises(ValueError, match="no reference entry 'lqr'"):
        sweep.phase_table({"mlp": pol})
    # hand-over: 2 μ × 2 episodes, k = 0 (LQR alone), 3, 10; per-μ means (−1.1, −2), (−1, −2.1), (−1, −2.2)
    h = {"switch_steps": [0, 3, 10], "mu": [0.0, 0.1],
         "returns": [[[-1.0, -1.2], [-2.0, -2.0]], [[-0.9, -1.1], [-2.2, -2.0]], [[-1.0, -1.0], [-2.0, -2.4]]]}
    ho = sweep.handover_table({"mlp": h})
    assert list(ho.k) == [3, 10]
    assert list(ho.return_mean) == pytest.approx([-1.55, -1.6])
    assert list(ho.minus_lqr_mean) == pytest.approx([0.0, -0.05], abs=1e-12)
    assert list(ho.minus_lqr_worst_mu) == pytest.approx([-0.1, -0.2]) and list(ho.minus_lqr_best_mu) == pytest.approx([0.1, 0.1])
    with pytest.raises(ValueError, match="switch step 0"):
        sweep.handover_table({"mlp": dict(h, switch_steps=[1, 3, 10])})


def test_config_delta_lists_the_overrides_of_a_run():
    assert sweep.config_delta(make_config("smoke", encoder="kan", gs=3, seed=7, case=2), "smoke") == {}
    cfg = make_config("smoke", encoder="concat", seed=5, actor_q="target", agent_kwargs={"hidden": 8}, gamma=0.98)
    assert sweep.config_delta(cfg, "smoke") == {"actor_q": "target", "agent_kwargs.hidden": 8, "gamma": 0.98}


def test_compare_runs_groups_seeds_by_variant_and_pairs_them_with_lqr(runs_dir):
    tiny = dict(TINY, test_episodes=2)
    base = sweep.expand_grid("smoke", {"seed": [0, 1]}, encoder="concat", **tiny)
    variant = make_config("smoke", encoder="concat", seed=0, actor_q="target", **tiny)
    table = sweep.run_sweep(base + [variant], executor="local", progress=False)
    assert list(table["status"]) == ["complete"] * 3
    cmp = sweep.compare_runs(profile="smoke")
    assert len(cmp) == 2
    common = {"random_fraction=0.5", "total_env_steps=64", "eval_every=64", "test_episodes=2", "rollout_mu=[]"}

    def by_variant(df):  # the overrides, in field order, as a set
        return {frozenset(r["variant"].split(", ")): r for _, r in df.iterrows()}

    rows = by_variant(cmp)
    assert set(rows) == {frozenset(common), frozenset(common | {'actor_q="target"'})}
    b, v = rows[frozenset(common)], rows[frozenset(common | {'actor_q="target"'})]
    assert b["seeds"] == "0 1" and v["seeds"] == "0"
    assert b["test_mean"] == pytest.approx(float(np.mean(table["test_mean"].iloc[:2])))
    assert v["test_mean"] == pytest.approx(float(table["test_mean"].iloc[2]))
    for r in (b, v):  # equal episodes per μ: the mean paired gap is the difference of the means
        assert r["worse"] + r["level"] + r["better"] + r["n/a"] == 9 and r["n/a"] == 0
        assert r["mean_gap"] == pytest.approx(r["test_mean"] - r["lqr_mean"], abs=1e-9)
    only = sweep.compare_runs([table["run_dir"].iloc[2]], profile="smoke")
    assert len(only) == 1 and only["seeds"].iloc[0] == "0" and only["episodes"].iloc[0] == 2
    # on the wide test: the same grouping, paired on the wide tests of the runs and of LQR
    wide = sweep.compare_runs(profile="smoke", wide_episodes=3)
    wide_rows = by_variant(wide)
    wb, wv = wide_rows[frozenset(common)], wide_rows[frozenset(common | {'actor_q="target"'})]
    w_runs = [sweep.wide_test(c, episodes_per_mu=3) for c in base]
    w_lqr = sweep.wide_test(base[0], "lqr", episodes_per_mu=3)
    assert wb["episodes"] == 3 and wb["seeds"] == "0 1"
    assert wb["test_mean"] == pytest.approx(np.mean([np.mean(t["returns"]) for t in w_runs]))
    assert wb["lqr_mean"] == pytest.approx(np.mean(w_lqr["returns"]))
    assert wb["mean_gap"] == pytest.approx(wb["test_mean"] - wb["lqr_mean"], abs=1e-9)
    assert wb["test_mean"] != b["test_mean"]  # other episodes than the final test's
    # the seeds' mean-action ensemble beside them: the direct ensemble's pairing, nothing for one seed
    ens = by_variant(sweep.compare_runs(profile="smoke", wide_episodes=3, ensemble=True))
    eb, ev = ens[frozenset(common)], ens[frozenset(common | {'actor_q="target"'})]
    want = sweep.paired_counts(sweep.paired_lqr_gaps({"e": [sweep.ensemble_wide_test(base, episodes_per_mu=3)]},
                                                     w_lqr)).iloc[0]
    assert eb["ensemble_mean_gap"] == pytest.approx(want.mean_gap, abs=1e-12) and eb["ensemble_mean_gap"] != wb["mean_gap"]
    assert (eb["ensemble_worse"], eb["ensemble_level"], eb["ensemble_better"]) == (want.worse, want.level, want.better)
    assert np.isnan(ev["ensemble_mean_gap"]) and pd.isna(ev["ensemble_worse"])
    assert eb["mean_gap"] == pytest.approx(wb["mean_gap"])  # the members' own columns are unchanged
    with pytest.raises(ValueError, match="needs wide_episodes"):
        sweep.compare_runs(profile="smoke", ensemble=True)
    # a run folder outside the store: its wide test is computed from, and cached in, that folder
    import shutil
    moved = shutil.copytree(table["run_dir"].iloc[2], runs_dir.parent / "elsewhere" / "run")
    shutil.rmtree(table["run_dir"].iloc[2])
    (moved / "wide_test_E3_s20252.json").unlink()  # copied along: computed again from the moved checkpoint
    far = sweep.compare_runs([moved], profile="smoke", wide_episodes=3)
    assert far["episodes"].iloc[0] == 3 and (moved / "wide_test_E3_s20252.json").is_file()
    assert far["test_mean"].iloc[0] == pytest.approx(wv["test_mean"])
    assert wv["test_mean"] != wb["test_mean"]
    with pytest.raises(ValueError, match="run_dirs: .* not a finished run"):
        sweep.compare_runs([runs_dir], profile="smoke")


def test_side_by_side_processes_train_on_one_core_each_in_the_same_run_folders():
    from hfrl.experiments.sweep import _execution_dicts, config_delta

    cfgs = [make_config("cpu", encoder="mlp", seed=s) for s in (0, 1)]
    assert all(c.overlap_updates for c in cfgs)  # the cpu profile's run alone uses the second core
    two = _execution_dicts(cfgs, "process", 2)
    assert [d["overlap_updates"] for d in two] == [False, False]
    assert [runs.run_dir_for(TrainConfig.from_dict(d)) for d in two] == [runs.run_dir_for(c) for c in cfgs]
    assert [d["overlap_updates"] for d in _execution_dicts(cfgs, "process", 1)] == [True, True]
    assert [d["overlap_updates"] for d in _execution_dicts(cfgs, "local", 2)] == [True, True]
    assert [d["overlap_updates"] for d in _execution_dicts(cfgs[:1], "process", 2)] == [True]  # alone after all
    assert config_delta(TrainConfig.from_dict(two[0]), "cpu") == {}  # not an override: the same run
    assert sweep.notebook_variant({"overlap_updates": False}) == ({"overlap_updates": False}, "")  # the same figures
