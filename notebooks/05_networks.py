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
# # 05 — Networks: hypernetwork encoders, parameter counts and initialisation
#
# This notebook reproduces the network side of *hyperFastRL* (§2.3 "Hypernetwork and its Variants",
# Appendix A and Appendix B) from the live models in `hfrl.agents`:
#
# 1. **Table 5** — trainable / non-trainable parameters of the three hypernetwork agents (MLP, Fourier, KAN),
#    ours beside the paper's;
# 2. the network-related rows of **Table 4** (shared hyperparameters) from the configuration objects;
# 3. a **schematic** of the three encoders;
# 4. the **statistics of the generated target weights at initialisation** as a function of μ̃ — the check that
#    spectral normalisation does not destroy the fan-in-correct scale (reference-facts, "Initialisation
#    warning").
#
# Every agent holds three separate hypernetworks (actor, critic 1, critic 2). Each maps the scalar μ̃ (μ scaled
# to about [−10, 10]) to z ∈ R¹⁰²⁴ and z to every (W_ℓ, b_ℓ, s_ℓ) of a small target network
# (actor 64→256→8, critic 72→256→25), which then computes h_ℓ = σ_ℓ(s_ℓ ⊙ (W_ℓ h_{ℓ−1}) + b_ℓ).

# %% tags=["parameters"]
profile = "auto"

# %%
import csv
import math
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from hfrl.agents import critics
import hfrl.agents as hypernet  # noqa: E402
from hfrl.experiments.paths import figures_dir, notebook_profile  # noqa: E402

profile = notebook_profile(profile)
FIG = figures_dir()
torch.manual_seed(0)
print("profile:", profile)

# %% [markdown]
# ## Table 5 — parameter counts from the live models
#
# Building the full-size agents is cheap (a few seconds), so every profile counts the real Table 5 models.
# Non-trainable parameters are frozen tensors plus constant buffers (the Fourier map's B and σ); the spectral
# normalisation power-iteration vectors are optimiser state, not model parameters (as in `torch`'s own
# `spectral_norm`).

# %%
agents = {}
rows = []
for enc in ("mlp", "fourier", "kan"):
    t0 = time.perf_counter()
    agents[enc] = hypernet.build_agent(enc, "tqc")
    c = hypernet.count_parameters(agents[enc])
    paper_tr, paper_nt = hypernet.PAPER_PARAM_COUNTS[enc]
    rows.append(dict(encoder=enc, trainable=c["trainable"], non_trainable=c["non_trainable"], total=c["total"],
                     paper_trainable=paper_tr, paper_non_trainable=paper_nt, paper_total=paper_tr + paper_nt,
                     difference=c["total"] - (paper_tr + paper_nt)))
    print(f"built {enc} in {time.perf_counter() - t0:.1f} s")
concat = hypernet.count_parameters(hypernet.build_agent("concat", "tqc"))
rows.append(dict(encoder="concat (baseline)", trainable=concat["trainable"], non_trainable=0,
                 total=concat["total"], paper_trainable="", paper_non_trainable="", paper_total="", difference=""))

with open(FIG / "05_param_counts.csv", "w", newline="") as fh:
    writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)

cfg = agents["mlp"].config
print("actor layers :", " → ".join(str(d) for d in [cfg.actor_layers[0][0]] + [o for _, o, _ in cfg.actor_layers]))
print("critic layers:", " → ".join(str(d) for d in [cfg.critic_layers[0][0]] + [o for _, o, _ in cfg.critic_layers]))
print(f"{'encoder':18s} {'trainable':>12s} {'non-train':>9s} {'total':>12s} | {'paper total':>12s} {'diff':>10s}")
for r in rows:
    pt = f"{r['paper_total']:,}" if r["paper_total"] != "" else "—"
    df = f"{r['difference']:+,}" if r["difference"] != "" else ""
    print(f"{r['encoder']:18s} {r['trainable']:12,} {r['non_trainable']:9,} {r['total']:12,} | {pt:>12s} {df:>10s}")

# %% [markdown]
# MLP and Fourier match the paper exactly (the layout of `reference-facts.md`: three backbones of
# 6,173,184 parameters — 6,304,256 with the 513-wide Fourier input layer — plus affine heads
# 1025 × 69,748 = 71,491,700; the Fourier map adds 3 × (256 + 1) frozen constants).
#
# The KAN count differs from 95,975,322. Our KAN is a literal reading of §2.3: every ActNet layer
# d → m has Λ (d·m), β (K·m), ω and φ (K each), a learnable w0, and the linear residual W_lin h + b
# (d·m + m); the backbone is ActLayer(1→256), two pre-LayerNorm ActNet residual blocks per stage,
# LayerNorm per stage, ActLayer transitions 256→512→1024, with K = 8. The heads are sinusoidal KAN maps in a
# shared-basis form (Λ 1024×size with its bias, plus an input-indexed β of 1024×K per head, one basis per
# hypernetwork), which keeps them as cheap as the affine heads; a head with output-indexed β would cost
# K GEMMs of head size. The paper gives neither K nor the block layout, and no decomposition of its number
# is known (reference-facts); ours is within 4 % of it, and the gap is entirely in the unspecified backbone.

# %%
kan_parts = {
    name: sum(p.numel() for p in mod.parameters())
    for name, mod in [("backbones (3)", torch.nn.ModuleList([agents["kan"].actor_hyper.encoder]
                                                          + [h.encoder for h in agents["kan"].critic_hypers])),
                      ("heads (3)", torch.nn.ModuleList([agents["kan"].actor_hyper.heads]
                                                      + [h.heads for h in agents["kan"].critic_hypers]))]
}
for k, v in kan_parts.items():
    print(f"KAN {k:14s} {v:12,}")
print(f"paper − ours = {hypernet.PAPER_PARAM_COUNTS['kan'][0] - sum(kan_parts.values()):,}")

# %% [markdown]
# ## Table 4 — network-related shared hyperparameters (from the configuration)
#
# The training-protocol rows of Table 4 (environments, buffer, learning rates, τ, γ, ...) belong to the
# trainer's configuration; here are the rows that the network and loss code own.

# %%
import inspect  # noqa: E402

qh = inspect.signature(critics.quantile_huber_loss).parameters
tq = inspect.signature(critics.tqc_target).parameters
table4 = [
    ("Quantile atoms (M)", cfg.n_quantiles, "HyperConfig.n_quantiles"),
    ("Top-d drop", tq["top_drop"].default, "critics.tqc_target(top_drop)"),
    ("Huber κ", qh["kappa"].default, "critics.quantile_huber_loss(kappa)"),
    ("Target hidden width", cfg.hidden, "HyperConfig.hidden"),
    ("Hypernet widths", "→".join(map(str, cfg.widths)), "HyperConfig.widths"),
    ("Residual blocks / stage", cfg.blocks_per_stage, "HyperConfig.blocks_per_stage"),
    ("Fourier mapping size", cfg.fourier_features, "HyperConfig.fourier_features"),
    ("Fourier σ (our choice)", cfg.fourier_sigma, "HyperConfig.fourier_sigma"),
    ("KAN basis size K (our choice)", cfg.kan_basis, "HyperConfig.kan_basis"),
    ("Spectral norm", cfg.spectral_norm, "HyperConfig.spectral_norm"),
]
for name, value, src in table4:
    print(f"{name:32s} {str(value):16s} {src}")

# %% [markdown]
# ## Encoder structures
#
# Left to right: the MLP ResNet encoder (affine heads), the Fourier encoder (frozen random Fourier features in
# front of the same ResNet), and the KAN-ResNet with ActNet blocks and sinusoidal heads. All three end in
# z ∈ R¹⁰²⁴ (LayerNorm), from which one head per generated tensor produces (W_ℓ, b_ℓ, s_ℓ = 1 + head_s(z)).

# %%
def draw_column(ax, x, boxes, title):
    ax.text(x, 10.6, title, ha="center", va="bottom", fontsize=11, weight="bold")
    y = 10.0
    for label, color in boxes:
        ax.add_patch(plt.Rectangle((x - 1.35, y - 0.62), 2.7, 0.62, facecolor=color, edgecolor="k", lw=0.8))
        ax.text(x, y - 0.31, label, ha="center", va="center", fontsize=7.5)
        if label != boxes[-1][0]:
            ax.annotate("", xy=(x, y - 0.85), xytext=(x, y - 0.62), arrowprops=dict(arrowstyle="->", lw=0.8))
        y -= 0.85


lin, res, ln, rff, act, head = "#cfe3ff", "#ffe2b8", "#e6e6e6", "#d7f5d0", "#f6d0f0", "#ffd0d0"
mlp_boxes = [("μ̃ (scalar)", "white"), ("SN Linear 1→256", lin), ("2× ResBlock 256", res), ("LayerNorm 256", ln),
             ("SN Linear 256→512", lin), ("2× ResBlock 512", res), ("LayerNorm 512", ln),
             ("SN Linear 512→1024", lin), ("2× ResBlock 1024", res), ("LayerNorm → z ∈ R¹⁰²⁴", ln),
             ("SN affine heads (W, b, s)", head)]
fourier_boxes = [("μ̃ (scalar)", "white"), ("γ = [μ̃, sin 2πσBμ̃, cos 2πσBμ̃]", rff), ("(B, σ frozen; 1→513)", rff),
                 ("SN Linear 513→256", lin), ("2× ResBlock 256 … ", res), ("… 512 … 1024 (as MLP)", res),
                 ("LayerNorm → z ∈ R¹⁰²⁴", ln), ("SN affine heads (W, b, s)", head)]
kan_boxes = [("μ̃ / (10/√3)", "white"), ("ActLayer 1→256", act), ("2× [x + ActLayer(LN x)] 256", act),
             ("LayerNorm 256", ln), ("ActLayer 256→512", act), ("2× [x + ActLayer(LN x)] 512", act),
             ("LayerNorm 512", ln), ("ActLayer 512→1024", act), ("2× [x + ActLayer(LN x)] 1024", act),
             ("LayerNorm → z ∈ R¹⁰²⁴", ln), ("sinusoidal KAN heads", head)]
fig, ax = plt.subplots(figsize=(12, 7.5))
for x, boxes, title in [(2, mlp_boxes, "MLP"), (6, fourier_boxes, "Fourier"), (10, kan_boxes, "KAN (ActNet)")]:
    draw_column(ax, x, boxes, title)
ax.text(6, 0.15, "ActLayer: h' = Σ_k β_k ⊙ (ψ̂_k(h) Λ) + W_lin h + b,   ψ_k(x) = sin(ω_k w0 x + φ_k), "
        "ψ̂ = (ψ − E ψ)/√(Var ψ + ε)\nResBlock: x + SNLinear(ReLU(SNLinear(ReLU x)))   "
        "·   generated layer: h_ℓ = σ(s_ℓ ⊙ (W_ℓ h_{ℓ−1}) + b_ℓ)", ha="center", fontsize=8)
ax.set_xlim(0, 12)
ax.set_ylim(-0.2, 11.2)
ax.axis("off")
fig.tight_layout()
fig.savefig(FIG / "05_encoder_schematic.png", dpi=130)
plt.close(fig)

# %% [markdown]
# ## Generated weights at initialisation versus μ̃
#
# For μ ∈ [−0.25, 0.25] (μ̃ ∈ [−11.2, 11.2]) we generate the actor and critic weights and plot
# std(W_ℓ)·√fan_in (should be ≈ 1), max |s_ℓ − 1| (should be ≪ 0.1) and max |b_ℓ| (≈ 0) per layer. A fixed,
# shape-derived gain after the spectral normalisation of each head gives this; without it the second actor
# layer would start about 6× too large and s would have std ≈ 0.7.

# %%
n_mu = 15 if profile == "smoke" else 81
mu_t = torch.linspace(-11.2, 11.2, n_mu)
fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
colors = {"mlp": "C0", "fourier": "C1", "kan": "C2"}
styles = {("actor", 0): "-", ("actor", 1): "--", ("critic1", 0): ":", ("critic1", 1): "-."}
summary = []
for enc, agent in agents.items():
    with torch.no_grad():
        nets = {"actor": agent.actor_weights(mu_t), "critic1": agent.critic_weights(mu_t)[0]}
    for net, w in nets.items():
        for li, (W, b, s) in enumerate(w.layers):
            ratio = W.flatten(1).std(1) * math.sqrt(W.shape[-1])
            kw = dict(color=colors[enc], ls=styles[(net, li)], lw=1.2, label=f"{enc} {net} W{li + 1}")
            axes[0].plot(mu_t, ratio, **kw)
            axes[1].plot(mu_t, (s - 1).abs().amax(1), **kw)
            axes[2].plot(mu_t, b.abs().amax(1), **kw)
            summary.append((enc, net, li + 1, float(ratio.min()), float(ratio.max()), float((s - 1).abs().max()),
                            float(b.abs().max())))
axes[0].axhline(1, color="k", lw=0.6)
axes[0].set_ylim(0, 2)
axes[0].set_title("std(W_ℓ)·√fan_in")
axes[1].set_title("max |s_ℓ − 1|")
axes[2].set_title("max |b_ℓ|")
for a in axes:
    a.set_xlabel("μ̃")
axes[2].legend(fontsize=6, ncol=2)
fig.tight_layout()
fig.savefig(FIG / "05_init_weight_stats.png", dpi=130)
plt.close(fig)
for row in summary:
    print("{:8s} {:8s} W{}  std·√fan_in ∈ [{:.2f}, {:.2f}]  max|s−1| = {:.3f}  max|b| = {:.3f}".format(*row))

# %% [markdown]
# ## Grouped unique-μ compute equals the per-sample computation
#
# The hypernetworks run on the unique μ̃ of a batch only and the target networks are applied per group. A small
# float64 check against the naive per-sample path (hypernetwork on every sample's μ̃, one weight copy per
# sample) — the same property the test-suite asserts.

# %%
small = hypernet.build_agent("mlp", "tqc", dtype=torch.float64, widths=(32, 64), hidden=32).eval()
B = 64
mu_b = torch.linspace(-10, 10, 5, dtype=torch.float64)[torch.randint(0, 5, (B,))]
obs = torch.randn(B, 64, dtype=torch.float64)
with torch.no_grad():
    grouped = small.act(obs, mu_b)
    naive = hypernet.naive_per_sample(small, obs, mu_b, "actor")
print(f"unique μ̃ in batch: {torch.unique(mu_b).numel()}, max |grouped − naive| = {(grouped - naive).abs().max():.2e}")
