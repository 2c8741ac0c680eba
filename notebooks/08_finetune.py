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
# # 08 — Closing the gap: fine-tuning the actor through the solver
#
# The committed figures are the `cpu` profile's (extended algorithm; case 1 on notebook 03's seeds, cases 2–3 on
# notebook 04's). The design measurements quoted in the prose were taken without the model return
# (`model_actor_steps` 0); the computed output and `docs/results/08_finetune.md` give the current numbers.
#
# Notebooks 03 and 07 leave the RL policies level with LQR at the inner μ and far below a planner's optimum
# everywhere; notebook 03's diagnostics (and `docs/experiments.md`) put the loss in the transient
# from the chaotic initial state, where the critics' action gradient does not point uphill. This notebook
# asks what the same actor can do when it is handed the *model's* gradient instead — a step the paper does not
# take, so its results are reported beside, never instead of, the RL results.
#
# **The stage** (`hfrl.training.finetune`, `TrainConfig.finetune_*`; off in every profile): start from a completed
# RL run (notebook 03's, from the same cache) and take `finetune_iters` Adam steps (lr `finetune_lr`, gradient norm
# clipped to 1) on the actor's parameters — the actor hypernetwork, or `concat`'s plain actor — to maximise
# the undiscounted return of the first `finetune_horizon` control steps, differentiated through the env's own
# ETDRK4 solver steps. Every step draws `finetune_batch` fresh initial states (the env's reset) on the
# training μ grid; none is a test state. The critics are neither used nor changed. The result is still a
# state-feedback policy of the same size that sees only the current field; it has simply been trained with
# the exact model, as LQR was built from it.
#
# Choices (parameters below, docs/reproduction.md): horizon 60 control steps (the planner of notebook 07
# gets 95 % of its gain within 21–32 steps, and by 60 every controller is near its fixed point), 200 iterations,
# lr 3·10⁻⁴, 64 states per step, plus a *late batch* of 16 states per step (`finetune_late_batch`): the actor
# first runs them to a random step without gradient, then its return over a window of up to 60 steps after
# the horizon is added, weighted so that in expectation the objective is the whole 250-step episode's return.
# Without it the fixed point the policy settles to after step 60 is never optimised (at |μ| ≥ 0.225 it cost the MLP
# policy 0.0011–0.0018 of return after step 60). Measured on MLP seed 0 (`docs/experiments.md`): lr 10⁻⁴ → 3·10⁻⁴
# adds 0.0012 to the wide-test mean gap over LQR, the late batch another 0.0003
# (all of it at the outer μ: after step 60 it cuts the loss to LQR at μ = −0.25 from 0.0012 to 0.0004) for about 1.7 ×
# the stage's time.

# %% tags=["parameters"]
profile = "auto"
case = 1
critic = "tqc"
encoders = None  # None → ["mlp", "fourier", "kan", "concat"] (smoke: ["mlp", "concat"])
seeds = None  # None → profile default (cpu: case 1 [0, 1, 2, 3], notebook 03's seeds; cases 2–3 [0, 1], notebook 04's)
finetune_iters = None  # None → 200 (smoke: 4)
finetune_horizon = None  # None → 60 (smoke: 6)
finetune_lr = 3e-4
finetune_batch = None  # None → 64 (smoke: 6)
finetune_late_batch = None  # None → 16 (smoke: 2); 0: the first finetune_horizon steps only
wide_episodes = None  # None → hfrl.experiments.evaluation.WIDE_EPISODES (64; smoke: 2)
overrides = None  # extra TrainConfig fields for every run (dict/JSON), e.g. {"model_actor_steps": 5}; suffixes figures
planner = True  # compare with notebook 07's planner (computed here if notebook 07 has not cached it)
executor = "auto"  # "auto" | "local" | "process" | "submitit-local" | "slurm"
workers = 2
force = False

# %%
import matplotlib.pyplot as plt
import pandas as pd

from hfrl import plots
from hfrl.analysis import stats, wide
from hfrl.analysis.planner import headroom_table, planned_test
from hfrl.experiments import runner, runs, sweep
from hfrl.experiments.notebook_params import notebook_list, notebook_variant
from hfrl.experiments.paths import figures_dir, notebook_profile
from hfrl.experiments.profiles import make_config

profile = notebook_profile(profile)
gs = make_config(profile).gs
smoke = profile == "smoke"
encoders = notebook_list(encoders, "encoders", ["mlp", "concat"] if smoke else ["mlp", "fourier", "kan", "concat"])
seeds = notebook_list(seeds, "seeds", {"smoke": [0], "cpu": [0, 1, 2, 3] if case == 1 else [0, 1],
                                       "paper": [0, 1, 2, 3, 4]}[profile])
ft = dict(finetune_iters=int(finetune_iters or (4 if smoke else 200)),
          finetune_horizon=int(finetune_horizon or (6 if smoke else 60)), finetune_lr=float(finetune_lr),
          finetune_batch=int(finetune_batch or (6 if smoke else 64)),
          finetune_late_batch=int((2 if smoke else 16) if finetune_late_batch is None else finetune_late_batch))
overrides, variant = notebook_variant(overrides, reserved=("encoder", "seed", "case", "critic", "gs", *ft))
tag = f"case{case}_{profile}{variant}"  # every figure name of this run of the notebook
base_cfgs = sweep.expand_grid(profile, {"encoder": encoders, "seed": seeds}, case=case, critic=critic, gs=gs,
                              **overrides)
ft_cfgs = [c.replace(**ft) for c in base_cfgs]
wide_E = wide.wide_episodes(profile, wide_episodes)
print(f"profile {profile}: {len(base_cfgs)} RL runs ({encoders} × seeds {seeds}), each fine-tuned with {ft}")

# %% [markdown]
# ## Train (or load) the RL runs, then fine-tune each
# The RL runs first (a fine-tuned run would otherwise train its base itself, and two workers could start the
# same one); each fine-tuned run is its own run folder, cached like any other.

# %%
sweep.run_sweep(base_cfgs, executor=executor, workers=workers, force=force, profile=profile)
sweep.run_sweep(ft_cfgs, executor=executor, workers=workers, force=force, profile=profile)
table = pd.concat([sweep.results_table(base_cfgs), sweep.results_table(ft_cfgs)], ignore_index=True)
table[["policy", "seed", "status", "test_mean", "train_wall_s"]]

# %% [markdown]
# ## The fine-tuning curves
# The return of the first H control steps — with a late batch, of the whole episode — on a fixed validation
# batch of 64 initial states (not test states), every 25 iterations, one line per seed.

# %%
fig, ax = plt.subplots(figsize=(7, 4))
plots.finetune_curves(ax, {e: [runner.read_finetune_rows(runs.run_dir_for(c)) for c in ft_cfgs if c.encoder == e]
                           for e in encoders}, title=f"fine-tuning through the solver, case {case}",
                      ylabel="validation return (" + ("whole episode" if ft["finetune_late_batch"] else
                                                      "first H control steps") + ")")
ax.legend(fontsize=7)
plots.save(fig, f"08_finetune_curves_{tag}")

# %% [markdown]
# ## Results: before and after, beside uncontrolled and LQR
# Final test (the runs' `test.json`, the states every policy and baseline sees): the RL policies (`mlp`, …) and
# the same policies fine-tuned (`… + fine-tune`); `time_s` is summed over seeds and includes the RL run.

# %%
baselines = sweep.baseline_results(base_cfgs[0])
summary = stats.summary_table(table, ("policy",), baselines={k: baselines[k] for k in ("uncontrolled", "lqr")})
print(plots.save_table(summary[["policy", "seeds", "time_s", "test_min", "test_max", "test_mean", "test_sd"]],
                       f"08_table_{tag}", floatfmt="{:.4f}"))

# %% [markdown]
# ## Per μ against LQR on the wide test
# As in notebook 03: 64 fresh initial states per μ (`wide.wide_test`), each policy paired with LQR episode by
# episode, the gap averaged over the seeds ± its standard error over the episodes; "worse" / "better" beyond
# 2 SE. The verdict below is the fine-tuned policies' (named by their encoder there).

# %%
paired_ft = wide.paired_wide_test({e: [c for c in ft_cfgs if c.encoder == e] for e in encoders},
                                  episodes_per_mu=wide_E)[0]
paired_rl = wide.paired_wide_test({e: [c for c in base_cfgs if c.encoder == e] for e in encoders},
                                  episodes_per_mu=wide_E)[0]
both = pd.concat([paired_rl.assign(policy=paired_rl["policy"] + " (RL)"),
                  paired_ft.assign(policy=paired_ft["policy"] + " + fine-tune")], ignore_index=True)
both.attrs = paired_ft.attrs
order = [f"{e} (RL)" for e in encoders] + [f"{e} + fine-tune" for e in encoders]
print(plots.save_table(stats.paired_wide(both, order), f"08_lqr_paired_wide_{tag}"))
counts = stats.paired_counts(both)
print(plots.save_table(counts, f"08_lqr_paired_counts_{tag}", floatfmt="{:.4f}"))
fig = plots.paired_gap_panels([(paired_rl, f"RL policies: return − LQR's, {wide_E} states per μ"),
                               (paired_ft, f"fine-tuned through the solver: return − LQR's, {wide_E} states per μ")])
plots.save(fig, f"08_lqr_paired_wide_{tag}")

# %%
ft_table = sweep.results_table(ft_cfgs)
text = stats.verdict(ft_table, baselines, paired=paired_ft)
runs.atomic_write(figures_dir() / f"08_verdict_{tag}.md", text + "\n")
print(text)

# %% [markdown]
# ## How much of the planner's headroom the fine-tuned policies take
# Notebook 07's planner (an open-loop optimum with the exact model, LQR after its 40 planned steps) on the final
# test's states; `share_<policy>` is a policy's gain over LQR as a fraction of the planner's. The planner is not
# a policy and can be beaten by one only by luck of its local optimum; the share says how close the
# state-feedback policy gets.

# %%
if planner:
    plan = dict(plan_steps=3, iters=2) if smoke else dict(plan_steps=40, iters=300)
    planned = planned_test(base_cfgs[0], "lqr", progress=True, lr=0.02, **plan)
    tests = {f"{e}{stage}": [sweep.load_test(c) for c in cfgs if c.encoder == e]
             for stage, cfgs in (("", base_cfgs), (" + fine-tune", ft_cfgs)) for e in encoders}
    head = headroom_table(planned, tests, baselines["lqr"])
    print(plots.save_table(head, f"08_headroom_{tag}", floatfmt="{:.4f}"))
    fig, ax = plt.subplots(figsize=(8, 4.2))
    plots.headroom(ax, head[["mu", "planned_gain"] + [f"gain_{e} + fine-tune" for e in encoders]],
                   title=f"gain over LQR on the final test's states, case {case}: planner and fine-tuned policies")
    ax.legend(fontsize=7)
    plots.save(fig, f"08_headroom_{tag}")
