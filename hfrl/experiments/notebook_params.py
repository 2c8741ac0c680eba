"""The notebooks' parameters as papermill passes them (``papermill -p NAME VALUE``): list parameters and the
``overrides`` of a notebook variant, with the suffix its figure names get.
"""

from __future__ import annotations

import json
import re
from typing import Any, Mapping, Optional, Sequence

from hfrl.experiments import runs
from hfrl.experiments.profiles import ALGORITHM_OVERRIDES, DEFAULT_ALGORITHM

__all__ = ["notebook_list", "notebook_variant", "notebook_algorithm"]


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


def notebook_algorithm(value: Optional[str], profile: str) -> tuple:
    """A notebook's ``algorithm`` parameter: None → the profile's default (:data:`DEFAULT_ALGORITHM`). Returns
    ``(algorithm, suffix)``: the suffix is "" for the profile's default and ``"_<algorithm>-algorithm"`` otherwise,
    so the figures of the other algorithm never overwrite the default's. Raises ValueError naming ``algorithm``."""
    algorithm = DEFAULT_ALGORITHM[profile] if value is None else value
    if algorithm not in ALGORITHM_OVERRIDES:
        raise ValueError(f"algorithm={algorithm!r} is invalid; allowed: None or one of {tuple(ALGORITHM_OVERRIDES)}")
    return algorithm, ("" if algorithm == DEFAULT_ALGORITHM[profile] else f"_{algorithm}-algorithm")
