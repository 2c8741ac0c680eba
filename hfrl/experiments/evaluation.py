"""Evaluation protocol (issue 4 §2; paper §2.4 "time horizons", §2.5 "Experimental Setup", Figs. 2–4).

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
  (:func:`hfrl.experiments.sweep.wide_test`): the same 9 μ on many fresh initial states, for paired comparisons that can
  resolve gaps of 10⁻³ (a profile's few test states are shared by every policy and seed).
* :func:`phase_returns` — the return of each phase of an episode (transient, decay, steady state) per μ, to
  see where one policy gains or loses against another (e.g. against LQR).
* :func:`handover_returns` — episodes in which one controller acts for the first k control steps and another
  for the rest (e.g. the policy, then LQR): which controller's actions are better in which phase, counting
  what an action costs or gains later in the episode, which :func:`phase_returns` cannot.
* :func:`planned_returns` — an open-loop optimum with the exact model (a planner, not a policy): the first
  control steps' actions optimised through the differentiable solver, LQR after them — how much better than
  LQR any controller could do from the same initial states.
* :func:`action_value_check` — near the target, the true change of Q^π (by simulation) when one action moves,
  against a critic's estimate of it: whether the critics can see what separates a policy from LQR.
* :func:`fixed_point` — where a policy holds the flow at μ (its closed-loop steady state): the cost per step
  there, the action, and both split into Fourier modes (:func:`ring_modes`), to compare with LQR's.
* :func:`record_rollout` — one long rollout for heatmaps: T_heat = 1000 control steps, u = 0 for the first
  ``control_from`` = 500 steps, then the policy (§2.4: "control activated after step 500").
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np
import torch

from hfrl.physics.baselines import LQR
from hfrl.physics.env import MU_TEST, MU_TRAIN, KSControlEnv

PolicyFor = Callable[[KSControlEnv], Callable[[torch.Tensor], torch.Tensor]]

#: seed of :func:`evaluate_policy` by default and of :func:`periodic_eval`
EVAL_SEED: int = 12345
#: seed of the 9-μ final test
TEST_SEED: int = 20250
#: seed of the dense generalisation sweep
DENSE_SEED: int = 20251
#: seed of the heatmap rollouts
ROLLOUT_SEED: int = 777
#: seed and initial states per μ of the wide test (hfrl.experiments.sweep.wide_test), apart from every other seed here
WIDE_SEED: int = 20252
WIDE_EPISODES: int = 64
#: dense sweep of the generalisation curve
DENSE_MU: np.ndarray = np.linspace(-0.3, 0.3, 25)
#: number of periodic-evaluation episodes (paper: 10)
N_EVAL_EPISODES: int = 10

__all__ = ["evaluate_policy", "periodic_eval", "final_test", "record_rollout", "periodic_eval_mu", "phase_returns", "phases_for",
           "handover_returns", "mean_policy", "planned_returns", "action_value_check", "fixed_point", "ring_modes",
           "EVAL_SEED", "TEST_SEED", "DENSE_SEED", "ROLLOUT_SEED", "WIDE_SEED", "WIDE_EPISODES", "DENSE_MU",
           "N_EVAL_EPISODES"]


def _check_int(name: str, v, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def _check_mu_list(name: str, mu_values) -> list[float]:
    try:
        mus = [float(m) for m in np.atleast_1d(np.asarray(mu_values, dtype=np.float64))]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a non-empty sequence of finite numbers, got {mu_values!r}") from None
    if len(mus) == 0 or not all(math.isfinite(m) for m in mus):
        raise ValueError(f"{name} must be a non-empty sequence of finite numbers, got {mu_values!r}")
    return mus


def _check_env_kwargs(env_kwargs) -> dict:
    """Further KSControlEnv settings; the ones the protocol itself fixes are refused."""
    kw = dict(env_kwargs or {})
    clash = {"num_envs", "case", "mu", "device", "seed", "staggered", "episode_steps", "time_limit"} & set(kw)
    if clash:
        raise ValueError(f"env_kwargs must not set {sorted(clash)}; they are arguments of the evaluation functions")
    return kw


def _check_policy_for(policy_for) -> None:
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
    _check_policy_for(policy_for)
    mus = _check_mu_list("mu_values", mu_values)
    E = _check_int("episodes_per_mu", episodes_per_mu)
    T = _check_int("episode_steps", episode_steps)
    seed = _check_int("seed", seed, lo=0)
    kw = _check_env_kwargs(env_kwargs)
    n = len(mus) * E
    mu_env = torch.tensor(mus, dtype=torch.float64).repeat_interleave(E)
    env = KSControlEnv(num_envs=n, case=case, mu=mu_env, device=device, seed=seed, staggered=False,
                       episode_steps=T, **kw)
    obs, _ = env.reset(seed=seed)
    policy = policy_for(env)
    dev = env.device
    ret = torch.zeros(n, dtype=torch.float64, device=dev)
    alive = torch.ones(n, dtype=torch.bool, device=dev)
    length = torch.zeros(n, dtype=torch.long, device=dev)
    steps = []
    with torch.no_grad():
        for _ in range(T):
            actions = policy(obs)
            obs, r, term, _, _ = env.step(actions)
            r = torch.where(alive, r.to(torch.float64), torch.zeros_like(ret))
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


def phases_for(episode_steps: int = 250) -> tuple:
    """Default episode phases of :func:`phase_returns` (control steps): the transient from the chaotic initial
    state (first 10 %), its decay (to 40 %) and the regulated steady state — (0, 25), (25, 100), (100, 250)
    for the paper's 250-step episodes."""
    T = _check_int("episode_steps", episode_steps)
    a, b = max(1, T // 10), max(2, 2 * T // 5)
    return ((0, a), (a, b), (b, T)) if b < T else ((0, T),)


def phase_returns(policy_for: PolicyFor, *, case: int = 1, mu_values: Sequence[float] = MU_TEST,
                  episodes_per_mu: int = 4, windows: Sequence[Sequence[int]] | None = None, seed: int = TEST_SEED,
                  device: torch.device | str = "cpu", episode_steps: int = 250, env_kwargs: dict | None = None) -> dict:
    """The raw return collected in each window ``[a, b)`` of control steps, per μ (mean over episodes), from
    the same initial states as :func:`final_test` by default — where in an episode one policy gains or loses
    against another. Windows must lie in [0, episode_steps] and may not overlap; covering [0, episode_steps)
    they add up to the episodic return; ``None``: :func:`phases_for`. Returns plain lists: ``{"mu", "windows",
    "returns": [window][μ], "total": [μ]}``."""
    T = _check_int("episode_steps", episode_steps)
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


def _handover(first_for: PolicyFor, then_for: PolicyFor, k: int) -> PolicyFor:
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


def mean_policy(policy_fors: Sequence[PolicyFor]) -> PolicyFor:
    """The equal-weight ensemble of ``policy_fors``: its action is the mean of their actions on the same
    observation (each is in [−1, 1], so the mean is too). Averaging several seeds' policies keeps what they
    share and averages out each seed's own scatter around it, so on the same test states it tells a bias that
    every seed has from per-seed noise (:func:`hfrl.experiments.sweep.ensemble_wide_test`)."""
    fors = list(policy_fors)
    if not fors:
        raise ValueError("policy_fors must hold at least one policy_for, got none")
    for f in fors:
        _check_policy_for(f)

    def policy_for(env):
        pols = [f(env) for f in fors]
        return lambda obs: torch.stack([p(obs) for p in pols]).mean(0)
    return policy_for


def handover_returns(first_for: PolicyFor, then_for: PolicyFor, switch_steps: Sequence[int], *, case: int = 1,
                     mu_values: Sequence[float] = MU_TEST, episodes_per_mu: int = 4, seed: int = TEST_SEED,
                     device: torch.device | str = "cpu", episode_steps: int = 250, env_kwargs: dict | None = None) -> dict:
    """For each k in ``switch_steps``: episodes in which ``first_for``'s policy acts for control steps 0 … k−1 and
    ``then_for``'s from step k on (k = 0: ``then`` alone; k = episode_steps: ``first`` alone), from the same
    initial states as :func:`final_test` by default. Comparing k against k = 0 says what ``first``'s actions in
    steps < k are worth, including their effect on the rest of the episode. Returns plain lists:
    ``{"mu", "switch_steps", "returns": [k][μ][episode], "mean": [k]}`` (mean over every μ and episode)."""
    T = _check_int("episode_steps", episode_steps)
    _check_policy_for(first_for)
    _check_policy_for(then_for)
    ks = list(switch_steps) if not isinstance(switch_steps, (int, np.integer)) else None
    if not ks or any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= T for k in ks):
        raise ValueError(f"switch_steps must be a non-empty sequence of ints in [0, episode_steps={T}], got {switch_steps!r}")

    out = {"mu": None, "switch_steps": [int(k) for k in ks], "returns": [], "mean": []}
    for k in out["switch_steps"]:
        res = evaluate_policy(_handover(first_for, then_for, k), case=case, mu_values=mu_values, episodes_per_mu=episodes_per_mu, seed=seed,
                              device=device, episode_steps=T, env_kwargs=env_kwargs)
        out["mu"] = res["mu"]
        out["returns"].append(res["returns"].tolist())
        out["mean"].append(res["mean"])
    return out


def planned_returns(init_for: PolicyFor, *, case: int = 1, mu_values: Sequence[float] = MU_TEST,
                    episodes_per_mu: int = 4, seed: int = TEST_SEED, plan_steps: int = 40, iters: int = 100,
                    lr: float = 0.02, grad_steps: int | None = None, device: torch.device | str = "cpu",
                    episode_steps: int = 250, env_kwargs: dict | None = None, progress: bool = False) -> dict:
    """How much better than the feedback controllers could *any* controller do from these initial states?

    A planner with the exact model and the initial state in hand — not a policy (it sees the whole future), a
    reference for the headroom above LQR. From each initial state of :func:`evaluate_policy` with these
    arguments (the same env, seed and μ-major layout, so the states :func:`final_test` uses by default), the
    first ``plan_steps`` actions are optimised by projected Adam (``lr``, ``iters`` steps, each action clipped
    back to [−1, 1] after a step) to maximise the episode's return, with :class:`~hfrl.physics.baselines.LQR` acting from
    step ``plan_steps`` on. The gradient is back-propagated through the solver's own ETDRK4 steps in float64
    (:class:`~hfrl.physics.ks.KuramotoSivashinsky`, FFT backend) over the first ``grad_steps`` control steps (default
    ``plan_steps`` + 60: by then LQR holds the flow near its fixed point and the later rewards hardly depend on
    the plan); every iteration scores the whole episode. The plan starts from the actions ``init_for``'s
    controller takes, so the optimum found is local and its gain a lower bound. Each episode keeps its best plan
    over the iterations (the return is a sum over episodes and Adam is element-wise, so episodes are optimised
    independently). The best plans are then replayed open-loop in the evaluation env itself, LQR after them:
    ``returns`` are the env's own returns, on the float path every other controller's are.

    Returns plain lists: ``{"mu", "seed", "episodes_per_mu", "plan_steps", "iters", "lr", "grad_steps",
    "returns": [μ][episode] (optimised plan), "start_returns": [μ][episode] (the initial plan replayed the same
    way), "model_returns": [μ][episode] (the planner's float64 value of its best plan; ≈ ``returns``),
    "history": [iteration] (the mean over episodes of the best model return found so far), "mean",
    "start_mean", "step_rewards" / "start_step_rewards": [μ][control step] (the replayed rewards, mean over
    episodes), "actions" / "start_actions": [μ][plan step][actuator] (the first episode of each μ)}``. About a
    second per iteration per few dozen episodes on one CPU core.
    """
    _check_policy_for(init_for)
    mus = _check_mu_list("mu_values", mu_values)
    E = _check_int("episodes_per_mu", episodes_per_mu)
    T = _check_int("episode_steps", episode_steps)
    P = _check_int("plan_steps", plan_steps)
    if P > T:
        raise ValueError(f"plan_steps must be at most episode_steps={T}, got {P}")
    G = _check_int("grad_steps", min(T, P + 60) if grad_steps is None else grad_steps)
    if not P <= G <= T:
        raise ValueError(f"grad_steps must lie in [plan_steps={P}, episode_steps={T}], got {grad_steps!r}")
    n_iter = _check_int("iters", iters, lo=0)
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a positive finite number, got {lr!r}")
    seed = _check_int("seed", seed, lo=0)
    kw = _check_env_kwargs(env_kwargs)
    mu_env = torch.tensor(mus, dtype=torch.float64).repeat_interleave(E)
    common = dict(num_envs=len(mu_env), case=case, mu=mu_env, device=device, seed=seed, staggered=False,
                  episode_steps=T)
    env = KSControlEnv(**common, **kw)
    env.reset(seed=seed)  # evaluate_policy's initial states
    # the planner's model: the same env in float64 on the FFT backend (no in-place GEMM tricks to differentiate)
    model = KSControlEnv(**common, **{**kw, "dtype": torch.float64, "backend": "fft", "compile": False})
    model.reset(seed=seed)
    v0 = env.v.to(torch.float64)
    ks, tail = model.ks, LQR().policy_for(model)

    def step(v, u):
        v = ks.step_spectral(v, model.forcing_spectral(model.mu, u), model.substeps, mean=model.mean)
        return v, model.reward(ks.to_physical(v), u)

    def episode_return(plan):
        v, R = v0, torch.zeros(len(mu_env), dtype=torch.float64, device=v0.device)
        for k in range(G):
            v, r = step(v, plan[k] if k < P else tail(ks.to_physical(v)))
            R = R + r
        with torch.no_grad():  # the rest of the episode: scored, not differentiated
            Rt = torch.zeros_like(R)
            for _ in range(G, T):
                v, r = step(v, tail(ks.to_physical(v)))
                Rt = Rt + r
        return R, Rt

    with torch.no_grad():  # the initial plan: the actions init_for's controller takes in the model
        pol, v, us = init_for(model), v0, []
        for _ in range(P):
            us.append(pol(ks.to_physical(v)).to(torch.float64).clamp(-1.0, 1.0))
            v, _ = step(v, us[-1])
    plan = torch.stack(us).requires_grad_(True)  # (P, episodes, actuators)
    start = plan.detach().clone()
    best, best_R = start.clone(), torch.full((len(mu_env),), -math.inf, dtype=torch.float64, device=start.device)
    opt = torch.optim.Adam([plan], lr=float(lr))
    history, bar = [], None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_iter + 1, desc="plan", unit="iter")
    for it in range(n_iter + 1):  # the last pass only scores the final plan
        R, Rt = episode_return(plan)
        total = R.detach() + Rt
        better = total > best_R  # False for a non-finite return: such a plan is never kept
        best_R = torch.where(better, total, best_R)
        best = torch.where(better[None, :, None], plan.detach(), best)
        history.append(float(best_R.mean()))
        if it < n_iter:
            opt.zero_grad()
            (-R.sum()).backward()
            opt.step()
            with torch.no_grad():  # the projection onto the admissible set; a blown-up step restarts from the best
                plan.clamp_(-1.0, 1.0)
                bad = ~torch.isfinite(plan)
                plan[bad] = best[bad]
        if bar is not None:
            bar.update(1)
            bar.set_postfix(best=f"{history[-1]:.5f}")
    if bar is not None:
        bar.close()
    if not torch.isfinite(best_R).all():  # only if even the start blew up in the model: nothing to report
        raise RuntimeError("planned_returns: no finite plan for some episode (init_for's controller blows up the "
                           "flow); a non-finite value never goes into a results file")

    def replay(actions):
        def open_loop_for(e):  # the plan's actions in order, one per call
            it = iter(actions)
            return lambda obs: next(it).to(dtype=obs.dtype, device=obs.device)
        res = evaluate_policy(_handover(open_loop_for, LQR().policy_for, P), case=case, mu_values=mus, episodes_per_mu=E, seed=seed, device=device,
                              episode_steps=T, env_kwargs=kw, keep_rewards=True)
        return res["returns"], res["rewards"].mean(2).T  # (μ, episode), (μ, step)

    (R_plan, r_plan), (R_start, r_start) = replay(best), replay(start)
    first = lambda a: a.reshape(P, len(mus), E, -1)[:, :, 0].transpose(0, 1).cpu().tolist()  # noqa: E731
    return {"mu": mus, "seed": seed, "episodes_per_mu": E, "plan_steps": P, "iters": n_iter, "lr": float(lr),
            "grad_steps": G, "returns": R_plan.tolist(),
            "start_returns": R_start.tolist(), "model_returns": best_R.cpu().reshape(len(mus), E).tolist(),
            "history": history, "mean": float(R_plan.mean()), "start_mean": float(R_start.mean()),
            "step_rewards": r_plan.tolist(), "start_step_rewards": r_start.tolist(),
            "actions": first(best), "start_actions": first(start)}


def periodic_eval_mu(n_episodes: int = N_EVAL_EPISODES, mu_grid: Sequence[float] = MU_TRAIN) -> list[float]:
    """μ of the periodic evaluation: ``mu_grid[i·len(grid) // n]`` for i < n (one episode each), cycling the
    grid when n exceeds its length."""
    n = _check_int("n_episodes", n_episodes)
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
    mus = _check_mu_list("test_mu", test_mu)
    res = evaluate_policy(policy_for, case=case, mu_values=mus, episodes_per_mu=episodes_per_mu, seed=seed,
                          device=device, episode_steps=episode_steps, env_kwargs=env_kwargs)
    R = res["returns"]
    out = {"case": int(case), "episodes_per_mu": int(episodes_per_mu), "seed": int(seed), "episode_steps": int(episode_steps),
           "test_mu": mus, "returns": R.tolist(), "per_mu_mean": R.mean(1).tolist(), "per_mu_min": R.min(1).values.tolist(),
           "per_mu_max": R.max(1).values.tolist(), "mean": res["mean"], "min": res["min"], "max": res["max"],
           "std": res["std"], "terminated": res["terminated"], "dense": None}
    if dense_mu is not None and len(np.atleast_1d(dense_mu)) > 0:
        dm = _check_mu_list("dense_mu", dense_mu)
        rd = evaluate_policy(policy_for, case=case, mu_values=dm, episodes_per_mu=dense_episodes, seed=dense_seed,
                             device=device, episode_steps=episode_steps, env_kwargs=env_kwargs)
        D = rd["returns"]
        out["dense"] = {"mu": dm, "mean": D.mean(1).tolist(), "min": D.min(1).values.tolist(),
                        "max": D.max(1).values.tolist(), "episodes": int(dense_episodes), "seed": int(dense_seed),
                        "terminated": rd["terminated"]}
    return out


def record_rollout(policy_for: PolicyFor, case: int = 1, mu: float = 0.0, T_heat: int = 1000, control_from: int = 500, *,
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
    _check_policy_for(policy_for)
    T = _check_int("T_heat", T_heat)
    c0 = _check_int("control_from", control_from, lo=0)
    if c0 > T:
        raise ValueError(f"control_from must be in [0, T_heat={T}], got {control_from!r}")
    rs = _check_int("reward_steps", reward_steps)
    mu_f = _check_mu_list("mu", mu)
    if len(mu_f) != 1:
        raise ValueError(f"mu must be a single number, got {mu!r}")
    kw = _check_env_kwargs(env_kwargs)
    env = KSControlEnv(num_envs=1, case=case, mu=mu_f[0], device=device, seed=seed, staggered=False, episode_steps=T, **kw)
    obs, _ = env.reset(seed=seed)
    policy = policy_for(env)
    zero = torch.zeros(1, env.n_actuators, dtype=env.ks.dtype, device=env.device)
    ys, us, rews, terms = [obs], [], [], []
    with torch.no_grad():
        for k in range(T):
            a = zero if k < c0 else policy(obs)
            a = a.to(env.ks.dtype)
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
    :func:`final_test`'s seed by default). Returns plain floats and lists: ``cost_per_step`` (−reward at the
    per-step scale of an ``episode_steps`` episode, mean over the last ``average_steps``), the final field ``y``
    and action ``u`` = π(y), ``state_rms`` (rms of y − y_ref), ``drift`` (rms change of y in the last step: ≈ 0
    at a fixed point, large if the policy does not settle), and ``u_modes`` / ``e_modes``: :func:`ring_modes` of
    u over the actuators and of y − y_ref over the grid (m = 0 … N/2)."""
    _check_policy_for(policy_for)
    mu_f = _check_mu_list("mu", mu)
    if len(mu_f) != 1:
        raise ValueError(f"mu must be a single number, got {mu!r}")
    S = _check_int("settle_steps", settle_steps)
    W = _check_int("average_steps", average_steps)
    if W > S:
        raise ValueError(f"average_steps must be at most settle_steps={S}, got {W}")
    T = _check_int("episode_steps", episode_steps)
    # S − 1 steps, then the last one by hand: the drift compares the fields before and after it
    env, obs, policy, r = _settle(policy_for, case, mu_f[0], S - 1, S + 1, seed, device, _check_env_kwargs(env_kwargs))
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
    _check_policy_for(policy_for)
    mu_f = _check_mu_list("mu", mu)
    if len(mu_f) != 1:
        raise ValueError(f"mu must be a single number, got {mu!r}")
    S, H = _check_int("settle_steps", settle_steps, lo=0), _check_int("horizon", horizon)
    eps = [float(e) for e in eps]
    if not eps or not all(math.isfinite(e) for e in eps):
        raise ValueError(f"eps must be a non-empty sequence of finite numbers, got {eps!r}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
    kw = _check_env_kwargs(env_kwargs)
    T = _check_int("episode_steps", episode_steps)
    long = S + H + 1  # one env clock for the whole check: it never truncates; rewards rescaled to T below
    env, obs, policy, _ = _settle(policy_for, case, mu_f[0], S, long, seed, device, kw)
    with torch.no_grad():
        a0 = policy(obs)
        u_lqr = LQR().policy_for(env)(obs)
    d = (u_lqr - a0) if direction is None else torch.as_tensor(direction, dtype=a0.dtype, device=a0.device).reshape(1, -1)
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
