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
# # 07 — Headroom: how far are LQR and the policies from the optimum?
#
# The committed figures are the `cpu` profile's (extended algorithm; case 1 on notebook 03's runs). Numbers quoted
# in the prose below were measured without the model return (`model_actor_steps` 0) and say how the method
# works; the computed output and `docs/results/07_headroom.md` give the current ones.
#
# Notebooks 03 and 06 hold every policy against LQR, the optimal controller of the *linearised* problem. On
# the nonlinear, saturated problem LQR is not optimal, and the paper gives no optimum to compare with. This
# notebook computes one from above, for the same initial states: a **planner** that knows the exact model and
# the initial state (`hfrl.analysis.planner.planned_returns`, `hfrl.analysis.planner.planned_test`). It is not a
# policy — it sees the whole future of each episode — but it says how much better than LQR *any* controller could
# do, and so how much of that room each policy takes.
#
# The planner: from each final-test initial state (4 per μ in the `cpu` profile, the states of every run's
# `test.json`), the first `plan_steps` = 40 control steps' actions (8 each) are optimised by projected Adam
# (lr 0.02, `plan_iters` = 300 steps; every action clipped back to [−1, 1] after a step) to maximise the
# episode's return, LQR acting from step 40 on. The gradient is back-propagated through the solver's own
# ETDRK4 steps in float64 over the first 100 control steps (by then LQR holds the flow near its fixed point);
# every iteration scores the whole 250-step episode. The plan starts from LQR's actions, so it improves on LQR
# from the start and the optimum it finds is local: its gain over LQR is a lower bound on the true headroom.
# The best plan per episode is replayed open-loop in the evaluation env itself, so every return in the table
# is the env's own, on the same float path as the policies' and LQR's. Choices (40 planned steps, 300
# iterations, lr 0.02, LQR's actions as the start) are parameters below and in docs/reproduction.md.
#
# A second planner starts from the actions of one trained policy (the first encoder, seed 0) instead: if it
# ends higher than the LQR-started one, the local optimum depends on the start and the headroom is larger
# still.

# %% tags=["parameters"]
profile = "auto"
case = 1
critic = "tqc"
encoders = None  # None → ["mlp", "fourier", "kan", "concat"] (smoke: ["concat"])
seeds = None  # None → profile default (cpu: [0, 1], notebook 03's first two seeds)
plan_steps = None  # None → 40 (smoke: 3)
plan_iters = None  # None → 300 (smoke: 2)
plan_lr = 0.02
from_policy = True  # also plan from the first encoder's seed-0 policy
executor = "auto"  # "auto" | "local" | "process" | "submitit-local" | "slurm"
workers = 2
force = False

# %%
import matplotlib.pyplot as plt

from hfrl import plots
from hfrl.analysis import planner
from hfrl.experiments import sweep
from hfrl.experiments.notebook_params import notebook_list
from hfrl.experiments.paths import notebook_profile
from hfrl.experiments.profiles import make_config

profile = notebook_profile(profile)
gs = make_config(profile).gs
smoke = profile == "smoke"
encoders = notebook_list(encoders, "encoders", ["concat"] if smoke else ["mlp", "fourier", "kan", "concat"])
seeds = notebook_list(seeds, "seeds", {"smoke": [0], "cpu": [0, 1], "paper": [0, 1, 2, 3, 4]}[profile])
plan = dict(plan_steps=int(plan_steps or (3 if smoke else 40)), iters=int(plan_iters or (2 if smoke else 300)),
            lr=float(plan_lr))
configs = sweep.expand_grid(profile, {"encoder": encoders, "seed": seeds}, case=case, critic=critic, gs=gs)
print(f"profile {profile}: {len(configs)} runs ({encoders} × seeds {seeds}), planner {plan}")

# %% [markdown]
# ## Train (or load) the runs — notebook 03's, from the same cache

# %%
table = sweep.run_sweep(configs, executor=executor, workers=workers, force=force, profile=profile)
lqr = sweep.baseline_results(configs[0], names=("lqr",))["lqr"]
table[["policy", "seed", "status", "wall_s", "test_mean"]]

# %% [markdown]
# ## The planner beside LQR and the policies, per μ
# Gains are returns minus LQR's on the same initial states, averaged over the states (and the seeds for the
# policies). `share_<policy>` is the policy's gain as a fraction of the planner's: 1 would be as good as the
# plan, 0 is LQR, below 0 is worse than LQR. The `mean` row averages the gains over the 9 μ; its shares are
# of those mean gains.

# %%
planned = planner.planned_test(configs[0], "lqr", progress=True, **plan)
loaded = [(c, sweep.load_test(c)) for c in configs]
tests = {e: [t for c, t in loaded if c.encoder == e and t is not None] for e in encoders}
head = planner.headroom_table(planned, tests, lqr)
print(plots.save_table(head, f"07_headroom_case{case}_{profile}", floatfmt="{:.4f}"))
fig, ax = plt.subplots(figsize=(8, 4.2))
plots.headroom(ax, head, title=f"gain over LQR on the final test's states, case {case} (policies: seeds {seeds})")
ax.legend(fontsize=7)
plots.save(fig, f"07_headroom_case{case}_{profile}")
m = head[head.mu == "mean"].iloc[0]
print(f"planner: {planned['mean']:.4f} against LQR {planned['start_mean']:.4f} (mean gain {m.planned_gain:+.4f}); "
      + ", ".join(f"{e} {m['gain_' + e]:+.4f} ({m['share_' + e]:.0%} of it)" for e in tests if tests[e]))

# %% [markdown]
# ## What the plan does differently from LQR
# Left: the plan's cumulative return minus LQR's over the control steps (mean over each μ's episodes): where
# the curve falls the plan pays, where it rises it collects. Right: LQR's and the plan's actions in the first
# episode at μ = 0 and μ = −0.25 (red +1, blue −1).

# %%
show = [m for m in (0.0, -0.25) if m in planned["mu"]] or planned["mu"][:1]
fig, axes = plt.subplots(1, 1 + len(show), figsize=(6 + 5 * len(show), 4.2))
plots.planned_actions(axes, planned, mus=show, title=f"plan − LQR, cumulative, case {case}")
axes[0].legend(fontsize=6, ncol=2)
plots.save(fig, f"07_planned_actions_case{case}_{profile}")

# %% [markdown]
# ## Does the start matter? The planner from a trained policy's actions
# The same planner, started from the actions of the first encoder's seed-0 policy (cached in that run's folder).

# %%
if from_policy:
    first = next(c for c in configs if c.encoder == encoders[0] and c.seed == seeds[0])
    planned_pi = planner.planned_test(first, "trained", progress=True, **plan)
    # the policy-started planner as a "policy" of the table: its share is of the LQR-started planner's gain
    both = planner.headroom_table(planned, {f"planner from {encoders[0]} s{seeds[0]}": [planned_pi]}, lqr)
    print(plots.save_table(both, f"07_headroom_start_case{case}_{profile}", floatfmt="{:.4f}"))
    print(f"from {encoders[0]} s{seeds[0]}'s actions: {planned_pi['mean']:.4f} (the policy's own actions replayed: "
          f"{planned_pi['start_mean']:.4f}); from LQR's: {planned['mean']:.4f}")
