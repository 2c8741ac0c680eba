"""Plot helpers (hfrl.plots): the relative test profile draws differences from the reference baseline."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from hfrl import plots
from hfrl.analysis import planner, run_diagnostics, stats  # noqa: E402


def _test(mu, vals):
    return {"test_mu": list(mu), "per_mu_mean": list(vals)}


def test_test_profile_relative_to_subtracts_the_reference_at_each_mu():
    mu = [0.1, -0.2, 0.0]  # unsorted on purpose: test_profile sorts by μ
    lqr = _test(mu, [-0.5, -0.8, -0.2])
    pol = {"mlp": [_test(mu, [-0.7, -0.6, -0.2]), _test(mu, [-0.9, -1.0, -0.4])]}
    fig, ax = plt.subplots()
    plots.test_profile(ax, pol, {"lqr": lqr}, relative_to=lqr)
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    np.testing.assert_allclose(lines["mlp"].get_xdata(), [-0.2, 0.0, 0.1])
    # seed mean minus LQR, by hand: μ=−0.2: (−0.6−1.0)/2+0.8 = 0; μ=0: −0.3+0.2 = −0.1; μ=0.1: −0.8+0.5 = −0.3
    np.testing.assert_allclose(lines["mlp"].get_ydata(), [0.0, -0.1, -0.3], atol=1e-12)
    np.testing.assert_allclose(lines["lqr"].get_ydata(), 0.0)
    with pytest.raises(ValueError, match="same μ"):
        plots.test_profile(ax, pol, relative_to=_test([0.1, -0.2, 0.05], [0, 0, 0]))
    plt.close(fig)


def test_phase_gap_bars_and_whiskers_come_from_the_phase_table():
    wins = [[0, 25], [25, 250]]
    ref = {"mu": [0.0, 0.1], "windows": wins, "returns": [[-1.0, -2.0], [-0.1, -0.2]]}
    pol = {"mu": [0.0, 0.1], "windows": wins, "returns": [[-0.9, -2.3], [-0.3, -0.2]]}
    fig, ax = plt.subplots()
    plots.phase_gap(ax, run_diagnostics.phase_table({"lqr": ref, "mlp": pol}))
    (bars,) = [c for c in ax.containers if isinstance(c, matplotlib.container.BarContainer)]
    np.testing.assert_allclose([b.get_height() for b in bars], [(0.1 - 0.3) / 2, (-0.2 + 0.0) / 2])
    # whiskers span worst–best μ: phase 0–25 differences (+0.1, −0.3), phase 25–250 (−0.2, 0.0)
    segs = bars.errorbar.lines[2][0].get_segments()
    np.testing.assert_allclose([sorted(s[:, 1]) for s in segs], [[-0.3, 0.1], [-0.2, 0.0]], atol=1e-12)
    plt.close(fig)


def test_handover_gap_draws_the_handover_table():
    # 2 μ × 2 episodes; k = 0 (the other controller alone), 3, 10
    h = {"switch_steps": [0, 3, 10], "mu": [0.0, 0.1],
         "returns": [[[-1.0, -1.2], [-2.0, -2.0]], [[-0.9, -1.1], [-2.2, -2.0]], [[-1.0, -1.0], [-2.0, -2.4]]]}
    fig, ax = plt.subplots()
    plots.handover_gap(ax, run_diagnostics.handover_table({"mlp": h}))
    (line,) = [ln for ln in ax.get_lines() if ln.get_label() == "mlp"]
    np.testing.assert_allclose(line.get_xdata(), [3, 10])
    # per-μ means minus k = 0's: k = 3: (+0.1, −0.1) → 0; k = 10: (+0.1, −0.2) → −0.05
    np.testing.assert_allclose(line.get_ydata(), [0.0, -0.05], atol=1e-12)
    plt.close(fig)


def test_fixed_point_modes_bars_are_the_tables_mode_amplitudes():
    import pandas as pd

    rows = [{"policy": p, "mu": m, "minus_lqr_150": -0.001 * k, "du_m0": 0.0, "du_m1": 0.0, "du_m2": 0.01 * k * (m > 0),
             "du_m3": 0.0, "du_m4": 0.005 * k} for m in (0.0, 0.2) for k, p in enumerate(["lqr", "concat"])]
    fig, axes = plt.subplots(1, 2)
    plots.fixed_point_modes(axes, pd.DataFrame(rows))
    for ax, m in zip(axes, (0.0, 0.2)):
        lqr_bars, concat_bars = [c for c in ax.containers if isinstance(c, matplotlib.container.BarContainer)]
        np.testing.assert_allclose([b.get_height() for b in lqr_bars], 0.0)
        np.testing.assert_allclose([b.get_height() for b in concat_bars], [0, 0, 0.01 * (m > 0), 0, 0.005])
        assert [t.get_text() for t in ax.get_legend().get_texts()] == ["lqr (-0.0000)", "concat (-0.0010)"]
    with pytest.raises(ValueError, match="one per μ"):
        plots.fixed_point_modes(axes[:1], pd.DataFrame(rows))
    plt.close(fig)


def test_paired_gaps_points_and_whiskers_are_the_paired_frames():
    # 2 μ × 3 episodes, one seed; the paired gap and SE by hand
    lqr = {"test_mu": [0.1, 0.0], "episodes_per_mu": 3, "seed": 5, "returns": [[-1.0, -1.0, -1.0], [-2.0, -2.0, -2.0]]}
    pol = dict(lqr, returns=[[-1.1, -1.0, -0.9], [-2.3, -2.0, -2.0]])
    paired = stats.paired_lqr_gaps({"mlp": [pol]}, lqr, z=3.0)
    fig, ax = plt.subplots()
    plots.paired_gaps(ax, paired)
    (cont,) = ax.containers
    line, caps, (bars,) = cont.lines
    # sorted by μ: μ = 0 (−0.3, 0, 0 → gap −0.1, sd 0.1732, SE 0.1), then μ = 0.1 (gap 0, SE 0.0577)
    np.testing.assert_allclose(line.get_xdata(), [0.0, 0.1])
    np.testing.assert_allclose(line.get_ydata(), [-0.1, 0.0], atol=1e-12)
    se = np.array([np.std([-0.3, 0, 0], ddof=1), np.std([-0.1, 0, 0.1], ddof=1)]) / np.sqrt(3)
    np.testing.assert_allclose([sorted(seg[:, 1]) for seg in bars.get_segments()],
                               [[-0.1 - 3 * se[0], -0.1 + 3 * se[0]], [-3 * se[1], 3 * se[1]]], atol=1e-12)
    assert ax.get_legend_handles_labels()[1][0].endswith("(3 episodes × 1 seed)")
    plt.close(fig)


def test_table_markdown_formats_mu_as_a_parameter_and_counts_as_integers():
    """floatfmt applies to measurements; the μ column keeps four signed decimals and counts stay integers."""
    df = pd.DataFrame({"policy": ["mlp", "lqr"], "mu": [0.225, 0.0], "seeds": [4.0, float("nan")],
                       "du": [3.19e-2, 1.2e-28]})
    lines = plots.table_markdown(df, floatfmt="{:.2e}").splitlines()
    assert lines[0] == "| policy | mu | seeds | du |"
    assert lines[2] == "| mlp | +0.2250 | 4 | 3.19e-02 |"
    assert lines[3] == "| lqr | +0.0000 |  | 1.20e-28 |"
    # a nullable integer column (compare_runs' ensemble counts): integers, and empty where missing
    nullable = pd.DataFrame({"policy": ["a", "b"], "worse": pd.array([2, None], dtype="Int64")})
    assert plots.table_markdown(nullable).splitlines()[2:] == ["| a | 2 |", "| b |  |"]


def test_headroom_and_planned_actions_draw_the_planner_and_the_policies():
    """headroom: one line per gain column, sorted by μ, the mean row left out; planned_actions: the cumulative
    plan-minus-start curve by hand and the start / plan action images stacked around a blank row."""
    base = {"test_mu": [0.1, 0.0], "returns": [[-2.0], [-1.0]]}
    plan = {"mu": [0.1, 0.0], "returns": [[-1.5], [-0.5]]}
    tab = planner.headroom_table(plan, {"mlp": [{"returns": [[-2.25], [-0.75]]}]}, base)
    fig, ax = plt.subplots()
    plots.headroom(ax, tab)
    lines = [ln for ln in ax.get_lines() if ln.get_label() in ("mlp",) or ln.get_label().startswith("planner")]
    assert [ln.get_label() for ln in lines][1] == "mlp"
    np.testing.assert_allclose(lines[0].get_xdata(), [0.0, 0.1])
    np.testing.assert_allclose(lines[0].get_ydata(), [0.5, 0.5])
    np.testing.assert_allclose(lines[1].get_ydata(), [0.25, -0.25])
    planned = {"mu": [0.0, -0.25], "plan_steps": 2, "step_rewards": [[-1.0, -0.5, -0.1], [-2.0, -1.0, -0.2]],
               "start_step_rewards": [[-0.9, -0.7, -0.2], [-2.0, -1.0, -0.2]],
               "actions": [[[1.0] * 8, [0.5] * 8], [[-1.0] * 8, [0.0] * 8]],
               "start_actions": [[[0.2] * 8, [0.1] * 8], [[0.3] * 8, [0.4] * 8]]}
    fig, axes = plt.subplots(1, 2)
    plots.planned_actions(axes, planned, mus=(0.0,))
    curves = {ln.get_label(): ln.get_ydata() for ln in axes[0].get_lines() if ln.get_label().startswith("μ")}
    np.testing.assert_allclose(curves["μ = +0.0000"], [-0.1, 0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(curves["μ = -0.2500"], [0.0, 0.0, 0.0], atol=1e-12)
    img = axes[1].get_images()[0].get_array()
    assert img.shape == (17, 2) and np.ma.getmaskarray(img)[8].all()  # the blank (NaN) separator row
    np.testing.assert_allclose(np.ma.getdata(img)[:8, 0], 0.2)  # rows = actuators, columns = plan steps
    np.testing.assert_allclose(np.ma.getdata(img)[9:, 1], 0.5)
    plt.close("all")


def test_paired_gap_panels_puts_each_pairing_on_its_own_shared_axis():
    lqr = {"test_mu": [0.1, 0.0], "episodes_per_mu": 3, "seed": 5, "returns": [[-1.0, -1.0, -1.0], [-2.0, -2.0, -2.0]]}
    a = stats.paired_lqr_gaps({"mlp": [dict(lqr, returns=[[-1.1, -1.0, -0.9], [-2.3, -2.0, -2.0]])]}, lqr)
    b = stats.paired_lqr_gaps({"kan": [dict(lqr, returns=[[-0.5, -0.5, -0.5], [-1.0, -1.0, -1.0]])]}, lqr)
    fig = plots.paired_gap_panels([(a, "left"), (b, "right")])
    left, right = fig.axes
    assert [ax.get_title() for ax in fig.axes] == ["left", "right"]
    assert left.get_shared_y_axes().joined(left, right)
    # each panel shows its own frame: mlp's gaps (μ = 0, 0.1) −0.1 / 0, kan's +1.0 / +0.5
    np.testing.assert_allclose(left.containers[0].lines[0].get_ydata(), [-0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(right.containers[0].lines[0].get_ydata(), [1.0, 0.5], atol=1e-12)
    assert [t.get_text() for t in right.get_legend().get_texts()] == ["kan (3 episodes × 1 seed)"]
    plt.close(fig)
    with pytest.raises(ValueError, match="panels"):
        plots.paired_gap_panels([])
