# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3 (hfrl)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 02 — Gradient-steps ablation (paper §3.1, Table 2)
#
# The committed figures come in three sets: `figures/02_*_case1_cpu.*` the extended algorithm at cpu scale and
# `figures/02_*_case1_cpu_paper-algorithm.*` the paper's algorithm at the same scale, two seeds per GS each, and
# `figures/02_*_case1_paper.*` the paper's algorithm at the paper's scale (GS 2, one seed, on two CPU cores).
# `docs/results/02_gs_ablation.md` says which command made each.
#
# FastTD3's reuse ratio is GS·B/N_env (= 32·GS in the paper's setting, B = 32,768, N_env = 1024). The
# paper ablates GS ∈ {1, 2, 3, 4, 6, 8} with the MLP encoder and claims: higher GS climbs faster early but
# gains little asymptotically at a large wall-clock cost; **GS = 2 trades a statistically minor reward
# loss for a 37 % shorter run than GS = 4** and is used for everything else.
#
# We rerun the ablation, report wall-clock on our hardware next to the paper's H100 times, and put the
# uncontrolled flow and LQR in the same table. Runs are cached (`runs/`), so re-running is free.

# %% tags=["parameters"]
profile = "auto"
algorithm = None  # None → the profile's (smoke / paper: "paper", cpu: "extended"); the other suffixes figures
case = 1
encoder = "mlp"
gs_list = None  # None → profile default (paper: 1, 2, 3, 4, 6, 8)
seeds = None
total_env_steps = None
executor = "local"
workers = 1
force = False
wide_episodes = None  # None → hfrl.experiments.evaluation.WIDE_EPISODES (64) states per μ in the wide test; smoke: 2

# %%
import matplotlib.pyplot as plt

from hfrl import plots
from hfrl.analysis import stats, wide
from hfrl.experiments import sweep
from hfrl.experiments.notebook_params import notebook_algorithm, notebook_list
from hfrl.experiments.paths import notebook_profile
from hfrl.paper import TABLE2

profile = notebook_profile(profile)
algorithm, alg_tag = notebook_algorithm(algorithm, profile)
defaults = {"smoke": dict(gs=[1, 2], seeds=[0]), "cpu": dict(gs=[1, 2, 4], seeds=[0, 1]),
            "paper": dict(gs=[1, 2, 3, 4, 6, 8], seeds=[0])}[profile]
gs_list = notebook_list(gs_list, "gs_list", defaults["gs"])
seeds = notebook_list(seeds, "seeds", defaults["seeds"])
fixed = dict(algorithm=algorithm, case=case, encoder=encoder)
if total_env_steps is not None:
    fixed["total_env_steps"] = int(total_env_steps)
configs = sweep.expand_grid(profile, {"gs": gs_list, "seed": seeds}, **fixed)
print(f"profile {profile}: GS {gs_list} × seeds {seeds}; reuse ratio GS·B/N_env = "
      f"{[g * configs[0].batch_size / configs[0].num_envs for g in gs_list]}")

# %%
table = sweep.run_sweep(configs, executor=executor, workers=workers, force=force)
baselines = sweep.baseline_results(configs[0])
table[["gs", "seed", "status", "wall_s", "final_train", "final_eval", "test_mean", "test_min", "test_max"]]

# %% [markdown]
# ## Training, evaluation and test rewards per GS (the paper's Figure 4 panels)
# Middle (not in the paper): the evaluation curves zoomed to the policies, where a late drift shows. Far right
# (not in the paper): each GS's test return minus LQR's at the same μ (above 0 = better than LQR).

# %%
fig, axes = plt.subplots(1, 5, figsize=(26, 4.2))
frames = {f"GS={g}": [sweep.load_metrics(c) for c in configs if c.gs == g] for g in gs_list}
tests = {f"GS={g}": [sweep.load_test(c) for c in configs if c.gs == g] for g in gs_list}
plots.curves_by_group(axes[0], frames, y="train_return", ylabel="training return", title="training")
plots.curves_by_group(axes[1], frames, y="eval_mean", ylabel="evaluation return",
                      title="evaluation (mean of 10 episodes)")
plots.hlines_baselines(axes[1], baselines)
# the same curves without the baselines' scale, where a late drift of 10⁻³ shows
plots.curves_by_group(axes[2], frames, y="eval_mean", ylabel="evaluation return",
                      title="evaluation, zoomed to the policies")
plots.test_profile(axes[3], tests, baselines, title="test over 9 μ")
plots.test_profile(axes[4], tests, {"lqr": baselines["lqr"]}, relative_to=baselines["lqr"], title="test return − LQR's")
for ax in axes:
    ax.legend(fontsize=7)
fig.suptitle(f"GS ablation, {encoder} encoder, case {case}, profile {profile}", y=1.04)
plots.save(fig, f"02_gs_ablation_case{case}_{profile}{alg_tag}")

# %% [markdown]
# ## Table 2 — ours beside the paper's
# `time_s`: our training wall-clock summed over the seeds (two on `cpu`; the paper's Table 2 is one run per GS);
# `paper_time`: H100, one run.

# %%
summary = stats.summary_table(table, ("gs",), baselines={k: baselines[k] for k in ("uncontrolled", "lqr")},
                              paper=TABLE2)
print(plots.save_table(summary, f"02_table2_case{case}_{profile}{alg_tag}"))

# %% [markdown]
# ## Each GS against LQR on the same test episodes
# Every policy and LQR see the same test initial states, so the per-μ difference is taken episode by episode
# (`stats.paired_lqr_gaps`): mean over seeds of return − LQR's, ± its standard error over the episodes;
# "worse" / "better" beyond 2 SE, "level" where the test episodes cannot tell them apart.

# %%
paired = stats.paired_lqr_gaps(tests, baselines["lqr"])
if not paired.empty:
    print(plots.save_table(stats.paired_wide(paired, list(tests)), f"02_lqr_paired_case{case}_{profile}{alg_tag}"))
    print(paired.groupby("policy", sort=False)["vs_lqr"].value_counts().unstack(fill_value=0))

# %% [markdown]
# ### The same pairing on 64 fresh initial states per μ (the wide test)
# The final test's 4 states per μ (`cpu`) give a rough standard error, so "level" above often means "not resolved". As
# in notebook 03, the wide test (`wide.wide_test`, cached in each run folder; seed
# `hfrl.experiments.evaluation.WIDE_SEED`, used nowhere else) plays the same 9 μ from 64 other initial states each and
# pairs each GS with LQR on those. The GS = 1 runs are notebook 03's seeds 0 / 1, the same runs as there.

# %%
wide_E = wide.wide_episodes(profile, wide_episodes)
paired_wide, wide_tests, _ = wide.paired_wide_test({f"GS={g}": [c for c in configs if c.gs == g] for g in gs_list},
                                                   episodes_per_mu=wide_E)
if not paired_wide.empty:
    print(plots.save_table(stats.paired_wide(paired_wide, list(wide_tests)),
                           f"02_lqr_paired_wide_case{case}_{profile}{alg_tag}"))
    print(stats.paired_counts(paired_wide).to_string(index=False))
    fig = plots.paired_gap_panels([(paired, f"final test: return − LQR's on its {paired.episodes.max()} states per μ"),
                                   (paired_wide, f"wide test: return − LQR's on {wide_E} other states per μ")])
    plots.save(fig, f"02_lqr_paired_case{case}_{profile}{alg_tag}")

# %% [markdown]
# ## What we see
# The printed comparison below is computed from the table: the wall-clock ratio GS=4 : GS=2 (the paper's
# "37 %") and the final evaluation return per GS.

# %%
t = summary.dropna(subset=["time_s"]).set_index("gs")
lqr = summary.set_index("policy").loc["lqr", "test_mean"]
if 2 in t.index and 4 in t.index:
    print(f"GS=2 takes {100 * (1 - t.loc[2, 'time_s'] / t.loc[4, 'time_s']):.0f} % less wall-clock than GS=4 here "
          "(paper: 37 %).")
for g, r in t.iterrows():
    print(f"GS={int(g)}: final eval {r['final_eval']:.3f}, test mean {r['test_mean']:.3f} (LQR {lqr:.3f})")
