"""Unique-μ application of generated networks (paper §2.3 eq. ``eq:unique_weight`` and eq. ``eq:target_fwd``).

The hypernetworks run on the U unique μ̃ of a batch only; the generated networks
``h_ℓ = σ_ℓ(s_ℓ ⊙ (W_ℓ h_{ℓ-1}) + b_ℓ)`` are applied per group of samples sharing a μ̃ (samples sorted by group,
one small GEMM per group and layer), so no per-sample weight tensor (B × 70k floats) is ever built. Memory
O(U·P + B·width). Also here: the batch shape checks every agent shares, and :class:`CachedPolicy`, the acting
policy with a fixed μ̃ per environment.
"""

from __future__ import annotations

from typing import Callable, List, Optional, Sequence

import torch
import torch.nn as nn

from hfrl.agents.heads import GroupedWeights
from hfrl.agents.layers import activation


class Groups:
    """Sort order of a batch by group so each group is one contiguous slice (computed once per call).

    One host read per construction (the group sizes, and whether the batch is already grouped). A batch
    that arrives sorted by group — the trainer's stratified sampling — skips the gather/scatter."""

    def __init__(self, idx: torch.Tensor, n_groups: int):
        self.batch = idx.numel()
        self.single = n_groups == 1
        if self.single:
            return
        counts = torch.bincount(idx, minlength=n_groups)
        is_sorted = ((idx[1:] >= idx[:-1]).all() if idx.numel() > 1
                     else torch.ones((), dtype=torch.bool, device=idx.device))
        host = torch.cat([counts, is_sorted.to(counts.dtype).reshape(1)]).tolist()  # the one host sync
        self.counts, self.presorted = host[:-1], bool(host[-1])
        if not self.presorted:
            self.order = torch.argsort(idx, stable=True)
            self.inverse = torch.empty_like(self.order)
            self.inverse[self.order] = torch.arange(idx.numel(), device=idx.device)

    def apply(self, x: torch.Tensor, fns: List[Callable[[torch.Tensor, int], torch.Tensor]]):
        """Each ``fn(rows, g)`` on group g's rows of x: (B, in), or (k, B, in) for k images of one batch (the
        symmetry group's, :meth:`hfrl.training.symmetry.KSSymmetry.average`), whose k·n rows of a group go through
        one call — one GEMM per layer and group instead of k."""
        xk = x if x.dim() == 3 else x[None]
        k = xk.shape[0]
        if self.single:
            outs = [fn(xk.reshape(-1, xk.shape[-1]), 0).reshape(k, xk.shape[1], -1) for fn in fns]
        else:
            xs = xk if self.presorted else xk.index_select(1, self.order)
            segs = xs.split(self.counts, 1)
            outs = [torch.cat([fn(seg.reshape(-1, seg.shape[-1]), g).reshape(k, seg.shape[1], -1)
                               for g, seg in enumerate(segs) if seg.shape[1] > 0], 1) for fn in fns]
            if not self.presorted:
                outs = [o.index_select(1, self.inverse) for o in outs]
        return outs if x.dim() == 3 else [o[0] for o in outs]


def _net_fn(weights: GroupedWeights, acts: Sequence[str]):
    """The generated network as a per-group ``fn(rows, g)``."""
    # fold the per-neuron scale into the rows of W once per call (U·P work instead of B·width), and unbind
    # per group once: indexing W[g] per group would make autograd zero-fill a full (U, out, in) gradient
    # per group (O(U²·P)); unbind's backward stacks the U slices once.
    folded = [(list((W * s[:, :, None]).unbind(0)), list(b.unbind(0))) for W, b, s in weights.layers]

    def fn(x, g):
        h = x
        for (Ws, bs), a in zip(folded, acts):
            h = activation(a, torch.addmm(bs[g], h, Ws[g].t()))
        return h

    return fn


_GROUP_CACHE: dict = {}


def groups_for(mu_tilde: torch.Tensor, weights: GroupedWeights) -> Groups:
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
    groups = Groups(weights.index_of(mu_tilde), weights.mu.numel())
    _GROUP_CACHE["key"] = (mu_tilde, mu_tilde._version, weights.mu, weights.mu._version)
    _GROUP_CACHE["groups"] = groups
    return groups


def apply_generated(x: torch.Tensor, mu_tilde: torch.Tensor, weights: Sequence[GroupedWeights],
                    acts: Sequence[str], groups: Optional[Groups] = None) -> List[torch.Tensor]:
    """Apply one or more generated networks (same grouping) to x (B, in); returns a list of (B, out).

    ``groups``: the batch's grouping from :func:`batch_groups`, for a caller whose batches always have the
    same μ̃ layout (the trainer's stratified sampling); it skips the cache lookup, whose identity and version
    checks are graph breaks under ``torch.compile``. Without it the grouping comes from the cache."""
    for w in weights[1:]:
        if w.mu is not weights[0].mu and not torch.equal(w.mu, weights[0].mu):
            raise ValueError("all weights passed together must be generated for the same mu values")
    if groups is None:
        groups = groups_for(mu_tilde, weights[0])
    elif groups.batch != x.shape[-2]:
        raise ValueError(f"groups were built for a batch of {groups.batch} samples, got {x.shape[-2]}")
    return groups.apply(x, [_net_fn(w, acts) for w in weights])


def batch_groups(mu_tilde: torch.Tensor, mu_unique: torch.Tensor) -> Groups:
    """The grouping of a batch with per-sample μ̃ ``mu_tilde`` under weights generated for the sorted unique
    ``mu_unique`` (one host read), to pass as ``groups=`` to ``act``/``q_values``/``q1`` of every later batch
    with the same μ̃ layout."""
    mu_unique = mu_unique.reshape(-1)
    return Groups(GroupedWeights(mu_unique, []).index_of(mu_tilde), mu_unique.numel())


def check_batch(name: str, x: torch.Tensor, width: int, batch: Optional[int] = None, images: bool = False):
    """x must be (B, width) — or, with ``images``, also (k, B, width): k transformed copies of one batch."""
    ok = x.dim() == 2 or (images and x.dim() == 3)
    if not ok or x.shape[-1] != width or (batch is not None and x.shape[-2] != batch):
        want = f"({batch if batch is not None else 'B'}, {width})"
        raise ValueError(f"{name} must have shape {want}{' or (k, ' + want[1:] if images else ''}, "
                         f"got {tuple(x.shape)}")


def mu_vector(mu_tilde: torch.Tensor, batch: int) -> torch.Tensor:
    """Per-sample μ̃ as a (B,) tensor from (B,) or (B, 1); ValueError for another shape or batch size."""
    if not torch.is_tensor(mu_tilde):
        raise ValueError("mu_tilde must be a tensor of shape (B,) or (B, 1)")
    # a (B,) tensor is passed through as is, so the grouping cache (keyed by tensor identity) hits
    mu = mu_tilde if mu_tilde.dim() == 1 else (mu_tilde.reshape(-1) if mu_tilde.dim() == 2 and mu_tilde.shape[1] == 1
                                               else None)
    if mu is None or mu.numel() != batch:
        raise ValueError(f"mu_tilde must have shape ({batch},) or ({batch}, 1), got {tuple(mu_tilde.shape)}")
    return mu


class CachedPolicy:
    """``obs -> actions`` for a fixed μ̃ per env; actor weights and the grouping are computed once.

    Call :meth:`refresh` (or build a new one with ``agent.policy_for``) after the actor hypernetwork changed.
    ``agent``: a :class:`hfrl.agents.agent.HyperAgent` or :class:`hfrl.agents.concat.ConcatAgent` (whose
    ``actor_weights`` are None: its plain actor is called directly).
    """

    def __init__(self, agent: nn.Module, mu_per_env: torch.Tensor):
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
            self._fn = _net_fn(self.weights, [a for _, _, a in self.agent.config.actor_layers])
            if self._groups is None:
                self._groups = Groups(self.weights.index_of(self.mu), self.weights.mu.numel())
        return self

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        check_batch("obs", obs, self.agent.config.obs_dim, self.mu.numel(), images=True)
        if self.weights is None:
            return self.agent.act(obs, self.mu)
        return self._groups.apply(obs, [self._fn])[0]
