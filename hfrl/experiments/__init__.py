"""Experiments (paper §2.5, §3): profiles, the run store, the evaluation protocol, single runs and sweeps.

Imports only :mod:`hfrl.physics`, :mod:`hfrl.agents` and :mod:`hfrl.training`. The package itself loads only the
profiles, so that the profiles and the evaluation protocol import nothing but torch and numpy (a bare GPU machine
may lack the runner's tqdm, ``benchmarks/gpu_check.py``); runs are trained with :mod:`hfrl.experiments.runner`.
"""

from hfrl.experiments.profiles import PROFILES, make_config, resolve_profile

__all__ = ["PROFILES", "make_config", "resolve_profile"]
