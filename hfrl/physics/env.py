"""Batched, GPU-native KS control environment (paper §2.1, §2.5 "Experimental Setup", Appendix A).

Controlled PDE (periodic on [0, L), L = 22):

    y_t + y y_x + y_xx + y_xxxx = μ cos(4πx/L) + Σ_{i=1}^{8} u_i(t) g_i(x),
    g_i(x) = A exp(−(dist(x, c_i)/σ)²),  A = 1, σ = 0.8, c_i = (i + ½) L/8, periodic distance.

* Actions u ∈ [−1, 1]^8 (finite out-of-range values are clipped), held for ``substeps`` = 4 solver
  steps of dt = 0.05 → control interval Δt_ctrl = 0.2. The paper writes "solver substep Δt = 0.1 …
  four substeps … Δt_ctrl = 0.2", which is inconsistent; we keep Δt_ctrl = 0.2 and four substeps
  (so dt = 0.05). Both are fields.
* Reward (paper §2.1): r_k = −(1/(2 T_max)) (Δx Σ (y − y_ref)² + α Δx Σ u²), α = 0.1, T_max = 250.
* Episodes: 250 control steps (truncation). Staggered start: at the first reset the episode clocks
  are spread uniformly over [0, T_max) so the batch does not end in lock-step. ``time_limit`` < T_max
  (not in the paper; training only) truncates episodes earlier while the reward keeps its 1/(2 T_max)
  scale, so more of the replay data comes from the transient after a reset.
* Reset: 8-mode random sine superposition with mean square 1 (``init_mean_square``), the case's mean
  added, then ``burn_in`` = 100 uncontrolled solver steps with the μ forcing.
* Termination: non-finite values or max|y| > ``max_abs_y`` (30; the L = 22 attractor has
  max|y| ≈ 3.1). The reward of such a step and ``info["final_obs"]`` are computed from the field with
  non-finite entries replaced and values clipped to ±max_abs_y (a large, finite penalty); the env is
  reset in the same step. No non-finite number ever leaves :meth:`step`, for any finite μ: a shadow initial
  state (below) that blows up during its burn-in restarts from a fresh random field, as a blown-up reset
  falls back to its un-burned start (so at extreme μ, e.g. 3000, every step terminates and resets, with
  finite values). ``reset`` refuses only μ that the env's dtype cannot hold (|μ| > 3.4e38 in float32).
* μ outside :data:`MU_EVAL_RANGE` = [−0.3, 0.3] (the evaluation protocol's dense sweep) warns once per env
  instance (a Python ``UserWarning`` naming the range; Python's default filter may also drop an identical
  repeat from the same line of code).
* Cases: 1 = zero reference, k = 0 mode zeroed; 2 = four-mode cosine reference
  y_ref = Σ_{m=1}^{4} a_m cos(2πm x/L) (zero mean); 3 = the same plus a mean ``ref_mean`` with the k = 0
  mode pinned to it. The paper gives no amplitudes; defaults a = (0.4, 0.3, 0.2, 0.1), mean 0.5, chosen
  so the steady feed-forward that holds y_ref needs |u| < 1 over the training μ range (checked in
  tests and notebook 01).
* μ per environment; the hypernetwork sees μ̃ = μ · ``mu_scale`` with mu_scale = 10/0.225, i.e. the
  training grid maps to [−10, 10] (paper Appendix B: "normalized and scaled to ≈ [−10, 10]").

API (gymnasium vector-env conventions, "same-step" autoreset): ``reset(seed=, mu=)`` → (obs, info);
``step(actions)`` → (obs, reward, terminated, truncated, info) with the last observation of every
finished episode in ``info["final_obs"]`` (rows of unfinished envs equal ``obs``). All torch tensors
on the env's device.

Auto-reset without host round-trips: every env owns a *shadow* initial state that is burned in while
the current episode runs (round robin: each control step one of ``shadow_blocks`` = 8 fixed blocks (fewer
with a short ``time_limit``, so the burn-in still fits in one episode)
of shadows rides along in the same batched solve, uncontrolled, so a shadow has its full 100-step
burn-in after 200 control steps, inside one 250-step episode, for 12.5 % extra batch). A finished env
swaps its shadow in with a ``torch.where`` and starts a new shadow; no index gathering, no sync. If an
env terminates again before its shadow is ready, the shadow is used as it is
(``info["burn_in"]`` reports the burn-in steps each new episode actually had). Action validation
needs one host read; it happens every ``check_actions_every`` steps (default 1 on CPU, 64 on CUDA —
non-finite actions are replaced by 0 before stepping, so the state is never corrupted meanwhile).
"""

from __future__ import annotations

import math
import numbers
import time
import warnings
from typing import Sequence

import numpy as np
import torch

from hfrl.physics.devices import resolve_device
from hfrl.physics.ks import KuramotoSivashinsky, random_spectral

MU_TRAIN: tuple[float, ...] = tuple(round(-0.225 + 0.025 * k, 4) for k in range(19))
MU_TEST: tuple[float, ...] = (-0.225, -0.15, -0.075, 0.0, 0.075, 0.15, 0.225, 0.1125, -0.25)
MU_SCALE: float = 10.0 / 0.225
#: the μ range the evaluation protocol covers (its dense generalisation sweep, hfrl.experiments.evaluation);
#: a μ outside it warns once per env instance
MU_EVAL_RANGE: tuple[float, float] = (-0.3, 0.3)
CASES = (1, 2, 3)


def periodic_gaussian_actuators(x: torch.Tensor, L: float, n: int = 8, sigma: float = 0.8,
                                amp: float = 1.0) -> torch.Tensor:
    """(n, N) actuator profiles g_i(x) = amp·exp(−(dist(x, c_i)/σ)²), c_i = (i + ½)L/n, periodic distance."""
    c = (torch.arange(n, dtype=torch.float64) + 0.5) * (L / n)
    d = torch.remainder(x[None, :].to(torch.float64) - c[:, None] + L / 2, L) - L / 2
    return amp * torch.exp(-((d / sigma) ** 2))


def reference_field(x: torch.Tensor, L: float, case: int, amplitudes: Sequence[float], mean: float) -> torch.Tensor:
    """y_ref for the case: 0 (case 1); Σ a_m cos(2πm x/L) (case 2); the same + mean (case 3)."""
    x = x.to(torch.float64)
    if case == 1:
        return torch.zeros_like(x)
    y = sum(a * torch.cos(2 * math.pi * (m + 1) * x / L) for m, a in enumerate(amplitudes))
    return y + (mean if case == 3 else 0.0)


def _is_int(val) -> bool:
    """An integer of any integral type (``np.int64`` included), but not a bool."""
    return isinstance(val, numbers.Integral) and not isinstance(val, (bool, np.bool_))


def _as_mu(mu, num_envs: int, name: str = "mu", dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``mu`` (a real number, a sequence/array of real numbers, or a real tensor; one value or ``num_envs``
    values) as a (num_envs,) float64 CPU tensor, or one ValueError naming ``name`` and what is allowed.
    Values must be finite and representable in ``dtype`` (|μ| ≤ its largest finite value)."""
    allowed = (f"allowed: a real number, or a sequence/array/tensor of num_envs={num_envs} real numbers "
               f"(one value is repeated)")
    if isinstance(mu, (bool, np.bool_, str, bytes)) or (isinstance(mu, torch.Tensor) and mu.dtype == torch.bool):
        raise ValueError(f"{name} must be real numbers, got {mu!r}; {allowed}")
    if isinstance(mu, torch.Tensor):
        if mu.is_complex():
            raise ValueError(f"{name} must be real numbers, got a {mu.dtype} tensor; {allowed}")
        t = mu.detach().to(device="cpu", dtype=torch.float64).flatten()
    elif isinstance(mu, numbers.Real):
        t = torch.tensor([float(mu)], dtype=torch.float64)
    else:
        try:
            vals = list(np.asarray(mu).flatten()) if isinstance(mu, np.ndarray) else list(mu)
        except TypeError:
            raise ValueError(f"{name} must be real numbers, got {type(mu).__name__}; {allowed}") from None
        bad = [v for v in vals if not isinstance(v, numbers.Real) or isinstance(v, (bool, np.bool_))]
        if bad:
            raise ValueError(f"{name} must be real numbers, got {bad[0]!r}; {allowed}")
        t = torch.tensor([float(v) for v in vals], dtype=torch.float64)
    if t.numel() == 1:
        t = t.expand(num_envs).clone()
    if t.numel() != num_envs:
        raise ValueError(f"{name} must be a scalar or have num_envs={num_envs} values, got {t.numel()}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got non-finite values")
    big = torch.finfo(dtype).max
    if bool((t.abs() > big).any()):
        raise ValueError(f"{name} must have |{name}| <= {big:.3g} (the largest finite {dtype}), got "
                         f"{t.abs().max().item():.3g}")
    return t


class KSControlEnv:
    """N parallel forced-KS control problems stepped as one batch (see module docstring)."""

    def __init__(
        self,
        num_envs: int = 1024,
        case: int = 1,
        mu=None,
        device: torch.device | str = "cpu",
        seed: int | None = 0,
        *,
        L: float = 22.0,
        N: int = 64,
        dt: float = 0.05,
        substeps: int = 4,
        episode_steps: int = 250,
        alpha: float = 0.1,
        n_actuators: int = 8,
        actuator_sigma: float = 0.8,
        actuator_amp: float = 1.0,
        mu_grid: Sequence[float] = MU_TRAIN,
        mu_scale: float = MU_SCALE,
        burn_in: int = 100,
        init_mean_square: float = 1.0,
        max_abs_y: float = 30.0,
        staggered: bool = True,
        ref_amplitudes: Sequence[float] = (0.4, 0.3, 0.2, 0.1),
        ref_mean: float = 0.5,
        dtype: torch.dtype = torch.float32,
        backend: str = "auto",
        shadow_blocks: int | None = None,
        time_limit: int | None = None,
        check_actions_every: int | None = None,
        compile: bool = False,
    ):
        if not (_is_int(num_envs) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer (any integral type, not bool), got {num_envs!r}")
        num_envs = int(num_envs)
        if not (_is_int(case) and case in CASES):
            raise ValueError(f"case must be one of {CASES}, got {case!r}")
        case = int(case)
        for name, val in (("substeps", substeps), ("episode_steps", episode_steps), ("n_actuators", n_actuators)):
            if not (_is_int(val) and val >= 1):
                raise ValueError(f"{name} must be a positive integer, got {val!r}")
        substeps, episode_steps, n_actuators = int(substeps), int(episode_steps), int(n_actuators)
        if not (_is_int(burn_in) and burn_in >= 0):
            raise ValueError(f"burn_in must be a non-negative integer, got {burn_in!r}")
        burn_in = int(burn_in)
        if time_limit is None:
            time_limit = episode_steps
        if not (_is_int(time_limit) and 1 <= time_limit <= episode_steps):
            raise ValueError(f"time_limit must be None or an integer in [1, episode_steps={episode_steps}], "
                             f"got {time_limit!r}")
        time_limit = int(time_limit)
        if shadow_blocks is None:
            # 8; with a shorter time limit as few as still give a shadow its full burn-in within one episode
            shadow_blocks = (8 if time_limit == episode_steps
                             else max(1, min(8, time_limit * substeps // max(burn_in, 1))))
        if not (_is_int(shadow_blocks) and shadow_blocks >= 1):
            raise ValueError(f"shadow_blocks must be a positive integer, got {shadow_blocks!r}")
        shadow_blocks = int(shadow_blocks)
        for name, val in (("alpha", alpha), ("max_abs_y", max_abs_y), ("actuator_sigma", actuator_sigma),
                          ("init_mean_square", init_mean_square), ("mu_scale", mu_scale)):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be positive and finite, got {val!r}")
        if len(mu_grid) == 0:
            raise ValueError("mu_grid must contain at least one value")
        self.num_envs, self.case = num_envs, case
        self.device = resolve_device(device)  # "cpu:0" → cpu, "cuda" → cuda:<current>: what tensors report
        self.ks = KuramotoSivashinsky(L=L, N=N, dt=dt, dtype=dtype, device=self.device, backend=backend,
                                      compile=compile)
        self.N, self.L, self.dx = N, float(L), float(L) / N
        self.substeps, self.episode_steps, self.alpha = substeps, episode_steps, float(alpha)
        self.time_limit = time_limit
        self.dt_ctrl = substeps * dt
        self.n_actuators = n_actuators
        self.mu_grid = tuple(float(m) for m in _as_mu(list(mu_grid), len(mu_grid), "mu_grid"))
        self.mu_scale, self.burn_in = float(mu_scale), burn_in
        self.init_mean_square, self.max_abs_y = float(init_mean_square), float(max_abs_y)
        self.staggered = staggered
        self.ref_amplitudes, self.ref_mean = tuple(ref_amplitudes), float(ref_mean)
        self.mean = self.ref_mean if case == 3 else 0.0  # the k = 0 mode is always controlled

        opts = dict(dtype=dtype, device=self.device)
        x = self.ks.x
        self.actuators = periodic_gaussian_actuators(x, L, n_actuators, actuator_sigma, actuator_amp).to(**opts)
        self._G_hat = self.ks.to_spectral(self.actuators)  # (n_act, N)
        self.mu_profile = torch.cos(4 * math.pi * x / L).to(**opts)
        self._c_hat = self.ks.to_spectral(self.mu_profile)  # (N,)
        self.reference = reference_field(x, L, case, self.ref_amplitudes, self.ref_mean).to(**opts)

        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(0 if seed is None else int(seed))
        self._mu_warned = False
        self._mu_request = None if mu is None else self._checked_mu(mu)
        self.mu = torch.zeros(num_envs, **opts)
        self.v = torch.zeros(num_envs, N, **opts)
        self.t = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.episode_return = torch.zeros(num_envs, **opts)
        # Shadow initial states (see module docstring): fixed round-robin blocks, static slices.
        nb = min(shadow_blocks, num_envs)
        size = -(-num_envs // nb)
        self._blocks = [slice(i, min(i + size, num_envs)) for i in range(0, num_envs, size)]
        self.shadow = torch.zeros_like(self.v)
        self.shadow_age = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        if check_actions_every is None:
            check_actions_every = 1 if self.device.type == "cpu" else 64
        if not (_is_int(check_actions_every) and check_actions_every >= 1):
            raise ValueError(f"check_actions_every must be a positive integer, got {check_actions_every!r}")
        self.check_actions_every = int(check_actions_every)
        self._bad_actions = torch.zeros((), dtype=torch.bool, device=self.device)
        self._step_count = 0
        self._needs_reset = True

    # ------------------------------------------------------------------ helpers
    @property
    def mu_tilde(self) -> torch.Tensor:
        """μ̃ = μ · mu_scale, the hypernetwork input (B,)."""
        return self.mu * self.mu_scale

    def _checked_mu(self, mu) -> torch.Tensor:
        """``mu`` validated (:func:`_as_mu`) as (num_envs,) float64; warns (once per env instance) where it leaves
        :data:`MU_EVAL_RANGE`."""
        t = _as_mu(mu, self.num_envs, "mu", self.ks.dtype)
        lo, hi = MU_EVAL_RANGE
        out = (t < lo - 1e-9) | (t > hi + 1e-9)
        if bool(out.any()) and not self._mu_warned:
            self._mu_warned = True
            far = t[out][t[out].abs().argmax()].item()
            warnings.warn(f"mu={far:g} is outside [{lo:g}, {hi:g}], the range the evaluation protocol covers "
                          f"(training grid [{min(MU_TRAIN):g}, {max(MU_TRAIN):g}]); the env runs, but no policy "
                          f"was trained or tested there", UserWarning, stacklevel=3)
        return t

    def default_mu(self) -> torch.Tensor:
        """The training grid repeated so every value gets ⌊B/19⌋ or ⌈B/19⌉ envs."""
        grid = torch.tensor(self.mu_grid, dtype=torch.float64)
        return grid[torch.arange(self.num_envs) % len(grid)]

    def forcing_spectral(self, mu: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        """Spectral forcing μ cos(4πx/L) + Σ u_i g_i for (B,) μ and (B, n_act) u."""
        f = mu[:, None] * self._c_hat
        return f if u is None else f + u @ self._G_hat

    def _random_spectral(self, batch: int) -> torch.Tensor:
        """Random 8-mode fields (:func:`hfrl.physics.ks.random_spectral`) with the case's mean, from the env's
        generator."""
        v = random_spectral(self.ks, batch, 8, self.init_mean_square, self.generator)
        v[:, 0] = self.mean
        return v

    def _fresh_states(self, mu: torch.Tensor) -> torch.Tensor:
        """Random fields burned in uncontrolled (μ forcing only) for ``burn_in`` solver steps. A field that
        blows up during the burn-in (only possible for extreme μ) falls back to its un-burned random start,
        so reset never returns a non-finite observation; the instability then terminates the first step."""
        v0 = self._random_spectral(mu.shape[0])
        v = self.ks.step_spectral(v0, self.forcing_spectral(mu), self.burn_in, mean=self.mean)
        ok = self.ks.to_physical(v).abs().amax(-1) <= self.max_abs_y  # False for NaN too
        return torch.where(ok[:, None], v, v0)

    def _sanitize(self, y: torch.Tensor) -> torch.Tensor:
        m = self.max_abs_y
        return torch.nan_to_num(y, nan=m, posinf=m, neginf=-m).clamp(-m, m)

    def reward(self, y: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """r = −(1/(2 T_max)) (Δx Σ (y − y_ref)² + α Δx Σ u²) per env."""
        e = y - self.reference if self.case != 1 else y
        return -(self.dx * (e * e).sum(-1) + self.alpha * self.dx * (u * u).sum(-1)) / (2 * self.episode_steps)

    # ------------------------------------------------------------------ gym API
    def reset(self, seed: int | None = None, mu=None, options: dict | None = None):
        """Reset all envs. ``mu``: scalar, (num_envs,) values, or None (keep the constructor's choice;
        default: the training grid). Returns (obs (B, N), info)."""
        # checked first, stored after: a bad mu (or seed) leaves the env as it was
        mu_req = self._mu_request if mu is None else self._checked_mu(mu)
        if seed is not None:
            if not _is_int(seed):
                raise ValueError(f"seed must be None or an integer, got {seed!r}")
            self.generator.manual_seed(int(seed))
        self._mu_request = mu_req
        mu_t = self.default_mu() if self._mu_request is None else self._mu_request
        self.mu = mu_t.to(dtype=self.ks.dtype, device=self.device)
        self.v = self._fresh_states(self.mu)
        self.shadow = self._fresh_states(self.mu)
        self.shadow_age = torch.full((self.num_envs,), self.burn_in, dtype=torch.long, device=self.device)
        self._bad_actions = torch.zeros((), dtype=torch.bool, device=self.device)
        self._step_count = 0
        if self.staggered:
            self.t = torch.randint(0, self.time_limit, (self.num_envs,), generator=self.generator, device=self.device)
        else:
            self.t = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self.episode_return = torch.zeros_like(self.mu)
        self._needs_reset = False
        obs = self.ks.to_physical(self.v)
        return obs, {"mu": self.mu, "mu_tilde": self.mu_tilde, "t": self.t.clone()}

    def _check_actions(self, actions) -> torch.Tensor:
        shape = (self.num_envs, self.n_actuators)
        if not isinstance(actions, torch.Tensor):
            raise ValueError(f"actions must be a torch.Tensor of shape {shape}, got {type(actions).__name__}")
        if tuple(actions.shape) != shape:
            raise ValueError(f"actions must have shape {shape} (num_envs, n_actuators), got {tuple(actions.shape)}")
        if not actions.is_floating_point():
            raise ValueError(f"actions must be a floating-point tensor, got dtype {actions.dtype}")
        if actions.device != self.device:  # both resolved: "cpu"/"cpu:0", "cuda"/"cuda:0" compare equal
            raise ValueError(f"actions must be on the env's device {self.device}, got {actions.device}")
        return actions

    def step(self, actions: torch.Tensor):
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        actions = self._check_actions(actions)
        u = actions.to(self.ks.dtype)
        finite_u = torch.isfinite(u)
        self._bad_actions = self._bad_actions | ~finite_u.all()
        self._step_count += 1
        if self._step_count % self.check_actions_every == 0 and bool(self._bad_actions):
            self._bad_actions = torch.zeros_like(self._bad_actions)
            raise ValueError("actions must be finite (got NaN or inf); allowed: finite values, clipped to [-1, 1]")
        u = torch.where(finite_u, u.clamp(-1.0, 1.0), torch.zeros_like(u))
        # One block of shadow initial states rides along in the same batched solve (μ forcing only).
        blk = self._blocks[self._step_count % len(self._blocks)]
        fresh = self._random_spectral(self.num_envs)  # new shadows for the envs that finish (same draws as ever)
        vs = self.ks.step_spectral(torch.cat([self.v, self.shadow[blk]]),
                                   torch.cat([self.forcing_spectral(self.mu, u), self.forcing_spectral(self.mu[blk])]),
                                   self.substeps, mean=self.mean)
        v = vs[: self.num_envs]
        shadow, age = self.shadow, self.shadow_age
        # A shadow that blew up on its ride (only for extreme μ) restarts from a fresh random field, as reset falls
        # back to the un-burned start: so a swapped-in shadow is always finite and within max_abs_y.
        new = vs[self.num_envs:]
        ok = self.ks.to_physical(new).abs().amax(-1) <= self.max_abs_y  # False for NaN too
        shadow[blk] = torch.where(ok[:, None], new, fresh[blk])
        age[blk] = torch.where(ok, age[blk] + self.substeps, torch.zeros_like(age[blk]))
        y = self.ks.to_physical(v)
        # NaN fails every comparison, so this also flags non-finite fields.
        terminated = ~(y.abs().amax(-1) <= self.max_abs_y)
        y_clean = self._sanitize(y)  # identical to y wherever the env did not terminate
        reward = self.reward(y_clean, u)
        t = self.t + 1
        truncated = (t >= self.time_limit) & ~terminated
        done = terminated | truncated
        ep_ret = self.episode_return + reward
        zero = torch.zeros_like(ep_ret)
        info = {"final_obs": y_clean, "mu": self.mu, "mu_tilde": self.mu_tilde, "done": done,
                "episode_return": torch.where(done, ep_ret, zero),
                "episode_length": torch.where(done, t, torch.zeros_like(t))}

        # Auto-reset finished envs from their shadows; give them new shadows.
        d = done[:, None]
        info["burn_in"] = torch.where(done, age, torch.zeros_like(age))
        v = torch.where(d, shadow, v)
        obs = self.ks.to_physical(v)  # equals y_clean wherever the env did not finish
        self.shadow = torch.where(d, fresh, shadow)
        self.shadow_age = torch.where(done, torch.zeros_like(age), age)
        self.v, self.t = v, torch.where(done, torch.zeros_like(t), t)
        self.episode_return = torch.where(done, zero, ep_ret)
        return obs, reward, terminated, truncated, info

    def model_rollout(self, y: torch.Tensor, policy, steps: int, mu: torch.Tensor | None = None, gamma: float = 1.0):
        """This env's dynamics as a differentiable model: ``steps`` control steps from the fields ``y`` (B, N) at
        the physical μ ``mu`` (B,) (default: the env's own, B = num_envs), each with the actions ``policy(y)``
        (clipped to [−1, 1] as :meth:`step` does), without touching the env's state (no shadows, resets or
        time limit). Used by the trainer's model-based actor objective and :mod:`hfrl.training.finetune`.
        Returns (Σ_t γ^t r_t (B,), 1 for the rows that stayed within ``max_abs_y`` and 0 for the others (B,),
        the final fields (B, N), sanitised as :meth:`step` sanitises them)."""
        mu = self.mu if mu is None else mu.to(self.ks.dtype)
        ret = torch.zeros(y.shape[0], dtype=self.ks.dtype, device=y.device)
        ok = torch.ones_like(ret)
        y = y.to(self.ks.dtype)
        for t in range(steps):
            u = policy(y).to(self.ks.dtype).clamp(-1.0, 1.0)
            with torch.autocast(self.device.type, enabled=False):  # the solver in its own dtype under a bf16 caller
                v = self.ks.step_spectral(self.ks.to_spectral(y), self.forcing_spectral(mu, u), self.substeps,
                                          mean=self.mean)
                y = self.ks.to_physical(v)
            ok = ok * (y.abs().amax(-1) <= self.max_abs_y).to(ok.dtype)  # NaN compares False
            y = self._sanitize(y)
            ret = ret + gamma ** t * self.reward(y, u)
        return ret, ok, y

    # ------------------------------------------------------------------ introspection
    def state_dict(self) -> dict:
        """Everything needed to continue bit-for-bit (for checkpoints)."""
        return {"v": self.v, "t": self.t, "mu": self.mu, "episode_return": self.episode_return,
                "shadow": self.shadow, "shadow_age": self.shadow_age, "step_count": torch.tensor(self._step_count),
                "generator": self.generator.get_state()}

    def load_state_dict(self, sd: dict) -> None:
        self.v, self.t, self.mu = sd["v"].to(self.device), sd["t"].to(self.device), sd["mu"].to(self.device)
        self.episode_return = sd["episode_return"].to(self.device)
        self.shadow, self.shadow_age = sd["shadow"].to(self.device), sd["shadow_age"].to(self.device)
        self._step_count = int(sd["step_count"])
        self.generator.set_state(sd["generator"])
        self._needs_reset = False


def measure_throughput(num_envs: int, n_steps: int = 50, device="cpu", warmup: int = 5, **env_kwargs) -> float:
    """Control steps per second (summed over envs; 4 solver steps each) for random actions."""
    env = KSControlEnv(num_envs=num_envs, device=device, seed=0, **env_kwargs)
    env.reset()
    g = torch.Generator(device=env.device).manual_seed(0)
    a = torch.rand(num_envs, env.n_actuators, generator=g, device=env.device) * 2 - 1
    for _ in range(warmup):
        env.step(a)
    if env.device.type == "cuda":
        torch.cuda.synchronize(env.device)
    t = time.perf_counter()
    for _ in range(n_steps):
        env.step(a)
    if env.device.type == "cuda":
        torch.cuda.synchronize(env.device)
    return n_steps * num_envs / (time.perf_counter() - t)
