"""Physics (paper §2.1, §2.5): the Kuramoto–Sivashinsky solver, its control environment and the classical baselines.

``etdrk4`` (exponential time-differencing RK4 coefficients), ``ks`` (the pseudo-spectral KS solver), ``env``
(:class:`KSControlEnv`, the batched control task of cases 1–3), ``baselines`` (uncontrolled, random, LQR), ``gym_env``
(the gymnasium single env and vector-env adapter; ``import hfrl`` registers ``hfrl/KSControl-v0``, and this package
does not import it, so the solver and the env need only torch and numpy). Imports nothing else from hfrl.
"""

from hfrl.physics.baselines import BASELINES, LQR, RandomActions, Uncontrolled
from hfrl.physics.env import MU_TEST, MU_TRAIN, KSControlEnv
from hfrl.physics.ks import KuramotoSivashinsky

__all__ = ["KuramotoSivashinsky", "KSControlEnv", "MU_TRAIN", "MU_TEST", "LQR", "Uncontrolled", "RandomActions",
           "BASELINES"]
