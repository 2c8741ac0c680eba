"""Critic targets and losses of *hyperFastRL* (paper §2.2 "RL to DRL" and §2.4 TQC, Algorithm 1).

* n-step returns R⁽ⁿ⁾ = Σ_{i<n} γ^i r_{t+i} and bootstrap discount γ^{n_eff}(1 − terminated) (§2.4).
* TQC (Kuznetsov et al. 2020): both target critics' M atoms are pooled (2M), sorted, the top d dropped, and
  Y_j = R⁽ⁿ⁾ + γⁿ(1 − done) Z₍ⱼ₎, j = 1..2M−d (§2.4).
* Quantile Huber loss L = (1/B) Σ_i Σ_m Σ_j ρ_{τ̂_m}(Y_j − q_m(s_i, u_i)), τ̂_m = (m − ½)/M,
  ρ_τ(δ) = |τ − 1[δ < 0]| · Huber_κ(δ) (§2.2 and §2.4). Normalisation (default ``reduction="paper"``):
  sum over m and j, mean over the batch, summed over the two critics (each critic has its own loss; their
  sum has the same gradients because the critics share no parameters). ``reduction="mean"`` divides by M·K
  as the original TQC code does.
* TD3 baseline: smoothed target action, y = r + γ min_i Q_i⁻(s′, ũ′), MSE per critic (§2.2).
* Actor objective: maximise the mean of critic 1's quantiles at (s, π(s)) (Algorithm 1), so the loss is its
  negative; for TD3 the mean of Q1.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch


def _check(name: str, cond: bool, want: str, got):
    if not cond:
        raise ValueError(f"{name} must be {want}, got {got}")


def nstep_returns(rewards: torch.Tensor, terminated: torch.Tensor, gamma: float,
                  truncated: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """n-step return, bootstrap discount and effective horizon from per-step rewards.

    rewards, terminated, truncated: (B, n) for steps t..t+n−1. Accumulation stops after the first step that
    terminates or truncates. Returns ``(R (B,), discount (B,), n_eff (B,))`` with
    discount = γ^{n_eff}·(1 − terminated): zero after a true termination, γ^{n_eff} after a time-limit
    truncation (the caller bootstraps from the observation after step n_eff).
    """
    _check("rewards", rewards.dim() == 2, "a (B, n) tensor", tuple(rewards.shape))
    _check("terminated", terminated.shape == rewards.shape, f"shape {tuple(rewards.shape)}", tuple(terminated.shape))
    _check("gamma", 0.0 <= gamma <= 1.0, "in [0, 1]", gamma)
    B, n = rewards.shape
    stop = terminated.bool()
    if truncated is not None:
        _check("truncated", truncated.shape == rewards.shape, f"shape {tuple(rewards.shape)}", tuple(truncated.shape))
        stop = stop | truncated.bool()
    # alive[i] = no stop strictly before step i
    stopped_before = torch.cumsum(stop.to(torch.int64), 1) - stop.to(torch.int64)
    alive = (stopped_before == 0).to(rewards.dtype)
    powers = gamma ** torch.arange(n, dtype=rewards.dtype, device=rewards.device)
    R = (rewards * alive * powers).sum(1)
    n_eff = alive.sum(1)
    last = (n_eff.long() - 1).clamp(min=0)
    term_at_end = terminated.bool().gather(1, last[:, None])[:, 0] & (alive.gather(1, last[:, None])[:, 0] > 0)
    discount = gamma ** n_eff * (1.0 - term_at_end.to(rewards.dtype))
    return R, discount, n_eff


def tqc_target(next_quantiles: torch.Tensor, rewards_n: torch.Tensor, discount_n: torch.Tensor,
               top_drop: int = 5) -> torch.Tensor:
    """(B, 2M − d) sorted truncated targets Y = R⁽ⁿ⁾ + discount · sort(pool(Z⁻))[:2M−d] (no gradient)."""
    _check("next_quantiles", next_quantiles.dim() == 3 and next_quantiles.shape[0] == 2,
           "a (2, B, M) tensor", tuple(next_quantiles.shape))
    _, B, M = next_quantiles.shape
    _check("rewards_n", rewards_n.shape == (B,), f"shape ({B},)", tuple(rewards_n.shape))
    _check("discount_n", discount_n.shape == (B,), f"shape ({B},)", tuple(discount_n.shape))
    _check("top_drop", isinstance(top_drop, int) and 0 <= top_drop < 2 * M, f"an int in [0, {2 * M})", top_drop)
    with torch.no_grad():
        pooled = next_quantiles.permute(1, 0, 2).reshape(B, 2 * M)
        srt = torch.sort(pooled, dim=1).values
        return rewards_n[:, None] + discount_n[:, None] * srt[:, : 2 * M - top_drop]


def huber(delta: torch.Tensor, kappa: float = 1.0) -> torch.Tensor:
    """½δ² for |δ| ≤ κ, κ(|δ| − ½κ) otherwise (the paper's L_δ at κ = 1)."""
    a = delta.abs()
    return torch.where(a <= kappa, 0.5 * delta * delta, kappa * (a - 0.5 * kappa))


def quantile_huber_loss(pred: torch.Tensor, target: torch.Tensor, kappa: float = 1.0,
                        reduction: str = "paper", target_sorted: bool = False) -> torch.Tensor:
    """Quantile Huber loss of predicted quantiles pred (2, B, M) or (B, M) against targets (B, K).

    δ_{i,m,j} = Y_{i,j} − q_{i,m}; weight |τ̂_m − 1[δ < 0]|, τ̂_m = (m − ½)/M. ``reduction="paper"``:
    Σ_m Σ_j, mean over i, summed over critics; ``"mean"``: mean over m and j instead of the sum.
    ``target_sorted=True`` promises rows in ascending order (:func:`tqc_target`'s output) and skips the
    sortedness check, a host sync on CUDA; otherwise unsorted rows are sorted first.
    """
    _check("kappa", kappa > 0, "> 0", kappa)
    _check("reduction", reduction in ("paper", "mean"), "'paper' or 'mean'", reduction)
    _check("target", target.dim() == 2, "a (B, K) tensor", tuple(target.shape))
    p = pred if pred.dim() == 3 else pred[None]
    _check("pred", p.dim() == 3 and p.shape[1] == target.shape[0], f"(2, {target.shape[0]}, M) or "
           f"({target.shape[0]}, M)", tuple(pred.shape))
    return _QuantileHuber.apply(p, target.detach(), float(kappa), reduction == "mean", bool(target_sorted))


class _QuantileHuber(torch.autograd.Function):
    """Exact quantile Huber loss in O(B·M·log K) instead of O(B·M·K) elementwise work.

    For fixed (i, m), δ_j = Y_j − q is monotone in the sorted targets, so the four pieces of ρ_τ
    (δ < −κ, −κ ≤ δ < 0, 0 ≤ δ ≤ κ, δ > κ) are contiguous index ranges found by ``searchsorted``; each piece
    is a polynomial in q with coefficients given by prefix sums of Y and Y² over its range. At paper scale
    this replaces a 2×32768×25×45 (≈ 300 MB) difference tensor with a few (2, B, M) tensors. Prefix sums
    are taken around the per-sample target mean so the quadratic pieces lose little to cancellation. The gradient
    w.r.t. the predictions is computed in the same pass and saved.
    """

    @staticmethod
    def forward(ctx, p, target, kappa, mean, target_sorted):
        C, B, M = p.shape
        K = target.shape[1]
        wd = p.dtype  # centring keeps float32 prefix sums accurate (see test_quantile_huber_float32_*)
        Y = target.to(wd)
        if not target_sorted and not bool((Y[:, 1:] >= Y[:, :-1]).all()):  # sorted rows need no sort
            Y = torch.sort(Y, dim=1).values
        c = Y.mean(1, keepdim=True)
        Y = (Y - c).contiguous()  # (B, K), centred
        zero = Y.new_zeros(B, 1)
        P1 = torch.cat([zero, torch.cumsum(Y, 1)], 1)  # (B, K+1)
        P2 = torch.cat([zero, torch.cumsum(Y * Y, 1)], 1)
        q = (p.to(wd) - c[None]).permute(1, 0, 2).reshape(B, C * M).contiguous()  # (B, C·M)
        k = float(kappa)
        n = C * M
        # one search for the three break points; at an exact tie both neighbouring pieces agree in value and
        # slope (ρ is C¹ at δ = ±κ and zero with zero slope at δ = 0), so left/right placement is immaterial
        idx = torch.searchsorted(Y, torch.cat([q - k, q, q + k], 1))  # (B, 3n)

        def split3(t):  # (B, 3n) -> three contiguous (B, n); strided column slices make every later op ~3x slower
            return t.view(B, 3, n).transpose(0, 1).contiguous().unbind(0)

        n1, n2, n3 = split3(idx.to(wd))
        A1, A2, A3 = split3(P1.gather(1, idx))
        Q1, Q2, Q3 = split3(P2.gather(1, idx))
        q = q.contiguous()
        nb, s1b, s2b = n2 - n1, A2 - A1, Q2 - Q1  # −κ ≤ δ < 0 (count, ΣY, ΣY²)
        nc, s1c, s2c = n3 - n2, A3 - A2, Q3 - Q2  # 0 ≤ δ ≤ κ
        # δ < −κ: count n1, ΣY = A1;  δ > κ: count K − n3, ΣY = ΣY_total − A3
        tau = ((torch.arange(M, dtype=wd, device=p.device) + 0.5) / M).repeat(C)[None]  # (1, C·M)
        # d/dq of the δ < 0 pieces and of the δ ≥ 0 pieces; ρ weights them by (1 − τ) and τ (lerp)
        gneg = torch.addcmul(n1 * k - s1b, nb, q)  # κ n1 + nb q − ΣY_b
        gpos = torch.addcmul(n3 * k - s1c - k * K, nc, q)  # nc q − ΣY_c − κ (K − n3)
        # values: Lneg = q (gneg − ½ nb q) − κ A1 − ½κ² n1 + ½ ΣY²_b
        #         Lpos = q (gpos − ½ nc q) + ½ ΣY²_c + κ (ΣY − A3) + ½κ² n3 − ½κ² K
        lneg = torch.addcmul(gneg, nb, q, value=-0.5).mul_(q).add_(s2b, alpha=0.5).sub_(A1, alpha=k)
        lneg.sub_(n1, alpha=0.5 * k * k)
        lpos = torch.addcmul(gpos, nc, q, value=-0.5).mul_(q).add_(s2c, alpha=0.5).add_(P1[:, -1:] - A3, alpha=k)
        lpos.add_(n3, alpha=0.5 * k * k)
        loss = torch.lerp(lneg, lpos, tau).sum() - 0.5 * k * k * K * B * tau.sum()
        scale = 1.0 / B / (M * K if mean else 1)
        if ctx.needs_input_grad[0]:
            grad = torch.lerp(gneg, gpos, tau).mul_(scale)
            ctx.save_for_backward(grad.reshape(B, C, M).permute(1, 0, 2))
        return loss * scale

    @staticmethod
    def backward(ctx, g):
        (grad,) = ctx.saved_tensors
        return g * grad, None, None, None, None


def smoothed_target_action(action: torch.Tensor, noise_std: float = 0.2, noise_clip: float = 0.5,
                           generator: Optional[torch.Generator] = None,
                           noise: Optional[torch.Tensor] = None) -> torch.Tensor:
    """ũ = clip(π⁻(s′) + clip(N(0, σ²), −c, c), −1, 1) (§2.2 target policy smoothing).

    ``noise``: standard-normal draws of the action's shape, drawn by the caller (a compiled update draws them
    outside the graph: a ``torch.Generator`` inside it is a graph break); otherwise drawn here from
    ``generator``."""
    _check("noise_std", noise_std >= 0, ">= 0", noise_std)
    _check("noise_clip", noise_clip >= 0, ">= 0", noise_clip)
    if noise is None:
        noise = torch.randn(action.shape, generator=generator, dtype=action.dtype, device=action.device)
    elif noise.shape != action.shape:
        raise ValueError(f"noise must have the action's shape {tuple(action.shape)}, got {tuple(noise.shape)}")
    return (action + (noise * noise_std).clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)


def _scalar_q(q: torch.Tensor, name: str) -> torch.Tensor:
    if q.dim() == 3 and q.shape[-1] == 1:
        q = q[..., 0]
    _check(name, q.dim() == 2 and q.shape[0] == 2, "a (2, B) or (2, B, 1) tensor", tuple(q.shape))
    return q


def td3_target(next_q: torch.Tensor, rewards_n: torch.Tensor, discount_n: torch.Tensor) -> torch.Tensor:
    """y = R⁽ⁿ⁾ + discount · min(Q1⁻, Q2⁻), shape (B,), no gradient."""
    q = _scalar_q(next_q, "next_q")
    B = q.shape[1]
    _check("rewards_n", rewards_n.shape == (B,), f"shape ({B},)", tuple(rewards_n.shape))
    _check("discount_n", discount_n.shape == (B,), f"shape ({B},)", tuple(discount_n.shape))
    with torch.no_grad():
        return rewards_n + discount_n * q.min(0).values


def td3_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Σ_i E[(Q_i(s, u) − y)²] over the twin critics."""
    q = _scalar_q(q, "q")
    _check("target", target.shape == (q.shape[1],), f"shape ({q.shape[1]},)", tuple(target.shape))
    return ((q - target.detach()[None]) ** 2).mean(1).sum()


def actor_loss(q: torch.Tensor) -> torch.Tensor:
    """−mean of critic 1's quantiles (or Q1 for TD3); q is (2, B, M) — critic 1 used — or (B, M) / (B,)."""
    _check("q", q.dim() in (1, 2, 3), "a (2, B, M), (B, M) or (B,) tensor", tuple(q.shape))
    if q.dim() == 3:
        _check("q", q.shape[0] == 2, "a (2, B, M) tensor when 3-D", tuple(q.shape))
        q = q[0]
    return -q.mean()
