"""hfrl: a reimplementation of *hyperFastRL* (hypernetwork RL for the parametric Kuramoto–Sivashinsky equation).

Modules, one concept each: ``ks`` (solver), ``env`` (control environment), ``hypernet`` (encoders and
generated networks), ``critics`` (TQC/TD3 losses), ``replay``, ``trainer``, ``evaluate``, ``baselines``,
``plots``, ``sweep``, ``config``, ``runs``, ``symmetry`` (case-1 symmetry group), ``nbio`` (papermill reader for
jupytext notebooks).
"""

__version__ = "0.1.0"
