"""Architecture of one agent (paper §2.3, Appendix B, Table 5): :class:`HyperConfig` and its validation.

The defaults are Table 5's networks (three backbones of widths 256 → 512 → 1024, a 256-wide generated hidden
layer, 25 TQC quantiles); the cpu and smoke profiles override widths and sizes through ``agent_kwargs``
(:func:`make_hyper_config`). The layer lists :attr:`HyperConfig.actor_layers` and
:attr:`HyperConfig.critic_layers` are the generated target networks of eq. ``eq:target_fwd``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import List, Tuple

ENCODERS = ("mlp", "fourier", "kan", "concat")
PLAIN_PARTS = ("none", "actor", "critics")
CRITICS = ("tqc", "td3")
ACTOR_OUT = ("softsign", "tanh")
HIDDEN_ACT = ("relu", "silu")

#: μ̃ is scaled to roughly [-10, 10] by the environment; a uniform variable on that range has std 10/√3.
#: The KAN stem divides by this so its analytic basis normalisation (which assumes x ~ N(0, 1)) applies.
MU_TILDE_STD = 10.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class HyperConfig:
    """All architecture choices of one agent (Table 5 defaults; small widths give the CPU profile)."""

    encoder: str = "mlp"
    critic: str = "tqc"
    widths: Tuple[int, ...] = (256, 512, 1024)  # backbone stage widths; z has widths[-1] entries
    blocks_per_stage: int = 2
    n_quantiles: int = 25  # M (TQC); TD3 uses a scalar critic output
    hidden: int = 256  # target-network hidden width
    obs_dim: int = 64
    act_dim: int = 8
    fourier_features: int = 256  # mapping size of B
    fourier_sigma: float = 0.1  # frequency scale σ (not given in the paper; see README "Networks")
    kan_basis: int = 8  # K sinusoidal basis functions per ActNet layer
    kan_eps: float = 1e-5  # eps in the basis normalisation sqrt(Var + eps)
    spectral_norm: bool = True
    sn_init_iters: int = 3  # power iterations at construction (then one per training forward; σ estimate
    # reaches ≈0.91 of the true σ after 3, 0.97 after 10, 0.99 after 30 — slow MP-spectrum convergence)
    s_init_std: float = 0.01  # std of s_ℓ - 1 at init
    b_init_std: float = 0.01  # std of b_ℓ at init
    actor_out: str = "softsign"  # actor output squashing: "softsign" (paper, Algorithm 1) or "tanh"
    # hidden-layer activation of the generated actor and critics (and of concat's MLPs): "relu" (paper eq. for
    # h_ℓ) or "silu", smooth — a piecewise-linear critic resolves the nearly quadratic Q of this regulator
    # problem coarsely (plain TD3 test means, 3 seeds: ReLU −0.68, SiLU −0.53; docs/experiments.md)
    hidden_act: str = "relu"
    concat_mu_scale: float = 1.0 / MU_TILDE_STD  # concat only: μ̃ enters its MLPs as μ̃ · this (unit std)
    # share ρ of the generated W_ℓ's init std that depends on μ̃. 1 (paper): the W heads' biases start at 0, so
    # every μ̃ gets its own random network (at init the networks of μ̃ = ±10 have cosine ≈ −0.5, mlp). ρ < 1:
    # those biases start as one fan-in-correct random tensor shared by every μ̃ (std √(1−ρ²)/√fan_in) and the
    # μ̃-dependent part A z at ρ × its scale — the hypernetwork starts as nearly one network for all μ̃ (as
    # concat is) and Adam's steps on A move each μ̃'s weights ρ × as far
    mu_dependent_init: float = 1.0
    # ablation that locates a gap between the hypernetworks and concat: "actor" / "critics" makes that part
    # concat's plain MLP on [obs, μ̃] / [obs, action, μ̃] while the other stays a hypernetwork; "none" (paper)
    plain_part: str = "none"
    # hidden layers (each `hidden` wide) of the critics, generated or plain: 1 (Table 5). A deeper critic resolves
    # the nearly quadratic Q near the target more finely: with 2 the mlp hypernetwork's wide-test gap to LQR went
    # from −0.0066 to +0.0009 (docs/experiments.md, 2026-12-18, 4adc20d); each extra generated layer adds a
    # head of hidden² × z entries
    critic_hidden_layers: int = 1

    def __post_init__(self):
        def bad(name, allowed):
            raise ValueError(f"HyperConfig.{name}={getattr(self, name)!r} is invalid; allowed: {allowed}")

        if self.encoder not in ENCODERS:
            bad("encoder", "one of " + ", ".join(ENCODERS))
        if self.critic not in CRITICS:
            bad("critic", "one of " + ", ".join(CRITICS))
        w = self.widths
        if not isinstance(w, (tuple, list)) or len(w) == 0 or not all(isinstance(x, int) and x > 0 for x in w):
            bad("widths", "a non-empty tuple of positive ints, e.g. (256, 512, 1024)")
        object.__setattr__(self, "widths", tuple(w))
        for name in ("blocks_per_stage",):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                bad(name, "an int >= 0")
        for name in ("n_quantiles", "hidden", "obs_dim", "act_dim", "fourier_features", "kan_basis",
                     "critic_hidden_layers"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(name, "an int >= 1")
        if not isinstance(self.sn_init_iters, int) or self.sn_init_iters < 1:
            bad("sn_init_iters", "an int >= 1")
        for name in ("fourier_sigma", "kan_eps", "s_init_std", "b_init_std"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                bad(name, "a finite float >= 0")
        if self.fourier_sigma <= 0 or self.kan_eps <= 0:
            bad("fourier_sigma" if self.fourier_sigma <= 0 else "kan_eps", "a float > 0")
        if not isinstance(self.spectral_norm, bool):
            bad("spectral_norm", "True or False")
        if self.actor_out not in ACTOR_OUT:
            bad("actor_out", "one of " + ", ".join(ACTOR_OUT))
        if self.hidden_act not in HIDDEN_ACT:
            bad("hidden_act", "one of " + ", ".join(HIDDEN_ACT))

        def positive(v):  # a finite float > 0
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0

        if not positive(self.concat_mu_scale):
            bad("concat_mu_scale", "a finite float > 0")
        if not (positive(self.mu_dependent_init) and self.mu_dependent_init <= 1):
            bad("mu_dependent_init", "a float in (0, 1] (1: the paper's fully μ-dependent init)")
        if self.plain_part not in PLAIN_PARTS:
            bad("plain_part", "one of " + ", ".join(PLAIN_PARTS))
        if self.encoder == "concat" and self.plain_part != "none":
            bad("plain_part", "'none' with encoder 'concat' (its actor and critics are all plain already)")

    @property
    def z_dim(self) -> int:
        return self.widths[-1]

    @property
    def critic_out(self) -> int:
        return self.n_quantiles if self.critic == "tqc" else 1

    @property
    def actor_layers(self) -> List[Tuple[int, int, str]]:
        """(fan_in, fan_out, activation) per generated actor layer."""
        return [(self.obs_dim, self.hidden, self.hidden_act), (self.hidden, self.act_dim, self.actor_out)]

    @property
    def critic_layers(self) -> List[Tuple[int, int, str]]:
        """(fan_in, fan_out, activation) per generated critic layer: ``critic_hidden_layers`` hidden layers on the
        input [state, action]."""
        hidden = [(self.obs_dim + self.act_dim, self.hidden, self.hidden_act)] + [
            (self.hidden, self.hidden, self.hidden_act)] * (self.critic_hidden_layers - 1)
        return hidden + [(self.hidden, self.critic_out, "identity")]


def make_hyper_config(encoder: str = "mlp", critic: str = "tqc", **overrides) -> HyperConfig:
    """HyperConfig from keyword overrides; unknown names raise ValueError listing the allowed fields."""
    names = {f.name for f in dataclasses.fields(HyperConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown HyperConfig field(s) {unknown}; allowed: {sorted(names - {'encoder', 'critic'})}")
    return HyperConfig(encoder=encoder, critic=critic, **overrides)
