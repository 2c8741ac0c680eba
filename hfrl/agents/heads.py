"""Weight generation of the hypernetworks (paper §2.3 eq. ``eq:hypernet``, Appendix B): heads z → (W_ℓ, b_ℓ, s_ℓ).

A :class:`HyperNetwork` is ``encoder(μ̃) -> z -> heads``, run on the U unique μ̃ of a batch only; it returns the
:class:`GroupedWeights` of one generated target network, with ``s_ℓ = 1 + head_s(z)``.

Initialisation: spectral normalisation divides every head matrix by its top singular value, which overwrites
the head's init scale (reference-facts "Initialisation warning"). Each head therefore carries a fixed,
shape-derived gain so the generated weights start fan-in-correct: std(W_ℓ) ≈ 1/√fan_in, s_ℓ ≈ 1 ± 0.01,
b_ℓ ≈ 0 ± 0.01 (head biases start at zero). ``mu_dependent_init`` ρ < 1 (not in the paper) starts the W heads'
biases as a shared random W and scales the μ-dependent part by ρ, so every μ̃ starts from nearly the same network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import torch
import torch.nn as nn

from hfrl.agents.encoders import FourierEncoder, KANEncoder, MLPEncoder, SinusoidalBasis
from hfrl.agents.hyperconfig import HyperConfig
from hfrl.agents.layers import SNLinear


@dataclass
class GroupedWeights:
    """Generated weights of one target network for U unique μ̃ values (sorted ascending).

    ``layers[ℓ] = (W (U, out, in), b (U, out), s (U, out))``; sample i uses group ``index_of(mu_i)``.
    """

    mu: torch.Tensor
    layers: List[Tuple[torch.Tensor, torch.Tensor, torch.Tensor]]

    def detach(self) -> "GroupedWeights":
        return GroupedWeights(self.mu, [tuple(t.detach() for t in layer) for layer in self.layers])

    def index_of(self, mu_tilde: torch.Tensor) -> torch.Tensor:
        """Group index per sample; ValueError if a μ̃ was not generated."""
        mu_tilde = mu_tilde.reshape(-1).to(device=self.mu.device, dtype=self.mu.dtype)
        idx = torch.searchsorted(self.mu, mu_tilde).clamp_(max=self.mu.numel() - 1)
        if not torch.equal(self.mu[idx], mu_tilde):
            raise ValueError("mu_tilde contains values for which no weights were generated; "
                             "pass weights generated for (a superset of) torch.unique(mu_tilde)")
        return idx

    def n_params(self) -> int:
        return sum(W[0].numel() + b[0].numel() + s[0].numel() for W, b, s in self.layers)


class AffineHeads(nn.Module):
    """One affine SN head per generated tensor (vec W_ℓ, b_ℓ, s_ℓ = 1 + A z + c); Appendix B."""

    def __init__(self, layers: Sequence[Tuple[int, int, str]], cfg: HyperConfig):
        super().__init__()
        n, sn, it = cfg.z_dim, cfg.spectral_norm, cfg.sn_init_iters
        self.shapes = [(i, o) for i, o, _ in layers]
        self.heads = nn.ModuleList()
        rho = cfg.mu_dependent_init
        for fi, fo, _ in layers:
            g = 1.0 / math.sqrt(fi)  # std of the generated W: fan-in-correct
            shared_std = None if rho == 1 else math.sqrt(1.0 - rho * rho) * g  # std of the μ-shared part
            self.heads.append(SNLinear(n, fo * fi, sn=sn, init_iters=it, out_std=rho * g, zero_bias=True,
                                       bias_std=shared_std))
            self.heads.append(SNLinear(n, fo, sn=sn, init_iters=it, out_std=cfg.b_init_std, zero_bias=True))
            self.heads.append(SNLinear(n, fo, sn=sn, init_iters=it, out_std=cfg.s_init_std, zero_bias=True))

    def head_inputs(self, z):
        return [z] * len(self.heads)

    def forward(self, z):
        xs = self.head_inputs(z)
        out = []
        for li, (fi, fo) in enumerate(self.shapes):
            i = 3 * li  # the W, b and s heads of layer li
            W = self.heads[i](xs[i]).view(-1, fo, fi)
            b = self.heads[i + 1](xs[i + 1])
            out.append((W, b, 1.0 + self.heads[i + 2](xs[i + 2])))
        return out


class KANHeads(AffineHeads):
    """Sinusoidal KAN heads in shared-basis ActNet form.

    A full ActNet head 1024 → m with output-indexed β (Σ_k β_{k,i} Σ_j Λ_{ij} ψ̂_k(z_j)) costs K GEMMs of the
    affine-head size (K × 71.5M MACs per μ̃); instead each head's edge function is φ_ij(t) = Λ_ij φ_j(t) with
    φ_j(t) = Σ_k β_{jk} ψ̂_k(t): input-indexed β (1024 × K per head) over one basis (ω, φ, w0) shared by all
    heads of a hypernetwork, then the spectral-normalised mixing Λ (+ bias). Still sinusoidal (not affine in
    z), and costs one head-size GEMM like the affine heads.
    """

    def __init__(self, layers, cfg: HyperConfig):
        super().__init__(layers, cfg)
        K, n = cfg.kan_basis, cfg.z_dim
        self.basis = SinusoidalBasis(K, cfg.kan_eps)
        a = math.sqrt(3.0 / K)  # unit-variance φ_j at init
        self.betas = nn.ParameterList(nn.Parameter(torch.empty(n, K).uniform_(-a, a)) for _ in self.heads)

    def head_inputs(self, z):
        psi = self.basis(z)  # (U, K, n) — z is LayerNorm output, ≈ N(0, 1) per entry
        return [torch.einsum("ukn,nk->un", psi, beta) for beta in self.betas]


class HyperNetwork(nn.Module):
    """encoder(μ̃) → z → heads → :class:`GroupedWeights` of one generated target network (eq. ``eq:hypernet``)."""

    def __init__(self, layers: Sequence[Tuple[int, int, str]], cfg: HyperConfig):
        super().__init__()
        self.layer_spec = list(layers)
        if cfg.encoder == "mlp":
            self.encoder = MLPEncoder(cfg)
        elif cfg.encoder == "fourier":
            self.encoder = FourierEncoder(cfg)
        elif cfg.encoder == "kan":
            self.encoder = KANEncoder(cfg)
        else:
            raise ValueError(f"encoder must be one of mlp, fourier, kan for a HyperNetwork, got {cfg.encoder!r}")
        self.heads = (KANHeads if cfg.encoder == "kan" else AffineHeads)(layers, cfg)

    def forward(self, mu_unique: torch.Tensor) -> GroupedWeights:
        ref = next(self.parameters())
        mu = mu_unique
        if mu.dim() != 1 or mu.device != ref.device or mu.dtype != ref.dtype:  # μ̃ may come as float32 / other device
            mu = mu.reshape(-1).to(device=ref.device, dtype=ref.dtype)
        # the μ̃ tensor itself is kept (not a copy or view), so identity checks downstream skip comparisons
        return GroupedWeights(mu, self.heads(self.encoder(mu)))
