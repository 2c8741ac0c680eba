"""One training run in the run store: train or resume it, evaluate it periodically, write its results.

:func:`train` drives a :class:`hfrl.training.trainer.Trainer` (paper Algorithm 1) through its budget: every
``eval_every`` env steps a periodic evaluation (:func:`hfrl.experiments.evaluation.periodic_eval`), a
``metrics.csv`` row and a checkpoint (:mod:`hfrl.experiments.runs`); after the budget the final test (§2.5,
:func:`hfrl.experiments.evaluation.final_test`) → ``test.json`` and the heatmap rollouts. A config with
``finetune_iters`` > 0 is the completed run without fine-tuning followed by
:class:`hfrl.training.finetune.FinetuneStage` (its ``finetune.csv`` rows and checkpoints are written here).
"""

from __future__ import annotations

import csv
import io
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Union

import torch
from tqdm.auto import tqdm

from hfrl.experiments import evaluation, runs
from hfrl.physics.devices import resolve_device
from hfrl.physics.env import KSControlEnv
from hfrl.training.config import TrainConfig
from hfrl.training import finetune
from hfrl.training.trainer import Trainer

__all__ = ["RunResult", "train", "progress_line", "load_trained", "in_store", "check_device_here", "write_results",
           "periodic_eval", "final_test", "rollouts", "read_finetune_rows"]


def periodic_eval(tr: Trainer) -> Dict[str, Any]:
    """A periodic evaluation of ``tr``'s deterministic policy and its ``metrics.csv`` row (:meth:`Trainer.eval_row`)."""
    tr.sync()
    cfg = tr.cfg
    res = evaluation.periodic_eval(tr.policy_for(), cfg.case, n_episodes=cfg.eval_episodes, device=tr.device,
                                   episode_steps=cfg.episode_steps, env_kwargs=tr.env_kwargs, mu_grid=cfg.mu_grid)
    return tr.eval_row(res)


def final_test(tr: Trainer) -> Dict[str, Any]:
    """The final test (§2.5) of ``tr``'s deterministic policy."""
    tr.sync()
    cfg = tr.cfg
    return evaluation.final_test(tr.policy_for(), cfg.case, episodes_per_mu=cfg.test_episodes, device=tr.device,
                                 episode_steps=cfg.episode_steps, env_kwargs=tr.env_kwargs)


def rollouts(tr: Trainer) -> Dict[str, Dict[str, Any]]:
    """The heatmap rollouts (§2.4, T_heat) of ``tr``'s policy at each ``rollout_mu``."""
    tr.sync()
    cfg, out = tr.cfg, {}
    for m in cfg.rollout_mu:
        out[f"mu_{m:+.4f}"] = evaluation.record_rollout(
            tr.policy_for(), cfg.case, mu=m, T_heat=cfg.rollout_steps, control_from=cfg.rollout_control_from,
            device=tr.device, reward_steps=cfg.episode_steps, env_kwargs=tr.env_kwargs)
    return out


@dataclass
class RunResult:
    """What :func:`train` returns."""

    run_dir: Path
    config: TrainConfig
    metrics: List[Dict[str, Any]]
    test: Optional[Dict[str, Any]]
    completed: bool
    cached: bool = False
    trainer: Optional["Trainer"] = field(default=None, repr=False)

    @property
    def final_eval(self) -> Optional[float]:
        return self.metrics[-1]["eval_mean"] if self.metrics else None


def check_device_here(device: str) -> None:
    """ValueError naming ``device`` unless this machine has it (a config may name a GPU that only the cluster
    node it is sent to has; a run started here must find it before its folder is made)."""
    d = resolve_device(device)
    if d.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if d.index is not None and d.index >= n:
            raise ValueError(f"device={device!r} is not on this machine: it has {n} CUDA device(s); allowed: "
                             + ("'cpu'" if n == 0 else f"'cpu', 'cuda', 'cuda:0' … 'cuda:{n - 1}', 'auto'"))
        if n == 0:
            raise ValueError(f"device={device!r} is not on this machine (no CUDA device); allowed: 'cpu', 'auto'")


def _progress_bar(cfg: TrainConfig, progress, initial: int):
    if progress is not True:
        return None
    return tqdm(total=cfg.vector_steps * cfg.num_envs, initial=initial, unit="env-step", unit_scale=True,
                dynamic_ncols=True, desc=f"{cfg.encoder}/{cfg.critic} gs{cfg.gs} s{cfg.seed} c{cfg.case}")


def progress_line(cfg: TrainConfig, env_steps: int, eval_mean: Optional[float], wall_s: float,
                  label: str = "") -> str:
    """One line of a run's progress for a terminal or a log: its label, env steps done, the latest periodic
    evaluation, elapsed time and the time left at the rate so far."""
    total = cfg.vector_steps * cfg.num_envs
    eta = wall_s / env_steps * (total - env_steps) if env_steps else float("nan")
    ev = "n/a" if eval_mean is None else f"{eval_mean:.3f}"
    name = f"{cfg.encoder}/{cfg.algorithm} gs{cfg.gs} s{cfg.seed} c{cfg.case}"
    return (f"{label + ' ' if label else ''}{name}: {env_steps:,}/{total:,} env steps, eval {ev}, "
            f"{wall_s / 60:.1f} min, ETA {eta / 60:.1f} min")


def train(cfg: TrainConfig, run_dir=None, progress: Union[bool, str] = True, stop_after_evals: Optional[int] = None,
          force: bool = False, callback: Optional[Callable[["Trainer", Dict[str, Any]], None]] = None,
          env_hook: Optional[Callable[[KSControlEnv], None]] = None) -> RunResult:
    """Train ``cfg`` (Algorithm 1) with results in ``run_dir`` (default :func:`hfrl.experiments.runs.run_dir_for`).

    * A completed run (``test.json`` present, same config) is returned from disk (``cached=True``) unless
      ``force=True``, which deletes the folder's results and retrains.
    * A folder with a checkpoint resumes from it (the metrics rows after the checkpoint are dropped).
    * ``stop_after_evals=k`` returns after k periodic evaluations in this call (``completed=False``) — the
      checkpoint lets a later call resume. ``callback(trainer, row)`` runs after every evaluation's checkpoint
      (tests raise from it to simulate a kill). ``env_hook(env)`` may modify the training env (tests).
    * ``cfg.finetune_iters`` > 0: the run of the same config without fine-tuning (trained here if not stored),
      then the fine-tuning stage (``stop_after_evals`` then counts its ``finetune.csv`` rows).
    * ``progress``: True a tqdm bar; False nothing; a string: a :func:`progress_line` on stderr at every periodic
      evaluation, led by that string (for runs side by side, whose bars would interleave, and for logs).
    """
    cfg = cfg.validate()
    check_device_here(cfg.device)
    if cfg.finetune_iters:  # the run of the same config without fine-tuning, then the fine-tuning stage
        if callback is not None or env_hook is not None:
            raise ValueError("callback and env_hook apply to RL training; pass them for finetune_iters=0")
        return in_store(cfg, run_dir, force, lambda store: _finetune_locked(store, cfg, progress, stop_after_evals))
    return in_store(cfg, run_dir, force,
                    lambda store: _train_locked(store, cfg, progress, stop_after_evals, callback, env_hook))


def _train_locked(store: runs.RunStore, cfg: TrainConfig, progress: bool, stop_after_evals: Optional[int],
                  callback, env_hook) -> RunResult:
    """The body of :func:`train` once :func:`in_store` has locked ``store`` for this process."""
    store.init(cfg)
    tr = Trainer(cfg, env_hook=env_hook)
    ck = store.load_checkpoint(map_location=tr.device)
    if ck is not None and ck.get("buffer") is None:
        # (retraining would overwrite its metrics.csv; resuming is impossible without the buffer)
        raise runs.RunFolderError(f"{store.path} holds a final checkpoint (no replay buffer) but no test.json: "
                                  f"training finished but writing its results was interrupted; pass force=True "
                                  f"(--force) to retrain")
    if ck is not None:
        tr.load_state_dict(ck)
        tr.metrics = store.read_metrics()[: tr.n_evals]
    bar = _progress_bar(cfg, progress, tr.env_steps)
    evals_here, t0, wall0 = 0, time.perf_counter(), tr.wall_s
    last_eval = f"{tr.metrics[-1]['eval_mean']:.3f}" if tr.metrics else "n/a"  # a resumed run shows its last eval
    try:
        while tr.step < cfg.vector_steps:
            tr.env_step()
            tr.wall_s = wall0 + time.perf_counter() - t0
            if bar is not None:
                bar.update(cfg.num_envs)
                if tr.step % 25 == 0 or tr.step == cfg.vector_steps:
                    bar.set_postfix_str(f"env/s={tr.env_steps / max(tr.wall_s, 1e-9):.0f} "
                                        f"grad/s={tr.grad_steps / max(tr.wall_s, 1e-9):.1f} eval={last_eval}",
                                        refresh=False)
            if tr.step % cfg.eval_every_steps == 0 or tr.step == cfg.vector_steps:
                row = periodic_eval(tr)
                last_eval = f"{row['eval_mean']:.3f}"
                if isinstance(progress, str):
                    print(progress_line(cfg, tr.env_steps, row["eval_mean"], tr.wall_s, progress), file=sys.stderr,
                          flush=True)
                store.write_metrics(tr.metrics)
                store.save_checkpoint(tr.state_dict())
                store.refresh_lock()
                evals_here += 1
                if callback is not None:
                    callback(tr, row)
                if stop_after_evals is not None and evals_here >= stop_after_evals and tr.step < cfg.vector_steps:
                    return RunResult(store.path, cfg, list(tr.metrics), None, completed=False, trainer=tr)
    finally:
        if bar is not None:
            bar.close()
    test = write_results(tr, store, train_wall_s=tr.wall_s)
    store.save_checkpoint(tr.state_dict(with_buffer=False))  # the run is complete: drop the buffer (disk space)
    return RunResult(store.path, cfg, list(tr.metrics), test, completed=True, trainer=tr)


def in_store(cfg: TrainConfig, run_dir, force: bool, body: Callable[[runs.RunStore], RunResult]) -> RunResult:
    """``body(store)`` on the run's store (``run_dir``, default :func:`hfrl.experiments.runs.run_dir_for`), or the stored
    :class:`RunResult` (``cached=True``) if the run is already complete for ``cfg`` (never with ``force``).

    ``body`` runs with the folder locked for this process (:meth:`hfrl.experiments.runs.RunStore.lock`;
    :class:`hfrl.experiments.runs.RunLockedError` if another process is training it) and, with ``force``, cleared first;
    the lock is released when it returns or raises, and a folder this call created is removed again if ``body``
    raised before writing anything but config.json."""
    store = runs.RunStore(run_dir if run_dir is not None else runs.run_dir_for(cfg))

    def stored():
        return RunResult(store.path, cfg, store.read_metrics(), store.read_test(), completed=True, cached=True)

    if not force and store.is_complete_for(cfg):
        return stored()
    created, failed = not store.path.exists(), False
    store.lock()
    try:
        if force:
            store.clear()
        elif store.is_complete_for(cfg):  # finished by another process between the check and the lock
            return stored()
        return body(store)
    except BaseException:
        failed = True
        raise
    finally:
        store.unlock()
        if failed and created:  # failed before its first checkpoint (e.g. building the envs): leave no folder
            store.discard_unstarted()


def write_results(tr: Trainer, store: runs.RunStore, **extra) -> Dict[str, Any]:
    """The final test of ``tr``'s policy (if ``tr.cfg.final_test``) with the ``extra`` entries, and its heatmap
    rollouts, written to ``store``; ``test.json`` last, as it marks the run complete. Returns the test dict."""
    test = final_test(tr) if tr.cfg.final_test else {"final_test": False}
    test.update(extra)
    for name, arrays in (rollouts(tr).items() if tr.cfg.final_test else ()):
        store.write_rollout(name, arrays)
    store.write_test(test)
    return test


def load_trained(run_dir, device: Optional[str] = None) -> Trainer:
    """A Trainer holding a run's final (or latest) agent and obs normaliser, for re-evaluation (no replay
    buffer is allocated: it cannot continue training), on ``device`` (default: the run's).

    The run's config.json must be the config its checkpoint was trained with
    (:meth:`hfrl.experiments.runs.RunStore.read_intact_config`): a config edited after training, or a folder
    written under another results version, → :class:`hfrl.experiments.runs.RunFolderError`; a missing folder,
    config.json or checkpoint → FileNotFoundError."""
    store = runs.RunStore(run_dir)
    if not store.path.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    if not store.config_path.is_file():
        raise FileNotFoundError(f"{run_dir} has no config.json (not a run folder)")
    ck = store.load_checkpoint(map_location="cpu")  # the agent's tensors move to the device in load_state_dict
    if ck is None:
        raise FileNotFoundError(f"{run_dir} has no checkpoint.pt")
    if not isinstance(ck, dict) or not isinstance(ck.get("config"), dict):
        raise runs.RunFolderError(f"{store.checkpoint_path} is no hfrl checkpoint (no config in it)")
    cfg = store.read_intact_config(ck["config"])
    if device is not None:
        check_device_here(device)
        cfg = cfg.replace(device=device)
    tr = Trainer(cfg, replay=False)
    ck["config"] = cfg.to_dict()  # the checkpoint's config, on the device asked for
    tr.load_state_dict(ck, weights_only=True)
    return tr


def _finetune_locked(store: runs.RunStore, cfg: TrainConfig, progress: bool, stop_after_rows: Optional[int]):
    """The fine-tuning body of :func:`train` once :func:`in_store` has locked ``store`` for this process."""

    base = train(finetune.base_config(cfg), progress=progress)
    store.init(cfg)
    tr = load_trained(base.run_dir)
    tr.cfg = cfg  # the fine-tuned run's config: checkpoints and the final test carry it
    stage = finetune.FinetuneStage(tr, cfg)
    ck = store.load_checkpoint(map_location=tr.device)
    rows: List[Dict[str, float]] = []
    if ck is not None:
        tr.load_state_dict(ck, weights_only=True)
        stage.load_state_dict(ck["finetune"])
        rows = [r for r in read_finetune_rows(store.path) if r["iteration"] <= stage.iteration]  # rows after it: redone
    tr.agent.train()  # as in training: one spectral-norm power iteration per generating forward
    if not rows:
        with torch.no_grad():  # the start row: iteration 0's batch before any step (no steps: grad_norm 0)
            start = -float(stage.loss())
        rows = [{"iteration": 0, "wall_s": 0.0, "objective": start, "grad_norm": 0.0, "val_return": stage.validate()}]
    bar = None
    if progress is True:
        bar = tqdm(total=cfg.finetune_iters, initial=stage.iteration, unit="it", dynamic_ncols=True,
                   desc=f"fine-tune {cfg.encoder} s{cfg.seed} c{cfg.case}")
    acc, written, t0, wall0 = [], 0, time.perf_counter(), stage.wall_s
    try:
        while stage.iteration < cfg.finetune_iters:
            acc.append(stage.step())
            stage.wall_s = wall0 + time.perf_counter() - t0
            if bar is not None:
                bar.update(1)
            if stage.iteration % finetune.EVAL_EVERY == 0 or stage.iteration == cfg.finetune_iters:
                rows.append({"iteration": stage.iteration, "wall_s": stage.wall_s,
                             "objective": sum(a["objective"] for a in acc) / len(acc),
                             "grad_norm": sum(a["grad_norm"] for a in acc) / len(acc), "val_return": stage.validate()})
                acc = []
                if bar is not None:
                    bar.set_postfix_str(f"val={rows[-1]['val_return']:.4f}", refresh=False)
                _write_rows(store, rows)
                store.save_checkpoint({**tr.state_dict(with_buffer=False), "finetune": stage.state_dict()})
                store.refresh_lock()
                written += 1
                if stop_after_rows is not None and written >= stop_after_rows and stage.iteration < cfg.finetune_iters:
                    return RunResult(store.path, cfg, list(base.metrics), None, completed=False, trainer=tr)
    finally:
        if bar is not None:
            bar.close()
    store.write_metrics(base.metrics)
    test = write_results(tr, store, train_wall_s=(base.test or {}).get("train_wall_s", 0.0) + stage.wall_s,
                         finetune_wall_s=stage.wall_s)
    return RunResult(store.path, cfg, list(base.metrics), test, completed=True, trainer=tr)


def _write_rows(store: runs.RunStore, rows: List[Dict[str, float]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=finetune.FIELDS)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{r[k]:.8g}" if isinstance(r[k], float) else r[k]) for k in finetune.FIELDS})
    runs.atomic_write(store.path / "finetune.csv", buf.getvalue())


def read_finetune_rows(run_dir) -> List[Dict[str, float]]:
    """``finetune.csv`` of a fine-tuned run folder as dicts of numbers ([] if there is none)."""
    path = runs.RunStore(run_dir).path / "finetune.csv"
    if not path.is_file():
        return []
    with path.open() as f:
        return [{k: (int(v) if k == "iteration" else float(v)) for k, v in r.items()} for r in csv.DictReader(f)]
