"""Agents (paper §2.3, Appendix B): hypernetwork encoders, generated-weight heads, the agents and the critic losses.

Imports only :mod:`hfrl.physics`-free code and :mod:`hfrl.paper`; the training layer builds on it.
"""

from hfrl.agents.hypernet import ConcatAgent, HyperAgent, HyperConfig, build_agent, count_parameters

__all__ = ["HyperConfig", "HyperAgent", "ConcatAgent", "build_agent", "count_parameters"]
