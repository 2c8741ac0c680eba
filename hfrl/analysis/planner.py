"""The planner's headroom: how much better than LQR *any* controller could do from the test's initial states (an
open-loop optimum through the differentiable solver, §2.1's ETDRK4 steps; notebook 07, beyond the paper).

* :func:`planned_returns` — the first control steps' actions optimised by projected Adam with the exact model
  (a planner, not a policy: it sees the whole future), LQR after them, from a controller's own actions.
* :func:`planned_test` — :func:`planned_returns` on a run's final-test states, cached.
* :func:`headroom_table` — LQR's, the planner's and each policy's returns as gains above LQR per test μ.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np
import pandas as pd
import torch
from tqdm.auto import tqdm

from hfrl.analysis.diagnostics import handover_policy
from hfrl.experiments import runs
from hfrl.experiments.evaluation import (TEST_SEED, PolicyFor, check_env_kwargs, check_int, check_mu_list,
                                         check_policy_for, evaluate_policy)
from hfrl.experiments.sweep import cached_json, protocol_key, run_policy_for
from hfrl.physics.baselines import LQR
from hfrl.physics.env import MU_TEST, KSControlEnv
from hfrl.training.config import TrainConfig

__all__ = ["planned_returns", "planned_test", "headroom_table"]


def planned_returns(init_for: PolicyFor, *, case: int = 1, mu_values: Sequence[float] = MU_TEST,
                    episodes_per_mu: int = 4, seed: int = TEST_SEED, plan_steps: int = 40, iters: int = 100,
                    lr: float = 0.02, grad_steps: int | None = None, device: torch.device | str = "cpu",
                    episode_steps: int = 250, env_kwargs: dict | None = None, progress: bool = False) -> dict:
    """How much better than the feedback controllers could *any* controller do from these initial states?

    A planner with the exact model and the initial state in hand — not a policy (it sees the whole future), a reference
    for the headroom above LQR. From each initial state of :func:`~hfrl.experiments.evaluation.evaluate_policy` with
    these arguments (the same env, seed and μ-major layout, so the states
    :func:`~hfrl.experiments.evaluation.final_test` uses by default), the first ``plan_steps`` actions are optimised by
    projected Adam (``lr``, ``iters`` steps, each action clipped back to [−1, 1] after a step) to maximise the episode's
    return, with :class:`~hfrl.physics.baselines.LQR` acting from step ``plan_steps`` on. The gradient is
    back-propagated through the solver's own ETDRK4 steps in float64 (:class:`~hfrl.physics.ks.KuramotoSivashinsky`, FFT
    backend) over the first ``grad_steps`` control steps (default ``plan_steps`` + 60: by then LQR holds the flow near
    its fixed point and the later rewards hardly depend on the plan); every iteration scores the whole episode. The plan
    starts from the actions ``init_for``'s controller takes, so the optimum found is local and its gain a lower bound.
    Each episode keeps its best plan over the iterations (the return is a sum over episodes and Adam is element-wise, so
    episodes are optimised independently). The best plans are then replayed open-loop in the evaluation env itself, LQR
    after them: ``returns`` are the env's own returns, on the float path every other controller's are.

    Returns plain lists: ``{"mu", "seed", "episodes_per_mu", "plan_steps", "iters", "lr", "grad_steps",
    "returns": [μ][episode] (optimised plan), "start_returns": [μ][episode] (the initial plan replayed the same
    way), "model_returns": [μ][episode] (the planner's float64 value of its best plan; ≈ ``returns``),
    "history": [iteration] (the mean over episodes of the best model return found so far), "mean",
    "start_mean", "step_rewards" / "start_step_rewards": [μ][control step] (the replayed rewards, mean over
    episodes), "actions" / "start_actions": [μ][plan step][actuator] (the first episode of each μ)}``. About a
    second per iteration per few dozen episodes on one CPU core.
    """
    check_policy_for(init_for)
    mus = check_mu_list("mu_values", mu_values)
    E = check_int("episodes_per_mu", episodes_per_mu)
    T = check_int("episode_steps", episode_steps)
    P = check_int("plan_steps", plan_steps)
    if P > T:
        raise ValueError(f"plan_steps must be at most episode_steps={T}, got {P}")
    G = check_int("grad_steps", min(T, P + 60) if grad_steps is None else grad_steps)
    if not P <= G <= T:
        raise ValueError(f"grad_steps must lie in [plan_steps={P}, episode_steps={T}], got {grad_steps!r}")
    n_iter = check_int("iters", iters, lo=0)
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a positive finite number, got {lr!r}")
    seed = check_int("seed", seed, lo=0)
    kw = check_env_kwargs(env_kwargs)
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
        res = evaluate_policy(handover_policy(open_loop_for, LQR().policy_for, P), case=case, mu_values=mus,
                              episodes_per_mu=E, seed=seed, device=device, episode_steps=T, env_kwargs=kw,
                              keep_rewards=True)
        return res["returns"], res["rewards"].mean(2).T  # (μ, episode), (μ, step)

    (R_plan, r_plan), (R_start, r_start) = replay(best), replay(start)
    first = lambda a: a.reshape(P, len(mus), E, -1)[:, :, 0].transpose(0, 1).cpu().tolist()  # noqa: E731
    return {"mu": mus, "seed": seed, "episodes_per_mu": E, "plan_steps": P, "iters": n_iter, "lr": float(lr),
            "grad_steps": G, "returns": R_plan.tolist(),
            "start_returns": R_start.tolist(), "model_returns": best_R.cpu().reshape(len(mus), E).tolist(),
            "history": history, "mean": float(R_plan.mean()), "start_mean": float(R_start.mean()),
            "step_rewards": r_plan.tolist(), "start_step_rewards": r_start.tolist(),
            "actions": first(best), "start_actions": first(start)}


def planned_test(cfg: TrainConfig, init: str = "lqr", plan_steps: int = 40, iters: int = 300, lr: float = 0.02,
                 force: bool = False, progress: bool = False, run_dir: Optional[Any] = None) -> Dict[str, Any]:
    """:func:`planned_returns` on the run's final-test states (``test_episodes`` per μ from ``TEST_SEED``, so it
    pairs with ``test.json`` and :func:`~hfrl.experiments.sweep.baseline_results`): the first ``plan_steps``
    actions optimised through the differentiable solver, LQR after them, starting from LQR's actions
    (``init="lqr"``, cached under ``runs/baselines/``) or the run's final policy's (``"trained"``, cached in
    the run folder). A planner, not a policy: the headroom above LQR that any controller could reach. Minutes
    on a CPU for the ``cpu`` profile's 36 episodes, so cached."""
    tag = f"P{int(plan_steps)}_I{int(iters)}_lr{float(lr):g}"
    if init == "trained":
        store = runs.RunStore(runs.run_dir_for(cfg) if run_dir is None else run_dir)
        if not store.is_complete_for(cfg):
            raise FileNotFoundError(f"run {store.path} is not complete; train it first (run_sweep)")
        path = store.path / f"planned_{tag}.json"
    elif init == "lqr":
        path = runs.runs_root() / "baselines" / f"planned_lqr_case{cfg.case}_{protocol_key(cfg)}_{tag}.json"
    else:
        raise ValueError(f"init must be 'lqr' or 'trained', got {init!r}")
    return cached_json(path, lambda: planned_returns(run_policy_for(cfg, init, run_dir), case=cfg.case,
                                                     episodes_per_mu=cfg.test_episodes, plan_steps=plan_steps,
                                                     iters=iters, lr=lr, episode_steps=cfg.episode_steps,
                                                     env_kwargs=cfg.env_settings, progress=progress), force)


def headroom_table(planned: Mapping[str, Any], tests: Mapping[str, Sequence[Mapping[str, Any]]],
                   lqr: Mapping[str, Any]):
    """Per test μ: LQR's final-test return, the planner's (:func:`planned_test`) and each policy's (mean over its
    seeds' ``test.json``), as gains above LQR on the same initial states, and the share of the planner's gain each
    policy reaches (``share_<policy>`` = policy gain / planner gain; 1 = as good as the plan, < 0 = below LQR).
    A tidy DataFrame sorted by μ, plus a ``mean`` row over the 9 μ."""
    mus = [float(m) for m in lqr["test_mu"]]
    shape = np.shape(lqr["returns"])
    if [float(m) for m in planned["mu"]] != mus or np.shape(planned["returns"]) != shape \
            or planned.get("seed", lqr.get("seed")) != lqr.get("seed"):
        raise ValueError(f"planned and lqr must be on the same test μ and episodes, got μ {planned['mu']} / {mus}, "
                         f"returns {np.shape(planned['returns'])} / {shape}")
    for name, ts in tests.items():
        for t in ts:
            if np.shape(t["returns"]) != shape or [float(m) for m in t.get("test_mu", mus)] != mus:
                raise ValueError(f"every test of {name!r} must be on lqr's test μ and episodes (returns {shape})")
    base = np.asarray(lqr["returns"], dtype=np.float64).mean(1)
    plan = np.asarray(planned["returns"], dtype=np.float64).mean(1)
    df = pd.DataFrame({"mu": mus, "lqr": base, "planned_gain": plan - base})
    for name, ts in tests.items():
        if not ts:
            continue
        gain = np.mean([np.asarray(t["returns"], dtype=np.float64).mean(1) for t in ts], 0) - base
        df[f"gain_{name}"] = gain
        df[f"share_{name}"] = gain / df.planned_gain
    df = df.sort_values("mu").reset_index(drop=True)
    mean = df.drop(columns="mu").mean().to_dict()
    for c in [c for c in df.columns if c.startswith("share_")]:  # the share of the mean gain, not a mean of shares
        mean[c] = mean["gain_" + c[len("share_"):]] / mean["planned_gain"]
    return pd.concat([df, pd.DataFrame([{"mu": "mean", **mean}])], ignore_index=True)

