"""Diagnostics of completed runs (and baselines) on a run's own protocol, as tables for the notebooks (paper §3.2,
beyond its tables): :mod:`hfrl.analysis.diagnostics` applied to a run's final policy, from the final test's or the
wide test's initial states.

* :func:`phase_breakdown` / :func:`phase_table` — the return of each episode phase, against LQR's.
* :func:`handover_breakdown` / :func:`handover_table` — the policy for k steps, then LQR.
* :func:`action_value_check` / :func:`action_value_table` — the true dQ of an action step against the run's critics.
* :func:`fixed_point_table` — each policy's closed-loop steady state against LQR's.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np
import pandas as pd
import torch

from hfrl.analysis import diagnostics
from hfrl.analysis.diagnostics import fixed_point, handover_returns, phase_returns, ring_modes
from hfrl.experiments.evaluation import TEST_SEED, WIDE_EPISODES, WIDE_SEED, check_int
from hfrl.experiments.sweep import load_completed, run_policy_for
from hfrl.physics.baselines import LQR
from hfrl.training.config import TrainConfig

__all__ = ["phase_breakdown", "handover_breakdown", "phase_table", "handover_table", "action_value_check",
           "action_value_table", "fixed_point_table"]


def _diagnostic_states(cfg: TrainConfig, states: str, episodes_per_mu: Optional[int]) -> Dict[str, int]:
    """Episodes per μ and seed of a diagnostic: the run's final test (``states="test"``: ``test_episodes`` from
    ``TEST_SEED``) or the wide test's states (``"wide"``: ``episodes_per_mu``, default ``WIDE_EPISODES``, from
    ``WIDE_SEED``, the initial states of :func:`hfrl.analysis.wide.wide_test`)."""
    if states == "test":
        if episodes_per_mu is not None:
            raise ValueError(f"episodes_per_mu applies to states='wide' only; the test states are the run's "
                             f"test_episodes = {cfg.test_episodes}, got episodes_per_mu={episodes_per_mu!r}")
        return {"episodes_per_mu": cfg.test_episodes, "seed": TEST_SEED}
    if states == "wide":
        return {"episodes_per_mu": check_int("episodes_per_mu", WIDE_EPISODES if episodes_per_mu is None
                                              else episodes_per_mu), "seed": WIDE_SEED}
    raise ValueError(f"states must be 'test' (the final test's) or 'wide' (the wide test's), got {states!r}")


def phase_breakdown(cfg: TrainConfig, policy: str = "trained", windows=None, states: str = "test",
                    episodes_per_mu: Optional[int] = None) -> Dict[str, Any]:
    """:func:`hfrl.analysis.diagnostics.phase_returns` of the run's final policy or of a baseline (``policy="lqr"`` …)
    on the run's test μ, episode length and env settings, from the final test's initial states (``states="test"``) or
    the wide test's (``"wide"``, ``episodes_per_mu`` of them per μ, default 64): the return of the transient, decay and
    steady-state phases per μ — where a policy gains or loses against LQR. Seconds per policy, so not cached."""
    return phase_returns(run_policy_for(cfg, policy), case=cfg.case, windows=windows, episode_steps=cfg.episode_steps,
                         env_kwargs=cfg.env_settings, **_diagnostic_states(cfg, states, episodes_per_mu))


def handover_breakdown(cfg: TrainConfig, switch_steps=(0, 5, 25, 250), first: str = "trained", then: str = "lqr",
                       states: str = "test", episodes_per_mu: Optional[int] = None) -> Dict[str, Any]:
    """:func:`hfrl.analysis.diagnostics.handover_returns` on the run's test μ and env settings, from the states
    :func:`phase_breakdown` names: ``first`` (the run's final policy or a baseline name) acts for the first k
    control steps, ``then`` for the rest, for each k in ``switch_steps``. Seconds per switch step, so not cached."""
    return handover_returns(run_policy_for(cfg, first), run_policy_for(cfg, then), switch_steps, case=cfg.case,
                            episode_steps=cfg.episode_steps, env_kwargs=cfg.env_settings,
                            **_diagnostic_states(cfg, states, episodes_per_mu))


def _gap_stats(d) -> Dict[str, float]:
    """Mean, worst and best over μ of per-μ differences ``d`` to the reference."""
    return {"mean": float(np.mean(d)), "worst_mu": float(np.min(d)), "best_mu": float(np.max(d))}


def phase_table(phases: Mapping[str, Mapping[str, Any]], reference: str = "lqr"):
    """:func:`phase_breakdown` dicts as a tidy DataFrame: one row per (policy, phase) with the phase's return
    averaged over μ (``return_mean_over_mu``) and its per-μ difference to ``phases[reference]`` — mean, worst and
    best μ (``minus_<reference>_mean`` / ``_worst_mu`` / ``_best_mu``; the reference's own rows are 0). Every
    entry must use the reference's windows and μ (ValueError otherwise)."""
    if reference not in phases:
        raise ValueError(f"phases has no reference entry {reference!r} (keys: {sorted(phases)})")
    ref = phases[reference]
    rows = []
    for name, p in phases.items():
        if p["windows"] != ref["windows"] or not np.allclose(p["mu"], ref["mu"]):
            raise ValueError(f"phases[{name!r}] must use the same windows and μ as phases[{reference!r}]")
        for i, (a, b) in enumerate(p["windows"]):
            stats = _gap_stats(np.subtract(p["returns"][i], ref["returns"][i]))
            rows.append({"policy": name, "phase": f"{a}-{b}", "return_mean_over_mu": float(np.mean(p["returns"][i])),
                         **{f"minus_{reference}_{k}": v for k, v in stats.items()}})
    return pd.DataFrame(rows)


def handover_table(handovers: Mapping[str, Mapping[str, Any]], reference: str = "lqr"):
    """:func:`handover_breakdown` dicts as a tidy DataFrame: one row per (policy, k > 0) with the return averaged
    over μ and episodes (``return_mean``) and the per-μ mean return minus that of k = 0 (the second controller
    alone, named ``reference`` in the columns ``minus_<reference>_mean`` / ``_worst_mu`` / ``_best_mu``). Each
    dict's switch steps must start at 0 (ValueError otherwise)."""
    rows = []
    for name, h in handovers.items():
        ks = list(h["switch_steps"])
        if not ks or ks[0] != 0:
            raise ValueError(f"handovers[{name!r}] must start at switch step 0 (the other controller alone), got {ks}")
        per_mu = np.asarray(h["returns"]).mean(2)  # (k, μ)
        d = per_mu - per_mu[0]
        rows += [{"policy": name, "k": k, "return_mean": float(per_mu[i].mean()),
                  **{f"minus_{reference}_{key}": v for key, v in _gap_stats(d[i]).items()}}
                 for i, k in enumerate(ks) if k > 0]
    return pd.DataFrame(rows)


def action_value_check(cfg: TrainConfig, mu: float = 0.0, **kw) -> Dict[str, Any]:
    """:func:`hfrl.analysis.diagnostics.action_value_check` of a completed run's policy against its own critics (CPU):
    at the policy's steady state for μ, the true change of Q^π (by simulation) when the first action moves towards
    LQR's, against the run's critics. Seconds per call, so not cached."""
    tr = load_completed(cfg)
    c = tr.cfg
    factor = float(tr.critic_rewards(torch.ones((), dtype=tr.dtype, device=tr.device)))
    return diagnostics.action_value_check(tr.policy_for(), tr.q_fn, case=c.case, mu=mu, gamma=c.gamma,
                                          reward_factor=factor, device=tr.device, episode_steps=c.episode_steps,
                                          env_kwargs=tr.env_kwargs, **kw)


def action_value_table(runs_by_policy: Mapping[str, TrainConfig], mus: Sequence[float] = (0.0, 0.225), **kw):
    """:func:`action_value_check` of one run per policy at each μ of ``mus`` (``kw`` passed on, e.g. shorter
    ``settle_steps`` / ``horizon``), as a tidy DataFrame: one row per (policy, μ, ε) with the steady state's rms,
    the action's offset to LQR's, and the true and critic dQ."""
    rows = []
    for name, cfg in runs_by_policy.items():
        for m in mus:
            chk = action_value_check(cfg, m, **kw)
            for eps, tq, cq in zip(chk["eps"], chk["true_dq"], chk["critic_dq"]):
                rows.append({"policy": name, "mu": m, "state_rms": chk["state_rms"], "offset_to_lqr": chk["offset"],
                             "eps": eps, "true_dQ": tq, "critic_dQ": cq})
    return pd.DataFrame(rows)


def fixed_point_table(runs_by_policy: Mapping[str, TrainConfig], mus: Sequence[float] = (0.0, 0.075, 0.15, 0.225),
                      baselines: Optional[Mapping[str, Any]] = None, n_modes: int = 5, **kw):
    """:func:`hfrl.analysis.diagnostics.fixed_point` of one run's final policy per entry of ``runs_by_policy`` and of
    each controller in ``baselines`` (name → ``policy_for``, e.g. ``{"lqr γ 0.99": LQR(gamma=0.99).policy_for}``),
    against LQR's at each μ of ``mus`` — where each settles and what holding that state costs. One row per (policy, μ):
    ``cost_per_step``, ``minus_lqr_150`` (LQR's steady cost minus the policy's, × 150 steps: the return a 100–250 steady
    phase loses to it; < 0 = worse), ``state_rms``, ``drift``, ``du`` = ‖u − u_LQR‖ between the two fixed points'
    actions and ``du_m0`` … the actuator-ring mode amplitudes of u − u_LQR
    (:func:`hfrl.analysis.diagnostics.ring_modes`; m = 2 carries the feed-forward against μ cos(4πx/L), m = 4 is the
    alternating pattern). The runs' protocol (case, env settings, episode length) comes from the first run. Seconds per
    policy and μ, so not cached."""
    if not runs_by_policy:
        raise ValueError("runs_by_policy must name at least one completed run")
    cfg0 = next(iter(runs_by_policy.values()))
    opts = dict(case=cfg0.case, episode_steps=cfg0.episode_steps, env_kwargs=cfg0.env_settings, **kw)
    controllers = {name: run_policy_for(cfg, "trained") for name, cfg in runs_by_policy.items()}
    controllers.update(baselines or {})
    rows = []
    for m in mus:
        ref = fixed_point(LQR().policy_for, mu=m, **opts)
        for name, pf in controllers.items():
            fp = fixed_point(pf, mu=m, **opts)
            du = np.asarray(fp["u"]) - np.asarray(ref["u"])
            rows.append({"policy": name, "mu": m, "cost_per_step": fp["cost_per_step"],
                         "minus_lqr_150": 150 * (ref["cost_per_step"] - fp["cost_per_step"]),
                         "state_rms": fp["state_rms"], "drift": fp["drift"], "du": float(np.linalg.norm(du)),
                         **{f"du_m{i}": a for i, a in enumerate(ring_modes(du)[:n_modes])}})
    return pd.DataFrame(rows)

