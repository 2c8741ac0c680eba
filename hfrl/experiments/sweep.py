"""Cached multi-run sweeps (paper §3: the GS ablation of Table 2, the 5-seed encoder comparison of Table 3,
the three cases of §3.3) — locally or on SLURM through submitit.

    configs = expand_grid("cpu", {"encoder": ["mlp", "fourier", "kan"], "gs": [2], "seed": [0]}, case=1)
    table = run_sweep(configs, executor="local")          # trains what is not complete yet, then tabulates
    table = run_sweep(configs, executor="slurm", slurm=dict(partition="gpu", gpus_per_node=1, timeout_min=240))

* Every config maps to one run folder (:func:`hfrl.experiments.runs.run_dir_for`, a hash of the full config); a run whose
  ``test.json`` exists with an identical config is reused, a run with a checkpoint resumes from it. So
  re-running a notebook is free, and a preempted/timed-out SLURM job that is requeued continues where it was.
* Executors: ``"local"`` (in this process, sequential), ``"process"`` (a process pool of ``workers``),
  ``"submitit-local"`` (submitit's LocalExecutor: the SLURM code path without SLURM — what CI tests) and
  ``"slurm"`` (submitit's AutoExecutor with ``slurm`` parameters: partition, gpus_per_node, timeout_min,
  array_parallelism, cpus_per_task, mem_gb, …).
* A failing run is reported with its folder and the path of its log/traceback; the other runs' results are
  kept and tabulated (``status`` column).
* :func:`baseline_results` evaluates (and caches) the uncontrolled / random / LQR baselines on the same test
  protocol, so every results table can carry them; :func:`wide_test` tests a run or a baseline on many more
  initial states per μ (cached too), for paired comparisons that resolve gaps of 10⁻³;
  :func:`paired_wide_test` pairs groups of runs with LQR on it.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import traceback
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence

import numpy as np
import torch

from hfrl.experiments import runs
from hfrl.experiments.profiles import make_config
from hfrl.training.config import TrainConfig

EXECUTORS = ("local", "process", "submitit-local", "slurm")
_SLURM_KEYS = {"partition", "gpus_per_node", "timeout_min", "array_parallelism", "cpus_per_task", "mem_gb",
               "nodes", "account", "qos", "constraint", "additional_parameters", "setup"}


def expand_grid(profile: str = "auto", grid: Optional[Mapping[str, Sequence[Any]]] = None, **fixed) -> List[TrainConfig]:
    """All combinations of ``grid`` (field → list of values) on top of the profile and ``fixed`` overrides.

    Field names are TrainConfig fields; an unknown name raises ValueError (from :func:`make_config`)."""
    grid = dict(grid or {})
    for k, vals in grid.items():
        if isinstance(vals, (str, bytes)) or not isinstance(vals, Iterable):
            raise ValueError(f"grid[{k!r}] must be a list of values, got {vals!r}")
    keys = list(grid)
    combos = itertools.product(*(list(grid[k]) for k in keys)) if keys else [()]
    return [make_config(profile, **fixed, **dict(zip(keys, c))) for c in combos]


# ---------------------------------------------------------------------------------------------- one run
def _run_one(cfg_dict: Dict[str, Any], force: bool = False, progress: bool = False) -> Dict[str, Any]:
    """Train one config (resuming / reusing its folder). Never raises: failures come back as a record."""
    from hfrl.experiments.runner import train

    cfg = TrainConfig.from_dict(cfg_dict)
    run_dir = runs.run_dir_for(cfg)
    try:
        res = train(cfg, run_dir=run_dir, progress=progress, force=force)
        return {"run_dir": str(res.run_dir), "status": "cached" if res.cached else "trained", "error": None}
    except Exception as exc:  # one failed run must not lose the others
        run_dir.mkdir(parents=True, exist_ok=True)
        log = run_dir / "error.log"
        runs.atomic_write(log, traceback.format_exc())
        return {"run_dir": str(run_dir), "status": "failed", "error": f"{type(exc).__name__}: {exc}", "log": str(log)}


class _CheckpointableRun:
    """submitit job: on preemption/timeout submitit calls :meth:`checkpoint`, which requeues the same call —
    the run folder's checkpoint makes the requeued job resume instead of restart."""

    def __call__(self, cfg_dict, force=False):
        return _run_one(cfg_dict, force=force)

    def checkpoint(self, cfg_dict, force=False):
        import submitit

        from hfrl.analysis.finetune import base_config

        # this job is about to be killed, and the requeued one may start on another node: release its run
        # locks (the fine-tune's and its base run's) so that the requeued job can take them at once
        cfg = TrainConfig.from_dict(cfg_dict)
        for c in ([cfg, base_config(cfg)] if cfg.finetune_iters else [cfg]):
            runs.RunStore(runs.run_dir_for(c)).unlock()
        return submitit.helpers.DelayedSubmission(self, cfg_dict, False)


def _submitit_executor(kind: str, slurm: Mapping[str, Any], n_jobs: int):
    import submitit

    folder = runs.runs_root() / "_submitit"
    unknown = set(slurm) - _SLURM_KEYS
    if unknown:
        raise ValueError(f"slurm has unknown keys {sorted(unknown)}; allowed: {sorted(_SLURM_KEYS)}")
    if kind == "submitit-local":
        ex = submitit.AutoExecutor(folder=folder, cluster="local")
        ex.update_parameters(timeout_min=int(slurm.get("timeout_min", 60)))
        return ex
    ex = submitit.AutoExecutor(folder=folder, cluster="slurm")
    params = {"timeout_min": int(slurm.get("timeout_min", 240)), "gpus_per_node": int(slurm.get("gpus_per_node", 1))}
    for k in ("cpus_per_task", "mem_gb", "nodes"):
        if k in slurm:
            params[k] = slurm[k]
    for k in ("partition", "account", "qos", "constraint", "additional_parameters", "setup"):
        if k in slurm:
            params[f"slurm_{k}"] = slurm[k]
    params["slurm_array_parallelism"] = int(slurm.get("array_parallelism", n_jobs))
    ex.update_parameters(**params)
    return ex


def _execution_dicts(todo: Sequence[TrainConfig], executor: str, workers: int) -> List[Dict[str, Any]]:
    """The configs as the jobs get them: with two or more local processes side by side each training keeps to
    one core (``overlap_updates`` off; it changes how a run executes, not its results or its folder)."""
    side_by_side = executor == "process" and workers > 1 and len(todo) > 1
    return [{**c.to_dict(), "overlap_updates": False} if side_by_side else c.to_dict() for c in todo]


def run_sweep(configs: Sequence[TrainConfig], executor: str = "local", workers: int = 1,
              slurm: Optional[Mapping[str, Any]] = None, force: bool = False, progress: bool = True,
              profile: Optional[str] = None):
    """Run every config not complete yet, then return :func:`results_table` of all of them.

    ``executor="auto"`` (the notebooks' default): "process" for the ``cpu`` ``profile`` (one torch thread per
    run, ``workers`` at a time), "local" otherwise. ``slurm`` entries that are None are dropped (unset).
    Failed runs appear with ``status == "failed"`` and ``error``/``log`` columns; a summary is printed."""
    if executor == "auto":
        executor = "process" if profile == "cpu" else "local"
    slurm = {k: v for k, v in (slurm or {}).items() if v is not None}
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be 'auto' or one of {EXECUTORS}, got {executor!r}")
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    configs = [c.validate() for c in configs]
    if not configs:
        raise ValueError("configs is empty: nothing to run")
    todo = [c for c in configs if force or not runs.RunStore(runs.run_dir_for(c)).is_complete_for(c)]
    records: Dict[str, Dict[str, Any]] = {}
    bar = _bar(len(configs), progress, initial=len(configs) - len(todo))
    dicts = _execution_dicts(todo, executor, workers)
    if executor == "local" or (executor == "process" and workers == 1):
        for d in dicts:
            r = _run_one(d, force=force, progress=progress and len(todo) == 1)
            records[r["run_dir"]] = r
            _tick(bar, r)
    elif executor == "process":
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            for fut in cf.as_completed([pool.submit(_run_one, d, force) for d in dicts]):
                r = fut.result()
                records[r["run_dir"]] = r
                _tick(bar, r)
    elif dicts:
        ex = _submitit_executor(executor, dict(slurm or {}), len(dicts))
        jobs = ex.map_array(_CheckpointableRun(), dicts, [force] * len(dicts))
        for job, d in zip(jobs, dicts):
            try:
                r = job.result()
            except Exception as exc:  # the job itself died (e.g. out of memory); its log is submitit's
                rd = str(runs.run_dir_for(TrainConfig.from_dict(d)))
                r = {"run_dir": rd, "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                     "log": str(job.paths.stderr)}
            records[r["run_dir"]] = r
            _tick(bar, r)
    if bar is not None:
        bar.close()
    failed = [r for r in records.values() if r["status"] == "failed"]
    for r in failed:
        print(f"run failed: {r['run_dir']}\n  {r['error']}\n  log: {r.get('log')}")
    return results_table(configs, records)


def _bar(total: int, enabled: bool, initial: int):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="runs", unit="run")


def _tick(bar, record):
    if bar is not None:
        bar.update(1)
        bar.set_postfix_str(f"last: {Path(record['run_dir']).name} {record['status']}", refresh=False)


# ---------------------------------------------------------------------------------------------- tables
def policy_label(cfg: TrainConfig) -> str:
    """Table/legend name of a run's policy: the encoder ("mlp", …, "concat"), or for the ``plain_part``
    ablation which part is concat's plain MLP ("mlp actor + plain critics", "plain actor + mlp critics"); a run
    fine-tuned through the solver (``finetune_iters`` > 0, :mod:`hfrl.analysis.finetune`) gets " + fine-tune"."""
    part = cfg.agent_kwargs.get("plain_part", "none")
    name = {"critics": f"{cfg.encoder} actor + plain critics", "actor": f"plain actor + {cfg.encoder} critics"}.get(
        part, cfg.encoder)
    return f"{name} + fine-tune" if cfg.finetune_iters else name


def run_summary(cfg: TrainConfig) -> Dict[str, Any]:
    """One tidy row for a run: config columns, status, final train/eval returns, test statistics."""
    store = runs.RunStore(runs.run_dir_for(cfg))
    row: Dict[str, Any] = {"policy": policy_label(cfg), "encoder": cfg.encoder, "critic": cfg.critic, "gs": cfg.gs, "seed": cfg.seed,
                           "case": cfg.case, "run_dir": str(store.path)}
    metrics = store.read_metrics() if store.path.exists() else []
    test = store.read_test() if store.is_complete() else None
    row["status"] = "complete" if test is not None else ("partial" if metrics else "missing")
    if metrics:
        last = metrics[-1]
        row.update(env_steps=last["env_steps"], wall_s=last["wall_s"], final_train=last["train_return"],
                   final_eval=last["eval_mean"], final_eval_min=last["eval_min"], final_eval_max=last["eval_max"])
    if test is not None:
        row.update(test_mean=test["mean"], test_min=test["min"], test_max=test["max"], test_std=test["std"],
                   train_wall_s=test.get("train_wall_s"))
        for m, v in zip(test["test_mu"], test["per_mu_mean"]):
            row[f"test_mu_{m:+.4f}"] = v
    return row


def results_table(configs: Sequence[TrainConfig], records: Optional[Mapping[str, Mapping[str, Any]]] = None):
    """pandas DataFrame, one row per config (see :func:`run_summary`), plus failure info from ``records``."""
    import pandas as pd

    rows = []
    for cfg in configs:
        row = run_summary(cfg)
        rec = (records or {}).get(row["run_dir"])
        if rec is not None and rec["status"] == "failed":
            row.update(status="failed", error=rec["error"], log=rec.get("log"))
        rows.append(row)
    return pd.DataFrame(rows)


def load_metrics(cfg: TrainConfig):
    """The run's metrics.csv as a DataFrame (empty if the run has not evaluated yet)."""
    import pandas as pd

    return pd.DataFrame(runs.RunStore(runs.run_dir_for(cfg)).read_metrics())


def load_test(cfg: TrainConfig) -> Optional[Dict[str, Any]]:
    return runs.RunStore(runs.run_dir_for(cfg)).read_test()


# ---------------------------------------------------------------------------------------------- baselines
def _protocol_key(cfg: TrainConfig) -> str:
    """Hash of everything a baseline's evaluation depends on (case, episodes, episode length, env settings)."""
    proto = {"case": cfg.case, "episodes": cfg.test_episodes, "T": cfg.episode_steps, "env": cfg.env_settings}
    return hashlib.sha1(json.dumps(proto, sort_keys=True).encode()).hexdigest()[:10]


def _cached_json(path: Path, compute, force: bool = False) -> Dict[str, Any]:
    """The JSON at ``path``, or ``compute()`` written there atomically (always with ``force``)."""
    if path.exists() and not force:
        return json.loads(path.read_text())
    res = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    runs.atomic_write(path, json.dumps(res, indent=1))
    return res


def baseline_results(cfg: TrainConfig, names: Sequence[str] = ("uncontrolled", "random", "lqr"),
                     force: bool = False) -> Dict[str, Dict[str, Any]]:
    """``final_test`` results of the classical baselines on exactly the protocol a run of ``cfg`` is tested
    with (case, episodes per μ, episode length, env settings, seeds, dense sweep), cached as JSON under
    ``runs/baselines/``."""
    from hfrl.experiments.evaluation import final_test
    from hfrl.physics.baselines import BASELINES

    key = _protocol_key(cfg)
    out = {}
    for name in names:
        if name not in BASELINES:
            raise ValueError(f"unknown baseline {name!r}; allowed: {sorted(BASELINES)}")
        out[name] = _cached_json(
            runs.runs_root() / "baselines" / f"{name}_case{cfg.case}_{key}.json",
            lambda: final_test(BASELINES[name]().policy_for, cfg.case, episodes_per_mu=cfg.test_episodes,
                               episode_steps=cfg.episode_steps, env_kwargs=cfg.env_settings, device="cpu"), force)
    return out


def wide_test(cfg: TrainConfig, policy: str = "trained", episodes_per_mu: Optional[int] = None,
              seed: Optional[int] = None, force: bool = False, run_dir: Optional[Any] = None) -> Dict[str, Any]:
    """The final test's 9 μ on many more initial states than the run's ``test_episodes``: ``episodes_per_mu``
    fresh states per μ (default :data:`hfrl.experiments.evaluation.WIDE_EPISODES`, 64) from ``seed`` (default
    :data:`hfrl.experiments.evaluation.WIDE_SEED`, apart from the training, evaluation and test seeds), no dense sweep. For
    the run's final policy (``"trained"``, the run must be complete) or a baseline (``"lqr"`` …), on the run's
    env settings and episode length; a :func:`hfrl.experiments.evaluation.final_test` dict, cached as JSON in the run folder
    (``run_dir``, default the store's folder of ``cfg``; baselines: under ``runs/baselines/``).
    :func:`paired_lqr_gaps` takes it like a ``test.json``.

    Why: a profile's few test states per μ (``cpu``: 4) are the same for every policy and seed, so pairing on
    them cannot resolve the 10⁻³ gaps left between the policies and LQR. On 4 states `concat` at exploration
    0.5 looked level with LQR at 8 of 9 μ; on 64 it is worse beyond 2 SE at 5 (README, session 17)."""
    from hfrl.physics.baselines import BASELINES

    E, s = _wide_size(episodes_per_mu, seed)
    if policy == "trained":
        store = runs.RunStore(runs.run_dir_for(cfg) if run_dir is None else run_dir)
        if not store.is_complete_for(cfg):
            raise FileNotFoundError(f"run {store.path} is not complete; train it first (run_sweep)")
        path = store.wide_test_path(E, s)
    elif policy in BASELINES:
        path = runs.runs_root() / "baselines" / f"{policy}_case{cfg.case}_{_protocol_key(cfg)}_wide_E{E}_s{s}.json"
    else:
        raise ValueError(f"policy must be 'trained' or one of {sorted(BASELINES)}, got {policy!r}")
    # the policy is loaded only when the result is not cached
    return _cached_json(path, lambda: _wide_final_test(_policy_for(cfg, policy, run_dir), cfg, E, s), force)


def _wide_size(episodes_per_mu: Optional[int], seed: Optional[int]) -> tuple:
    """``(E, s)`` of a wide test: ``episodes_per_mu`` (default :data:`hfrl.experiments.evaluation.WIDE_EPISODES`) and ``seed``
    (default :data:`hfrl.experiments.evaluation.WIDE_SEED`), each checked by name."""
    from hfrl.experiments.evaluation import WIDE_EPISODES, WIDE_SEED, _check_int

    return (_check_int("episodes_per_mu", WIDE_EPISODES if episodes_per_mu is None else episodes_per_mu),
            _check_int("seed", WIDE_SEED if seed is None else seed, lo=0))


def _wide_final_test(policy_for, cfg: TrainConfig, E: int, s: int) -> Dict[str, Any]:
    """The wide test's protocol: ``final_test`` on ``cfg``'s case, episode length and env settings, ``E`` states
    per μ from seed ``s``, no dense sweep, on CPU."""
    from hfrl.experiments.evaluation import final_test

    return final_test(policy_for, cfg.case, episodes_per_mu=E, dense_mu=None, seed=s, episode_steps=cfg.episode_steps,
                      env_kwargs=cfg.env_settings, device="cpu")


def ensemble_wide_test(cfgs: Sequence[TrainConfig], episodes_per_mu: Optional[int] = None, seed: Optional[int] = None,
                       force: bool = False, run_dirs: Optional[Sequence[Any]] = None) -> Dict[str, Any]:
    """:func:`wide_test` of the mean-action ensemble (:func:`hfrl.experiments.evaluation.mean_policy`) of the completed runs
    of ``cfgs`` — typically one encoder's seeds — on the same states, so it pairs with LQR's and each member's
    wide test. Against the members' own gaps it splits a policy's loss to LQR into what every seed shares (the
    ensemble keeps it) and each seed's scatter (averaged out). The runs must share case, episode length and env
    settings. ``run_dirs`` (one per config) gives the members' folders, default the store's folder of each.
    Cached under ``runs/ensembles/``, keyed by the members' folders and test results, so a retrained member is a
    new ensemble; the result lists its ``members``."""
    from hfrl.experiments.evaluation import mean_policy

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
        res = _wide_final_test(mean_policy([_policy_for(c, "trained", st.path) for c, st in zip(cfgs, stores)]),
                               cfgs[0], E, s)
        res["members"] = [st.path.name for st in by_name]
        return res
    return _cached_json(path, compute, force)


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
    """The notebooks' wide-test pairing: each group's *completed* runs (label → configs, typically one policy's
    seeds; runs not trained yet are left out, so a notebook reports what is done) tested by :func:`wide_test`
    and paired with LQR's wide test on the same states by :func:`paired_lqr_gaps`.

    All configs must share one test protocol (case, episode length, env settings): LQR is tested once, on it.
    Returns ``(paired, tests, lqr)``: the :func:`paired_lqr_gaps` frame, label → the wide tests of its completed
    runs (for plots), and LQR's wide test. Everything is cached where :func:`wide_test` caches it."""
    first = _one_protocol([c for cs in groups.values() for c in cs], "groups")[0]
    tests = {label: [wide_test(c, episodes_per_mu=episodes_per_mu, seed=seed) for c in cs if load_test(c) is not None]
             for label, cs in groups.items()}
    lqr = wide_test(first, "lqr", episodes_per_mu=episodes_per_mu, seed=seed)
    return paired_lqr_gaps(tests, lqr, z=z), tests, lqr


def wide_episodes(profile: str, episodes_per_mu: Optional[int] = None) -> int:
    """Initial states per μ of a notebook's wide test: ``episodes_per_mu`` when given (an int ≥ 1), else 2 on the
    ``smoke`` profile (it checks mechanics, not gaps) and :data:`hfrl.experiments.evaluation.WIDE_EPISODES` (64) otherwise."""
    from hfrl.experiments.evaluation import WIDE_EPISODES, _check_int

    if episodes_per_mu is not None:
        return _check_int("episodes_per_mu", episodes_per_mu)
    return 2 if profile == "smoke" else WIDE_EPISODES


def notebook_list(value: Any, name: str, default: Optional[Sequence[Any]] = None) -> list:
    """A notebook's list parameter (``seeds``, ``encoders``, ``cases``, ``gs_list``, …) as a list.

    ``value`` None → ``default``; a list or tuple as it is; a number (``papermill -p seeds 3``) → ``[3]``; a
    string as papermill's ``-p`` passes it: JSON (``'[0, 1]'``, ``'["mlp", "kan"]'``) or comma-separated
    (``'0,1'``, ``'mlp,kan'``, ``'mlp'``), numbers parsed as numbers. Without this, ``list("[0, 1]")`` would
    quietly become ``['[', '0', ',', …]``. Anything else, an empty list, or nested lists raise ValueError
    naming ``name``."""
    if value is None:
        value = default
    if isinstance(value, str):
        text = value.strip()
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = [_scalar(item.strip()) for item in text.split(",")]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value]
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name} must be a list, e.g. [0, 1] or its text '[0, 1]' / '0,1', got {value!r}")
    if not value or any(isinstance(v, (list, tuple, dict)) or v in ("", None) for v in value):
        raise ValueError(f"{name} must be a non-empty list of names or numbers, e.g. [0, 1], got {value!r}")
    return list(value)


def _scalar(text: str) -> Any:
    """``"3"`` → 3, ``"0.5"`` → 0.5, anything else the string itself."""
    try:
        return json.loads(text) if text not in ("", "true", "false", "null") else text
    except json.JSONDecodeError:
        return text


def notebook_variant(overrides: Any = None, reserved: Sequence[str] = ()) -> tuple:
    """A notebook's extra TrainConfig fields for every run, and the suffix its figure names get.

    ``overrides``: None / ``{}`` (the profile as it is: suffix ""), a dict of fields, or that dict's JSON text
    (as ``papermill -p overrides '{"model_actor_steps": 5}'`` passes it). The suffix is "_" + the sorted
    ``field`` + value pairs with everything but letters, digits, ".", "-" and "_" dropped, e.g.
    ``{"model_actor_steps": 5}`` → ``"_model_actor_steps5"``, so a variant's figures never overwrite the
    profile's; fields that do not change results (:data:`hfrl.experiments.runs.HASH_EXCLUDE`) add nothing. Fields in
    ``reserved`` (those the notebook sets itself: its grid and case) are refused by name; unknown fields are
    refused later by :func:`hfrl.experiments.profiles.make_config`. Returns ``(dict, suffix)``."""
    import re

    if overrides is None or overrides == "":
        return {}, ""
    if isinstance(overrides, str):
        try:
            overrides = json.loads(overrides)
        except json.JSONDecodeError as e:
            raise ValueError(f"overrides must be a dict of TrainConfig fields or its JSON text, got {overrides!r} "
                             f"({e})") from None
    if not isinstance(overrides, Mapping) or not all(isinstance(k, str) for k in overrides):
        raise ValueError(f"overrides must be a dict of TrainConfig field names to values, got {overrides!r}")
    clash = sorted(set(overrides) & set(reserved))
    if clash:
        raise ValueError(f"overrides may not set {clash}: this notebook sets them through its own parameters "
                         f"({', '.join(reserved)})")
    parts = [re.sub(r"[^A-Za-z0-9._-]", "", f"{k}{json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v}")
             for k, v in sorted(overrides.items()) if k not in runs.HASH_EXCLUDE]
    return dict(overrides), "".join("_" + part for part in parts)


def planned_test(cfg: TrainConfig, init: str = "lqr", plan_steps: int = 40, iters: int = 300, lr: float = 0.02,
                 force: bool = False, progress: bool = False, run_dir: Optional[Any] = None) -> Dict[str, Any]:
    """:func:`hfrl.experiments.evaluation.planned_returns` on the run's final-test states (``test_episodes`` per μ from
    ``TEST_SEED``, so it pairs with ``test.json`` and :func:`baseline_results`): the first ``plan_steps``
    actions optimised through the differentiable solver, LQR after them, starting from LQR's actions
    (``init="lqr"``, cached under ``runs/baselines/``) or the run's final policy's (``"trained"``, cached in
    the run folder). A planner, not a policy: the headroom above LQR that any controller could reach. Minutes
    on a CPU for the ``cpu`` profile's 36 episodes, so cached."""
    from hfrl.experiments.evaluation import planned_returns

    tag = f"P{int(plan_steps)}_I{int(iters)}_lr{float(lr):g}"
    if init == "trained":
        store = runs.RunStore(runs.run_dir_for(cfg) if run_dir is None else run_dir)
        if not store.is_complete_for(cfg):
            raise FileNotFoundError(f"run {store.path} is not complete; train it first (run_sweep)")
        path = store.path / f"planned_{tag}.json"
    elif init == "lqr":
        path = runs.runs_root() / "baselines" / f"planned_lqr_case{cfg.case}_{_protocol_key(cfg)}_{tag}.json"
    else:
        raise ValueError(f"init must be 'lqr' or 'trained', got {init!r}")
    return _cached_json(path, lambda: planned_returns(_policy_for(cfg, init, run_dir), case=cfg.case,
                                                      episodes_per_mu=cfg.test_episodes, plan_steps=plan_steps,
                                                      iters=iters, lr=lr, episode_steps=cfg.episode_steps,
                                                      env_kwargs=cfg.env_settings, progress=progress), force)


def headroom_table(planned: Mapping[str, Any], tests: Mapping[str, Sequence[Mapping[str, Any]]],
                   lqr: Mapping[str, Any]):
    """Per test μ: LQR's final-test return, the planner's (:func:`planned_test`) and each policy's (mean over its
    seeds' ``test.json``), as gains above LQR on the same initial states, and the share of the planner's gain each
    policy reaches (``share_<policy>`` = policy gain / planner gain; 1 = as good as the plan, < 0 = below LQR).
    A tidy DataFrame sorted by μ, plus a ``mean`` row over the 9 μ."""
    import pandas as pd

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


def rollout(cfg: TrainConfig, mu: float, T_heat: Optional[int] = None, control_from: Optional[int] = None,
            policy: str = "trained") -> Dict[str, Any]:
    """Heatmap rollout (paper §2.4: T_heat control steps, control switched on at ``control_from``) of the run's
    final policy — or of a baseline (``policy="lqr"``/``"uncontrolled"``) on the same env settings — cached as
    ``rollouts/heat_<policy>_mu<μ>_T<T>_c<c>.npz`` in the run folder (baselines: under runs/baselines/)."""
    from hfrl.experiments.evaluation import record_rollout
    from hfrl.physics.baselines import BASELINES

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
        store = runs.RunStore(runs.runs_root() / "baselines" / f"case{cfg.case}_{_protocol_key(cfg)}")
    else:
        raise ValueError(f"policy must be 'trained' or one of {sorted(BASELINES)}, got {policy!r}")
    path = store.rollouts_dir / f"{name}.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    out = record_rollout(_policy_for(cfg, policy), cfg.case, mu=mu, T_heat=T, control_from=c0,
                         reward_steps=cfg.episode_steps, env_kwargs=env_kwargs)
    store.write_rollout(name, out)
    return out


def _load_completed(cfg: TrainConfig, run_dir=None):
    """The Trainer of a completed run's final state, on CPU (FileNotFoundError if the run is not complete), from
    ``run_dir`` (default: the store's folder of ``cfg``)."""
    from hfrl.experiments.runner import load_trained

    store = runs.RunStore(runs.run_dir_for(cfg) if run_dir is None else run_dir)
    if not store.is_complete():
        raise FileNotFoundError(f"run {store.path} is not complete; train it first (run_sweep)")
    return load_trained(store.path, device="cpu")


def _policy_for(cfg: TrainConfig, policy: str, run_dir=None):
    """``policy_for`` of a completed run's final policy (``"trained"``, from ``run_dir`` if given) or of a
    baseline, on CPU."""
    from hfrl.physics.baselines import BASELINES

    if policy == "trained":
        return _load_completed(cfg, run_dir).policy_for()
    if policy not in BASELINES:
        raise ValueError(f"policy must be 'trained' or one of {sorted(BASELINES)}, got {policy!r}")
    return BASELINES[policy]().policy_for


def _diagnostic_states(cfg: TrainConfig, states: str, episodes_per_mu: Optional[int]) -> Dict[str, int]:
    """Episodes per μ and seed of a diagnostic: the run's final test (``states="test"``: ``test_episodes`` from
    ``TEST_SEED``) or the wide test's states (``"wide"``: ``episodes_per_mu``, default ``WIDE_EPISODES``, from
    ``WIDE_SEED``, the initial states of :func:`wide_test`)."""
    from hfrl.experiments.evaluation import TEST_SEED, WIDE_EPISODES, WIDE_SEED, _check_int

    if states == "test":
        if episodes_per_mu is not None:
            raise ValueError(f"episodes_per_mu applies to states='wide' only; the test states are the run's "
                             f"test_episodes = {cfg.test_episodes}, got episodes_per_mu={episodes_per_mu!r}")
        return {"episodes_per_mu": cfg.test_episodes, "seed": TEST_SEED}
    if states == "wide":
        return {"episodes_per_mu": _check_int("episodes_per_mu", WIDE_EPISODES if episodes_per_mu is None
                                              else episodes_per_mu), "seed": WIDE_SEED}
    raise ValueError(f"states must be 'test' (the final test's) or 'wide' (the wide test's), got {states!r}")


def phase_breakdown(cfg: TrainConfig, policy: str = "trained", windows=None, states: str = "test",
                    episodes_per_mu: Optional[int] = None) -> Dict[str, Any]:
    """:func:`hfrl.experiments.evaluation.phase_returns` of the run's final policy or of a baseline (``policy="lqr"`` …) on the
    run's test μ, episode length and env settings, from the final test's initial states (``states="test"``) or the
    wide test's (``"wide"``, ``episodes_per_mu`` of them per μ, default 64): the return of the transient, decay and
    steady-state phases per μ — where a policy gains or loses against LQR. Seconds per policy, so not cached."""
    from hfrl.experiments.evaluation import phase_returns

    return phase_returns(_policy_for(cfg, policy), case=cfg.case, windows=windows, episode_steps=cfg.episode_steps,
                         env_kwargs=cfg.env_settings, **_diagnostic_states(cfg, states, episodes_per_mu))


def handover_breakdown(cfg: TrainConfig, switch_steps=(0, 5, 25, 250), first: str = "trained", then: str = "lqr",
                       states: str = "test", episodes_per_mu: Optional[int] = None) -> Dict[str, Any]:
    """:func:`hfrl.experiments.evaluation.handover_returns` on the run's test μ and env settings, from the states
    :func:`phase_breakdown` names: ``first`` (the run's final policy or a baseline name) acts for the first k
    control steps, ``then`` for the rest, for each k in ``switch_steps``. Seconds per switch step, so not cached."""
    from hfrl.experiments.evaluation import handover_returns

    return handover_returns(_policy_for(cfg, first), _policy_for(cfg, then), switch_steps, case=cfg.case,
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
    import pandas as pd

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
    import pandas as pd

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
    """:func:`hfrl.experiments.evaluation.action_value_check` of a completed run's policy against its own critics (CPU): at the policy's steady state
    for μ, the true change of Q^π (by simulation) when the first action moves towards LQR's, against the run's
    critics. Seconds per call, so not cached."""
    from hfrl.experiments import evaluation as evaluate

    tr = _load_completed(cfg)
    c = tr.cfg
    factor = float(tr.critic_rewards(torch.ones((), dtype=tr.dtype, device=tr.device)))
    return evaluate.action_value_check(tr.policy_for(), tr.q_fn, case=c.case, mu=mu, gamma=c.gamma,
                                       reward_factor=factor, device=tr.device, episode_steps=c.episode_steps,
                                       env_kwargs=tr.env_kwargs, **kw)


def action_value_table(runs_by_policy: Mapping[str, TrainConfig], mus: Sequence[float] = (0.0, 0.225), **kw):
    """:func:`action_value_check` of one run per policy at each μ of ``mus`` (``kw`` passed on, e.g. shorter
    ``settle_steps`` / ``horizon``), as a tidy DataFrame: one row per (policy, μ, ε) with the steady state's rms,
    the action's offset to LQR's, and the true and critic dQ."""
    import pandas as pd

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
    """:func:`hfrl.experiments.evaluation.fixed_point` of one run's final policy per entry of ``runs_by_policy`` and of each
    controller in ``baselines`` (name → ``policy_for``, e.g. ``{"lqr γ 0.99": LQR(gamma=0.99).policy_for}``),
    against LQR's at each μ of ``mus`` — where each settles and what holding that state costs. One row per
    (policy, μ): ``cost_per_step``, ``minus_lqr_150`` (LQR's steady cost minus the policy's, × 150 steps: the
    return a 100–250 steady phase loses to it; < 0 = worse), ``state_rms``, ``drift``, ``du`` = ‖u − u_LQR‖
    between the two fixed points' actions and ``du_m0`` … the actuator-ring mode amplitudes of u − u_LQR
    (:func:`hfrl.experiments.evaluation.ring_modes`; m = 2 carries the feed-forward against μ cos(4πx/L), m = 4 is the
    alternating pattern). The runs' protocol (case, env settings, episode length) comes from the first run.
    Seconds per policy and μ, so not cached."""
    import pandas as pd
    from hfrl.experiments.evaluation import fixed_point, ring_modes
    from hfrl.physics.baselines import LQR

    if not runs_by_policy:
        raise ValueError("runs_by_policy must name at least one completed run")
    cfg0 = next(iter(runs_by_policy.values()))
    opts = dict(case=cfg0.case, episode_steps=cfg0.episode_steps, env_kwargs=cfg0.env_settings, **kw)
    controllers = {name: _policy_for(cfg, "trained") for name, cfg in runs_by_policy.items()}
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


def summary_table(table, group_by: Sequence[str] = ("encoder", "gs"), baselines: Optional[Mapping[str, Any]] = None,
                  paper: Optional[Mapping[Any, tuple]] = None):
    """Paper-style summary (Tables 2/3): per group — seeds, training time (summed over seeds, like Table 3),
    final train / eval return (mean ± σ over seeds), test range [min, max] over seeds and μ, test σ (σ over the
    per-μ test means, averaged over seeds), each seed's test mean (``test_mean_per_seed``, "s0 / s1 / …" in seed
    order, 4 decimals: the gaps between policies are 10⁻³); baseline rows (test columns only); paper values in
    adjacent columns when ``paper`` maps the group key to a TABLE2/TABLE3 tuple."""
    import pandas as pd

    mu_cols = [c for c in table.columns if c.startswith("test_mu_")]
    rows = []
    done = table[table["status"] == "complete"] if "status" in table else table
    for key, g in done.groupby(list(group_by), sort=False):
        key = key if isinstance(key, tuple) else (key,)
        r = {"policy": f"{g['encoder'].iloc[0]}-{g['critic'].iloc[0]}"}
        r.update(zip(group_by, key))
        r["seeds"] = len(g)
        r["time_s"] = float(g["train_wall_s"].sum())
        r["final_train"] = float(g["final_train"].mean())
        r["final_train_sd"] = float(g["final_train"].std(ddof=0))
        r["final_eval"] = float(g["final_eval"].mean())
        r["final_eval_sd"] = float(g["final_eval"].std(ddof=0))
        per_mu = g[mu_cols].to_numpy(dtype=float)
        r["test_min"], r["test_max"] = float(per_mu.min()), float(per_mu.max())
        r["test_mean"] = float(per_mu.mean())
        r["test_sd"] = float(per_mu.std(axis=1).mean())
        by_seed = np.argsort(g["seed"].to_numpy(), kind="stable") if "seed" in g else np.arange(len(g))
        r["test_mean_per_seed"] = " / ".join(f"{v:.4f}" for v in per_mu.mean(axis=1)[by_seed])
        pk = key if len(key) > 1 else key[0]
        if paper is not None and pk in paper:
            p = paper[pk]
            r.update(paper_time=p[0], paper_final_train=p[1], paper_final_eval=p[3], paper_test_min=p[5],
                     paper_test_max=p[6], paper_test_sd=p[7])
        rows.append(r)
    for name, t in (baselines or {}).items():
        per_mu = np.asarray(t["per_mu_mean"], dtype=float)
        # no "seeds": a baseline is not trained, so the column stays blank for it (0 read as "no runs")
        rows.append({"policy": name, "test_min": float(per_mu.min()), "test_max": float(per_mu.max()),
                     "test_mean": float(per_mu.mean()), "test_sd": float(per_mu.std())})
    return pd.DataFrame(rows)


def paired_lqr_gaps(tests: Mapping[str, Sequence[Mapping[str, Any]]], lqr: Mapping[str, Any], z: float = 2.0):
    """Per policy and test μ, the test return minus LQR's *on the same episodes* (the final test's fixed seeds
    give every policy and baseline the same initial states), with its standard error.

    ``tests``: policy name → the ``test.json`` dicts of its seeds; ``lqr``: LQR's test dict. For each μ and
    episode e the difference d_e = mean over seeds of R_s,e − L_e; ``gap`` = mean_e d_e, ``se`` = sd_e(d_e)/√E
    (NaN for one episode). ``vs_lqr`` is "worse" / "better" where the gap lies more than ``z`` standard errors
    below / above 0, else "level" (a difference the test episodes cannot resolve). Pairing removes the spread
    of the initial states, which dominates the per-μ means: LQR's mean at μ = −0.225 is −0.789 over the 4
    test states of the ``cpu`` profile and −0.610 over 16 others, while a policy's gap to LQR moved by
    0.006–0.024 (session 8). ValueError if a test was not run on LQR's episodes. ``z`` is kept in
    ``.attrs["z"]``.
    """
    import pandas as pd

    if not np.isfinite(z) or z <= 0:
        raise ValueError(f"z must be a positive number of standard errors, got {z!r}")
    L = np.asarray(lqr["returns"], dtype=float)  # (μ, E)
    rows = []
    for name, seeds in tests.items():
        seeds = [t for t in seeds if t is not None]
        if not seeds:
            continue
        for t in seeds:
            for key in ("test_mu", "episodes_per_mu", "seed"):
                if t[key] != lqr[key]:
                    raise ValueError(f"tests[{name!r}]: {key} {t[key]!r} differs from LQR's {lqr[key]!r}; a paired "
                                     "comparison needs the same test episodes")
        d = np.mean([np.asarray(t["returns"], dtype=float) for t in seeds], axis=0) - L  # (μ, E)
        E = d.shape[1]
        for m, dm in zip(lqr["test_mu"], d):
            gap = float(dm.mean())
            se = float(dm.std(ddof=1) / np.sqrt(E)) if E > 1 else float("nan")
            cls = "n/a" if not np.isfinite(se) else ("worse" if gap < -z * se else "better" if gap > z * se else "level")
            rows.append({"policy": name, "mu": float(m), "seeds": len(seeds), "episodes": E, "gap": gap, "se": se,
                         "vs_lqr": cls})
    out = pd.DataFrame(rows, columns=["policy", "mu", "seeds", "episodes", "gap", "se", "vs_lqr"])
    out.attrs["z"] = float(z)
    return out


def paired_wide(paired, order: Sequence[str]):
    """The :func:`paired_lqr_gaps` frame as one row per policy (in ``order``, those present) and one column per
    test μ, each cell "gap ± se (class)"."""
    wide = paired.assign(cell=[f"{g:+.4f} ± {se:.4f} ({v})" for g, se, v in zip(paired["gap"], paired["se"], paired["vs_lqr"])])
    wide = wide.pivot(index="policy", columns="mu", values="cell").reindex([n for n in order if n in set(paired["policy"])])
    wide.columns = [f"μ = {m:+.4f}" for m in wide.columns]
    return wide.reset_index()


def verdict(table, baselines: Mapping[str, Any], policy_col: str = "encoder", paired=None) -> str:
    """Plain-language comparison of every trained group with LQR (per test μ) and of the hypernetwork
    encoders with the ``concat`` (no-hypernetwork) policy, from the numbers in ``table``; with ``paired`` (the
    :func:`paired_lqr_gaps` frame) also how many μ are worse / level / better beyond its standard errors."""
    mu_cols = [c for c in table.columns if c.startswith("test_mu_")]
    done = table[table["status"] == "complete"] if "status" in table else table
    if done.empty or "lqr" not in baselines:
        return "No completed runs (or no LQR baseline) to compare yet."
    lqr = dict(zip([f"test_mu_{m:+.4f}" for m in baselines["lqr"]["test_mu"]], baselines["lqr"]["per_mu_mean"]))
    unc = float(np.mean(baselines["uncontrolled"]["per_mu_mean"])) if "uncontrolled" in baselines else None
    lines = []
    means = {}
    for name, g in done.groupby(policy_col, sort=False):
        per_mu = g[mu_cols].mean()
        means[name] = float(per_mu.mean())
        wins = sum(per_mu[c] >= lqr[c] for c in mu_cols)
        gap = float((per_mu - np.array([lqr[c] for c in mu_cols])).mean())
        # 4 decimals: what is left between the policies and LQR is 0.001-0.005
        lines.append(f"- {name}: mean test return {means[name]:.4f} vs LQR {np.mean(list(lqr.values())):.4f}"
                     f"{'' if unc is None else f' (uncontrolled {unc:.3f})'}; at least as good as LQR at {wins}/{len(mu_cols)}"
                     f" test μ (mean gap {gap:+.4f}){_paired_counts(paired, name)}.")
    beat = [n for n in means if n != "concat" and means[n] >= np.mean(list(lqr.values()))]
    lines.append(f"- Encoders that match or beat LQR on the mean test return: {', '.join(beat) if beat else 'none'}.")
    if "concat" in means:
        better = [n for n in means if n != "concat" and means[n] > means["concat"]]
        lines.append(f"- Hypernetwork encoders better than `concat` (no hypernetwork, {means['concat']:.4f}): "
                     f"{', '.join(better) if better else 'none'}.")
    return "\n".join(lines)


def paired_counts(paired):
    """The :func:`paired_lqr_gaps` frame summarised per policy (in order of appearance): at how many test μ it is
    worse / level / better than LQR beyond the frame's ``z`` standard errors (``n/a``: a single test episode,
    no standard error), and its mean gap over μ."""
    import pandas as pd

    classes = ("worse", "level", "better", "n/a")  # n/a: one test episode, no standard error
    if paired.empty:  # no completed run
        return pd.DataFrame(columns=["policy", *classes, "mean_gap"])
    rows = [{"policy": name, **{k: int((g["vs_lqr"] == k).sum()) for k in classes}, "mean_gap": float(g["gap"].mean())}
            for name, g in paired.groupby("policy", sort=False)]
    return pd.DataFrame(rows, columns=["policy", *classes, "mean_gap"])


def _paired_counts(paired, name) -> str:
    if paired is None or paired.empty or name not in set(paired["policy"]):
        return ""
    c = paired_counts(paired[paired["policy"] == name]).iloc[0]
    if c.worse + c.level + c.better == 0:  # every μ "n/a"
        return "; no standard error on one test episode"
    E = int(paired.loc[paired["policy"] == name, "episodes"].max())
    return (f"; on the same {E} episodes per μ, worse than LQR beyond {paired.attrs.get('z', 2.0):g} SE at {c.worse}, "
            f"level at {c.level}, better at {c.better}")


def config_delta(cfg: TrainConfig, profile: str = "auto") -> Dict[str, Any]:
    """The fields in which ``cfg`` differs from what ``make_config(profile)`` gives for the same encoder, critic,
    GS, case and seed — the ``--set`` overrides a run was trained with. ``agent_kwargs`` / ``env_kwargs``
    entries appear as ``"agent_kwargs.key"``; ``device`` and :data:`hfrl.experiments.runs.HASH_EXCLUDE` are left out (the
    same run on another device, or executed otherwise)."""
    ref = make_config(profile, encoder=cfg.encoder, critic=cfg.critic, gs=cfg.gs, case=cfg.case, seed=cfg.seed).to_dict()
    out: Dict[str, Any] = {}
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
    """Finished runs grouped by variant and compared with LQR on the same episodes: the runs' final test, or
    with ``wide_episodes`` = E the wide test on E states per μ (:func:`wide_test`, computed where not cached).

    A variant is a policy (:func:`policy_label`), critic, case and GS with one :func:`config_delta` from
    ``profile``; its runs differ only in the seed. Per variant: the seeds, each seed's mean return on those
    episodes (``test_mean_per_seed``) and their mean, LQR's mean, the episodes per μ, and :func:`paired_lqr_gaps`
    pooled over the seeds (at how many test μ it is worse / level / better than LQR beyond ``z`` SE — ``n/a``
    with one episode — and the mean gap). ``run_dirs`` defaults to every finished run in the run store.
    With ``ensemble`` (needs ``wide_episodes``) also the same counts and mean gap for the mean-action ensemble of
    each variant's seeds (:func:`ensemble_wide_test`; empty for a single seed): what its seeds share, without
    their scatter. ValueError for a folder that is not a finished run (no config.json or test.json)."""
    import pandas as pd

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


def mean_ci(values, confidence: float = 0.95):
    """Mean and half-width of a Student-t confidence interval over seeds (0 for a single value)."""
    v = np.asarray(values, dtype=float)
    if v.size < 2:
        return float(v.mean()) if v.size else float("nan"), 0.0
    from math import sqrt

    # t quantiles for small samples (two-sided 95 %), avoiding a scipy dependency
    t95 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}
    if confidence != 0.95:
        raise ValueError("confidence: only 0.95 is supported")
    if v.size in t95:
        t = t95[v.size]
    else:  # Cornish–Fisher expansion of the t quantile (2.2254 vs 2.2281 at df = 10, closer beyond)
        z, df = 1.959964, v.size - 1
        t = z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
    return float(v.mean()), float(t * v.std(ddof=1) / sqrt(v.size))


__all__ = ["EXECUTORS", "notebook_list", "expand_grid", "run_sweep", "wide_episodes", "ensemble_wide_test", "results_table",
           "run_summary", "load_metrics", "load_test",
           "baseline_results", "mean_ci", "summary_table", "paired_lqr_gaps", "paired_counts", "verdict", "rollout", "phase_breakdown",
           "phase_table", "handover_breakdown", "handover_table", "action_value_check", "action_value_table"]
