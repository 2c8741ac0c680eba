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
# Runs are cached in the run store (`runs/`, or `$HFRL_RUNS_DIR`): re-running this notebook reuses
# completed runs and resumes interrupted ones. Profiles: `paper` = the paper's protocol (3 encoders ×
# GS {2, 4} × 5 seeds, 7.5·10⁶ env steps, B = 32,768, 1024 envs; meant for a GPU node or SLURM via
# `executor = "slurm"`); `cpu` = 4 seeds, GS = 1, B = 256, 2.88·10⁵ env steps, small hypernetworks, two runs
# at a time on two cores (what `make run` shows; wall-clock times are therefore per run with one core each).
# Four seeds, not two (since 2026-12-18, 4e1d4f8): the seeds of one policy span 0.0014–0.0016 in the test mean,
# while a change of the profile moved one seed by 0.006 (2026-12-18, 4d1d297), so two seeds cannot separate
# differences of 0.001–0.002, the size of everything left between the policies and LQR; `smoke` = CI.
#
# The `cpu` profile departs from Table 4 in measured places (docs/what-we-tried.md; `hfrl/config.py` lists
# each with its figure). The critics see 10 × the raw reward (`reward_scale="none"`, `reward_gain=10`)
# instead of the reward divided by the running return std (≈ 0.5 × raw here), which left the values of
# controlled states inside the critic's optimiser noise. GS 1 with B 256 over twice the env steps replaces
# GS 2 with B 1024 (runs with the latter drifted late). TQC drops 2 of the 50 pooled atoms, not 5 (a run with
# 5 collapsed at the end). The generated networks use SiLU hidden layers (`hidden_act`), not ReLU. Last,
# 1-step returns, no normalisation, no weight decay, τ = 0.005 and exploration noise 0.1: each of these was
# within seed noise alone, but together they took the mlp hypernetwork from −0.88 (3 seeds, old profile)
# to ≈ −0.56. Finally the actor output is tanh, not softsign (`actor_out`): softsign reaches ±0.99 only at
# an input of ±99, so those policies never saturated the actuators in the first control steps, where LQR
# does; with tanh, and the paper's target hidden width 256 instead of 128, the mlp hypernetwork reached
# −0.508 / −0.495 (seeds 0 / 1) against −0.548 / −0.536.
# Three more followed (2026-12-16, 6583905), all aimed at the last gap to LQR (the steady state, where the critics could
# not resolve what one action changes; the last section of this notebook measures it). The quantile-Huber threshold κ is
# 0.01 instead of 1 (`kappa`): with κ = 1 the large TD errors of the chaotic states drove the critic updates and the
# near-target errors of ≈ 10⁻³ barely moved them. The KS problem of case 1 has a 4-element symmetry group at fixed μ
# (half-domain shift; reflection y(x) → −y(−x) after a quarter shift); `symmetry="equivariant"` augments every replay
# sample with a random element and averages the actor over the group, so the policy is exactly equivariant
# (`hfrl/symmetry.py`, checked against the solver). And the exploration noise is larger (`explore_noise`), which gives
# the critics larger action contrasts to fit. On `concat` (4 seeds) κ took the test mean from −0.524 to −0.498, the
# symmetry to −0.491, exploration 0.3 (instead of 0.1) to −0.485. More exploration (0.5, or FastTD3-style per-env noise
# scales `explore_noise_min`) helped `concat` a little more but not the hypernetworks (one-layer critics), so the
# profile kept 0.3 (README; 2026-12-16, 189a089) until 2026-12-18, below.
# Two more aimed at the hypernetworks (2026-12-16, 617037c). `mu_flip`: the other four elements of the symmetry group
# (quarter-domain shift, plain reflection, …) map the problem at μ to the one at −μ, so every transition also trains the
# policy at −μ and the actor is averaged over all 8 elements (π(g·y; −μ) = g·π(y; μ)). `agent_kwargs.mu_dependent_init =
# 0.1`: the W heads' biases start as one shared fan-in-correct network and the μ-dependent part at a tenth of its usual
# scale, so every μ starts from nearly the same network, as `concat` does (with the paper's init the networks of μ =
# ±0.225 start with cosine ≈ −0.5). Together they took seed 0 from −0.4904 to −0.4866 (MLP) and from −0.4930 to −0.4873
# (KAN).
# Every policy here trains with the same hyperparameters, as the paper's encoders do. More optimisation per sample
# favours the hypernetworks: GS 4 (notebook 02) or twice the lr (6·10⁻⁴, README; 2026-12-17, dd82a1a) brings the MLP
# hypernetwork level with `concat` or closer to LQR, while `concat` gets worse at either. So the profile keeps Table 4's
# lr, 3·10⁻⁴, and GS 1.
# Every critic is deeper since 2026-12-18 (1da6e87): two hidden layers of 256 (`agent_kwargs.critic_hidden_layers = 2`),
# generated or plain, where Table 5's critics have one. This departs from the paper's critic and from its parameter
# counts (the `paper` profile keeps one layer). On the wide test below (64 fresh states per μ, four seeds) it took the
# mean gap to LQR from −0.0062 / −0.0073 / −0.0067 (MLP / Fourier / KAN, one layer) to +0.0002 / −0.0001 / +0.0005,
# level with LQR on the mean, and `concat`'s from −0.0045 to −0.0039; on the final test's 4 states `concat` got worse
# (−0.4846 → −0.4865) and the hypernetworks better (≈ −0.487 → −0.481). They are still worse than LQR beyond 2 SE at 3–4
# of the 9 μ, by ≈ 0.001 at the inner μ. A hypernetwork run takes ≈ 17–25 min instead of ≈ 10 (two side by side,
# depending on the machine).
# Since 2026-12-18 (0bc75af) the exploration noise is 0.5 (`explore_noise`; 0.3 before). With the deeper critics
# it took the wide-test mean gap of the MLP hypernetwork from +0.0002 to +0.0015 and of Fourier / KAN by about as
# much (four seeds each, docs/what-we-tried.md); 0.7, three-layer critics, batch 512, 3-step returns and less
# target smoothing did not go further (2026-12-18, de859c2).
# Since 2026-12-18 (c1b5500) a run is 288,000 env steps (`total_env_steps`; 384,000 before): the cosine schedule anneals
# sooner, a hypernetwork run takes 12–14 min instead of 18–23 (two side by side; the target is ≤ 15 min per run), and
# the wide-test mean gaps to LQR moved +0.0015 → +0.0012 (MLP), +0.0009 → +0.0004 (Fourier), +0.0013 → +0.0011 (KAN),
# −0.0010 → −0.0004 (`concat`), four seeds each: the hypernetworks lost some of their lead at the outer μ and none at
# the inner ones. 1.5 × the steps was clearly worse (docs/what-we-tried.md; 2026-12-18, 11677cb).
# Since 2026-12-21 (0cb14cc) the actor's objective has a K-step model return (`model_actor_steps`; K = 5 at first, K = 2
# since 2026-12-22, 464508a; the 2026-12-20 and 2026-12-22 entries of docs/what-we-tried.md). It is not in the paper,
# whose Algorithm 1 is model-free, and it is the one departure that uses the solver in training. From each sampled state
# the actor rolls the env's own solver K control steps forward under π and maximises the discounted rewards on the way
# plus γ^K Q at the end. The gradient goes through the solver, so the first steps' action gradient is the model's, not
# the critics'. The critics' action gradient is poorest in the transient from a chaotic state, which is where the
# policies lost to LQR. Critics, replay and updates are unchanged. Over four seeds on the wide test K = 5 took the mean
# gap to LQR from +0.0012 / +0.0004 / +0.0011 (MLP / Fourier / KAN) to +0.0031 / +0.0028 / +0.0038, and `concat`'s from
# −0.0004 to −0.0014. K = 2 runs 1.30 × faster (each model step is one more pass of the 8-image group-averaged actor),
# which brings a run to ≈ 14–15 min on the 2-core development machine (the target is ≤ 15). Over four seeds MLP and
# Fourier kept most of their gaps (+0.0029, +0.0026) and KAN gave up part of its lead (+0.0038 → +0.0029), none of them
# worse than LQR beyond 2 SE at any μ.
# `-p overrides '{"model_actor_steps": 5}'` reruns the K = 5 profile.
# A run trained alone uses both cores (`overlap_updates`, 2026-12-23, 93be2dd): the critic step and half of the twin
# critics' passes run on a second thread, bit for bit the same training, 1.25–1.33 × faster. With `workers` ≥ 2 the runs
# go side by side, one core each.
# The paper columns of the table are its GS 2 runs where it has no run at our GS.
#
# `overrides` runs the whole comparison under a variant of the profile: extra `TrainConfig` fields for every
# run (e.g. `papermill … -p profile cpu -p overrides '{"model_actor_steps": 0}'` for the model-free profile of
# 2026-12-20, 83e14e0). Its runs are other folders of the store, its figures get the variant as a suffix
# (`figures/03_*_case1_cpu_model_actor_steps0.*`), and the prose of this notebook still describes the profile's
# own runs; the computed sentences follow the variant.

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
workers = 2  # used by executor="process" (auto picks it for the cpu profile: one torch thread per run)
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
# (README) the tanh-output policies, which saturate the actuators as LQR does, gain on it in the transient; what
# is left is the decay and the steady state, where LQR holds the exact optimal offset of its linear model and a
# learned policy settles slightly off it.

# %%
first = {e: next(c for c in configs if c.encoder == e and c.gs == gs0) for e in encoders}
# on the wide test's states: the final test's 4 per μ are easy ones (README) and cannot resolve what is left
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
# LQR's action. This is the measurement behind README's diagnosis.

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

