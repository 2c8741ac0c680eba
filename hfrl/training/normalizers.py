"""Online normalisers of the critic pipeline (paper §2.4: "Observations are z-score normalized online via
running Welford statistics (mean and variance); rewards are scaled by their running standard deviation
without mean-centering").

* :class:`RunningMeanStd` — batched Welford / Chan et al. parallel update of per-feature mean and
  (population) variance in float64; ``normalize(x) = clip((x − mean)/sqrt(var + eps), ±clip)``.
* :class:`RewardScaler` — multiplies rewards by ``1/sqrt(var + eps)`` and never subtracts a mean, so the
  sign of the return is preserved. ``mode="return"`` (default, as SB3's VecNormalize and FastTD3): var is
  the running variance of the per-env discounted return G ← γG + r (reset to 0 after a finished episode);
  ``mode="reward"``: var is the running variance of the per-step reward itself; ``"none"``: scale 1.
  Only the critic targets use it; every reported return is the raw env return.

Both are state_dict-able (tensors only) for exact resume. No host sync in ``update``.
"""

from __future__ import annotations

from typing import Dict

import torch

from hfrl.physics.devices import resolve_device

__all__ = ["RunningMeanStd", "RewardScaler"]


class RunningMeanStd:
    """Welford running mean/variance over the leading (batch) axis; ``shape`` = feature shape."""

    def __init__(self, shape=(), device="cpu", eps: float = 1e-8, clip: float = 10.0):
        if eps <= 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        if clip <= 0:
            raise ValueError(f"clip must be > 0, got {clip}")
        self.device = resolve_device(device)  # "cpu:0" → "cpu", as its tensors report it
        self.shape = tuple(shape) if not isinstance(shape, int) else (shape,)
        self.mean = torch.zeros(self.shape, dtype=torch.float64, device=self.device)
        self.var = torch.ones(self.shape, dtype=torch.float64, device=self.device)
        self.count = torch.zeros((), dtype=torch.float64, device=self.device)
        self.eps, self.clip = float(eps), float(clip)

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Merge a batch x of shape (n, *shape) (Chan, Golub & LeVeque pairwise combination)."""
        if tuple(x.shape[1:]) != self.shape:
            raise ValueError(f"x must have shape (n, {', '.join(map(str, self.shape))}), got {tuple(x.shape)}")
        x = x.to(device=self.device, dtype=torch.float64)
        n = float(x.shape[0])
        if n == 0:
            return
        bmean = x.mean(0)
        bvar = x.var(0, unbiased=False)
        tot = self.count + n
        delta = bmean - self.mean
        m2 = self.var * self.count + bvar * n + delta * delta * self.count * n / tot
        # first batch: count = 0 → mean = bmean, var = bvar (the prior var=1 has weight 0)
        self.mean = self.mean + delta * n / tot
        self.var = m2 / tot
        self.count = tot

    @property
    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.eps)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        return y.clamp(-self.clip, self.clip)

    def state_dict(self) -> Dict[str, torch.Tensor]:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, sd: Dict[str, torch.Tensor]) -> None:
        self.mean, self.var = sd["mean"].to(self.device, torch.float64), sd["var"].to(self.device, torch.float64)
        self.count = sd["count"].to(self.device, torch.float64)


class RewardScaler:
    """Scale rewards by a running std without mean-centring (see module docstring)."""

    MODES = ("return", "reward", "none")

    def __init__(self, num_envs: int, gamma: float = 0.99, mode: str = "return", device="cpu", eps: float = 1e-8):
        if mode not in self.MODES:
            raise ValueError(f"mode must be one of {self.MODES}, got {mode!r}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.mode, self.gamma = mode, float(gamma)
        self.device = resolve_device(device)  # "cpu:0" → "cpu", as its tensors report it
        self.rms = RunningMeanStd((), device=device, eps=eps)
        self.ret = torch.zeros(num_envs, dtype=torch.float64, device=self.device)

    @torch.no_grad()
    def update(self, reward: torch.Tensor, done: torch.Tensor) -> None:
        """Feed one vectorised step's raw rewards (E,) and done flags (E,)."""
        r = reward.to(self.device, torch.float64)
        if self.mode == "return":
            self.ret = self.gamma * self.ret + r
            self.rms.update(self.ret)
            self.ret = torch.where(done.to(self.device, torch.bool), torch.zeros_like(self.ret), self.ret)
        elif self.mode == "reward":
            self.rms.update(r)

    @property
    def scale(self) -> torch.Tensor:
        """Multiplier applied to raw rewards (0-dim tensor; 1 before any update or in mode "none")."""
        if self.mode == "none":
            return torch.ones((), dtype=torch.float64, device=self.device)
        s = 1.0 / self.rms.std
        return torch.where(self.rms.count > 1, s, torch.ones_like(s))

    def __call__(self, reward: torch.Tensor) -> torch.Tensor:
        return reward * self.scale.to(reward.dtype)

    def state_dict(self) -> Dict[str, torch.Tensor]:
        return {"rms": self.rms.state_dict(), "ret": self.ret}

    def load_state_dict(self, sd) -> None:
        self.rms.load_state_dict(sd["rms"])
        self.ret = sd["ret"].to(self.device, torch.float64)
