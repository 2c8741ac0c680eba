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
# # 03 — Encoder comparison: MLP vs Fourier vs ActNet-KAN hypernetworks (paper §3.2, Table 3)
#
# The paper trains one hypernetwork policy per encoder, 5 seeds each, at GS = 2 and GS = 4, and reports
# (Table 3) that all three stabilise the flow, that **KAN is the most consistent** (tightest test range),
# and that **Fourier has the worst extrapolation tails**. It compares the encoders only with each other.
# Here every table and plot also carries the **uncontrolled** flow, a **model-based LQR** (strong on
# this task) and a **`concat`** policy — the same actor/critic sizes as plain MLPs that see μ̃ appended
# to their input, i.e. no hypernetwork — trained by the same loop. That is the ablation that says
# whether the hypernetwork earns its parameters here.
#
# **Scale** (`profile`): `paper` is the paper's protocol (3 encoders × GS {2, 4} × 5 seeds, 7.5·10⁶ env steps,
# B = 32,768, 1024 envs; meant for a GPU node, or SLURM with `executor = "slurm"`); `cpu` is 4 seeds, GS 1, B 256,
# 64 envs, 2.88·10⁵ env steps and small hypernetworks, sized for 2 CPU cores; `smoke` only checks the mechanics (CI).
#
# **Method** (`algorithm`): `paper` is Algorithm 1 with Table 4's choices; `extended` adds what brought the
# policies level with LQR at cpu scale — the case-1 symmetry group (replay augmentation and a group-averaged actor,
# also across μ → −μ), a 2-step model return through the solver in the actor's objective, two-layer critics,
# tanh/SiLU, κ = 0.01, more exploration and a few more. `docs/reproduction.md` lists the 16 fields in which the two
# differ, each with its measured reason, and `docs/experiments.md` the history of each. The default is `extended`
# at the `cpu` profile and `paper` otherwise; the other one adds `_paper-algorithm` or `_extended-algorithm` to
# every figure name, so both sets sit side by side in `figures/`.
#
# Runs are cached in the run store (`runs/`, or `$HFRL_RUNS_DIR`): re-running this notebook reuses completed
# runs and resumes interrupted ones. With `workers` ≥ 2 runs go side by side, one core each; a run alone puts
# the critic step on a second thread (`overlap_updates`, bit for bit the same training). Four seeds at cpu scale
# because one policy's seeds span 0.0014–0.0016 in the test mean, the size of the differences left between the
# extended policies and LQR. The paper columns of the table are its GS 2 runs where it has no run at our GS.
#
# `overrides` adds `TrainConfig` fields to every run (e.g. `-p overrides '{"model_actor_steps": 0}'`, the
# extended algorithm without the model return). Its runs are other folders of the store and its figures get the
# variant as a suffix (`figures/03_*_case1_cpu_model_actor_steps0.*`); the computed sentences follow the variant.

# %% tags=["parameters"]
profile = "auto"
algorithm = None  # None → the profile's (smoke / paper: "paper", cpu: "extended"); the other suffixes figures
case = 1
critic = "tqc"
encoders = None  # None → ["mlp", "fourier", "kan"]
include_concat = True
gs_list = None  # None → profile default
seeds = None  # None → profile default
total_env_steps = None  # None → profile default
executor = "auto"  # "auto" | "local" | "process" | "submitit-local" | "slurm"
workers = 2  # runs side by side with executor "process" (auto picks it for the cpu profile: one torch thread per run)
slurm_partition = None
slurm_gpus_per_node = 1
slurm_timeout_min = 600
force = False
wide_episodes = None  # None → hfrl.experiments.evaluation.WIDE_EPISODES (64) states per μ in the wide test; smoke: 2
overrides = None  # extra TrainConfig fields for every run (dict/JSON), e.g. {"model_actor_steps": 0}; suffixes figures

# %%
import matplotlib.pyplot as plt

from hfrl import plots
from hfrl.analysis import run_diagnostics, stats, wide
from hfrl.experiments import sweep
from hfrl.experiments.notebook_params import notebook_algorithm, notebook_list, notebook_variant
from hfrl.experiments.paths import notebook_profile
from hfrl.experiments.profiles import make_config
from hfrl.paper import TABLE3

profile = notebook_profile(profile)
algorithm, alg_tag = notebook_algorithm(algorithm, profile)
gs0 = make_config(profile).gs  # the profile's GS (cpu: 1, smoke/paper: 2)
defaults = {"smoke": dict(gs=[gs0], seeds=[0]), "cpu": dict(gs=[gs0], seeds=[0, 1, 2, 3]),
            "paper": dict(gs=[2, 4], seeds=[0, 1, 2, 3, 4])}[profile]
encoders = notebook_list(encoders, "encoders", ["mlp", "fourier", "kan"]) + (["concat"] if include_concat else [])
gs_list = notebook_list(gs_list, "gs_list", defaults["gs"])
seeds = notebook_list(seeds, "seeds", defaults["seeds"])
overrides, variant = notebook_variant(overrides, reserved=("algorithm", "encoder", "gs", "seed", "case", "critic",
                                                            "total_env_steps"))
fixed = dict(algorithm=algorithm, case=case, critic=critic, **overrides)
if total_env_steps is not None:
    fixed["total_env_steps"] = int(total_env_steps)
configs = sweep.expand_grid(profile, {"encoder": encoders, "gs": gs_list, "seed": seeds}, **fixed)
tag = f"case{case}_{profile}{alg_tag}{variant}"  # every figure name of this run of the notebook
print(f"profile {profile}{variant}: {len(configs)} runs ({encoders} × GS {gs_list} × seeds {seeds}), "
      f"{configs[0].total_env_steps:,} env steps each, {configs[0].num_envs} envs, batch {configs[0].batch_size}")

# %% [markdown]
# ## Train (or load) every run, and evaluate the baselines on the same test protocol

# %%
slurm = {"partition": slurm_partition, "gpus_per_node": slurm_gpus_per_node, "timeout_min": slurm_timeout_min}
table = sweep.run_sweep(configs, executor=executor, workers=workers, slurm=slurm, force=force, profile=profile)
baselines = sweep.baseline_results(configs[0])
table[["encoder", "gs", "seed", "status", "wall_s", "final_eval", "test_mean", "test_min", "test_max"]]

# %% [markdown]
# ## Learning curves (mean and 95 % CI over seeds), and the per-μ test profile
# Left: rolling training return (episodes finished since the previous evaluation). Middle: periodic
# evaluation (10 episodes over the training grid, deterministic policy). Right: the final test on the 7
# seen μ, the interpolation point 0.1125 and the extrapolation point −0.25, against the baselines. Far
# right: the same test returns minus LQR's at each μ (above 0 = better than LQR), the gap the uncontrolled
# flow's scale hides.

# %%
fig, axes = plt.subplots(len(gs_list), 4, figsize=(21, 4.2 * len(gs_list)), squeeze=False)
for row, gs in zip(axes, gs_list):
    frames = {e: [sweep.load_metrics(c) for c in configs if c.encoder == e and c.gs == gs] for e in encoders}
    tests = {e: [sweep.load_test(c) for c in configs if c.encoder == e and c.gs == gs] for e in encoders}
    plots.curves_by_group(row[0], frames, y="train_return", ylabel="training return", title=f"training, GS = {gs}")
    plots.curves_by_group(row[1], frames, y="eval_mean", ylabel="evaluation return", title=f"evaluation, GS = {gs}")
    plots.hlines_baselines(row[1], baselines)
    plots.test_profile(row[2], tests, baselines, title=f"test, GS = {gs}")
    plots.test_profile(row[3], tests, {"lqr": baselines["lqr"]}, relative_to=baselines["lqr"],
                       title=f"test return − LQR's, GS = {gs}")
    for ax in row:
        ax.legend(fontsize=7)
fig.suptitle(f"Encoder comparison, case {case}, {critic.upper()}, profile {profile}{variant}")
plots.save(fig, f"03_arch_comparison_{tag}")

# %% [markdown]
# ## Generalisation over μ (dense sweep, μ ∈ [−0.3, 0.3])
# Training covers [−0.225, 0.225] (shaded). The paper's claim: KAN keeps the tightest lower bound out of
# distribution; Fourier degrades most.

# %%
fig, ax = plt.subplots(figsize=(8, 4.5))
gs0 = gs_list[0]
plots.test_profile(ax, {e: [sweep.load_test(c) for c in configs if c.encoder == e and c.gs == gs0] for e in encoders},
                   baselines, dense=True, title=f"dense μ sweep, GS = {gs0}, case {case}")
ax.legend(fontsize=8)
plots.save(fig, f"03_dense_mu_{tag}")

# %% [markdown]
# ## Table 3 — ours beside the paper's
# `time_s` is training wall-clock summed over seeds (the paper's Table 3 convention; theirs on H100s, ours
# on the hardware in `config.json` of each run). Test range = [min, max] of the per-μ test means over
# seeds; test σ = spread over μ. Baseline rows have test columns only. The paper did not report LQR,
# uncontrolled or `concat`.

# %%
# the paper has GS 2 and 4 only: a GS it did not run is shown beside its GS 2 row
paper_cols = {(e, g): TABLE3.get((e, g), TABLE3.get((e, 2))) for e in encoders for g in gs_list if (e, 2) in TABLE3}
summary = stats.summary_table(table, ("encoder", "gs"), baselines={k: baselines[k] for k in ("uncontrolled", "lqr")},
                              paper=paper_cols)
md = plots.save_table(summary, f"03_table3_{tag}")
print(md)

# %% [markdown]
# ## Verdict
# Computed from the table above (not written by hand): does any encoder match or beat LQR, and does the
# hypernetwork beat `concat`? On this task LQR is a hard bar — it knows the linear model exactly and the
# flow is only weakly unstable (growth rates ≤ 0.22), so a saturated linear feedback suppresses the chaos.
#
# A per-μ mean over a few test episodes is noisy: it depends on which initial states were drawn far more
# than on the policy. Every policy and LQR see the *same* test episodes, so the table below pairs them:
# per μ, the return minus LQR's episode by episode (averaged over seeds), ± its standard error over the
# episodes, and whether it lies more than 2 SE below ("worse") or above ("better") LQR or is within that
# ("level": the test cannot tell them apart). The verdict counts these classes, on the wide test below, beside
# the raw per-μ count.

# %%
done_cfgs = [c for c in configs if sweep.load_test(c) is not None]
paired = stats.paired_lqr_gaps({e: [sweep.load_test(c) for c in done_cfgs if c.encoder == e] for e in encoders},
                               baselines["lqr"])
if not paired.empty:
    print(plots.save_table(stats.paired_wide(paired, encoders), f"03_lqr_paired_{tag}"))

# %% [markdown]
# ### The same pairing on 64 fresh initial states per μ (the wide test)
# The final test has few initial states per μ (`cpu`: 4), and every policy and seed sees the same ones. Their
# spread of d = return − LQR's sets the standard error, and with 4 states (3 degrees of freedom) that estimate
# is itself rough, so "level" above often means "not resolved". The wide test (`wide.wide_test`, cached in each
# run folder) plays the same 9 μ from 64 other initial states each (seed `hfrl.experiments.evaluation.WIDE_SEED`, used
# nowhere else) and pairs the policies with LQR on those. The verdict below counts its classes. Left: the
# final test's pairing; right: the wide test's; whiskers ± 2 SE, so a whisker that stays below 0 is "worse".

# %%
wide_E = wide.wide_episodes(profile, wide_episodes)
paired_wide, _, wide_lqr = wide.paired_wide_test({e: [c for c in configs if c.encoder == e] for e in encoders},
                                                 episodes_per_mu=wide_E)
if not paired_wide.empty:
    print(plots.save_table(stats.paired_wide(paired_wide, encoders), f"03_lqr_paired_wide_{tag}"))
    print(stats.paired_counts(paired_wide).to_string(index=False))
    fig = plots.paired_gap_panels([(paired, f"final test: return − LQR's on its {paired.episodes.max()} states per μ"),
                                   (paired_wide, f"wide test: return − LQR's on {wide_E} other states per μ")])
    plots.save(fig, f"03_lqr_paired_{tag}")

# %%
text = stats.verdict(table, baselines, paired=paired_wide)
from hfrl.experiments.paths import figures_dir
from hfrl.experiments.runs import atomic_write
atomic_write(figures_dir() / f"03_verdict_{tag}.md", text + "\n")
print(text)

# %% [markdown]
# ### A bias every seed shares, or each seed's own scatter? The seeds' ensemble
# The policy whose action is the mean of an encoder's seeds' actions (`wide.ensemble_wide_test`, on the wide
# test's states, cached under `runs/ensembles/`) keeps what the seeds share and averages out each seed's own
# deviation from it. A deviation from the best control costs return roughly quadratically, so each seed pays for
# its own scatter; where the ensemble gains on its seeds, that part of their gap to LQR is scatter (seed noise
# of training), and what the ensemble still lacks is a bias the seeds share. The ensemble is a diagnostic, not a
# policy of this profile: it takes one training run per seed and one network per seed at every action.

# %%
ens_members = {e: [c for c in done_cfgs if c.encoder == e and c.gs == gs0] for e in encoders}
ens_members = {e: m for e, m in ens_members.items() if m}
ens_tests = {}
for e, members in ens_members.items():
    ens_tests[e] = [wide.wide_test(c, episodes_per_mu=wide_E) for c in members]
    ens_tests[f"{e} ensemble"] = [wide.ensemble_wide_test(members, episodes_per_mu=wide_E)]
paired_ens = stats.paired_lqr_gaps(ens_tests, wide_lqr)
if not paired_ens.empty:
    order = list(ens_tests)
    print(plots.save_table(stats.paired_wide(paired_ens, order), f"03_ensemble_wide_{tag}"))
    counts_ens = stats.paired_counts(paired_ens)
    print(plots.save_table(counts_ens, f"03_ensemble_counts_{tag}", floatfmt="{:.4f}"))
    fig, axes = plt.subplots(1, len(ens_members), figsize=(4 * len(ens_members), 3.8), sharey=True, squeeze=False)
    for ax, e in zip(axes[0], ens_members):
        plots.paired_gaps(ax, paired_ens[paired_ens.policy.isin([e, f"{e} ensemble"])],
                          title=f"{e}, wide test, GS = {gs0}")
        ax.legend(fontsize=7)
    plots.save(fig, f"03_ensemble_{tag}")
    gap = dict(zip(counts_ens.policy, counts_ens.mean_gap))
    for e in ens_members:
        print(f"{e}: mean gap to LQR {gap[e]:+.4f} per seed, {gap[f'{e} ensemble']:+.4f} for the "
              f"{len(ens_members[e])}-seed ensemble ({gap[f'{e} ensemble'] - gap[e]:+.4f} from averaging the scatter)")

# %% [markdown]
# ## Where the gap to LQR comes from: the phases of an episode
# The wide test's episodes (its 64 initial states per μ, the same for every policy and LQR; the final test's 4
# per μ are easier states), split into the transient from the chaotic initial state (control steps 0–25), its
# decay (25–100) and the regulated steady state (100–250). Bars: each policy's return in that phase minus LQR's,
# averaged over the 9 test μ (whiskers: min–max over μ); above 0 = better than LQR. In the `cpu` profile's runs
# (docs/results/03_arch_comparison.md) the tanh-output policies, which saturate the actuators as LQR does, gain on it in the transient; what
# is left is the decay and the steady state, where LQR holds the exact optimal offset of its linear model and a
# learned policy settles slightly off it.

# %%
first = {e: next(c for c in configs if c.encoder == e and c.gs == gs0) for e in encoders}
# on the wide test's states: the final test's 4 per μ are easy ones (docs/results/03) and cannot resolve what is left
diag = dict(states="wide", episodes_per_mu=wide_E)
phases = {e: run_diagnostics.phase_breakdown(c, **diag) for e, c in first.items()}
phases["lqr"] = run_diagnostics.phase_breakdown(configs[0], policy="lqr", **diag)
phase_tab = run_diagnostics.phase_table(phases, reference="lqr")
fig, ax = plt.subplots(figsize=(8, 4.2))
plots.phase_gap(ax, phase_tab, title=f"return − LQR's by episode phase, GS = {gs0}, seed {seeds[0]}, case {case}")
ax.legend(fontsize=8)
plots.save(fig, f"03_phase_gap_{tag}")
print(plots.save_table(phase_tab, f"03_phase_gap_{tag}", floatfmt="{:.4f}"))

# %% [markdown]
# ## Which of the policy's actions cost it the gap: hand-over to LQR after k steps
# A phase's return also carries what earlier actions did to the state, so the split above cannot say whose actions are
# worse where. Here the policy acts for the first k control steps and LQR for the rest, on the wide test's episodes
# (`run_diagnostics.handover_breakdown`). The curve is that return minus LQR's alone: where it rises with k, the
# policy's actions in those steps are better than LQR's; where it falls, worse. At k = 250 it is the policy's own gap to
# LQR.

# %%
ks = [0, 1, 2, 3, 5, 8, 10, 15, 25, 50, 100, 250] if profile != "smoke" else [0, 3, make_config(profile).episode_steps]
handovers = {e: run_diagnostics.handover_breakdown(c, switch_steps=ks, **diag) for e, c in first.items()}
ho = run_diagnostics.handover_table(handovers, reference="lqr")
fig, ax = plt.subplots(figsize=(8, 4.2))
plots.handover_gap(ax, ho, title=f"policy for k steps, then LQR: return − LQR's, seed {seeds[0]}, case {case}")
ax.legend(fontsize=8)
plots.save(fig, f"03_handover_{tag}")
print(plots.save_table(ho, f"03_handover_{tag}", floatfmt="{:.4f}"))
best = ho.loc[ho.groupby("policy")["minus_lqr_mean"].idxmax()]
for _, r in best.iterrows():
    own = ho[(ho.policy == r.policy) & (ho.k == ho.k.max())].minus_lqr_mean.iloc[0]
    print(f"{r.policy}: best hand-over after k = {int(r.k)} steps, {r.minus_lqr_mean:+.4f} against LQR alone "
          f"(the policy alone: {own:+.4f})")

# %% [markdown]
# ## Can the critics see what separates a policy from LQR?
# At the closed-loop steady state s that a policy reaches at μ (400 control steps from a test initial
# state), its first action is moved by ε towards LQR's action at s, and the policy is followed afterwards.
# `true dQ` is the resulting change of the discounted return, simulated (600 steps, γ of the run); `critic dQ`
# is what the run's own critics predict for the same change (mean over both critics' quantiles). Both are in
# the critics' reward units. With ε > 0 the true dQ is positive whenever LQR's action is the better one. Where
# the critic's dQ is much smaller, or has the other sign, the actor, which climbs the critic, cannot find
# LQR's action. This is the measurement behind the diagnosis in docs/results/03_arch_comparison.md.

# %%
# the smoke profile only checks that the cell runs: a short settle and horizon keep CI's notebook run fast
av_steps = dict(settle_steps=20, horizon=30) if profile == "smoke" else {}
print(plots.save_table(run_diagnostics.action_value_table(first, **av_steps), f"03_action_value_{tag}",
                       floatfmt="{:.2e}"))

# %% [markdown]
# ## Where each policy settles: the fixed point against LQR's
# The critics' blind spot above is at the steady state, so here is what the policies actually hold there. Each policy
# (seed 0) and LQR run 600 control steps from the same test initial state at μ (`run_diagnostics.fixed_point_table`).
# The bars show how far the policy's steady action lies from LQR's, split into Fourier modes m of the 8-point actuator
# ring: m = 2 carries the feed-forward that cancels the forcing μ cos(4πx/L), and m = 4 is the alternating pattern (+,
# −, +, …), which mostly drives the stable field mode 4 (decay rate k⁴ − k² = 0.39). The legend gives what holding that
# state costs against LQR over a 150-step steady phase (return units; < 0 = worse).
#
# The optimum of the *discounted* objective that the critics learn (γ of the run) is not LQR's average-cost law,
# so `LQR(gamma=γ)`, the exact discounted optimum of the linear model, is in the table too. If its fixed point lay
# as far from LQR's as the policies' do, the discount would explain their steady-state loss; the last line of
# the output says how much closer it lies.

# %%
from hfrl.physics.baselines import LQR

fp_mus = (0.0, 0.075, 0.15, 0.225)
fp_steps = dict(settle_steps=8, average_steps=4) if profile == "smoke" else {}
gamma = first[encoders[0]].gamma
fpt = run_diagnostics.fixed_point_table(first, mus=fp_mus, baselines={f"lqr γ {gamma:g}": LQR(gamma=gamma).policy_for},
                                        **fp_steps)
fig, axes = plt.subplots(1, len(fp_mus), figsize=(5 * len(fp_mus), 4), sharey=True)
plots.fixed_point_modes(axes, fpt, title=f"steady action minus LQR's by actuator mode, seed {seeds[0]}, case {case}")
plots.save(fig, f"03_fixed_point_{tag}")
print(plots.save_table(fpt.drop(columns=["drift"]), f"03_fixed_point_{tag}", floatfmt="{:.2e}"))
print(f"largest drift over the last step: {fpt.drift.max():.1e} (≈ 0: every controller has settled)")
is_disc = fpt.policy.str.startswith("lqr γ")
ratio = (fpt[~is_disc].groupby("mu").du.min() / fpt[is_disc].set_index("mu").du).drop(0.0, errors="ignore")
print(f"at μ ≠ 0 the policies' steady actions lie {ratio.min():.0f}× (closest policy) or more farther from LQR's "
      f"than the discounted optimum's")

