"""Run store: one folder per resolved training config, atomic files, safe checkpoints.

Layout of ``<runs root>/<encoder>-<critic>_gs<GS>_s<seed>_c<case>_<hash>/``:

* ``config.json`` — ``{"config": TrainConfig.to_dict(), "hash", "results_version", "hfrl_version", "git_commit",
  "torch_version", "device_name", "created"}``. The hash covers the config only, so the same config maps to the
  same folder (the device by its kind: ``cpu:0`` is ``cpu``, ``cuda:1`` is ``cuda``; see :func:`hash_fields`).
  :meth:`RunStore.read_intact_config` refuses a folder whose config.json was edited after training.
* ``metrics.csv`` — one row per periodic evaluation (:data:`METRIC_FIELDS`).
* ``checkpoint.pt`` — everything for an exact resume (see :mod:`hfrl.training.trainer`), written after every eval.
* ``test.json`` — the final test (:func:`hfrl.experiments.evaluation.final_test`); its presence marks a completed run.
* ``rollouts/`` — heatmap rollouts (``mu_<μ>.npz``).
* ``.lock`` — only while a process trains the run: its host and pid (:meth:`RunStore.lock`). A second process
  asked to train the same config (another notebook, sweep worker or shell) is refused with
  :class:`RunLockedError` instead of writing the same files at the same time.

The root (:func:`hfrl.experiments.paths.runs_root`) is ``<repo root>/runs`` unless the environment variable ``HFRL_RUNS_DIR`` is set. Every file is
written to a temporary file in the same folder and moved into place with :func:`os.replace`, so a killed
process never leaves a half-written file. Checkpoints hold only tensors, dicts/lists/tuples of them and
primitive values; they are loaded with ``torch.load(..., weights_only=True)`` and a file that needs
arbitrary unpickling is refused with a ValueError.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from hfrl import __version__
from hfrl.experiments.files import RunFolderError, atomic_write, load_checkpoint, save_checkpoint
from hfrl.experiments.paths import RUNS_ENV_VAR, repo_root, runs_root
from hfrl.physics.devices import resolve_device
from hfrl.training.config import TrainConfig

__all__ = ["RUNS_ENV_VAR", "METRIC_FIELDS", "runs_root", "hash_fields", "config_hash", "run_name", "run_dir_for",
           "atomic_write", "save_checkpoint", "load_checkpoint", "RunStore", "RunLockedError", "RunFolderError",
           "LOCK_STALE_S"]

#: A run folder's ``.lock`` written on another host counts as stale (its job ended without removing it, e.g. a
#: SLURM job killed at its time limit and requeued elsewhere) once it is this many seconds old: the trainer
#: refreshes its lock at every periodic evaluation, minutes apart in every profile.
LOCK_STALE_S = 3600.0

METRIC_FIELDS = ("n_eval", "env_steps", "vector_steps", "grad_steps", "wall_s", "train_return", "train_episodes",
                 "eval_mean", "eval_min", "eval_max", "eval_std", "eval_terminated", "critic_loss", "actor_loss",
                 "q_mean", "reward_scale", "actor_lr", "critic_lr")


#: Fields added to TrainConfig after runs were first stored: they enter the hash only when they differ from
#: their default, so a run made before the field existed (≡ the default) keeps its folder and cache.
HASH_IF_NON_DEFAULT = ("autocast", "tf32", "compile_env", "reward_gain", "sampling", "compile_agent", "compile_backend",
                       "kappa", "symmetry", "mu_flip", "model_actor_steps", "finetune_iters", "finetune_horizon",
                       "finetune_lr", "finetune_batch", "finetune_late_batch")

#: Fields that TrainConfig no longer has but that every stored run was hashed with, at these (their only) values:
#: they enter the hash as before, so the runs stored before their removal keep their folders and caches.
HASH_REMOVED_FIELDS = {"lr_final_fraction": 0.0, "learning_starts": None, "max_grad_norm": 0.0,
                       "norm_freeze_steps": None}


#: Fields that never change a run's results (how it is executed, checked bit for bit by the tests): not hashed,
#: and TrainConfig compares them as equal (``field(compare=False)``), so a run resumes or is reused whatever they are.
HASH_EXCLUDE = ("overlap_updates", "algorithm")


#: Bumped when the same config would train differently (so cached runs are not silently reused): 2 = concat's
#: μ̃ input scaled to unit std and fused AdamW; 3 = the equivariant actor's four images in one batched pass
#: (hypernetwork GEMMs over 4× the rows round differently in the last bit).
RESULTS_VERSION = 3


def hashed_device(device: str) -> str:
    """The device as a run's identity sees it: its kind (``cpu:0`` → ``cpu``, ``cuda:1`` → ``cuda``), as every
    device of a kind computes the same results; ``"auto"`` as given (the paper profile's, hashed so since the
    first stored run). Every spelling a stored config can have hashes as before except ``cpu:N``/``cuda:N``."""
    return device if device == "auto" else resolve_device(device).type


def hash_fields(cfg: TrainConfig, results_version: int = RESULTS_VERSION) -> Dict[str, Any]:
    """What :func:`config_hash` hashes: ``cfg.to_dict()`` with the device by its kind (:func:`hashed_device`),
    :data:`HASH_REMOVED_FIELDS` added, :data:`HASH_IF_NON_DEFAULT` fields at their default and
    :data:`HASH_EXCLUDE` left out, and ``results_version`` (from version 2 on). Two configs with the same
    fields are the same run."""
    d = cfg.to_dict()
    d["device"] = hashed_device(cfg.device)
    d.update(HASH_REMOVED_FIELDS)
    if results_version >= 2:
        d["results_version"] = results_version
    defaults = TrainConfig()
    for name in HASH_IF_NON_DEFAULT:
        if d.get(name) == getattr(defaults, name):
            d.pop(name, None)
    for name in HASH_EXCLUDE:
        d.pop(name, None)
    return d


def config_hash(cfg: TrainConfig, length: int = 10, results_version: int = RESULTS_VERSION) -> str:
    """SHA-256 of the canonical JSON of :func:`hash_fields` (first ``length`` hex digits); ``results_version``
    gives the hash an earlier hfrl gave the same config (:meth:`RunStore.read_intact_config` names it)."""
    text = json.dumps(hash_fields(cfg, results_version), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def run_name(cfg: TrainConfig) -> str:
    return f"{cfg.encoder}-{cfg.critic}_gs{cfg.gs}_s{cfg.seed}_c{cfg.case}_{config_hash(cfg)}"


def run_dir_for(cfg: TrainConfig) -> Path:
    return runs_root() / run_name(cfg)


def _git_commit() -> Optional[str]:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo_root(), capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError, FileNotFoundError):
        return None


def _device_name(device: str) -> str:
    d = resolve_device(device)  # "auto" is no torch device name
    if d.type == "cuda" and torch.cuda.is_available():
        return torch.cuda.get_device_name(d)
    return f"{d.type} ({os.cpu_count()} logical cores, {torch.get_num_threads()} torch threads)"


def _fmt(v) -> str:
    if isinstance(v, float):
        return repr(v)
    return str(v)


class RunLockedError(RuntimeError):
    """The run folder is being trained by another process (its ``.lock`` names the host and pid)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _this_process() -> str:
    """What this process writes into a ``.lock``: ``"<host> <pid>"``."""
    return f"{socket.gethostname()} {os.getpid()}"


def _read_json(path: Path, remedy: str) -> Any:
    """The JSON in ``path``; a file that is not JSON → RunFolderError naming it and ``remedy``."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunFolderError(f"{path} is not valid JSON ({e}); {remedy}") from None


class RunStore:
    """Files of one run folder (see module docstring)."""

    def __init__(self, path):
        self.path = Path(path)

    config_path = property(lambda self: self.path / "config.json")
    metrics_path = property(lambda self: self.path / "metrics.csv")
    checkpoint_path = property(lambda self: self.path / "checkpoint.pt")
    test_path = property(lambda self: self.path / "test.json")
    rollouts_dir = property(lambda self: self.path / "rollouts")
    lock_path = property(lambda self: self.path / ".lock")

    # ---------------------------------------------------------------- lock
    def lock(self) -> None:
        """Mark the folder as trained by this process: ``.lock`` holding ``"<host> <pid>"``, created atomically
        (a hard link of a complete temporary file, so no reader sees it half-written). A lock held by any live
        process, this one included, raises :class:`RunLockedError`. A lock left by a process that is gone from
        this host (killed, crashed kernel) is taken over. One from another host (a cluster's shared file system,
        a requeued job) cannot be checked: it is taken over once it has not been refreshed
        (:meth:`refresh_lock`, every periodic evaluation) for :data:`LOCK_STALE_S` seconds."""
        self.path.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".lock.", suffix=".tmp", dir=self.path)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(_this_process() + "\n")
            for _ in range(3):
                try:
                    os.link(tmp, self.lock_path)
                    return
                except FileExistsError:
                    holder = self.lock_holder()
                    if holder is None:
                        continue  # released between the link attempt and the read: try again
                    host, _, pid = holder.partition(" ")
                    age = self._lock_age()
                    if (host == socket.gethostname() and pid.isdigit() and not _pid_alive(int(pid))) or (
                            host != socket.gethostname() and age > LOCK_STALE_S):
                        self._remove_stale_lock(holder)  # its process is gone
                        continue
                    raise RunLockedError(
                        f"run folder {self.path} is being trained by process {holder!r} (host pid; lock file "
                        f"{self.lock_path}, refreshed {age:.0f} s ago); wait for it to finish (the run is then "
                        f"reused), or delete the lock file if that process has ended") from None
            raise RunLockedError(f"could not take the lock {self.lock_path}: another process keeps creating it")
        finally:
            os.unlink(tmp)

    def _remove_stale_lock(self, stale: str) -> None:
        """Remove ``.lock`` if it still is the stale lock that was read (holder ``stale``). Two processes may find
        the same stale lock; a plain unlink by the slower one would delete the lock the faster one has just
        created. So the file is first renamed away (atomic: of several renames of one file, one succeeds),
        then checked: a lock of another holder, created since it was read, is put back."""
        fd, grave = tempfile.mkstemp(prefix=".lock.", suffix=".stale", dir=self.path)
        os.close(fd)
        try:
            try:
                os.replace(self.lock_path, grave)
            except FileNotFoundError:
                return  # another process removed it first
            if Path(grave).read_text().strip() != stale:  # a live lock, created after the stale one was read
                try:
                    os.link(grave, self.lock_path)
                except FileExistsError:
                    pass  # a third process has locked the folder meanwhile; the next link attempt sees it
        finally:
            os.unlink(grave)

    def lock_holder(self) -> Optional[str]:
        """``"<host> <pid>"`` of the process training this run, or None when the folder is not locked."""
        try:
            return self.lock_path.read_text().strip()
        except FileNotFoundError:
            return None

    def _lock_age(self) -> float:
        try:
            return time.time() - self.lock_path.stat().st_mtime
        except FileNotFoundError:
            return 0.0

    def refresh_lock(self) -> None:
        """Mark this process's lock as alive now (its mtime), so no other host takes it over as stale."""
        if self.lock_holder() == _this_process():
            os.utime(self.lock_path)

    def unlock(self) -> None:
        """Remove this process's lock (a lock held by another process is left alone)."""
        if self.lock_holder() == _this_process():
            self.lock_path.unlink(missing_ok=True)

    # ---------------------------------------------------------------- config
    def _read_meta(self) -> Optional[Dict[str, Any]]:
        """config.json as a dict, None if there is none; a file that is not hfrl's JSON → RunFolderError naming it."""
        if not self.config_path.is_file():
            return None
        meta = _read_json(self.config_path, "restore it or delete the run folder")
        if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
            raise RunFolderError(f"{self.config_path} holds no \"config\" object (not written by hfrl); restore it "
                                 f"or delete the run folder")
        return meta

    def _config_of(self, meta: Dict[str, Any]) -> TrainConfig:
        try:
            return TrainConfig.from_dict(meta["config"]).validate()
        except (TypeError, ValueError) as e:
            raise RunFolderError(f"{self.config_path} holds no valid TrainConfig: {e}") from None

    def read_config(self) -> Optional[TrainConfig]:
        meta = self._read_meta()
        return None if meta is None else self._config_of(meta)

    def read_intact_config(self, checkpoint_config: Dict[str, Any]) -> TrainConfig:
        """config.json's config, checked against the folder: it must equal ``checkpoint_config`` (the config
        stored in the run's checkpoint; only the device may be spelled differently) and hash to the stored hash
        and to the folder name's. :class:`RunFolderError` saying which fields were edited after training, or which
        results version of hfrl wrote the folder; FileNotFoundError without a folder or config.json."""
        if not self.path.is_dir():
            raise FileNotFoundError(f"run folder {self.path} does not exist")
        meta = self._read_meta()
        if meta is None:
            raise FileNotFoundError(f"{self.path} has no config.json (not a run folder)")
        cfg = self._config_of(meta)
        try:
            trained = hash_fields(TrainConfig.from_dict(checkpoint_config))
        except (TypeError, ValueError) as e:
            raise RunFolderError(f"{self.checkpoint_path} holds no valid TrainConfig: {e}") from None
        now = hash_fields(cfg)
        edited = [f"{k} (config.json {now.get(k, 'default')!r}, checkpoint {trained.get(k, 'default')!r})"
                  for k in sorted(set(now) | set(trained)) if now.get(k) != trained.get(k)]
        if edited:
            raise RunFolderError(f"{self.config_path} was edited after training: {'; '.join(edited)} differ from "
                                 f"the config in {self.checkpoint_path.name}; restore config.json, or train the "
                                 f"edited config with `python -m hfrl train`")
        stored, h = meta.get("hash"), config_hash(cfg)
        m = re.search(r"_([0-9a-f]{10})$", self.path.name)
        if stored == h and (m is None or m.group(1) == h):
            return cfg
        older = [v for v in range(1, RESULTS_VERSION) if config_hash(cfg, results_version=v) == stored]
        version = meta.get("results_version", older[0] if older else None)
        if version is not None and version != RESULTS_VERSION:
            raise RunFolderError(f"{self.path} was written by hfrl {meta.get('hfrl_version', '(version unknown)')} "
                                 f"under results version {version}; this hfrl is results version "
                                 f"{RESULTS_VERSION}, which trains the same config differently: retrain it "
                                 f"(`python -m hfrl train ... --force`) or evaluate it with the hfrl that wrote it")
        folder = f" and the folder name {m.group(1)}" if m is not None and m.group(1) != h else ""
        raise RunFolderError(f"{self.path}: its config hashes to {h}, but config.json records hash {stored!r}{folder}; "
                             f"the folder was not written for this config: retrain it with `python -m hfrl train`")

    def _mismatch(self, meta: Dict[str, Any], cfg: TrainConfig) -> Optional[str]:
        """Why the run described by ``meta`` (config.json) is not a run of ``cfg``; None if it is — same
        config (:func:`hash_fields`) and the same hash, i.e. written under this :data:`RESULTS_VERSION`."""
        old = self._config_of(meta)
        if hash_fields(old) != hash_fields(cfg):
            return f"belongs to a different config (hash {config_hash(old)} != {config_hash(cfg)})"
        if meta.get("hash") != config_hash(cfg):
            return (f"was written by an hfrl whose results differ for the same config (stored hash "
                    f"{meta.get('hash')}, now {config_hash(cfg)}; see hfrl.experiments.runs.RESULTS_VERSION)")
        return None

    def init(self, cfg: TrainConfig) -> None:
        """Create the folder and config.json; a folder holding another config (or one written under another
        RESULTS_VERSION) → ValueError."""
        meta = self._read_meta()
        why = None if meta is None else self._mismatch(meta, cfg)
        if why is not None:
            raise RunFolderError(f"run folder {self.path} {why}; use another run_dir or force=True")
        self.path.mkdir(parents=True, exist_ok=True)
        if meta is None:
            meta = {"config": cfg.to_dict(), "hash": config_hash(cfg), "results_version": RESULTS_VERSION,
                    "hfrl_version": _version(),
                    "git_commit": _git_commit(), "torch_version": torch.__version__,
                    "device_name": _device_name(cfg.device), "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
            atomic_write(self.config_path, json.dumps(meta, indent=2, sort_keys=True))

    def wide_test_path(self, episodes_per_mu: int, seed: int) -> Path:
        """Where :func:`hfrl.analysis.wide.wide_test` caches the run's test on ``episodes_per_mu`` states per μ."""
        return self.path / f"wide_test_E{int(episodes_per_mu)}_s{int(seed)}.json"

    def discard_unstarted(self) -> None:
        """Remove the folder if it holds nothing but config.json (and no lock): what a run that failed before
        its first checkpoint leaves behind."""
        if not self.path.is_dir() or self.lock_holder() is not None:
            return
        if {p.name for p in self.path.iterdir()} <= {"config.json"}:
            self.config_path.unlink(missing_ok=True)
            self.path.rmdir()

    def clear(self) -> None:
        """Remove results (for force=True); the folder itself stays."""
        for p in (self.config_path, self.metrics_path, self.checkpoint_path, self.test_path,
                  *self.path.glob("wide_test_*.json")):
            if p.exists():
                p.unlink()
        if self.rollouts_dir.is_dir():
            for f in self.rollouts_dir.iterdir():
                f.unlink()

    def is_complete(self) -> bool:
        return self.test_path.is_file()

    def is_complete_for(self, cfg: TrainConfig) -> bool:
        """Finished (test.json written) with exactly this config — the cache hit of train() and run_sweep()."""
        meta = self._read_meta() if self.is_complete() else None
        return meta is not None and self._mismatch(meta, cfg) is None

    # ---------------------------------------------------------------- metrics
    def write_metrics(self, rows: List[Dict[str, Any]]) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(METRIC_FIELDS), lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k, "")) for k in METRIC_FIELDS})
        atomic_write(self.metrics_path, buf.getvalue())

    def read_metrics(self) -> List[Dict[str, Any]]:
        if not self.metrics_path.is_file():
            return []
        with open(self.metrics_path, newline="") as f:
            rows = list(csv.DictReader(f))
        out = []
        for r in rows:
            d = {}
            for k, v in r.items():
                try:
                    d[k] = int(v) if k in ("n_eval", "env_steps", "vector_steps", "grad_steps", "train_episodes",
                                           "eval_terminated") else float(v)
                except ValueError:
                    d[k] = v
            out.append(d)
        return out

    # ---------------------------------------------------------------- test + rollouts
    def write_test(self, test: Dict[str, Any]) -> None:
        atomic_write(self.test_path, json.dumps(test, indent=2))

    def read_test(self) -> Optional[Dict[str, Any]]:
        """test.json as a dict (None if there is none); a file that is not a JSON object → RunFolderError."""
        if not self.test_path.is_file():
            return None
        test = _read_json(self.test_path, "re-test the run with `python -m hfrl evaluate`")
        if not isinstance(test, dict):
            raise RunFolderError(f"{self.test_path} holds no JSON object; re-test the run with "
                                 f"`python -m hfrl evaluate`")
        return test

    def write_rollout(self, name: str, arrays: Dict[str, Any]) -> Path:
        buf = io.BytesIO()
        np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        path = self.rollouts_dir / f"{name}.npz"
        atomic_write(path, buf.getvalue())
        return path

    # ---------------------------------------------------------------- checkpoint
    def save_checkpoint(self, obj: Dict[str, Any]) -> None:
        save_checkpoint(self.checkpoint_path, obj)

    def load_checkpoint(self, map_location="cpu") -> Optional[Dict[str, Any]]:
        return load_checkpoint(self.checkpoint_path, map_location) if self.checkpoint_path.is_file() else None


def _version() -> str:
    return __version__
