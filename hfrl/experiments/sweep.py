"""Cached multi-run sweeps (paper §3: the GS ablation of Table 2, the 5-seed encoder comparison of Table 3,
the three cases of §3.3) — locally or on SLURM through submitit.

    configs = expand_grid("cpu", {"encoder": ["mlp", "fourier", "kan"], "gs": [2], "seed": [0]}, case=1)
    table = run_sweep(configs, executor="local")          # trains what is not complete yet, then tabulates
    table = run_sweep(configs, executor="slurm", slurm=dict(partition="gpu", gpus_per_node=1, timeout_min=240))

* Every config maps to one run folder (:func:`hfrl.experiments.runs.run_dir_for`, a hash of the full config); a run
  whose ``test.json`` exists with an identical config is reused, a run with a checkpoint resumes from it. So
  re-running a notebook is free, and a preempted/timed-out SLURM job that is requeued continues where it was.
* Executors: ``"local"`` (in this process, sequential), ``"process"`` (a process pool of ``workers``),
  ``"submitit-local"`` (submitit's LocalExecutor: the SLURM code path without SLURM — what CI tests) and
  ``"slurm"`` (submitit's AutoExecutor with ``slurm`` parameters: partition, gpus_per_node, timeout_min,
  array_parallelism, cpus_per_task, mem_gb, …).
* A failing run is reported with its folder and the path of its log/traceback; the other runs' results are
  kept and tabulated (``status`` column).
* Results: :func:`results_table` / :func:`run_summary` (one row per run), :func:`load_metrics`, :func:`load_test`.
* :func:`baseline_results` evaluates (and caches, :func:`cached_json` keyed by :func:`protocol_key`) the
  uncontrolled / random / LQR baselines on the same test protocol, so every results table can carry them.
* :func:`load_completed` / :func:`run_policy_for` — a completed run's final policy (or a baseline's) for the
  analyses of :mod:`hfrl.analysis`.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import itertools
import json
import multiprocessing as mp
import traceback
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Union

import pandas as pd
import submitit
from tqdm.auto import tqdm

from hfrl.experiments import runs
from hfrl.experiments.evaluation import final_test
from hfrl.experiments.profiles import make_config
from hfrl.experiments.runner import load_trained, train
from hfrl.physics.baselines import BASELINES
from hfrl.training.config import TrainConfig
from hfrl.training.finetune import base_config

__all__ = ["EXECUTORS", "expand_grid", "run_sweep", "results_table", "run_summary", "policy_label", "load_metrics",
           "load_test", "baseline_results", "protocol_key", "cached_json", "load_completed", "run_policy_for"]

EXECUTORS = ("local", "process", "submitit-local", "slurm")
_SLURM_KEYS = {"partition", "gpus_per_node", "timeout_min", "array_parallelism", "cpus_per_task", "mem_gb",
               "nodes", "account", "qos", "constraint", "additional_parameters", "setup"}


def expand_grid(profile: str = "auto", grid: Optional[Mapping[str, Sequence[Any]]] = None,
                **fixed) -> List[TrainConfig]:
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
def _run_one(cfg_dict: Dict[str, Any], force: bool = False, progress: Union[bool, str] = False) -> Dict[str, Any]:
    """Train one config (resuming / reusing its folder; ``progress`` as :func:`hfrl.experiments.runner.train`'s).
    Never raises: failures come back as a record."""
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


class CheckpointableRun:
    """submitit job: on preemption/timeout submitit calls :meth:`checkpoint`, which requeues the same call —
    the run folder's checkpoint makes the requeued job resume instead of restart."""

    def __call__(self, cfg_dict, force=False):
        return _run_one(cfg_dict, force=force)

    def checkpoint(self, cfg_dict, force=False):
        # this job is about to be killed, and the requeued one may start on another node: release its run
        # locks (the fine-tune's and its base run's) so that the requeued job can take them at once
        cfg = TrainConfig.from_dict(cfg_dict)
        for c in ([cfg, base_config(cfg)] if cfg.finetune_iters else [cfg]):
            runs.RunStore(runs.run_dir_for(c)).unlock()
        return submitit.helpers.DelayedSubmission(self, cfg_dict, False)


def _submitit_executor(kind: str, slurm: Mapping[str, Any], n_jobs: int):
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


def execution_dicts(todo: Sequence[TrainConfig], executor: str, workers: int) -> List[Dict[str, Any]]:
    """The configs as the jobs get them: with two or more local processes side by side each training keeps to
    one core (``overlap_updates`` off; it changes how a run executes, not its results or its folder)."""
    side_by_side = executor == "process" and workers > 1 and len(todo) > 1
    return [{**c.to_dict(), "overlap_updates": False} if side_by_side else c.to_dict() for c in todo]


def _run_progress(progress: bool, k: int, n: int, lines: bool = False) -> Union[bool, str]:
    """What run k of n shows: nothing, a tqdm bar (one run in this process), or progress lines led by "run k/n"
    (several runs, or runs side by side in other processes, whose bars would interleave)."""
    if not progress:
        return False
    return f"[run {k + 1}/{n}]" if lines or n > 1 else True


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
    dicts = execution_dicts(todo, executor, workers)
    if executor == "local" or (executor == "process" and workers == 1):
        for k, d in enumerate(dicts):
            r = _run_one(d, force=force, progress=_run_progress(progress, k, len(dicts)))
            records[r["run_dir"]] = r
            _tick(bar, r)
    elif executor == "process":
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            jobs = [pool.submit(_run_one, d, force, _run_progress(progress, k, len(dicts), lines=True))
                    for k, d in enumerate(dicts)]
            for fut in cf.as_completed(jobs):
                r = fut.result()
                records[r["run_dir"]] = r
                _tick(bar, r)
    elif dicts:
        ex = _submitit_executor(executor, dict(slurm or {}), len(dicts))
        jobs = ex.map_array(CheckpointableRun(), dicts, [force] * len(dicts))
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
    return tqdm(total=total, initial=initial, desc="runs", unit="run")


def _tick(bar, record):
    if bar is not None:
        bar.update(1)
        bar.set_postfix_str(f"last: {Path(record['run_dir']).name} {record['status']}", refresh=False)


# ---------------------------------------------------------------------------------------------- tables
def policy_label(cfg: TrainConfig) -> str:
    """Table/legend name of a run's policy: the encoder ("mlp", …, "concat"), or for the ``plain_part``
    ablation which part is concat's plain MLP ("mlp actor + plain critics", "plain actor + mlp critics"); a run
    fine-tuned through the solver (``finetune_iters`` > 0, :mod:`hfrl.training.finetune`) gets " + fine-tune"."""
    part = cfg.agent_kwargs.get("plain_part", "none")
    name = {"critics": f"{cfg.encoder} actor + plain critics", "actor": f"plain actor + {cfg.encoder} critics"}.get(
        part, cfg.encoder)
    return f"{name} + fine-tune" if cfg.finetune_iters else name


def run_summary(cfg: TrainConfig) -> Dict[str, Any]:
    """One tidy row for a run: config columns, status, final train/eval returns, test statistics."""
    store = runs.RunStore(runs.run_dir_for(cfg))
    row: Dict[str, Any] = {"policy": policy_label(cfg), "encoder": cfg.encoder, "algorithm": cfg.algorithm,
                           "critic": cfg.critic, "gs": cfg.gs,
                           "seed": cfg.seed, "case": cfg.case, "run_dir": str(store.path)}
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
    return pd.DataFrame(runs.RunStore(runs.run_dir_for(cfg)).read_metrics())


def load_test(cfg: TrainConfig) -> Optional[Dict[str, Any]]:
    """The run's ``test.json`` (its final test), or None while the run is not complete."""
    return runs.RunStore(runs.run_dir_for(cfg)).read_test()


# ---------------------------------------------------------------------------------------------- baselines
def protocol_key(cfg: TrainConfig) -> str:
    """Hash of everything a baseline's evaluation depends on (case, episodes, episode length, env settings)."""
    proto = {"case": cfg.case, "episodes": cfg.test_episodes, "T": cfg.episode_steps, "env": cfg.env_settings}
    return hashlib.sha1(json.dumps(proto, sort_keys=True).encode()).hexdigest()[:10]


def cached_json(path: Path, compute, force: bool = False) -> Dict[str, Any]:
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
    key = protocol_key(cfg)
    out = {}
    for name in names:
        if name not in BASELINES:
            raise ValueError(f"unknown baseline {name!r}; allowed: {sorted(BASELINES)}")
        out[name] = cached_json(
            runs.runs_root() / "baselines" / f"{name}_case{cfg.case}_{key}.json",
            lambda: final_test(BASELINES[name]().policy_for, cfg.case, episodes_per_mu=cfg.test_episodes,
                               episode_steps=cfg.episode_steps, env_kwargs=cfg.env_settings, device="cpu"), force)
    return out


# ---------------------------------------------------------------------------------------------- completed runs
def load_completed(cfg: TrainConfig, run_dir=None):
    """The Trainer of a completed run's final state, on CPU (FileNotFoundError if the run is not complete), from
    ``run_dir`` (default: the store's folder of ``cfg``)."""
    store = runs.RunStore(runs.run_dir_for(cfg) if run_dir is None else run_dir)
    if not store.is_complete():
        raise FileNotFoundError(f"run {store.path} is not complete; train it first (run_sweep)")
    return load_trained(store.path, device="cpu")


def run_policy_for(cfg: TrainConfig, policy: str, run_dir=None):
    """``policy_for`` of a completed run's final policy (``"trained"``, from ``run_dir`` if given) or of a
    baseline, on CPU."""
    if policy == "trained":
        return load_completed(cfg, run_dir).policy_for()
    if policy not in BASELINES:
        raise ValueError(f"policy must be 'trained' or one of {sorted(BASELINES)}, got {policy!r}")
    return BASELINES[policy]().policy_for

