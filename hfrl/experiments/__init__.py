"""Experiments (paper §2.5, §3): profiles, the run store, the evaluation protocol, single runs and sweeps.

Imports only :mod:`hfrl.physics`, :mod:`hfrl.agents` and :mod:`hfrl.training`.
"""

from hfrl.experiments.profiles import PROFILES, make_config, resolve_profile
from hfrl.experiments.runner import RunResult, load_trained, train

__all__ = ["PROFILES", "make_config", "resolve_profile", "train", "load_trained", "RunResult"]
