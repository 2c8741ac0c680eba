"""Hypernetwork actor–critic of *hyperFastRL* (paper §2.3 "Hypernetwork and its Variants", Appendix B).

Three separate hypernetworks (actor, critic 1, critic 2), each ``encoder(μ̃) -> z -> heads`` producing every
``(W_ℓ, b_ℓ, s_ℓ)`` of its generated target network (paper eq. ``eq:hypernet``), with ``s_ℓ = 1 + head_s(z)``.
The generated networks apply ``h_ℓ = σ_ℓ(s_ℓ ⊙ (W_ℓ h_{ℓ-1}) + b_ℓ)`` (eq. ``eq:target_fwd``; ReLU hidden,
softsign at the actor output, identity at the critic output):

* actor  64 -> 256 -> 8 (softsign, actions in [-1, 1]);
* critic 72 -> 256 -> 25 quantiles (TQC) or -> 1 (TD3); input = [state (64), action (8)].

Encoders (Appendix B, Table 5):

* ``mlp``: residual MLP 1 -> 256 -> 512 -> 1024, two residual blocks (ReLU-Linear-ReLU-Linear + skip) and a
  LayerNorm per stage, spectral normalisation (Miyato et al. 2018) on every linear layer, affine heads.
* ``fourier``: γ(μ̃) = [μ̃, sin(2πσBμ̃), cos(2πσBμ̃)] (eq. for γ in §2.3) with frozen buffers B (256) and σ,
  then the same ResNet with first layer 513 -> 256.
* ``kan``: ActNet layers (Guilhoto & Perdikaris 2024) as §2.3 writes them: shared sinusoidal basis
  ψ_k(x) = sin(ω_k w0_ℓ x + φ_k) with learnable ω, φ, per-layer w0_ℓ, closed-form Gaussian mean/variance
  normalisation, mixing h' = Σ_k β_k ⊙ (ψ̂_k(h) Λ) + W_lin h + b, LayerNorm in the backbone; the heads are
  sinusoidal KAN maps (see :class:`KANHeads` for the tractable shared-basis form and why).
* ``concat``: non-hypernetwork baseline, plain MLPs with μ̃ (scaled to unit std, ``concat_mu_scale``)
  concatenated to the input (65 -> 256 -> 8, 73 -> 256 -> M), same public methods.

Unique-μ optimisation (eq. ``eq:unique_weight``): the hypernetworks run on the U unique μ̃ of a batch only;
the generated networks are applied per group of samples sharing a μ̃ (samples sorted by group, one small GEMM
per group and layer), so no per-sample weight tensor (B × 70k floats) is ever built. Memory O(U·P + B·width).

Initialisation: spectral normalisation divides every head matrix by its top singular value, which overwrites
the head's init scale (reference-facts "Initialisation warning"). Each head therefore carries a fixed,
shape-derived gain so the generated weights start fan-in-correct: std(W_ℓ) ≈ 1/√fan_in, s_ℓ ≈ 1 ± 0.01,
b_ℓ ≈ 0 ± 0.01 (head biases start at zero). ``mu_dependent_init`` ρ < 1 (not in the paper) starts the W heads'
biases as a shared random W and scales the μ-dependent part by ρ, so every μ̃ starts from nearly the same network.
``init_gain`` scales the generated W's init std (1 = fan-in-correct). Ablations, not in the paper, all off by
default: ``plain_part`` ("actor" / "critics" become concat's plain MLPs), ``critic_mu_input``, ``mu_dependent_lr``
and the critics' own ``critic_mu_dependent_init`` / ``_lr`` / ``_eps`` / ``_on``, ``critic_scale_heads``,
``critic_shared_hidden`` / ``critic_hidden_rank``, ``actor_skip`` and ``critic_action_gain`` (see :class:`HyperConfig`; README "What we
tried", sessions 9–11 and 21, notebook 06).

How the trainer should call it (generate once per update):
    mu_u = torch.unique(mu)                         # or pass the batch; methods accept any subset of mu_u
    with torch.no_grad():
        tw_a = target.actor_weights(mu_u); tw_c = target.critic_weights(mu_u)
        a2 = target.act(next_obs, mu, tw_a) (+ smoothing noise)
        y  = critics.tqc_target(target.q_values(next_obs, a2, mu, tw_c), r_n, disc_n, d)
    cw = agent.critic_weights(mu_u)                 # one hypernet pass (+ one SN power iteration) per critic
    loss = critics.quantile_huber_loss(agent.q_values(obs, act, mu, cw), y)   -> critic step
    aw = agent.actor_weights(mu_u)                  # one actor-hypernet pass per actor update
    q1 = agent.q1(obs, agent.act(obs, mu, aw), mu, [w.detach() for w in cw])  # reuse critic weights
    critics.actor_loss(q1)                           -> actor step;  polyak_update(target, agent, tau)
Spectral-norm power iterations run only in a forward with grad enabled in training mode, i.e. exactly once per
``*_weights`` call of the online agent; ``no_grad`` calls (targets, rollouts) reuse the stored vector.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Iterator, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

from hfrl.paper import TABLE5

ENCODERS = ("mlp", "fourier", "kan", "concat")
PLAIN_PARTS = ("none", "actor", "critics")
CRITICS = ("tqc", "td3")
ACTOR_OUT = ("softsign", "tanh")
HIDDEN_ACT = ("relu", "silu")

#: μ̃ is scaled to roughly [-10, 10] by the environment; a uniform variable on that range has std 10/√3.
#: The KAN stem divides by this so its analytic basis normalisation (which assumes x ~ N(0, 1)) applies.
MU_TILDE_STD = 10.0 / math.sqrt(3.0)

#: Paper Table 5 (trainable, non-trainable) counted over the three hypernetworks.
PAPER_PARAM_COUNTS = TABLE5  # kept under this name for notebook 05


# --------------------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------------------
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
    # problem coarsely (plain TD3 test means, 3 seeds: ReLU −0.68, SiLU −0.53; docs/what-we-tried.md)
    hidden_act: str = "relu"
    concat_mu_scale: float = 1.0 / MU_TILDE_STD  # concat only: μ̃ enters its MLPs as μ̃ · this (unit std)
    # share ρ of the generated W_ℓ's init std that depends on μ̃. 1 (paper): the W heads' biases start at 0, so
    # every μ̃ gets its own random network (at init the networks of μ̃ = ±10 have cosine ≈ −0.5, mlp). ρ < 1:
    # those biases start as one fan-in-correct random tensor shared by every μ̃ (std √(1−ρ²)/√fan_in) and the
    # μ̃-dependent part A z at ρ × its scale — the hypernetwork starts as nearly one network for all μ̃ (as
    # concat is) and Adam's steps on A move each μ̃'s weights ρ × as far
    mu_dependent_init: float = 1.0
    # ρ of the two critic hypernetworks only (None: ``mu_dependent_init``). With spectral normalisation the head's
    # gain is fixed, so ρ keeps scaling the μ̃-dependent part after init too (rms ≲ ρ/√fan_in at ‖z‖ = √n; the
    # encoder's LayerNorm gain can still grow ‖z‖: 4 % of W at ρ 0.01 after a cpu run, README session 10)
    critic_mu_dependent_init: Optional[float] = None
    # False: the critic hypernetworks generate no s_ℓ (s_ℓ ≡ 1, h_ℓ = σ(W_ℓ h + b_ℓ)), as a plain critic has none
    critic_scale_heads: bool = True
    # std of the generated W_ℓ at init in units of 1/√fan_in: 1 (fan-in-correct, reference-facts); 1/√3 is
    # torch's nn.Linear default, which concat's plain MLPs use
    init_gain: float = 1.0
    # factor on the action columns of every critic's input ([obs, c·a]; 1 = the paper): the action's share of the
    # first layer's input and of its Adam steps grows by c, so Q can follow the action more finely (not in the paper)
    critic_action_gain: float = 1.0
    # the generated critics also take μ̃ (× concat_mu_scale) as an input, as concat's critics do: Q can then
    # vary with μ̃ through one input column, not only through the generated weights (not in the paper)
    critic_mu_input: bool = False
    # ablation that locates a gap between the hypernetworks and concat: "actor" / "critics" makes that part
    # concat's plain MLP on [obs, μ̃] / [obs, action, μ̃] while the other stays a hypernetwork; "none" (paper)
    plain_part: str = "none"
    # learning-rate multiplier of the parameters through which the generated weights depend on μ̃ (encoder, head
    # matrices A, KAN β and basis); the heads' biases c — the part every μ̃ shares — keep the full lr. 1 (paper):
    # one lr for all. Adam moves every entry of A by ≈ lr per step, so each μ̃'s generated weights move
    # gain/σ · lr · Σ|z| ≈ 10 × as far as a concat weight (session 8)
    mu_dependent_lr: float = 1.0
    # k of the two critic hypernetworks only (None: ``mu_dependent_lr``)
    critic_mu_dependent_lr: Optional[float] = None
    # Adam's ε for the critics' μ̃-dependent parameters (the group of ``critic_mu_dependent_lr``; None: AdamW's
    # 1e-8). Their gradients are ≈ 10⁻⁵ rms and mostly noise (|m|/√v ≈ 0.3), which Adam's normalisation turns
    # into full-size steps; an ε near that scale makes small gradients take small steps (README session 10)
    critic_mu_dependent_eps: Optional[float] = None
    # which of the critics' μ̃-dependent parameters take ``critic_mu_dependent_lr`` / ``_eps``: "all" (encoder and
    # head matrices), "encoder" (the encoder only: z(μ̃) learns slowly, the heads' A at the full lr) or "heads"
    critic_mu_dependent_on: str = "all"
    # hidden layers (each `hidden` wide) of the critics, generated or plain: 1 (Table 5). A deeper critic resolves
    # the nearly quadratic Q near the target more finely: with 2 the mlp hypernetwork's wide-test gap to LQR went
    # from −0.0066 to +0.0009 (README session 17); each extra generated layer adds a head of hidden² × z entries
    critic_hidden_layers: int = 1
    # True: the critics' hidden-to-hidden layers (critic_hidden_layers ≥ 2) keep one W_ℓ shared by every μ̃ (a
    # plain parameter in place of the hidden² × z head) while b_ℓ and s_ℓ stay generated, so μ̃ acts on those
    # layers through a per-neuron scale and shift only (not in the paper; removes ≈ 2/3 of a cpu-profile
    # agent's parameters and most of its update time, README session 21)
    critic_shared_hidden: bool = False
    # with critic_shared_hidden: rank r of a μ̃-dependent part of those shared layers, W_ℓ(μ̃) = C + U diag(a(z)) Vᵀ
    # (U, V shared, a = head(z) ∈ R^r); 0: none. Applied factored to the whole batch, never materialised per μ̃
    critic_hidden_rank: int = 0
    # True: the actor's output layer also sees the state, u = out(W₂ h + W_s y + b₂) — a generated linear feedback
    # path beside the hidden layer (a linear-skip policy; LQR's u = sat(−K y) is that path alone). Not in the paper
    actor_skip: bool = False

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

        def unit(v):  # a float in (0, 1]
            return positive(v) and v <= 1

        if not positive(self.concat_mu_scale):
            bad("concat_mu_scale", "a finite float > 0")
        if not unit(self.mu_dependent_init):
            bad("mu_dependent_init", "a float in (0, 1] (1: the paper's fully μ-dependent init)")
        if self.critic_mu_dependent_init is not None and not unit(self.critic_mu_dependent_init):
            bad("critic_mu_dependent_init", "None (as mu_dependent_init) or a float in (0, 1]")
        if not positive(self.init_gain):
            bad("init_gain", "a finite float > 0 (1: fan-in-correct)")
        if not positive(self.critic_action_gain):
            bad("critic_action_gain", "a finite float > 0 (1: the paper's critic input)")
        if not unit(self.mu_dependent_lr):
            bad("mu_dependent_lr", "a float in (0, 1] (1: the paper's single learning rate)")
        if self.critic_mu_dependent_lr is not None and not unit(self.critic_mu_dependent_lr):
            bad("critic_mu_dependent_lr", "None (as mu_dependent_lr) or a float in (0, 1]")
        if self.critic_mu_dependent_eps is not None and not positive(self.critic_mu_dependent_eps):
            bad("critic_mu_dependent_eps", "None (AdamW's default) or a finite float > 0")
        if self.critic_mu_dependent_on not in ("all", "encoder", "heads"):
            bad("critic_mu_dependent_on", "one of all, encoder, heads")
        if self.critic_mu_dependent_on != "all" and self.lr_multiplier("critics") == 1 \
                and self.critic_mu_dependent_eps is None:
            bad("critic_mu_dependent_on", "'all' unless the critics have a slow group to place (critic_mu_dependent_lr "
                                          "or mu_dependent_lr < 1, or critic_mu_dependent_eps)")
        for name in ("critic_scale_heads", "critic_mu_input", "critic_shared_hidden", "actor_skip"):
            if not isinstance(getattr(self, name), bool):
                bad(name, "True or False")
        if self.plain_part not in PLAIN_PARTS:
            bad("plain_part", "one of " + ", ".join(PLAIN_PARTS))
        if self.encoder == "concat" and self.plain_part != "none":
            bad("plain_part", "'none' with encoder 'concat' (its actor and critics are all plain already)")
        if self.encoder == "concat" or self.plain_part == "critics":  # the critic-only fields need generated critics
            for name, default in (("critic_mu_dependent_init", None), ("critic_mu_dependent_lr", None),
                                  ("critic_mu_dependent_eps", None), ("critic_scale_heads", True),
                                  ("critic_mu_input", False), ("critic_mu_dependent_on", "all"),
                                  ("critic_shared_hidden", False)):
                if getattr(self, name) != default:
                    bad(name, f"{default} with plain critics (encoder 'concat' or plain_part 'critics', which see μ̃ "
                              "as an input and have no heads)")
        if self.critic_shared_hidden and self.critic_hidden_layers < 2:
            bad("critic_shared_hidden", "False with critic_hidden_layers 1 (there is no hidden-to-hidden layer to share)")
        r = self.critic_hidden_rank
        if not isinstance(r, int) or isinstance(r, bool) or r < 0 or (r > 0 and not self.critic_shared_hidden):
            bad("critic_hidden_rank", "an int >= 0, and 0 unless critic_shared_hidden is True")

    @property
    def critic_rho(self) -> float:
        """ρ of the critic hypernetworks (``critic_mu_dependent_init``, else ``mu_dependent_init``)."""
        r = self.critic_mu_dependent_init
        return self.mu_dependent_init if r is None else float(r)

    def lr_multiplier(self, part: str) -> float:
        """k of ``part`` ("actor" | "critics"): ``mu_dependent_lr``, or for the critics ``critic_mu_dependent_lr``
        when set."""
        k = self.critic_mu_dependent_lr if part == "critics" else None
        return self.mu_dependent_lr if k is None else float(k)

    @property
    def z_dim(self) -> int:
        return self.widths[-1]

    @property
    def critic_out(self) -> int:
        return self.n_quantiles if self.critic == "tqc" else 1

    @property
    def actor_layers(self) -> List[Tuple[int, int, str]]:
        """(fan_in, fan_out, activation) per generated actor layer (``actor_skip``: the output layer takes [h, y])."""
        return [(self.obs_dim, self.hidden, self.hidden_act),
                (self.hidden + self.obs_dim * int(self.actor_skip), self.act_dim, self.actor_out)]

    @property
    def critic_layers(self) -> List[Tuple[int, int, str]]:
        """(fan_in, fan_out, activation) per generated critic layer: ``critic_hidden_layers`` hidden layers."""
        fan_in = self.obs_dim + self.act_dim + int(self.critic_mu_input)
        hidden = [(fan_in, self.hidden, self.hidden_act)] + [(self.hidden, self.hidden, self.hidden_act)] * (
            self.critic_hidden_layers - 1)
        return hidden + [(self.hidden, self.critic_out, "identity")]

    @property
    def critic_shared_layers(self) -> Tuple[int, ...]:
        """Indices into :attr:`critic_layers` whose W_ℓ is shared by every μ̃ (``critic_shared_hidden``)."""
        return tuple(range(1, self.critic_hidden_layers)) if self.critic_shared_hidden else ()


def make_config(encoder: str = "mlp", critic: str = "tqc", **overrides) -> HyperConfig:
    """HyperConfig from keyword overrides; unknown names raise ValueError listing the allowed fields."""
    names = {f.name for f in dataclasses.fields(HyperConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown HyperConfig field(s) {unknown}; allowed: {sorted(names - {'encoder', 'critic'})}")
    return HyperConfig(encoder=encoder, critic=critic, **overrides)


# --------------------------------------------------------------------------------------------------------------
# spectral-normalised linear layer
# --------------------------------------------------------------------------------------------------------------
class SNLinear(nn.Module):
    """``y = gain · (W / σ(W)) x + c`` with σ from one power iteration per training forward.

    The power-iteration vector v is folded into the forward GEMM as an extra input row, so ``W v`` (needed for
    σ = u·Wv with u = Wv/‖Wv‖) costs no extra pass over W and W/σ is never materialised: the result is
    ``(x Wᵀ) · gain/σ``. Gradients flow through σ as in torch's spectral_norm (u, v treated as constants).
    With ``sn=False`` it is a plain linear map whose weights are initialised to the same output scale.
    """

    def __init__(self, fan_in: int, fan_out: int, gain: float = 1.0, sn: bool = True, init_iters: int = 10,
                 out_std: Optional[float] = None, zero_bias: bool = False, bias_std: Optional[float] = None):
        super().__init__()
        self.fan_in, self.fan_out, self.sn = fan_in, fan_out, sn
        bound = 1.0 / math.sqrt(fan_in)  # torch's nn.Linear default (kaiming_uniform with a=√5) bounds
        w = torch.empty(fan_out, fan_in).uniform_(-bound, bound)
        if out_std is not None:
            if sn:
                # entries of W/σ have std ≈ 1/(√m+√n) (Marchenko–Pastur edge), so a unit-rms input of size n
                # gives outputs of std √n/(√m+√n); this gain restores the requested std.
                gain = out_std * (math.sqrt(fan_out) + math.sqrt(fan_in)) / math.sqrt(fan_in)
            else:
                w = w * (out_std * math.sqrt(3.0))  # uniform entries of std out_std/√n
                gain = 1.0
        self.gain = float(gain)
        self.weight = nn.Parameter(w)
        if bias_std is not None:  # uniform entries of that std
            bias = torch.empty(fan_out).uniform_(-math.sqrt(3.0) * bias_std, math.sqrt(3.0) * bias_std)
        else:
            bias = torch.zeros(fan_out) if zero_bias else torch.empty(fan_out).uniform_(-bound, bound)
        self.bias = nn.Parameter(bias)
        if sn:
            v = F.normalize(torch.randn(fan_in), dim=0)
            self.register_buffer("_sn_v", v)
            with torch.no_grad():
                for _ in range(init_iters):
                    self._power_step(F.normalize(self.weight @ self._sn_v, dim=0))

    def __getstate__(self):
        # the reusable gradient buffer is scratch memory: deepcopy (target networks) and pickling skip it
        state = self.__dict__.copy()
        state.pop("_grad_buf", None)
        return state

    @torch.no_grad()
    def _power_step(self, u: torch.Tensor) -> None:
        self._sn_v.copy_(F.normalize(self.weight.t() @ u, dim=0, eps=1e-12))

    def sigma(self) -> torch.Tensor:
        return torch.linalg.vector_norm(self.weight @ self._sn_v)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.sn:
            return F.linear(x, self.weight * self.gain if self.gain != 1.0 else self.weight, self.bias)
        v = self._sn_v.to(x.dtype)
        xa = torch.cat([x, v[None]], 0)
        if (self.weight.numel() >= _BIG_HEAD and self.weight.device.type == "cpu" and self.weight.requires_grad
                and torch.is_grad_enabled()  # CUDA's caching allocator has no page-fault problem
                and not torch.compiler.is_compiling()):  # its backward writes .grad itself: not traceable
            y = _MatmulIntoGrad.apply(xa, self.weight, self)  # (U+1, m): last row is W v
        else:
            y = xa @ self.weight.t()
        # split, not y[:-1] and y[-1]: their backward zero-fills two full (U+1, m) gradients and adds them (9 % of
        # the profiler's self time in a loaded cpu-profile step); split's backward places both parts, same values
        yw, wv = torch.split(y, [y.shape[0] - 1, 1])
        wv = wv.reshape(-1)
        u = F.normalize(wv.detach(), dim=0, eps=1e-12)
        sigma = torch.dot(u, wv)
        if self.training and torch.is_grad_enabled():
            self._power_step(u)  # one power iteration per training forward (= per generate call)
        return torch.addcmul(self.bias, yw, (self.gain / sigma).expand(1))


#: CPU weights at least this large get their gradient written into a persistent per-module buffer (below)
_BIG_HEAD = 1 << 20


class _MatmulIntoGrad(torch.autograd.Function):
    """y = x Wᵀ whose backward writes dL/dW = gᵀ x straight into W.grad.

    On CPU a fresh 70–75 MB gradient per big head and step is page-faulted in on every write, which made the
    thin (K = U + 1) gradient GEMMs 4–5× slower than the same GEMM into warm memory. The module keeps one
    buffer per head and reuses it whenever ``W.grad`` is None (``zero_grad(set_to_none=True)``, the
    default); if ``W.grad`` already exists the gradient is accumulated in place, as autograd would do. The
    gradient is delivered through ``.grad`` only (``loss.backward()``), not as a return value of
    ``torch.autograd.grad`` — the trainer uses ``backward()``.
    """

    @staticmethod
    def forward(ctx, x, weight, module):
        ctx.save_for_backward(x, weight)
        ctx.module = module
        return x @ weight.t()

    @staticmethod
    def backward(ctx, g):
        x, weight = ctx.saved_tensors
        g = g.to(weight.dtype)  # under autocast the output (hence g) is bfloat16; gradients stay in the weight dtype
        gx = (g @ weight).to(x.dtype) if ctx.needs_input_grad[0] else None
        x = x.to(weight.dtype)
        param = ctx.module.weight
        if param.grad is None:
            buf = getattr(ctx.module, "_grad_buf", None)
            if buf is None or buf.shape != param.shape or buf.dtype != param.dtype or buf.device != param.device:
                buf = torch.empty_like(param)
                ctx.module._grad_buf = buf
            torch.mm(g.t(), x, out=buf)
            param.grad = buf
        else:
            param.grad.addmm_(g.t(), x)
        return gx, None, None


# --------------------------------------------------------------------------------------------------------------
# encoders
# --------------------------------------------------------------------------------------------------------------
def _as_column(mu: torch.Tensor) -> torch.Tensor:
    if mu.dim() == 2 and mu.shape[1] == 1:
        return mu
    if mu.dim() == 1:
        return mu[:, None]
    raise ValueError(f"mu_tilde must have shape (U,) or (U, 1), got {tuple(mu.shape)}")


class ResBlock(nn.Module):
    """x + Linear(ReLU(Linear(ReLU(x)))) (reference-facts MLP layout)."""

    def __init__(self, width: int, sn: bool, iters: int):
        super().__init__()
        self.l1 = SNLinear(width, width, sn=sn, init_iters=iters)
        self.l2 = SNLinear(width, width, sn=sn, init_iters=iters)

    def forward(self, x):
        return x + self.l2(F.relu(self.l1(F.relu(x))))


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


# --------------------------------------------------------------------------------------------------------------
# heads and generated weights
# --------------------------------------------------------------------------------------------------------------
@dataclass
class GroupedWeights:
    """Generated weights of one target network for U unique μ̃ values (sorted ascending).

    ``layers[ℓ] = (W (U, out, in), b (U, out), s (U, out))``; sample i uses group ``index_of(mu_i)``. A layer
    whose W is shared by every μ̃ (:class:`SharedHead`) has W 2-D (out, in) and, with a μ̃-dependent low-rank
    part, three more tensors: ``(C, b, s, U (out, r), V (in, r), a (U, r))``, W(μ̃_g) = C + U diag(a_g) Vᵀ.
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
        return sum((W.numel() if W.dim() == 2 else W[0].numel()) + b[0].numel() + s[0].numel()
                   for W, b, s, *_ in self.layers)


class SharedHead(nn.Module):
    """The W_ℓ "head" of a layer shared by every μ̃ (``HyperConfig.critic_shared_hidden``): one matrix C (stored
    flat as ``bias``, uniform of std ``std``, so :func:`optimiser_groups` places it with the SN heads' μ̃-shared
    parts) and, with ``rank`` r > 0, a μ̃-dependent part U diag(a(z)) Vᵀ with shared U (out, r), V (in, r) of unit
    entries and a = SN head(z) of std ``rho_std``/√r, so that part starts at std ``rho_std`` per entry.

    ``forward(z)`` returns ``(C,)`` or ``(C, U, V, a)`` with C 2-D (out, in): a 2-D W marks a layer that
    :func:`_net_fn` applies to the whole batch at once (one GEMM) instead of per μ̃ group."""

    def __init__(self, fan_in: int, fan_out: int, std: float, rank: int = 0, z_dim: int = 1, rho_std: float = 0.0,
                 sn: bool = True, init_iters: int = 3):
        super().__init__()
        self.fan_in, self.fan_out, self.rank = fan_in, fan_out, rank
        a = math.sqrt(3.0)
        self.bias = nn.Parameter(torch.empty(fan_out * fan_in).uniform_(-a * std, a * std))
        if rank:
            self.U = nn.Parameter(torch.empty(fan_out, rank).uniform_(-a, a))
            self.V = nn.Parameter(torch.empty(fan_in, rank).uniform_(-a, a))
            self.a_head = SNLinear(z_dim, rank, sn=sn, init_iters=init_iters, out_std=rho_std / math.sqrt(rank),
                                   zero_bias=True)

    def forward(self, z: torch.Tensor):
        C = self.bias.view(self.fan_out, self.fan_in)
        return (C, self.U, self.V, self.a_head(z)) if self.rank else (C,)


class AffineHeads(nn.Module):
    """One affine SN head per generated tensor (vec W_ℓ, b_ℓ, s_ℓ = 1 + A z + c); Appendix B. Layers listed in
    ``shared`` get a :class:`SharedHead` (a fan-in-correct W_ℓ shared by every μ̃, plus its rank-``rank`` μ̃-dependent
    part) instead of a head; their layer tuples are (C, b, s) or (C, b, s, U, V, a), see :class:`GroupedWeights`."""

    def __init__(self, layers: Sequence[Tuple[int, int, str]], cfg: HyperConfig, rho: Optional[float] = None,
                 scale: bool = True, shared: Sequence[int] = (), rank: int = 0):
        super().__init__()
        n, sn, it = cfg.z_dim, cfg.spectral_norm, cfg.sn_init_iters
        self.shapes = [(i, o) for i, o, _ in layers]
        self.per_layer = 3 if scale else 2  # scale=False: no s heads, s_ℓ ≡ 1
        self.heads = nn.ModuleList()
        rho = cfg.mu_dependent_init if rho is None else rho
        for li, (fi, fo, _) in enumerate(layers):
            g = cfg.init_gain / math.sqrt(fi)  # std of the generated W
            shared_std = None if rho == 1 else math.sqrt(1.0 - rho * rho) * g  # std of the μ-shared part
            self.heads.append(SharedHead(fi, fo, g, rank, n, rho * g, sn, it) if li in shared else
                              SNLinear(n, fo * fi, sn=sn, init_iters=it, out_std=rho * g, zero_bias=True,
                                       bias_std=shared_std))
            self.heads.append(SNLinear(n, fo, sn=sn, init_iters=it, out_std=cfg.b_init_std, zero_bias=True))
            if scale:
                self.heads.append(SNLinear(n, fo, sn=sn, init_iters=it, out_std=cfg.s_init_std, zero_bias=True))

    def head_inputs(self, z):
        return [z] * len(self.heads)

    def forward(self, z):
        xs = self.head_inputs(z)
        out = []
        k = self.per_layer
        for li, (fi, fo) in enumerate(self.shapes):
            i = k * li
            if isinstance(self.heads[i], SharedHead):
                W, *factors = self.heads[i](xs[i])
            else:
                W, factors = self.heads[i](xs[i]).view(-1, fo, fi), ()
            b = self.heads[i + 1](xs[i + 1])
            out.append((W, b, 1.0 + self.heads[i + 2](xs[i + 2]) if k == 3 else torch.ones_like(b), *factors))
        return out


class KANHeads(AffineHeads):
    """Sinusoidal KAN heads in shared-basis ActNet form.

    A full ActNet head 1024 → m with output-indexed β (Σ_k β_{k,i} Σ_j Λ_{ij} ψ̂_k(z_j)) costs K GEMMs of the
    affine-head size (K × 71.5M MACs per μ̃); instead each head's edge function is φ_ij(t) = Λ_ij φ_j(t) with
    φ_j(t) = Σ_k β_{jk} ψ̂_k(t): input-indexed β (1024 × K per head) over one basis (ω, φ, w0) shared by all
    heads of a hypernetwork, then the spectral-normalised mixing Λ (+ bias). Still sinusoidal (not affine in
    z), and costs one head-size GEMM like the affine heads.
    """

    def __init__(self, layers, cfg: HyperConfig, rho: Optional[float] = None, scale: bool = True,
                 shared: Sequence[int] = (), rank: int = 0):
        super().__init__(layers, cfg, rho, scale, shared, rank)
        K, n = cfg.kan_basis, cfg.z_dim
        self.basis = SinusoidalBasis(K, cfg.kan_eps)
        a = math.sqrt(3.0 / K)  # unit-variance φ_j at init
        # a shared W without a μ̃-dependent part takes no z, so it has no edge functions
        self._takes_z = [not isinstance(h, SharedHead) or h.rank > 0 for h in self.heads]
        self.betas = nn.ParameterList(nn.Parameter(torch.empty(n, K).uniform_(-a, a)) for t in self._takes_z if t)

    def head_inputs(self, z):
        psi = self.basis(z)  # (U, K, n) — z is LayerNorm output, ≈ N(0, 1) per entry
        betas = iter(self.betas)
        return [torch.einsum("ukn,nk->un", psi, next(betas)) if t else z for t in self._takes_z]


class HyperNetwork(nn.Module):
    """encoder(μ̃) → z → heads → :class:`GroupedWeights` of one generated target network (``rho``: the heads'
    ``mu_dependent_init``, None for the config's; ``scale`` False: no s heads, s_ℓ ≡ 1; ``shared``: indices of
    layers whose W_ℓ is shared by every μ̃, ``rank`` their μ̃-dependent part's, :class:`SharedHead`)."""

    def __init__(self, layers: Sequence[Tuple[int, int, str]], cfg: HyperConfig, rho: Optional[float] = None,
                 scale: bool = True, shared: Sequence[int] = (), rank: int = 0):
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
        self.heads = (KANHeads if cfg.encoder == "kan" else AffineHeads)(layers, cfg, rho, scale, shared, rank)

    def forward(self, mu_unique: torch.Tensor) -> GroupedWeights:
        ref = next(self.parameters())
        mu = mu_unique
        if mu.dim() != 1 or mu.device != ref.device or mu.dtype != ref.dtype:  # μ̃ may come as float32 / other device
            mu = mu.reshape(-1).to(device=ref.device, dtype=ref.dtype)
        # the μ̃ tensor itself is kept (not a copy or view), so identity checks downstream skip comparisons
        return GroupedWeights(mu, self.heads(self.encoder(mu)))


# --------------------------------------------------------------------------------------------------------------
# generated-network application
# --------------------------------------------------------------------------------------------------------------
def _act(name: str, x: torch.Tensor) -> torch.Tensor:
    if name == "relu":
        return F.relu(x)
    if name == "silu":
        return F.silu(x)
    if name == "softsign":
        return F.softsign(x)
    if name == "tanh":
        return torch.tanh(x)
    return x


class _Groups:
    """Sort order of a batch by group so each group is one contiguous slice (computed once per call).

    One host read per construction (the group sizes, and whether the batch is already grouped). A batch
    that arrives sorted by group — the trainer's stratified sampling — skips the gather/scatter."""

    def __init__(self, idx: torch.Tensor, n_groups: int):
        self.batch = idx.numel()
        self.single = n_groups == 1
        if self.single:
            return
        counts = torch.bincount(idx, minlength=n_groups)
        is_sorted = (idx[1:] >= idx[:-1]).all() if idx.numel() > 1 else torch.ones((), dtype=torch.bool, device=idx.device)
        host = torch.cat([counts, is_sorted.to(counts.dtype).reshape(1)]).tolist()  # the one host sync
        self.counts, self.presorted = host[:-1], bool(host[-1])
        self.rows = idx  # group of each row in group order (for layers applied to the whole batch)
        if not self.presorted:
            self.order = torch.argsort(idx, stable=True)
            self.inverse = torch.empty_like(self.order)
            self.inverse[self.order] = torch.arange(idx.numel(), device=idx.device)
            self.rows = idx[self.order]

    def apply(self, x: torch.Tensor, fns: List[Callable[[torch.Tensor, int], torch.Tensor]]):
        """Each ``fn(rows, g)`` on group g's rows of x: (B, in), or (k, B, in) for k images of one batch (the
        symmetry group's, :meth:`hfrl.training.symmetry.KSSymmetry.average`), whose k·n rows of a group go through one
        call — one GEMM per layer and group instead of k. A ``fn`` marked ``layerwise`` instead takes the whole
        (k, B, in) batch in group order and this grouping, and returns (k, B, out) (:func:`_layerwise_fn`)."""
        xk = x if x.dim() == 3 else x[None]
        k = xk.shape[0]
        if self.single:
            outs = [fn(xk, self) if getattr(fn, "layerwise", False) else
                    fn(xk.reshape(-1, xk.shape[-1]), 0).reshape(k, xk.shape[1], -1) for fn in fns]
        else:
            xs = xk if self.presorted else xk.index_select(1, self.order)
            segs = xs.split(self.counts, 1)
            outs = [fn(xs, self) if getattr(fn, "layerwise", False) else
                    torch.cat([fn(seg.reshape(-1, seg.shape[-1]), g).reshape(k, seg.shape[1], -1)
                               for g, seg in enumerate(segs) if seg.shape[1] > 0], 1) for fn in fns]
            if not self.presorted:
                outs = [o.index_select(1, self.inverse) for o in outs]
        return outs if x.dim() == 3 else [o[0] for o in outs]


def _net_fn(weights: GroupedWeights, acts: Sequence[str], skip: bool = False):
    """The generated network as a per-group ``fn(rows, g)`` (or a layerwise one, :func:`_layerwise_fn`); ``skip``:
    the last layer takes [h, x], the hidden output and the network's input (``HyperConfig.actor_skip``)."""
    if any(layer[0].dim() == 2 for layer in weights.layers):  # a layer shared by every μ̃: whole-batch GEMMs
        return _layerwise_fn(weights, acts, skip)
    # fold the per-neuron scale into the rows of W once per call (U·P work instead of B·width), and unbind
    # per group once: indexing W[g] per group would make autograd zero-fill a full (U, out, in) gradient
    # per group (O(U²·P)); unbind's backward stacks the U slices once.
    folded = [(list((W * s[:, :, None]).unbind(0)), list(b.unbind(0))) for W, b, s in weights.layers]

    last = len(folded) - 1

    def fn(x, g):
        h = x
        for i, ((Ws, bs), a) in enumerate(zip(folded, acts)):
            h = _act(a, torch.addmm(bs[g], torch.cat([h, x], -1) if skip and i == last else h, Ws[g].t()))
        return h

    return fn


def _layerwise_fn(weights: GroupedWeights, acts: Sequence[str], skip: bool = False):
    """A generated network with layers shared by every μ̃ (2-D W, :class:`SharedHead`), applied layer by layer to
    the whole batch: a shared layer is one GEMM for all groups, h' = σ(s_g ⊙ (C h + U (a_g ⊙ Vᵀh)) + b_g) with
    each row's group g; the other layers per group, as :func:`_net_fn` applies them."""

    def fn(xk, groups: "_Groups"):
        pick = (lambda t: t) if groups.single else (lambda t: t.index_select(0, groups.rows))  # (U, n) → (B, n)
        h, k, last = xk, xk.shape[0], len(weights.layers) - 1
        for i, (layer, a) in enumerate(zip(weights.layers, acts)):
            W, b, s = layer[:3]
            if skip and i == last:
                h = torch.cat([h, xk], -1)
            if W.dim() == 2:
                y = h @ W.t()
                if len(layer) == 6:  # the μ̃-dependent low-rank part, factored: B·r·(in + out) work
                    U, V, c = layer[3:]
                    y = y + ((h @ V) * pick(c)) @ U.t()
                h = _act(a, torch.addcmul(pick(b), y, pick(s)))
            else:
                Ws, bs = (W * s[:, :, None]).unbind(0), b.unbind(0)
                segs = [h] if groups.single else h.split(groups.counts, 1)
                h = torch.cat([_act(a, torch.addmm(bs[g], seg.reshape(-1, seg.shape[-1]), Ws[g].t()))
                               .reshape(k, seg.shape[1], -1) for g, seg in enumerate(segs) if seg.shape[1] > 0], 1)
        return h

    fn.layerwise = True
    return fn


_GROUP_CACHE: dict = {}


def _groups_for(mu_tilde: torch.Tensor, weights: GroupedWeights) -> _Groups:
    """Grouping of a batch, cached for the most recent (μ̃ tensor, unique-μ̃ set) pair.

    A training update evaluates several generated networks on the same batch μ̃ (target actor, target
    critics, online critics, actor, critic 1): the sort is done once. The cache keeps a reference to the key
    tensors, so identity and version checks cannot be fooled by freed-and-reused memory.
    """
    key = _GROUP_CACHE.get("key")
    if (key is not None and key[0] is mu_tilde and key[1] == mu_tilde._version
            and (key[2] is weights.mu and key[3] == weights.mu._version  # same tensor: no comparison (host sync)
                 or key[2].shape == weights.mu.shape and key[2].device == weights.mu.device
                 and torch.equal(key[2], weights.mu))):
        return _GROUP_CACHE["groups"]
    groups = _Groups(weights.index_of(mu_tilde), weights.mu.numel())
    _GROUP_CACHE["key"] = (mu_tilde, mu_tilde._version, weights.mu, weights.mu._version)
    _GROUP_CACHE["groups"] = groups
    return groups


def apply_generated(x: torch.Tensor, mu_tilde: torch.Tensor, weights: Sequence[GroupedWeights],
                    acts: Sequence[str], groups: Optional["_Groups"] = None, skip: bool = False) -> List[torch.Tensor]:
    """Apply one or more generated networks (same grouping) to x (B, in); returns a list of (B, out).

    ``groups``: the batch's grouping from :func:`batch_groups`, for a caller whose batches always have the
    same μ̃ layout (the trainer's stratified sampling); it skips the cache lookup, whose identity and version
    checks are graph breaks under ``torch.compile``. Without it the grouping comes from the cache."""
    for w in weights[1:]:
        if w.mu is not weights[0].mu and not torch.equal(w.mu, weights[0].mu):
            raise ValueError("all weights passed together must be generated for the same mu values")
    if groups is None:
        groups = _groups_for(mu_tilde, weights[0])
    elif groups.batch != x.shape[-2]:
        raise ValueError(f"groups were built for a batch of {groups.batch} samples, got {x.shape[-2]}")
    return groups.apply(x, [_net_fn(w, acts, skip) for w in weights])


def batch_groups(mu_tilde: torch.Tensor, mu_unique: torch.Tensor) -> "_Groups":
    """The grouping of a batch with per-sample μ̃ ``mu_tilde`` under weights generated for the sorted unique
    ``mu_unique`` (one host read), to pass as ``groups=`` to ``act``/``q_values``/``q1`` of every later batch
    with the same μ̃ layout."""
    mu_unique = mu_unique.reshape(-1)
    return _Groups(GroupedWeights(mu_unique, []).index_of(mu_tilde), mu_unique.numel())


def _check_batch(name: str, x: torch.Tensor, width: int, batch: Optional[int] = None, images: bool = False):
    """x must be (B, width) — or, with ``images``, also (k, B, width): k transformed copies of one batch."""
    ok = x.dim() == 2 or (images and x.dim() == 3)
    if not ok or x.shape[-1] != width or (batch is not None and x.shape[-2] != batch):
        want = f"({batch if batch is not None else 'B'}, {width})"
        raise ValueError(f"{name} must have shape {want}{' or (k, ' + want[1:] if images else ''}, got {tuple(x.shape)}")


def _mu_vector(mu_tilde: torch.Tensor, batch: int) -> torch.Tensor:
    if not torch.is_tensor(mu_tilde):
        raise ValueError("mu_tilde must be a tensor of shape (B,) or (B, 1)")
    # a (B,) tensor is passed through as is, so the grouping cache (keyed by tensor identity) hits
    mu = mu_tilde if mu_tilde.dim() == 1 else (mu_tilde.reshape(-1) if mu_tilde.dim() == 2 and mu_tilde.shape[1] == 1
                                               else None)
    if mu is None or mu.numel() != batch:
        raise ValueError(f"mu_tilde must have shape ({batch},) or ({batch}, 1), got {tuple(mu_tilde.shape)}")
    return mu


# --------------------------------------------------------------------------------------------------------------
# agents
# --------------------------------------------------------------------------------------------------------------
class CachedPolicy:
    """``obs -> actions`` for a fixed μ̃ per env; actor weights and the grouping are computed once.

    Call :meth:`refresh` (or build a new one with ``agent.policy_for``) after the actor hypernetwork changed.
    """

    def __init__(self, agent: "HyperAgent", mu_per_env: torch.Tensor):
        self.agent = agent
        self.mu = mu_per_env.reshape(-1)
        self._mu_unique = torch.unique(self.mu)
        self._groups = None  # μ per env is fixed: grouped once, on the first refresh
        self.refresh()

    @torch.no_grad()
    def refresh(self):
        """Regenerate the actor weights (no host sync after the first call)."""
        self.weights = self.agent.actor_weights(self._mu_unique, presorted=True)
        if self.weights is not None:
            cfg = self.agent.config
            self._fn = _net_fn(self.weights, [a for _, _, a in cfg.actor_layers], cfg.actor_skip)
            if self._groups is None:
                self._groups = _Groups(self.weights.index_of(self.mu), self.weights.mu.numel())
        return self

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        _check_batch("obs", obs, self.agent.config.obs_dim, self.mu.numel(), images=True)
        if self.weights is None:
            return self.agent.act(obs, self.mu)
        return self._groups.apply(obs, [self._fn])[0]


class HyperAgent(nn.Module):
    """Actor hypernetwork + two critic hypernetworks (no target copies; see :func:`polyak_update`).

    With ``cfg.plain_part`` "actor" / "critics" that part is concat's plain MLP instead (an ablation)."""

    def __init__(self, cfg: HyperConfig):
        super().__init__()
        self.config = cfg
        self._actor_is_plain = cfg.plain_part == "actor"
        self._critics_are_plain = cfg.plain_part == "critics"
        self.actor_hyper = _plain_actor(cfg) if self._actor_is_plain else HyperNetwork(cfg.actor_layers, cfg)
        self.critic_hypers = _plain_critics(cfg) if self._critics_are_plain else \
            nn.ModuleList(HyperNetwork(cfg.critic_layers, cfg, cfg.critic_rho, cfg.critic_scale_heads,
                                       cfg.critic_shared_layers, cfg.critic_hidden_rank) for _ in range(2))

    # parameter groups for the two AdamW optimisers
    def actor_parameters(self) -> Iterator[nn.Parameter]:
        return (p for p in self.actor_hyper.parameters() if p.requires_grad)

    def critic_parameters(self) -> Iterator[nn.Parameter]:
        return (p for p in self.critic_hypers.parameters() if p.requires_grad)

    # weight generation (run on unique μ̃ only)
    def actor_weights(self, mu_tilde_unique: torch.Tensor, presorted: bool = False) -> Optional[GroupedWeights]:
        """Actor weights for the μ̃ values given (deduplicated and sorted first unless ``presorted=True``, which
        promises a 1-D ascending tensor without repeats and skips ``torch.unique``, a host sync on CUDA).
        None for a plain actor (nothing to generate)."""
        if self._actor_is_plain:
            return None
        return self.actor_hyper(_unique_sorted(mu_tilde_unique, presorted))

    def critic_weights(self, mu_tilde_unique: torch.Tensor, presorted: bool = False) -> List[Optional[GroupedWeights]]:
        """Both critics' weights (``presorted`` as in :meth:`actor_weights`; [None, None] for plain critics)."""
        if self._critics_are_plain:
            return [None, None]
        mu = _unique_sorted(mu_tilde_unique, presorted)
        return [h(mu) for h in self.critic_hypers]

    # generated-network evaluation
    # ``groups`` (all three): the batch's grouping from :func:`batch_groups` (see :func:`apply_generated`);
    # ``act`` also takes obs (k, B, obs_dim), k images of one batch (hfrl.training.symmetry), and returns (k, B, act_dim)
    def act(self, obs, mu_tilde, weights: Optional[GroupedWeights] = None, groups=None) -> torch.Tensor:
        cfg = self.config
        _check_batch("obs", obs, cfg.obs_dim, images=True)
        if self._actor_is_plain:
            return _plain_act(self.actor_hyper, cfg, obs, mu_tilde)
        mu = _mu_vector(mu_tilde, obs.shape[-2])
        if weights is None:
            weights = self.actor_weights(mu)
        return apply_generated(obs, mu, [_unwrap(weights)], [a for _, _, a in cfg.actor_layers], groups,
                               cfg.actor_skip)[0]

    def q_values(self, obs, actions, mu_tilde, weights: Optional[Sequence[GroupedWeights]] = None,
                 groups=None) -> torch.Tensor:
        """(2, B, M) quantiles (TQC, M = n_quantiles) or (2, B, 1) values (TD3)."""
        if self._critics_are_plain:
            return torch.stack(_plain_q(self.critic_hypers, self.config, obs, actions, mu_tilde))
        x, mu = self._critic_input(obs, actions, mu_tilde)
        if weights is None:
            weights = self.critic_weights(mu)
        if len(weights) != 2:
            raise ValueError("weights must be the list of 2 critic GroupedWeights from critic_weights()")
        return torch.stack(apply_generated(x, mu, list(weights), [a for _, _, a in self.config.critic_layers],
                                           groups))

    def q1(self, obs, actions, mu_tilde, weights: Optional[Sequence[GroupedWeights]] = None,
           groups=None) -> torch.Tensor:
        """Critic 1 only, (B, M): the actor objective needs no critic-2 evaluation."""
        return self.critic_q(0, obs, actions, mu_tilde, None if weights is None else weights[0], groups)

    def critic_q(self, index: int, obs, actions, mu_tilde, weights: Optional[GroupedWeights] = None,
                 groups=None) -> torch.Tensor:
        """Critic ``index`` (0 or 1) alone, (B, M) — row ``index`` of :meth:`q_values`, the same arithmetic
        (``weights``: that critic's own :class:`GroupedWeights`, generated here if None)."""
        if index not in (0, 1):
            raise ValueError(f"index must be 0 or 1 (the twin critics), got {index!r}")
        if self._critics_are_plain:
            return _plain_q(self.critic_hypers[index:index + 1], self.config, obs, actions, mu_tilde)[0]
        x, mu = self._critic_input(obs, actions, mu_tilde)
        w = self.critic_hypers[index](_unique_sorted(mu)) if weights is None else weights
        return apply_generated(x, mu, [w], [a for _, _, a in self.config.critic_layers], groups)[0]

    def _critic_input(self, obs, actions, mu_tilde):
        cfg = self.config
        _check_batch("obs", obs, cfg.obs_dim)
        _check_batch("actions", actions, cfg.act_dim, obs.shape[0])
        actions = _scaled_actions(cfg, actions)
        x = [obs, actions, _mu_column(cfg, mu_tilde, obs)] if cfg.critic_mu_input else [obs, actions]
        return torch.cat(x, 1), _mu_vector(mu_tilde, obs.shape[0])

    def policy_for(self, mu_tilde_per_env: torch.Tensor) -> CachedPolicy:
        return CachedPolicy(self, mu_tilde_per_env)


def _unwrap(weights):
    if isinstance(weights, GroupedWeights):
        return weights
    if isinstance(weights, tuple) and len(weights) == 2 and isinstance(weights[1], GroupedWeights):
        return weights[1]  # (unique_mu, weights) pair
    raise ValueError("weights must be a GroupedWeights from actor_weights() (or a (unique_mu, GroupedWeights) pair)")


def _unique_sorted(mu: torch.Tensor, presorted: bool = False) -> torch.Tensor:
    if not torch.is_tensor(mu):
        raise ValueError("mu_tilde_unique must be a tensor of shape (U,) or (U, 1)")
    if presorted:
        if mu.dim() != 1:
            raise ValueError(f"presorted=True needs a 1-D tensor of unique ascending mu_tilde, got shape {tuple(mu.shape)}")
        return mu
    return torch.unique(mu.reshape(-1))  # sorted; cheap no-op on already-unique input


# plain MLPs on [input, μ̃]: concat's networks, and HyperAgent's plain part (cfg.plain_part)
class _SkipActor(nn.Module):
    """``out(W₂ σ(W₁ x) + W_s x)``: the plain actor with ``actor_skip``, its output layer on [h, x]."""

    def __init__(self, net: nn.Sequential):
        super().__init__()
        self.net = net

    def forward(self, x):
        h = self.net[1](self.net[0](x))
        return self.net[3](self.net[2](torch.cat([h, x], -1)))


def _plain_actor(cfg: HyperConfig) -> nn.Module:
    act = nn.ReLU if cfg.hidden_act == "relu" else nn.SiLU
    skip = (cfg.obs_dim + 1) * int(cfg.actor_skip)  # the output layer's extra inputs [y, μ̃]
    net = nn.Sequential(nn.Linear(cfg.obs_dim + 1, cfg.hidden), act(), nn.Linear(cfg.hidden + skip, cfg.act_dim),
                        nn.Softsign() if cfg.actor_out == "softsign" else nn.Tanh())
    return _SkipActor(net) if cfg.actor_skip else net


def _plain_critics(cfg: HyperConfig) -> nn.ModuleList:
    act = nn.ReLU if cfg.hidden_act == "relu" else nn.SiLU

    def one():
        widths = [cfg.obs_dim + cfg.act_dim + 1] + [cfg.hidden] * cfg.critic_hidden_layers
        layers = [m for a, b in zip(widths, widths[1:]) for m in (nn.Linear(a, b), act())]
        return nn.Sequential(*layers, nn.Linear(cfg.hidden, cfg.critic_out))

    return nn.ModuleList(one() for _ in range(2))


def _mu_column(cfg: HyperConfig, mu_tilde, obs) -> torch.Tensor:
    """μ̃ as an input column, scaled to unit std: raw μ̃ (|μ̃| ≤ 11) swamped the z-scored state inputs
    (measured: plain TD3 test mean −1.00 with raw μ̃ against −0.56 with μ̃/10, README "Networks")."""
    return (_mu_vector(mu_tilde, obs.shape[-2]).to(obs.dtype) * cfg.concat_mu_scale)[:, None]


def _plain_act(net: nn.Module, cfg: HyperConfig, obs, mu_tilde) -> torch.Tensor:
    """``obs`` (B, obs_dim) or (k, B, obs_dim) images of one batch."""
    mu = _mu_column(cfg, mu_tilde, obs)
    return net(torch.cat([obs, mu if obs.dim() == 2 else mu.expand(obs.shape[0], -1, -1)], -1))


def _plain_q(nets, cfg: HyperConfig, obs, actions, mu_tilde) -> List[torch.Tensor]:
    _check_batch("obs", obs, cfg.obs_dim)
    _check_batch("actions", actions, cfg.act_dim, obs.shape[0])
    x = torch.cat([obs, _scaled_actions(cfg, actions), _mu_column(cfg, mu_tilde, obs)], 1)
    return [net(x) for net in nets]


def _scaled_actions(cfg: HyperConfig, actions):
    """The critics' action input: ``critic_action_gain`` × a (untouched at the paper's 1, so runs stay bitwise)."""
    return actions if cfg.critic_action_gain == 1 else actions * cfg.critic_action_gain


class ConcatAgent(nn.Module):
    """Non-hypernetwork baseline: plain MLPs on [obs, μ̃] (65→256→8) and [obs, action, μ̃] (73→256→M)."""

    def __init__(self, cfg: HyperConfig):
        super().__init__()
        self.config = cfg
        self.actor_net = _plain_actor(cfg)
        self.critic_nets = _plain_critics(cfg)
        # attribute names shared with HyperAgent so trainer code can address the parts uniformly
        self.actor_hyper = self.actor_net
        self.critic_hypers = self.critic_nets

    def actor_parameters(self):
        return iter(self.actor_net.parameters())

    def critic_parameters(self):
        return iter(self.critic_nets.parameters())

    def actor_weights(self, mu_tilde_unique, presorted=False):
        return None  # nothing to generate

    def critic_weights(self, mu_tilde_unique, presorted=False):
        return [None, None]

    # ``weights`` and ``groups`` are accepted for a uniform interface and ignored (nothing is generated)
    def act(self, obs, mu_tilde, weights=None, groups=None):
        _check_batch("obs", obs, self.config.obs_dim, images=True)
        return _plain_act(self.actor_net, self.config, obs, mu_tilde)

    def q_values(self, obs, actions, mu_tilde, weights=None, groups=None):
        return torch.stack(_plain_q(self.critic_nets, self.config, obs, actions, mu_tilde))

    def q1(self, obs, actions, mu_tilde, weights=None, groups=None):
        return _plain_q(self.critic_nets[:1], self.config, obs, actions, mu_tilde)[0]

    def policy_for(self, mu_tilde_per_env):
        return CachedPolicy(self, mu_tilde_per_env)


def optimiser_groups(agent: nn.Module, part: str, lr: float) -> List[dict]:
    """AdamW parameter groups of ``part`` ("actor" | "critics") at learning rate ``lr``: one group, or with
    the part's ``config.lr_multiplier`` k < 1 (or the critics' ``critic_mu_dependent_eps`` set) two — the
    hypernetworks' head biases (shared by every μ̃) at ``lr`` and everything else of the hypernetworks (encoder,
    head matrices, KAN β/basis) at k · ``lr`` (and that ε), for the critics only their encoders or only their
    heads with ``critic_mu_dependent_on``; plain parts (concat, ``plain_part``) are all in the first group."""
    if part not in ("actor", "critics"):
        raise ValueError(f"part must be 'actor' or 'critics', got {part!r}")
    params = list(agent.actor_parameters() if part == "actor" else agent.critic_parameters())
    k = agent.config.lr_multiplier(part)
    eps = agent.config.critic_mu_dependent_eps if part == "critics" else None
    if k == 1 and eps is None:
        return [{"params": params, "lr": lr}]
    root = agent.actor_hyper if part == "actor" else agent.critic_hypers
    on = agent.config.critic_mu_dependent_on if part == "critics" else "all"
    nets = [net for net in root.modules() if isinstance(net, HyperNetwork)]
    dependent = {id(p) for net in nets for p in {"all": net, "encoder": net.encoder, "heads": net.heads}[on].parameters()}
    dependent -= {id(h.bias) for net in nets for h in net.heads.heads}
    groups = [{"params": [p for p in params if id(p) not in dependent], "lr": lr},
              {"params": [p for p in params if id(p) in dependent], "lr": lr * k}]
    if eps is not None:
        groups[1]["eps"] = float(eps)
    return [g for g in groups if g["params"]]


def build_agent(encoder: str = "mlp", critic: str = "tqc", device: Union[str, torch.device, None] = None,
                dtype: Optional[torch.dtype] = None, **overrides) -> nn.Module:
    """Build an agent; ``overrides`` are :class:`HyperConfig` fields (unknown or invalid ones → ValueError).

    ``encoder``: "mlp" | "fourier" | "kan" | "concat"; ``critic``: "tqc" | "td3"; device/dtype are applied
    after construction (construction itself always runs on CPU in float32, so seeds give identical models).
    """
    cfg = make_config(encoder, critic, **overrides)
    if dtype is not None and dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    agent = ConcatAgent(cfg) if cfg.encoder == "concat" else HyperAgent(cfg)
    return agent.to(device=device, dtype=dtype)


# --------------------------------------------------------------------------------------------------------------
# helpers for the trainer and notebooks
# --------------------------------------------------------------------------------------------------------------
def count_parameters(module: nn.Module) -> dict:
    """Trainable / non-trainable / total as Table 5 counts them.

    Non-trainable = frozen parameters + constant buffers (Fourier B and σ); the spectral-norm power-iteration
    vectors are optimiser-free running state, not model parameters, and are excluded (as in torch's own
    spectral_norm, whose u/v are buffers too).
    """
    trainable = sum(p.numel() for p in module.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in module.parameters() if not p.requires_grad)
    frozen += sum(b.numel() for n, b in module.named_buffers() if not n.endswith("_sn_v"))
    return {"trainable": trainable, "non_trainable": frozen, "total": trainable + frozen}


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target ← (1−τ) target + τ source over all parameters; buffers (SN vectors, RFF constants) are copied."""
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"tau must be in [0, 1], got {tau}")
    tp, sp = list(target.parameters()), list(source.parameters())
    if len(tp) != len(sp):
        raise ValueError("target and source must have the same architecture")
    torch._foreach_lerp_(tp, sp, tau)
    for tb, sb in zip(target.buffers(), source.buffers()):
        tb.copy_(sb)


def naive_per_sample(agent: HyperAgent, x: torch.Tensor, mu_tilde: torch.Tensor, which: str = "actor"):
    """Reference/baseline: run the hypernetwork on every sample's μ̃ and apply per-sample weights via bmm.

    Materialises B × P weights — only for small batches (tests and the benchmark ratio baseline).
    """
    mu = mu_tilde.reshape(-1)
    cfg = agent.config
    hypers = [agent.actor_hyper] if which == "actor" else list(agent.critic_hypers)
    spec = cfg.actor_layers if which == "actor" else cfg.critic_layers
    outs = []
    for hyp in hypers:
        w = hyp.heads(hyp.encoder(mu))  # per-sample weights, no deduplication
        h = x
        for i, ((W, b, s, *f), (_, _, a)) in enumerate(zip(w, spec)):
            if which == "actor" and cfg.actor_skip and i == len(spec) - 1:
                h = torch.cat([h, x], 1)
            if W.dim() == 2:  # shared by every μ̃ (+ its low-rank μ̃-dependent part, materialised per sample)
                W = W.expand(h.shape[0], -1, -1) + (torch.einsum("or,br,ir->boi", f[0], f[2], f[1]) if f else 0)
            h = _act(a, s * torch.bmm(W, h[:, :, None])[:, :, 0] + b)
        outs.append(h)
    return outs[0] if which == "actor" else torch.stack(outs)
