"""The three hypernetwork encoders μ̃ → z (paper §2.3 "Hypernetwork and its Variants", Appendix B, Table 5).

* ``mlp`` (:class:`MLPEncoder`): residual MLP 1 -> 256 -> 512 -> 1024, two residual blocks
  (ReLU-Linear-ReLU-Linear + skip) and a LayerNorm per stage, spectral normalisation on every linear layer.
* ``fourier`` (:class:`FourierEncoder`): γ(μ̃) = [μ̃, sin(2πσBμ̃), cos(2πσBμ̃)] (the equation for γ in §2.3) with
  frozen buffers B (256) and σ, then the same ResNet with first layer 513 -> 256.
* ``kan`` (:class:`KANEncoder`): ActNet layers (Guilhoto & Perdikaris 2024) as §2.3 writes them: shared
  sinusoidal basis ψ_k(x) = sin(ω_k w0_ℓ x + φ_k) with learnable ω, φ, per-layer w0_ℓ, closed-form Gaussian
  mean/variance normalisation, mixing h' = Σ_k β_k ⊙ (ψ̂_k(h) Λ) + W_lin h + b, LayerNorm in the backbone.

Each maps a (U,) or (U, 1) tensor of unique μ̃ to z of shape (U, widths[-1]).
"""

from __future__ import annotations

import math
from typing import List

import torch
import torch.nn as nn

from hfrl.agents.hyperconfig import MU_TILDE_STD, HyperConfig
from hfrl.agents.layers import ResBlock, SNLinear


def _as_column(mu: torch.Tensor) -> torch.Tensor:
    if mu.dim() == 2 and mu.shape[1] == 1:
        return mu
    if mu.dim() == 1:
        return mu[:, None]
    raise ValueError(f"mu_tilde must have shape (U,) or (U, 1), got {tuple(mu.shape)}")


class MLPEncoder(nn.Module):
    """Linear(in→w0); per stage: blocks, LayerNorm(w_i), Linear(w_i→w_{i+1}) between stages."""

    def __init__(self, cfg: HyperConfig, in_features: int = 1):
        super().__init__()
        w, sn, it = cfg.widths, cfg.spectral_norm, cfg.sn_init_iters
        layers: List[nn.Module] = [SNLinear(in_features, w[0], sn=sn, init_iters=it)]
        for i, width in enumerate(w):
            layers += [ResBlock(width, sn, it) for _ in range(cfg.blocks_per_stage)]
            layers.append(nn.LayerNorm(width))
            if i + 1 < len(w):
                layers.append(SNLinear(width, w[i + 1], sn=sn, init_iters=it))
        self.net = nn.Sequential(*layers)
        self.in_features = in_features

    def forward(self, x):
        return self.net(_as_column(x) if self.in_features == 1 else x)


class FourierEncoder(nn.Module):
    """γ(μ̃) = [μ̃, sin(2πσBμ̃), cos(2πσBμ̃)] with frozen buffers B ~ N(0,1) and σ, then the MLP ResNet."""

    def __init__(self, cfg: HyperConfig):
        super().__init__()
        self.register_buffer("fourier_B", torch.randn(cfg.fourier_features))
        self.register_buffer("fourier_sigma", torch.tensor(float(cfg.fourier_sigma)))
        self.resnet = MLPEncoder(cfg, in_features=1 + 2 * cfg.fourier_features)

    def features(self, mu):
        mu = _as_column(mu)
        ang = (2 * math.pi) * self.fourier_sigma * mu * self.fourier_B[None, :]
        return torch.cat([mu, torch.sin(ang), torch.cos(ang)], dim=1)

    def forward(self, mu):
        return self.resnet(self.features(mu))


class SinusoidalBasis(nn.Module):
    """ψ̂_k(x) = (sin(ω_k w0 x + φ_k) − E[ψ_k]) / sqrt(Var[ψ_k] + eps), moments for x ~ N(0, 1) (§2.3)."""

    def __init__(self, K: int, eps: float, w0: float = 1.0):
        super().__init__()
        self.omega = nn.Parameter(torch.randn(K))  # ActNet init: ω ~ N(0, 1), φ = 0
        self.phase = nn.Parameter(torch.zeros(K))
        self.w0 = nn.Parameter(torch.tensor(float(w0)))  # learnable per-layer scale (paper's change to ActNet)
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (U, d) -> (U, K, d)
        w = self.omega * self.w0
        mean = torch.exp(-0.5 * w * w) * torch.sin(self.phase)
        var = 0.5 - 0.5 * torch.exp(-2 * w * w) * torch.cos(2 * self.phase) - mean * mean
        arg = w[None, :, None] * x[:, None, :] + self.phase[None, :, None]
        return (torch.sin(arg) - mean[None, :, None]) * torch.rsqrt(var + self.eps)[None, :, None]


class ActLayer(nn.Module):
    """h' = Σ_k β_k ⊙ (ψ̂_k(h) Λ) + W_lin h + b  (ActNet layer of §2.3; β ∈ R^{K×m}, Λ ∈ R^{d×m})."""

    def __init__(self, d: int, m: int, cfg: HyperConfig):
        super().__init__()
        K = cfg.kan_basis
        self.basis = SinusoidalBasis(K, cfg.kan_eps)
        a, c = math.sqrt(3.0 / K), math.sqrt(3.0 / d)  # ActNet uniform init: unit-variance output
        self.beta = nn.Parameter(torch.empty(K, m).uniform_(-a, a))
        self.lam = nn.Parameter(torch.empty(d, m).uniform_(-c, c))
        self.lin = SNLinear(d, m, sn=cfg.spectral_norm, init_iters=cfg.sn_init_iters)  # W_lin h + b

    def forward(self, h):
        t = torch.matmul(self.basis(h), self.lam)  # (U, K, m)
        return (t * self.beta[None]).sum(1) + self.lin(h)


class KANEncoder(nn.Module):
    """KAN-ResNet: ActLayer(1→w0); per stage: blocks h + ActLayer(LN(h)), LN(w_i), ActLayer(w_i→w_{i+1})."""

    def __init__(self, cfg: HyperConfig):
        super().__init__()
        w = cfg.widths
        self.stem = ActLayer(1, w[0], cfg)
        self.stages = nn.ModuleList()
        for i, width in enumerate(w):
            st = nn.Module()
            st.block_norms = nn.ModuleList(nn.LayerNorm(width) for _ in range(cfg.blocks_per_stage))
            st.blocks = nn.ModuleList(ActLayer(width, width, cfg) for _ in range(cfg.blocks_per_stage))
            st.norm = nn.LayerNorm(width)
            st.up = ActLayer(width, w[i + 1], cfg) if i + 1 < len(w) else None
            self.stages.append(st)

    def forward(self, mu):
        h = self.stem(_as_column(mu) / MU_TILDE_STD)  # unit-variance input for the analytic normalisation
        for st in self.stages:
            for ln, blk in zip(st.block_norms, st.blocks):
                h = h + blk(ln(h))
            h = st.norm(h)
            if st.up is not None:
                h = st.up(h)
        return h
