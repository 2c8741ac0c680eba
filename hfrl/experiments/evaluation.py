"""Evaluation protocol (paper §2.4 "time horizons", §2.5 "Experimental Setup", Figs. 2–4).

A *policy factory* ``policy_for(env) -> policy`` is evaluated, where ``policy(obs (B, N)) -> actions (B, 8)``
on env.device — the same interface as :mod:`hfrl.physics.baselines`, so every RL result and every baseline go through
exactly the same code. ``policy_for`` is called once per evaluation, after the reset, so it may read env.mu,
env.mu_tilde, env.reference, env.case. It must be deterministic for the paper's protocol (trainers pass
their actor without exploration noise).

* :func:`evaluate_policy` — the core: all episodes in ONE batched :class:`~hfrl.physics.env.KSControlEnv`
  (num_envs = len(μ) × episodes, μ-major: env i·E + j is episode j of μ_i), ``staggered=False`` and a fixed
  ``seed``, so every policy and baseline sees the same initial states (random 8-mode fields + 100-step
  uncontrolled burn-in, §2.1). Exactly ``episode_steps`` control steps; the episodic return is the sum of the
  raw env rewards (§2.5: reported returns are raw, never normalised). An env that terminates (blow-up) keeps
  its return up to and including the terminating step (whose reward carries the large clipped penalty) and
  stops accumulating; ``lengths`` reports it. No host synchronisation inside the loop.
* :func:`periodic_eval` — the paper's periodic evaluation: 10 episodes "over the training μ grid", one each at
  μ = MU_TRAIN[i·19 // 10], i = 0 … 9 (indices 0, 1, 3, 5, 7, 9, 11, 13, 15, 17, i.e. μ = −0.225, −0.2,
  −0.15, −0.1, −0.05, 0, 0.05, 0.1, 0.15, 0.2: a spread over the grid; the paper does not say which μ), seed
  :data:`EVAL_SEED`; mean/min/max of the raw returns (Fig. 2b, 3 "mean and min–max ranges across 10 evaluation
  episodes").
* :func:`final_test` — the 9 test values MU_TEST (7 seen, 0.1125 interpolation, −0.25 extrapolation; §2.5),
  several episodes each, plus a dense sweep μ ∈ [−0.3, 0.3] for the generalisation curve, seeds
  :data:`TEST_SEED` / :data:`DENSE_SEED`. Returns a JSON-serialisable dict of plain floats and lists;
  a non-finite return raises ``RuntimeError`` (it never goes into a results file). With
  ``episodes_per_mu=WIDE_EPISODES``, ``seed=WIDE_SEED`` and no dense sweep it is the *wide* test
  (:func:`hfrl.analysis.wide.wide_test`): the same 9 μ on many fresh initial states, for paired comparisons that
  can resolve gaps of 10⁻³ (a profile's few test states are shared by every policy and seed).
* :func:`record_rollout` — one long rollout for heatmaps: T_heat = 1000 control steps, u = 0 for the first
  ``control_from`` = 500 steps, then the policy (§2.4: "control activated after step 500").
* :func:`check_int`, :func:`check_mu_list`, :func:`check_env_kwargs`, :func:`check_policy_for` — the argument
  checks of these functions, shared with the diagnostics built on them (:mod:`hfrl.analysis`).

Every seed of the protocol is defined here, so that they stay apart from each other.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import torch

from hfrl.physics.devices import resolve_device
from hfrl.physics.env import MU_EVAL_RANGE, MU_TEST, MU_TRAIN, KSControlEnv

PolicyFor = Callable[[KSControlEnv], Callable[[torch.Tensor], torch.Tensor]]

#: seed of :func:`evaluate_policy` by default and of :func:`periodic_eval`
EVAL_SEED: int = 12345
#: seed of the 9-μ final test
TEST_SEED: int = 20250
#: seed of the dense generalisation sweep
DENSE_SEED: int = 20251
#: seed of the heatmap rollouts
ROLLOUT_SEED: int = 777
#: seed and initial states per μ of the wide test (hfrl.analysis.wide.wide_test), apart from every other seed here
WIDE_SEED: int = 20252
WIDE_EPISODES: int = 64
#: dense sweep of the generalisation curve
DENSE_MU: np.ndarray = np.linspace(*MU_EVAL_RANGE, 25)  # the range beyond which the env warns
#: number of periodic-evaluation episodes (paper: 10)
N_EVAL_EPISODES: int = 10

__all__ = ["evaluate_policy", "periodic_eval", "final_test", "record_rollout", "periodic_eval_mu", "check_int",
           "check_mu_list", "check_env_kwargs", "check_policy_for", "PolicyFor",
           "EVAL_SEED", "TEST_SEED", "DENSE_SEED", "ROLLOUT_SEED", "WIDE_SEED", "WIDE_EPISODES", "DENSE_MU",
           "N_EVAL_EPISODES"]


def check_int(name: str, v, lo: int = 1) -> int:
    """``v`` as an int, if it is an integer (not a bool) of at least ``lo``; ValueError naming ``name`` otherwise."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def check_mu_list(name: str, mu_values) -> list[float]:
    """``mu_values`` (a number or a sequence) as a non-empty list of finite floats; ValueError naming ``name``."""
    try:
        mus = [float(m) for m in np.atleast_1d(np.asarray(mu_values, dtype=np.float64))]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a non-empty sequence of finite numbers, got {mu_values!r}") from None
    if len(mus) == 0 or not all(math.isfinite(m) for m in mus):
        raise ValueError(f"{name} must be a non-empty sequence of finite numbers, got {mu_values!r}")
    return mus


def check_env_kwargs(env_kwargs) -> dict:
    """Further KSControlEnv settings; the ones the protocol itself fixes are refused."""
    kw = dict(env_kwargs or {})
    clash = {"num_envs", "case", "mu", "device", "seed", "staggered", "episode_steps", "time_limit"} & set(kw)
    if clash:
        raise ValueError(f"env_kwargs must not set {sorted(clash)}; they are arguments of the evaluation functions")
    return kw


def check_policy_for(policy_for) -> None:
    """ValueError unless ``policy_for`` is callable (a factory env -> policy)."""
    if not callable(policy_for):
        raise ValueError(f"policy_for must be a callable env -> policy, got {type(policy_for).__name__}")


def _summary(returns: torch.Tensor) -> dict:
    flat = returns.flatten()
    return {"mean": float(flat.mean()), "min": float(flat.min()), "max": float(flat.max()),
            "std": float(flat.std(correction=0))}


def evaluate_policy(policy_for: PolicyFor, *, case: int = 1, mu_values: Sequence[float], episodes_per_mu: int = 1,
                    seed: int = EVAL_SEED, device: torch.device | str = "cpu", episode_steps: int = 250,
                    env_kwargs: dict | None = None, keep_rewards: bool = False) -> dict:
    """Run ``episodes_per_mu`` episodes at every μ in one batched env (see module docstring).

    Returns ``{"mu": [...], "returns": (len(mu), episodes) float64 CPU tensor, "lengths": same shape (int64),
    "terminated": number of episodes ended by blow-up, "mean", "min", "max", "std": floats over all episodes}``,
    and with ``keep_rewards=True`` also ``"rewards"``: (episode_steps, len(mu), episodes) float64 CPU tensor of
    the per-step rewards (0 after a termination), whose sum over steps is ``returns``.
    ``env_kwargs`` go to :class:`~hfrl.physics.env.KSControlEnv` (not num_envs, case, mu, device, seed, staggered,
    episode_steps).
    """
    check_policy_for(policy_for)
    mus = check_mu_list("mu_values", mu_values)
    E = check_int("episodes_per_mu", episodes_per_mu)
    T = check_int("episode_steps", episode_steps)
    seed = check_int("seed", seed, lo=0)
    kw = check_env_kwargs(env_kwargs)
    dev = resolve_device(device)  # one spelling per device ("cpu:0" is "cpu"), the one its tensors report
    n = len(mus) * E
    mu_env = torch.tensor(mus, dtype=torch.float64).repeat_interleave(E)
    env = KSControlEnv(num_envs=n, case=case, mu=mu_env, device=dev, seed=seed, staggered=False,
                       episode_steps=T, **kw)
    obs, _ = env.reset(seed=seed)
    policy = policy_for(env)
    ret = torch.zeros(n, dtype=torch.float64, device=dev)
    alive = torch.ones(n, dtype=torch.bool, device=dev)
    length = torch.zeros(n, dtype=torch.long, device=dev)
    steps = []
    with torch.no_grad():
        for _ in range(T):
            actions = policy(obs)
            obs, r, term, _, _ = env.step(actions)
            r = torch.where(alive, r.to(dev, torch.float64), torch.zeros_like(ret))
            ret = ret + r
            if keep_rewards:
                steps.append(r)
            length = length + alive.long()
            alive = alive & ~term
    returns = ret.cpu().reshape(len(mus), E)
    if not torch.isfinite(returns).all():
        raise RuntimeError("evaluate_policy: non-finite episodic return (the env should never produce one)")
    out = {"mu": mus, "returns": returns, "lengths": length.cpu().reshape(len(mus), E),
           "terminated": int((~alive).sum())}
    out.update(_summary(returns))
    if keep_rewards:
        out["rewards"] = torch.stack(steps).cpu().reshape(T, len(mus), E)
    return out


def periodic_eval_mu(n_episodes: int = N_EVAL_EPISODES, mu_grid: Sequence[float] = MU_TRAIN) -> list[float]:
    """μ of the periodic evaluation: ``mu_grid[i·len(grid) // n]`` for i < n (one episode each), cycling the
    grid when n exceeds its length."""
    n = check_int("n_episodes", n_episodes)
    g = list(mu_grid)
    if not g:
        raise ValueError("mu_grid must contain at least one value")
    return [float(g[(i * len(g) // n) % len(g)]) for i in range(n)]


def periodic_eval(policy_for: PolicyFor, case: int = 1, n_episodes: int = N_EVAL_EPISODES, *,
                  seed: int = EVAL_SEED, device: torch.device | str = "cpu", episode_steps: int = 250,
                  env_kwargs: dict | None = None, mu_grid: Sequence[float] = MU_TRAIN) -> dict:
    """The paper's periodic evaluation (module docstring). Returns plain floats/lists:
    ``{"mu", "returns", "mean", "min", "max", "std", "terminated"}``."""
    mus = periodic_eval_mu(n_episodes, mu_grid)
    res = evaluate_policy(policy_for, case=case, mu_values=mus, episodes_per_mu=1, seed=seed, device=device,
                          episode_steps=episode_steps, env_kwargs=env_kwargs)
    return {"mu": mus, "returns": [float(r) for r in res["returns"][:, 0]], "mean": res["mean"], "min": res["min"],
            "max": res["max"], "std": res["std"], "terminated": res["terminated"]}


def final_test(policy_for: PolicyFor, case: int = 1, episodes_per_mu: int = 5, *,
               dense_mu: Sequence[float] | None = DENSE_MU, dense_episodes: int = 2, test_mu: Sequence[float] = MU_TEST,
               seed: int = TEST_SEED, dense_seed: int = DENSE_SEED, device: torch.device | str = "cpu",
               episode_steps: int = 250, env_kwargs: dict | None = None) -> dict:
    """Post-training test (module docstring). ``dense_mu=None`` (or empty) skips the sweep.

    Returns a JSON-serialisable dict::

        {"case", "episodes_per_mu", "seed", "test_mu": [9], "returns": [[E] × 9], "per_mu_mean": [9],
         "per_mu_min", "per_mu_max", "mean", "min", "max", "std", "terminated",
         "dense": {"mu": [...], "mean": [...], "min": [...], "max": [...], "episodes", "seed"} | None}
    """
    mus = check_mu_list("test_mu", test_mu)
    res = evaluate_policy(policy_for, case=case, mu_values=mus, episodes_per_mu=episodes_per_mu, seed=seed,
                          device=device, episode_steps=episode_steps, env_kwargs=env_kwargs)
    R = res["returns"]
    out = {"case": int(case), "episodes_per_mu": int(episodes_per_mu), "seed": int(seed),
           "episode_steps": int(episode_steps), "test_mu": mus, "returns": R.tolist(),
           "per_mu_mean": R.mean(1).tolist(), "per_mu_min": R.min(1).values.tolist(),
           "per_mu_max": R.max(1).values.tolist(), "mean": res["mean"], "min": res["min"], "max": res["max"],
           "std": res["std"], "terminated": res["terminated"], "dense": None}
    if dense_mu is not None and len(np.atleast_1d(dense_mu)) > 0:
        dm = check_mu_list("dense_mu", dense_mu)
        rd = evaluate_policy(policy_for, case=case, mu_values=dm, episodes_per_mu=dense_episodes, seed=dense_seed,
                             device=device, episode_steps=episode_steps, env_kwargs=env_kwargs)
        D = rd["returns"]
        out["dense"] = {"mu": dm, "mean": D.mean(1).tolist(), "min": D.min(1).values.tolist(),
                        "max": D.max(1).values.tolist(), "episodes": int(dense_episodes), "seed": int(dense_seed),
                        "terminated": rd["terminated"]}
    return out


def record_rollout(policy_for: PolicyFor, case: int = 1, mu: float = 0.0, T_heat: int = 1000,
                   control_from: int = 500, *,
                   seed: int = ROLLOUT_SEED, device: torch.device | str = "cpu", reward_steps: int = 250,
                   env_kwargs: dict | None = None) -> dict:
    """One heatmap rollout of ``T_heat`` control steps at a single μ; u = 0 for steps k < ``control_from``, the
    policy afterwards (the first controlled action is applied to y_{control_from}).

    The env is built with ``episode_steps = T_heat`` so it never truncates mid-rollout; rewards are rescaled to
    the standard per-step scale of a ``reward_steps`` = 250 step episode (r · T_heat / reward_steps), so they are
    comparable with training rewards. If the field blows up the env resets it (``terminated`` marks the step).

    Returns numpy arrays: ``y`` (T_heat+1, N) float32 (y[0] the initial state), ``actions`` (T_heat, 8) float32
    (the clipped actions applied), ``rewards`` (T_heat,) float64, ``terminated`` (T_heat,) bool, ``x`` (N,),
    ``t`` (T_heat+1,) times, ``reference`` (N,), and ``mu``, ``case``, ``control_from``, ``dt_ctrl``, ``seed``.
    """
    check_policy_for(policy_for)
    T = check_int("T_heat", T_heat)
    c0 = check_int("control_from", control_from, lo=0)
    if c0 > T:
        raise ValueError(f"control_from must be in [0, T_heat={T}], got {control_from!r}")
    rs = check_int("reward_steps", reward_steps)
    mu_f = check_mu_list("mu", mu)
    if len(mu_f) != 1:
        raise ValueError(f"mu must be a single number, got {mu!r}")
    kw = check_env_kwargs(env_kwargs)
    dev = resolve_device(device)
    env = KSControlEnv(num_envs=1, case=case, mu=mu_f[0], device=dev, seed=seed, staggered=False, episode_steps=T,
                       **kw)
    obs, _ = env.reset(seed=seed)
    policy = policy_for(env)
    zero = torch.zeros(1, env.n_actuators, dtype=env.ks.dtype, device=dev)
    ys, us, rews, terms = [obs], [], [], []
    with torch.no_grad():
        for k in range(T):
            a = zero if k < c0 else policy(obs)
            a = a.to(dev, env.ks.dtype)
            obs, r, term, _, info = env.step(a)
            ys.append(info["final_obs"])
            us.append(torch.where(torch.isfinite(a), a.clamp(-1, 1), torch.zeros_like(a)))
            rews.append(r)
            terms.append(term)
    y = torch.cat(ys).cpu().numpy().astype(np.float32)
    rewards = torch.cat(rews).cpu().double().numpy() * (T / rs)
    if not np.isfinite(y).all() or not np.isfinite(rewards).all():
        raise RuntimeError("record_rollout: non-finite field or reward")
    return {"y": y, "actions": torch.cat(us).cpu().numpy().astype(np.float32), "rewards": rewards,
            "terminated": torch.cat(terms).cpu().numpy(), "x": env.ks.x.numpy().astype(np.float32),
            "t": np.arange(T + 1) * env.dt_ctrl, "reference": env.reference.cpu().numpy().astype(np.float32),
            "mu": mu_f[0], "case": int(case), "control_from": c0, "dt_ctrl": float(env.dt_ctrl), "seed": int(seed)}

