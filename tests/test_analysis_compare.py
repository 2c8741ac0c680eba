"""Comparing finished runs with LQR (hfrl.analysis.compare): the overrides of a run, and runs grouped by variant and
paired with LQR on the final test, the wide test and with their seed ensemble."""

import shutil

import numpy as np
import pandas as pd
import pytest

from hfrl.analysis import compare, stats, wide
from hfrl.experiments import sweep
from hfrl.experiments.profiles import make_config

TINY = dict(total_env_steps=8 * 8, eval_every=8 * 8, random_fraction=0.5, final_test=True, rollout_mu=())


def test_config_delta_lists_the_overrides_of_a_run():
    assert compare.config_delta(make_config("smoke", encoder="kan", gs=3, seed=7, case=2), "smoke") == {}
    cfg = make_config("smoke", encoder="concat", seed=5, policy_delay=1, agent_kwargs={"hidden": 8}, gamma=0.98)
    assert compare.config_delta(cfg, "smoke") == {"policy_delay": 1, "agent_kwargs.hidden": 8, "gamma": 0.98}


def test_compare_runs_groups_seeds_by_variant_and_pairs_them_with_lqr(runs_dir):
    tiny = dict(TINY, test_episodes=2)
    base = sweep.expand_grid("smoke", {"seed": [0, 1]}, encoder="concat", **tiny)
    variant = make_config("smoke", encoder="concat", seed=0, policy_delay=1, **tiny)
    table = sweep.run_sweep(base + [variant], executor="local", progress=False)
    assert list(table["status"]) == ["complete"] * 3
    cmp = compare.compare_runs(profile="smoke")
    assert len(cmp) == 2
    common = {"random_fraction=0.5", "total_env_steps=64", "eval_every=64", "test_episodes=2", "rollout_mu=[]"}

    def by_variant(df):  # the overrides, in field order, as a set
        return {frozenset(r["variant"].split(", ")): r for _, r in df.iterrows()}

    rows = by_variant(cmp)
    assert set(rows) == {frozenset(common), frozenset(common | {'policy_delay=1'})}
    b, v = rows[frozenset(common)], rows[frozenset(common | {'policy_delay=1'})]
    assert b["seeds"] == "0 1" and v["seeds"] == "0"
    assert b["test_mean"] == pytest.approx(float(np.mean(table["test_mean"].iloc[:2])))
    assert v["test_mean"] == pytest.approx(float(table["test_mean"].iloc[2]))
    for r in (b, v):  # equal episodes per μ: the mean paired gap is the difference of the means
        assert r["worse"] + r["level"] + r["better"] + r["n/a"] == 9 and r["n/a"] == 0
        assert r["mean_gap"] == pytest.approx(r["test_mean"] - r["lqr_mean"], abs=1e-9)
    only = compare.compare_runs([table["run_dir"].iloc[2]], profile="smoke")
    assert len(only) == 1 and only["seeds"].iloc[0] == "0" and only["episodes"].iloc[0] == 2
    # on the wide test: the same grouping, paired on the wide tests of the runs and of LQR
    cmp_wide = compare.compare_runs(profile="smoke", wide_episodes=3)
    wide_rows = by_variant(cmp_wide)
    wb, wv = wide_rows[frozenset(common)], wide_rows[frozenset(common | {'policy_delay=1'})]
    w_runs = [wide.wide_test(c, episodes_per_mu=3) for c in base]
    w_lqr = wide.wide_test(base[0], "lqr", episodes_per_mu=3)
    assert wb["episodes"] == 3 and wb["seeds"] == "0 1"
    assert wb["test_mean"] == pytest.approx(np.mean([np.mean(t["returns"]) for t in w_runs]))
    assert wb["lqr_mean"] == pytest.approx(np.mean(w_lqr["returns"]))
    assert wb["mean_gap"] == pytest.approx(wb["test_mean"] - wb["lqr_mean"], abs=1e-9)
    assert wb["test_mean"] != b["test_mean"]  # other episodes than the final test's
    # the seeds' mean-action ensemble beside them: the direct ensemble's pairing, nothing for one seed
    ens = by_variant(compare.compare_runs(profile="smoke", wide_episodes=3, ensemble=True))
    eb, ev = ens[frozenset(common)], ens[frozenset(common | {'policy_delay=1'})]
    want = stats.paired_counts(stats.paired_lqr_gaps({"e": [wide.ensemble_wide_test(base, episodes_per_mu=3)]},
                                                     w_lqr)).iloc[0]
    assert eb["ensemble_mean_gap"] == pytest.approx(want.mean_gap, abs=1e-12)
    assert eb["ensemble_mean_gap"] != wb["mean_gap"]
    assert (eb["ensemble_worse"], eb["ensemble_level"], eb["ensemble_better"]) == (want.worse, want.level, want.better)
    assert np.isnan(ev["ensemble_mean_gap"]) and pd.isna(ev["ensemble_worse"])
    assert eb["mean_gap"] == pytest.approx(wb["mean_gap"])  # the members' own columns are unchanged
    with pytest.raises(ValueError, match="needs wide_episodes"):
        compare.compare_runs(profile="smoke", ensemble=True)
    # a run folder outside the store: its wide test is computed from, and cached in, that folder
    moved = shutil.copytree(table["run_dir"].iloc[2], runs_dir.parent / "elsewhere" / "run")
    shutil.rmtree(table["run_dir"].iloc[2])
    (moved / "wide_test_E3_s20252.json").unlink()  # copied along: computed again from the moved checkpoint
    far = compare.compare_runs([moved], profile="smoke", wide_episodes=3)
    assert far["episodes"].iloc[0] == 3 and (moved / "wide_test_E3_s20252.json").is_file()
    assert far["test_mean"].iloc[0] == pytest.approx(wv["test_mean"])
    assert wv["test_mean"] != wb["test_mean"]
    with pytest.raises(ValueError, match="run_dirs: .* not a finished run"):
        compare.compare_runs([runs_dir], profile="smoke")

