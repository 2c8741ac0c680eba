"""Files that a run store writes: atomic writes (a killed process never leaves a half-written file) and
checkpoints that hold only tensors, containers and primitive values, loaded with ``weights_only=True``."""

from __future__ import annotations

import io
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any, Dict

import torch

__all__ = ["atomic_write", "save_checkpoint", "load_checkpoint", "RunFolderError"]


class RunFolderError(ValueError):
    """A run folder's files cannot be used: unreadable, edited after training, or written by another hfrl."""


def atomic_write(path: Path, data) -> None:
    """Write bytes or str to ``path`` via a temporary file in the same folder and ``os.replace``. A folder that
    cannot be written (read-only, missing permissions) → OSError naming ``path``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:  # the temporary file's name would only confuse
        raise OSError(e.errno, f"cannot write {path}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


_PRIMITIVES = (type(None), bool, int, float, str, torch.dtype, torch.device)


def _check_safe(obj, where: str = "checkpoint") -> None:
    if isinstance(obj, torch.Tensor) or isinstance(obj, _PRIMITIVES):
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise ValueError(f"{where}: dict keys must be str or int, got {type(k).__name__}")
            _check_safe(v, f"{where}[{k!r}]")
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_safe(v, f"{where}[{i}]")
        return
    raise ValueError(f"{where}: only tensors, dicts/lists/tuples and primitive values may be checkpointed, "
                     f"got {type(obj).__name__}")


def save_checkpoint(path: Path, obj: Dict[str, Any]) -> None:
    """Atomically ``torch.save`` a checkpoint made of tensors / containers / primitives only."""
    _check_safe(obj)
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write(Path(path), buf.getvalue())


def load_checkpoint(path: Path, map_location="cpu") -> Dict[str, Any]:
    """``torch.load(path, weights_only=True)``; a file that needs arbitrary unpickling, or an empty or truncated
    one → :class:`RunFolderError`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise RunFolderError(f"refusing to load checkpoint {path}: it contains objects other than tensors and "
                             f"primitive values (weights_only=True load failed: {str(e).splitlines()[0]})") from e
    except (EOFError, RuntimeError) as e:  # EOFError: an empty file; RuntimeError: a truncated zip archive
        size = path.stat().st_size
        raise RunFolderError(f"checkpoint {path} ({size} bytes) is empty or truncated ({type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else 'no data'}); resume from another copy or "
                             f"retrain the run (`python -m hfrl train ... --force`)") from None
