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
# # 04 — Stabilisation and tracking: reward curves and spacetime heatmaps (paper §3.3)
#
# The committed figures are the `cpu` profile's with both algorithms (`figures/04_*_cpu.*` extended,
# `figures/04_*_cpu_paper-algorithm.*` the paper's), seeds 0 / 1 for every case; case 1's runs are notebook 03's.
# The extended algorithm's actor objective has a 2-step model return in case 1 and a 5-step one in cases 2–3
# (`hfrl.experiments.profiles.CASE_OVERRIDES`: 2 steps lost 0.006–0.021 of final-test mean there).
# `-p cases 2,3` runs a subset; its all-case tables and reward plot are then suffixed (`_cases23`) so that they
# do not overwrite the full book's files. A rerun trains whatever is missing, so its computed output always
# follows the current profile.
#
# Three tasks: **case 1** drive y to 0; **case 2** track a four-mode cosine
# $y_{\rm ref}=\sum_{m=1}^4 a_m\cos(2\pi m x/L)$ (our amplitudes $a = (0.4, 0.3, 0.2, 0.1)$ — the paper gives
# none); **case 3** the same with a mean 0.5 pinned in the $k=0$ mode. The paper shows, for μ = 0.1125
# (interpolation) and μ = −0.25 (extrapolation), $T_{\rm heat} = 1000$ control steps with control switched
# on after step 500, and claims KAN gives the smoothest stabilised field and the cleanest tracking, with
# MLP leaving travelling-wave residue. We show the same panels for each encoder, for `concat` (the same
# actor/critic sizes as plain MLPs with μ̃ as an input — no hypernetwork) **and for LQR**, with the
# reference profile beside cases 2–3. Case-1 runs are shared with notebook 03 (same configs → same cached
# runs).
#
# The extended algorithm's case-1 extras do not carry over to the tracking cases: the equivariant symmetry and the
# μ flip do not hold with a reference, and the shared start of the generated networks
# (`agent_kwargs.mu_dependent_init` 0.1) cost every encoder 0.009–0.098 of test mean in cases 2–3
# (docs/experiments.md), so cases 2–3 keep the paper's ρ = 1 unless it is set explicitly.

# %% tags=["parameters"]
profile = "auto"
algorithm = None  # None → the profile's (smoke / paper: "paper", cpu: "extended"); the other suffixes figures
cases = [1, 2, 3]
encoders = None  # None → profile default
critic = "tqc"
seeds = None  # None → profile default: smoke [0], cpu [0, 1] (notebook 03 has four), paper 5 seeds
gs = None  # None → the profile's GS (so case-1 runs are notebook 03's)
heat_mu = [0.1125, -0.25]
T_heat = 1000
control_from = 500
executor = "local"
workers = 1
force = False
wide_episodes = None  # None → hfrl.experiments.evaluation.WIDE_EPISODES (64) states per μ in the wide test; smoke: 2
overrides = None  # extra TrainConfig fields for every run (dict/JSON), e.g. {"model_actor_steps": 5}; suffixes figures

# %%
import matplotlib.pyplot as plt
import numpy as np

from hfrl import plots
from hfrl.analysis import rollouts, stats, wide
from hfrl.experiments import sweep
from hfrl.experiments.notebook_params import notebook_algorithm, notebook_list, notebook_variant
from hfrl.experiments.paths import notebook_profile
from hfrl.experiments.profiles import make_config

profile = notebook_profile(profile)
algorithm, alg_tag = notebook_algorithm(algorithm, profile)
gs = int(gs or make_config(profile).gs)
encoders = notebook_list(encoders, "encoders", {"smoke": ["mlp", "concat"], "cpu": ["mlp", "fourier", "kan", "concat"],
                       "paper": ["mlp", "fourier", "kan", "concat"]}[profile])
seeds = notebook_list(seeds, "seeds", {"smoke": [0], "cpu": [0, 1], "paper": [0, 1, 2, 3, 4]}[profile])
cases = notebook_list(cases, "cases")
heat_mu = [float(m) for m in notebook_list(heat_mu, "heat_mu")]
overrides, variant = notebook_variant(overrides, reserved=("algorithm", "case", "encoder", "seed", "gs", "critic"))
variant = alg_tag + variant  # every figure name carries the algorithm where it is not the profile's
# every figure name gets the variant's suffix; the tables over all cases also get one when only some cases run,
# so a partial rerun leaves the full book's files alone
tag = variant + ("" if sorted(cases) == [1, 2, 3] else "_cases" + "".join(str(c) for c in cases))
if profile == "smoke":
    T_heat, control_from = 40, 20
configs = sweep.expand_grid(profile, {"case": cases, "encoder": encoders, "seed": seeds}, algorithm=algorithm, gs=gs,
                            critic=critic, **overrides)
print(f"profile {profile}: {len(configs)} runs (cases {cases} × {encoders} × seeds {seeds}); heatmaps of seed "
      f"{seeds[0]} at μ = {heat_mu}, T_heat = {T_heat}, control from step {control_from}")

# %%
table = sweep.run_sweep(configs, executor=executor, workers=workers, force=force)
base = {c: sweep.baseline_results(next(cfg for cfg in configs if cfg.case == c)) for c in cases}
table[["case", "encoder", "seed", "status", "final_eval", "test_mean", "test_min", "test_max"]]

# %% [markdown]
# ## Reward curves per case (training, evaluation, test over μ)

# %%
fig, axes = plt.subplots(len(cases), 3, figsize=(16, 4 * len(cases)), squeeze=False)
for row, case in zip(axes, cases):
    cc = [c for c in configs if c.case == case]
    frames = {e: [sweep.load_metrics(c) for c in cc if c.encoder == e] for e in encoders}
    plots.curves_by_group(row[0], frames, y="train_return", ylabel="training return", title=f"case {case}: training")
    plots.curves_by_group(row[1], frames, y="eval_mean", ylabel="evaluation return", title=f"case {case}: evaluation")
    plots.hlines_baselines(row[1], base[case])
    plots.test_profile(row[2], {e: [sweep.load_test(c) for c in cc if c.encoder == e] for e in encoders},
                       {k: base[case][k] for k in ("uncontrolled", "lqr")},
                       title=f"case {case}: test")
    for ax in row:
        ax.legend(fontsize=7)
plots.save(fig, f"04_rewards_cases_{profile}{tag}")

# %% [markdown]
# ## Test returns per case, beside LQR and the uncontrolled flow
# Mean over the 9 test μ (and seeds), and each seed's; test range = [min, max] of the per-μ means.

# %%
import pandas as pd

summary = pd.concat([stats.summary_table(table[table["case"] == case], ("encoder",),
                                         baselines={k: base[case][k] for k in ("uncontrolled", "lqr")}
                                         ).assign(case=case)
                     for case in cases], ignore_index=True)
print(plots.save_table(summary[["case", "policy", "seeds", "final_eval", "test_min", "test_max", "test_mean",
                               "test_mean_per_seed"]], f"04_test_by_case_{profile}{tag}", floatfmt="{:.4f}"))

# %% [markdown]
# ## Against LQR on the same test episodes
# Per case and policy: at how many of the 9 test μ the seed-mean return is worse than LQR's, level with it or
# better, beyond 2 standard errors of the per-episode differences (`stats.paired_lqr_gaps`: the final test's
# fixed seeds give every policy and LQR the same initial states; `n/a` with a single test episode), and the
# mean gap over μ (above 0 = better).

# %%
paired_final = {case: stats.paired_lqr_gaps({e: [sweep.load_test(c) for c in configs
                                                  if c.case == case and c.encoder == e]
                                             for e in encoders}, base[case]["lqr"]) for case in cases}
paired_by_case = pd.concat([stats.paired_counts(p).assign(case=case) for case, p in paired_final.items()],
                           ignore_index=True)
print(plots.save_table(paired_by_case[["case", "policy", "worse", "level", "better", "n/a", "mean_gap"]],
                       f"04_lqr_paired_by_case_{profile}{tag}", floatfmt="{:.4f}"))

# %% [markdown]
# ### The same pairing on 64 fresh initial states per μ (the wide test)
# Four states per μ cannot resolve gaps of 10⁻³ (notebook 03). As there, each completed run and LQR are also
# tested on `wide_episodes` other initial states per μ (`wide.wide_test`, cached in each run folder; LQR's
# under `runs/baselines/`), and paired on them. Per case: the counts over the 9 μ, the per-μ gaps
# (`figures/04_lqr_paired_wide_case{N}_{profile}.md`) and both pairings side by side.

# %%
wide_E = wide.wide_episodes(profile, wide_episodes)
paired_wide_counts = []
for case in cases:
    paired_wide = wide.paired_wide_test({e: [c for c in configs if c.case == case and c.encoder == e]
                                         for e in encoders}, episodes_per_mu=wide_E)[0]
    if paired_wide.empty:  # no completed run of this case yet
        continue
    print(f"case {case}:")
    print(plots.save_table(stats.paired_wide(paired_wide, encoders),
                           f"04_lqr_paired_wide_case{case}_{profile}{variant}"))
    paired_wide_counts.append(stats.paired_counts(paired_wide).assign(case=case))
    fig = plots.paired_gap_panels([(paired_final[case], f"case {case}, final test: return − LQR's on the same states"),
                                   (paired_wide, f"case {case}, wide test: {wide_E} other states per μ")])
    plots.save(fig, f"04_lqr_paired_case{case}_{profile}{variant}")
if paired_wide_counts:
    print(plots.save_table(pd.concat(paired_wide_counts, ignore_index=True)[
        ["case", "policy", "worse", "level", "better", "n/a", "mean_gap"]],
        f"04_lqr_paired_wide_by_case_{profile}{tag}", floatfmt="{:.4f}"))

# %% [markdown]
# ## Spacetime heatmaps y(x, t)
# One figure per case, from the first seed's runs: rows = policies (each encoder, then LQR), columns = μ. The
# dashed line marks the moment control is switched on. For cases 2–3 the reference profile is drawn on top (last
# panel row).

# %%
for case in cases:
    cc = [c for c in configs if c.case == case and c.seed == seeds[0]]
    names = [c.encoder for c in cc] + ["lqr"]
    fig, axes = plt.subplots(len(names) + (case > 1), len(heat_mu),
                             figsize=(6 * len(heat_mu), 3.2 * (len(names) + (case > 1))),
                             squeeze=False, layout="constrained")
    for j, mu in enumerate(heat_mu):
        for i, name in enumerate(names):
            cfg = cc[i] if name != "lqr" else cc[0]
            r = rollouts.rollout(cfg, mu, T_heat, control_from, policy="trained" if name != "lqr" else "lqr")
            late = r["rewards"][control_from:].mean() if T_heat > control_from else float("nan")
            plots.spacetime(axes[i, j], r["y"], 22.0, float(r["dt_ctrl"]), vmax=3.5,
                            control_from=control_from * float(r["dt_ctrl"]),
                            title=f"{name}, μ = {mu:+.4f} (mean reward after switch-on {late:.4f})")
        if case > 1:
            axes[-1, j].plot(r["x"], r["reference"], "k")
            axes[-1, j].plot(r["x"], r["y"][-1], "r--", label="LQR final field")
            axes[-1, j].set_title("reference profile y_ref (black)"); axes[-1, j].set_xlabel("x"); axes[-1, j].legend()
    fig.suptitle(f"case {case}: uncontrolled until t = {control_from * float(r['dt_ctrl']):.0f}, controlled after")
    plots.save(fig, f"04_heatmaps_case{case}_{profile}{variant}")
