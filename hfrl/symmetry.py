"""Symmetries of the forced KS control problem, case 1 (paper §2.1) — for replay augmentation and an
equivariant policy.

The controlled PDE on the periodic domain [0, L),

    y_t + y y_x + y_xx + y_xxxx = μ cos(4πx/L) + Σ_{i<n} u_i g(x − c_i),   c_i = (i + ½) L/n,

is equivariant under the translations T_s: y(x) ↦ y(x − s) and the reflection R: y(x) ↦ −y(−x) (both leave
the KS operator's form unchanged). They act on the rest of the problem as follows:

* forcing: T_s maps μ cos(4πx/L) to μ cos(4π(x − s)/L), which is again of the form μ' cos(4πx/L) only for
  s = kL/4, with μ' = (−1)^k μ; R maps μ to −μ;
* actuators (Gaussians centred at c_i, even in x): T_{kL/n} maps u_i to u_{i−k}; R maps c_i to
  −c_i = c_{n−1−i} and so u_i to −u_{n−1−i};
* reward (case 1, y_ref = 0): Δx Σ y² + αΔx Σ u² is invariant under every element.

So at a fixed μ the problem is invariant under the four elements {1, T_{L/2}, R∘T_{L/4}, R∘T_{3L/4}} (the
Klein four-group; every element is its own inverse): if (y, u) ↦ y' is one control step at μ, then
(g·y, g·u) ↦ g·y' is one at μ too, with the same reward. On the grid x_j = jL/N (N divisible by 4) and with
n divisible by 4 actuators the elements are exact index permutations with signs (tested against the solver
in tests/test_symmetry.py). Cases 2–3 track a reference y_ref = Σ a_m cos(2πmx/L) (+ mean) that these
elements do not preserve, so they have no such symmetry here.

Uses (``TrainConfig.symmetry``):

* ``"augment"``: every sampled transition is replaced by its image under a random element (obs, action and
  next obs transformed alike; reward, discount and μ unchanged) — four times the distinct data, for free;
* ``"equivariant"``: augmentation, and the actor is averaged over the group, π_G(y) = ¼ Σ_g g·π(g·y), wherever
  it is used (acting, evaluation, actor loss, target actions), so the policy is exactly equivariant: its
  errors cannot break the symmetry (for example a constant action offset at μ = 0).
"""

from __future__ import annotations

from typing import Callable, Optional

import torch

from .config import SYMMETRIES  # the TrainConfig.symmetry values

__all__ = ["SYMMETRIES", "KSSymmetry"]


class KSSymmetry:
    """The μ-preserving symmetry group of case 1 as index permutations and signs (see module docstring).

    Element g = 0..3 is (k, reflect) ∈ ((0, no), (2, no), (1, yes), (3, yes)): the translation by kL/4, then
    the reflection if ``reflect``.
    """

    ELEMENTS = ((0, False), (2, False), (1, True), (3, True))

    def __init__(self, n_grid: int = 64, n_actuators: int = 8, device="cpu"):
        for name, n in (("n_grid", n_grid), ("n_actuators", n_actuators)):
            if not isinstance(n, int) or n < 4 or n % 4:
                raise ValueError(f"{name} must be a positive multiple of 4 (quarter-domain shifts), got {n!r}")
        self.n_grid, self.n_actuators = n_grid, n_actuators
        self.device = torch.device(device)
        obs_idx, act_idx, sign = [], [], []
        j, i = torch.arange(n_grid), torch.arange(n_actuators)
        for k, reflect in self.ELEMENTS:
            oj = (j - k * n_grid // 4) % n_grid  # (T y)_j = y_{j − kN/4}
            ai = (i - k * n_actuators // 4) % n_actuators  # (T u)_i = u_{i − kn/4}
            if reflect:  # (R z)_j = −z_{−j} on the grid, −z_{n−1−i} on the actuators
                oj, ai = oj[(-j) % n_grid], ai[n_actuators - 1 - i]
            obs_idx.append(oj)
            act_idx.append(ai)
            sign.append(-1.0 if reflect else 1.0)
        self.obs_idx = torch.stack(obs_idx).to(self.device)  # (4, N)
        self.act_idx = torch.stack(act_idx).to(self.device)  # (4, n)
        self.sign = torch.tensor(sign, device=self.device)  # (4,)

    @property
    def order(self) -> int:
        return len(self.ELEMENTS)

    def _apply(self, x: torch.Tensor, g, idx: torch.Tensor) -> torch.Tensor:
        if isinstance(g, int):
            return x[:, idx[g]] * self.sign[g].to(x.dtype)
        return torch.gather(x, 1, idx[g]) * self.sign[g].to(x.dtype)[:, None]

    def obs(self, y: torch.Tensor, g) -> torch.Tensor:
        """g·y for fields (B, N); ``g`` an element index (int) or one per row (long tensor (B,))."""
        return self._apply(y, g, self.obs_idx)

    def action(self, u: torch.Tensor, g) -> torch.Tensor:
        """g·u for actions (B, n)."""
        return self._apply(u, g, self.act_idx)

    def augment(self, batch: dict, generator: Optional[torch.Generator] = None) -> dict:
        """A replay batch (``obs``, ``action``, ``next_obs`` …) with every row moved by its own random element."""
        obs = batch["obs"]
        g = torch.randint(0, self.order, (obs.shape[0],), generator=generator, device=obs.device)
        out = dict(batch)
        out["obs"], out["next_obs"] = self.obs(obs, g), self.obs(batch["next_obs"], g)
        out["action"] = self.action(batch["action"], g)
        return out

    def average(self, policy: Callable[[torch.Tensor], torch.Tensor], y: torch.Tensor) -> torch.Tensor:
        """The group-averaged (equivariant) policy ¼ Σ_g g·π(g·y) (each g is its own inverse).

        ``policy`` is called once, on the four images stacked as (4, B, N), and must return (4, B, n) — the
        agents' ``act`` and policies accept such a leading image dimension and run each layer as one GEMM per
        μ group over all images (a quarter of the calls of four separate passes)."""
        out = policy(torch.stack([self.obs(y, g) for g in range(self.order)]))
        return sum(self.action(out[g], g) for g in range(self.order)) / self.order
