"""The hypernetwork actor–critic of *hyperFastRL* (paper §2.3, Appendix B, Algorithm 1) and its helpers.

Three separate hypernetworks (actor, critic 1, critic 2), each producing every ``(W_ℓ, b_ℓ, s_ℓ)`` of its
generated target network (eq. ``eq:hypernet``, :mod:`hfrl.agents.heads`), applied per unique-μ̃ group
(eq. ``eq:target_fwd``, :mod:`hfrl.agents.grouping`); ReLU (or SiLU) hidden layers, softsign (or tanh) at the
actor output, identity at the critic output:

* actor  64 -> 256 -> 8 (actions in [-1, 1]);
* critic 72 -> 256 -> 25 quantiles (TQC) or -> 1 (TD3); input = [state (64), action (8)].

:func:`build_agent` makes this agent or the ``concat`` baseline (:mod:`hfrl.agents.concat`); ``plain_part``
("actor" / "critics", an ablation not in the paper) makes one part concat's plain MLP.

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

from typing import Iterator, List, Optional, Sequence, Union

import torch
import torch.nn as nn

from hfrl.agents.concat import ConcatAgent, plain_act, plain_actor, plain_critics, plain_q
from hfrl.agents.grouping import CachedPolicy, apply_generated, check_batch, mu_vector
from hfrl.agents.heads import GroupedWeights, HyperNetwork
from hfrl.agents.hyperconfig import HyperConfig, make_hyper_config
from hfrl.agents.layers import activation
from hfrl.paper import TABLE5

#: Paper Table 5 (trainable, non-trainable) counted over the three hypernetworks, beside :func:`count_parameters`
PAPER_PARAM_COUNTS = TABLE5


class HyperAgent(nn.Module):
    """Actor hypernetwork + two critic hypernetworks (no target copies; see :func:`polyak_update`).

    With ``cfg.plain_part`` "actor" / "critics" that part is concat's plain MLP instead (an ablation)."""

    def __init__(self, cfg: HyperConfig):
        super().__init__()
        self.config = cfg
        self._actor_is_plain = cfg.plain_part == "actor"
        self._critics_are_plain = cfg.plain_part == "critics"
        self.actor_hyper = plain_actor(cfg) if self._actor_is_plain else HyperNetwork(cfg.actor_layers, cfg)
        self.critic_hypers = plain_critics(cfg) if self._critics_are_plain else \
            nn.ModuleList(HyperNetwork(cfg.critic_layers, cfg) for _ in range(2))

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
    # ``act`` also takes obs (k, B, obs_dim), k images of one batch (hfrl.training.symmetry), and returns
    # (k, B, act_dim)
    def act(self, obs, mu_tilde, weights: Optional[GroupedWeights] = None, groups=None) -> torch.Tensor:
        cfg = self.config
        check_batch("obs", obs, cfg.obs_dim, images=True)
        if self._actor_is_plain:
            return plain_act(self.actor_hyper, cfg, obs, mu_tilde)
        mu = mu_vector(mu_tilde, obs.shape[-2])
        if weights is None:
            weights = self.actor_weights(mu)
        return apply_generated(obs, mu, [_unwrap(weights)], [a for _, _, a in cfg.actor_layers], groups)[0]

    def q_values(self, obs, actions, mu_tilde, weights: Optional[Sequence[GroupedWeights]] = None,
                 groups=None) -> torch.Tensor:
        """(2, B, M) quantiles (TQC, M = n_quantiles) or (2, B, 1) values (TD3)."""
        if self._critics_are_plain:
            return torch.stack(plain_q(self.critic_hypers, self.config, obs, actions, mu_tilde))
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
            return plain_q(self.critic_hypers[index:index + 1], self.config, obs, actions, mu_tilde)[0]
        x, mu = self._critic_input(obs, actions, mu_tilde)
        w = self.critic_hypers[index](_unique_sorted(mu)) if weights is None else weights
        return apply_generated(x, mu, [w], [a for _, _, a in self.config.critic_layers], groups)[0]

    def _critic_input(self, obs, actions, mu_tilde):
        cfg = self.config
        check_batch("obs", obs, cfg.obs_dim)
        check_batch("actions", actions, cfg.act_dim, obs.shape[0])
        return torch.cat([obs, actions], 1), mu_vector(mu_tilde, obs.shape[0])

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
            raise ValueError("presorted=True needs a 1-D tensor of unique ascending mu_tilde, "
                             f"got shape {tuple(mu.shape)}")
        return mu
    return torch.unique(mu.reshape(-1))  # sorted; cheap no-op on already-unique input


def build_agent(encoder: str = "mlp", critic: str = "tqc", device: Union[str, torch.device, None] = None,
                dtype: Optional[torch.dtype] = None, **overrides) -> nn.Module:
    """Build an agent; ``overrides`` are :class:`HyperConfig` fields (unknown or invalid ones → ValueError).

    ``encoder``: "mlp" | "fourier" | "kan" | "concat"; ``critic``: "tqc" | "td3"; device/dtype are applied
    after construction (construction itself always runs on CPU in float32, so seeds give identical models).
    """
    cfg = make_hyper_config(encoder, critic, **overrides)
    if dtype is not None and dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    agent = ConcatAgent(cfg) if cfg.encoder == "concat" else HyperAgent(cfg)
    return agent.to(device=device, dtype=dtype)


def optimiser_groups(agent: nn.Module, part: str, lr: float) -> List[dict]:
    """AdamW parameter groups of ``part`` ("actor" | "critics") at learning rate ``lr``: one group holding the
    part's trainable parameters in module order (the optimiser's step order)."""
    if part not in ("actor", "critics"):
        raise ValueError(f"part must be 'actor' or 'critics', got {part!r}")
    params = list(agent.actor_parameters() if part == "actor" else agent.critic_parameters())
    return [{"params": params, "lr": lr}]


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
        for (W, b, s), (_, _, a) in zip(w, spec):
            h = activation(a, s * torch.bmm(W, h[:, :, None])[:, :, 0] + b)
        outs.append(h)
    return outs[0] if which == "actor" else torch.stack(outs)
