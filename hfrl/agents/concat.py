"""The ``concat`` baseline (not in the paper): plain MLPs with μ̃ concatenated to their input, no hypernetwork.

Actor [obs, μ̃] 65 -> 256 -> 8 and twin critics [obs, action, μ̃] 73 -> 256 -> M (``critic_hidden_layers`` hidden
layers), with μ̃ scaled to unit std (``HyperConfig.concat_mu_scale``) and the same public methods as the
hypernetwork agent. The plain networks here are also the hypernetwork agent's plain part under the
``plain_part`` ablation.
"""

from __future__ import annotations

from typing import List

import torch
import torch.nn as nn

from hfrl.agents.grouping import CachedPolicy, check_batch, mu_vector
from hfrl.agents.hyperconfig import HyperConfig


def plain_actor(cfg: HyperConfig) -> nn.Module:
    """The plain actor on [obs, μ̃]: Linear → hidden activation → Linear → softsign or tanh."""
    act = nn.ReLU if cfg.hidden_act == "relu" else nn.SiLU
    return nn.Sequential(nn.Linear(cfg.obs_dim + 1, cfg.hidden), act(), nn.Linear(cfg.hidden, cfg.act_dim),
                         nn.Softsign() if cfg.actor_out == "softsign" else nn.Tanh())


def plain_critics(cfg: HyperConfig) -> nn.ModuleList:
    """Two plain critics on [obs, action, μ̃] with ``critic_hidden_layers`` hidden layers."""
    act = nn.ReLU if cfg.hidden_act == "relu" else nn.SiLU

    def one():
        widths = [cfg.obs_dim + cfg.act_dim + 1] + [cfg.hidden] * cfg.critic_hidden_layers
        layers = [m for a, b in zip(widths, widths[1:]) for m in (nn.Linear(a, b), act())]
        return nn.Sequential(*layers, nn.Linear(cfg.hidden, cfg.critic_out))

    return nn.ModuleList(one() for _ in range(2))


def _mu_column(cfg: HyperConfig, mu_tilde, obs) -> torch.Tensor:
    """μ̃ as an input column, scaled to unit std: raw μ̃ (|μ̃| ≤ 11) swamped the z-scored state inputs
    (measured: plain TD3 test mean −1.00 with raw μ̃ against −0.56 with μ̃/10, README "Networks")."""
    return (mu_vector(mu_tilde, obs.shape[-2]).to(obs.dtype) * cfg.concat_mu_scale)[:, None]


def plain_act(net: nn.Module, cfg: HyperConfig, obs, mu_tilde) -> torch.Tensor:
    """Actions of a plain actor; ``obs`` (B, obs_dim) or (k, B, obs_dim) images of one batch."""
    mu = _mu_column(cfg, mu_tilde, obs)
    return net(torch.cat([obs, mu if obs.dim() == 2 else mu.expand(obs.shape[0], -1, -1)], -1))


def plain_q(nets, cfg: HyperConfig, obs, actions, mu_tilde) -> List[torch.Tensor]:
    """Each plain critic's output on [obs, action, μ̃]."""
    check_batch("obs", obs, cfg.obs_dim)
    check_batch("actions", actions, cfg.act_dim, obs.shape[0])
    x = torch.cat([obs, actions, _mu_column(cfg, mu_tilde, obs)], 1)
    return [net(x) for net in nets]


class ConcatAgent(nn.Module):
    """Non-hypernetwork baseline: plain MLPs on [obs, μ̃] (65→256→8) and [obs, action, μ̃] (73→256→M)."""

    def __init__(self, cfg: HyperConfig):
        super().__init__()
        self.config = cfg
        self.actor_net = plain_actor(cfg)
        self.critic_nets = plain_critics(cfg)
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
        check_batch("obs", obs, self.config.obs_dim, images=True)
        return plain_act(self.actor_net, self.config, obs, mu_tilde)

    def q_values(self, obs, actions, mu_tilde, weights=None, groups=None):
        return torch.stack(plain_q(self.critic_nets, self.config, obs, actions, mu_tilde))

    def q1(self, obs, actions, mu_tilde, weights=None, groups=None):
        return plain_q(self.critic_nets[:1], self.config, obs, actions, mu_tilde)[0]

    def policy_for(self, mu_tilde_per_env):
        return CachedPolicy(self, mu_tilde_per_env)
