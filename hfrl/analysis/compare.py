"""Comparing finished runs with LQR, grouped by variant (``python -m hfrl compare``; paper §3's comparisons on any
set of runs in the store).

* :func:`config_delta` — the overrides a run was trained with, relative to its profile.
* :func:`compare_runs` — finished runs grouped by variant (their seeds pooled) and paired with LQR on the final
  test or the wide test, optionally with each variant's seed ensemble.
"""

from __future__ import annotations

import json
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import pandas as pd

from hfrl.analysis.stats import paired_counts, paired_lqr_gaps
from hfrl.analysis.wide import ensemble_wide_test, wide_test
from hfrl.experiments import runs
from hfrl.experiments.profiles import DEFAULT_ALGORITHM, make_config, resolve_profile
from hfrl.experiments.sweep import baseline_results, policy_label
from hfrl.training.config import TrainConfig

__all__ = ["config_delta", "compare_runs"]


def config_delta(cfg: TrainConfig, profile: str = "auto") -> Dict[str, Any]:
    """The fields in which ``cfg`` differs from what ``make_config(profile)`` gives for the same algorithm, encoder,
    critic, GS, case and seed — the ``--set`` overrides a run was trained with — led by ``algorithm`` where it is
    not the profile's default. ``agent_kwargs`` / ``env_kwargs`` entries appear as ``"agent_kwargs.key"``;
    ``device`` and :data:`hfrl.experiments.runs.HASH_EXCLUDE` are left out (the same run on another device, or
    executed otherwise)."""
    ref = make_config(profile, algorithm=cfg.algorithm, encoder=cfg.encoder, critic=cfg.critic, gs=cfg.gs,
                      case=cfg.case, seed=cfg.seed).to_dict()
    out: Dict[str, Any] = {}
    if cfg.algorithm != DEFAULT_ALGORITHM[resolve_profile(profile)]:
        out["algorithm"] = cfg.algorithm
    for k, v in cfg.to_dict().items():
        if k == "device" or k in runs.HASH_EXCLUDE or ref.get(k) == v:
            continue
        if k in ("agent_kwargs", "env_kwargs"):
            r = ref.get(k) or {}
            out.update({f"{k}.{sub}": v.get(sub) for sub in sorted(set(v) | set(r)) if v.get(sub) != r.get(sub)})
        else:
            out[k] = v
    return out


def compare_runs(run_dirs: Optional[Sequence[Any]] = None, profile: str = "auto", z: float = 2.0,
                 wide_episodes: Optional[int] = None, ensemble: bool = False):
    """Finished runs grouped by variant and compared with LQR on the same episodes: the runs' final test, or with
    ``wide_episodes`` = E the wide test on E states per μ (:func:`hfrl.analysis.wide.wide_test`, computed where not
    cached).

    A variant is a policy (:func:`hfrl.experiments.sweep.policy_label`), critic, case and GS with one
    :func:`config_delta` from ``profile``; its runs differ only in the seed. Per variant: the seeds, each seed's mean
    return on those episodes (``test_mean_per_seed``) and their mean, LQR's mean, the episodes per μ, and
    :func:`hfrl.analysis.stats.paired_lqr_gaps` pooled over the seeds (at how many test μ it is worse / level / better
    than LQR beyond ``z`` SE — ``n/a`` with one episode — and the mean gap). ``run_dirs`` defaults to every finished run
    in the run store. With ``ensemble`` (needs ``wide_episodes``) also the same counts and mean gap for the mean-action
    ensemble of each variant's seeds (:func:`hfrl.analysis.wide.ensemble_wide_test`; empty for a single seed): what its
    seeds share, without their scatter. ValueError for a folder that is not a finished run (no config.json or
    test.json)."""
    if ensemble and wide_episodes is None:
        raise ValueError("ensemble=True needs wide_episodes (the ensemble is paired on the wide test)")

    if run_dirs is None:
        root = runs.runs_root()
        run_dirs = [d for d in sorted(root.iterdir()) if runs.RunStore(d).is_complete()] if root.is_dir() else []
    groups: Dict[tuple, List[tuple]] = {}
    for d in run_dirs:
        store = runs.RunStore(d)
        cfg, test = store.read_config(), store.read_test()
        if cfg is None or test is None:
            raise ValueError(f"run_dirs: {d} is not a finished run (it needs config.json and test.json)")
        delta = ", ".join(f"{k}={json.dumps(v)}" for k, v in config_delta(cfg, profile).items())
        key = (policy_label(cfg), cfg.critic, cfg.case, cfg.gs, delta or "(profile)")
        if wide_episodes is not None:
            test = wide_test(cfg, episodes_per_mu=wide_episodes, run_dir=d)
        groups.setdefault(key, []).append((cfg, test, d))
    rows = []
    by_case = sorted(groups.items(), key=lambda kv: (kv[0][2], kv[0][0], kv[0][3], kv[0][4]))  # case, policy, gs
    for (policy, critic, case, gs, variant), items in by_case:
        items.sort(key=lambda it: it[0].seed)
        lqr = (baseline_results(items[0][0], names=("lqr",))["lqr"] if wide_episodes is None
               else wide_test(items[0][0], "lqr", episodes_per_mu=wide_episodes))
        c = paired_counts(paired_lqr_gaps({policy: [t for _, t, _ in items]}, lqr, z=z)).iloc[0]
        means = [float(np.mean(t["returns"])) for _, t, _ in items]
        ens = {}
        if ensemble:
            e = None
            if len(items) > 1:
                ens_test = ensemble_wide_test([cfg for cfg, _, _ in items], episodes_per_mu=wide_episodes,
                                              run_dirs=[d for _, _, d in items])
                e = paired_counts(paired_lqr_gaps({policy: [ens_test]}, lqr, z=z)).iloc[0]
            ens = {f"ensemble_{k}": (None if e is None else (float(e[k]) if k == "mean_gap" else int(e[k])))
                   for k in ("worse", "level", "better", "mean_gap")}
        rows.append({"case": case, "policy": policy, "critic": critic, "gs": gs, "variant": variant,
                     "seeds": " ".join(str(cfg.seed) for cfg, _, _ in items),
                     "test_mean_per_seed": " ".join(f"{m:.4f}" for m in means), "test_mean": float(np.mean(means)),
                     "lqr_mean": float(np.mean(lqr["returns"])), "episodes": int(lqr["episodes_per_mu"]),
                     "worse": int(c.worse), "level": int(c.level),
                     "better": int(c.better), "n/a": int(c["n/a"]), "mean_gap": float(c.mean_gap), **ens})
    cols = ["case", "policy", "critic", "gs", "variant", "seeds", "test_mean_per_seed", "test_mean", "lqr_mean",
            "episodes", "worse", "level", "better", "n/a", "mean_gap"]
    if ensemble:
        cols += ["ensemble_worse", "ensemble_level", "ensemble_better", "ensemble_mean_gap"]
    out = pd.DataFrame(rows, columns=cols)
    if ensemble:  # counts stay integers, empty for a single seed
        out = out.astype({f"ensemble_{k}": "Int64" for k in ("worse", "level", "better")})
        out["ensemble_mean_gap"] = out["ensemble_mean_gap"].astype(float)
    return out

