"""Heatmap rollouts of a completed run or a baseline (paper §2.4 "time horizons" and §3.3's heatmaps: T_heat
control steps, control switched on at ``control_from``), cached in the run store for notebook 04.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import numpy as np

from hfrl.experiments import runs
from hfrl.experiments.evaluation import record_rollout
from hfrl.experiments.sweep import protocol_key, run_policy_for
from hfrl.physics.baselines import BASELINES
from hfrl.training.config import TrainConfig

__all__ = ["rollout"]


def rollout(cfg: TrainConfig, mu: float, T_heat: Optional[int] = None, control_from: Optional[int] = None,
            policy: str = "trained") -> Dict[str, Any]:
    """Heatmap rollout (paper §2.4: T_heat control steps, control switched on at ``control_from``) of the run's
    final policy — or of a baseline (``policy="lqr"``/``"uncontrolled"``) on the same env settings — cached as
    ``rollouts/heat_<policy>_mu<μ>_T<T>_c<c>.npz`` in the run folder (baselines: under runs/baselines/)."""
    T = int(T_heat if T_heat is not None else cfg.rollout_steps)
    c0 = int(control_from if control_from is not None else cfg.rollout_control_from)
    env_kwargs = cfg.env_settings
    name = f"heat_{policy}_mu{mu:+.4f}_T{T}_c{c0}"
    if policy == "trained" and (T, c0) == (cfg.rollout_steps, cfg.rollout_control_from):
        name = f"mu_{mu:+.4f}"  # the name Trainer.rollouts uses for the same rollout: record it once
    if policy == "trained":
        store = runs.RunStore(runs.run_dir_for(cfg))
        if not store.is_complete():
            raise FileNotFoundError(f"run {store.path} is not complete; train it first (run_sweep)")
    elif policy in BASELINES:
        store = runs.RunStore(runs.runs_root() / "baselines" / f"case{cfg.case}_{protocol_key(cfg)}")
    else:
        raise ValueError(f"policy must be 'trained' or one of {sorted(BASELINES)}, got {policy!r}")
    path = store.rollouts_dir / f"{name}.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    out = record_rollout(run_policy_for(cfg, policy), cfg.case, mu=mu, T_heat=T, control_from=c0,
                         reward_steps=cfg.episode_steps, env_kwargs=env_kwargs)
    store.write_rollout(name, out)
    return out

