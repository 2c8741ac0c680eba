"""Statistics over seeds and test episodes (hfrl.analysis.stats): t intervals, the paper-style summary table, paired
gaps to LQR and their classes, the verdict text — all against hand-worked numbers."""

import numpy as np
import pandas as pd
import pytest

from hfrl.analysis import stats
from hfrl.plots import table_markdown


def test_mean_ci_matches_t_distribution():
    m, h = stats.mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert m == 3.0 and abs(h - 2.776 * (2.5 ** 0.5) / 5 ** 0.5) < 1e-9
    assert stats.mean_ci([2.0]) == (2.0, 0.0)


def test_mean_ci_beyond_the_table_uses_t_not_z():
    v = [0.0, 1.0] * 6  # n = 12, df = 11: t = 2.201 (tables), not 1.96
    m, h = stats.mean_ci(v)
    sd = float(__import__("numpy").std(v, ddof=1))
    assert abs(h / (sd / 12 ** 0.5) - 2.201) < 5e-3


def test_summary_table_against_a_hand_worked_two_seed_table():
    """Two complete seeds of one group (a failed run left out) and one baseline: seeds, summed time, means
    and population σ over seeds, the test range over seeds and μ, the test σ as the seeds' mean σ over μ;
    the baseline row has test columns only and a blank ``seeds`` (it is not a run)."""
    table = pd.DataFrame([
        dict(encoder="mlp", critic="tqc", gs=1, status="complete", train_wall_s=10.0, final_train=-1.0,
             final_eval=-0.5, test_mu_a=-0.2, test_mu_b=-0.6),
        dict(encoder="mlp", critic="tqc", gs=1, status="complete", train_wall_s=30.0, final_train=-3.0,
             final_eval=-0.7, test_mu_a=-0.4, test_mu_b=-0.4),
        dict(encoder="mlp", critic="tqc", gs=1, status="failed", train_wall_s=5.0, final_train=-9.0,
             final_eval=-9.0, test_mu_a=-9.0, test_mu_b=-9.0)])
    out = stats.summary_table(table, baselines={"lqr": {"per_mu_mean": [-0.1, -0.3]}})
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
    assert stats.summary_table(table).test_mean_per_seed.iloc[0] == "-0.4000 / -0.3500"


def _lqr_test(returns, mu=(0.0, 0.1), seed=5):
    return {"test_mu": list(mu), "episodes_per_mu": len(returns[0]), "seed": seed, "returns": returns,
            "per_mu_mean": [float(np.mean(r)) for r in returns]}


def test_paired_lqr_gaps_hand_worked():
    lqr = _lqr_test([[-1.0, -2.0, -3.0], [-1.0, -1.0, -1.0]])
    s0 = _lqr_test([[-0.9, -1.9, -2.9], [-1.5, -1.2, -1.1]])
    s1 = _lqr_test([[-0.9, -1.9, -2.9], [-1.5, -1.0, -1.1]])
    df = stats.paired_lqr_gaps({"mlp": [s0, s1]}, lqr)
    r0, r1 = df.iloc[0], df.iloc[1]
    # μ = 0: every episode 0.1 above LQR although the episodes' returns spread over 2 → resolved, "better"
    assert r0["gap"] == pytest.approx(0.1) and r0["se"] == pytest.approx(0.0, abs=1e-12) and r0["vs_lqr"] == "better"
    # μ = 0.1: seed means −1.5, −1.1, −1.1 → d = −0.5, −0.1, −0.1: gap −0.2333, se = sd/√3 = 0.1333 → within 2 SE
    assert r1["gap"] == pytest.approx(-0.7 / 3) and r1["se"] == pytest.approx(np.sqrt(0.16 / 9))
    assert r1["vs_lqr"] == "level" and (r1["seeds"], r1["episodes"]) == (2, 3)
    assert stats.paired_lqr_gaps({"mlp": [s0, s1]}, lqr, z=1.0).iloc[1]["vs_lqr"] == "worse"
    one = stats.paired_lqr_gaps({"x": [_lqr_test([[-1.0], [-2.0]])]}, _lqr_test([[-1.5], [-1.0]]))
    assert list(one["vs_lqr"]) == ["n/a", "n/a"] and list(one["gap"]) == [0.5, -1.0]
    with pytest.raises(ValueError, match="seed"):
        stats.paired_lqr_gaps({"mlp": [_lqr_test(s0["returns"], seed=6)]}, lqr)
    with pytest.raises(ValueError, match="z"):
        stats.paired_lqr_gaps({"mlp": [s0]}, lqr, z=0)
    # one row per policy in the given order (absent names skipped), one "gap ± se (class)" column per μ
    both = stats.paired_lqr_gaps({"mlp": [s0, s1], "kan": [s0]}, lqr)
    wide = stats.paired_wide(both, ["kan", "fourier", "mlp"])
    assert list(wide["policy"]) == ["kan", "mlp"] and len(wide.columns) == 3
    assert wide.iloc[1, 1] == "+0.1000 ± 0.0000 (better)" and wide.iloc[1, 2].endswith("(level)")
    # counts per policy: mlp better at μ = 0, level at 0.1; kan (s0 alone) μ = 0.1: d = −0.5, −0.2, −0.1
    # → gap −0.2667, se 0.1202: beyond 2 SE, worse; mean gaps (0.1 − 0.2333) / 2 and (0.1 − 0.2667) / 2
    counts = stats.paired_counts(both)
    assert list(counts.policy) == ["mlp", "kan"]
    assert counts[["worse", "level", "better"]].values.tolist() == [[0, 1, 1], [1, 0, 1]]
    assert stats.paired_counts(one)[["worse", "level", "better", "n/a"]].values.tolist() == [[0, 0, 0, 2]]
    assert stats.paired_counts(stats.paired_lqr_gaps({"mlp": [None]}, lqr)).empty  # no completed run: no rows
    assert list(counts.mean_gap) == pytest.approx([(0.1 - 0.7 / 3) / 2, (0.1 - 0.8 / 3) / 2])


def test_verdict_counts_per_mu_and_paired_classes():
    lqr = _lqr_test([[-1.0, -2.0, -3.0], [-1.0, -1.0, -1.0]])
    runs_ = {"mlp": [_lqr_test([[-0.9, -1.9, -2.9], [-1.5, -1.1, -1.1]])],
             "concat": [_lqr_test([[-1.1, -2.1, -3.1], [-1.0, -0.9, -0.8]])]}
    table = pd.DataFrame([{"encoder": n, "status": "complete", "test_mu_+0.0000": float(np.mean(t[0]["returns"][0])),
                           "test_mu_+0.1000": float(np.mean(t[0]["returns"][1]))} for n, t in runs_.items()])
    text = stats.verdict(table, {"lqr": lqr}, paired=stats.paired_lqr_gaps(runs_, lqr))
    mlp, concat = [line for line in text.splitlines() if line.startswith("- mlp")][0], text.splitlines()[1]
    assert "at 1/2 test μ" in mlp and "on the same 3 episodes per μ, worse than LQR beyond 2 SE at 0, level at 1, " \
        "better at 1" in mlp
    assert "at 1/2 test μ" in concat and "worse than LQR beyond 2 SE at 1, level at 1, better at 0" in concat
    assert text.splitlines()[-1].endswith("(no hypernetwork, -1.5000): none.")  # mlp's mean is −1.5667
    assert "mlp: mean test return -1.5667 vs LQR -1.5000" in mlp and "(mean gap -0.0667)" in mlp

