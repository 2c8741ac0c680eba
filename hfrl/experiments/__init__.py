"""Experiments (paper §2.5, §3): profiles, the run store, the evaluation protocol, single runs and sweeps.

Imports only :mod:`hfrl.physics`, :mod:`hfrl.agents` and :mod:`hfrl.training`. ``train``, ``load_trained`` and
``RunResult`` (:mod:`hfrl.experiments.runner`) load at their first use, so that the profiles and the evaluation
protocol import only torch and numpy: the runner's progress bar needs tqdm, which a bare GPU machine may lack
(``benchmarks/gpu_check.py``).
"""

import importlib

from hfrl.experiments.profiles import PROFILES, make_config, resolve_profile

__all__ = ["PROFILES", "make_config", "resolve_profile", "train", "load_trained", "RunResult"]

_RUNNER_NAMES = ("train", "load_trained", "RunResult")


def __getattr__(name: str):
    """PEP 562: ``from hfrl.experiments import train`` imports the runner then, not with the package."""
    if name in _RUNNER_NAMES:
        return getattr(importlib.import_module("hfrl.experiments.runner"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
