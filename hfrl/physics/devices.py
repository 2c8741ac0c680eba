"""Device names, resolved once: every layer compares and places tensors on :func:`resolve_device`'s result.

A tensor reports its device with an index on CUDA (``cuda:0``) and without one on the CPU (``cpu``), while
``torch.device("cuda") != torch.device("cuda:0")`` and ``torch.device("cpu:0") != torch.device("cpu")``. So a
device given as ``"cuda"`` is resolved to the current CUDA device's index and ``"cpu:N"`` to ``"cpu"``: the
form a tensor made there reports, so that ``tensor.device == resolve_device(name)`` holds for either spelling.
"""

from __future__ import annotations

from typing import Union

import torch

__all__ = ["resolve_device", "same_device", "DeviceLike"]

DeviceLike = Union[str, torch.device]


def resolve_device(device: DeviceLike = "cpu") -> torch.device:
    """``device`` as a tensor made there reports it: ``"auto"`` → ``cuda:<current>`` if CUDA is available, else
    ``cpu``; ``"cuda"`` → ``cuda:<current>``; ``"cpu:N"`` → ``cpu``. Raises ValueError naming ``device`` for a
    name torch does not know."""
    if isinstance(device, str) and device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        d = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device={device!r} is not a torch device; allowed: 'cpu', 'cuda', 'cuda:N' or 'auto' "
                         f"({e})") from None
    if d.type == "cpu":
        return torch.device("cpu")
    if d.type == "cuda" and d.index is None and torch.cuda.is_available():
        return torch.device("cuda", torch.cuda.current_device())
    return d


def same_device(a: DeviceLike, b: DeviceLike) -> bool:
    """Whether ``a`` and ``b`` name the same device (``"cuda"`` and ``"cuda:0"`` do, as ``"cpu"`` and ``"cpu:0"``)."""
    return resolve_device(a) == resolve_device(b)
