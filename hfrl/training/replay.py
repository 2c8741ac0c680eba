"""Per-env n-step replay buffer on the training device (paper §2.4 "N-step replay buffer", Algorithm 1).

Storage is one ring of ``capacity_per_env`` slots shared by all ``num_envs`` envs (tensors of shape
``(capacity_per_env, num_envs, …)``): the vectorised env steps all envs together, so slot ``p`` of env ``e``
is that env's transition at ring time ``p``, and consecutive slots of one env are consecutive env steps.
Each slot holds the raw transition ``(obs, action, reward, next_obs, terminated, truncated, μ̃)``, where
``next_obs`` is the terminal observation (``info["final_obs"]``) for an env that finished in that step.

n-step returns are formed at sample time (so reward scaling can use the current statistics):
``R = Σ_{i<n_eff} γ^i r_{t+i}``, accumulated up to and including the first step that terminates or
truncates (never across an episode boundary); the bootstrap discount is ``γ^{n_eff}`` after a time-limit
truncation or a complete window and ``0`` after a termination (instability); the bootstrap observation is
``next_obs`` of step ``t + n_eff − 1``. Only windows whose n slots are all written are sampled.

Nothing non-finite is ever stored: :meth:`NStepReplay.add` raises ValueError on the host check (every
``check_every`` adds: 1 on CPU; on CUDA, default 64, non-finite entries are written as 0 meanwhile and
the error is raised at the next check, so the buffer never holds NaN/inf and the hot loop has no
per-step host sync).
"""

from __future__ import annotations

from typing import Dict, Optional

import torch

from hfrl.agents.critics import nstep_returns
from hfrl.physics.devices import resolve_device

__all__ = ["NStepReplay"]

_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "mu")


class NStepReplay:
    """Ring buffer of per-env transitions with n-step sampling (see module docstring)."""

    def __init__(self, capacity_per_env: int, num_envs: int, obs_dim: int = 64, act_dim: int = 8, n_step: int = 3,
                 gamma: float = 0.99, device="cpu", dtype: torch.dtype = torch.float32,
                 check_every: Optional[int] = None):
        for name, v in (("capacity_per_env", capacity_per_env), ("num_envs", num_envs), ("obs_dim", obs_dim),
                        ("act_dim", act_dim), ("n_step", n_step)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if capacity_per_env < n_step:
            raise ValueError(f"capacity_per_env must be >= n_step={n_step}, got {capacity_per_env}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.capacity, self.num_envs, self.n_step, self.gamma = capacity_per_env, num_envs, n_step, float(gamma)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.device = resolve_device(device)  # "cpu:0" → "cpu", as its tensors report it
        if check_every is None:
            check_every = 1 if self.device.type == "cpu" else 64
        if not isinstance(check_every, int) or check_every < 1:
            raise ValueError(f"check_every must be an int >= 1, got {check_every!r}")
        self.check_every = check_every
        C, E, kw = capacity_per_env, num_envs, dict(device=self.device, dtype=dtype)
        self.obs = torch.zeros(C, E, obs_dim, **kw)
        self.action = torch.zeros(C, E, act_dim, **kw)
        self.reward = torch.zeros(C, E, **kw)
        self.next_obs = torch.zeros(C, E, obs_dim, **kw)
        self.terminated = torch.zeros(C, E, dtype=torch.bool, device=self.device)
        self.truncated = torch.zeros(C, E, dtype=torch.bool, device=self.device)
        self.mu = torch.zeros(C, E, **kw)
        self.ptr = 0  # next slot to write
        self.size = 0  # written slots per env (≤ capacity)
        self._adds = 0
        self._bad = torch.zeros((), dtype=torch.bool, device=self.device)

    def __len__(self) -> int:
        """Stored transitions (all envs)."""
        return self.size * self.num_envs

    @property
    def num_sampleable(self) -> int:
        """Transitions that start a complete n-slot window (what :meth:`sample` draws from)."""
        return max(self.size - self.n_step + 1, 0) * self.num_envs

    def add(self, obs, action, reward, next_obs, terminated, truncated, mu) -> None:
        """Store one vectorised step: obs/next_obs (E, obs_dim), action (E, act_dim), reward/terminated/
        truncated/mu (E,). ``next_obs`` must be the terminal observation where the env finished."""
        E = self.num_envs
        shapes = {"obs": (E, self.obs_dim), "action": (E, self.act_dim), "reward": (E,),
                  "next_obs": (E, self.obs_dim), "terminated": (E,), "truncated": (E,), "mu": (E,)}
        vals = dict(obs=obs, action=action, reward=reward, next_obs=next_obs, terminated=terminated,
                    truncated=truncated, mu=mu)
        for name, want in shapes.items():
            v = vals[name]
            if not torch.is_tensor(v) or tuple(v.shape) != want:
                got = tuple(v.shape) if torch.is_tensor(v) else type(v).__name__
                raise ValueError(f"{name} must be a tensor of shape {want}, got {got}")
        p = self.ptr
        bad = self._bad
        for name in ("obs", "action", "reward", "next_obs", "mu"):
            v = vals[name].to(device=self.device, dtype=self.obs.dtype)
            fin = torch.isfinite(v)
            bad = bad | ~fin.all()
            getattr(self, name)[p] = torch.where(fin, v, torch.zeros_like(v))
        self.terminated[p] = vals["terminated"].to(self.device, torch.bool)
        self.truncated[p] = vals["truncated"].to(self.device, torch.bool)
        self._bad = bad
        self.ptr = (p + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self._adds += 1
        if self._adds % self.check_every == 0 and bool(self._bad):
            self._bad = torch.zeros_like(self._bad)
            raise ValueError("replay buffer received a non-finite value (NaN or inf) in obs, action, reward, "
                             "next_obs or mu; allowed: finite values only (stored as 0 instead)")

    def sample(self, batch_size: int, generator: Optional[torch.Generator] = None,
               envs: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        """Uniform sample of ``batch_size`` complete n-step windows.

        ``envs`` (long tensor (batch_size,)) fixes the env of every sample instead of drawing it uniformly —
        the trainer's stratified sampling passes each env B/N_env times, in an order grouped by μ; the
        window start within each env stays uniform.

        Returns dict: ``obs`` (B, D), ``action`` (B, A), ``mu`` (B,), ``reward_n`` (raw n-step return, B),
        ``discount`` (γ^{n_eff}·(1 − terminated), B), ``n_eff`` (B,), ``next_obs`` (bootstrap obs, B, D).
        """
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        n_start = self.size - self.n_step + 1
        if n_start < 1:
            raise ValueError(f"cannot sample: the buffer holds {self.size} steps per env, need n_step={self.n_step}")
        dev = self.device
        oldest = (self.ptr - self.size) % self.capacity
        off = torch.randint(0, n_start, (batch_size,), generator=generator, device=dev)
        if envs is None:
            env = torch.randint(0, self.num_envs, (batch_size,), generator=generator, device=dev)
        else:
            if not torch.is_tensor(envs) or envs.shape != (batch_size,) or envs.dtype != torch.long:
                got = f"{envs.dtype} {tuple(envs.shape)}" if torch.is_tensor(envs) else type(envs).__name__
                raise ValueError(f"envs must be a torch.long tensor of shape ({batch_size},) with env indices in "
                                 f"[0, {self.num_envs}), got {got}")
            env = envs.to(dev)
        start = (oldest + off) % self.capacity
        win = (start[:, None] + torch.arange(self.n_step, device=dev)[None, :]) % self.capacity  # (B, n)
        envw = env[:, None].expand_as(win)
        R, disc, n_eff = nstep_returns(self.reward[win, envw], self.terminated[win, envw], self.gamma,
                                       self.truncated[win, envw])
        last = (start + n_eff.long() - 1) % self.capacity
        return {"obs": self.obs[start, env], "action": self.action[start, env], "mu": self.mu[start, env],
                "reward_n": R, "discount": disc, "n_eff": n_eff, "next_obs": self.next_obs[last, env]}

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> Dict[str, torch.Tensor]:
        """Only the written slots in ring order (oldest first), plus counters — all tensors. A non-finite value
        seen since the last (deferred, CUDA) check raises here rather than being lost with the flag."""
        if bool(self._bad):
            raise ValueError("a non-finite value reached the replay buffer (stored as 0) since the last check")
        idx = (torch.arange(self.size, device=self.device) + (self.ptr - self.size)) % self.capacity
        sd = {name: getattr(self, name)[idx] for name in _FIELDS}
        sd.update(capacity=torch.tensor(self.capacity), size=torch.tensor(self.size), adds=torch.tensor(self._adds))
        return sd

    def load_state_dict(self, sd: Dict[str, torch.Tensor]) -> None:
        if int(sd["capacity"]) != self.capacity:
            raise ValueError(f"checkpoint buffer capacity {int(sd['capacity'])} != this buffer's {self.capacity}")
        size = int(sd["size"])
        for name in _FIELDS:
            t = sd[name].to(self.device)
            if t.shape[0] != size or t.shape[1:] != getattr(self, name).shape[1:]:
                raise ValueError(f"checkpoint buffer field {name} has shape {tuple(t.shape)}, incompatible")
            getattr(self, name)[:size] = t
        self.size, self.ptr, self._adds = size, size % self.capacity, int(sd["adds"])
