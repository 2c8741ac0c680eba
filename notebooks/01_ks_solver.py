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
# # 01 — The Kuramoto–Sivashinsky solver and the control environment (paper §2.1, "CFD Process")
#
# The paper controls the forced KS equation on a periodic domain of length $L = 22$:
#
# $$ y_t + y\,y_x + y_{xx} + y_{xxxx} = \mu\cos(4\pi x/L) + \sum_{i=1}^{8} u_i(t)\,g_i(x), \qquad
#    g_i(x) = \exp\!\big(-(\mathrm{dist}(x,c_i)/0.8)^2\big). $$
#
# `hfrl.physics.ks` integrates it with ETDRK4 (Cox–Matthews; Kassam–Trefethen contour coefficients with 32 points,
# computed in float64 and cast), a Fourier–Galerkin discretisation with $N = 64$ and 3/2-rule de-aliasing,
# and the forcing inside every ETDRK4 stage. `hfrl.physics.env` wraps it as a batched control environment.
#
# **Choices where the paper is ambiguous** (all are config fields):
# * the paper says "solver substep Δt = 0.1 … four substeps … Δt_ctrl = 0.2"; we keep 4 substeps and
#   Δt_ctrl = 0.2, so the solver step is **dt = 0.05**;
# * the hypernetwork input is $\tilde\mu = \mu \cdot 10/0.225$, mapping the training grid to [−10, 10];
# * reset fields are 8-mode sine superpositions scaled to mean square 1, then 100 uncontrolled solver steps;
# * a pinned mean (cases 1–3) also removes the forcing's mean *inside* the ETDRK4 stages — otherwise the
#   stage values carry an $O(\Delta t)$ mean that advects the field and the scheme drops to first order
#   (we found this with the convergence test below);
# * cases 2–3 reference: $y_{\rm ref} = \sum_{m=1}^4 a_m\cos(2\pi m x/L)$ with $a = (0.4, 0.3, 0.2, 0.1)$,
#   case 3 adds a mean 0.5.

# %% tags=["parameters"]
profile = "auto"
seed = 0

# %%
import math

import matplotlib.pyplot as plt
import numpy as np
import torch

from hfrl import plots
from hfrl.experiments.paths import notebook_profile
from hfrl.physics.env import KSControlEnv, MU_TRAIN, measure_throughput
from hfrl.physics.ks import KuramotoSivashinsky, attractor_statistics, leading_lyapunov_exponent, random_fields, self_convergence

profile = notebook_profile(profile)
size = {
    "smoke": dict(t_map=50.0, stat_batch=4, t_stat=50.0, t_lyap=50.0, tp_steps=5, tp_sizes=(1, 64)),
    "cpu": dict(t_map=150.0, stat_batch=16, t_stat=500.0, t_lyap=400.0, tp_steps=30, tp_sizes=(1, 64, 1024)),
    "paper": dict(t_map=150.0, stat_batch=32, t_stat=2000.0, t_lyap=1000.0, tp_steps=50, tp_sizes=(1, 64, 1024)),
}[profile]
print("profile:", profile, size)
torch.manual_seed(seed)

# %% [markdown]
# ## Uncontrolled chaos at L = 22, and at the extreme forcing values
# Spacetime diagrams $y(x,t)$ after a transient, for $\mu = 0$ and the edges of the training grid.

# %%
ks = KuramotoSivashinsky(dtype=torch.float64)
y0 = random_fields(ks, 1, generator=torch.Generator().manual_seed(seed))
fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
for ax, mu in zip(axes, (-0.225, 0.0, 0.225)):
    forcing = mu * torch.cos(4 * math.pi * ks.x / ks.L)
    y = ks.step(y0, forcing, 1000, mean=0.0)  # 50 time units of transient
    traj = ks.simulate(y, round(size["t_map"] / ks.dt), forcing, record_every=4, mean=0.0)[:, 0]
    im = plots.spacetime(ax, traj.numpy(), ks.L, 4 * ks.dt, title=f"μ = {mu:+.3f}", vmax=3.5)
fig.colorbar(im, ax=axes, label="y")
plots.save(fig, "01_spacetime_uncontrolled")

# %% [markdown]
# ## Time accuracy: ETDRK4 is fourth order with the forcing inside the stages
# Error at $t = 0.5$ against the same scheme at $\Delta t_{\min}/16$, with μ forcing and a fixed actuator
# pattern (whose mean is non-zero). The test suite makes the same check against an independent
# DOP853 solution ($10^{-12}$ tolerance) of the Fourier ODE and asserts a fitted order above 3.6;
# the measured ratios per halving approach 16 from below (≈ 13–15).

# %%
env1 = KSControlEnv(num_envs=1, dtype=torch.float64)
forcing = 0.2 * env1.mu_profile + torch.tensor([0.5, -0.3, 0.8, 0.0, 0.0, 0.1, -1.0, 0.2], dtype=torch.float64) @ env1.actuators
x = ks.x
y0c = (torch.cos(2 * math.pi * x / 22) * (1 + torch.sin(2 * math.pi * x / 22)))[None]
dts = [0.1, 0.05, 0.025, 0.0125]
errs = self_convergence(y0c, forcing, 0.5, dts)
print("errors:", ["%.2e" % e for e in errs], " ratios:", ["%.1f" % (a / b) for a, b in zip(errs, errs[1:])])
fig, ax = plt.subplots(figsize=(5, 4))
plots.convergence(ax, dts, errs)
ax.set_title("ETDRK4 self-convergence, forced KS")
plots.save(fig, "01_convergence")

# %% [markdown]
# ## Attractor statistics and the leading Lyapunov exponent
# Reference (reference-facts; Cvitanović et al. 2010): $\langle y^2\rangle \approx 1.34$–$1.37$, $\lambda_1 \approx 0.048$.
# Our long runs give $\langle y^2\rangle \approx 1.40$–$1.41$ — and so does an independent textbook numpy ETDRK4
# (complex FFT, Nyquist mode kept) run for 32 × 2000 time units, so we report the difference rather than tune it away.
# $\lambda_1$ is a Benettin estimate (renormalise every time unit, average over trajectories).

# %%
stats = attractor_statistics(ks, batch=size["stat_batch"], t_total=size["t_stat"], seed=seed)
lam = leading_lyapunov_exponent(ks, random_fields(ks, size["stat_batch"], generator=torch.Generator().manual_seed(seed + 1)),
                                t_transient=50.0, t_total=size["t_lyap"])
print(f"<y^2> = {stats['mean_sq']:.4f} (per-trajectory spread ±{np.std(stats['per_trajectory_mean_sq']):.3f}),"
      f" y_rms = {stats['rms']:.3f}, max|y| = {stats['max_abs']:.2f}")
print(f"lambda_1 = {lam.mean():.4f} ± {lam.std() / math.sqrt(len(lam)):.4f} (reference 0.048)")

# %% [markdown]
# ## Actuators, forcing and the case references
# Eight periodic Gaussians ($A = 1$, $\sigma = 0.8$) centred at $(i+\tfrac12)L/8$, the μ-forcing profile
# $\cos(4\pi x/L)$, and the reference profiles of cases 2 and 3.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 3.5))
xs = env1.ks.x.numpy()
for i, g in enumerate(env1.actuators.numpy()):
    axes[0].plot(xs, g, label=f"g{i+1}")
axes[0].plot(xs, env1.mu_profile.numpy(), "k--", label="cos(4πx/L)")
axes[0].set_xlabel("x"); axes[0].set_title("actuator profiles and μ-forcing shape"); axes[0].legend(ncol=3, fontsize=7)
for case in (2, 3):
    axes[1].plot(xs, KSControlEnv(num_envs=1, case=case).reference.numpy(), label=f"case {case} y_ref")
axes[1].set_xlabel("x"); axes[1].set_title("reference profiles"); axes[1].legend()
plots.save(fig, "01_actuators_forcing")

# %% [markdown]
# ## A random-action rollout in the environment
# Uniform random actions in $[-1,1]^8$ every control interval (0.2): the flow stays chaotic; the reward is
# $r = -\frac{1}{500}(\Delta x\sum y^2 + 0.1\,\Delta x\sum u^2)$, so an uncontrolled 250-step episode returns
# about −15 at μ = 0 (reference-facts).

# %%
env = KSControlEnv(num_envs=4, case=1, mu=[-0.225, 0.0, 0.1125, 0.225], seed=seed, staggered=False)
obs, info = env.reset()
g = torch.Generator().manual_seed(seed)
fields, rewards = [obs[1].clone()], []
for _ in range(250):
    obs, r, term, trunc, info = env.step(torch.rand(4, 8, generator=g) * 2 - 1)
    fields.append(info["final_obs"][1].clone())
    rewards.append(r)
ret = torch.stack(rewards).sum(0)
print("random-action episode returns:", {f"{m:+.4f}": round(v, 2) for m, v in zip(env.mu.tolist(), ret.tolist())})
fig, axes = plt.subplots(1, 2, figsize=(12, 4))
plots.spacetime(axes[0], torch.stack(fields).numpy(), env.L, env.dt_ctrl, title="random actions, μ = 0")
axes[1].plot(np.arange(1, 251) * env.dt_ctrl, torch.stack(rewards).numpy())
axes[1].set_xlabel("t"); axes[1].set_ylabel("reward per step"); axes[1].legend([f"μ={m:+.3f}" for m in env.mu.tolist()])
plots.save(fig, "01_random_rollout")

# %% [markdown]
# ## Environment throughput
# Control steps per second summed over the batch (4 solver steps each, float32). See
# `benchmarks/env_throughput.py` for the full benchmark with a per-env numpy baseline.

# %%
for B in size["tp_sizes"]:
    print(f"B = {B:5d}: {measure_throughput(B, size['tp_steps']):>10,.0f} control-steps/s")
