"""The wide test and ensembles (paper §2.5's final test on many more initial states per μ): paired comparisons
with LQR that resolve the 10⁻³ gaps left between the policies and LQR, which a profile's few test states cannot.

* :func:`wide_test` — the final test's 9 μ on ``WIDE_EPISODES`` fresh states per μ from ``WIDE_SEED``, for a
  completed run or a baseline, cached.
* :func:`mean_policy`, :func:`ensemble_wide_test` — the mean-action ensemble of several runs (one encoder's
  seeds) and its wide test: what the seeds share, without each seed's scatter.
* :func:`paired_wide_test` — the notebooks' pairing of groups of runs with LQR on the wide test.
* :func:`wide_episodes` — the notebooks' rule for the number of states per μ.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Dict, Mapping, Optional, Sequence

import torch

from hfrl.analysis.stats import paired_lqr_gaps
from hfrl.experiments import runs
from hfrl.experiments.evaluation import WIDE_EPISODES, WIDE_SEED, PolicyFor, check_int, check_policy_for, final_test
from hfrl.experiments.sweep import cached_json, load_test, protocol_key, run_policy_for
from hfrl.physics.baselines import BASELINES
from hfrl.training.config import TrainConfig

__all__ = ["wide_test", "mean_policy", "ensemble_wide_test", "paired_wide_test", "wide_episodes"]


def wide_test(cfg: TrainConfig, policy: str = "trained", episodes_per_mu: Optional[int] = None,
              seed: Optional[int] = None, force: bool = False, run_dir: Optional[Any] = None) -> Dict[str, Any]:
    """The final test's 9 μ on many more initial states than the run's ``test_episodes``: ``episodes_per_mu`` fresh
    states per μ (default :data:`hfrl.experiments.evaluation.WIDE_EPISODES`, 64) from ``seed`` (default
    :data:`hfrl.experiments.evaluation.WIDE_SEED`, apart from the training, evaluation and test seeds), no dense sweep.
    For the run's final policy (``"trained"``, the run must be complete) or a baseline (``"lqr"`` …), on the run's env
    settings and episode length; a :func:`hfrl.experiments.evaluation.final_test` dict, cached as JSON in the run folder
    (``run_dir``, default the store's folder of ``cfg``; baselines: under ``runs/baselines/``).
    :func:`hfrl.analysis.stats.paired_lqr_gaps` takes it like a ``test.json``.

    Why: a profile's few test states per μ (``cpu``: 4) are the same for every policy and seed, so pairing on them
    cannot resolve the 10⁻³ gaps left between the policies and LQR. On 4 states `concat` at exploration 0.5 looked level
    with LQR at 8 of 9 μ; on 64 it is worse beyond 2 SE at 5 (README; measured 2026-12-18, 4adc20d)."""
    E, s = _wide_size(episodes_per_mu, seed)
    if policy == "trained":
        store = runs.RunStore(runs.run_dir_for(cfg) if run_dir is None else run_dir)
        if not store.is_complete_for(cfg):
            raise FileNotFoundError(f"run {store.path} is not complete; train it first (run_sweep)")
        path = store.wide_test_path(E, s)
    elif policy in BASELINES:
        path = runs.runs_root() / "baselines" / f"{policy}_case{cfg.case}_{protocol_key(cfg)}_wide_E{E}_s{s}.json"
    else:
        raise ValueError(f"policy must be 'trained' or one of {sorted(BASELINES)}, got {policy!r}")
    # the policy is loaded only when the result is not cached
    return cached_json(path, lambda: _wide_final_test(run_policy_for(cfg, policy, run_dir), cfg, E, s), force)


def _wide_size(episodes_per_mu: Optional[int], seed: Optional[int]) -> tuple:
    """``(E, s)`` of a wide test: ``episodes_per_mu`` (default :data:`hfrl.experiments.evaluation.WIDE_EPISODES`)
    and ``seed`` (default :data:`hfrl.experiments.evaluation.WIDE_SEED`), each checked by name."""
    return (check_int("episodes_per_mu", WIDE_EPISODES if episodes_per_mu is None else episodes_per_mu),
            check_int("seed", WIDE_SEED if seed is None else seed, lo=0))


def _wide_final_test(policy_for, cfg: TrainConfig, E: int, s: int) -> Dict[str, Any]:
    """The wide test's protocol: ``final_test`` on ``cfg``'s case, episode length and env settings, ``E`` states
    per μ from seed ``s``, no dense sweep, on CPU."""
    return final_test(policy_for, cfg.case, episodes_per_mu=E, dense_mu=None, seed=s, episode_steps=cfg.episode_steps,
                      env_kwargs=cfg.env_settings, device="cpu")


def mean_policy(policy_fors: Sequence[PolicyFor]) -> PolicyFor:
    """The equal-weight ensemble of ``policy_fors``: its action is the mean of their actions on the same
    observation (each is in [−1, 1], so the mean is too). Averaging several seeds' policies keeps what they
    share and averages out each seed's own scatter around it, so on the same test states it tells a bias that
    every seed has from per-seed noise (:func:`ensemble_wide_test`)."""
    fors = list(policy_fors)
    if not fors:
        raise ValueError("policy_fors must hold at least one policy_for, got none")
    for f in fors:
        check_policy_for(f)

    def policy_for(env):
        pols = [f(env) for f in fors]
        return lambda obs: torch.stack([p(obs) for p in pols]).mean(0)
    return policy_for


def ensemble_wide_test(cfgs: Sequence[TrainConfig], episodes_per_mu: Optional[int] = None, seed: Optional[int] = None,
                       force: bool = False, run_dirs: Optional[Sequence[Any]] = None) -> Dict[str, Any]:
    """:func:`wide_test` of the mean-action ensemble (:func:`mean_policy`) of the completed runs of ``cfgs`` — typically
    one encoder's seeds — on the same states, so it pairs with LQR's and each member's wide test. Against the members'
    own gaps it splits a policy's loss to LQR into what every seed shares (the ensemble keeps it) and each seed's
    scatter (averaged out). The runs must share case, episode length and env settings. ``run_dirs`` (one per config)
    gives the members' folders, default the store's folder of each. Cached under ``runs/ensembles/``, keyed by the
    members' folders and test results, so a retrained member is a new ensemble; the result lists its ``members``."""
    cfgs = _one_protocol(cfgs, "cfgs")
    E, s = _wide_size(episodes_per_mu, seed)
    if run_dirs is not None and len(run_dirs) != len(cfgs):
        raise ValueError(f"run_dirs must give one folder per config ({len(cfgs)}), got {len(run_dirs)}")
    stores = [runs.RunStore(d) for d in ([runs.run_dir_for(c) for c in cfgs] if run_dirs is None else run_dirs)]
    for c, st in zip(cfgs, stores):
        if not st.is_complete_for(c):
            raise FileNotFoundError(f"run {st.path} is not complete; train it first (run_sweep)")
    by_name = sorted(stores, key=lambda st: st.path.name)
    key = hashlib.sha1(json.dumps([[st.path.name, hashlib.sha1(st.test_path.read_bytes()).hexdigest()]
                                   for st in by_name]).encode()).hexdigest()[:12]
    path = runs.runs_root() / "ensembles" / f"{key}_wide_E{E}_s{s}.json"

    def compute():
        res = _wide_final_test(mean_policy([run_policy_for(c, "trained", st.path) for c, st in zip(cfgs, stores)]),
                               cfgs[0], E, s)
        res["members"] = [st.path.name for st in by_name]
        return res
    return cached_json(path, compute, force)


def _one_protocol(cfgs: Sequence[TrainConfig], name: str) -> list:
    """``cfgs`` as a list, checked to hold at least one config and to share one wide-test protocol (case,
    episode length, env settings); ValueError naming ``name`` otherwise."""
    cfgs = list(cfgs)
    if not cfgs:
        raise ValueError(f"{name} must hold at least one config, got none")
    for c in cfgs[1:]:
        if (c.case, c.episode_steps, c.env_settings) != (cfgs[0].case, cfgs[0].episode_steps, cfgs[0].env_settings):
            raise ValueError(f"{name} must share case, episode_steps and env settings (one test protocol), got "
                             f"case {c.case} / {c.episode_steps} steps against case {cfgs[0].case} / "
                             f"{cfgs[0].episode_steps} steps")
    return cfgs


def paired_wide_test(groups: Mapping[str, Sequence[TrainConfig]], episodes_per_mu: Optional[int] = None,
                     seed: Optional[int] = None, z: float = 2.0):
    """The notebooks' wide-test pairing: each group's *completed* runs (label → configs, typically one policy's seeds;
    runs not trained yet are left out, so a notebook reports what is done) tested by :func:`wide_test` and paired with
    LQR's wide test on the same states by :func:`hfrl.analysis.stats.paired_lqr_gaps`.

    All configs must share one test protocol (case, episode length, env settings): LQR is tested once, on it. Returns
    ``(paired, tests, lqr)``: the :func:`~hfrl.analysis.stats.paired_lqr_gaps` frame, label → the wide tests of its
    completed runs (for plots), and LQR's wide test. Everything is cached where :func:`wide_test` caches it."""
    first = _one_protocol([c for cs in groups.values() for c in cs], "groups")[0]
    tests = {label: [wide_test(c, episodes_per_mu=episodes_per_mu, seed=seed) for c in cs if load_test(c) is not None]
             for label, cs in groups.items()}
    lqr = wide_test(first, "lqr", episodes_per_mu=episodes_per_mu, seed=seed)
    return paired_lqr_gaps(tests, lqr, z=z), tests, lqr


def wide_episodes(profile: str, episodes_per_mu: Optional[int] = None) -> int:
    """Initial states per μ of a notebook's wide test: ``episodes_per_mu`` when given (an int ≥ 1), else 2 on the
    ``smoke`` profile (it checks mechanics, not gaps) and :data:`hfrl.experiments.evaluation.WIDE_EPISODES` (64)
    otherwise."""
    if episodes_per_mu is not None:
        return check_int("episodes_per_mu", episodes_per_mu)
    return 2 if profile == "smoke" else WIDE_EPISODES

