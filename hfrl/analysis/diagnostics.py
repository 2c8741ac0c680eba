"""Diagnostics of one policy on the evaluation protocol's initial states (paper §2.5, §3.2): where in an episode,
and why, a policy gains or loses against another (e.g. against LQR) — beyond the paper's tables.

Each function takes ``policy_for`` factories as :mod:`hfrl.experiments.evaluation` does, on the same envs and seeds
(the final test's initial states by default).

* :func:`phase_returns` — the return of each phase of an episode (transient, decay, steady state) per μ
  (:func:`phases_for`).
* :func:`handover_returns` — episodes in which one controller acts for the first k control steps and another
  for the rest (e.g. the policy, then LQR; :func:`handover_policy`): which controller's actions are better in
  which phase, counting what an action costs or gains later in the episode, which :func:`phase_returns` cannot.
* :func:`fixed_point` — where a policy holds the flow at μ (its closed-loop steady state): the cost per step
  there, the action, and both split into Fourier modes (:func:`ring_modes`), to compare with LQR's.
* :func:`action_value_check` — near the target, the true change of Q^π (by simulation) when one action moves,
  against a critic's estimate of it: whether the critics can see what separates a policy from LQR.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import torch

from hfrl.experiments.evaluation import (TEST_SEED, PolicyFor, check_env_kwargs, check_int, check_mu_list,
                                         check_policy_for, evaluate_policy)
from hfrl.physics.baselines import LQR
from hfrl.physics.env import MU_TEST, KSControlEnv

__all__ = ["phases_for", "phase_returns", "handover_policy", "handover_returns", "ring_modes", "fixed_point",
           "action_value_check"]


def phases_for(episode_steps: int = 250) -> tuple:
    """Default episode phases of :func:`phase_returns` (control steps): the transient from the chaotic initial
    state (first 10 %), its decay (to 40 %) and the regulated steady state — (0, 25), (25, 100), (100, 250)
    for the paper's 250-step episodes."""
    T = check_int("episode_steps", episode_steps)
    a, b = max(1, T // 10), max(2, 2 * T // 5)
    return ((0, a), (a, b), (b, T)) if b < T else ((0, T),)


def phase_returns(policy_for: PolicyFor, *, case: int = 1, mu_values: Sequence[float] = MU_TEST,
                  episodes_per_mu: int = 4, windows: Sequence[Sequence[int]] | None = None, seed: int = TEST_SEED,
                  device: torch.device | str = "cpu", episode_steps: int = 250, env_kwargs: dict | None = None) -> dict:
    """The raw return collected in each window ``[a, b)`` of control steps, per μ (mean over episodes), from the same
    initial states as :func:`~hfrl.experiments.evaluation.final_test` by default — where in an episode one policy gains
    or loses against another. Windows must lie in [0, episode_steps] and may not overlap; covering [0, episode_steps)
    they add up to the episodic return; ``None``: :func:`phases_for`. Returns plain lists: ``{"mu", "windows",
    "returns": [window][μ], "total": [μ]}``."""
    T = check_int("episode_steps", episode_steps)
    wins = [tuple(w) for w in (phases_for(T) if windows is None else windows)]
    if (not wins or any(len(w) != 2 or not all(isinstance(v, int) for v in w) for w in wins)
            or any(not 0 <= a < b <= T for a, b in wins)
            or any(w1[1] > w2[0] for w1, w2 in zip(sorted(wins), sorted(wins)[1:]))):
        raise ValueError(f"windows must be non-overlapping (start, stop) int pairs with 0 <= start < stop <= "
                         f"episode_steps={T}, got {windows!r}")
    res = evaluate_policy(policy_for, case=case, mu_values=mu_values, episodes_per_mu=episodes_per_mu, seed=seed,
                          device=device, episode_steps=T, env_kwargs=env_kwargs, keep_rewards=True)
    R = res["rewards"]  # (T, n_mu, E)
    return {"mu": res["mu"], "windows": [list(w) for w in wins],
            "returns": [R[a:b].sum(0).mean(1).tolist() for a, b in wins], "total": res["returns"].mean(1).tolist()}


def handover_policy(first_for: PolicyFor, then_for: PolicyFor, k: int) -> PolicyFor:
    """``first_for``'s policy for control steps 0 … k−1, ``then_for``'s from step k on (evaluate_policy calls the
    policy exactly once per control step, so a counter is the clock)."""
    def policy_for(env):
        first, then = first_for(env), then_for(env)
        step = [0]

        def policy(obs):
            u = first(obs) if step[0] < k else then(obs)
            step[0] += 1
            return u
        return policy
    return policy_for


def handover_returns(first_for: PolicyFor, then_for: PolicyFor, switch_steps: Sequence[int], *, case: int = 1,
                     mu_values: Sequence[float] = MU_TEST, episodes_per_mu: int = 4, seed: int = TEST_SEED,
                     device: torch.device | str = "cpu", episode_steps: int = 250,
                     env_kwargs: dict | None = None) -> dict:
    """For each k in ``switch_steps``: episodes in which ``first_for``'s policy acts for control steps 0 … k−1 and
    ``then_for``'s from step k on (k = 0: ``then`` alone; k = episode_steps: ``first`` alone), from the same initial
    states as :func:`~hfrl.experiments.evaluation.final_test` by default. Comparing k against k = 0 says what
    ``first``'s actions in steps < k are worth, including their effect on the rest of the episode. Returns plain lists:
    ``{"mu", "switch_steps", "returns": [k][μ][episode], "mean": [k]}`` (mean over every μ and episode)."""
    T = check_int("episode_steps", episode_steps)
    check_policy_for(first_for)
    check_policy_for(then_for)
    ks = list(switch_steps) if not isinstance(switch_steps, (int, np.integer)) else None
    if not ks or any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= T for k in ks):
        raise ValueError(f"switch_steps must be a non-empty sequence of ints in [0, episode_steps={T}], "
                         f"got {switch_steps!r}")

    out = {"mu": None, "switch_steps": [int(k) for k in ks], "returns": [], "mean": []}
    for k in out["switch_steps"]:
        res = evaluate_policy(handover_policy(first_for, then_for, k), case=case, mu_values=mu_values,
                              episodes_per_mu=episodes_per_mu, seed=seed, device=device, episode_steps=T,
                              env_kwargs=env_kwargs)
        out["mu"] = res["mu"]
        out["returns"].append(res["returns"].tolist())
        out["mean"].append(res["mean"])
    return out


def _settle(policy_for: PolicyFor, case: int, mu: float, steps: int, clock: int, seed: int, device, kw: dict):
    """One env at μ from the test initial state of ``seed``, after ``steps`` control steps of the policy (an env
    clock of ``clock`` steps, so it does not truncate): ``(env, obs, policy, rewards)``, ``rewards`` the (steps,)
    float64 per-step rewards on the CPU."""
    env = KSControlEnv(num_envs=1, case=case, mu=mu, device=device, seed=seed, staggered=False, episode_steps=clock,
                       **kw)
    obs, _ = env.reset(seed=seed)
    policy = policy_for(env)
    rewards = [torch.zeros(0, dtype=torch.float64, device=env.device)]
    with torch.no_grad():
        for _ in range(steps):
            obs, r, *_ = env.step(policy(obs))
            rewards.append(r.to(torch.float64))
    return env, obs, policy, torch.cat(rewards).cpu()


def ring_modes(u) -> list[float]:
    """Amplitudes of a pattern on n equally spaced points (the actuator ring, or the grid) by Fourier mode
    m = 0 … n/2: ``amp[m]`` = c for u_i = c cos(2π m i / n + φ) (the DFT coefficient |û_m| / n, doubled for
    0 < m < n/2). Accepts a 1-d array or tensor; returns plain floats."""
    v = np.asarray(u.detach().cpu().double() if isinstance(u, torch.Tensor) else u, dtype=np.float64)
    if v.ndim != 1 or v.size < 2 or not np.all(np.isfinite(v)):
        raise ValueError(f"u must be a finite 1-d pattern of at least 2 values, got shape {v.shape}")
    n = v.size
    amp = np.abs(np.fft.rfft(v)) / n
    amp[1:(n + 1) // 2] *= 2  # a cosine's power is split between m and n − m
    return amp.tolist()


def fixed_point(policy_for: PolicyFor, *, case: int = 1, mu: float = 0.0, settle_steps: int = 600,
                average_steps: int = 100, seed: int = TEST_SEED, device="cpu", episode_steps: int = 250,
                env_kwargs: dict | None = None) -> dict:
    """Where a policy holds the flow: its closed-loop steady state at μ.

    The policy acts for ``settle_steps`` control steps from a test initial state (the first of
    :func:`~hfrl.experiments.evaluation.final_test`'s seed by default). Returns plain floats and lists:
    ``cost_per_step`` (−reward at the per-step scale of an ``episode_steps`` episode, mean over the last
    ``average_steps``), the final field ``y`` and action ``u`` = π(y), ``state_rms`` (rms of y − y_ref), ``drift`` (rms
    change of y in the last step: ≈ 0 at a fixed point, large if the policy does not settle), and ``u_modes`` /
    ``e_modes``: :func:`ring_modes` of u over the actuators and of y − y_ref over the grid (m = 0 … N/2)."""
    check_policy_for(policy_for)
    mu_f = check_mu_list("mu", mu)
    if len(mu_f) != 1:
        raise ValueError(f"mu must be a single number, got {mu!r}")
    S = check_int("settle_steps", settle_steps)
    W = check_int("average_steps", average_steps)
    if W > S:
        raise ValueError(f"average_steps must be at most settle_steps={S}, got {W}")
    T = check_int("episode_steps", episode_steps)
    # S − 1 steps, then the last one by hand: the drift compares the fields before and after it
    env, obs, policy, r = _settle(policy_for, case, mu_f[0], S - 1, S + 1, seed, device, check_env_kwargs(env_kwargs))
    with torch.no_grad():
        y, r_last, *_ = env.step(policy(obs))
        u = policy(y)
    r = torch.cat([r, r_last.to(torch.float64).cpu()])
    e = (y - env.reference)[0]
    return {"mu": mu_f[0], "cost_per_step": float(-r[-W:].mean() * (S + 1) / T), "y": y[0].tolist(),
            "u": u[0].tolist(), "state_rms": float(e.pow(2).mean().sqrt()),
            "drift": float((y - obs).pow(2).mean().sqrt()), "u_modes": ring_modes(u[0]), "e_modes": ring_modes(e)}


def action_value_check(policy_for: PolicyFor, q_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
                       | None = None, *, case: int = 1, mu: float = 0.0, direction: torch.Tensor | None = None,
                       eps: Sequence[float] = (0.02, -0.02, 0.1), gamma: float = 0.99, reward_factor: float = 1.0,
                       settle_steps: int = 400, horizon: int = 600, seed: int = TEST_SEED, device="cpu",
                       episode_steps: int = 250, env_kwargs: dict | None = None) -> dict:
    """How well does a critic know the value of one action near the target? Ground truth by simulation.

    The policy runs ``settle_steps`` control steps from a test initial state at μ, to the closed-loop steady
    state s. From s, 1 + len(eps) copies of the env take the first action a₀ = π(s) or a₀ + ε·d (clipped to
    [−1, 1]) and then follow π for ``horizon`` steps: the discounted sums are the true Q^π(s, ·), and
    ``true_dq`` = Q^π(s, a₀ + εd) − Q^π(s, a₀). ``critic_dq`` is the same difference from ``q_fn(obs, actions,
    mu_tilde) -> (n,)`` (the critic's estimate). Both are in the critic's units: raw rewards (per-step scale
    of an ``episode_steps`` episode) × ``reward_factor``. ``direction`` d (unit-normalised): by default from
    the policy's action towards LQR's (:class:`hfrl.physics.baselines.LQR`) at s, so ε > 0 moves towards LQR.

    Returns plain floats and lists: ``mu``, ``eps``, ``true_dq``, ``critic_dq`` (None without ``q_fn``),
    ``q_true`` / ``q_critic`` at a₀, ``offset`` ‖u_LQR(s) − π(s)‖, ``state_rms`` (rms of s − y_ref).
    """
    check_policy_for(policy_for)
    mu_f = check_mu_list("mu", mu)
    if len(mu_f) != 1:
        raise ValueError(f"mu must be a single number, got {mu!r}")
    S, H = check_int("settle_steps", settle_steps, lo=0), check_int("horizon", horizon)
    eps = [float(e) for e in eps]
    if not eps or not all(math.isfinite(e) for e in eps):
        raise ValueError(f"eps must be a non-empty sequence of finite numbers, got {eps!r}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
    kw = check_env_kwargs(env_kwargs)
    T = check_int("episode_steps", episode_steps)
    long = S + H + 1  # one env clock for the whole check: it never truncates; rewards rescaled to T below
    env, obs, policy, _ = _settle(policy_for, case, mu_f[0], S, long, seed, device, kw)
    with torch.no_grad():
        a0 = policy(obs)
        u_lqr = LQR().policy_for(env)(obs)
    d = (u_lqr - a0) if direction is None else torch.as_tensor(direction, dtype=a0.dtype,
                                                                device=a0.device).reshape(1, -1)
    if d.shape != a0.shape or not torch.isfinite(d).all() or float(d.norm()) == 0.0:
        raise ValueError(f"direction must be a finite non-zero vector of {a0.shape[1]} actions, got {direction!r}")
    d = d / d.norm()
    first = torch.cat([a0] + [(a0 + e * d).clamp(-1.0, 1.0) for e in eps])
    n = first.shape[0]
    copies = KSControlEnv(num_envs=n, case=case, mu=mu_f[0], device=device, seed=seed, staggered=False,
                          episode_steps=long, **kw)
    copies.reset(seed=seed)
    copies.v = env.v.repeat(n, 1)
    o = obs.repeat(n, 1)
    follow = policy_for(copies)
    G = torch.zeros(n, dtype=torch.float64, device=copies.device)
    with torch.no_grad():
        for t in range(H):
            o, r, *_ = copies.step(first if t == 0 else follow(o))
            G += gamma ** t * r.to(torch.float64)
    G = G * (long / T) * reward_factor
    out = {"mu": mu_f[0], "eps": eps, "true_dq": (G[1:] - G[0]).tolist(), "q_true": float(G[0]),
           "critic_dq": None, "q_critic": None, "offset": float((u_lqr - a0).norm()),
           "state_rms": float((obs - env.reference).pow(2).mean().sqrt())}
    if q_fn is not None:
        with torch.no_grad():
            q = q_fn(obs.repeat(n, 1), first, env.mu_tilde.repeat(n)).to(torch.float64).reshape(n)
        out["critic_dq"], out["q_critic"] = (q[1:] - q[0]).tolist(), float(q[0])
    return out

