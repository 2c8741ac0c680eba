"""Agents (paper §2.3, Appendix B; losses §2.2, §2.4): the hypernetwork actor–critic, its ``concat`` baseline and
the critic targets and losses.

Modules, each importing only those above it in this list (and :mod:`hfrl.paper`):
``hyperconfig`` (architecture), ``layers`` (spectral-normalised linear layer, residual block, activations),
``encoders`` (MLP / Fourier / ActNet-KAN, μ̃ → z), ``heads`` (z → generated weights), ``grouping`` (unique-μ̃
application of generated networks, cached acting policy), ``concat`` (plain-MLP baseline), ``agent``
(:class:`HyperAgent`, :func:`build_agent` and the trainer's helpers); ``critics`` (targets and losses) stands alone.
"""

from hfrl.agents.agent import (PAPER_PARAM_COUNTS, HyperAgent, build_agent, count_parameters, naive_per_sample,
                               optimiser_groups, polyak_update)
from hfrl.agents.concat import ConcatAgent
from hfrl.agents.grouping import CachedPolicy, apply_generated, batch_groups
from hfrl.agents.heads import GroupedWeights
from hfrl.agents.hyperconfig import HyperConfig, make_hyper_config

__all__ = ["HyperConfig", "make_hyper_config", "HyperAgent", "ConcatAgent", "GroupedWeights", "CachedPolicy",
           "build_agent", "optimiser_groups", "count_parameters", "polyak_update", "naive_per_sample",
           "batch_groups", "apply_generated", "PAPER_PARAM_COUNTS"]
